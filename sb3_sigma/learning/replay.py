"""Replay memories: one shared ring of episodes, and a per-learner SB3 buffer that reads from it.

SB3's ``ReplayBuffer`` keeps ``obs`` and ``next_obs`` in one space, but the next input of learner
(i, t) is the input of learner (i, t+1), which has another size. And every learner stores exactly
one transition per iteration, so the FIFO memories of all 2h learners of a run are projections of
the same ring of episodes. Hence the design:

- :class:`EpisodeMemory` stores each episode once: every agent's history index and action per
  step, the rewards, and the shared context of each step (sigma_t and the step's decision rules),
  which is the same for all agents and so is never copied per learner, and which a
  :class:`ContextColumn` keeps once per distinct value, sparsely where it is sparse;
- :class:`LearnerReplayBuffer` is the SB3 buffer of learner (i, t): it samples its own minibatch
  of episodes and builds ``observations`` with the input layout of (i, t) and
  ``next_observations`` with that of (i, t+1), each in its own space
  (:meth:`EpisodeMemory.inputs`).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch as th
from gymnasium import spaces
from numba import njit
from stable_baselines3.common.buffers import BaseBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from ..core.draws import bit_generator_interfaces, fill_integers_below
from ..core.inputs import InputLayout

#: :meth:`ContextColumn.put_rows` keeps the previous call's rows up to this size (bytes) to find
#: the repeated ones without hashing (a 50-seed sigma_2 of Dec-Tiger: 0.5 MB).
LAST_ROWS_BYTES = 16 * 2**20


@dataclass(frozen=True)
class SparseInputs:
    """A minibatch's inputs ``[K, B, n_features]`` held as each seed's touched columns.

    Seed k's minibatch is non-zero only in its columns ``columns[k, valid[k]]`` (distinct,
    ascending); ``values[k, m, b]`` is the input of row b in column ``columns[k, m]``, feature-major
    as :class:`~sb3_sigma.learning.seed_batch.BatchedLinear` takes it. Seeds touch different
    numbers of columns, so each row of ``columns`` is padded to the longest with columns that seed
    does not touch (``valid`` false, values zero).

    The rows of a minibatch share few distinct contexts (sigma_t and the earlier agents' rules),
    so the context columns are held once per distinct context: ``shared``, whose ``values`` are
    ``[K, M', D]`` for the D distinct contexts of the seed with most, and ``pick[k, b]``, which
    of them row b has. The first layer then multiplies each context once, not once per row (as
    planning does, :meth:`NextStepDQN.history_q_values`).

    :param columns: ``int64 [K, M]``.
    :param values: ``float32 [K, M, B]``.
    :param valid: ``bool [K, M]``.
    :param n_features: the dense input size.
    :param shared: the distinct contexts (``None``: the inputs have no context part).
    :param pick: ``int64 [K, B]``, each row's distinct context (with ``shared``).
    """

    columns: th.Tensor
    values: th.Tensor
    valid: th.Tensor
    n_features: int
    shared: SparseInputs | None = None
    pick: th.Tensor | None = None

    @property
    def all_columns(self) -> th.Tensor:
        """The columns of the rows' own part, then those of the shared part, ``int64 [K, M +
        M']`` (distinct per seed)."""
        if self.shared is None:
            return self.columns
        return th.cat([self.columns, self.shared.columns], dim=1)

    @property
    def all_valid(self) -> th.Tensor:
        """``valid`` of :attr:`all_columns`."""
        if self.shared is None:
            return self.valid
        return th.cat([self.valid, self.shared.valid], dim=1)

    def dense(self) -> th.Tensor:
        """The dense inputs, ``float32 [K, B, n_features]``."""
        K, M, B = self.values.shape
        out = th.zeros(K, self.n_features, B, dtype=self.values.dtype)
        out.scatter_(1, self.columns.unsqueeze(2).expand(K, M, B), self.values)
        out = out.transpose(1, 2)
        if self.shared is not None:
            contexts = self.shared.dense()  # [K, D, n]
            out = out + contexts.gather(1, self.pick.unsqueeze(2).expand(-1, -1, self.n_features))
        return out.contiguous()


class ContextColumn:
    """One step's context (sigma_t, or the step's rules) for every slot of the episode ring.

    Each distinct row is stored once, however many slots hold it (under individual-action
    exploration consecutive episodes mostly share sigma), and sparsely when at most a quarter of
    it is non-zero (under deterministic rules only the histories the rules reach have mass: at
    Dec-Tiger h = 4, 128 of sigma_3's 93,312 entries). Dense rows live in one growing pool array,
    so that a minibatch of them is gathered in one indexing operation. Rows are float32.

    :param capacity: number of slots.
    :param size: length of a row.
    """

    def __init__(self, capacity: int, size: int) -> None:
        self.size = size
        self.slot_entry = np.full(capacity, -1, dtype=np.int64)
        self.slot_row = np.full(capacity, -1, dtype=np.int64)  # pool row of dense slots
        self.slot_record = np.full(capacity, -1, dtype=np.int64)  # record of sparse slots
        self.pool = np.zeros((0, size), dtype=np.float32)
        self.free_rows: list[int] = []
        self.dense_row: dict[int, int] = {}
        self._empty_arena()
        self.refcount: dict[int, int] = {}
        self.by_digest: dict[bytes, int] = {}
        self.digest_of: dict[int, bytes] = {}
        self.next_id = 0
        self._marks = np.zeros(0, dtype=np.int64)
        self._last_rows: tuple[np.ndarray, list[int]] | None = None  # see put_rows

    def _empty_arena(self) -> None:
        """No sparse rows: record r holds ``arena_columns`` and ``arena_values`` from
        ``record_start[r]``, ``record_length[r]`` of them."""
        self.sparse_record: dict[int, int] = {}
        self.record_start = np.zeros(0, dtype=np.int64)
        self.record_length = np.zeros(0, dtype=np.int64)
        self.free_records: list[int] = []
        self.arena_columns = np.zeros(0, dtype=np.int32)
        self.arena_values = np.zeros(0, dtype=np.float32)
        self.arena_end = self.arena_live = 0

    def put(self, slot: int, row: np.ndarray) -> None:
        """Store ``row`` in ``slot``, replacing (and releasing) what the slot held."""
        self.put_rows(np.array([slot]), np.asarray(row)[None])

    def put_rows(self, slots: np.ndarray, rows: np.ndarray) -> None:
        """Store ``rows[j]`` in ``slots[j]`` (distinct slots) for each j in turn, as :meth:`put`
        one after the other would: the same entries, in the same order.

        A row with the bytes of the same row of the previous call whose entry still lives is
        that entry (an entry never changes, and one entry holds each digest) without hashing:
        the seeds' contexts mostly repeat from one episode to the next. (The previous call's
        rows are kept up to :data:`LAST_ROWS_BYTES`.)"""
        rows = np.ascontiguousarray(rows, dtype=np.float32)
        slots = np.asarray(slots, dtype=np.int64)
        known = self._repeated_entries(rows)
        entries = []
        by_digest, refcount = self.by_digest, self.refcount
        for old, entry, row in zip(self.slot_entry[slots].tolist(), known, rows, strict=True):
            if entry not in refcount:  # not repeated (-1), or released since
                digest = hashlib.blake2b(row.view(np.uint8), digest_size=16).digest()
                entry = by_digest.get(digest)
                if entry is None:
                    entry = self._new_entry(row)
                    by_digest[digest], self.digest_of[entry] = entry, digest
            refcount[entry] += 1  # before releasing the old row, which may be this one
            if old >= 0:
                self._drop(old)
            entries.append(entry)
        self._last_rows = (rows.copy(), entries) if rows.nbytes <= LAST_ROWS_BYTES else None
        self.slot_entry[slots] = entries
        self.slot_row[slots] = [self.dense_row.get(entry, -1) for entry in entries]
        self.slot_record[slots] = [self.sparse_record.get(entry, -1) for entry in entries]

    def _repeated_entries(self, rows: np.ndarray) -> list[int]:
        """Per row, the entry of the previous :meth:`put_rows`'s same row where their bytes are
        equal, else -1."""
        last = self._last_rows
        if last is None or last[0].shape != rows.shape:
            return [-1] * len(rows)
        same = (rows.view(np.uint32) == last[0].view(np.uint32)).all(axis=1)
        return np.where(same, last[1], -1).tolist()

    def _new_entry(self, row: np.ndarray) -> int:
        entry, self.next_id = self.next_id, self.next_id + 1
        nonzero = np.flatnonzero(row)
        if 4 * len(nonzero) <= self.size:
            self.sparse_record[entry] = self._new_record(nonzero, row[nonzero])
        else:
            if not self.free_rows:
                grown = max(16, 2 * len(self.pool))
                self.free_rows = list(range(grown - 1, len(self.pool) - 1, -1))
                self.pool = np.concatenate(
                    [self.pool, np.zeros((grown - len(self.pool), self.size), np.float32)]
                )
            self.dense_row[entry] = self.free_rows.pop()
            self.pool[self.dense_row[entry]] = row
        self.refcount[entry] = 0
        return entry

    def _new_record(self, columns: np.ndarray, values: np.ndarray) -> int:
        """A record of the arena holding a sparse row's ``columns`` and ``values``."""
        if not self.free_records:
            grown = max(16, 2 * len(self.record_start))
            self.free_records = list(range(grown - 1, len(self.record_start) - 1, -1))
            self.record_start = np.resize(self.record_start, grown)
            self.record_length = np.resize(self.record_length, grown)
        n = len(columns)
        if self.arena_end + n > len(self.arena_values):
            self._compact(n)
        record, start = self.free_records.pop(), self.arena_end
        self.arena_columns[start : start + n] = columns
        self.arena_values[start : start + n] = values
        self.record_start[record], self.record_length[record] = start, n
        self.arena_end += n
        self.arena_live += n
        return record

    def _compact(self, extra: int) -> None:
        """Move the live records to the front of the arena, with room for ``extra`` more
        entries (growing it when less than half of it would be free)."""
        records = np.fromiter(self.sparse_record.values(), dtype=np.int64)
        lengths = self.record_length[records]
        starts = np.zeros(len(records), dtype=np.int64)
        np.cumsum(lengths[:-1], out=starts[1:])
        take = _ranges(self.record_start[records], lengths)
        size = len(self.arena_values)
        if 2 * (self.arena_live + extra) > size:
            size = max(1024, 2 * (self.arena_live + extra))
        columns, values = np.zeros(size, np.int32), np.zeros(size, np.float32)
        columns[: len(take)], values[: len(take)] = (
            self.arena_columns[take],
            self.arena_values[take],
        )
        self.arena_columns, self.arena_values = columns, values
        self.record_start[records] = starts
        self.arena_end = len(take)

    def release(self, slot: int) -> None:
        entry = int(self.slot_entry[slot])
        if entry < 0:
            return
        self.slot_entry[slot] = self.slot_row[slot] = self.slot_record[slot] = -1
        self._drop(entry)

    def _drop(self, entry: int) -> None:
        """One slot fewer holds ``entry``; the last one gone frees its row."""
        self.refcount[entry] -= 1
        if self.refcount[entry] == 0:
            del self.refcount[entry], self.by_digest[self.digest_of.pop(entry)]
            if entry in self.dense_row:
                self.free_rows.append(self.dense_row.pop(entry))
            else:
                record = self.sparse_record.pop(entry)
                self.free_records.append(record)
                self.arena_live -= int(self.record_length[record])

    def gather(self, slots: np.ndarray) -> np.ndarray:
        """Dense rows of ``slots``, ``float32 [len(slots), size]``."""
        out = np.zeros((len(slots), self.size), dtype=np.float32)
        self.gather_into(slots, out)
        return out

    def gather_into(self, slots: np.ndarray, out: np.ndarray) -> None:
        """Write the first ``out.shape[1]`` columns of the rows of ``slots`` into ``out``, which
        must be zero where a sparse row has no entry."""
        width = out.shape[1]
        pool_rows = self.slot_row[slots]
        dense = pool_rows >= 0
        if dense.any():
            out[dense] = self.pool[pool_rows[dense], :width]
        rows = np.flatnonzero(~dense)
        if len(rows):  # one scatter for all sparse rows of the batch
            at, index, values = self._sparse_entries(slots, rows, width)
            out[at, index] = values

    def nonzeros(self, slots: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The non-zero entries among the first ``width`` columns of the rows of ``slots``, as
        ``(row, column, value)`` arrays (row: position in ``slots``), read from the sparse
        entries directly (only dense rows are scanned)."""
        pool_rows = self.slot_row[slots]
        dense = np.flatnonzero(pool_rows >= 0)
        rows = np.flatnonzero(pool_rows < 0)
        parts = [(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))]
        if len(rows):
            parts.append(self._sparse_entries(slots, rows, width))
        if len(dense):
            block = self.pool[pool_rows[dense], :width]
            at, index = np.nonzero(block)
            parts.append((dense[at], index, block[at, index]))
        return tuple(np.concatenate(arrays) for arrays in zip(*parts, strict=True))

    def csr(
        self, slots: np.ndarray, width: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The distinct rows of ``slots`` within their first ``width`` columns, each once, in
        compressed sparse rows: ``(pick, pointers, columns, values)``, where ``pick[j]`` is the
        distinct row of ``slots[j]`` and distinct row u holds ``values[pointers[u]:pointers[u +
        1]]`` in the ascending ``columns`` of the same range (zeros left out)."""
        return _csr(self.arrays(), np.asarray(slots, dtype=np.int64), width, 0)

    def arrays(self) -> tuple[np.ndarray, ...]:
        """What the compiled readers (:meth:`csr`, :meth:`EpisodeMemory.row_inputs`) read of the
        column: each slot's entry, arena record and pool row, the records' starts and lengths,
        the arena's columns and values, the pool, and a scratch array of ``-1`` with a place
        for each record, each pool row and a slot never written (which the readers leave as
        they found it)."""
        size = len(self.record_start) + len(self.pool) + 1
        if len(self._marks) != size:
            self._marks = np.full(size, -1, dtype=np.int64)
        return (
            self.slot_entry, self.slot_record, self.slot_row, self.record_start,
            self.record_length, self.arena_columns, self.arena_values, self.pool, self._marks,
        )  # fmt: skip

    def _sparse_entries(
        self, slots: np.ndarray, rows: np.ndarray, width: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(row, column, value)`` of the sparse rows ``rows`` of ``slots`` within the first
        ``width`` columns, read from the arena."""
        records = self.slot_record[slots[rows]]
        lengths = self.record_length[records]
        take = _ranges(self.record_start[records], lengths)
        at = np.repeat(rows, lengths)
        index, values = self.arena_columns[take], self.arena_values[take]
        keep = index < width
        if not keep.all():
            at, index, values = at[keep], index[keep], values[keep]
        return at, index, values

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored rows (the pool counts whole, with its free rows; the sparse
        rows by their entries, a value and an int32 column each)."""
        return self.pool.nbytes + 8 * self.arena_live

    def state_dict(self) -> dict:
        self._compact(0)  # no dead entries in a checkpoint
        state = {key: getattr(self, key) for key in self._STATE}
        state["arena_columns"] = self.arena_columns[: self.arena_end].copy()
        state["arena_values"] = self.arena_values[: self.arena_end].copy()
        return state

    def load_state_dict(self, state: dict) -> None:
        if "sparse" in state:  # a checkpoint that kept each sparse row as its own arrays
            state = dict(state)
            self._empty_arena()
            for entry, (values, columns) in state.pop("sparse").items():
                self.sparse_record[entry] = self._new_record(columns, values)
            records = [self.sparse_record.get(int(e), -1) for e in state["slot_entry"]]
            state["slot_record"] = np.asarray(records, dtype=np.int64)
            state.update({key: getattr(self, key) for key in self._STATE if key not in state})
        for key in self._STATE:
            setattr(self, key, state[key])
        self._last_rows = None  # its entries were another state's
        self.arena_columns = self.arena_columns.copy()  # room to grow in place
        self.arena_values = self.arena_values.copy()

    _STATE = (
        "slot_entry", "slot_row", "slot_record", "pool", "free_rows", "dense_row",
        "sparse_record", "record_start", "record_length", "free_records", "arena_columns",
        "arena_values", "arena_end", "arena_live", "refcount", "by_digest", "digest_of",
        "next_id",
    )  # fmt: skip


class EpisodeMemory:
    """A FIFO ring of the last ``capacity`` training episodes of each of K seeds.

    The seeds run in lockstep (one episode each per iteration), so they share the ring's
    position; their episodes never mix. Each seed's episodes are the window of its ring that
    starts at ``starts[k]`` and holds ``sizes[k]`` episodes: the same for every seed, unless a
    seed forgot its own (:meth:`clear` of some seeds, when their forcing phases end); its j-th
    episode is in slot ``(starts[k] + j) % capacity``, which is all a minibatch draw sees, so a
    seed draws the same episodes wherever its window starts. Contexts of all seeds share one
    :class:`ContextColumn` per step (slot ``k * capacity + position``), so a value several seeds
    hold (sigma_0 is b0 for all) is stored once, and a minibatch of all seeds is gathered in one
    operation.

    :param capacity: episodes kept per seed (the thesis's memory size, 20,000).
    :param n_agents: number of agents.
    :param horizon: steps per episode.
    :param sigma_sizes: length of the flattened sigma_t per step, or ``None`` to store no sigma.
    :param rule_sizes: length of the flattened decision rules stored per step (the rules of agents
        0..n-2, which later agents see), or ``None`` to store none.
    :param n_seeds: K, the seeds trained together.
    """

    def __init__(
        self,
        capacity: int,
        n_agents: int,
        horizon: int,
        sigma_sizes: Sequence[int] | None = None,
        rule_sizes: Sequence[int] | None = None,
        n_seeds: int = 1,
    ) -> None:
        self.capacity, self.horizon, self.n_seeds = capacity, horizon, n_seeds
        shape = (n_seeds, capacity, n_agents, horizon)
        self.histories = np.zeros(shape, dtype=np.int64)
        self.actions = np.zeros(shape, dtype=np.int64)
        self.rewards = np.zeros(shape, dtype=np.float32)
        self.sigmas = self._columns(sigma_sizes)
        self.rules = self._columns(rule_sizes)
        self.pos = 0
        self.starts = np.zeros(n_seeds, dtype=np.int64)
        self.sizes = np.zeros(n_seeds, dtype=np.int64)
        # when each slot was last written (a count of writes, distinct for every write), so a
        # value computed from a slot's episode can tell whether the episode is still there
        self.stamps = np.full(capacity, -1, dtype=np.int64)
        self.writes = 0

    @property
    def size(self) -> int:
        """Episodes held by every seed (the fewest any seed holds)."""
        return int(self.sizes.min())

    def _columns(self, sizes: Sequence[int] | None) -> list[ContextColumn] | None:
        if sizes is None:
            return None
        return [ContextColumn(self.n_seeds * self.capacity, k) for k in sizes]

    def add(
        self,
        histories: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        sigmas: Sequence[np.ndarray] | None = None,
        rules: Sequence[np.ndarray] | None = None,
    ) -> None:
        """Store one episode of every seed, overwriting the oldest once full.

        :param histories: AOH index of each agent at each step, ``[K, n_agents, horizon]``.
        :param actions: action of each agent at each step, ``[K, n_agents, horizon]``.
        :param rewards: each agent's reward of each step, ``[K, n_agents, horizon]``.
        :param sigmas: per step, the flattened sigma_t of every seed, ``[K, size]`` (when the
            memory stores sigma).
        :param rules: per step, the flattened rules of agents 0..n-2 of every seed, ``[K, size]``
            (when the memory stores rules).
        """
        slot = self.pos
        self.histories[:, slot] = histories
        self.actions[:, slot] = actions
        self.rewards[:, slot] = rewards
        for columns, rows in ((self.sigmas, sigmas), (self.rules, rules)):
            if columns is not None:
                ring = np.arange(self.n_seeds) * self.capacity + slot
                for column, step_rows in zip(columns, rows, strict=True):
                    column.put_rows(ring, step_rows)
        self.stamps[slot], self.writes = self.writes, self.writes + 1
        self.pos = (slot + 1) % self.capacity
        np.minimum(self.sizes + 1, self.capacity, out=self.sizes)

    def clear(self, seeds: Sequence[int] | None = None) -> None:
        """Forget every episode of ``seeds`` (default: all; used when a forcing phase ends):
        their windows start empty at the next slot written."""
        seeds = range(self.n_seeds) if seeds is None else seeds
        for columns in (self.sigmas, self.rules):
            for column in columns or ():
                for k in seeds:
                    for slot in range(k * self.capacity, (k + 1) * self.capacity):
                        column.release(slot)
        for k in seeds:
            self.starts[k], self.sizes[k] = self.pos, 0

    def window_slots(self, draws: np.ndarray) -> np.ndarray:
        """The ring slots ``[K, B]`` of each seed's ``draws`` (``[K, B]``, positions in its
        window, ``0 <= draw < sizes[k]``)."""
        return (self.starts[:, None] + draws) % self.capacity

    def ring_slots(self, slots: np.ndarray) -> np.ndarray:
        """Flat indices into the seeds' rings (``k * capacity + slot``) of ``[K, B]`` slots."""
        return (np.arange(len(slots))[:, None] * self.capacity + slots).ravel()

    def inputs(self, layout: InputLayout, slots: np.ndarray) -> np.ndarray:
        """The inputs of learner (layout.agent, layout.t) for the episodes in ``slots``
        (``[K, B]``, one row of slots per seed), float32 ``[K, B, input_size]``, every part
        gathered straight into place."""
        K, B = slots.shape
        ring = self.ring_slots(slots)
        flat = np.zeros((K * B, layout.input_size), dtype=np.float32)
        histories = _flat(self.histories)[ring, layout.agent, layout.t]
        flat[:, : layout.history_width] = layout.history_table[histories]
        if layout.sigma_size:
            self.sigmas[layout.t].gather_into(ring, flat[:, layout.sigma_columns])
        if layout.rule_size:
            self.rules[layout.t].gather_into(ring, flat[:, layout.rule_columns])
        return flat.reshape(K, B, layout.input_size)

    def row_inputs(self, layout: InputLayout, slots: np.ndarray) -> tuple[np.ndarray, ...]:
        """The inputs of :meth:`inputs` as the compiled engine reads them
        (:mod:`~sb3_sigma.learning.engine`), without forming any ``[K, B, ...]`` block: each
        row's history index ``[K, B]`` with the history table in compressed sparse rows, then
        for each context part (sigma_t, then the earlier agents' rules) each row's distinct
        context ``[K, B]`` (``-1``: the layout has no such part) and the distinct contexts in
        compressed sparse rows, their columns those of the input.

        :param layout: the input layout of (agent, t).
        :param slots: ``[K, B]``, one row of slots per seed.
        """
        return _row_inputs(
            np.asarray(slots, dtype=np.int64), self.capacity, _flat(self.histories),
            *self.reader(layout),
        )  # fmt: skip

    def reader(self, layout: InputLayout) -> tuple:
        """What the compiled readers read for ``layout``: ``(agent, t, history table in
        compressed sparse rows, sigma part, rules part)``, each part ``(column arrays, width,
        first input column)`` (width 0: the layout has no such part)."""
        parts = []
        for columns, part, size in (
            (self.sigmas, layout.sigma_columns, layout.sigma_size),
            (self.rules, layout.rule_columns, layout.rule_size),
        ):
            column = columns[layout.t] if size else _NO_COLUMN
            parts.append((column.arrays(), size, part.start if size else 0))
        return (layout.agent, layout.t, _history_csr(layout.history_table), *parts)

    def arrays(self) -> tuple:
        """The episodes as the compiled readers read them: ``(capacity, pos, starts, sizes,
        histories, actions, rewards, stamps)``, the per-step arrays indexed by ring slot
        (``k * capacity + slot``, :meth:`ring_slots`)."""
        return (
            self.capacity, self.pos, self.starts, self.sizes, _flat(self.histories),
            _flat(self.actions), _flat(self.rewards), self.stamps,
        )  # fmt: skip

    def sparse_inputs(
        self, layout: InputLayout, slots: np.ndarray, max_fraction: float = 1.0
    ) -> SparseInputs | None:
        """The inputs of :meth:`inputs` as each seed's non-zero columns (:class:`SparseInputs`),
        built from the stored sparse rows without forming the dense ``[K, B, input_size]``: the
        history columns per row, the context (sigma_t, the earlier agents' rules) once per
        distinct context of each seed.

        :param layout: the input layout of (agent, t).
        :param slots: ``[K, B]``, one row of slots per seed.
        :param max_fraction: ``None`` is returned instead when the sparse form would hold more
            than this fraction of the dense one's values (at 1.0, never).
        """
        K, B = slots.shape
        n = layout.input_size
        ring = self.ring_slots(slots)
        histories = _flat(self.histories)[ring, layout.agent, layout.t]
        table = layout.history_table[histories]
        at, index = np.nonzero(table)
        own = np.zeros(n, dtype=bool)
        own[: layout.history_width] = True
        inputs = _compact(at, index, table[at, index], K, B, own)
        contexts = [  # (column, first input column, width, is sigma)
            (columns[layout.t], part.start, size, columns is self.sigmas)
            for columns, part, size in (
                (self.sigmas, layout.sigma_columns, layout.sigma_size),
                (self.rules, layout.rule_columns, layout.rule_size),
            )
            if size
        ]
        if not contexts:
            return _within(inputs, max_fraction, n)
        # Each seed's distinct contexts: its distinct (stored sigma, stored rules) pairs
        code = np.repeat(np.arange(K), B)
        for column, *_ in contexts:
            stored, entry = np.unique(column.slot_entry[ring], return_inverse=True)
            code = code * len(stored) + entry.reshape(-1)
        distinct, first, inverse = np.unique(code, return_index=True, return_inverse=True)
        seed_of = first // B
        counts, rank = _per_seed(seed_of, K)
        n_distinct = int(counts.max())
        parts, representatives = [], ring[first]
        for column, start, size, is_sigma in contexts:
            stored_dense = column.slot_row[representatives] >= 0
            if is_sigma and 2 * stored_dense.sum() > len(representatives):
                # sigma under stochastic rules: every column, copied whole
                parts.append(_whole(column, representatives, start, size, seed_of, rank, K, n))
            else:  # sparse sigma, and the rules (a few hundred columns): the touched columns
                at, index, values = column.nonzeros(representatives, size)
                allowed = np.zeros(n, dtype=bool)
                allowed[start : start + size] = True
                row = seed_of[at] * n_distinct + rank[at]
                parts.append(_compact(row, index + start, values, K, n_distinct, allowed))
        shared = SparseInputs(
            *(th.cat([getattr(part, name) for part in parts], dim=1)
              for name in ("columns", "values", "valid")),
            n,
        )  # fmt: skip
        pick = th.from_numpy(rank[inverse.reshape(-1)].reshape(K, B))
        return _within(
            SparseInputs(inputs.columns, inputs.values, inputs.valid, n, shared, pick),
            max_fraction, n,
        )  # fmt: skip

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored episodes and contexts."""
        columns = [*(self.sigmas or ()), *(self.rules or ())]
        arrays = self.histories.nbytes + self.actions.nbytes + self.rewards.nbytes
        return arrays + sum(c.nbytes + c.slot_entry.nbytes for c in columns)

    def state_dict(self) -> dict:
        state = {
            "pos": self.pos,
            "starts": self.starts,
            "sizes": self.sizes,
            "histories": self.histories,
            "actions": self.actions,
            "rewards": self.rewards,
        }
        for name in ("sigmas", "rules"):
            columns = getattr(self, name)
            if columns is not None:
                state[name] = [column.state_dict() for column in columns]
        return state

    def load_state_dict(self, state: dict) -> None:
        self.pos = int(state["pos"])
        if "sizes" in state:
            self.starts[...], self.sizes[...] = state["starts"], state["sizes"]
        else:  # a checkpoint written before seeds had their own windows
            self.starts[...], self.sizes[...] = 0, int(state["size"])
        self.histories[...] = state["histories"]
        self.actions[...] = state["actions"]
        rewards = state["rewards"]
        if rewards.ndim == 3:  # a checkpoint written when every agent stored the one reward
            rewards = rewards[:, :, None, :]
        self.rewards[...] = rewards
        for name in ("sigmas", "rules"):
            for column, saved in zip(getattr(self, name) or (), state.get(name, ()), strict=True):
                column.load_state_dict(saved)
        # every slot holds a new episode now
        self.stamps[...] = self.writes + np.arange(self.capacity)
        self.writes += self.capacity


class LearnerReplayBuffer(BaseBuffer):
    """The replay memory of learner (agent, t): SB3's buffer interface onto an
    :class:`EpisodeMemory`.

    SB3 builds it with the usual buffer arguments plus ``replay_buffer_kwargs`` (the memory and
    the input layouts). Transitions are written once per episode through the episode memory, so
    :meth:`add` is not used. A learner loaded from a zip for evaluation has no memory.

    :param memory: the run's episode memory (``None``: a learner loaded for evaluation only).
    :param layout: the input layout of (agent, t).
    :param next_layout: the input layout of (agent, t+1), ``None`` at the last step.
    :param seeds: seeds this learner's minibatch sampling, one per seed of the memory (each
        seed's minibatches come from its own generator).
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        memory: EpisodeMemory | None = None,
        layout: InputLayout | None = None,
        next_layout: InputLayout | None = None,
        seeds: Sequence[int] = (),
    ) -> None:
        capacity = buffer_size if memory is None else memory.capacity
        super().__init__(capacity, observation_space, action_space, device, n_envs=n_envs)
        self.memory, self.layout, self.next_layout = memory, layout, next_layout
        self.rngs = [np.random.default_rng(seed) for seed in seeds]

    def size(self) -> int:
        return 0 if self.memory is None else self.memory.size

    def add(self, *args, **kwargs) -> None:
        raise NotImplementedError("transitions are written once per episode via EpisodeMemory.add")

    def sample(
        self, batch_size: int, env=None, learning: np.ndarray | None = None
    ) -> ReplayBufferSamples:
        """A minibatch of every seed, ``[K, batch_size, ...]``.

        :param learning: ``bool [K]``, the seeds that learn from it (default: all). Any other
            seed draws nothing: its rows are all its latest episode, to be thrown away.
        """
        return self._get_samples(self._draw(batch_size, learning))

    def sample_sparse(
        self,
        batch_size: int,
        max_fraction: float = 1.0,
        observations: bool = True,
        next_observations: bool = True,
        learning: np.ndarray | None = None,
    ) -> ReplayBufferSamples:
        """The minibatch :meth:`sample` would give (the same draws), with ``observations`` and
        ``next_observations`` (those asked for) as :class:`SparseInputs` where they hold at
        most ``max_fraction`` of the dense values (at 1.0, always), and as the dense
        ``[K, B, n]`` tensor otherwise (always dense at the last step, where there is no next
        input)."""
        slots = self._draw(batch_size, learning)
        memory, layout = self.memory, self.layout
        obs = memory.sparse_inputs(layout, slots, max_fraction) if observations else None
        if obs is None:
            obs = self.to_torch(memory.inputs(layout, slots))
        next_obs = None
        if self.next_layout is not None and next_observations:
            next_obs = memory.sparse_inputs(self.next_layout, slots, max_fraction)
            if next_obs is None:
                next_obs = self.to_torch(memory.inputs(self.next_layout, slots))
        return self._get_samples(slots, obs, next_obs)

    def _draw(self, batch_size: int, learning: np.ndarray | None = None) -> np.ndarray:
        """Each seed's slots ``[K, B]``: uniform over its window, drawn from its own generator
        (a seed not ``learning`` draws nothing and gets its latest episode's slot;
        :func:`draw_slots`)."""
        memory = self.memory
        learning = np.ones(memory.n_seeds, dtype=bool) if learning is None else learning
        self.check_drawable(learning)
        slots = np.empty((memory.n_seeds, batch_size), dtype=np.int64)
        draw_slots(*self.bit_generators(), np.asarray(learning, dtype=np.bool_), memory.arrays(),
                   slots)  # fmt: skip
        return slots

    def check_drawable(self, learning: np.ndarray) -> None:
        """:raises ValueError: a seed of ``learning`` (``bool [K]``) has no episode to draw."""
        if self.memory.sizes[learning].min(initial=1) < 1:
            raise ValueError("a seed that learns has no episode in its replay memory yet")

    def bit_generators(self) -> tuple:
        """The samplers' bit generators as compiled code calls them
        (:func:`~sb3_sigma.core.draws.bit_generator_interfaces`): ``(next_uint32, state
        addresses [K])``."""
        interfaces = bit_generator_interfaces(self.rngs)
        if interfaces is None:
            raise ValueError("the samplers' generators are not all of one kind")
        return interfaces[0], interfaces[2]

    def actions_and_rewards(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Learner (i, t)'s stored actions and rewards in ``slots`` (``[K, B]``), each
        ``[K, B]``."""
        memory, i, t = self.memory, self.layout.agent, self.layout.t
        ring = memory.ring_slots(slots)
        actions = _flat(memory.actions)[ring, i, t].reshape(slots.shape)
        return actions, _flat(memory.rewards)[ring, i, t].reshape(slots.shape)

    def to_torch(self, array: np.ndarray, copy: bool = True) -> th.Tensor:
        """Never copies: every array of a sample is built fresh for that sample."""
        return super().to_torch(array, copy=False)

    def _get_samples(
        self, batch_inds: np.ndarray, obs=None, next_obs=None, env=None
    ) -> ReplayBufferSamples:
        """The samples of ``batch_inds`` (``[K, B]`` slots), ``[K, B, ...]`` (``obs`` and
        ``next_obs``, when given, are the inputs already built)."""
        memory, layout = self.memory, self.layout
        shape = (*batch_inds.shape, 1)
        actions, rewards = self.actions_and_rewards(batch_inds)
        if obs is None:
            obs = self.to_torch(memory.inputs(layout, batch_inds))
        if self.next_layout is None:
            next_obs = self.to_torch(np.zeros(shape, dtype=np.float32))
            dones = np.ones(shape, dtype=np.float32)
        else:
            if next_obs is None:
                next_obs = self.to_torch(memory.inputs(self.next_layout, batch_inds))
            dones = np.zeros(shape, dtype=np.float32)
        return ReplayBufferSamples(
            observations=obs,
            actions=self.to_torch(actions.reshape(shape)),
            next_observations=next_obs,
            dones=self.to_torch(dones),
            rewards=self.to_torch(rewards.reshape(shape)),
            discounts=None,
        )

    def state_dict(self) -> dict:
        """The samplers' states (the episodes are the memory's)."""
        return {"rngs": [rng.bit_generator.state for rng in self.rngs]}

    def load_state_dict(self, state: dict) -> None:
        for rng, saved in zip(self.rngs, state["rngs"], strict=True):
            rng.bit_generator.state = saved


def _compact(
    at: np.ndarray, index: np.ndarray, values: np.ndarray, K: int, rows: int, allowed: np.ndarray
) -> SparseInputs:
    """The entries ``(row, column, value)`` of ``K x rows`` rows (row ``k * rows + r`` is row r
    of seed k) as :class:`SparseInputs`: each seed's touched columns first, in order, then its
    first untouched columns among ``allowed`` (``bool [n]``) as padding."""
    pool = np.flatnonzero(allowed)
    n_pool = len(pool)
    local = np.cumsum(allowed) - 1  # column -> position among the allowed columns
    seed = at // rows
    key = seed * n_pool + local[index]  # flat indices into [K, n_pool]
    touched = np.zeros(K * n_pool, dtype=bool)
    touched[key] = True
    keys = np.flatnonzero(touched)  # seed-major, ascending
    owner = keys // n_pool
    counts, rank = _per_seed(owner, K)
    width = max(int(counts.max()), min(n_pool, 1))  # no columns only where none is allowed
    column_of = np.empty((K, width), dtype=np.int64)
    column_of[owner, rank] = pool[keys - owner * n_pool]
    short = np.flatnonzero(counts < width)
    if len(short):  # padding: among a seed's first `width` columns, enough are untouched
        free = ~touched.reshape(K, n_pool)[short, :width]
        order = np.cumsum(free, axis=1) - 1
        ks, cs = np.nonzero(free & (order < (width - counts[short])[:, None]))
        column_of[short[ks], counts[short[ks]] + order[ks, cs]] = pool[cs]
    position = np.empty(K * n_pool, dtype=np.int64)
    position[keys] = rank
    compact = np.zeros(K * width * rows, dtype=np.float32)
    compact[(seed * width + position[key]) * rows + (at - seed * rows)] = values
    valid = np.arange(width) < counts[:, None]
    return SparseInputs(
        th.from_numpy(column_of), th.from_numpy(compact.reshape(K, width, rows)),
        th.from_numpy(valid), len(allowed),
    )  # fmt: skip


def _whole(
    column: ContextColumn,
    slots: np.ndarray,
    start: int,
    size: int,
    seed_of: np.ndarray,
    rank: np.ndarray,
    K: int,
    n: int,
) -> SparseInputs:
    """The context rows of ``slots`` (seed ``seed_of[j]``'s distinct context ``rank[j]``) over
    all ``size`` columns of their part, which starts at input column ``start``: rows stored
    dense (stochastic rules) are copied whole, every column marked valid."""
    n_distinct = int(rank.max()) + 1
    block = np.zeros((len(slots), size), dtype=np.float32)
    column.gather_into(slots, block)
    values = np.zeros((K, n_distinct, size), dtype=np.float32)
    values[seed_of, rank] = block
    columns = np.broadcast_to(np.arange(start, start + size), (K, size)).copy()
    return SparseInputs(
        th.from_numpy(columns), th.from_numpy(values.transpose(0, 2, 1).copy()),
        th.ones((K, size), dtype=th.bool), n,
    )  # fmt: skip


@njit(cache=True)
def draw_slots(next_uint32, states, learning, memory, out):
    """Each seed's minibatch slots ``out [K, B]``: uniform over its window of the memory, drawn
    from its own generator (numpy's ``integers(0, size, B)``); a seed not ``learning`` draws
    nothing and gets its latest episode's slot.

    :param states: the bit generators' state addresses, one per seed (``uint64 [K]``).
    :param learning: ``bool [K]``.
    """
    capacity, pos, starts, sizes = memory[0], memory[1], memory[2], memory[3]
    K, B = out.shape
    latest = (pos - 1) % capacity
    for k in range(K):
        if learning[k]:
            fill_integers_below(next_uint32, states[k : k + 1], sizes[k : k + 1], out[k : k + 1])
            for b in range(B):
                out[k, b] = (starts[k] + out[k, b]) % capacity
        else:
            for b in range(B):
                out[k, b] = latest


@njit(cache=True)
def _csr(column, slots, width, offset):
    """:meth:`ContextColumn.csr` of ``slots`` (the column's :meth:`~ContextColumn.arrays`), the
    columns moved by ``offset``."""
    slot_entry, slot_record, slot_row, starts, lengths, arena_columns, arena_values, pool, marks = (
        column
    )
    # A live entry owns one arena record or one pool row: its mark, so that the distinct rows
    # are found in one pass; they are then ordered by entry, as the other readers order them.
    n, n_records, never = slots.shape[0], starts.shape[0], marks.shape[0] - 1
    local = np.empty(n, dtype=np.int64)
    seen_keys = np.empty(n, dtype=np.int64)
    seen_entries = np.empty(n, dtype=np.int64)
    seen_first = np.empty(n, dtype=np.int64)
    n_distinct = 0
    for i in range(n):
        s = slots[i]
        if slot_entry[s] < 0:
            key = never
        elif slot_record[s] >= 0:
            key = slot_record[s]
        else:
            key = n_records + slot_row[s]
        if marks[key] < 0:
            marks[key] = n_distinct
            seen_keys[n_distinct], seen_entries[n_distinct] = key, slot_entry[s]
            seen_first[n_distinct] = s
            n_distinct += 1
        local[i] = marks[key]
    for d in range(n_distinct):
        marks[seen_keys[d]] = -1
    order = np.argsort(seen_entries[:n_distinct])  # entries are distinct: any sort will do
    rank = np.empty(n_distinct, dtype=np.int64)
    records = np.empty(n_distinct, dtype=np.int64)
    pool_rows = np.empty(n_distinct, dtype=np.int64)
    for u in range(n_distinct):
        rank[order[u]] = u
        records[u] = slot_record[seen_first[order[u]]]
        pool_rows[u] = slot_row[seen_first[order[u]]]
    pick = np.empty(n, dtype=np.int64)
    for i in range(n):
        pick[i] = rank[local[i]]
    pointers = np.zeros(n_distinct + 1, dtype=np.int64)
    for d in range(n_distinct):
        count, r = 0, records[d]
        if r >= 0:
            for e in range(starts[r], starts[r] + lengths[r]):
                count += arena_columns[e] < width
        else:
            row = pool[pool_rows[d]]
            for c in range(width):
                count += row[c] != 0.0
        pointers[d + 1] = pointers[d] + count
    columns = np.empty(pointers[n_distinct], dtype=np.int64)
    values = np.empty(pointers[n_distinct], dtype=np.float32)
    for d in range(n_distinct):
        at, r = pointers[d], records[d]
        if r >= 0:
            for e in range(starts[r], starts[r] + lengths[r]):
                if arena_columns[e] < width:
                    columns[at], values[at] = arena_columns[e] + offset, arena_values[e]
                    at += 1
        else:
            row = pool[pool_rows[d]]
            for c in range(width):
                if row[c] != 0.0:
                    columns[at], values[at] = c + offset, row[c]
                    at += 1
    return pick, pointers, columns, values


@njit(cache=True)
def _row_inputs(slots, capacity, histories, agent, t, table, sigma, rules):
    """:meth:`EpisodeMemory.row_inputs` of ``slots`` ``[K, B]``: ``table`` the history table's
    CSR, ``sigma`` and ``rules`` each ``(column arrays, width, first input column)`` (width 0:
    no such part)."""
    K, B = slots.shape
    ring = np.empty(K * B, dtype=np.int64)
    at = np.empty((K, B), dtype=np.int64)
    for k in range(K):
        for b in range(B):
            ring[k * B + b] = k * capacity + slots[k, b]
            at[k, b] = histories[ring[k * B + b], agent, t]
    parts = []
    for column, width, start in (sigma, rules):
        if width:
            pick, pointers, columns, values = _csr(column, ring, width, start)
            parts.append((pick.reshape(K, B), pointers, columns, values))
        else:
            parts.append((np.full((K, B), -1, np.int64), np.zeros(1, np.int64),
                          np.zeros(0, np.int64), np.zeros(0, np.float32)))  # fmt: skip
    return (at, *table, *parts[0], *parts[1])


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The indices ``starts[i], ..., starts[i] + lengths[i] - 1`` of every i, in order."""
    ends = np.cumsum(lengths)
    total = int(ends[-1]) if len(ends) else 0
    return np.arange(total) + np.repeat(starts - (ends - lengths), lengths)


def _per_seed(owner: np.ndarray, K: int) -> tuple[np.ndarray, np.ndarray]:
    """For items in seed-major order (``owner``: each item's seed, ascending): how many each of
    the K seeds has, and each item's position among its seed's."""
    counts = np.bincount(owner, minlength=K)
    return counts, np.arange(len(owner)) - (np.cumsum(counts) - counts)[owner]


def _within(inputs: SparseInputs, max_fraction: float, n: int) -> SparseInputs | None:
    """``inputs``, or ``None`` when their values (the rows' own part, and each distinct
    context once) are more than ``max_fraction`` of the dense minibatch's ``n`` per row."""
    _, width, rows = inputs.values.shape
    size = width * rows
    if inputs.shared is not None:
        size += inputs.shared.values.shape[1] * inputs.shared.values.shape[2]
    return None if size > max_fraction * n * rows else inputs


def _history_csr(table: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A history table ``[n_histories, width]`` in compressed sparse rows ``(pointers, columns,
    values)`` (kept per table: a layout's table never changes)."""
    kept = _HISTORY_CSR.get(id(table))
    if kept is None or kept[0] is not table:
        if len(_HISTORY_CSR) >= 256:  # a process that builds many runs keeps only the latest
            _HISTORY_CSR.clear()
        at, columns = np.nonzero(table)
        pointers = np.zeros(len(table) + 1, dtype=np.int64)
        np.cumsum(np.bincount(at, minlength=len(table)), out=pointers[1:])
        kept = _HISTORY_CSR[id(table)] = (table, pointers, columns, table[at, columns])
    return kept[1:]


#: The column :meth:`EpisodeMemory.row_inputs` passes for a part the layout has not.
_NO_COLUMN = ContextColumn(0, 0)
#: :func:`_history_csr` of each table, by its id (with the table, so an id reused is seen).
_HISTORY_CSR: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}


def _flat(array: np.ndarray) -> np.ndarray:
    """``[K, capacity, ...]`` as ``[K * capacity, ...]`` (a view), indexed by ring slots."""
    return array.reshape(-1, *array.shape[2:])
