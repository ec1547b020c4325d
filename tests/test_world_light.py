"""Daylight (issue 10): the World's light as photons, Cycles light portals, photons aimed
at the baked objects. Against analytic fluxes and small Cycles bakes (docs/physics.md,
"The World")."""
import math

import bmesh
import bpy
import numpy as np
import pytest

from photon_gather.engine import world_light
from photon_gather.engine.lights import LUMINANCE
from devkit import scenes
from devkit.cycles_bake import cycles_bake
from support.bake_helpers import (area_total, configure, lightmap_and_maps, make_light,
                                  run_job, select_only)

from support.daylight import (WINDOW, add_portal, compare_with_cycles, first_hit_flux,
                              open_scene, patch_hdri, set_world, unwrap_then_cycles,
                              window_room)

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def test_cycles_convention_uniform_world_lights_a_plane_with_e_pi_l():
    """Measured: Cycles' World of colour C x strength S is a radiance L = C S around the
    scene: an open plane facing up bakes E/pi = L (E = pi L). Our direct term of the
    World (FULL lighting, world_light.environment_irradiance) gives the same."""
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.5)
    plane = scenes._object_from_bmesh("Plane", bm, scenes.make_material("P", 0.5))
    set_world((0.8, 0.5, 0.25), 3.0)
    scenes.uv_unwrap_simple([plane], "UV", 8)
    ref, covered = cycles_bake([plane], "UV", 8, 8, samples=16, pass_filter=("DIRECT",))
    expected = np.array([0.8, 0.5, 0.25]) * 3.0
    # A uniform World has no variance under Cycles' cosine-weighted / map sampling of a
    # plane in the open: 16 samples land within 1 %.
    np.testing.assert_allclose(ref[covered].mean(axis=0), expected, rtol=0.01)
    env = world_light.EnvMap(expected)
    rng = np.random.default_rng(0)
    e = world_light.environment_irradiance(env, np.zeros((2000, 3)), np.tile([0, 0, 1.0], (2000, 1)),
                                           lambda o, d, m: np.ones(len(o), bool), rng, 16)
    # 32,000 samples of L cos / pdf with pdf uniform on the sphere: relative std of the
    # mean 1/sqrt(32000) x sqrt(3) ~ 1 %; 4 % is 4 sigma.
    np.testing.assert_allclose(e.mean(axis=0) / math.pi, expected, rtol=0.04)


def test_equirectangular_layout_is_cycles():
    """Cycles' equirectangular layout, as measured with a bright patch and planes facing
    each axis: the image centre looks along +X, u = 0.25 along +Y, the top row up."""
    assert np.allclose(world_light.uv_of_direction((1, 0, 0)), (0.5, 0.5))
    assert np.allclose(world_light.uv_of_direction((0, 1, 0)), (0.25, 0.5))
    assert np.allclose(world_light.uv_of_direction((0, 0, 1))[1], 1.0)
    env = world_light.EnvMap(np.zeros((32, 64, 3)))
    d = env.pixel_directions()
    assert np.allclose(d[16, 32], [1, 0, 0], atol=0.1) and np.allclose(d[16, 16], [0, 1, 0], atol=0.1)
    assert np.isclose(env.solid_angles().sum(), 4 * math.pi)


def test_cycles_rendered_world_map_matches_the_image():
    """A World that is not a colour or a plain HDRI is rendered by Cycles into an
    equirectangular map (scene_data.render_world_map); rendering an HDRI World that way
    gives back the HDRI: the panoramic camera's orientation is the map's layout."""
    from photon_gather.operators import scene_data

    img = patch_hdri(0.7, 0.6, size=(64, 32), patch=3, value=50.0, base=0.1)
    world = set_world(image=img)
    rendered = scene_data.render_world_map(world, size=(64, 32), samples=4)
    assert rendered.shape == img.shape
    # Same pixels: the closest-pixel texture and a 0.01-pixel filter, 4 samples.
    assert np.unravel_index(rendered[..., 0].argmax(), rendered.shape[:2]) == \
        np.unravel_index(img[..., 0].argmax(), img.shape[:2])
    np.testing.assert_allclose(rendered.mean(axis=(0, 1)), img.mean(axis=(0, 1)), rtol=0.02)


