"""The two ray casters (engine/raycast.py): Embree (embreex, batched) and Blender's
BVHTree (one Python call per ray, the reference). One photon estimator runs on both; only
the cast differs. Checked here: the casts agree ray by ray; the photon maps agree per
texel within the photon noise (closed sphere, Cornell box); each tracer is deterministic
per seed and process count; the tracer setting, its fallback where embreex does not load,
and the report.

Noise used for the tolerances: a texel's luminance sum L = sum of its photons' deposits w
has variance estimated by flux_sq = sum w^2 (independent photons; a photon depositing
twice in one texel is rare at these texel counts), so two independent bakes give per
texel z = (L1 - L2) / sqrt(sq1 + sq2) ~ N(0, 1): over M texels mean(z) has standard
deviation 1/sqrt(M) and mean(z^2) has sqrt(2/M). We allow 4 of those.
"""
import dataclasses
import math
import pathlib
import subprocess
import sys

import bpy
import numpy as np
import pytest

import photon_gather
from photon_gather.engine import lights as L
from photon_gather.engine import photon_tracing as pt
from photon_gather.engine import raycast
from photon_gather.engine.errors import BakeError
from photon_gather.engine.settings import BakeSettings
from devkit import scenes
from support.bake_helpers import bake_error, run_job, select_only, small_scene
from support.meshes import cube, icosphere
from support.trace_scenes import hang_a_worker, make_scene

ROOT = pathlib.Path(photon_gather.__file__).resolve().parent
RHO = 0.5
POWER = 100.0

needs_embree = pytest.mark.skipif(not raycast.embree_available(),
                                  reason="embreex does not load here")


def _sphere_scene():
    verts, faces = icosphere(3)  # 1280 triangles, one texel each
    return make_scene(verts, faces[:, ::-1].copy(), RHO)  # wound inward


def _box_scene():
    """A room (cube, inward) with a box inside, 5 cm above the floor: shared edges and
    corners, grazing rays, closed (no ray escapes). (Coincident faces, a box standing on
    the floor, are a tie either caster breaks its own way: engine/validity.py.)"""
    v, f = cube(2.0, (-1.0, -1.0, -1.0))
    bv, bf = cube(0.6, (0.1, -0.5, -0.95))
    verts = np.concatenate([v, bv])
    faces = np.concatenate([f[:, ::-1], bf + len(v)])
    return make_scene(verts, faces, RHO)


def _with(scene, tracer):
    return dataclasses.replace(scene, tracer=tracer)


def _luminance(result, T):
    lum = result.flux[0].reshape(-1, 3)[:T] @ np.asarray(L.LUMINANCE)
    return lum, result.flux_sq[0].reshape(-1)[:T]


def _z(a, b):
    (la, sa), (lb, sb) = a, b
    ok = (sa + sb) > 0
    return (la[ok] - lb[ok]) / np.sqrt(sa[ok] + sb[ok])


# --------------------------------------------------------------------------------------
# The casts

@needs_embree
@pytest.mark.parametrize("build", [_sphere_scene, _box_scene], ids=["sphere", "box"])
def test_casters_agree_ray_by_ray(build):
    scene = build()
    rng = np.random.default_rng(3)
    n = 50_000
    o = rng.uniform(-0.9, 0.9, (n, 3)) * (0.5 if build is _sphere_scene else 1.0)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    embree, bvh = raycast.EmbreeCaster(scene.tri_positions), raycast.BVHTreeCaster(scene.bvh)
    te, de = embree.cast(o, d)
    tb, db = bvh.cast(o, d)
    # Both hit a triangle for every ray (closed rooms); the same one except where a ray
    # meets a shared edge, which float32 may give to either side: 1 in 1,000 at most.
    assert (te >= 0).all() and (tb >= 0).all()
    assert (te == tb).mean() >= 0.999
    # Float32 intersections, ~1e-7 of the scene's size (2): 1e-5 is 50x that.
    np.testing.assert_allclose(de, db, rtol=0, atol=1e-5)
    # Shadow rays: unblocked exactly where the first hit lies beyond the reach (the reach
    # set half-way to the hit or 10 % past it; never within float32 noise of a surface).
    reach = np.where(rng.random(n) < 0.5, 0.5, 1.1) * db
    want = reach < db
    assert np.array_equal(embree.unblocked(o, d, reach), want)
    assert np.array_equal(bvh.unblocked(o, d, reach), want)
    # A reach of zero or less is unblocked by definition (no distance to cover).
    assert embree.unblocked(o[:3], d[:3], np.array([0.0, -1.0, 0.0])).all()
    assert bvh.unblocked(o[:3], d[:3], np.array([0.0, -1.0, 0.0])).all()


