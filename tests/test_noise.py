"""The noise estimate (engine/noise.py) and the progressive-bake rules
(engine/progressive.py), on synthetic photon maps whose noise is known exactly.

Synthetic scene: one flat chart of W x W texels, 1 m^2 each, N photons of equal flux
landing uniformly (so E[G] = total flux / total area at every texel, also where the kernel
is cut by the chart edge: the gather is area-weighted). Per interior texel the photon
count is Poisson with mean lam = N / W^2, and the gathered irradiance has relative
variance 1 / (lam * effective_texels(N)) (gather.effective_texels), which the estimate
must recover from the two halves alone."""
import math

import numpy as np
import pytest

from photon_gather.gpu_passes import gather as gather_mod
from photon_gather.engine import noise
from photon_gather.engine import progressive
from photon_gather.gpu_passes.texel_maps import TexelMaps

W = 128
SHAPE = "EPANECHNIKOV"


def flat_maps(width=W, ids=None):
    sid = np.ones((width, width), np.int32) if ids is None else ids
    normal = np.zeros((width, width, 3), np.float32)
    normal[..., 2] = 1.0
    return TexelMaps(surface_id=sid, normal=normal, position=np.zeros((width, width, 3)),
                     area=np.ones((width, width)), coverage=np.ones((width, width), np.float32),
                     method_used="NUMPY")


def photon_maps(rng, photons, fraction_a, width=W, flux_total=1000.0):
    """(flux, flux_a, n_a): equal-flux photons at uniform random texels, half A a random
    share ``fraction_a`` of them."""
    texel = rng.integers(0, width * width, size=photons)
    in_a = rng.random(photons) < fraction_a
    per = flux_total / photons
    flux = np.bincount(texel, minlength=width * width).astype(np.float64) * per
    flux_a = np.bincount(texel[in_a], minlength=width * width).astype(np.float64) * per
    grey = lambda m: np.repeat(m.reshape(width, width, 1), 3, axis=2)  # noqa: E731
    return grey(flux), grey(flux_a).astype(np.float32), int(in_a.sum())


def interior_rmse(irradiance, mean, maps):
    inside = noise.interior_texels(maps.surface_id)
    return float(np.sqrt(np.mean((irradiance[inside][:, 0] - mean) ** 2)) / mean)


def test_gather_at_is_the_numpy_gather_at_those_texels():
    rng = np.random.default_rng(1)
    ids = np.ones((40, 40), np.int32)
    ids[:, 20:] = 2
    ids[5:9, 5:9] = 0
    maps = flat_maps(40, ids)
    maps.normal[10:20, :, :] = (0.0, 0.6, 0.8)  # a crease: some neighbours fail 0.9
    flux = rng.random((40, 40, 3))
    area = rng.uniform(0.5, 1.5, (40, 40))
    full = gather_mod.gather_numpy(flux, area, ids, maps.normal, 3, 0.9, SHAPE)
    ys, xs = rng.integers(0, 40, 300), rng.integers(0, 40, 300)
    at = gather_mod.gather_numpy_at(flux, area, ids, maps.normal, 3, 0.9, SHAPE, ys, xs)
    # gather_numpy returns float32: compare at float32 precision.
    np.testing.assert_allclose(at, full[ys, xs], rtol=1e-6, atol=1e-7)


def test_interior_texels():
    ids = np.zeros((6, 7), np.int32)
    ids[1:5, 1:6] = 3
    ids[1:5, 5] = 4  # another chart touching on the right
    inside = noise.interior_texels(ids)
    expected = np.zeros_like(inside)
    expected[2:4, 2:4] = True  # 8 neighbours all id 3
    assert np.array_equal(inside, expected)


