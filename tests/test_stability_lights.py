"""Stability, lights: a light touching a surface (the 1/r^2 point sample must not make one
texel hold more flux than the light has), a light sealed in a closed mesh (no light
leaks out), spots of 1 and 180 degrees (exact flux in the closed sphere), a sun at
grazing angle, and lights of zero power (skipped; only those: a clear error)."""
import math

import bpy
import numpy as np
import pytest

from photon_gather.operators import images as images_mod
from devkit import scenes
from support.bake_helpers import (bake_error, closed_room, configure, make_light, run_job,
                                  select_only)
from support.stability_record import fmt, record

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def level_of(ob, job):
    rgb = images_mod.read_pixels(ob.photon_gather.lightmap)[..., :3].astype(np.float64)
    maps = job.groups[0].maps
    c = maps.surface_id > 0
    return rgb, maps, (rgb[c, 0] * maps.area[c]).sum() / maps.area[c].sum()


@pytest.mark.parametrize("height", [1e-5, 0.0])
def test_light_touching_the_floor(height):
    objects = closed_room()
    power = 100.0
    make_light("POINT", location=(-0.5, -0.5, height), power=power)
    configure(photons=30_000, resolution=32, kernel_radius=1, lighting="FULL", direct_samples=4)
    select_only(objects)
    job = run_job()
    rgb, maps, _ = level_of(objects[0], job)
    # Flux a texel holds: E x A = pi x lightmap x area; no texel can hold more than the
    # light emits (the point sample at 1e-5 m gives E = P / (4 pi 1e-10) = 1e11 W/m^2).
    texel_flux = math.pi * rgb[..., 0] * maps.area
    worst = float(texel_flux.max() / power)
    # The direct term is capped at P per texel; the indirect light on top adds a few %.
    ok = bool(np.isfinite(rgb).all()) and worst <= 1.1
    assert record(f"point light {height:g} m above the floor", "finite; no texel holds more "
                  "flux than the light emits", "texel flux <= 1.1 P (direct <= P, + indirect)", f"max texel flux {fmt(worst)} P",
                  ok), worst


def test_light_inside_a_closed_mesh_does_not_leak():
    import bmesh
    objects = closed_room()
    bm = bmesh.new()  # a sealed box floating in the room (the Block stands on the floor)
    bmesh.ops.create_cube(bm, size=0.4)
    bmesh.ops.translate(bm, vec=(-0.4, -0.4, 1.0), verts=bm.verts)
    box = scenes._object_from_bmesh("Sealed", bm, scenes.make_material("Sealed", 0.8))
    make_light("POINT", location=(-0.4, -0.4, 1.0), power=100.0)
    configure(photons=40_000, resolution=48, kernel_radius=1, lighting="FULL", direct_samples=4)
    select_only(objects + [box])
    job = run_job()
    rgb, _, _ = level_of(objects[0], job)
    warned = any("'Room'" in w and "black" in w for w in job.report.warnings)
    ok = rgb.max() == 0 and warned
    assert record("point light inside a closed box", "nothing reaches the room; the black "
                  "lightmap is reported", "exact 0", f"room max {fmt(rgb.max())}, warned {warned}",
                  ok), rgb.max()


@pytest.mark.parametrize("size_deg", [1.0, 180.0])
def test_spot_extremes_exact_in_the_closed_sphere(size_deg):
    rho = 0.5
    sphere, lamp, area = scenes.closed_sphere(albedo=rho, subdivisions=2, light="SPOT", power=100.0)
    lamp.data.spot_size = math.radians(size_deg)
    power = 100.0 if size_deg > 90 else 1e5  # a 1-degree spot lets 1.9e-5 of P through
    lamp.data.energy = power
    configure(photons=60_000, resolution=48, kernel_radius=2, max_bounces=16, seed=9)
    select_only([sphere])
    job = run_job()
    _, _, level = level_of(sphere, job)
    flux = power * (1 - math.cos(math.radians(size_deg) / 2)) / 2
    expected = flux / area * rho / (1 - rho) * (1 - rho ** 16) / math.pi
    err = abs(level / expected - 1)
    # 60k photons, ~2 deposits each, over the sphere: < 1 % noise on the level, plus the
    # area map edge error; 3 %.
    assert record(f"spot {size_deg:g} deg in the closed sphere", "indirect level = "
                  "P (1 - cos(size/2)) / 2 / A rho / (1 - rho) / pi", "3 %",
                  f"{fmt(100 * err)} %", err < 0.03), err


@pytest.mark.parametrize("elevation_deg", [0.5, 0.0])
def test_sun_at_grazing_angle(elevation_deg):
    """A floor alone, sun 0.5 deg above the horizon: E = S sin(elevation) exactly (FULL,
    direct), finite; at 0 deg exactly nothing."""
    import bmesh
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=1.0)
    floor = scenes._object_from_bmesh("Floor", bm, scenes.make_material("F", 0.5))
    make_light("SUN", power=10.0, rotation=(math.radians(90 - elevation_deg), 0, 0), angle=0.0)
    configure(photons=20_000, resolution=32, kernel_radius=1, lighting="FULL", direct_samples=1)
    select_only([floor])
    job = run_job()
    rgb, maps, level = level_of(floor, job)
    expected = 10.0 * math.sin(math.radians(elevation_deg)) / math.pi
    ok = bool(np.isfinite(rgb).all()) and (abs(level - expected) <= 1e-4 * max(expected, 1e-3))
    assert record(f"sun {elevation_deg:g} deg above the horizon", "finite; E = S sin(elevation)",
                  "1e-4 relative (float32)", f"level {fmt(level)} vs {fmt(expected)}", ok,
                  see="tests/test_photon_tracing.py::test_sun_flux_on_floor"), (level, expected)


def test_zero_power_lights():
    objects = closed_room()
    make_light("POINT", location=(0, 0, 1), power=0.0).name = "Dark"
    configure(photons=5_000, resolution=32, kernel_radius=1)
    select_only(objects)
    message = bake_error()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    job = run_job()
    skipped = any("Dark" in s and "emits no power" in s for s in job.report.skipped)
    ok = "no light to bake" in message and skipped
    assert record("zero-power lights", "skipped and named; only zero-power lights: a clear "
                  "error", "exact", f"skipped {skipped}; alone: {message}", ok,
                  see="tests/test_bake.py::test_no_light_in_scene, test_report_names_what_was_skipped")