@needs_embree
def test_triangle_index_is_the_row_with_degenerate_triangles():
    """Embree leaves degenerate triangles out of its BVH, yet primID stays the row of
    tri_positions (the tracer's tables are indexed by it)."""
    tri = np.array([[[0, 0, 1], [1, 0, 1], [0, 1, 1]],
                    [[0, 0, 0], [0, 0, 0], [0, 0, 0]],   # a point
                    [[0, 0, 2], [1, 0, 2], [0, 1, 2]]], float)
    caster = raycast.EmbreeCaster(tri)
    o = np.array([[0.2, 0.2, 0.0], [0.2, 0.2, 1.5], [5.0, 5.0, 0.0]])
    d = np.tile([0.0, 0.0, 1.0], (3, 1))
    t, dist = caster.cast(o, d)
    assert t.tolist() == [0, 2, -1]
    np.testing.assert_allclose(dist, [1.0, 0.5, 0.0], atol=1e-6)  # float32 of exact values


# --------------------------------------------------------------------------------------
# One estimator: the same photons, the same flux

@needs_embree
def test_same_seed_traces_the_same_photons_in_the_closed_sphere():
    """Only the cast differs: in the closed sphere (every ray hits, one texel per
    triangle) both tracers draw the same random numbers for the same photons and land
    them in the same texels. A ray that meets a shared edge may go to the neighbouring
    triangle on one tracer (none did in 400k rays here): at most 0.1 % of the flux may
    move, against 2 % photon noise per texel."""
    scene = _sphere_scene()
    light = L.Light("P", "POINT", (POWER,) * 3)
    e = pt.trace(_with(scene, "EMBREE"), [light], [], 100_000, 128, 7, False)
    b = pt.trace(_with(scene, "BVHTREE"), [light], [], 100_000, 128, 7, False)
    assert (e.tracer, b.tracer) == ("EMBREE", "BVHTREE")
    moved = np.abs(e.flux[0] - b.flux[0]).sum() / b.flux[0].sum()
    assert moved <= 1e-3, moved
    assert abs(e.rays_cast - b.rays_cast) <= 1e-3 * b.rays_cast


@needs_embree
def test_flux_per_texel_agrees_within_noise_in_the_closed_sphere():
    scene = _sphere_scene()
    T = scene.tri_positions.shape[0]
    light = L.Light("P", "POINT", (POWER,) * 3)
    n = 150_000
    e = pt.trace(_with(scene, "EMBREE"), [light], [], n, 128, 11, False)
    b = pt.trace(_with(scene, "BVHTREE"), [light], [], n, 128, 12, False)  # independent
    z = _z(_luminance(e, T), _luminance(b, T))
    assert z.size == T
    assert abs(z.mean()) < 4 / math.sqrt(z.size), z.mean()
    assert abs((z ** 2).mean() - 1) < 4 * math.sqrt(2 / z.size), (z ** 2).mean()
    # The totals: each photon deposits Phi/N J times, J = number of reflections it
    # survives (P(J >= k) = rho^k), so the total has sd Phi sqrt(Var J / N) (exact); the
    # difference of two independent totals sqrt(2) that; 4 of those. Mean: Phi rho/(1-rho).
    k = np.arange(1, 129)
    mean_j = (RHO ** k).sum()
    var_j = ((2 * k - 1) * RHO ** k).sum() - mean_j ** 2
    sd = POWER * math.sqrt(var_j / n)
    te, tb = e.flux[0][..., 0].sum(), b.flux[0][..., 0].sum()
    assert abs(te - tb) < 4 * math.sqrt(2) * sd
    assert abs(te - POWER * mean_j) < 4 * sd


