"""The next-timestep DQN: its TD target, the shared-context forward pass, save and load."""

import copy
import zipfile

import numpy as np
import pytest
import torch as th

from sb3_sigma.learning.config import RunConfig
from sb3_sigma.learning.dqn import NextStepDQN, link_successors
from sb3_sigma.learning.trainer import Trainer


@pytest.fixture(scope="module")
def trainer(tmp_path_factory):
    config = RunConfig(  # these tests look inside the torch engine's step
        horizon=3, learner="sigma-delta", exploration="sequenced", iterations=10,
        buffer_size=200, learning_starts=60, batch_size=8, progress=False, seed=3,
        engine="torch",
    )  # fmt: skip
    trainer = Trainer(config, tmp_path_factory.mktemp("run"))
    for _ in range(50):
        trainer.run_iteration()
    return trainer


def dense_inputs(memory, layout, slots):
    """The inputs built the plain way: every part's dense rows, concatenated by the layout."""
    t = layout.t
    sigmas = memory.sigmas[t].gather(slots) if memory.sigmas else None
    rules = memory.rules[t].gather(slots) if memory.rules else None
    return layout.encode(memory.histories[0, slots, layout.agent, t], sigmas, rules)


def _expected_loss(trainer, i, t, double_dqn=False):
    """The squared TD error of Eq. 4.2.1, computed by hand on the learner's next minibatch (with
    ``double_dqn``: the successor's online network picks the next action)."""
    learner = trainer.learners[i][t]
    buffer = learner.replay_buffer
    rng = copy.deepcopy(buffer.rngs[0])  # the one seed's sampler
    slots = rng.integers(0, trainer.memory.size, size=trainer.config.batch_size)
    memory = trainer.memory
    x = th.from_numpy(dense_inputs(memory, trainer.layouts[i][t], slots))
    r = th.from_numpy(memory.rewards[0, slots, i, t]).double()
    if t + 1 < trainer.config.horizon:
        x1 = dense_inputs(memory, trainer.layouts[i][t + 1], slots)
        successor = trainer.learners[i][t + 1]
        with th.no_grad():
            next_q = successor.q_net_target(th.from_numpy(x1))
            if double_dqn:
                picks = successor.q_net(th.from_numpy(x1)).argmax(1, keepdim=True)
                target = r + next_q.gather(1, picks)[:, 0].double()
            else:
                target = r + next_q.max(1)[0].double()
    else:
        target = r
    actions = th.from_numpy(memory.actions[0, slots, i, t])
    with th.no_grad():
        q = learner.q_net(x).gather(1, actions[:, None])[:, 0].double()
    return float(((q - target) ** 2).mean())


@pytest.mark.parametrize("i, t", [(0, 0), (1, 1), (1, 2)])
def test_train_step_minimises_next_timestep_td_error(trainer, i, t):
    expected = _expected_loss(trainer, i, t)
    learner = trainer.learners[i][t]
    learner.train(gradient_steps=1, batch_size=trainer.config.batch_size)
    assert learner.last_loss == pytest.approx(expected, rel=1e-5)


def test_successor_target_network_is_what_changes_the_target(trainer):
    """Perturbing the successor's ONLINE net changes nothing; its TARGET net changes y."""
    learner, successor = trainer.learners[0][1], trainer.learners[0][2]
    before = _expected_loss(trainer, 0, 1)
    with th.no_grad():
        for p in successor.q_net.parameters():
            p.add_(5.0)
    assert _expected_loss(trainer, 0, 1) == pytest.approx(before)
    successor.sync_target()
    assert _expected_loss(trainer, 0, 1) != pytest.approx(before)
    assert learner.successor is successor and trainer.learners[0][2].successor is None


def test_history_q_values_equal_the_full_forward_pass(trainer):
    layout, learner = trainer.layouts[1][2], trainer.learners[1][2]
    sigma = np.random.default_rng(0).dirichlet(np.ones(layout.sigma_size)).astype(np.float32)
    rules = np.random.default_rng(1).random(layout.rule_size).astype(np.float32)
    x = layout.encode(
        np.arange(layout.n_histories),
        np.tile(sigma, (layout.n_histories, 1)),
        np.tile(rules, (layout.n_histories, 1)),
    )
    with th.no_grad():
        full = learner.q_net(th.from_numpy(x))
    shared = learner.history_q_values(
        th.from_numpy(layout.history_table), th.from_numpy(layout.context(sigma, rules))
    )
    np.testing.assert_allclose(shared.numpy(), full.numpy(), rtol=1e-5, atol=1e-5)


