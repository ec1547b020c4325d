"""Light sources: how much flux each Blender light emits, photons sampled from it, and
its direct irradiance at surface points (next-event estimation). Pure numpy.

Conventions (docs/physics.md; measured against Cycles by tests/test_bake.py): a point light of power P emits P
watts isotropically. A radius r > 0 is Cycles' Soft Falloff (Blender's default) or,
with Soft Falloff off, a uniform-radiance sphere of radius r. The sphere lights a point
at distance d outside it exactly as the point light does (P cos / (4 pi d^2)); Soft
Falloff is Cycles' disk of radius r facing each lit point, of the sphere's radiance
P / (4 pi^2 r^2), which gives P cos / (4 pi (d^2 + r^2)): the point light's irradiance
times d^2 / (d^2 + r^2), less light near the lamp and less in all (measured in Cycles
5.0: a floor 1 m under r = 0.3 reads 0.92 of the point light at its centre, and the
sphere 1.000; ``soft_falloff_weight``). Neither blocks light: Cycles' rays pass through
a lamp, so the closed room's indirect light is the same for r = 0 and a sphere of
r = 0.3 (to 0.04 %, measured). A spot is that point light masked by Cycles' cone attenuation; an area light
emits P one-sided, Lambertian, towards its local -Z; a sun of strength S gives S W/m^2
on a plane facing it; an emitting mesh triangle of radiance L emits 2 pi L A (both
sides). Colour multiplies the flux per RGB channel.

The spot attenuation is Cycles' (intern/cycles/kernel/light/spot.h and
scene/light.cpp, Blender 4.x-5.0):
    att = smoothstep((cos_theta - cos(size/2)) * spot_smooth),
    spot_smooth = 1 / ((1 - cos(size/2)) * blend),  smoothstep(f) = 3f^2 - 2f^3 on [0, 1].
Cycles evaluates it on the direction in the light's (scaled) frame; we use the
unscaled frame (an object scale that squashes the cone is ignored).
"""
import functools
import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from . import ies as _ies

LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
KINDS = ("POINT", "SPOT", "AREA", "SUN")
SHAPES = ("SQUARE", "RECTANGLE", "DISK", "ELLIPSE")
_IDENTITY = tuple(float(v) for v in np.eye(4).reshape(-1))
# Direct lighting evaluates points x samples rays at once; this bounds the arrays.
_RAYS_PER_BLOCK = 1 << 20


@dataclass(frozen=True)
class Light:
    """One Blender light, read out of bpy by the adapter.

    color_power: POINT/SPOT/AREA: power in W times colour; SUN: strength times colour
    (W/m^2). matrix_world: 16 floats, row-major 4x4 (position = translation, the light
    shines along local -Z). radius: point/spot soft size. spot_size: full cone angle
    (radians). size/size_y: area extents (DISK/ELLIPSE: diameters). spread: an area
    light's full spread angle (radians; pi: a plain Lambertian emitter). angle: sun's
    full angular diameter (radians). soft_falloff: a point/spot light's radius is Cycles'
    Soft Falloff disk (Blender's default, ``use_soft_falloff``) rather than a sphere.
    shadow: False where the light casts no shadows (Blender's Light > Shadow off): its
    light reaches every surface its rays cross, as if nothing stood in the way.
    receivers, blockers: light linking (Blender 4.0+, Cycles): (included object names or
    None, excluded names), the objects the light lights and the objects that shadow it;
    None: every object (``link_masks``). profile: a point or spot light's IES profile
    (engine.ies.Profile, Cycles' IES Texture node): its intensity towards a direction w
    (from the light) is the isotropic light's times the profile's value for w in the
    light's frame (``profile_factor``); None: isotropic.
    """
    name: str
    kind: str
    color_power: tuple
    matrix_world: tuple = _IDENTITY
    radius: float = 0.0
    spot_size: float = math.pi / 4
    spot_blend: float = 0.0
    shape: str = "SQUARE"
    size: float = 1.0
    size_y: float = 1.0
    angle: float = 0.0
    spread: float = math.pi
    soft_falloff: bool = False
    shadow: bool = True
    receivers: tuple = None
    blockers: tuple = None
    profile: object = None  # ies.Profile of a point / spot light's IES Texture node


def _members(spec, object_names):
    """(O,) bool: the objects a light linking set holds, as Blender defines it: only
    included objects named, those; only excluded, all others; both, the included ones
    less the excluded. None: every object."""
    names = list(object_names)
    if spec is None:
        return np.ones(len(names), dtype=bool)
    include, exclude = spec
    exclude = set(exclude or ())
    if include:
        include = set(include)
        return np.array([n in include and n not in exclude for n in names], dtype=bool)
    return np.array([n not in exclude for n in names], dtype=bool)


