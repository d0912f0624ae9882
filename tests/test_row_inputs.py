"""What the compiled engine reads: the memory's minibatch rows (``EpisodeMemory.row_inputs``) are
the dense inputs exactly, and the successor values kept between target copies
(``NextValues``) are bit for bit the values computed afresh."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_sigma.learning.config import RunConfig
from sb3_sigma.learning.next_values import NextValues
from sb3_sigma.learning.trainer import Trainer

pytest.importorskip("numba")


def trained(tmp_path, iterations: int = 60, **overrides) -> Trainer:
    settings = dict(
        horizon=3, iterations=1_000, buffer_size=40, learning_starts=10, batch_size=8,
        target_update_interval=25, eval_interval=1_000, eval_episodes=10, progress=False,
        engine="numba",
    )  # fmt: skip
    settings.update(overrides)
    trainer = Trainer(RunConfig(**settings), tmp_path, seeds=[0, 1, 2])
    for _ in range(iterations):
        trainer.run_iteration()
    return trainer


def dense(rows: tuple[np.ndarray, ...], n_inputs: int) -> np.ndarray:
    """The ``[K, B, n_inputs]`` inputs that ``rows`` hold."""
    histories, pointers, columns, values = rows[:4]
    K, B = histories.shape
    out = np.zeros((K, B, n_inputs), dtype=np.float32)
    for k in range(K):
        for b in range(B):
            part = slice(pointers[histories[k, b]], pointers[histories[k, b] + 1])
            out[k, b, columns[part]] += values[part]
            for pick, ptr, col, val in (rows[4:8], rows[8:12]):
                u = pick[k, b]
                if u >= 0:
                    out[k, b, col[ptr[u] : ptr[u + 1]]] += val[ptr[u] : ptr[u + 1]]
    return out


@pytest.mark.parametrize(
    "settings",
    [
        dict(learner="idqn", exploration="individual-actions"),
        dict(learner="sigma", exploration="individual-rules"),  # sigma stored dense
        dict(learner="sigma-delta", exploration="sequenced"),  # sparse sigma and rules
        dict(learner="sigma-delta", exploration="sequenced", statistic="oh"),
    ],
)
def test_row_inputs_hold_the_dense_inputs(tmp_path, settings):
    trainer = trained(tmp_path, **settings)
    rng = np.random.default_rng(5)
    slots = rng.integers(0, trainer.memory.capacity, size=(3, 16))
    for chain in trainer.learners:
        for learner in chain:
            layout = learner.replay_buffer.layout
            rows = trainer.memory.row_inputs(layout, slots)
            expected = trainer.memory.inputs(layout, slots)
            np.testing.assert_array_equal(dense(rows, layout.input_size), expected)
            for values in (rows[3], rows[7], rows[11]):
                assert np.all(values != 0)  # zeros are left out
            for pointers, columns in ((rows[1], rows[2]), (rows[5], rows[6]), (rows[9], rows[10])):
                for u in range(len(pointers) - 1):  # each row's columns ascending
                    assert np.all(np.diff(columns[pointers[u] : pointers[u + 1]]) > 0)


def successors(trainer: Trainer):
    return [learner for chain in trainer.learners for learner in chain[:-1]]


def afresh(learner, slots: np.ndarray) -> np.ndarray:
    """The learner's successor values of ``slots`` with nothing kept."""
    kept, learner._next_values = learner._next_values, None
    try:
        return learner._successor_values(slots)
    finally:
        learner._next_values = kept


def test_kept_successor_values_are_the_values_afresh(tmp_path):
    trainer = trained(tmp_path, learner="sigma-delta", exploration="sequenced")
    rng = np.random.default_rng(0)
    for learner in successors(trainer):
        assert isinstance(learner._next_values, NextValues)
        slots = rng.integers(0, trainer.memory.capacity, size=(3, 8))
        first = learner._successor_values(slots)
        computed = learner._next_values.computed
        again = learner._successor_values(slots)
        assert learner._next_values.computed == computed  # the second lookup computes nothing
        np.testing.assert_array_equal(first, afresh(learner, slots))
        np.testing.assert_array_equal(again, first)


def test_kept_values_follow_the_target_network_and_the_memory(tmp_path):
    trainer = trained(tmp_path, learner="sigma-delta", exploration="sequenced")
    learner = successors(trainer)[0]
    slots = np.tile(np.arange(8), (3, 1))
    before = learner._successor_values(slots).copy()
    computed = learner._next_values.computed
    learner._successor_values(slots)
    assert learner._next_values.computed == computed  # all kept

    with th.no_grad():  # a gradient step of the successor moves its online network only
        for layer in learner.successor.q_net.layers:
            layer.weight.add_(0.5)
    np.testing.assert_array_equal(learner._successor_values(slots), before)
    learner.successor.sync_target()  # the target takes the online network: values change
    after = learner._successor_values(slots)
    assert not np.array_equal(after, before)
    np.testing.assert_array_equal(after, afresh(learner, slots))

    # SB3's polyak_update writes through .data, which no version counter sees
    learner.successor.tau = 0.5
    learner.successor.sync_target()
    np.testing.assert_array_equal(learner._successor_values(slots), afresh(learner, slots))

    # an episode written over slot 3 gives slot 3 a new value, from its new episode
    computed = learner._next_values.computed
    while trainer.memory.pos != 3:
        trainer.run_iteration()
    trainer.run_iteration()
    np.testing.assert_array_equal(learner._successor_values(slots), afresh(learner, slots))
    assert learner._next_values.computed > computed
