"""The time of one TD step of a seed-batched learner at K = 1, 10, 50 seeds (not a test).

    python benchmarks/td_step.py

One ``NextStepDQN.train`` gradient step (its successor K-seeded too) on fixed random minibatches,
batch 50, 3 actions, one torch thread, for the learner sizes of issue 9: 10 inputs linear, 2,602
inputs linear, 2,602 -> 100 -> 3. Prints ms per step and per seed.
"""

from __future__ import annotations

import math
import timeit
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_sigma.learning.dqn import NextStepDQN


def benchmark_td_step(
    seed_counts: Sequence[int] = (1, 10, 50),
    batch_size: int = 50,
    n_actions: int = 3,
    repeats: int = 5,
) -> list[dict[str, Any]]:
    """Print and return the time of one TD step (:meth:`NextStepDQN.train` with one gradient
    step, its successor K-seeded too) for K seeds at once, on one torch thread, for the
    learner sizes of issue 9: 10 inputs linear, 2,602 inputs linear, 2,602 -> 100 -> A.
    Minibatches are fixed random tensors, so sampling is not timed. Not a test.

    :param seed_counts: the K to time.
    :param batch_size: B.
    :param n_actions: A.
    :param repeats: timing repeats (the best is reported).
    """

    class Spaces(gym.Env):
        def __init__(self, n_inputs: int) -> None:
            self.observation_space = spaces.Box(0.0, 1.0, (n_inputs,), np.float32)
            self.action_space = spaces.Discrete(n_actions)

    class Fixed:
        def __init__(self, samples: ReplayBufferSamples) -> None:
            self.samples = samples

        def sample(self, batch_size: int, env=None) -> ReplayBufferSamples:
            return self.samples

    th.set_num_threads(1)
    rng = np.random.default_rng(0)
    rows = []
    for n_inputs, hidden in ((10, 0), (2_602, 0), (2_602, 100)):
        for n_seeds in seed_counts:

            def learner(seed: int, n_inputs=n_inputs, hidden=hidden, n_seeds=n_seeds):
                return NextStepDQN(
                    "MlpPolicy", Spaces(n_inputs), seeds=range(seed, seed + n_seeds),
                    learning_rate=1e-3, gamma=1.0, max_grad_norm=math.inf,
                    replay_buffer_kwargs={}, device="cpu",
                    policy_kwargs={"net_arch": [hidden] if hidden else [],
                                   "optimizer_class": th.optim.RMSprop},
                )  # fmt: skip

            model, model.successor = learner(0), learner(1_000)
            shape = (n_seeds, batch_size)
            model.replay_buffer = Fixed(
                ReplayBufferSamples(
                    observations=th.rand(*shape, n_inputs),
                    actions=th.from_numpy(rng.integers(0, n_actions, (*shape, 1))),
                    next_observations=th.rand(*shape, n_inputs),
                    dones=th.zeros(*shape, 1),
                    rewards=th.rand(*shape, 1),
                    discounts=None,
                )
            )
            model.train(1, batch_size)
            start = timeit.default_timer()
            model.train(1, batch_size)
            number = max(5, int(0.2 / max(timeit.default_timer() - start, 1e-6)))
            best = min(timeit.repeat(lambda m=model: m.train(1, batch_size), number=number,
                                     repeat=repeats)) / number  # fmt: skip
            label = f"{n_inputs} -> {hidden} -> {n_actions}" if hidden else f"{n_inputs} linear"
            rows.append({"net": label, "K": n_seeds, "ms": 1e3 * best})
            print(f"{label:>18}  K = {n_seeds:3d}: {1e3 * best:8.3f} ms per TD step, "
                  f"{1e3 * best / n_seeds:7.4f} ms per seed", flush=True)  # fmt: skip
    return rows


if __name__ == "__main__":
    benchmark_td_step()
