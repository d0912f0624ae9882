"""A learner's gradient steps in one compiled call: for every step, each seed's minibatch drawn
from its own generator, its inputs read from the replay memory, the TD targets from the
successor's target network (kept between target copies), and the TD step of
:func:`~sb3_sigma.learning.engine.td_step`.

It makes exactly the draws and computes exactly the numbers of the same steps taken one
operation at a time (:func:`~sb3_sigma.learning.replay.draw_slots`,
:meth:`EpisodeMemory.row_inputs <sb3_sigma.learning.replay.EpisodeMemory.row_inputs>`,
:class:`~sb3_sigma.learning.next_values.NextValues`); it only leaves out the Python between
them, which costs more than the arithmetic for a few seeds.

The arrays come as tuples, each built by its owner: ``memory`` by
:meth:`EpisodeMemory.arrays <sb3_sigma.learning.replay.EpisodeMemory.arrays>`, a ``reader`` (what
the memory reads for one input layout) by :meth:`EpisodeMemory.reader
<sb3_sigma.learning.replay.EpisodeMemory.reader>`, a network's four arrays as
:func:`~sb3_sigma.learning.engine.td_step` takes them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .engine import ADAM, next_values, q_values, td_step, td_targets
from .replay import _row_inputs, draw_slots


@njit(cache=True)
def successor_values(slots, memory, reader, target, online, kept_values, kept_stamps):
    """The successor's values ``max_a' Qhat(x_{t+1}, a')`` of ``slots`` (``[K, B]``), ``float32
    [K, B]``, and how many it computed.

    :param reader: what the memory reads for the successor's layout.
    :param target: the successor's target network; ``online`` its online network for double
        DQN (its best action is valued), or empty arrays.
    :param kept_values: the values kept between target copies, ``float32 [K * capacity]``, with
        the write of the slot each came from in ``kept_stamps`` (the memory's stamp;
        :class:`~sb3_sigma.learning.next_values.NextValues`). Empty: nothing is kept (double
        DQN, where the online network moves at every step).
    """
    capacity, stamps = memory[0], memory[7]
    K, B = slots.shape
    keeps = kept_values.shape[0] > 0
    if not keeps:
        return _computed_values(slots, memory, reader, target, online), K * B
    missing = np.zeros((K, B), dtype=np.bool_)
    width = 0
    for k in range(K):
        count = 0
        for b in range(B):
            s = slots[k, b]
            if kept_stamps[k * capacity + s] != stamps[s]:
                missing[k, b] = True
                count += 1
        width = max(width, count)
    if width:  # each seed's missing slots first, then others of its draw as padding
        wanted = np.empty((K, width), dtype=np.int64)
        for k in range(K):
            n = 0
            for first in (True, False):
                for b in range(B):
                    if missing[k, b] == first and n < width:
                        wanted[k, n] = slots[k, b]
                        n += 1
        values = _computed_values(wanted, memory, reader, target, online)
        for k in range(K):
            for j in range(width):
                s = wanted[k, j]
                kept_values[k * capacity + s] = values[k, j]
                kept_stamps[k * capacity + s] = stamps[s]
    out = np.empty((K, B), dtype=np.float32)
    for k in range(K):
        for b in range(B):
            out[k, b] = kept_values[k * capacity + slots[k, b]]
    return out, K * width


@njit(cache=True)
def _computed_values(slots, memory, reader, target, online):
    capacity, histories = memory[0], memory[4]
    agent, t, table, sigma, rules = reader
    rows = _row_inputs(slots, capacity, histories, agent, t, table, sigma, rules)
    K, B = slots.shape
    hidden = target[2].shape[1] > 0  # a linear network's first layer is its output layer
    n_actions = target[3].shape[1] if hidden else target[1].shape[1]
    next_q = np.empty((K, B, n_actions), dtype=np.float32)
    q_values(rows, target[0], target[1], target[2], target[3], next_q)
    double = online[1].shape[1] > 0
    picked = next_q
    if double:
        picked = np.empty_like(next_q)
        q_values(rows, online[0], online[1], online[2], online[3], picked)
    values = np.empty((K, B), dtype=np.float32)
    next_values(next_q, picked, double, values)
    return values


@njit(cache=True)
def train_steps(
    next_uint32, states, learning, memory, reader, successor, network, square_avgs, exp_avgs,
    last, counts, settings, kept_values, kept_stamps, losses,
):  # fmt: skip
    """``losses.shape[0]`` gradient steps of one learner for every seed, in place; returns how
    many successor values it computed.

    :param states: each seed's bit generator (:func:`draw_slots`), and ``learning`` the seeds
        that step.
    :param reader: what the memory reads for this learner's layout.
    :param successor: ``(present, gamma, reader, target, online)`` of the successor (not
        ``present``: the last step, where the target is the reward).
    :param network: this learner's four arrays; ``square_avgs`` and ``exp_avgs`` the optimizer's
        state of each, ``last`` the lazy RMSprop's clocks (:func:`td_step`).
    :param counts: the optimizer's step count of each parameter (``float32 [1]`` each, as
        torch keeps it), advanced by the steps taken.
    :param settings: ``(optimizer, lr, alpha, eps, beta1, beta2, huber, max_grad_norm,
        batch_size)``.
    :param kept_values: the successor's kept values (:func:`successor_values`).
    :param losses: ``float64 [steps, K]``, each seed's loss of each step (written for the
        learning seeds).
    """
    optimizer, lr, alpha, eps, beta1, beta2, huber, max_grad_norm, batch_size = settings
    present, gamma, next_reader, target, online = successor
    capacity, actions, rewards = memory[0], memory[5], memory[6]
    agent, t, table, sigma, rules = reader
    K = learning.shape[0]
    slots = np.empty((K, batch_size), dtype=np.int64)
    taken = np.empty((K, batch_size), dtype=np.int64)
    rewarded = np.empty((K, batch_size), dtype=np.float32)
    targets = np.empty((K, batch_size), dtype=np.float32)
    dones = np.zeros((K, batch_size), dtype=np.float32)
    computed = 0
    for step in range(losses.shape[0]):
        draw_slots(next_uint32, states, learning, memory, slots)
        rows = _row_inputs(slots, capacity, memory[4], agent, t, table, sigma, rules)
        for k in range(K):
            for b in range(batch_size):
                ring = k * capacity + slots[k, b]
                taken[k, b] = actions[ring, agent, t]
                rewarded[k, b] = rewards[ring, agent, t]
        if present:
            values, n = successor_values(slots, memory, next_reader, target, online,
                                         kept_values, kept_stamps)  # fmt: skip
            computed += n
            td_targets(rewarded, dones, gamma, values, targets)
        else:
            targets[...] = rewarded
        now = np.int64(counts[0][0]) + step  # the lazy clock before this step
        if optimizer == ADAM:
            now += 1  # Adam's count after it
        td_step(
            rows, taken, targets, learning, network[0], network[1], network[2], network[3],
            square_avgs[0], square_avgs[1], square_avgs[2], square_avgs[3],
            exp_avgs[0], exp_avgs[1], exp_avgs[2], exp_avgs[3],
            last, now, optimizer, lr, alpha, eps, beta1, beta2, np.float64(now), huber,
            max_grad_norm, losses[step],
        )  # fmt: skip
    for count in counts:
        count[0] += losses.shape[0]
    return computed
