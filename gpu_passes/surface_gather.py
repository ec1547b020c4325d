"""The surface gather: the default gather of a bake, the paper's estimator

    E(p) = sum_q w(q - p) Phi(q) / sum_q w(q - p) A(q)

with three things the paper's fixed (2N+1)^2 texel loop does not do, so that it is right
on any UV layout a user brings (issue 9):

- **The kernel fits by itself.** Each texel picks its own radius N (n_min..n_max texels):
  at least the smallest whose gathered estimate has a relative noise at most
  ``target_noise``, read from the photons' second moments (sum of squared photon
  luminance per texel, ``TraceResult.flux_sq``: the compound-Poisson variance of
  sum w Phi is sum w^2 m), then wider while the estimates of all its radii agree
  within +- ICI_KAPPA sigma (Lepski's rule), until the noise is a quarter of the target
  (ICI_FINE2) or n_max, so where the light is even the
  error keeps falling with photons and where it bends the kernel stops. A bright texel gathers sharply, a dark one wide; the same noise at 128^2
  and at 1024^2 without a setting to know about. Epanechnikov weights are linear in the
  squared distance, so one pass holds the sums for every radius at once
  (``gather_surface_common.glsl``).
- **Not cut by UV seams.** Pass 1 loops over the lightmap neighbourhood (same island,
  similar normal: the paper's loop, in rings so a texel stops at its radius). A texel
  whose kernel loses more than CUT_SHARE of its weight past its island's border is
  gathered again in pass 2 over the
  texels within the same world distance (a spatial hash of texel positions), whatever
  island they lie in: the same object, a similar normal and a small distance to the
  texel's tangent plane (``plane_tolerance`` of the kernel radius) stand for the id test
  there (seams lie within a mesh; two objects meeting in a plane, as the two rooms on
  either side of a single-sided wall, never share light). Only texels within their
  kernel of a real seam (``seam_distance``: an edge two islands share in the mesh,
  normals agreeing) take this pass.
- **Invalid texels** (inside or under other geometry, ``validity.py``) are given area and
  flux 0: they add nothing to any sum. Their own value comes from dilation later.

The texel size t (m) is sqrt(area / coverage): the world side of a full texel of the
texel's island; the world pass measures distances in it, so both passes weigh the same
neighbours alike on an isometric chart.

``gather_surface`` runs it on the GPU (moderngl); ``gather_surface_numpy`` is the float64
reference of the same arithmetic, for tests on small maps (its world pass is brute force).
"""
from dataclasses import dataclass

import numpy as np

from . import gl_context
from ..engine.lights import LUMINANCE as _LUMA

NMAX = 16  # the shaders' bin arrays (gather_surface_common.glsl)
PLANE_TOLERANCE = 0.25
CELL_DIV = 2.0
CUT_SHARE = 0.05  # gather_surface_uv.frag.glsl: world pass above this share cut off
# Lepski's rule (gather_surface_common.glsl, choose_step): confidence intervals of
# +- ICI_KAPPA sigma must keep overlapping for the kernel to grow past the noise target;
# radii noisier than sqrt(ICI_RELIABLE2) do not vote.
ICI_KAPPA = 1.0
ICI_RELIABLE2 = 0.09
ICI_FINE2 = 0.0625  # growth stops at a quarter of the target noise
# Texels darker than this share of their object's mean irradiance meet the noise target
# in absolute terms (that of a texel at the share): ``reference_level``.
DARK_SHARE = 0.5
_TEXTURE_WIDTH = 4096


@dataclass
class SurfaceGatherResult:
    irradiance: np.ndarray  # (H, W, 3) float32 W/m^2
    lum_a: np.ndarray       # (H, W) float32: the luminance of half A's share of E
    radius: np.ndarray      # (H, W) int32: the radius each texel chose (texels)
    world: np.ndarray       # (H, W) bool: gathered across seams in world space
    method_used: str        # 'GPU' or 'NUMPY'


def prepare(flux, area, surface_id, normal, position, coverage, flux_sq, flux_a, valid,
            objects=None, dark_share=None):
    """The per-texel inputs of both implementations: flux and area zeroed on invalid
    texels, extra = (squared-luminance sum, half-A luminance, texel size t, object)."""
    flux = np.asarray(flux, dtype=np.float64)
    area = np.asarray(area, dtype=np.float64)
    sid = np.asarray(surface_id).astype(np.int32)
    h, w = sid.shape
    if flux.shape != (h, w, 3) or area.shape != (h, w):
        raise ValueError(f"flux {flux.shape} / area {area.shape} do not match ids {sid.shape}")
    coverage = np.asarray(coverage, dtype=np.float64)
    t = np.zeros((h, w))
    ok = (coverage > 0) & (area > 0)
    t[ok] = np.sqrt(area[ok] / coverage[ok])
    keep = (sid > 0) & ok
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool)
    flux = np.where(keep[..., None], flux, 0.0)
    area = np.where(keep, area, 0.0)
    extra = np.zeros((h, w, 4))
    extra[..., 0] = np.where(keep, 0.0 if flux_sq is None else np.asarray(flux_sq), 0.0)
    if flux_a is not None:
        extra[..., 1] = np.where(keep, np.asarray(flux_a, dtype=np.float64) @ _LUMA, 0.0)
    extra[..., 2] = t
    if objects is not None:
        extra[..., 3] = np.asarray(objects)  # exact in float32 below 2^24
    return flux, area, sid, np.asarray(normal, dtype=np.float64), \
        np.asarray(position, dtype=np.float64), extra, \
        reference_level(flux, area, extra[..., 3], DARK_SHARE if dark_share is None else dark_share)


