"""Invalid texels: lightmap texels whose surface point lies inside or under other geometry
(the floor under a box standing on it, a wall pushed into another, a face inside a
closed mesh). Photons never reach them, so in the gather they only add area and darken
their lit neighbours; the bake leaves them out of the area sums (and fills them).

The test (the back-face test of production bakers, made two-sided-aware): from each
texel's surface point, pushed off the surface by ``EPS_RELATIVE * scene_radius`` along
its normal as the tracer does, cast

- ``rays`` cosine-weighted directions around the normal, in rings of equal
  cosine-weighted solid angle with equally spaced azimuths, and
- ``ring_rays`` grazing directions, equally spaced azimuths at ``RING_ANGLE_DEG`` from
  the normal,

the whole pattern turned about the normal by a per-texel random angle (seeded). A ray
"sees a back face" when its first hit is a triangle whose geometric normal points along
the ray (n . d > 0) and does not emit (a mesh light emits from both sides, so its back
lights the texel: the ceiling above a lamp quad hung 1 cm under it, as in the McGuire
Cornell box, is lit, not covered). The texel is invalid when at least ``backface_fraction`` of the
cosine rays AND at least that fraction of the grazing rays see back faces: the texel is
covered (most of what it sees is the inside of something) and closed around its sides.

Why both: a point inside a closed mesh sees back faces in every direction (fraction 1
in both sets). A floor under a single-sided table top sees the top's back face in most
cosine directions (0.77 at the centre under a 2 x 2 m top 0.5 m up), but photons reach
it, because reflection is two-sided and light comes in sideways: its grazing rays escape
under the edge (for a top less than 2 tan(85 deg) ~ 23 times wider than its height), so
it stays valid. Why 0.75: a texel on the back side of one single-sided plane that its
surface meets (the ground behind a single-sided wall, lit by a sun; equally, the part of
a mesh below a floor that is a single plane) sees back faces in half of each ring (the
azimuths are equally spaced; a little less where the plane ends), at most 0.5 in both
sets. Such points cannot be told apart without knowing the lights, and the first kind
is visible and lit, so they must stay valid: the threshold sits well above 0.5 (12 of
16 and 6 of 8 rays), and below 1 so that an enclosure into which a foreign surface
intrudes for up to a quarter of the view (a wall through the box) is still found.

Coincident faces of opposite orientation (a box's bottom on a floor plane, a wall's
bottom face on the floor, a plane doubled with flipped normals to make it two-sided) are
a tie the BVH breaks its own way, so a ray whose hit has such a twin within
``TIE_EPS * eps`` (``find_nearest_range``) counts neither way; the fractions are taken
over the rays that count. Without this a room of doubled planes shows back faces on some
of its walls, and a slab's inside looks open towards the floor it stands on.

Texel positions are the area-weighted means of the covered part of the texel, which lie
off the surface where a texel straddles a fold (inside a convex mesh by ~ texel^2 / 8R
for a sphere of radius R); a ray from there would see the mesh from inside. Each point
is first moved to the nearest surface point within one texel side (``find_nearest``).

Cost: one ray per ray of the pattern, cast through ``raycast.caster(scene)`` (Embree in
batches, or one Python BVHTree ``ray_cast`` per ray), plus one BVHTree ``find_nearest``
per tested texel (the snap) and per tie check. ``block`` x ``block`` blocks that hold one
surface id and are fully covered are tested at one texel; every texel is tested in the
other blocks and in the blocks whose result differs from a neighbouring texel of the
same surface (repeated until nothing changes). Features narrower than about a block
that hit no tested texel can be missed; ``block=1`` tests every texel.

No bpy: the BVHTree comes in through the TraceScene (and the tracer setting with it).
"""
import gc
import math
import time

import numpy as np

from .lights import _orthonormal_basis
from . import raycast
from .photon_tracing import EPS_RELATIVE

RAYS = 16
RING_RAYS = 8
RING_ANGLE_DEG = 85.0
BACKFACE_FRACTION = 0.75
BLOCK = 4
FULL_COVERAGE = 0.999  # coverage is k / S^2 of the supersamples: 1.0 exactly when full
CAST_CHUNK = 1 << 16   # rays per cast call (memory of the BVHTree caster's per-ray lists)
TIE_EPS = 4.0          # coincident faces: within 4 eps of the hit point (float32 BVH: ~1e-7 R)
TIE_COS = 0.999        # ... and opposite normals (within 2.6 degrees)
_SEED_KEY = 3 << 20    # spawn key of the per-texel rotations (direct: 1 << 20, noise: 2 << 20)


