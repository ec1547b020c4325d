"""Photon tracing on the CPU: photons from every light and emitting mesh, traced through
the scene's triangles, diffusely reflected with Russian roulette (through their GGX
lobe off metals and glossy surfaces in specular 'VIEW' bakes: ``TraceScene.lobes``,
``ggx.bounce``), and binned into the texels of the lightmap images they land on (the
paper's first pass).

Also the direct term for the 'FULL' lighting mode (next-event estimation at texel
positions with shadow rays).

Every ray goes through ``raycast.caster(scene)``: Embree (embreex, batched) or the
mathutils BVHTree the caller (the Blender adapter) builds and passes in
(``TraceScene.tracer``). Only the cast differs between them: the estimator, the random
numbers and the binning are the same code. This module never imports bpy. Everything
but the cast is vectorised numpy per batch of photons.
"""
import time
from dataclasses import dataclass, field

import numpy as np

from . import allocator
from . import lights as _lights
from . import directional as _directional
from . import ggx as _ggx
from . import photon_dirs as _dirs
from . import photon_sums
from . import raycast as _raycast
from .errors import BakeCancelled

CHUNK = 1 << 16
# Ray origins are pushed off the surface by this fraction of the scene radius: relative,
# so a scene modelled at 1e-4 m behaves like one at 1e5 m (float32 BVH precision is
# ~6e-8 of the coordinates, well below it).
EPS_RELATIVE = 1e-6


@dataclass
class TraceScene:
    """Everything the tracer needs, as arrays over ALL visible triangles (T of them;
    the triangle index of bvh.ray_cast and of Embree is the row). tri_normals: unit geometric normals (the front
    side is the side they point to). tri_texture: -1 or an index into textures ((h, w, 3)
    float32 linear albedo images, row 0 at v = 0) sampled nearest with wrap at
    tri_texture_uv; albedo = texture * tri_albedo. tri_image: lightmap image index or -1
    (not baked); image_sizes: (W, H) per lightmap image."""
    bvh: object
    tri_positions: np.ndarray
    tri_normals: np.ndarray
    tri_albedo: np.ndarray
    tri_image: np.ndarray
    tri_lightmap_uv: np.ndarray
    image_sizes: list
    scene_center: np.ndarray
    scene_radius: float
    tri_texture: np.ndarray = None
    textures: list = field(default_factory=list)
    tri_texture_uv: np.ndarray = None
    # Texels shared by UV islands (islands that touch, overlaps): tri_chart (T,) is the
    # island (surface id) of every triangle, texel_owner per image the (H, W) surface id
    # that owns each texel (TexelMaps.surface_id). A photon is binned only where its
    # triangle's island owns the texel, as the area map counts only the owner's area.
    # None: every hit is binned (one island per texel).
    tri_chart: np.ndarray = None
    texel_owner: list = None
    # Which ray caster traces (engine/raycast.py): 'AUTO' (Embree where embreex
    # loads, else the BVHTree), 'EMBREE' or 'BVHTREE'. bvh is needed by 'BVHTREE' (and by
    # the invalid-texel test's nearest-point queries); Embree builds its own scene from
    # tri_positions, in each process.
    tracer: str = "AUTO"
    # specular 'VIEW': (materials, ggx.LOBE_COLUMNS) microfacet lobe per material
    # (ggx.lobe_table) and tri_material (T,) the row of every triangle, so photons
    # reflect off metals and glossy surfaces through their lobe; None: every surface
    # reflects diffusely (always with specular 'DIFFUSE').
    lobes: np.ndarray = None
    tri_material: np.ndarray = None
    # (T,) bool: the triangle's material emits (a mesh light; both its sides emit, as in
    # Cycles). The invalid-texel test does not count its back as the inside of anything.
    tri_emitting: np.ndarray = None
    # (T,) transmission per triangle, None: all opaque. A photon passes straight on
    # with that probability (glass as a thin pane: no refraction, no Fresnel
    # reflection), tinted by the albedo; the others reflect off the surface. Light
    # through glass is indirect, as on Cycles' paths (a transmission bounce).
    tri_passing: np.ndarray = None
    # Alpha cutouts (engine/cutout.py's Cutout): every ray passes straight through a
    # triangle where it is transparent; None: every triangle is opaque.
    cutout: object = None
    # The Principled BSDF's layers (ggx layer rows, (C, 2, 3, N): its Coat, specular
    # layer and Oren-Nayar base, ggx.principled_layers) and tri_coat (T,) every
    # triangle's row (-1: none). A photon hitting a layered triangle at incidence mu
    # reflects base K(mu) + S(mu) (base: the albedo, texture applied), diffusely;
    # None: every surface reflects its albedo.
    coats: np.ndarray = None
    tri_coat: np.ndarray = None
    # Where Cycles' DIFFUSE bake does not read E/pi (an Oren-Nayar base: it looks along
    # the normal, ggx.oren_nayar_reading): (R, 3, N) the factor on a deposit arriving at
    # mu, and tri_reading (T,) every triangle's row (-1: none).
    readings: np.ndarray = None
    tri_reading: np.ndarray = None
    # Oren-Nayar bases (ggx.oren_nayar_row, (O, 4)) and tri_oren (T,) every triangle's
    # row (-1: none): their diffuse reflections leave along Cycles' lobe
    # (_oren_redirect) instead of the cosine.
    oren: np.ndarray = None
    tri_oren: np.ndarray = None
    # (T,) the object of every triangle (an index into object_names), for light linking
    # (lights.link_masks); None: one object.
    tri_object: np.ndarray = None
    object_names: list = None
    # (T,) the share of a bounce a Translucent BSDF sends through (MaterialInfo.
    # translucency): a surviving photon goes on diffusely into the far hemisphere with
    # that probability; None: every surface reflects.
    tri_translucent: np.ndarray = None
    # Normal maps (engine/normal_maps.py): (T,) the row of every triangle in
    # ``normal_maps`` (-1: none), the rows (image (h, w, 3), strength, Bump Map
    # Correction on), and per triangle
    # corner the map's UV, tangent, bitangent sign and smooth normal (T, 3, 9) float32.
    # A photon reflecting off the front of such a triangle carries the irradiance about
    # the bent normal it stands for (_bent_bounce), as Cycles' diffuse BSDF with that
    # normal reflects; None: no normal maps.
    tri_normal_map: np.ndarray = None
    normal_maps: list = None
    tri_normal_frames: np.ndarray = None


