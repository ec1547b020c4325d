"""A user's fragmented layout (Blender's Lightmap Pack: one island per face) baked in an
internal atlas and resampled into it (engine/resample.py, issue 9): the exact level of
the closed sphere of docs/physics.md, the generated atlas's noise at the same photons,
a known smooth function carried through the resampling, and nothing internal left on
the objects."""
import math

import bpy
import numpy as np
import pytest

from photon_gather.engine.errors import BakeCancelled
from photon_gather.engine.lights import LUMINANCE as LUMA
from photon_gather.engine import denoise, resample
from photon_gather.operators import images as images_mod
from photon_gather.operators import pipeline
from devkit import scenes
from support.bake_helpers import file_state, run_job, select_only, settings

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")

POWER, RHO = 100.0, 0.5


def _sphere(layout, subdivisions=3):
    sphere, _, mesh_area = scenes.closed_sphere(radius=1.0, albedo=RHO,
                                                subdivisions=subdivisions, power=POWER)
    if layout != "GENERATE":
        scenes.blender_unwrap(sphere, "PhotonLightmap", layout)
    select_only([sphere])
    return sphere, POWER / mesh_area * RHO / (1 - RHO) / math.pi


def _measure(job, sphere, exact):
    """(level / exact, relative RMSE) over the whole texels of the delivered lightmap."""
    rgb = images_mod.read_pixels(sphere.photon_gather.lightmap)[..., :3].astype(np.float64)
    maps = job.groups[0].maps
    whole = (maps.surface_id > 0) & (maps.coverage >= 0.999)
    lum = rgb[whole] @ LUMA
    level = float(np.sum(lum * maps.area[whole]) / np.sum(maps.area[whole]))
    return level / exact, float(np.sqrt(np.mean((lum - exact) ** 2)) / exact)


needs_oidn = pytest.mark.skipif(not denoise.available()[0], reason="OIDN does not load")


@needs_oidn
def test_lightmap_pack_resampled_holds_the_level_and_the_generated_noise():
    """Lightmap Pack at 128^2 (640 islands of ~15 texels: AUTO would keep the kernel)
    baked in the internal atlas, denoised, resampled, at 1M photons: the exact level
    within 1 % (the mean over ~11k texels of a 1M-photon bake has noise ~0.05 %, the
    icosphere's tessellation and the bilinear weights at chart borders a few 0.1 %),
    and the error within 1.3x of the generated atlas denoised at the same photons (the
    issue's goal, README)."""
    sphere, exact = _sphere("GENERATE")
    gen = run_job(photons=1_000_000, resolution=128)
    level_gen, rmse_gen = _measure(gen, sphere, exact)
    noise_gen = gen.report.noise
    scenes.reset()
    sphere, exact = _sphere("LIGHTMAP")
    assert not denoise.charts_fit(_user_maps(sphere).surface_id)  # the fragmented case
    job = run_job(photons=1_000_000, resolution=128, uv_source="EXISTING")
    level, rmse = _measure(job, sphere, exact)
    assert job.report.resampled and job.report.denoiser == "OIDN RTLightmap"
    assert "resampled" in job.report.summary()
    assert level == pytest.approx(1.0, abs=0.01), (level, rmse)
    assert rmse <= 1.3 * rmse_gen, (rmse, rmse_gen)
    # The noise figure is of the delivered texels (the halves resampled the same way):
    # honest, within 0.7-1.4x of the error against the exact level (it holds noise
    # only, and the sphere's level is exact: the error is noise), and close to the
    # generated atlas's, whose atlas the bake used (same photons per texel): within 1.3x.
    assert 0.7 * rmse <= job.report.noise <= 1.4 * rmse, (job.report.noise, rmse)
    assert job.report.noise <= 1.3 * noise_gen, (job.report.noise, noise_gen)
    # The internal atlas is the generated one at the user's resolution.
    assert job.groups[0].internal[0].width == 128
    assert job.groups[0].layout.maps.width == 128


