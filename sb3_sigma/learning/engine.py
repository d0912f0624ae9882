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

The inputs come as the replay memory stores them (:meth:`EpisodeMemory.row_inputs
<sb3_sigma.learning.replay.EpisodeMemory.row_inputs>`): each row's history index into the
history table, and for each of two context parts (sigma_t; the earlier agents' rules) each
row's distinct context; the table and the contexts in compressed sparse rows (``pointers``,
``columns``, ``values``), zeros left out. A seed computes each of its distinct contexts' part
of the first layer once, forward and backward, however many of its rows share it, so a seed's
numbers never depend on what the other seeds drew. The first layer is held as rows,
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


@njit(cache=True, inline="always")
def _context_part(k, pick, pointers, columns, values, w1k, local, row_of, distinct, ctx):
    """Seed k's distinct contexts of one part, in the order its rows first pick them: ``ctx[d]``
    their first-layer parts, ``distinct[d]`` which context, ``row_of[b]`` row b's (-1: none);
    ``local`` (``-1`` for every context on entry) maps contexts to ``d`` until
    :func:`_forget`. Returns how many."""
    H = w1k.shape[1]
    n = 0
    for b in range(pick.shape[1]):
        u = pick[k, b]
        if u < 0:
            row_of[b] = -1
            continue
        d = local[u]
        if d < 0:
            d = local[u] = n
            distinct[n] = u
            n += 1
            for j in range(H):
                ctx[d, j] = 0.0
            for e in range(pointers[u], pointers[u + 1]):
                x = values[e]
                c = columns[e]
                for j in range(H):
                    ctx[d, j] += x * w1k[c, j]
        row_of[b] = d
    return n


@njit(cache=True, inline="always")
def _forget(distinct, n, local):
    for d in range(n):
        local[distinct[d]] = -1


@njit(cache=True, inline="always")
def _first_layer(k, rows, w1, b1, hp, scratch):
    """Seed k's first-layer pre-activations ``hp [B, H]`` of a minibatch ``rows`` (the arrays of
    :meth:`EpisodeMemory.row_inputs`): the history part, the bias, then each context part.
    Returns the distinct contexts of both parts (``scratch`` holds them until :func:`_forget`)."""
    histories, tp, tc, tv, p0, ptr0, col0, val0, p1, ptr1, col1, val1 = rows
    local0, local1, row0, row1, dist0, dist1, ctx0, ctx1 = scratch
    B, H = hp.shape
    w1k = w1[k]
    for b in range(B):
        for j in range(H):
            hp[b, j] = 0.0
        h = histories[k, b]
        for e in range(tp[h], tp[h + 1]):
            x = tv[e]
            c = tc[e]
            for j in range(H):
                hp[b, j] += x * w1k[c, j]
        for j in range(H):
            hp[b, j] += b1[k, j]
    n0 = _context_part(k, p0, ptr0, col0, val0, w1k, local0, row0, dist0, ctx0)
    n1 = _context_part(k, p1, ptr1, col1, val1, w1k, local1, row1, dist1, ctx1)
    for b in range(B):
        if row0[b] >= 0:
            for j in range(H):
                hp[b, j] += ctx0[row0[b], j]
        if row1[b] >= 0:
            for j in range(H):
                hp[b, j] += ctx1[row1[b], j]
    return n0, n1


@njit(cache=True)
def _scratch(rows, B, H):
    """The working arrays of :func:`_first_layer`."""
    n0, n1 = rows[5].shape[0] - 1, rows[9].shape[0] - 1
    return (
        np.full(n0, -1, np.int64), np.full(n1, -1, np.int64),
        np.empty(B, np.int64), np.empty(B, np.int64),
        np.empty(B, np.int64), np.empty(B, np.int64),
        np.empty((B, H), np.float32), np.empty((B, H), np.float32),
    )  # fmt: skip


