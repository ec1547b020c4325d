"""photon_textures.accumulate: exact float64 binning of photon flux per texel."""
import math

import numpy as np
import pytest

from photon_gather.engine.photon_textures import accumulate


def test_ten_million_photons_sum_exactly():
    rng = np.random.default_rng(1)
    n = 10_000_000
    width, height = 2, 2
    index = rng.integers(0, 4, size=n, dtype=np.int64)
    # Random flux (not one constant) so the rounding errors of a sum are random, as
    # they are for real photons.
    flux = rng.uniform(0.5e-6, 1.5e-6, size=(n, 3))
    result = accumulate(index, flux, width, height)
    assert result.shape == (2, 2, 3) and result.dtype == np.float64
    worst32 = 0.0
    for texel in range(4):
        mask = index == texel
        y, x = divmod(texel, width)
        for channel in range(3):
            column = flux[mask, channel]
            exact = math.fsum(column)
            # Tolerance: float64 sequential summation of ~2.5 M random terms errs by
            # ~eps * sqrt(n) ~ 2e-13 relative (1e-12 leaves 5x margin).
            assert abs(result[y, x, channel] - exact) <= 1e-12 * exact
            if channel == 0:
                # Contrast: a float32 running sum (what a GPU atomic add / additive
                # blend does) of the same photons.
                running32 = np.cumsum(column.astype(np.float32), dtype=np.float32)[-1]
                worst32 = max(worst32, abs(float(running32) - exact) / exact)
    # float32 has eps 6e-8 and stalls once the sum is 2^24 photons' worth, so its
    # error at 2.5 M terms is far above 1e-12 (measured 8e-4 here); >1e-6 is safe.
    assert worst32 > 1e-6


def test_negative_indices_ignored_and_layout():
    width, height = 3, 2
    index = np.array([0, 5, -1, 4, 5, -7], dtype=np.int64)
    flux = np.arange(18, dtype=np.float64).reshape(6, 3)
    result = accumulate(index, flux, width, height)
    expected = np.zeros((height, width, 3))
    expected[0, 0] = flux[0]
    expected[1, 2] = flux[1] + flux[4]  # index 5 = y 1, x 2
    expected[1, 1] = flux[3]            # index 4 = y 1, x 1
    # Tolerance: sums of two small integers are exact in float64.
    np.testing.assert_array_equal(result, expected)


def test_out_accumulates_in_place():
    out = np.ones((2, 2, 3))
    index = np.array([3, 3])
    flux = np.full((2, 3), 0.25)
    returned = accumulate(index, flux, 2, 2, out=out)
    assert returned is out
    # Tolerance: 1 + 0.25 + 0.25 is exact in binary floating point.
    assert out[1, 1].tolist() == [1.5, 1.5, 1.5]
    assert out[0, 0].tolist() == [1.0, 1.0, 1.0]


def test_index_outside_image_is_refused():
    with pytest.raises(ValueError):
        accumulate(np.array([4]), np.ones((1, 3)), 2, 2)
