"""The ``sb3-sigma`` command line: ``info``, ``solve``, ``presets``, ``sweep``, ``report`` and
``tune``.

Every subcommand is one :class:`Command` in :data:`COMMANDS`: a name, a one-line help, a function
adding its arguments to an ``argparse`` parser and a function running it on the parsed namespace.
Heavy modules (torch, Stable-Baselines3) are imported inside the run functions so that ``info``
stays fast. Errors follow :mod:`sb3_sigma.console`: one line, exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from .console import ArgumentParser, discount_factor, non_negative_int, positive_int, run_cli
from .core.histories import decode_oh, n_aoh, n_oh
from .core.problem import DecPOMDP
from .core.problems import load_problem
from .core.solve import DEFAULT_MAX_POLICIES, check_enumeration, format_policy, solve

PROG = "sb3-sigma"
DEFAULT_INFO_HORIZON = 4


def add_problem_argument(parser: argparse.ArgumentParser) -> None:
    """The positional PROBLEM argument (and ``--lenient``) shared by ``info`` and ``solve``."""
    parser.add_argument("problem", metavar="PROBLEM", help="a built-in name or a .dpomdp file")
    parser.add_argument(
        "--lenient",
        action="store_true",
        help="skip out-of-range entries and renormalise rows that do not sum to 1, with a "
        "warning, instead of failing (MADP's example.dpomdp needs it)",
    )


# --- info ------------------------------------------------------------------------------------


def add_info_arguments(parser: argparse.ArgumentParser) -> None:
    add_problem_argument(parser)
    parser.add_argument(
        "--horizon",
        type=non_negative_int,
        default=DEFAULT_INFO_HORIZON,
        metavar="H",
        help=f"last timestep of the size table (default {DEFAULT_INFO_HORIZON})",
    )


def run_info(args: argparse.Namespace) -> int:
    problem = load_problem(args.problem, strict=not args.lenient)
    print("\n".join(describe_problem(problem)))
    print()
    print("\n".join(size_table(problem, args.horizon)))
    return 0


def describe_problem(problem: DecPOMDP) -> list[str]:
    """Lines naming the problem's sizes, states, and each agent's actions and observations."""
    rows = [
        ("problem", f"{problem.name} ({problem.source})"),
        ("agents", str(problem.n_agents)),
        ("states", f"{problem.n_states}: {', '.join(problem.state_names)}"),
    ]
    for i in range(problem.n_agents):
        actions, observations = problem.action_names[i], problem.observation_names[i]
        rows.append((f"agent_{i} actions", f"{len(actions)}: {', '.join(actions)}"))
        rows.append((f"agent_{i} observations", f"{len(observations)}: {', '.join(observations)}"))
    rows += [
        ("joint actions", str(problem.n_joint_actions)),
        ("joint observations", str(problem.n_joint_observations)),
        ("discount", f"{problem.discount:g}"),
    ]
    width = max(len(label) for label, _ in rows)
    return [f"{label.ljust(width)}  {value}" for label, value in rows]


def size_table(problem: DecPOMDP, horizon: int) -> list[str]:
    """Per timestep: AOHs and OHs per agent, and the sizes of both sigma variants (thesis
    sections 4.4 and 11.2)."""
    header = ("t", "AOHs per agent", "OHs per agent", "sigma(s, joint AOH)", "sigma(s, joint OH)")
    rows = [header]
    sizes = list(zip(problem.n_actions, problem.n_observations, strict=True))
    for t in range(horizon + 1):
        aohs = [n_aoh(A, O, t) for A, O in sizes]
        ohs = [n_oh(O, t) for _, O in sizes]
        rows.append(
            (
                str(t),
                " x ".join(map(str, aohs)),
                " x ".join(map(str, ohs)),
                str(problem.n_states * _product(aohs)),
                str(problem.n_states * _product(ohs)),
            )
        )
    widths = [max(len(row[k]) for row in rows) for k in range(len(header))]
    return ["  ".join(cell.rjust(w) for cell, w in zip(row, widths, strict=True)) for row in rows]


def _product(values: Sequence[int]) -> int:
    result = 1
    for value in values:
        result *= value
    return result


# --- solve -----------------------------------------------------------------------------------


def add_solve_arguments(parser: argparse.ArgumentParser) -> None:
    add_problem_argument(parser)
    parser.add_argument("--horizon", type=positive_int, required=True, metavar="H")
    parser.add_argument(
        "--discount",
        type=discount_factor,
        default=None,
        metavar="D",
        help="override the problem's discount (default: the problem's own)",
    )
    parser.add_argument(
        "--max-policies",
        type=positive_int,
        default=None,
        metavar="N",
        help="refuse to enumerate more than N deterministic policies (default: the solver's)",
    )
    parser.add_argument(
        "--max-memory", type=float, default=None, metavar="GB",
        help="refuse when solving would need more (default: the memory available)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run_solve(args: argparse.Namespace) -> int:
    from .learning.footprint import check_memory, solve_footprint

    problem = load_problem(args.problem, discount=args.discount, strict=not args.lenient)
    max_policies = DEFAULT_MAX_POLICIES if args.max_policies is None else args.max_policies
    check_enumeration(problem, args.horizon, max_policies)
    memory_limit = None if args.max_memory is None else int(args.max_memory * 1e9)
    check_memory(
        solve_footprint(problem, args.horizon, max_policies), memory_limit, "solving",
        "use a smaller --horizon, or raise --max-memory",
    )  # fmt: skip
    start = time.perf_counter()
    solution = solve(problem, args.horizon, max_policies=max_policies)
    seconds = time.perf_counter() - start
    if args.json:
        print(json.dumps(solution_record(problem, args.horizon, solution, seconds)))
        return 0
    print(f"problem   {problem.name} ({problem.source})")
    print(f"horizon   {args.horizon}")
    print(f"discount  {problem.discount:g}")
    print(f"value     {solution.value:.6f}")
    print(f"seconds   {seconds:.3f}")
    for i in range(problem.n_agents):
        print(f"\nagent_{i}")
        print(format_policy(problem, solution.oh_policies, i))
    return 0


def solution_record(problem: DecPOMDP, horizon: int, solution: Any, seconds: float) -> dict:
    """The JSON form of a solution.

    ``policy["agent_i"][t]`` lists ``{"oh": "hear-left,hear-right", "action": "listen"}`` for every
    OH of agent i at t in index order; the empty OH (t = 0) is ``""``.
    """
    policy = {}
    for i in range(problem.n_agents):
        observation_names, action_names = problem.observation_names[i], problem.action_names[i]
        n_o = len(observation_names)
        policy[f"agent_{i}"] = [
            [
                {
                    "oh": ",".join(observation_names[o] for o in decode_oh(oh, n_o, t)),
                    "action": action_names[int(action)],
                }
                for oh, action in enumerate(actions)
            ]
            for t, actions in enumerate(solution.oh_policies[i])
        ]
    return {
        "problem": problem.name,
        "source": problem.source,
        "horizon": horizon,
        "discount": problem.discount,
        "value": float(solution.value),
        "policy": policy,
        "n_policies": int(solution.n_policies),
        "seconds": round(seconds, 6),
    }


# --- presets -------------------------------------------------------------------------------------


def add_presets_arguments(parser: argparse.ArgumentParser) -> None:
    """``presets`` takes no arguments."""


def run_presets(args: argparse.Namespace) -> int:
    from .learning.presets import available, load_preset

    print("\n".join(preset_table([load_preset(name) for name in available()])))
    return 0


def preset_table(presets: Sequence[Any]) -> list[str]:
    """The lines of ``sb3-sigma presets``: per preset its name, learner (and exploration), budget,
    measured rate and purpose, then what the rate is.

    :param presets: :class:`~sb3_sigma.learning.presets.Preset` objects, in the table's order.
    """
    from .learning.config import DEFAULTS
    from .learning.presets import RETIRED_PATH

    header = ("preset", "learner", "budget", "optimal [95% Wilson]", "purpose")
    rows = [header]
    for preset in presets:
        settings = preset.settings
        if "learner" in settings:
            exploration = settings.get("exploration", DEFAULTS.exploration)
            learner = f"{settings['learner']}, {exploration}"
        else:
            learner = "any (--learner)"
        budget = f"{settings.get('iterations', DEFAULTS.iterations):,} iterations"
        restarts = settings.get("restarts", DEFAULTS.restarts)
        if restarts > 1:
            budget += f" x {restarts} restarts"
        rows.append((preset.name, learner, budget, measured_rate(preset.found), preset.description))
    widths = [max(len(row[k]) for row in rows) for k in range(len(header) - 1)]
    lines = [
        "  ".join([*(cell.ljust(w) for cell, w in zip(row, widths, strict=False)), row[-1]])
        for row in rows
    ]
    lines += [
        "",
        "optimal: the evaluation seeds 0-49 (never used in tuning) whose final greedy policy is "
        "exactly optimal on Dec-Tiger h=3",
        "(experiments/presets.toml, reported in experiments/results/presets/). train.py --preset "
        "NAME starts from a preset;",
        f"a retired preset is a file: --preset {RETIRED_PATH.format(name='NAME')}.",
    ]
    return lines


def measured_rate(found: dict[str, Any]) -> str:
    """``45/50 [0.79, 0.96]`` from a preset's ``evaluated_optimal`` and ``evaluated_seeds``
    (the 95 % Wilson interval), ``-`` where none was measured."""
    from .experiments.report import wilson_interval

    optimal, seeds = found.get("evaluated_optimal"), found.get("evaluated_seeds")
    if not isinstance(optimal, int) or not isinstance(seeds, int) or seeds < 1:
        return "-"
    low, high = wilson_interval(optimal, seeds)
    return f"{optimal}/{seeds} [{low:.2f}, {high:.2f}]"


# --- sweep and report ---------------------------------------------------------------------------


def add_sweep_arguments(parser: argparse.ArgumentParser) -> None:
    from .experiments.sweep import add_arguments

    add_arguments(parser)


def run_sweep(args: argparse.Namespace) -> int:
    from .experiments.sweep import main

    return main(args)


def add_report_arguments(parser: argparse.ArgumentParser) -> None:
    from .experiments.report import add_arguments

    add_arguments(parser)


def run_report(args: argparse.Namespace) -> int:
    from .experiments.report import main

    return main(args)


# --- tune ----------------------------------------------------------------------------------------


def add_tune_arguments(parser: argparse.ArgumentParser) -> None:
    from .experiments.tune import add_arguments

    add_arguments(parser)


def run_tune(args: argparse.Namespace) -> int:
    from .experiments.tune import main

    return main(args)


# --- the parser --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Command:
    """One subcommand: its name, help line, argument setup and what runs it."""

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


COMMANDS: list[Command] = [
    Command(
        "info", "print the sizes of a problem and of its histories", add_info_arguments, run_info
    ),
    Command(
        "solve", "compute the exact optimal policy by enumeration", add_solve_arguments, run_solve
    ),
    Command(
        "presets",
        "list the shipped presets of train.py --preset: purpose, learner, budget and measured rate",
        add_presets_arguments,
        run_presets,
    ),
    Command(
        "sweep",
        "run every (configuration x seed) of an experiment file, locally or on Dask",
        add_sweep_arguments,
        run_sweep,
    ),
    Command(
        "report",
        "write the thesis-style tables and learning curves of a sweep folder "
        "(--export: copy its results into a folder to commit)",
        add_report_arguments,
        run_report,
    ),
    Command(
        "tune",
        "search train.py's settings with Optuna (seed-batched trials, pruning, resumable) and "
        "write the best as a preset",
        add_tune_arguments,
        run_tune,
    ),
]


def build_parser(commands: Sequence[Command] = COMMANDS) -> ArgumentParser:
    """The top-level parser with one subparser per :class:`Command`."""
    parser = ArgumentParser(
        prog=PROG, description="sigma-DQN for Dec-POMDPs: inspect and solve problems."
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for command in commands:
        subparser = subparsers.add_parser(command.name, help=command.help, description=command.help)
        command.add_arguments(subparser)
        subparser.set_defaults(run=command.run)
    return parser


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    return args.run(args)


def main(argv: Sequence[str] | None = None) -> int:
    """The ``sb3-sigma`` console script."""
    return run_cli(_main, argv, prog=PROG)


if __name__ == "__main__":
    sys.exit(main())