# ------------------------------------------------------------------ analytic flux

@pytest.mark.parametrize("portal", [False, True])
def test_uniform_world_through_one_opening_is_pi_l_a(portal):
    """A uniform World of radiance L around a room closed but for one window of area A:
    the flux entering (every photon's first hit inside) is exactly pi L A. With a portal
    over the window the same flux comes through the portal's photons."""
    objects = window_room()
    radiance = 2.0
    set_world((1.0, 1.0, 1.0), radiance)
    if portal:
        add_portal()
    configure(photons=20_000, resolution=32)
    select_only(objects)
    job = run_job(objects=objects)
    photons = 200_000 if portal else 1_000_000
    flux, res = first_hit_flux(job, photons)
    expected = math.pi * radiance * WINDOW ** 2
    # Each photon entering carries the same flux (a uniform map, inside the receivers'
    # disc), so the estimate is binomial: relative sigma = sqrt((1 - q) / (q N)) with q
    # the share entering; without a portal q ~ 1 % (0.44 m^2 of a ~9 m^2 disc at an
    # average cosine), ~1e4 photons in: sigma ~ 1 %, and 3 % is 3 sigma. With the portal
    # nearly every photon enters (q ~ 0.9), sigma ~ 0.1 %: 1 %.
    np.testing.assert_allclose(flux, expected, rtol=0.01 if portal else 0.03)
    assert job.report.daylight_reach is not None
    # The window is the only opening and the portal covers it: no photon from outside
    # reaches a baked surface, and the report says nothing of uncovered openings.
    assert job.report.daylight_uncovered is None


def test_openings_without_a_portal_are_lit_and_reported():
    """A portal over the window of a room that also has an open roof: the roof's light
    still comes in (from the discs), the flux entering is the same as without the portal,
    and the report says openings without a portal let daylight in. (The flux is not
    pi L (A_window + A_roof): some sky shines in at the roof and straight out at the
    window.)"""
    objects = window_room()
    room = objects[0]
    bm = bmesh.new()
    bm.from_mesh(room.data)
    bmesh.ops.delete(bm, geom=[f for f in bm.faces if f.calc_center_median().z > 1.99],
                     context="FACES")
    bm.to_mesh(room.data)
    bm.free()
    set_world((1.0, 1.0, 1.0), 2.0)
    configure(photons=20_000, resolution=32)
    select_only(objects)
    without, _ = first_hit_flux(run_job(objects=objects), 600_000)
    add_portal()
    job = run_job(objects=objects)
    assert job.report.daylight_uncovered is not None and job.report.daylight_uncovered > 0.05
    assert "openings without a portal" in job.report.summary()
    flux, _ = first_hit_flux(job, 600_000)
    # ~10 % of the disc photons enter (the roof), equal flux: binomial sigma ~0.4 % on
    # each; measured 0.04 % apart at 1 M. 1.5 % is over 2.5 sigma of the difference.
    np.testing.assert_allclose(flux, without, rtol=0.015)


# ------------------------------------------------------------------ against Cycles

