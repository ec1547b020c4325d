"""The gather estimator: numpy reference against an independent per-texel loop, and the
two GL forms (loop, blend) against numpy; exactness, leakage, thresholds, edge cases,
the no-GL fallback and GL hygiene."""
import math

import numpy as np
import pytest

from photon_gather.gpu_passes import gather as G
from photon_gather.gpu_passes import gl_context

SHAPES = ("EPANECHNIKOV", "GAUSSIAN", "BOX")


def naive_gather(flux, area, sid, normal, radius, threshold, shape):
    """Independent reference: the estimator written as the per-texel double loop it is,
    in float64, with the kernel formula restated here."""
    height, width = sid.shape
    reach = radius + 0.5
    out = np.zeros((height, width, 3))
    for y in range(height):
        for x in range(width):
            if sid[y, x] == 0:
                continue
            num = np.zeros(3)
            den = 0.0
            for qy in range(max(0, y - radius), min(height, y + radius + 1)):
                for qx in range(max(0, x - radius), min(width, x + radius + 1)):
                    if sid[qy, qx] != sid[y, x]:
                        continue
                    equal = bool(np.all(normal[qy, qx] == normal[y, x]))
                    if not equal and (threshold >= 1.0 or
                                      float(np.dot(normal[qy, qx], normal[y, x])) < threshold):
                        continue
                    r2 = (qx - x) ** 2 + (qy - y) ** 2
                    if shape == "EPANECHNIKOV":
                        w = max(0.0, 1.0 - r2 / reach ** 2)
                    elif shape == "GAUSSIAN":
                        w = math.exp(-r2 / (2.0 * (reach / 2.0) ** 2))
                    else:
                        w = 1.0
                    num += w * flux[qy, qx]
                    den += w * area[qy, qx]
            if den > 0.0:
                out[y, x] = num / den
    return out


def palette_and_threshold(rng, count=6, margin=1e-3):
    """Random unit normals (some opposite) and a threshold no pairwise cosine comes within
    ``margin`` of, so float32 (GPU) and float64 (numpy) make the same accept decisions."""
    while True:
        palette = rng.normal(size=(count, 3))
        palette /= np.linalg.norm(palette, axis=1, keepdims=True)
        palette[-1] = -palette[0]
        palette = palette.astype(np.float32).astype(np.float64)  # exact on the GPU too
        cosines = palette @ palette.T
        threshold = 0.3
        if np.all(np.abs(cosines - threshold) > margin):
            return palette, threshold