@dataclass
class TraceResult:
    flux: list             # (H, W, 3) float64 per lightmap image: summed photon flux per texel
    photons_emitted: int
    rays_cast: int
    deposits: int
    emitted_flux: np.ndarray  # (3,) total flux of all sources, watts
    skipped: list          # names of sources with zero flux
    seconds: float
    processes: int = 1     # worker processes that traced
    tracer: str = ""       # the ray caster that traced: 'EMBREE' or 'BVHTREE'
    # The photons split into two independent halves (even / odd index within each chunk):
    # flux_a[i] is the part of flux[i] that half A deposited (float32: it only serves the
    # noise estimate, where a relative 1e-7 is far below the noise), photons_a how many
    # of the photons_emitted were in half A. flux - flux_a is half B.
    flux_a: list = None
    photons_a: int = 0
    # (H, W) float64 per image: the sum of the squared luminance of the photons binned
    # in each texel, the second moment the adaptive kernel reads its noise from.
    flux_sq: list = None
    # Seconds the chunks took in the processes that traced them (summed over processes),
    # and the part of it spent casting rays (raycast): where the time goes.
    chunk_seconds: float = 0.0
    cast_seconds: float = 0.0
    # The energy account per bounce k = 0..max_bounces (rows; rgb watts, summed over the
    # chunks in chunk order like the maps): deposited_by_bounce[k] the flux deposited into
    # the lightmaps at the k-th hit (k = 0: the photons' first hit, deposited only with
    # store_first_hit), reflected_by_bounce[k] the flux the photons hitting a surface
    # there carry on (flux x albedo: the expectation of what survives the roulette). The
    # last row of reflected_by_bounce is the flux the cap cut (``cut_flux``).
    deposited_by_bounce: np.ndarray = None
    reflected_by_bounce: np.ndarray = None
    # Photon directions per texel (photon_dirs.DirectionMaps per image), or None where
    # the trace collected none (every baked material diffuse, or specular 'DIFFUSE').
    dirs: list = None
    # Directional lightmaps (engine/directional.py): per image (H, W, 3, 3) the deposits'
    # flux-weighted direction sums, and the first hits' (lighting FULL); None: not kept.
    dir_sums: list = None
    first_dir_sums: list = None
    # trace(sparse=True): per image (texels, flux, flux_a, flux_sq) over the texels the
    # photons touched (photon_sums.PhotonSums.touched), and flux / flux_a / flux_sq None.
    touched: list = None
    # True where the forked workers stopped answering (STALL_SECONDS) and the photons
    # were traced again in the calling process.
    stalled: bool = False

    @property
    def cut_flux(self):
        """(3,) watts the photons still alive at max_bounces would have carried on."""
        if self.reflected_by_bounce is None:
            return np.zeros(3)
        return np.asarray(self.reflected_by_bounce[-1], dtype=np.float64)

    @property
    def deposited_flux(self):
        """(3,) watts deposited into the lightmaps (the sum of the maps)."""
        if self.deposited_by_bounce is None:
            return np.zeros(3)
        return np.asarray(self.deposited_by_bounce, dtype=np.float64).sum(axis=0)

    def energy_cut(self):
        """Estimated fraction of the lightmaps' light that the max_bounces cap cut off:
        F / (D + F), luminance, with D the flux deposited and F the deposits the cut flux
        C would still have made.

        F is a geometric extrapolation from the path itself. Flight j (j = 1..B, B the
        cap) carries the flux R[j-1] reflected at bounce j-1; the whole path measures
        per flight q = sum R[j] / sum R[j-1] (flux carried on per flux carried in:
        albedo times the part that hits a surface) and g = sum D[j] / sum R[j-1] (flux
        deposited per flux carried in). The cut flux C = R[B] would deposit
        C g (1 + q + q^2 + ...) = C g / (1 - q); q >= 1 (albedo 1 in a closed room: the
        path never fades) gives 1.

        In the closed diffuse sphere R[k] = rho^(k+1) Phi and D[k] = rho^k Phi (k >= 1),
        so q = rho, g = 1 and the fraction is rho^B, the exact share of the indirect
        light E_ind = Phi/A rho/(1 - rho) beyond bounce B (in any closed room of uniform
        albedo baked whole, too). Elsewhere it is an estimate (q and g are flux-weighted
        over the path, so the first flights count most), and 0 when no photon reached
        the cap."""
        if self.reflected_by_bounce is None or self.deposited_by_bounce is None:
            return 0.0
        weights = np.asarray(_lights.LUMINANCE, dtype=np.float64)
        r = np.asarray(self.reflected_by_bounce, dtype=np.float64) @ weights
        d = np.asarray(self.deposited_by_bounce, dtype=np.float64) @ weights
        cut, carried_in = r[-1], r[:-1].sum()
        if cut <= 0 or carried_in <= 0:
            return 0.0
        q = r[1:].sum() / carried_in
        future_per_cut = d[1:].sum() / carried_in  # g
        if future_per_cut <= 0:
            return 0.0
        if q >= 1.0:
            return 1.0
        future = cut * future_per_cut / (1.0 - q)
        return float(future / (d.sum() + future))


@dataclass
class _HitTable:
    """What a hit needs of its triangle, per triangle (T rows), each a contiguous array so
    that one gather per bounce gives contiguous (k, ...) arrays: the barycentrics of a
    point p are b1 = p . g1 + c[:, 0], b2 = p . g2 + c[:, 1] (its projection onto the
    triangle's plane, g1 and g2 the dual edge vectors from the edges' Gram matrix);
    survive the roulette survival probability min(1, largest albedo channel) where no
    texture modulates the albedo; uv the lightmap UV of corner 0 and the UV edges to
    corners 1 and 2 (T, 6). Layers (TraceScene.coats): ``albedo`` holds base x K on the
    triangles whose row's K is the same at every incidence (no Oren-Nayar base: the
    Principled default), and their grey S is looked up from ``layer_s`` (C, N) alone
    (``layer_fast`` (C,) marks those rows); ``layer_flat`` is every row as
    (C x N, 6) for ggx.layer_lookup."""
    normal: np.ndarray
    g1: np.ndarray
    g2: np.ndarray
    c: np.ndarray
    albedo: np.ndarray
    survive: np.ndarray
    uv: np.ndarray
    layer_fast: np.ndarray = None
    layer_s: np.ndarray = None
    layer_flat: np.ndarray = None


def _hit_table(scene):
    """The scene's _HitTable, built once per TraceScene (before the workers fork, which
    inherit it)."""
    table = scene.__dict__.get("_hit_table")
    if table is not None:
        return table
    tri = np.asarray(scene.tri_positions, dtype=np.float64).reshape(-1, 3, 3)
    v0 = tri[:, 0]
    e0 = tri[:, 1] - v0
    e1 = tri[:, 2] - v0
    d00 = np.einsum("ij,ij->i", e0, e0)
    d01 = np.einsum("ij,ij->i", e0, e1)
    d11 = np.einsum("ij,ij->i", e1, e1)
    den = d00 * d11 - d01 * d01
    den = np.where(den != 0, den, 1.0)[:, None]
    g1 = (d11[:, None] * e0 - d01[:, None] * e1) / den
    g2 = (d00[:, None] * e1 - d01[:, None] * e0) / den
    # A copy: the scene's own array stays the base colour (a second TraceScene sharing
    # it, as dataclasses.replace makes, must not scale it twice).
    albedo = np.array(np.asarray(scene.tri_albedo, dtype=np.float64).reshape(-1, 3))
    layers = {}
    if scene.coats is not None:
        rows = np.asarray(scene.coats, dtype=np.float64)
        k, s = rows[:, _ggx.LAYER_K], rows[:, _ggx.LAYER_S]
        fast = (np.ptp(k, axis=2).max(axis=1) == 0) & (np.ptp(s, axis=1).max(axis=1) == 0)
        row = np.asarray(scene.tri_coat)
        on = np.flatnonzero(row >= 0)
        on = on[fast[row[on]]]
        albedo[on] *= k[row[on], :, 0]
        layers = dict(layer_fast=fast, layer_s=np.ascontiguousarray(s[:, 0, :]),
                      layer_flat=np.ascontiguousarray(np.moveaxis(rows, 3, 1)).reshape(-1, 6))
    uv = np.asarray(scene.tri_lightmap_uv, dtype=np.float64).reshape(-1, 3, 2)
    table = _HitTable(
        normal=np.ascontiguousarray(np.asarray(scene.tri_normals, dtype=np.float64).reshape(-1, 3)),
        g1=np.ascontiguousarray(g1), g2=np.ascontiguousarray(g2),
        c=np.ascontiguousarray(np.stack([-_dot(v0, g1), -_dot(v0, g2)], axis=1)),
        albedo=albedo, survive=np.minimum(1.0, albedo.max(axis=1)),
        uv=np.ascontiguousarray(np.concatenate([uv[:, 0], uv[:, 1] - uv[:, 0],
                                                uv[:, 2] - uv[:, 0]], axis=1)), **layers)
    scene.__dict__["_hit_table"] = table
    return table


def _dot(a, b):
    """Row-wise dot products of two (k, 3) arrays, column by column (numpy's einsum, and
    any broadcast over a 3-wide last axis, loops 3 elements at a time: 3-4x slower)."""
    out = a[:, 0] * b[:, 0]
    out += a[:, 1] * b[:, 1]
    out += a[:, 2] * b[:, 2]
    return out


def _scale_rows(a, s, out=None, divide=False):
    """a * s[:, None] (or a / s[:, None]) of a (k, c) array and a (k,) one, column by
    column (see _dot); ``out`` may be ``a`` itself."""
    if out is None:
        out = np.empty(a.shape)
    op = np.divide if divide else np.multiply
    for c in range(a.shape[1]):
        op(a[:, c], s, out=out[:, c])
    return out


def _rows(a, idx):
    """a[idx] for a 2-D array and integer indices: ``take`` along axis 0 is 4-7x faster
    than fancy indexing of rows in numpy 1.26 (same result)."""
    return a.take(idx, axis=0)


