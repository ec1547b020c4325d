"""The paper's view-dependent gather (eq. 2) for ``specular = 'VIEW'`` (issue 11):

    L(p -> eye) = sum_q w(q - p) sum_k Phi_qk f_r(w_qk, p -> eye) / sum_q w(q - p) A(q)

over the accepted neighbours q of texel p (same surface id, similar normal, valid,
within the radius the surface gather chose for p, the same Epanechnikov weights
w = 1 - d^2 / (N + 1/2)^2), Phi_qk and w_qk the K resampled photons of q's reservoirs
(``photon_dirs``), f_r the BRDF of p's material, evaluated at p's normal and the
direction from p to the eye (the scene camera).

The BRDF is split as Blender's Principled BSDF layers it:

    f_r = kd (1 - F_d(n.v)) / pi  +  D G F / (4 (n.l) (n.v))

The diffuse lobe does not depend on the photon's direction, so its sum is the diffuse
gather itself: kd (1 - F_d(n.v)) E / pi with E the surface gather's irradiance, exact
and as little noisy as the DIFFUSE lightmap. Only the microfacet lobe (GGX, separable
Smith G, Schlick Fresnel F = F0 + (F90 - F0)(1 - v.h)^5) is gathered from the photon
directions, on the GPU (``gather_view.frag.glsl``) or with ``spec_gather_numpy``, the
float64 reference of the same estimator.

Materials (``Brdf``, read by ``operators/shaders.read_brdf``):

- DIFFUSE (Diffuse BSDF, or anything baked as diffuse): kd = colour, no lobe; VIEW gives
  colour x E/pi, exactly albedo x the DIFFUSE lightmap.
- PRINCIPLED: alpha = roughness^2; dielectric F0_d = ((ior - 1)/(ior + 1))^2 x 2 x
  specular IOR level x specular tint (0.04 at the defaults), F0 = mix(F0_d, base colour,
  metallic), F90 = mix(min(1, 50 F0_d), 1, metallic) (no reflection at Specular IOR
  Level 0, as Blender); kd = (1 - metallic) base colour, F_d the dielectric Schlick
  Fresnel at n.v (0.04 facing the camera). Not modelled: multiple-scattering energy
  compensation, F82 tint, coat, sheen, subsurface, transmission, anisotropy.
- GLOSSY (Glossy BSDF, GGX): F0 = F90 = colour (no Fresnel), kd = 0.

Every lobe is scaled by Cycles' multiple-scattering compensation (``engine/ggx.py``).
Lobes too sharp for the reservoir photons (``final_gather_mask``) are gathered instead
by a final gather through the lobe into the bake's own lightmaps
(``engine/final_gather.py``); the reservoirs stand in for the rays that find no
lightmap.

The result is outgoing radiance toward the eye (W m^-2 sr^-1), the material's colour
applied: the material shows it without x base colour. This module never imports bpy.
"""
from dataclasses import dataclass, field, fields, replace

import numpy as np

from . import gl_context
from ..engine.ggx import energy_scale, schlick, smith_g1

ALPHA_MIN = 1e-3  # GGX alpha floor (roughness ~0.03): a mirror has no photon estimate
KINDS = ("DIFFUSE", "PRINCIPLED", "GLOSSY")
# The microfacet gather's smallest radius (texels): a lobe sees only the reservoir
# photons whose direction falls into it, and their noise does not fall with photons, so
# it gathers at least SPEC_SAMPLES reservoir photons, (N + 1/2)^2 pi K >= SPEC_SAMPLES
# (N = 4 with K = 16, 9 with K = 4), at least SPEC_MIN_RADIUS: on the Cornell box's
# metallic floor (32^2, K = 16) radius 2 gave 38 % RMSE against Cycles, 4 gave 29 %.
SPEC_MIN_RADIUS = 2
SPEC_SAMPLES = 1024
# A lobe texel whose reservoir estimate is expected noisier than this (relative, under
# uniform light: final_gather.reservoir_noise) takes the final gather through its lobe.
FINAL_GATHER_NOISE = 0.01
# A final-gathered material is named in the report when more than this share of its
# lobe's weight met geometry with no lightmap to look up.
UNBAKED_SHARE_WARNING = 0.2


