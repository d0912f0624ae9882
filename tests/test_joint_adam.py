"""One Adam step for several learners' optimizers: the bits of each optimizer's own step."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_sigma.learning import trainer as trainer_module
from sb3_sigma.learning.config import RunConfig
from sb3_sigma.learning.dqn import NextStepDQN
from sb3_sigma.learning.joint_adam import can_step_together, step_together
from sb3_sigma.learning.trainer import Trainer

SHAPES = [[(4, 8, 5), (4, 8), (4, 3, 8), (4, 3)], [(4, 8, 2), (4, 8)], [(4, 3, 7)]]


def _optimizers(seed: int = 0, **settings) -> tuple[list[list[th.Tensor]], list[th.optim.Adam]]:
    generator = th.Generator().manual_seed(seed)
    params = [[th.randn(s, generator=generator).requires_grad_() for s in net] for net in SHAPES]
    return params, [th.optim.Adam(net, lr=1e-3, **settings) for net in params]


def _set_grads(params, step: int) -> None:
    generator = th.Generator().manual_seed(1000 + step)
    for net in params:
        for j, parameter in enumerate(net):
            # the last parameter of the first net has no gradient every third step
            skip = net is params[0] and j == len(net) - 1 and step % 3 == 2
            parameter.grad = None if skip else th.randn(parameter.shape, generator=generator)


def test_step_together_gives_the_bits_of_each_optimizers_step():
    alone_params, alone = _optimizers()
    joint_params, joint = _optimizers()
    for step in range(30):
        _set_grads(alone_params, step)
        _set_grads(joint_params, step)
        for optimizer in alone:
            optimizer.step()
        assert can_step_together(joint) == (step > 0)  # the first step creates the states
        step_together(joint)
    for a_net, j_net in zip(alone_params, joint_params, strict=True):
        for a, j in zip(a_net, j_net, strict=True):
            assert th.equal(a, j)
    for a_opt, j_opt in zip(alone, joint, strict=True):
        for a, j in zip(
            a_opt.param_groups[0]["params"], j_opt.param_groups[0]["params"], strict=True
        ):
            for key in ("exp_avg", "exp_avg_sq", "step"):
                assert th.equal(a_opt.state[a][key], j_opt.state[j][key])
        assert a_opt.state_dict()["param_groups"] == j_opt.state_dict()["param_groups"]


def _changed(change: str) -> tuple[list[list[th.Tensor]], list[th.optim.Optimizer]]:
    """Optimizers after their first step (states created), then made unable to share one."""
    params, optimizers = _optimizers()
    _set_grads(params, 0)
    step_together(optimizers)  # the first step: each its own, which creates the states
    assert can_step_together(optimizers)
    if change == "lr":
        optimizers[1].param_groups[0]["lr"] = 2e-3
    elif change == "amsgrad":
        optimizers = [th.optim.Adam(net, amsgrad=True) for net in params]
    elif change == "rmsprop":
        optimizers[2] = th.optim.RMSprop(params[2])
    elif change == "rmsprop first":
        optimizers[0] = th.optim.RMSprop(params[0])
    else:
        optimizers[0] = th.optim.Adam([{"params": params[0][:2]}, {"params": params[0][2:]}])
    for optimizer in optimizers:  # every state exists
        optimizer.step()
    return params, optimizers


@pytest.mark.parametrize("change", ["lr", "amsgrad", "rmsprop", "rmsprop first", "two groups"])
def test_optimizers_that_cannot_share_a_step_take_their_own(change):
    """A joint call would get these wrong (one lr, no AMSGrad, Adam for RMSprop): each steps."""
    together_params, together = _changed(change)
    each_params, each = _changed(change)
    assert not can_step_together(together)
    for step in range(1, 4):
        _set_grads(together_params, step)
        _set_grads(each_params, step)
        step_together(together)
        for optimizer in each:
            optimizer.step()
    for t_net, e_net in zip(together_params, each_params, strict=True):
        for t, e in zip(t_net, e_net, strict=True):
            assert th.equal(t, e)


def _adam_trainer(tmp_path, name: str) -> Trainer:
    config = RunConfig(  # the joint step is the torch engine's (numba steps each Adam itself)
        horizon=3, learner="sigma-delta", exploration="sequenced", iterations=60,
        buffer_size=50, learning_starts=10, batch_size=8, optimizer="adam", double_dqn=True,
        learning_rate_final=1e-4, progress=False, seed=5, engine="torch",
    )  # fmt: skip
    return Trainer(config, tmp_path / name, seeds=[5, 6])


@pytest.mark.slow
def test_the_trainer_steps_every_adam_at_once_with_the_bits_of_stepping_each(tmp_path, monkeypatch):
    joint = _adam_trainer(tmp_path, "joint")
    for _ in range(40):
        joint.run_iteration()
    each = _adam_trainer(tmp_path, "each")  # as before: every learner steps inside its train()
    monkeypatch.setattr(trainer_module, "step_together", lambda optimizers: None)
    for chain in each.learners:
        for learner in chain:
            train = learner.train

            def stepping(*args, defer_step=False, train=train, **kwargs):
                return train(*args, **kwargs)

            monkeypatch.setattr(learner, "train", stepping)
    for _ in range(40):
        each.run_iteration()
    for j_chain, e_chain in zip(joint.learners, each.learners, strict=True):
        for j, e in zip(j_chain, e_chain, strict=True):
            assert isinstance(j, NextStepDQN) and j._n_updates == e._n_updates == 31
            for a, b in zip(
                j.policy.state_dict().values(), e.policy.state_dict().values(), strict=True
            ):
                assert th.equal(a, b)
            j_state, e_state = j.policy.optimizer.state_dict(), e.policy.optimizer.state_dict()
            for index, state in j_state["state"].items():
                for key, value in state.items():
                    assert th.equal(value, e_state["state"][index][key])
    np.testing.assert_array_equal(joint.loss_sums, each.loss_sums)


def test_defer_step_refuses_what_it_cannot_defer(tmp_path):
    trainer = _adam_trainer(tmp_path, "refuse")
    for _ in range(12):
        trainer.run_iteration()
    learner = trainer.learners[0][0]
    with pytest.raises(ValueError, match="one gradient step"):
        learner.train(2, 8, defer_step=True)
    with pytest.raises(ValueError, match="every seed learning"):
        learner.train(1, 8, np.array([True, False]), defer_step=True)
