"""The final gather through the glossy lobe for ``specular = 'VIEW'`` (issue 11): Jensen's
one-bounce final gather restricted to a texel's microfacet lobe, for lobes too sharp for
the photon directions the reservoirs hold.

Per glossy texel p, eye direction v: S directions l are drawn from the GGX distribution
of visible normals (Heitz 2018: h ~ D_v(h), l = reflect(-v, h)), for which

    f_spec(l, v) cos(l) / pdf(l) = F(v.h) G1(l)

(separable Smith G = G1(v) G1(l)), so L_spec(p) = 1/S sum_s F G1(l_s) L(hit_s -> p). The
rays are cast with the bake's tracer (``raycast.caster``); the radiance leaving a hit is
the bake's own lightmap there: kd (1 - F_d) E / pi, E the hit surface's gathered (and
denoised) irradiance plus its direct irradiance, looked up bilinearly within the hit's
chart through its triangle's lightmap UVs, kd the hit's albedo (its texture too).

What a ray counts:
- a miss (the World) or an emitter that is not baked: nothing (that light is the DIRECT
  glossy term; the lightmap holds the indirect one, as Cycles' Glossy Indirect pass);
- the front of a baked diffuse or dielectric surface: its lightmap radiance (a
  dielectric's own small specular lobe left out);
- anything else (an unbaked mesh, a back face, a metal or Glossy BSDF whose light
  depends on the direction it is seen from): the ``fallback`` share, which the caller
  fills with the reservoir estimate.

This module never imports bpy.
"""
import numpy as np

from . import photon_tracing as pt
from . import raycast
from .ggx import lobe_weight, sample_vndf

# Rays per glossy texel (measured on the Cornell box's metal floor, roughness 0.3, 32^2:
# see README, Specular (View)).
SAMPLES = 64
CHUNK = 1 << 17  # rays cast per batch (bounds the memory of one call)
# A hit surface reflects through the lightmap when its diffuse lobe dominates; metals
# (metallic above this) and Glossy BSDFs are looked up nowhere (fallback).
METALLIC_LOOKUP = 0.5


class Radiance:
    """The radiance leaving the baked surfaces, from their lightmaps. ``images``: per
    lightmap image (tscene.tri_image) a dict with ``irradiance`` (H, W, 3) E at each
    texel (indirect + direct), ``surface_id`` (H, W), ``valid`` (H, W) bool or None.
    ``tri_material`` (T,) the material index of every traced triangle, ``brdfs`` the
    view_gather.Brdf per material, ``emitting`` (materials,) bool."""

    def __init__(self, tscene, images, tri_material, brdfs, emitting):
        self.scene = tscene
        self.images = images
        self.table = pt._hit_table(tscene)
        self.tri_image = np.asarray(tscene.tri_image)
        self.tri_chart = np.asarray(tscene.tri_chart) if tscene.tri_chart is not None \
            else np.zeros(len(self.tri_image), np.int64)
        self.tri_material = np.asarray(tri_material, np.int64)
        kind = np.array([b.kind for b in brdfs])
        metallic = np.array([float(b.metallic) if b.kind == "PRINCIPLED" else 0.0 for b in brdfs])
        self.metallic = metallic
        self.lookup = (kind != "GLOSSY") & (metallic <= METALLIC_LOOKUP)
        self.fd = [_dielectric(b) for b in brdfs]
        self.emitting = np.asarray(emitting, bool)

    def at(self, tri, points, wo):
        """(L (k, 3) toward wo, fallback (k,) bool) at hits ``points`` on ``tri`` (-1 =
        miss), wo the unit direction from the hit back to the texel."""
        k = tri.shape[0]
        out = np.zeros((k, 3))
        fallback = np.zeros(k, bool)
        hit = np.flatnonzero(tri >= 0)
        if not hit.size:
            return out, fallback
        t = tri[hit]
        mat = self.tri_material[t]
        cos_out = np.einsum("ij,ij->i", self.table.normal[t], wo[hit])
        image = self.tri_image[t]
        baked = (image >= 0) & (cos_out > 0)
        fallback[hit] = ~(baked & self.lookup[mat]) & ~((image < 0) & self.emitting[mat])
        sel = np.flatnonzero(baked & self.lookup[mat])
        if not sel.size:
            return out, fallback
        t, p, mat = t[sel], points[hit[sel]], mat[sel]
        _, b1, b2 = pt._barycentric(self.table, t, p)
        uvt = self.table.uv[t]
        uv = uvt[:, 0:2] + b1[:, None] * uvt[:, 2:4] + b2[:, None] * uvt[:, 4:6]
        e = np.zeros((sel.size, 3))
        found = np.zeros(sel.size, bool)
        for ii in np.unique(image[sel]):
            s = np.flatnonzero(image[sel] == ii)
            e[s], found[s] = _bilinear(self.images[int(ii)], uv[s], self.tri_chart[t[s]])
        albedo, _ = pt._albedo(self.scene, t, p, self.table)
        kd = albedo * (1.0 - self.metallic[mat])[:, None]
        for m in np.unique(mat):
            s = np.flatnonzero(mat == m)
            fd0, fd90 = self.fd[int(m)]
            c = np.clip(1.0 - cos_out[sel[s]], 0.0, 1.0) ** 5
            kd[s] *= 1.0 - (fd0 + (fd90 - fd0) * c[:, None])
        out[hit[sel]] = np.where(found[:, None], kd * e / np.pi, 0.0)
        fallback[hit[sel[~found]]] = True
        return out, fallback