def spec_min_radius(reservoirs):
    n = int(np.ceil(np.sqrt(SPEC_SAMPLES / (np.pi * max(int(reservoirs), 1))) - 0.5))
    return int(min(max(n, SPEC_MIN_RADIUS), 16))


@dataclass
class Brdf:
    kind: str = "DIFFUSE"
    color: tuple = (0.8, 0.8, 0.8)  # base colour / glossy colour / diffuse colour, linear
    metallic: float = 0.0
    roughness: float = 0.5
    ior: float = 1.5
    specular_level: float = 0.5     # Principled 'Specular IOR Level'
    specular_tint: tuple = (1.0, 1.0, 1.0)

    @property
    def diffuse_only(self):
        """No microfacet lobe: a Diffuse BSDF, or a Principled BSDF with metallic 0 and
        Specular IOR Level 0 (the test scenes' Lambertian Principled)."""
        return not _lobe(self)[5]


def needs_directions(brdfs):
    """True when one of ``brdfs`` (None = diffuse) has a specular lobe."""
    return any(b is not None and not b.diffuse_only for b in brdfs)


@dataclass
class TexelParams:
    """Per-texel BRDF parameters, (H, W[, 3]) float64."""
    kd: np.ndarray
    fd0: np.ndarray
    f0: np.ndarray
    f90: np.ndarray
    alpha: np.ndarray
    spec: np.ndarray  # bool: the texel has a microfacet lobe
    fd90: np.ndarray = None  # F90 of the dielectric layer (the diffuse lobe's Fresnel)


def _lobe(b):
    """(kd, fd0, f0, f90, alpha, spec) of one Brdf."""
    c = np.clip(np.asarray(b.color, dtype=np.float64)[:3], 0.0, 1.0)
    z = np.zeros(3)
    alpha = max(float(b.roughness) ** 2, ALPHA_MIN)
    if b.kind == "PRINCIPLED":
        m = float(np.clip(b.metallic, 0.0, 1.0))
        ior = max(float(b.ior), 1.0)
        fd0 = ((ior - 1.0) / (ior + 1.0)) ** 2 * 2.0 * max(float(b.specular_level), 0.0) \
            * np.clip(np.asarray(b.specular_tint, dtype=np.float64)[:3], 0.0, 1.0)
        fd0 = np.clip(fd0, 0.0, 1.0)
        # F90 of the dielectric layer: 1, fading out below F0 = 0.02 (Filament's
        # saturate(50 F0)), so Specular IOR Level 0 (IOR 1 in Blender) reflects nothing.
        fd90 = np.full(3, min(1.0, 50.0 * float(fd0.mean())))
        f0, f90 = (1.0 - m) * fd0 + m * c, (1.0 - m) * fd90 + m
        spec = bool(np.any(f0 > 0) or np.any(f90 > 0))
        return (1.0 - m) * c, fd0, f0, f90, alpha, spec, fd90
    if b.kind == "GLOSSY":
        return z, z, c, c, alpha, bool(np.any(c > 0)), z
    return c, z, z, z, alpha, False, z


def texel_params(brdfs, material_map):
    """TexelParams from ``brdfs`` (one per material; None = DIFFUSE of grey 0.8) and
    ``material_map`` (H, W) int indices into it (-1 = no material)."""
    mat = np.asarray(material_map, dtype=np.int64)
    n = len(brdfs)
    table = [_lobe(b if b is not None else Brdf()) for b in brdfs] + \
        [(np.zeros(3),) * 4 + (1.0, False, np.zeros(3))]
    idx = np.where((mat >= 0) & (mat < n), mat, n)

    def col(j, dtype=np.float64):
        return np.asarray([t[j] for t in table], dtype=dtype)[idx]

    return TexelParams(kd=col(0), fd0=col(1), f0=col(2), f90=col(3), alpha=col(4),
                       spec=col(5, bool), fd90=col(6))


