"""Specular 'VIEW' (issue 11): photon directions per texel with the paper's
luminance-proportional resampling (engine/photon_dirs.py), the view-dependent gather
(gpu_passes/view_gather.py, gather_view.frag.glsl) and the bake that uses them.

Physics checks use the closed diffuse sphere of docs/physics.md: inside it the indirect
radiance is the same in every direction, so the photons reaching a texel come from a
cosine-weighted hemisphere and a BRDF's microfacet lobe must gather to
E/pi x R(v), R(v) = integral f_spec cos dw its directional albedo (computed here by
quadrature, independently of the sampling). Noise tolerances are 4 sigma, sigma the
spread of the independent per-texel terms measured in the same run.
"""
import numpy as np
import pytest

from photon_gather.engine import lights as L
from photon_gather.engine import photon_dirs as pd
from photon_gather.engine import photon_tracing as pt
from photon_gather.gpu_passes import view_gather as vg
from photon_gather.engine.settings import BakeSettings
from support.meshes import icosphere
from support.trace_scenes import make_scene

LUMA = np.asarray(L.LUMINANCE)


def _hits(rng, texels=40, n=6000):
    """Synthetic hits: texel, flux (luminance spread over 3 decades), unit direction
    whose z correlates with the luminance (a statistic the pick must weigh right)."""
    texel = rng.integers(0, texels, n)
    lum = 10.0 ** rng.uniform(-2, 1, n)
    colour = rng.uniform(0.2, 1.0, (n, 3))
    flux = colour * (lum / (colour @ LUMA))[:, None]
    z = np.clip(np.log10(lum) / 3 + 2 / 3 + rng.normal(0, 0.05, n), 0.01, 1.0)
    phi = rng.uniform(0, 2 * np.pi, n)
    s = np.sqrt(1 - z * z)
    return texel, flux, np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def _reservoirs(texel, flux, direction, seed, texels=40, k=pd.RESERVOIRS):
    maps = pd.DirectionMaps.empty(texels, 1, k)
    maps.merge(*pd.reduce(texel, flux, direction, np.random.default_rng(seed), k))
    return maps


# ------------------------------------------------------------------ resampling

def test_resampling_keeps_each_texels_total_power():
    """The kept photons of a texel's reservoirs carry its whole luminance: each kept
    hit's power is scaled to sum L / L(Phi_i), so sum_k L(power_k) = sum_i L(Phi_i)
    (float64 sums: 1e-6 is a loose bound, the error is ~1e-15)."""
    texel, flux, direction = _hits(np.random.default_rng(0))
    maps = _reservoirs(texel, flux, direction, 1)
    kept = (maps.power() @ LUMA).sum(axis=-1)[0]
    total = np.bincount(texel, weights=flux @ LUMA, minlength=40)
    assert np.all(total > 0)
    assert np.abs(kept / total - 1).max() < 1e-6
    # And with one reservoir per texel, as the paper keeps one photon.
    one = _reservoirs(texel, flux, direction, 1, k=1)
    assert np.abs((one.power() @ LUMA).sum(axis=-1)[0] / total - 1).max() < 1e-6


def test_resampling_is_unbiased_over_seeds():
    """Over many seeds the mean of sum_k power_k g(w_k) is sum_i Phi_i g(w_i) (g = the
    direction's z, which correlates with luminance): within 1 % and within 4 sigma of
    the seeds' own scatter. A uniform pick (power Phi_i x hits) is 10 %+ off on the same
    hits, so the test tells the two apart."""
    rng = np.random.default_rng(2)
    texel, flux, direction = _hits(rng, texels=1, n=400)
    exact = (flux * direction[:, 2:3]).sum(axis=0)
    samples = []
    for seed in range(3000):
        maps = _reservoirs(texel, flux, direction, 100 + seed, texels=1)
        samples.append((maps.power()[0, 0] * maps.direction[0, 0, :, 2:3]).sum(axis=0))
    samples = np.array(samples)
    mean = samples.mean(axis=0)
    sigma = samples.std(axis=0) / np.sqrt(len(samples))
    assert np.all(np.abs(mean / exact - 1) < 0.01), mean / exact
    assert np.all(np.abs(mean - exact) < 4 * sigma)
    uniform = flux.sum(axis=0) * direction[:, 2].mean()
    assert np.all(np.abs(uniform / exact - 1) > 0.1)


def test_reservoir_merge_is_commutative_and_exact():
    """Two chunks merge to the same reservoirs in either order (smaller race key, summed
    weights), and the merged weight is the chunks' total."""
    rng = np.random.default_rng(3)
    t1, f1, d1 = _hits(rng)
    t2, f2, d2 = _hits(rng)
    a = pd.reduce(t1, f1, d1, np.random.default_rng(7))
    b = pd.reduce(t2, f2, d2, np.random.default_rng(8))
    ab, ba = pd.DirectionMaps.empty(40, 1), pd.DirectionMaps.empty(40, 1)
    ab.merge(*a)
    ab.merge(*b)
    ba.merge(*b)
    ba.merge(*a)
    assert np.array_equal(ab.key, ba.key)
    assert np.array_equal(ab.chroma, ba.chroma)
    assert np.array_equal(ab.direction, ba.direction)
    assert np.allclose(ab.weight, ba.weight, rtol=1e-14)
    total = np.bincount(np.concatenate([t1, t2]), weights=np.concatenate([f1, f2]) @ LUMA,
                        minlength=40)
    assert np.allclose(ab.weight.sum(axis=-1)[0], total, rtol=1e-12)


@pytest.fixture(scope="module")
def sphere():
    verts, faces = icosphere(4)  # 5120 triangles, one texel each
    return verts, faces[:, ::-1].copy()


