"""The learned denoiser (engine/denoise.py, issue 16): OIDN's RTLightmap filter on
the ungathered photon map, chart by chart, each chart's level kept.

Engine tests on synthetic maps (no Blender), then whole bakes: the fallback where the
library does not load, the setting's errors, and the closed sphere of docs/physics.md at
the default denoiser against its exact level."""
import math
import sys

import numpy as np
import pytest

from photon_gather.engine import denoise
from photon_gather.engine.errors import BakeError
from photon_gather.engine.lights import LUMINANCE
from photon_gather.engine.settings import BakeSettings

needs_oidn = pytest.mark.skipif(not denoise.available()[0],
                                reason="Open Image Denoise does not load: "
                                       + denoise.available()[1])


def _charts(height=96, width=160):
    """Two 40 x 64 charts (ids 1, 2) four texels apart (the generated atlas's padding),
    texel areas varying by 1.5x across each chart (as on a skewed chart)."""
    sid = np.zeros((height, width), np.int32)
    sid[16:80, 20:60] = 1
    sid[16:80, 64:104] = 2
    x = np.arange(width)[None, :] * np.ones((height, 1))
    area = np.where(sid > 0, 1e-4 * (1.0 + 0.5 * (x % 40) / 40.0), 0.0)
    return sid, area


def _noisy(level, sid, area, photons_per_texel, seed):
    """A photon map: E = flux / area with Poisson photon counts of mean
    ``photons_per_texel`` x level (H, W) (grey)."""
    rng = np.random.default_rng(seed)
    mean = photons_per_texel * level
    counts = rng.poisson(np.where(sid > 0, mean, 0.0))
    e = np.where(sid > 0, counts / np.maximum(photons_per_texel, 1e-30), 0.0)
    return np.repeat(e[..., None], 3, axis=2)


@needs_oidn
def test_level_and_energy_are_kept():
    sid, area = _charts()
    x = np.arange(sid.shape[1])[None, :] * np.ones((sid.shape[0], 1))
    level = np.where(sid > 0, 1.0 + 0.8 * np.sin(x / 15.0) ** 2, 0.0)
    noisy = _noisy(level, sid, area, 20, seed=1)  # ~22 % noise per texel
    keep = sid > 0
    out = denoise.denoise_charts([noisy], sid, keep, area)[0]
    lum_in, lum_out = noisy @ LUMINANCE, out @ LUMINANCE
    # 0.5 % (issue 16): the per-chart correction makes each chart's energy (sum of
    # E x area) exactly its input's, so the energy agrees to rounding (float32 filter);
    # the plain mean over texels then differs from the input's only by how the network
    # moved light between texels of different area within a chart (areas vary 1.5x).
    energy_in, energy_out = np.sum(lum_in * area), np.sum(lum_out * area)
    assert energy_out == pytest.approx(energy_in, rel=1e-5)
    assert lum_out[keep].mean() == pytest.approx(lum_in[keep].mean(), rel=0.005)
    for chart in (1, 2):
        m = sid == chart
        assert np.sum(lum_out[m] * area[m]) == pytest.approx(np.sum(lum_in[m] * area[m]),
                                                             rel=1e-5)
    # And it denoised: the error against the true level falls by more than 2x
    # (measured 4-5x; 22 % noise in, a smooth gradient to keep).
    err_in = np.sqrt(np.mean((lum_in[keep] / level[keep] - 1) ** 2))
    err_out = np.sqrt(np.mean((lum_out[keep] / level[keep] - 1) ** 2))
    assert err_out < err_in / 2, (err_in, err_out)
    # Texels outside the charts are left as they were (0).
    assert np.all(out[~keep] == noisy[~keep])