def ggx_specular(l, v, n, f0, f90, alpha):
    """The microfacet lobe D G F / (4 n.l n.v), (..., 3), for unit l, v, n (..., 3),
    F0 / F90 (..., 3), alpha (...); 0 where l or v is below the surface."""
    nl = np.einsum("...k,...k->...", n, l)
    nv = np.einsum("...k,...k->...", n, v)
    ok = (nl > 0) & (nv > 0)
    h = l + v
    hn = np.linalg.norm(h, axis=-1, keepdims=True)
    h = h / np.where(hn > 0, hn, 1.0)
    nh = np.clip(np.einsum("...k,...k->...", n, h), 0.0, 1.0)
    vh = np.clip(np.einsum("...k,...k->...", v, h), 0.0, 1.0)
    a2 = alpha * alpha
    d = a2 / (np.pi * (nh * nh * (a2 - 1.0) + 1.0) ** 2)
    g = smith_g1(nl, alpha) * smith_g1(nv, alpha)
    scalar = np.where(ok, d * g / (4.0 * np.maximum(nl, 1e-8) * np.maximum(nv, 1e-8)), 0.0)
    return schlick(f0, f90, vh) * scalar[..., None]


def brdf_value(params_or_brdf, l, v, n):
    """The whole f_r (..., 3) of one Brdf for directions l, v at normal n (tests)."""
    kd, fd0, f0, f90, alpha, spec, fd90 = _lobe(params_or_brdf)
    nv = np.einsum("...k,...k->...", n, v)
    nl = np.einsum("...k,...k->...", n, l)
    diffuse = kd * (1.0 - schlick(fd0, fd90, nv)) / np.pi
    diffuse = np.where(((nl > 0) & (nv > 0))[..., None], diffuse, 0.0)
    if not spec:
        return diffuse
    return diffuse + ggx_specular(l, v, n, f0, f90, np.asarray(alpha))


def view_directions(position, eye):
    """(H, W, 3) unit directions from every texel's position to the eye point."""
    v = np.asarray(eye, dtype=np.float64)[None, None, :] - np.asarray(position, np.float64)
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(length > 0, length, 1.0)


def diffuse_weight(params, normal, view):
    """(H, W, 3): kd (1 - F_d(n.v)), what E/pi is multiplied by for the diffuse lobe."""
    nv = np.clip(np.einsum("...k,...k->...", np.asarray(normal, np.float64), view), 0.0, 1.0)
    return params.kd * (1.0 - schlick(params.fd0, params.fd90, nv))


def multiscatter_scale(params, normal, view):
    """(H, W, 3) the energy compensation of Cycles' Multiscatter GGX (ggx.energy_scale)
    for every lobe texel at its n.v; 1 elsewhere."""
    out = np.ones(params.f0.shape)
    spec = params.spec
    if spec.any():
        nv = np.clip(np.einsum("...k,...k->...", np.asarray(normal, np.float64)[spec],
                               view[spec]), 0.0, 1.0)
        out[spec] = energy_scale(params.alpha[spec], nv, params.f0[spec], params.f90[spec])
    return out


def _radius(radius, surface_id):
    r = np.ones(surface_id.shape, dtype=np.int64) if radius is None else \
        np.maximum(np.asarray(radius, dtype=np.int64), 1)
    return np.where(surface_id > 0, r, 0)


def _inputs(area, surface_id, valid, power, direction):
    sid = np.asarray(surface_id).astype(np.int32)
    area = np.asarray(area, dtype=np.float64)
    keep = sid > 0
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool)
    area = np.where(keep, area, 0.0)
    power = np.where(keep[..., None, None], np.asarray(power, np.float64), 0.0)
    return sid, area, power, np.asarray(direction, np.float64)


