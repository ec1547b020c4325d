"""Directional lightmaps for engines (issue 11, item 4): setting ``directional``
'DOMINANT' (Unity's directional lightmap) or 'SH_L1' (Godot 4 LightmapGI's L1
spherical harmonics), from the bake's own photons.

What is collected, at deposit time, from the same photons as the flux maps: per texel
the flux-weighted sum of the incoming directions, per channel, S_ck = sum_i Phi_ic w_ik
(c = rgb, k = xyz; w_i the unit direction towards where photon i came from): 9 values
per texel. With ``lighting`` 'FULL' the photons' first hits (the direct light, which the
bake computes by shadow rays, not photons) are summed the same way, with their flux (12
more values), so the direct light has its direction too. Each chunk's sums are float64 over its own
deposits in their order, turned into the fixed-point words of ``photon_sums`` and added
as integers: the same bits for any process count and any split of the chunks; rounds
are merged photon-weighted like the flux maps. The unit is the flux maps' (a direction
sum is at most the flux sum in size). An all-NONE bake collects nothing.

Filtered with the bake's own kernel: per texel the ratio R_c = sum_q w S_qc / sum_q w
Phi_qc over the neighbours the surface gather accepts (same island, normal test, valid
texels, Epanechnikov weights at the radius the texel chose): the flux-weighted mean
incoming direction, |R_c| <= 1 (1: all light from one direction, 0: none preferred).
The first hits' ratio takes its own radius (``first_hit_radius``: the smallest holding
FIRST_HITS hits), since the direct light's level comes from shadow rays, not photons.
The level stays the bake's irradiance E (gathered or denoised); only the direction
comes from the ratio, so the maps always decode to the lightmap at the texel's normal.

Encodings (E_pi = E/pi, the lightmap; n the texel's normal; D the mean direction):

- DOMINANT, Unity (``UnityCG.cginc`` DecodeDirectionalLightmap): RGB = D * 0.5 + 0.5,
  D the luminance-weighted mean direction (its length is the "directionality"), A = the
  "rebalancing coefficient" 0.5 (n . D) + 0.5, so that Unity's decode
  color * (dot(n', rgb - 0.5) + 0.5) / max(1e-4, A) gives E_pi at n' = n. Blender's
  world axes (Z up).
- SH_L1, Godot (LightmapperRD's MODE_PACK_L1_COEFFS and the scene shaders' decode
  L0 + 4 L0 (l1 . n'), l1 = (texel - 0.5) * 2): planes L1n1, L1_0, L1p1 hold
  D_c / 2 + 0.5 along Godot's y, z, x (Godot's axes as glTF imports them: x, z, -y of
  Blender's), and L0 = E_pi / (1 + 4 n . D_c) per channel, so the decode at n' = n is
  E_pi. (Godot's own bake stores L0 = E_pi / 4 with the same D: its decode at the normal
  is (1 + 4 n . D) / 4 of E_pi, 0.92 under even light, 1.25 for light along the normal.)

The kernel sums run on the GPU (``gpu_passes/directional_gather.py``), or in numpy
where there is no GL context. This module never imports bpy.
"""
import numpy as np

from . import photon_sums
from .lights import LUMINANCE

VALUES = 9  # S_ck, column 3 c + k (the first hits add their flux: columns 9-11)
FIRST_VALUES = 12
# The first hits' kernel holds at least this many photon hits (first_hit_radius): the
# mean of 16 unit vectors of an area light or the sky turns by ~1/4 of their spread;
# within FIRST_MAX_RADIUS texels at most (where fewer arrive the texel is mostly in
# shadow, its direct share small; a point light's direction is exact from one hit).
FIRST_HITS = 16
FIRST_MAX_RADIUS = 4
# The direction gather accepts neighbours whose normal is within ~8 deg (or the bake's
# normal_threshold where stricter): the mean direction turns with the surface, so
# across a curved surface a wide kernel shortens it by the cosine of the normals'
# spread (the closed sphere, kernels up to 16 texels with the bake's 0.9: n . D 4 %
# short of 2/3); within 8 deg that is at most 1 %.
NORMAL_THRESHOLD = 0.99
# The extra images of a lightmap image named N: N + suffix (README, docs/interface.md).
SUFFIXES = {"DOMINANT": ("_dir",), "SH_L1": ("_L0", "_L1n1", "_L1_0", "_L1p1")}
# Blender's axes to Godot's (glTF's Y up: x, z, -y), then Godot's L1 plane order (y, z, x).
GODOT_AXES = np.array([[0, 0, 1], [0, -1, 0], [1, 0, 0]], dtype=np.float64)


