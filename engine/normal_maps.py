"""Normal maps in the lightmap: a material's tangent-space Normal Map node bends the
surface's shading normal per texel, and Cycles' DIFFUSE bake gives each texel the
irradiance about that bent normal (measured here: a strong brick-like map changes a
floor's texels by 32 % RMSE and its energy by -9 %). Pure numpy.

What the bake does (README, Choices):

- **The shading normal per texel** (``group_shading``, ``bend``), as Cycles' normal map node
  builds it (intern/cycles/kernel/svm/tex_coord.h, svm_node_normal_map, read for the
  conventions; tested against Cycles' bakes in tests/test_normal_maps.py): the map's
  colour c at the texel's UV (bilinear, repeated), t = 2 c - 1, N' = normalize(t.x T +
  t.y B + t.z N) with T the MikkTSpace tangent, B = sign x (N x T) and N the smooth
  normal, all interpolated over the triangle; Strength s: normalize(N + (N' - N) s).
- **Direct light** (``lighting`` FULL): the direct term's cosine is taken about N'
  (the same shadow rays), times the shadowing term below towards each source's centre
  (bake_gather._shadowing_weight).
- **Indirect light** (the photons): a photon estimate about N' would need the filter to
  keep the map's texel-scale detail, which the kernel and the denoiser average away.
  So the gathered (or denoised) irradiance about the smooth normal is scaled per texel
  by ``ratio``, E(N') / E(N) of a model of the light fitted to the photons'
  flux-weighted mean incoming direction D at that texel (directional.gather_ratio, the
  bake's own kernel): a share beta from one direction w0, the rest uniform over the
  hemisphere (whose mean direction is 2/3 N), and light from near the horizon (D's
  normal part below 2/3) as a radiance linear in the cosine. Exact for a single distant
  light and for uniform light. Without photon directions (the live preview, a farm's
  tasks) the uniform model (about (1 + N.N') / 2, less Cycles' shadowing).
- Cycles 5.0 darkens light reaching a bent normal at a grazing angle to the smooth one
  (``shadowing``, the bump shadowing term with the material's Bump Map Correction, on
  by default); every part above includes it (without it the normal-mapped room read
  1.06 of Cycles).
- **The photons' bounces** off a mapped surface carry the irradiance about N' they
  stand for (photon_tracing._bent_bounce): the surface's radiance is its albedo times
  E(N') / pi towards every direction, so the photon leaves cosine-distributed about
  the surface's own normal.
"""
import math

import numpy as np

from .lights import _normalize as _unit  # unit rows, zero rows stay zero

UNIFORM_MEAN = 2.0 / 3.0  # |D| of uniform radiance over a hemisphere, along its normal
MIN_COS = 0.1             # the directional part's cosine to N, at least (grazing light)
MAX_RATIO = 4.0           # E(N') / E(N), at most
DIRECTIONAL_FROM = 0.7    # |D| from which ``ratio`` blends into the one-direction model




def bilinear_repeat(image, uv):
    """(k, C) ``image`` (h, w, C) sampled at ``uv`` (k, 2) with Blender's Linear
    interpolation and Repeat extension (pixel centres at (i + 0.5) / w, row 0 at v = 0)."""
    h, w = image.shape[:2]
    x = np.asarray(uv[:, 0], np.float64) * w - 0.5
    y = np.asarray(uv[:, 1], np.float64) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xs, xs1 = np.mod(x0, w), np.mod(x0 + 1, w)
    ys, ys1 = np.mod(y0, h), np.mod(y0 + 1, h)
    img = np.asarray(image, np.float64)
    return ((img[ys, xs] * (1 - fx) + img[ys, xs1] * fx) * (1 - fy)
            + (img[ys1, xs] * (1 - fx) + img[ys1, xs1] * fx) * fy)