def link_masks(light, object_names):
    """(receive, block): (O,) bool over ``object_names``, the objects the light lights
    and those that stand in its way (none for a light whose Shadow is off); None where
    it lights and is shadowed by every object (the plain case)."""
    if light.receivers is None and light.blockers is None and light.shadow:
        return None
    receive = _members(light.receivers, object_names)
    block = _members(light.blockers, object_names) if light.shadow else \
        np.zeros(len(list(object_names)), dtype=bool)
    return receive, block


def soft_r2(light):
    """r^2 of a point/spot light whose radius is a Soft Falloff disk; 0 for every other
    light (the photons' first hit is then weighted by ``soft_falloff_weight``)."""
    if light.kind in ("POINT", "SPOT") and light.soft_falloff and light.radius > 0:
        return float(light.radius) ** 2
    return 0.0


def soft_falloff_weight(dist_sq, r2):
    """d^2 / (d^2 + r^2): what Cycles' Soft Falloff disk of radius r delivers at distance
    d from the lamp, relative to the point light (a source of radiance L subtending a
    cone of half-angle a, all above the horizon, gives pi L sin^2(a) cos: for the disk
    facing the point sin^2(a) = r^2 / (d^2 + r^2), for the sphere r^2 / d^2)."""
    return dist_sq / (dist_sq + r2)


@dataclass
class MeshEmitter:
    """Emissive mesh triangles: (T, 3, 3) world positions, (T, 3) radiance
    (emission strength times colour, W/(m^2 sr)); receivers / blockers: the mesh
    object's light linking, as Light's."""
    name: str
    triangles: np.ndarray
    radiance: np.ndarray
    receivers: tuple = None
    blockers: tuple = None
    shadow = True  # a mesh's light is always shadowed (no Shadow switch)


# --------------------------------------------------------------------------- helpers

def luminance(rgb):
    return float(np.dot(np.asarray(rgb, dtype=np.float64), LUMINANCE))


def direct_flux_cap(lights, emitters, scene_center, scene_radius, texel_area):
    """The most direct irradiance (W/m^2) each texel of ``texel_area`` (m^2) may receive,
    or None where no cap applies. A point sample of 1/r^2 next to a light (a lamp
    touching a wall) gives one texel 1e8 times the light's flux; no texel can receive
    more than every source emits, so E x A is bounded by that total: a no-op for any
    honest texel, a cap on that firefly. A sun's flux is unbounded (it lights the whole
    scene), so with a sun there is no cap."""
    if any(l.kind == "SUN" for l in lights):
        return None
    total = sum(float(np.max(emitted_flux(l, scene_center, scene_radius))) for l in lights)
    total += sum(float(np.max(emitter_flux(e))) for e in emitters)
    if total <= 0:
        return None
    return total / np.maximum(texel_area, 1e-300)


def _matrix(light):
    return np.asarray(light.matrix_world, dtype=np.float64).reshape(4, 4)


def _frame(light):
    """Position and the unit rotation axes (x, y, z) of the light (scale removed)."""
    m = _matrix(light)
    axes = m[:3, :3]
    norms = np.linalg.norm(axes, axis=0)
    norms[norms == 0] = 1.0
    return m[:3, 3].copy(), axes / norms


def _normalize(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _orthonormal_basis(n):
    """Two unit tangents per unit normal (m, 3) (Duff et al. 2017, branchless)."""
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], axis=1)
    s = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    return t, s


def _local_to_world(local, n):
    return _to_world(local[:, 0], local[:, 1], local[:, 2], n)


def _to_world(lx, ly, lz, n):
    """lx t + ly s + lz n (m, 3) in the frame of _orthonormal_basis(n), written column by
    column (the same arithmetic as stacking the tangents, without the (m, 3) temporaries).
    n (m, 3), or one normal (3,) for all."""
    n = np.asarray(n, dtype=np.float64)
    if n.ndim == 1:
        (t, s) = (x[0] for x in _orthonormal_basis(n[None, :]))
        out = np.empty((np.shape(lx)[0], 3))
        for c in range(3):
            out[:, c] = lx * t[c] + ly * s[c] + lz * n[c]
        return out
    nx, ny, nz = n[:, 0], n[:, 1], n[:, 2]
    sign = (nz >= 0) * 2.0 - 1.0  # +1 where nz >= 0 (also -0.0), else -1
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    out = np.empty((n.shape[0], 3))
    out[:, 0] = lx * (1 + sign * nx ** 2 * a) + ly * b + lz * nx
    out[:, 1] = lx * (sign * b) + ly * (sign + ny ** 2 * a) + lz * ny
    out[:, 2] = lx * (-sign * nx) + ly * -ny + lz * nz
    return out


