"""The compiled learner step: one TD step of one learner for all K seeds, in numba.

It computes what :meth:`~sb3_sigma.learning.dqn.NextStepDQN.train`'s torch path computes for a
network of SB3's ``MlpPolicy`` architecture with ReLU and at most one hidden layer: the online
Q-value of the action taken, the TD target from the successor's target network (double DQN:
the successor's online network picks the action), the squared or Huber loss, its gradient, the
per-seed gradient clipping, and torch's RMSprop (dense, or lazy over the first layer's columns
exactly as :class:`~sb3_sigma.learning.lazy_rmsprop.LazyRMSprop` steps them) or torch's Adam.
Everything is written in place into the arrays it is given, which are the numpy views of the
policy's parameters and of the optimizer's state, so saving, loading and checkpoints see the
same tensors as on the torch path.

The inputs come as the project's sparse minibatch
(:class:`~sb3_sigma.learning.replay.SparseInputs`): per seed, its touched columns and their
values, and each distinct context once (``shared``, ``pick``); narrow dense inputs come as every
column touched, with no shared part. Zero inputs are skipped. The first layer is held as rows,
``w1 [K, in, H]`` (row c: the weights of input c, the column-major layout of
:func:`~sb3_sigma.learning.lazy_rmsprop.column_major_`); for a linear network the first layer
is the output layer (``H = A``) and the second layer's arrays are empty.

Nothing here knows SB3 or torch: arrays in, arrays out. Float32 storage, as torch's; the
reductions over the minibatch (loss, gradient norm) in float64, so the numbers agree with
torch's to float rounding, not bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: ``optimizer`` codes of :func:`td_step`.
RMSPROP, ADAM = 0, 1


@njit(cache=True)
def _add_rows(cols, vals, valid, w1k, out):
    """``out[r] += vals[m, r] * w1k[cols[m]]`` over the valid columns m (zero values skipped):
    one seed's first-layer part of the rows ``r`` (minibatch rows or distinct contexts)."""
    for m in range(cols.shape[0]):
        if not valid[m]:
            continue
        row = w1k[cols[m]]
        for r in range(vals.shape[1]):
            x = vals[m, r]
            if x != 0.0:
                for j in range(row.shape[0]):
                    out[r, j] += x * row[j]


@njit(cache=True)
def _first_layer(k, cols, vals, valid, scols, svals, svalid, pick, w1, b1, hp, ctx):
    """Seed k's first-layer pre-activations ``hp [B, H]`` (and the distinct contexts' part,
    ``ctx [D, H]``) of a sparse minibatch."""
    B = vals.shape[2]
    H = b1.shape[1]
    D = svals.shape[2]
    for d in range(D):
        for j in range(H):
            ctx[d, j] = 0.0
    _add_rows(scols[k], svals[k], svalid[k], w1[k], ctx)
    for b in range(B):
        for j in range(H):
            hp[b, j] = 0.0
    _add_rows(cols[k], vals[k], valid[k], w1[k], hp)
    for b in range(B):
        for j in range(H):
            hp[b, j] += b1[k, j]
        if D > 0:
            d = pick[k, b]
            for j in range(H):
                hp[b, j] += ctx[d, j]


@njit(cache=True)
def q_values(cols, vals, valid, scols, svals, svalid, pick, w1, b1, w2, b2, out):
    """Q-values of every row of every seed, ``out [K, B, A]``, of a sparse minibatch."""
    K, B = vals.shape[0], vals.shape[2]
    H = b1.shape[1]
    hidden = w2.shape[1] > 0
    hp = np.empty((B, H), dtype=np.float32)
    ctx = np.empty((svals.shape[2], H), dtype=np.float32)
    for k in range(K):
        _first_layer(k, cols, vals, valid, scols, svals, svalid, pick, w1, b1, hp, ctx)
        if not hidden:
            out[k] = hp
            continue
        A = b2.shape[1]
        for b in range(B):
            for a in range(A):
                s = b2[k, a]
                for j in range(H):
                    h = hp[b, j]
                    if h > 0.0:
                        s += w2[k, a, j] * h
                out[k, b, a] = s