def reference_level(flux, area, objects, share=None):
    """(H, W) luminance irradiance (W/m^2) below which a texel's noise is measured in
    absolute terms: DARK_SHARE of its object's mean irradiance in this image.

    The noise target is relative, so a texel in a dark crevice or contact shadow would
    gather ever wider to meet it, blurring the lit surroundings into the dark (the
    darkest tenth of the bunny's texels came out 1.3x too bright, issue 9). Below the
    reference the target holds the absolute noise of a texel at the reference instead:
    the radius stops sooner there, the crevice stays dark, and its absolute noise is no
    more than a brighter texel's (what an image's relative RMSE, and the eye in a lit
    scene, weigh)."""
    lum = flux @ _LUMA
    obj = np.asarray(objects).astype(np.int64)
    ref = np.zeros(area.shape)
    if not obj.size:
        return ref
    ids, inverse = np.unique(obj, return_inverse=True)
    inverse = inverse.reshape(obj.shape)
    f = np.bincount(inverse.ravel(), weights=lum.ravel(), minlength=ids.size)
    a = np.bincount(inverse.ravel(), weights=area.ravel(), minlength=ids.size)
    mean = np.where(a > 0, f / np.where(a > 0, a, 1.0), 0.0)
    return (DARK_SHARE if share is None else float(share)) * mean[inverse]


def _check(n_min, n_max, target_noise, normal_threshold):
    if not (0 <= int(n_min) <= int(n_max) <= NMAX):
        raise ValueError(f"radii {n_min}..{n_max} must satisfy 0 <= n_min <= n_max <= {NMAX}")
    if not (-1.0 <= float(normal_threshold) <= 1.0):
        raise ValueError(f"normal_threshold {normal_threshold} is not a cosine in [-1, 1]")
    if not float(target_noise) > 0.0:
        raise ValueError(f"target_noise {target_noise} must be > 0")


def seam_distance(segments, shape, max_distance):
    """(H, W) int32: the Chebyshev distance in texels from every texel to the nearest
    texel a UV seam segment (``atlas.seam_segments``, UV end points) passes through, up to
    ``max_distance`` + 1 (farther: max_distance + 2, past every kernel's reach + 1,
    the test ``seams <= radius + 1`` uses). A texel farther from every seam than its
    kernel reaches has nothing across its island's border to gather (an open edge, a
    sharp crease, unrelated islands that touch in UV): it skips the world pass."""
    h, w = shape
    far = int(max_distance) + 2
    mark = np.zeros((h, w), dtype=bool)
    segments = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)
    if segments.size:
        a, b = segments[:, 0] * (w, h), segments[:, 1] * (w, h)
        steps = int(np.ceil(2 * np.abs(b - a).max())) + 1 if len(a) else 1
        f = np.linspace(0.0, 1.0, max(steps, 2))
        pts = a[:, None, :] + (b - a)[:, None, :] * f[None, :, None]
        x = np.clip(np.floor(pts[..., 0]), 0, w - 1).astype(np.int64)
        y = np.clip(np.floor(pts[..., 1]), 0, h - 1).astype(np.int64)
        mark[y.reshape(-1), x.reshape(-1)] = True
    dist = np.full((h, w), far, dtype=np.int32)
    dist[mark] = 0
    grown = mark
    for d in range(1, far):
        pad = np.pad(grown, 1)
        nxt = np.zeros_like(grown)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                nxt |= pad[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx]
        dist[nxt & ~grown] = d
        grown = nxt
    return dist


# ----------------------------------------------------------------------------- numpy

def _bin_of(u):
    """The shaders' bin_of: the smallest N >= 0 with N^2 + N + 1/8 >= u."""
    u = np.maximum(np.asarray(u, dtype=np.float64) - 0.125, 0.0)
    return np.maximum(0, np.ceil((np.sqrt(1.0 + 4.0 * u) - 1.0) * 0.5)).astype(np.int64)


def _agree(n_p, n_q, threshold):
    same = np.all(n_p == n_q, axis=-1)
    if threshold >= 1.0:
        return same
    return same | (np.einsum("...k,...k->...", n_p, n_q) >= threshold)


