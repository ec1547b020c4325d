"""Kernel sums of the directional lightmaps (engine/directional.py), on the GPU
(``gather_directional.frag.glsl``, float32) or in numpy (float64, the reference and the
fallback without a GL context):

    S(p) = sum_q w(q - p) values(q)

over the surface gather's UV neighbourhood of texel p: the same surface id, a normal
within ``normal_threshold`` (or equal), valid texels, Epanechnikov weights
w = 1 - d^2 / (N + 1/2)^2 within each texel's radius N (d^2 <= N^2 + N + 1/8). This
module never imports bpy."""
import numpy as np

from . import gl_context

LAYERS = 4  # the shader's outputs: up to 16 channels in one pass


def kernel_sum_numpy(values, surface_id, normal, valid, radius, normal_threshold):
    """(H, W, C): per texel sum_q w(q - p) values_q over the surface gather's neighbours
    (same surface id, normal within ``normal_threshold`` or equal, valid) with its
    Epanechnikov weights 1 - d^2/(N + 1/2)^2 at each texel's radius N (``radius``
    (H, W); 0: the texel is skipped, its sums 0). float64."""
    sid = np.asarray(surface_id).astype(np.int64)
    h, w = sid.shape
    keep = sid > 0
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool)
    values = np.asarray(values, np.float64)
    values = np.where(keep[..., None], values.reshape(h, w, -1), 0.0)
    normal = np.asarray(normal, dtype=np.float64)
    out = np.zeros(values.shape)
    rad = np.asarray(radius, dtype=np.int64)
    ys, xs = np.nonzero((sid > 0) & (rad > 0))
    if not ys.size:
        return out
    r_p = rad[ys, xs]
    n_p, s_p = normal[ys, xs], sid[ys, xs]
    acc = np.zeros((ys.size, values.shape[2]))
    rmax = int(r_p.max())
    for dy in range(-rmax, rmax + 1):
        for dx in range(-rmax, rmax + 1):
            u = dx * dx + dy * dy
            sel = np.flatnonzero(u <= r_p * r_p + r_p + 0.125)  # within N + 1/2
            qy, qx = ys[sel] + dy, xs[sel] + dx
            inside = (qy >= 0) & (qy < h) & (qx >= 0) & (qx < w)
            sel, qy, qx = sel[inside], qy[inside], qx[inside]
            if not sel.size:
                continue
            n_q = normal[qy, qx]
            agree = np.all(n_q == n_p[sel], axis=1)
            if normal_threshold < 1.0:
                agree |= np.einsum("ij,ij->i", n_p[sel], n_q) >= normal_threshold
            ok = (sid[qy, qx] == s_p[sel]) & agree
            sel, qy, qx = sel[ok], qy[ok], qx[ok]
            if sel.size:
                acc[sel] += (1.0 - u / (r_p[sel] + 0.5) ** 2)[:, None] * values[qy, qx]
    out[ys, xs] = acc
    return out


def kernel_sum_gpu(ctx, values, surface_id, normal, valid, radius, normal_threshold):
    """``kernel_sum_numpy`` on the GPU (float32 sums); (H, W, C) float64."""
    from .gather import _draw, _input, _program

    sid = np.asarray(surface_id).astype(np.int32)
    h, w = sid.shape
    keep = sid > 0
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool)
    values = np.asarray(values, np.float64).reshape(h, w, -1)
    channels = values.shape[2]
    layers = (channels + 3) // 4
    if layers > LAYERS:
        raise ValueError(f"{channels} channels: the kernel sum takes at most {4 * LAYERS}")
    data = np.zeros((layers, h, w, 4), np.float32)
    flat = np.where(keep[..., None], values, 0.0)
    for c in range(channels):
        data[c // 4, ..., c % 4] = flat[..., c]
    geo = np.zeros((h, w, 4), np.float32)
    geo[..., :3] = normal
    geo[..., 3] = np.where(sid > 0, np.asarray(radius), 0)
    objects = []
    gl_context.bind_default_framebuffer(ctx)
    try:
        size = (w, h)
        units = [("surface_id", _input(ctx, objects, sid, 1, "i4", size)),
                 ("geometry", _input(ctx, objects, geo, 4, "f4", size)),
                 ("values", _input(ctx, objects, data, 4, "f4", size, layers=layers))]
        program, vao = _program(ctx, "gather_directional.frag.glsl", objects)
        targets = [ctx.texture(size, 4, dtype="f4") for _ in range(LAYERS)]
        objects.extend(targets)
        fbo = ctx.framebuffer(color_attachments=targets)
        objects.append(fbo)
        _draw(ctx, program, vao, fbo, units,
              {"layers": int(layers), "normal_threshold": float(normal_threshold),
               "strict_normals": float(normal_threshold) >= 1.0})
        out = np.empty((h, w, channels))
        for k in range(layers):
            got = np.frombuffer(fbo.read(components=4, dtype="f4", attachment=k),
                                dtype=np.float32).reshape(h, w, 4)
            for c in range(4 * k, min(channels, 4 * k + 4)):
                out[..., c] = got[..., c % 4]
    finally:
        gl_context.bind_default_framebuffer(ctx)
        for obj in reversed(objects):
            obj.release()
    return out


def kernel_sum(values, surface_id, normal, valid, radius, normal_threshold, use_gpu=True):
    """The kernel sums (H, W, C): on the GPU where a GL context can be made, else numpy."""
    ctx = gl_context.get_context() if use_gpu else None
    if ctx is None:
        return kernel_sum_numpy(values, surface_id, normal, valid, radius, normal_threshold)
    with ctx:
        return kernel_sum_gpu(ctx, values, surface_id, normal, valid, radius, normal_threshold)
