"""The gather: the paper's GPU filter that turns photon textures into irradiance.

For one atlas image, every texel p on a surface (surface_id != 0) gets

    E(p) = sum_q w(q - p) a(p, q) Phi(q) / sum_q w(q - p) a(p, q) A(q)

over the (2N+1)^2 texels q around p that lie inside the image, where a(p, q) = 1 iff q
has p's surface id and dot(n(p), n(q)) >= normal_threshold (identical normals always
pass; a threshold >= 1 accepts identical normals only). Phi is the photon flux summed
per texel (``photon_textures``) and A the world-space area of the texel (``texel_maps``),
so E is in W/m^2. E = 0 where there is no surface or nothing was accepted.

Three implementations of the one estimator:
- ``gather_numpy``: float64 reference and fallback, vectorised over texels, one shifted
  slice per kernel offset (``gather_numpy_at``: the same arithmetic at sampled texels,
  for the noise estimate).
- ``gather_loop``: the paper's first form, one full-screen fragment pass whose shader
  loops over the neighbourhood (``gather_loop.frag.glsl``).
- ``gather_blend``: the paper's second form, one additively blended full-screen pass per
  kernel offset (``gather_blend.frag.glsl``), then rgb / alpha.

GL programs are compiled per call and every GL object is released before returning, so
a bake loop cannot leak and there is no cache to free (llvmpipe compiles these in a few
milliseconds; the passes dominate).
"""
from dataclasses import dataclass

import numpy as np

from . import gl_context
from ..engine.settings import KERNEL_SHAPES, UV_GATHER_METHODS as METHODS


@dataclass
class GatherResult:
    irradiance: np.ndarray  # (H, W, 3) float32, W/m^2
    method_used: str        # 'LOOP', 'BLEND' or 'NUMPY'
    warning: str = None     # set when the asked-for GPU method fell back to numpy


def kernel_weights(radius, shape):
    """(2N+1, 2N+1) float32 weights, centre at [N, N], radial in texels.

    EPANECHNIKOV: max(0, 1 - r^2 / (N + 0.5)^2); GAUSSIAN: exp(-r^2 / (2 sigma^2)) with
    sigma = (N + 0.5) / 2, cut at the square; BOX: ones. The centre is 1 (N = 0 gives
    [[1]]); the estimator is a ratio, so the weights need no normalisation.
    """
    radius = int(radius)
    if radius < 0:
        raise ValueError(f"kernel radius {radius} < 0")
    if shape not in KERNEL_SHAPES:
        raise ValueError(f"kernel shape '{shape}' is not one of {', '.join(KERNEL_SHAPES)}")
    offsets = np.arange(-radius, radius + 1, dtype=np.float64)
    r2 = offsets[None, :] ** 2 + offsets[:, None] ** 2
    reach = radius + 0.5  # the half-texel keeps the axis texels at distance N inside
    if shape == "EPANECHNIKOV":
        weights = np.maximum(0.0, 1.0 - r2 / reach ** 2)
    elif shape == "GAUSSIAN":
        sigma = reach / 2.0
        weights = np.exp(-r2 / (2.0 * sigma ** 2))
    else:
        weights = np.ones_like(r2)
    return weights.astype(np.float32)


def _check_inputs(flux, area, surface_id, normal, radius, normal_threshold, kernel_shape):
    flux = np.asarray(flux)
    height, width = flux.shape[:2]
    if flux.shape != (height, width, 3):
        raise ValueError(f"flux must be (H, W, 3), got {flux.shape}")
    area = np.asarray(area)
    surface_id = np.asarray(surface_id)
    normal = np.asarray(normal)
    if area.shape != (height, width) or surface_id.shape != (height, width):
        raise ValueError(f"area {area.shape} / surface_id {surface_id.shape} must be ({height}, {width})")
    if normal.shape != (height, width, 3):
        raise ValueError(f"normal must be ({height}, {width}, 3), got {normal.shape}")
    if int(radius) < 0:
        raise ValueError(f"kernel radius {radius} < 0")
    if kernel_shape not in KERNEL_SHAPES:
        raise ValueError(f"kernel shape '{kernel_shape}' is not one of {', '.join(KERNEL_SHAPES)}")
    if not (-1.0 <= float(normal_threshold) <= 1.0):
        raise ValueError(f"normal_threshold {normal_threshold} is not a cosine in [-1, 1]")
    return flux, area, surface_id, normal


def _live_offsets(radius, shape, height, width):
    """(dx, dy, w) for every offset with w > 0 that can reach inside the image."""
    kernel = kernel_weights(radius, shape)
    out = []
    for dy in range(-radius, radius + 1):
        if abs(dy) >= height:
            continue
        for dx in range(-radius, radius + 1):
            w = float(kernel[dy + radius, dx + radius])
            if w > 0.0 and abs(dx) < width:
                out.append((dx, dy, w))
    return out