def bend(normal, tangent, sign, color, strength):
    """(k, 3) Cycles' normal-mapped normal: ``normal`` (k, 3) the smooth normal,
    ``tangent`` (k, 3), ``sign`` (k,) the bitangent sign, ``color`` (k, 3) the map's
    value in [0, 1] (Non-Color), ``strength`` (k,) or a number."""
    n = _unit(np.asarray(normal, np.float64))
    t = _unit(np.asarray(tangent, np.float64))
    b = np.asarray(sign, np.float64)[:, None] * np.cross(n, t)
    c = 2.0 * np.asarray(color, np.float64)[:, :3] - 1.0
    bent = _unit(c[:, :1] * t + c[:, 1:2] * b + c[:, 2:3] * n)
    s = np.maximum(np.broadcast_to(np.asarray(strength, np.float64), (n.shape[0],)), 0.0)
    out = np.where((s == 1.0)[:, None], bent, _unit(n + (bent - n) * s[:, None]))
    # a texel without a tangent frame (degenerate UVs) keeps its normal
    return np.where((np.linalg.norm(t, axis=1) > 0)[:, None], out, n)


def shadowing(smooth, bent, w, corrected=True):
    """(k,) Cycles' bump shadowing term of a diffuse closure whose normal a map bent
    (kernel/closure/bsdf.h bump_shadowing_term, Blender 5.0, the material's Bump Map
    Correction on: its default): 0 where the light direction ``w`` and the bent normal
    lie on opposite sides of the ``smooth`` one, else the GGX G1 of roughness alpha^2 =
    tan^2(d) / 8 (d the angle between the two normals, alpha^2 at most 1) at the light's
    cosine to the smooth normal. Rows (k, 3), unit. ``corrected`` (a bool or (k,)):
    False where the material's Bump Map Correction is off (Cycles then keeps only the
    cut: 1 on the lit side)."""
    ns = _unit(np.asarray(smooth, np.float64))
    nb = _unit(np.asarray(bent, np.float64))
    w = np.asarray(w, np.float64)
    cos_si = np.einsum("ij,ij->i", ns, w)
    cos_sn = np.einsum("ij,ij->i", ns, nb)
    cos_ni = np.einsum("ij,ij->i", nb, w)
    cos_i, cos_d = np.abs(cos_si), np.abs(cos_sn)
    with np.errstate(divide="ignore", invalid="ignore"):
        tan2_d = np.where(cos_d > 0, 1.0 / (cos_d * cos_d) - 1.0, np.inf)
        alpha2 = np.clip(0.125 * tan2_d, 0.0, 1.0)
        tan2_i = np.maximum(np.where(cos_i > 0, 1.0 / (cos_i * cos_i) - 1.0, np.inf), 0.0)
        lam = 0.5 * (np.sqrt(1.0 + alpha2 * tan2_i) - 1.0)
        g = np.where(np.isfinite(lam), 1.0 / (1.0 + lam), 0.0)
    g = np.where((cos_d >= 1.0) | (cos_i >= 1.0), 1.0, np.where(cos_i < 1e-6, 0.0, g))
    g = np.where(corrected, g, 1.0)
    return np.where(cos_si * cos_sn * cos_ni < 0, 0.0, g)


def _basis(k=64, steps=181, corrected=True):
    """Tables over the bend angle t in [0, pi/2] (``steps`` values) of the integrals over
    the smooth normal's hemisphere of max(0, m.w) S and of (n.w) max(0, m.w) S (S the
    shadowing term), by a k x 2k midpoint rule in cos and azimuth: what uniform and
    linear-in-cosine light give about a bent normal, Cycles' shadowing included."""
    mu = (np.arange(k) + 0.5) / k
    phi = (np.arange(2 * k) + 0.5) / (2 * k) * 2 * np.pi
    mm, pp = np.meshgrid(mu, phi, indexing="ij")
    sn = np.sqrt(1 - mm ** 2)
    w = np.stack([sn * np.cos(pp), sn * np.sin(pp), mm], -1).reshape(-1, 3)
    dw = (1.0 / k) * (np.pi / k)
    n = np.broadcast_to([0.0, 0.0, 1.0], w.shape)
    ts = np.linspace(0.0, np.pi / 2, steps)
    i0, i1 = np.empty(steps), np.empty(steps)
    for j, t in enumerate(ts):
        m = np.broadcast_to([np.sin(t), 0.0, np.cos(t)], w.shape)
        f = np.maximum(w @ m[0], 0.0) * shadowing(n, m, w, corrected) * dw
        i0[j], i1[j] = f.sum(), (f * w[:, 2]).sum()
    return ts, i0, i1


_BASIS = {}