@pytest.mark.parametrize("fraction_a", [0.5, 0.3])
@pytest.mark.parametrize("radius", [1, 3])
def test_estimate_recovers_the_known_noise(fraction_a, radius):
    """Over 8 replicas the estimate's mean is within 4 % of the exact relative noise
    1/sqrt(lam * effective_texels); the measured RMSE of the same maps around the exact
    level agrees too. Each replica's estimate averages ~16k texels whose kernels overlap
    (~(2N+1)^2 / effective_texels ~ 2 apart for these kernels): its relative spread is
    ~sqrt(2 / (16k / 2)) / 2 ~ 1 %, so the mean of 8 has ~0.4 %, and the Poisson model is
    exact up to the multinomial correction (1 - 1/W^2). 4 % is ten sigmas: it catches a
    factor f(1-f) or a missing sqrt (errors of 20 % and more), never chance."""
    photons = 400_000
    lam = photons / W ** 2
    exact = 1.0 / math.sqrt(lam * gather_mod.effective_texels(radius, SHAPE))
    maps = flat_maps()
    rng = np.random.default_rng(7 + radius)
    estimates, measured = [], []
    for _ in range(8):
        flux, flux_a, n_a = photon_maps(rng, photons, fraction_a)
        irradiance = gather_mod.gather_numpy(flux, maps.area, maps.surface_id, maps.normal,
                                             radius, 0.9, SHAPE).astype(np.float64)
        est = noise.estimate([(flux, flux_a, maps, irradiance)], n_a / photons, radius, 0.9,
                             SHAPE, seed=0, sample=W * W)
        estimates.append(est.relative)
        measured.append(interior_rmse(irradiance, 1000.0 / W ** 2, maps))
    assert np.mean(estimates) == pytest.approx(exact, rel=0.04)
    assert np.mean(measured) == pytest.approx(exact, rel=0.04)


def test_sampled_estimate_matches_the_full_one():
    """The default sample (8192 of 16384 interior texels) estimates the variance to
    ~sqrt(2/4096) ~ 2 % (one sigma, kernels overlap), the std to ~1 %: within 5 %."""
    rng = np.random.default_rng(3)
    maps = flat_maps()
    flux, flux_a, n_a = photon_maps(rng, 300_000, 0.5)
    irradiance = gather_mod.gather_numpy(flux, maps.area, maps.surface_id, maps.normal, 2,
                                         0.9, SHAPE).astype(np.float64)
    groups = [(flux, flux_a, maps, irradiance)]
    full = noise.estimate(groups, n_a / 300_000, 2, 0.9, SHAPE, sample=W * W)
    sampled = noise.estimate(groups, n_a / 300_000, 2, 0.9, SHAPE)
    assert sampled.texels == noise.SAMPLE_TEXELS < full.texels
    assert sampled.relative == pytest.approx(full.relative, rel=0.05)


def test_estimate_pools_images_by_texel():
    """Two images of one bake pool into one figure: an image with twice the noise
    variance and as many texels gives the root of the mean variance."""
    rng = np.random.default_rng(5)
    maps = flat_maps(64)
    parts = []
    for photons in (200_000, 100_000):  # same flux: half the photons, twice the variance
        flux, flux_a, n_a = photon_maps(rng, photons, 0.5, width=64)
        g = gather_mod.gather_numpy(flux, maps.area, maps.surface_id, maps.normal, 2, 0.9,
                                    SHAPE).astype(np.float64)
        parts.append(((flux, flux_a, maps, g), n_a / photons))
    one = [noise.estimate([p], f, 2, 0.9, SHAPE, sample=10 ** 6).relative for p, f in parts]
    # Half A is ~half of each image, so one fraction serves both.
    both = noise.estimate([p for p, _ in parts], 0.5, 2, 0.9, SHAPE, sample=10 ** 6).relative
    assert both == pytest.approx(math.sqrt((one[0] ** 2 + one[1] ** 2) / 2), rel=0.02)


def test_estimate_is_none_where_nothing_can_be_measured():
    maps = flat_maps(32)
    zero = np.zeros((32, 32, 3))
    assert noise.estimate([(zero, zero, maps, zero)], 0.5, 1, 0.9, SHAPE) is None
    flux = np.ones((32, 32, 3))
    assert noise.estimate([(flux, flux, maps, flux)], 1.0, 1, 0.9, SHAPE) is None
    empty = flat_maps(32, np.zeros((32, 32), np.int32))
    assert noise.estimate([(flux, flux / 2, empty, flux)], 0.5, 1, 0.9, SHAPE) is None


def test_photons_for_noise():
    assert noise.photons_for_noise(100_000, 0.04, 0.02) == 400_000
    assert noise.photons_for_noise(100_000, 0.01, 0.02) == 25_000
    assert noise.photons_for_noise(100_000, None, 0.02) == 100_000


# ---------------------------------------------------------------------- progressive rules