def effective_texels(radius, shape):
    """How many texels' worth of independent photons one gathered texel averages: the
    effective sample size (sum w)^2 / sum w^2 of the kernel (5.9 for N = 1, 15.7 for 2,
    47.9 for 4, 170 for 8 with the Epanechnikov kernel)."""
    w = kernel_weights(radius, shape).astype(np.float64)
    return float(w.sum() ** 2 / (w ** 2).sum())


def auto_radius(photons_per_texel, target_noise, shape="EPANECHNIKOV", max_radius=16):
    """The smallest kernel radius whose gathered texel averages enough photons for a
    relative noise of ``target_noise``: photons_per_texel * effective_texels(N) >=
    1 / target_noise^2 (Poisson counts of equal-flux photons). Fewer photons, a wider
    kernel; more photons, a sharper one (the bias of a kernel grows with its width, so the
    smallest radius that meets the noise target is the one to take)."""
    need = 1.0 / float(target_noise) ** 2
    for radius in range(1, int(max_radius) + 1):
        if photons_per_texel * effective_texels(radius, shape) >= need:
            return radius
    return int(max_radius)


# An atlas fills about half its texels with charts (measured on the demo and the
# benchmark scenes: 0.45 to 0.6); the automatic radius needs the count before packing.
ATLAS_FILL = 0.5


