"""Transparent surfaces (alpha cutouts: leaves, fences, a Principled Alpha below 1, a
Transparent BSDF mixed in): rays pass straight through them, untinted, where they are
transparent, as Cycles' light passes through alpha.

A ``Cutout`` holds each triangle's opacity (a constant, times an alpha texture sampled
at the hit); a ``CutoutCaster`` wraps a ray caster (raycast.py) so that every query of
the bake (photons, shadow rays of the direct term, the invalid-texel test, the World's
pilot rays) sees through them: at a hit of opacity a, the ray stops with probability a
and otherwise goes on from just past the surface. The draw is a hash of the hit
position and the layer, so it is deterministic per hit and needs no generator; a
cutout of opacity 0 or 1 (an alpha mask) draws nothing that matters.

Never imports bpy."""
from dataclasses import dataclass, field

import numpy as np

MAX_LAYERS = 64         # transparent surfaces one ray passes, at most (then it stops)
STEP_RELATIVE = 1e-5    # past a transparent hit by this share of the scene radius


@dataclass
class Cutout:
    """opacity (T,) float32 per triangle (1 opaque); texture_index (T,) int32 into
    textures ((h, w) float32 alpha, row 0 at v = 0, sampled nearest with wrap) or -1;
    uv (T, 3, 2) float32 corner UVs for the texture."""
    opacity: np.ndarray
    texture_index: np.ndarray
    textures: list = field(default_factory=list)
    uv: np.ndarray = None

    def __post_init__(self):
        self.partial = (np.asarray(self.opacity) < 1.0) | (np.asarray(self.texture_index) >= 0)

    def opacity_at(self, tri_positions, tri, p):
        """(k,) opacity at the hits p (k, 3) on triangles tri (k,)."""
        op = np.asarray(self.opacity, np.float64).take(tri)
        tex = np.asarray(self.texture_index).take(tri)
        for ti in np.unique(tex[tex >= 0]):
            sel = np.flatnonzero(tex == ti)
            bary = barycentric(tri_positions, tri[sel], p[sel])
            uv = np.einsum("ij,ijk->ik", bary, np.asarray(self.uv, np.float64)[tri[sel]])
            uv = uv - np.floor(uv)
            image = self.textures[int(ti)]
            h, w = image.shape[:2]
            x = np.minimum((uv[:, 0] * w).astype(np.int64), w - 1)
            y = np.minimum((uv[:, 1] * h).astype(np.int64), h - 1)
            op[sel] *= image[y, x]
        return op


def barycentric(tri_positions, tri, p):
    """(k, 3) barycentric weights of points p (k, 3) on triangles tri of tri_positions."""
    c = np.asarray(tri_positions, np.float64)[tri]
    v0, v1, v2 = c[:, 1] - c[:, 0], c[:, 2] - c[:, 0], p - c[:, 0]
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 0, den, 1.0)
    b1 = (d11 * d20 - d01 * d21) / den
    b2 = (d00 * d21 - d01 * d20) / den
    return np.stack([1.0 - b1 - b2, b1, b2], axis=1)


_M1, _M2, _M3 = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xC2B2AE3D27D4EB4F), \
    np.uint64(0x165667B19E3779F9)


def uniform(p, layer):
    """(k,) uniform [0, 1) numbers from the hit positions' bits and the layer
    (splitmix64's finaliser over a mix of the three coordinates)."""
    bits = np.ascontiguousarray(p, np.float64).view(np.uint64).reshape(-1, 3)
    with np.errstate(over="ignore"):
        h = bits[:, 0] * _M1 ^ bits[:, 1] * _M2 ^ bits[:, 2] * _M3
        h ^= np.uint64(layer + 1) * np.uint64(0x27D4EB2F165667C5)
        h ^= h >> np.uint64(30)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(27)
        h *= np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(31)
    return (h >> np.uint64(11)).astype(np.float64) / float(2 ** 53)


class CutoutCaster:
    """A caster (raycast.py's interface) that sees through a Cutout's transparent
    parts; ``base`` casts the rays."""

    def __init__(self, base, scene):
        self.base = base
        self.cutout = scene.cutout
        self.positions = scene.tri_positions
        self.step = STEP_RELATIVE * max(float(scene.scene_radius), 1e-30)

    def cast(self, origins, directions):
        origins = np.asarray(origins, np.float64)
        directions = np.asarray(directions, np.float64)
        tri, dist = self.base.cast(origins, directions)
        tri, dist = np.array(tri, np.int64), np.array(dist, np.float64)
        travelled = np.zeros(len(tri))
        start = origins.copy()
        todo = np.flatnonzero(tri >= 0)
        for layer in range(MAX_LAYERS):
            if not todo.size:
                break
            todo = todo[self.cutout.partial.take(tri.take(todo))]
            if not todo.size:
                break
            d = directions[todo]
            p = start[todo] + d * dist[todo, None]
            op = self.cutout.opacity_at(self.positions, tri.take(todo), p)
            through = np.flatnonzero(uniform(p, layer) >= op)
            if not through.size:
                break
            idx = todo[through]
            travelled[idx] += dist[idx] + self.step
            start[idx] = p[through] + d[through] * self.step
            t2, d2 = self.base.cast(start[idx], directions[idx])
            tri[idx], dist[idx] = t2, d2
            todo = idx[np.asarray(t2) >= 0]
        hit = tri >= 0
        return tri, np.where(hit, travelled + dist, 0.0)

    def unblocked(self, origins, directions, reach):
        reach = np.asarray(reach, np.float64)
        tri, dist = self.cast(origins, directions)
        return (reach <= 0) | (tri < 0) | (dist >= reach)