def test_first_round():
    assert progressive.first_round("PHOTONS", 3_000_000, 16) == 3_000_000
    assert progressive.first_round("NOISE", 3_000_000, 16) == progressive.NOISE_PILOT
    # TIME: one chunk per process, so the pilot's rate is that of every core at work.
    assert progressive.first_round("TIME", 3_000_000, 16, chunk=65_536) == 16 * 65_536
    assert progressive.first_round("TIME", 1000, 2) == 1000


def test_next_noise_round():
    done = 131_072
    # 8 % -> 2 %: 16x the photons, 20 % margin.
    photons, why = progressive.next_noise_round(done, 10 ** 9, 0.08, 0.02, 1)
    assert why == "" and photons == int(done * 16 * 1.2) - done
    # Just above the target (the prediction is 1.01 x 1.2 < 1.25): at least 1.25x the
    # photons so far.
    photons, _ = progressive.next_noise_round(done, 10 ** 9, 0.0201, 0.02, 1)
    assert photons == int(done * 1.25) - done
    # The cap bounds the round, then stops the bake.
    photons, _ = progressive.next_noise_round(done, 1_000_000, 0.08, 0.02, 1)
    assert photons == 1_000_000 - done
    assert progressive.next_noise_round(1_000_000, 1_000_000, 0.03, 0.02, 2) == (0, "cap")
    assert progressive.next_noise_round(done, 10 ** 9, 0.019, 0.02, 1) == (0, "target")
    assert progressive.next_noise_round(done, 10 ** 9, 0.05, 0.02,
                                        progressive.MAX_ROUNDS) == (0, "rounds")
    assert progressive.next_noise_round(done, 10 ** 9, None, 0.02, 1) == (0, "unmeasured")


def test_next_time_round():
    # 131072 photons in 1.31072 s = 100k photons/s; 10 s budget, 2 s gone, 1 s reserved.
    photons = progressive.next_time_round(131_072, 10 ** 9, 10.0, 2.0, 1.31072, 1.0, 1)
    assert photons == pytest.approx(100_000 * 7.0 * 0.95, abs=1)
    assert progressive.next_time_round(131_072, 200_000, 10.0, 2.0, 1.31072, 1.0, 1) == 200_000 - 131_072
    # Out of time, or a round too small to be worth its gather.
    assert progressive.next_time_round(131_072, 10 ** 9, 10.0, 9.5, 1.31072, 1.0, 1) == 0
    assert progressive.next_time_round(1_000_000, 10 ** 9, 10.0, 9.0, 10.0, 0.5, 2) == 0
    assert progressive.next_time_round(131_072, 10 ** 9, 100.0, 2.0, 1.31072, 1.0,
                                       progressive.MAX_ROUNDS) == 0


def test_near_black_texels_do_not_blow_the_figure_up():
    """A lightmap of level 1 with 3 % absolute noise per texel where 1 % of the texels
    read ~0 (a corner the denoiser left near black): their noise counts against the
    floor, DARK_SHARE of the mean level (as the surface gather aims its target), not
    against ~0. The figure is the RMS of sigma / max(level, floor); without the floor
    it reads (0.03 / 1e-4) x sqrt(1 %) = 30 instead of ~3 %."""
    rng = np.random.default_rng(4)
    n = 256
    level = np.ones((n, n))
    dark = rng.random((n, n)) < 0.01
    level[dark] = 1e-4
    sigma = 0.03
    # Each half scaled to a whole bake has twice the bake's variance (f = 1/2).
    d_a = level + math.sqrt(2) * sigma * rng.standard_normal((n, n))
    d_b = level + math.sqrt(2) * sigma * rng.standard_normal((n, n))
    keep = np.ones((n, n), bool)
    est = noise.relative_noise_rms([(level, d_a, d_b, keep)], 0.5)
    floor = noise.DARK_SHARE * level.mean()
    share = dark.mean()
    expected = math.sqrt((1 - share) * sigma ** 2 + share * (sigma / floor) ** 2)
    # 65k texels, each a chi-square of one degree of freedom: the mean's relative error
    # is ~ sqrt(2 / 65k) = 0.6 %, half that on the square root; 3 % is ~10 sigma.
    assert est.relative == pytest.approx(expected, rel=0.03)
    assert est.relative < 0.04
    assert np.array_equal(noise.noise_level(level, keep)[~dark], level[~dark])
