"""Texel maps: what each lightmap texel *is* in the world, rasterised in UV space.

Owns ``TexelMaps`` (surface id, shading normal, world position, world area, coverage per
texel) and ``rasterize``, which builds them on the GPU (moderngl, supersampled, additive
blending) or, where no GL context exists, with the numpy reference ``rasterize_numpy``.
The gather divides kernel-weighted flux by kernel-weighted ``area``, so ``area`` must be
the world-space m^2 each texel stands for: per triangle of the owner's island, the exact
area of the triangle inside the texel square times (triangle world area / triangle UV
area), clipped in ``texel_area`` (the samples set the owner, normal and position only).

Both paths sample S x S points per texel at the sample centres ((i + 0.5) / (S W)) with a
top-left style edge rule (a sample exactly on an edge shared by two triangles belongs to
exactly one of them), then sum the S x S block. Surface id of a texel is its *owner*: the
id that covers most of its samples (ties: the larger id). Where UV islands touch or
overlap, a texel is shared; it then holds the owner's area, normal and position only, and
the tracer bins only the owner's photons into it (``TraceScene.texel_owner``), so flux and
area of every texel speak of one surface (a mix of two islands' area with one island's
photons was the +2.7 % of Lightmap Pack layouts, issue 9).

Image arrays are (H, W, ...) with row y = 0 at v = 0, like Blender's ``Image.pixels``.
"""
from dataclasses import dataclass

import numpy as np

from . import texel_area

MAX_SUPERSAMPLE = 4
MAX_SUPERSAMPLED_SIDE = 4096  # S * W stays at or below this (the spec's bound)
TILE_SAMPLES = 2048  # GPU framebuffer side; larger images are rendered in tiles
MIN_UV_AREA_TEXELS = 1e-12  # triangles smaller than this (texel^2) are skipped
MAX_FLOAT_ID = 1 << 24  # ids travel as float32 through MAX blending: exact up to 2^24
_NUMPY_CHUNK = 1 << 21  # bounding-box samples processed per numpy batch (memory bound)


@dataclass
class TexelMaps:
    surface_id: np.ndarray  # (H, W) int32, 0 = no surface
    normal: np.ndarray  # (H, W, 3) float32, unit, 0 where empty
    position: np.ndarray  # (H, W, 3) float64, area-weighted mean world position
    area: np.ndarray  # (H, W) float64, world m^2 the texel covers
    coverage: np.ndarray  # (H, W) float32 in [0, 1], covered fraction of the texel
    method_used: str  # 'GPU' or 'NUMPY'
    warning: str = None  # set when the GPU was asked for and numpy had to be used
    supersample: int = 1  # S: samples per texel side that were used

    @property
    def width(self):
        return self.area.shape[1]

    @property
    def height(self):
        return self.area.shape[0]