@njit(cache=True)
def td_targets(rewards, dones, gamma, next_q, next_online, double, out):
    """``out [K, B] = r + (1 - done) gamma max_a' Qhat(next, a')`` (double DQN: the value of
    the online network's first best action ``next_online``)."""
    K, B, A = next_q.shape
    g = np.float32(gamma)
    for k in range(K):
        for b in range(B):
            if double:
                best = 0
                for a in range(1, A):
                    if next_online[k, b, a] > next_online[k, b, best]:
                        best = a
                value = next_q[k, b, best]
            else:
                value = next_q[k, b, 0]
                for a in range(1, A):
                    if next_q[k, b, a] > value:
                        value = next_q[k, b, a]
            out[k, b] = rewards[k, b] + (np.float32(1.0) - dones[k, b]) * (g * value)


@njit(cache=True)
def _rmsprop(w, v, g, lr, alpha, eps):
    """torch's RMSprop on one row: ``v <- alpha v + (1 - alpha) g^2; w <- w - lr g / (sqrt(v)
    + eps)``."""
    a = np.float32(alpha)
    c = np.float32(1.0 - alpha)
    for j in range(w.shape[0]):
        x = g[j]
        v[j] = v[j] * a + c * x * x
        w[j] -= np.float32(lr) * (x / (np.sqrt(v[j]) + np.float32(eps)))


@njit(cache=True)
def _adam(w, m, v, g, lr, beta1, beta2, eps, step):
    """torch's Adam (no weight decay, no AMSGrad) on one row at step ``step`` (counted from 1)."""
    c1 = 1.0 - beta1**step
    c2 = math.sqrt(1.0 - beta2**step)
    size = np.float32(lr / c1)
    for j in range(w.shape[0]):
        x = g[j]
        m[j] += np.float32(1.0 - beta1) * (x - m[j])
        v[j] = v[j] * np.float32(beta2) + np.float32(1.0 - beta2) * x * x
        w[j] -= size * (m[j] / (np.sqrt(v[j]) / np.float32(c2) + np.float32(eps)))