def _integrals(cos_t, corrected=True):
    """(I0, I1) of ``_basis`` at the bend angles acos(cos_t), interpolated; the tables
    without the shadowing term's softening where ``corrected`` (a bool or per row) is
    False."""
    t = np.arccos(np.clip(cos_t, 0.0, 1.0))
    out = []
    for on in (True, False):
        if np.all(corrected != on):
            out.append(None)
            continue
        if on not in _BASIS:
            _BASIS[on] = _basis(corrected=on)
        ts, i0, i1 = _BASIS[on]
        out.append((np.interp(t, ts, i0), np.interp(t, ts, i1)))
    if out[1] is None:
        return out[0]
    if out[0] is None:
        return out[1]
    return (np.where(corrected, out[0][0], out[1][0]), np.where(corrected, out[0][1], out[1][1]))


def _two_part(n, d, m, corrected=True):
    """E(m) / E(n) of a share beta of the light from one direction w0 and the rest
    uniform over the hemisphere, fitted to the mean direction d (|D - (1 - beta) a N| =
    beta, a = 2/3, the larger root)."""
    a = UNIFORM_MEAN
    dn = np.einsum("ij,ij->i", d, n)
    tangential = np.linalg.norm(d - dn[:, None] * n, axis=1)
    c = dn - a
    beta = (a * c + np.sqrt(c * c + (1 - a * a) * tangential ** 2)) / (1 - a * a)
    beta = np.where(np.linalg.norm(d, axis=1) > 0, np.clip(beta, 0.0, 1.0), 0.0)
    w0 = _unit(d - ((1 - beta) * a)[:, None] * n)
    cos_n = np.maximum(np.einsum("ij,ij->i", w0, n), MIN_COS)
    cos_m = np.maximum(np.einsum("ij,ij->i", w0, m), 0.0) * shadowing(n, m, w0, corrected)
    return beta * cos_m / cos_n + (1 - beta) * _uniform(n, m, corrected)


def _uniform(n, m, corrected=True):
    """E(m) / E(n) of uniform light over n's hemisphere (Cycles' shadowing included)."""
    i0, _ = _integrals(np.einsum("ij,ij->i", n, m), corrected)
    return i0 / np.pi


def _linear(dn, n, m, corrected=True):
    """E(m) / E(n) of radiance 1 + k cos(theta) about n over its hemisphere, k fitted to
    the mean direction's normal part dn = (1/3 + k/4) / (1/2 + k/3), between 1/2 (k =
    -1, light from the horizon) and 2/3 (k = 0, uniform), Cycles' shadowing included
    (``_integrals``)."""
    dn = np.clip(dn, 0.5, UNIFORM_MEAN)
    k = (1.0 / 3.0 - dn / 2.0) / (dn / 3.0 - 0.25)
    i0, i1 = _integrals(np.einsum("ij,ij->i", n, m), corrected)
    return (i0 + k * i1) / (np.pi + k * 2.0 * np.pi / 3.0)


def ratio(normal, mean_direction, bent, corrected=True):
    """(k,) E(bent) / E(normal) for light whose flux-weighted mean incoming direction
    at the surface of unit ``normal`` (k, 3) is ``mean_direction`` (k, 3), |D| <= 1
    (0: unknown, the uniform model). Where D's part along the normal is at least 2/3
    (uniform light's), the two-part model of the module docstring; below, light from
    near the horizon: the linear-in-cosine radiance that has that normal part, plus the
    two-part model's change for D's tangential part (D raised to 2/3 along the
    normal); where |D| nears 1 the two-part model alone. Cycles' bump shadowing term
    (``shadowing``) is in every part. Against numerical integration
    (tests/test_normal_maps.py): exact for one distant light and uniform light; skies
    between, normals bent up to 45 degrees: worst 4.6 %, mean 1.3 %, where the smooth
    normal's value is off by up to 68 %."""
    n = _unit(np.asarray(normal, np.float64))
    d = np.asarray(mean_direction, np.float64)
    m = _unit(np.asarray(bent, np.float64))
    length = np.linalg.norm(d, axis=1)
    dn = np.einsum("ij,ij->i", d, n)
    low = (length > 0) & (dn < UNIFORM_MEAN)
    raised = d + np.where(low, UNIFORM_MEAN - dn, 0.0)[:, None] * n
    out = _two_part(n, raised, m, corrected)
    out = np.where(low, _linear(dn, n, m, corrected) + out - _uniform(n, m, corrected), out)
    # light concentrated in one direction (|D| towards 1) is the two-part model's
    # alone, exact for a single light at any angle
    share = np.clip((length - DIRECTIONAL_FROM) / (1.0 - DIRECTIONAL_FROM - 0.05), 0.0, 1.0)
    if share.any():
        out = share * _two_part(n, d, m, corrected) + (1 - share) * out
    return np.clip(out, 0.0, MAX_RATIO)


