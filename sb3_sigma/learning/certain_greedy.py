"""Planning's greedy actions in numba, taken only where they are certain to be torch's.

Planning needs each history's greedy action of every seed (thesis Alg. 2), not its Q-values.
Torch computes the Q-values in float32, summing in an order of its own; an action whose value
is within rounding of another's could come out either way. This module computes every
Q-value in float64 from the same float32 parameters and inputs (products of two float32 are
exact in float64), together with a bound on how far any float32 evaluation of it can be from the
exact value, whatever the order of its sums (Higham, *Accuracy and Stability of Numerical
Algorithms*, Sec. 3.1: a sum of ``n`` terms computed in floating point is within ``gamma_n``
times the sum of their magnitudes; a ReLU moves an error by no more than it is). Where the best
action's value is ahead of every other's by more than both bounds, torch's argmax is that
action too; where it is not, or where anything torch would multiply is not finite, the answer is
"not certain" and the caller asks torch. So planning with this module gives exactly the actions
(and the episodes and numbers) of planning with torch, at a fraction of the cost for a few
seeds.

The network comes as the numba engine holds it (:func:`~sb3_sigma.learning.engine.td_step`):
the first weight as rows ``w1 [K, in, H]``, its bias ``b1 [K, H]``, the output layer's
``w2 [K, A, H]`` and ``b2 [K, A]`` (empty for a linear network, whose first layer is its output
layer).
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: float32's unit roundoff.
_U = 2.0**-24
#: An absolute allowance for subnormal float32 results, which round absolutely, not relatively.
_TINY = 1e-36
#: Sums in any order (the float64 sums' rounding is far inside the bound's slack; no flag that
#: assumes finite values, so infinities and NaN still show).
_FAST = {"reassoc", "contract"}


@njit(cache=True, fastmath=_FAST)
def certain_greedy_actions(histories, context, w1, b1, w2, b2, greedy):
    """Write each history's greedy action of every seed into ``greedy`` (``int64 [K, n_hist]``)
    and return whether every one of them is certain to be the action torch's float32 argmax
    gives (``False``: ``greedy`` is not to be used).

    Every weight must be finite: torch's dense path multiplies every input (``inf * 0`` is
    NaN), its sparse path pads each seed's non-zero inputs with some of its zero ones.

    :param histories: ``float32 [n_hist, d]``, the history features of every history (the
        first ``d`` inputs), shared by the seeds.
    :param context: ``float32 [K, c]``, each seed's context (the inputs after the history).
    """
    n_hist, d = histories.shape
    K, _, H = w1.shape
    c = context.shape[1]
    hidden = w2.shape[1] > 0
    A = b2.shape[1] if hidden else H
    history_columns = np.empty((n_hist, d), dtype=np.int64)
    history_terms = np.zeros(n_hist, dtype=np.int64)
    for h in range(n_hist):
        for i in range(d):
            if histories[h, i] != 0.0:
                history_columns[h, history_terms[h]] = i
                history_terms[h] += 1
    shared = np.empty(H)
    shared_size = np.empty(H)
    pre = np.empty(H)
    pre_size = np.empty(H)
    q = np.empty(A)
    error = np.empty(A)
    for k in range(K):
        if not (_finite_rows(w1[k]) and _finite_output(k, b1, w2, b2)):
            return False
        context_terms = 0
        for j in range(H):
            shared[j] = b1[k, j]
            shared_size[j] = abs(b1[k, j])
        for col in range(c):
            if context[k, col] != 0.0:
                context_terms += 1
                _add_input(w1[k, d + col], context[k, col], shared, shared_size)
        for h in range(n_hist):
            n = 1 + context_terms + history_terms[h]  # a zero term adds exactly nothing
            for j in range(H):
                pre[j] = shared[j]
                pre_size[j] = shared_size[j]
            for m in range(history_terms[h]):
                i = history_columns[h, m]
                _add_input(w1[k, i], histories[h, i], pre, pre_size)
            for j in range(H):  # a non-finite input or weight it multiplied shows here
                if not (np.isfinite(pre[j]) and np.isfinite(pre_size[j])):
                    return False
            gamma = _gamma(n + 1)  # the products may round too (no fused multiply-add)
            if hidden:
                outer = _gamma(H + 2)
                for a in range(A):
                    s = np.float64(b2[k, a])
                    size = abs(s)
                    carried = 0.0
                    for j in range(H):
                        e = gamma * pre_size[j] + _TINY
                        w = np.float64(w2[k, a, j])
                        value = pre[j] if pre[j] > 0.0 else 0.0
                        s += w * value
                        size += abs(w) * (value + e)
                        carried += abs(w) * e
                    q[a] = s
                    error[a] = carried + outer * size + _TINY
            else:
                for a in range(A):
                    q[a] = pre[a]
                    error[a] = gamma * pre_size[a] + _TINY
            best = 0
            for a in range(1, A):
                if q[a] > q[best]:
                    best = a
            for a in range(A):
                if a != best and not q[best] - q[a] > error[best] + error[a]:
                    return False  # within rounding of each other: ask torch
            greedy[k, h] = best
    return True


@njit(cache=True, fastmath=_FAST, inline="always")
def _add_input(weights, x, value, size):
    """Add one input ``x``'s terms ``weights[j] * x`` (float64, exact) to the first layer's
    sums ``value`` and their magnitudes to ``size``."""
    for j in range(value.shape[0]):
        v = np.float64(weights[j]) * np.float64(x)
        value[j] += v
        size[j] += abs(v)


@njit(cache=True, inline="always")
def _gamma(m):
    """Higham's ``gamma_m = m u / (1 - m u)``, with a relative slack of 1e-6 for the float64
    evaluation's own rounding (``inf`` where ``m u`` is not small: nothing is certain)."""
    mu = m * _U
    return (mu / (1.0 - mu)) * (1.0 + 1e-6) if mu < 0.5 else np.inf


@njit(cache=True, fastmath=_FAST)
def _finite_rows(rows):
    """Whether ``rows`` (``[in, H]``) are finite: their sum is exactly when they are (float32
    values cannot overflow a float64 sum), and in any order it is one vectorised pass over the
    flat rows (a view where they are contiguous)."""
    flat = rows.ravel()
    total = 0.0
    for i in range(flat.shape[0]):
        total += np.float64(flat[i])
    return np.isfinite(total)


@njit(cache=True)
def _finite_output(k, b1, w2, b2):
    """Whether seed ``k``'s first bias and output layer (none for a linear network) are
    finite."""
    for j in range(b1.shape[1]):
        if not np.isfinite(b1[k, j]):
            return False
    for a in range(w2.shape[1]):
        if not np.isfinite(b2[k, a]):
            return False
        for j in range(w2.shape[2]):
            if not np.isfinite(w2[k, a, j]):
                return False
    return True
