"""Train independent DQN learners on a Dec-POMDP (i-DQN, sigma-DQN, sigma-delta-DQN).

    python train.py --problem dectiger --horizon 3 --learner sigma-delta --exploration sequenced

(also ``python -m sb3_sigma.train`` and the ``sb3-sigma-train`` console script). The flags are
generated from :class:`~sb3_sigma.learning.config.RunConfig`; the defaults are the thesis's
settings (SPEC section 3). Writes ``<log-dir>/<name>/`` (:mod:`sb3_sigma.learning.runs`):
config.json, command.txt, TensorBoard events (tb/), one SB3 zip per (agent, timestep) (models/),
checkpoint.pt when --checkpoint-interval is set, and results.json. ``--resume RUN_DIR`` continues
a run from its last checkpoint.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence

from .console import ArgumentParser, run_program
from .core.problems import load_problem
from .errors import ConfigError
from .learning import config as run_config
from .learning.footprint import check_run_size

PROG = "train.py"


def build_parser(prog: str = PROG) -> ArgumentParser:
    parser = ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    run_config.add_arguments(parser)
    parser.add_argument(
        "--resume", metavar="RUN_DIR", default=None, help="continue RUN_DIR from its checkpoint"
    )
    return parser


def main(argv: Sequence[str] | None = None, prog: str = PROG) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(prog).parse_args(argv)
    if args.resume is None:  # refuse what cannot run before torch is even imported
        config = run_config.from_namespace(args)
        check_run_size(load_problem(config.problem, config.discount), config)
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
        trainer = Trainer.create(config, [*prog.split(), *argv])
    results = trainer.train()
    print(json.dumps(results, indent=2))
    print(
        f"{trainer.folder.path}: final mean reward {results['mean_reward']:.3f} over "
        f"{results['final_episodes']} episodes, exact value {results['exact_value']:.4f}, "
        f"optimal {results['optimal']}, equilibrium {results['equilibrium']}"
    )
    return 0


def console_main() -> int:
    """The ``sb3-sigma-train`` console script."""
    return run_program(main, "sb3-sigma-train")


if __name__ == "__main__":
    raise SystemExit(run_program(main, "python -m sb3_sigma.train"))
