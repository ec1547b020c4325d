"""Daylight: the World's light, suns and Cycles light portals as photon sources. Pure
numpy (no bpy); the adapter (``operators/scene_data.py``) reads the World into an
``EnvMap`` and the portals into ``lights.Light`` records.

Conventions (docs/physics.md, measured against Cycles by tests/test_world_light.py):

- The World is a radiance map L(w) in W/(m^2 sr) (Background colour x strength), over
  the directions w the light comes *from*; a uniform World of radiance L gives an
  unoccluded plane E = pi L. Equirectangular maps use Cycles' layout (measured):
  u = 0.5 - atan2(w_y, w_x) / (2 pi), v = 0.5 + asin(w_z) / pi, pixel row 0 at v = 0
  (the nadir), so the image's centre looks along +X and u = 0.25 along +Y.
- Photons of the World leave a plane perpendicular to their direction upstream of the
  scene. Directions are importance-sampled per pixel by luminance x solid angle (within
  a pixel uniform in solid angle, so a uniform World has equal-flux photons), origins
  from a mixture of two discs: ``RECEIVER_SHARE`` of them over the disc the baked
  objects' bounding sphere projects, the rest over the whole scene's disc (which sees
  every surface, so light bounced off unbaked geometry is still counted). Each photon
  carries L(w) / (N p(w) p(x)) with p(x) the mixture's density: unbiased.
- A sun of strength S: the same disc mixture with S / (N p(x)) per photon.
- Portals (area lights with Cycles' ``is_portal``) emit nothing themselves. They split
  the daylight exactly in two: the light that crosses a portal inwards straight from the
  sky (or sun) is emitted from the portal (a uniform point on it, a direction from the
  map weighted by luminance x solid angle x cosine to the portal, kept only where the
  ray from the portal out towards the sky is unoccluded), and every other photon of the
  discs whose first flight would cross a portal inwards is dropped (it is the portal's
  light). Nothing is counted twice or lost, so a bake with and without portals agrees
  within noise; openings no portal covers are still lit by the discs.

``Daylight.sources(scene)`` gives the tracer's ``(name, flux, sampler)`` triples
(``photon_tracing._sources``); ``measure_reach`` is the pilot that measures which
fraction of each source's photons reach a baked surface first, and sets the photon
shares (``sampler.weight``) from it: photons go where light reaches what is baked, the
estimate stays unbiased whatever the shares.
"""
import math
from dataclasses import dataclass, field

import numpy as np

from . import lights as _lights
from . import raycast as _raycast

# Share of the disc photons aimed at the baked objects' bounding sphere (the rest cover
# the whole scene's disc: light bouncing off unbaked geometry into the baked one).
RECEIVER_SHARE = 0.9
# Photons per daylight source in the pilot that measures how many reach baked surfaces.
PILOT_PHOTONS = 4096
# A source that (in the pilot) reaches nothing still gets this share of the mean reach,
# so light that reaches the baked surfaces only after bounces is still sampled.
REACH_FLOOR = 0.1


# --------------------------------------------------------------------------- the map