def spec_gather_numpy(power, direction, area, surface_id, normal, valid, radius, view,
                      params, normal_threshold):
    """The microfacet lobe's share of L (H, W, 3), float64 reference of
    ``gather_view.frag.glsl``. power / direction (H, W, K, 3): the reservoirs' photons
    (``DirectionMaps.power()`` / ``.direction``); radius (H, W) the surface gather's
    radius per texel (None: 1); view (H, W, 3) unit directions to the eye."""
    sid, area, power, direction = _inputs(area, surface_id, valid, power, direction)
    normal = np.asarray(normal, dtype=np.float64)
    h, w = sid.shape
    rad = _radius(radius, sid)
    out = np.zeros((h, w, 3))
    todo = (sid > 0) & params.spec
    rmax = int(rad[todo].max()) if todo.any() else 0
    num = np.zeros((h, w, 3))
    den = np.zeros((h, w))
    ys, xs = np.nonzero(todo)
    if not ys.size:
        return out
    n_p, v_p, r_p = normal[ys, xs], view[ys, xs], rad[ys, xs]
    f0, f90, alpha = params.f0[ys, xs], params.f90[ys, xs], params.alpha[ys, xs]
    num = np.zeros((ys.size, 3))
    den = np.zeros(ys.size)
    for dy in range(-rmax, rmax + 1):
        for dx in range(-rmax, rmax + 1):
            u = dx * dx + dy * dy
            qy, qx = ys + dy, xs + dx
            ok = (qy >= 0) & (qy < h) & (qx >= 0) & (qx < w) & (u <= r_p * r_p + r_p + 0.125)
            sel = np.flatnonzero(ok)
            if not sel.size:
                continue
            qy, qx = qy[sel], qx[sel]
            n_q = normal[qy, qx]
            same = np.all(n_q == n_p[sel], axis=1)
            agree = same if normal_threshold >= 1.0 else \
                same | (np.einsum("ij,ij->i", n_p[sel], n_q) >= normal_threshold)
            ok2 = (sid[qy, qx] == sid[ys[sel], xs[sel]]) & agree
            sel, qy, qx = sel[ok2], qy[ok2], qx[ok2]
            if not sel.size:
                continue
            wgt = 1.0 - u / (r_p[sel] + 0.5) ** 2
            den[sel] += wgt * area[qy, qx]
            k = power.shape[2]
            f = ggx_specular(direction[qy, qx], np.repeat(v_p[sel, None], k, 1),
                             np.repeat(n_p[sel, None], k, 1), f0[sel, None], f90[sel, None],
                             alpha[sel, None])
            num[sel] += wgt[:, None] * np.einsum("ikc,ikc->ic", f, power[qy, qx])
    ok = den > 0
    out[ys[ok], xs[ok]] = num[ok] / den[ok, None]
    return out


def spec_gather_gpu(ctx, power, direction, area, surface_id, normal, valid, radius, view,
                    params, normal_threshold):
    """``spec_gather_numpy`` on the GPU (float32); (H, W, 3) float32."""
    spec = SpecPass(ctx, area, surface_id, normal, valid, radius, params, normal_threshold,
                    np.asarray(power).shape[2])
    try:
        spec.photons(power, direction)
        return spec.gather(view)
    finally:
        spec.release()