def test_save_is_a_standard_sb3_zip_and_load_relinks(trainer, tmp_path):
    chain = trainer.learners[1]
    for t, learner in enumerate(chain):
        learner.save(tmp_path / f"t{t}.zip")
    with zipfile.ZipFile(tmp_path / "t0.zip") as archive:
        assert {"data", "policy.pth", "policy.optimizer.pth"} <= set(archive.namelist())
    loaded = [NextStepDQN.load(tmp_path / f"t{t}.zip", env=trainer.views[1][t]) for t in range(3)]
    assert all(model.successor is None for model in loaded)
    link_successors([loaded])
    assert loaded[0].successor is loaded[1] and loaded[2].successor is None
    for model, original in zip(loaded, chain, strict=True):
        for a, b in zip(
            model.q_net_target.parameters(), original.q_net_target.parameters(), strict=True
        ):
            th.testing.assert_close(a, b)


def test_double_dqn_target_takes_the_action_of_the_successors_online_network(trainer):
    learner, successor = trainer.learners[1][1], trainer.learners[1][2]
    generator = th.Generator().manual_seed(0)
    with th.no_grad():  # online and target networks apart, so that the two targets differ
        for p in successor.q_net.parameters():
            p.add_(th.randn(p.shape, generator=generator))
    assert _expected_loss(trainer, 1, 1, True) != pytest.approx(_expected_loss(trainer, 1, 1))
    expected = _expected_loss(trainer, 1, 1, double_dqn=True)
    learner.double_dqn = True
    learner.train(gradient_steps=1, batch_size=trainer.config.batch_size)
    learner.double_dqn = False
    successor.sync_target()
    assert learner.last_loss == pytest.approx(expected, rel=1e-5)


def test_target_is_online_exactly_while_neither_network_has_changed(trainer):
    learner, batch_size = trainer.learners[0][2], trainer.config.batch_size
    learner.sync_target()
    assert learner.target_is_online
    learner.train(gradient_steps=1, batch_size=batch_size)
    assert not learner.target_is_online
    learner.sync_target()
    with th.no_grad():
        learner.q_net_target.layers[1].bias.mul_(1.0)  # any in-place write, even of the same bits
    assert not learner.target_is_online
    learner.sync_target()
    learner.load_state_dict(copy.deepcopy(learner.state_dict()))
    assert not learner.target_is_online
    learner.tau = 0.5
    learner.sync_target()
    learner.tau = 1.0
    assert not learner.target_is_online
    learner.sync_target()
    assert learner.target_is_online


def test_double_dqn_skips_the_online_pass_of_a_successor_whose_target_is_online(
    trainer, monkeypatch
):
    """Where the successor's target network equals its online network, double DQN's pick is the
    plain maximum: the step skips the online pass and gives the full computation's bits."""
    learner, successor = trainer.learners[1][0], trainer.learners[1][1]
    successor.sync_target()
    assert successor.target_is_online
    state = copy.deepcopy(learner.state_dict())
    online_passes, q_values = [], successor.q_values

    def counted(observations, target=False):
        online_passes.append(not target)
        return q_values(observations, target)

    monkeypatch.setattr(successor, "q_values", counted)
    learner.double_dqn = True
    try:
        learner.train(gradient_steps=1, batch_size=trainer.config.batch_size)
        skipped = [p.detach().clone() for p in learner.q_net.parameters()]
        assert online_passes == [False]
        learner.load_state_dict(state)
        successor._synced = None  # as if the target had changed: the full double-DQN pass
        learner.train(gradient_steps=1, batch_size=trainer.config.batch_size)
        assert online_passes == [False, False, True]
    finally:
        learner.double_dqn = False
        successor.sync_target()
    for a, b in zip(skipped, learner.q_net.parameters(), strict=True):
        assert th.equal(a, b)