def _patch_direction(rotation):
    """(u, v) of the map pixel that, through a Mapping node of ``rotation`` (Euler
    XYZ), lights the world direction 30 degrees above +X (in through the window)."""
    from mathutils import Euler

    w = np.array([math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    r = np.array(Euler(rotation, "XYZ").to_matrix())
    return world_light.uv_of_direction(r @ w)


def set_sky(strength=0.1):
    """A World of Blender's default Sky Texture (5.0: multiple scattering, sun disc on,
    15 degrees up) x ``strength``: evaluated by Cycles into a map."""
    world = set_world()
    tree = world.node_tree
    sky = tree.nodes.new("ShaderNodeTexSky")
    bg = next(n for n in tree.nodes if n.type == "BACKGROUND")
    tree.links.new(sky.outputs["Color"], bg.inputs["Color"])
    bg.inputs["Strength"].default_value = strength
    return world


@pytest.mark.parametrize("case", ["room_uniform_portal", "room_hdri_portal", "open_hdri",
                                  "open_sky", "room_uniform_portal_full"])
def test_world_energy_matches_cycles(case):
    """Total indirect energy within 2 % of Cycles' DIFFUSE INDIRECT bake, 64^2, for a
    uniform World and for an HDRI of one bright patch (rotated by a Mapping node), in the
    room closed but for a window (with a portal, in Cycles too) and in the open, and for
    Blender's default Sky Texture (sun disc included) in the open.

    Measured (seed 1, 256 Cycles samples, 600 k photons): uniform room 0.990, HDRI room
    0.999, open HDRI 0.997, open sky 1.003; FULL lighting (Cycles DIRECT + INDIRECT) in the
    uniform room with the portal 1.002. Noise of the totals: ours ~1 % per texel in the rooms (the
    bake's estimate), 10-30 % in the open, over ~2,000 interior texels: < 0.7 %; Cycles at
    256 samples about the same; 2 % is the issue's bound."""
    rotation = (0.0, 0.0, math.radians(40))
    objects = window_room() if case.startswith("room") else open_scene()
    if "hdri" in case:
        set_world(image=patch_hdri(*_patch_direction(rotation)), rotation=rotation)
    elif "sky" in case:
        set_sky()
    else:
        set_world((1.0, 0.9, 0.8), 2.0)
    if "portal" in case:
        add_portal()
    full = case.endswith("_full")
    ref, covered = unwrap_then_cycles(objects, 64, 256, ("DIRECT", "INDIRECT") if full
                                      else ("INDIRECT",))
    # FULL: the World's direct term samples the map, not the portal: through the window
    # (~3 % of the sphere) 256 samples per texel keep its total within ~1 %.
    extra = {"lighting": "FULL", "direct_samples": 256} if full else {}
    ratio, rmse, job = compare_with_cycles(objects, ref, covered, photons=600_000, **extra)
    print(f"{case}: energy ratio {ratio:.4f}, per-texel relative RMSE {rmse:.3f}, "
          f"daylight reach {job.report.daylight_reach:.1%}")
    assert abs(ratio - 1) < 0.02, (case, ratio)
    assert rmse < 0.6, (case, rmse)


# ------------------------------------------------------------------ portals

def _bake_total(objects, photons=300_000, seed=3):
    configure(photons=photons, resolution=32, kernel_radius=2, max_bounces=12,
              keep_debug_maps=True, seed=seed)
    select_only(objects)
    job = run_job(objects=objects)
    ours, ids, area = lightmap_and_maps(objects[0])
    return area_total(ours, ids > 0, area) @ LUMINANCE, job


def test_portal_changes_noise_not_energy_and_raises_the_reach():
    """The same room and HDRI sky with and without a portal over the window: the same
    energy within noise (the portal only moves where photons start), a far larger share
    of the photons reaching the baked surfaces, and less noise."""
    rotation = (0.0, 0.0, math.radians(40))
    objects = window_room()
    set_world(image=patch_hdri(*_patch_direction(rotation)), rotation=rotation)
    without, job0 = _bake_total(objects, photons=600_000)
    portal = add_portal()
    with_portal, job1 = _bake_total(objects, photons=300_000)
    print(f"energy with / without portal {with_portal / without:.4f}; reach "
          f"{job0.report.daylight_reach:.1%} -> {job1.report.daylight_reach:.1%}; noise "
          f"{job0.report.noise:.1%} -> {job1.report.noise:.1%}")
    # Without the portal ~half of 600 k photons enter, with it ~90 % of 300 k; the totals'
    # sigma is well under 1 % each (the bakes' noise: ~1 % per texel over ~700 texels);
    # 5 % leaves room for the photons' unequal fluxes (the grids' densities).
    assert abs(with_portal / without - 1) < 0.05
    # Without the portal the pilot's grids already aim the World's photons at the window
    # (measured 49 % reach, 4.2 % before them); the portal takes nearly all in (91 %).
    assert job1.report.daylight_reach > job0.report.daylight_reach + 0.2
    assert job1.report.noise < job0.report.noise
    assert portal.name in job1.report.daylight_sources.__repr__()


def test_portal_emits_nothing_and_is_ignored_without_sky():
    """A portal (here with 1000 W set on it) adds no light: with a point light and a black
    World the bake is the same, bit for bit, as without it; the report says it was
    ignored (no World or sun to let in). Alone it is no light at all."""
    objects = window_room(window=False)
    set_world((0.0, 0.0, 0.0), 1.0)
    lamp = make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    configure(photons=20_000, resolution=32, kernel_radius=1, seed=2)
    select_only(objects)
    job0 = run_job(objects=objects)
    before = np.array(objects[0].photon_gather.lightmap.pixels[:])
    add_portal()
    job1 = run_job(objects=objects)
    after = np.array(objects[0].photon_gather.lightmap.pixels[:])
    np.testing.assert_array_equal(before, after)
    assert any("portal 'Portal'" in s and "no World light or sun" in s for s in job1.report.skipped)
    assert np.allclose(job1.trace_result.emitted_flux, job0.trace_result.emitted_flux)
    bpy.data.objects.remove(lamp)
    from photon_gather.engine.errors import BakeError
    with pytest.raises(BakeError, match="no light to bake"):
        run_job(objects=objects)


# ------------------------------------------------------------------ what is not there

@pytest.mark.parametrize("how", ["black", "strength0", "no_diffuse"])
def test_no_world_light_means_no_world_photons_and_the_report_says_so(how):
    objects = window_room()
    if how == "black":
        world = set_world((0.0, 0.0, 0.0), 1.0)
    elif how == "strength0":
        world = set_world((1.0, 1.0, 1.0), 0.0)
    else:
        world = set_world((1.0, 1.0, 1.0), 1.0)
        world.cycles_visibility.diffuse = False
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    configure(photons=20_000, resolution=32, kernel_radius=1)
    select_only(objects)
    job = run_job(objects=objects)
    assert job.engine.daylight is None
    assert job.report.daylight_reach is None
    words = "diffuse rays" if how == "no_diffuse" else "no World photons"
    assert any(f"World '{world.name}'" in s and words in s for s in job.report.skipped), \
        job.report.skipped
    assert words in job.report.summary()


def test_world_light_setting_off_skips_the_world():
    objects = window_room()
    set_world((1.0, 1.0, 1.0), 1.0)
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    configure(photons=20_000, resolution=32, kernel_radius=1, world_light=False)
    select_only(objects)
    job = run_job(objects=objects)
    assert job.engine.daylight is None
    assert any("World Light is off" in s for s in job.report.skipped)


def test_sun_photons_aim_at_the_baked_objects():
    """A sun over a large unbaked ground with a small baked block: the disc photons aim
    at the block: 90 % of them over the block's bounding-sphere disc (2.4 m^2, its 1 m^2
    top facing the sun), so ~0.9 / 2.4 = 37 % reach it, against 1 m^2 / (pi 14.2^2) =
    0.16 % from the whole scene's disc; the flux on the block is still S x 1 m^2."""
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=20.0)
    ground = scenes._object_from_bmesh("Ground", bm, scenes.make_material("Ground", 0.5))
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bmesh.ops.translate(bm, vec=(0, 0, 0.55), verts=bm.verts)
    block = scenes._object_from_bmesh("Block", bm, scenes.make_material("Block", 0.7))
    make_light("SUN", power=3.0, rotation=(0.0, 0.0, 0.0))  # straight down
    set_world((0.0, 0.0, 0.0), 1.0)
    configure(photons=50_000, resolution=32, kernel_radius=1)
    select_only([block])
    job = run_job(objects=[block])
    assert job.report.daylight_reach > 0.3, job.report.daylight_reach
    flux, _ = first_hit_flux(job, 200_000)
    # Straight down only the 1 m^2 top is lit: S x 1 m^2. ~75 k photons reach it, equal
    # flux in the receivers' disc: binomial sigma ~ 0.3 %; 1 %.
    np.testing.assert_allclose(flux, 3.0, rtol=0.01)
    assert ground.name not in job.report.daylight_sources


def test_sun_through_a_window_pilot_aims_and_stays_exact():
    """A sun shining in through the room's window, no portal: the pilot learns which
    part of the receivers' disc gets in (a grid of cells), so far more of the sun's
    photons enter than with the plain disc, and the flux entering is still exactly
    S A cos(t) (the photons' flux is divided by the density they were drawn with)."""
    objects = window_room()
    set_world((0.0, 0.0, 0.0), 1.0)
    # Light direction (local -Z) pointing into the room through the +X window, 30 deg down.
    tilt = math.radians(30)
    sun = make_light("SUN", power=4.0, rotation=(0.0, math.pi / 2 - tilt, 0.0))
    configure(photons=20_000, resolution=32)
    select_only(objects)
    job = run_job(objects=objects)
    direction = -np.array(sun.matrix_world.to_3x3().col[2])
    expected = 4.0 * WINDOW ** 2 * float(direction @ np.array([-1.0, 0.0, 0.0]))
    flux, _ = first_hit_flux(job, 200_000)
    learnt = job.report.daylight_reach
    daylight = job.engine.daylight
    daylight.grids.clear()
    plain, _ = first_hit_flux(job, 1_000_000)
    world_light.measure_reach(daylight, job.tscene, 0, learn=False)
    reach_plain = daylight.reach[f"sun '{sun.name}'"]
    print(f"sun through window: reach {reach_plain:.1%} (plain disc) -> {learnt:.1%} "
          f"(learnt grid); flux "
          f"{flux[0]:.4f} (learnt), {plain[0]:.4f} (plain disc), expected {expected:.4f}")
    # Learnt: ~0.8 x 200 k photons enter with flux depending on the cell density: sigma
    # well under 0.5 %; plain disc: ~6 % of 1 M enter, equal flux, binomial ~0.4 %: 2 %.
    np.testing.assert_allclose(flux, expected, rtol=0.02)
    np.testing.assert_allclose(plain, expected, rtol=0.02)
    assert learnt > 0.3 and learnt > 5 * reach_plain


def test_sun_through_a_portal_is_s_a_cos():
    """The same sun through the window with a portal over it: the portal's photons carry
    S cos A / N each, all of them enter, the flux is S A cos(t)."""
    objects = window_room()
    set_world((0.0, 0.0, 0.0), 1.0)
    sun = make_light("SUN", power=4.0, rotation=(0.0, math.pi / 2 - math.radians(30), 0.0),
                     angle=math.radians(2))
    add_portal()
    configure(photons=20_000, resolution=32)
    select_only(objects)
    job = run_job(objects=objects)
    direction = -np.array(sun.matrix_world.to_3x3().col[2])
    flux, _ = first_hit_flux(job, 200_000)
    assert job.report.daylight_reach > 0.8
    # The 2 degree cone changes the mean cosine by < 1e-4; every portal photon enters,
    # with the disc's 10 % floor: noise ~0.1 %; 1 %.
    np.testing.assert_allclose(flux, 4.0 * WINDOW ** 2 * float(-direction[0]), rtol=0.01)


# ------------------------------------------------------------------ Light Path in the World

def _mixed_world(world, first_black):
    """``world`` (set_world's) behind a Mix Shader of its Background and a black one
    (black as the Mix's first shader where ``first_black``); returns the Mix node."""
    tree = world.node_tree
    out = next(n for n in tree.nodes if n.type == "OUTPUT_WORLD")
    lit = out.inputs["Surface"].links[0].from_node
    black = tree.nodes.new("ShaderNodeBackground")
    black.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    mix = tree.nodes.new("ShaderNodeMixShader")
    first, second = (black, lit) if first_black else (lit, black)
    tree.links.new(first.outputs[0], mix.inputs[1])
    tree.links.new(second.outputs[0], mix.inputs[2])
    tree.links.new(mix.outputs[0], out.inputs["Surface"])
    return mix


def _light_path_world(lit_branch="lighting", output="Is Camera Ray", group=False):
    """set_world's HDRI of one bright patch mixed with black by a Light Path output: the
    HDRI where ``output`` reads 1 (``lit_branch`` "lighting": the HDRI where it reads 0,
    the usual "the camera sees a backdrop, the scene is lit by the HDRI"). ``group``: the
    Light Path node sits inside a node group. Returns the World."""
    rotation = (0.0, 0.0, math.radians(40))
    world = set_world(image=patch_hdri(*_patch_direction(rotation)), rotation=rotation)
    tree = world.node_tree
    mix = _mixed_world(world, first_black=lit_branch != "lighting")
    if group:
        inner = bpy.data.node_groups.new("RayType", "ShaderNodeTree")
        inner.interface.new_socket("Fac", in_out="OUTPUT", socket_type="NodeSocketFloat")
        lp = inner.nodes.new("ShaderNodeLightPath")
        g_out = inner.nodes.new("NodeGroupOutput")
        inner.links.new(lp.outputs[output], g_out.inputs[0])
        node = tree.nodes.new("ShaderNodeGroup")
        node.node_tree = inner
        tree.links.new(node.outputs[0], mix.inputs[0])
    else:
        lp = tree.nodes.new("ShaderNodeLightPath")
        tree.links.new(lp.outputs[output], mix.inputs[0])
    return world


def _tree_state(tree):
    return (sorted(n.name for n in tree.nodes),
            sorted((l.from_node.name, l.from_socket.identifier, l.to_node.name,
                    l.to_socket.identifier) for l in tree.links))


@pytest.mark.parametrize("group", [False, True])
def test_a_world_mixed_by_light_path_lights_as_cycles_bakes_it(group):
    """The archviz World: Mix Shader by Light Path "Is Camera Ray", an HDRI for the
    lighting and a black backdrop for the camera. The World's map is rendered through a
    camera, where Is Camera Ray reads 1: it used to bake the backdrop's light (here
    none: "the scene has no light to bake"). While the map is rendered every Light Path
    output reads what Cycles gives it for the light a diffuse surface receives
    (scene_data.WORLD_LIGHT_PATH, measured in Cycles 5.0 below), also inside node groups.
    Against Cycles' INDIRECT bake of the window room with its portal: energy within 2 %
    (the same bound and noise as test_world_energy_matches_cycles, whose plain HDRI
    measured 0.999). The World's nodes are as before afterwards."""
    world = _light_path_world(group=group)
    objects = window_room()
    add_portal()
    ref, covered = unwrap_then_cycles(objects, 64, 256)
    inner = bpy.data.node_groups.get("RayType")
    before = _tree_state(world.node_tree), inner and _tree_state(inner)
    ratio, rmse, job = compare_with_cycles(objects, ref, covered, photons=600_000)
    print(f"Light Path World (group {group}): energy ratio {ratio:.4f}, RMSE {rmse:.3f}")
    assert abs(ratio - 1) < 0.02, ratio
    assert rmse < 0.6, rmse
    assert (_tree_state(world.node_tree), inner and _tree_state(inner)) == before
    assert not any("Light Path" in w for w in job.report.warnings)


def test_a_world_lit_only_for_the_camera_gives_no_light():
    """The reverse (the HDRI only where Is Camera Ray is 1): Cycles bakes nothing, so the
    bake says there is no light, as for a black World."""
    _light_path_world(lit_branch="camera")
    objects = window_room()
    configure(resolution=32, photons=50_000)
    select_only(objects)
    with pytest.raises(Exception) as info:
        run_job(objects=objects)
    assert "no light to bake" in str(info.value)


def test_the_world_light_path_constants_are_cycles():
    """WORLD_LIGHT_PATH against Cycles: a floor under a World that is white where the
    output equals the constant (a Math Compare, epsilon 0.5) and black elsewhere bakes
    white in Cycles' DIRECT bake, and black one unit off; for the Is ... outputs the
    constant's opposite (1 - c) bakes black. Ray Length is FLT_MAX (greater than 3e38)."""
    from photon_gather.operators import scene_data

    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.5)
    plane = scenes._object_from_bmesh("Plane", bm, scenes.make_material("P", 0.5))
    scenes.uv_unwrap_simple([plane], "UV", 8)
    world = set_world((1.0, 1.0, 1.0), 1.0)
    tree = world.node_tree
    mix = _mixed_world(world, first_black=True)
    lp = tree.nodes.new("ShaderNodeLightPath")
    cmp = tree.nodes.new("ShaderNodeMath")
    cmp.operation = "COMPARE"
    cmp.inputs[2].default_value = 0.5
    tree.links.new(cmp.outputs[0], mix.inputs[0])

    def level(output, value, op="COMPARE"):
        cmp.operation = op
        tree.links.new(lp.outputs[output], cmp.inputs[0])
        cmp.inputs[1].default_value = value
        ref, covered = cycles_bake([plane], "UV", 8, 8, samples=4, pass_filter=("DIRECT",))
        return float(ref[covered][:, 0].mean())

    for output, c in scene_data.WORLD_LIGHT_PATH.items():
        assert level(output, c) == pytest.approx(1.0, abs=0.02), output
        other = 1.0 - c if output.startswith("Is ") else c + 1.0
        assert level(output, other) == pytest.approx(0.0, abs=1e-6), output
    assert level("Ray Length", 3e38, op="GREATER_THAN") == pytest.approx(1.0, abs=0.02)


