"""Train independent DQN learners on a Dec-POMDP (i-DQN, sigma-DQN, sigma-delta-DQN).

    python train.py --problem dectiger --horizon 3 --learner sigma-delta --exploration sequenced

Defaults are the thesis's settings (SPEC section 3). Writes ``<log-dir>/<name>/``: config.json,
command.txt, TensorBoard events (tb/), one SB3 zip per (agent, timestep) (models/), checkpoint.pt
when --checkpoint-interval is set, and results.json. ``--resume RUN_DIR`` continues a run from its
last checkpoint.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from sb3_sigma.cli import ArgumentParser, non_negative_int, positive_int, run_cli
from sb3_sigma.config import (
    EXPLORATIONS,
    LEARNERS,
    LOSSES,
    NETS,
    STATISTICS,
    ConfigError,
    RunConfig,
)

PROG = "train.py"
DEFAULTS = RunConfig()


def int_list(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from None


def name_list(text: str) -> list[str]:
    return [x for x in text.split(",") if x]


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description=__doc__.split("\n")[0])
    add = p.add_argument
    add("--problem", default=DEFAULTS.problem, help="built-in name or .dpomdp path (%(default)s)")
    add("--horizon", type=positive_int, default=DEFAULTS.horizon, help="(%(default)s)")
    add("--discount", type=float, default=None, help="override the problem's discount")
    add("--learner", choices=LEARNERS, default=DEFAULTS.learner, help="(%(default)s)")
    add("--exploration", choices=EXPLORATIONS, default=DEFAULTS.exploration, help="(%(default)s)")
    add("--net", choices=NETS, default=DEFAULTS.net, help="(%(default)s)")
    add(
        "--statistic",
        choices=STATISTICS,
        default=DEFAULTS.statistic,
        help="sigma over (state, joint AOH), or over (state, joint OH) for deterministic rules "
        "(%(default)s)",
    )
    add(
        "--hidden-sizes",
        type=int_list,
        default=None,
        help="hidden size per timestep, e.g. 0,10,100",
    )
    add("--iterations", type=positive_int, default=DEFAULTS.iterations, help="(%(default)s)")
    add("--seed", type=non_negative_int, default=DEFAULTS.seed, help="(%(default)s)")
    add("--learning-rate", type=float, default=DEFAULTS.learning_rate, help="(%(default)s)")
    add("--batch-size", type=positive_int, default=DEFAULTS.batch_size, help="(%(default)s)")
    add("--buffer-size", "--memory-size", dest="buffer_size", type=positive_int,
        default=DEFAULTS.buffer_size, help="replay memory per learner (%(default)s)")  # fmt: skip
    add(
        "--learning-starts",
        type=positive_int,
        default=DEFAULTS.learning_starts,
        help="(%(default)s)",
    )
    add("--target-update-interval", type=positive_int, default=DEFAULTS.target_update_interval,
        help="iterations between target copies (%(default)s)")  # fmt: skip
    add("--epsilon", type=float, default=DEFAULTS.epsilon, help="(%(default)s)")
    add("--gamma", type=float, default=DEFAULTS.gamma, help="(%(default)s)")
    add("--loss", choices=LOSSES, default=DEFAULTS.loss, help="(%(default)s)")
    add("--max-grad-norm", type=float, default=None, help="gradient clipping (off by default)")
    add("--reward-scale", type=float, default=DEFAULTS.reward_scale,
        help="multiply rewards before learning (%(default)s)")  # fmt: skip
    add("--eval-interval", type=positive_int, default=DEFAULTS.eval_interval, help="(%(default)s)")
    add("--eval-episodes", type=positive_int, default=DEFAULTS.eval_episodes, help="(%(default)s)")
    add("--final-eval-episodes", type=positive_int, default=DEFAULTS.final_eval_episodes,
        help="(%(default)s)")  # fmt: skip
    add("--force-policy", type=name_list, default=None,
        help="force both agents into this action sequence first, e.g. OL,Li,Li")  # fmt: skip
    add("--force-max-iterations", type=positive_int, default=DEFAULTS.force_max_iterations,
        help="upper bound on the forcing phase (%(default)s)")  # fmt: skip
    add("--checkpoint-interval", type=non_negative_int, default=DEFAULTS.checkpoint_interval,
        help="iterations between checkpoints, 0 = none (%(default)s)")  # fmt: skip
    add("--torch-threads", type=positive_int, default=DEFAULTS.torch_threads, help="(%(default)s)")
    add("--log-dir", default=DEFAULTS.log_dir, help="folder of run folders (%(default)s)")
    add("--name", default=None, help="run folder name (default: from the settings and seed)")
    add("--no-progress", dest="progress", action="store_false", help="no progress bar")
    add("--resume", metavar="RUN_DIR", default=None, help="continue RUN_DIR from its checkpoint")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    from sb3_sigma.runs import create_run, resume_run

    if args.resume is not None:
        given = [
            a.split("=")[0] for a in argv if a.startswith("--") and a.split("=")[0] != "--resume"
        ]
        if any(flag not in ("--no-progress",) for flag in given):
            raise ConfigError(
                "--resume takes no other settings (the run keeps its config.json); "
                "drop the other flags"
            )
        trainer = resume_run(args.resume)
        trainer.config.progress = args.progress
    else:
        settings = {k: v for k, v in vars(args).items() if k != "resume"}
        trainer = create_run(RunConfig(**settings), [PROG, *argv])
    results = trainer.train()
    print(json.dumps(results, indent=2))
    print(
        f"{trainer.run_dir}: final mean reward {results['mean_reward']:.3f} over "
        f"{results['final_episodes']} episodes, exact value {results['exact_value']:.4f}, "
        f"optimal {results['optimal']}, equilibrium {results['equilibrium']}"
    )
    return 0


if __name__ == "__main__":
    from sb3_sigma.trainer import RunError  # here, so that importing this script stays light

    raise SystemExit(run_cli(main, extra_errors=(ConfigError, RunError), prog=PROG))