class SpecPass:
    """``spec_gather_gpu``'s GL objects, kept: the program, the texel maps and the
    reservoirs' texture arrays are made once; ``photons`` writes new reservoirs into
    them, ``gather(view)`` writes only the eye's directions and draws."""

    def __init__(self, ctx, area, surface_id, normal, valid, radius, params,
                 normal_threshold, reservoirs):
        from .gather import _input, _program, _target

        sid = np.asarray(surface_id).astype(np.int32)
        h, w = sid.shape
        k = int(reservoirs)
        self.ctx, self.size, self.k = ctx, (w, h), k
        self.keep = (sid > 0) if valid is None else (sid > 0) & np.asarray(valid, bool)
        area = np.where(self.keep, np.asarray(area, np.float64), 0.0)
        self.threshold = float(normal_threshold)
        todo = (sid > 0) & params.spec
        self.radius = np.where(todo, _radius(radius, sid), 0).astype(np.float32)
        self.objects = []
        gl_context.bind_default_framebuffer(ctx)  # no dangling binding from an earlier pass
        try:
            geo = np.zeros((h, w, 4), np.float32)
            geo[..., :3] = normal
            geo[..., 3] = area
            f0 = np.zeros((h, w, 4), np.float32)
            f0[..., :3] = params.f0
            f0[..., 3] = params.alpha
            f90 = np.zeros((h, w, 4), np.float32)
            f90[..., :3] = params.f90
            zero = np.zeros((k, h, w, 4), np.float32)
            size, objects = self.size, self.objects
            self.eye = _input(ctx, objects, np.zeros((h, w, 4), np.float32), 4, "f4", size)
            # K layers of a texture array: reservoir k of texel (x, y) at layer k.
            self.power = _input(ctx, objects, zero, 4, "f4", size, layers=k)
            self.direction = _input(ctx, objects, zero, 4, "f4", size, layers=k)
            self.units = [("surface_id", _input(ctx, objects, sid, 1, "i4", size)),
                          ("geometry", _input(ctx, objects, geo, 4, "f4", size)),
                          ("eye_radius", self.eye),
                          ("fresnel0", _input(ctx, objects, f0, 4, "f4", size)),
                          ("fresnel90", _input(ctx, objects, f90, 4, "f4", size)),
                          ("photon_power", self.power), ("photon_dir", self.direction)]
            self.program, self.vao = _program(ctx, "gather_view.frag.glsl", objects)
            self.fbo = _target(ctx, size, objects)
        except Exception:
            self.release()
            raise
        finally:
            gl_context.bind_default_framebuffer(ctx)

    def photons(self, power, direction):
        """The reservoirs' photons (H, W, K, 3) each (none at texels not kept)."""
        k, (w, h) = self.k, self.size
        pw = np.zeros((k, h, w, 4), np.float32)
        pw[..., :3] = np.moveaxis(np.where(self.keep[..., None, None], power, 0.0), 2, 0)
        dr = np.zeros((k, h, w, 4), np.float32)
        dr[..., :3] = np.moveaxis(np.asarray(direction), 2, 0)
        self.power.write(pw.tobytes())
        self.direction.write(dr.tobytes())

    def gather(self, view, most=None):
        """The lobe's share of L (H, W, 3) float32 for unit directions ``view`` to the
        eye (with ``most``: at radii of at most that many texels)."""
        from .gather import _draw, _read

        eye = np.zeros(self.size[::-1] + (4,), np.float32)
        eye[..., :3] = view
        eye[..., 3] = self.radius if most is None else np.minimum(self.radius, most)
        try:
            self.eye.write(eye.tobytes())
            _draw(self.ctx, self.program, self.vao, self.fbo, self.units,
                  {"reservoirs": self.k, "normal_threshold": self.threshold,
                   "strict_normals": self.threshold >= 1.0})
            result = _read(self.fbo, self.size)
        finally:
            gl_context.bind_default_framebuffer(self.ctx)
        return np.ascontiguousarray(result[..., :3])

    def release(self):
        for obj in reversed(self.objects):
            obj.release()
        self.objects = []


def _lobe_window(spec, surface_id, radius):
    """(rows, cols) slices of the smallest window that holds every lobe texel and the
    neighbours within its gather radius."""
    rad = _radius(radius, np.asarray(surface_id))
    ys, xs = np.nonzero(spec & (rad > 0))
    if not ys.size:
        return slice(0, 0), slice(0, 0)
    r = int(rad[ys, xs].max())
    h, w = spec.shape
    return (slice(max(ys.min() - r, 0), min(ys.max() + r + 1, h)),
            slice(max(xs.min() - r, 0), min(xs.max() + r + 1, w)))


@dataclass
class ViewResult:
    radiance: np.ndarray   # (H, W, 3) L toward the eye, W m^-2 sr^-1
    specular: np.ndarray   # (H, W, 3) its microfacet share
    method_used: str       # 'GPU', 'NUMPY' or 'NONE' (no lobe anywhere)
    warnings: list = field(default_factory=list)


def view_gather(irradiance, dirs, area, surface_id, normal, position, valid, radius, eye,
                params, normal_threshold, use_gpu=True, lobes=None):
    """L toward ``eye`` (H, W, 3) from the surface gather's irradiance E (H, W, 3) and the
    direction maps ``dirs`` (photon_dirs.DirectionMaps, or None when no texel has a
    lobe): kd (1 - F_d) E / pi + the microfacet gather. ``lobes`` (H, W) bool: gather
    the microfacet lobe only there (None: at every lobe texel); elsewhere L is the
    diffuse lobe's and ``specular`` 0."""
    viewer = ViewGatherer(area, surface_id, normal, position, valid, radius, params,
                          normal_threshold, use_gpu=use_gpu, lobes=lobes)
    try:
        viewer.photons(dirs)
        return viewer.gather(irradiance, eye)
    finally:
        viewer.release()