@needs_oidn
def test_a_compact_layout_short_of_photons_is_resampled_from_the_coarser_atlas(monkeypatch):
    """Smart UV Project with no island margin: islands that fit the denoiser, packed
    denser than the internal atlas (8.4k texels against 6.6k at 128^2). Short of photons
    (30k: ~4 per user texel, under resample.SCARCE_PHOTONS_PER_TEXEL) the bake runs in
    the internal atlas: the level holds (exact within 1 %: the mean over 8k texels is
    good to ~0.3 % at 30k photons, the tessellation a few 0.1 %) and the error is below
    the direct bake's at the same photons. Noise at equal photons goes as 1/sqrt(photons
    per texel): sqrt(6.6k / 8.4k) = 0.88 of the direct bake's is expected (measured
    0.82); 0.95 leaves room for the resampling's interpolation. With photons to spare
    (20 per texel and more) the layout is baked in itself, and a layout sparser than the
    internal atlas (Smart UV Project, margin 0.3: 4.6k texels) too."""
    sphere, exact = _sphere("SMART")
    user = _user_maps(sphere)
    assert denoise.charts_fit(user.surface_id) and not resample.fragmented(user.surface_id)
    texels = int((user.surface_id > 0).sum())
    job = run_job(photons=30_000, resolution=128, uv_source="EXISTING")
    assert job.report.resampled
    internal = int((job.groups[0].internal[0].surface_id > 0).sum())
    assert internal <= resample.COARSER * texels, (internal, texels)
    level, rmse = _measure(job, sphere, exact)
    monkeypatch.setattr(resample, "SCARCE_PHOTONS_PER_TEXEL", 0.0)
    direct = run_job(photons=30_000, resolution=128, uv_source="EXISTING")
    assert not direct.report.resampled
    _, rmse_direct = _measure(direct, sphere, exact)
    assert level == pytest.approx(1.0, abs=0.01), level
    assert rmse <= 0.95 * rmse_direct, (rmse, rmse_direct)
    monkeypatch.undo()
    plenty = int(resample.SCARCE_PHOTONS_PER_TEXEL * texels) + 1
    assert not run_job(photons=plenty, resolution=128, uv_source="EXISTING").report.resampled
    scenes.reset()
    sphere, _, _ = scenes.closed_sphere(radius=1.0, albedo=RHO, subdivisions=3, power=POWER)
    scenes.blender_unwrap(sphere, "PhotonLightmap", "SMART", margin=0.3)
    select_only([sphere])
    assert not run_job(photons=30_000, resolution=128, uv_source="EXISTING").report.resampled


def _user_maps(sphere):
    """The user layout's texel maps at 128^2 (what the bake decides on)."""
    job = pipeline.BakeJob(bpy.context, settings(resolution=128, uv_source="EXISTING",
                                                 denoiser="NONE"))
    job._read_scene()
    job._build_uvs()
    job._texel_maps()
    return job.groups[0].maps


@needs_oidn
def test_resampling_carries_a_linear_function_into_the_user_layout():
    """E linear in world position (E = 1 + g . p, |g| = 0.5 per metre on the unit
    sphere) set on the internal atlas's texels and resampled: each user texel gets the
    value at its own point within the interpolation error of the lookup. Inside a
    chart the internal texels' values are the function at their mean points, so the
    bilinear lookup is exact on a plane and off by the sphere's fold across a triangle
    edge; within FALLBACK_TEXELS of a chart's edge a point takes its nearest inner
    texel (resample.Layout.settle), a constant over at most that distance. So no texel
    is off by more than |g| x FALLBACK_TEXELS x h (h = an internal texel's world size,
    4.4 cm here: 0.044), and only those near a chart's edge (a few in ten) are off
    by a good part of that: the RMS stays under a quarter of |g| h (measured: max
    1.5 |g| h, RMS 0.12 |g| h; 0.26 % of the level)."""
    sphere, _ = _sphere("LIGHTMAP")
    job = run_job(photons=100_000, resolution=128, uv_source="EXISTING")
    group = job.groups[0]
    layout = group.layout
    internal_maps, _, _, internal_valid = group.internal
    g = np.array([0.3, -0.2, 0.332])
    value = 1.0 + internal_maps.position @ g
    value[~internal_valid] = 0.0
    got = layout.apply(value)
    user = layout.maps
    keep = layout.valid & (user.surface_id > 0) & (user.coverage >= 0.999)
    want = 1.0 + user.position[keep] @ g
    err = np.abs(got[keep] - want)
    texel = math.sqrt(np.median(internal_maps.area[internal_maps.coverage >= 0.999]))
    bound = float(np.linalg.norm(g)) * texel
    assert keep.sum() > 5000
    assert err.max() <= resample.FALLBACK_TEXELS * bound, (err.max(), bound)
    assert math.sqrt(float(np.mean(err ** 2))) <= bound / 4, (np.sqrt(np.mean(err ** 2)), bound)


