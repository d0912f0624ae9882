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

from collections.abc import Callable, Sequence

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

    def lookup(
        self,
        slots: np.ndarray,
        network: Sequence[th.Tensor],
        updates: int,
        compute: Callable[[np.ndarray], np.ndarray],
    ) -> np.ndarray:
        """The values of ``slots`` (``[K, B]``), ``float32 [K, B]``.

        :param network: the successor target network's parameters, and ``updates`` the count
            of its target updates: when a parameter has been replaced or written, or the count
            has moved, since the last lookup, every kept value is dropped (SB3's
            ``polyak_update`` writes through ``.data``, which no version counter sees).
        :param compute: the values of a ``[K, B']`` array of slots, ``float32 [K, B']``; it is
            called at most once, with each seed's missing slots first (the rest of a row is
            padding: other slots of that seed's draw).
        """
        key = (updates, *((id(p), p.data_ptr(), p._version) for p in network))
        if key != self.key:
            self.stamps.fill(-2)
            self.key = key
        memory = self.memory
        ring = memory.ring_slots(slots)
        written = memory.stamps[slots]
        stamps, values = self.stamps.reshape(-1), self.values.reshape(-1)
        missing = stamps[ring].reshape(slots.shape) != written
        self.drawn += slots.size
        if missing.any():
            width = int(missing.sum(axis=1).max())
            order = np.argsort(~missing, axis=1, kind="stable")[:, :width]
            wanted = np.take_along_axis(slots, order, axis=1)
            at = memory.ring_slots(wanted)
            values[at] = compute(wanted).reshape(-1)
            stamps[at] = memory.stamps[wanted].reshape(-1)
            self.computed += wanted.size
        return values[ring].reshape(slots.shape)
