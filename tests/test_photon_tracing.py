"""Photon tracer (engine/photon_tracing.py) on scenes built with numpy and traced
through the default tracer (Embree where embreex loads, else a real mathutils BVHTree;
tests/test_tracers.py compares the two): the closed diffuse sphere of docs/physics.md, a lit plane
with an analytic irradiance, a sun, an emitting mesh and direct lighting with shadows.

Statistics used for the tolerances. Inside a closed sphere with albedo rho = 0.5 the
Russian roulette survival probability is p = rho, so a surviving photon keeps exactly
its flux Phi/N (flux *= rho/p = 1). A photon then deposits Phi/N once per reflection it
survives, J = min(Geometric, B) times (P(J >= k) = rho^k), so the total deposited flux
has mean Phi E[J] and standard deviation Phi sqrt(Var J / N), both exact (computed
below); we allow 4 of those standard deviations.
"""
import math

import numpy as np
import pytest

from photon_gather.engine import lights as L
from photon_gather.engine import photon_tracing as pt
from photon_gather.engine.errors import BakeCancelled
from support.meshes import icosphere
from support.trace_scenes import hang_a_worker, make_scene

RHO = 0.5
B = 8
N = 150_000


def triangle_flux(scene, result):
    T = scene.tri_positions.shape[0]
    return result.flux[0].reshape(-1, 3)[:T]


def j_moments(rho, b):
    """Mean and variance of J = min(Geometric survivals, b), P(J >= k) = rho^k."""
    k = np.arange(1, b + 1)
    mean = (rho ** k).sum()
    second = ((2 * k - 1) * rho ** k).sum()
    return mean, second - mean ** 2


@pytest.fixture(scope="module")
def sphere():
    verts, faces = icosphere(4)  # 5120 triangles
    return verts, faces[:, ::-1].copy()  # wound inward: normals point to the centre


@pytest.fixture(scope="module")
def sphere_runs(sphere):
    verts, faces = sphere
    scene = make_scene(verts, faces, RHO)
    light = L.Light("P", "POINT", (100.0, 80.0, 60.0))
    indirect = pt.trace(scene, [light], [], N, B, 7, store_first_hit=False)
    full = pt.trace(scene, [light], [], N, B, 7, store_first_hit=True)
    return scene, light, indirect, full


def test_sphere_normals_point_inward(sphere):
    verts, faces = sphere
    scene = make_scene(verts, faces, RHO)
    centroids = scene.tri_positions.mean(axis=1)
    assert (np.einsum("ij,ij->i", scene.tri_normals, centroids) < 0).all()


def test_closed_sphere_indirect_total(sphere_runs):
    scene, light, res, _ = sphere_runs
    phi = np.array(light.color_power)
    mean_j, var_j = j_moments(RHO, B)  # truncated geometric sum: rho (1 - rho^B) / (1 - rho)
    assert mean_j == pytest.approx(RHO * (1 - RHO ** B) / (1 - RHO), rel=1e-12)
    total = res.flux[0].sum(axis=(0, 1))
    sigma = phi * math.sqrt(var_j / N)
    assert np.all(np.abs(total - phi * mean_j) < 4 * sigma), (total, phi * mean_j, sigma)
    assert res.photons_emitted == N
    np.testing.assert_allclose(res.emitted_flux, phi, rtol=1e-12)
    # Every ray of a closed sphere hits: rays = N (1 + J) summed, same statistics.
    assert abs(res.rays_cast - N * (1 + mean_j)) < 4 * math.sqrt(N * var_j)
    assert res.deposits == round(total[0] / (phi[0] / N))  # each deposit carries Phi/N


def test_closed_sphere_indirect_uniform_per_area(sphere_runs):
    scene, light, res, _ = sphere_runs
    phi0 = light.color_power[0]
    counts = triangle_flux(scene, res)[:, 0] / (phi0 / N)  # deposits per triangle
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    tri = scene.tri_positions
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    expected = counts.sum() * area / area.sum()  # uniform irradiance: deposits ~ area
    chi2 = ((counts - expected) ** 2 / expected).sum()
    dof = len(counts) - 1
    # Deposits are nearly independent Poisson counts (a path seldom revisits one of 5120
    # triangles), so chi2 ~ dof +- sqrt(2 dof); 5 sigma. A leak, a seam or an area bias of
    # a few percent between triangles (~30 deposits each) would add >> 5 sqrt(2 dof).
    assert abs(chi2 - dof) < 5 * math.sqrt(2 * dof), chi2