def _barycentric(table, tri, p):
    """Barycentric coordinates (b0, b1, b2), three (k,) arrays, of points p (k, 3)
    projected onto the triangles tri (k,), clamped into the triangle (hits land a float32
    hair outside) and renormalised there; inside, b0 + b1 + b2 = 1 already."""
    c = _rows(table.c, tri)
    b1 = _dot(p, _rows(table.g1, tri))
    b1 += c[:, 0]
    b2 = _dot(p, _rows(table.g2, tri))
    b2 += c[:, 1]
    b0 = 1.0 - b1
    b0 -= b2
    out = np.flatnonzero((b0 < 0) | (b1 < 0) | (b2 < 0))
    if out.size:
        x0, x1, x2 = (np.maximum(b[out], 0.0) for b in (b0, b1, b2))
        total = x0 + x1 + x2
        total[total <= 0] = 1.0
        b0[out], b1[out], b2[out] = x0 / total, x1 / total, x2 / total
    return b0, b1, b2


_N_MU = _ggx.MU_GRID.size


def _texel_index(uv, width, height):
    x = np.minimum(np.maximum(np.floor(uv[:, 0] * width), 0), width - 1).astype(np.int64)
    y = np.minimum(np.maximum(np.floor(uv[:, 1] * height), 0), height - 1).astype(np.int64)
    y *= width
    y += x
    return y


def _albedo(scene, tri, p, table, cos_in=None):
    """(albedo (k, 3), roulette survival probability (k,)) at the hits p (k, 3) on tri,
    arriving at cos_in = direction . normal (k,); None (the final gather of specular
    'VIEW', whose scenes have no coats): the base only."""
    albedo = _rows(table.albedo, tri)
    if scene.coats is not None and cos_in is not None:
        return _coated(scene, tri, p, table, cos_in, albedo)
    if scene.tri_texture is None or not scene.textures:
        return albedo, table.survive.take(tri)
    return _textured(scene, tri, p, table, albedo)


def _coated(scene, tri, p, table, cos_in, albedo):
    """_albedo where some triangles have Principled layers (TraceScene.coats): the
    base, texture applied, times K(mu) plus S(mu) at the incidence mu = |cos_in|
    (linear on ggx.MU_GRID); Russian roulette on that."""
    if scene.tri_texture is not None and scene.textures:
        albedo, _ = _textured(scene, tri, p, table, albedo)
    else:
        albedo = np.array(albedo, dtype=np.float64)
    row = np.asarray(scene.tri_coat).take(tri)
    c = np.flatnonzero(row >= 0)
    if c.size:
        r = row.take(c)
        fast = table.layer_fast.take(r)
        if fast.all():  # base x K already in the table: add the grey S at mu
            albedo[c] += _ggx.coat_lookup(table.layer_s, r, np.abs(cos_in.take(c)), _N_MU)[:, None]
        else:
            f = np.flatnonzero(fast)
            if f.size:
                albedo[c[f]] += _ggx.coat_lookup(table.layer_s, r[f], np.abs(cos_in.take(c[f])),
                                                 _N_MU)[:, None]
            g = np.flatnonzero(~fast)
            k, s = _ggx.layer_lookup(None, r[g], np.abs(cos_in.take(c[g])), flat=table.layer_flat)
            k *= albedo[c[g]]
            k += s
            albedo[c[g]] = k
    survive = np.maximum(np.maximum(albedo[:, 0], albedo[:, 1]), albedo[:, 2])
    return albedo, np.minimum(1.0, survive, out=survive)


def _textured(scene, tri, p, table, albedo):
    """_albedo's albedo times the triangles' textures, and its survival probability."""
    tex = np.asarray(scene.tri_texture)[tri]
    for ti in np.unique(tex[tex >= 0]):
        sel = np.flatnonzero(tex == ti)
        image = scene.textures[int(ti)]
        h, w = image.shape[:2]
        bary = np.stack(_barycentric(table, tri[sel], _rows(p, sel)), axis=1)
        uv = np.einsum("ij,ijk->ik", bary, np.asarray(scene.tri_texture_uv, dtype=np.float64)[tri[sel]])
        uv = uv - np.floor(uv)  # wrap (REPEAT), like Blender's image texture default
        x = np.minimum((uv[:, 0] * w).astype(np.int64), w - 1)
        y = np.minimum((uv[:, 1] * h).astype(np.int64), h - 1)
        albedo[sel] *= image[y, x, :3]
    survive = np.maximum(np.maximum(albedo[:, 0], albedo[:, 1]), albedo[:, 2])
    return albedo, np.minimum(1.0, survive, out=survive)


def _cast_all(bvh, origins, directions):
    """One BVHTree.ray_cast per ray (raycast.BVHTreeCaster): hit triangle (-1 = miss) and
    distance."""
    return _raycast.BVHTreeCaster(bvh).cast(origins, directions)


def _sources(scene, lights, emitters, daylight=None):
    """(name, flux (3,), sampler(n, rng)) per light and emitter; with ``daylight``
    (world_light.Daylight) the World, and the suns it takes over, as its sources (disc
    photons aimed at the baked objects, portals)."""
    eps = EPS_RELATIVE * float(scene.scene_radius)
    center = np.asarray(scene.scene_center, dtype=np.float64)
    radius = float(scene.scene_radius)
    out = []
    if daylight is not None:
        lights = [l for l in lights if not daylight.handles(l)]
        out.extend(daylight.sources(scene))
    names = scene.object_names if scene.object_names is not None else [""]
    for light in lights:
        out.append((light.name, _lights.emitted_flux(light, center, radius),
                    _LightSampler(light, center, radius, names)))
    for em in emitters:
        out.append((em.name, _lights.emitter_flux(em), _EmitterSampler(em, eps, names)))
    return out


class _EmitterSampler:
    """An emitting mesh's photons (lights.sample_emitter_photons); ``links`` as
    _LightSampler's, from the mesh object's light linking."""
    soft_r2 = 0.0

    def __init__(self, emitter, eps, object_names=("",)):
        self.emitter, self.eps = emitter, eps
        self.links = _lights.link_masks(emitter, object_names)

    def __call__(self, n, rng):
        return _lights.sample_emitter_photons(self.emitter, n, rng, self.eps)


class _LightSampler:
    """A light's photons, ``sampler(n, rng)`` -> (origins, directions, flux);
    ``soft_r2``: r^2 of a Soft Falloff lamp (lights.soft_r2), whose photons' first hit
    the tracer weights by lights.soft_falloff_weight; 0 for every other light."""

    def __init__(self, light, center, radius, object_names=("",)):
        self.light, self.center, self.radius = light, center, radius
        self.soft_r2 = _lights.soft_r2(light)
        # (receive, block) per object where light linking or Shadow off applies
        # (lights.link_masks): its photons' first line is walked (_first_lines).
        self.links = _lights.link_masks(light, object_names)

    def __call__(self, n, rng):
        return _lights.sample_photons(self.light, n, rng, self.center, self.radius)


def _emit_chunk(sources, counts, starts, lo, hi, rng):
    """Photons with global indices [lo, hi): each source emits its share of that range,
    scaled so a source's photons together carry its flux. Returns (origins, directions,
    flux, soft_r2, links): soft_r2 per photon (r^2 of a Soft Falloff lamp, else 0), or
    None where no photon of the chunk comes from such a lamp; links: (per photon the
    index of its light's (receive, block) masks in a list, -1 for a plain light; the
    list), or None where every photon's light is plain."""
    o, d, f, r2, link, masks = [], [], [], [], [], []
    for (name, _, sampler), count, start in zip(sources, counts, starts):
        a, b = max(lo, start), min(hi, start + count)
        if b <= a:
            continue
        oo, dd, ff = sampler(b - a, rng)
        o.append(oo)
        d.append(dd)
        f.append(ff * ((b - a) / count))
        r2.append(np.full(b - a, float(getattr(sampler, "soft_r2", 0.0))))
        masks_of = getattr(sampler, "links", None)
        if masks_of is not None:
            masks.append(masks_of)
        link.append(np.full(b - a, len(masks) - 1 if masks_of is not None else -1, np.int64))
    if not o:
        z = np.zeros((0, 3))
        return z, z, z, None, None
    r2, link = np.concatenate(r2), np.concatenate(link)
    r2 = r2 if (r2 > 0).any() else None
    links = (link, masks) if masks else None
    if len(o) == 1:
        return o[0], d[0], f[0], r2, links
    return np.concatenate(o), np.concatenate(d), np.concatenate(f), r2, links