def bake_radius(photons, resolution, images, target_noise, shape="EPANECHNIKOV"):
    """``auto_kernel`` for the paper's one-radius gathers (LOOP, BLEND, NUMPY): the radius
    from the photons per texel of ``images`` lightmaps of ``resolution``^2 (``auto_radius``),
    decided before the atlas so the chart padding fits it, and at most
    (resolution - 1) // 8 so the padding never eats the image."""
    texels = images * resolution ** 2 * ATLAS_FILL
    return auto_radius(photons / texels, target_noise, shape,
                       max_radius=max(1, (resolution - 1) // 8))


def gather_numpy(flux, area, surface_id, normal, radius, normal_threshold,
                 kernel_shape="EPANECHNIKOV"):
    """The float64 reference of the estimator; returns (H, W, 3) float32 W/m^2."""
    flux, area, surface_id, normal = _check_inputs(
        flux, area, surface_id, normal, radius, normal_threshold, kernel_shape)
    height, width = surface_id.shape

    def pairs(dx, dy):
        # p runs over the rows/columns whose q = p + d stays in the image.
        py = slice(max(0, -dy), min(height, height - dy))
        px = slice(max(0, -dx), min(width, width - dx))
        return (py, px), (slice(py.start + dy, py.stop + dy), slice(px.start + dx, px.stop + dx))

    irradiance = _estimate(flux, area, surface_id, normal, radius, normal_threshold,
                           kernel_shape, (slice(None), slice(None)), pairs)
    return irradiance.astype(np.float32)


def gather_numpy_at(flux, area, surface_id, normal, radius, normal_threshold, kernel_shape,
                    ys, xs):
    """The same estimator at texels (ys, xs) only (the noise estimate's sample), for flux
    with any number of channels (H, W, C). Returns (k, C) float64."""
    height, width = np.asarray(surface_id).shape
    ys = np.asarray(ys, dtype=np.int64)
    xs = np.asarray(xs, dtype=np.int64)

    def pairs(dx, dy):
        qy, qx = ys + dy, xs + dx
        p = np.flatnonzero((qy >= 0) & (qy < height) & (qx >= 0) & (qx < width))
        return p, (qy[p], qx[p])

    return _estimate(flux, area, surface_id, normal, radius, normal_threshold, kernel_shape,
                     (ys, xs), pairs)


def _estimate(flux, area, surface_id, normal, radius, normal_threshold, kernel_shape,
              at, pairs):
    """The estimator's arithmetic, once for both numpy forms: E(p) over the texels
    ``at`` (an index into the (H, W) maps), in float64. ``pairs(dx, dy)`` gives, for
    offset d, the indices p into ``at``'s result and q into the maps of every texel pair
    (p, q = p + d) with q inside the image."""
    flux = np.asarray(flux, dtype=np.float64)
    area = np.asarray(area, dtype=np.float64)
    normal = np.asarray(normal, dtype=np.float64)
    sid = np.asarray(surface_id).astype(np.int64)
    height, width = sid.shape
    strict = float(normal_threshold) >= 1.0
    normal_at, sid_at = normal[at], sid[at]
    num = np.zeros(sid_at.shape + flux.shape[-1:])
    den = np.zeros(sid_at.shape)
    for dx, dy, w in _live_offsets(int(radius), kernel_shape, height, width):
        p, q = pairs(dx, dy)
        n_p, n_q = normal_at[p], normal[q]
        same = np.all(n_p == n_q, axis=-1)
        if strict:
            similar = same
        else:
            similar = same | (np.einsum("...k,...k->...", n_p, n_q) >= normal_threshold)
        accept = (sid_at[p] == sid[q]) & similar
        weight = np.where(accept, w, 0.0)
        num[p] += weight[..., None] * flux[q]
        den[p] += weight * area[q]
    ok = (den > 0.0) & (sid_at != 0)
    out = np.zeros_like(num)
    out[ok] = num[ok] / den[ok][..., None]
    return out


class _GLInputs:
    """The input textures of one gather call; release() frees all of them."""

    def __init__(self, ctx, flux, area, surface_id, normal):
        import moderngl

        height, width = surface_id.shape
        self.size = (width, height)
        self.objects = []
        flux_area = np.empty((height, width, 4), dtype=np.float32)
        flux_area[..., :3] = flux
        flux_area[..., 3] = area
        self.flux_area = self._texture(ctx, 4, flux_area, "f4")
        self.surface_id = self._texture(
            ctx, 1, np.ascontiguousarray(surface_id, dtype=np.int32), "i4")
        self.normals = self._texture(
            ctx, 3, np.ascontiguousarray(normal, dtype=np.float32), "f4")
        for texture in self.objects:
            # Integer textures are incomplete (texelFetch returns 0) with a linear filter.
            texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
            texture.repeat_x = texture.repeat_y = False

    def _texture(self, ctx, components, data, dtype, size=None):
        texture = ctx.texture(size or self.size, components, data.tobytes(), dtype=dtype, alignment=4)
        self.objects.append(texture)
        return texture

    def bind(self, program, units):
        for unit, (name, texture) in enumerate(units):
            texture.use(location=unit)
            if name in program:
                program[name].value = unit

    def release(self):
        for obj in reversed(self.objects):
            obj.release()
        self.objects = []


def _target(ctx, size, objects):
    gl_context.bind_default_framebuffer(ctx)
    texture = ctx.texture(size, 4, dtype="f4")
    objects.append(texture)
    fbo = ctx.framebuffer(color_attachments=[texture])
    objects.append(fbo)
    return fbo


def _program(ctx, fragment, objects):
    """The full-screen program of ``fragment``; its lines ``#include "NAME"`` are
    replaced by the shader file NAME."""
    source = "\n".join(gl_context.shader(line.split('"')[1]) if line.startswith("#include")
                       else line for line in gl_context.shader(fragment).split("\n"))
    program = ctx.program(vertex_shader=gl_context.shader("gather_fullscreen.vert.glsl"),
                          fragment_shader=source)
    objects.append(program)
    vao = ctx.vertex_array(program, [])
    objects.append(vao)
    return program, vao


def _read(fbo, size):
    width, height = size
    data = fbo.read(components=4, dtype="f4")
    # glReadPixels returns rows bottom first: row 0 is y = 0 = v = 0, our layout.
    return np.frombuffer(data, dtype=np.float32).reshape(height, width, 4).copy()


def _uniforms(program, values):
    for name, value in values.items():
        if name in program:
            program[name].value = value


def _input(ctx, objects, data, components, dtype, size, layers=0):
    """A nearest-filtered, clamped input texture of ``data`` (a texture array of
    ``layers`` layers when given), kept in ``objects`` for release."""
    import moderngl

    raw = np.ascontiguousarray(data).tobytes()
    texture = ctx.texture_array(tuple(size) + (layers,), components, raw, dtype=dtype,
                                alignment=4) if layers else \
        ctx.texture(size, components, raw, dtype=dtype, alignment=4)
    texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
    texture.repeat_x = texture.repeat_y = False
    objects.append(texture)
    return texture


def _draw(ctx, program, vao, fbo, units, uniforms):
    """One full-screen pass into ``fbo`` (cleared first): the textures ``units``
    [(sampler name, texture)] on units 0, 1, ... and the ``uniforms`` set."""
    import moderngl

    for unit, (name, texture) in enumerate(units):
        texture.use(location=unit)
        if name in program:
            program[name].value = unit
    _uniforms(program, uniforms)
    ctx.disable(moderngl.BLEND | moderngl.DEPTH_TEST | moderngl.CULL_FACE)
    fbo.use()
    fbo.clear(0.0, 0.0, 0.0, 0.0)
    vao.render(moderngl.TRIANGLES, vertices=3)


def gather_loop(ctx, flux, area, surface_id, normal, radius, normal_threshold,
                kernel_shape="EPANECHNIKOV"):
    """The paper's loop form on ``ctx``; returns (H, W, 3) float32 W/m^2."""
    import moderngl

    flux, area, surface_id, normal = _check_inputs(
        flux, area, surface_id, normal, radius, normal_threshold, kernel_shape)
    radius = int(radius)
    objects = []
    inputs = _GLInputs(ctx, flux, area, surface_id, normal)
    try:
        side = 2 * radius + 1
        kernel = inputs._texture(ctx, 1, kernel_weights(radius, kernel_shape), "f4", (side, side))
        kernel.filter = (moderngl.NEAREST, moderngl.NEAREST)
        program, vao = _program(ctx, "gather_loop.frag.glsl", objects)
        fbo = _target(ctx, inputs.size, objects)
        inputs.bind(program, [("flux_area", inputs.flux_area), ("surface_id", inputs.surface_id),
                              ("normals", inputs.normals), ("kernel", kernel)])
        _uniforms(program, {"radius": radius, "normal_threshold": float(normal_threshold),
                            "strict_normals": float(normal_threshold) >= 1.0})
        ctx.disable(moderngl.BLEND | moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        vao.render(moderngl.TRIANGLES, vertices=3)
        result = _read(fbo, inputs.size)
    finally:
        gl_context.bind_default_framebuffer(ctx)
        for obj in reversed(objects):
            obj.release()
        inputs.release()
    return np.ascontiguousarray(result[..., :3])


def gather_blend(ctx, flux, area, surface_id, normal, radius, normal_threshold,
                 kernel_shape="EPANECHNIKOV"):
    """The paper's blend form on ``ctx``; returns (H, W, 3) float32 W/m^2."""
    import moderngl

    flux, area, surface_id, normal = _check_inputs(
        flux, area, surface_id, normal, radius, normal_threshold, kernel_shape)
    height, width = surface_id.shape
    objects = []
    inputs = _GLInputs(ctx, flux, area, surface_id, normal)
    try:
        program, vao = _program(ctx, "gather_blend.frag.glsl", objects)
        fbo = _target(ctx, inputs.size, objects)
        inputs.bind(program, [("flux_area", inputs.flux_area), ("surface_id", inputs.surface_id),
                              ("normals", inputs.normals)])
        _uniforms(program, {"normal_threshold": float(normal_threshold),
                            "strict_normals": float(normal_threshold) >= 1.0})
        ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        ctx.enable(moderngl.BLEND)
        ctx.blend_func = moderngl.ONE, moderngl.ONE
        for dx, dy, w in _live_offsets(int(radius), kernel_shape, height, width):
            program["offset"].value = (dx, dy)
            program["weight"].value = w
            vao.render(moderngl.TRIANGLES, vertices=3)
        summed = _read(fbo, inputs.size)
    finally:
        # The context is shared: leave blending off and at moderngl's default function
        # (moderngl cannot read the current blend function back).
        ctx.disable(moderngl.BLEND)
        ctx.blend_func = moderngl.DEFAULT_BLENDING
        gl_context.bind_default_framebuffer(ctx)
        for obj in reversed(objects):
            obj.release()
        inputs.release()
    irradiance = np.zeros((height, width, 3), dtype=np.float32)
    ok = summed[..., 3] > 0.0
    irradiance[ok] = summed[ok, :3] / summed[ok, 3:4]
    return irradiance


def gather(flux, area, surface_id, normal, radius, normal_threshold,
           kernel_shape="EPANECHNIKOV", method="LOOP"):
    """Gather one atlas image with ``method`` ('LOOP', 'BLEND' or 'NUMPY').

    A GPU method without a GL context falls back to numpy and says so in ``warning``.
    """
    if method not in METHODS:
        raise ValueError(f"gather method '{method}' is not one of {', '.join(METHODS)}")
    args = (flux, area, surface_id, normal, radius, normal_threshold, kernel_shape)
    if method == "NUMPY":
        return GatherResult(gather_numpy(*args), "NUMPY", None)
    ctx = gl_context.get_context()
    if ctx is None:
        warning = (f"OpenGL unavailable ({gl_context.failure_reason()}): "
                   "used the numpy gather")
        return GatherResult(gather_numpy(*args), "NUMPY", warning)
    run = gather_loop if method == "LOOP" else gather_blend
    # `with ctx`: make our context current for the pass and restore the caller's after,
    # so Blender's own drawing context is untouched when this runs in the UI.
    with ctx:
        return GatherResult(run(ctx, *args), method, None)