def _dielectric(brdf):
    """(F0, F90) of the dielectric Fresnel that dims a material's diffuse lobe."""
    from ..gpu_passes.view_gather import _lobe

    lobe = _lobe(brdf)
    return lobe[1], lobe[6]


def _bilinear(image, uv, chart):
    """(E (k, 3), found (k,)) at lightmap UVs: the four nearest texel centres weighted
    bilinearly, only those of the hit's own chart (and valid), renormalised."""
    e_map = image["irradiance"]
    sid = image["surface_id"]
    valid = image.get("valid")
    h, w = sid.shape
    x = uv[:, 0] * w - 0.5
    y = uv[:, 1] * h - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    num = np.zeros((uv.shape[0], 3))
    den = np.zeros(uv.shape[0])
    for dy, dx, wgt in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)),
                        (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = np.clip(x0 + dx, 0, w - 1), np.clip(y0 + dy, 0, h - 1)
        ok = sid[yi, xi] == chart
        if valid is not None:
            ok &= valid[yi, xi]
        wgt = np.where(ok, wgt + 1e-6, 0.0)  # a texel of the chart counts even at weight 0
        num += wgt[:, None] * e_map[yi, xi]
        den += wgt
    found = den > 0
    return num / np.where(found, den, 1.0)[:, None], found


def gather(tscene, radiance, points, normals, view, f0, f90, alpha, samples, seed, key=0):
    """The final gather through the lobe of ``points`` (m, 3) with unit ``normals`` and
    eye directions ``view`` (m, 3), lobes f0, f90 (m, 3), alpha (m,): (L_spec (m, 3)
    from the rays that found a lightmap, fallback (m, 3): the share of the lobe's weight
    F G1 the caller fills with its own estimate, weight (m, 3): the lobe's mean weight,
    its directional albedo). Stratified in (u1, u2) (a sqrt(S) x sqrt(S) jittered grid),
    deterministic for ``seed`` and ``key`` (the lightmap's index)."""
    m = points.shape[0]
    side = int(np.ceil(np.sqrt(samples)))
    samples = side * side
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(1 << 23, int(key))))
    eps = pt.EPS_RELATIVE * float(tscene.scene_radius)
    cast = raycast.caster(tscene).cast
    total = np.zeros((m, 3))
    lost = np.zeros((m, 3))
    weight = np.zeros((m, 3))
    cell = np.arange(samples)
    per = max(CHUNK // samples, 1)
    for lo in range(0, m, per):
        idx = np.repeat(np.arange(lo, min(lo + per, m)), samples)
        j = np.tile(cell, idx.size // samples)
        u1 = (j // side + rng.random(idx.size)) / side
        u2 = (j % side + rng.random(idx.size)) / side
        n, v = normals[idx], view[idx]
        l, h = sample_vndf(v, n, alpha[idx], u1, u2)
        wgt = lobe_weight(l, v, h, n, f0[idx], f90[idx], alpha[idx])
        go = np.flatnonzero(wgt.max(axis=1) > 0)
        origins = points[idx[go]] + n[go] * eps
        tri, dist = cast(origins, l[go])
        lum, fb = radiance.at(tri, origins + l[go] * dist[:, None], -l[go])
        contrib = np.zeros((idx.size, 3))
        contrib[go] = wgt[go] * lum
        share = np.zeros((idx.size, 3))
        share[go[fb]] = wgt[go[fb]]
        for acc, val in ((total, contrib), (lost, share), (weight, wgt)):
            acc[lo:lo + idx.size // samples] += val.reshape(-1, samples, 3).sum(axis=1)
    return total / samples, lost / samples, weight / samples


def reservoir_noise(alpha, nv, photons):
    """The relative noise the reservoir estimate of a GGX lobe (alpha, at n.v) is
    expected to have from ``photons`` reservoir photons under uniform light (cosine-
    distributed directions of equal power): sqrt((E[f^2] / E[f]^2 - 1) / N), f the
    lobe's D G / (4 n.l n.v), E over the cosine distribution (by quadrature)."""
    from ..gpu_passes.view_gather import ggx_specular

    grid = 64
    mu = (np.arange(grid) + 0.5) / grid
    ph = (np.arange(2 * grid) + 0.5) / (2 * grid) * 2 * np.pi
    mm, pp = np.meshgrid(mu, ph, indexing="ij")
    s = np.sqrt(1 - mm * mm)
    l = np.stack([s * np.cos(pp), s * np.sin(pp), mm], -1).reshape(-1, 3)
    cos = mm.reshape(-1) / np.pi  # cosine pdf x the cell's (d mu d phi) / total, below
    out = np.empty(np.shape(nv))
    for i, c in enumerate(np.asarray(nv, np.float64).reshape(-1)):
        c = float(np.clip(c, 0.02, 1.0))
        v = np.broadcast_to([np.sqrt(1 - c * c), 0.0, c], l.shape)
        f = ggx_specular(l, v, np.broadcast_to([0, 0, 1.0], l.shape), np.ones(3), np.ones(3),
                         np.full(l.shape[0], float(alpha)))[:, 0]
        w = cos / cos.sum()
        ef, ef2 = (w * f).sum(), (w * f * f).sum()
        out.reshape(-1)[i] = np.sqrt(max(ef2 / max(ef * ef, 1e-300) - 1.0, 0.0) / max(photons, 1))
    return out