@dataclass
class EnvMap:
    """An equirectangular radiance map (H, W, 3) in W/(m^2 sr), row 0 = v = 0 (the
    nadir), Cycles' layout. ``rotation``: 3x3, map direction = rotation @ world
    direction (the Mapping node's rotation as Cycles applies it)."""
    radiance: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self):
        rad = np.asarray(self.radiance, dtype=np.float64)
        if rad.ndim == 1:
            rad = rad.reshape(1, 1, 3)
        # A uniform colour as one pixel is exact, but its photons would all come from one
        # pixel spanning pole to pole: 16 x 32 pixels of the same colour sample the
        # sphere evenly (same flux, equal-flux photons).
        if rad.shape[:2] == (1, 1):
            rad = np.broadcast_to(rad, (16, 32, 3)).copy()
        self.radiance = np.clip(np.nan_to_num(rad, nan=0.0, posinf=0.0, neginf=0.0), 0.0, None)
        self.rotation = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)

    @property
    def shape(self):
        return self.radiance.shape[:2]

    def solid_angles(self):
        """(H, W) solid angle of every pixel (sums to 4 pi)."""
        h, w = self.shape
        z = -np.cos(np.pi * np.arange(h + 1) / h)  # z at the row borders, bottom up
        return np.broadcast_to(((z[1:] - z[:-1]) * (2 * np.pi / w))[:, None], (h, w))

    def flux_density(self):
        """(3,) the integral of L over the sphere (W/m^2 through a unit area facing every
        direction at once: the flux a unit disc perpendicular to each direction passes)."""
        return (self.radiance * self.solid_angles()[..., None]).sum(axis=(0, 1))

    def uniform_radiance(self):
        """(3,) the radiance where the map is one colour, else None."""
        flat = self.radiance.reshape(-1, 3)
        return flat[0].copy() if np.all(flat == flat[0]) else None

    def pixel_directions(self):
        """(H, W, 3) world directions of the pixel centres."""
        h, w = self.shape
        v = (np.arange(h) + 0.5) / h
        u = (np.arange(w) + 0.5) / w
        z = np.sin(np.pi * (v - 0.5))[:, None] * np.ones(w)
        phi = (2 * np.pi * (0.5 - u))[None, :] * np.ones((h, 1))
        r = np.sqrt(np.maximum(0.0, 1 - z * z))
        m = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)
        return m @ self.rotation  # rotation^T @ m, per pixel

    def lookup(self, directions):
        """Radiance (n, 3) towards the world directions (n, 3) (nearest pixel)."""
        return self.radiance.reshape(-1, 3)[self.pixel_of(directions)]

    def pixel_of(self, directions):
        """(n,) the flat index of the pixel holding each world direction (n, 3)."""
        m = np.asarray(directions, dtype=np.float64) @ self.rotation.T
        h, w = self.shape
        u = 0.5 - np.arctan2(m[:, 1], m[:, 0]) / (2 * np.pi)
        v = 0.5 + np.arcsin(np.clip(m[:, 2], -1, 1)) / np.pi
        x = np.clip((u * w).astype(np.int64), 0, w - 1)
        y = np.clip((v * h).astype(np.int64), 0, h - 1)
        return y * w + x


def uv_of_direction(direction):
    """Cycles' equirectangular (u, v) of a map direction (the test helper's inverse)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    return 0.5 - math.atan2(d[1], d[0]) / (2 * math.pi), 0.5 + math.asin(d[2]) / math.pi


class _PixelSampler:
    """Directions from the map with probability per pixel ~ weight, uniform in solid
    angle within the pixel; pdf(w) = P_pixel / Omega_pixel."""

    def __init__(self, env, weight):
        self.env = env
        w = np.asarray(weight, dtype=np.float64).reshape(-1)
        total = w.sum()
        self.total = total
        self.prob = w / total if total > 0 else w
        self.cdf = np.cumsum(self.prob)
        self.omega = env.solid_angles().reshape(-1)

    def sample(self, n, rng):
        """(directions (n, 3) world, pixel index (n,), solid-angle pdf (n,))."""
        h, w = self.env.shape
        k = np.minimum(np.searchsorted(self.cdf, rng.random(n) * self.cdf[-1], side="right"),
                       self.prob.size - 1)
        y, x = np.divmod(k, w)
        z0 = -np.cos(np.pi * y / h)
        z1 = -np.cos(np.pi * (y + 1) / h)
        z = z0 + rng.random(n) * (z1 - z0)
        u = (x + rng.random(n)) / w
        phi = 2 * np.pi * (0.5 - u)
        r = np.sqrt(np.maximum(0.0, 1 - z * z))
        m = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
        return m @ self.env.rotation, k, self.prob[k] / self.omega[k]

    def pdf(self, directions):
        """(pixel index (n,), the solid-angle pdf ``sample`` draws world ``directions``
        (n, 3) with)."""
        k = self.env.pixel_of(directions)
        return k, self.prob[k] / self.omega[k]


# --------------------------------------------------------------------------- daylight

@dataclass
class World:
    """The World's light as the engine sees it: a name (for the report) and its map."""
    name: str
    env: EnvMap


