"""All the light by default (issue 9): photon paths end by Russian roulette, max_bounces
is only a guard against endless paths, and the tracer accounts for the flux the guard
cuts (TraceResult.energy_cut, BakeReport.energy_cut and a warning above 0.5 %).

The exact reference is the closed diffuse sphere of docs/physics.md: with a light of flux Phi
inside a closed sphere of albedo rho, every bounce spreads the reflected flux uniformly,
so the indirect irradiance is E_ind = Phi / A_mesh rho / (1 - rho) everywhere (the
lightmap holds E / pi), and a path cut after B bounces misses exactly rho^B of it: the
deposits of bounces 1..B are Phi (rho + ... + rho^B), the whole series Phi rho / (1 - rho).
"""
import math

import numpy as np
import pytest

import bpy  # noqa: F401  - makes mathutils importable with the PyPI bpy module

from photon_gather.engine import lights as L
from photon_gather.engine import photon_tracing as pt
from photon_gather.engine.settings import BakeSettings
from photon_gather.engine import bake_run
from devkit import scenes
from support.bake_helpers import lightmap_level, run_job, select_only
from support.meshes import icosphere
from support.trace_scenes import make_scene

POWER = 100.0


def _cut_warnings(job):
    return [w for w in job.report.warnings if w.startswith("Max Bounces")]


# --------------------------------------------------------------------------------------
# The tracer's energy account (no Blender scene: a numpy icosphere, default tracer)

@pytest.fixture(scope="module")
def inward_sphere():
    verts, faces = icosphere(3)  # 1280 triangles
    return verts, faces[:, ::-1].copy()


def test_account_per_bounce_in_the_closed_sphere(inward_sphere):
    rho, cap, photons = 0.75, 3, 60_000
    scene = make_scene(*inward_sphere, rho)
    res = pt.trace(scene, [L.Light("P", "POINT", (POWER,) * 3)], [], photons, cap, 2,
                   store_first_hit=False)
    k = np.arange(cap + 1)
    # Photons alive at hit k: n_k ~ N rho^k, each of flux Phi / N (rho / p = 1), so the
    # account's row k has relative noise ~ 1 / sqrt(N rho^k) <= 0.63 % here; 3 %.
    np.testing.assert_allclose(res.reflected_by_bounce[:, 0], POWER * rho ** (k + 1), rtol=0.03)
    np.testing.assert_allclose(res.deposited_by_bounce[1:, 0], POWER * rho ** k[1:], rtol=0.03)
    assert res.deposited_by_bounce[0].sum() == 0  # first hits are not stored (INDIRECT)
    # The account is the maps' own total, and the cut is the last reflected row.
    np.testing.assert_allclose(res.deposited_flux, res.flux[0].sum(axis=(0, 1)), rtol=1e-12)
    np.testing.assert_array_equal(res.cut_flux, res.reflected_by_bounce[-1])
    assert res.energy_cut() == pytest.approx(rho ** cap, rel=0.03)


def test_account_does_not_depend_on_the_process_count(inward_sphere, monkeypatch):
    # Small chunks, so 20k photons make 5 of them and two processes share the work.
    monkeypatch.setattr(pt, "CHUNK", 1 << 12)
    scene = make_scene(*inward_sphere, 0.75)
    light = L.Light("P", "POINT", (POWER,) * 3)
    one = pt.trace(scene, [light], [], 20_000, 4, 5, False, processes=1)
    two = pt.trace(scene, [light], [], 20_000, 4, 5, False, processes=2)
    assert two.processes == 2
    np.testing.assert_array_equal(one.deposited_by_bounce, two.deposited_by_bounce)
    np.testing.assert_array_equal(one.reflected_by_bounce, two.reflected_by_bounce)
    assert one.energy_cut() == two.energy_cut()
    np.testing.assert_array_equal(one.flux[0], two.flux[0])


def test_albedo_one_is_cut_whole_and_albedo_zero_not_at_all(inward_sphere):
    light = L.Light("P", "POINT", (POWER,) * 3)
    white = pt.trace(make_scene(*inward_sphere, 1.0), [light], [], 2_000, 16, 1, False)
    # No roulette loss at albedo 1: every photon is alive at the cap, the series diverges.
    assert white.deposits == 2_000 * 16
    assert white.energy_cut() == 1.0
    black = pt.trace(make_scene(*inward_sphere, 0.0), [light], [], 2_000, 16, 1, False)
    assert black.energy_cut() == 0.0 and not black.cut_flux.any()


def test_a_result_without_an_account_reports_no_cut():
    res = pt.TraceResult(flux=[], photons_emitted=0, rays_cast=0, deposits=0,
                         emitted_flux=np.zeros(3), skipped=[], seconds=0.0)
    assert res.energy_cut() == 0.0 and not res.cut_flux.any()


def test_the_cap_is_a_guard_by_default():
    assert BakeSettings().max_bounces >= 128
    # At the default cap the closed sphere of albedo 0.9 misses 0.9^128 = 1.4e-6.
    assert 0.9 ** BakeSettings().max_bounces < 1e-5


# --------------------------------------------------------------------------------------
# The whole bake at DEFAULT settings (only photons and resolution set)

def _sphere_bake(rho, photons, **values):
    sphere, _, mesh_area = scenes.closed_sphere(radius=1.0, albedo=rho, subdivisions=3,
                                                power=POWER)
    select_only([sphere])
    job = run_job(photons=photons, resolution=64, **values)
    _, _, level = lightmap_level(job, sphere)
    return job, level, mesh_area


