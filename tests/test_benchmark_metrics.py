"""The benchmark's metric (benchmarks/metrics.py) on fields whose error is known: the
relative RMSE of a known perturbation, the reference-noise subtraction, and the
time-to-error interpolation. The benchmark's timings are not tested."""
import importlib.util
import math
import pathlib

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load_metrics():
    # benchmarks/ is not a package (nor part of the add-on): load the module by path.
    spec = importlib.util.spec_from_file_location("photon_gather_bench_metrics",
                                                  ROOT / "benchmarks" / "metrics.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


metrics = _load_metrics()


def smooth_field(shape=(256, 256), seed=0):
    """A positive, non-uniform 'lightmap': a smooth gradient plus a bright blob, with a
    ring of uncovered texels (zeros) around it, like a chart in an atlas."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w]).reshape(2, 1, 1)
    field = 0.2 + 0.5 * x + 0.3 * np.exp(-((x - 0.6) ** 2 + (y - 0.4) ** 2) / 0.02)
    covered = np.zeros(shape, dtype=bool)
    covered[8:-8, 8:-8] = True
    field = np.where(covered, field, 0.0)
    return field, covered


# --------------------------------------------------------------------------------------
# Known perturbations: exact values

def test_uniform_field_scaled_by_one_plus_e_has_rmse_e_exactly():
    ref = np.full((64, 64), 0.37)
    covered = np.ones(ref.shape, dtype=bool)
    for e in (0.01, 0.05, -0.2):
        result = ref * (1 + e)
        assert metrics.relative_rmse(result, ref, covered) == pytest.approx(abs(e), rel=1e-12)
        assert metrics.energy_ratio(result, ref, covered) == pytest.approx(1 + e, rel=1e-12)
        assert metrics.bias_part(result, ref, covered) == pytest.approx(abs(e), rel=1e-9)


def test_scaled_non_uniform_field_and_constant_offset():
    ref, covered = smooth_field()
    f = ref[covered]
    e = 0.05
    # r = f (1 + e): RMSE = e * rms(f) / mean(f) exactly (e only where f is uniform).
    expected = e * math.sqrt(np.mean(f ** 2)) / np.mean(f)
    assert metrics.relative_rmse(ref * (1 + e), ref, covered) == pytest.approx(expected, rel=1e-12)
    # r = f + c: RMSE = |c| / mean(f); the uncovered texels (0 + c) must not count.
    c = 0.01
    assert metrics.relative_rmse(ref + c, ref, covered) == pytest.approx(c / np.mean(f), rel=1e-12)
    assert metrics.bias_part(ref + c, ref, covered) == pytest.approx(c / np.mean(f), rel=1e-9)
    # An exact result has error 0 and energy ratio 1.
    assert metrics.relative_rmse(ref, ref, covered) == 0.0
    assert metrics.energy_ratio(ref, ref, covered) == 1.0


def test_rgb_values_pool_texels_and_channels():
    ref, covered = smooth_field((32, 32))
    rgb = np.stack([ref, 0.5 * ref, 2 * ref], axis=-1)
    expected = 0.1 * math.sqrt(np.mean(rgb[covered] ** 2)) / np.mean(rgb[covered])
    assert metrics.relative_rmse(rgb * 1.1, rgb, covered) == pytest.approx(expected, rel=1e-12)


def test_gaussian_noise_of_sigma_s_gives_s_over_mean():
    ref, covered = smooth_field((512, 512))
    n = int(covered.sum())
    s = 0.03
    rng = np.random.default_rng(1)
    result = ref + rng.normal(0.0, s, ref.shape)
    measured = metrics.relative_rmse(result, ref, covered)
    expected = s / ref[covered].mean()
    # mean of n squared N(0, s^2) draws: relative std sqrt(2/n), so the RMSE's relative
    # std is sqrt(1/(2n)) (0.14 % here); allow 5 of them.
    assert measured == pytest.approx(expected, rel=5 * math.sqrt(1 / (2 * n)))
    # The noise is unbiased: the error of the mean is ~s/sqrt(n)/mean, far below the RMSE.
    assert metrics.bias_part(result, ref, covered) < 5 * s / math.sqrt(n) / ref[covered].mean()


# --------------------------------------------------------------------------------------
# The reference's own noise: estimated from two half references and subtracted

def half_references(truth, covered, sigma, seed):
    rng = np.random.default_rng(seed)
    a = truth + rng.normal(0.0, sigma, truth.shape)
    b = truth + rng.normal(0.0, sigma, truth.shape)
    return a, b


def test_reference_noise_var_estimates_the_full_references_variance():
    truth, covered = smooth_field((512, 512))
    n = int(covered.sum())
    sigma = 0.05
    a, b = half_references(truth, covered, sigma, seed=2)
    var = metrics.reference_noise_var(a, b, covered)
    # (A + B) / 2 has variance sigma^2 / 2; the estimate's relative std is sqrt(2/n).
    assert var == pytest.approx(sigma ** 2 / 2, rel=5 * math.sqrt(2 / n))
    # ... which is what the full reference's actual noise is.
    actual = np.mean(((a + b) / 2 - truth)[covered] ** 2)
    assert var == pytest.approx(actual, rel=5 * math.sqrt(2 / n))


def test_noise_subtraction_leaves_an_exact_result_at_zero():
    truth, covered = smooth_field((512, 512))
    n = int(covered.sum())
    mean = truth[covered].mean()
    sigma = 0.1 * mean  # a noisy reference: 10 % per half, 7 % for the full reference
    a, b = half_references(truth, covered, sigma, seed=3)
    ref = (a + b) / 2
    var = metrics.reference_noise_var(a, b, covered)
    raw = metrics.relative_rmse(truth, ref, covered)
    corrected = metrics.relative_rmse(truth, ref, covered, reference_noise_var=var)
    # Without the correction the exact result shows the reference's noise, sigma/sqrt(2).
    assert raw == pytest.approx(sigma / math.sqrt(2) / mean, rel=0.01)
    # With it: the corrected MSE is mean(n_a * n_b) (the cross term of the two halves'
    # noise), zero-mean with std sigma^2 / sqrt(n). So the corrected relative RMSE is at
    # most sqrt(4 sigma^2 / sqrt(n)) / mean = 2 (sigma / mean) n^(-1/4) (4 standard
    # deviations): 0.9 % of the mean here (n = 246k), against 7 % uncorrected.
    bound = math.sqrt(4 * sigma ** 2 / math.sqrt(n)) / mean
    assert corrected <= bound, (corrected, bound, raw)
    assert bound < raw / 5


def test_noise_subtraction_recovers_the_results_own_error():
    truth, covered = smooth_field((512, 512))
    n = int(covered.sum())
    mean = truth[covered].mean()
    sigma_ref, sigma_res = 0.08 * mean, 0.04 * mean  # the reference noisier than the result
    a, b = half_references(truth, covered, sigma_ref, seed=4)
    result = truth + np.random.default_rng(5).normal(0.0, sigma_res, truth.shape)
    var = metrics.reference_noise_var(a, b, covered)
    corrected = metrics.relative_rmse(result, (a + b) / 2, covered, reference_noise_var=var)
    raw = metrics.relative_rmse(result, (a + b) / 2, covered)
    # True error 4 %; the raw figure is sqrt(4^2 + 8^2/2) = 6.9 %.
    assert raw == pytest.approx(math.sqrt(0.04 ** 2 + 0.08 ** 2 / 2), rel=0.01)
    # Corrected: the MSE estimate's std is ~ sqrt(2/n) (sigma_res^2 + sigma_ref^2) at this
    # size, a relative error of a few 0.1 % on the RMSE; allow 2 %.
    assert corrected == pytest.approx(0.04, rel=0.02)


def test_correction_never_goes_negative():
    truth, covered = smooth_field((64, 64))
    # A reference variance larger than the raw MSE: clamp at 0, not a NaN.
    assert metrics.relative_rmse(truth * 1.001, truth, covered, reference_noise_var=1.0) == 0.0


# --------------------------------------------------------------------------------------
# Time to reach an error, along the measured curve

def test_time_to_error_is_exact_on_a_power_law():
    # Monte Carlo: error ~ c / sqrt(t). A straight line in log-log, so the log-log
    # interpolation between the bracketing points is exact.
    c = 0.8
    times = [0.5 * 2 ** k for k in range(10)]
    errors = [c / math.sqrt(t) for t in times]
    for target in (0.3, 0.1, 0.05):
        expected = (c / target) ** 2
        assert metrics.time_to_error(times, errors, target) == pytest.approx(expected, rel=1e-12)
    # Another slope (a biased method converging as t^-1/3), points out of order.
    times = [7.0, 1.0, 30.0, 3.0, 90.0]
    errors = [0.4 * t ** (-1 / 3) for t in times]
    assert metrics.time_to_error(times, errors, 0.15) == pytest.approx((0.4 / 0.15) ** 3, rel=1e-12)


def test_time_to_error_when_never_or_always_reached():
    times = [1.0, 2.0, 4.0]
    # A curve that levels off above the target (bias) never reaches it.
    assert metrics.time_to_error(times, [0.2, 0.1, 0.08], 0.05) is None
    assert metrics.time_to_error([], [], 0.05) is None
    # Already below at the fastest point: that point's time (an upper bound).
    assert metrics.time_to_error(times, [0.04, 0.03, 0.02], 0.05) == 1.0
    # A noisy curve: the first crossing counts.
    t = metrics.time_to_error([1, 2, 4, 8], [0.1, 0.04, 0.06, 0.03], 0.05)
    assert 1 < t < 2


def test_extrapolated_time_to_error_continues_at_the_monte_carlo_rate():
    times = [1.0, 4.0, 16.0]
    errors = [0.4 / math.sqrt(t) for t in times]  # ends at 0.1, above the target
    assert metrics.time_to_error(times, errors, 0.05) is None
    # From (16 s, 0.1) at error ~ t^-1/2: 0.05 at 64 s.
    assert metrics.extrapolated_time_to_error(times, errors, 0.05) == pytest.approx(64.0, rel=1e-12)
    assert metrics.extrapolated_time_to_error(times, errors, 0.05, exponent=1.0) == \
        pytest.approx(32.0, rel=1e-12)
    assert metrics.extrapolated_time_to_error([], [], 0.05) is None


def test_equal_time_losses_finds_exactly_the_crossing():
    # Reference error 1/sqrt(t); a curve 0.5/sqrt(t) is lower everywhere, and one that is
    # 2x higher before t = 10 s and 0.5x after is worse exactly on [1, 10).
    ref = [(t, t ** -0.5) for t in (0.5, 1, 2, 5, 10, 20, 50, 100)]
    better = [(t, 0.5 * t ** -0.5) for t in (1, 3, 30, 100)]
    losses, compared = metrics.equal_time_losses(ref, [better], t_min=1.0)
    assert compared == 40 and losses == []
    crossing = [(t, (2.0 if t < 10 else 0.5) * t ** -0.5) for t in (1, 2, 5, 9.99, 10, 20, 100)]
    losses, _ = metrics.equal_time_losses(ref, [crossing], t_min=1.0)
    assert losses and all(1.0 <= t < 10.0 for t, _, _ in losses)
    assert max(t for t, _, _ in losses) > 8.0  # found right up to the crossing


# --------------------------------------------------------------------------------------
# Is the noise estimate honest: the summary of est. noise / measured error

def test_ratio_summary_median_and_range_skipping_unusable_pairs():
    # 0.05/0.05 = 1, 0.03/0.04 = 0.75, 0.10/0.08 = 1.25; a missing estimate (an old
    # results.json, or a black lightmap), a measured error clamped to 0 and a NaN have no
    # ratio and must not count. Plain float division: exact to rounding (1e-12).
    est = [0.05, 0.03, 0.10, None, 0.02, float("nan")]
    measured = [0.05, 0.04, 0.08, 0.10, 0.0, 0.05]
    s = metrics.ratio_summary(est, measured)
    assert s["n"] == 3
    assert s["median"] == pytest.approx(1.0, rel=1e-12)
    assert s["min"] == pytest.approx(0.75, rel=1e-12)
    assert s["max"] == pytest.approx(1.25, rel=1e-12)
    # An even count: the median is the mean of the middle two, (0.75 + 1.0) / 2.
    s = metrics.ratio_summary([0.05, 0.03, 0.10, 0.01], [0.05, 0.04, 0.08, 0.02])
    assert s["n"] == 4 and s["median"] == pytest.approx(0.875, rel=1e-12)
    assert s["min"] == pytest.approx(0.5, rel=1e-12)
    assert metrics.ratio_summary([None], [0.1]) is None
    assert metrics.ratio_summary([], []) is None


def test_ratio_summary_of_noise_over_noise_plus_blur():
    # What the benchmark expects: the measured error is sqrt(noise^2 + blur^2), the
    # estimate the noise alone, so the ratio is noise / sqrt(noise^2 + blur^2): 1 without
    # blur (the uniform sphere), falling as photons shrink the noise below a fixed blur.
    blur = 0.02
    noise = [0.2, 0.1, 0.05, 0.02, 0.01]
    measured = [math.sqrt(n ** 2 + blur ** 2) for n in noise]
    s = metrics.ratio_summary(noise, measured)
    expected = [n / math.sqrt(n ** 2 + blur ** 2) for n in noise]
    assert s["median"] == pytest.approx(expected[2], rel=1e-12)  # 0.05: 0.928
    assert s["min"] == pytest.approx(1 / math.sqrt(5), rel=1e-12)  # noise = blur / 2
    assert s["max"] == pytest.approx(expected[0], rel=1e-12) and s["max"] < 1.0
    s = metrics.ratio_summary(noise, noise)
    assert s["min"] == s["max"] == pytest.approx(1.0, rel=1e-12)


# --------------------------------------------------------------------------------------
# The headline benchmark's texel bookkeeping and per-surface metrics

def test_reference_noise_var_sd_is_the_spread_of_the_estimate():
    # (A - B)^2 / 4 with A - B ~ N(0, 2 s^2): mean s^2 / 2, variance s^4 / 2, so the
    # estimate's standard error is s^2 / sqrt(2 N); its own relative spread is
    # sqrt(2 / N) (0.3 % at N = 250k), allow 3 %.
    rng = np.random.default_rng(7)
    n, s = 250_000, 0.2
    a, b = rng.normal(1.0, s, n), rng.normal(1.0, s, n)
    assert metrics.reference_noise_var_sd(a, b) == pytest.approx(s ** 2 / math.sqrt(2 * n),
                                                                 rel=0.03)


def test_rasterize_two_triangles_cover_every_centre_and_interpolate_uv():
    w, h = 37, 23
    quad = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], dtype=float)
    tri, bary = metrics.rasterize_uv(quad, w, h)
    assert (tri >= 0).all()
    # Barycentrics reproduce the texel centre's UV exactly (to rounding).
    uv = np.einsum("hwk,hwkc->hwc", bary, quad[tri])
    y, x = np.mgrid[0:h, 0:w]
    np.testing.assert_allclose(uv[..., 0], (x + 0.5) / w, atol=1e-12)
    np.testing.assert_allclose(uv[..., 1], (y + 0.5) / h, atol=1e-12)
    # Below the diagonal u > v is the first triangle (centres on it may go either way).
    u, v = (x + 0.5) / w, (y + 0.5) / h
    assert (tri[u > v + 1e-9] == 0).all() and (tri[u < v - 1e-9] == 1).all()


def test_rasterize_matches_a_brute_force_centre_test():
    # 300 random small and a few large triangles against a per-texel point-in-triangle
    # test of every centre: the same covered set, and each texel's triangle covers it.
    rng = np.random.default_rng(3)
    w = h = 64
    centres = rng.uniform(0, 1, (300, 1, 2))
    tris = centres + rng.normal(0, 0.03, (300, 3, 2))
    tris = np.concatenate([tris, rng.uniform(-0.1, 1.1, (4, 3, 2))])
    tri, _ = metrics.rasterize_uv(tris, w, h)
    y, x = np.mgrid[0:h, 0:w]
    p = np.stack([(x + 0.5) / w, (y + 0.5) / h], axis=-1).reshape(-1, 2)

    def inside(t, pts):
        a, b, c = tris[t]
        def cross(o, q, r):
            return (q[0] - o[0]) * (r[..., 1] - o[1]) - (q[1] - o[1]) * (r[..., 0] - o[0])
        d1, d2, d3 = cross(a, b, pts), cross(b, c, pts), cross(c, a, pts)
        return ((d1 >= 0) & (d2 >= 0) & (d3 >= 0)) | ((d1 <= 0) & (d2 <= 0) & (d3 <= 0))

    any_inside = np.zeros(len(p), dtype=bool)
    for t in range(len(tris)):
        any_inside |= inside(t, p)
    got = tri.reshape(-1)
    # Centres within 1e-9 of an edge are the only ones the two tests may disagree on;
    # random floats put none there.
    np.testing.assert_array_equal(got >= 0, any_inside)
    for i in np.nonzero(got >= 0)[0]:
        assert inside(got[i], p[i:i + 1])[0]


def test_rasterize_a_triangle_between_centres_covers_nothing():
    tri, _ = metrics.rasterize_uv(np.array([[[0.1, 0.1], [0.12, 0.1], [0.1, 0.12]]]), 8, 8)
    assert (tri == -1).all()  # the nearest centre, (0.0625, 0.0625), is outside it
    tri, _ = metrics.rasterize_uv(np.array([[[0, 0], [1, 1], [2, 2]]]), 8, 8)
    assert (tri == -1).all()  # degenerate


def test_surface_errors_and_max_over_median():
    ref = np.zeros((10, 30)) + 2.0
    labels = np.repeat(np.arange(3), 10)[None].repeat(10, axis=0)  # three 10-column strips
    result = ref * np.where(labels == 0, 1.1, np.where(labels == 1, 0.8, 1.05))
    compared = np.ones(ref.shape, dtype=bool)
    compared[:, 28:] = False
    errors = metrics.surface_errors(result, ref, labels, compared)
    assert errors == pytest.approx({0: 0.1, 1: 0.2, 2: 0.05}, rel=1e-12)
    # max / median: 0.2 / 0.1.
    assert metrics.max_over_median(errors) == pytest.approx(2.0, rel=1e-12)
    assert metrics.max_over_median([1.0, 2.0, 3.0, 10.0]) == pytest.approx(4.0, rel=1e-12)
    assert metrics.max_over_median([]) is None
    # An unlit surface (reference mean 0) has no relative error and is left out.
    dark = ref.copy()
    dark[labels == 2] = 0.0
    assert set(metrics.surface_errors(result, dark, labels, compared)) == {0, 1}


def test_surface_errors_subtract_each_surfaces_own_reference_noise():
    # Surface 0's reference is noisy (10 % per half), surface 1's exact; an exact result
    # shows no error on either once each surface's own noise is subtracted (bound as in
    # test_noise_subtraction_leaves_an_exact_result_at_zero: 2 sigma n^-1/4).
    rng = np.random.default_rng(11)
    truth = np.full((200, 400), 1.0)
    labels = (np.arange(400)[None] >= 200).astype(int).repeat(200, axis=0)
    sigma = np.where(labels == 0, 0.1, 0.0)
    a = truth + rng.normal(0, 1, truth.shape) * sigma
    b = truth + rng.normal(0, 1, truth.shape) * sigma
    compared = np.ones(truth.shape, dtype=bool)
    raw = metrics.surface_errors(truth, (a + b) / 2, labels, compared)
    corrected = metrics.surface_errors(truth, (a + b) / 2, labels, compared, a, b)
    n = 200 * 200
    assert raw[0] == pytest.approx(0.1 / math.sqrt(2), rel=0.02) and raw[1] == 0.0
    assert corrected[0] <= 2 * 0.1 * n ** -0.25 and corrected[1] == 0.0


def test_convex_hull_and_polygon_distance():
    pts = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5], [0.2, 0.7], [1, 0.5]])
    hull = metrics.convex_hull_2d(pts)
    assert {tuple(p) for p in hull} == {(0, 0), (1, 0), (1, 1), (0, 1)}
    signed_area = 0.5 * np.sum(hull[:, 0] * np.roll(hull[:, 1], -1)
                               - np.roll(hull[:, 0], -1) * hull[:, 1])
    assert signed_area == pytest.approx(1.0)  # counter-clockwise
    q = np.array([[0.5, 0.5], [1.0, 0.3], [2.0, 0.5], [2.0, 2.0], [-0.25, 0.5], [0.5, -3]])
    d = metrics.convex_polygon_distance(q, hull)
    np.testing.assert_allclose(d, [0, 0, 1.0, math.sqrt(2), 0.25, 3.0], atol=1e-12)
    # A rotated square (45 deg, "radius" 1): distance to the edge along the diagonal.
    diamond = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=float)
    assert metrics.convex_polygon_distance([[1, 1]], diamond)[0] == pytest.approx(
        math.sqrt(0.5), rel=1e-12)


def test_floor_band_masks_split_by_distance_in_texels():
    # A 1 x 1 footprint on a floor of 0.1-wide texels: centres on a 0.1 grid. Under: the
    # centres inside; near: less than 1.5 texels (0.15) outside; the rest outside.
    g = (np.arange(-10, 20) + 0.5) * 0.1
    x, y = np.meshgrid(g, g)
    pts = np.stack([x.ravel(), y.ravel()], axis=1)
    foot = metrics.convex_hull_2d([[0, 0], [1, 0], [1, 1], [0, 1]])
    under, near, outside = metrics.floor_band_masks(pts, [foot], 0.1, band=1.5)
    assert under.sum() == 100  # 10 x 10 centres inside
    # Near: the ring of centres 0.05 and 0.15 away? 0.15 is not < 0.15, so one ring of
    # 0.05 (4 x 10 sides + 4 corners at 0.0707).
    assert near.sum() == 44
    assert (under ^ near ^ outside).all() and not (under & near).any()
    d = metrics.convex_polygon_distance(pts[outside], foot)
    assert d.min() >= 0.15 - 1e-12
    # Two footprints: the union.
    foot2 = foot - 1.0  # the square [-1, 0]^2, also 10 x 10 centres of the grid
    under2, _, _ = metrics.floor_band_masks(pts, [foot, foot2], 0.1)
    assert under2.sum() == 200


def test_linear_time_fit_and_equal_count_ratios():
    t0, k = metrics.linear_time_fit([4, 16, 64, 256], [1.0 + 0.25 * s for s in (4, 16, 64, 256)])
    assert t0 == pytest.approx(1.0, rel=1e-9) and k == pytest.approx(0.25, rel=1e-9)
    with pytest.raises(ValueError):
        metrics.linear_time_fit([8], [1.0])
    r = metrics.equal_count_ratios({1000: 0.2, 4000: 0.1, 9: 0.3}, {1000: 0.1, 4000: 0.1, 7: 1})
    assert r == pytest.approx({1000: 2.0, 4000: 1.0})
    assert metrics.equal_count_ratios({1: 0.1}, {1: 0.0}) == {}


def test_interior_texels_need_all_eight_neighbours():
    covered = np.zeros((8, 9), dtype=bool)
    covered[1:6, 2:8] = True
    covered[3, 4] = False  # a hole: its 8 neighbours lose their interior status
    inner = metrics.interior_texels(covered)
    expected = np.zeros_like(covered)
    expected[2:5, 3:7] = True
    expected[2:5, 3:6] = False  # around the hole (3, 4): rows 2-4, columns 3-5
    assert (inner == expected).all()
    assert not metrics.interior_texels(np.ones((1, 5), dtype=bool)).any()  # image border


def test_unlit_texels_hide_dark_places_not_the_references_luck():
    # A lit field of irradiance 1 with a dark 12 x 12 block, and a reference whose halves
    # are 2 samples each, a sample 5 with probability 0.2 and else 0 (mean 1): a lit
    # texel is 0 in both halves with probability 0.8^4 = 0.41, as dim texels are in a
    # 2 x 16-sample bake of a room lit through its windows.
    rng = np.random.default_rng(3)
    shape = (64, 64)
    covered = np.zeros(shape, dtype=bool)
    covered[2:-2, 2:-2] = True
    dark = np.zeros(shape, dtype=bool)
    dark[20:32, 30:42] = True
    lit = covered & ~dark

    def half():
        samples = np.where(rng.random(shape + (2,)) < 0.2, 5.0, 0.0)
        return np.where(lit, samples.mean(axis=-1), 0.0)

    a, b = half(), half()
    hidden = metrics.unlit_texels(a, b, covered)
    # The dark place is hidden whole, and no lit texel is: a lit 5 x 5 box is all zero
    # with probability 0.41^25 ~ 2e-10.
    assert (hidden == dark).all()
    ref = (a + b) / 2
    kept = covered & ~hidden
    # Mean of the kept lit texels: 1 within 4 sigma (a texel's (A + B) / 2 has variance
    # 1 here; ~3,460 texels: sigma 0.017).
    assert abs(ref[kept].mean() - 1.0) < 0.07
    # Hiding every zero texel instead keeps the lucky ones only: the reference reads
    # 1 / (1 - 0.41) = 1.69x too bright over what is compared.
    naive = covered & ~((a == 0) & (b == 0))
    assert ref[naive].mean() > 1.5