def test_directions_do_not_change_the_photons_and_merge_alike_for_any_process_count(sphere):
    """Collecting directions changes no photon path (its own generator): the flux maps
    are bit-identical to a trace without them. The reservoirs of 1, 2 and 3 processes
    are bit-identical (chunks keyed by index, merged in chunk order)."""
    scene = make_scene(*sphere, 0.5)
    light = L.Light("P", "POINT", (10.0, 10.0, 10.0))
    plain = pt.trace(scene, [light], [], 150_000, 8, 5, False)
    runs = [pt.trace(scene, [light], [], 150_000, 8, 5, False, processes=p, directions=4)
            for p in (1, 2, 3)]
    assert plain.dirs is None
    assert np.array_equal(plain.flux[0], runs[0].flux[0])
    for other in runs[1:]:
        for name in ("key", "weight", "chroma", "direction"):
            assert np.array_equal(getattr(runs[0].dirs[0], name), getattr(other.dirs[0], name))
    kept = (runs[0].dirs[0].power() @ LUMA).sum(axis=-1)
    lum = runs[0].flux[0] @ LUMA
    assert np.abs(kept - lum).max() <= 1e-9 * lum.max()


def test_rounds_merge_like_the_flux_maps(sphere):
    """Two rounds' reservoirs merged photon-weighted (merge_rounds) hold the combined
    flux map's luminance per texel, as progressive.merge_flux combines the maps."""
    from photon_gather.engine import progressive

    scene = make_scene(*sphere, 0.5)
    light = L.Light("P", "POINT", (10.0, 10.0, 10.0))
    r0 = pt.trace(scene, [light], [], 70_000, 8, 5, False, directions=4)
    r1 = pt.trace(scene, [light], [], 130_000, 8, 5, False, directions=4, round_index=1)
    merged = pd.merge_rounds(r0.dirs, r1.dirs, 70_000, 130_000)[0]
    flux, _, _ = progressive.merge_flux((r0.flux[0], r0.flux_a[0], r0.flux_sq[0]),
                                        (r1.flux[0], r1.flux_a[0], r1.flux_sq[0]),
                                        70_000, 130_000)
    lum = flux @ LUMA
    assert np.abs((merged.power() @ LUMA).sum(axis=-1) - lum).max() <= 1e-9 * lum.max()


# ------------------------------------------------------------------ BRDFs and the gather

def directional_albedo(brdf, nv, n_grid=400):
    """R(v) = integral over the hemisphere of f_spec(l, v) cos(l) dl, rgb, by a midpoint
    grid in (cos theta, phi): 400 x 800 resolves a roughness 0.3 lobe to 2e-3."""
    mu = (np.arange(n_grid) + 0.5) / n_grid
    ph = (np.arange(2 * n_grid) + 0.5) / (2 * n_grid) * 2 * np.pi
    m, p = np.meshgrid(mu, ph, indexing="ij")
    s = np.sqrt(1 - m * m)
    l = np.stack([s * np.cos(p), s * np.sin(p), m], -1)
    v = np.array([np.sqrt(1 - nv * nv), 0.0, nv])
    kd, fd0, f0, f90, alpha, spec, fd90 = vg._lobe(brdf)
    f = vg.ggx_specular(l, np.broadcast_to(v, l.shape), np.broadcast_to([0, 0, 1.0], l.shape),
                        f0, f90, np.full(l.shape[:2], alpha))
    return (f * m[..., None]).sum(axis=(0, 1)) * (1 / n_grid) * (np.pi / n_grid)


@pytest.fixture(scope="module")
def sphere_trace(sphere):
    """The closed sphere (albedo 0.5, point light at the centre) traced with directions;
    one texel per triangle, so each texel's own surface id keeps the gather to itself."""
    verts, faces = sphere
    scene = make_scene(verts, faces, 0.5)
    light = L.Light("P", "POINT", (100.0, 100.0, 100.0))
    res = pt.trace(scene, [light], [], 600_000, 16, 3, False, directions=4)
    t = len(faces)
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    d = res.dirs[0]
    return dict(
        flux=res.flux[0].reshape(-1, 3)[:t], power=d.power().reshape(-1, 4, 3)[:t][None],
        direction=d.direction.reshape(-1, 4, 3)[:t].astype(np.float64)[None],
        area=area[None], sid=np.arange(1, t + 1)[None], normal=scene.tri_normals[None],
        position=tri.mean(axis=1)[None], t=t)


def _gather(st, brdf, eye, gpu=None):
    params = vg.texel_params([brdf], np.zeros((1, st["t"]), int))
    view = vg.view_directions(st["position"], eye)
    args = (st["power"], st["direction"], st["area"], st["sid"], st["normal"], None,
            np.ones((1, st["t"]), int), view, params, 0.9)
    spec = vg.spec_gather_gpu(gpu, *args) if gpu is not None else vg.spec_gather_numpy(*args)
    return spec[0].astype(np.float64), view[0], params


def _lobe_matches_uniform_radiance(st, brdf, eye):
    """(measured / expected, |difference| / sigma) of the area-weighted microfacet sum
    against E/pi R(n.v) per texel."""
    spec, view, _ = _gather(st, brdf, eye)
    nv = np.einsum("ij,ij->i", st["normal"][0], view)
    grid = np.linspace(0.02, 1.0, 25)
    r = np.array([directional_albedo(brdf, c)[0] for c in grid])
    expected = st["flux"][:, 0] / st["area"][0] / np.pi * np.interp(nv, grid, r) * st["area"][0]
    got = spec[:, 0] * st["area"][0]
    sigma = np.sqrt(((got - expected) ** 2).sum())
    return got.sum() / expected.sum(), abs(got.sum() - expected.sum()) / sigma


@pytest.mark.parametrize("brdf", [
    vg.Brdf("PRINCIPLED", (0.5, 0.5, 0.5), roughness=1.0),
    vg.Brdf("PRINCIPLED", (0.9, 0.6, 0.3), metallic=1.0, roughness=0.5),
    vg.Brdf("GLOSSY", (0.8, 0.8, 0.8), roughness=0.3)], ids=["r1", "metal-r05", "glossy-r03"])
