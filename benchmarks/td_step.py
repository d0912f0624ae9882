"""The time of one TD step of a seed-batched learner at K = 1, 10, 50 seeds (not a test).

    python benchmarks/td_step.py

One ``NextStepDQN.train`` gradient step (its successor K-seeded too) on fixed minibatches,
batch 50, 3 actions, one torch thread, for the learner sizes of the seed-batching targets: 10
inputs linear, 2,602 inputs linear, 2,602 -> 100 -> 3. Prints ms per step and per seed.

The 2,602-input learners are timed three ways, on the inputs of Dec-Tiger's t = 2 (a one-hot
history of width 10, then sigma_2, 2,592 entries) with 32-72 non-zeros per sigma row: ``dense``
(the dense minibatch, torch RMSprop), ``sparse`` (the touched columns only, the first weight's
gradient scattered into a dense one for torch RMSprop) and ``sparse+lazy`` (the touched columns
only, :class:`~sb3_sigma.learning.lazy_rmsprop.LazyRMSprop`). Each seed's episodes hold a few
distinct sigma rows (episodes under the same rules share sigma), ``--supports`` per seed. Last,
the time of building one such minibatch (inputs and next inputs) from an ``EpisodeMemory``,
dense and sparse.
"""

from __future__ import annotations

import argparse
import math
import timeit
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_sigma.core.histories import aoh_encoding
from sb3_sigma.core.inputs import InputLayout
from sb3_sigma.learning.allocator import keep_freed_memory
from sb3_sigma.learning.dqn import NextStepDQN
from sb3_sigma.learning.replay import EpisodeMemory, LearnerReplayBuffer

#: Dec-Tiger at t = 2: 3 actions, 2 observations, sigma_2 over 2 states x 36 x 36 joint AOHs.
_SIGMA_SIZE, _CAPACITY = 2_592, 1_000


class _Spaces(gym.Env):
    def __init__(self, n_inputs: int, n_actions: int) -> None:
        self.observation_space = spaces.Box(0.0, 1.0, (n_inputs,), np.float32)
        self.action_space = spaces.Discrete(n_actions)


class _Fixed:
    """A replay buffer giving the same minibatch every time (sampling is not timed)."""

    def __init__(self, samples: ReplayBufferSamples) -> None:
        self.samples = samples

    def sample(self, batch_size: int, env=None) -> ReplayBufferSamples:
        return self.samples

    def sample_sparse(
        self, batch_size: int, max_fraction: float = 1.0, **parts
    ) -> ReplayBufferSamples:
        return self.samples


def sigma_memory(n_seeds: int, supports: int, rng: np.random.Generator) -> EpisodeMemory:
    """An episode memory of ``_CAPACITY`` episodes per seed whose t = 2 sigma rows have 32-72
    non-zeros, each seed's drawn from ``supports`` distinct rows."""
    memory = EpisodeMemory(_CAPACITY, 1, 3, [1, 1, _SIGMA_SIZE], None, n_seeds=n_seeds)
    rows = np.zeros((n_seeds, supports, _SIGMA_SIZE), dtype=np.float32)
    for k in range(n_seeds):
        for j in range(supports):
            support = rng.choice(_SIGMA_SIZE, int(rng.integers(32, 73)), replace=False)
            rows[k, j, support] = rng.dirichlet(np.ones(len(support)))
    ones = np.ones((n_seeds, 1), dtype=np.float32)
    for _ in range(_CAPACITY):
        picks = rng.integers(0, supports, n_seeds)
        memory.add(
            rng.integers(0, 36, (n_seeds, 1, 3)),
            rng.integers(0, 3, (n_seeds, 1, 3)),
            rng.random((n_seeds, 3), dtype=np.float32),
            [ones, ones, rows[np.arange(n_seeds), picks]],
        )
    return memory


def sigma_layout() -> InputLayout:
    """The input of a sigma learner at Dec-Tiger's t = 2 (one agent's share): 2,602 inputs."""
    return InputLayout(0, 2, aoh_encoding(3, 2, 2), _SIGMA_SIZE, 0, True, False)


def _best(call: Callable[[], Any], repeats: int) -> float:
    call()
    start = timeit.default_timer()
    call()
    number = max(3, int(0.2 / max(timeit.default_timer() - start, 1e-6)))
    return min(timeit.repeat(call, number=number, repeat=repeats)) / number


