"""Stability suite, daylight (issue 10): extreme World strengths, an HDRI with a 1e5 sun
pixel, a portal facing the wrong way. Each case records its row of the README's
stability table (tests/support/stability_record.py)."""
import math

import numpy as np
import pytest

from support.bake_helpers import configure, run_job, select_only
from support.stability_record import record
from support.daylight import WINDOW, add_portal, first_hit_flux, set_world, window_room

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def fmt(x):
    return f"{x:.4g}"


def test_portal_facing_the_wrong_way_warns_and_stays_correct():
    """A portal whose light direction points out of the window: its own photons see no
    sky (a warning says so) and the discs still bring the light in: the flux entering
    is still pi L A."""
    objects = window_room()
    set_world((1.0, 1.0, 1.0), 2.0)
    add_portal(facing_in=False)
    configure(photons=20_000, resolution=32)
    select_only(objects)
    job = run_job(objects=objects)
    warned = any("face the wrong way" in w for w in job.warnings)
    flux, _ = first_hit_flux(job, 1_000_000)
    expected = math.pi * 2.0 * WINDOW ** 2
    err = abs(flux[0] / expected - 1)
    # As test_world_light's pi L A case without a portal: binomial sigma ~1 %, 3 sigma.
    assert record("portal facing out of the window", "a warning; flux entering = pi L A",
                  "3 % (3 sigma)", f"warned {warned}; {fmt(100 * err)} %",
                  warned and err < 0.03,
                  see="tests/test_world_light.py::test_uniform_world_through_one_opening_is_pi_l_a"), err


@pytest.mark.parametrize("strength", [1e-6, 1e6])
def test_extreme_world_strengths_scale_linearly(strength):
    """The same seed at strength 1 and at 1e-6 / 1e6: every photon path is the same (the
    roulette depends on albedos only), so the lightmap scales by the strength to float32
    precision, finite."""
    objects = window_room()
    world = set_world((1.0, 1.0, 1.0), 1.0)
    add_portal()
    configure(photons=30_000, resolution=32, kernel_radius=1, seed=4)
    select_only(objects)
    run_job(objects=objects)
    base = np.array(objects[0].photon_gather.lightmap.pixels[:], dtype=np.float64)
    bg = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    bg.inputs["Strength"].default_value = strength
    run_job(objects=objects)
    scaled = np.array(objects[0].photon_gather.lightmap.pixels[:], dtype=np.float64)
    px_base = base.reshape(-1, 4)[:, :3]
    px = scaled.reshape(-1, 4)[:, :3]
    lit = px_base > 1e-3 * px_base.max()
    err = float(np.abs(px[lit] / strength / px_base[lit] - 1).max())
    ok = bool(np.isfinite(scaled).all()) and err < 1e-4
    assert record(f"World strength {strength:g}", "finite; lightmap = strength x the "
                  "strength-1 bake (same seed)", "1e-4 relative (float32)",
                  f"max deviation {err:.1e}", ok), err


def test_hdri_with_a_1e5_sun_pixel_is_finite_and_exact():
    """One pixel of 1e5 in a dim HDRI (a sun baked into the map) through the window with
    a portal: importance sampling puts the photons on it, the flux entering is the map's
    integral of L cos over the window's outer hemisphere times A (quadrature over 16 x 16
    sub-pixels), and the lightmap is finite."""
    objects = window_room()
    w, h = 64, 32
    img = np.full((h, w, 3), 0.02)
    img[20, 32] = 1e5  # u = 0.5 (+X), about 22 degrees up: in through the window
    set_world(image=img)
    add_portal()
    configure(photons=100_000, resolution=32, kernel_radius=1)
    select_only(objects)
    job = run_job(objects=objects)
    finite = bool(np.isfinite(np.array(objects[0].photon_gather.lightmap.pixels[:])).all())
    env = job.engine.daylight.world.env
    s = 16
    v = (np.arange(h * s) + 0.5) / (h * s)
    u = (np.arange(w * s) + 0.5) / (w * s)
    z = np.sin(np.pi * (v - 0.5))[:, None] * np.ones(w * s)
    phi = (2 * np.pi * (0.5 - u))[None, :] * np.ones((h * s, 1))
    r = np.sqrt(1 - z * z)
    dom = (np.pi / (h * s)) * (2 * np.pi / (w * s)) * r
    lum = np.repeat(np.repeat(env.radiance[..., 0], s, 0), s, 1)
    expected = (lum * dom * np.clip(r * np.cos(phi), 0, None)).sum() * WINDOW ** 2
    flux, _ = first_hit_flux(job, 200_000)
    err = abs(flux[0] / expected - 1)
    # The quadrature's error is ~1e-4; the photons' (almost all from the one pixel, its
    # cosine varying ~1 % across it) ~0.01 %: 1 %.
    assert record("HDRI with a 1e5 sun pixel", "finite; flux through the window = "
                  "A x integral of L cos", "1 %", f"{fmt(100 * err)} %", finite and err < 0.01,
                  see="tests/test_world_light.py::test_world_energy_matches_cycles"), err
