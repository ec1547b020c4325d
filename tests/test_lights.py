"""Light sources (engine/lights.py): flux conventions of docs/physics.md, photon sampling
distributions and direct irradiance against analytic values. Pure numpy.

Tolerances: exact identities are checked to float64 rounding (1e-12 relative); Monte
Carlo means are checked within k standard errors computed from the sample count and
the known variance of the sampled quantity (k = 4 unless stated).
"""
import math

import numpy as np
import pytest

from photon_gather.engine import lights as L


def rot_x(angle, translation=(0, 0, 0)):
    """Row-major 4x4 world matrix: rotation about X, then translation."""
    c, s = math.cos(angle), math.sin(angle)
    m = np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]], float)
    m[:3, 3] = translation
    return tuple(m.reshape(-1))


def always(o, d, m):
    return np.ones(len(o), dtype=bool)


def cycles_spot_att(cos_t, size, blend):
    """Cycles 4.x/5.0 spot_light_attenuation, written out independently of lights.py:
    smoothstepf((cos - cos_half) * 1 / ((1 - cos_half) * blend))."""
    ch = math.cos(size / 2)
    if blend == 0:
        return (cos_t > ch).astype(float)
    f = np.clip((cos_t - ch) / ((1 - ch) * blend), 0, 1)
    return 3 * f * f - 2 * f ** 3


COLOR = np.array([1.0, 0.5, 0.25])