def random_maps(rng, height=37, width=29, surfaces=4):
    """Several surfaces (blocks plus random texels), random normals from a palette,
    zero-area texels, empty texels, flux with holes."""
    sid = np.zeros((height, width), dtype=np.int32)
    sid[: height // 2, : width // 2] = 1
    sid[: height // 2, width // 2:] = 2
    sid[height // 2:, :] = 3
    noise = rng.random((height, width)) < 0.25
    sid[noise] = rng.integers(0, surfaces + 1, size=int(noise.sum()))
    palette, threshold = palette_and_threshold(rng)
    normal = palette[rng.integers(0, len(palette), size=(height, width))]
    area = rng.uniform(0.2, 2.0, size=(height, width))
    area[rng.random((height, width)) < 0.2] = 0.0
    area[sid == 0] = 0.0
    flux = rng.uniform(0.0, 5.0, size=(height, width, 3))
    flux[rng.random((height, width)) < 0.3] = 0.0
    flux[sid == 0] = 0.0
    return flux, area, sid, normal, threshold


def assert_gl_clean(ctx):
    assert ctx.error == "GL_NO_ERROR"


# ---- kernel ---------------------------------------------------------------------------

@pytest.mark.parametrize("shape", SHAPES)
def test_kernel_weights(shape):
    assert G.kernel_weights(0, shape).tolist() == [[1.0]]
    for radius in (1, 3, 6):
        k = G.kernel_weights(radius, shape)
        assert k.shape == (2 * radius + 1, 2 * radius + 1) and k.dtype == np.float32
        assert k[radius, radius] > 0 and np.all(k >= 0)
        # Radial: symmetric under flips and transposition (exact, same r^2 each way).
        np.testing.assert_array_equal(k, k[::-1, :])
        np.testing.assert_array_equal(k, k.T)
        # The axis texels at distance N are inside the kernel for every shape.
        assert k[radius, 0] > 0


# ---- numpy reference against the independent loop -------------------------------------

@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("radius", [0, 1, 3])
def test_numpy_matches_naive_loop(radius, shape):
    rng = np.random.default_rng(10 + radius)
    flux, area, sid, normal, threshold = random_maps(rng, 14, 11)
    got = G.gather_numpy(flux, area, sid, normal, radius, threshold, shape)
    want = naive_gather(flux, area, sid, normal, radius, threshold, shape)
    # Tolerance: same float64 sums in another order, kernel weights rounded to float32
    # (rel 6e-8) and the result cast to float32: 1e-6 relative of the largest value.
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6 * np.abs(want).max())


# ---- GL forms against numpy -----------------------------------------------------------

@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("radius", [0, 1, 3])
def test_three_methods_agree(gl_ctx, radius, shape):
    rng = np.random.default_rng(100 + radius)
    flux, area, sid, normal, threshold = random_maps(rng)
    reference = G.gather(flux, area, sid, normal, radius, threshold, shape, "NUMPY")
    assert reference.method_used == "NUMPY" and reference.warning is None
    scale = np.abs(reference.irradiance).max()
    assert scale > 0
    for method in ("LOOP", "BLEND"):
        result = G.gather(flux, area, sid, normal, radius, threshold, shape, method)
        assert result.method_used == method and result.warning is None
        assert result.irradiance.shape == flux.shape and result.irradiance.dtype == np.float32
        assert np.all(np.isfinite(result.irradiance))
        # Tolerance: float32 sums of at most (2N+1)^2 terms -> 1e-4 of max|E|.
        np.testing.assert_allclose(result.irradiance, reference.irradiance,
                                   rtol=0, atol=1e-4 * scale, err_msg=method)
        assert_gl_clean(gl_ctx)


# ---- properties of the estimator, on every method --------------------------------------

def all_methods(ctx):
    return ("NUMPY", "LOOP", "BLEND") if ctx is not None else ("NUMPY",)


@pytest.fixture
def ctx_or_none():
    return gl_context.get_context()


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("radius", [0, 2, 5])
def test_uniform_irradiance_is_exact(ctx_or_none, radius, shape):
    rng = np.random.default_rng(7)
    height, width = 24, 20
    sid = np.ones((height, width), dtype=np.int32)
    sid[:, 12:] = 2
    sid[:3, :3] = 0
    palette, threshold = palette_and_threshold(rng)
    normal = palette[rng.integers(0, len(palette), size=(height, width))]
    area = rng.uniform(0.05, 3.0, size=(height, width))  # every surface texel > 0
    level = np.where(sid == 1, 2.5, 0.75)[..., None] * np.array([1.0, 0.5, 0.25])
    flux = level * area[..., None]  # Phi = c * A: uniform irradiance c
    for method in all_methods(ctx_or_none):
        e = G.gather(flux, area, sid, normal, radius, threshold, shape, method).irradiance
        covered = sid != 0
        # Tolerance: float32 inputs and sums of <= 121 positive terms: rel < 121 * 6e-8.
        np.testing.assert_allclose(e[covered], level[covered], rtol=1e-5, err_msg=method)
        assert np.all(e[~covered] == 0.0)
    if ctx_or_none is not None:
        assert_gl_clean(ctx_or_none)


def test_no_leakage_between_surfaces(ctx_or_none):
    height, width, radius = 16, 16, 4
    area = np.ones((height, width))
    normal = np.zeros((height, width, 3))
    normal[..., 2] = 1.0
    flux = np.zeros((height, width, 3))
    flux[:, :8] = 3.0  # light only on the left half
    # Case 1: different ids side by side, same normal, threshold -1 (accept any normal).
    sid = np.where(np.arange(width) < 8, 1, 2)[None, :].repeat(height, 0).astype(np.int32)
    # Case 2: one id, opposite normals, threshold 0.
    flipped = normal.copy()
    flipped[:, 8:, 2] = -1.0
    one_id = np.ones((height, width), dtype=np.int32)
    for method in all_methods(ctx_or_none):
        for ids, normals, threshold in ((sid, normal, -1.0), (one_id, flipped, 0.0)):
            e = G.gather(flux, area, ids, normals, radius, threshold, "BOX", method).irradiance
            # Exact: a rejected neighbour contributes nothing at all, so 0 stays 0.
            assert np.all(e[:, 8:] == 0.0), method
            # And the lit side is lit uniformly (Phi = 3 A): 3 to float32 precision.
            np.testing.assert_allclose(e[:, :8], 3.0, rtol=1e-6, err_msg=method)


def test_normal_threshold_extremes(ctx_or_none):
    rng = np.random.default_rng(3)
    height, width, radius = 12, 10, 2
    sid = rng.integers(1, 3, size=(height, width)).astype(np.int32)
    area = rng.uniform(0.5, 1.5, size=(height, width))
    flux = rng.uniform(0.0, 2.0, size=(height, width, 3))
    base = np.array([0.0, 0.0, 1.0])
    # Normals rotated by 3e-4 rad: cos = 1 - 4.5e-8, which float32 rounds to 1.0, so a
    # plain cosine test would accept them at threshold 1.
    angle = 3e-4
    tilted = np.array([math.sin(angle), 0.0, math.cos(angle)])
    choice = rng.integers(0, 3, size=(height, width))
    normal = np.where((choice == 0)[..., None], base,
                      np.where((choice == 1)[..., None], tilted, -base))
    everything = naive_gather(flux, area, sid, np.broadcast_to(base, normal.shape).copy(),
                              radius, 1.0, "EPANECHNIKOV")  # normals ignored: all equal
    equal_only = naive_gather(flux, area, sid, normal, radius, 1.0, "EPANECHNIKOV")
    assert np.abs(everything - equal_only).max() > 0.1  # the two thresholds differ here
    for method in all_methods(ctx_or_none):
        loose = G.gather(flux, area, sid, normal, radius, -1.0, "EPANECHNIKOV", method)
        strict = G.gather(flux, area, sid, normal, radius, 1.0, "EPANECHNIKOV", method)
        # Tolerance: float32 sums of 25 terms, 1e-5 of the largest value.
        atol = 1e-5 * np.abs(everything).max()
        np.testing.assert_allclose(loose.irradiance, everything, rtol=0, atol=atol, err_msg=method)
        np.testing.assert_allclose(strict.irradiance, equal_only, rtol=0, atol=atol, err_msg=method)


def test_no_photons_and_zero_area_give_zero(ctx_or_none):
    height, width, radius = 10, 12, 2
    sid = np.ones((height, width), dtype=np.int32)
    normal = np.zeros((height, width, 3))
    normal[..., 2] = 1.0
    area = np.ones((height, width))
    area[:, :3] = 0.0          # a strip of surface whose texels cover no area
    flux = np.zeros((height, width, 3))
    flux[:, 3] = 1.0           # photons only in column 3 (and in the zero-area strip)
    flux[:, 0] = 7.0
    for method in all_methods(ctx_or_none):
        e = G.gather(flux, area, sid, normal, radius, 0.5, "BOX", method).irradiance
        assert np.all(np.isfinite(e)), method
        # Columns >= 6 see no photon within 2 texels: exactly 0.
        assert np.all(e[:, 6:] == 0.0), method
        # Column 0 accepts only columns 0..2, all of zero area: 0, not NaN or inf.
        assert np.all(e[:, 0] == 0.0), method
        # Column 1 reaches column 3 (area 1, flux 1) and the strip: finite, positive.
        assert np.all(e[:, 1] > 0.0), method


@pytest.mark.parametrize("shape", SHAPES)
def test_kernel_larger_than_image(ctx_or_none, shape):
    rng = np.random.default_rng(5)
    height, width, radius = 4, 5, 7
    flux, area, sid, normal, threshold = random_maps(rng, height, width, surfaces=2)
    want = naive_gather(flux, area, sid, normal, radius, threshold, shape)
    for method in all_methods(ctx_or_none):
        e = G.gather(flux, area, sid, normal, radius, threshold, shape, method).irradiance
        # Tolerance: float32 sums of <= 20 terms: 1e-5 of the largest value.
        np.testing.assert_allclose(e, want, rtol=0, atol=1e-5 * max(np.abs(want).max(), 1e-30),
                                   err_msg=method)
    # BOX over the whole image on one surface with one normal: total flux / total area.
    sid1 = np.ones((height, width), dtype=np.int32)
    normal1 = np.zeros((height, width, 3))
    normal1[..., 2] = 1.0
    for method in all_methods(ctx_or_none):
        e = G.gather(flux, area + 0.1, sid1, normal1, radius, 0.9, "BOX", method).irradiance
        expected = flux.reshape(-1, 3).sum(0) / (area + 0.1).sum()
        np.testing.assert_allclose(e, np.broadcast_to(expected, e.shape), rtol=1e-5,
                                   err_msg=method)  # float32 sums of 20 terms


# ---- fallback and GL hygiene ----------------------------------------------------------

def test_numpy_fallback_without_gl():
    rng = np.random.default_rng(11)
    flux, area, sid, normal, threshold = random_maps(rng, 20, 18)
    want = G.gather_numpy(flux, area, sid, normal, 2, threshold)
    saved = gl_context.FORCE_NO_GL  # restore what it was (PHOTON_GATHER_NO_GL may be set)
    gl_context.set_forced_no_gl(True)
    try:
        for method in ("LOOP", "BLEND"):
            result = G.gather(flux, area, sid, normal, 2, threshold, method=method)
            assert result.method_used == "NUMPY"
            assert result.warning.startswith("OpenGL unavailable (")
            assert result.warning.endswith("): used the numpy gather")
            assert gl_context.failure_reason() in result.warning
            # Same code path as gather_numpy: identical numbers.
            np.testing.assert_array_equal(result.irradiance, want)
    finally:
        gl_context.set_forced_no_gl(saved)
    # Outside the forced mode the GPU answer matches (where GL exists).
    if gl_context.get_context() is not None:
        gpu = G.gather(flux, area, sid, normal, 2, threshold, method="LOOP")
        assert gpu.warning is None
        # Tolerance: float32 sums of 25 terms, 1e-4 of max|E|.
        np.testing.assert_allclose(gpu.irradiance, want, rtol=0, atol=1e-4 * np.abs(want).max())


def test_repeated_gathers_release_everything(gl_ctx, monkeypatch):
    """A 50-bake loop must not leak: every GL object a gather creates through the shared
    context is released before it returns."""
    from moderngl import InvalidObject
    from support import gl_tracking
    created = gl_tracking.track(gl_ctx, monkeypatch)

    rng = np.random.default_rng(2)
    flux, area, sid, normal, threshold = random_maps(rng, 16, 16)
    for i in range(50):
        G.gather(flux, area, sid, normal, 1, threshold, method=("LOOP", "BLEND")[i % 2])
    # Each gather makes at least 3 input textures, a target, its framebuffer, a program.
    assert len(created) >= 50 * 6
    alive = [obj for obj in created if not isinstance(obj.mglo, InvalidObject)]
    assert alive == []
    assert_gl_clean(gl_ctx)


def test_blend_state_restored(gl_ctx):
    import moderngl
    rng = np.random.default_rng(4)
    flux, area, sid, normal, threshold = random_maps(rng, 8, 8)
    G.gather(flux, area, sid, normal, 1, threshold, method="BLEND")
    # A later pass drawing 0.25 into a cleared target must read 0.25 back: blending off.
    # (The passes make the context current only inside `with ctx`; so does this one.)
    with gl_ctx:
        texture = gl_ctx.texture((2, 2), 4, dtype="f4")
        fbo = gl_ctx.framebuffer(color_attachments=[texture])
        program = gl_ctx.program(
            vertex_shader=gl_context.shader("gather_fullscreen.vert.glsl"),
            fragment_shader="#version 330\nout vec4 c; void main() { c = vec4(0.25); }")
        vao = gl_ctx.vertex_array(program, [])
        try:
            fbo.use()
            fbo.clear(0.5, 0.5, 0.5, 0.5)
            vao.render(moderngl.TRIANGLES, vertices=3)
            data = np.frombuffer(fbo.read(components=4, dtype="f4"), dtype=np.float32)
            assert np.all(data == 0.25)  # exact: a stored float32 constant
        finally:
            gl_context.bind_default_framebuffer(gl_ctx)
            vao.release()
            program.release()
            fbo.release()
            texture.release()
    assert_gl_clean(gl_ctx)


def test_rejects_bad_arguments():
    flux = np.zeros((4, 4, 3))
    area = np.zeros((4, 4))
    sid = np.zeros((4, 4), dtype=np.int32)
    normal = np.zeros((4, 4, 3))
    with pytest.raises(ValueError):
        G.gather(flux, area, sid, normal, 1, 0.5, "TRIANGLE")
    with pytest.raises(ValueError):
        G.gather(flux, area, sid, normal, 1, 0.5, method="CUDA")
    with pytest.raises(ValueError):
        G.gather(flux, area, sid, normal, -1, 0.5)
    with pytest.raises(ValueError):
        G.gather(flux, area[:3], sid, normal, 1, 0.5)