@needs_oidn
def test_no_internal_uv_layer_or_image_is_left():
    """The internal atlas lives in the bake only: after a bake the mesh has its UV
    layers as before and the file gained only the lightmap; a cancelled or failed bake
    (after the internal atlas and its texel maps were built) leaves the file as it was."""
    sphere, _ = _sphere("LIGHTMAP", subdivisions=2)
    before = file_state()
    job = run_job(photons=20_000, resolution=64, uv_source="EXISTING")
    assert job.report.resampled
    after = file_state()
    assert after["uv_layers"] == before["uv_layers"]
    assert set(after["images"]) - set(before["images"]) == {sphere.photon_gather.lightmap.name}
    for bad in ("cancel", "fail"):
        state = file_state()
        calls = [0]

        def should_cancel():
            calls[0] += 1
            return calls[0] >= 4  # past the texel maps (reading, atlas, maps: 3 checks)

        job = pipeline.BakeJob(bpy.context, settings(
            photons=20_000, resolution=64, uv_source="EXISTING"),
            should_cancel=should_cancel if bad == "cancel" else None)
        if bad == "fail":
            def broken(*_):
                raise RuntimeError("broken on purpose")
            job.engine.deliver = broken
        with pytest.raises((BakeCancelled, RuntimeError)):
            job.run()
        assert job.groups[0].layout is not None  # the internal atlas was built
        assert file_state() == state


@needs_oidn
def test_noise_figure_of_drawn_cells_is_carried_into_the_user_layout():
    """The noise figure's drawn cells (denoise.noise_cells, as a large internal atlas has
    them) resampled into the user's texels (Layout.noise_group): a user texel is of its
    main source's cell, and the figure from the drawn cells is within 3 of its stated
    sigmas of the figure over every user texel. Halves of known noise (3 % per texel as
    a whole bake) stand in for the denoised ones, kept only on the drawn cells and the
    ring of one texel around them, as denoise_halves writes them."""
    from photon_gather.engine import noise

    sphere, _ = _sphere("LIGHTMAP")
    job = run_job(photons=100_000, resolution=128, uv_source="EXISTING")
    group = job.groups[0]
    layout = group.layout
    internal_maps, _, _, internal_valid = group.internal
    sid = np.where(internal_valid, internal_maps.surface_id, 0).astype(np.int64)
    keep = sid > 0
    rng = np.random.default_rng(2)
    level = np.where(keep, 1.0 + 0.5 * internal_maps.position[..., 2], 0.0)
    d_a = level * (1.0 + 0.03 * math.sqrt(2.0) * rng.standard_normal(sid.shape))
    d_b = level * (1.0 + 0.03 * math.sqrt(2.0) * rng.standard_normal(sid.shape))
    full = noise.relative_noise_rms([layout.noise_group((level, d_a, d_b, keep))], 0.5)
    for seed in (0, 1):
        units, _, odds, draws = denoise.noise_cells(sid, keep, np.where(keep, 1.0, 0.0),
                                                    budget=4000, seed=seed)
        drawn = np.isin(units, draws)
        ring = np.pad(drawn, 1)
        ring = np.any([ring[1 + dy:ring.shape[0] - 1 + dy, 1 + dx:ring.shape[1] - 1 + dx]
                       for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
        cut_a, cut_b = np.where(ring, d_a, 0.0), np.where(ring, d_b, 0.0)
        user = layout.noise_group((level, cut_a, cut_b, keep & drawn, units, odds, keep,
                                   draws))
        assert len(user) == 8 and 0 < user[3].sum() < user[6].sum()
        est = noise.relative_noise_rms([user], 0.5)
        assert est.sampling_error > 0
        assert abs(est.relative / full.relative - 1.0) <= 3.0 * est.sampling_error, \
            (est, full)
