"""The surface gather (gpu_passes/surface_gather.py), the default gather of a bake:
GPU against its float64 reference, the seam-crossing gather against the uncut estimator
on a plane split by a UV seam, exactness where irradiance is uniform, the automatic
radius against its noise target at two resolutions, and invalid texels left out."""
import numpy as np
import pytest

from photon_gather.gpu_passes import gather, surface_gather, texel_maps

from photon_gather.engine.lights import LUMINANCE as LUMA  # noqa: E402
COLOUR = np.array([1.0, 0.8, 0.5])


def plane_layout(split, size=48, scale=0.75):
    """A unit plane (z = 0) in a size^2 lightmap at `scale` of the image, texel-aligned:
    one island, or (split) two islands for x < 0.5 and x >= 0.5, the right half moved
    `size // 8` texels right in UV (a UV seam at x = 0.5). Returns TexelMaps."""
    side = scale * size  # texels per metre
    gap = (size // 8) / size if split else 0.0

    def quad(x0, x1, du):
        p = np.array([[x0, 0, 0], [x1, 0, 0], [x1, 1, 0], [x0, 1, 0]], float)
        u0 = 2.0 / size + du
        uv = np.array([[u0 + x0 * side / size, 2.0 / size],
                       [u0 + x1 * side / size, 2.0 / size],
                       [u0 + x1 * side / size, 2.0 / size + side / size],
                       [u0 + x0 * side / size, 2.0 / size + side / size]])
        return p[[[0, 1, 2], [0, 2, 3]]], uv[[[0, 1, 2], [0, 2, 3]]]

    if split:
        pa, ua = quad(0.0, 0.5, 0.0)
        pb, ub = quad(0.5, 1.0, gap)
        pos, uvs, ids = np.concatenate([pa, pb]), np.concatenate([ua, ub]), [1, 1, 2, 2]
    else:
        pos, uvs = quad(0.0, 1.0, 0.0)
        ids = [1, 1]
    nrm = np.zeros_like(pos)
    nrm[..., 2] = 1.0
    return texel_maps.rasterize(uvs, pos, nrm, np.array(ids), size, size, method="NUMPY")


def photons_on(maps, count, rng, brightness=lambda x: 1.0 + x):
    """Equal-flux photons at world points of the plane with density ~ brightness(x),
    binned into the texels of `maps` (world -> texel by the map's own positions).
    Returns flux (H, W, 3), flux_sq (H, W), flux_a (H, W, 3)."""
    pts = rng.random((count * 3, 2))
    keep = rng.random(len(pts)) * 2.0 < brightness(pts[:, 0])
    pts = pts[keep][:count]
    covered = maps.surface_id > 0
    ys, xs = np.nonzero(covered)
    # Texel whose centre is nearest (texel-aligned layouts: each point in one texel).
    centres = maps.position[ys, xs, :2]
    t = np.sqrt(maps.area[ys, xs].max())
    key = {(int(np.floor(c[0] / t)), int(np.floor(c[1] / t))): (y, x)
           for c, y, x in zip(centres, ys, xs)}
    h, w = maps.surface_id.shape
    flux = np.zeros((h, w, 3))
    flux_a = np.zeros((h, w, 3))
    phi = 1.0 / count
    for i, (px, py) in enumerate(pts):
        y, x = key[(int(np.floor(px / t)), int(np.floor(py / t)))]
        flux[y, x] += phi * COLOUR
        if i % 2 == 0:
            flux_a[y, x] += phi * COLOUR
    flux_sq = (flux @ LUMA) * (phi * COLOUR @ LUMA)  # n phi_l^2 = (n phi_l) phi_l
    return flux, flux_sq, flux_a


def run(maps, flux, flux_sq, flux_a, impl, **kw):
    args = (flux, maps.area, maps.surface_id, maps.normal, maps.position, maps.coverage)
    if impl == "GPU":
        return surface_gather.gather_surface(*args, flux_sq=flux_sq, flux_a=flux_a, **kw)
    return surface_gather.gather_surface_numpy(*args, flux_sq=flux_sq, flux_a=flux_a, **kw)


@pytest.mark.parametrize("radii", [(1, 8), (3, 3)])
def test_gpu_matches_reference(gl_ctx, radii):
    """Both passes on the GPU give the float64 reference's numbers: the same radius per
    texel and the same estimate to float32 precision (sums of <= 300 terms: 1e-4)."""
    maps = plane_layout(split=True)
    flux, flux_sq, flux_a = photons_on(maps, 20_000, np.random.default_rng(1))
    kw = dict(n_min=radii[0], n_max=radii[1], target_noise=0.05)
    ref = run(maps, flux, flux_sq, flux_a, "NUMPY", **kw)
    gpu = run(maps, flux, flux_sq, flux_a, "GPU", **kw)
    covered = maps.surface_id > 0
    assert gpu.method_used == "GPU" and ref.world.any()
    assert np.array_equal(gpu.world, ref.world)
    assert np.array_equal(gpu.radius, ref.radius)
    scale = ref.irradiance[covered].max()
    assert np.abs(gpu.irradiance - ref.irradiance)[covered].max() <= 1e-4 * scale
    assert np.abs(gpu.lum_a - ref.lum_a)[covered].max() <= 1e-4 * scale


def test_radius_zero_is_the_gpu_pass_bit_for_bit(gl_ctx):
    """n_max = 0 (the denoiser's input) skips the GL passes (``ungathered``): the same
    float32 values as the shader's pass at radius 0, bit for bit, on a split plane with
    invalid and part-covered texels, and the float64 reference's to float32 rounding."""
    maps = plane_layout(split=True)
    flux, flux_sq, flux_a = photons_on(maps, 5_000, np.random.default_rng(4))
    valid = np.random.default_rng(5).random(maps.surface_id.shape) > 0.1
    kw = dict(valid=valid, n_min=0, n_max=0, target_noise=0.03)
    fast = run(maps, flux, flux_sq, flux_a, "GPU", **kw)
    # The shader's own pass at radius 0, as gather_surface ran it before the shortcut.
    prepared = surface_gather.prepare(flux, maps.area, maps.surface_id, maps.normal,
                                      maps.position, maps.coverage, flux_sq, flux_a, valid)
    with gl_ctx:
        out0, out1, cut = surface_gather._run_gpu(gl_ctx, *prepared, 0, 0, 0.03 ** 2, 0.9,
                                                  surface_gather.PLANE_TOLERANCE, None)
    out0[maps.surface_id == 0] = 0.0
    assert np.array_equal(fast.irradiance.view(np.uint32),
                          np.ascontiguousarray(out0[..., :3]).view(np.uint32))
    assert np.array_equal(fast.lum_a.view(np.uint32), out1[..., 0].view(np.uint32))
    assert not cut.any() and not fast.world.any() and not fast.radius.any()
    ref = run(maps, flux, flux_sq, flux_a, "NUMPY", **kw)
    # float32 operands against float64 ones rounded at the end: within 2 float32 ulps.
    assert np.allclose(fast.irradiance, ref.irradiance, rtol=2.0 ** -22, atol=0.0)
    assert np.allclose(fast.lum_a, ref.lum_a, rtol=2.0 ** -22, atol=0.0)
    assert (fast.irradiance[maps.surface_id > 0] > 0).any()


@pytest.mark.parametrize("impl", ["NUMPY", "GPU"])
def test_seam_crossing_equals_the_uncut_estimator(impl, request):
    """A plane split by a UV seam into two islands gathers at the seam what the same
    plane in one island gathers: the layouts are texel-aligned and isometric, so the
    world-space neighbours across the seam are exactly the UV neighbours of the uncut
    layout (same photons, float32: 1e-5). The paper's id-cut gather instead sees half a
    kernel there: its seam texels are noisier."""
    if impl == "GPU":
        request.getfixturevalue("gl_ctx")
    rng = np.random.default_rng(2)
    whole, split = plane_layout(False), plane_layout(True)
    pts_seed = rng.integers(1 << 30)
    f_w = photons_on(whole, 30_000, np.random.default_rng(pts_seed))
    f_s = photons_on(split, 30_000, np.random.default_rng(pts_seed))
    kw = dict(n_min=3, n_max=3)
    uncut = run(whole, *f_w, impl, **kw)
    seam = run(split, *f_s, impl, **kw)

    def by_world(maps, values):
        covered = maps.surface_id > 0
        t = np.sqrt(maps.area[covered].max())
        ys, xs = np.nonzero(covered)
        keys = np.floor(maps.position[ys, xs, :2] / t).astype(int)
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        return values[ys, xs][order], keys[order]

    e_uncut, k_uncut = by_world(whole, uncut.irradiance)
    e_seam, k_seam = by_world(split, seam.irradiance)
    world, _ = by_world(split, seam.world)
    assert np.array_equal(k_uncut, k_seam)
    # The texels whose kernel lost more than CUT_SHARE (5 %) of its weight past the seam
    # took the world pass: there the estimate is the uncut one.
    t = np.sqrt(split.area[split.surface_id > 0].max())
    at_seam = np.abs((k_seam[:, 0] + 0.5) * t - 0.5) < t
    assert world[at_seam].all()
    assert np.abs(e_seam - e_uncut)[world].max() <= 1e-5 * np.abs(e_uncut).max()
    # The others kept at least 95 % of their kernel: within a few per cent of uncut.
    near = np.abs((k_seam[:, 0] + 0.5) * t - 0.5) < 4 * t
    rest = near & ~world
    assert rest.any()
    assert (np.abs(e_seam - e_uncut)[rest] / np.abs(e_uncut).mean()).mean() < 0.03
    # The paper's gather stops at the seam: its seam columns differ from the uncut ones.
    cut = gather.gather_numpy(f_s[0], split.area, split.surface_id, split.normal, 3, 0.9)
    e_cut, _ = by_world(split, cut)
    near_seam = np.abs((k_seam[:, 0] + 0.5) * t - 0.5) < 2 * t
    rel = np.abs(e_cut - e_uncut)[near_seam].mean() / np.abs(e_uncut).mean()
    assert rel > 0.01


@pytest.mark.parametrize("impl", ["NUMPY", "GPU"])
def test_uniform_irradiance_is_exact_with_shared_and_invalid_texels(impl, request):
    """Flux proportional to each texel's area (uniform irradiance E0) gives E0 on every
    covered, valid texel, whatever radius, seam or invalid block is near: the estimator
    is a ratio of the same weights (float32: 1e-5). Texels marked invalid carry neither
    flux nor area, so a valid texel next to them is not darkened."""
    if impl == "GPU":
        request.getfixturevalue("gl_ctx")
    maps = plane_layout(True)
    e0 = 3.0
    flux = maps.area[..., None] * e0 * COLOUR
    flux_sq = (flux @ LUMA) * 1e-6
    valid = np.ones(maps.area.shape, dtype=bool)
    valid[20:28, 10:18] = False  # a box standing here: its texels got no photons
    flux[~valid] = 0.0
    out = run(maps, flux, flux_sq, 0.5 * flux, impl, valid=valid, n_min=1, n_max=6,
              target_noise=0.01)
    ok = (maps.surface_id > 0) & valid
    np.testing.assert_allclose(out.irradiance[ok], (e0 * COLOUR)[None].repeat(ok.sum(), 0),
                               rtol=1e-5)
    np.testing.assert_allclose(out.lum_a[ok], 0.5 * e0 * COLOUR @ LUMA, rtol=1e-5)


def _far_from_border(covered, margin):
    """(H, W) mask: covered texels more than `margin` texels from the plane's border."""
    ys, xs = np.nonzero(covered)
    yy, xx = np.mgrid[0:covered.shape[0], 0:covered.shape[1]]
    return covered & ((yy - ys.min()) > margin) & ((ys.max() - yy) > margin) & \
        ((xx - xs.min()) > margin) & ((xs.max() - xx) > margin)


def test_automatic_radius_meets_the_noise_target_at_any_resolution(gl_ctx):
    """Uniform light, equal-flux photons, the same photons per square metre at two
    resolutions (48^2 and 96^2 texels over the plane). Without Lepski's growth
    (kappa 0) each texel's radius is the smallest with noise <= target, so the measured
    relative noise sits just under the target (between the noise of radius N and N - 1:
    0.6..1.0 of it) at both, and the radius in texels doubles with the resolution (same
    world radius). With it (the default) the light is even, so texels grow until their
    noise is a quarter of the target (ICI_FINE2) or the radius reaches n_max. At 48^2 the
    noise ends it: measured noise at most 0.35 of the target (a quarter, and chance
    disagreements of the intervals stop a few texels sooner; measured 0.32). At 96^2 the
    same world radius would be ~20 texels, so n_max = 16 ends it for most texels (median
    15-16: the chance stops again) and the noise at most 0.55 of the target (measured 0.47), still half the target
    rule's."""
    target = 0.05
    for kappa in (0.0, surface_gather.ICI_KAPPA):
        noise, radius = [], []
        for size in (48, 96):
            maps = plane_layout(False, size=size)
            flux, flux_sq, flux_a = photons_on(maps, 60_000, np.random.default_rng(size),
                                               brightness=lambda x: np.ones_like(x))
            out = run(maps, flux, flux_sq, flux_a, "GPU", n_min=1, n_max=16,
                      target_noise=target, kappa=kappa)
            covered = maps.surface_id > 0
            lum = out.irradiance[covered] @ LUMA
            r = out.radius[covered]
            margin = 2 * r[r.size // 2] if kappa == 0.0 else r[r.size // 2] + 1
            far = _far_from_border(covered, margin)[covered]
            assert far.sum() >= 150, (size, kappa, far.sum())
            noise.append(np.std(lum[far]) / np.mean(lum[far]))
            radius.append(np.median(r[far]))
        if kappa == 0.0:
            for n in noise:
                assert 0.6 * target <= n <= 1.05 * target, noise
            assert abs(noise[1] / noise[0] - 1.0) < 0.25, noise
            assert 1.6 <= radius[1] / radius[0] <= 2.4, radius
        else:
            assert noise[0] <= 0.35 * target and noise[1] <= 0.55 * target, noise
            assert radius[1] >= 15 and radius[0] < 15, radius


def test_lepski_growth_stops_at_a_light_edge(gl_ctx):
    """Light that steps from 1 to 4 at x = 0.5 (photon density; 200k photons on a 96^2
    plane). Far from the step Lepski's rule grows the kernel and the error falls below
    0.8x the target rule's (measured 0.65x); in the band near the step (texels the grown
    kernel would reach across, but the target radius would not) the disagreement of the
    wider discs stops the growth, so the error against the true step stays that of the
    target rule (measured 0.96x; bound 1.15x: the band's ~1500 texels estimate an RMS to
    ~3 %, and kappa 2 measured 1.57x here, the overshoot this bound catches). Growth
    without the test would blur the step: a radius-R disc that reaches d texels across
    picks up a bias of order 3 (R - d)^2 / R^2, tens of per cent. The band's radii stay
    below the far texels'."""
    size = 96
    maps = plane_layout(False, size=size)
    step = lambda x: np.where(x < 0.5, 0.5, 2.0)  # noqa: E731 (density 1 : 4)
    flux, flux_sq, flux_a = photons_on(maps, 200_000, np.random.default_rng(7), brightness=step)
    covered = maps.surface_id > 0
    x = maps.position[..., 0]
    truth = np.where(x < 0.5, 1.0, 4.0)
    out = {k: run(maps, flux, flux_sq, flux_a, "GPU", n_min=1, n_max=16, target_noise=0.05,
                  kappa=k) for k in (0.0, surface_gather.ICI_KAPPA)}
    lum = {k: o.irradiance @ LUMA for k, o in out.items()}
    scale = {k: np.median(lum[k][covered & (x > 0.8)]) / 4.0 for k in lum}  # flux units
    t = 1.0 / (0.75 * size)  # texel side, m
    r0 = np.median(out[0.0].radius[covered])
    dist = np.abs(x - 0.5) / t  # texels from the step
    band = covered & (dist > r0 + 1) & (dist < 2 * r0 + 2) & _far_from_border(covered, 2 * r0)
    far = covered & (dist > 2 * (2 * r0 + 3)) & _far_from_border(covered, 2 * (2 * r0 + 3))
    assert band.sum() > 200 and far.sum() > 200

    def err(k, where):
        rel = lum[k][where] / scale[k] / truth[where] - 1.0
        return float(np.sqrt(np.mean(rel ** 2)))

    kappa = surface_gather.ICI_KAPPA
    assert err(kappa, far) <= 0.8 * err(0.0, far), (err(kappa, far), err(0.0, far))
    assert err(kappa, band) <= 1.15 * err(0.0, band), (err(kappa, band), err(0.0, band))
    assert np.median(out[kappa].radius[band]) < np.median(out[kappa].radius[far])


def test_no_seam_no_world_pass(gl_ctx):
    """The split plane with its seam marked takes the world pass at the seam; the same
    maps told there is no seam (two unrelated islands that only sit near each other in
    UV, or an open mesh edge) take none, whatever radius the texels choose (up to 16)."""
    maps = plane_layout(True)
    flux, flux_sq, flux_a = photons_on(maps, 5_000, np.random.default_rng(4))
    size = maps.surface_id.shape
    none = surface_gather.seam_distance(np.zeros((0, 2, 2)), size, 16)
    out = run(maps, flux, flux_sq, flux_a, "GPU", n_min=1, n_max=16, seams=none)
    assert out.radius.max() == 16 and not out.world.any()
    # The seam: the right edge of the left island (x = 0.5), in the left island's UV.
    u = 2.0 / size[1] + 0.5 * 0.75
    seam = np.array([[[u, 2.0 / size[0]], [u, 2.0 / size[0] + 0.75]]])
    marked = surface_gather.seam_distance(seam, size, 16)
    out = run(maps, flux, flux_sq, flux_a, "GPU", n_min=1, n_max=16, seams=marked)
    assert out.world.any()


def test_dark_strip_keeps_its_level(gl_ctx):
    """A dark strip (a tenth of the light, 8 texels wide) across a lit 96^2 plane, 200k
    photons. With a relative noise target the strip's texels, short of photons, gather
    wide and take in the lit sides: the strip comes out too bright. Below DARK_SHARE of
    the object's mean the target is absolute (``reference_level``), so the strip's
    radius stops sooner: its bias (mean over the strip's ~200 inner texels against the
    truth) measured +31 % against +178 % for the relative rule (0.17x); bound 0.6x, far
    above the few per cent the inner texels' averaged noise can move it. The GPU matches the float64
    reference with the rule on (same radii for 99 % of texels, the estimates within
    1e-4 where the radii agree, float32)."""
    size = 96
    maps = plane_layout(False, size=size)
    t = 1.0 / (0.75 * size)
    strip = lambda x: (np.abs(x - 0.5) < 4 * t)  # noqa: E731
    bright = lambda x: np.where(strip(x), 0.1, 1.0)  # noqa: E731
    flux, flux_sq, flux_a = photons_on(maps, 200_000, np.random.default_rng(3), brightness=bright)
    covered = maps.surface_id > 0
    x = maps.position[..., 0]
    inner = covered & (np.abs(x - 0.5) < 2.5 * t) & _far_from_border(covered, 16)
    lit = covered & (np.abs(x - 0.5) > 16 * t) & _far_from_border(covered, 4)
    out = {}
    for share in (0.0, surface_gather.DARK_SHARE):
        out[share] = run(maps, flux, flux_sq, flux_a, "GPU", n_min=1, n_max=16,
                         target_noise=0.03, dark_share=share)
    bias = {}
    for share, o in out.items():
        lum = o.irradiance @ LUMA
        level = np.median(lum[lit])  # the lit level: truth there is 1
        bias[share] = abs(np.mean(lum[inner]) / level / 0.1 - 1.0)
    assert bias[surface_gather.DARK_SHARE] <= 0.6 * bias[0.0], bias
    assert np.median(out[surface_gather.DARK_SHARE].radius[inner]) < np.median(out[0.0].radius[inner])
    ref = run(maps, flux, flux_sq, flux_a, "NUMPY", n_min=1, n_max=16, target_noise=0.03)
    gpu = out[surface_gather.DARK_SHARE]
    same = covered & (gpu.radius == ref.radius)
    assert same.sum() >= 0.99 * covered.sum()
    np.testing.assert_allclose(gpu.irradiance[same], ref.irradiance[same], rtol=1e-4,
                               atol=1e-4 * float(np.abs(ref.irradiance).max()))


def test_kept_gatherer_equals_gather_surface(gl_ctx):
    """``Gatherer`` (the live preview's: GL objects kept between gathers, only the photon
    map uploaded) gives gather_surface's numbers exactly, world pass included, and again
    for a second photon map and noise target on the same objects (the same shaders on
    the same float32 inputs: bit for bit)."""
    maps = plane_layout(split=True)
    gatherer = surface_gather.Gatherer(maps.area, maps.surface_id, maps.normal,
                                       maps.position, maps.coverage, n_min=1, n_max=8)
    try:
        for seed, target in ((1, 0.05), (2, 0.03)):
            flux, flux_sq, flux_a = photons_on(maps, 20_000, np.random.default_rng(seed))
            kept = gatherer.gather(flux, flux_sq, flux_a, target_noise=target)
            once = run(maps, flux, flux_sq, flux_a, "GPU", n_min=1, n_max=8,
                       target_noise=target)
            assert once.world.any() and np.array_equal(kept.world, once.world)
            assert np.array_equal(kept.radius, once.radius)
            assert np.array_equal(kept.irradiance, once.irradiance)
            assert np.array_equal(kept.lum_a, once.lum_a)
    finally:
        gatherer.release()