def test_soft_target_update_moves_the_target_tau_of_the_way(trainer):
    learner = trainer.learners[0][1]
    with th.no_grad():
        for p in learner.q_net.parameters():
            p.add_(1.0)
    online = [p.detach().clone() for p in learner.q_net.parameters()]
    old = [p.detach().clone() for p in learner.q_net_target.parameters()]
    learner.tau = 0.25
    learner.sync_target()
    learner.tau = 1.0
    for p, before, source in zip(learner.q_net_target.parameters(), old, online, strict=True):
        th.testing.assert_close(p, 0.75 * before + 0.25 * source)
        assert not th.equal(p, source)
    learner.sync_target()
    for p, source in zip(learner.q_net_target.parameters(), online, strict=True):
        assert th.equal(p, source)


def test_huber_loss_option(trainer):
    learner = trainer.learners[0][2]
    learner.loss = "huber"
    learner.train(gradient_steps=1, batch_size=8)
    assert np.isfinite(learner.last_loss)
    learner.loss = "mse"


def _state(learner):
    """Every bit a step changes: parameters, optimizer state, sampler, losses."""
    tensors = [p.detach().clone() for p in learner.policy.parameters()]
    for state in learner.policy.optimizer.state.values():
        tensors += [v.clone() for v in state.values() if th.is_tensor(v)]
    return tensors, copy.deepcopy(learner.replay_buffer.state_dict()), learner.last_losses.copy()


@pytest.mark.parametrize("n_seeds, learning", [(1, None), (3, None), (3, [True, False, True])])
def test_the_linear_step_in_closed_form_gives_autograds_bits(tmp_path, monkeypatch, n_seeds,
                                                              learning):  # fmt: skip
    """The small net's closed-form step (NextStepDQN._linear_step) against the same steps through
    autograd and torch's RMSprop, from the same state: equal to the last bit, at every step."""
    config = RunConfig(
        horizon=3, learner="sigma", exploration="individual-actions", net="small",
        buffer_size=200, learning_starts=40, batch_size=8, progress=False, seed=5,
    )  # fmt: skip
    trainer = Trainer(config, tmp_path / "run", seeds=range(n_seeds))
    for _ in range(60):
        trainer.run_iteration()  # learning: every optimizer has its state
    mask = None if learning is None else np.array(learning)
    for chain in trainer.learners:
        for learner in chain:  # the last step (no successor) too
            assert learner._steps_in_closed_form(th.zeros(n_seeds, 8, 1))
            start = copy.deepcopy(learner.policy.state_dict())
            opt_start = copy.deepcopy(learner.policy.optimizer.state_dict())
            rngs = copy.deepcopy(learner.replay_buffer.state_dict())
            runs = []
            for closed_form in (True, False):
                learner.policy.load_state_dict(start)
                # a loaded optimizer state holds the given tensors, which the steps change
                learner.policy.optimizer.load_state_dict(copy.deepcopy(opt_start))
                learner.replay_buffer.load_state_dict(copy.deepcopy(rngs))
                if not closed_form:
                    monkeypatch.setattr(learner, "_steps_in_closed_form", lambda _: False)
                learner.train(4, 8, mask)
                runs.append(_state(learner))
                monkeypatch.undo()
            (fast, fast_rng, fast_loss), (slow, slow_rng, slow_loss) = runs
            assert all(th.equal(a, b) for a, b in zip(fast, slow, strict=True))
            assert fast_rng == slow_rng
            np.testing.assert_array_equal(fast_loss, slow_loss)
            moved = zip(fast[:2], list(start.values())[:2], strict=True)
            assert not all(th.equal(a, b) for a, b in moved)  # the steps did something


def test_only_the_plain_linear_rmsprop_step_takes_the_closed_form(trainer):
    learner = trainer.learners[0][0]  # the large net's t = 0: linear (no hidden layer), RMSprop
    dense = th.zeros(1, 8, 1)
    assert learner._steps_in_closed_form(dense)
    assert not trainer.learners[0][1]._steps_in_closed_form(dense)  # a hidden layer
    group = learner.policy.optimizer.param_groups[0]
    for key, value in (("momentum", 0.9), ("centered", True), ("weight_decay", 0.1)):
        saved, group[key] = group[key], value
        assert not learner._steps_in_closed_form(dense), key
        group[key] = saved
    learner.max_grad_norm, saved = 10.0, learner.max_grad_norm
    assert not learner._steps_in_closed_form(dense)
    learner.max_grad_norm = saved
    learner.loss = "huber"
    assert not learner._steps_in_closed_form(dense)
    learner.loss = "mse"