def test_lobe_gathers_its_directional_albedo_under_uniform_light(sphere_trace, brdf):
    """The resampled photons' directions are right: under uniform incident radiance the
    microfacet gather is E/pi x R(v) (1 % level from the 4 reservoirs x 5120 texels at
    roughness 1, ~1.5 % at 0.3; asserted within 4 sigma and 6 %)."""
    ratio, z = _lobe_matches_uniform_radiance(sphere_trace, brdf, (0.3, 0.2, -0.1))
    assert z < 4 and abs(ratio - 1) < 0.06, (ratio, z)


def test_roughness_one_principled_is_diffuse_within_its_fresnel(sphere_trace):
    """Principled, metallic 0, roughness 1, the default Specular IOR Level 0.5 (F0 0.04):
    L = (1 - F_d(n.v)) rho E/pi + E/pi R(v). Against the Diffuse BSDF's rho E/pi the
    ratio is 1 - F_d + R/rho: measured here (eye at the sphere's centre, n.v = 1) at
    1 - 0.04 + 0.0123/0.5 = 0.985, i.e. within the 4 % Fresnel difference of diffuse."""
    st = sphere_trace
    rho = 0.5
    principled = vg.Brdf("PRINCIPLED", (rho,) * 3, roughness=1.0)
    spec, view, params = _gather(st, principled, (0.0, 0.0, 0.0))
    e = st["flux"] / st["area"][0][:, None]
    l_p = vg.diffuse_weight(params, st["normal"], view[None])[0] * e / np.pi + spec
    l_d = rho * e / np.pi
    ratio = (l_p[:, 0] * st["area"][0]).sum() / (l_d[:, 0] * st["area"][0]).sum()
    expected = 1 - 0.04 + directional_albedo(principled, 1.0)[0] / rho
    assert abs(expected - 0.985) < 0.002
    assert abs(ratio - expected) < 0.01, (ratio, expected)
    assert abs(ratio - 1) < 0.04


def test_glossy_texel_changes_with_the_eye_and_a_diffuse_one_does_not(sphere_trace):
    """The same photons gathered for two eye points: a glossy (roughness 0.3) texel's L
    moves by 10 %+ on average, a Diffuse BSDF texel's is bit-identical (its L is
    rho E/pi, no photon direction in it)."""
    st = sphere_trace
    e = st["flux"] / st["area"][0][:, None]
    glossy = vg.Brdf("GLOSSY", (0.8,) * 3, roughness=0.3)
    diffuse = vg.Brdf("DIFFUSE", (0.8,) * 3)
    out = {}
    for name, brdf in (("glossy", glossy), ("diffuse", diffuse)):
        for eye in ((0.0, 0.0, 0.0), (0.6, 0.0, 0.0)):
            spec, view, params = _gather(st, brdf, eye)
            out[name, eye] = vg.diffuse_weight(params, st["normal"], view[None])[0] * e / np.pi + spec
    a, b = out["glossy", (0.0, 0.0, 0.0)], out["glossy", (0.6, 0.0, 0.0)]
    assert np.mean(np.abs(a - b) / np.maximum(a, 1e-12)) > 0.1
    assert np.array_equal(out["diffuse", (0.0, 0.0, 0.0)], out["diffuse", (0.6, 0.0, 0.0)])


def test_gpu_matches_the_numpy_reference(gl_ctx, sphere_trace):
    """gather_view.frag.glsl computes spec_gather_numpy's estimator: on random
    reservoirs over two surfaces with radii 1-4, and on the sphere's photons, within
    1e-4 of the largest value (float32 against float64 sums of <= 81 x 4 terms)."""
    rng = np.random.default_rng(1)
    h = w = 24
    sid = np.ones((h, w), np.int32)
    sid[:, 12:] = 2
    sid[:2] = 0
    normal = np.zeros((h, w, 3))
    normal[..., 2] = 1
    normal[5:9, 3:7] = (0.6, 0.0, 0.8)  # rejected by the 0.9 normal test
    y, x = np.mgrid[0:h, 0:w] * 0.1
    pos = np.stack([x, y, np.zeros((h, w))], -1)
    d = rng.normal(size=(h, w, 4, 3))
    d[..., 2] = np.abs(d[..., 2])
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    power = rng.random((h, w, 4, 3))
    area = rng.uniform(0.005, 0.01, (h, w))
    valid = rng.random((h, w)) > 0.1
    mats = np.zeros((h, w), int)
    mats[:, 12:] = 1
    params = vg.texel_params([vg.Brdf("PRINCIPLED", (0.8, 0.5, 0.3), metallic=0.7, roughness=0.3),
                              vg.Brdf("GLOSSY", (0.9, 0.9, 0.9), roughness=0.5)], mats)
    view = vg.view_directions(pos, (1.0, 2.0, 3.0))
    args = (power, d, area, sid, normal, valid, rng.integers(1, 5, (h, w)), view, params, 0.9)
    ref = vg.spec_gather_numpy(*args)
    with gl_ctx:
        gpu = vg.spec_gather_gpu(gl_ctx, *args)
    assert ref.max() > 0
    assert np.abs(gpu - ref).max() <= 1e-4 * ref.max()
    glossy = vg.Brdf("GLOSSY", (0.8,) * 3, roughness=0.3)
    ref, _, _ = _gather(sphere_trace, glossy, (0.3, 0.2, -0.1))
    with gl_ctx:
        gpu, _, _ = _gather(sphere_trace, glossy, (0.3, 0.2, -0.1), gpu=gl_ctx)
    assert np.abs(gpu - ref).max() <= 1e-4 * ref.max()


def _random_dirs(rng, h, w):
    """Random direction reservoirs (K = 4) over an (h, w) image, above z = 0."""
    from photon_gather.engine import photon_dirs as pd_

    d = rng.normal(size=(h, w, 4, 3))
    d[..., 2] = np.abs(d[..., 2])
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return pd_.DirectionMaps(key=np.ones((h, w, 4)), weight=rng.random((h, w, 4)),
                             chroma=rng.random((h, w, 4, 3)).astype(np.float32),
                             direction=d.astype(np.float32))