def _chunk_words(parts, image_sizes, flux_exp, values=VALUES):
    """Per image (image, texels, hi (m, values), lo (m, values), hits (m,)): the
    deposits' direction sums of one chunk (and with FIRST_VALUES their flux), float64 in
    deposit order (np.bincount), as fixed-point words, and the hit count per texel."""
    out = []
    for ii in sorted(parts):
        texel = np.concatenate([p[0] for p in parts[ii]])
        if not texel.size:
            continue
        flux = np.concatenate([p[1] for p in parts[ii]])
        direction = np.concatenate([p[2] for p in parts[ii]])
        w, h = image_sizes[ii]
        size = int(w) * int(h)
        dense = size <= 8 * texel.size
        if dense:
            # Dense bins where the image is small against the deposits (no sort): the
            # same sums, read at the touched texels.
            bins = np.asarray(texel, np.int64)
            hits = np.bincount(bins, minlength=size)
            texels = np.flatnonzero(hits)
            hits = hits[texels]
        else:
            texels, bins = np.unique(texel, return_inverse=True)
            bins, size = bins.reshape(-1), texels.size
            hits = np.bincount(bins, minlength=size)

        def binned(weights):
            col = np.bincount(bins, weights=weights, minlength=size)
            return col[texels] if dense else col

        sums = np.empty((texels.size, values))
        for c in range(3):
            for k in range(3):
                sums[:, 3 * c + k] = binned(flux[:, c] * direction[:, k])
            if values > VALUES:
                sums[:, VALUES + c] = binned(flux[:, c])
        hi, lo = photon_sums.to_words(sums, flux_exp)
        out.append((ii, texels, hi, lo, hits))
    return out


class ChunkSink:
    """One chunk's deposits (image, texels, flux (n, 3), incoming direction (n, 3)) at
    the deposit site of ``photon_tracing._trace_chunk``; ``first_hits``: the photons'
    first hits too (``append_first``: lighting FULL)."""

    def __init__(self, first_hits=False):
        self.first_hits = bool(first_hits)
        self.parts, self.first = {}, {}

    def append(self, image, texel, flux, direction):
        self.parts.setdefault(int(image), []).append((texel, flux, direction))

    def append_first(self, image, texel, flux, direction):
        self.first.setdefault(int(image), []).append((texel, flux, direction))

    def packed(self, image_sizes, flux_exp):
        return (_chunk_words(self.parts, image_sizes, flux_exp),
                _chunk_words(self.first, image_sizes, flux_exp, FIRST_VALUES))