def _disc_points(centre, radius, d, n, rng):
    a, b = _lights._concentric_disk(rng.random(n), rng.random(n))
    return centre + _lights._local_to_world(np.stack([a, b, np.zeros(n)], axis=1) * radius, d)


class _Discs:
    """The disc mixture photons leave from: perpendicular to each photon's direction,
    ``share`` of them over the receivers' disc, the rest over the scene's. With a
    ``grid`` ((B, G, G) probabilities over the square [-rr, rr]^2 around the receivers'
    centre, in the photon direction's frame, one grid per direction bin ``bin_of(d)``: the
    pilot learnt where a source's photons reach the baked surfaces) the receivers' share
    is drawn from the cells of its direction's grid instead."""

    def __init__(self, scene_center, scene_radius, recv_center, recv_radius, share,
                 grid=None, bin_of=None):
        self.sc = np.asarray(scene_center, dtype=np.float64)
        self.sr = float(scene_radius)
        self.rc = np.asarray(recv_center, dtype=np.float64)
        self.rr = max(float(recv_radius), 1e-12)
        self.grid = None if grid is None else np.asarray(grid, dtype=np.float64)
        if self.grid is not None and self.grid.ndim == 2:
            self.grid = self.grid[None]
        self.bin_of = bin_of or (lambda d: np.zeros(d.shape[0], dtype=np.int64))
        self.share = float(share) if (recv_radius < scene_radius or grid is not None) else 0.0

    def _grid_density(self, bins, a, b):
        g = self.grid.shape[1]
        cell = 2 * self.rr / g
        i = np.floor((a + self.rr) / cell).astype(np.int64)
        j = np.floor((b + self.rr) / cell).astype(np.int64)
        inside = (i >= 0) & (i < g) & (j >= 0) & (j < g)
        p = np.zeros(a.shape[0])
        p[inside] = self.grid[bins[inside], j[inside], i[inside]] / (cell * cell)
        return p

    def nominal_area(self):
        return math.pi * self.sr ** 2

    def sample(self, d, rng):
        """Origins (n, 3) upstream of the scene for directions d (n, 3) and the density
        p(x) (n,) per m^2 of the plane perpendicular to d through the scene's centre."""
        n = d.shape[0]
        rc = self.rc - np.einsum("ij,j->i", d, self.rc - self.sc)[:, None] * d  # projected
        recv = rng.random(n) < self.share
        x = np.empty((n, 3))
        if recv.any():
            k = int(recv.sum())
            if self.grid is None:
                x[recv] = _disc_points(rc[recv], self.rr, d[recv], k, rng)
            else:
                g = self.grid.shape[1]
                bins = self.bin_of(d[recv])
                c = np.empty(k, dtype=np.int64)
                u = rng.random(k)
                for bb in np.unique(bins):
                    sel = bins == bb
                    cdf = np.cumsum(self.grid[bb].reshape(-1))
                    c[sel] = np.minimum(np.searchsorted(cdf, u[sel] * cdf[-1], side="right"),
                                        g * g - 1)
                j, i = np.divmod(c, g)
                cell = 2 * self.rr / g
                a = -self.rr + (i + rng.random(k)) * cell
                b = -self.rr + (j + rng.random(k)) * cell
                x[recv] = rc[recv] + _lights._local_to_world(
                    np.stack([a, b, np.zeros(k)], axis=1), d[recv])
        if (~recv).any():
            x[~recv] = _disc_points(self.sc, self.sr, d[~recv], int((~recv).sum()), rng)
        in_s = np.linalg.norm(x - self.sc, axis=1) <= self.sr
        if self.grid is None:
            p_r = (np.linalg.norm(x - rc, axis=1) <= self.rr) / (math.pi * self.rr ** 2)
        else:
            t, s = _lights._orthonormal_basis(d)
            rel = x - rc
            p_r = self._grid_density(self.bin_of(d), np.einsum("ij,ij->i", rel, t),
                                     np.einsum("ij,ij->i", rel, s))
        p = self.share * p_r + (1 - self.share) * in_s / (math.pi * self.sr ** 2)
        return x - 2 * self.sr * d, p


