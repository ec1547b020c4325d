"""The engine side of a bake without a Blender scene (``engine/bake_run.py``,
``bake_gather.py``, and the maths the bake used to keep in the adapter: merging rounds,
capping the direct flux, the automatic radius, planning rounds)."""
import dataclasses

import numpy as np
import pytest

from photon_gather.engine import bake_run, lights, noise, progressive

from photon_gather.gpu_passes import gather
from photon_gather.engine.errors import BakeError
from photon_gather.engine.photon_tracing import TraceResult
from photon_gather.engine.settings import BakeSettings
from support.meshes import cube


# -- merging rounds ---------------------------------------------------------------------
def _maps(rng, shape=(4, 5)):
    return (rng.random(shape + (3,)), rng.random(shape + (3,)).astype(np.float32),
            rng.random(shape))


def test_first_round_is_taken_as_it_is():
    rng = np.random.default_rng(0)
    new = _maps(rng)
    got = progressive.merge_flux((None, None, None), new, 0, 1000)
    assert all(a is b for a, b in zip(got, new))


def test_rounds_merge_photon_weighted():
    """Each round's maps are normalised to its own photons: the merge weights by count,
    the second moment by the count squared (each photon's flux scales by n / after)."""
    rng = np.random.default_rng(1)
    old, new = _maps(rng), _maps(rng)
    flux, flux_a, flux_sq = progressive.merge_flux(old, new, 3000, 1000)
    np.testing.assert_allclose(flux, 0.75 * old[0] + 0.25 * new[0], rtol=1e-12)
    np.testing.assert_allclose(flux_a, 0.75 * old[1] + 0.25 * new[1], rtol=1e-6)
    assert flux_a.dtype == np.float32
    np.testing.assert_allclose(flux_sq, 0.75 ** 2 * old[2] + 0.25 ** 2 * new[2], rtol=1e-12)


def test_equal_rounds_merge_into_the_same_map():
    """Two rounds that measured the same map (as their own averages) give that map."""
    rng = np.random.default_rng(2)
    same = _maps(rng)
    flux, _, _ = progressive.merge_flux(same, same, 5000, 5000)
    np.testing.assert_allclose(flux, same[0], rtol=1e-12)


def _result(n, seconds, bounce):
    return TraceResult(flux=[], photons_emitted=n, rays_cast=2 * n, deposits=n // 2,
                       emitted_flux=np.ones(3), skipped=[], seconds=seconds,
                       photons_a=n // 2, chunk_seconds=seconds, cast_seconds=seconds / 2,
                       deposited_by_bounce=np.full((3, 3), bounce),
                       reflected_by_bounce=np.full((3, 3), 2 * bounce))


def test_trace_accounts_add_up_over_rounds():
    first, second = _result(1000, 1.0, 4.0), _result(3000, 2.0, 8.0)
    assert progressive.merge_trace(None, first, ([], [], [])) is first
    maps = ([np.ones((2, 2, 3))], [np.ones((2, 2, 3), np.float32)], [np.ones((2, 2))])
    got = progressive.merge_trace(first, second, maps)
    assert (got.photons_emitted, got.rays_cast, got.deposits, got.photons_a) == \
        (4000, 8000, 2000, 2000)
    assert (got.seconds, got.chunk_seconds, got.cast_seconds) == (3.0, 3.0, 1.5)
    # Watts of the whole emission, photon-weighted: (4 x 1000 + 8 x 3000) / 4000 = 7.
    np.testing.assert_allclose(got.deposited_by_bounce, 7.0)
    np.testing.assert_allclose(got.reflected_by_bounce, 14.0)
    assert got.flux[0] is maps[0][0] and got.flux_sq[0] is maps[2][0]


# -- the direct flux cap ------------------------------------------------------------------
def test_direct_cap_is_what_all_sources_emit_per_texel_area():
    point = lights.Light("P", "POINT", (100.0, 50.0, 10.0))
    emitter = lights.MeshEmitter(
        "E", np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], float), np.array([[1.0, 2.0, 0.5]]))
    area = np.array([1e-4, 1e-2, 0.0])
    cap = lights.direct_flux_cap([point], [emitter], np.zeros(3), 1.0, area)
    total = float(np.max(lights.emitted_flux(point))) + float(np.max(lights.emitter_flux(emitter)))
    np.testing.assert_allclose(cap[:2], total / area[:2])
    assert np.isfinite(cap[2]) and cap[2] > 1e250  # a zero area never divides by zero


def test_no_direct_cap_with_a_sun_or_without_light():
    sun = lights.Light("S", "SUN", (3.0, 3.0, 3.0))
    point = lights.Light("P", "POINT", (100.0, 100.0, 100.0))
    area = np.ones(2)
    assert lights.direct_flux_cap([point, sun], [], np.zeros(3), 1.0, area) is None
    dark = lights.Light("D", "POINT", (0.0, 0.0, 0.0))
    assert lights.direct_flux_cap([dark], [], np.zeros(3), 1.0, area) is None


# -- the automatic radius -----------------------------------------------------------------
@pytest.mark.parametrize("photons,res,images", [(5_000, 64, 1), (200_000, 64, 1),
                                                (2_000_000, 256, 3), (10, 16, 1)])