def _lobe_image(rng, h, w):
    """A flat metallic chart inside an (h, w) image with random reservoirs and radii:
    (surface_id, normal, position, dirs, area, radius, params)."""
    sid = np.zeros((h, w), np.int32)
    sid[4:40, 6:44] = 1
    normal = np.zeros((h, w, 3))
    normal[..., 2] = 1
    y, x = np.mgrid[0:h, 0:w] * 0.1
    pos = np.stack([x, y, np.zeros((h, w))], -1)
    dirs = _random_dirs(rng, h, w)
    area = rng.uniform(0.005, 0.01, (h, w))
    radius = rng.integers(1, 5, (h, w))
    params = vg.texel_params([vg.Brdf("PRINCIPLED", (0.8, 0.5, 0.3), metallic=1.0,
                                      roughness=0.3)], np.where(sid > 0, 0, -1))
    return sid, normal, pos, dirs, area, radius, params


def test_view_gather_of_a_window_of_lobe_texels_is_the_whole_images(gl_ctx):
    """view_gather gathers the lobe only at ``lobes`` and only over the window of those
    texels and their radius (the final gather's texels need none): there its lobe is
    the whole image's gather, bit for bit (the same sums in the same order, numpy's and
    the GPU's each), elsewhere 0, and the diffuse lobe everywhere as without a mask."""
    rng = np.random.default_rng(3)
    h = w = 48
    sid, normal, pos, dirs, area, radius, params = _lobe_image(rng, h, w)
    lobes = np.zeros((h, w), bool)
    lobes[10:16, 20:25] = True
    lobes[30, 8] = True
    irradiance = rng.random((h, w, 3))
    eye = (1.0, 2.0, 3.0)
    view = vg.view_directions(pos, eye)
    only = vg.TexelParams(**{**vars(params), "spec": params.spec & lobes})
    args = (dirs.power(), dirs.direction, area, sid, normal, None, radius, view, only, 0.9)
    scale = vg.multiscatter_scale(only, normal, view)
    whole = vg.spec_gather_numpy(*args) * scale
    assert vg._lobe_window(only.spec, sid, radius) != (slice(0, h), slice(0, w))
    plain = vg.view_gather(irradiance, None, area, sid, normal, pos, None, radius, eye,
                           params, 0.9, use_gpu=False)
    for use_gpu in (False, True):
        got = vg.view_gather(irradiance, dirs, area, sid, normal, pos, None, radius, eye,
                             params, 0.9, use_gpu=use_gpu, lobes=lobes)
        assert whole[lobes].min() > 0 and not got.specular[~lobes].any()
        if got.method_used == "GPU":
            with gl_ctx:
                whole_gpu = vg.spec_gather_gpu(gl_ctx, *args).astype(np.float64)
            assert np.array_equal(got.specular, whole_gpu * scale)
        assert np.abs(got.specular - whole).max() <= 1e-4 * whole.max()  # float32 GPU
        if got.method_used == "NUMPY":
            assert np.array_equal(got.specular, whole)
        np.testing.assert_array_equal(got.radiance - got.specular, plain.radiance)


def test_a_kept_view_gatherer_equals_view_gather_for_every_eye(gl_ctx):
    """The live preview's ViewGatherer, kept between eyes (its GL pass and reservoirs
    made once): its picture for each of two eyes, and after new reservoirs, is
    view_gather's for the same inputs bit for bit (the same pass on the same float32
    inputs, numpy's and the GPU's each); the eyes' pictures differ."""
    rng = np.random.default_rng(5)
    h = w = 48
    sid, normal, pos, dirs, area, radius, params = _lobe_image(rng, h, w)
    irradiance = rng.random((h, w, 3))
    later = _random_dirs(rng, h, w)
    eyes = [(1.0, 2.0, 3.0), (4.0, 0.5, 1.0)]
    for use_gpu in (False, True):
        viewer = vg.ViewGatherer(area, sid, normal, pos, None, radius, params, 0.9,
                                 use_gpu=use_gpu)
        try:
            pictures = []
            for d in (dirs, later):
                viewer.photons(d)
                for eye in eyes:
                    got = viewer.gather(irradiance, eye)
                    want = vg.view_gather(irradiance, d, area, sid, normal, pos, None,
                                          radius, eye, params, 0.9, use_gpu=use_gpu)
                    assert got.method_used == want.method_used
                    assert np.array_equal(got.radiance, want.radiance)
                    pictures.append(got.specular)
                # A quick picture: view_gather's at radii of at most 2.
                got = viewer.gather(irradiance, eyes[1], most=2)
                want = vg.view_gather(irradiance, d, area, sid, normal, pos, None,
                                      np.minimum(radius, 2), eyes[1], params, 0.9,
                                      use_gpu=use_gpu)
                assert np.array_equal(got.radiance, want.radiance)
            assert got.method_used == ("GPU" if use_gpu else "NUMPY")
        finally:
            viewer.release()
        lobe = sid > 0
        assert pictures[0][lobe].min() > 0
        # Another eye, or other reservoirs, change the lobe by far more than float32.
        for other in pictures[1:]:
            assert np.mean(np.abs(other[lobe] - pictures[0][lobe])) > \
                0.05 * np.mean(pictures[0][lobe])


def test_brdf_is_reciprocal_and_diffuse_only_is_detected():
    """f_r(l, v) = f_r(v, l) for the microfacet lobe; a Principled BSDF with metallic 0
    and Specular IOR Level 0 (the test scenes' Lambertian material) has no lobe, so a
    scene of them collects no directions."""
    rng = np.random.default_rng(4)
    a = rng.normal(size=(100, 3))
    a[:, 2] = np.abs(a[:, 2])
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = rng.normal(size=(100, 3))
    b[:, 2] = np.abs(b[:, 2])
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    n = np.broadcast_to([0.0, 0.0, 1.0], a.shape)
    f0, f90 = np.full(3, 0.5), np.ones(3)
    alpha = np.full(100, 0.2)
    assert np.allclose(vg.ggx_specular(a, b, n, f0, f90, alpha),
                       vg.ggx_specular(b, a, n, f0, f90, alpha), rtol=1e-12)
    assert vg.Brdf("PRINCIPLED", (0.7,) * 3, roughness=1.0, specular_level=0.0).diffuse_only
    assert not vg.Brdf("PRINCIPLED", (0.7,) * 3, roughness=1.0).diffuse_only
    assert vg.Brdf("DIFFUSE").diffuse_only and not vg.Brdf("GLOSSY").diffuse_only
    assert BakeSettings().specular == "DIFFUSE"