@dataclass
class Portal:
    """One portal rectangle (or disk/ellipse): centre, half extents u, v, the unit
    normal pointing into the room (the area light's -Z) and its area."""
    name: str
    light: object
    centre: np.ndarray
    u: np.ndarray
    v: np.ndarray
    normal: np.ndarray
    area: float

    @classmethod
    def from_light(cls, light):
        c, u, v, n, area = _lights._area_geometry(light)
        return cls(light.name, light, c, u, v, n, float(area))

    def points(self, n, rng):
        return _lights._area_points(self.light, rng.random(n), rng.random(n))

    def crossing(self, origins, d):
        """Distance along d where each ray crosses the portal inwards (inf where not)."""
        cos = d @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.centre - origins) @ self.normal) / cos
        p = origins + d * np.where(np.isfinite(t), t, 0.0)[:, None]
        rel = p - self.centre
        a = rel @ self.u / max(float(self.u @ self.u), 1e-300)
        b = rel @ self.v / max(float(self.v @ self.v), 1e-300)
        if self.light.shape in ("DISK", "ELLIPSE"):
            inside = a * a + b * b <= 1
        else:
            inside = (np.abs(a) <= 1) & (np.abs(b) <= 1)
        ok = (cos > 0) & np.isfinite(t) & (t > 0) & inside
        return np.where(ok, t, np.inf)


class _Sampler:
    """A daylight source's photon sampler: ``sampler(n, rng)`` -> (origins, directions,
    flux), photons dropped where they belong to another source (see the module's
    docstring), each survivor carrying its share of the flux of the n drawn. ``weight``
    is the flux the photon allocation uses (set by ``measure_reach``)."""

    def __init__(self, fn, flux):
        self.fn = fn
        self.weight = np.asarray(flux, dtype=np.float64)

    def __call__(self, n, rng):
        return self.fn(int(n), rng)


def _escapes(scene, origins, directions):
    """True where a ray meets nothing (it reaches the sky); the scene's ray caster
    (``raycast.caster``: Embree or the BVHTree)."""
    if not origins.shape[0]:
        return np.zeros(0, dtype=bool)
    return _raycast.caster(scene).unblocked(origins, directions,
                                            np.full(origins.shape[0], 1e30))


def _front_baked_hits(scene, origins, directions):
    """True where a ray's first hit is the front side of a baked triangle."""
    if not origins.shape[0]:
        return np.zeros(0, dtype=bool)
    tri, _ = _raycast.caster(scene).cast(origins, directions)
    good = tri >= 0
    t = tri[good]
    good[good] = (np.asarray(scene.tri_image)[t] >= 0) & (
        np.einsum("ij,ij->i", np.asarray(scene.tri_normals, dtype=np.float64)[t],
                  directions[good]) < 0)
    return good


def _through_portal(scene, portals, origins, d, eps):
    """True where a disc photon's first flight crosses a portal inwards (it meets the
    portal before any surface; a surface within a few eps of the portal's plane, a wall
    the portal lies on, counts as before it, as the portal's own photons see it): that
    light is the portal's."""
    n = origins.shape[0]
    cross = np.full(n, np.inf)
    for portal in portals:
        cross = np.minimum(cross, portal.crossing(origins, d))
    hit = np.isfinite(cross)
    if not hit.any():
        return hit
    idx = np.flatnonzero(hit)
    hit[idx] = _raycast.caster(scene).unblocked(origins[idx], d[idx], cross[idx] + 8 * eps)
    return hit


