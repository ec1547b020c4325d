"""Stability, materials: albedo 0 and 1 in the closed sphere (paths end at max_bounces;
the level is the truncated series, finite), a base colour above 1 and a texture with
non-finite pixels (clamped, never an exploding or NaN estimate), black and emissive-only
materials, and image textures with alpha (the RGB albedo is used)."""
import math

import bpy
import numpy as np
import pytest

from photon_gather.operators import images as images_mod
from devkit import scenes
from support.bake_helpers import (closed_room, configure, lightmap_level, make_emitter, run_job,
                                  select_only)
from support.stability_record import fmt, record

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def sphere_level(albedo, bounces, photons=60_000, shader_tweak=None):
    sphere, _, mesh_area = scenes.closed_sphere(radius=1.0, albedo=albedo, subdivisions=2,
                                                power=100.0)
    if shader_tweak:
        shader_tweak(sphere.data.materials[0])
    configure(photons=photons, resolution=48, kernel_radius=2, max_bounces=bounces, seed=8,
              keep_debug_maps=True)
    select_only([sphere])
    job = run_job()
    rgb, _, level = lightmap_level(job, sphere)
    return level, rgb, mesh_area, job


@pytest.mark.parametrize("albedo, bounces", [(0.0, 8), (1.0, 6)])
def test_albedo_extremes_give_the_truncated_series(albedo, bounces):
    level, rgb, mesh_area, _ = sphere_level(albedo, bounces)
    # Deposits at bounces 1..B, each of flux rho^k Phi: E = Phi / A sum_k rho^k.
    expected = 100.0 / mesh_area * sum(albedo ** k for k in range(1, bounces + 1)) / math.pi
    finite = bool(np.isfinite(rgb).all())
    if albedo == 0:
        ok = finite and rgb.max() == 0
        result = f"max texel {fmt(rgb.max())}"
    else:
        err = abs(level / expected - 1)
        # albedo 1: every photon deposits exactly B times (no roulette loss), so only the
        # mesh's area map edge error (< 1 %) and its tessellation remain; 2 %.
        ok = finite and err < 0.02
        result = f"level {fmt(level)} vs {fmt(expected)} ({fmt(100 * err)} %)"
    assert record(f"closed sphere, albedo {albedo:g}, max_bounces {bounces}",
                  "finite; level = Phi/A sum_{k<=B} rho^k / pi", "exact 0; 2 % for albedo 1",
                  result, ok), result


def _base_colour(value):
    def tweak(mat):
        bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
        bsdf.inputs["Base Color"].default_value = (value, value, value, 1.0)
    return tweak


def test_albedo_above_one_is_clamped():
    level, rgb, mesh_area, job = sphere_level(0.5, 12, photons=20_000, shader_tweak=_base_colour(3.0))
    cap = 100.0 / mesh_area * 12 / math.pi  # albedo 1 at 12 bounces: the largest honest level
    warned = any("above 1" in w for w in job.report.warnings)
    ok = bool(np.isfinite(rgb).all()) and level <= cap * 1.02 and warned
    assert record("base colour 3.0", "albedo clamped to 1 (energy cannot grow per bounce), "
                  "with a warning", "level <= albedo-1 level + 2 %",
                  f"level {fmt(level)}, cap {fmt(cap)}, warned {warned}", ok), (level, cap, warned)


def _texture_material(pixels, name="Tex"):
    h, w = pixels.shape[:2]
    image = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    image.pixels.foreach_set(pixels.astype(np.float32).ravel())
    mat = scenes.make_material(name + "Mat", 1.0)
    tree = mat.node_tree
    bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    tex = tree.nodes.new("ShaderNodeTexImage")
    tex.image = image
    tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    tree.links.new(tex.outputs["Alpha"], bsdf.inputs["Alpha"])
    return mat