# ------------------------------------------------------------------ the bake (Blender)

def _cornell(floor=None):
    """The Cornell box (Lambertian Principled materials, camera in front); ``floor``:
    (metallic, roughness) of a Principled floor of base colour 0.73."""
    from devkit import scenes
    from support import bake_helpers as bh

    made = scenes.cornell_box()
    if floor is not None:
        mat = scenes.make_material("FloorMetal", scenes.WHITE)
        bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
        bsdf.inputs["Metallic"].default_value, bsdf.inputs["Roughness"].default_value = floor
        bsdf.inputs["Specular IOR Level"].default_value = 0.5
        made["Floor"].data.materials.clear()
        made["Floor"].data.materials.append(mat)
    objects = [o for o in made.values() if o.type == "MESH"]
    bh.select_only(objects)
    bh.configure(photons=60_000, resolution=32, processes=1)
    return made, objects


def _albedo_map(job, group):
    """The base colour of every covered texel's material (its chart's)."""
    lut = vg.chart_materials(group.records, group.chart_ids)
    albedo = np.array([m.albedo for m in job.engine.scene.materials])
    sid = group.maps.surface_id
    return albedo[lut[sid]], sid > 0


@pytest.mark.usefixtures("fresh_blender_scene")
def test_view_on_an_all_diffuse_scene_is_albedo_times_the_diffuse_lightmap():
    """Every material Lambertian: VIEW collects no directions (the report says so) and
    its lightmap is albedo x the DIFFUSE lightmap of the same photons (float32
    rounding: 1e-6), wired without the x base colour."""
    import bpy
    from photon_gather.operators import images as images_mod
    from photon_gather.operators import material as material_mod
    from support import bake_helpers as bh

    made, objects = _cornell()
    diffuse = bh.run_job(objects)
    d_rgb = images_mod.read_pixels(made["Floor"].photon_gather.lightmap)[..., :3].copy()
    view = bh.run_job(objects, specular="VIEW")
    v_rgb = images_mod.read_pixels(made["Floor"].photon_gather.lightmap)[..., :3]
    group = view.engine.groups[0]
    assert group.dirs is None and group.view is not None
    assert any("every baked material is diffuse" in s for s in view.report.skipped)
    albedo, covered = _albedo_map(view, group)
    expected = albedo * d_rgb
    assert np.abs(v_rgb[covered] - expected[covered]).max() <= 1e-6 * expected.max()
    assert diffuse.report.summary().split(",")[0] == view.report.summary().split(",")[0]
    mul = material_mod._ours_named(made["Floor"].active_material.node_tree, "Multiply")
    assert tuple(mul.inputs[1].default_value) == (1.0, 1.0, 1.0)
    assert not mul.inputs[1].is_linked
    bh.run_job(objects)  # back to DIFFUSE: x base colour again
    assert tuple(mul.inputs[1].default_value)[:3] == pytest.approx(scenes_white())
    assert bpy.context.scene.photon_gather.specular == "DIFFUSE"


def scenes_white():
    from devkit import scenes
    return scenes.WHITE


@pytest.mark.usefixtures("fresh_blender_scene")
def test_view_bake_of_a_metallic_floor_follows_the_camera():
    """A metallic floor (roughness 0.3): VIEW collects directions, the floor's texels
    change when the camera moves (by 10 %+ on average) while the diffuse walls' stay
    bit-identical (same photons, Lambertian); the walls are albedo x DIFFUSE."""
    from photon_gather.operators import images as images_mod
    from support import bake_helpers as bh

    made, objects = _cornell(floor=(1.0, 0.3))
    bh.configure(resolution=64)
    first = bh.run_job(objects, specular="VIEW")
    group = first.engine.groups[0]
    assert group.dirs is not None
    assert not any("photon directions" in s for s in first.report.skipped)
    a = images_mod.read_pixels(made["Floor"].photon_gather.lightmap)[..., :3].copy()
    made["Camera"].location = (0.4, -1.2, 0.9)
    second = bh.run_job(objects, specular="VIEW")
    b = images_mod.read_pixels(made["Floor"].photon_gather.lightmap)[..., :3]
    lut = vg.chart_materials(group.records, group.chart_ids)
    sid = group.maps.surface_id
    names = [m.name for m in first.engine.scene.materials]
    floor = (sid > 0) & (lut[sid] == names.index("FloorMetal"))
    walls = (sid > 0) & ~floor
    assert floor.sum() > 50 and walls.sum() > 50
    assert np.mean(np.abs(a[floor] - b[floor]) / np.maximum(a[floor], 1e-9)) > 0.1
    assert np.array_equal(a[walls], b[walls])


def _cycles_reference(ob, size, samples=1024):
    """Cycles' view bake of ``ob`` (devkit ``cycles_view_bake``: COMBINED {INDIRECT,
    DIFFUSE, GLOSSY} from the active camera) for two seeds: (a, b, covered)."""
    from devkit import cycles_bake as cb

    a, covered = cb.cycles_view_bake([ob], "PhotonLightmap", size, size, samples, seed=1)
    b, _ = cb.cycles_view_bake([ob], "PhotonLightmap", size, size, samples, seed=2)
    return a, b, covered