def _cos_sin(phi):
    """cos and sin of angles (float64 in and out), evaluated in float32: ~1e-7, the
    precision the ray casts take directions in anyway, at a tenth of float64's cost."""
    p32 = phi.astype(np.float32)
    return np.cos(p32).astype(np.float64), np.sin(p32).astype(np.float64)


def uniform_sphere(n, rng):
    z = rng.uniform(-1.0, 1.0, n)
    phi = rng.uniform(0.0, 2 * math.pi, n)
    r = np.sqrt(np.maximum(0.0, 1 - z * z))
    c, s = _cos_sin(phi)
    out = np.empty((z.shape[0], 3))
    np.multiply(r, c, out=out[:, 0])
    np.multiply(r, s, out=out[:, 1])
    out[:, 2] = z
    return out


def cosine_hemisphere(normals, rng):
    """Cosine-weighted unit directions around each unit normal (m, 3)."""
    return _cosine_local(normals.shape[0], rng, normals)


def cosine_hemisphere_about(normal, m, rng):
    """m cosine-weighted unit directions around one unit normal (3,): the same directions
    as cosine_hemisphere(np.tile(normal, (m, 1)), rng), the frame built once."""
    return _cosine_local(int(m), rng, np.asarray(normal, dtype=np.float64).reshape(3))


def _cosine_local(m, rng, normals):
    u1, u2 = rng.random(m), rng.random(m)
    r = np.sqrt(u1)
    c, s = _cos_sin(2 * math.pi * u2)
    return _to_world(r * c, r * s, np.sqrt(1.0 - u1), normals)  # u1 < 1


def _cone_directions(axis, cos_max, u1, u2):
    """Directions uniform in solid angle within a cone of half-angle acos(cos_max)
    around unit axes (m, 3) (or one axis (3,))."""
    axis = np.broadcast_to(axis, (u1.shape[0], 3))
    cos_t = 1 - u1 * (1 - cos_max)
    sin_t = np.sqrt(np.maximum(0.0, 1 - cos_t * cos_t))
    phi = 2 * math.pi * u2
    local = np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=1)
    return _local_to_world(local, np.ascontiguousarray(axis))


def _concentric_disk(u1, u2):
    """Shirley-Chiu map of the unit square onto the unit disk (keeps stratification)."""
    a, b = 2 * u1 - 1, 2 * u2 - 1
    r = np.where(np.abs(a) > np.abs(b), a, b)
    with np.errstate(divide="ignore", invalid="ignore"):
        phi = np.where(np.abs(a) > np.abs(b), (math.pi / 4) * (b / a),
                       math.pi / 2 - (math.pi / 4) * (a / b))
    phi = np.where((a == 0) & (b == 0), 0.0, phi)
    return r * np.cos(phi), r * np.sin(phi)


def _stratified(m, s, dims, rng):
    """Latin-hypercube samples (m, s, dims) in [0, 1): each dimension stratified into
    s strata per point, strata paired by independent random permutations."""
    out = np.empty((m, s, dims))
    for d in range(dims):
        strata = np.argsort(rng.random((m, s)), axis=1) if d else np.broadcast_to(np.arange(s), (m, s))
        out[:, :, d] = (strata + rng.random((m, s))) / s
    return out


def smoothstep(f):
    f = np.clip(f, 0.0, 1.0)
    return f * f * (3 - 2 * f)


def spot_attenuation(light, cos_theta):
    """Cycles' spot cone attenuation for cosines to the spot axis."""
    c = math.cos(light.spot_size / 2)
    cos_theta = np.asarray(cos_theta, dtype=np.float64)
    if light.spot_blend <= 0:
        return (cos_theta > c).astype(np.float64)
    smooth = 1.0 / ((1 - c) * light.spot_blend)
    return smoothstep((cos_theta - c) * smooth)


def profile_factor(light, directions):
    """(k,) a light's IES profile for unit world directions (k, 3) leaving it; None for
    a light without one."""
    if light.profile is None:
        return None
    _, axes = _frame(light)
    return _ies.evaluate(light.profile, np.asarray(directions, np.float64) @ axes)


def _profiled(light):
    return light.profile is not None and light.kind in ("POINT", "SPOT")


def _profile_table(light):
    return _table_of(light.profile, light.kind, float(light.spot_size), float(light.spot_blend))


@functools.lru_cache(maxsize=64)
def _table_of(profile, kind, spot_size, spot_blend):
    """The profile's photon direction table (times a spot's cone attenuation)."""
    extra = None
    if kind == "SPOT":
        cone = SimpleNamespace(spot_size=spot_size, spot_blend=spot_blend)
        extra = lambda local: spot_attenuation(cone, -local[:, 2])  # the axis is -Z
    return _ies.direction_table(profile, extra)