def ray_pattern(rays=RAYS, ring_rays=RING_RAYS):
    """Local directions (rays + ring_rays, 3), z = the normal: ``rays`` cosine-weighted
    (R rings at the centres of equal cosine-weighted strata, K equally spaced azimuths
    each, staggered by 1/R of a step from ring to ring; R x K = rays, R the largest
    divisor <= sqrt(rays)), then ``ring_rays`` at RING_ANGLE_DEG from z."""
    rays, ring_rays = int(rays), int(ring_rays)
    r = max(1, int(math.isqrt(rays)))
    while rays % r:
        r -= 1
    k = rays // r
    out = []
    for i in range(r):
        u1 = (i + 0.5) / r
        s, c = math.sqrt(u1), math.sqrt(1.0 - u1)
        for j in range(k):
            phi = 2 * math.pi * (j + i / r) / k
            out.append((s * math.cos(phi), s * math.sin(phi), c))
    theta = math.radians(RING_ANGLE_DEG)
    for j in range(ring_rays):
        phi = 2 * math.pi * j / ring_rays
        out.append((math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)))
    return np.array(out, dtype=np.float64).reshape(-1, 3)


def _nearest_all(bvh, points, max_dist):
    """bvh.find_nearest per point within max_dist: (locations (m, 3), found (m,) bool).
    The cyclic GC is paused as in photon_tracing._cast_all."""
    fn = bvh.find_nearest
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        locs = [fn(p, d)[0] for p, d in zip(points.tolist(), max_dist.tolist())]
    finally:
        if was_enabled:
            gc.enable()
    found = np.fromiter((x is not None for x in locs), dtype=bool, count=len(locs))
    out = np.array(points, dtype=np.float64, copy=True)
    if found.any():
        out[found] = np.array([tuple(x) for x in locs if x is not None], dtype=np.float64)
    return out, found


