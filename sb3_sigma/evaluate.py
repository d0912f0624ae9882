"""Evaluate a finished run: load its SB3 models, rebuild the greedy joint policy and report it.

    python evaluate.py runs/<name> [--best] [--episodes 10000] [--seed 0] [--json]

(also ``python -m sb3_sigma.evaluate`` and the ``sb3-sigma-evaluate`` console script). Prints the
mean reward over the simulated episodes, the exact value, whether the policy is optimal (when the
optimum is known or computable) and an equilibrium, and each agent's policy. ``--best`` evaluates
the networks of the run's best evaluation (``best_models/``) instead of the final ones.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import numpy as np

from .console import ArgumentParser, non_negative_int, positive_int, run_program
from .core.evaluation import evaluate_policy, known_optimum
from .core.policy import aoh_rules_to_oh_policy
from .core.solve import format_policy

PROG = "evaluate.py"


def build_parser(prog: str = PROG) -> ArgumentParser:
    p = ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder written by train.py")
    p.add_argument(
        "--best", action="store_true",
        help="the networks of the evaluation with the highest exact value during training "
        "(best_models/), not the final ones",
    )  # fmt: skip
    p.add_argument("--episodes", type=positive_int, default=10_000, help="(%(default)s)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="simulation seed (%(default)s)")
    p.add_argument(
        "--max-memory", type=float, default=None, metavar="GB",
        help="refuse when the evaluation would need more (default: the memory available)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def main(argv: Sequence[str] | None = None, prog: str = PROG) -> int:
    args = build_parser(prog).parse_args(argv)
    from .learning.learners import load_run  # here, so that --help and flag errors stay light

    run = load_run(args.run_dir, max_memory=args.max_memory, best=args.best)
    problem, horizon = run.problem, run.config.horizon
    policy = run.greedy_policy()
    optimum = known_optimum(problem, horizon, run.config.optimum)
    result = evaluate_policy(
        problem, policy, args.episodes, optimum, np.random.default_rng(args.seed)
    )
    oh_policies = [
        aoh_rules_to_oh_policy(
            [np.argmax(policy[t][i], axis=1) for t in range(horizon)],
            problem.n_actions[i],
            problem.n_observations[i],
        )
        for i in range(problem.n_agents)
    ]
    texts = [format_policy(problem, oh_policies, i) for i in range(problem.n_agents)]
    if args.json:
        payload = {
            "run": str(args.run_dir),
            "models": "best" if args.best else "final",
            "episodes": args.episodes,
            **result,
            "optimum": optimum,
            "policy": {f"agent_{i}": text.splitlines() for i, text in enumerate(texts)},
        }
        print(json.dumps(payload))
        return 0
    print(f"run:          {args.run_dir}" + (" (best models)" if args.best else ""))
    print(f"mean reward:  {result['mean_reward']:.4f} (std {result['std_reward']:.3f}, "
          f"{args.episodes} episodes, seed {args.seed})")  # fmt: skip
    print(f"exact value:  {result['exact_value']:.6f}")
    optimal = "unknown" if result["optimal"] is None else ("yes" if result["optimal"] else "no")
    print(f"optimal:      {optimal}" + ("" if optimum is None else f" (optimum {optimum:.6f})"))
    print(f"equilibrium:  {'yes' if result['equilibrium'] else 'no'}")
    for i, text in enumerate(texts):
        print(f"\nagent {i}:\n{text}")
    return 0


def console_main() -> int:
    """The ``sb3-sigma-evaluate`` console script."""
    return run_program(main, "sb3-sigma-evaluate")


if __name__ == "__main__":
    raise SystemExit(run_program(main, "python -m sb3_sigma.evaluate"))