def test_first_hit_part_equals_phi(sphere_runs):
    scene, light, indirect, full = sphere_runs
    # Same seed, same paths: the difference is exactly the first-hit deposits, Phi/N per
    # photon, all of which land on the front side. Float64 summation error only.
    diff = full.flux[0].sum(axis=(0, 1)) - indirect.flux[0].sum(axis=(0, 1))
    np.testing.assert_allclose(diff, light.color_power, rtol=1e-9)
    assert full.deposits - indirect.deposits == N


def test_albedo_zero_deposits_nothing_indirect(sphere):
    verts, faces = sphere
    scene = make_scene(verts, faces, 0.0)
    light = L.Light("P", "POINT", (10.0, 10.0, 10.0))
    res = pt.trace(scene, [light], [], 20_000, B, 1, store_first_hit=False)
    assert res.deposits == 0 and res.flux[0].sum() == 0
    assert res.rays_cast == 20_000  # every photon dies at its first hit
    first = pt.trace(scene, [light], [], 20_000, B, 1, store_first_hit=True)
    np.testing.assert_allclose(first.flux[0].sum(axis=(0, 1)), 10.0, rtol=1e-9)


def test_seed_reproducible_and_different(sphere):
    verts, faces = sphere
    scene = make_scene(verts, faces, RHO)
    light = L.Light("P", "POINT", (10.0, 10.0, 10.0))
    a = pt.trace(scene, [light], [], 70_000, B, 3, False)  # two chunks
    b = pt.trace(scene, [light], [], 70_000, B, 3, False)
    c = pt.trace(scene, [light], [], 70_000, B, 4, False)
    assert np.array_equal(a.flux[0], b.flux[0])
    assert not np.array_equal(a.flux[0], c.flux[0])


@pytest.mark.skipif(pt.available_processes(2) < 2, reason="forked workers need Linux")
def test_processes_give_the_same_lightmap_bit_for_bit(sphere):
    """Chunks are seeded by their index and summed in chunk order, so 1, 2 or 3 worker
    processes give identical maps (not merely close ones)."""
    verts, faces = sphere
    scene = make_scene(verts, faces, RHO)
    light = L.Light("P", "POINT", (10.0, 10.0, 10.0))
    one = pt.trace(scene, [light], [], 200_000, B, 5, False, processes=1)
    two = pt.trace(scene, [light], [], 200_000, B, 5, False, processes=2)
    three = pt.trace(scene, [light], [], 200_000, B, 5, False, processes=3)
    assert two.processes == 2 and three.processes == 3
    assert np.array_equal(one.flux[0], two.flux[0])
    assert np.array_equal(one.flux[0], three.flux[0])
    assert np.array_equal(one.flux_a[0], two.flux_a[0])
    assert np.array_equal(one.flux_a[0], three.flux_a[0])
    assert one.rays_cast == two.rays_cast == three.rays_cast


@pytest.mark.skipif(pt.available_processes(2) < 2, reason="forked workers need Linux")
@pytest.mark.parametrize("shared", [True, False])
def test_workers_shared_slots_or_pipe_give_the_same_sums_bit_for_bit(sphere, monkeypatch,
                                                                     shared):
    """Workers add their chunks' words either into their own slot of shared memory
    (``SharedWords``) or send them to the parent (where the slots would take too much
    memory): integer adds, so the maps, the half-A maps, the squared luminance and the
    energy account equal one process's to the bit."""
    if not shared:
        monkeypatch.setattr(pt.photon_sums, "SHARED_BUDGET", 0)
    verts, faces = sphere
    scene = make_scene(verts, faces, RHO)
    # A texel per triangle: 4 chunks would send more words than 2 slots hold.
    assert pt.shared_slots(4, scene.image_sizes, 2) == shared
    light = L.Light("P", "POINT", (10.0, 10.0, 10.0))
    one = pt.trace(scene, [light], [], 200_000, B, 5, False, processes=1)
    two = pt.trace(scene, [light], [], 200_000, B, 5, False, processes=2)
    assert two.processes == 2
    for name in ("flux", "flux_a", "flux_sq"):
        assert np.array_equal(getattr(one, name)[0], getattr(two, name)[0]), name
    assert np.array_equal(one.deposited_by_bounce, two.deposited_by_bounce)
    assert one.rays_cast == two.rays_cast and one.deposits == two.deposits
    assert one.flux[0].sum() > 0
    # Chunks of a small share of a large image send less than slots would hold.
    assert not pt.shared_slots(8, [(1352, 1352)], 2)