def _choose(bins, n_min, n_cap, target2, kappa=ICI_KAPPA, ref=0.0):
    """bins: dict of (B, ...) arrays F0 (.., 4), F1, MM (.., 4), LA1; n_cap (...) ints.
    The radius n_min <= n <= n_cap that ``choose_step`` (gather_surface_common.glsl)
    picks, and the estimate: the first radius meeting the noise target, grown while
    Lepski's intervals agree (kappa > 0) up to 2 n + 2; ref (...) the texels'
    ``reference_level``. Also returns the radius at which
    the shader's loop stops (the chosen one, or one past it where the intervals
    disagreed)."""
    c0 = np.cumsum(bins["F0"], axis=0)
    c1 = np.cumsum(bins["F1"], axis=0)
    cm = np.cumsum(bins["MM"], axis=0)
    cl = np.cumsum(bins["LA1"], axis=0)
    shape = c0.shape[1:-1]
    n_cap = np.array(n_cap, dtype=np.int64, copy=True).reshape(shape)
    chosen = n_cap.copy()
    stopped = n_cap.copy()
    done = np.zeros(shape, dtype=bool)
    lo = np.full(shape, -np.inf)
    hi = np.full(shape, np.inf)
    met = np.full(shape, -1, dtype=np.int64)
    biased = np.zeros(shape, dtype=bool)
    ref = np.broadcast_to(np.asarray(ref, dtype=np.float64), shape)
    for n in range(n_min, bins["F0"].shape[0]):
        active = ~done & (n <= n_cap)
        if not active.any():
            break
        r2 = (n + 0.5) ** 2
        level = (c0[n][..., :3] - c1[n][..., :3] / r2) @ _LUMA
        area = c0[n][..., 3] - c1[n][..., 3] / r2
        var = np.maximum(cm[n][..., 0] - 2 * cm[n][..., 1] / r2 + cm[n][..., 2] / r2 ** 2, 0.0)
        if kappa > 0:
            usable = active & ~biased & (level > 0) & (area > 0) & \
                (var <= ICI_RELIABLE2 * level ** 2)
            with np.errstate(invalid="ignore", divide="ignore"):
                e = level / np.where(usable, area, 1.0)
                half = kappa * np.sqrt(var) / np.where(usable, area, 1.0)
            new_lo, new_hi = np.maximum(lo, e - half), np.minimum(hi, e + half)
            clash = usable & (new_lo > new_hi)
            back = clash & (met >= 0)
            chosen[back], stopped[back] = n - 1, n
            done |= back
            biased |= clash & (met < 0)
            agree = usable & ~clash
            lo[agree], hi[agree] = new_lo[agree], new_hi[agree]
            active &= ~back
        scale = np.maximum(level, ref * area)
        newly = active & (met < 0) & (level > 0) & (var <= target2 * scale ** 2)
        met[newly] = n
        fine = (var <= ICI_FINE2 * target2 * scale ** 2) if kappa > 0 else True
        final = active & ((n == n_cap) | ((met >= 0) & (biased | fine)))
        chosen[final], stopped[final] = n, n
        done |= final
    idx = chosen[None, ..., None]
    r2 = (chosen + 0.5) ** 2
    s = np.take_along_axis(c0, idx, 0)[0] - np.take_along_axis(c1, idx, 0)[0] / r2[..., None]
    la = (np.take_along_axis(cm[..., 3:4], idx, 0)[0, ..., 0]
          - np.take_along_axis(cl[..., None], idx, 0)[0, ..., 0] / r2)
    e = np.zeros(shape + (3,))
    lum_a = np.zeros(shape)
    ok = s[..., 3] > 0
    e[ok] = s[ok, :3] / s[ok, 3:4]
    lum_a[ok] = la[ok] / s[ok, 3]
    return chosen, e, lum_a, stopped


def _empty_bins(shape):
    b = NMAX + 1
    return {"F0": np.zeros((b,) + shape + (4,)), "F1": np.zeros((b,) + shape + (4,)),
            "MM": np.zeros((b,) + shape + (4,)), "LA1": np.zeros((b,) + shape)}


def _add(bins, where, u, fa, ex, n_max):
    """Add neighbours (fa (k, 4), ex (k, 4), u (k,)) into the bins at flat positions
    ``where`` (k,) of bins of shape (B, K, ...)."""
    b = _bin_of(u)
    keep = b <= n_max
    b, where, u, fa, ex = b[keep], where[keep], u[keep], fa[keep], ex[keep]
    np.add.at(bins["F0"], (b, where), fa)
    np.add.at(bins["F1"], (b, where), u[:, None] * fa)
    mm = np.stack([ex[:, 0], u * ex[:, 0], u * u * ex[:, 0], ex[:, 1]], axis=1)
    np.add.at(bins["MM"], (b, where), mm)
    np.add.at(bins["LA1"], (b, where), u * ex[:, 1])


def gather_surface_numpy(flux, area, surface_id, normal, position, coverage, flux_sq=None,
                         flux_a=None, valid=None, n_min=1, n_max=NMAX, target_noise=0.03,
                         normal_threshold=0.9, plane_tolerance=PLANE_TOLERANCE, seams=None,
                         objects=None, kappa=ICI_KAPPA, dark_share=DARK_SHARE):
    """The float64 reference of ``gather_surface``, and its fallback where no GL context
    exists (pass 1 vectorised per offset; pass 2 a Python loop over the cut texels)."""
    _check(n_min, n_max, target_noise, normal_threshold)
    flux, area, sid, normal, position, extra, ref = prepare(
        flux, area, surface_id, normal, position, coverage, flux_sq, flux_a, valid, objects,
        dark_share)
    h, w = sid.shape
    fa = np.concatenate([flux, area[..., None]], axis=-1)
    target2 = float(target_noise) ** 2
    # Pass 1: UV neighbourhood, all bins for every texel (the shader's early stop picks
    # the same radius: the first that meets the target).
    bins, ck, flat_p = _uv_bins(fa, area, sid, normal, extra, n_max, normal_threshold)
    chosen, e, lum_a, stopped = _choose(bins, n_min, np.full(h * w, n_max), target2, kappa,
                                        ref.reshape(-1))
    irradiance = e.reshape(h, w, 3)
    lum = lum_a.reshape(h, w)
    radius = chosen.reshape(h, w)
    cut = np.zeros((h, w), dtype=bool)
    c = ck[chosen[flat_p], flat_p]  # bins 0..N of each texel
    r2 = (chosen[flat_p] + 0.5) ** 2
    lost = c[:, 0] - c[:, 1] / r2
    kept = c[:, 2] - c[:, 3] / r2
    share = np.where(lost > 0, lost / np.where(lost + kept > 0, lost + kept, 1.0), 0.0)
    cut.reshape(-1)[flat_p] = share > CUT_SHARE
    world_cap = _world_cap(bins, ck, chosen, stopped, n_min, n_max, target2,
                           kappa, ref.reshape(-1)).reshape(h, w)
    if seams is not None:
        cut &= seams <= world_cap + 1
    if cut.any():
        _world_numpy(cut, world_cap, fa, area, normal, position, extra, ref, n_min, target2,
                     kappa,
                     normal_threshold, plane_tolerance, (irradiance, lum, radius))
    empty = sid == 0
    irradiance[empty], lum[empty], radius[empty] = 0.0, 0.0, 0
    return SurfaceGatherResult(irradiance.astype(np.float32), lum.astype(np.float32),
                               radius.astype(np.int32), cut & ~empty, "NUMPY")


