"""The exact world-space area of each texel's owner: triangle ∩ texel square.

The gather divides flux by area, and the flux of a texel is the photons that land in its
square on its owner's triangles (the tracer bins by the hit's exact UV). Counting the
owner's covered supersamples (``texel_maps``) gives that area only to within one sample
row along each edge: at S = 4 a texel a triangle edge crosses is off by up to ~1/8 of a
texel, at high resolutions (S = 1..3, ``MAX_SUPERSAMPLED_SIDE``) by up to the whole
texel. That error is fixed per texel, so it does not fall with photons: it became the
floor of layouts made of many small islands, where most texels sit on an edge (a closed
sphere with Lightmap Pack UVs, one island per face: 3.6 % relative RMSE at 3 M photons
against 1.9 % for the generated atlas; issue 9). Here every (triangle, texel) pair of
the owner's island is intersected exactly (``_clipped_area``), so flux and area
measure the same region and the ratio has no edge
error at any resolution.

numpy only; runs in chunks of pairs so memory stays bounded.
"""
import numpy as np

_PAIR_CHUNK = 1 << 16  # (triangle, texel) pairs per batch (larger batches: slower)


def _ramp_integral(x):
    """G(x) = integral from 0 to x of clamp(s, 0, 1) ds."""
    return np.where(x <= 0.0, 0.0, np.where(x < 1.0, 0.5 * x * x, x - 0.5))


def _clipped_area(tris, tx, ty):
    """Area of each counter-clockwise triangle (M, 3, 2) inside the unit texel square at
    (tx, ty), by Green's theorem: with g = clamp(x, 0, 1) and h = clamp(y, 0, 1) in the
    texel's own coordinates, the area of P inside the square is the boundary integral of
    g(x) dh(y) around P (d/dx of g(x) h'(y) is the square's indicator). Each edge gives
    the integral of g over its part with 0 <= y <= 1, where x is linear in y: the change
    of G (the integral of g) over the change of x, times the change of y. Exact, and no
    per-vertex clipping loop."""
    total = np.zeros(tx.shape[0])
    for k in range(3):
        a, b = tris[:, k], tris[:, (k + 1) % 3]
        xa, ya = a[:, 0] - tx, a[:, 1] - ty
        xb, yb = b[:, 0] - tx, b[:, 1] - ty
        dy = yb - ya
        moving = dy != 0.0
        slope = np.where(moving, (xb - xa) / np.where(moving, dy, 1.0), 0.0)
        s0 = np.clip(ya, 0.0, 1.0)
        s1 = np.clip(yb, 0.0, 1.0)
        xs = xa + (s0 - ya) * slope
        xe = xa + (s1 - ya) * slope
        dx = xe - xs
        steep = np.abs(dx) > 1e-7
        mean = np.where(steep, (_ramp_integral(xe) - _ramp_integral(xs)) / np.where(steep, dx, 1.0),
                        np.clip(0.5 * (xs + xe), 0.0, 1.0))
        total += np.where(moving, mean * (s1 - s0), 0.0)
    return total


def bbox_cells(x0, y0, x1, y1, chunk):
    """Yield (triangle index, x, y) for every integer cell of each triangle's box
    [x0, x1] x [y0, y1] (inclusive; empty where x1 < x0), in batches of ``chunk`` cells:
    the enumeration both the exact area and the sampled rasteriser (texel_maps) walk."""
    nx = np.maximum(x1 - x0 + 1, 0)
    ny = np.maximum(y1 - y0 + 1, 0)
    starts = np.concatenate(([0], np.cumsum(nx * ny)))
    total = int(starts[-1])
    for g0 in range(0, total, chunk):
        g = np.arange(g0, min(g0 + chunk, total), dtype=np.int64)
        tri = np.searchsorted(starts, g, side="right") - 1
        local = g - starts[tri]
        yield tri, x0[tri] + local % nx[tri], y0[tri] + local // nx[tri]


def owner_area(pts, ids, density, owner):
    """World m^2 per texel of the owner's triangles inside the texel square.

    pts (T, 3, 2) triangle corners in texel units (x = u W, y = v H); ids (T,) their
    surface ids; density (T,) world m^2 per texel^2 of UV area; owner (H, W) the id that
    owns each texel (0 = none). Returns (H, W) float64; 0 where no owner."""
    owner = np.asarray(owner)
    h, w = owner.shape
    area = np.zeros(h * w)
    pts = np.asarray(pts, dtype=np.float64)
    if pts.shape[0] == 0:
        return area.reshape(h, w)
    lo = pts.min(axis=1)
    hi = pts.max(axis=1)
    x0 = np.clip(np.floor(lo[:, 0]), 0, w - 1).astype(np.int64)
    y0 = np.clip(np.floor(lo[:, 1]), 0, h - 1).astype(np.int64)
    x1 = np.clip(np.ceil(hi[:, 0]) - 1, 0, w - 1).astype(np.int64)
    y1 = np.clip(np.ceil(hi[:, 1]) - 1, 0, h - 1).astype(np.int64)
    owner_flat = owner.reshape(-1).astype(np.int64)
    ids = np.asarray(ids).astype(np.int64)
    density = np.asarray(density, dtype=np.float64)
    for tri, tx, ty in bbox_cells(x0, y0, x1, y1, _PAIR_CHUNK):
        texel = ty * w + tx
        mine = owner_flat[texel] == ids[tri]
        tri, tx, ty, texel = tri[mine], tx[mine], ty[mine], texel[mine]
        if not tri.size:
            continue
        inside, outside = _square_inside(pts[tri], tx, ty)
        part = ~(inside | outside)
        weights = np.where(inside, density[tri], 0.0)
        weights[part] = _clipped_area(pts[tri[part]], tx[part], ty[part]) * density[tri[part]]
        area += np.bincount(texel, weights=weights, minlength=h * w)
    return area.reshape(h, w)


def _square_inside(tris, tx, ty):
    """(inside, outside) per pair: the unit square at (tx, ty) lies wholly inside the
    counter-clockwise triangle, or wholly outside one of its edges (its area there is
    exactly 1 or 0; only the squares an edge crosses need ``_clipped_area``). An edge's
    function at the square's corners is its value at the centre +- half the edge's
    |dx| + |dy|."""
    inside = np.ones(tx.shape[0], bool)
    outside = np.zeros(tx.shape[0], bool)
    cx, cy = tx + 0.5, ty + 0.5
    for k in range(3):
        a, b = tris[:, k], tris[:, (k + 1) % 3]
        ex, ey = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        centre = ex * (cy - a[:, 1]) - ey * (cx - a[:, 0])
        half = 0.5 * (np.abs(ex) + np.abs(ey))
        inside &= centre >= half
        outside |= centre <= -half
    return inside, outside