def benchmark_td_step(
    seed_counts: Sequence[int] = (1, 10, 50),
    batch_size: int = 50,
    n_actions: int = 3,
    repeats: int = 5,
    supports: int = 8,
) -> list[dict[str, Any]]:
    """Print and return the time of one TD step (:meth:`NextStepDQN.train` with one gradient
    step, its successor K-seeded too) for K seeds at once, on one torch thread: 10 random dense
    inputs linear (dense only), and the 2,602 sigma inputs of Dec-Tiger's t = 2, linear and
    2,602 -> 100 -> A, each dense, sparse and sparse with the lazy RMSprop. Then the time of
    building one sigma minibatch, dense and sparse. Not a test.

    :param seed_counts: the K to time.
    :param batch_size: B.
    :param n_actions: A.
    :param repeats: timing repeats (the best is reported).
    :param supports: distinct sigma rows per seed in the memory.
    """
    th.set_num_threads(1)
    keep_freed_memory()  # as the trainer does
    rng = np.random.default_rng(0)
    layout = sigma_layout()
    rows = []
    memories = {}
    for n_inputs, hidden, modes in (
        (10, 0, ("dense",)),
        (layout.input_size, 0, ("dense", "sparse", "sparse+lazy")),
        (layout.input_size, 100, ("dense", "sparse", "sparse+lazy")),
    ):
        for n_seeds in seed_counts:
            shape = (n_seeds, batch_size)
            if n_inputs == 10:
                dense = sparse = ReplayBufferSamples(
                    observations=th.rand(*shape, n_inputs),
                    actions=th.from_numpy(rng.integers(0, n_actions, (*shape, 1))),
                    next_observations=th.rand(*shape, n_inputs),
                    dones=th.zeros(*shape, 1),
                    rewards=th.rand(*shape, 1),
                    discounts=None,
                )
            else:
                if n_seeds not in memories:
                    memories[n_seeds] = sigma_memory(n_seeds, supports, rng)
                buffer = _buffer(memories[n_seeds], layout, n_seeds)
                slots = buffer._draw(batch_size)
                dense = buffer._get_samples(slots)
                sparse = buffer._get_samples(
                    slots,
                    buffer.memory.sparse_inputs(layout, slots),
                    buffer.memory.sparse_inputs(layout, slots),
                )
                touched = int(sparse.observations.all_valid.sum(dim=1).max())
            for mode in modes:

                def learner(seed: int, n_inputs=n_inputs, hidden=hidden, n_seeds=n_seeds,
                            mode=mode):  # fmt: skip
                    return NextStepDQN(
                        "MlpPolicy", _Spaces(n_inputs, n_actions),
                        seeds=range(seed, seed + n_seeds),
                        sparse_inputs="off" if mode == "dense" else "on",
                        lazy_rmsprop=mode == "sparse+lazy",
                        learning_rate=1e-3, gamma=1.0, max_grad_norm=math.inf,
                        replay_buffer_kwargs={}, device="cpu",
                        policy_kwargs={"net_arch": [hidden] if hidden else [],
                                       "optimizer_class": th.optim.RMSprop},
                    )  # fmt: skip

                model, model.successor = learner(0), learner(1_000)
                model.replay_buffer = _Fixed(dense if mode == "dense" else sparse)
                best = _best(lambda m=model: m.train(1, batch_size), repeats)
                label = f"{n_inputs} -> {hidden} -> {n_actions}" if hidden else f"{n_inputs} linear"
                row = {"net": label, "mode": mode, "K": n_seeds, "ms": 1e3 * best}
                note = ""
                if n_inputs != 10:
                    row["touched"] = touched
                    note = f"  ({touched} of {n_inputs} columns touched)" if mode != "dense" else ""
                rows.append(row)
                per_seed = 1e3 * best / n_seeds
                print(f"{label:>18} {mode:>11}  K = {n_seeds:3d}: {1e3 * best:8.3f} ms per TD "
                      f"step, {per_seed:7.4f} ms per seed{note}", flush=True)  # fmt: skip
    for n_seeds in seed_counts:
        buffer = _buffer(memories[n_seeds], layout, n_seeds)
        for mode in ("dense", "sparse"):
            if mode == "dense":

                def build(b=buffer):
                    return b.sample(batch_size)
            else:

                def build(b=buffer):
                    return b.sample_sparse(batch_size)

            best = _best(build, repeats)
            rows.append({"net": "minibatch", "mode": mode, "K": n_seeds, "ms": 1e3 * best})
            per_seed = 1e3 * best / n_seeds
            print(f"{'building inputs':>18} {mode:>11}  K = {n_seeds:3d}: {1e3 * best:8.3f} ms "
                  f"per minibatch, {per_seed:7.4f} ms per seed", flush=True)  # fmt: skip
    return rows


def _buffer(memory: EpisodeMemory, layout: InputLayout, n_seeds: int) -> LearnerReplayBuffer:
    return LearnerReplayBuffer(
        _CAPACITY,
        spaces.Box(0.0, 1.0, (layout.input_size,), np.float32),
        spaces.Discrete(3),
        device="cpu",
        memory=memory,
        layout=layout,
        next_layout=layout,
        seeds=range(n_seeds),
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="1,10,50", help="the K to time (default 1,10,50)")
    parser.add_argument("--supports", type=int, default=8, help="distinct sigma rows per seed")
    arguments = parser.parse_args()
    benchmark_td_step([int(k) for k in arguments.seeds.split(",")], supports=arguments.supports)