@pytest.mark.usefixtures("fresh_blender_scene")
@pytest.mark.parametrize("rho", [0.3, 0.5, 0.75, 0.9])
def test_closed_sphere_gets_all_the_light_at_default_settings(rho):
    # Tolerance 1 %. With roulette p = rho a photon keeps its flux Phi/N and deposits it
    # J times, J geometric: E[J] = rho/(1-rho), Var J = rho/(1-rho)^2, so the total the
    # lightmap holds has relative noise 1/sqrt(N rho). N rho = 250k photons makes that
    # 0.2 %: 4 sigma is 0.8 %. The level is the area-weighted mean over ~2,000 texels, so
    # the gather's per-texel noise averages out and it follows the total; the area map
    # and the tessellation add ~0.07 % (measured: level vs traced total). The truncation
    # at the default cap is rho^128 <= 1.4e-6. A cap of 8 (the old default) would fail
    # at 0.75 and 0.9 (-10 %, -43 %).
    photons = int(250_000 / rho)
    job, level, mesh_area = _sphere_bake(rho, photons)
    expected = POWER / mesh_area * rho / (1 - rho) / math.pi
    assert job.settings.max_bounces == BakeSettings().max_bounces
    assert level == pytest.approx(expected, rel=0.01), (level / expected - 1)
    # Nothing worth reporting is cut: rho^128, and no photon lives that long here.
    assert job.report.energy_cut < 1e-4
    assert not _cut_warnings(job), job.report.warnings


@pytest.mark.usefixtures("fresh_blender_scene")
@pytest.mark.parametrize("scale", [(-1.0, 1.0, 1.0), (-1.0, -1.0, -1.0), (0.5, 0.5, -2.0)])
def test_a_mirrored_closed_sphere_gets_all_the_light(scale):
    """A negative scale (a mirrored object) turns the world corners' winding the other
    way; the bake flips it back, as Blender does, so the lit side stays the side the
    normals face. Before, such a sphere baked black (0.0 of its level, 'no light
    reached the side its normals face'). Tolerance 1 %, as the default-settings case
    (N rho = 250k photons)."""
    rho = 0.5
    sphere, _, _ = scenes.closed_sphere(radius=1.0, albedo=rho, subdivisions=3, power=POWER)
    sphere.scale = scale
    select_only([sphere])
    job = run_job(photons=int(250_000 / rho), resolution=64)
    _, _, level = lightmap_level(job, sphere)
    # Any closed diffuse enclosure (the squashed one too) receives Phi rho / (1 - rho)
    # in all, so its area-weighted level is that over its world area.
    sphere.data.calc_loop_triangles()
    co = np.array([v.co for v in sphere.data.vertices]) * np.array(scale)
    c = co[np.array([t.vertices[:] for t in sphere.data.loop_triangles])]
    area = 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1).sum()
    expected = POWER / area * rho / (1 - rho) / math.pi
    assert level == pytest.approx(expected, rel=0.01), level / expected - 1
    assert not [w for w in job.report.warnings if "black" in w], job.report.warnings


@pytest.mark.usefixtures("fresh_blender_scene")
def test_a_low_cap_reports_the_energy_it_cuts():
    rho, cap = 0.75, 2
    job, level, mesh_area = _sphere_bake(rho, 100_000, max_bounces=cap)
    # The level is the truncated series; its noise is that of n1 + n2 (< 0.4 %).
    truncated = POWER / mesh_area * (rho + rho ** 2) / math.pi
    assert level == pytest.approx(truncated, rel=0.015)
    # Exact: the cut is rho^B = 0.5625 of the light. The estimate is a smooth function of
    # n1 ~ Bin(N, rho) and n2 ~ Bin(n1, rho) (photons alive at hits 1 and 2); by the delta
    # method (simulated) its relative std is 0.28 % at N = 100k; 2 % is 7 sigma.
    assert job.report.energy_cut == pytest.approx(rho ** cap, rel=0.02)
    (warning,) = _cut_warnings(job)
    assert f"Max Bounces {cap}" in warning and f"{job.report.energy_cut:.1%}" in warning
    assert "raise 'max_bounces'" in warning and "albedo" in warning


@pytest.mark.usefixtures("fresh_blender_scene")
def test_rounds_combine_the_account_photon_weighted():
    rho, cap = 0.75, 2
    # NOISE with an unreachable target: the 32k pilot, then a round up to the 100k cap.
    job, _, _ = _sphere_bake(rho, 100_000, max_bounces=cap, bake_until="NOISE",
                             target_noise=0.001)
    assert job.report.rounds == 2
    # Each round's account is in watts of the whole emission; summed rounds would double.
    total = job.trace_result.deposited_flux[0]
    assert total == pytest.approx(POWER * (rho + rho ** 2), rel=0.015)
    assert job.report.energy_cut == pytest.approx(rho ** cap, rel=0.02)
    assert _cut_warnings(job)


@pytest.mark.usefixtures("fresh_blender_scene")
def test_albedo_one_ends_at_the_cap_and_warns():
    # Albedo 1 (the most scene_data's clamp allows): the roulette never ends a path, so
    # every photon is traced to the cap, deposits max_bounces times, and the lightmap is
    # the truncated series Phi/A B / pi (finite); all but that of an infinite series is cut.
    job, level, mesh_area = _sphere_bake(1.0, 3_000)
    cap = job.settings.max_bounces
    assert job.trace_result.deposits == 3_000 * cap
    assert level == pytest.approx(POWER / mesh_area * cap / math.pi, rel=0.01)
    assert job.report.energy_cut == 1.0
    (warning,) = _cut_warnings(job)
    assert "100.0%" in warning
    assert bake_run.ENERGY_CUT_WARNING == 0.005