@dataclass
class Daylight:
    """What lights the scene from outside: the World (or None), the suns (lights.Light,
    kind SUN) and the portals (lights.Light, AREA); the baked objects' bounding sphere
    (the receivers)."""
    world: object = None
    suns: list = field(default_factory=list)
    portals: list = field(default_factory=list)
    receivers_center: np.ndarray = None
    receivers_radius: float = 0.0
    receiver_share: float = RECEIVER_SHARE
    # Set by measure_reach: {source name: fraction of its photons whose first hit is the
    # front of a baked surface}, and the photon shares (weights) it chose.
    reach: dict = field(default_factory=dict)
    weights: dict = field(default_factory=dict)
    # Set by measure_reach for each sun's disc source: (G, G) cell probabilities of the
    # receivers' share of its photons (_Discs.grid).
    grids: dict = field(default_factory=dict)

    def handles(self, light):
        return light.kind == "SUN" and any(light is s for s in self.suns)

    def _discs(self, scene, grid=None, bin_of=None):
        rc = self.receivers_center if self.receivers_center is not None else scene.scene_center
        rr = self.receivers_radius if self.receivers_radius > 0 else scene.scene_radius
        return _Discs(scene.scene_center, scene.scene_radius, rc, rr, self.receiver_share,
                      grid, bin_of)

    def sources(self, scene):
        """(name, flux (3,), sampler) per daylight source: the World and each sun over
        the discs, and each of them through each portal."""
        eps = 1e-6 * float(scene.scene_radius)
        discs = self._discs(scene)
        portals = [Portal.from_light(p) for p in self.portals]
        out = []

        def disc_source(name, flux, directions_and_weight, bin_of=None):
            own = self._discs(scene, self.grids[name], bin_of) if name in self.grids else discs

            def fn(n, rng):
                d, w = directions_and_weight(n, rng)
                o, p = own.sample(d, rng)
                f = w / (n * np.maximum(p, 1e-300))[:, None]
                keep = p > 0
                if portals:
                    keep &= ~_through_portal(scene, portals, o, d, eps)
                return o[keep], d[keep], f[keep]
            sampler = _Sampler(fn, flux)
            # What the pilot learns this source's grids with (_learn_grids).
            sampler.directions = lambda n, rng: directions_and_weight(n, rng)[0]
            sampler.bin_of = bin_of
            out.append((name, flux, sampler))

        world = self.world
        if world is not None:
            env = world.env
            lum = env.radiance @ _lights.LUMINANCE
            omega = env.solid_angles()
            sampler = _PixelSampler(env, lum * omega)
            density = env.flux_density()
            rad = env.radiance.reshape(-1, 3)

            def world_dirs(n, rng, sampler=sampler):
                look, k, pdf = sampler.sample(n, rng)
                return -look, rad[k] / pdf[:, None]
            disc_source(f"World '{world.name}'", density * discs.nominal_area(), world_dirs,
                        _direction_bins(env))
            pixel_dirs = env.pixel_directions()
            h, w = env.shape
            # The widest angle from a pixel's centre to its corners bounds where the
            # cosine to a portal can be positive inside the pixel.
            half = math.hypot(math.pi / w, math.pi / (2 * h)) * 1.5
            for portal in portals:
                cos_c = pixel_dirs @ -portal.normal  # look direction out of the room
                weight = lum * omega * np.clip(cos_c + math.sin(half), 0.0, None)
                ps = _PixelSampler(env, weight)
                flux = (env.radiance * (omega * np.clip(cos_c, 0, None))[..., None]).sum(axis=(0, 1)) \
                    * portal.area
                if ps.total <= 0:
                    continue

                def fn(n, rng, portal=portal, ps=ps):
                    look, k, pdf = ps.sample(n, rng)
                    cos = look @ -portal.normal
                    x = portal.points(n, rng)
                    f = rad[k] * (np.clip(cos, 0, None) * portal.area / (n * pdf))[:, None]
                    keep = cos > 0
                    keep[keep] = _escapes(scene, x[keep] + portal.normal * 4 * eps, look[keep])
                    return x[keep] - portal.normal * 4 * eps, -look[keep], f[keep]
                out.append((f"World '{world.name}' through portal '{portal.name}'", flux,
                            _Sampler(fn, flux)))
        for sun in self.suns:
            strength = np.asarray(sun.color_power, dtype=np.float64)
            axis = _lights._sun_axis(sun)
            cos_half = math.cos(sun.angle / 2) if sun.angle > 0 else 1.0

            def sun_dirs(n, rng, axis=axis, cos_half=cos_half):
                if cos_half < 1:
                    return _lights._cone_directions(axis, cos_half, rng.random(n), rng.random(n))
                return np.broadcast_to(axis, (n, 3)).copy()

            def sun_disc(n, rng, strength=strength, sun_dirs=sun_dirs):
                return sun_dirs(n, rng), np.broadcast_to(strength, (n, 3)).copy()
            disc_source(f"sun '{sun.name}'", strength * discs.nominal_area(), sun_disc)
            for portal in portals:
                cos_axis = float(axis @ portal.normal)
                # Upper bound of the cosine over the sun's cone, for the flux the
                # allocation sees (the sampler itself is exact).
                flux = strength * max(0.0, cos_axis) * portal.area
                if cos_axis <= -math.sin(sun.angle / 2) - 1e-12:
                    continue  # the sun never shines in through this portal

                def fn(n, rng, portal=portal, strength=strength, sun_dirs=sun_dirs):
                    d = sun_dirs(n, rng)
                    cos = d @ portal.normal
                    x = portal.points(n, rng)
                    f = strength * (np.clip(cos, 0, None) * portal.area / n)[:, None]
                    keep = cos > 0
                    keep[keep] = _escapes(scene, x[keep] + portal.normal * 4 * eps, -d[keep])
                    return x[keep] - portal.normal * 4 * eps, d[keep], f[keep]
                out.append((f"sun '{sun.name}' through portal '{portal.name}'",
                            flux if cos_axis > 0 else strength * 1e-6 * portal.area,
                            _Sampler(fn, flux)))
        for name, _, sampler in out:
            if name in self.weights:
                sampler.weight = self.weights[name]
        return out


