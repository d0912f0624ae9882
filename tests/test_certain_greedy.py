"""Planning's greedy actions in numba (:mod:`sb3_sigma.learning.certain_greedy`): where they are
taken, they are torch's argmax, so a run plans exactly as with torch's Q-values; near ties and
non-finite networks are left to torch."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_sigma.learning.dqn import NextStepDQN
from sb3_sigma.learning.planning import greedy_actions

pytest.importorskip("numba")

from test_engine import assert_same_learner_tensors, small, trained  # noqa: E402


def torch_greedy(learner: NextStepDQN, table: np.ndarray, context: np.ndarray) -> np.ndarray:
    q = learner.history_q_values(th.from_numpy(table), th.from_numpy(context))
    greedy, finite = greedy_actions(q.numpy())
    assert finite.all()
    return greedy


def last_learner(tmp_path, **settings):
    trainer = trained(small(engine="numba", **settings), tmp_path, 60, seeds=[0, 1, 2])
    layout = trainer.layouts[1][2]
    assert layout.sigma_size and layout.history_width  # a history part and a context part
    return trainer.learners[1][2], layout


def random_contexts(layout, rng: np.random.Generator, count: int) -> np.ndarray:
    """``count`` contexts of 3 seeds: sparse non-negative values (as sigma's and rules' are)."""
    size = layout.sigma_size + layout.rule_size
    values = rng.random((count, 3, size)).astype(np.float32)
    values[rng.random(values.shape) < 0.8] = 0.0
    return values


@pytest.mark.parametrize("net", ["small", "large"])
def test_certain_actions_are_torchs_argmax(tmp_path, net):
    learner, layout = last_learner(
        tmp_path, learner="sigma-delta", exploration="sequenced", net=net
    )
    rng = np.random.default_rng(5)
    certain = 0
    for context in random_contexts(layout, rng, 40):
        greedy = learner.certain_greedy_actions(layout.history_table, context)
        if greedy is not None:
            certain += 1
            np.testing.assert_array_equal(
                greedy, torch_greedy(learner, layout.history_table, context)
            )
    assert certain >= 30  # random networks rarely come within rounding of a tie


@pytest.mark.parametrize("net", ["small", "large"])
def test_near_ties_and_non_finite_networks_are_left_to_torch(tmp_path, net):
    learner, layout = last_learner(
        tmp_path, learner="sigma", exploration="individual-rules", net=net
    )
    context = random_contexts(layout, np.random.default_rng(1), 1)[0]
    assert learner.certain_greedy_actions(layout.history_table, context) is not None
    output = learner.q_net.layers[-1]
    with th.no_grad():
        output.weight[1, 2] = output.weight[1, 0]  # seed 1: actions 0 and 2 tied exactly
        output.bias[1, 2] = output.bias[1, 0]
    assert learner.certain_greedy_actions(layout.history_table, context) is None
    with th.no_grad():
        output.bias[1, 2] += 1e-7 * max(1.0, float(output.bias[1, 0].abs()))  # within rounding
    assert learner.certain_greedy_actions(layout.history_table, context) is None
    with th.no_grad():
        output.bias[1, 2] = output.bias[1, 0] + 100.0  # far ahead: the greedy action everywhere
    greedy = learner.certain_greedy_actions(layout.history_table, context)
    assert greedy is not None and (greedy[1] == 2).all()
    first = learner.q_net.layers[0].weight
    zero = int(np.flatnonzero(context[2] == 0)[-1]) + layout.history_width
    with th.no_grad():
        first[2, 0, zero] = float("inf")  # on a zero input: torch's dense product gives NaN
    assert learner.certain_greedy_actions(layout.history_table, context) is None


def test_torch_engine_learners_are_left_to_torch(tmp_path):
    trainer = trained(small(engine="torch"), tmp_path, 5, seeds=[0, 1])
    layout = trainer.layouts[0][1]
    context = np.zeros((2, layout.sigma_size + layout.rule_size), dtype=np.float32)
    assert trainer.learners[0][1].certain_greedy_actions(layout.history_table, context) is None


@pytest.mark.parametrize(
    "settings",
    [
        dict(learner="sigma-delta", exploration="sequenced", net="small"),
        dict(learner="sigma", exploration="individual-rules", net="large", statistic="oh"),
        dict(learner="idqn", exploration="individual-actions", net="small"),
    ],
)
def test_a_run_plans_as_with_torchs_q_values(tmp_path, monkeypatch, settings):
    """The same training, planned with torch's Q-values only: every parameter, optimizer state
    and stored episode bit for bit."""
    config = small(engine="numba", iterations=300, **settings)
    calls = {"certain": 0, "all": 0}
    certain_greedy_actions = NextStepDQN.certain_greedy_actions

    def counted(self, table, context):
        greedy = certain_greedy_actions(self, table, context)
        calls["all"] += 1
        calls["certain"] += greedy is not None
        return greedy

    monkeypatch.setattr(NextStepDQN, "certain_greedy_actions", counted)
    compiled = trained(config, tmp_path / "numba", 300, seeds=[0, 1, 2])
    monkeypatch.setattr(NextStepDQN, "certain_greedy_actions", lambda self, table, context: None)
    reference = trained(config, tmp_path / "torch", 300, seeds=[0, 1, 2])
    assert calls["certain"] > 0.8 * calls["all"]
    assert_same_learner_tensors(compiled, reference)
    for a, b in zip(compiled.memory.arrays(), reference.memory.arrays(), strict=True):
        np.testing.assert_array_equal(a, b)
