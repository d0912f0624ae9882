"""The ``sb3-sigma`` command line: ``info`` and ``solve`` (more subcommands plug in the same way).

Every subcommand is one :class:`Command` in :data:`COMMANDS`: a name, a one-line help, a function
adding its arguments to an ``argparse`` parser and a function running it on the parsed namespace.
To add ``sweep`` or ``report``, write those two functions and append a :class:`Command`; import
heavy modules (torch, Stable-Baselines3) inside the run function so ``info`` stays fast.

User errors (see :data:`USER_ERRORS`) are reported as ONE line ``sb3-sigma: error: <message>`` on
stderr with exit status 2, never a traceback. Scripts such as ``train.py`` reuse the same policy::

    from sb3_sigma.cli import run_cli

    def main(argv=None) -> int: ...

    if __name__ == "__main__":
        raise SystemExit(run_cli(main, extra_errors=(ConfigError,)))
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from .dpomdp import DpomdpError
from .histories import decode_oh, n_aoh, n_oh
from .problem import DecPOMDP, ProblemError, load_problem
from .solve import EnumerationTooLarge, format_policy, solve

PROG = "sb3-sigma"
DEFAULT_INFO_HORIZON = 4


class UsageError(Exception):
    """A bad command line: unknown flag, missing argument, or a flag value out of range."""


USER_ERRORS: tuple[type[BaseException], ...] = (
    UsageError,
    DpomdpError,
    ProblemError,
    EnumerationTooLarge,
    OSError,  # includes FileNotFoundError: unknown problem name or missing file
)
"""Exceptions that are the user's doing and get one error line instead of a traceback.

Anything else is a bug in the program and keeps its traceback."""


@contextmanager
def user_errors(*extra: type[BaseException], prog: str = PROG) -> Iterator[None]:
    """Turn a user error raised in the block into one stderr line and ``SystemExit(2)``.

    A closed output pipe (``sb3-sigma solve ... | head``) exits with status 1 and no message.

    :param extra: further exception types to treat as user errors (e.g. a config error).
    :param prog: the program name that starts the line.
    """
    try:
        yield
    except BrokenPipeError:
        # The reader went away (e.g. "| head"): not an error worth a line; silence the final flush.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        raise SystemExit(1) from None
    except (*USER_ERRORS, *extra) as error:
        message = " ".join(str(error).split()) or type(error).__name__
        print(f"{prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2) from None


def run_cli(
    main_fn: Callable[[Sequence[str] | None], int | None],
    argv: Sequence[str] | None = None,
    extra_errors: Sequence[type[BaseException]] = (),
    prog: str = PROG,
) -> int:
    """Run a command-line entry point under :func:`user_errors`.

    :param main_fn: parses ``argv`` and does the work; returns an exit status (``None`` = 0).
    :param argv: the arguments (``None``: ``sys.argv[1:]``).
    :param extra_errors: further exception types to report as user errors.
    :param prog: the program name for error lines.
    :raises SystemExit: status 2 on a user error (``--help`` exits 0 as usual).
    :return: the exit status of ``main_fn``.
    """
    with user_errors(*extra_errors, prog=prog):
        return main_fn(argv) or 0


class ArgumentParser(argparse.ArgumentParser):
    """An ``argparse`` parser whose errors raise :class:`UsageError` (one line, exit 2)."""

    def error(self, message: str):
        raise UsageError(f"{message} (see '{self.prog} --help')")


def positive_int(text: str) -> int:
    """An argparse type: an integer of at least 1."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """An argparse type: an integer of at least 0."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be at least 0, got {value}")
    return value


def discount_factor(text: str) -> float:
    """An argparse type: a discount factor in (0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {text}")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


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
    """Per timestep: AOHs and OHs per agent, and the sizes of both sigma variants (SPEC 2, 7)."""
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
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run_solve(args: argparse.Namespace) -> int:
    problem = load_problem(args.problem, discount=args.discount, strict=not args.lenient)
    limit = {} if args.max_policies is None else {"max_policies": args.max_policies}
    start = time.perf_counter()
    solution = solve(problem, args.horizon, **limit)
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


# --- sweep and report ---------------------------------------------------------------------------


def add_sweep_arguments(parser: argparse.ArgumentParser) -> None:
    from .sweep import add_arguments

    add_arguments(parser)


def run_sweep(args: argparse.Namespace) -> int:
    from .config import ConfigError
    from .experiments import SweepError
    from .sweep import main

    with user_errors(ConfigError, SweepError):
        return main(args)


def add_report_arguments(parser: argparse.ArgumentParser) -> None:
    from .report import add_arguments

    add_arguments(parser)


def run_report(args: argparse.Namespace) -> int:
    from .config import ConfigError
    from .report import ReportError, main

    with user_errors(ConfigError, ReportError):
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
        "sweep",
        "run every (configuration x seed) of an experiment file, locally or on Dask",
        add_sweep_arguments,
        run_sweep,
    ),
    Command(
        "report",
        "write the thesis-style tables and learning curves of a sweep folder",
        add_report_arguments,
        run_report,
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
    return run_cli(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