@functools.lru_cache(maxsize=64)
def _area_profile_mean(profile, spread):
    """The profile's mean over an area light's emission (cosine-weighted about its -Z,
    times its spread's attenuation): a 512 x 512 stratified quadrature."""
    k = 512
    u1, u2 = np.meshgrid((np.arange(k) + 0.5) / k, (np.arange(k) + 0.5) / k, indexing="ij")
    r, phi = np.sqrt(u1.ravel()), 2 * math.pi * u2.ravel()
    cos_t = np.sqrt(1.0 - u1.ravel())
    local = np.stack([r * np.cos(phi), r * np.sin(phi), -cos_t], axis=1)
    weight = np.ones(local.shape[0])
    if spread < math.pi:
        weight = spread_attenuation(SimpleNamespace(spread=spread), r / cos_t)
    return float((_ies.evaluate(profile, local) * weight).sum() / max(weight.sum(), 1e-300))


def spot_fraction(light):
    """Fraction of the isotropic point-light flux a spot lets through:
    (1/2) * integral over cos_theta in [c, 1] of the attenuation."""
    c = math.cos(light.spot_size / 2)
    if light.spot_blend <= 0:
        return (1 - c) / 2
    w = (1 - c) * light.spot_blend  # width of the smoothstep ramp in cos_theta
    a = min(1.0, (1 - c) / w)       # how much of the ramp fits below cos_theta = 1
    ramp = w * (a ** 3 - a ** 4 / 2)  # integral of 3t^2 - 2t^3 from 0 to a, times w
    plateau = max(0.0, (1 - c) - w)
    return (ramp + plateau) / 2


def _area_geometry(light):
    """Centre, world half-extent vectors (u, v) incl. object scale, unit emitting
    normal (-Z) and area."""
    m = _matrix(light)
    size_y = light.size_y if light.shape in ("RECTANGLE", "ELLIPSE") else light.size
    u = m[:3, 0] * (light.size / 2)
    v = m[:3, 1] * (size_y / 2)
    n = -_normalize(np.cross(m[:3, 0], m[:3, 1]))
    area = np.linalg.norm(np.cross(u, v)) * 4
    if light.shape in ("DISK", "ELLIPSE"):
        area *= math.pi / 4
    return m[:3, 3].copy(), u, v, n, area


def _area_points(light, u1, u2):
    centre, u, v, _, _ = _area_geometry(light)
    if light.shape in ("DISK", "ELLIPSE"):
        a, b = _concentric_disk(u1, u2)
    else:
        a, b = 2 * u1 - 1, 2 * u2 - 1
    out = np.empty((a.shape[0], 3))
    for c in range(3):  # centre + a u + b v, column by column (no (n, 3) temporaries)
        out[:, c] = centre[c] + a * u[c] + b * v[c]
    return out


def _sun_axis(light):
    return -_frame(light)[1][:, 2]


def _half_spread(light):
    """An area light's half spread angle, or None where it spreads over the whole
    hemisphere (a plain Lambertian emitter)."""
    h = 0.5 * float(light.spread)
    return None if h >= math.pi / 2 - 1e-6 else max(h, 1e-4)


def spread_attenuation(light, tan_theta):
    """Cycles' area-light spread (a soft box's grid): the radiance leaving at angle
    theta to the light's normal is scaled by max(1 - tan(theta) / tan(h), 0), h half the
    spread, and by ``spread_normalization`` so that the light emits its power whatever
    the spread (measured against Cycles' bake: a 20 x 20 m floor under a 0.3 m light
    receives 99.2 / 100.1 / 100.5 W of 100 at spreads 180 / 90 / 40 degrees; README,
    Lights)."""
    h = _half_spread(light)
    if h is None:
        return np.ones_like(np.asarray(tan_theta, dtype=np.float64))
    att = np.maximum(1.0 - np.asarray(tan_theta, dtype=np.float64) / math.tan(h), 0.0)
    return att / spread_normalization(h)


def spread_normalization(h):
    """2 int_0^h cos sin (1 - tan / tan h) d theta = the share of a Lambertian emitter's
    power that the attenuated profile keeps: sin^2(h) - (h - sin h cos h) / tan h
    (by parts: int sin^2 = (h - sin h cos h) / 2)."""
    return math.sin(h) ** 2 - (h - math.sin(h) * math.cos(h)) / math.tan(h)