def choose_supersample(width, height):
    """S = 4 where 4 * side <= 4096, else the largest S >= 1 that stays within it."""
    side = max(int(width), int(height), 1)
    return max(1, min(MAX_SUPERSAMPLE, MAX_SUPERSAMPLED_SIDE // side))


# ----------------------------------------------------------------------------- input prep

def _prepare(uvs, positions, normals, surface_ids, width, height, supersample):
    """Validate, drop unusable triangles, orient every triangle counter-clockwise in UV
    and compute its density (world m^2 per supersample). Returns a dict of float64
    arrays for the triangles that remain (corner order swapped where needed)."""
    uvs = np.asarray(uvs, dtype=np.float64).reshape(-1, 3, 2)
    t = uvs.shape[0]
    positions = np.asarray(positions, dtype=np.float64).reshape(t, 3, 3)
    normals = np.asarray(normals, dtype=np.float64).reshape(t, 3, 3)
    ids = np.asarray(surface_ids).reshape(t).astype(np.int64)
    if t and ids.min() < 1:
        raise ValueError("surface_ids must be >= 1 (0 means 'no surface')")
    if t and ids.max() >= MAX_FLOAT_ID:
        raise ValueError(f"surface_ids must be below {MAX_FLOAT_ID}")

    s = int(supersample)
    scale = np.array([width * s, height * s], dtype=np.float64)
    pts = uvs * scale  # supersample units
    e1 = pts[:, 1] - pts[:, 0]
    e2 = pts[:, 2] - pts[:, 0]
    twice_area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]  # signed, in samples^2
    world = 0.5 * np.linalg.norm(
        np.cross(positions[:, 1] - positions[:, 0], positions[:, 2] - positions[:, 0]), axis=1)

    finite = (np.isfinite(pts).all(axis=(1, 2)) & np.isfinite(positions).all(axis=(1, 2))
              & np.isfinite(normals).all(axis=(1, 2)) & np.isfinite(world))
    # The area test is in texel^2 (not samples^2) so the threshold does not depend on S.
    big_enough = np.abs(twice_area) * 0.5 / (s * s) >= MIN_UV_AREA_TEXELS
    keep = finite & big_enough
    pts, positions, normals, ids = pts[keep], positions[keep], normals[keep], ids[keep]
    twice_area, world = twice_area[keep], world[keep]

    # Counter-clockwise everywhere, so one edge rule serves both paths' inside tests.
    cw = twice_area < 0
    for arr in (pts, positions, normals):
        arr[cw, 1], arr[cw, 2] = arr[cw, 2].copy(), arr[cw, 1].copy()
    twice_area = np.abs(twice_area)
    density = world / (0.5 * twice_area)
    return {"pts": pts, "positions": positions, "normals": normals, "ids": ids,
            "density": density, "twice_area": twice_area, "skipped": int(t - keep.sum())}


def _finish(prep, width, height, s, acc_density, acc_normal, acc_position, acc_coverage,
            ids, method, warning=None):
    """Turn per-texel sums into TexelMaps: normalise by density, clamp coverage. The
    area is the owner's exact clipped area (``texel_area``, from ``_prepare``'s
    triangles); the sample sums only weight the position and normal."""
    area = texel_area.owner_area(prep["pts"] / s, prep["ids"], prep["density"] * (s * s), ids)
    filled = acc_density > 0
    position = np.zeros((height, width, 3))
    position[filled] = acc_position[filled] / acc_density[filled, None]
    nlen = np.linalg.norm(acc_normal, axis=2)
    good = nlen > 0
    normal = np.zeros((height, width, 3), dtype=np.float32)
    normal[good] = (acc_normal[good] / nlen[good, None]).astype(np.float32)
    # Overlapping UVs can cover a sample twice; coverage is a fraction, so clamp.
    coverage = np.clip(acc_coverage / float(s * s), 0.0, 1.0).astype(np.float32)
    return TexelMaps(surface_id=ids.astype(np.int32), normal=normal, position=position,
                     area=area, coverage=coverage, method_used=method, warning=warning,
                     supersample=s)


# ----------------------------------------------------------------------------- numpy path

def iter_samples(pts, width_samples, height_samples, chunk=_NUMPY_CHUNK):
    """Yield (triangle index, sample x, sample y, barycentrics (n, 3)) for every sample
    centre inside a counter-clockwise triangle (pts (T, 3, 2) in sample units), in batches.

    Edge rule: a sample on an edge belongs to the triangle when the edge, walked
    counter-clockwise, points down (dy < 0) or exactly right (dy == 0, dx > 0). A shared
    edge is walked in opposite directions by its two triangles, so exactly one owns it.
    """
    pts = np.asarray(pts, dtype=np.float64)
    if pts.shape[0] == 0:
        return
    lo = pts.min(axis=1)
    hi = pts.max(axis=1)
    # Sample i sits at i + 0.5: the first one at or after lo, the last one at or before hi.
    x0 = np.maximum(np.ceil(lo[:, 0] - 0.5), 0).astype(np.int64)
    y0 = np.maximum(np.ceil(lo[:, 1] - 0.5), 0).astype(np.int64)
    x1 = np.minimum(np.floor(hi[:, 0] - 0.5), width_samples - 1).astype(np.int64)
    y1 = np.minimum(np.floor(hi[:, 1] - 0.5), height_samples - 1).astype(np.int64)
    a, b, c = pts[:, 0], pts[:, 1], pts[:, 2]
    edges = np.stack([c - b, a - c, b - a], axis=1)  # edge opposite corner k, CCW
    origins = np.stack([b, c, a], axis=1)
    owns_zero = (edges[..., 1] < 0) | ((edges[..., 1] == 0) & (edges[..., 0] > 0))
    twice_area = edges[:, 2, 0] * (-edges[:, 1, 1]) - edges[:, 2, 1] * (-edges[:, 1, 0])

    for tri, sx, sy in texel_area.bbox_cells(x0, y0, x1, y1, chunk):
        px = sx + 0.5
        py = sy + 0.5
        e = edges[tri]
        o = origins[tri]
        # Edge function of edge k at the sample: > 0 inside for a CCW triangle.
        w = e[..., 0] * (py[:, None] - o[..., 1]) - e[..., 1] * (px[:, None] - o[..., 0])
        inside = ((w > 0) | ((w == 0) & owns_zero[tri])).all(axis=1)
        if not inside.any():
            continue
        tri, sx, sy, w = tri[inside], sx[inside], sy[inside], w[inside]
        yield tri, sx, sy, w / twice_area[tri, None]


def owners_from_samples(sample_ids, width, height, s):
    """The owner of every texel from the (H S, W S) map of sample ids (0 = none): the id
    that covers most of the texel's S x S samples, ties to the larger id (the GPU's
    ``texel_owner.frag.glsl`` rule, same answer)."""
    block = sample_ids.reshape(height, s, width, s).transpose(0, 2, 1, 3).reshape(height, width, s * s)
    best = np.zeros((height, width), dtype=np.int64)
    best_count = np.zeros((height, width), dtype=np.int64)
    for k in range(s * s):
        ids = block[..., k].astype(np.int64)
        count = (block == ids[..., None]).sum(axis=2)
        better = (ids > 0) & ((count > best_count) | ((count == best_count) & (ids > best)))
        best = np.where(better, ids, best)
        best_count = np.where(better, count, best_count)
    return best


def rasterize_numpy(uvs, positions, normals, surface_ids, width, height, supersample=None,
                    warning=None):
    """The reference (and no-GL fallback) of ``rasterize``: same samples, same owners,
    same sums."""
    width, height = int(width), int(height)
    s = int(supersample) if supersample else choose_supersample(width, height)
    prep = _prepare(uvs, positions, normals, surface_ids, width, height, s)
    n = width * height
    acc_d = np.zeros(n)
    acc_n = np.zeros((n, 3))
    acc_p = np.zeros((n, 3))
    acc_c = np.zeros(n)
    dens = prep["density"]
    sw = width * s
    # Pass 1: the largest id per sample; pass 2: each texel's owner.
    sample_ids = np.zeros(sw * height * s, dtype=np.int64)
    for tri, sx, sy, _ in iter_samples(prep["pts"], sw, height * s):
        np.maximum.at(sample_ids, sy * sw + sx, prep["ids"][tri])
    owner = owners_from_samples(sample_ids.reshape(height * s, sw), width, height, s)
    del sample_ids
    owner_flat = owner.reshape(-1)
    # Pass 3: the owner's samples only.
    for tri, sx, sy, bary in iter_samples(prep["pts"], sw, height * s):
        texel = (sy // s) * width + (sx // s)
        mine = prep["ids"][tri] == owner_flat[texel]
        tri, texel, bary = tri[mine], texel[mine], bary[mine]
        d = dens[tri]
        nrm = np.einsum("ik,ikj->ij", bary, prep["normals"][tri])
        pos = np.einsum("ik,ikj->ij", bary, prep["positions"][tri])
        acc_d += np.bincount(texel, weights=d, minlength=n)
        acc_c += np.bincount(texel, minlength=n)
        for k in range(3):
            acc_n[:, k] += np.bincount(texel, weights=d * nrm[:, k], minlength=n)
            acc_p[:, k] += np.bincount(texel, weights=d * pos[:, k], minlength=n)
    shape = (height, width)
    return _finish(prep, width, height, s, acc_d.reshape(shape),
                   acc_n.reshape(shape + (3,)), acc_p.reshape(shape + (3,)),
                   acc_c.reshape(shape), owner, "NUMPY", warning)


# ----------------------------------------------------------------------------- GPU path

def _vertices(prep):
    """The vertex buffer's data (t, 3, 10): UV sample point, normal, position relative to
    the mean (float32 keeps more digits of small offsets), density, id; and that mean."""
    t = prep["pts"].shape[0]
    origin = prep["positions"].reshape(-1, 3).mean(axis=0) if t else np.zeros(3)
    vert = np.zeros((t, 3, 10), dtype=np.float32)
    vert[..., 0:2] = prep["pts"]
    vert[..., 2:5] = prep["normals"]
    vert[..., 5:8] = prep["positions"] - origin
    vert[..., 8] = prep["density"][:, None]
    vert[..., 9] = prep["ids"][:, None]
    return vert, origin


def _programs(ctx, gl, resources):
    """The four programs: sums (acc), ids, owner and the S x S reduction."""
    from . import gl_context

    vs = gl_context.shader("texel_maps.vert.glsl")
    full = gl_context.shader("gather_fullscreen.vert.glsl")
    for key, vertex, fragment in (("prog_acc", vs, "texel_maps.frag.glsl"),
                                  ("prog_id", vs, "texel_ids.frag.glsl"),
                                  ("prog_own", full, "texel_owner.frag.glsl"),
                                  ("prog_red", full, "texel_reduce.frag.glsl")):
        gl[key] = ctx.program(vertex_shader=vertex,
                              fragment_shader=gl_context.shader(fragment))
        resources.append(gl[key])


def _targets(ctx, gl, vert, tile_w, tile_h, s, resources):
    """The vertex arrays, the tile's render targets and the programs' uniforms."""
    import moderngl

    def keep(obj):
        resources.append(obj)
        return obj

    vbo = keep(ctx.buffer(vert.tobytes()))
    names = ("in_pt", "in_normal", "in_position", "in_density", "in_id")
    gl["vao_acc"] = keep(ctx.vertex_array(gl["prog_acc"], [(vbo, "2f 3f 3f 1f 1f", *names)]))
    gl["vao_id"] = keep(ctx.vertex_array(gl["prog_id"],
                                         [(vbo, "2f 12x 12x 4x 1f", "in_pt", "in_id")]))
    tex_a = keep(ctx.texture((tile_w, tile_h), 4, dtype="f4"))
    tex_b = keep(ctx.texture((tile_w, tile_h), 4, dtype="f4"))
    tex_i = keep(ctx.texture((tile_w, tile_h), 1, dtype="f4"))
    # The owner pass's target: one texel per S x S block of the tile.
    red_w, red_h = gl["red_size"] = tile_w // s, tile_h // s
    tex_o = keep(ctx.texture((red_w, red_h), 1, dtype="f4"))
    for tex in (tex_a, tex_b, tex_i, tex_o):
        tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        tex.repeat_x = tex.repeat_y = False
    gl["fbo_acc"] = ctx.framebuffer(color_attachments=[tex_a, tex_b])
    gl["fbo_id"] = ctx.framebuffer(color_attachments=[tex_i])
    gl["fbo_own"] = ctx.framebuffer(color_attachments=[tex_o])
    resources += [gl["fbo_acc"], gl["fbo_id"], gl["fbo_own"]]
    red = [keep(ctx.texture((red_w, red_h), 4, dtype="f4")) for _ in range(2)]
    gl["fbo_red"] = keep(ctx.framebuffer(color_attachments=red))
    gl["vao_red"] = keep(ctx.vertex_array(gl["prog_red"], []))
    gl["vao_own"] = keep(ctx.vertex_array(gl["prog_own"], []))
    # Texture units: 0, 1 the sums (reduce), 2 the ids (owner pass), 3 the owners.
    for unit, tex in enumerate((tex_a, tex_b, tex_i, tex_o)):
        tex.use(location=unit)
    gl["prog_red"]["u_density_normal"].value = 0
    gl["prog_red"]["u_position_coverage"].value = 1
    gl["prog_red"]["u_s"].value = s
    gl["prog_own"]["u_id"].value = 2
    gl["prog_own"]["u_s"].value = s
    gl["prog_acc"]["u_owner"].value = 3
    gl["prog_acc"]["u_s"].value = s


def _render_tile(ctx, gl, acc, tile, s):
    """The four passes over one tile (x, y, w, h of the tile's full target, and the part
    of it inside the image); its texels' sums and owners into ``acc``."""
    import moderngl

    tx, ty, tile_w, tile_h, tw_, th_ = tile
    red_w, red_h = gl["red_size"]
    for prog in (gl["prog_acc"], gl["prog_id"]):
        prog["u_tile"].value = (float(tx), float(ty), float(tile_w), float(tile_h))
    # Pass 1: the largest id covering each sample.
    ctx.enable(moderngl.BLEND)
    ctx.blend_func = moderngl.ONE, moderngl.ONE
    ctx.blend_equation = moderngl.MAX
    gl["fbo_id"].use()
    ctx.viewport = (0, 0, tile_w, tile_h)
    gl["fbo_id"].clear(0.0)
    gl["vao_id"].render(moderngl.TRIANGLES)
    # Pass 2: each texel's owner (the id covering most of its samples).
    ctx.disable(moderngl.BLEND)
    gl["fbo_own"].use()
    ctx.viewport = (0, 0, red_w, red_h)
    gl["vao_own"].render(moderngl.TRIANGLES, vertices=3)
    # Pass 3: additive sums of density, density*normal, density*position, 1, of the
    # owner's samples.
    ctx.enable(moderngl.BLEND)
    ctx.blend_equation = moderngl.FUNC_ADD
    gl["fbo_acc"].use()
    ctx.viewport = (0, 0, tile_w, tile_h)
    gl["fbo_acc"].clear(0.0, 0.0, 0.0, 0.0)
    gl["vao_acc"].render(moderngl.TRIANGLES)
    # Pass 4: S x S block sums on the GPU; read W x H back.
    ctx.disable(moderngl.BLEND)
    gl["fbo_red"].use()
    ctx.viewport = (0, 0, red_w, red_h)
    gl["vao_red"].render(moderngl.TRIANGLES, vertices=3)
    bh, bw = th_ // s, tw_ // s
    ys, xs = slice(ty // s, ty // s + bh), slice(tx // s, tx // s + bw)

    def read(fbo, attachment, components):
        data = fbo.read(viewport=(0, 0, bw, bh), components=components,
                        attachment=attachment, dtype="f4")
        return np.frombuffer(data, dtype=np.float32).reshape(bh, bw, components)

    acc_d, acc_n, acc_p, acc_c, ids = acc
    a = read(gl["fbo_red"], 0, 4).astype(np.float64)
    b = read(gl["fbo_red"], 1, 4).astype(np.float64)
    i = read(gl["fbo_own"], 0, 1)[..., 0]
    acc_d[ys, xs] = a[..., 0]
    acc_n[ys, xs] = a[..., 1:4]
    acc_p[ys, xs] = b[..., 0:3]
    acc_c[ys, xs] = b[..., 3]
    ids[ys, xs] = np.rint(i).astype(np.int64)


def _rasterize_gl(ctx, prep, width, height, s):
    """The texel maps on the GPU, tile by tile (``_render_tile``): per texel the sums of
    density, density x normal, density x position and coverage, and its owner id."""
    import moderngl

    from . import gl_context

    vert, origin = _vertices(prep)
    sw, sh = width * s, height * s
    tile = max(s, (TILE_SAMPLES // s) * s)  # whole texels per tile
    # Targets no larger than the image: a 2048^2 float target costs llvmpipe ~10 ms to
    # allocate and clear per texture, for a 128^2 lightmap (512^2 samples) it is 16x waste.
    tile_w, tile_h = min(tile, sw), min(tile, sh)
    acc = (np.zeros((height, width)), np.zeros((height, width, 3)),
           np.zeros((height, width, 3)), np.zeros((height, width)),
           np.zeros((height, width), dtype=np.int64))
    resources, gl = [], {}
    gl_context.bind_default_framebuffer(ctx)  # never create targets over a dangling binding
    try:
        _programs(ctx, gl, resources)
        if len(vert) == 0:
            return acc
        _targets(ctx, gl, vert, tile_w, tile_h, s, resources)
        ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        for ty in range(0, sh, tile_h):
            for tx in range(0, sw, tile_w):
                tile = (tx, ty, tile_w, tile_h, min(tile_w, sw - tx), min(tile_h, sh - ty))
                _render_tile(ctx, gl, acc, tile, s)
    finally:
        # Leave the shared context as other passes expect it.
        ctx.blend_equation = moderngl.FUNC_ADD
        ctx.blend_func = moderngl.DEFAULT_BLENDING
        ctx.disable(moderngl.BLEND)
        gl_context.bind_default_framebuffer(ctx)
        for r in reversed(resources):
            r.release()
    acc_p = acc[2]
    acc_p += origin * acc[0][..., None]
    return acc


def rasterize(uvs, positions, normals, surface_ids, width, height, method="GPU",
              supersample=None):
    """Rasterise triangles into TexelMaps of width x height texels.

    uvs (T, 3, 2) corner UVs in [0, 1]; positions (T, 3, 3) world corner positions;
    normals (T, 3, 3) corner shading normals; surface_ids (T,) ints >= 1. method 'GPU'
    (moderngl) or 'NUMPY'; 'GPU' falls back to numpy where no GL context can be made and
    says so in ``warning``. Triangles with (almost) zero UV area or non-finite data are
    skipped. supersample: S (None = ``choose_supersample``).
    """
    width, height = int(width), int(height)
    s = int(supersample) if supersample else choose_supersample(width, height)
    if method == "NUMPY":
        return rasterize_numpy(uvs, positions, normals, surface_ids, width, height, s)
    if method != "GPU":
        raise ValueError(f"method must be 'GPU' or 'NUMPY', not {method!r}")
    from . import gl_context

    ctx = gl_context.get_context()
    if ctx is None:
        return rasterize_numpy(
            uvs, positions, normals, surface_ids, width, height, s,
            warning="Texel maps were rasterised with numpy (no GPU): "
                    + gl_context.failure_reason())
    prep = _prepare(uvs, positions, normals, surface_ids, width, height, s)
    with ctx:  # current for this pass only; the caller's context is restored after
        sums = _rasterize_gl(ctx, prep, width, height, s)
    return _finish(prep, width, height, s, *sums, "GPU")