MAX_CROSSINGS = 64  # surfaces a photon's first line lights (Shadow off, linking), at most


def _soft_weighted(flux, dist, soft_r2):
    """``flux`` (k, 3) of photons whose first hit lies ``dist`` (k,) from their lamp,
    times lights.soft_falloff_weight where their lamp is a Soft Falloff one (soft_r2 >
    0, per photon)."""
    soft = soft_r2 > 0
    return flux * np.where(soft, _lights.soft_falloff_weight(
        dist ** 2, np.where(soft, soft_r2, 1.0)), 1.0)[:, None]


def _first_lines(scene, origins, directions, flux, soft_r2, links, eps, stats):
    """The photons of lights with light linking or without shadows, one per surface
    their first line lights: walking the line from the light, a copy starts just before
    every hit on an object the light lights (its receivers), and the line ends at the
    first object that stands in its way (its blockers; none for Shadow off), so a
    receiver behind objects that do not block is lit, as Cycles' shadow rays see it, and
    a photon that meets a non-receiver first gives nothing (Cycles lights nothing there).
    Up to MAX_CROSSINGS hits per line; a Soft Falloff weight is applied here from the
    distance to the lamp (the copies start away from it). Returns (origins, directions,
    flux, soft_r2, half_a): the other photons first, unchanged, half_a the chunk's
    even/odd flag of the photon each row came from."""
    link, masks = links
    n = origins.shape[0]
    half = (np.arange(n) % 2) == 0
    keep = np.flatnonzero(link < 0)
    idx = np.flatnonzero(link >= 0)
    receive = np.stack([m[0] for m in masks])  # (L, O)
    block = np.stack([m[1] for m in masks])
    tri_object = scene.tri_object if scene.tri_object is not None else \
        np.zeros(len(scene.tri_positions), np.int32)
    cast = _raycast.caster(scene).cast
    o_cur = origins[idx]
    d_cur = directions[idx]
    travelled = np.zeros(idx.size)
    rows, starts, gone = [], [], []
    for _ in range(MAX_CROSSINGS):
        if not idx.size:
            break
        tri, dist = cast(o_cur, d_cur)
        stats["rays"] += idx.size
        hit = tri >= 0
        if not hit.any():
            break
        idx, o_cur, d_cur, dist, travelled, tri = (idx[hit], o_cur[hit], d_cur[hit],
                                                   dist[hit], travelled[hit], tri[hit])
        obj = tri_object[tri]
        which = link[idx]
        lit = receive[which, obj]
        rows.append(idx[lit])
        starts.append(o_cur[lit])
        gone.append((travelled + dist)[lit])  # the distance from the lamp to this hit
        on = ~block[which, obj]
        idx, o_cur, d_cur, dist, travelled = idx[on], o_cur[on], d_cur[on], dist[on], \
            travelled[on]
        o_cur = o_cur + d_cur * (dist + eps)[:, None]
        travelled = travelled + dist + eps
    if not rows:
        return origins[keep], directions[keep], flux[keep], \
            (None if soft_r2 is None else soft_r2[keep]), half[keep]
    rows, starts, gone = np.concatenate(rows), np.concatenate(starts), np.concatenate(gone)
    f_new = flux[rows] if soft_r2 is None else _soft_weighted(flux[rows], gone, soft_r2[rows])
    out_r2 = None if soft_r2 is None else np.concatenate([soft_r2[keep], np.zeros(rows.size)])
    return (np.concatenate([origins[keep], starts]),
            np.concatenate([directions[keep], directions[rows]]),
            np.concatenate([flux[keep], f_new]), out_r2,
            np.concatenate([half[keep], half[rows]]))


def _column_sums(x):
    """x.sum(axis=0) of a (k, 3) array, one column at a time (numpy's reduction over the
    long axis of a 3-wide array is ~10x slower; a matrix product would wake BLAS threads
    in every tracing process)."""
    return np.array([x[:, i].sum() for i in range(x.shape[1])])


