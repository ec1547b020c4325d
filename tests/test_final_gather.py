"""The final gather through a glossy lobe (engine/final_gather.py, engine/ggx.py) for
specular 'VIEW' (issue 11), on the closed sphere of docs/physics.md: every texel of its
lightmap holds the same irradiance E, so the radiance leaving every wall is kd E / pi,
uniform in direction, and a glossy texel inside must reflect L_env x R(v), R(v) the
lobe's directional albedo, here computed by quadrature (tests/test_specular.py's
``directional_albedo``), independently of the visible-normal sampling under test.
"""
import numpy as np
import pytest

from photon_gather.engine import final_gather as fg
from photon_gather.engine import ggx
from photon_gather.gpu_passes import view_gather as vg
from support.meshes import icosphere
from support.trace_scenes import make_scene
from test_specular import directional_albedo

KD = 0.5
E0 = np.pi  # irradiance of every texel: walls send L_env = KD E0 / pi = 0.5


@pytest.fixture(scope="module")
def closed_sphere():
    """Icosphere (1,280 triangles, normals inward), one lightmap texel per triangle, each
    triangle its own chart (surface id = triangle + 1), every texel E0."""
    verts, faces = icosphere(3)
    faces = faces[:, ::-1].copy()
    scene = make_scene(verts, faces, KD)
    t = len(faces)
    w, h = scene.image_sizes[0]
    scene.tri_chart = np.arange(1, t + 1)
    sid = np.zeros(h * w, np.int64)
    sid[:t] = np.arange(1, t + 1)
    image = {"irradiance": np.full((h, w, 3), E0), "surface_id": sid.reshape(h, w),
             "valid": None}
    tri = verts[faces]
    return scene, image, tri.mean(axis=1), scene.tri_normals


def _radiance(scene, image, brdf=None, baked=None):
    if baked is not None:
        scene.tri_image = np.where(baked, 0, -1).astype(np.int32)
    return fg.Radiance(scene, [image], np.zeros(len(scene.tri_normals), np.int64),
                       [brdf or vg.Brdf("DIFFUSE", (KD,) * 3)], [False])


def _points(closed_sphere, eye, count=300):
    scene, image, centre, normal = closed_sphere
    pick = np.arange(0, len(centre), len(centre) // count)[:count]
    p, n = centre[pick] * 0.999, normal[pick]  # a hair inside, off the wall
    return p, n, vg.view_directions(p[None], eye)[0]


def _lobe(brdf, m):
    kd, fd0, f0, f90, alpha, spec, fd90 = vg._lobe(brdf)
    return np.tile(f0, (m, 1)), np.tile(f90, (m, 1)), np.full(m, alpha)


@pytest.mark.parametrize("brdf", [
    vg.Brdf("PRINCIPLED", (0.9, 0.6, 0.3), metallic=1.0, roughness=0.3),
    vg.Brdf("PRINCIPLED", (0.73,) * 3, metallic=1.0, roughness=0.8),
    vg.Brdf("GLOSSY", (0.9, 0.8, 0.5), roughness=0.5)], ids=["metal-r03", "metal-r08", "glossy-r05"])
def test_final_gather_reflects_the_directional_albedo_of_a_uniform_room(closed_sphere, brdf):
    """L_spec = L_env R(n.v) per texel: the mean over 300 texels within 1 % (measured
    0.02 / 0.18 / 0.06 %; the quadrature resolves R to 2e-3 down to roughness 0.3, the
    texels' spread, 1.2-1.9 % from 64 stratified samples each, makes the mean's sigma
    ~0.1 %), and every texel within 6 sigma of that spread (the per-texel estimates are
    skewed, not Gaussian: a lobe that dips under the horizon; measured at most 4.5
    sigma)."""
    scene, image, _, _ = closed_sphere
    p, n, v = _points(closed_sphere, (0.3, 0.2, -0.1))
    f0, f90, alpha = _lobe(brdf, len(p))
    total, lost, weight = fg.gather(scene, _radiance(scene, image, baked=np.ones(len(scene.tri_normals), bool)),
                                    p, n, v, f0, f90, alpha, 64, seed=3)
    assert np.all(lost == 0)
    nv = np.einsum("ij,ij->i", n, v)
    grid = np.linspace(0.05, 1.0, 40)
    r = np.array([directional_albedo(brdf, c) for c in grid])
    expected = KD * E0 / np.pi * np.stack([np.interp(nv, grid, r[:, c]) for c in range(3)], 1)
    ratio = total.sum(axis=0) / expected.sum(axis=0)
    assert np.all(np.abs(ratio - 1) < 0.01), ratio
    # The lobe's mean weight is R itself (L = 1): the same check without the rays.
    assert np.all(np.abs(weight.sum(axis=0) / expected.sum(axis=0) * KD - 1) < 0.01)
    spread = np.std(total[:, 0] / expected[:, 0])
    dev = np.abs(total[:, 0] / expected[:, 0] - 1)
    assert spread < 0.05 and dev.max() < 6 * max(spread, 1e-3), (spread, dev.max())


def test_multiscatter_scale_makes_a_white_lobe_keep_all_light():
    """Cycles' Multiscatter GGX: a white (F = 1) lobe reflects all light, so the scale
    times the single-scattering albedo (quadrature, independent of ggx's visible-normal
    estimate of E) is 1 within the quadrature's 0.5 % at roughness 0.3 to 1 (the
    single-scattering albedo alone is 0.6-0.99 there, so the test tells them apart)."""
    for roughness in (0.3, 0.8, 1.0):
        brdf = vg.Brdf("GLOSSY", (1.0,) * 3, roughness=roughness)
        alpha = roughness ** 2
        for mu in (0.3, 0.6, 0.95):
            r = directional_albedo(brdf, mu)[0]
            s = ggx.energy_scale(np.array([alpha]), np.array([mu]), np.ones((1, 3)),
                                 np.ones((1, 3)))[0, 0]
            assert abs(r * s - 1) < 0.005, (roughness, mu, r, s)
    r1 = directional_albedo(vg.Brdf("GLOSSY", (1.0,) * 3, roughness=1.0), 0.6)[0]
    assert r1 < 0.8


def test_final_gather_is_deterministic_per_seed(closed_sphere):
    """Same seed: bit-identical; another seed: other samples (some texel differs)."""
    scene, image, _, _ = closed_sphere
    p, n, v = _points(closed_sphere, (0.0, 0.3, 0.2), count=50)
    f0, f90, alpha = _lobe(vg.Brdf("PRINCIPLED", (0.8,) * 3, metallic=1.0, roughness=0.3), 50)
    rad = _radiance(scene, image, baked=np.ones(len(scene.tri_normals), bool))
    a = fg.gather(scene, rad, p, n, v, f0, f90, alpha, 16, seed=1)
    b = fg.gather(scene, rad, p, n, v, f0, f90, alpha, 16, seed=1)
    c = fg.gather(scene, rad, p, n, v, f0, f90, alpha, 16, seed=2)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0])


