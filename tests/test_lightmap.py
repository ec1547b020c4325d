"""lightmap.dilate and lightmap.finish: chart growth without bleeding, and E/pi."""
import math

import numpy as np

from photon_gather.engine.lightmap import dilate, finish


def two_charts():
    """Chart 1 (value 1) and chart 2 (value 2) with a 4-texel empty gap between them."""
    height, width = 12, 16
    sid = np.zeros((height, width), dtype=np.int32)
    sid[2:10, 1:6] = 1
    sid[2:10, 10:15] = 2
    values = np.zeros((height, width, 3))
    values[sid == 1] = 1.0
    values[sid == 2] = 2.0
    return values, sid


def test_dilation_never_mixes_charts():
    values, sid = two_charts()
    for iterations in (1, 2, 3, 6):
        grown, new_sid = dilate(values, sid, iterations)
        filled = new_sid != 0
        # Exact: a texel takes the mean of neighbours of one chart, all 1 (or all 2).
        assert np.all((grown[filled] == 1.0) | (grown[filled] == 2.0))
        assert np.all(grown[new_sid == 1] == 1.0) and np.all(grown[new_sid == 2] == 2.0)
        assert np.all(grown[~filled] == 0.0)
    # The gap (columns 6..9) fills after 2 rounds, two columns from each side.
    grown, new_sid = dilate(values, sid, 2)
    assert np.all(new_sid[2:10, 6:10] != 0)
    assert np.all(new_sid[2:10, 6:8] == 1) and np.all(new_sid[2:10, 8:10] == 2)


def test_front_grows_one_texel_per_round():
    sid = np.zeros((9, 9), dtype=np.int32)
    sid[4, 4] = 3
    values = np.full((9, 9, 1), 0.0)
    values[4, 4] = 5.0
    for rounds in range(5):
        _, new_sid = dilate(values, sid, rounds)
        yy, xx = np.nonzero(new_sid)
        # 8-neighbour growth: the filled set is the Chebyshev ball of radius `rounds`.
        assert np.max(np.maximum(abs(yy - 4), abs(xx - 4))) == rounds
        assert len(yy) == (2 * rounds + 1) ** 2


def test_edge_texel_takes_the_edge_mean():
    rng = np.random.default_rng(0)
    sid = np.zeros((6, 7), dtype=np.int32)
    sid[1:5, 1:4] = 1
    values = np.zeros((6, 7, 3))
    values[sid == 1] = rng.uniform(0, 1, size=(int((sid == 1).sum()), 3))
    grown, new_sid = dilate(values, sid, 1)
    # Texel (2, 4), right of the chart's edge column 3: neighbours (1..3, 3) are filled.
    expected = values[1:4, 3].mean(axis=0)
    # Tolerance: a mean of three float64 numbers, a few ulp.
    np.testing.assert_allclose(grown[2, 4], expected, rtol=1e-14)
    # Corner texel (0, 0) touches only (1, 1).
    np.testing.assert_allclose(grown[0, 0], values[1, 1], rtol=1e-14)
    assert new_sid[2, 4] == 1 and new_sid[0, 0] == 1
    # Covered texels are untouched (exactly), and so are the inputs.
    np.testing.assert_array_equal(grown[sid == 1], values[sid == 1])
    assert (sid != 0).sum() == 12


def test_gap_texel_uses_smallest_id_only():
    sid = np.array([[5, 0, 2]], dtype=np.int32)
    values = np.array([[[10.0], [0.0], [20.0]]])
    grown, new_sid = dilate(values, sid, 1)
    assert new_sid[0, 1] == 2 and grown[0, 1, 0] == 20.0  # exact copy of chart 2


def test_finish_divides_by_pi():
    values, sid = two_charts()
    irradiance = values * np.array([3.0, 1.0, 0.5])
    image = finish(irradiance, sid, 0)
    assert image.shape == (12, 16, 4) and image.dtype == np.float32
    expected = (irradiance / math.pi).astype(np.float32)
    # Exact: the same float64 division, then one rounding to float32.
    np.testing.assert_array_equal(image[..., :3], expected)
    assert np.all(image[..., 3] == 1.0)
    grown = finish(irradiance, sid, 1)
    np.testing.assert_array_equal(grown[sid != 0, :3], expected[sid != 0])
    assert np.all(grown[2:10, 6, :3] == expected[2, 5])   # one round reached column 6
    assert np.all(grown[:, 7:9, :3] == 0.0)               # never reached: rgb 0
    assert np.all(grown[..., 3] == 1.0)
