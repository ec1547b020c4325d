"""The quality control through the operators: every bake estimates its own noise, and
``bake_until`` NOISE / TIME bake in rounds. Judged on the closed sphere of docs/physics.md,
whose lightmap is exactly uniform (E_ind / pi = Phi rho / ((1 - rho) A pi)), so the
measured error is the RMSE around that level and holds no kernel blur: there the
estimate (noise only) and the measured error must agree."""
import math

import bpy
import numpy as np
import pytest

import photon_gather
from photon_gather.engine import noise, photon_tracing, progressive
from photon_gather.engine.errors import BakeError
from photon_gather.operators import images as images_mod
from photon_gather.engine.lights import LUMINANCE
from photon_gather.operators import pipeline
from photon_gather.operators.properties import to_settings
from devkit import scenes

RHO, POWER = 0.5, 100.0


pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


@pytest.fixture
def sphere():
    ob, _, mesh_area = scenes.closed_sphere(radius=1.0, albedo=RHO, subdivisions=3,
                                            power=POWER)
    bpy.context.view_layer.update()
    for other in bpy.context.view_layer.objects:
        other.select_set(other is ob)
    bpy.context.view_layer.objects.active = ob
    return ob, POWER / mesh_area * RHO / (1 - RHO) / math.pi


def bake(ob, **values):
    # The kernel's own noise figure is what these tests hold to the exact error; the
    # denoised figure is tests/test_denoise.py's.
    values.setdefault("denoiser", "NONE")
    settings = to_settings(bpy.context.scene.photon_gather, resolution=128, max_bounces=24,
                           **values)
    job = pipeline.BakeJob(bpy.context, settings, objects=[ob])
    report = job.run()
    return job, report


def measured_error(job, ob, level):
    """Relative RMSE of the lightmap's luminance around the exact level, over the
    chart-interior texels (the texels the estimate speaks of)."""
    group = job.groups[0]
    inside = noise.interior_texels(group.maps.surface_id)
    rgb = images_mod.read_pixels(ob.photon_gather.lightmap)[..., :3]
    lum = rgb[inside] @ LUMINANCE
    return float(np.sqrt(np.mean((lum - level) ** 2)) / level), int(inside.sum())


@pytest.mark.parametrize("photons, radius, tolerance", [(100_000, 1, 0.08), (400_000, 3, 0.20)])
def test_estimate_matches_the_exact_error(sphere, photons, radius, tolerance):
    """Both are RMSEs over the same ~5,000 interior texels, from independent data (the
    estimate from A - B, the measurement from A + B against the exact level), so their
    ratio scatters: measured over seeds 0-5 while building this, ratio 0.97-1.03 (std
    2 %) for N = 1 and 0.94-1.11 (std 5 %) for N = 3, as expected from ~1/sqrt(2 M_eff)
    with M_eff the texels over the kernel's footprint. Tolerance 4 sigma: 8 % and 20 %.
    N = 1 still fails an estimate that forgot the factor f (1 - f) (2x), used one half
    only (1.41x) or counted the noisier chart-edge texels (1.11x measured)."""
    ob, level = sphere
    job, report = bake(ob, photons=photons, kernel_radius=radius, seed=11)
    error, texels = measured_error(job, ob, level)
    assert texels > 4000
    assert report.noise == pytest.approx(error, rel=tolerance), (report.noise, error)
    # The lightmap keeps the figure; the summary says it.
    assert ob.photon_gather.lightmap[images_mod.NOISE_PROPERTY] == pytest.approx(report.noise)
    assert "noise ~" in report.summary()


def test_bake_until_noise_reaches_the_target(sphere):
    """2 % with radius 2 needs ~0.8 M photons here (from 1/sqrt(lam * 15.7)): the pilot
    (32k) measures ~10 %, the next round aims 20 % past the prediction. The exact error
    must be within 20 % of the target (4 sigma of the estimate's spread at N = 2-3, as
    above), far below the cap, in few rounds."""
    ob, level = sphere
    target, cap = 0.02, 20_000_000
    job, report = bake(ob, photons=cap, kernel_radius=2, bake_until="NOISE",
                       target_noise=target, seed=5)
    error, _ = measured_error(job, ob, level)
    assert report.noise <= target
    assert error <= target * 1.2, error
    assert 2 <= report.rounds <= 3
    assert progressive.NOISE_PILOT < report.photons < cap / 5
    assert f"({report.rounds} rounds)" in report.summary()
    # The rounds combine into one unbiased estimate: the level is exact to 1 %.
    rgb = images_mod.read_pixels(ob.photon_gather.lightmap)[..., :3]
    inside = noise.interior_texels(job.groups[0].maps.surface_id)
    assert rgb[inside].mean() == pytest.approx(level, rel=0.01)


def test_bake_until_noise_stops_at_the_cap_and_says_so(sphere):
    ob, _ = sphere
    job, report = bake(ob, photons=300_000, kernel_radius=1, bake_until="NOISE",
                       target_noise=0.005)
    assert report.photons == 300_000
    text = " ".join(report.warnings)
    assert "Target noise 0.5% not reached" in text and "the most 'photons' allows" in text
    # ~ (noise / target)^2 photons, the same rule the report quotes.
    assert report.photons_for_target == noise.photons_for_noise(300_000, report.noise, 0.005)
    assert report.photons_for_target > 10 * 300_000