@pytest.mark.parametrize("case", ["alpha", "non-finite pixels"])
def test_image_textures(case):
    px = np.zeros((4, 4, 4))
    px[..., :3] = 0.5
    px[..., 3] = 0.25 if case == "alpha" else 1.0
    if case != "alpha":
        px[0, 0, :3] = np.inf
        px[1, 1, :3] = np.nan
    mat = _texture_material(px)
    level, rgb, mesh_area, job = sphere_level(0.5, 16, photons=40_000)
    # Swap the sphere's material for the textured one and bake again.
    sphere = bpy.data.objects["Sphere"]
    sphere.data.materials[0] = mat
    uv = sphere.data.uv_layers.get("UVMap") or sphere.data.uv_layers.new(name="UVMap")
    uv.active_render = True
    job = run_job(photons=400_000) if case == "alpha" else run_job()
    rgb = images_mod.read_pixels(sphere.photon_gather.lightmap)[..., :3].astype(np.float64)
    maps = job.groups[0].maps
    c = maps.surface_id > 0
    level = (rgb[c, 0] * maps.area[c]).sum() / maps.area[c].sum()
    finite = bool(np.isfinite(rgb).all())
    if case == "alpha":
        # Alpha a = 0.25 is traced (engine/cutout.py): a photon stops at the wall with
        # probability a, else leaves the closed sphere through it, as Cycles' light
        # does; the irradiance of bounce k is (a rho)^k, so the level is
        # Phi/A a rho / (1 - a rho) (the cut at 16 bounces: (a rho)^16, nothing).
        a_rho = 0.25 * 0.5
        expected = 100.0 / mesh_area * a_rho / (1 - a_rho) / math.pi * (1 - a_rho ** 16)
        err = abs(level / expected - 1)
        ok = finite and err < 0.04
        result = f"level {fmt(level)} vs a rho / (1 - a rho): {fmt(expected)} ({fmt(100 * err)} %)"
        checked = "alpha 0.25 lets light through the walls: level Phi/A a rho / (1 - a rho)"
    else:
        ok = finite
        result = f"finite {finite}, level {fmt(level)}"
        checked = "inf / NaN texels do not reach the estimate"
    assert record(f"image texture, {case}", checked, "4 % (400k photons: ~14k stop at a "
                  "bounce, weighted 1/a, ~1 % noise; tessellation)" if
                  case == "alpha" else "finite", result, ok), result


def test_black_and_emissive_only_materials():
    """A black room lit only by an emissive-only quad: no indirect light at all
    (INDIRECT is exactly 0), and with FULL the direct term alone, finite."""
    objects = closed_room(albedo=0.0)
    glow = make_emitter(40.0)
    for ob in objects:
        for slot in ob.material_slots:
            bsdf = next(n for n in slot.material.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
            bsdf.inputs["Base Color"].default_value = (0, 0, 0, 1)
    configure(photons=20_000, resolution=32, kernel_radius=1)
    select_only(objects + [glow])
    run_job()
    indirect = images_mod.read_pixels(objects[0].photon_gather.lightmap)[..., :3]
    run_job(lighting="FULL", direct_samples=4)
    full = images_mod.read_pixels(objects[0].photon_gather.lightmap)[..., :3]
    ok = indirect.max() == 0 and np.isfinite(full).all() and full.max() > 0
    assert record("black room, emissive-only light", "INDIRECT exactly 0, FULL finite and lit",
                  "exact", f"indirect max {fmt(indirect.max())}, full max {fmt(full.max())}", ok,
                  see="tests/test_bake.py::test_light_type_matches_cycles[emission]")


def test_layer_inputs_that_are_not_numbers_are_replaced_and_named():
    """Python can set NaN on a socket (Blender's fields refuse it): a Principled wall
    with NaN Coat Weight, Diffuse Roughness, Sheen Weight and Roughness bakes as the
    sockets' defaults would (every one named in a warning): a finite lightmap, bit for
    bit the room's with those defaults (no Coat, no Sheen, Lambert, Roughness 0.5).
    Before session 15's guard the layer row was NaN."""
    def room(nan):
        scenes.reset()
        objects = closed_room(albedo=0.6)
        p = next(n for n in objects[0].data.materials[0].node_tree.nodes
                 if n.type == "BSDF_PRINCIPLED")
        p.inputs["Specular IOR Level"].default_value = 0.5
        p.inputs["Roughness"].default_value = 0.5
        if nan:
            for name in ("Coat Weight", "Diffuse Roughness", "Sheen Weight", "Roughness"):
                p.inputs[name].default_value = float("nan")
        make_emitter(5.0)
        configure(photons=60_000, resolution=32, seed=4)
        select_only(objects)
        job = run_job(objects=objects)
        rgb = images_mod.read_pixels(objects[0].photon_gather.lightmap)[..., :3]
        return rgb, job
    rgb, job = room(True)
    text = " | ".join(sorted(job.warnings))
    for name in ("Coat Weight", "Diffuse Roughness", "Sheen Weight", "Roughness"):
        assert f"its {name} is nan" in text, (name, text)
    assert np.isfinite(rgb).all() and rgb.max() > 0
    plain, _ = room(False)
    np.testing.assert_array_equal(rgb, plain)