def scale_irradiance(irradiance, normal, mean_directions, bent, mapped, uncorrected=None):
    """``irradiance`` (H, W, 3) about the smooth ``normal`` (H, W, 3) scaled to the bent
    normals ``bent`` (H, W, 3) on the ``mapped`` texels (H, W): per channel c by
    ``ratio`` with that channel's mean direction ``mean_directions`` (H, W, 3, 3) (or
    None: the uniform model); ``bent`` (H, W, S, 3): the mean of the S samples'
    ratios; ``uncorrected`` (H, W) or None: texels whose material's Bump Map Correction
    is off."""
    out = np.array(irradiance, np.float64, copy=True)
    if not mapped.any():
        return out
    n, m = normal[mapped], np.asarray(bent[mapped], np.float64)
    on = True if uncorrected is None else ~np.asarray(uncorrected)[mapped]
    for c in range(3):
        d = np.zeros_like(n) if mean_directions is None else mean_directions[mapped][:, c, :]
        if m.ndim == 2:
            out[mapped, c] *= ratio(n, d, m, on)
        else:  # sub-texel samples (group_shading): the mean of their ratios
            out[mapped, c] *= np.mean([ratio(n, d, m[:, s], on) for s in range(m.shape[1])],
                                      axis=0)
    return out


SAMPLE_BUDGET = 300_000  # sub-texel bent normals per image, at most (k x k per texel)