def _uv_bins(fa, area, sid, normal, extra, n_max, normal_threshold):
    """Pass 1's sums: the moment bins of every covered texel over its UV neighbourhood,
    and per bin the cumulative (cut, u cut, kept, u kept) counts of its neighbours (what
    a chart border takes away). Returns (bins, counts, flat index of the texels)."""
    h, w = sid.shape
    bins = _empty_bins((h * w,))
    cut_ck = np.zeros((NMAX + 1, h * w, 4))  # (cut, u cut, kept, u kept) per bin
    ys, xs = np.nonzero(sid > 0)
    flat_p = ys * w + xs
    u_max = n_max * n_max + n_max
    for dy in range(-n_max, n_max + 1):
        for dx in range(-n_max, n_max + 1):
            u = dx * dx + dy * dy
            if u > u_max:
                continue
            qy, qx = ys + dy, xs + dx
            inside = (qy >= 0) & (qy < h) & (qx >= 0) & (qx < w)
            qyc, qxc = np.clip(qy, 0, h - 1), np.clip(qx, 0, w - 1)
            other = ~inside | (sid[qyc, qxc] != sid[ys, xs])
            b = int(_bin_of(u))
            cut_ck[b, flat_p[other], 0] += 1.0
            cut_ck[b, flat_p[other], 1] += u
            acc = ~other & (area[qyc, qxc] > 0) & _agree(normal[ys, xs], normal[qyc, qxc],
                                                         normal_threshold)
            _add(bins, flat_p[acc], np.full(int(acc.sum()), float(u)), fa[qyc, qxc][acc],
                 extra[qyc, qxc][acc], n_max)
            cut_ck[b, flat_p[acc], 2] += 1.0
            cut_ck[b, flat_p[acc], 3] += u
    return bins, np.cumsum(cut_ck, axis=0), flat_p


def _world_cap(bins, ck, chosen, stopped, n_min, n_max, target2, kappa=ICI_KAPPA, ref=0.0):
    """The world pass's largest radius per texel (gather_surface_uv.frag.glsl), from the
    whole-disc noise (variance / kept share) of the radii pass 1's loop reached
    (``stopped``): without Lepski's rule one more than the first radius meeting the
    target (at most the chosen one); with it one more than the first reaching the
    growth's noise (ICI_FINE2 of the target), else the chosen radius."""
    world_cap = chosen.copy()
    found = np.zeros(chosen.shape, dtype=bool)
    c0 = np.cumsum(bins["F0"], axis=0)
    c1 = np.cumsum(bins["F1"], axis=0)
    cm = np.cumsum(bins["MM"], axis=0)
    share = ICI_FINE2 if kappa > 0 else 1.0
    for k in range(n_min, n_max + 1):
        r2 = (k + 0.5) ** 2
        lost_k = ck[k, :, 0] - ck[k, :, 1] / r2
        kept_k = ck[k, :, 2] - ck[k, :, 3] / r2
        level = (c0[k][:, :3] - c1[k][:, :3] / r2) @ _LUMA
        scale = np.maximum(level, ref * (c0[k][:, 3] - c1[k][:, 3] / r2))
        var = cm[k][:, 0] - 2 * cm[k][:, 1] / r2 + cm[k][:, 2] / r2 ** 2
        with np.errstate(invalid="ignore", divide="ignore"):
            whole = var * kept_k / (kept_k + np.maximum(lost_k, 0.0))
        ok = (level > 0) & (kept_k > 0) & (whole <= share * target2 * scale ** 2) & ~found \
            & (k <= stopped)
        world_cap[ok] = min(n_max, k + 1) if kappa > 0 else np.minimum(chosen[ok], k + 1)
        found |= ok
    return world_cap