class ViewGatherer:
    """``view_gather`` of one image, kept between eyes (the live preview's Specular
    View): the lobe texels' window and its GL pass (SpecPass) are made once;
    ``photons(dirs)`` takes new reservoirs (a refresh), ``gather(irradiance, eye)``
    changes only what depends on the eye. ``release()`` frees the GL objects."""

    def __init__(self, area, surface_id, normal, position, valid, radius, params,
                 normal_threshold, use_gpu=True, lobes=None):
        if lobes is not None:
            params = replace(params, spec=params.spec & np.asarray(lobes, bool))
        self.params, self.normal, self.position = params, normal, position
        self.surface_id = np.asarray(surface_id)
        self.threshold, self.use_gpu = normal_threshold, use_gpu
        # Only the window of the lobe texels and their neighbours is gathered (the
        # gather reads nothing farther than a texel's radius): the same result.
        self.box = box = _lobe_window(params.spec, surface_id, radius)
        self.lobed = bool(params.spec[box].any())
        self.window = (np.asarray(area)[box], self.surface_id[box], np.asarray(normal)[box],
                       None if valid is None else np.asarray(valid)[box],
                       None if radius is None else np.asarray(radius)[box])
        self.window_params = TexelParams(**{
            f.name: None if getattr(params, f.name) is None else getattr(params, f.name)[box]
            for f in fields(params)})
        self.dirs = None
        self.spec = None  # the SpecPass, on the GPU

    def photons(self, dirs):
        """New direction maps (photon_dirs.DirectionMaps, or None)."""
        self.dirs = dirs
        if dirs is None or not self.lobed:
            return
        box = self.box
        self.power = dirs.chroma[box].astype(np.float64) * dirs.weight[box][..., None]
        self.direction = dirs.direction[box]
        ctx = gl_context.get_context() if self.use_gpu else None
        if ctx is None:
            return
        # `with ctx`: our context current for the pass, the caller's restored after
        # (Blender's may be current), as the other gathers do.
        with ctx:
            if self.spec is not None and self.spec.k != self.power.shape[2]:
                self.spec.release()
                self.spec = None
            if self.spec is None:
                self.spec = SpecPass(ctx, *self.window, self.window_params, self.threshold,
                                     self.power.shape[2])
            self.spec.photons(self.power, self.direction)

    def gather(self, irradiance, eye, most=None):
        """ViewResult: L toward ``eye`` from the photons last given; ``most``: the lobe
        gathered at radii of at most that many texels (a quick picture)."""
        view = view_directions(self.position, eye)
        radiance = diffuse_weight(self.params, self.normal, view) * \
            np.asarray(irradiance, np.float64) / np.pi
        spec = np.zeros_like(radiance)
        method = "NONE"
        if self.dirs is not None and self.lobed:
            box = self.box
            if self.spec is not None:
                with self.spec.ctx:
                    spec[box] = self.spec.gather(view[box], most)
                method = "GPU"
            else:
                area, sid, normal, valid, radius = self.window
                if most is not None:
                    radius = np.minimum(_radius(radius, sid), most)
                spec[box] = spec_gather_numpy(self.power, self.direction, area, sid, normal,
                                              valid, radius, view[box], self.window_params,
                                              self.threshold)
                method = "NUMPY"
            spec = spec * multiscatter_scale(self.params, self.normal, view)
        radiance = radiance + spec
        radiance[self.surface_id == 0] = 0.0
        return ViewResult(radiance=radiance, specular=spec, method_used=method)

    def release(self):
        if self.spec is not None:
            with self.spec.ctx:
                self.spec.release()
            self.spec = None


