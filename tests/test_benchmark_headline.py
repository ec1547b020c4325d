"""The headline benchmark's scenes (bpy, no GL, no bake): its texel bookkeeping on the
Cornell box in Blender's Lightmap Pack layout, rasterised at the texel centres
(benchmarks/headline.py ``Texels``), and the floor split around the two boxes resting on
it (``floor_masks``), checked against the geometry the builder made; the daylight rooms
of issue 10 hold what their cases claim."""
import importlib.util
import math
import pathlib
import sys

import numpy as np
import pytest
from mathutils import Vector

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(name, module)
    spec.loader.exec_module(module)
    return sys.modules[name]


def test_cornell_lightmap_pack_texels_and_floor_footprints():
    scenes = _load("scenes")
    headline = _load("headline")
    metrics = _load("metrics")
    res = 168
    bench = scenes.cornell()
    uv_map = scenes.lightmap_pack_layout(bench)
    texels = headline.Texels(bench.objects, uv_map, res)
    # Every object owns texels; each texel's world position lies on its object: the
    # floor's at z = 0 inside the 1 x 1 m floor.
    assert set(np.unique(texels.labels)) == set(range(-1, 7))
    fi = texels.names.index("Floor")
    floor = texels.labels == fi
    np.testing.assert_allclose(texels.world[floor][:, 2], 0.0, atol=1e-9)
    assert (np.abs(texels.world[floor][:, :2]) <= 0.5 + 1e-9).all()
    # One texel's world area times the floor's texels is the floor's area (1 m^2), to
    # the rounding of a chart's area to whole texel centres (~ perimeter / side, 3 %).
    assert (texels.texel_size[floor] ** 2).sum() == pytest.approx(1.0, rel=0.03)

    covered = texels.labels >= 0
    compared = metrics.interior_texels(covered)
    masks = headline.floor_masks(bench, texels, compared)
    # Two 0.3 x 0.3 m footprints: 0.18 m^2 under the boxes, to a texel row around them.
    size = float(np.median(texels.texel_size[floor]))
    under_area = masks["under"].sum() * size ** 2
    assert under_area == pytest.approx(0.18, abs=2 * 4 * 0.3 * size)
    assert "ShortBox 0.090 m2" in masks["footprints"] and "TallBox 0.090 m2" in masks["footprints"]
    # The band: about perimeter x 1.5 texels (2 x 1.2 m), and no texel of it or outside it
    # is under a box; the other surfaces are all compared non-floor texels.
    band_area = masks["near"].sum() * size ** 2
    assert band_area == pytest.approx(2 * 1.2 * 1.5 * size, rel=0.25)
    assert not (masks["under"] & (masks["near"] | masks["outside"])).any()
    assert (masks["others"] == (compared & covered & (texels.labels != fi))).all()
    pts = texels.world[masks["outside"]][:, :2]
    for name in ("ShortBox", "TallBox"):
        v = headline.world_vertices(next(ob for ob in bench.objects if ob.name == name))
        hull = metrics.convex_hull_2d(v[np.abs(v[:, 2]) < 1e-6][:, :2])
        d = metrics.convex_polygon_distance(pts, hull)
        assert d.min() >= 1.5 * size * 0.999
    assert math.isfinite(size)
    # The boxes' undersides (left out of the per-surface figures): exactly each box's
    # compared texels at z = 0, 0.09 m^2 each to the rounding of a chart to whole texel
    # centres (3 %, as for the floor above) and less what interior_texels drops of its
    # border (at most a ring: 40 %).
    for name in ("ShortBox", "TallBox"):
        own = compared & (texels.labels == texels.names.index(name))
        bottom = own & (np.abs(texels.world[..., 2]) <= 1e-6)
        assert bottom.any() and (masks["undersides"] & own == bottom).all(), name
        area = (texels.texel_size[bottom] ** 2).sum()
        assert 0.09 * 0.6 < area <= 0.09 * 1.03, (name, area)
    assert not (masks["undersides"] & (texels.labels == fi)).any()


def _ray_hits_floor(origin, direction, half_x, half_y):
    """Where the ray from ``origin`` along ``direction`` meets the floor z = 0 lies
    inside the room's floor (|x| <= half_x, |y| <= half_y)."""
    t = -origin[2] / direction[2]
    p = origin + t * direction
    return t > 0 and abs(p[0]) <= half_x and abs(p[1]) <= half_y