@needs_oidn
def test_a_map_without_noise_passes_unchanged():
    sid, area = _charts()
    y, x = np.mgrid[0:sid.shape[0], 0:sid.shape[1]].astype(float)
    smooth = 1.0 + 0.5 * np.sin(x / 11.0) * np.cos(y / 17.0)  # analytic, in [0.5, 1.5]
    rgb = np.where((sid > 0)[..., None],
                   np.stack([smooth, 0.8 * smooth, 0.6 * smooth], axis=-1), 0.0)
    out = denoise.denoise_charts([rgb], sid, sid > 0, area)[0]
    m = sid > 0
    rel = np.abs(out[m] - rgb[m]) / rgb[m]
    # 1 % (issue 16) as the relative RMS over every texel and channel (measured 0.16 %),
    # and no single texel off by more than 2 % (measured 1.4 %, a chart corner: the
    # network sees black two texels past it).
    assert np.sqrt(np.mean(rel ** 2)) < 0.01
    assert rel.max() < 0.02, rel.max()


@needs_oidn
def test_no_light_bleeds_across_charts():
    sid, area = _charts()
    level = np.where(sid == 1, 100.0, np.where(sid == 2, 1.0, 0.0))  # 100x brighter
    noisy = _noisy(level, sid, area, 50, seed=2)
    out = denoise.denoise_charts([noisy], sid, sid > 0, area)[0] @ LUMINANCE
    dark = sid == 2
    # The dark chart alone (the bright one removed) must give the same texels: the
    # crops are apart, so nothing of chart 1 reaches it. 1e-6: float32 rounding only.
    alone = np.where((sid == 2)[..., None], noisy, 0.0)
    out_alone = denoise.denoise_charts([alone], sid, sid == 2, area)[0] @ LUMINANCE
    np.testing.assert_allclose(out[dark], out_alone[dark], rtol=1e-6)
    # And it stays dark: the columns of chart 2 next to the bright chart (4 texels
    # away) at its level 1 within 5 % (their own noise: 14 % per texel, averaged over
    # 2 x 64 texels, ~1.3 %, and the filter's smoothing; a 1 % leak of chart 1 would be
    # +100 %).
    near = out[16:80, 64:66]
    assert near.mean() == pytest.approx(1.0, rel=0.05), near.mean()
    assert out[dark].mean() == pytest.approx(1.0, rel=0.03)


def test_resolve_and_the_setting():
    assert BakeSettings().denoiser == "AUTO"
    assert denoise.resolve("NONE") == "NONE"
    assert denoise.resolve("AUTO") == ("OIDN" if denoise.available()[0] else "NONE")
    with pytest.raises(BakeError, match="'denoiser' is 'BILATERAL'"):
        BakeSettings(denoiser="BILATERAL").validated()


@pytest.fixture
def no_oidn(monkeypatch):
    """pyoidn made unimportable, and the loaded library forgotten."""
    monkeypatch.setitem(sys.modules, "pyoidn", None)
    monkeypatch.setattr(denoise, "_library", None)
    monkeypatch.setattr(denoise, "_load_error", None)
    assert denoise.available()[0] is False


def test_oidn_asked_for_but_not_loadable_says_why(no_oidn):
    assert denoise.resolve("AUTO") == "NONE"
    with pytest.raises(BakeError, match="Denoiser 'OIDN' cannot be used.*pyoidn"):
        denoise.resolve("OIDN")


# ----------------------------------------------------------------------- whole bakes

RHO, POWER = 0.5, 100.0


def _sphere_bake(photons, **values):
    from devkit import scenes
    from support.bake_helpers import lightmap_level, run_job, select_only
    from photon_gather.engine import noise

    sphere, _, mesh_area = scenes.closed_sphere(radius=1.0, albedo=RHO, subdivisions=3,
                                                power=POWER)
    select_only([sphere])
    job = run_job(photons=photons, resolution=64, **values)
    rgb, maps, level = lightmap_level(job, sphere)
    expected = POWER / mesh_area * RHO / (1 - RHO) / math.pi
    inner = noise.interior_texels(maps.surface_id) & job.groups[0].valid
    error = float(np.sqrt(np.mean((rgb[inner, 0] / expected - 1) ** 2)))
    return job, level / expected, error