def chart_materials(records, chart_ids, size=None):
    """(top + 1,) int: the material of every surface id (chart), the one covering most
    of the chart's area (-1 where none). records: objects with corner_positions and
    material (T,) per triangle; chart_ids (T,) per record."""
    top = max([int(np.max(ids)) for ids in chart_ids if len(ids)] + [0])
    n_mat = max([int(np.max(r.material)) for r in records if len(r.material)] + [0]) + 1
    acc = np.zeros((top + 1, n_mat))
    for r, ids in zip(records, chart_ids):
        c = r.corner_positions
        a = 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)
        np.add.at(acc, (np.asarray(ids, np.int64), np.asarray(r.material, np.int64)), a)
    out = np.where(acc.max(axis=1) > 0, acc.argmax(axis=1), -1)
    return out


# ------------------------------------------------------------------ the bake's hooks

def baked_brdfs(scene):
    """The Brdf (None = diffuse) of every material a baked object uses
    (``bake_run.SceneDescription``)."""
    used = sorted({int(m) for r in scene.bake_records for m in np.unique(r.material)})
    return [getattr(scene.materials[m], "brdf", None) for m in used]


def collects_directions(settings, scene):
    """Directions are kept only for 'VIEW' bakes with a baked material that has a
    specular lobe: an all-diffuse VIEW bake is albedo x E/pi, which needs none."""
    return settings.specular == "VIEW" and scene is not None and \
        needs_directions(baked_brdfs(scene))


def _brdfs(scene):
    return [getattr(m, "brdf", None) or Brdf("DIFFUSE", tuple(m.albedo)) for m in scene.materials]


def _material_map(group):
    """(H, W) material index of every texel (its chart's), -1 where none."""
    lut = chart_materials(group.records, group.chart_ids)
    sid = np.asarray(group.maps.surface_id, dtype=np.int64)
    material_map = np.where(sid <= lut.size - 1, lut[np.minimum(sid, lut.size - 1)], -1)
    material_map[sid == 0] = -1
    return material_map


def group_params(scene, group):
    """The TexelParams of one lightmap group of a bake's SceneDescription ``scene`` (the
    live preview's View refreshes)."""
    return texel_params(_brdfs(scene), _material_map(group))


def hit_radiance(run):
    """The final gather's lookups (``final_gather.Radiance``) over every lightmap of the
    run: each texel's irradiance, direct light included (with INDIRECT lighting it is
    computed once for these lookups: the light a glossy texel sees leaving a wall is
    all the wall reflects)."""
    from ..engine import bake_gather, final_gather

    d = run.scene
    images = []
    for g in run.groups:
        e = np.asarray(g.irradiance, np.float64)
        if run.settings.lighting != "FULL":
            if g.view_direct is None:
                g.view_direct = bake_gather.direct_irradiance(run, g)
            e = e.copy()
            e[g.maps.surface_id > 0] += g.view_direct
        images.append({"irradiance": e, "surface_id": np.asarray(g.maps.surface_id),
                       "valid": g.valid})
    tri_material = np.concatenate([np.asarray(r.material, np.int64) for r in d.records])
    emitting = [max(m.emission) > 0 for m in d.materials]
    return final_gather.Radiance(run.tscene, images, tri_material, _brdfs(d), emitting)


def final_gather_mask(params, normal, view, radius, reservoirs):
    """(H, W) bool: the lobe texels whose reservoir estimate would be noisier than
    FINAL_GATHER_NOISE (final_gather.reservoir_noise of the reservoir photons the
    gather's radius holds; every lobe texel where no reservoirs were kept)."""
    from ..engine import final_gather

    spec = params.spec
    out = np.zeros(spec.shape, bool)
    if not spec.any():
        return out
    nv = np.clip(np.einsum("...k,...k->...", np.asarray(normal, np.float64), view), 0.0, 1.0)
    photons = (np.asarray(radius, np.float64) + 0.5) ** 2 * np.pi * max(int(reservoirs), 0)
    grid = np.linspace(0.05, 1.0, 20)
    for a in np.unique(params.alpha[spec]):
        sel = spec & (params.alpha == a)
        table = final_gather.reservoir_noise(a, grid, 1)
        noise = np.interp(nv[sel], grid, table) / np.sqrt(np.maximum(photons[sel], 1e-12))
        out[sel] = noise > FINAL_GATHER_NOISE
    return out