def test_daylight_cases_build_what_they_claim():
    """Issue 10's two headline rooms: the sky room is lit ONLY by an HDR World through a
    window a Cycles portal covers exactly, its sun-like region shining through the window
    onto the floor; the sun room has the sun (through the window, onto the floor) and
    the spot, no World and no portal. 128^2 per object on the default generated layout."""
    import bpy
    from photon_gather.operators import scene_data
    from photon_gather.engine import world_light
    scenes = _load("scenes")
    headline = _load("headline")
    cases = {c["key"]: c for c in headline.CASES}
    size, (ww, wh, sill) = scenes.WINDOW_ROOM_SIZE, scenes.WINDOW_ROOM_WINDOW
    front_y = -size[1] / 2.0

    sky = cases["window_sky_128"]
    assert sky["scene"] == "window_sky_room" and sky["layout"] == "generated"
    bench = scenes.BUILDERS[sky["scene"]]()
    # 2 objects at ~128^2 each: 128 sqrt(2) = 181, rounded to 8.
    assert [ob.name for ob in bench.objects] == ["Room", "Cabinet"]
    assert sky["res"] == 8 * round(128 * math.sqrt(len(bench.objects)) / 8)
    scene = bpy.context.scene
    assert scene.photon_gather.world_light  # the default: World light on
    lights = [ob for ob in scene.objects if ob.type == "LIGHT"]
    assert [ob.name for ob in lights] == [bench.extra["portal"]]
    assert scene_data.is_portal(lights[0].data)  # the one light is a portal: no emitter
    warnings = set()
    view_layer = bpy.context.view_layer
    view_layer.update()
    assert scene_data.read_lights(view_layer, warnings) == []
    world, why = scene_data.read_world(scene, warnings)
    assert why is None and world is not None and not warnings
    env = world.env
    # The World read as the add-on reads it: the HDRI pixels themselves (the sun disc
    # at 1000, the sky at most 1.0), not a uniform colour.
    assert env.radiance.max() == pytest.approx(1000.0, rel=1e-6)
    # The portal is the window: its rectangle (engine geometry) is the hole's, facing
    # into the room (+Y), so every sky photon enters through it.
    portal = world_light.Portal.from_light(scene_data.read_lights(view_layer, warnings,
                                                                  portals=True)[0])
    np.testing.assert_allclose(portal.centre, (0.0, front_y, sill + wh / 2.0), atol=1e-6)
    np.testing.assert_allclose(portal.normal, (0.0, 1.0, 0.0), atol=1e-6)
    assert portal.area == pytest.approx(ww * wh, rel=1e-6)
    # The brightest pixels' direction (towards the sun disc), traced back from the
    # window's centre into the room, lands on the floor: the sun-like region lights the
    # room through the window.
    dirs = env.pixel_directions()
    bright = env.radiance.max(axis=2) > 100.0
    to_sun = dirs[bright].mean(axis=0)
    to_sun /= np.linalg.norm(to_sun)
    assert to_sun[1] < 0 and to_sun[2] > 0  # in front of the window, above the horizon
    assert _ray_hits_floor(np.array([0.0, front_y, sill + wh / 2.0]), -to_sun,
                           size[0] / 2.0, size[1] / 2.0)
    # The cache key covers the World: another sky strength is another reference.
    uv_map = scenes.LIGHTMAP_UV
    scenes.lightmap_pack_layout(bench)  # (cheap; any layer does for the key)
    key = scenes.layout_hash(bench.objects, uv_map)
    bg = next(n for n in scene.world.node_tree.nodes if n.type == "BACKGROUND")
    bg.inputs["Strength"].default_value = 2.0
    assert scenes.layout_hash(bench.objects, uv_map) != key

    sun_case = cases["window_sun_128"]
    assert sun_case["scene"] == "window_room" and sun_case["res"] == sky["res"]
    bench = scenes.BUILDERS[sun_case["scene"]]()
    assert bpy.context.scene.world is None  # no World: the sun and the spot only
    view_layer = bpy.context.view_layer
    view_layer.update()
    kinds = sorted(l.kind for l in scene_data.read_lights(view_layer, warnings))
    assert kinds == ["SPOT", "SUN"]
    assert scene_data.read_lights(view_layer, warnings, portals=True) == []
    sun = bpy.data.objects["Sun"]
    travel = np.array(sun.matrix_world.to_3x3() @ Vector((0.0, 0.0, -1.0)))
    # The sun shines in through the window (through its centre) onto the floor.
    assert _ray_hits_floor(np.array([0.0, front_y, sill + wh / 2.0]), travel,
                           size[0] / 2.0, size[1] / 2.0)
    # The floor is the Room's texels at z = 0, and the texels under the cabinet (0.8 x
    # 0.5 m, Cycles has them black) are left out, to a texel row around its 2.6 m rim.
    metrics = _load("metrics")
    res = sun_case["res"]
    uv_map = scenes.lightmap_pack_layout(bench)
    texels = headline.Texels(bench.objects, uv_map, res)
    masks = headline.floor_masks(bench, texels, metrics.interior_texels(texels.labels >= 0))
    floor = masks["outside"] | masks["near"] | masks["under"]
    assert "Cabinet 0.400 m2" in masks["footprints"]
    texel = float(np.median(texels.texel_size[floor]))
    # the floor's texels cover its 4 x 3 m (less the rounding of charts to texels, 3 %)
    assert (texels.texel_size[floor] ** 2).sum() == pytest.approx(size[0] * size[1], rel=0.03)
    assert masks["under"].sum() * texel ** 2 == pytest.approx(0.4, abs=2.6 * texel)
    assert not (masks["others"] & floor).any()
    # The scenes before the daylight rooms have no World and no portal, so their cache
    # keys (and cached references) are what they were.
    scenes.cornell()
    assert scenes._daylight_key() == ""