def _against_cycles(ours, group, ob, reference=None):
    """(level, relative RMSE with Cycles' noise subtracted, Cycles' noise of the two
    references' mean) of ``ours`` (H, W, 3) against ``reference`` (_cycles_reference,
    baked here when None) over the whole, valid texels."""
    a, b, covered = reference or _cycles_reference(ob, ours.shape[0])
    m = covered & group.valid & (group.maps.coverage >= 0.999)
    assert m.sum() > 150
    o, ra, rb = ours[m] @ LUMA, a[m] @ LUMA, b[m] @ LUMA
    ref = (ra + rb) / 2
    noise2 = np.mean((ra - rb) ** 2) / 4
    rmse = np.sqrt(max(np.mean((o - ref) ** 2) - noise2, 0.0)) / ref.mean()
    return o.mean() / ref.mean(), rmse, np.sqrt(noise2) / ref.mean()


def _metal_box(roughness, seed=0, photons=1_000_000):
    """The Cornell box with a metallic floor of ``roughness``, every object baked into
    its own 32^2 lightmap (atlas OBJECT) with ``photons``, VIEW from a camera that sees
    the floor at n.v >= 0.43 (Cycles bends no view direction). Returns (made, job)."""
    from support import bake_helpers as bh

    made, objects = _cornell(floor=(1.0, roughness))
    made["Camera"].location = (0.0, -1.6, 1.2)
    bh.select_only(objects)
    bh.configure(photons=photons, resolution=32, processes=1, seed=seed, atlas="OBJECT")
    return made, bh.run_job(objects, specular="VIEW")


def _lightmap(made, job, name):
    from photon_gather.operators import images as images_mod

    ob = made[name]
    group = next(g for g in job.engine.groups if any(r.name == name for r in g.records))
    rgb = images_mod.read_pixels(ob.photon_gather.lightmap)[..., :3].astype(np.float64)
    return ob, group, rgb


@pytest.mark.usefixtures("fresh_blender_scene")
def test_metallic_floor_against_cycles():
    """The issue's glossy scene, small: the Cornell box with a metallic floor of
    roughness 0.3 at 32^2, 1 M photons, against Cycles' view bake from the same camera
    (two seeds x 1024 samples, their noise, ~4.7 %, subtracted). The floor's lobe is too
    sharp for the reservoirs, so it takes the final gather through the lobe, which
    looks up the walls' lightmaps (photons reflect off the metal through its lobe).
    Measured for seeds 0 / 1 / 2: level 1.012 / 1.010 / 1.015, RMSE 6.6 / 6.8 / 6.8 %
    (the reservoirs alone: 25 %). Asserted: level within 3 % and RMSE below 9 % (the
    issue's goal is 10 %; the margin over the measured 6.8 % is a third of Cycles'
    remaining noise)."""
    from devkit import scenes

    made, job = _metal_box(0.3, seed=0)
    ob, group, ours = _lightmap(made, job, "Floor")
    assert group.dirs is not None and group.dirs.reservoirs == 16
    fg = group.final_gathered[(group.maps.surface_id > 0) & group.valid]
    assert fg.mean() > 0.95
    reference = _cycles_reference(ob, 32)  # the same layout for every seed
    results = [_against_cycles(ours, group, ob, reference)]
    for seed in (1, 2):
        scenes.reset()
        made, job = _metal_box(0.3, seed=seed)
        ob, group, ours = _lightmap(made, job, "Floor")
        results.append(_against_cycles(ours, group, ob, reference))
    for level, rmse, noise in results:
        assert noise < 0.05
        assert abs(level - 1) < 0.03, results
        assert rmse < 0.09, results


@pytest.mark.usefixtures("fresh_blender_scene")
def test_walls_beside_a_metallic_floor_against_cycles():
    """The diffuse objects of the metal-floor box: the photons that meet the metal now
    reflect through its lobe (as Cycles' light does), so the short box's face in front
    of the mirror-like floor is no longer lit by a diffuse floor. Against Cycles (1024
    samples x 2, ~6 % noise subtracted): measured level 0.995 / 0.994, RMSE 6.6 % / 2.6 %
    for the short box / back wall (with the floor reflecting diffusely: 1.28 / 40 % and
    1.00 / 6.9 %). Asserted: level within 3 %, RMSE below 9 % / 5 %."""
    made, job = _metal_box(0.3, seed=0)
    for name, bound in (("ShortBox", 0.09), ("BackWall", 0.05)):
        ob, group, ours = _lightmap(made, job, name)
        level, rmse, noise = _against_cycles(ours, group, ob)
        assert abs(level - 1) < 0.03 and rmse < bound, (name, level, rmse, noise)


@pytest.mark.usefixtures("fresh_blender_scene")
@pytest.mark.parametrize("roughness,final", [(0.8, True), (1.0, False)])
def test_the_switch_between_final_gather_and_reservoirs(monkeypatch, roughness, final):
    """The lobe's sharpness against the reservoir photons picks the estimator
    (view_gather.FINAL_GATHER_NOISE): roughness 0.8 takes the final gather (measured
    6.2 % RMSE against Cycles; the reservoirs there: 8.3 %), roughness 1 the reservoirs
    (7.3 %; the final gather's 64 rays: 9.5 %). Asserted: the texels go the measured way
    (90 %+), the pick is within 9 % RMSE and 3 % level, and it beats the other
    estimator, forced on the same photons (the measured margins are 25 %)."""
    from devkit import scenes

    made, job = _metal_box(roughness)
    ob, group, ours = _lightmap(made, job, "Floor")
    fg = group.final_gathered[(group.maps.surface_id > 0) & group.valid]
    assert (fg.mean() > 0.9) if final else (fg.mean() < 0.1), fg.mean()
    level, rmse, _ = _against_cycles(ours, group, ob)
    assert abs(level - 1) < 0.03 and rmse < 0.09, (level, rmse)
    scenes.reset()
    monkeypatch.setattr(vg, "FINAL_GATHER_NOISE", np.inf if final else 0.0)
    made, job = _metal_box(roughness)
    ob, group, other = _lightmap(made, job, "Floor")
    _, rmse_other, _ = _against_cycles(other, group, ob)
    assert rmse < rmse_other, (rmse, rmse_other)