def test_a_world_read_by_ray_depth_is_warned():
    """Ray Depth and Diffuse Depth depend on the bounce the light arrives by (Cycles: 2
    and 1 for the light that reaches a baked surface directly, more after bounces): the
    map holds the direct light's, and the report says so."""
    _light_path_world(output="Ray Depth", lit_branch="camera")  # depth 2 > 1: the HDRI
    objects = window_room()
    configure(resolution=32, photons=50_000)
    select_only(objects)
    job = run_job(objects=objects)
    assert any("Light Path node's Ray Depth" in w for w in job.report.warnings), \
        job.report.warnings
    assert job.report.photons > 0


def test_the_worlds_direct_term_combines_map_and_cosine_sampling():
    """world_light.environment_irradiance draws a share ``map_share`` of its directions
    from the map and the rest cosine-weighted, combined by the balance heuristic: (1)
    the share follows the map, 1/8 for a uniform sky, 7/8 for a small bright patch;
    (2) unbiased: over 4,000 points on normals tilted 0 / 50 / 80 degrees, under a sky
    whose radiance rises with elevation plus a sun-like patch, the mean is the pixel
    quadrature of L max(0, n.w) within 1.5 % (5 sigma of the spread measured here);
    (3) under a uniform World a plain plane's texels at the default 16 samples scatter
    by 4.8 % (measured; 32 % with map sampling alone, before): below 8 %."""
    h, w = 64, 128
    elevation = (np.arange(h) + 0.5) / h * np.pi - np.pi / 2
    sky = np.repeat((0.2 + np.clip(np.sin(elevation), 0, None))[:, None], w, axis=1)
    image = np.repeat(sky[..., None], 3, axis=2)
    patch = image.copy()
    patch[40:43, 30:33] = 300.0
    assert world_light.map_share(world_light.EnvMap(np.ones(3))) == pytest.approx(0.125)
    bright = np.full((h, w, 3), 1e-4)
    bright[40:42, 30:32] = 100.0
    assert world_light.map_share(world_light.EnvMap(bright)) == pytest.approx(0.875)
    env = world_light.EnvMap(patch)
    directions = env.pixel_directions().reshape(-1, 3)
    omega = env.solid_angles().reshape(-1)
    rng = np.random.default_rng(5)
    for tilt in (0.0, 50.0, 80.0):
        t = math.radians(tilt)
        n = np.array([math.sin(t), 0.0, math.cos(t)])
        exact = (env.radiance.reshape(-1, 3) * (np.clip(directions @ n, 0, None)
                                                * omega)[:, None]).sum(axis=0)
        e = world_light.environment_irradiance(env, np.zeros((4000, 3)), np.tile(n, (4000, 1)),
                                               lambda o, d, m: np.ones(len(o), bool), rng, 16)
        sigma = e[:, 0].std() / math.sqrt(e.shape[0]) / exact[0]
        assert e[:, 0].mean() / exact[0] == pytest.approx(1.0, abs=max(0.015, 5 * sigma)), tilt
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=1.0)
    plane = scenes._object_from_bmesh("Plane", bm, scenes.make_material("P", 0.5))
    set_world((1.0, 1.0, 1.0), 1.0)
    scenes.uv_unwrap_simple([plane], "UV", 32)
    configure(uv_source="EXISTING", uv_map="UV", resolution=32, photons=20_000,
              lighting="FULL", keep_debug_maps=True, seed=1)
    select_only([plane])
    job = run_job(objects=[plane])
    ours, ids, _ = lightmap_and_maps(plane)
    from photon_gather.engine.noise import interior_texels
    m = (ids > 0) & interior_texels(ids)
    lum = ours[m] @ LUMINANCE
    print(f"uniform World, plain plane, 16 samples: mean {lum.mean():.4f} (exact 1), "
          f"scatter {lum.std() / lum.mean():.3f}")
    assert lum.mean() == pytest.approx(1.0, abs=0.02)
    assert lum.std() / lum.mean() < 0.08
