"""GGX sampling shared by the photon tracer's glossy bounce (specular 'VIEW') and the
final gather through a glossy lobe (``final_gather``): the distribution of visible
normals (Heitz 2018, "Sampling the GGX Distribution of Visible Normals"), for which a
sample l of the lobe f_spec = D G F / (4 n.l n.v) (separable Smith G = G1(v) G1(l)) has

    f_spec(l, v) cos(l) / pdf(l) = F(v.h) G1(l).

Isotropic alpha (= roughness^2, as Blender). No bpy.
"""
import functools
from dataclasses import dataclass

import numpy as np


def sample_vndf(v, n, alpha, u1, u2):
    """(l, h) (k, 3) unit: h drawn from GGX's visible normals of v at normal n (Heitz
    2018, isotropic alpha (k,)), l = v reflected about h; v, n (k, 3) unit, u1, u2 (k,)
    in [0, 1)."""
    t = np.where(np.abs(n[:, 2:3]) < 0.999, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    t = np.cross(t, n)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    b = np.cross(n, t)
    vl = np.stack([np.einsum("ij,ij->i", v, t), np.einsum("ij,ij->i", v, b),
                   np.einsum("ij,ij->i", v, n)], axis=1)
    vh = np.stack([alpha * vl[:, 0], alpha * vl[:, 1], vl[:, 2]], axis=1)
    vh /= np.linalg.norm(vh, axis=1, keepdims=True)
    lensq = vh[:, 0] ** 2 + vh[:, 1] ** 2
    inv = np.where(lensq > 0, 1.0 / np.sqrt(np.where(lensq > 0, lensq, 1.0)), 0.0)
    t1 = np.where((lensq > 0)[:, None], np.stack([-vh[:, 1] * inv, vh[:, 0] * inv,
                                                  np.zeros_like(inv)], axis=1), [1.0, 0.0, 0.0])
    t2 = np.cross(vh, t1)
    r = np.sqrt(u1)
    phi = 2.0 * np.pi * u2
    p1, p2 = r * np.cos(phi), r * np.sin(phi)
    s = 0.5 * (1.0 + vh[:, 2])
    p2 = (1.0 - s) * np.sqrt(np.maximum(1.0 - p1 * p1, 0.0)) + s * p2
    nh = p1[:, None] * t1 + p2[:, None] * t2 + \
        np.sqrt(np.maximum(1.0 - p1 * p1 - p2 * p2, 0.0))[:, None] * vh
    hl = np.stack([alpha * nh[:, 0], alpha * nh[:, 1], np.maximum(nh[:, 2], 1e-9)], axis=1)
    hl /= np.linalg.norm(hl, axis=1, keepdims=True)
    h = hl[:, 0:1] * t + hl[:, 1:2] * b + hl[:, 2:3] * n
    l = 2.0 * np.einsum("ij,ij->i", v, h)[:, None] * h - v
    return l, h


def lobe_weight(l, v, h, n, f0, f90, alpha):
    """F(v.h) G1(l) (k, 3): f_spec cos / pdf of a visible-normal sample; 0 below the
    surface."""
    nl = np.einsum("ij,ij->i", n, l)
    vh = np.clip(np.einsum("ij,ij->i", v, h), 0.0, 1.0)
    return schlick(f0, f90, vh) * np.where(nl > 0, smith_g1(nl, alpha), 0.0)[:, None]


def smith_g1(cos, alpha):
    """Smith's masking G1 of GGX for cos = n.w (...) (clamped to 1e-8 from below)."""
    a2 = alpha * alpha
    c = np.maximum(cos, 1e-8)
    return 2.0 * c / (c + np.sqrt(a2 + (1.0 - a2) * c * c))


def schlick(f0, f90, cos):
    """Schlick's Fresnel F0 + (F90 - F0)(1 - cos)^5, (..., 3) for cos (...)."""
    c = np.clip(1.0 - cos, 0.0, 1.0)
    return f0 + (f90 - f0) * (c ** 5)[..., None]


# Energy compensation (Cycles' Multiscatter GGX, the Principled BSDF's default): the
# single-scattering lobe loses the light that bounces between microfacets (~40 % of a
# white metal at roughness 1), which Cycles gives back by scaling the lobe by
# 1 + F_ms (1 - E(mu)) / E(mu), E(mu) the directional albedo of the lobe with F = 1 at
# mu = n.v, E_avg its cosine-weighted mean, F_ms = F_avg E_avg / (1 - F_avg (1 - E_avg))
# (Kulla and Conty 2017), F_avg = F0 + (F90 - F0) / 21 (Schlick's cosine-weighted mean).
MU_GRID = (np.arange(32) + 0.5) / 32
# Per side of the midpoint grid in the visible-normal sampler's (u1, u2): 16,384 samples
# per mu, within 1e-3 of a quadrature of the lobe at roughness 0.3 (64 per side: 6e-3).
ALBEDO_SAMPLES = 128


@functools.lru_cache(maxsize=64)
def directional_albedo(alpha):
    """(E(mu) on MU_GRID, E_avg) of the GGX lobe with F = 1: E(mu) is the mean G1(l)
    over visible-normal samples of v at n.v = mu (a midpoint grid, cached per alpha)."""
    alpha = float(alpha)
    side = ALBEDO_SAMPLES
    j = np.arange(side * side)
    u1, u2 = (j // side + 0.5) / side, (j % side + 0.5) / side
    n = np.broadcast_to([0.0, 0.0, 1.0], (j.size, 3))
    e = np.empty(MU_GRID.size)
    one = np.ones((j.size, 3))
    for i, mu in enumerate(MU_GRID):
        v = np.broadcast_to([np.sqrt(1.0 - mu * mu), 0.0, mu], (j.size, 3))
        a = np.full(j.size, float(alpha))
        l, h = sample_vndf(v, n, a, u1, u2)
        e[i] = lobe_weight(l, v, h, n, one, one, a)[:, 0].mean()
    return e, float((2.0 * e * MU_GRID).mean())


def energy_scale(alpha, mu, f0, f90):
    """(k, 3) the multiple-scattering scale of GGX lobes alpha (k,) seen at mu = n.v
    (k,) with Fresnel f0, f90 (k, 3)."""
    alpha = np.asarray(alpha, np.float64)
    out = np.ones(np.shape(f0))
    for a in np.unique(alpha):
        sel = alpha == a
        e_mu, e_avg = directional_albedo(float(a))
        e = np.interp(np.asarray(mu, np.float64)[sel], MU_GRID, e_mu)
        f_avg = f0[sel] + (f90[sel] - f0[sel]) / 21.0
        f_ms = f_avg * e_avg / (1.0 - f_avg * (1.0 - e_avg))
        out[sel] = 1.0 + f_ms * ((1.0 - e) / np.maximum(e, 1e-6))[:, None]
    return out


# Columns of a per-material lobe table (``lobe_table``; TraceScene.lobes): F0 rgb, F90
# rgb, alpha, diffuse scale (1 - metallic), F_d0, F_d90, then E(mu) on MU_GRID and E_avg,
# then the lobe's weight (1 but for a MixedLobe) and the MixedLobe flag (1: the diffuse
# part is the rest of the hit's albedo, see bounce).
LOBE_COLUMNS = 10 + MU_GRID.size + 1 + 2
_E_AVG = 10 + MU_GRID.size
_WEIGHT = slice(_E_AVG + 1, _E_AVG + 2)
_REST = _E_AVG + 2


@dataclass(frozen=True)
class MixedLobe:
    """A Glossy BSDF inside a Mix or Add Shader, for the photons of a DIFFUSE bake
    (MaterialInfo.transport): ``weight`` its weight in the mix (the product of the
    factors on the way to it), ``colour`` (3,) its Color, which is its Fresnel as for a
    Glossy BSDF alone (view_gather._lobe: F0 = F90 = colour; Multiscatter GGX's energy
    compensation then tints the light lost between microfacets by it too),
    ``roughness`` (alpha = roughness^2), ``multiscatter`` (Multiscatter GGX, the node's
    default; else the single-scattering lobe, which loses that light). The photons take
    the lobe in proportion to the luminance of weight x colour; the rest of the surface's
    albedo (the mix's other shaders) reflects diffusely."""
    weight: float
    colour: tuple
    roughness: float
    multiscatter: bool = True


def lobe_table(brdfs):
    """(materials, LOBE_COLUMNS) from the view_gather.Brdf (or MixedLobe) of every
    material (None = diffuse); None when no material has a lobe."""
    from ..gpu_passes.view_gather import ALPHA_MIN, Brdf, _lobe

    rows = []
    for b in brdfs:
        if isinstance(b, MixedLobe):
            colour = np.clip(np.asarray(b.colour, np.float64).reshape(3), 0.0, 1.0)
            weight = float(np.clip(b.weight, 0.0, 1.0))
            alpha = max(float(b.roughness) ** 2, ALPHA_MIN)
            e_mu, e_avg = directional_albedo(alpha) if b.multiscatter else \
                (np.ones(MU_GRID.size), 1.0)
            rows.append(np.concatenate([colour, colour, [alpha, 0.0, 0.0, 0.0], e_mu, [e_avg],
                                        [weight, 1.0]]))
            continue
        b = b if b is not None else Brdf()
        kd, fd0, f0, f90, alpha, spec, fd90 = _lobe(b)
        scale = 0.0 if b.kind == "GLOSSY" else \
            1.0 - float(b.metallic) if b.kind == "PRINCIPLED" else 1.0
        e_mu, e_avg = directional_albedo(float(alpha)) if spec else (np.ones(MU_GRID.size), 1.0)
        rows.append(np.concatenate([f0 if spec else np.zeros(3), f90 if spec else np.zeros(3),
                                    [alpha, scale, fd0.mean(), fd90.mean()], e_mu, [e_avg],
                                    [1.0, 0.0]]))
    table = np.asarray(rows, dtype=np.float64).reshape(-1, LOBE_COLUMNS)
    if not np.any(table[:, 0:6] > 0):
        return None
    return table


def bounce(lobe, albedo, wi, n, rng):
    """The photon tracer's reflection off a surface with a microfacet lobe (its front
    side): (factor (k, 3): reflected flux / incident flux, direction (k, 3), glossy (k,)
    bool: the lobe was sampled, else a cosine direction is the caller's). ``lobe`` (k,
    LOBE_COLUMNS) rows, ``albedo`` (k, 3) the base colour (texture applied), ``wi`` (k, 3)
    unit direction back toward where the photon came from, ``n`` (k, 3) the normal.

    The lobe is picked with probability q = L(w F(n.wi)) / (L(w F) + L(kd (1 - F_d))),
    its sample from the visible normals of wi (reciprocity: the photon's direction plays
    the eye's), weighted w F G1 / q times the energy scale; the diffuse lobe
    kd (1 - F_d(n.wi)) / (1 - q). w is the row's weight (1, or a MixedLobe's weight);
    a MixedLobe's diffuse part is the rest of the albedo, max(albedo - w F0, 0) (the
    albedo of a mix holds the glossy shader's colour F0 times its weight)."""
    from .lights import LUMINANCE

    f0, f90, alpha = lobe[:, 0:3], lobe[:, 3:6], lobe[:, 6]
    weight = lobe[:, _WEIGHT]
    cos = np.clip(np.einsum("ij,ij->i", n, wi), 0.0, 1.0)
    spec = (schlick(f0, f90, cos) * weight) @ LUMINANCE
    fd = schlick(lobe[:, 8:9].repeat(3, 1), lobe[:, 9:10].repeat(3, 1), cos)
    diffuse = albedo * lobe[:, 7:8] * (1.0 - fd)
    rest = np.flatnonzero(lobe[:, _REST] > 0)
    if rest.size:
        diffuse[rest] = np.maximum(albedo[rest] - weight[rest] * f0[rest], 0.0)
    total = spec + diffuse @ LUMINANCE
    q = np.divide(spec, total, out=np.zeros_like(spec), where=total > 0)
    glossy = rng.random(q.shape[0]) < q
    u1, u2 = rng.random(q.shape[0]), rng.random(q.shape[0])
    l, h = sample_vndf(wi, n, alpha, u1, u2)
    # The energy scale at mu = n.wi from the row's E(mu) table (linear in mu).
    x = np.clip(cos * MU_GRID.size - 0.5, 0.0, MU_GRID.size - 1.0)
    i0 = np.minimum(x.astype(np.int64), MU_GRID.size - 2)
    t = x - i0
    rows = np.arange(q.shape[0])
    e = (1 - t) * lobe[rows, 10 + i0] + t * lobe[rows, 11 + i0]
    e_avg = lobe[:, _E_AVG:_E_AVG + 1]
    f_avg = f0 + (f90 - f0) / 21.0
    scale = 1.0 + f_avg * e_avg / (1.0 - f_avg * (1.0 - e_avg)) * \
        ((1.0 - e) / np.maximum(e, 1e-6))[:, None]
    factor = np.where(glossy[:, None],
                      lobe_weight(l, wi, h, n, f0, f90, alpha) * scale * weight
                      / np.maximum(q, 1e-12)[:, None],
                      diffuse / np.maximum(1.0 - q, 1e-12)[:, None])
    return factor, l, glossy


def fresnel_dielectric(cos, eta):
    """The unpolarised Fresnel reflectance of a dielectric of relative IOR eta >= 1 for
    light arriving at cos = n.w (...) from outside."""
    c = np.clip(np.abs(cos), 1e-8, 1.0)
    g = np.sqrt(np.maximum(eta * eta - 1.0 + c * c, 0.0))
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + b * b)


def smith_lambda(cos, alpha):
    """GGX's Smith Lambda at cos = n.w (...): G1 = 1 / (1 + Lambda), and Cycles'
    height-correlated G2 = 1 / (1 + Lambda(v) + Lambda(l))."""
    c = np.clip(cos, 1e-8, 1.0)
    return 0.5 * (np.sqrt(1.0 + alpha * alpha * (1.0 - c * c) / (c * c)) - 1.0)


# Samples per side of the coat table's midpoint grid in (u1, u2): 64^2 per mu. The
# table's E(mu) at roughness 0.5 changes by < 2e-4 (absolute) from 64^2 to 128^2.
COAT_SAMPLES = 64


# A coat row (``coat_table``; TraceScene.coats): E(mu) of light arriving at mu on
# MU_GRID, then E_avg.
_N = MU_GRID.size
COAT_E, COAT_AVG = slice(0, _N), _N
COAT_COLUMNS = _N + 1


@functools.lru_cache(maxsize=64)
def coat_table(eta, f0, alpha):
    """The coat row (COAT_COLUMNS, read-only) of the Principled BSDF's dielectric
    specular layer as Cycles evaluates it (relative IOR ``eta`` > 1, tinted reflectance
    ``f0`` at normal incidence, isotropic ``alpha``): E(mu) is the share of the light
    arriving at n.l = mu that the layer reflects, over every outgoing direction v, and
    E_avg its cosine-weighted mean over incidence.

    Cycles' lobe: GGX with the height-correlated Smith G2, the dielectric Fresnel
    remapped onto [f0, 1] (its generalized Schlick with exponent -eta), scaled for
    multiple scattering by 1 + F_ms (1 - E1(mu_v)) / E1(mu_v) at the *outgoing* side v
    (the view of a path, ``microfacet_ggx_preserve_energy``), E1 the lobe's albedo with
    F = 1. The base under the layer gets 1 - E_view(mu_v) of it, also at the outgoing
    side (E_view: the layer's albedo seen from v), which reflects base (1 - E_avg) of any
    incident light (the cosine-weighted means of E and E_view are one integral): a
    photon arriving at mu leaves with base (1 - E_avg) + E(mu) (benchmarks/coat_albedo.py
    measures both in Cycles). Samples: visible normals of l (the lobe is reciprocal
    before the scale), weight F G2 / G1(l)."""
    side = COAT_SAMPLES
    j = np.arange(side * side)
    u1, u2 = (j // side + 0.5) / side, (j % side + 0.5) / side
    n = np.broadcast_to([0.0, 0.0, 1.0], (j.size, 3))
    a = np.full(j.size, float(alpha))
    weights, out_cos, e1 = [], [], []
    for mu in MU_GRID:
        l = np.broadcast_to([np.sqrt(1.0 - mu * mu), 0.0, mu], (j.size, 3))
        v, h = sample_vndf(l, n, a, u1, u2)
        lam_l = smith_lambda(mu, alpha)
        g2 = np.where(v[:, 2] > 0, (1.0 + lam_l) / (1.0 + lam_l + smith_lambda(v[:, 2], alpha)), 0.0)
        weights.append(g2 * coat_fresnel(np.einsum("ij,ij->i", l, h), eta, f0))
        out_cos.append(np.clip(v[:, 2], 0.0, 1.0))
        e1.append(g2.mean())
    e1 = np.array(e1)
    fine = (np.arange(4096) + 0.5) / 4096
    f_avg = float((2.0 * fine * coat_fresnel(fine, eta, f0)).mean())
    e1_avg = float((2.0 * e1 * MU_GRID).mean())
    f_ms = f_avg * e1_avg / (1.0 - f_avg * (1.0 - e1_avg))
    row = np.empty(COAT_COLUMNS)
    for i, (w, c) in enumerate(zip(weights, out_cos)):
        e1_out = np.interp(c, MU_GRID, e1)
        row[i] = (w * (1.0 + f_ms * (1.0 - e1_out) / np.maximum(e1_out, 1e-6))).mean()
    row[COAT_AVG] = float((2.0 * row[COAT_E] * MU_GRID).mean())
    row.setflags(write=False)
    return row


def coat_fresnel(cos, eta, f0):
    """Cycles' Fresnel of the Principled dielectric layer: the dielectric's of ``eta``
    at cos (...) remapped from [F0(eta), 1] onto [f0, 1]."""
    f0_real = ((eta - 1.0) / (eta + 1.0)) ** 2
    return f0 + (1.0 - f0) * (fresnel_dielectric(cos, eta) - f0_real) / (1.0 - f0_real)


def coat_lookup(coats, index, mu, columns=None):
    """E(mu) of the coat rows ``coats[index]`` ((C, COAT_COLUMNS), or (C, columns) whose
    first MU_GRID.size columns are on MU_GRID; index (k,)) at mu (k,): linear on
    MU_GRID, clamped to its ends."""
    x = np.clip(mu * _N - 0.5, 0.0, _N - 1.0)
    i0 = np.minimum(x.astype(np.int64), _N - 2)
    t = x - i0
    i0 += index * (COAT_COLUMNS if columns is None else int(columns))
    flat = coats.reshape(-1)
    return (1.0 - t) * flat.take(i0) + t * flat.take(i0 + 1)


def principled_coat(roughness, ior, specular_level, tint=(1.0, 1.0, 1.0)):
    """``coat_table`` of a Principled BSDF's dielectric layer (metallic 0), None where it
    reflects nothing (Specular IOR Level 0, IOR 1). As Cycles: F0 = ((ior - 1) /
    (ior + 1))^2 * 2 * level, the IOR the layer's Fresnel follows is the one of that F0,
    and Specular Tint colours F0 (its mean here: the bounce albedo's coat is grey)."""
    ior = max(float(ior), 1.0)
    f0 = min(((ior - 1.0) / (ior + 1.0)) ** 2 * 2.0 * max(float(specular_level), 0.0), 0.999)
    tint = float(np.clip(np.asarray(tint, dtype=np.float64)[:3], 0.0, 1.0).mean())
    if f0 <= 0.0 or tint <= 0.0:
        return None
    eta = (1.0 + np.sqrt(f0)) / (1.0 - np.sqrt(f0))
    alpha = max(float(roughness) ** 2, 1e-4)
    return coat_table(round(float(eta), 9), round(f0 * tint, 9), round(alpha, 9))


# ------------------------------------------------------------------ Principled layers
# A layer row (MaterialInfo.coat, TraceScene.coats): (2, 3, MU_GRID.size) float64, per
# colour channel on MU_GRID: [LAYER_K] the factor on the base colour and [LAYER_S] the
# light the layers above it add, for light arriving at n.l = mu. A photon arriving at mu
# on a hit of base colour b reflects b K(mu) + S(mu) (photon_tracing._coated), leaving
# cosine-distributed. Cycles attenuates each lower layer by the albedo of the layers
# above it seen from the *outgoing* side (``closure_layering_weight``), so the diffuse
# base's share is the cosine-weighted mean of that attenuation (one number per
# channel, whatever the incidence) and a specular layer's the attenuation at about its
# own mirror direction, i.e. at mu (tests/test_coat.py measures both in Cycles).
LAYER_K, LAYER_S = 0, 1


def layer_row(k, s):
    """A layer row from K and S, each broadcast to (3, MU_GRID.size); read-only."""
    row = np.empty((2, 3, _N))
    row[LAYER_K] = np.broadcast_to(np.asarray(k, np.float64).reshape(-1, _N) if np.ndim(k)
                                   else k, (3, _N))
    row[LAYER_S] = np.broadcast_to(np.asarray(s, np.float64).reshape(-1, _N) if np.ndim(s)
                                   else s, (3, _N))
    row.setflags(write=False)
    return row


def layer_lookup(rows, index, mu, flat=None):
    """(K, S), each (k, 3), of the layer rows ``rows[index]`` ((C, 2, 3, N), index (k,))
    at mu (k,): linear on MU_GRID, clamped to its ends. ``flat``: the rows as
    (C x N, 6) already (photon_tracing's hit table keeps them so)."""
    x = np.clip(mu * _N - 0.5, 0.0, _N - 1.0)
    i0 = np.minimum(x.astype(np.int64), _N - 2)
    t = (x - i0)[:, None]
    if flat is None:
        flat = np.ascontiguousarray(np.moveaxis(np.asarray(rows, np.float64), 3, 1)).reshape(-1, 6)
    i0 += np.asarray(index, np.int64) * _N
    out = flat.take(i0, axis=0)
    out *= 1.0 - t
    out += t * flat.take(i0 + 1, axis=0)
    return out[:, 0:3], out[:, 3:6]


def _cosine_mean(values):
    """The cosine-weighted mean over the hemisphere, 2 int mu f(mu) dmu, of values on
    MU_GRID (..., N) (the grid's midpoint rule)."""
    return (2.0 * values * MU_GRID).mean(axis=-1)


def oren_nayar_albedo(sigma):
    """(E(mu) on MU_GRID, E_avg, a) of Cycles' Oren-Nayar closure of roughness sigma (the
    Principled BSDF's Diffuse Roughness, the Diffuse BSDF's Roughness): Fujii's improved
    model, a = 1 / (pi + sigma (pi/2 - 2/3)), b = sigma a, E(mu) = pi a + b G(mu) the
    single-scattering albedo of white light arriving at mu, and E_avg = pi a +
    (2 pi - 5.6) / 3 b (``bsdf_oren_nayar_setup``)."""
    s = float(np.clip(sigma, 0.0, 1.0))
    a = 1.0 / (np.pi + s * (np.pi / 2.0 - 2.0 / 3.0))
    b = s * a
    mu = MU_GRID
    sin = np.sqrt(1.0 - mu * mu)
    theta = np.arccos(mu)
    g = sin * (theta - 2.0 / 3.0 - sin * mu) + 2.0 / 3.0 * (sin / mu) * (1.0 - sin ** 3)
    return np.pi * a + b * g, np.pi * a + (2.0 * np.pi - 5.6) / 3.0 * b, a


def _oren_nayar_ms(rho, e_avg):
    """pi Ems / (1 - E_avg) per channel: Cycles' energy-compensation colour
    rho^2 E_avg / ((1 - E_avg)(1 - rho (1 - E_avg)))."""
    rho = np.clip(np.asarray(rho, np.float64).reshape(3), 0.0, 1.0)
    return rho * rho * (e_avg / (1.0 - e_avg)) / (1.0 - rho * (1.0 - e_avg))


def oren_nayar_bounce(rho, sigma):
    """(3, N): the factor on the base colour of the light arriving at mu that Cycles'
    Oren-Nayar closure reflects, E(mu) + rho^2 E_avg / (1 - rho (1 - E_avg)) (1 - E(mu))
    (its single scattering plus the compensation term, integrated over the outgoing
    side); rho the base colour (its mean over a texture). 1 where sigma is 0."""
    e, e_avg, _ = oren_nayar_albedo(sigma)
    if float(sigma) <= 0.0:
        return np.ones((3, _N))
    ms = _oren_nayar_ms(rho, e_avg) * (1.0 - e_avg)
    return e[None, :] + ms[:, None] * (1.0 - e[None, :])


def oren_nayar_reading(rho, sigma):
    """(3, N): Cycles' DIFFUSE bake of an Oren-Nayar surface over E/pi, for light arriving
    at mu: the bake looks along the normal (t = 0), so it reads pi a + pi Ems (1 - E(1))
    (1 - E(mu)) times the irradiance over pi (the base colour cancels against the
    DIFFUSE colour it divides by). None where sigma is 0 (Lambert: 1)."""
    if float(sigma) <= 0.0:
        return None
    e, e_avg, a = oren_nayar_albedo(sigma)
    e_normal = np.pi * a  # E(1): G(1) = 0
    ms = _oren_nayar_ms(rho, e_avg)
    out = np.pi * a + ms[:, None] * (1.0 - e_normal) * (1.0 - e[None, :])
    out.setflags(write=False)
    return out


def coat_transmittance(tint, weight, ior):
    """(3, N): what a coat of Coat Tint ``tint``, Coat Weight ``weight`` and Coat IOR
    ``ior`` lets through to the layers below, seen from mu (Cycles: tint^(1 / cos of the
    refracted ray), mixed with 1 by the weight)."""
    tint = np.clip(np.asarray(tint, np.float64).reshape(-1)[:3], 0.0, None)
    w = float(np.clip(weight, 0.0, 1.0))
    cos_t = np.sqrt(1.0 - (1.0 - MU_GRID ** 2) / (max(float(ior), 1.0) ** 2))
    depth = 1.0 / cos_t
    return (1.0 - w) + w * np.power(tint[:, None], depth[None, :])


def _sheen_rows(roughness):
    """(A_s(mu) on MU_GRID, base factor, s1, R0(mu) on MU_GRID) of a white Sheen of
    Weight 1 at Sheen Roughness ``roughness``, from the measured tables
    (engine/sheen_table.py, benchmarks/sheen_table.py): linear in the roughness between
    its rows, and between its angles linear in mu = cos(theta) of log(value + 1e-4)
    (the sheen rises about exponentially towards grazing: linear in the value itself
    overshoots by ~8 % between 60 and 77 degrees), the most grazing angle's value
    below it."""
    from . import sheen_table as t
    r = float(np.clip(roughness, t.ROUGHNESS[0], t.ROUGHNESS[-1]))
    j = int(np.clip(np.searchsorted(t.ROUGHNESS, r) - 1, 0, len(t.ROUGHNESS) - 2))
    f = (r - t.ROUGHNESS[j]) / (t.ROUGHNESS[j + 1] - t.ROUGHNESS[j])
    mu = np.cos(np.radians(np.asarray(t.THETAS)))[::-1]  # increasing

    def lerp(table):
        row = (1.0 - f) * np.asarray(table[j], np.float64) + f * np.asarray(table[j + 1], np.float64)
        if np.ndim(row) == 0:
            return row
        return np.exp(np.interp(MU_GRID, mu, np.log(row[::-1] + 1e-4))) - 1e-4
    return lerp(t.ALBEDO), float(lerp(t.BASE)), float(lerp(t.NORMAL)), lerp(t.READING)


def sheen_reading(base, weight, roughness, tint=(1.0, 1.0, 1.0), under=None):
    """(3, N): Cycles' DIFFUSE bake of a surface with a Sheen over E/pi, by incidence
    mu: the Sheen is a diffuse closure for Cycles' DIFFUSE pass, so the bake reads
    (b (1 - w m s1) U(mu) + w t s1 R0(mu)) / (b (1 - w m s1) + w t s1) (b the base
    colour, w the Sheen Weight, t its tint, m the tint's largest channel, s1 the sheen's
    albedo seen along the normal, R0 what the bake reads of the sheen alone, U the
    base's own reading: ``under``, 1 for Lambert); None where the Sheen Weight is 0."""
    w = float(np.clip(weight, 0.0, 1.0))
    if w <= 0.0:
        return None
    _, _, s1, r0 = _sheen_rows(roughness)
    b = np.clip(np.asarray(base, np.float64).reshape(3), 0.0, 1.0)[:, None]
    t = np.clip(np.asarray(tint, np.float64).reshape(-1)[:3], 0.0, 1.0)[:, None]
    u = np.ones((3, _N)) if under is None else np.asarray(under, np.float64)
    d = b * (1.0 - w * float(t.max()) * s1)
    top = d * u + w * t * s1 * r0[None, :]
    bottom = d + w * t * s1
    out = np.where(bottom > 1e-9, top / np.maximum(bottom, 1e-9), u)
    out.setflags(write=False)
    return out


def principled_layers(base, roughness, ior, specular_level, specular_tint=(1.0, 1.0, 1.0),
                      coat_weight=0.0, coat_roughness=0.03, coat_ior=1.5,
                      coat_tint=(1.0, 1.0, 1.0), diffuse_roughness=0.0,
                      sheen_weight=0.0, sheen_roughness=0.5, sheen_tint=(1.0, 1.0, 1.0)):
    """The layer row of a dielectric Principled BSDF (metallic 0): its Coat over its
    specular layer over its diffuse base (Lambert, or Oren-Nayar at Diffuse Roughness >
    0); None where it is a plain Lambertian surface (no coat, Specular IOR Level 0, IOR
    1, Diffuse Roughness 0), which traces as before.

    Base: K = K_d(mu) (oren_nayar_bounce; 1 for Lambert) times the cosine-weighted mean
    of the outgoing attenuation (1 - w Ec(mu)) T(mu) (1 - Es(mu)). Specular layer: S +=
    Es(mu) (1 - w Ec(mu)) T(mu). Coat: S += w Ec(mu). Ec, Es: coat_table's E(mu) of the
    coat (Coat IOR, Coat Roughness) and of the specular layer (principled_coat); T:
    coat_transmittance. A Sheen above them all (Sheen Weight w_s, tint t_s) adds
    w_s t_s A_s(mu) and attenuates the rest by 1 - w_s max(t_s) A_s: the base by its
    measured cosine-weighted mean (engine/sheen_table.py), the layers' S at mu.
    ``base``: the base colour (RGB; an image's mean)."""
    spec = principled_coat(roughness, ior, specular_level, specular_tint)
    w = float(np.clip(coat_weight, 0.0, 1.0))
    sigma = float(np.clip(diffuse_roughness, 0.0, 1.0))
    ws = float(np.clip(sheen_weight, 0.0, 1.0))
    if spec is None and w <= 0.0 and sigma <= 0.0 and ws <= 0.0:
        return None
    es = np.zeros(_N) if spec is None else np.asarray(spec[COAT_E])
    if w > 0.0:
        c_ior = max(float(coat_ior), 1.0)
        f0 = ((c_ior - 1.0) / (c_ior + 1.0)) ** 2
        ec = np.zeros(_N) if f0 <= 0.0 else np.asarray(coat_table(
            round(c_ior, 9), round(f0, 9), round(max(float(coat_roughness) ** 2, 1e-4), 9))[COAT_E])
        through = (1.0 - w * ec)[None, :] * coat_transmittance(coat_tint, w, c_ior)
    else:
        ec = np.zeros(_N)
        through = np.ones((3, _N))
    k = oren_nayar_bounce(base, sigma) * _cosine_mean(through * (1.0 - es)[None, :])[:, None]
    s = es[None, :] * through + (w * ec)[None, :]
    if ws > 0.0:
        a_s, base_factor, _, _ = _sheen_rows(sheen_roughness)
        tint = np.clip(np.asarray(sheen_tint, np.float64).reshape(-1)[:3], 0.0, 1.0)
        m = float(tint.max())
        k = k * (1.0 - ws * m * (1.0 - base_factor))
        s = s * (1.0 - ws * m * a_s)[None, :] + ws * tint[:, None] * a_s[None, :]
    return layer_row(k, s)


def oren_nayar_row(rho, sigma):
    """TraceScene.oren's row of an Oren-Nayar base: (sigma, pi Ems / (1 - E_avg)... per
    channel), i.e. [sigma, m_r, m_g, m_b] with m = _oren_nayar_ms (rho its base colour,
    an image's mean); None where sigma is 0."""
    if float(sigma) <= 0.0:
        return None
    _, e_avg, _ = oren_nayar_albedo(sigma)
    return np.concatenate([[float(np.clip(sigma, 0.0, 1.0))], _oren_nayar_ms(rho, e_avg)])


def _oren_nayar_e(mu, a, b):
    mu = np.clip(mu, 1e-6, 1.0)
    sin = np.sqrt(1.0 - mu * mu)
    g = sin * (np.arccos(mu) - 2.0 / 3.0 - sin * mu) + 2.0 / 3.0 * (sin / mu) * (1.0 - sin ** 3)
    return np.pi * a + b * g


def oren_nayar_redirect(rows, mu_l, mu_v, cos_lv):
    """(k, 3): the weight that turns a cosine-distributed reflection into Cycles'
    Oren-Nayar one, for light arriving from l (n.l = mu_l) leaving towards v (n.v = mu_v,
    l.v = cos_lv), each (k,), on the rows (k, 4) of oren_nayar_row: pi f(v, l) / A(mu_l)
    with A the closure's albedo at mu_l, so its mean over cosine-distributed v is 1 and
    the photons' flux is unchanged on average while its direction follows the lobe
    (more light back towards the source at high roughness)."""
    sigma = rows[:, 0]
    a = 1.0 / (np.pi + sigma * (np.pi / 2.0 - 2.0 / 3.0))
    b = sigma * a
    e_avg = np.pi * a + (2.0 * np.pi - 5.6) / 3.0 * b
    t = cos_lv - mu_l * mu_v
    t = np.where(t > 0.0, t / np.maximum(np.maximum(mu_l, mu_v), 1e-6), t)
    e_l, e_v = _oren_nayar_e(mu_l, a, b), _oren_nayar_e(mu_v, a, b)
    ms = rows[:, 1:4]
    f = (np.pi * (a + b * t))[:, None] + ms * ((1.0 - e_v) * (1.0 - e_l))[:, None]
    albedo = e_l[:, None] + ms * ((1.0 - e_avg) * (1.0 - e_l))[:, None]
    return f / np.maximum(albedo, 1e-9)