@njit(cache=True)
def td_step(
    cols, vals, valid, scols, svals, svalid, pick,
    actions, targets, learning,
    w1, b1, w2, b2,
    v_w1, v_b1, v_w2, v_b2,
    m_w1, m_b1, m_w2, m_b2,
    last, clock, optimizer, lr, alpha, eps, beta1, beta2, step,
    huber, max_grad_norm, losses,
):  # fmt: skip
    """One TD step of every learning seed, in place.

    :param cols: ``int64 [K, M]``, each seed's own (history) columns; ``vals`` ``float32
        [K, M, B]`` their values, ``valid`` ``bool [K, M]`` (false: padding).
    :param scols: ``int64 [K, M']``, the shared (context) columns; ``svals`` ``[K, M', D]``
        the D distinct contexts' values, ``svalid`` ``[K, M']``; ``pick`` ``int64 [K, B]``
        each row's context (``M' = D = 0``: no context).
    :param actions: ``int64 [K, B]``, the actions taken.
    :param targets: ``float32 [K, B]``, the TD targets.
    :param learning: ``bool [K]``: the seeds that step (the others are left as they were).
    :param w1: the first weight as rows ``[K, in, H]``; ``b1 [K, H]``; ``w2 [K, A, H]`` and
        ``b2 [K, A]`` the output layer (empty ``[K, 0, 0]`` and ``[K, 0]`` for a linear
        network).
    :param v_w1: RMSprop's square averages (Adam's ``exp_avg_sq``) of the four parameters, in
        their layouts; ``m_*`` Adam's ``exp_avg`` (unused for RMSprop).
    :param last: ``int64 [K, in]``, when each first-layer row was last brought up to date
        (:class:`~sb3_sigma.learning.lazy_rmsprop.LazyRMSprop`); empty ``[K, 0]``: dense RMSprop.
    :param clock: the lazy RMSprop's step count before this step.
    :param optimizer: :data:`RMSPROP` or :data:`ADAM`.
    :param step: Adam's step count after this step.
    :param huber: the Huber loss (torch's ``smooth_l1_loss``, beta 1) instead of the squared
        error.
    :param max_grad_norm: clip each seed's gradient to this 2-norm (``inf``: no clipping).
    :param losses: ``float64 [K]``, each seed's mean loss (written for learning seeds).
    """
    K, M, B = vals.shape
    M2, D = scols.shape[1], svals.shape[2]
    n_in, H = w1.shape[1], b1.shape[1]
    hidden = w2.shape[1] > 0
    A = b2.shape[1]
    lazy = last.shape[1] > 0
    hp = np.empty((B, H), dtype=np.float32)
    ctx = np.empty((D, H), dtype=np.float32)
    dh = np.empty((B, H), dtype=np.float32)
    dq = np.empty(B, dtype=np.float32)
    g_own = np.empty((M, H), dtype=np.float32)
    g_shared = np.empty((M2, H), dtype=np.float32)
    d_ctx = np.empty((D, H), dtype=np.float32)
    g_b1 = np.empty(H, dtype=np.float32)
    g_w2 = np.empty((A, H), dtype=np.float32)
    g_b2 = np.empty(A, dtype=np.float32)
    zeros = np.zeros(H, dtype=np.float32)
    slot = np.full(n_in, -1, dtype=np.int64)
    seen = np.zeros(D, dtype=np.bool_)
    order = np.zeros(D, dtype=np.int64)
    for k in range(K):
        if not learning[k]:
            if lazy:  # as LazyRMSprop.put_back_seeds: the step it sat out is not a lag
                for c in range(n_in):
                    last[k, c] += 1
            continue
        _first_layer(k, cols, vals, valid, scols, svals, svalid, pick, w1, b1, hp, ctx)
        # the loss and dL/dQ at the action taken (a mean over the minibatch)
        total = 0.0
        for b in range(B):
            a = actions[k, b]
            if hidden:
                q = b2[k, a]
                for j in range(H):
                    if hp[b, j] > 0.0:
                        q += w2[k, a, j] * hp[b, j]
            else:
                q = hp[b, a]
            diff = np.float64(q) - np.float64(targets[k, b])
            if huber:
                if abs(diff) < 1.0:
                    total += 0.5 * diff * diff
                    dq[b] = np.float32(diff / B)
                else:
                    total += abs(diff) - 0.5
                    dq[b] = np.float32((1.0 if diff > 0 else -1.0) / B)
            else:
                total += diff * diff
                dq[b] = np.float32(2.0 * diff / B)
        losses[k] = total / B
        # backward
        for b in range(B):
            for j in range(H):
                dh[b, j] = 0.0
        if hidden:
            for a in range(A):
                g_b2[a] = 0.0
                for j in range(H):
                    g_w2[a, j] = 0.0
            for b in range(B):
                a = actions[k, b]
                g_b2[a] += dq[b]
                for j in range(H):
                    if hp[b, j] > 0.0:
                        g_w2[a, j] += dq[b] * hp[b, j]
                        dh[b, j] = dq[b] * w2[k, a, j]
        else:
            for b in range(B):
                dh[b, actions[k, b]] = dq[b]
        for j in range(H):
            g_b1[j] = 0.0
        for b in range(B):
            for j in range(H):
                g_b1[j] += dh[b, j]
        for m in range(M):
            for j in range(H):
                g_own[m, j] = 0.0
            if not valid[k, m]:
                continue
            for b in range(B):
                x = vals[k, m, b]
                if x != 0.0:
                    for j in range(H):
                        g_own[m, j] += x * dh[b, j]
        n_seen = 0
        if D > 0:
            for d in range(D):
                seen[d] = False
                for j in range(H):
                    d_ctx[d, j] = 0.0
            for b in range(B):
                d = pick[k, b]
                if not seen[d]:  # the contexts in the order the rows first pick them
                    seen[d] = True
                    order[n_seen] = d
                    n_seen += 1
                for j in range(H):
                    d_ctx[d, j] += dh[b, j]
        for m in range(M2):
            for j in range(H):
                g_shared[m, j] = 0.0
            if not svalid[k, m]:
                continue
            # summed in the rows' order, not the contexts' labels (which depend on what the
            # other seeds stored), so a seed's gradient is the same in any batch
            for i in range(n_seen):
                d = order[i]
                x = svals[k, m, d]
                if x != 0.0:
                    for j in range(H):
                        g_shared[m, j] += x * d_ctx[d, j]
        if max_grad_norm < np.inf:  # torch's clip_grad_norm_ of this seed's gradient
            norm = 0.0
            for j in range(H):
                norm += np.float64(g_b1[j]) ** 2
                for m in range(M):
                    norm += np.float64(g_own[m, j]) ** 2
                for m in range(M2):
                    norm += np.float64(g_shared[m, j]) ** 2
            if hidden:
                for a in range(A):
                    norm += np.float64(g_b2[a]) ** 2
                    for j in range(H):
                        norm += np.float64(g_w2[a, j]) ** 2
            scale = np.float32(min(1.0, max_grad_norm / (math.sqrt(norm) + 1e-6)))
            if scale < 1.0:
                g_b1 *= scale
                g_own *= scale
                g_shared *= scale
                g_w2 *= scale
                g_b2 *= scale
        # the optimizer: the first weight by rows, the touched rows from their gradients
        for m in range(M):
            if valid[k, m]:
                slot[cols[k, m]] = m
        for m in range(M2):
            if svalid[k, m]:
                slot[scols[k, m]] = M + m
        if lazy:  # LazyRMSprop: the touched rows only, their missed decays in one factor
            for c in range(n_in):
                s = slot[c]
                if s < 0:
                    continue
                g = g_own[s] if s < M else g_shared[s - M]
                decay = np.float32(alpha ** np.float64(clock - last[k, c] + 1))
                v = v_w1[k, c]
                for j in range(H):
                    v[j] *= decay
                _rmsprop_decayed(w1[k, c], v, g, lr, alpha, eps)
                last[k, c] = clock + 1
        else:
            for c in range(n_in):
                s = slot[c]
                if s >= 0:
                    g = g_own[s] if s < M else g_shared[s - M]
                elif optimizer == RMSPROP:  # a zero gradient only decays the square average
                    v = v_w1[k, c]
                    for j in range(H):
                        v[j] *= np.float32(alpha)
                    continue
                else:
                    g = zeros
                if optimizer == RMSPROP:
                    _rmsprop(w1[k, c], v_w1[k, c], g, lr, alpha, eps)
                else:
                    _adam(w1[k, c], m_w1[k, c], v_w1[k, c], g, lr, beta1, beta2, eps, step)
        for m in range(M):
            slot[cols[k, m]] = -1
        for m in range(M2):
            slot[scols[k, m]] = -1
        if optimizer == RMSPROP:
            _rmsprop(b1[k], v_b1[k], g_b1, lr, alpha, eps)
        else:
            _adam(b1[k], m_b1[k], v_b1[k], g_b1, lr, beta1, beta2, eps, step)
        if hidden:
            for a in range(A):
                if optimizer == RMSPROP:
                    _rmsprop(w2[k, a], v_w2[k, a], g_w2[a], lr, alpha, eps)
                else:
                    _adam(w2[k, a], m_w2[k, a], v_w2[k, a], g_w2[a], lr, beta1, beta2, eps, step)
            if optimizer == RMSPROP:
                _rmsprop(b2[k], v_b2[k], g_b2, lr, alpha, eps)
            else:
                _adam(b2[k], m_b2[k], v_b2[k], g_b2, lr, beta1, beta2, eps, step)


@njit(cache=True)
def _rmsprop_decayed(w, v, g, lr, alpha, eps):
    """RMSprop on a row whose square average already took its decays: ``v <- v + (1 - alpha)
    g^2``, then torch's update."""
    c = np.float32(1.0 - alpha)
    for j in range(w.shape[0]):
        x = g[j]
        v[j] = v[j] + c * x * x
        w[j] -= np.float32(lr) * (x / (np.sqrt(v[j]) + np.float32(eps)))