class _Tester:
    """Back-face counts for texels given by flat index; counts per texel depend only on
    the texel and the seed, never on which other texels are tested with it."""

    def __init__(self, scene, maps, rays, ring_rays, seed, snap):
        self.bvh = scene.bvh
        self.cast = raycast.caster(scene).cast
        self.tri_normals = np.asarray(scene.tri_normals, dtype=np.float64)
        emitting = getattr(scene, "tri_emitting", None)
        self.emitting = np.zeros(len(self.tri_normals), bool) if emitting is None \
            else np.asarray(emitting, dtype=bool)
        self.eps = EPS_RELATIVE * float(scene.scene_radius)
        h, w = np.asarray(maps.surface_id).shape
        self.position = np.asarray(maps.position, dtype=np.float64).reshape(h * w, 3)
        self.normal = np.asarray(maps.normal, dtype=np.float64).reshape(h * w, 3)
        area = np.asarray(maps.area, dtype=np.float64).reshape(h * w)
        cov = np.asarray(maps.coverage, dtype=np.float64).reshape(h * w)
        with np.errstate(divide="ignore", invalid="ignore"):
            self.side = np.sqrt(np.where(cov > 0, area / cov, 0.0))
        self.pattern = ray_pattern(rays, ring_rays)
        self.n_cos = int(rays)
        self.n_ring = int(ring_rays)
        rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(_SEED_KEY,)))
        self.alpha = rng.random(h * w) * (2 * math.pi)
        self.snap = snap
        self.may_tie = _opposite_in_plane(scene, TIE_EPS * self.eps)
        self.stats = {"texels_tested": 0, "rays": 0, "nearest": 0, "tie_checks": 0,
                      "query_seconds": 0.0}

    def counts(self, idx):
        """Per texel: (back-face rays, rays that count) among the cosine rays, then the
        same among the grazing rays."""
        idx = np.asarray(idx, dtype=np.int64)
        m = self.pattern.shape[0]
        back = np.zeros((idx.size, m), dtype=bool)
        counted = np.zeros((idx.size, m), dtype=bool)
        per = max(1, CAST_CHUNK // m)
        t0 = time.perf_counter()
        for lo in range(0, idx.size, per):
            sel = idx[lo:lo + per]
            p = self.position[sel]
            n = self.normal[sel]
            n = n / np.linalg.norm(n, axis=1, keepdims=True)
            if self.snap:
                p, _ = _nearest_all(self.bvh, p, np.maximum(self.side[sel], self.eps))
                self.stats["nearest"] += sel.size
            origins = p + n * self.eps
            ca, sa = np.cos(self.alpha[sel]), np.sin(self.alpha[sel])
            lx = ca[:, None] * self.pattern[None, :, 0] - sa[:, None] * self.pattern[None, :, 1]
            ly = sa[:, None] * self.pattern[None, :, 0] + ca[:, None] * self.pattern[None, :, 1]
            t, s = _orthonormal_basis(n)
            d = (lx[..., None] * t[:, None, :] + ly[..., None] * s[:, None, :]
                 + self.pattern[None, :, 2:3] * n[:, None, :]).reshape(-1, 3)
            o = np.repeat(origins, m, axis=0)
            tri, dist = self.cast(o, d)
            self.stats["rays"] += d.shape[0]
            hit = tri >= 0
            cos = np.zeros(tri.size)
            cos[hit] = np.einsum("ij,ij->i", self.tri_normals[tri[hit]], d[hit])
            b = hit & (cos > 0)
            # The back of a mesh light emits too (both sides, as in Cycles): a ceiling
            # above a lamp quad hung just under it is lit, not inside anything.
            b[hit] &= ~self.emitting[tri[hit]]
            # Coincident faces of opposite orientation (a box's bottom on the floor, a
            # plane doubled with flipped normals): the BVH returns either, by index.
            # Such rays count neither way. Looked for only in texels with a back-face
            # hit (without one the answer is 'valid' whatever the ties), and only on
            # triangles that have an opposite one in their plane at all.
            check = hit & np.repeat(b.reshape(sel.size, m).any(axis=1), m)
            check[hit] &= self.may_tie[tri[hit]]
            tie = np.zeros(tri.size, dtype=bool)
            if check.any():
                k = np.flatnonzero(check)
                tie[k] = self._ties(o[k] + d[k] * dist[k, None], tri[k])
            back[lo:lo + sel.size] = (b & ~tie).reshape(sel.size, m)
            counted[lo:lo + sel.size] = (~tie).reshape(sel.size, m)
        self.stats["query_seconds"] += time.perf_counter() - t0
        self.stats["texels_tested"] += idx.size
        c = self.n_cos
        return (back[:, :c].sum(axis=1), counted[:, :c].sum(axis=1),
                back[:, c:].sum(axis=1), counted[:, c:].sum(axis=1))

    def _ties(self, points, tri):
        """Per hit point: is there a face within TIE_EPS * eps of it whose normal is
        opposite to the hit triangle's (n_j . n_i <= -TIE_COS)?"""
        fr = self.bvh.find_nearest_range
        delta = TIE_EPS * self.eps
        was_enabled = gc.isenabled()
        gc.disable()
        try:
            found = [[h[2] for h in fr(p, delta)] for p in points.tolist()]
        finally:
            if was_enabled:
                gc.enable()
        self.stats["tie_checks"] += len(found)
        sizes = np.fromiter((len(f) for f in found), dtype=np.int64, count=len(found))
        if not sizes.sum():
            return np.zeros(tri.size, dtype=bool)
        near = np.fromiter((j for f in found for j in f), dtype=np.int64, count=int(sizes.sum()))
        owner = np.repeat(np.arange(tri.size), sizes)
        opposite = np.einsum("ij,ij->i", self.tri_normals[near], self.tri_normals[tri[owner]]) <= -TIE_COS
        return np.bincount(owner[opposite], minlength=tri.size) > 0


def _opposite_in_plane(scene, delta):
    """(T,) bool: triangles for which some triangle of the opposite orientation lies in
    the same plane (normals equal to 1e-3 per component, offsets within delta): the only
    ones whose hits can be ties. Planes are binned twice, the offset grids shifted by
    half a bin (2 delta), so two offsets within delta share a bin in one of them."""
    n = np.asarray(scene.tri_normals, dtype=np.float64)
    t = n.shape[0]
    out = np.zeros(t, dtype=bool)
    if t < 2:
        return out
    v0 = np.asarray(scene.tri_positions, dtype=np.float64)[:, 0]
    big = np.argmax(np.abs(n), axis=1)
    sign = np.where(n[np.arange(t), big] >= 0, 1, -1)
    nc = n * sign[:, None]  # one orientation per plane
    d = np.einsum("ij,ij->i", nc, v0)
    nq = np.round(nc * 1e3).astype(np.int64)
    for shift in (0.0, 0.5):
        dq = np.floor(d / (4 * delta) + shift).astype(np.int64)
        keys = np.concatenate([nq, dq[:, None]], axis=1)
        _, group = np.unique(keys, axis=0, return_inverse=True)
        group = group.reshape(-1)
        pos = np.bincount(group, weights=(sign > 0), minlength=group.max() + 1)
        neg = np.bincount(group, weights=(sign < 0), minlength=group.max() + 1)
        out |= (pos[group] > 0) & (neg[group] > 0)
    return out


def _enclosed(counts, f, ring):
    """The rule on (back, counted) per ray set: in each set some rays count (a ray whose
    hit is a coincident pair counts neither way) and at least f of those that count hit
    back faces. ring=False: the cosine set alone decides."""
    back_c, n_c, back_r, n_r = counts
    out = (n_c > 0) & (back_c >= np.ceil(f * n_c - 1e-9))
    if ring:
        out &= (n_r > 0) & (back_r >= np.ceil(f * n_r - 1e-9))
    return out


def _eligible(maps):
    sid = np.asarray(maps.surface_id)
    area = np.asarray(maps.area, dtype=np.float64)
    cov = np.asarray(maps.coverage, dtype=np.float64)
    pos = np.asarray(maps.position, dtype=np.float64)
    nrm = np.asarray(maps.normal, dtype=np.float64)
    nlen = np.linalg.norm(nrm, axis=-1)
    with np.errstate(invalid="ignore"):
        return ((sid != 0) & (area > 0) & (cov > 0) & np.isfinite(area)
                & np.isfinite(pos).all(axis=-1) & np.isfinite(nlen) & (nlen > 0.5))


def _check(rays, ring_rays, backface_fraction, block):
    if int(rays) < 1:
        raise ValueError(f"rays must be >= 1, not {rays}")
    if int(ring_rays) < 0:
        raise ValueError(f"ring_rays must be >= 0, not {ring_rays}")
    if not (0.0 < float(backface_fraction) <= 1.0):
        raise ValueError(f"backface_fraction {backface_fraction} is not in (0, 1]")
    if int(block) < 1:
        raise ValueError(f"block must be >= 1, not {block}")


def backface_fractions(scene, maps, rays=RAYS, seed=0, ring_rays=RING_RAYS, snap=True):
    """Diagnostic, every texel tested: (cosine-ray back-face fraction (H, W), grazing-ray
    back-face fraction (H, W)), NaN where the texel is not tested (empty, zero area or
    coverage, no normal) and in the second where ring_rays = 0."""
    _check(rays, ring_rays, 0.5, 1)
    ok = _eligible(maps)
    tester = _Tester(scene, maps, rays, ring_rays, seed, snap)
    idx = np.flatnonzero(ok.ravel())
    back_c, n_c, back_r, n_r = tester.counts(idx)
    fc = np.full(ok.size, np.nan)
    fr = np.full(ok.size, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        fc[idx] = np.where(n_c > 0, back_c / np.maximum(n_c, 1), np.nan)
        fr[idx] = np.where(n_r > 0, back_r / np.maximum(n_r, 1), np.nan)
    return fc.reshape(ok.shape), fr.reshape(ok.shape)


def invalid_texels(scene, maps, rays=RAYS, seed=0, backface_fraction=BACKFACE_FRACTION, *,
                   ring_rays=RING_RAYS, block=BLOCK, snap=True, stats=None):
    """(H, W) bool: True for covered texels (surface_id != 0, area > 0, coverage > 0)
    whose surface point lies inside or under other geometry.

    scene: photon_tracing.TraceScene (uses bvh, tracer, tri_normals, scene_radius); maps:
    texel_maps.TexelMaps of one lightmap image. rays: cosine-weighted rays per tested
    texel; ring_rays: grazing rays (0 = cosine rays only, as Unity's test; then a floor
    under a wide single-sided top is marked). A texel is invalid when >= backface_fraction
    of its cosine rays and >= backface_fraction of its grazing rays hit back faces. seed:
    the per-texel rotation of the ray pattern (same seed, same result). block: side of
    the coarse blocks (1 = test every texel). snap: move texel positions to the nearest
    surface point first. stats: a dict to fill with texels_tested, rays (rays cast),
    nearest (find_nearest calls), tie_checks (find_nearest_range calls), query_seconds
    (time in those), blocks, blocks_refined, rounds (of refinement), seconds (all)."""
    _check(rays, ring_rays, backface_fraction, block)
    start = time.perf_counter()
    f = float(backface_fraction)
    sid = np.asarray(maps.surface_id)
    h, w = sid.shape
    ok = _eligible(maps)
    tester = _Tester(scene, maps, rays, ring_rays, seed, snap)
    value = np.full(h * w, -1, dtype=np.int8)  # -1 untested/ineligible, 0 valid, 1 invalid

    def test(idx):
        if idx.size:
            value[idx] = _enclosed(tester.counts(idx), f, int(ring_rays) > 0).astype(np.int8)

    b = int(block)
    info = {"blocks": 0, "blocks_refined": 0, "rounds": 0}
    if b == 1:
        test(np.flatnonzero(ok.ravel()))
    else:
        _coarse_fine(test, value, ok, sid, np.asarray(maps.coverage), b, info)
    result = value.reshape(h, w) == 1
    if stats is not None:
        stats.update(tester.stats)
        stats.update(info)
        stats["seconds"] = time.perf_counter() - start
    return result


def _coarse_fine(test, value, ok, sid, coverage, b, info):
    h, w = sid.shape
    hb, wb = -(-h // b), -(-w // b)
    sidp = np.zeros((hb * b, wb * b), dtype=np.int64)
    sidp[:h, :w] = sid
    full = np.zeros((hb * b, wb * b), dtype=bool)
    full[:h, :w] = ok & (coverage >= FULL_COVERAGE)
    blocks = sidp.reshape(hb, b, wb, b)
    first = blocks[:, 0, :, 0]
    uniform = ((blocks == first[:, None, :, None]).all(axis=(1, 3)) & (first != 0)
               & full.reshape(hb, b, wb, b).all(axis=(1, 3)))
    info["blocks"] = int(hb * wb)
    uni_tex = np.repeat(np.repeat(uniform, b, axis=0), b, axis=1)[:h, :w]
    # Every texel of the other blocks, one texel (near the centre) of each uniform block.
    by, bx = np.nonzero(uniform)
    reps = (by * b + b // 2) * w + (bx * b + b // 2)
    test(np.concatenate([np.flatnonzero((ok & ~uni_tex).ravel()), reps]))
    v = value.reshape(h, w)  # a view: tests write through it
    per_block = np.full((hb, wb), -1, dtype=np.int8)
    per_block[uniform] = value[reps]
    v[uni_tex] = np.repeat(np.repeat(per_block, b, axis=0), b, axis=1)[:h, :w][uni_tex]
    refined = np.zeros_like(uniform)
    while True:
        differ = np.zeros((hb * b, wb * b), dtype=bool)
        differ[:h, :w] = _disagrees(v, sid)
        todo = uniform & ~refined & differ.reshape(hb, b, wb, b).any(axis=(1, 3))
        if not todo.any():
            break
        info["rounds"] += 1
        info["blocks_refined"] += int(todo.sum())
        refined |= todo
        mask = np.repeat(np.repeat(todo, b, axis=0), b, axis=1)[:h, :w].ravel()
        mask[reps] = False  # already tested
        test(np.flatnonzero(mask))


def _disagrees(v, sid):
    """Texels (tested or broadcast) with an 8-neighbour of the same surface id whose
    value differs."""
    h, w = v.shape
    vp = np.full((h + 2, w + 2), -1, dtype=np.int8)
    vp[1:-1, 1:-1] = v
    sp = np.zeros((h + 2, w + 2), dtype=sid.dtype)
    sp[1:-1, 1:-1] = sid
    out = np.zeros((h, w), dtype=bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            vn = vp[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx]
            sn = sp[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx]
            out |= (sn == sid) & (vn >= 0) & (v >= 0) & (vn != v)
    return out