def _trace_chunk(scene, origins, directions, flux, max_bounces, store_first_hit, rng, deposits,
                 eps, stats, soft_r2=None, dir_sink=None, sum_sink=None, half_a=None):
    """Trace one chunk (``soft_r2``: per photon, r^2 of the Soft Falloff lamp it left,
    0 for the others, or None: the first hit's flux is weighted by
    lights.soft_falloff_weight of its distance; ``dir_sink``: a photon_dirs.ChunkSink that also gets every
    deposit's incoming direction, or None; ``sum_sink``: a directional.ChunkSink that
    gets them too, and with its ``first_hits`` the first hits that are not deposited);
    appends (image, texel indices, flux, in half A) to ``deposits``
    (summed by the caller in chunk order, so the result does not depend on the process
    count). Half A is the photons of even index in the chunk; the flag rides along with
    each photon through its bounces. Adds the energy account per bounce (see
    TraceResult) to stats["deposited_by_bounce"] and stats["reflected_by_bounce"],
    (max_bounces + 1, 3) arrays; the last row of the latter is the flux the cap cuts.

    What a hit needs of its triangle comes from the hit table (_HitTable) in one gather
    per quantity; every per-photon array stays contiguous."""
    origins = np.ascontiguousarray(origins, dtype=np.float64)
    directions = np.ascontiguousarray(directions, dtype=np.float64)
    flux = np.ascontiguousarray(flux, dtype=np.float64)
    if half_a is None:
        half_a = (np.arange(origins.shape[0]) % 2) == 0
    table = _hit_table(scene)
    tri_image = np.asarray(scene.tri_image)
    single_image = len(scene.image_sizes) == 1
    owner = None
    if scene.texel_owner is not None:
        owner = [np.asarray(o).reshape(-1) for o in scene.texel_owner]
        tri_chart = np.asarray(scene.tri_chart)
    account = (max_bounces + 1, 3)
    deposited_by_bounce = stats.setdefault("deposited_by_bounce", np.zeros(account))
    reflected_by_bounce = stats.setdefault("reflected_by_bounce", np.zeros(account))
    cast = _raycast.caster(scene).cast
    cutout = getattr(scene, "cutout", None)
    first_dirs = sum_sink is not None and sum_sink.first_hits and not store_first_hit
    want_dirs = dir_sink is not None or sum_sink is not None
    lobed = lobes = tri_material = None
    if scene.lobes is not None:
        lobes = np.asarray(scene.lobes)
        tri_material = np.asarray(scene.tri_material, dtype=np.int64)
        lobed = (lobes[:, 0:6].max(axis=1) > 0)[tri_material]
    bounces = 0
    while origins.shape[0]:
        cast_start = time.perf_counter()
        tri, dist = cast(origins, directions)
        stats["cast_seconds"] += time.perf_counter() - cast_start
        stats["rays"] += origins.shape[0]
        hit = tri >= 0
        if bounces == 0 and soft_r2 is not None:
            # The photons left the lamp's centre: dist is the distance to it.
            flux = _soft_weighted(flux, np.where(hit, dist, 0.0), soft_r2)
        p = _scale_rows(directions, dist)
        p += origins
        if not hit.all():
            keep = np.flatnonzero(hit)
            p, directions, flux, tri, half_a = (
                _rows(p, keep), _rows(directions, keep), _rows(flux, keep), tri.take(keep),
                half_a.take(keep))
        if not tri.size:
            break
        n = _rows(table.normal, tri)
        cos_in = _dot(directions, n)
        if store_first_hit or bounces >= 1 or first_dirs:
            # Deposit only from the front side: Cycles bakes on the side the normal faces.
            # A first hit that is not deposited only gives its direction (sum_sink).
            only_dirs = bounces == 0 and not store_first_hit
            img_all = tri_image.take(tri)
            dep = np.flatnonzero((cos_in < 0) & (img_all >= 0))
            if dep.size:
                tri_dep = tri.take(dep)
                uvt = _rows(table.uv, tri_dep)
                _, b1, b2 = _barycentric(table, tri_dep, _rows(p, dep))
                uv = np.empty((dep.size, 2))
                for c in (0, 1):  # uv0 + b1 (uv1 - uv0) + b2 (uv2 - uv0), by column
                    col = uv[:, c]
                    np.multiply(b1, uvt[:, 2 + c], out=col)
                    col += uvt[:, c]
                    col += b2 * uvt[:, 4 + c]
                fl_dep = _rows(flux, dep)
                if scene.readings is not None:
                    # What Cycles' DIFFUSE bake reads of this light (an Oren-Nayar base).
                    rr = np.asarray(scene.tri_reading).take(tri_dep)
                    m = np.flatnonzero(rr >= 0)
                    if m.size:
                        r, _ = _ggx.layer_lookup(np.asarray(scene.readings), rr.take(m),
                                                 -cos_in.take(dep).take(m))
                        fl_dep[m] *= r
                if cutout is not None:
                    # Only a share a (the opacity) of the photons arriving at a cut-out
                    # surface stop there; weighted 1/a they estimate the irradiance of
                    # all that arrive, as Cycles bakes it (a > 0: the caster never stops
                    # a ray where a = 0).
                    fl_dep = fl_dep / cutout.opacity_at(scene.tri_positions, tri_dep,
                                                        _rows(p, dep))[:, None]
                in_a_dep = half_a.take(dep)
                img = img_all.take(dep)
                d_dep = -_rows(directions, dep) if want_dirs else None
                images = (int(img[0]),) if single_image else np.unique(img).tolist()
                for ii in images:
                    if single_image:
                        texel, f_sel, a_sel, t_sel = _texel_index(uv, *scene.image_sizes[ii]), \
                            fl_dep, in_a_dep, tri_dep
                        d_sel = d_dep
                    else:
                        sel = np.flatnonzero(img == ii)
                        texel = _texel_index(uv[sel], *scene.image_sizes[ii])
                        f_sel, a_sel, t_sel = _rows(fl_dep, sel), in_a_dep[sel], tri_dep[sel]
                        d_sel = None if d_dep is None else _rows(d_dep, sel)
                    if owner is not None:
                        own = np.flatnonzero(owner[ii].take(texel) == tri_chart.take(t_sel))
                        if own.size < texel.size:
                            texel, f_sel, a_sel = texel[own], _rows(f_sel, own), a_sel[own]
                            d_sel = None if d_sel is None else _rows(d_sel, own)
                    if only_dirs:
                        sum_sink.append_first(ii, texel, f_sel, d_sel)
                        continue
                    deposits.append((ii, texel, f_sel, a_sel))
                    if dir_sink is not None:
                        dir_sink.append(ii, texel, f_sel, d_sel)
                    if sum_sink is not None:
                        sum_sink.append(ii, texel, f_sel, d_sel)
                if not only_dirs:
                    stats["deposits"] += int(dep.size)
                    deposited_by_bounce[bounces] += _column_sums(fl_dep)
        albedo, survive_p = _albedo(scene, tri, p, table, cos_in)
        carried = flux * albedo
        through = None
        if scene.tri_passing is not None:
            # Glass: with probability t the photon goes straight on, tinted by the
            # albedo; the others reflect (their probability 1 - t is their share).
            p_pass = np.asarray(scene.tri_passing, np.float64).take(tri)
            through = rng.random(tri.shape[0]) < p_pass
            if through.any():
                k = np.flatnonzero(through)
                survive_p = np.array(survive_p, dtype=np.float64)
                survive_p[k] = np.minimum(1.0, albedo[k].max(axis=1))
            else:
                through = None
        glossy = None
        if lobed is not None:
            # specular 'VIEW': the front of a surface with a microfacet lobe reflects
            # through it (ggx.bounce), so the light a metal floor sends on is where
            # Cycles sends it.
            g = np.flatnonzero(lobed.take(tri) & (cos_in < 0)
                               & (True if through is None else ~through))
            if g.size:
                factor, l_g, pick = _ggx.bounce(_rows(lobes, tri_material.take(tri.take(g))),
                                               _rows(albedo, g), -_rows(directions, g),
                                               _rows(n, g), rng)
                carried[g] = _rows(flux, g) * factor
                survive_p = np.array(survive_p, dtype=np.float64)
                survive_p[g] = np.minimum(1.0, factor.max(axis=1))
                glossy = np.zeros(tri.shape[0], bool)
                glossy[g[pick]] = True
                spec_dir = np.zeros((tri.shape[0], 3))
                spec_dir[g[pick]] = l_g[pick]
        # What the hit photons carry on, in expectation (the roulette below keeps it
        # unbiased): at the cap this is the flux cut off, which is not traced further.
        reflected_by_bounce[bounces] += _column_sums(carried)
        if bounces >= max_bounces:
            break
        live = np.flatnonzero(rng.random(tri.shape[0]) < survive_p)
        if not live.size:
            break
        # Two-sided diffuse: reflect into the hemisphere the photon came from; a
        # translucent surface sends its share on into the far one.
        side = _rows(n, live)
        facing = (cos_in.take(live) < 0) * 2.0 - 1.0
        if scene.tri_translucent is not None:
            share = np.asarray(scene.tri_translucent, np.float64).take(tri.take(live))
            onward = rng.random(live.size) < share
            if through is not None:
                onward &= ~through.take(live)
            if glossy is not None:
                onward &= ~glossy.take(live)
            facing = np.where(onward, -facing, facing)
        _scale_rows(side, facing, out=side)
        flux = _rows(carried, live)
        _scale_rows(flux, survive_p.take(live), out=flux, divide=True)
        half_a = half_a.take(live)
        old_dirs = _rows(directions, live) if through is not None else None
        incoming = _rows(directions, live) if scene.tri_normal_map is not None else None
        arriving = _rows(directions, live) if scene.oren is not None else None
        directions = _lights.cosine_hemisphere(side, rng)
        if arriving is not None:
            _oren_redirect(scene, tri.take(live), arriving, side, directions, flux,
                           None if glossy is None else glossy.take(live),
                           None if through is None else through.take(live))
        if glossy is not None:
            pick = np.flatnonzero(glossy.take(live))
            if pick.size:
                directions[pick] = _rows(spec_dir, live.take(pick))
        if through is not None:
            pick = np.flatnonzero(through.take(live))
            if pick.size:  # straight on, from just past the surface
                directions[pick] = old_dirs[pick]
                side[pick] = old_dirs[pick]
        if incoming is not None:
            _bent_bounce(scene, table, tri.take(live), _rows(p, live), incoming, side,
                         flux, facing, None if glossy is None else glossy.take(live),
                         None if through is None else through.take(live))
        origins = side * eps
        origins += _rows(p, live)
        bounces += 1


def _diffuse_reflections(selected, glossy, through):
    """Indices of the ``selected`` surviving photons that reflect diffusely: not
    through a GGX lobe (``glossy``) nor straight through glass (``through``), each
    mask None where no photon did so."""
    if glossy is not None:
        selected = selected & ~glossy
    if through is not None:
        selected = selected & ~through
    return np.flatnonzero(selected)


def _oren_redirect(scene, tri, arriving, side, directions, flux, glossy, through):
    """The diffuse reflections off Oren-Nayar triangles (TraceScene.oren), in place:
    the flux of each cosine-sampled direction times ggx.oren_nayar_redirect, so the
    light leaves as Cycles' lobe sends it (its mean is 1: the bounce's energy stays the
    layer row's)."""
    rows = np.asarray(scene.tri_oren).take(tri)
    k = _diffuse_reflections(rows >= 0, glossy, through)
    if not k.size:
        return
    l = -_rows(arriving, k)
    n = _rows(side, k)
    v = _rows(directions, k)
    w = _ggx.oren_nayar_redirect(_rows(np.asarray(scene.oren), rows.take(k)),
                                 np.abs(_dot(l, n)), _dot(v, n), _dot(l, v))
    flux[k] *= w