def _world_numpy(cut, world_cap, fa, area, normal, position, extra, ref, n_min, target2, kappa,
                 normal_threshold, plane_tolerance, out):
    """Pass 2: the cut texels, over the texels within the world distance, found through
    the same spatial hash the GPU pass reads; their results into ``out`` = (irradiance,
    luminance of half A, radius)."""
    irradiance, lum, radius = out
    covered = area > 0
    origin = position[covered].mean(axis=0)
    rel = position - origin
    t_cut = extra[..., 2][cut]
    reach_all = np.sqrt(world_cap[cut] ** 2 + world_cap[cut] + 0.125) * t_cut
    cell_size = float(max(np.median(reach_all) / 2, 1e-30))
    cells, entries, table = build_hash(rel, area, 0.0, cell_size)
    flat_pos = rel.reshape(-1, 3)
    flat_n = normal.reshape(-1, 3)
    flat_fa = fa.reshape(-1, 4)
    flat_ex = extra.reshape(-1, 4)
    for y, x in zip(*np.nonzero(cut)):
        n_cap = int(world_cap[y, x])
        t = extra[y, x, 2]
        u_max = n_cap * n_cap + n_cap + 0.125
        reach = np.sqrt(u_max) * t
        lo = np.floor((rel[y, x] - reach) / cell_size).astype(np.int64)
        hi = np.floor((rel[y, x] + reach) / cell_size).astype(np.int64)
        grid = np.stack(np.meshgrid(*[np.arange(l, h + 1) for l, h in zip(lo, hi)],
                                    indexing="ij"), axis=-1).reshape(-1, 3)
        found = []
        for c, bucket in zip(grid, _hash(grid, table)):
            start, count = cells[bucket]
            e = entries[start:start + count]
            found.append(e[(e[:, 1:] == c).all(axis=1), 0])
        q = np.concatenate(found)
        d = flat_pos[q] - rel[y, x]
        u = np.einsum("ij,ij->i", d, d) / (t * t)
        plane = plane_tolerance * (n_cap + 0.5) * t
        acc = ((u <= u_max) & (np.abs(d @ normal[y, x]) <= plane)
               & (flat_ex[q, 3] == extra[y, x, 3])
               & _agree(normal[y, x][None, :], flat_n[q], normal_threshold))
        one = _empty_bins((1,))
        _add(one, np.zeros(int(acc.sum()), dtype=np.int64), u[acc], flat_fa[q][acc],
             flat_ex[q][acc], n_cap)
        c, ee, la, _ = _choose(one, n_min, np.array([n_cap]), target2, kappa,
                               np.array([ref[y, x]]))
        irradiance[y, x], lum[y, x], radius[y, x] = ee[0], la[0], c[0]


# ----------------------------------------------------------------------------- GPU

def _source(name):
    text = gl_context.shader(name)
    common = gl_context.shader("gather_surface_common.glsl")
    luma = "const vec3 LUMA = vec3({:.6f}, {:.6f}, {:.6f});\n".format(*_LUMA)
    return "#version 330\n" + luma + common + "\n" + text


def _hash(cells, table_size):
    """The shaders' bucket of integer cells (k, 3), in uint32 arithmetic."""
    c = cells.astype(np.int64) & 0xFFFFFFFF
    h = ((c[:, 0] * 73856093) & 0xFFFFFFFF) ^ ((c[:, 1] * 19349663) & 0xFFFFFFFF) ^ \
        ((c[:, 2] * 83492791) & 0xFFFFFFFF)
    return (h & (int(table_size) - 1)).astype(np.int64)  # table sizes are powers of two


def build_hash(position, area, origin, cell_size):
    """The spatial hash of every texel with area: (cells (table, 2) int32 = first entry
    and count per bucket, entries (k, 4) int32 = texel index and cell, table size)."""
    h, w = area.shape
    flat = np.flatnonzero(area.reshape(-1) > 0)
    pos = position.reshape(-1, 3)[flat] - origin
    cell = np.floor(pos / cell_size).astype(np.int64)
    occupied = max(1, len(np.unique(cell, axis=0)) if len(cell) else 1)
    table = 1 << int(np.ceil(np.log2(2 * occupied)))
    bucket = _hash(cell, table)
    order = np.argsort(bucket, kind="stable")
    entries = np.empty((flat.size, 4), dtype=np.int32)
    entries[:, 0] = flat[order]
    entries[:, 1:] = cell[order]
    count = np.bincount(bucket, minlength=table)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    cells = np.stack([start, count], axis=1).astype(np.int32)
    return cells, entries, table