class DirectionSums:
    """The summed words of some chunks: per image (H*W, 9) hi and lo for the deposits,
    and (``first_hits``) (H*W, 12) for the first hits."""

    def __init__(self, image_sizes, flux_exp, first_hits=False):
        self.image_sizes = [(int(w), int(h)) for w, h in image_sizes]
        self.flux_exp = int(flux_exp)
        sets = (VALUES, FIRST_VALUES) if first_hits else (VALUES,)
        self.hi = [[np.zeros((w * h, m), np.int64) for w, h in self.image_sizes] for m in sets]
        self.lo = [[np.zeros((w * h, m), np.int64) for w, h in self.image_sizes] for m in sets]
        self.hits = [[np.zeros(w * h, np.int64) for w, h in self.image_sizes] for m in sets]

    def add(self, packed):
        for which, words in enumerate(packed[:len(self.hi)]):
            for i, texels, hi, lo, hits in words:
                self.hi[which][i][texels] += hi
                self.lo[which][i][texels] += lo
                self.hits[which][i][texels] += hits

    def maps(self):
        """(deposits, first hits or None): per image the deposits' (H, W, 3, 3) float64,
        [..., c, k] = sum Phi_c w_k, and the first hits' (that, their flux (H, W, 3),
        their count (H, W))."""
        out = []
        for his, los in zip(self.hi, self.lo):
            out.append([photon_sums.from_words(hi, lo, self.flux_exp).reshape(h, w, -1)
                        for (w, h), hi, lo in zip(self.image_sizes, his, los)])
        deposits = [v.reshape(v.shape[:2] + (3, 3)) for v in out[0]]
        if len(out) == 1:
            return deposits, None
        return deposits, [(v[..., :VALUES].reshape(v.shape[:2] + (3, 3)), v[..., VALUES:],
                           hits.reshape(v.shape[:2]).astype(np.float64))
                          for v, hits in zip(out[1], self.hits[1])]


def merge_rounds(old, new, before, n):
    """One image's direction sums (an array, or the first hits' tuple) after a round,
    photon-weighted as ``progressive.merge_flux`` merges the flux."""
    if old is None or before == 0:
        return new
    if isinstance(new, tuple):  # the first hits: (sums, flux) weighted, hit counts added
        return (merge_rounds(old[0], new[0], before, n), merge_rounds(old[1], new[1], before, n),
                old[2] + new[2])
    return (old * before + new * n) / (before + n)


# ------------------------------------------------------------------------- the gather

def gather_ratio(flux, sums, surface_id, normal, valid, radius, normal_threshold):
    """(H, W, 3, 3): per texel and channel c the kernel's sum_q w S_qc / sum_q w Phi_qc
    (``directional_gather.kernel_sum``, normals within NORMAL_THRESHOLD; 0 where no
    flux): the flux-weighted mean incoming direction."""
    from ..gpu_passes import directional_gather

    h, w = np.asarray(surface_id).shape
    both = np.concatenate([np.asarray(sums, np.float64).reshape(h, w, VALUES),
                           np.asarray(flux, np.float64).reshape(h, w, 3)], axis=2)
    got = directional_gather.kernel_sum(both, surface_id, normal, valid,
                                        np.maximum(np.asarray(radius), 1),
                                        max(float(normal_threshold), NORMAL_THRESHOLD))
    num, den = got[..., :VALUES].reshape(h, w, 3, 3), got[..., VALUES:]
    return np.divide(num, den[..., None], out=np.zeros_like(num), where=den[..., None] > 0)


def first_hit_radius(count, surface_id, normal, valid, normal_threshold,
                     n_max=FIRST_MAX_RADIUS):
    """(H, W) the first hits' radius per texel: the smallest of 1, 2, 4, ... n_max whose
    kernel holds FIRST_HITS photon hits (Epanechnikov-weighted count). The direct light
    is not gathered from photons (shadow rays give its level), only its direction, so
    its kernel need not be the indirect light's: a near light's direction turns across
    a wide kernel."""
    from ..gpu_passes import directional_gather

    sid = np.asarray(surface_id)
    radius = np.ones(sid.shape, np.int64)
    todo = sid > 0
    n = 1
    while todo.any():
        held = directional_gather.kernel_sum(
            np.asarray(count, np.float64)[..., None], sid, normal, valid,
            np.where(todo, n, 0), max(float(normal_threshold), NORMAL_THRESHOLD))[..., 0]
        radius[todo] = n
        todo &= held < FIRST_HITS
        if n >= n_max:
            break
        n = min(2 * n, int(n_max))
    return radius