def _spread_directions(normal, n, h, rng):
    """n directions about ``normal`` distributed as cos(theta) (1 - tan theta / tan h)
    (the spread profile, importance sampled exactly): cosine-distributed inside the
    cone theta <= h (sin^2 theta uniform in [0, sin^2 h]), each kept with probability
    1 - tan theta / tan h (about a third to a half are kept, whatever h)."""
    s2 = math.sin(h) ** 2
    tan_h = math.tan(h)
    kept, total = [], 0
    while total < n:
        k = max(64, int((n - total) * 3))
        sin2 = rng.random(k) * s2
        tan_t = np.sqrt(sin2 / np.maximum(1.0 - sin2, 1e-300))
        keep = rng.random(k) < 1.0 - tan_t / tan_h
        kept.append(sin2[keep])
        total += int(keep.sum())
    sin2 = np.concatenate(kept)[:n]
    sin_t, cos_t = np.sqrt(sin2), np.sqrt(1.0 - sin2)
    phi = 2 * math.pi * rng.random(n)
    local = np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=1)
    return _local_to_world(local, np.broadcast_to(np.asarray(normal, np.float64), (n, 3)))


# --------------------------------------------------------------------------- flux

def emitted_flux(light, scene_center=None, scene_radius=1.0):
    """Total flux (3,) in watts the light emits into the scene. SUN: S pi R^2 through
    the disc of radius R = scene_radius perpendicular to the sun, centred on the scene."""
    cp = np.asarray(light.color_power, dtype=np.float64)
    if _profiled(light):
        # P/(4 pi) x the profile (x the cone) over the sphere
        return cp * _profile_table(light).mean
    if light.profile is not None and light.kind == "AREA":
        return cp * _area_profile_mean(light.profile, float(light.spread))
    if light.kind == "POINT" or light.kind == "AREA":
        return cp.copy()
    if light.kind == "SPOT":
        return cp * spot_fraction(light)
    if light.kind == "SUN":
        return cp * (math.pi * float(scene_radius) ** 2)
    raise ValueError(f"unknown light kind {light.kind!r}")


def _sphere_origins(centre, radius, directions, rng):
    """Emission points of a uniform-radiance sphere for given directions: uniform over
    the disc the sphere projects perpendicular to each direction, lifted onto the
    hemisphere facing it (exactly the sphere's emission distribution)."""
    n = directions.shape[0]
    if radius <= 0:
        return np.broadcast_to(centre, (n, 3)).copy()
    a, b = _concentric_disk(rng.random(n), rng.random(n))
    h = np.sqrt(np.maximum(0.0, 1 - a * a - b * b))
    local = np.stack([a, b, h], axis=1)
    return centre + radius * _local_to_world(local, directions)


def sample_photons(light, n, rng, scene_center=None, scene_radius=1.0):
    """n photons of the light: origins (n, 3), unit directions (n, 3), flux (n, 3) with
    every photon carrying emitted_flux / n."""
    n = int(n)
    flux = np.broadcast_to(emitted_flux(light, scene_center, scene_radius) / max(n, 1), (n, 3)).copy()
    pos, axes = _frame(light)
    # A Soft Falloff lamp's photons leave its centre (its disk faces whatever it lights;
    # the photon tracer weights their first hit by soft_falloff_weight).
    sphere_r = 0.0 if soft_r2(light) else light.radius
    if _profiled(light):
        # Directions by the profile's table (times the cone), each photon weighted by
        # the exact profile over the table's density: P/(4 pi) f(w) / (n p(w)).
        local, pdf = _ies.sample(_profile_table(light), n, rng)
        d = local @ axes.T
        f = _ies.evaluate(light.profile, local)
        if light.kind == "SPOT":
            f = f * spot_attenuation(light, -local[:, 2])
        weight = f / (4 * math.pi * np.maximum(pdf, 1e-300) * max(n, 1))
        flux = np.asarray(light.color_power, np.float64)[None, :] * weight[:, None]
        return _sphere_origins(pos, sphere_r, d, rng), d, flux
    if light.kind == "POINT":
        d = uniform_sphere(n, rng)
        return _sphere_origins(pos, sphere_r, d, rng), d, flux
    if light.kind == "SPOT":
        # Rejection on the cone: directions uniform in the cone, kept with probability
        # att, so every survivor carries the same flux (the attenuation is importance
        # sampled exactly).
        c = math.cos(light.spot_size / 2)
        axis = -axes[:, 2]
        kept = []
        total = 0
        while total < n:
            k = max(64, int((n - total) * 1.3))
            cos_t = 1 - rng.random(k) * (1 - c)
            keep = rng.random(k) < spot_attenuation(light, cos_t)
            kept.append(cos_t[keep])
            total += int(keep.sum())
        cos_t = np.concatenate(kept)[:n]
        u1 = (1 - cos_t) / (1 - c) if c < 1 else np.zeros(n)
        d = _cone_directions(axis, c, u1, rng.random(n))
        return _sphere_origins(pos, sphere_r, d, rng), d, flux
    if light.kind == "AREA":
        origins = _area_points(light, rng.random(n), rng.random(n))
        normal = _area_geometry(light)[3]
        h = _half_spread(light)
        d = cosine_hemisphere_about(normal, n, rng) if h is None else \
            _spread_directions(normal, n, h, rng)
        if light.profile is not None:
            # its radiance times the profile by direction: emitted_flux holds the
            # profile's mean over the emission, each photon its own direction's share
            mean = _area_profile_mean(light.profile, float(light.spread))
            flux = flux * (profile_factor(light, d) / max(mean, 1e-300))[:, None]
        return origins, d, flux
    if light.kind == "SUN":
        centre = np.zeros(3) if scene_center is None else np.asarray(scene_center, dtype=np.float64)
        radius = float(scene_radius)
        axis = _sun_axis(light)
        if light.angle > 0:
            d = _cone_directions(axis, math.cos(light.angle / 2), rng.random(n), rng.random(n))
        else:
            d = np.broadcast_to(axis, (n, 3)).copy()
        a, b = _concentric_disk(rng.random(n), rng.random(n))
        disc = _local_to_world(np.stack([a, b, np.zeros(n)], axis=1) * radius, d)
        # 2R upstream of the centre: outside the bounding sphere for any disc offset.
        return centre + disc - 2 * radius * d, d, flux
    raise ValueError(f"unknown light kind {light.kind!r}")