@needs_embree
@pytest.mark.usefixtures("fresh_blender_scene")
def test_flux_per_texel_agrees_within_noise_on_the_cornell_box():
    """The whole bake (UVs, texel owners, the area light, rays escaping the open front) on
    each tracer, independent seeds: per texel z over the texels that hold photons in both,
    and the flux per object (z from the same sums: photons of one object's texels)."""
    made = scenes.cornell_box(with_camera=False)
    objects = [ob for ob in made.values() if ob.type == "MESH"]
    select_only(objects)
    jobs = {tracer: run_job(objects=objects, photons=300_000, resolution=64, seed=seed,
                            tracer=tracer, auto_kernel=False, kernel_radius=1)
            for tracer, seed in (("EMBREE", 1), ("BVHTREE", 2))}
    for tracer, job in jobs.items():
        assert job.report.tracer == tracer
        assert job.trace_result.tracer == tracer
    g_e, g_b = jobs["EMBREE"].groups[0], jobs["BVHTREE"].groups[0]
    w = np.asarray(L.LUMINANCE)
    le, lb = g_e.flux.reshape(-1, 3) @ w, g_b.flux.reshape(-1, 3) @ w
    se, sb = g_e.flux_sq.reshape(-1), g_b.flux_sq.reshape(-1)
    lit = (se > 0) & (sb > 0)
    z = (le[lit] - lb[lit]) / np.sqrt(se[lit] + sb[lit])
    # Nearly every valid texel holds photons of both bakes (~360 photons each on average).
    assert z.size >= 0.9 * int(g_e.valid.sum()) and z.size > 700, z.size
    assert abs(z.mean()) < 4 / math.sqrt(z.size), z.mean()
    # Texels with few photons give heavier tails than N(0, 1) (the variance is itself
    # estimated from them); their mean z^2 rises by ~1/photons per texel, < 2 % here.
    assert abs((z ** 2).mean() - 1) < 4 * math.sqrt(2 / z.size) + 0.02, (z ** 2).mean()
    owner = np.asarray(g_e.objects).reshape(-1)
    assert np.array_equal(owner, np.asarray(g_b.objects).reshape(-1))  # same layout
    for i in np.unique(owner[owner > 0]):
        sel = owner == i
        zi = (le[sel].sum() - lb[sel].sum()) / math.sqrt(se[sel].sum() + sb[sel].sum())
        # A photon's deposits in one object's texels over its bounces add up, so the
        # sum of squares understates that sum's variance (the closed-sphere totals: by
        # E[J^2]/E[J] ~ 3 at albedo 0.5, ~1.7 here at the box's mean albedo); 4 sigma of
        # the understated sd times sqrt(3).
        assert abs(zi) < 4 * math.sqrt(3), (i, zi)


# --------------------------------------------------------------------------------------
# Deterministic per seed, for any process count

@pytest.mark.parametrize("tracer", ["EMBREE", "BVHTREE"])
def test_each_tracer_is_deterministic(tracer):
    if tracer == "EMBREE" and not raycast.embree_available():
        pytest.skip("embreex does not load here")
    scene = _box_scene()
    light = L.Light("P", "POINT", (POWER,) * 3,
                    matrix_world=(1, 0, 0, -0.4, 0, 1, 0, 0.3, 0, 0, 1, 0.5, 0, 0, 0, 1))
    runs = [pt.trace(_with(scene, tracer), [light], [], 150_000, 128, 5, False, processes=p)
            for p in (1, 1, 2)]
    assert all(r.tracer == tracer for r in runs)
    if pt.available_processes(2) >= 2:
        assert runs[2].processes == 2
    for r in runs[1:]:
        for key in ("flux", "flux_a", "flux_sq"):
            for x, y in zip(getattr(runs[0], key), getattr(r, key)):
                assert np.array_equal(x, y), key
        assert r.rays_cast == runs[0].rays_cast
        assert np.array_equal(r.deposited_by_bounce, runs[0].deposited_by_bounce)
    other = pt.trace(_with(scene, tracer), [light], [], 150_000, 128, 6, False)
    assert not np.array_equal(other.flux[0], runs[0].flux[0])