@pytest.mark.parametrize("kind", ["POINT", "SPOT", "AREA", "SUN"])
def test_emitted_flux_conventions_and_photon_sum(kind):
    P = 100.0
    light = L.Light("l", kind, tuple(P * COLOR), spot_size=math.radians(60), shape="DISK", size=0.5)
    center, radius = np.array([1.0, 2.0, 3.0]), 7.0
    expected = {
        "POINT": P * COLOR,
        "SPOT": P * COLOR * (1 - math.cos(math.radians(30))) / 2,  # docs/physics.md: 0.0670 P at 60 deg
        "AREA": P * COLOR,
        "SUN": P * COLOR * math.pi * radius ** 2,
    }[kind]
    flux = L.emitted_flux(light, center, radius)
    np.testing.assert_allclose(flux, expected, rtol=1e-12)  # exact formula, float rounding only
    o, d, f = L.sample_photons(light, 5000, np.random.default_rng(1), center, radius)
    assert o.shape == d.shape == f.shape == (5000, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(f.sum(axis=0), expected, rtol=1e-12)  # 5000 equal shares


def test_spot_blend_flux_matches_cycles_formula():
    # Quadrature of the Cycles attenuation over the sphere (independent of the closed
    # form in lights.py); 2e6 midpoint nodes in cos theta: error ~1e-12, we allow 1e-9.
    mu = (np.arange(2_000_000) + 0.5) / 2_000_000 * 2 - 1
    for size, blend in [(math.radians(60), 0.15), (math.radians(120), 1.0), (math.radians(10), 0.5)]:
        light = L.Light("s", "SPOT", (1.0, 1.0, 1.0), spot_size=size, spot_blend=blend)
        numeric = 0.5 * cycles_spot_att(mu, size, blend).sum() * (2 / mu.size)  # (1/2) int d mu
        assert L.emitted_flux(light)[0] == pytest.approx(numeric, rel=1e-9)
        assert L.emitted_flux(light)[0] < (1 - math.cos(size / 2)) / 2  # blend only removes light


def test_spot_photons_inside_cone_with_cycles_distribution():
    size = math.radians(60)
    m = rot_x(math.radians(30), (0.5, -1, 2))
    axis = -np.array(m).reshape(4, 4)[:3, 2]
    n = 200_000
    for blend in (0.0, 0.3):
        light = L.Light("s", "SPOT", (10.0, 10.0, 10.0), matrix_world=m, spot_size=size, spot_blend=blend)
        o, d, f = L.sample_photons(light, n, np.random.default_rng(2))
        np.testing.assert_allclose(o, np.broadcast_to([0.5, -1, 2], o.shape))
        cos_t = d @ axis
        assert cos_t.min() >= math.cos(size / 2) - 1e-12
        # Expected mean cosine under the density ~ att(cos) on [c, 1] (quadrature).
        mu = np.linspace(math.cos(size / 2), 1, 200_001)
        w = cycles_spot_att(mu, size, blend)
        mean = np.trapz(mu * w, mu) / np.trapz(w, mu)
        var = np.trapz(mu * mu * w, mu) / np.trapz(w, mu) - mean ** 2
        assert abs(cos_t.mean() - mean) < 4 * math.sqrt(var / n)  # 4 standard errors


def test_point_photons_isotropic_cone_fraction():
    # Fraction of an isotropic point light's photons inside a 60 deg cone is
    # (1 - cos 30)/2; binomial standard error sqrt(p(1-p)/n).
    n = 200_000
    for radius in (0.0, 0.3):
        light = L.Light("p", "POINT", (1.0, 1.0, 1.0), radius=radius)
        o, d, _ = L.sample_photons(light, n, np.random.default_rng(3))
        p = (1 - math.cos(math.radians(30))) / 2
        frac = (d[:, 2] > math.cos(math.radians(30))).mean()
        assert abs(frac - p) < 4 * math.sqrt(p * (1 - p) / n)
        np.testing.assert_allclose(np.linalg.norm(o, axis=1), radius, atol=1e-12)
        if radius > 0:
            # A sphere emits outwards: every photon leaves its surface point outward.
            assert (np.einsum("ij,ij->i", o, d) >= -1e-12).all()


@pytest.mark.parametrize("shape", ["SQUARE", "RECTANGLE", "DISK", "ELLIPSE"])
def test_area_photons_cosine_distributed_around_minus_z(shape):
    n = 100_000
    m = rot_x(math.radians(90), (0, 0, 1))  # local -Z points to world +Y
    light = L.Light("a", "AREA", (5.0, 5.0, 5.0), matrix_world=m, shape=shape, size=2.0, size_y=0.5)
    o, d, f = L.sample_photons(light, n, np.random.default_rng(4))
    normal = np.array([0.0, 1.0, 0.0])
    cos = d @ normal
    assert cos.min() > 0  # one-sided
    # Cosine distribution: E[cos] = 2/3, Var[cos] = 1/2 - 4/9 = 1/18.
    assert abs(cos.mean() - 2 / 3) < 3 * math.sqrt(1 / 18 / n)
    # Origins lie on the light: plane y = 0, inside the shape (local x in world x, local
    # y in world z after the rotation; half extents 1 and 0.25 or 1 and 1).
    hy = 0.25 if shape in ("RECTANGLE", "ELLIPSE") else 1.0
    np.testing.assert_allclose(o[:, 1], 0.0, atol=1e-12)
    x, y = o[:, 0], o[:, 2] - 1
    if shape in ("DISK", "ELLIPSE"):
        assert ((x / 1.0) ** 2 + (y / hy) ** 2).max() <= 1 + 1e-9
    else:
        assert np.abs(x).max() <= 1 + 1e-12 and np.abs(y).max() <= hy + 1e-12
    # Uniform over the area: E[x^2] = a^2/3 (rectangle) or a^2/4 (ellipse); Var(x^2) from
    # E[x^4] = a^4/5 resp. a^4/8.
    ex2, ex4 = (1 / 4, 1 / 8) if shape in ("DISK", "ELLIPSE") else (1 / 3, 1 / 5)
    assert abs((x ** 2).mean() - ex2) < 4 * math.sqrt((ex4 - ex2 ** 2) / n)


@pytest.mark.parametrize("angle", [0.0, math.radians(10)])
def test_sun_photons_cross_scene_disc(angle):
    n = 100_000
    center, radius = np.array([3.0, -2.0, 1.0]), 5.0
    m = rot_x(math.radians(45), (100, 100, 100))  # the sun's position does not matter
    light = L.Light("sun", "SUN", (2.0, 2.0, 2.0), matrix_world=m, angle=angle)
    axis = -np.array(m).reshape(4, 4)[:3, 2]
    o, d, f = L.sample_photons(light, n, np.random.default_rng(5), center, radius)
    if angle == 0:
        np.testing.assert_allclose(d, np.broadcast_to(axis, d.shape), atol=1e-12)  # parallel
    else:
        assert (d @ axis).min() >= math.cos(angle / 2) - 1e-12
    rel = o - center
    along = np.einsum("ij,ij->i", rel, d)
    assert along.max() < -radius  # starts outside the bounding sphere, heading in
    perp = rel - along[:, None] * d
    r2 = np.einsum("ij,ij->i", perp, perp)
    assert r2.max() <= radius ** 2 * (1 + 1e-9)
    # Uniform over the disc: r^2 / R^2 is uniform on [0, 1] (mean 1/2, var 1/12).
    assert abs(r2.mean() / radius ** 2 - 0.5) < 4 * math.sqrt(1 / 12 / n)
    np.testing.assert_allclose(f.sum(axis=0), 2.0 * math.pi * radius ** 2, rtol=1e-12)


def test_direct_point_and_spot_exact():
    P = 40.0
    pos = np.array([0.3, -0.2, 2.0])
    pts = np.array([[0.3, -0.2, 0.0], [1.8, -0.2, 0.0], [-2.0, 1.0, 0.0], [0.0, 0.0, 5.0]])
    nrm = np.tile([0.0, 0.0, 1.0], (4, 1))
    light = L.Light("p", "POINT", (P, P / 2, 0.0), matrix_world=rot_x(0, pos))
    e = L.direct_irradiance(light, pts, nrm, always, np.random.default_rng(0))
    to = pos - pts
    dist = np.linalg.norm(to, axis=1)
    cos = np.maximum(to[:, 2] / dist, 0)
    expected = (P / (4 * math.pi) * cos / dist ** 2)[:, None] * np.array([1, 0.5, 0])
    np.testing.assert_allclose(e, expected, rtol=1e-12, atol=1e-15)  # exact, one shadow ray each
    assert e[3].max() == 0  # point above the light faces away
    blocked = L.direct_irradiance(light, pts, nrm, lambda o, d, m: np.zeros(len(o), bool),
                                  np.random.default_rng(0))
    assert blocked.max() == 0
    # Spot pointing down: the same times Cycles' attenuation of the angle off the axis.
    spot = L.Light("s", "SPOT", (P, P, P), matrix_world=rot_x(0, pos), spot_size=math.radians(90),
                   spot_blend=0.4)
    e = L.direct_irradiance(spot, pts, nrm, always, np.random.default_rng(0))
    att = cycles_spot_att(to[:, 2] / dist, math.radians(90), 0.4)  # cos to the -Z axis
    np.testing.assert_allclose(e[:, 0], P / (4 * math.pi) * cos / dist ** 2 * att, rtol=1e-12, atol=1e-15)
    assert 0 < e[1, 0] < expected[1, 0]  # cos 0.8 to the axis: inside the ramp [0.707, 0.824]


def _mc_check(estimates, exact, k=4):
    """Mean of independent per-point estimates within k standard errors of exact."""
    se = estimates.std(ddof=1) / math.sqrt(estimates.size)
    assert abs(estimates.mean() - exact) < k * se + 1e-12 * abs(exact)
    return se


def test_direct_sphere_light_matches_point_formula():
    # A uniform sphere light fully above the horizon gives exactly P / (4 pi d^2) on a
    # plane facing it, like a point light. 2000 repeated estimates, 16 samples each.
    P, d, r = 30.0, 1.5, 0.4
    light = L.Light("p", "POINT", (P, P, P), matrix_world=rot_x(0, (0, 0, d)), radius=r)
    pts = np.zeros((2000, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (2000, 1))
    e = L.direct_irradiance(light, pts, nrm, always, np.random.default_rng(6), samples=16)
    se = _mc_check(e[:, 0], P / (4 * math.pi * d * d))
    assert se < 0.01 * P / (4 * math.pi * d * d)  # stratification keeps it useful


@pytest.mark.parametrize("tilt_deg", [0.0, 40.0])
def test_direct_soft_falloff_lamp_is_cycles_disk_facing_the_point(tilt_deg):
    """Cycles' Soft Falloff (Blender's default for a point light with a radius): a disk of
    radius r through the lamp, facing the lit point, of radiance P / (4 pi^2 r^2). Its
    cone (sin^2 a = r^2 / (d^2 + r^2)) lies above the horizon, so E = pi L sin^2(a) cos =
    P cos / (4 pi (d^2 + r^2)): for r = d half the point light's. Measured in Cycles 5.0
    (DIRECT bake of a floor 1 m under the lamp, r = 0.3): 0.921 of the point light over
    the texels within 0.3 m of the centre, where this formula gives 0.917 on axis (the
    sphere: 1.0000). A plane tilted by 40 degrees checks the cosine."""
    P, d, r = 30.0, 0.5, 0.5
    t = math.radians(tilt_deg)
    light = L.Light("p", "POINT", (P, P, P), matrix_world=rot_x(0, (0, 0, d)), radius=r,
                    soft_falloff=True)
    pts = np.zeros((2000, 3))
    nrm = np.tile([0.0, math.sin(t), math.cos(t)], (2000, 1))
    e = L.direct_irradiance(light, pts, nrm, always, np.random.default_rng(6), samples=16)
    exact = P * math.cos(t) / (4 * math.pi * (d * d + r * r))
    se = _mc_check(e[:, 0], exact)
    assert se < 0.01 * exact
    # The shadow rays end on the disk: a blocker between it and the point is seen, the
    # lamp's far side is not (the disk passes through its centre).
    seen = []
    L.direct_irradiance(light, pts[:4], nrm[:4], lambda o, dd, m: seen.append(m) or always(o, dd, m),
                        np.random.default_rng(0))
    reach = np.concatenate(seen)
    assert reach.min() >= d - 1e-12 and reach.max() <= math.hypot(d, r) * 1.001


@pytest.mark.parametrize("soft", [True, False])
def test_direct_spot_with_a_radius_attenuates_each_sample_by_its_own_direction(soft):
    """Cycles' spot with a radius (kernel/light/spot.h) attenuates each light sample by
    the direction from the point it samples on the disk or sphere to the lit point, so
    the cone's edge softens with the radius. Checked at the cone's edge against an
    independent quadrature of the disk / the visible sphere (a 400 x 400 grid in
    (cos, azimuth) of the cone the lamp subtends), and against the centre-direction rule
    it replaced (which reads 0 or full there). Measured in a closed room against Cycles
    (spot of 2 rad, blend 0.3, r = 0.3, 0.7 m over the floor): the floor's RMSE 11 % with
    the centre's direction, 4.3 % with the sample's (0 radius: 2.9 %)."""
    P, h, r = 30.0, 1.0, 0.3
    size, blend = math.radians(60), 0.1
    light = L.Light("s", "SPOT", (P, P, P), matrix_world=rot_x(0, (0, 0, h)), radius=r,
                    spot_size=size, spot_blend=blend, soft_falloff=soft)
    x = h * math.tan(size / 2)  # the floor point on the cone's edge
    pts = np.tile([x, 0.0, 0.0], (2000, 1))
    nrm = np.tile([0.0, 0.0, 1.0], (2000, 1))
    e = L.direct_irradiance(light, pts, nrm, always, np.random.default_rng(8), samples=16)[:, 0]
    # Quadrature: radiance L att(-d) cos_receiver over the cone of directions.
    to = np.array([-x, 0.0, h])
    dist = np.linalg.norm(to)
    axis = to / dist
    sin_a = r / math.hypot(dist, r) if soft else r / dist
    cos_a = math.sqrt(1 - sin_a ** 2)
    k = 400
    c = 1 - (np.arange(k) + 0.5) / k * (1 - cos_a)
    phi = (np.arange(k) + 0.5) / k * 2 * math.pi
    C, F = np.meshgrid(c, phi, indexing="ij")
    S = np.sqrt(1 - C * C)
    u = np.cross(axis, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    d = (C[..., None] * axis + S[..., None] * (np.cos(F)[..., None] * u + np.sin(F)[..., None] * v))
    att = cycles_spot_att(d[..., 2], size, blend)  # cos of (sample -> point) to -Z = d.z
    radiance = P / (4 * math.pi ** 2 * r * r)
    exact = radiance * 2 * math.pi * (1 - cos_a) * np.mean(att * d[..., 2])
    _mc_check(e, exact)
    centre_rule = radiance * 2 * math.pi * (1 - cos_a) * np.mean(d[..., 2]) * \
        cycles_spot_att(np.array([axis[2]]), size, blend)[0]
    assert abs(centre_rule - exact) > 0.2 * exact  # the check tells the two rules apart


def test_soft_falloff_photons_leave_the_centre_and_carry_the_weight():
    """A Soft Falloff lamp's photons leave its centre (the disk faces whatever they
    light); the tracer weights each first hit by d^2 / (d^2 + r^2), which is the
    irradiance ratio of the disk to the point light at that distance. A sphere lamp's
    photons leave its surface and carry no weight."""
    pos = (0.2, -0.1, 1.0)
    soft = L.Light("p", "POINT", (1.0, 1.0, 1.0), matrix_world=rot_x(0, pos), radius=0.3,
                   soft_falloff=True)
    sphere = L.Light("p", "POINT", (1.0, 1.0, 1.0), matrix_world=rot_x(0, pos), radius=0.3)
    spot = L.Light("s", "SPOT", (1.0, 1.0, 1.0), matrix_world=rot_x(0, pos), radius=0.3,
                   soft_falloff=True)
    for light in (soft, spot):
        o, _, _ = L.sample_photons(light, 500, np.random.default_rng(1))
        np.testing.assert_allclose(o, np.tile(pos, (500, 1)), atol=1e-12)
        assert L.soft_r2(light) == pytest.approx(0.09)
    o, _, _ = L.sample_photons(sphere, 500, np.random.default_rng(1))
    np.testing.assert_allclose(np.linalg.norm(o - np.array(pos), axis=1), 0.3, atol=1e-12)
    assert L.soft_r2(sphere) == 0.0
    assert L.soft_r2(L.Light("p", "POINT", (1, 1, 1), soft_falloff=True)) == 0.0  # r = 0
    d2 = np.array([0.09, 1.0])
    np.testing.assert_allclose(L.soft_falloff_weight(d2, 0.09), [0.5, 1 / 1.09], rtol=1e-12)


def test_direct_disk_area_light_analytic_and_pi_L_limit():
    # Disk of radius R at height h on axis: E = pi L R^2 / (R^2 + h^2), L = P / (pi A).
    P = 50.0
    for R, h in [(1.0, 1.0), (2.0, 0.2)]:
        light = L.Light("a", "AREA", (P, P, P), matrix_world=rot_x(0, (0, 0, h)), shape="DISK", size=2 * R)
        L_rad = P / (math.pi * math.pi * R * R)
        pts = np.zeros((2000, 3))
        nrm = np.tile([0.0, 0.0, 1.0], (2000, 1))
        e = L.direct_irradiance(light, pts, nrm, always, np.random.default_rng(7), samples=16)
        exact = math.pi * L_rad * R * R / (R * R + h * h)
        _mc_check(e[:, 0], exact)
        if R / h >= 10:  # large and close: pi L R^2/(R^2+h^2) = 0.990 pi L
            assert e[:, 0].mean() == pytest.approx(math.pi * L_rad, rel=0.02)
    # Behind the light (one-sided) nothing arrives.
    back = L.direct_irradiance(light, np.array([[0, 0, 1.0]]), np.array([[0, 0, -1.0]]), always,
                               np.random.default_rng(0))
    assert back.max() == 0


def _rect_form_factor_corner(a, b, h):
    """Differential area to a parallel a x b rectangle with one corner above it."""
    X, Y = a / h, b / h
    return (X / math.sqrt(1 + X * X) * math.atan(Y / math.sqrt(1 + X * X))
            + Y / math.sqrt(1 + Y * Y) * math.atan(X / math.sqrt(1 + Y * Y))) / (2 * math.pi)


def test_emitter_flux_and_direct_rectangle():
    # A 2a x 2b emitting rectangle (two triangles) at height h above the point.
    a, b, h, Lr = 1.0, 0.6, 0.8, 3.0
    v = np.array([[-a, -b, h], [a, -b, h], [a, b, h], [-a, b, h]])
    tris = np.array([[v[0], v[1], v[2]], [v[0], v[2], v[3]]])
    em = L.MeshEmitter("e", tris, np.array([[Lr, Lr, 0.5 * Lr]] * 2))
    np.testing.assert_allclose(L.emitter_flux(em), 2 * math.pi * 4 * a * b * Lr * np.array([1, 1, 0.5]),
                               rtol=1e-12)
    o, d, f = L.sample_emitter_photons(em, 4000, np.random.default_rng(8))
    # One colour: every photon carries exactly 1/n of the flux.
    np.testing.assert_allclose(f.sum(axis=0), L.emitter_flux(em), rtol=1e-12)
    np.testing.assert_allclose(o[:, 2], h, atol=1e-12)
    up = (d[:, 2] > 0).mean()
    assert abs(up - 0.5) < 4 * math.sqrt(0.25 / 4000)  # both sides, binomial SE
    pts = np.zeros((2000, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (2000, 1))
    e = L.emitter_direct_irradiance(em, pts, nrm, always, np.random.default_rng(9), samples=16)
    exact = math.pi * Lr * 4 * _rect_form_factor_corner(a, b, h)
    _mc_check(e[:, 0], exact)
    np.testing.assert_allclose(e[:, 2], 0.5 * e[:, 0], rtol=1e-12)


def test_direct_sun():
    S = 3.0
    m = rot_x(math.radians(30))  # sun direction: -Z rotated 30 deg about X
    sun = L.Light("sun", "SUN", (S, S, S), matrix_world=m)
    to_sun = np.array(m).reshape(4, 4)[:3, 2]
    nrm = np.array([[0, 0, 1.0], [0, 1.0, 0], [0, -1.0, 0]])
    e = L.direct_irradiance(sun, np.zeros((3, 3)), nrm, always, np.random.default_rng(0))
    np.testing.assert_allclose(e[:, 0], S * np.maximum(nrm @ to_sun, 0), rtol=1e-12, atol=1e-15)
    # A small angle barely changes a facing plane: E = S * mean cos over a 2 deg cone
    # = S (1 + cos(1 deg)) / 2.
    soft = L.Light("sun", "SUN", (S, S, S), matrix_world=m, angle=math.radians(2))
    e = L.direct_irradiance(soft, np.zeros((500, 3)), np.tile(to_sun, (500, 1)), always,
                            np.random.default_rng(0), samples=16)
    _mc_check(e[:, 0], S * (1 + math.cos(math.radians(1))) / 2)


def test_allocate_proportional_to_luminance():
    fluxes = [np.array([1.0, 1.0, 1.0]), np.array([0.0, 0.0, 0.0]), np.array([3.0, 0.0, 0.0]),
              np.array([0.0, 0.0, 10.0])]
    counts = L.allocate(fluxes, 1_000_000)
    assert sum(counts) == 1_000_000
    assert counts[1] == 0
    lum = np.array([1.0, 0.0, 3 * 0.2126, 10 * 0.0722])
    share = lum / lum.sum() * 1_000_000
    assert np.abs(np.array(counts) - share).max() <= 1  # largest-remainder rounding
    assert L.allocate([np.zeros(3)], 100) == [0]
    # A faint light still gets a photon so its light is not dropped silently.
    assert L.allocate([np.ones(3), np.full(3, 1e-9)], 10)[1] == 1


def _spread_light(spread_deg, size=0.02, height=1.0):
    m = np.eye(4)
    m[2, 3] = height
    return L.Light(name="soft", kind="AREA", color_power=(100.0,) * 3,
                   matrix_world=tuple(m.reshape(-1)), size=size, size_y=size,
                   spread=math.radians(spread_deg))


@pytest.mark.parametrize("spread_deg", [10, 40, 90, 150])
def test_spread_normalisation_is_the_profiles_share_of_power(spread_deg):
    h = math.radians(spread_deg) / 2
    t = (np.arange(200_000) + 0.5) / 200_000 * h
    integral = 2 * np.sum(np.cos(t) * np.sin(t) * (1 - np.tan(t) / math.tan(h))) * h / 200_000
    assert L.spread_normalization(h) == pytest.approx(integral, rel=1e-8)


@pytest.mark.parametrize("spread_deg", [10, 40, 90])
def test_spread_photons_follow_the_soft_box_profile(spread_deg):
    """Photon directions against the profile cos(theta) (1 - tan theta / tan h): the
    cumulative distribution of sin^2(theta) within 4 KS standard errors."""
    n = 100_000
    light = _spread_light(spread_deg)
    _, d, flux = L.sample_photons(light, n, np.random.default_rng(3))
    # Every photon carries power / n: the spread light emits its full power.
    np.testing.assert_allclose(flux.sum(axis=0), 100.0, rtol=1e-9)  # summed in float64
    cos_t = -d[:, 2]
    h = math.radians(spread_deg) / 2
    assert cos_t.min() >= math.cos(h) - 1e-12
    sin2 = np.sort(1 - cos_t ** 2)
    grid = np.linspace(0, h, 4001)
    pdf = np.cos(grid) * np.sin(grid) * np.maximum(1 - np.tan(grid) / math.tan(h), 0)
    cdf = np.concatenate([[0], np.cumsum((pdf[1:] + pdf[:-1]) / 2 * np.diff(grid))])
    cdf /= cdf[-1]
    model = np.interp(sin2, np.sin(grid) ** 2, cdf)
    ks = np.abs(model - (np.arange(n) + 0.5) / n).max()
    assert ks < 4 * 0.5 / math.sqrt(n) + 1e-3, ks


def test_spread_direct_irradiance_matches_the_profile_and_keeps_the_power():
    """A small soft box (5 mm, 1 m up) over a floor: the direct term against the point
    formula E = P / (pi N) cos^2(theta) (1 - tan / tan h) / d^2, within 1.5 % (the light's
    size), 0 outside the cone; and the floor's total, the integral of E over the plane,
    is the light's power (Cycles' bake of the same: 100.0 W at 90 and 40 degrees)."""
    for spread_deg in (40, 90):
        light = _spread_light(spread_deg, size=0.005)
        h = math.radians(spread_deg) / 2
        r = np.linspace(0.0, 1.2 * math.tan(h), 25)
        p = np.stack([r, np.zeros_like(r), np.zeros_like(r)], axis=1)
        normals = np.tile([0.0, 0.0, 1.0], (r.size, 1))
        e = L.direct_irradiance(light, p, normals, always, np.random.default_rng(0),
                                samples=64)[:, 0]
        c2 = 1 / (1 + r ** 2)
        model = 100 / (math.pi * L.spread_normalization(h)) * c2 * \
            np.maximum(1 - r / math.tan(h), 0) * c2
        inside = r < 0.8 * math.tan(h)
        np.testing.assert_allclose(e[inside], model[inside], rtol=0.015)
        assert np.all(e[r > 1.05 * math.tan(h)] == 0)
        rr = np.linspace(0, 1.2 * math.tan(h), 2001)
        c2 = 1 / (1 + rr ** 2)
        e_model = 100 / (math.pi * L.spread_normalization(h)) * c2 * \
            np.maximum(1 - rr / math.tan(h), 0) * c2
        total = np.sum(e_model * 2 * math.pi * rr) * (rr[1] - rr[0])
        assert total == pytest.approx(100.0, rel=0.01)
