"""Draws of many numpy Generators in one compiled call, bit for bit what each would draw.

A batch of K seeds draws from K generators, one per seed; looping over them in Python costs
about 10 microseconds per generator and call, more than the draws. These functions make the
same draws in numba, calling each generator's own bit generator through its C interface
(``BitGenerator.ctypes``), with numpy's algorithms: Lemire's bounded integers for
``integers(0, high, size)`` (numpy's ``random_bounded_uint64_fill`` for a range below 2^32)
and ``next_double`` for ``random(size)``. The generators' states advance exactly as numpy's
calls would advance them, so the draws that follow are the same too. Where that does not hold
(generators of mixed bit-generator types, bounds past 2^32) the functions call numpy.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit

_UINT32_SPAN = 2**32


def bit_generator_interfaces(rngs: Sequence[np.random.Generator]):
    """The bit generators' C functions (shared by one type) and each one's state address, or
    ``None`` where they are not all of one type. Kept for the generators last asked about (with
    them, so that their states stay where the addresses point)."""
    key = tuple(rngs)
    kept = _INTERFACES.get(key)
    if kept is not None:
        return kept
    kinds = {type(rng.bit_generator) for rng in rngs}
    if len(kinds) != 1:
        return None
    first = rngs[0].bit_generator.ctypes
    states = np.fromiter(
        (rng.bit_generator.ctypes.state_address for rng in rngs), dtype=np.uint64, count=len(rngs)
    )
    if len(_INTERFACES) >= 64:
        _INTERFACES.clear()
    _INTERFACES[key] = kept = (first.next_uint32, first.next_double, states)
    return kept


#: :func:`bit_generator_interfaces` of recent tuples of generators.
_INTERFACES: dict[tuple, tuple] = {}


def integers_below(rngs: Sequence[np.random.Generator], highs: np.ndarray, size: int) -> np.ndarray:
    """``[K, size]``: row k is ``rngs[k].integers(0, highs[k], size=size)`` (int64).

    :param rngs: K generators.
    :param highs: K exclusive upper bounds, each at least 1.
    :param size: draws per generator.
    """
    highs = np.asarray(highs, dtype=np.int64)
    interfaces = bit_generator_interfaces(rngs)
    if interfaces is None or highs.min(initial=1) < 1 or highs.max(initial=1) > _UINT32_SPAN:
        pairs = zip(rngs, highs, strict=True)
        return np.stack([rng.integers(0, high, size=size) for rng, high in pairs])
    next_uint32, _, states = interfaces
    out = np.empty((len(rngs), size), dtype=np.int64)
    fill_integers_below(next_uint32, states, highs, out)
    return out


def uniforms(rngs: Sequence[np.random.Generator], count: int) -> np.ndarray:
    """``[K, count]``: row k is ``rngs[k].random(count)``.

    :param rngs: K generators.
    :param count: draws per generator.
    """
    interfaces = bit_generator_interfaces(rngs)
    if interfaces is None:
        return np.stack([rng.random(count) for rng in rngs])
    _, next_double, states = interfaces
    out = np.empty((len(rngs), count), dtype=np.float64)
    _uniforms(next_double, states, out)
    return out


@njit(cache=True)
def fill_integers_below(next_uint32, states, highs, out):
    """:func:`integers_below` for compiled callers, into ``out [K, size]`` (``states`` and
    ``next_uint32`` from :func:`bit_generator_interfaces`, each high in ``[1, 2^32]``): numpy's
    ``random_bounded_uint64_fill`` with ``off = 0`` and ``rng = high - 1 < 2^32``: Lemire's method
    on 32-bit draws (``buffered_bounded_lemire_uint32``), or one 32-bit draw where ``rng = 2^32 -
    1``, or nothing drawn where ``rng = 0``."""
    mask = np.uint64(0xFFFFFFFF)
    for k in range(states.shape[0]):
        state = states[k]
        span = np.uint64(highs[k] - 1)
        for i in range(out.shape[1]):
            if span == 0:
                out[k, i] = 0
            elif span == mask:
                out[k, i] = np.int64(next_uint32(state))
            else:
                exclusive = span + np.uint64(1)
                m = np.uint64(next_uint32(state)) * exclusive
                leftover = m & mask
                if leftover < exclusive:
                    threshold = (mask - span) % exclusive
                    while leftover < threshold:
                        m = np.uint64(next_uint32(state)) * exclusive
                        leftover = m & mask
                out[k, i] = np.int64(m >> np.uint64(32))


@njit(cache=True)
def _uniforms(next_double, states, out):
    for k in range(states.shape[0]):
        state = states[k]
        for i in range(out.shape[1]):
            out[k, i] = next_double(state)
