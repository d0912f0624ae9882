"""Many generators' draws in one compiled call are numpy's own, bit for bit, and leave each
generator where numpy's calls would."""

import numpy as np
import pytest

from sb3_sigma.core.draws import integers_below, uniforms

BIT_GENERATORS = [np.random.PCG64, np.random.PCG64DXSM, np.random.MT19937, np.random.Philox]


def generators(kind, seeds):
    return [np.random.Generator(kind(seed)) for seed in seeds]


def same(a, b) -> bool:
    """Equal bit-generator states (dicts of numbers and arrays)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[key], b[key]) for key in a)
    return np.array_equal(a, b)


def assert_same_states(ours, theirs):
    for mine, numpy_one in zip(ours, theirs, strict=True):
        assert same(mine.bit_generator.state, numpy_one.bit_generator.state)


@pytest.mark.parametrize("kind", BIT_GENERATORS, ids=lambda kind: kind.__name__)
@pytest.mark.parametrize("n_seeds", [1, 3, 50])
def test_integers_below_are_numpys_and_so_are_the_draws_after_them(kind, n_seeds):
    bounds = np.random.default_rng(n_seeds)
    for limit in (1, 2, 3, 20_000, 2**31, 2**32 - 1, 2**32):  # 1 draws nothing, 2^32 32 bits
        seeds = range(limit % 97, limit % 97 + n_seeds)
        ours, theirs = generators(kind, seeds), generators(kind, seeds)
        highs = np.minimum(bounds.integers(1, limit, size=n_seeds, endpoint=True), limit)
        highs[0] = limit
        drawn = integers_below(ours, highs, 17)
        pairs = zip(theirs, highs, strict=True)
        expected = np.stack([rng.integers(0, high, size=17) for rng, high in pairs])
        assert drawn.dtype == np.int64 and drawn.shape == (n_seeds, 17)
        np.testing.assert_array_equal(drawn, expected)
        assert_same_states(ours, theirs)
        np.testing.assert_array_equal(uniforms(ours, 5), [rng.random(5) for rng in theirs])
        assert_same_states(ours, theirs)


def test_mixed_generators_and_wide_bounds_fall_back_to_numpy():
    ours = [np.random.Generator(np.random.PCG64(1)), np.random.Generator(np.random.MT19937(1))]
    theirs = [np.random.Generator(np.random.PCG64(1)), np.random.Generator(np.random.MT19937(1))]
    highs = np.array([2**40, 5])
    expected = [rng.integers(0, high, size=4) for rng, high in zip(theirs, highs, strict=True)]
    np.testing.assert_array_equal(integers_below(ours, highs, 4), expected)
    np.testing.assert_array_equal(uniforms(ours, 3), [rng.random(3) for rng in theirs])
    assert_same_states(ours, theirs)
    with pytest.raises(ValueError, match="high <= 0"):  # numpy's own error for an empty range
        integers_below(generators(np.random.PCG64, [0, 1]), np.array([3, 0]), 2)