@pytest.mark.skipif(pt.available_processes(2) < 2, reason="forked workers need Linux")
@needs_embree
def test_workers_cast_through_the_scene_the_parent_committed(monkeypatch, tmp_path):
    """The parent builds and commits the Embree scene before it forks (and casts with it
    first, as the invalid-texel test does); the forked workers build none of their own
    (a build in a worker is where one hung, on a TBB lock inherited through the fork)
    and give the same maps as one process, to the bit."""
    import os
    log = tmp_path / "builds"
    made = raycast.EmbreeCaster.__init__

    def logged(self, tri_positions):
        with open(log, "a") as out:
            out.write(f"{os.getpid()}\n")
        made(self, tri_positions)
    monkeypatch.setattr(raycast.EmbreeCaster, "__init__", logged)
    scene = _with(_sphere_scene(), "EMBREE")
    parent = raycast.caster(scene)
    parent.cast(np.zeros((4, 3)), np.tile([0.0, 0.0, 1.0], (4, 1)))
    light = L.Light("P", "POINT", (POWER,) * 3)
    one = pt.trace(scene, [light], [], 200_000, 128, 9, False, processes=1)
    two = pt.trace(scene, [light], [], 200_000, 128, 9, False, processes=2)
    assert two.processes == 2
    assert raycast.caster(scene) is parent
    assert log.read_text().split() == [str(os.getpid())]  # one build, in the parent
    assert np.array_equal(one.flux[0], two.flux[0])
    assert np.array_equal(one.flux_sq[0], two.flux_sq[0])
    # A fresh scene traced with workers at once: built in the parent before the fork.
    log.unlink()
    fresh = _with(_sphere_scene(), "EMBREE")
    three = pt.trace(fresh, [light], [], 200_000, 128, 9, False, processes=2)
    assert log.read_text().split() == [str(os.getpid())]
    assert np.array_equal(one.flux[0], three.flux[0])


@needs_embree
def test_direct_term_agrees_between_tracers():
    """Next-event estimation with each tracer's shadow rays (same seed, same samples):
    the same irradiance at points lit, shadowed and in the penumbra of an area light."""
    v = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0],
                  [-0.5, -0.5, 1], [0.5, -0.5, 1], [0.5, 0.5, 1], [-0.5, 0.5, 1]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]])
    scene = make_scene(v, f, 0.5, image=np.zeros(4, np.int32), lm_uv=np.zeros((4, 3, 2)),
                       sizes=[(1, 1)])
    light = L.Light("A", "AREA", (50.0, 50.0, 50.0), size=0.6, size_y=0.6,
                    matrix_world=(1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 2, 0, 0, 0, 1))
    g = np.linspace(-1.9, 1.9, 40)
    pts = np.stack(np.meshgrid(g, g, indexing="ij") + [np.zeros((40, 40))], -1).reshape(-1, 3)
    nrm = np.tile([0.0, 0.0, 1.0], (pts.shape[0], 1))
    e = pt.direct_lighting(_with(scene, "EMBREE"), [light], [], pts, nrm, 16, 3)
    b = pt.direct_lighting(_with(scene, "BVHTREE"), [light], [], pts, nrm, 16, 3)
    assert (e[:, 0] == 0).sum() > 20 and (e[:, 0] > 0).sum() > 1000  # umbra and light
    # The same shadow rays: a sample may differ only for a ray grazing the blocker's edge
    # within float32 noise, one sample of 16 (6 %) at a texel, at no more than 1 in 200.
    differs = ~np.isclose(e[:, 0], b[:, 0], rtol=1e-9, atol=0)
    assert differs.mean() <= 0.005
    np.testing.assert_allclose(e[~differs], b[~differs], rtol=1e-9)


# --------------------------------------------------------------------------------------
# The setting, the fallback, the report

def test_tracer_setting_is_checked():
    assert BakeSettings().tracer == "AUTO"
    for value in ("AUTO", "EMBREE", "BVHTREE"):
        assert BakeSettings(tracer=value).validated().tracer == value
    with pytest.raises(BakeError, match="'tracer' is 'OPTIX'"):
        BakeSettings(tracer="OPTIX").validated()
    assert raycast.resolve("BVHTREE") == "BVHTREE"
    assert raycast.resolve("AUTO") == ("EMBREE" if raycast.embree_available() else "BVHTREE")