def _as_rows(array, components):
    """A (k, c) array laid out as a 2D texture whose width is a power of two (at most
    _TEXTURE_WIDTH), k >= 1. Returns (rows (h, w, c), log2 w)."""
    k = max(1, array.shape[0])
    shift = min(int(np.ceil(np.log2(k))), int(np.log2(_TEXTURE_WIDTH)))
    width = 1 << shift
    rows = -(-k // width)
    out = np.zeros((rows * width, components), dtype=array.dtype)
    out[:array.shape[0]] = array
    return out.reshape(rows, width, components), shift


def sorted_offsets(n_max):
    """Every lightmap offset (dx, dy) within radius n_max's kernel, sorted by its bin (the
    smallest radius that includes it), and the end of each bin in that list."""
    r = int(n_max)
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    u = (dx * dx + dy * dy).reshape(-1)
    b = _bin_of(u)
    keep = b <= r
    order = np.argsort(b[keep], kind="stable")
    pairs = np.stack([dx.reshape(-1)[keep], dy.reshape(-1)[keep]], axis=1)[order]
    ends = np.searchsorted(b[keep][order], np.arange(NMAX + 1), side="right")
    return pairs.astype(np.int32), ends.astype(np.int32)


class _GLPass:
    """The GL objects of one surface gather on ``ctx`` for (h, w) maps: textures, render
    targets, programs with the gather's uniforms; ``release()`` frees all of them."""

    def __init__(self, ctx, shape, uniforms):
        self.ctx, (self.h, self.w) = ctx, shape
        self.uniforms = uniforms
        self.objects = []

    def texture(self, data, components, dtype, size=None):
        import moderngl

        data = np.ascontiguousarray(data)
        tex = self.ctx.texture(size or (self.w, self.h), components, data.tobytes(),
                               dtype=dtype, alignment=4)
        tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        tex.repeat_x = tex.repeat_y = False
        self.objects.append(tex)
        return tex

    def target(self):
        gl_context.bind_default_framebuffer(self.ctx)
        a = self.ctx.texture((self.w, self.h), 4, dtype="f4")
        b = self.ctx.texture((self.w, self.h), 4, dtype="f4")
        self.objects.extend([a, b])
        fbo = self.ctx.framebuffer(color_attachments=[a, b])
        self.objects.append(fbo)
        return fbo

    def program(self, name):
        prog = self.ctx.program(vertex_shader=gl_context.shader("gather_fullscreen.vert.glsl"),
                                fragment_shader=_source(name))
        self.objects.append(prog)
        vao = self.ctx.vertex_array(prog, [])
        self.objects.append(vao)
        for key, value in self.uniforms:
            if key in prog:
                prog[key].value = value
        return prog, vao

    def read(self, fbo, attachment):
        data = fbo.read(components=4, attachment=attachment, dtype="f4")
        return np.frombuffer(data, dtype=np.float32).reshape(self.h, self.w, 4).copy()

    @staticmethod
    def bind(prog, units):
        for unit, (name, tex) in enumerate(units):
            tex.use(location=unit)
            if name in prog:
                prog[name].value = unit

    def render(self, vao):
        """One full-screen pass into a fresh two-attachment target; returns both."""
        import moderngl

        fbo = self.target()
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        vao.render(moderngl.TRIANGLES, vertices=3)
        return self.read(fbo, 0), self.read(fbo, 1)

    def release(self):
        gl_context.bind_default_framebuffer(self.ctx)
        for obj in reversed(self.objects):
            obj.release()


def _world_pass(gl, base, fa, area, normal, position, extra, out1, cut, plane_tolerance):
    """Pass 2 on the GPU: the texels ``cut`` by a seam gathered again in world space over
    a spatial hash of the texel positions; returns its two outputs."""
    covered = area > 0
    origin = position[covered].mean(axis=0) if covered.any() else np.zeros(3)
    rel = (position - origin).astype(np.float32)
    reach = np.sqrt(out1[..., 2][cut] ** 2 + out1[..., 2][cut]) * extra[..., 2][cut]
    cell_size = float(max(np.median(reach) / CELL_DIV, 1e-30))
    cells, entries, table = build_hash(rel.astype(np.float64), area, 0.0, cell_size)
    cells_2d, table_shift = _as_rows(cells, 2)
    texel = entries[:, 0]
    ent = {
        "ent_cell": (entries[:, 1:4].astype(np.int32), 3, "i4"),
        "ent_fa": (fa.reshape(-1, 4)[texel], 4, "f4"),
        "ent_pos": (np.concatenate([rel.reshape(-1, 3)[texel],
                                    extra.reshape(-1, 4)[texel, 3:4]], axis=1), 4, "f4"),
        "ent_normal": (normal.reshape(-1, 3)[texel], 3, "f4"),
        "ent_extra": (extra.reshape(-1, 4)[texel], 4, "f4"),
    }
    units = base + [("positions", gl.texture(rel, 3, "f4")),
                    ("pass1", gl.texture(out1, 4, "f4")),
                    ("cells", gl.texture(cells_2d, 2, "i4",
                                         (cells_2d.shape[1], cells_2d.shape[0])))]
    entries_shift = 0
    for name, (data, comps, dtype) in ent.items():
        rows, entries_shift = _as_rows(np.ascontiguousarray(data).astype(
            np.int32 if dtype == "i4" else np.float32), comps)
        units.append((name, gl.texture(rows, comps, dtype, (rows.shape[1], rows.shape[0]))))
    prog2, vao2 = gl.program("gather_surface_world.frag.glsl")
    gl.bind(prog2, units)
    for key, value in (("origin", (0.0, 0.0, 0.0)), ("cell_size", cell_size),
                       ("table_mask", int(table) - 1), ("table_shift", table_shift),
                       ("entries_shift", entries_shift),
                       ("plane_tolerance", float(plane_tolerance))):
        prog2[key].value = value
    return gl.render(vao2)


def _run_gpu(ctx, flux, area, sid, normal, position, extra, ref, n_min, n_max, target2,
             normal_threshold, plane_tolerance, seams, kappa=ICI_KAPPA):
    import moderngl

    gl = _GLPass(ctx, sid.shape, (("n_min", int(n_min)), ("n_max", int(n_max)),
                                  ("target2", float(target2)), ("ici_kappa", float(kappa)),
                                  ("normal_threshold", float(normal_threshold)),
                                  ("strict_normals", float(normal_threshold) >= 1.0)))
    fa = np.concatenate([flux, area[..., None]], axis=-1).astype(np.float32)
    try:
        t_fa = gl.texture(fa, 4, "f4")
        t_id = gl.texture(sid.astype(np.int32), 1, "i4")
        t_n = gl.texture(normal.astype(np.float32), 3, "f4")
        t_ex = gl.texture(extra.astype(np.float32), 4, "f4")
        t_ref = gl.texture(ref.astype(np.float32), 1, "f4")
        base = [("flux_area", t_fa), ("surface_id", t_id), ("normals", t_n), ("extra", t_ex),
                ("ref_level", t_ref)]
        ctx.disable(moderngl.BLEND | moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        pairs, ends = sorted_offsets(n_max)
        t_off = gl.texture(pairs.reshape(1, -1, 2), 2, "i4", (pairs.shape[0], 1))
        prog, vao = gl.program("gather_surface_uv.frag.glsl")
        gl.bind(prog, base + [("offsets", t_off)])
        prog["bin_end"].value = tuple(int(v) for v in ends)
        out0, out1 = gl.render(vao)
        cut = (out1[..., 1] > 0.5) & (sid > 0)
        if seams is not None:
            cut &= seams <= out1[..., 2] + 1
            out1[..., 1] = cut
        if cut.any():
            w0, w1 = _world_pass(gl, base, fa, area, normal, position, extra, out1, cut,
                                 plane_tolerance)
            out0[cut], out1[cut] = w0[cut], w1[cut]
    finally:
        gl.release()
    return out0, out1, cut


def gather_surface(flux, area, surface_id, normal, position, coverage, flux_sq=None,
                   flux_a=None, valid=None, n_min=1, n_max=NMAX, target_noise=0.03,
                   normal_threshold=0.9, plane_tolerance=PLANE_TOLERANCE, seams=None,
                   objects=None, kappa=ICI_KAPPA, dark_share=DARK_SHARE):
    """The surface gather of one atlas image on the GPU. Returns a SurfaceGatherResult,
    or None where no GL context can be made (the caller falls back and says so).

    flux (H, W, 3) W; area (H, W) m^2; surface_id (H, W) owner ids (0 = empty); normal,
    position (H, W, 3) world; coverage (H, W); flux_sq (H, W) sum of squared photon
    luminance; flux_a (H, W, 3) half A's flux (noise estimate) or None; valid (H, W) bool
    or None; objects (H, W) int: the world pass gathers within one object only (None:
    one object). n_min = n_max = N gives the fixed kernel N (still crossing seams). seams:
    ``seam_distance`` of the image, or None (every cut texel takes the world pass)."""
    _check(n_min, n_max, target_noise, normal_threshold)
    ctx = gl_context.get_context()
    if ctx is None:
        return None
    if int(n_max) == 0:
        return ungathered(flux, area, surface_id, coverage, flux_a, valid)
    flux, area, sid, normal, position, extra, ref = prepare(
        flux, area, surface_id, normal, position, coverage, flux_sq, flux_a, valid, objects,
        dark_share)
    with ctx:
        out0, out1, cut = _run_gpu(ctx, flux, area, sid, normal, position, extra, ref, n_min,
                                   n_max, float(target_noise) ** 2, normal_threshold,
                                   plane_tolerance, seams, kappa)
    empty = sid == 0
    out0[empty] = 0.0
    return SurfaceGatherResult(
        irradiance=np.ascontiguousarray(out0[..., :3]), lum_a=out1[..., 0].copy(),
        radius=np.rint(out0[..., 3]).astype(np.int32), world=cut, method_used="GPU")


def ungathered(flux, area, surface_id, coverage, flux_a=None, valid=None):
    """The surface gather at radius 0 (n_max = 0: the denoiser's input): each texel's own
    flux / area, in float32 as the shader computes it (its only neighbour is itself, with
    weight 1, and nothing is cut), without the GL passes and ``prepare``'s per-texel
    moments, reference level and texel size, which only a wider radius reads. Bit for
    bit the GPU pass's output (tests/test_surface_gather.py); at 1352^2 it took 2.3 s
    through the passes."""
    sid = np.asarray(surface_id)
    area = np.asarray(area, dtype=np.float64)
    keep = (sid > 0) & (np.asarray(coverage) > 0) & (area > 0)
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool)
    a32 = np.where(keep, area, 0.0).astype(np.float32)
    safe = np.where(keep, a32, np.float32(1.0))
    e = np.where(keep[..., None], np.asarray(flux, dtype=np.float32), np.float32(0.0))
    e /= safe[..., None]
    lum_a = np.zeros(sid.shape, np.float32)
    if flux_a is not None:
        la = (np.asarray(flux_a, dtype=np.float64) @ _LUMA).astype(np.float32)
        lum_a = np.where(keep, la, np.float32(0.0)) / safe
    return SurfaceGatherResult(irradiance=e, lum_a=lum_a,
                               radius=np.zeros(sid.shape, np.int32),
                               world=np.zeros(sid.shape, bool), method_used="GPU")


class Gatherer:
    """``gather_surface`` kept ready for repeated gathers of new photon maps on the same
    texel maps (the live preview's refreshes): the texel maps that do not change (ids,
    normals, offsets), the program and the render target stay on the GPU, and each
    ``gather`` uploads only the photon map (flux, area and its moments, reference level).
    The same arithmetic as ``gather_surface`` (tests: identical output). ``release()``
    frees the GL objects; without a GL context ``gather`` runs the numpy reference."""

    def __init__(self, area, surface_id, normal, position, coverage, valid=None, n_min=1,
                 n_max=NMAX, normal_threshold=0.9, plane_tolerance=PLANE_TOLERANCE,
                 seams=None, objects=None, kappa=ICI_KAPPA, dark_share=DARK_SHARE):
        _check(n_min, n_max, 1.0, normal_threshold)
        self.maps = (area, surface_id, normal, position, coverage)
        self.options = dict(valid=valid, n_min=int(n_min), n_max=int(n_max),
                            normal_threshold=float(normal_threshold),
                            plane_tolerance=float(plane_tolerance), seams=seams,
                            objects=objects, kappa=float(kappa), dark_share=float(dark_share))
        zero = np.zeros(np.shape(surface_id) + (3,))
        _, self.area, self.sid, self.normal, self.position, self.extra, _ = prepare(
            zero, area, surface_id, normal, position, coverage, None, None, valid, objects,
            dark_share)
        self.keep = self.area > 0  # prepare zeroes the area of every texel not gathered
        self.ctx = gl_context.get_context()
        self.gl = None
        if self.ctx is not None:
            with self.ctx:
                self._build()

    def _build(self):
        o = self.options
        gl = _GLPass(self.ctx, self.sid.shape, (
            ("n_min", o["n_min"]), ("n_max", o["n_max"]), ("target2", 1.0),
            ("ici_kappa", o["kappa"]), ("normal_threshold", o["normal_threshold"]),
            ("strict_normals", o["normal_threshold"] >= 1.0)))
        self.gl = gl
        h, w = self.sid.shape
        self.t_fa = gl.texture(np.zeros((h, w, 4), np.float32), 4, "f4")
        self.t_ex = gl.texture(np.zeros((h, w, 4), np.float32), 4, "f4")
        self.t_ref = gl.texture(np.zeros((h, w), np.float32), 1, "f4")
        self.base = [("flux_area", self.t_fa),
                     ("surface_id", gl.texture(self.sid.astype(np.int32), 1, "i4")),
                     ("normals", gl.texture(self.normal.astype(np.float32), 3, "f4")),
                     ("extra", self.t_ex), ("ref_level", self.t_ref)]
        pairs, ends = sorted_offsets(o["n_max"])
        t_off = gl.texture(pairs.reshape(1, -1, 2), 2, "i4", (pairs.shape[0], 1))
        self.prog, self.vao = gl.program("gather_surface_uv.frag.glsl")
        self.prog["bin_end"].value = tuple(int(v) for v in ends)
        self.units = self.base + [("offsets", t_off)]
        self.fbo = gl.target()
        self.out = [np.empty((h, w, 4), np.float32) for _ in range(2)]

    def gather(self, flux, flux_sq=None, flux_a=None, target_noise=0.03):
        """One gather of this photon map (``gather_surface``'s arguments of the same
        name): a SurfaceGatherResult, or None where the GL objects failed."""
        o = self.options
        if self.gl is None:
            return gather_surface_numpy(flux, *self.maps, flux_sq=flux_sq, flux_a=flux_a,
                                        target_noise=target_noise, **o)
        _check(o["n_min"], o["n_max"], target_noise, o["normal_threshold"])
        keep = self.keep
        flux = np.where(keep[..., None], np.asarray(flux, np.float64), 0.0)
        extra = self.extra.copy()
        extra[..., 0] = np.where(keep, 0.0 if flux_sq is None else np.asarray(flux_sq), 0.0)
        if flux_a is not None:
            extra[..., 1] = np.where(keep, np.asarray(flux_a, np.float64) @ _LUMA, 0.0)
        ref = reference_level(flux, self.area, extra[..., 3], o["dark_share"])
        return self._run(flux, extra, ref, float(target_noise) ** 2)

    def _run(self, flux, extra, ref, target2):
        import moderngl

        o, gl, ctx = self.options, self.gl, self.ctx
        fa = np.concatenate([flux, self.area[..., None]], axis=-1).astype(np.float32)
        with ctx:
            self.t_fa.write(np.ascontiguousarray(fa).tobytes())
            self.t_ex.write(np.ascontiguousarray(extra, dtype=np.float32).tobytes())
            self.t_ref.write(np.ascontiguousarray(ref, dtype=np.float32).tobytes())
            ctx.disable(moderngl.BLEND | moderngl.DEPTH_TEST | moderngl.CULL_FACE)
            self.prog["target2"].value = target2
            gl.bind(self.prog, self.units)
            self.fbo.use()
            self.fbo.clear(0.0, 0.0, 0.0, 0.0)
            self.vao.render(moderngl.TRIANGLES, vertices=3)
            for k, out in enumerate(self.out):
                self.fbo.read_into(out, components=4, attachment=k, dtype="f4")
            gl_context.bind_default_framebuffer(ctx)
            out0, out1 = self.out[0].copy(), self.out[1].copy()
            sid = self.sid
            cut = (out1[..., 1] > 0.5) & (sid > 0)
            if o["seams"] is not None:
                cut &= o["seams"] <= out1[..., 2] + 1
                out1[..., 1] = cut
            if cut.any():
                # The world pass's inputs depend on pass 1's radii: built for this gather.
                world = _GLPass(ctx, sid.shape, gl.uniforms[:2] + (("target2", target2),)
                                + gl.uniforms[3:])
                try:
                    w0, w1 = _world_pass(world, self.base, fa, self.area, self.normal,
                                         self.position, extra, out1, cut,
                                         o["plane_tolerance"])
                finally:
                    world.release()
                out0[cut], out1[cut] = w0[cut], w1[cut]
        out0[sid == 0] = 0.0
        return SurfaceGatherResult(
            irradiance=np.ascontiguousarray(out0[..., :3]), lum_a=out1[..., 0].copy(),
            radius=np.rint(out0[..., 3]).astype(np.int32), world=cut, method_used="GPU")

    def release(self):
        if self.gl is not None:
            with self.ctx:
                self.gl.release()
            self.gl = None
