"""Where plain alternating best responses end, from random deterministic joint policies (not a
test, not a learner): how wide each equilibrium's basin is, exactly.

    python experiments/best_response_basins.py problems/2generals.dpomdp --horizon 3

From each of ``--starts`` random deterministic joint policies (every agent a random action after
every AOH, drawn from ``--seed``), the agents take turns, 0, 1, ..., replacing their policy by an
exact best response (``sb3_sigma.core.policy.best_response``) while that strictly improves the
value, until no agent improves. It prints how many starts end at each value, most first.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from sb3_sigma.core.histories import n_aoh
from sb3_sigma.core.policy import best_response, deterministic_rule, evaluate, with_agent_rules
from sb3_sigma.core.problems import load_problem


def random_policy(problem, horizon: int, rng: np.random.Generator) -> list[list[np.ndarray]]:
    """A deterministic joint policy taking a uniformly random action after every AOH."""
    agents = list(zip(problem.n_actions, problem.n_observations, strict=True))
    return [
        [deterministic_rule(rng.integers(0, A, n_aoh(A, O, t)), A) for A, O in agents]
        for t in range(horizon)
    ]


def settle(problem, policy, tol: float = 1e-9) -> tuple[float, list[list[np.ndarray]]]:
    """Alternate strictly improving best responses until none improves: the value and the joint
    policy there (an equilibrium)."""
    value = evaluate(problem, policy)
    improved = True
    while improved:
        improved = False
        for agent in range(problem.n_agents):
            response = best_response(problem, policy, agent)
            if response.value > value + tol:
                policy = with_agent_rules(problem, policy, agent, response.rules)
                value, improved = response.value, True
    return value, policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("problem", help="a built-in name or a .dpomdp file")
    parser.add_argument("--horizon", type=int, default=3)
    parser.add_argument("--starts", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    problem = load_problem(args.problem)
    rng = np.random.default_rng(args.seed)
    ends = Counter(
        round(settle(problem, random_policy(problem, args.horizon, rng))[0], 4)
        for _ in range(args.starts)
    )
    print(f"{args.problem} h={args.horizon}: {args.starts} starts, seed {args.seed}")
    for value, count in ends.most_common():
        print(f"{value:>10.4f}  {count}")


if __name__ == "__main__":
    main()