@njit(cache=True)
def q_values(rows, w1, b1, w2, b2, out):
    """Q-values of every row of every seed, ``out [K, B, A]``, of a minibatch ``rows``."""
    K, B = rows[0].shape
    H = b1.shape[1]
    hidden = w2.shape[1] > 0
    hp = np.empty((B, H), dtype=np.float32)
    scratch = _scratch(rows, B, H)
    for k in range(K):
        n0, n1 = _first_layer(k, rows, w1, b1, hp, scratch)
        _forget(scratch[4], n0, scratch[0])
        _forget(scratch[5], n1, scratch[1])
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
def next_values(next_q, next_online, double, out):
    """``out [K, B] = max_a' Qhat(next, a')`` (double DQN: the value of the online network's
    first best action ``next_online``)."""
    K, B, A = next_q.shape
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
            out[k, b] = value


@njit(cache=True)
def td_targets(rewards, dones, gamma, values, out):
    """``out [K, B] = r + (1 - done) gamma v`` for the successor's values ``v``
    (:func:`next_values`)."""
    K, B = values.shape
    g = np.float32(gamma)
    for k in range(K):
        for b in range(B):
            out[k, b] = rewards[k, b] + (np.float32(1.0) - dones[k, b]) * (g * values[k, b])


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


@njit(cache=True, inline="always")
def _accumulate(items, n, pointers, columns, values, grad, slot, touched, n_touched, g):
    """Add ``x * grad[i]`` to the gradient row of every column of compressed sparse row
    ``items[i]``, for ``i < n`` in order. A column touched for the first time gets the next
    gradient row (``slot``, ``touched``), zeroed. Returns how many rows are touched now."""
    H = g.shape[1]
    for i in range(n):
        u = items[i]
        for e in range(pointers[u], pointers[u + 1]):
            c = columns[e]
            s = slot[c]
            if s < 0:
                s = slot[c] = n_touched
                touched[s] = c
                n_touched += 1
                for j in range(H):
                    g[s, j] = 0.0
            x = values[e]
            for j in range(H):
                g[s, j] += x * grad[i, j]
    return n_touched


@njit(cache=True, inline="always")
def _context_gradient(row_of, dist, n, pointers, columns, values, dh, d_ctx, slot, touched,
                      n_touched, g):  # fmt: skip
    """Add one context part's first-layer gradient: each distinct context's summed ``dh`` of
    the rows that have it, then its columns, in the order the rows first picked them
    (:func:`_accumulate`). Returns how many rows are touched now."""
    B, H = dh.shape
    for d in range(n):
        for j in range(H):
            d_ctx[d, j] = 0.0
    for b in range(B):
        d = row_of[b]
        if d >= 0:
            for j in range(H):
                d_ctx[d, j] += dh[b, j]
    return _accumulate(dist, n, pointers, columns, values, d_ctx, slot, touched, n_touched, g)