@pytest.mark.skipif(pt.available_processes(2) < 2, reason="forked workers need Linux")
def test_a_worker_that_hangs_is_ended_and_the_trace_redone_here(sphere, monkeypatch):
    """A forked worker stuck for good (as one was, in Embree's scene build, on a lock it
    inherited through the fork) does not hang the bake: past the stall limit the pool
    is ended and every chunk traced again in this process, with the sums of one process
    to the bit, and the result says it stalled."""
    import time as time_mod
    verts, faces = sphere
    scene = make_scene(verts, faces, RHO)
    light = L.Light("P", "POINT", (10.0, 10.0, 10.0))
    one = pt.trace(scene, [light], [], 200_000, B, 5, False, processes=1)
    assert not one.stalled
    hang_a_worker(monkeypatch, 2)
    start = time_mod.perf_counter()
    two = pt.trace(scene, [light], [], 200_000, B, 5, False, processes=2)
    # Bounded by the 2 s limit (or one slowest chunk) plus the retrace; without the
    # watchdog the call never returns. 60 s leaves room for a loaded machine.
    assert time_mod.perf_counter() - start < 60
    assert two.stalled and two.processes == 1
    for name in ("flux", "flux_a", "flux_sq"):
        assert np.array_equal(getattr(one, name)[0], getattr(two, name)[0]), name
    assert one.rays_cast == two.rays_cast
    import multiprocessing
    assert multiprocessing.active_children() == []


def test_cancel_stops_worker_processes(sphere):
    verts, faces = sphere
    scene = make_scene(verts, faces, RHO)
    light = L.Light("P", "POINT", (10.0, 10.0, 10.0))
    calls = [0]

    def cancel():
        calls[0] += 1
        return calls[0] > 1
    with pytest.raises(BakeCancelled):
        pt.trace(scene, [light], [], 400_000, B, 5, False, should_cancel=cancel, processes=2)
    import multiprocessing
    assert multiprocessing.active_children() == []


def test_back_side_receives_nothing(sphere):
    verts, faces = sphere
    scene = make_scene(verts, faces[:, ::-1].copy(), RHO)  # normals outward, light inside
    light = L.Light("P", "POINT", (10.0, 10.0, 10.0))
    res = pt.trace(scene, [light], [], 20_000, B, 1, store_first_hit=True)
    assert res.deposits == 0 and res.flux[0].sum() == 0
    assert res.rays_cast > 20_000  # it still bounced (two-sided material)


@pytest.mark.parametrize("scale", [1e-4, 1e5])
def test_scale_invariance(sphere, scale):
    verts, faces = sphere
    n = 40_000
    scene = make_scene(verts * scale, faces, RHO)
    light = L.Light("P", "POINT", (10.0, 10.0, 10.0))
    res = pt.trace(scene, [light], [], n, B, 5, False)
    tri = scene.tri_positions
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    mean_j, var_j = j_moments(RHO, B)
    density = res.flux[0][..., 0].sum() / area
    # Flux per unit area scales as 1/scale^2: compare with the unit sphere's value.
    unit_area = area / scale ** 2
    expected = 10.0 * mean_j / unit_area / scale ** 2
    assert abs(density - expected) < 4 * expected * math.sqrt(var_j / n) / mean_j
    # Self-intersections (an absolute eps) would show as extra rays.
    assert abs(res.rays_cast - n * (1 + mean_j)) < 4 * math.sqrt(n * var_j)


def plane_scene(albedo=0.0, image_index=0):
    """Unit square z = 0, normal +Z, two triangles, lightmap UV = (x, y), 8x8 texels."""
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = verts[faces][:, :, :2]
    return make_scene(verts, faces, albedo, image=np.full(2, image_index, np.int32), lm_uv=uv,
                      sizes=[(8, 8)], center=np.array([0.5, 0.5, 0.2]), radius=1.0)