@pytest.mark.usefixtures("fresh_blender_scene")
def test_view_bake_with_the_final_gather_is_deterministic_per_seed():
    """The whole VIEW bake (photons off the metal's lobe, the final gather's rays and
    their look-ups): the same seed gives the same floor bit for bit, another seed
    another floor."""
    from devkit import scenes

    floors = []
    for seed in (4, 4, 5):
        scenes.reset()
        made, job = _metal_box(0.3, seed=seed, photons=60_000)
        _, group, rgb = _lightmap(made, job, "Floor")
        assert group.final_gathered.any()
        floors.append(rgb)
    assert np.array_equal(floors[0], floors[1])
    assert not np.array_equal(floors[0], floors[2])


@pytest.mark.usefixtures("fresh_blender_scene")
def test_a_sharp_lobe_over_unbaked_walls_is_named():
    """Only the metal floor baked: its final gather's rays meet walls without a
    lightmap, the reservoirs stand in for them, and the report names the material
    with what to do."""
    from support import bake_helpers as bh

    made, objects = _cornell(floor=(1.0, 0.3))
    made["Camera"].location = (0.0, -1.6, 1.2)
    bh.select_only([made["Floor"]])
    bh.configure(resolution=32)
    job = bh.run_job([made["Floor"]], specular="VIEW")
    assert job.engine.groups[0].final_gathered.any()
    assert any("Material 'FloorMetal'" in w and "without a lightmap" in w and
               "photon directions stand in" in w and "bake those objects too" in w
               for w in job.report.warnings), job.report.warnings


def _where_bakes_differ(one, two):
    """Which inputs of two bakes' lightmaps differ (a failure message): per group the
    texel maps, the valid texels, the photon maps, the radii, the irradiance."""
    out = [one.report.summary(), two.report.summary(),
           f"gather {one.report.gather_method} / {two.report.gather_method}",
           f"warnings {sorted(one.report.warnings)} / {sorted(two.report.warnings)}"]
    for k, (a, b) in enumerate(zip(one.engine.groups, two.engine.groups)):
        for name in ("surface_id", "area", "normal", "position"):
            x, y = getattr(a.maps, name), getattr(b.maps, name)
            out.append(f"group {k} maps.{name} equal: {np.array_equal(x, y)}")
        for name in ("valid", "flux", "flux_a", "flux_sq", "radius", "irradiance"):
            x, y = getattr(a, name, None), getattr(b, name, None)
            same = (x is None and y is None) or (x is not None and y is not None
                                                  and np.array_equal(x, y))
            out.append(f"group {k} {name} equal: {same}")
    return "; ".join(out)


@pytest.mark.usefixtures("fresh_blender_scene")
def test_view_without_a_camera_or_with_full_lighting_says_so():
    """No scene camera: VIEW bakes E/pi as DIFFUSE does and warns; FULL lighting warns
    that the direct light's highlights are missing."""
    import bpy
    from photon_gather.operators import images as images_mod
    from support import bake_helpers as bh

    made, objects = _cornell(floor=(1.0, 0.3))
    diffuse = bh.run_job(objects)
    d_rgb = images_mod.read_pixels(made["Floor"].photon_gather.lightmap)[..., :3].copy()
    bpy.context.scene.camera = None
    view = bh.run_job(objects, specular="VIEW")
    v_rgb = images_mod.read_pixels(made["Floor"].photon_gather.lightmap)[..., :3]
    assert any("needs the scene's camera" in w for w in view.report.warnings)
    assert np.array_equal(d_rgb, v_rgb), _where_bakes_differ(diffuse, view)
    from photon_gather.operators import material as material_mod
    mul = material_mod._ours_named(made["Floor"].active_material.node_tree, "Multiply")
    assert tuple(mul.inputs[1].default_value)[:3] == pytest.approx(scenes_white())
    assert not any("camera" in w for w in diffuse.report.warnings)
    bpy.context.scene.camera = made["Camera"]
    full = bh.run_job(objects, specular="VIEW", lighting="FULL", direct_samples=1)
    assert any("highlights are missing" in w for w in full.report.warnings)


@pytest.mark.usefixtures("fresh_blender_scene")
@pytest.mark.parametrize("lighting,shader", [("INDIRECT", "metal"), ("FULL", "metal"),
                                             ("INDIRECT", "glossy")])
def test_a_diffuse_bake_sends_the_light_on_through_a_metals_lobe(lighting, shader):
    """specular 'DIFFUSE' (the default): photons meeting a metal (Principled, Metallic
    1, Roughness 0.2) or a Glossy BSDF reflect through its GGX lobe (ggx.bounce, as
    VIEW traces them), so the closed room around the metal block is lit where Cycles
    lights it. An area light over the block; the room against Cycles' DIFFUSE bake (two
    2048-sample references; the floor under the block left out). Measured for the metal: RMSE 4.0 %
    INDIRECT / 3.0 % FULL against the references' mean (13.0 % / 6.9 % when the photons
    reflected off it diffusely, before), energy 0.998 both; the Glossy BSDF INDIRECT
    3.8 % (12.9 % before), energy 1.000.
    Asserted: energy within 1.5 %, RMSE below 7 % / 4.5 % (the mean reference's own
    noise, ~2.5 %, included): above
    what the after-bake measures with room for its photon noise, below the before."""
    from photon_gather.operators import images as images_mod
    from photon_gather.engine.noise import interior_texels
    from devkit.cycles_bake import cycles_bake
    from support import bake_helpers as bh

    room, block = bh.closed_room()
    material = block.material_slots[0].material
    tree = material.node_tree
    bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    if shader == "metal":
        bsdf.inputs["Metallic"].default_value = 1.0
        bsdf.inputs["Roughness"].default_value = 0.2
        bsdf.inputs["Base Color"].default_value = (0.95, 0.9, 0.8, 1.0)
    else:
        glossy = tree.nodes.new("ShaderNodeBsdfGlossy")
        glossy.inputs["Roughness"].default_value = 0.2
        glossy.inputs["Color"].default_value = (0.95, 0.9, 0.8, 1.0)
        output = next(n for n in tree.nodes if n.type == "OUTPUT_MATERIAL")
        tree.links.new(glossy.outputs["BSDF"], output.inputs["Surface"])
    bh.make_light("AREA", location=(-0.4, -0.3, 1.7), power=150.0, size=0.5)
    bh.configure(resolution=64, uv_source="GENERATE")
    bh.select_only([room, block])
    assert _unwrap() == {"FINISHED"}
    passes = ("DIRECT", "INDIRECT") if lighting == "FULL" else ("INDIRECT",)
    refs = [cycles_bake([room], "PhotonLightmap", 64, 64, samples=2048, pass_filter=passes,
                        diffuse_bounces=12, max_bounces=12, seed=s) for s in (0, 1)]
    bh.configure(uv_source="EXISTING", photons=1_000_000, keep_debug_maps=True,
                 lighting=lighting, seed=1)
    bh.select_only([room, block])
    job = bh.run_job(objects=[room, block])
    assert any("GGX lobe" in w for w in job.report.warnings), job.report.warnings
    covered = refs[0][1] & refs[1][1]
    energy, rmse, n = bh.room_agreement(room, (refs[0][0] + refs[1][0]) / 2, covered)
    _, noise, _ = bh.room_agreement(room, refs[0][0], covered)
    print(f"{shader} {lighting}: energy {energy:.4f}, RMSE {rmse:.3f} against the "
          f"references' mean ({noise:.3f} against one; {n} texels)")
    assert abs(energy - 1.0) < 0.015
    assert rmse < (0.07 if lighting == "INDIRECT" else 0.045)