def mean_direction(irradiance, ratio, first_ratio=None, direct=None):
    """(H, W, 3, 3) per channel the mean incoming direction of all the lightmap's light:
    the photons' ratio, and with a direct term (H, W, 3) its first hits' ratio, each
    weighted by its share of the irradiance E (H, W, 3)."""
    e = np.asarray(irradiance, np.float64)
    if direct is None or first_ratio is None:
        return np.asarray(ratio, np.float64)
    direct = np.asarray(direct, np.float64)
    total = np.where(e > 0, e, 1.0)
    share = np.clip(direct / total, 0.0, 1.0)[..., None]
    return (1.0 - share) * ratio + share * first_ratio


# -------------------------------------------------------------------------- encodings

def _luminance_direction(e_pi, d):
    lum = e_pi * LUMINANCE
    total = lum.sum(axis=-1)
    vec = np.einsum("...c,...ck->...k", lum, d)
    return np.divide(vec, total[..., None], out=np.zeros_like(vec), where=total[..., None] > 0)


def encode(mode, e_pi, d, normal):
    """The extra images (list of (H, W, 4) float64, in SUFFIXES order) of ``mode`` from
    the lightmap's E/pi (H, W, 3), the mean directions ``d`` (H, W, 3, 3) and the texel
    normals (H, W, 3), Blender's axes."""
    e_pi = np.asarray(e_pi, np.float64)
    n = np.asarray(normal, np.float64)
    h, w = e_pi.shape[:2]
    if mode == "DOMINANT":
        dom = _luminance_direction(e_pi, d)
        out = np.empty((h, w, 4))
        out[..., :3] = dom * 0.5 + 0.5
        out[..., 3] = 0.5 * np.einsum("...k,...k->...", n, dom) + 0.5
        return [out]
    if mode == "SH_L1":
        scale = 1.0 + 4.0 * np.einsum("...k,...ck->...c", n, d)
        l0 = np.ones((h, w, 4))
        l0[..., :3] = np.divide(e_pi, scale, out=np.zeros_like(e_pi), where=scale > 0)
        planes = np.einsum("jk,...ck->...jc", GODOT_AXES, d) * 0.5 + 0.5
        out = [l0]
        for j in range(3):
            p = np.ones((h, w, 4))
            p[..., :3] = planes[..., j, :]
            out.append(p)
        return out
    raise ValueError(f"directional mode '{mode}' has no encoding")


def neutral(mode):
    """Each image's RGBA where no chart reaches (no light, no direction)."""
    if mode == "DOMINANT":
        return [(0.5, 0.5, 0.5, 0.5)]
    return [(0.0, 0.0, 0.0, 1.0)] + [(0.5, 0.5, 0.5, 1.0)] * 3


def decode_unity(color, dir_tex, normal):
    """UnityCG's DecodeDirectionalLightmap: color (..., 3), dir_tex (..., 4), normal
    (..., 3) in the same axes."""
    half_lambert = np.einsum("...k,...k->...", normal, np.asarray(dir_tex)[..., :3] - 0.5) + 0.5
    return np.asarray(color) * (half_lambert / np.maximum(1e-4, np.asarray(dir_tex)[..., 3]))[..., None]


def decode_godot(l0, l1n1, l1_0, l1p1, normal_godot):
    """Godot 4's scene-shader decode of a directional (SH) lightmap at a normal in
    Godot's axes: L0 + 4 L0 sum_j l1_j n_j, l1 = (texel - 0.5) * 2."""
    n = np.asarray(normal_godot)
    l0 = np.asarray(l0)[..., :3]
    light = l0.copy()
    for plane, axis in ((l1n1, 1), (l1_0, 2), (l1p1, 0)):
        light += l0 * ((np.asarray(plane)[..., :3] - 0.5) * 2.0) * n[..., axis:axis + 1] * 4.0
    return light


def to_godot(vectors):
    """Blender-axes vectors (..., 3) in Godot's axes (glTF: x, z, -y)."""
    v = np.asarray(vectors)
    return np.stack([v[..., 0], v[..., 2], -v[..., 1]], axis=-1)