@pytest.mark.usefixtures("fresh_blender_scene")
def test_fallback_without_oidn_still_bakes(no_oidn):
    job, level, error = _sphere_bake(200_000)
    assert job.report.denoiser == "none"
    assert "denoiser: none" in job.report.summary()
    # The kernel-only bake of test_energy's sphere: level within 1 % (its noise 0.2 %).
    assert level == pytest.approx(1.0, rel=0.01)
    from support.bake_helpers import bake_error
    message = bake_error(denoiser="OIDN")
    assert "Denoiser 'OIDN' cannot be used" in message


@needs_oidn
@pytest.mark.usefixtures("fresh_blender_scene")
def test_closed_sphere_at_the_default_denoiser():
    job, level, error = _sphere_bake(200_000)
    assert job.settings.denoiser == "AUTO" and job.report.denoiser == "OIDN RTLightmap"
    assert "estimated, denoised" in job.report.summary()
    # The level: 1 %, test_energy's tolerance (the total's noise is 0.2 %; the per-chart
    # correction keeps each chart's photons, so the denoiser adds nothing to it).
    assert level == pytest.approx(1.0, rel=0.01)
    # Per texel against the exact level: the kernel-only bake measures 1.9 % here;
    # denoised 1.4 % (measured). 1.7 % bounds it with the sphere's seed scatter (~5 %).
    assert error < 0.017, error
    # The denoised noise figure against the exact error: measured 0.86 here (0.6-0.9
    # on the sphere, 200 k to 1 M photons: the figure holds noise, not the network's
    # residual blur). Within a factor 2 either way.
    assert 0.5 < job.report.noise / error < 2.0, (job.report.noise, error)


@needs_oidn
@pytest.mark.usefixtures("fresh_blender_scene")
def test_bake_until_noise_stops_on_the_denoised_figure():
    job, level, error = _sphere_bake(2_000_000, bake_until="NOISE", target_noise=0.02)
    assert job.report.denoiser == "OIDN RTLightmap"
    # It stops at the target (the figure it reports is the denoised one), long before
    # the cap (measured: 2 rounds, ~90 k photons), and the lightmap it delivers has
    # about that error: measured 1.7 % at a 1.9 % estimate; 1.5x the target bounds it.
    assert job.report.noise <= 0.02
    assert job.report.photons < 1_000_000
    # The pilot round is timed apart from the round it planned.
    assert job.report.rounds >= 2
    assert {"pilot", "photons", "noise figure"} <= set(job.report.stage_seconds)
    assert error < 0.03, error
    assert level == pytest.approx(1.0, rel=0.01)


@needs_oidn
@pytest.mark.usefixtures("fresh_blender_scene")
def test_a_fixed_kernel_is_kept_by_auto():
    # AUTO with a fixed kernel: the user chose a kernel, it is baked as it is.
    job, level, _ = _sphere_bake(100_000, kernel_radius=2)
    assert job.report.denoiser == "none"
    g = job.groups[0]
    assert set(np.unique(g.radius[g.maps.surface_id > 0])) == {2}


@needs_oidn
@pytest.mark.usefixtures("fresh_blender_scene")
def test_oidn_asked_for_with_a_fixed_kernel_says_the_kernel_is_not_used():
    # OIDN asked for: it runs on the ungathered map and says the radius is not used.
    job, level, _ = _sphere_bake(200_000, kernel_radius=2, denoiser="OIDN")
    assert job.report.denoiser == "OIDN RTLightmap"
    assert any("Kernel Radius 2 is not used" in w for w in job.report.warnings)
    # 1 %: the photon total's noise at 200 k photons is 1 / sqrt(N rho) = 0.3 %, and the
    # per-chart correction keeps that total (test_energy's tolerance).
    assert level == pytest.approx(1.0, rel=0.01)