def _unwrap():
    import bpy
    return bpy.ops.photon_gather.unwrap()


@pytest.mark.usefixtures("fresh_blender_scene")
def test_a_linked_metallic_or_roughness_is_followed_to_its_value():
    """A Principled BSDF's Metallic from an Image Texture (Non-Color, half 0 and half 1:
    a metal mask) and Roughness from a Value node (0.25): the BRDF the lobes use has
    metallic 0.5 (the image's mean, named in a warning: Cycles varies it over the
    surface) and roughness 0.25 exactly (a folded constant: no warning); before, both
    were the sockets' own values (0 and 0.5) and the photons met a dielectric."""
    import bpy
    from photon_gather.engine.errors import Warnings
    from photon_gather.operators import shaders
    from devkit import scenes

    material = scenes.make_material("Mask", 0.8)
    tree = material.node_tree
    bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    image = bpy.data.images.new("MetalMask", 8, 8, float_buffer=True)
    image.colorspace_settings.name = "Non-Color"
    pixels = np.ones((8, 8, 4), np.float32)
    pixels[:, :4, :3] = 0.0
    image.pixels.foreach_set(pixels.ravel())
    tex = tree.nodes.new("ShaderNodeTexImage")
    tex.image = image
    tree.links.new(tex.outputs["Color"], bsdf.inputs["Metallic"])
    value = tree.nodes.new("ShaderNodeValue")
    value.outputs[0].default_value = 0.25
    tree.links.new(value.outputs[0], bsdf.inputs["Roughness"])
    warnings = Warnings()
    table = shaders.MaterialTable(warnings)
    info = table.infos[table.index(material)]
    assert info.transport is not None
    assert info.transport.metallic == pytest.approx(0.5, abs=1e-6)
    assert info.transport.roughness == pytest.approx(0.25, abs=1e-6)
    text = " ".join(warnings)
    assert "Metallic comes from image 'MetalMask'" in text and "0.5" in text, text
    assert "Roughness" not in text, text


@pytest.mark.usefixtures("fresh_blender_scene")
@pytest.mark.parametrize("metallic", [1.0, 0.5])
def test_a_metals_own_diffuse_lightmap_is_cycles(metallic):
    """The block of the closed room baked too: a Principled BSDF of Metallic 1 has no
    diffuse closure, so Cycles' DIFFUSE bake of it is black, and so is its lightmap now
    (before: the light it receives, a mean of 0.851 against Cycles' 0, which the
    material then showed times its base colour: a glowing metal); at Metallic 0.5 the
    diffuse closure is there and the block holds E/pi as Cycles bakes it (measured
    0.855 against 0.860; asserted within 3 %: 300k photons and Cycles' 128 samples on
    the block's six faces)."""
    from photon_gather.operators import images as images_mod
    from devkit.cycles_bake import cycles_bake
    from support import bake_helpers as bh

    room, block = bh.closed_room()
    bsdf = next(n for n in block.material_slots[0].material.node_tree.nodes
                if n.type == "BSDF_PRINCIPLED")
    bsdf.inputs["Metallic"].default_value = metallic
    bsdf.inputs["Roughness"].default_value = 0.4
    bh.make_light("POINT", location=(-0.3, -0.2, 1.6), power=100.0, radius=0.0)
    bh.configure(resolution=64, uv_source="GENERATE", atlas="OBJECT")
    bh.select_only([room, block])
    assert _unwrap() == {"FINISHED"}
    ref, covered = cycles_bake([block], "PhotonLightmap", 64, 64, samples=128,
                               pass_filter=("INDIRECT",), diffuse_bounces=12, max_bounces=12)
    bh.configure(uv_source="EXISTING", photons=300_000, seed=1, atlas="OBJECT")
    bh.select_only([room, block])
    job = bh.run_job(objects=[room, block])
    ours = images_mod.read_pixels(block.photon_gather.lightmap)[..., :3].astype(np.float64)
    m = covered
    o, r = (ours[m] @ LUMA).mean(), (ref[m] @ LUMA).mean()
    print(f"metallic {metallic}: block's lightmap mean {o:.4f}, Cycles {r:.4f}")
    if metallic >= 1.0:
        assert r < 1e-6 and np.abs(ours[m]).max() == 0.0
    else:
        assert r > 0 and o / r == pytest.approx(1.0, abs=0.03)