def _hide_embreex(monkeypatch):
    for name in ("embreex", "embreex.rtcore_scene", "embreex.mesh_construction"):
        monkeypatch.setitem(sys.modules, name, None)  # import now raises ImportError
    assert not raycast.embree_available()


def test_without_embreex_auto_traces_with_the_bvhtree(monkeypatch):
    _hide_embreex(monkeypatch)
    assert raycast.resolve("AUTO") == "BVHTREE"
    scene = _sphere_scene()  # tracer AUTO
    r = pt.trace(scene, [L.Light("P", "POINT", (POWER,) * 3)], [], 20_000, 128, 1, False)
    assert r.tracer == "BVHTREE"
    assert isinstance(raycast.caster(scene), raycast.BVHTreeCaster)
    # The same deposits as asking for the BVHTree (the same cast, the same estimator).
    asked = pt.trace(_with(scene, "BVHTREE"), [L.Light("P", "POINT", (POWER,) * 3)], [],
                     20_000, 128, 1, False)
    assert np.array_equal(r.flux[0], asked.flux[0])
    with pytest.raises(BakeError, match="Tracer 'EMBREE' was asked for, but the embreex"):
        raycast.resolve("EMBREE")


@pytest.mark.usefixtures("fresh_blender_scene")
def test_bake_reports_the_tracer_and_falls_back(monkeypatch):
    small_scene()
    job = run_job()
    expected = "EMBREE" if raycast.embree_available() else "BVHTREE"
    assert job.report.tracer == expected
    assert job.report.rays_per_second > 0
    assert f"traced with {raycast.LABELS[expected]} (" in job.report.summary()
    assert job.report.rays_per_second == pytest.approx(
        job.trace_result.rays_cast / job.trace_result.seconds)
    _hide_embreex(monkeypatch)
    job = run_job()
    assert job.report.tracer == "BVHTREE"
    assert "traced with BVHTree (" in job.report.summary()
    message = bake_error(tracer="EMBREE")  # and the failed bake changed nothing
    assert "Tracer 'EMBREE' was asked for, but the embreex module does not load" in message
    assert "set Tracer to Auto or BVHTree" in message


@pytest.mark.skipif(pt.available_processes(2) < 2, reason="forked workers need Linux")
@pytest.mark.usefixtures("fresh_blender_scene")
def test_a_bake_whose_worker_hangs_finishes_and_says_so(monkeypatch):
    """A whole bake with two tracing processes, one of which never answers on its
    second chunk: the bake ends (the watchdog retraces in Blender's process), its
    lightmap is a one-process bake's to the bit, and the report warns."""
    from photon_gather.operators import images as images_mod
    objects = small_scene()
    one = run_job(photons=140_000, processes=1)
    before = images_mod.read_pixels(objects[0].photon_gather.lightmap).copy()
    assert not any("stopped answering" in w for w in one.report.warnings)
    hang_a_worker(monkeypatch, 1)
    job = run_job(photons=140_000, processes=2)
    assert any("A photon-tracing worker process stopped answering" in w
               for w in job.report.warnings), job.report.warnings
    after = images_mod.read_pixels(objects[0].photon_gather.lightmap)
    assert np.array_equal(before, after)
    import multiprocessing
    assert multiprocessing.active_children() == []


@pytest.mark.usefixtures("fresh_blender_scene")
def test_batch_tracer_argument(tmp_path):
    small_scene()
    blend = tmp_path / "room.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    proc = subprocess.run([sys.executable, str(ROOT / "batch.py"), str(blend), "bake",
                           "--photons", "20000", "--resolution", "32", "--no-save",
                           "--tracer", "BVHTREE"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "traced with BVHTree (" in proc.stdout
    proc = subprocess.run([sys.executable, str(ROOT / "batch.py"), str(blend), "bake",
                           "--tracer", "OPTIX"], capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "OPTIX" in proc.stderr