def measure_reach(daylight, scene, seed, photons=PILOT_PHOTONS, learn=True):
    """The pilot: ``photons`` photons of every daylight source, their first flight only;
    records in ``daylight.reach`` the fraction of each source's drawn photons whose first
    hit is the front side of a baked surface (a deposit could follow), and sets the
    photon shares ``daylight.weights``: flux x reach (what reaches the baked surfaces),
    at least REACH_FLOOR of the mean reach, so no source is starved. With ``learn`` the
    disc sources' grids are learnt first (``_learn_grids``). Returns the sources.
    """
    if learn:
        _learn_grids(daylight, scene, seed, photons)
    sources = daylight.sources(scene)
    fluxes, reaches = [], []
    for k, (name, flux, sampler) in enumerate(sources):
        rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(1 << 21, k)))
        o, d, f = sampler.fn(photons, rng)
        good = float((_front_baked_hits(scene, o, d) & (f @ _lights.LUMINANCE > 0)).sum())
        reaches.append(good / photons)
        fluxes.append(np.asarray(flux, dtype=np.float64))
        daylight.reach[name] = good / photons
    lum = np.array([max(0.0, _lights.luminance(f)) for f in fluxes])
    r = np.array(reaches)
    mean = float((lum * r).sum() / lum.sum()) if lum.sum() > 0 else 0.0
    for (name, flux, sampler), fl, reach in zip(sources, fluxes, r):
        w = fl * max(reach, REACH_FLOOR * mean) if mean > 0 else fl
        daylight.weights[name] = w
        sampler.weight = w
    return sources