def _bent_bounce(scene, table, tri, p, incoming, side, flux, facing, glossy, through):
    """The diffuse reflections off the front of normal-mapped triangles, in place: the
    photon's flux times max(0, N'.w_in) S / (N.w_in), N' the bent normal at the hit
    (normal_maps.bend), S Cycles' bump shadowing term (normal_maps.shadowing): the
    surface's radiance is its albedo times that irradiance about N' over pi (Cycles'
    diffuse BSDF with the bent normal), the same towards every direction, so the new
    direction stays cosine-distributed about the surface's own normal (the flux
    through the surface; sampling about N' and dropping what leaves below the surface
    lost ~3 % of a normal-mapped room's light)."""
    from . import normal_maps

    rows = np.asarray(scene.tri_normal_map).take(tri)
    k = _diffuse_reflections((rows >= 0) & (facing > 0), glossy, through)
    if not k.size:
        return
    t = tri.take(k)
    b0, b1, b2 = _barycentric(table, t, _rows(p, k))
    frames = np.asarray(scene.tri_normal_frames)[t].astype(np.float64)
    at = b0[:, None] * frames[:, 0] + b1[:, None] * frames[:, 1] + b2[:, None] * frames[:, 2]
    bent = np.empty((k.size, 3))
    corrected = np.ones(k.size, bool)
    rows = rows.take(k)
    for r in np.unique(rows):
        m = rows == r
        image, strength, corrected[m] = scene.normal_maps[int(r)]
        color = normal_maps.bilinear_repeat(image, at[m, 0:2])
        bent[m] = normal_maps.bend(at[m, 6:9], at[m, 2:5], frames[m, 0, 5], color, strength)
    n = _rows(side, k)
    w_in = -_rows(incoming, k)
    weight = np.maximum(_dot(bent, w_in), 0.0) \
        * normal_maps.shadowing(at[:, 6:9], bent, w_in, corrected) \
        / np.maximum(_dot(n, w_in), 1e-3)
    flux[k] *= np.minimum(weight, normal_maps.MAX_RATIO)[:, None]


_WORKER = {}  # the trace job, set before the worker processes fork (they inherit it)


def _half_a_count(total):
    """Photons of half A (even index within each chunk of CHUNK) among ``total``."""
    full, rest = divmod(int(total), CHUNK)
    return full * (CHUNK // 2) + (rest + 1) // 2


def _run_chunk(k):
    """Trace chunk k of the job in _WORKER; returns (k, its deposits as words
    (``photon_sums.reduce_chunk``), stats). Runs in the calling process or in a forked
    worker: either way the chunk's generator depends on k alone."""
    chunk_start = time.perf_counter()
    job = _WORKER
    key = (k,) if not job.get("round_index") else (k, job["round_index"])
    rng = np.random.default_rng(np.random.SeedSequence(int(job["seed"]), spawn_key=key))
    lo, hi = k * CHUNK, min(job["total"], (k + 1) * CHUNK)
    o, d, f, r2, links = _emit_chunk(job["sources"], job["counts"], job["starts"], lo, hi, rng)
    account = (job["max_bounces"] + 1, 3)
    deposits, stats = [], {"rays": 0, "deposits": 0, "cast_seconds": 0.0,
                           "deposited_by_bounce": np.zeros(account),
                           "reflected_by_bounce": np.zeros(account)}
    half = None
    if links is not None:
        o, d, f, r2, half = _first_lines(job["scene"], o, d, f, r2, links, job["eps"], stats)
    sink = None
    if job.get("directions"):
        sink = _dirs.ChunkSink(_dirs.chunk_rng(job["seed"], k, job.get("round_index", 0)),
                               int(job["directions"]))
    sum_sink = None
    if job.get("directional"):
        sum_sink = _directional.ChunkSink(first_hits=job["directional"] == 2)
    _trace_chunk(job["scene"], o, d, f, job["max_bounces"], job["store_first_hit"], rng,
                 deposits, job["eps"], stats, r2, dir_sink=sink, sum_sink=sum_sink,
                 half_a=half)
    packed = _pack_deposits(deposits, job["scene"].image_sizes)
    reduced = photon_sums.reduce_chunk(packed, job["scene"].image_sizes, job["flux_exp"],
                                       job["sq_exp"], _lights.LUMINANCE)
    if sink is not None:
        stats["dirs"] = sink.packed()
    if sum_sink is not None:
        stats["dir_sums"] = sum_sink.packed(job["scene"].image_sizes, job["flux_exp"])
    stats["chunk_seconds"] = time.perf_counter() - chunk_start
    return k, reduced, stats


def shared_slots(n_chunks, image_sizes, workers):
    """Whether the workers add their words into shared slots (``SharedWords``) rather
    than sending each task's words to the parent: where the words the chunks would send
    (up to a texel per photon, at most the image, per chunk) outweigh the slots'
    (one image's words per worker, zeroed, then added up once), and the slots fit
    SHARED_BUDGET. Measured (README "Tracers"): the demo Cornell box at 256^2, 1M
    photons, 16 chunks: the parent's CPU 0.24 -> 0.04 s; the 512^2-per-object box's
    1352^2 atlas at 500k-1M photons (8-16 chunks of a small share of the image each)
    0.2 s slower with slots."""
    texels = sum(int(w) * int(h) for w, h in image_sizes)
    sent = int(n_chunks) * sum(min(int(w) * int(h), CHUNK) for w, h in image_sizes)
    return sent >= int(workers) * texels and \
        photon_sums.SharedWords.nbytes(image_sizes, workers) <= photon_sums.SHARED_BUDGET


_SLOT = [None]  # a forked worker's slot in the trace's SharedWords


def _take_slot(counter):
    """Pool initializer: the next free slot of the trace's SharedWords."""
    with counter.get_lock():
        _SLOT[0] = counter.value
        counter.value += 1


def _run_chunk_shared(k):
    """``_run_chunk`` in a forked worker whose words go into its slot of the trace's
    SharedWords where it has them (the result then carries none)."""
    k, reduced, stats = _run_chunk(k)
    shared = _WORKER.get("shared")
    if shared is None:
        return k, reduced, stats
    shared.add(_SLOT[0], reduced)
    return k, [], stats


def _pack_deposits(deposits, image_sizes):
    """The chunk's deposits as one (image, key, flux) per image: key = texel index for
    half A, texel index + W H for half B (int32: 2 W H < 2^31 up to 8192^2), so both
    halves are binned with one bincount per channel (photon_sums.reduce_chunk)."""
    by_image = {}
    for ii, texel, fl, in_a in deposits:
        by_image.setdefault(ii, []).append((texel, fl, in_a))
    out = []
    for ii in sorted(by_image):
        w, h = image_sizes[ii]
        parts = by_image[ii]
        texel = np.concatenate([t for t, _, _ in parts])
        in_a = np.concatenate([a for _, _, a in parts])
        key = texel.astype(np.int32)
        key[~in_a] += int(w) * int(h)
        out.append((ii, key, np.concatenate([f for _, f, _ in parts])))
    return out


def available_processes(requested=0):
    """Worker processes for tracing: ``requested`` (0 = every core). Workers are forked,
    inheriting the BVHTree (it cannot be pickled, and a fresh Python has no mathutils) and
    the Embree scene the parent committed before the fork (raycast.caster), so only where
    fork is safe: Linux. Elsewhere tracing runs in the calling process."""
    import os
    import sys
    if not sys.platform.startswith("linux"):
        return 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, int(requested) if requested else int(cores or 1))


@dataclass
class TracePlan:
    """What a trace of ``photons`` emits, before any ray is cast: the sources and their
    photon counts (shared by luminance), the chunk count, and the units of the exact sums
    (``photon_sums``). A pure function of the lights and the photon count, so every farm
    task computes the same plan."""
    sources: list
    counts: list
    starts: list
    total: int
    n_chunks: int
    emitted: np.ndarray
    skipped: list
    flux_exp: int
    sq_exp: int