def test_plane_texel_flux_matches_point_light_irradiance():
    scene = plane_scene()
    pos = np.array([0.3, 0.7, 0.5])  # off centre, so a flipped or swapped UV shows
    P = 12.0
    light = L.Light("P", "POINT", (P, P, P), matrix_world=tuple(
        np.block([[np.eye(3), pos[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]).reshape(-1)))
    n = 200_000
    res = pt.trace(scene, [light], [], n, B, 2, store_first_hit=True)
    got = res.flux[0][..., 0]
    # Analytic: flux per texel = int P/(4 pi) h / r^3 dA, midpoint rule on 64x64 nodes
    # per texel (error < 1e-5 relative, far below the noise).
    g = (np.arange(512) + 0.5) / 512
    x, y = np.meshgrid(g, g)  # y rows first: row index = y, as in the image
    r2 = (x - pos[0]) ** 2 + (y - pos[1]) ** 2 + pos[2] ** 2
    e = P / (4 * math.pi) * pos[2] / r2 ** 1.5
    expected = e.reshape(8, 64, 8, 64).sum(axis=(1, 3)) / 512 ** 2
    p_hit = expected / P
    sigma = P * np.sqrt(p_hit * (1 - p_hit) / n)  # binomial count of photons per texel
    z = (got - expected) / sigma
    assert np.abs(z).max() < 4.5, z  # 64 texels: P(any |z| > 4.5) ~ 4e-4
    assert got[5, 2] > got[2, 5]  # brightest near texel (x=2, y=5), under the light


@pytest.mark.parametrize("soft", [False, True])
def test_a_light_without_shadows_reaches_the_plane_through_a_blocker(soft):
    """A light whose Shadow is off (Light.shadow False) over the plane of the test above,
    with an opaque square (not baked: image -1) between them covering the plane's
    middle: every texel's first-hit flux is the unblocked analytic one (the photons are
    repeated past the blocker, photon_tracing._first_lines), within the same
    binomial bound; with ``soft`` the lamp is a Soft Falloff of radius 0.3, whose weight
    d^2 / (d^2 + r^2) counts the distance from the lamp, not from the blocker. The same
    light with its shadow leaves the covered texels dark."""
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                      [0.25, 0.25, 0.3], [0.75, 0.25, 0.3], [0.75, 0.75, 0.3],
                      [0.25, 0.75, 0.3]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]])
    uv = np.concatenate([verts[faces[:2]][:, :, :2], np.full((2, 3, 2), 0.5)])
    scene = make_scene(verts, faces, 0.0, image=np.array([0, 0, -1, -1], np.int32),
                       lm_uv=uv, sizes=[(8, 8)], center=np.array([0.5, 0.5, 0.2]),
                       radius=1.0)
    pos = np.array([0.45, 0.55, 0.6])
    P, r = 12.0, 0.3
    matrix = tuple(np.block([[np.eye(3), pos[:, None]],
                             [np.zeros((1, 3)), np.ones((1, 1))]]).reshape(-1))
    n = 200_000
    g = (np.arange(512) + 0.5) / 512
    x, y = np.meshgrid(g, g)
    d2 = (x - pos[0]) ** 2 + (y - pos[1]) ** 2 + pos[2] ** 2
    e = P / (4 * math.pi) * pos[2] / d2 ** 1.5 * (d2 / (d2 + r * r) if soft else 1.0)
    expected = e.reshape(8, 64, 8, 64).sum(axis=(1, 3)) / 512 ** 2
    for shadow in (False, True):
        light = L.Light("P", "POINT", (P, P, P), matrix_world=matrix, radius=r if soft else 0.0,
                        soft_falloff=soft, shadow=shadow)
        got = pt.trace(scene, [light], [], n, B, 2, store_first_hit=True).flux[0][..., 0]
        if shadow:
            assert got[3:5, 3:5].max() < 0.02 * expected[3:5, 3:5].min()
            continue
        p_hit = expected / P
        sigma = P * np.sqrt(p_hit * (1 - p_hit) / n)
        z = (got - expected) / sigma
        assert np.abs(z).max() < 4.5, z


def test_unbaked_triangles_and_second_image():
    light = L.Light("P", "POINT", (5.0, 5.0, 5.0), matrix_world=(1, 0, 0, 0.5, 0, 1, 0, 0.5, 0, 0, 1, 0.5, 0, 0, 0, 1))
    unbaked = pt.trace(plane_scene(image_index=-1), [light], [], 5000, B, 0, True)
    assert unbaked.deposits == 0
    scene = plane_scene(image_index=1)
    scene.image_sizes = [(4, 4), (8, 8)]
    res = pt.trace(scene, [light], [], 5000, B, 0, True)
    assert res.flux[0].sum() == 0 and res.flux[1].sum() > 0


