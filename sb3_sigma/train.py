"""Train independent DQN learners on a Dec-POMDP (i-DQN, sigma-DQN, sigma-delta-DQN).

    python train.py --problem dectiger --horizon 3 --learner sigma-delta --exploration sequenced

(also ``python -m sb3_sigma.train`` and the ``sb3-sigma-train`` console script). The flags are
generated from :class:`~sb3_sigma.learning.config.RunConfig`; the defaults are the thesis's
settings (Table 5.4). Writes ``<log-dir>/<name>/`` (:mod:`sb3_sigma.learning.runs`):
config.json, command.txt, TensorBoard events (tb/), one SB3 zip per (agent, timestep) (models/),
checkpoint.pt when --checkpoint-interval is set, and results.json. ``--seeds 0-49`` trains 50
seeds in one process, each into its own run folder (plus a batch folder holding the batch's
checkpoint). ``--resume RUN_DIR`` continues a run, or a batch, from its last checkpoint.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence

from .console import ArgumentParser, run_program
from .core.problems import load_problem
from .errors import ConfigError
from .learning import config as run_config
from .learning import presets
from .learning.footprint import check_run_size

PROG = "train.py"


def build_parser(prog: str = PROG) -> ArgumentParser:
    parser = ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    run_config.add_arguments(parser)
    parser.add_argument(
        "--seeds", metavar="SEEDS", default=None,
        help="train these seeds at once, each into its own run folder: a range 0-49, a list "
        "0,3,7 or both (instead of --seed)",
    )  # fmt: skip
    parser.add_argument(
        "--preset", metavar="NAME", default=None,
        help="start from a preset's settings (flags given override them): "
        f"{', '.join(presets.available())} (sb3-sigma presets describes them), or a .toml file "
        "(sb3-sigma tune writes them; the retired presets are experiments/presets/*.toml)",
    )  # fmt: skip
    parser.add_argument(
        "--resume", metavar="RUN_DIR", default=None,
        help="continue RUN_DIR (a run folder, or the batch folder of --seeds) from its checkpoint",
    )  # fmt: skip
    return parser


def main(argv: Sequence[str] | None = None, prog: str = PROG) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    if args.preset is not None:
        parser.set_defaults(**presets.load_preset(args.preset).settings)
        args = parser.parse_args(argv)
    seeds = None
    if args.resume is None:  # refuse what cannot run before torch is even imported
        config = run_config.from_namespace(args)
        if args.seeds is not None:
            if any(a == "--seed" or a.startswith("--seed=") for a in argv):
                raise ConfigError("--seed and --seeds cannot go together; give one of them")
            seeds = run_config.parse_seeds(args.seeds)
        n_seeds = (1 if seeds is None else len(seeds)) * config.restarts
        problem = load_problem(config.problem, config.discount)
        check_run_size(problem, config, n_seeds=n_seeds)
    from .learning.trainer import Trainer  # here, so that --help and flag errors stay light

    if args.resume is not None:
        given = [a.split("=")[0] for a in argv if a.startswith("--")]
        if any(flag not in ("--resume", "--no-progress") for flag in given):
            raise ConfigError(
                "--resume takes no other settings (the run keeps its config.json); "
                "drop the other flags"
            )
        trainer = Trainer.resume(args.resume)
        trainer.config.progress = args.progress
    else:
        trainer = Trainer.create(config, [*prog.split(), *argv], seeds)
    results = trainer.train()
    if len(trainer.seed_runs) == 1:
        (result,) = results
        print(json.dumps(result, indent=2))
    for run, result in zip(trainer.seed_runs, results, strict=True):
        print(
            f"{run.path}: final mean reward {result['mean_reward']:.3f} over "
            f"{result['final_episodes']} episodes, exact value {result['exact_value']:.4f}, "
            f"optimal {'unknown' if result['optimal'] is None else result['optimal']}, "
            f"equilibrium {result['equilibrium']}; {best_words(result.get('best'))}"
            + restart_words(result.get("restarts"))
        )
    if len(trainer.seed_runs) > 1:
        print(batch_summary(trainer.folder.path, results))
    return 0


def best_words(best: dict | None) -> str:
    """What a run's printed line says of its best evaluation (``results.json``'s ``"best"``;
    ``None`` for a seed of a resumed batch that finished under a version without it)."""
    if best is None:
        return "no best models (finished before runs kept them)"
    optimal = "" if best["optimal"] is None else f", optimal {best['optimal']}"
    return (
        f"best models (best_models/): exact value {best['exact_value']:.4f} at iteration "
        f"{best['iteration']}{optimal}"
    )


def restart_words(record: dict | None) -> str:
    """What a run's printed line says of its restarts (``results.json``'s ``"restarts"``)."""
    if record is None:
        return ""
    chosen, values = record["chosen"], record["exact_values"]
    optimal = sum(bool(flag) for flag in record["optimal"])
    return (
        f"; restart {chosen} of {len(values)} (seed {record['seeds'][chosen]}; {optimal} of "
        f"{len(values)} restarts optimal)"
    )


def batch_summary(folder, results: Sequence[dict]) -> str:
    """One line about a batch's seeds: how many are optimal (at the end and at their best
    evaluation), the best and worst exact values."""
    exact = [result["exact_value"] for result in results]
    optimal = sum(bool(result["optimal"]) for result in results)
    best_optimal = sum(bool((result.get("best") or {}).get("optimal")) for result in results)
    known = results[0]["optimum"] is not None
    return (
        f"{folder}: {len(results)} seeds, "
        + (f"{optimal} optimal ({best_optimal} by their best models), " if known else "")
        + f"exact value best {max(exact):.4f}, worst {min(exact):.4f}, mean "
        f"{sum(exact) / len(exact):.4f}"
    )


def console_main() -> int:
    """The ``sb3-sigma-train`` console script."""
    return run_program(main, "sb3-sigma-train")


if __name__ == "__main__":
    raise SystemExit(run_program(main, "python -m sb3_sigma.train"))
