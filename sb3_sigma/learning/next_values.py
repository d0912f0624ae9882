"""The successor's values of the episodes in the replay memory, kept between target copies.

Learner (i, t) bootstraps from ``max_a' Qhat_{i,t+1}(x_{t+1}, a')`` (the TD target of the
thesis's Alg. 3), where ``Qhat_{i,t+1}`` is the successor's target network. That network changes
only when it is copied (every ``target_update_interval`` iterations in the thesis), and a stored
episode's next input never changes, so each episode's value is the same every time a minibatch
draws it until the next copy or until its slot is overwritten. :class:`NextValues` keeps the
values it has computed, per seed and slot, with the write of the slot they came from
(:attr:`EpisodeMemory.stamps`) and the state of the target network they came from; a draw
computes only the values it has not got.

A value is computed by the same kernel on the same input whether it is kept or not, and each
row's value depends on that row alone, so the targets are bit for bit those computed afresh.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch as th

from .replay import EpisodeMemory


class NextValues:
    """Kept successor values ``[K, capacity]`` of one learner's memory.

    :param memory: the run's episode memory.
    """

    def __init__(self, memory: EpisodeMemory) -> None:
        self.memory = memory
        shape = (memory.n_seeds, memory.capacity)
        self.values = np.zeros(shape, dtype=np.float32)
        self.stamps = np.full(shape, -2, dtype=np.int64)  # -2: none (an unwritten slot is -1)
        self.key: tuple | None = None
        self.computed = 0  # values computed, for the benchmark's account
        self.drawn = 0

    def arrays(self, network: Sequence[th.Tensor], updates: int) -> tuple[np.ndarray, np.ndarray]:
        """The kept values and their stamps, ``[K * capacity]`` each, indexed by ring slot, as
        :func:`~sb3_sigma.learning.compiled_steps.successor_values` reads and fills them.

        :param network: the successor target network's parameters, and ``updates`` the count
            of its target updates: when a parameter has been replaced or written, or the count
            has moved, since the last call, every kept value is dropped (SB3's
            ``polyak_update`` writes through ``.data``, which no version counter sees).
        """
        key = (updates, *((id(p), p.data_ptr(), p._version) for p in network))
        if key != self.key:
            self.stamps.fill(-2)
            self.key = key
        return self.values.reshape(-1), self.stamps.reshape(-1)

    def count(self, drawn: int, computed: int) -> None:
        """Account for a lookup of ``drawn`` values that computed ``computed`` of them."""
        self.drawn += drawn
        self.computed += computed