def test_bake_until_time_traces_more_rounds_within_a_generous_budget(sphere):
    """No timing is asserted: with a budget ten times the pilot bake (~0.5 s here), the
    planner must add a round, and stop before the cap."""
    pilot = progressive.time_pilot(photon_tracing.available_processes(0), photon_tracing.CHUNK)
    ob, _ = sphere
    job, report = bake(ob, photons=50_000_000, kernel_radius=2, bake_until="TIME",
                       time_budget=6.0)
    assert report.rounds >= 2
    assert pilot < report.photons < 50_000_000
    assert not report.warnings
    # The trace's account covers every round: as many photons as the report, each cast
    # at least once, half of them in half A.
    trace = job.trace_result
    assert trace.photons_emitted == report.photons
    assert trace.rays_cast >= report.photons
    assert abs(trace.photons_a - report.photons / 2) <= report.rounds


def test_bake_until_time_with_a_tiny_budget_bakes_the_pilot_and_warns(sphere):
    ob, _ = sphere
    job, report = bake(ob, photons=50_000_000, kernel_radius=2, bake_until="TIME",
                       time_budget=0.1)
    pilot = progressive.time_pilot(photon_tracing.available_processes(0), photon_tracing.CHUNK)
    assert report.rounds == 1 and report.photons == pilot
    assert any("Time budget 0.1 s is shorter than the smallest progressive bake" in w
               for w in report.warnings)


def test_failed_rebake_restores_the_noise_figure(sphere, monkeypatch):
    ob, _ = sphere
    bake(ob, photons=50_000, kernel_radius=1)
    image = ob.photon_gather.lightmap
    before = image[images_mod.NOISE_PROPERTY]

    def failing_save(image, directory):
        raise BakeError("disk full (simulated)")

    monkeypatch.setattr(images_mod, "save_lightmap", failing_save)
    with pytest.raises(BakeError, match="disk full"):
        bake(ob, photons=400_000, kernel_radius=1)
    assert image[images_mod.NOISE_PROPERTY] == before


@pytest.mark.parametrize("values, message", [
    ({"time_budget": 0.0}, "Setting 'time_budget' is 0.0 s; it must be between 0.1"),
    ({"bake_until": "FOREVER"}, "Setting 'bake_until' is 'FOREVER'; choose one of PHOTONS, NOISE, TIME"),
])
def test_bad_quality_settings_are_refused(values, message):
    with pytest.raises(BakeError) as info:
        to_settings(bpy.context.scene.photon_gather, **values)
    assert message in str(info.value)


def test_preview_takes_a_tenth_of_the_effort_in_every_mode(sphere, monkeypatch):
    seen = []
    real = pipeline.BakeJob

    class Spy(real):
        def __init__(self, context, settings, **kwargs):
            seen.append(settings)
            super().__init__(context, settings, **kwargs)

    monkeypatch.setattr(pipeline, "BakeJob", Spy)
    props = bpy.context.scene.photon_gather
    props.photons, props.resolution, props.kernel_radius = 5_000_000, 64, 2
    props.bake_until, props.time_budget = "TIME", 5.0
    assert bpy.ops.photon_gather.bake(preview=True) == {"FINISHED"}
    props.bake_until, props.target_noise = "NOISE", 0.04
    assert bpy.ops.photon_gather.bake(preview=True) == {"FINISHED"}
    assert seen[0].time_budget == pytest.approx(0.5) and seen[0].resolution == 32
    assert seen[1].target_noise == pytest.approx(0.04 * math.sqrt(10))
    assert seen[0].photons == seen[1].photons == 500_000


def test_full_lighting_in_rounds_keeps_one_direct_term(sphere, monkeypatch):
    """FULL lighting with bake_until NOISE: the direct term is computed once (it does not
    change between rounds) and the lightmap's level is that of a one-round FULL bake of
    the same scene within 1 % (the indirect part is half the level here, rho = 0.5, and
    its mean over ~5,000 texels is good to ~0.2 % in either bake; the direct part is
    deterministic for a point light)."""
    from photon_gather.engine import photon_tracing as pt_mod
    ob, _ = sphere
    calls = [0]
    real = pt_mod.direct_lighting

    def counting(*args, **kwargs):
        calls[0] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(pt_mod, "direct_lighting", counting)
    job, report = bake(ob, photons=20_000_000, kernel_radius=2, lighting="FULL",
                       bake_until="NOISE", target_noise=0.01)
    assert report.rounds >= 2 and calls[0] == 1
    inside = noise.interior_texels(job.groups[0].maps.surface_id)
    rounds_level = images_mod.read_pixels(ob.photon_gather.lightmap)[..., :3][inside].mean()
    job, _ = bake(ob, photons=400_000, kernel_radius=2, lighting="FULL")
    once_level = images_mod.read_pixels(ob.photon_gather.lightmap)[..., :3][inside].mean()
    assert rounds_level == pytest.approx(once_level, rel=0.01)


def test_cancel_after_the_pilot_round_changes_nothing(sphere):
    """Esc once the pilot round is traced and gathered (its noise measured), before the
    next round: BakeCancelled, and the file is as before (the previous bake kept)."""
    from photon_gather.engine.errors import BakeCancelled
    from support.bake_helpers import file_state

    ob, _ = sphere
    bake(ob, photons=50_000, kernel_radius=1)  # a previous bake the cancel must keep
    before = file_state()
    def should_cancel():
        return job.report.noise is not None  # the pilot is gathered: cancel round 2

    settings = to_settings(bpy.context.scene.photon_gather, resolution=128, max_bounces=24,
                           photons=20_000_000, kernel_radius=2, bake_until="NOISE",
                           target_noise=0.01)
    job = pipeline.BakeJob(bpy.context, settings, objects=[ob], should_cancel=should_cancel)
    with pytest.raises(BakeCancelled):
        job.run()
    assert job.report.rounds == 1 and job.report.noise is not None
    assert file_state() == before