def test_bake_radius_is_the_noise_rule_at_the_atlas_fill(photons, res, images):
    per_texel = photons / (images * res * res * gather.ATLAS_FILL)
    cap = max(1, (res - 1) // 8)
    want = gather.auto_radius(per_texel, 0.05, "EPANECHNIKOV", max_radius=cap)
    assert gather.bake_radius(photons, res, images, 0.05) == want <= cap


def test_choose_radius_only_for_the_one_radius_gathers():
    for method, changed in (("LOOP", True), ("SURFACE", False)):
        run = bake_run.BakeRun(BakeSettings(gather_method=method, photons=5_000,
                                            resolution=64))
        one = bake_run.MeshData(name="a", positions=np.zeros((3, 3)),
                                triangles=np.array([[0, 1, 2]]), loops=np.array([[0, 1, 2]]),
                                corner_normals=np.zeros((1, 3, 3)),
                                material=np.zeros(1, np.int64))
        run.scene = bake_run.SceneDescription(records=[one], bake_records=[one], materials=[])
        run.choose_radius()
        assert (run.report.kernel_radius >= 1) == changed
        assert (run.settings.kernel_radius == run.report.kernel_radius) == changed


# -- planning rounds ----------------------------------------------------------------------
def test_photons_bake_has_one_round():
    run = bake_run.BakeRun(BakeSettings())
    assert run.next_round(500_000, 500_000, 0.1) == 0


def test_noise_round_that_hits_the_cap_says_what_the_target_needs():
    run = bake_run.BakeRun(BakeSettings(bake_until="NOISE", photons=100_000,
                                        target_noise=0.01))
    run.report.noise, run.report.rounds = 0.05, 2
    run.report.photons_for_target = noise.photons_for_noise(100_000, 0.05, 0.01)
    assert run.next_round(100_000, 100_000, 0.1) == 0
    (warning,) = list(run.warnings)
    assert "not reached" in warning and "the most 'photons' allows" in warning
    assert f"{2_500_000:,}" in warning


def test_noise_round_plans_what_the_target_needs():
    run = bake_run.BakeRun(BakeSettings(bake_until="NOISE", photons=10_000_000,
                                        target_noise=0.03))
    run.report.noise, run.report.rounds = 0.06, 1
    want, why = progressive.next_noise_round(32_768, 10_000_000, 0.06, 0.03, 1)
    assert why == "" and run.next_round(32_768, 10_000_000, 0.1) == want > 32_768 * 3


def test_time_reserve():
    assert progressive.time_reserve(0.5, 0.2, 3) == pytest.approx(0.76)


# -- reading the lights, and a whole engine bake without Blender --------------------------
def _room():
    """A closed unit box seen from inside (the cube's faces turned inward), albedo 0.5,
    plus a dark light and a point light in the middle."""
    v, f = cube(2.0, (-1.0, -1.0, -1.0))
    f = f[:, ::-1].copy()
    t = len(f)
    loops = np.arange(3 * t).reshape(t, 3)
    corners = v[f]
    n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    mesh = bake_run.MeshData(name="Room", positions=v, triangles=f, loops=loops,
                             corner_normals=np.repeat(n[:, None], 3, axis=1),
                             material=np.zeros(t, np.int64))
    return mesh, [bake_run.MaterialInfo("Grey", (0.5, 0.5, 0.5))]


def _description(mesh, materials, light_list):
    from mathutils.bvhtree import BVHTree  # bpy (imported by conftest) makes it importable
    return bake_run.SceneDescription(
        records=[mesh], bake_records=[mesh], materials=materials, lights=light_list,
        build_bvh=lambda verts, tris: BVHTree.FromPolygons(verts, tris, all_triangles=True))


def test_prepare_lights_skips_dark_lights_and_finds_emitting_meshes():
    mesh, materials = _room()
    dark = lights.Light("Dark", "POINT", (0.0, 0.0, 0.0))
    run = bake_run.BakeRun(BakeSettings())
    run.scene = _description(mesh, materials, [dark])
    with pytest.raises(BakeError, match="no light to bake"):
        run.prepare_lights()
    assert run.report.skipped == ["light 'Dark' (emits no power)"]
    glowing = [dataclasses.replace(materials[0], emission=(1.0, 1.0, 1.0))]
    run = bake_run.BakeRun(BakeSettings())
    run.scene = _description(mesh, glowing, [dark])
    run.prepare_lights()
    assert [e.name for e in run.emitters] == ["Room"] and run.lights == []
    np.testing.assert_allclose(run.scene_center, 0.0, atol=1e-12)
    assert run.scene_radius == pytest.approx(np.sqrt(3.0))


def test_engine_bakes_a_closed_room_without_a_blender_scene():
    """The stages end to end on numpy meshes: inside a closed room of albedo rho lit by a
    point light the indirect irradiance averages rho/(1-rho) of the direct light's
    E = P / (room area) (the closed-room energy balance), within the photon noise."""
    mesh, materials = _room()
    power = 40.0
    point = lights.Light("Lamp", "POINT", (power, power, power))
    run = bake_run.BakeRun(BakeSettings(photons=40_000, resolution=32, seed=3,
                                        processes=1))
    run.scene = _description(mesh, materials, [point])
    run.prepare_lights()
    run.choose_radius()
    run.build_uvs()
    run.texel_maps()
    steps = list(run.trace_and_gather())
    assert steps[-1][1] == "Gathering on the GPU"
    (group,) = run.groups
    covered = group.maps.surface_id > 0
    area = group.maps.area
    level = float((group.irradiance[covered] @ lights.LUMINANCE * area[covered]).sum()
                  / area[covered].sum())
    want = 0.5 / (1 - 0.5) * power / 24.0  # 6 faces of 2 x 2 m
    assert level == pytest.approx(want, rel=0.03)
    assert run.report.photons == 40_000 and run.report.rounds == 1
    assert run.report.noise is not None and group.rgba.shape == (32, 32, 4)