def test_texture_albedo_multiplies(sphere):
    verts, faces = sphere
    scene = make_scene(verts, faces, 1.0)
    scene.textures = [np.full((4, 4, 3), RHO, np.float32)]
    scene.tri_texture = np.zeros(len(faces), np.int32)
    scene.tri_texture_uv = np.random.default_rng(0).uniform(-2, 3, (len(faces), 3, 2)).astype(np.float32)
    n = 40_000
    res = pt.trace(scene, [L.Light("P", "POINT", (1.0, 1.0, 1.0))], [], n, B, 0, False)
    mean_j, var_j = j_moments(RHO, B)  # texture 0.5 x albedo 1 behaves as rho = 0.5
    assert abs(res.flux[0][..., 0].sum() - mean_j) < 4 * math.sqrt(var_j / n)


def test_emitter_photons_and_skipped(sphere):
    verts, faces = sphere
    # A small two-sided emitting square at the centre, part of the BVH but not baked.
    sq = np.array([[-0.1, -0.1, 0], [0.1, -0.1, 0], [0.1, 0.1, 0], [-0.1, 0.1, 0]])
    all_v = np.concatenate([verts, sq])
    k = len(verts)
    all_f = np.concatenate([faces, [[k, k + 1, k + 2], [k, k + 2, k + 3]]])
    scene = make_scene(all_v, all_f, 0.0)
    scene.tri_image[-2:] = -1
    em = L.MeshEmitter("Lamp", sq[[[0, 1, 2], [0, 2, 3]]], np.full((2, 3), 2.0))
    black = L.Light("Off", "POINT", (0.0, 0.0, 0.0))
    res = pt.trace(scene, [black], [em], 30_000, B, 0, store_first_hit=True)
    assert res.skipped == ["Off"]
    # All photons leave the emitter (offset off its surface) and hit the sphere once.
    np.testing.assert_allclose(res.flux[0].sum(axis=(0, 1)), 2 * math.pi * 2.0 * 0.04, rtol=1e-9)
    assert res.rays_cast == 30_000


def test_sun_flux_on_floor():
    verts = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    scene = make_scene(verts, faces, 0.0, image=np.zeros(2, np.int32),
                       lm_uv=(verts[faces][:, :, :2] + 1) / 2, sizes=[(4, 4)])
    tilt = math.radians(40)
    c, s = math.cos(tilt), math.sin(tilt)
    sun = L.Light("Sun", "SUN", (3.0, 3.0, 3.0), matrix_world=(1, 0, 0, 0, 0, c, -s, 0, 0, s, c, 0, 0, 0, 0, 1))
    n = 50_000
    res = pt.trace(scene, [sun], [], n, B, 0, True)
    expected = 3.0 * 4.0 * c  # S x area x cos
    disc = 3.0 * math.pi * scene.scene_radius ** 2
    p = expected / disc  # binomial: fraction of the disc's photons that hit the floor
    assert abs(res.flux[0][..., 0].sum() - expected) < 4 * disc * math.sqrt(p * (1 - p) / n)


def test_progress_and_cancel(sphere):
    verts, faces = sphere
    scene = make_scene(verts, faces, RHO)
    light = L.Light("P", "POINT", (1.0, 1.0, 1.0))
    seen = []
    pt.trace(scene, [light], [], 2 * pt.CHUNK + 10, 1, 0, False, progress=seen.append)
    assert seen == [1 / 3, 2 / 3, 1.0]
    with pytest.raises(BakeCancelled):
        pt.trace(scene, [light], [], 1000, 1, 0, False, should_cancel=lambda: True)