# Cells per side of a disc source's learnt grids over the receivers' square, and the
# share of its photons spread evenly over the square whatever the pilot found (where a
# cell's light reaches the baked surfaces only after a bounce, it still gets photons).
GRID_CELLS = 16
GRID_FLOOR = 0.2
# The World's directions are binned (rows x columns of the map) for its grids, and its
# pilot is larger: each bin learns from its own photons.
DIRECTION_BINS = (8, 16)
WORLD_PILOT_PHOTONS = 1 << 16
MIN_BIN_HITS = 4  # a bin whose pilot photons hit less keeps the even grid


def _direction_bins(env):
    """bin_of(d): the direction bin of photon directions d (the map's rows x columns,
    coarse), for the World's grids."""
    rows, cols = DIRECTION_BINS

    def bin_of(d):
        m = -np.asarray(d, dtype=np.float64) @ env.rotation.T
        u = 0.5 - np.arctan2(m[:, 1], m[:, 0]) / (2 * np.pi)
        v = 0.5 + np.arcsin(np.clip(m[:, 2], -1, 1)) / np.pi
        return (np.clip((v * rows).astype(np.int64), 0, rows - 1) * cols
                + np.clip((u * cols).astype(np.int64), 0, cols - 1))
    bin_of.count = rows * cols
    return bin_of


def _learn_grids(daylight, scene, seed, photons):
    """For each disc source (the World, each sun): pilot photons uniform over the square
    [-rr, rr]^2 around the receivers (in each photon direction's frame), directions as the
    source draws them; per direction bin (one for a sun), the cells whose photons hit the
    front of a baked surface first (and do not enter through a portal) get
    (1 - GRID_FLOOR) of the receivers' share by their hits, every cell GRID_FLOOR evenly;
    a bin with fewer than MIN_BIN_HITS hits keeps the even grid. The density the photons
    are drawn with is the one their flux is divided by (_Discs.sample), so the estimate
    stays unbiased whatever the pilot learnt."""
    portals = [Portal.from_light(p) for p in daylight.portals]
    eps = 1e-6 * float(scene.scene_radius)
    discs = daylight._discs(scene)
    sources = daylight.sources(scene)
    for k, (name, _, sampler) in enumerate(sources):
        directions = getattr(sampler, "directions", None)
        if directions is None:
            continue
        bin_of = sampler.bin_of
        count = WORLD_PILOT_PHOTONS if bin_of is not None else photons
        rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(1 << 23, k)))
        d = directions(count, rng)
        rr, g = discs.rr, GRID_CELLS
        a = rng.uniform(-rr, rr, count)
        b = rng.uniform(-rr, rr, count)
        rcp = discs.rc - np.einsum("ij,j->i", d, discs.rc - discs.sc)[:, None] * d
        x = rcp + _lights._local_to_world(np.stack([a, b, np.zeros(count)], axis=1), d)
        o = x - 2 * discs.sr * d
        good = _front_baked_hits(scene, o, d)
        if portals:
            good &= ~_through_portal(scene, portals, o, d, eps)
        if not good.any():
            continue
        bins = bin_of(d) if bin_of is not None else np.zeros(count, dtype=np.int64)
        n_bins = bin_of.count if bin_of is not None else 1
        i = np.clip(((a + rr) / (2 * rr) * g).astype(np.int64), 0, g - 1)
        j = np.clip(((b + rr) / (2 * rr) * g).astype(np.int64), 0, g - 1)
        hits = np.zeros((n_bins, g, g))
        np.add.at(hits, (bins[good], j[good], i[good]), 1.0)
        total = hits.sum(axis=(1, 2), keepdims=True)
        learnt = (1 - GRID_FLOOR) * hits / np.maximum(total, 1) + GRID_FLOOR / (g * g)
        grid = np.where(total >= MIN_BIN_HITS, learnt, 1.0 / (g * g))
        daylight.grids[name] = grid