def apply(run, group, radiance=None):
    """'VIEW': group.view = L toward the scene camera (H, W, 3) from the group's gathered
    irradiance and direction maps; returns it (the caller stores it in place of E/pi).
    The lobes too sharp for the reservoirs (``final_gather_mask``) take the final
    gather through ``radiance()`` (it returns ``hit_radiance(run)``), their unbaked
    share the reservoir estimate."""
    from ..engine import final_gather
    from ..engine.lights import LUMINANCE

    s = run.settings
    d = run.scene
    maps = group.maps
    if d.eye is None:
        run.warnings.add("Specular View needs the scene's camera: there is none, so the "
                         "lightmap holds E/pi as with Specular Diffuse")
        return np.asarray(group.irradiance, np.float64) / np.pi
    if s.lighting == "FULL":
        run.warnings.add("Specular View with Full lighting: the direct light is baked with "
                         "the diffuse lobe only (its highlights are missing); bake Indirect "
                         "and let the renderer add the direct light")
    brdfs = _brdfs(d)
    material_map = _material_map(group)
    sid = np.asarray(maps.surface_id, dtype=np.int64)
    params = texel_params(brdfs, material_map)
    radius = group.radius if group.radius is not None else \
        np.full(sid.shape, max(int(s.kernel_radius), 1))
    dirs = getattr(group, "dirs", None)
    if dirs is not None:
        radius = np.maximum(radius, spec_min_radius(dirs.reservoirs))
    view = view_directions(maps.position, d.eye)
    fg = final_gather_mask(params, maps.normal, view, radius,
                           0 if dirs is None else dirs.reservoirs)
    if group.valid is not None:
        fg &= np.asarray(group.valid, bool)
    fg &= sid > 0
    if dirs is None and (params.spec & ~fg & (sid > 0)).any():
        run.warnings.add("No photon directions were collected for this lightmap: its "
                         "glossy lobes are missing")
    final = fg.any() and radiance is not None
    # The reservoirs' lobe is gathered only where it is used: the texels left out of
    # the final gather, and those whose final gather hands it a share (the GPU pass and
    # its inputs are most of a VIEW bake's gather where every lobe texel gathers).
    lobes = None
    if final:
        lobes = ~fg
        ys, xs = np.nonzero(fg)
        total, lost, weight = final_gather.gather(
            run.tscene, radiance(), np.asarray(maps.position, np.float64)[ys, xs],
            np.asarray(maps.normal, np.float64)[ys, xs], view[ys, xs], params.f0[ys, xs],
            params.f90[ys, xs], params.alpha[ys, xs], final_gather.SAMPLES,
            int(s.seed), [id(g) for g in run.groups].index(id(group)))
        share = np.divide(lost, weight, out=np.zeros_like(lost), where=weight > 0)
        lobes[ys, xs] = share.max(axis=1) > 0
    result = view_gather(group.irradiance, dirs, maps.area,
                         maps.surface_id, maps.normal, maps.position, group.valid, radius,
                         d.eye, params, s.normal_threshold, lobes=lobes)
    radiance_out = result.radiance
    if final:
        # result.specular carries the multiple-scattering scale already.
        scale = multiscatter_scale(params, maps.normal, view)[ys, xs]
        spec = total * scale + share * result.specular[ys, xs]
        radiance_out = radiance_out.copy()
        radiance_out[ys, xs] += spec - result.specular[ys, xs]
        _name_sharp_lobes(run, d, material_map[ys, xs], share @ LUMINANCE,
                          dirs is not None)
    group.final_gathered = fg
    group.view = radiance_out
    return radiance_out


def _name_sharp_lobes(run, d, materials, share, have_dirs):
    """Name the sharp-lobed materials whose final gather met much unbaked geometry (the
    reservoirs, or nothing without them, stand in for that share)."""
    for m in np.unique(materials):
        part = float(share[materials == m].mean())
        if part <= UNBAKED_SHARE_WARNING:
            continue
        stand_in = "the photon directions stand in there and are noisy" if have_dirs \
            else "nothing stands in there"
        run.warnings.add(
            f"Material '{d.materials[int(m)].name}': {part:.0%} of its glossy lobe sees "
            f"geometry without a lightmap (or a metal, or back faces); {stand_in}: bake "
            "those objects too for a clean reflection")