@njit(cache=True)
def td_step(
    rows, actions, targets, learning,
    w1, b1, w2, b2,
    v_w1, v_b1, v_w2, v_b2,
    m_w1, m_b1, m_w2, m_b2,
    last, clock, optimizer, lr, alpha, eps, beta1, beta2, step,
    huber, max_grad_norm, losses,
):  # fmt: skip
    """One TD step of every learning seed, in place.

    :param rows: the minibatch, the arrays of :meth:`EpisodeMemory.row_inputs` (a tuple).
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
    histories, tp, tc, tv = rows[0], rows[1], rows[2], rows[3]
    ptr0, col0, val0, ptr1, col1, val1 = rows[5], rows[6], rows[7], rows[9], rows[10], rows[11]
    K, B = histories.shape
    n_in, H = w1.shape[1], b1.shape[1]
    hidden = w2.shape[1] > 0
    A = b2.shape[1]
    lazy = last.shape[1] > 0
    widest = 0  # the most columns one history touches
    for h in range(tp.shape[0] - 1):
        widest = max(widest, tp[h + 1] - tp[h])
    bound = min(n_in, B * widest + col0.shape[0] + col1.shape[0])
    hp = np.empty((B, H), dtype=np.float32)
    scratch = _scratch(rows, B, H)
    local0, local1, row0, row1, dist0, dist1 = scratch[:6]
    dh = np.empty((B, H), dtype=np.float32)
    dq = np.empty(B, dtype=np.float32)
    g = np.empty((bound, H), dtype=np.float32)
    touched = np.empty(bound, dtype=np.int64)
    d_ctx = np.empty((B, H), dtype=np.float32)
    g_b1 = np.empty(H, dtype=np.float32)
    g_w2 = np.empty((A, H), dtype=np.float32)
    g_b2 = np.empty(A, dtype=np.float32)
    zeros = np.zeros(H, dtype=np.float32)
    slot = np.full(n_in, -1, dtype=np.int64)
    for k in range(K):
        if not learning[k]:
            if lazy:  # as LazyRMSprop.put_back_seeds: the step it sat out is not a lag
                for c in range(n_in):
                    last[k, c] += 1
            continue
        n0, n1 = _first_layer(k, rows, w1, b1, hp, scratch)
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
        # gradient rows in use: row slot[c] is input column c's, touched[s] its column; the
        # history part row by row, then each context part
        n_t = _accumulate(histories[k], B, tp, tc, tv, dh, slot, touched, 0, g)
        n_t = _context_gradient(row0, dist0, n0, ptr0, col0, val0, dh, d_ctx, slot, touched,
                                n_t, g)  # fmt: skip
        n_t = _context_gradient(row1, dist1, n1, ptr1, col1, val1, dh, d_ctx, slot, touched,
                                n_t, g)  # fmt: skip
        _forget(dist0, n0, local0)
        _forget(dist1, n1, local1)
        if max_grad_norm < np.inf:  # torch's clip_grad_norm_ of this seed's gradient
            norm = 0.0
            for j in range(H):
                norm += np.float64(g_b1[j]) ** 2
                for s in range(n_t):
                    norm += np.float64(g[s, j]) ** 2
            if hidden:
                for a in range(A):
                    norm += np.float64(g_b2[a]) ** 2
                    for j in range(H):
                        norm += np.float64(g_w2[a, j]) ** 2
            scale = np.float32(min(1.0, max_grad_norm / (math.sqrt(norm) + 1e-6)))
            if scale < 1.0:
                g_b1 *= scale
                g[:n_t] *= scale
                g_w2 *= scale
                g_b2 *= scale
        # the optimizer: the first weight by rows, the touched rows from their gradients
        # (indexed in place: a view per row would cost more than the row's arithmetic)
        a32, c32 = np.float32(alpha), np.float32(1.0 - alpha)
        lr32, eps32 = np.float32(lr), np.float32(eps)
        if lazy:  # LazyRMSprop: the touched rows only, their missed decays in one factor
            for s in range(n_t):
                c = touched[s]
                decay = np.float32(alpha ** np.float64(clock - last[k, c] + 1))
                for j in range(H):
                    x = g[s, j]
                    v = v_w1[k, c, j] * decay
                    v = v + c32 * x * x
                    v_w1[k, c, j] = v
                    w1[k, c, j] -= lr32 * (x / (np.sqrt(v) + eps32))
                last[k, c] = clock + 1
        elif optimizer == RMSPROP:
            # every square average decays (one pass over the flat rows), then the touched rows
            # add their squared gradients: torch's float32 operations, in its order
            decayed = v_w1[k].reshape(n_in * H)  # a view (reshape refuses a copy)
            for i in range(n_in * H):
                decayed[i] *= a32
            for s in range(n_t):
                c = touched[s]
                for j in range(H):
                    x = g[s, j]
                    v = v_w1[k, c, j] + c32 * x * x
                    v_w1[k, c, j] = v
                    w1[k, c, j] -= lr32 * (x / (np.sqrt(v) + eps32))
        else:
            for c in range(n_in):
                s = slot[c]
                _adam(w1[k, c], m_w1[k, c], v_w1[k, c], g[s] if s >= 0 else zeros, lr, beta1,
                      beta2, eps, step)  # fmt: skip
        for s in range(n_t):
            slot[touched[s]] = -1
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