def test_auto_leaves_images_of_tiny_charts_to_the_kernel():
    # Two 40 x 64 charts: the median texel's chart has 2,560 texels, room for the network.
    sid, _ = _charts()
    assert denoise.charts_fit(sid)
    # Lightmap Pack's one island per face: 4 x 4-texel islands (16 texels, under the
    # MIN_CHART_TEXELS of 64), the same area.
    tiny = np.zeros_like(sid)
    ys, xs = np.nonzero(sid > 0)
    tiny[ys, xs] = 1 + (ys // 4) * 100 + xs // 4
    assert not denoise.charts_fit(tiny)
    # Invalid texels do not count: a big chart mostly under other geometry is small.
    valid = np.zeros(sid.shape, bool)
    valid[16:20, 20:36] = True  # 64 texels of chart 1 left
    assert denoise.charts_fit(sid, valid) and not denoise.charts_fit(sid, valid, 65)


def test_photons_per_texel_counts_deposits():
    """Equal-luminance photons, Poisson counts of mean 3 per texel: the figure is the
    mean count (exact per texel for equal luminance); invalid and empty texels are out."""
    rng = np.random.default_rng(4)
    sid = np.ones((32, 32), dtype=np.int32)
    sid[:, :4] = 0
    counts = rng.poisson(3.0, sid.shape).astype(np.float64)
    phi = 0.01  # each photon's luminance
    flux = (counts * phi)[..., None] * np.ones(3)
    flux_sq = counts * phi * phi
    valid = np.ones(sid.shape, bool)
    valid[:8] = False
    keep = (sid > 0) & valid
    got = denoise.photons_per_texel(flux, flux_sq, sid, valid)
    assert got == pytest.approx(counts[keep].mean(), rel=1e-9)
    assert denoise.photons_per_texel(flux * 0, flux_sq * 0, sid) == 0.0


@needs_oidn
@pytest.mark.usefixtures("fresh_blender_scene")
def test_auto_leaves_a_map_short_of_photons_to_the_kernel():
    # 2,000 photons over the 64^2 sphere's ~3,000 texels (two deposits a photon at
    # rho 0.5): ~1.3 per texel, under MIN_PHOTONS_PER_TEXEL, where the kernel measures
    # better; AUTO bakes it with the kernel and says why, and the level stays right (5 %:
    # the total's noise at 2,000 photons is 1 / sqrt(N rho) = 3 %).
    job, level, _ = _sphere_bake(2_000)
    assert job.report.denoiser == "none"
    assert any("photons per texel, too few for the denoiser" in w for w in job.report.warnings)
    assert level == pytest.approx(1.0, rel=0.05)


def test_sampled_noise_figure_agrees_with_the_full_one_within_its_stated_error():
    """The noise figure from the charts noise_charts samples (a 1352^2 atlas's halves on
    65,536 texels, not 1.2 M) against the figure over every chart, on a test map of 40
    charts whose noise differs from chart to chart (2 % to 12 %, as the Cornell box's
    walls and box sides do) and whose sizes differ 16x: over 40 sampling seeds the
    deviation divided by the stated sampling error must look like a standard normal."""
    from photon_gather.engine import noise

    rng = np.random.default_rng(11)
    side = [16, 32, 64]
    sid = np.zeros((720, 720), np.int64)
    level = np.zeros(sid.shape)
    d_a, d_b = np.zeros(sid.shape), np.zeros(sid.shape)
    chart, y, x = 0, 0, 0
    while chart < 40:
        s = side[chart % 3]
        if x + s > 720:
            x, y = 0, y + 70
        chart += 1
        box = (slice(y, y + s), slice(x, x + s))
        sid[box] = chart
        level[box] = 1.0
        sigma = rng.uniform(0.02, 0.12) * math.sqrt(2.0)  # per half, as a whole bake
        d_a[box] = 1.0 + sigma * rng.standard_normal((s, s))
        d_b[box] = 1.0 + sigma * rng.standard_normal((s, s))
        x += s + 4
    keep = sid > 0
    full = noise.relative_noise_rms([(level, d_a, d_b, keep)], 0.5)
    assert full.sampling_error == 0.0
    budget = int(keep.sum()) // 6
    z = []
    for seed in range(40):
        picked = denoise.noise_charts(sid, keep, budget=budget, seed=seed)
        assert denoise.MIN_NOISE_CHARTS <= picked.size < 40
        some = np.isin(sid, picked)
        est = noise.relative_noise_rms(
            [(level, d_a, d_b, keep & some, np.where(some, sid, 0),
              np.bincount(sid.ravel()))], 0.5)
        assert est.sampling_error > 0
        z.append((est.relative - full.relative) / (est.sampling_error * full.relative))
    z = np.asarray(z)
    # About a standard normal over 40 draws: RMS within [0.6, 1.5] (a normal's 99 %
    # range is about [0.75, 1.25] for 40 draws, and the error is itself estimated from
    # the spread of as few as MIN_NOISE_CHARTS charts: Student's t with 3 degrees of
    # freedom, heavier tails), no draw past 5 sigma (t3 passes it in 1.5 % of draws),
    # no bias beyond 0.5 sigma. Measured on test maps of seeds 11-14: RMS 0.93-1.36,
    # the largest |z| 4.4.
    rms = float(np.sqrt(np.mean(z ** 2)))
    assert 0.6 < rms < 1.5, z
    assert np.abs(z).max() < 5.0, z
    assert abs(z.mean()) < 0.5, z


def test_auto_denoises_large_charts_short_of_photons_per_texel():
    """The per-chart rule (MIN_CHART_PHOTONS): at 512^2 per object the kernel, capped at
    16 texels, runs short of photons where the denoiser still measures better (README):
    0.3 photons per texel on a 200 x 200 chart (12,000 photons in it) is kernel, on a
    400 x 400 one (48,000) denoised; 3 per texel on a small chart is denoised by the
    per-texel rule whatever the chart."""
    from types import SimpleNamespace

    from photon_gather.engine import bake_gather
    from photon_gather.engine.errors import Warnings

    def decision(side, per_texel):
        sid = np.zeros((side + 8, side + 8), np.int32)
        sid[4:-4, 4:-4] = 1
        phi = 1e-3
        flux = np.where(sid > 0, per_texel * phi, 0.0)[..., None] * np.ones(3)
        flux_sq = np.where(sid > 0, per_texel * phi * phi, 0.0)
        group = SimpleNamespace(flux=flux, flux_sq=flux_sq, valid=sid > 0, image_name="L",
                                maps=SimpleNamespace(surface_id=sid))
        run = SimpleNamespace(settings=BakeSettings(), warnings=Warnings())
        return bake_gather._denoise_fits(run, group), list(run.warnings)

    fits, warnings = decision(200, 0.3)
    assert not fits and "photons per texel, too few for the denoiser" in warnings[0]
    assert decision(400, 0.3) == (True, [])
    assert decision(40, 3.0) == (True, [])
    assert not decision(40, 2.0)[0]


@needs_oidn
@pytest.mark.usefixtures("fresh_blender_scene")
def test_the_report_breaks_the_seconds_down_by_stage():
    job, _, _ = _sphere_bake(200_000)
    stages = job.report.stage_seconds
    for name in ("read scene", "atlas", "texel maps", "trace scene", "invalid texels",
                 "photons", "gather", "denoise", "noise figure", "write"):
        assert name in stages and stages[name] >= 0.0, (name, stages)
    # Each stage counted once (the denoiser and the noise figure are no longer inside
    # the gather's seconds): together no more than the bake (1 % for the timers' own
    # rounding), and most of it (the adapter's own work between stages is small).
    assert sum(stages.values()) <= job.report.seconds * 1.01
    assert sum(stages.values()) >= 0.5 * job.report.seconds
    assert job.report.stage_text().startswith("read scene ")


def _six_charts(photons_per_texel, seed):
    """Six 200 x 224 charts (268,800 texels, past NOISE_TEXELS) lit by smooth gradients,
    each chart brighter than the last (1x to 9x over the image), and a Poisson photon
    map of them split into halves A and B (f = 1/2). Returns (sid, area, level (H, W),
    irradiance (H, W, 3) grey, lum_a (H, W))."""
    h, w = 432, 696
    sid = np.zeros((h, w), np.int64)
    for r in range(2):
        for c in range(3):
            sid[8 + 212 * r:208 + 212 * r, 8 + 228 * c:232 + 228 * c] = 1 + 3 * r + c
    yy, xx = np.mgrid[0:h, 0:w]
    level = np.where(sid > 0, (1.0 + (xx % 228) / 228.0) * (1.0 + (yy % 212) / 424.0)
                     * (1.0 + sid) / 3.0, 0.0)
    area = np.where(sid > 0, 1e-4, 0.0)
    rng = np.random.default_rng(seed)
    half = np.where(sid > 0, 0.5 * photons_per_texel * level, 0.0)
    n_a, n_b = rng.poisson(half), rng.poisson(half)
    e = (n_a + n_b) / photons_per_texel
    grey = float(np.sum(LUMINANCE))
    return sid, area, level * grey, np.repeat(e[..., None], 3, axis=2), n_a / photons_per_texel * grey


@needs_oidn
def test_noise_figure_on_cells_agrees_with_the_delivered_noise():
    """A large image's noise figure from drawn cells (noise_cells: six cells of 128^2,
    each with its context) against the figure from every chart, and both against the
    delivered lightmap's own noise, measured over five independent photon maps of the
    same light (the spread of the five denoised lightmaps per texel): the cells' figure
    within 3 of its stated sigmas of the whole charts' (its sampling error, a t-like
    estimate from six draws), the whole charts' within 15 % of the measured noise
    (measured: 6 % under it), and the figure below the delivered error against the
    known level, which adds the filter's blur to the noise."""
    from photon_gather.engine import noise

    delivered = []
    for seed in range(3, 8):
        sid, area, truth, irradiance, lum_a = _six_charts(4.0, seed)
        delivered.append(denoise.denoise_image(irradiance, sid, None, area))
    sid, area, truth, irradiance, lum_a = _six_charts(4.0, 3)
    keep = sid > 0
    out = delivered[0]
    lum = np.array([d @ LUMINANCE for d in delivered])
    # Relative to the level the figure divides by (noise.noise_level: floored).
    floor = noise.noise_level(truth, keep)[keep]
    measured = math.sqrt(np.mean(lum.var(axis=0, ddof=1)[keep] / floor ** 2))
    error = math.sqrt(np.mean(((lum[0][keep] - truth[keep]) / floor) ** 2))
    whole = noise.relative_noise_rms([denoise.denoise_halves(
        irradiance, out, lum_a, 0.5, sid, None, area, keep, budget=1 << 30)], 0.5)
    assert whole.sampling_error == 0.0
    assert abs(whole.relative / measured - 1.0) < 0.15, (whole, measured)
    assert whole.relative < error
    for seed in (0, 1):
        halves = denoise.denoise_halves(irradiance, out, lum_a, 0.5, sid, None, area, keep,
                                        seed=seed)
        assert len(halves) == 8 and halves[3].sum() < keep.sum() / 2
        est = noise.relative_noise_rms([halves], 0.5)
        assert est.sampling_error > 0
        assert abs(est.relative / whole.relative - 1.0) <= 3.0 * est.sampling_error, \
            (est, whole)


def test_drawn_cells_state_their_sampling_error():
    """The figure from cells drawn by noise_cells (half by a predictor, half by size)
    against the figure over every texel, on a test map of six charts whose texels'
    relative noise is heavy-tailed (the darkest texels hold most of it) and which the
    predictor gets wrong by 4x in variance on a third of each chart: over 60 seeds the
    deviation over the stated sampling error is centred and of about unit spread."""
    from photon_gather.engine import noise

    sid, area, truth, _, _ = _six_charts(4.0, 3)
    rng = np.random.default_rng(8)
    keep = sid > 0
    yy, xx = np.mgrid[0:sid.shape[0], 0:sid.shape[1]]
    # Per-texel sigma of a half as a whole bake: ~ 1 / sqrt(level), 2x more on the
    # right-hand third of each chart (the predictor below does not know).
    sigma = np.where(keep, 0.05 / np.sqrt(np.maximum(truth, 1e-30)) * np.where(xx % 228 > 150, 2.0, 1.0), 0.0)
    d_a = truth + sigma * truth * rng.standard_normal(sid.shape)
    d_b = truth + sigma * truth * rng.standard_normal(sid.shape)
    full = noise.relative_noise_rms([(truth, d_a, d_b, keep)], 0.5)
    # The predictor denoise_halves uses: Poisson's variance relative to the floored level.
    aux = np.where(keep, truth / noise.noise_level(truth, keep) ** 2, 0.0)
    z = []
    for seed in range(60):
        units, _, odds, draws = denoise.noise_cells(sid, keep, aux, seed=seed)
        assert draws.size >= denoise.MIN_NOISE_CELLS
        est = noise.relative_noise_rms([(truth, d_a, d_b, keep & np.isin(units, draws),
                                         units, odds, keep, draws)], 0.5)
        z.append((est.relative / full.relative - 1.0) / est.sampling_error)
    z = np.asarray(z)
    # Six draws: the stated error is itself estimated from their spread (Student's t
    # with 5 degrees of freedom has an RMS of 1.29, and a draw of six alike cells
    # states a small error: heavier tails); measured on this map with noise seeds 8-11:
    # RMS 1.29-1.31, the largest |z| 5.4-5.8, mean -0.01 to -0.03.
    rms = float(np.sqrt(np.mean(z ** 2)))
    assert 0.6 < rms < 1.6, z
    assert np.abs(z).max() < 8.0, z
    assert abs(z.mean()) < 0.5, z


@needs_oidn
@pytest.mark.usefixtures("fresh_blender_scene")
def test_dark_texels_keep_the_noise_figure_steady():
    """The closed room with its block hovering 2 cm over the floor: the floor under the
    block is valid and near black (~2 % of the texels below a tenth of the mean). Each
    texel's noise counts against max(level, noise.DARK_SHARE x the mean), so the figure
    of every seed is the spread measured over the seeds' lightmaps the same way.
    Before the floor the five seeds reported 8.4 % to 26.8 % on this scene, with 2.4 %
    measured (2.0 % as one RMSE over the mean)."""
    from devkit import scenes
    from support import bake_helpers as bh

    from photon_gather.engine import noise
    from photon_gather.operators import images as images_mod

    lums, figures = [], []
    for seed in range(3):
        scenes.reset()
        objects = bh.closed_room(0.6)
        objects[1].location.z += 0.02
        bh.make_light("POINT", location=(-0.3, -0.2, 1.6), power=100.0)
        bh.configure(photons=300_000, resolution=128, seed=seed)
        bh.select_only(objects)
        job = bh.run_job(objects)
        assert job.report.denoiser == "OIDN RTLightmap"
        figures.append(job.report.noise)
        rgb = images_mod.read_pixels(objects[0].photon_gather.lightmap)[..., :3]
        lums.append(rgb.astype(np.float64) @ np.asarray(LUMINANCE))
    group = job.engine.groups[0]
    keep = (group.maps.surface_id > 0) & (group.maps.coverage >= 0.999) & group.valid
    lum = np.asarray(lums)
    mean = lum.mean(axis=0)
    assert np.mean(mean[keep] < 0.1 * mean[keep].mean()) > 0.01  # the dark floor is there
    level = noise.noise_level(mean, keep)
    measured = math.sqrt(np.mean(lum.var(axis=0, ddof=1)[keep] / level[keep] ** 2))
    # Measured with five seeds: figures 2.1-2.4 %, the spread 2.4 %. Three seeds' spread
    # (2 degrees of freedom per texel, pooled over ~8k texels that the denoiser makes
    # neighbours of each other) is within ~20 %; 0.6-1.6 leaves room for both.
    for figure in figures:
        assert 0.6 < figure / measured < 1.6, (figures, measured)
