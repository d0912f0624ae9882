"""Indexing and one-hot encoding of individual action-observation and observation histories.

An action-observation history (AOH) of one agent at timestep t is ``(a_0, o_1, a_1, o_2, ...,
a_{t-1}, o_t)``; there are ``(A * O) ** t`` of them. Its index is mixed radix with the oldest step
the most significant digit: ``idx_{t+1} = idx_t * (A * O) + a * O + o`` and ``idx_0 = 0``.
An observation history (OH) ``(o_1, ..., o_t)`` is indexed the same way with radix ``O``.
A joint AOH (joint OH) index is ``np.ravel_multi_index`` of the individual indices, agent 0 the
most significant digit, as for joint actions in :mod:`sb3_sigma.core.problem`.

Here ``A`` and ``O`` are the numbers of actions and observations of ONE agent.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def n_aoh(A: int, O: int, t: int) -> int:
    """Number of action-observation histories of one agent at timestep ``t``: ``(A*O)**t``."""
    return (A * O) ** t


def n_oh(O: int, t: int) -> int:
    """Number of observation histories of one agent at timestep ``t``: ``O**t``."""
    return O**t


def n_joint_aoh(n_actions: Sequence[int], n_observations: Sequence[int], t: int) -> int:
    """Number of joint AOHs at ``t``: the product over agents of :func:`n_aoh`."""
    return math.prod(n_aoh(A, O, t) for A, O in zip(n_actions, n_observations, strict=True))


def n_joint_oh(n_observations: Sequence[int], t: int) -> int:
    """Number of joint OHs at ``t``: the product over agents of :func:`n_oh`."""
    return math.prod(n_oh(O, t) for O in n_observations)


def extend_aoh(index: int, action: int, observation: int, A: int, O: int) -> int:
    """Index of the AOH ``index`` followed by ``action`` and then ``observation``."""
    return index * (A * O) + action * O + observation


def extend_oh(index: int, observation: int, O: int) -> int:
    """Index of the OH ``index`` followed by ``observation``."""
    return index * O + observation


def decode_aoh(index: int, A: int, O: int, t: int) -> list[tuple[int, int]]:
    """The ``(action, observation)`` pairs of AOH ``index`` at timestep ``t``, oldest first.

    :raises ValueError: ``index`` is not an AOH index at ``t``.
    """
    _check_index(index, n_aoh(A, O, t), "AOH", t)
    pairs = []
    for _ in range(t):
        index, step = divmod(index, A * O)
        pairs.append(divmod(step, O))
    return [(int(a), int(o)) for a, o in reversed(pairs)]


def decode_oh(index: int, O: int, t: int) -> list[int]:
    """The observations of OH ``index`` at timestep ``t``, oldest first.

    :raises ValueError: ``index`` is not an OH index at ``t``.
    """
    _check_index(index, n_oh(O, t), "OH", t)
    observations = []
    for _ in range(t):
        index, o = divmod(index, O)
        observations.append(int(o))
    return observations[::-1]


def aoh_digits(A: int, O: int, t: int) -> np.ndarray:
    """Step digits ``a * O + o`` of every AOH at ``t``, int64 ``[n_aoh, t]``, oldest first."""
    radix = A * O
    indices = np.arange(n_aoh(A, O, t), dtype=np.int64)
    weights = radix ** np.arange(t - 1, -1, -1, dtype=np.int64)
    return (indices[:, None] // weights[None, :]) % radix


def aoh_actions(A: int, O: int, t: int) -> np.ndarray:
    """Actions of every AOH at ``t``, int64 ``[n_aoh, t]``, oldest first."""
    return aoh_digits(A, O, t) // O


def aoh_observations(A: int, O: int, t: int) -> np.ndarray:
    """Observations of every AOH at ``t``, int64 ``[n_aoh, t]``, oldest first."""
    return aoh_digits(A, O, t) % O


def aoh_encoding(A: int, O: int, t: int) -> np.ndarray:
    """One-hot encoding of every AOH at ``t`` in index order, float32 ``[n_aoh, t * (A + O)]``.

    For each past step (oldest first) the columns hold a one-hot action followed by a one-hot
    observation; ``t = 0`` gives shape ``[1, 0]``.
    """
    digits = aoh_digits(A, O, t)
    count = digits.shape[0]
    encoding = np.zeros((count, t, A + O), dtype=np.float32)
    rows = np.arange(count)[:, None]
    steps = np.arange(t)[None, :]
    encoding[rows, steps, digits // O] = 1.0
    encoding[rows, steps, A + digits % O] = 1.0
    return encoding.reshape(count, t * (A + O))


def aoh_to_oh(A: int, O: int, t: int) -> np.ndarray:
    """OH index of every AOH at ``t`` (its actions dropped), int64 ``[n_aoh]``."""
    weights = O ** np.arange(t - 1, -1, -1, dtype=np.int64)
    return aoh_observations(A, O, t) @ weights


def oh_policy_aohs(oh_policy: Sequence[np.ndarray], A: int, O: int, t: int) -> np.ndarray:
    """AOH index reached after each OH at ``t`` when the agent follows a deterministic OH policy.

    :param oh_policy: at least ``t`` int arrays; ``oh_policy[k][oh]`` is the action after OH
        ``oh`` at step ``k``.
    :return: int64 ``[n_oh_t]``: the AOH whose actions are the policy's own.
    """
    aohs = np.zeros(1, dtype=np.int64)
    for k in range(t):
        actions = np.asarray(oh_policy[k], dtype=np.int64)
        step = aohs * (A * O) + actions * O  # [n_oh_k]
        aohs = (step[:, None] + np.arange(O)[None, :]).reshape(-1)
    return aohs


def format_aoh(
    index: int, action_names: Sequence[str], observation_names: Sequence[str], t: int
) -> str:
    """Readable AOH, e.g. ``"listen,hear-left,listen,hear-right"``; the empty AOH is ``"-"``."""
    pairs = decode_aoh(index, len(action_names), len(observation_names), t)
    if not pairs:
        return "-"
    return ",".join(f"{action_names[a]},{observation_names[o]}" for a, o in pairs)


def format_oh(index: int, observation_names: Sequence[str], t: int) -> str:
    """Readable OH, e.g. ``"hear-left,hear-right"``; the empty OH is ``"-"``."""
    observations = decode_oh(index, len(observation_names), t)
    if not observations:
        return "-"
    return ",".join(observation_names[o] for o in observations)


def _check_index(index: int, count: int, what: str, t: int) -> None:
    if not 0 <= index < count:
        raise ValueError(f"{what} index {index} out of range at t={t} (there are {count})")