def sub_samples(res, budget=SAMPLE_BUDGET):
    """k: the bent normal is sampled on a k x k grid inside each texel (1 to 4, as many
    as ``budget`` allows for a res x res image; 1 is the texel's centre only)."""
    return int(max(1, min(4, math.isqrt(max(budget // max(int(res) ** 2, 1), 1)))))


def group_shading(group, materials, res, k=None):
    """(bent normals, mapped (H, W) bool) of a lightmap group's texels where a
    material's normal map bends them (MaterialInfo.normal_map; the records'
    MeshData.normal_frames), or None where none does. The maps' UVs, tangents and
    bitangent signs are rasterised like the texel maps (the same owners), then each
    material's map is sampled and bent (``bend``). ``k`` > 1 (default ``sub_samples``):
    bent normals (H, W, k^2, 3) float32 on a k x k grid of points inside each texel (a
    sub-point off the texel's chart: the centre's), since Cycles' bake averages the
    light over the texel and a map's detail finer than a texel (a Bump node on fine
    noise) darkens it where the mean normal would not; k = 1: (H, W, 3), the centres'."""
    from ..gpu_passes import texel_maps

    records = group.records
    if not any(getattr(r, "normal_frames", None) is not None for r in records):
        return None
    positions, tangents = [], []
    for r in records:
        t = len(r.triangles)
        code = np.zeros((t, 3, 3))
        tangent = np.zeros((t, 3, 3))
        frames = getattr(r, "normal_frames", None)
        if frames is not None:
            mapped = np.isfinite(frames[:, 0, 0])
            # (u, v, sign x (material + 1)) per corner: constant over a triangle but UV
            code[mapped, :, :2] = frames[mapped, :, :2]
            code[mapped, :, 2] = (np.sign(frames[mapped, :, 5]) + (frames[mapped, :, 5] == 0)) \
                * (np.asarray(r.material)[mapped, None] + 1)
            tangent[mapped] = frames[mapped, :, 2:5]
        positions.append(code)
        tangents.append(tangent)
    uvs = np.concatenate(group.uvs).astype(np.float32)
    code_all, tangent_all = np.concatenate(positions), np.concatenate(tangents)
    charts = np.concatenate(group.chart_ids).astype(np.int32)
    maps = group.maps
    raster = texel_maps.rasterize(uvs, code_all, tangent_all, charts, res, res)
    bent, mapped = _bend_raster(raster, maps.surface_id, maps.normal, materials)
    if not mapped.any():
        return None
    uncorrected = _uncorrected(raster, mapped, materials)
    k = sub_samples(res) if k is None else int(k)
    if k <= 1:
        return Shading(bent, mapped, uncorrected)
    fine = texel_maps.rasterize(uvs, code_all, tangent_all, charts, res * k, res * k)
    up = lambda a: np.repeat(np.repeat(a, k, axis=0), k, axis=1)  # noqa: E731
    sub, sub_mapped = _bend_raster(fine, up(maps.surface_id), up(maps.normal), materials)
    # the same chart as the texel's (its id at the centre), else the centre's normal
    same = sub_mapped & (fine.surface_id == up(maps.surface_id))
    sub = np.where(same[..., None], sub, up(bent))
    h, w = mapped.shape
    samples = sub.reshape(h, k, w, k, 3).transpose(0, 2, 1, 3, 4).reshape(h, w, k * k, 3)
    return Shading(samples.astype(np.float32), mapped, uncorrected)


class Shading(tuple):
    """AtlasGroup.shading: (bent normals, mapped) as a pair, and ``uncorrected``: (H, W)
    bool, the mapped texels whose material's Bump Map Correction is off, or None."""

    def __new__(cls, bent, mapped, uncorrected=None):
        self = tuple.__new__(cls, (bent, mapped))
        self.uncorrected = uncorrected
        return self


def uncorrected_of(shading):
    """``Shading.uncorrected`` of a group's shading (None for a plain pair or None)."""
    return getattr(shading, "uncorrected", None)


def _uncorrected(raster, mapped, materials):
    """(H, W) the mapped texels whose material has Bump Map Correction off, or None."""
    index = np.rint(np.abs(raster.position[..., 2])).astype(np.int64) - 1
    off = np.array([not getattr(m, "bump_correction", True) for m in materials] + [False])
    if not off.any():
        return None
    out = mapped & off[np.clip(index, -1, len(materials) - 1)]
    return out if out.any() else None


def _bend_raster(raster, surface_id, normal, materials):
    """(bent (H, W, 3), mapped (H, W)) from a rasterisation of the normal-map codes
    (group_shading) over texels of ``surface_id`` and smooth ``normal``."""
    code = raster.position[..., 2]
    covered = (surface_id > 0) & (raster.surface_id > 0)
    index = np.rint(np.abs(code)).astype(np.int64) - 1
    bent = np.array(normal, np.float64, copy=True)
    mapped = np.zeros(covered.shape, bool)
    for k in np.unique(index[covered & (index >= 0)]):
        info = materials[int(k)] if 0 <= k < len(materials) else None
        spec = getattr(info, "normal_map", None)
        if spec is None:
            continue
        image, strength = spec[0], spec[2]
        sel = covered & (index == k)
        color = bilinear_repeat(image, raster.position[sel][:, :2])
        bent[sel] = bend(normal[sel], raster.normal[sel], np.sign(code[sel]), color, strength)
        mapped |= sel
    return bent, mapped


def bent_cosine(smooth, bent, w, corrected=True):
    """(k,) max(0, N'.w) times the shadowing term about the ``smooth`` normal (k, 3) for
    light from ``w`` (k, 3): the cosine a bent normal ``bent`` (k, 3) gives Cycles'
    diffuse closure, or its mean over sub-texel samples ``bent`` (k, S, 3)."""
    smooth = np.asarray(smooth, np.float64)
    w = np.asarray(w, np.float64)
    bent = np.asarray(bent, np.float64)
    samples = bent[:, None] if bent.ndim == 2 else bent
    total = np.zeros(smooth.shape[0])
    for s in range(samples.shape[1]):
        m = samples[:, s]
        total += np.maximum(np.einsum("ij,ij->i", m, w), 0.0) * shadowing(smooth, m, w,
                                                                           corrected)
    return total / samples.shape[1]


def cosine_weight(smooth, samples, w, corrected=True):
    """(k,) the mean over sub-texel bent normals ``samples`` (k, S, 3) of max(0, N_s.w)
    times the shadowing term, over max(N.w) about the ``smooth`` normal (k, 3): what the
    direct term's cosine about the smooth normal is scaled by (at most MAX_RATIO)."""
    total = bent_cosine(smooth, samples, w, corrected)
    cos_n = np.einsum("ij,ij->i", _unit(np.asarray(smooth, np.float64)), np.asarray(w))
    out = np.divide(total, cos_n, out=np.zeros_like(total), where=cos_n > 1e-6)
    return np.minimum(out, MAX_RATIO)