# --------------------------------------------------------------------------- direct

MAP_SHARE = (0.125, 0.875)  # environment_irradiance's share of map samples, bounds


def map_share(env):
    """The share of environment_irradiance's directions drawn from the map: 1 - the
    map's effective solid angle over 4 pi, Omega_eff = (sum L w)^2 / sum L^2 w (4 pi for
    a uniform sky, a sun's own for a sun on black), within MAP_SHARE: a smooth sky is
    best sampled by the cosine, a small bright source by the map."""
    lum = (env.radiance @ _lights.LUMINANCE).reshape(-1)
    omega = env.solid_angles().reshape(-1)
    second = float((lum * lum * omega).sum())
    if second <= 0:
        return MAP_SHARE[1]
    effective = float((lum * omega).sum()) ** 2 / second
    return float(np.clip(1.0 - effective / (4 * math.pi), *MAP_SHARE))


def environment_irradiance(env, points, normals, visible, rng, samples=16, cosine=None):
    """Direct irradiance (m, 3) from the World at points on the side of their normals,
    by ``samples`` rays a point in two strategies combined by the balance heuristic
    (Veach's multi-sample MIS, as Cycles combines its BSDF and map sampling): a share
    ``map_share`` of the directions drawn from the map (luminance x solid angle), the
    rest cosine-weighted about the normal; each contributes L f / (n_map pdf_map + n_cos pdf_cos) where the ray to
    the sky is unoccluded, f = max(0, n.w), or ``cosine(idx, look)`` -> (k,) or (k, 3) for point
    ``idx`` towards ``look`` (a normal-mapped texel's: bake_gather._bent_cosine). A
    smooth sky then costs its cosine samples no variance (the map's alone: 32 % a texel
    at 16 samples under a uniform World), a sun in the map its map samples."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    m = p.shape[0]
    sampler = _PixelSampler(env, (env.radiance @ _lights.LUMINANCE) * env.solid_angles())
    if sampler.total <= 0 or m == 0:
        return np.zeros((m, 3))
    rad = env.radiance.reshape(-1, 3)
    n_map = max(1, int(round(int(samples) * map_share(env))))
    n_cos = max(0, int(samples) - n_map)
    out = np.zeros((m, 3))
    for block in _lights._blocks(m, samples):
        count = block.stop - block.start
        idx_m = np.repeat(np.arange(block.start, block.stop), n_map)
        look_m, _, _ = sampler.sample(idx_m.size, rng)
        idx_c = np.repeat(np.arange(block.start, block.stop), n_cos)
        look_c = _lights.cosine_hemisphere(n[idx_c], rng) if n_cos else np.zeros((0, 3))
        idx = np.concatenate([idx_m, idx_c])
        look = np.concatenate([look_m, look_c])
        k, pdf_m = sampler.pdf(look)
        cos_n = np.clip(np.einsum("ij,ij->i", look, n[idx]), 0, None)
        f = cos_n if cosine is None else cosine(idx, look)
        f = f[:, None] if np.ndim(f) == 1 else f  # (k, 1), or per channel (k, 3)
        w = f / (n_map * pdf_m + n_cos * cos_n / np.pi)[:, None]
        vis = np.zeros(idx.size, dtype=bool)
        act = (w.max(axis=1) > 0) & np.isfinite(w).all(axis=1)
        if act.any():
            vis[act] = visible(p[idx][act], look[act], np.full(int(act.sum()), np.inf))
        contrib = rad[k] * np.where(vis[:, None], w, 0.0)
        sums = np.zeros((count, 3))
        for c in range(3):
            sums[:, c] = np.bincount(idx - block.start, weights=contrib[:, c], minlength=count)
        out[block] = sums
    return out