def test_direct_lighting_shadows_and_emitter_self_visibility():
    # Floor [-2, 2]^2 at z = 0, a blocker [-0.5, 0.5]^2 at z = 1, point light at z = 2.
    v = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0],
                  [-0.5, -0.5, 1], [0.5, -0.5, 1], [0.5, 0.5, 1], [-0.5, 0.5, 1]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    scene = make_scene(v, f, 0.5, image=np.zeros(4, np.int32), lm_uv=np.zeros((4, 3, 2)), sizes=[(1, 1)])
    light = L.Light("P", "POINT", (8.0, 8.0, 8.0), matrix_world=(1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 2, 0, 0, 0, 1))
    pts = np.array([[0.0, 0.0, 0.0], [1.5, 1.5, 0.0], [0.2, -0.3, 1.0]])
    nrm = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0]])
    e = pt.direct_lighting(scene, [light], [], pts, nrm, 4, 0)
    d2 = np.array([4.0, 1.5 ** 2 * 2 + 4, 1.0 + 0.2 ** 2 + 0.3 ** 2])
    cos = np.array([2, 2, 1]) / np.sqrt(d2)
    exact = 8.0 / (4 * math.pi) * cos / d2
    assert e[0].max() == 0  # under the blocker
    # Exact up to the eps = 1e-6 R push off the surface (R ~ 2.9 here): ~1e-5 relative.
    np.testing.assert_allclose(e[1:, 0], exact[1:], rtol=1e-4)  # unshadowed: no self-hit
    # An emitting rectangle that is itself in the BVH must not shadow its own samples.
    a, b, h = 1.0, 0.5, 0.8
    ev = np.array([[-a, -b, h], [a, -b, h], [a, b, h], [-a, b, h]])
    allv = np.concatenate([v[:4], ev])
    allf = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    scene = make_scene(allv, allf, 0.5, image=np.zeros(4, np.int32), lm_uv=np.zeros((4, 3, 2)), sizes=[(1, 1)])
    em = L.MeshEmitter("E", ev[[[0, 1, 2], [0, 2, 3]]], np.full((2, 3), 1.5))
    m = 500
    e = pt.direct_lighting(scene, [], [em], np.zeros((m, 3)), np.tile([0, 0, 1.0], (m, 1)), 16, 0)[:, 0]
    X, Y = a / h, b / h
    ff = (X / math.sqrt(1 + X * X) * math.atan(Y / math.sqrt(1 + X * X))
          + Y / math.sqrt(1 + Y * Y) * math.atan(X / math.sqrt(1 + Y * Y))) / (2 * math.pi)
    exact = math.pi * 1.5 * 4 * ff  # four corner rectangles
    se = e.std(ddof=1) / math.sqrt(m)
    assert abs(e.mean() - exact) < 4 * se  # 4 standard errors of 500 independent estimates


def test_two_halves_split_the_photons(sphere_runs):
    """Half A (even photon index within each chunk) is part of the flux, holds its share
    of the photons, and A and B are independent estimates of the same total: their
    totals per photon agree within 4 sigma, sigma = Phi sqrt(Var J (1/n_A + 1/n_B))."""
    scene, light, indirect, _ = sphere_runs
    n = indirect.photons_emitted
    full_chunks, rest = divmod(n, pt.CHUNK)
    assert indirect.photons_a == full_chunks * pt.CHUNK // 2 + (rest + 1) // 2
    flux, flux_a = indirect.flux[0], indirect.flux_a[0].astype(np.float64)
    # float32 storage of half A: 1e-6 relative is far below its use (noise of ~1e-2).
    assert (flux_a <= flux * (1 + 1e-6) + 1e-12).all()
    n_a, n_b = indirect.photons_a, n - indirect.photons_a
    total_a = flux_a.sum(axis=(0, 1)) * n / n_a
    total_b = (flux - flux_a).sum(axis=(0, 1)) * n / n_b
    mean_j, var_j = j_moments(RHO, B)
    sigma = indirect.emitted_flux * math.sqrt(var_j * (1 / n_a + 1 / n_b))
    assert (np.abs(total_a - total_b) < 4 * sigma).all(), (total_a, total_b, sigma)
    assert not np.array_equal(total_a, total_b)


def test_rounds_draw_independent_streams(sphere):
    verts, faces = sphere
    scene = make_scene(verts, faces, RHO)
    light = L.Light("P", "POINT", (10.0, 10.0, 10.0))
    first = pt.trace(scene, [light], [], 20_000, B, 3, False)
    again = pt.trace(scene, [light], [], 20_000, B, 3, False, round_index=0)
    second = pt.trace(scene, [light], [], 20_000, B, 3, False, round_index=1)
    second_again = pt.trace(scene, [light], [], 20_000, B, 3, False, round_index=1)
    assert np.array_equal(first.flux[0], again.flux[0])
    assert np.array_equal(second.flux[0], second_again.flux[0])
    assert not np.array_equal(first.flux[0], second.flux[0])
