"""One Adam step for the optimizers of several learners at once.

Every learner owns a torch ``Adam`` (SB3's ``policy.optimizer``, saved, loaded and checkpointed
with it). Adam is elementwise and its step count is per parameter, so where the optimizers share
their settings the step of all of them is the step of each: :func:`step_together` hands all
their parameters and states to one call of torch's own functional ``adam`` with its multi-tensor
(``foreach``) kernels. It gives the bits of each optimizer's ``step()``
(``tests/test_joint_adam.py``) without six times its per-call cost (the quick start's six
learners: 0.77 instead of 1.45 ms an iteration in a micro-benchmark).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th
from torch.optim.adam import adam

#: The settings every optimizer of one joint step must share.
SHARED_SETTINGS = (
    "lr", "betas", "eps", "weight_decay", "amsgrad", "maximize", "foreach", "capturable",
    "differentiable", "fused", "decoupled_weight_decay",
)  # fmt: skip


def step_together(optimizers: Sequence[th.optim.Optimizer]) -> None:
    """``step()`` of every optimizer: one multi-tensor Adam call where :func:`can_step_together`,
    each optimizer's own ``step()`` otherwise (its first step creates its state)."""
    if not can_step_together(optimizers):
        for optimizer in optimizers:
            optimizer.step()
        return
    params, grads, exp_avgs, exp_avg_sqs, steps = [], [], [], [], []
    for optimizer in optimizers:
        for parameter in optimizer.param_groups[0]["params"]:
            if parameter.grad is None:  # as Adam.step: a parameter without a gradient waits
                continue
            state = optimizer.state[parameter]
            params.append(parameter)
            grads.append(parameter.grad)
            exp_avgs.append(state["exp_avg"])
            exp_avg_sqs.append(state["exp_avg_sq"])
            steps.append(state["step"])
    group = optimizers[0].param_groups[0]
    beta1, beta2 = group["betas"]
    with th.no_grad():
        adam(
            params, grads, exp_avgs, exp_avg_sqs, [], steps, foreach=True,
            decoupled_weight_decay=group["decoupled_weight_decay"], amsgrad=False, beta1=beta1,
            beta2=beta2, lr=group["lr"], weight_decay=group["weight_decay"], eps=group["eps"],
            maximize=group["maximize"],
        )  # fmt: skip


def can_step_together(optimizers: Sequence[th.optim.Optimizer]) -> bool:
    """Every optimizer is torch's plain ``Adam`` (no AMSGrad, not capturable, differentiable or
    fused) with one parameter group, all with the same settings, of real parameters whose
    gradients have their state (it exists after the first step)."""
    if not optimizers:
        return False
    first = optimizers[0].param_groups[0]
    if any(first.get(key) for key in ("amsgrad", "capturable", "differentiable", "fused")):
        return False
    for optimizer in optimizers:
        if type(optimizer) is not th.optim.Adam or len(optimizer.param_groups) != 1:
            return False
        group = optimizer.param_groups[0]
        if any(group[key] != first[key] for key in SHARED_SETTINGS):
            return False
        for parameter in group["params"]:
            if parameter.is_complex() or parameter.grad is not None and parameter.grad.is_sparse:
                return False
            if parameter.grad is not None and "exp_avg" not in optimizer.state.get(parameter, {}):
                return False
    return True