def _emitter_arrays(emitter):
    tri = np.asarray(emitter.triangles, dtype=np.float64).reshape(-1, 3, 3)
    rad = np.asarray(emitter.radiance, dtype=np.float64).reshape(-1, 3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    normal = _normalize(cross)
    return tri, rad, area, normal


def emitter_flux(emitter):
    """Total flux (3,) of an emitting mesh: 2 pi sum L A (Lambertian, both sides)."""
    _, rad, area, _ = _emitter_arrays(emitter)
    return 2 * math.pi * (rad * area[:, None]).sum(axis=0)


def _emitter_pdf(rad, area):
    weight = area * (rad @ LUMINANCE)
    total = weight.sum()
    return weight / total if total > 0 else None


def _triangle_points(tri, u1, u2):
    su = np.sqrt(u1)
    b0, b1 = 1 - su, u2 * su
    return tri[:, 0] * b0[:, None] + tri[:, 1] * b1[:, None] + tri[:, 2] * (1 - b0 - b1)[:, None]


def sample_emitter_photons(emitter, n, rng, offset=0.0):
    """n photons of an emitting mesh: triangle chosen by area * luminance, uniform point,
    cosine direction on a random side. Photon flux = 2 pi L_t A_t / (n p_t), which sums
    to emitter_flux in expectation (exactly where all triangles share one colour).
    offset: origins are pushed this far along the emitting side's normal (the tracer's
    eps, so a photon does not hit its own triangle)."""
    n = int(n)
    tri, rad, area, normal = _emitter_arrays(emitter)
    pdf = _emitter_pdf(rad, area)
    if pdf is None or n == 0:
        z = np.zeros((0, 3))
        return z, z.copy(), z.copy()
    t = np.minimum(np.searchsorted(np.cumsum(pdf), rng.random(n) * pdf.sum(), side="right"), len(pdf) - 1)
    origins = _triangle_points(tri[t], rng.random(n), rng.random(n))
    side = np.where(rng.random(n) < 0.5, 1.0, -1.0)[:, None]
    d = cosine_hemisphere(normal[t] * side, rng)
    origins = origins + normal[t] * side * offset
    flux = 2 * math.pi * rad[t] * (area[t] / (n * pdf[t]))[:, None]
    return origins, d, flux


def allocate(fluxes, n_total):
    """Photons per source, proportional to the luminance of its flux (largest-remainder
    rounding, so they sum to n_total). Sources of zero luminance get 0; every other
    source gets at least one photon where n_total allows, so no light goes missing."""
    lum = np.array([max(0.0, luminance(f)) for f in fluxes], dtype=np.float64)
    counts = np.zeros(len(lum), dtype=np.int64)
    total = lum.sum()
    n_total = int(n_total)
    if total <= 0 or n_total <= 0:
        return counts.tolist()
    share = lum / total * n_total
    counts = np.floor(share).astype(np.int64)
    rest = n_total - counts.sum()
    order = np.argsort(-(share - counts), kind="stable")
    counts[order[:rest]] += 1
    for i in np.flatnonzero((lum > 0) & (counts == 0)):
        donor = int(np.argmax(counts))
        if counts[donor] > 1:
            counts[donor] -= 1
            counts[i] = 1
    return counts.tolist()


# --------------------------------------------------------------------------- direct

def _blocks(m, samples):
    step = max(1, _RAYS_PER_BLOCK // max(1, samples))
    for start in range(0, m, step):
        yield slice(start, min(m, start + step))


def _point_like(light, p, n, visible, rng, samples):
    """Point / spot light: exact for radius 0, otherwise cone sampling of the sphere, or
    of the Soft Falloff disk facing each point (the cone it subtends: sin a = r /
    sqrt(d^2 + r^2)), both of radiance P / (4 pi^2 r^2) as in Cycles."""
    pos, axes = _frame(light)
    power = np.asarray(light.color_power, dtype=np.float64)
    to_light = pos - p
    dist = np.linalg.norm(to_light, axis=1)
    m = p.shape[0]
    if light.radius <= 0:
        l = to_light / np.maximum(dist, 1e-300)[:, None]
        cos = np.einsum("ij,ij->i", l, n)
        e = power / (4 * math.pi) * (np.maximum(cos, 0) / np.maximum(dist, 1e-300) ** 2)[:, None]
        if light.kind == "SPOT":
            # cos to the spot axis (-Z) of the direction light -> point (-l).
            e *= spot_attenuation(light, l @ axes[:, 2])[:, None]
        if light.profile is not None:
            e *= profile_factor(light, -l)[:, None]
        active = cos > 0
        vis = np.zeros(m, dtype=bool)
        if active.any():
            vis[active] = visible(p[active], l[active], dist[active])
        return e * vis[:, None]
    r = light.radius
    soft = soft_r2(light) > 0
    # Uniform radiance L = P / (4 pi^2 r^2) on the sphere or the disk; sample the cone it
    # subtends.
    radiance = power / (4 * math.pi ** 2 * r * r)
    if soft:
        inside = dist <= 0.0
        sin_a = r / np.sqrt(dist * dist + r * r)
    else:
        inside = dist <= r
        sin_a = np.minimum(1.0, r / np.maximum(dist, 1e-300))
    cos_a = np.sqrt(np.maximum(0.0, 1 - sin_a ** 2))
    axis = to_light / np.maximum(dist, 1e-300)[:, None]
    u = _stratified(m, samples, 2, rng)
    idx = np.repeat(np.arange(m), samples)
    d = _cone_directions(axis[idx], np.repeat(cos_a, samples), u[:, :, 0].ravel(), u[:, :, 1].ravel())
    cos = np.einsum("ij,ij->i", d, n[idx])
    dc = np.einsum("ij,ij->i", d, axis[idx]) * dist[idx]
    if soft:
        # Distance to the disk through the lamp's centre, facing the point.
        t = dist[idx] ** 2 / np.maximum(dc, 1e-300)
    else:
        # Distance to the near side of the sphere along d.
        disc = np.maximum(0.0, r * r - (dist[idx] ** 2 - dc ** 2))
        t = np.maximum(0.0, dc - np.sqrt(disc))
    w = np.maximum(cos, 0.0)
    if light.kind == "SPOT":
        # Cycles attenuates each sample by its own direction, from the point it samples
        # on the sphere or disk to the lit point (kernel/light/spot.h: -ls->D), so the
        # cone's edge softens with the radius.
        w = w * spot_attenuation(light, d @ axes[:, 2])
    if light.profile is not None:
        # the profile too, by each sample's own direction (Cycles' Normal of a Soft
        # Falloff disk faces the lit point)
        w = w * profile_factor(light, -d)
    active = (w > 0) & ~inside[idx]
    vis = np.zeros(w.shape[0], dtype=bool)
    if active.any():
        vis[active] = visible(p[idx][active], d[active], t[active])
    solid = 2 * math.pi * (1 - cos_a)
    mean = (w * vis).reshape(m, samples).mean(axis=1)
    return radiance * (solid * mean)[:, None]


def _towards(points, normals, idx, x):
    """Unit directions, distances, squared distances and receiver cosines from the
    points (repeated by ``idx``, one row per sample) to the sample positions ``x``."""
    to = x - points[idx]
    d2 = np.einsum("ij,ij->i", to, to)
    dist = np.sqrt(d2)
    l = to / np.maximum(dist, 1e-300)[:, None]
    return l, dist, d2, np.einsum("ij,ij->i", l, normals[idx])


def _unshadowed(visible, origins, directions, dist, weight):
    """``weight`` where the shadow ray reaches its sample, 0 elsewhere; rays are cast
    only for samples of positive weight."""
    vis = np.zeros(weight.shape[0], dtype=bool)
    active = weight > 0
    if active.any():
        vis[active] = visible(origins[active], directions[active], dist[active])
    return weight * vis


def _area(light, p, n, visible, rng, samples):
    _, _, _, ln, area = _area_geometry(light)
    radiance = np.asarray(light.color_power, dtype=np.float64) / (math.pi * area)
    m = p.shape[0]
    u = _stratified(m, samples, 2, rng)
    x = _area_points(light, u[:, :, 0].ravel(), u[:, :, 1].ravel())
    idx = np.repeat(np.arange(m), samples)
    l, dist, d2, cos = _towards(p, n, idx, x)
    cos_l = -(l @ ln)
    w = np.where((cos > 0) & (cos_l > 0), cos * cos_l / np.maximum(d2, 1e-300), 0.0)
    if _half_spread(light) is not None:
        sin_l = np.sqrt(np.maximum(1.0 - cos_l * cos_l, 0.0))
        w = w * spread_attenuation(light, sin_l / np.maximum(cos_l, 1e-300))
    if light.profile is not None:
        w = w * profile_factor(light, -l)
    mean = _unshadowed(visible, p[idx], l, dist, w).reshape(m, samples).mean(axis=1)
    return radiance * (area * mean)[:, None]


def _sun(light, p, n, visible, rng, samples):
    strength = np.asarray(light.color_power, dtype=np.float64)
    axis = -_sun_axis(light)  # towards the sun
    m = p.shape[0]
    if light.angle > 0:
        u = _stratified(m, samples, 2, rng)
        d = _cone_directions(axis, math.cos(light.angle / 2), u[:, :, 0].ravel(), u[:, :, 1].ravel())
        idx = np.repeat(np.arange(m), samples)
    else:
        d = np.broadcast_to(axis, (m, 3)).copy()
        idx = np.arange(m)
    cos = np.einsum("ij,ij->i", d, n[idx])
    lit = _unshadowed(visible, p[idx], d, np.full(cos.shape[0], np.inf), np.maximum(cos, 0))
    return strength * lit.reshape(m, -1).mean(axis=1)[:, None]


def towards(source, points):
    """(m, 3) unit directions from ``points`` towards a light or emitting mesh: its
    centre (a point, spot or area light's position, an emitter's flux-weighted
    centroid), or towards a sun."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if isinstance(source, MeshEmitter):
        tri, rad, area, _ = _emitter_arrays(source)
        weight = area * (rad @ LUMINANCE)
        centre = (tri.mean(axis=1) * weight[:, None]).sum(0) / max(weight.sum(), 1e-300)
        return _normalize(centre - p)
    if source.kind == "SUN":
        return np.broadcast_to(-_sun_axis(source), p.shape).copy()
    return _normalize(_frame(source)[0] - p)


def direct_irradiance(light, points, normals, visible, rng, samples=16):
    """Irradiance E (m, 3) in W/m^2 from the light at points, on the side each unit
    normal faces. visible(origins, directions, max_dist) -> bool is the caller's shadow
    test (origins already offset off the surface by the caller)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    out = np.zeros((p.shape[0], 3))
    samples = max(1, int(samples))
    fn = {"POINT": _point_like, "SPOT": _point_like, "AREA": _area, "SUN": _sun}[light.kind]
    for block in _blocks(p.shape[0], samples):
        out[block] = fn(light, p[block], n[block], visible, rng, samples)
    return out


def emitter_direct_irradiance(emitter, points, normals, visible, rng, samples=16):
    """Irradiance (m, 3) from an emitting mesh at points: `samples` stratified samples
    per point, triangle by area * luminance, uniform point on it, both sides emitting."""
    p_all = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n_all = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    out = np.zeros((p_all.shape[0], 3))
    tri, rad, area, tn = _emitter_arrays(emitter)
    pdf = _emitter_pdf(rad, area)
    if pdf is None:
        return out
    cdf = np.cumsum(pdf)
    samples = max(1, int(samples))
    for block in _blocks(p_all.shape[0], samples):
        p, n = p_all[block], n_all[block]
        m = p.shape[0]
        u = _stratified(m, samples, 3, rng).reshape(-1, 3)
        t = np.minimum(np.searchsorted(cdf, u[:, 0] * cdf[-1], side="right"), len(pdf) - 1)
        x = _triangle_points(tri[t], u[:, 1], u[:, 2])
        idx = np.repeat(np.arange(m), samples)
        l, dist, d2, cos = _towards(p, n, idx, x)
        cos_l = np.abs(np.einsum("ij,ij->i", l, tn[t]))
        w = np.where(cos > 0, cos * cos_l / np.maximum(d2, 1e-300), 0.0) * (area[t] / pdf[t])
        contrib = rad[t] * _unshadowed(visible, p[idx], l, dist, w)[:, None]
        out[block] = contrib.reshape(m, samples, 3).mean(axis=1)
    return out