def plan(scene, lights, emitters, photons, max_bounces, daylight=None):
    """The TracePlan of ``trace``'s arguments (``daylight``: see ``trace``)."""
    sources = _sources(scene, lights, emitters or (), daylight)
    fluxes = [s[1] for s in sources]
    counts = _lights.allocate([getattr(s[2], "weight", s[1]) for s in sources], photons)
    skipped = [s[0] for s, f in zip(sources, fluxes) if _lights.luminance(f) <= 0]
    starts = np.concatenate([[0], np.cumsum(counts)])[:-1].astype(np.int64).tolist()
    total = int(sum(counts))
    emitted = np.asarray(np.sum(fluxes, axis=0) if fluxes else np.zeros(3), dtype=np.float64)
    # No texel, and no row of the energy account, sums more than every photon depositing
    # its whole flux at every bounce (flux per channel never grows along a path).
    paths = int(max_bounces) + 1
    return TracePlan(sources=sources, counts=counts, starts=starts, total=total,
                     n_chunks=(total + CHUNK - 1) // CHUNK, emitted=emitted, skipped=skipped,
                     flux_exp=photon_sums.unit_exponent(paths * float(emitted.max())),
                     sq_exp=photon_sums.unit_exponent(
                         paths * _lights.luminance(emitted) ** 2))


# A forked worker can wait for good on a lock that another thread of the parent held at
# the fork (seen once in a test run: a worker building its own Embree scene, stuck in
# rtcCommitScene on oneTBB's state; the workers now inherit the parent's committed scene
# instead, raycast's fork note). A guard against any such lock: the parent waits at most
# STALL_SECONDS, and STALL_FACTOR times the slowest chunk so far, for the next chunk;
# past that it ends the pool and traces every chunk again in its own process (the same
# sums), and the report says so (TraceResult.stalled).
STALL_SECONDS = 120.0
STALL_FACTOR = 30.0
_POLL_SECONDS = 0.25  # how often a wait for a chunk checks for a cancel


class _WorkersStalled(Exception):
    """A forked tracing worker sent nothing for longer than the stall limit."""


def _trace_forked(chunks, workers, sums, absorb, check_cancel):
    """The chunks traced by ``workers`` forked processes, each result added to ``sums``
    by ``absorb(sums, done, result)`` in chunk order; raises _WorkersStalled (the pool
    terminated) where the next chunk takes longer than the stall limit."""
    import multiprocessing
    ctx = multiprocessing.get_context("fork")
    # Built and committed here, before the fork: the workers only cast through the copy
    # they inherit (raycast's fork note).
    _raycast.caster(_WORKER["scene"])
    shared = photon_sums.SharedWords(sums.image_sizes, workers) \
        if not sums.sparse and shared_slots(len(chunks), sums.image_sizes, workers) \
        else None
    _WORKER["shared"] = shared
    try:
        with ctx.Pool(workers, initializer=_take_slot,
                      initargs=(ctx.Value("i", 0),)) as pool:
            # Integer sums do not depend on the order chunks arrive in, nor on the slot
            # they are added in; imap keeps the order anyway. Leaving the block
            # terminates the workers, also when a cancel, a stall or an error raises
            # out of the loop.
            results = pool.imap(_run_chunk_shared, chunks)
            slowest = 0.0
            for done in range(1, len(chunks) + 1):
                waited, limit = 0.0, max(STALL_SECONDS, STALL_FACTOR * slowest)
                while True:
                    check_cancel()
                    try:
                        result = results.next(timeout=_POLL_SECONDS)
                        break
                    except multiprocessing.TimeoutError:
                        waited += _POLL_SECONDS
                        if waited >= limit:
                            raise _WorkersStalled(f"no chunk for {waited:.0f} s") from None
                slowest = max(slowest, float(result[2].get("chunk_seconds", 0.0)))
                absorb(sums, done, result)
    finally:
        _WORKER["shared"] = None  # the slots serve this pool only
    if shared is not None:
        shared.add_to(sums)


def trace_chunks(scene, lights, emitters, photons, max_bounces, seed, store_first_hit,
                 chunks=None, progress=None, should_cancel=None, processes=1,
                 round_index=0, daylight=None, directions=0, directional=0, sparse=False):
    """Trace the photon chunks ``chunks`` (a range of chunk indices; None = all of
    ``plan(...).n_chunks``) of the trace ``trace`` would make, and return their exact
    sums (``photon_sums.PhotonSums``). Sums of disjoint ranges add up, in any grouping,
    to the sums of all the chunks: a farm task traces one range (engine.farm).
    ``directions`` > 0 also keeps that many photon direction reservoirs per texel
    (``photon_dirs``), merged as chunks arrive (a reservoir merge does not depend on the
    order): ``sums.dirs``, a DirectionMaps per image, or None. ``directional`` 1 also
    sums every deposit's flux-weighted incoming direction per texel, 2 the photons'
    first hits' too (``directional.DirectionSums``: ``sums.dir_sums``, or None).
    ``sparse``: sums of the touched texels only (``PhotonSums.touched``)."""
    p = plan(scene, lights, emitters, photons, max_bounces, daylight)
    chunks = range(p.n_chunks) if chunks is None else chunks
    if len(chunks) and (chunks[0] < 0 or chunks[-1] >= p.n_chunks):
        raise ValueError(f"chunks {chunks[0]}..{chunks[-1]} outside the trace's "
                         f"{p.n_chunks} chunks")

    def fresh_sums():
        out = photon_sums.PhotonSums(scene.image_sizes, max_bounces, p.flux_exp, p.sq_exp,
                                     sparse=sparse)
        out.tracer = _raycast.resolve(scene.tracer)
        out.dir_sums = _directional.DirectionSums(scene.image_sizes, p.flux_exp,
                                                  first_hits=int(directional) == 2) \
            if directional else None
        out.dirs = [_dirs.DirectionMaps.empty(w, h, int(directions))
                    for (w, h) in scene.image_sizes] if directions else None
        return out

    sums = fresh_sums()
    allocator.settle()  # a bounce's arrays reuse the heap's pages (forked workers too)
    _hit_table(scene)  # built here once, inherited by the forked workers
    _WORKER.clear()
    _WORKER.update(scene=scene, sources=p.sources, counts=p.counts, starts=p.starts,
                   total=p.total, seed=seed, max_bounces=int(max_bounces),
                   store_first_hit=store_first_hit,
                   eps=EPS_RELATIVE * float(scene.scene_radius),
                   round_index=int(round_index), flux_exp=p.flux_exp, sq_exp=p.sq_exp,
                   directions=int(directions), directional=int(directional))

    def absorb(sums, done, result):
        k, reduced, chunk_stats = result
        for i, *reservoirs in chunk_stats.pop("dirs", ()):
            sums.dirs[i].merge(*reservoirs)
        if "dir_sums" in chunk_stats:
            sums.dir_sums.add(chunk_stats.pop("dir_sums"))
        sums.add_chunk(k, reduced, chunk_stats)
        if progress is not None:
            progress(done / max(len(chunks), 1))

    def check_cancel():
        if should_cancel is not None and should_cancel():
            raise BakeCancelled("Bake cancelled while tracing photons")

    workers = min(int(processes), len(chunks))
    try:
        if workers > 1:
            try:
                _trace_forked(chunks, workers, sums, absorb, check_cancel)
            except _WorkersStalled:
                # The pool is gone (terminated); what it sent is dropped and every chunk
                # is traced again here: the same sums, bit for bit, only slower.
                sums = fresh_sums()
                sums.stalled = True
                workers = 1
        if workers <= 1:
            for done, k in enumerate(chunks, 1):
                check_cancel()
                absorb(sums, done, _run_chunk(k))
    finally:
        _WORKER.clear()
    sums.processes = max(1, workers)
    return sums


def finish(sums, trace_plan, seconds, processes=1, tracer=""):
    """The TraceResult of exact sums that cover all of ``trace_plan``'s chunks, traced
    with ``tracer`` (raycast's resolved name). Sparse sums give ``TraceResult.touched``
    and no maps."""
    touched = sums.touched() if sums.sparse else None
    flux, flux_a, flux_sq = (None, None, None) if touched is not None else sums.maps()
    deposited, reflected = sums.account()
    dir_sums = getattr(sums, "dir_sums", None)
    dir_maps, first_maps = dir_sums.maps() if dir_sums is not None else (None, None)
    return TraceResult(flux=flux, photons_emitted=trace_plan.total, rays_cast=sums.rays,
                       deposits=sums.deposits, emitted_flux=trace_plan.emitted,
                       skipped=trace_plan.skipped, seconds=seconds,
                       processes=max(1, int(processes)), tracer=tracer, flux_a=flux_a,
                       photons_a=_half_a_count(trace_plan.total), flux_sq=flux_sq,
                       chunk_seconds=sums.chunk_seconds, cast_seconds=sums.cast_seconds,
                       deposited_by_bounce=deposited, reflected_by_bounce=reflected,
                       dirs=getattr(sums, "dirs", None), dir_sums=dir_maps,
                       first_dir_sums=first_maps, touched=touched,
                       stalled=sums.stalled)