def test_unbaked_geometry_falls_back_to_the_callers_estimate(closed_sphere):
    """Half the sphere without a lightmap: the rays that meet it count nothing and
    their lobe weight is handed back as the fallback share; filled with an exact
    stand-in (the uniform room's L_env R, what the reservoirs estimate there) the sum
    is the whole room's answer (1 %, as above), and the share is the unbaked half's
    (between 0.25 and 0.75 over the texels: the eye sits off-centre). Unbaked emitters
    count nothing and are no fallback (their light is direct)."""
    scene, image, centre, _ = closed_sphere
    brdf = vg.Brdf("PRINCIPLED", (0.73,) * 3, metallic=1.0, roughness=0.5)
    p, n, v = _points(closed_sphere, (0.2, -0.1, 0.1))
    f0, f90, alpha = _lobe(brdf, len(p))
    baked = centre[:, 2] > 0
    whole, _, weight = fg.gather(scene, _radiance(scene, image, baked=np.ones_like(baked)),
                                 p, n, v, f0, f90, alpha, 64, seed=5)
    part, lost, weight_b = fg.gather(scene, _radiance(scene, image, baked=baked),
                                     p, n, v, f0, f90, alpha, 64, seed=5)
    assert np.array_equal(weight, weight_b)
    share = lost / weight
    assert 0.25 < share[:, 0].mean() < 0.75
    filled = part + share * whole  # the stand-in: the baked room's own answer per texel
    assert np.abs(filled.sum(axis=0) / whole.sum(axis=0) - 1).max() < 0.01
    assert np.all(part[:, 0] <= whole[:, 0] + 1e-12)
    rad = fg.Radiance(scene, [image], np.zeros(len(baked), np.int64),
                      [vg.Brdf("DIFFUSE", (KD,) * 3)], [True])
    scene.tri_image = np.where(baked, 0, -1).astype(np.int32)
    rad.tri_image = scene.tri_image
    _, lost_e, _ = fg.gather(scene, rad, p, n, v, f0, f90, alpha, 64, seed=5)
    assert np.all(lost_e == 0)
    scene.tri_image = np.zeros(len(baked), np.int32)