def trace(scene, lights, emitters, photons, max_bounces, seed, store_first_hit,
          progress=None, should_cancel=None, processes=1, round_index=0, daylight=None,
          directions=0, directional=0, sparse=False):
    """Trace `photons` photons (shared between sources by luminance) and return the
    per-texel flux of every lightmap image. Photons are processed in chunks of 2^16 with
    generators keyed by chunk index (SeedSequence(seed, spawn_key=(chunk,)), the same
    stream as SeedSequence(seed).spawn(n)[chunk]), and each chunk's deposits are summed
    exactly (``photon_sums``: integer words), so a seed gives the same lightmap, bit for
    bit, for any number of ``processes`` (forked workers; 1 = trace here) and for any
    split of the chunks over farm tasks (``trace_chunks``). ``round_index`` > 0 draws an
    independent stream (spawn_key=(chunk, round)) for a further round of a progressive
    bake; round 0 is the stream above. ``daylight``: world_light.Daylight, the World's
    light, suns and portals (a source's sampler may carry a ``weight``: the flux its
    photon share is allocated by, its photons still carrying its true flux).
    ``directions`` > 0 also keeps that many photon direction reservoirs per texel
    (``photon_dirs``; TraceResult.dirs); ``directional`` (see ``trace_chunks``) the
    direction sums of the directional lightmaps (TraceResult.dir_sums). ``sparse``:
    the sums of the touched texels only (TraceResult.touched, no maps)."""
    start_time = time.perf_counter()
    sums = trace_chunks(scene, lights, emitters, photons, max_bounces, seed,
                        store_first_hit, progress=progress, should_cancel=should_cancel,
                        processes=processes, round_index=round_index, daylight=daylight,
                        directions=directions, directional=directional, sparse=sparse)
    return finish(sums, plan(scene, lights, emitters, photons, max_bounces, daylight),
                  time.perf_counter() - start_time, sums.processes, sums.tracer)


def make_visibility(scene):
    """Shadow-ray test through raycast.caster(scene): True where a ray reaches max_dist
    unblocked (no hit before max_dist less a relative/eps margin, so the target surface
    itself, e.g. an emitting triangle, does not count as a blocker)."""
    eps = EPS_RELATIVE * float(scene.scene_radius)
    big = 1e30
    unblocked = _raycast.caster(scene).unblocked

    def visible(origins, directions, max_dist):
        md = np.minimum(np.asarray(max_dist, dtype=np.float64), big)
        reach = md - np.maximum(md * 1e-6, 4 * eps)
        return unblocked(origins, directions, reach)

    return visible


def make_linked_visibility(scene, block):
    """make_visibility for a light that only ``block`` ((O,) bool per object) stands in
    the way of (light linking's blockers; none for Shadow off): the ray walks on
    through every other object's surfaces (up to MAX_CROSSINGS)."""
    eps = EPS_RELATIVE * float(scene.scene_radius)
    big = 1e30
    cast = _raycast.caster(scene).cast
    tri_object = scene.tri_object if scene.tri_object is not None else \
        np.zeros(len(scene.tri_positions), np.int32)

    def visible(origins, directions, max_dist):
        md = np.minimum(np.broadcast_to(np.asarray(max_dist, np.float64), (len(origins),)), big)
        reach = md - np.maximum(md * 1e-6, 4 * eps)
        ok = np.ones(len(origins), dtype=bool)
        if not block.any():
            return ok
        active = np.arange(len(origins))
        o = np.array(origins, dtype=np.float64)
        d = np.asarray(directions, dtype=np.float64)
        travelled = np.zeros(len(origins))
        for _ in range(MAX_CROSSINGS):
            if not active.size:
                break
            tri, dist = cast(o[active], d[active])
            hit = (tri >= 0) & (travelled[active] + dist < reach[active])
            stops = np.zeros(active.size, dtype=bool)
            stops[hit] = block[tri_object[tri[hit]]]
            ok[active[stops]] = False
            on = hit & ~stops
            step = np.where(on, dist + eps, 0.0)
            o[active] += d[active] * step[:, None]
            travelled[active] += step
            active = active[on]
        return ok

    return visible


def direct_lighting(scene, lights, emitters, points, normals, samples, seed,
                    point_objects=None, weight=None):
    """Direct irradiance E (m, 3) in W/m^2 at points (m, 3) on the side of their unit
    normals (m, 3) from all lights and emitters, with shadow rays. Points are pushed
    eps along their normal first so the shadow rays do not hit their own surface.
    ``point_objects``: (m,) the object (TraceScene.object_names index) of every point,
    where a light's light linking names its receivers (a point of another object gets
    nothing from it); its blockers and Shadow off choose what stops its shadow rays.
    ``weight(source, points)`` -> (m,) or (m, 3): a factor on each source's light per
    point (the normal maps' shadowing term, what Cycles' bake reads of an Oren-Nayar
    surface), or None."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    eps = EPS_RELATIVE * float(scene.scene_radius)
    origins = p + n * eps
    visible = make_visibility(scene)
    out = np.zeros((p.shape[0], 3))
    sources = [(light, _lights.direct_irradiance) for light in lights] + \
        [(em, _lights.emitter_direct_irradiance) for em in emitters or ()]
    for key, (source, irradiance) in enumerate(sources):
        rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(1 << 20, key)))
        masks = _lights.link_masks(source, scene.object_names or [""])
        factor = None if weight is None else weight(source, p)
        if masks is None:
            e = _adaptive(irradiance, source, origins, n, visible, rng, samples)
            out += e if factor is None else e * _per_channel(factor)
            continue
        receive, block = masks
        rows = np.arange(p.shape[0]) if point_objects is None else \
            np.flatnonzero(receive[np.asarray(point_objects)])
        if rows.size:
            e = _adaptive(irradiance, source, origins[rows], n[rows],
                          make_linked_visibility(scene, block), rng, samples)
            out[rows] += e if factor is None else e * _per_channel(factor[rows])
    return out


def _per_channel(factor):
    """A direct-term weight (m,) or (m, 3) as (m, 1) or (m, 3)."""
    factor = np.asarray(factor, np.float64)
    return factor[:, None] if factor.ndim == 1 else factor


# The direct term's adaptive sampling: two independent estimates of samples / 2 each;
# where they differ by more than ADAPT_SPREAD of their mean (the estimate of ``samples``
# then has a relative error of ~ADAPT_SPREAD / 2 or more: next to an emitting mesh, in
# a penumbra), the point gets ADAPT_FACTOR x samples of its own instead.
ADAPT_SPREAD = 0.06
ADAPT_FACTOR = 8


def _adaptive(irradiance, source, origins, normals, visible, rng, samples):
    """``irradiance(source, origins, normals, visible, rng, samples)`` with the direct
    term's adaptive sampling (ADAPT_SPREAD, ADAPT_FACTOR). The extra estimate replaces
    the first two (it is independent of them, so choosing where to take it leaves it
    unbiased); an exact source (a point light: every estimate the same) takes none."""
    half = max(1, int(samples) // 2)
    first = irradiance(source, origins, normals, visible, rng, half)
    second = irradiance(source, origins, normals, visible, rng, half)
    out = 0.5 * (first + second)
    lum_a, lum_b = first @ _lights.LUMINANCE, second @ _lights.LUMINANCE
    mean = 0.5 * (lum_a + lum_b)
    noisy = np.flatnonzero((mean > 0) & (np.abs(lum_a - lum_b) > ADAPT_SPREAD * mean))
    if noisy.size:
        out[noisy] = irradiance(source, origins[noisy], normals[noisy], visible, rng,
                                half * 2 * ADAPT_FACTOR)
    return out
