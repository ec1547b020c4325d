"""IES profiles (a light's IES Texture node, Cycles): the table read as Cycles reads it,
its photons and direct light by direction, against Cycles' own bakes of the same lights.

Before this (the node not followed): the Strength socket's own value with a warning,
i.e. an isotropic light at 1/70 to 1/30 of the profile's power here."""
import math

import bpy
import bmesh
import numpy as np
import pytest

from photon_gather.engine import ies, lights
from photon_gather.engine.errors import Warnings
from photon_gather.operators import scene_data
from devkit.cycles_bake import cycles_bake
from support.bake_helpers import closed_room, cycles_then_ours, make_light, room_agreement

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")

# Asymmetric (type C, half table mirrored to the full circle), 0 above the horizon:
# a wall-washer-like beam brighter towards h = 0 than towards h = 180 degrees.
PROFILE = """IESNA:LM-63-2002
[TEST] synthetic asymmetric profile
TILT=NONE
1 1000 1.0 7 5 1 2 0.0 0.0 0.0
1.0 1.0 100
0 15 30 45 60 75 90
0 45 90 135 180
1000 950 800 600 350 150 0
900 850 700 500 300 120 0
700 650 550 400 250 100 0
500 480 420 330 200 80 0
400 380 330 260 160 60 0
"""


def _with_profile(ob, text=PROFILE, strength=1.0, into="Strength"):
    """The light ``ob`` with an IES Texture node (internal text) into its Emission's
    ``into`` socket; returns the node."""
    data = ob.data
    data.use_nodes = True
    tree = data.node_tree
    node = tree.nodes.new("ShaderNodeTexIES")
    node.mode = "INTERNAL"
    block = bpy.data.texts.new("profile.ies")
    block.write(text)
    node.ies = block
    node.inputs["Strength"].default_value = strength
    tree.links.new(node.outputs["Fac"], tree.nodes["Emission"].inputs[into])
    return node


# ------------------------------------------------------------------ the table (numpy)

def test_a_quarter_table_reads_as_its_mirrored_full_table():
    """Type C tables of one quadrant (0-90), a half (0-180) and the full circle hold the
    same light when mirrored (Cycles' process_type_c): the values agree everywhere to
    float rounding."""
    rows = {0: "1000 800 300 0", 45: "900 700 250 0", 90: "600 500 200 0"}
    header = "IESNA:LM-63-2002\nTILT=NONE\n1 1000 2.0 4 {n} 1 2 0 0 0\n0.5 1.0 50\n0 30 60 90\n"

    def text(angles):
        values = [rows[a if a <= 90 else (180 - a if a <= 180 else a - 180 if a < 270 else 360 - a)]
                  for a in angles]
        return (header.format(n=len(angles)) + " ".join(map(str, angles)) + "\n"
                + "\n".join(values) + "\n")

    quarter = ies.parse(text([0, 45, 90]))
    half = ies.parse(text([0, 45, 90, 135, 180]))
    full = ies.parse(text([0, 45, 90, 135, 180, 225, 270, 315, 360]))
    rng = np.random.default_rng(3)
    w = rng.normal(size=(5000, 3))
    for p in (quarter, half):
        assert np.allclose(ies.evaluate(p, w), ies.evaluate(full, w), rtol=1e-9, atol=1e-9)
    # candela x multiplier 2 x ballast 0.5 x 4 pi / 177.83 straight down
    assert ies.evaluate(full, np.array([[0.0, 0.0, -1.0]]))[0] == pytest.approx(
        1000 * 2.0 * 0.5 * ies.CANDELA_TO_WATT, rel=1e-9)
    assert ies.evaluate(full, np.array([[0.0, 0.0, 1.0]]))[0] == 0.0  # above 90 degrees


@pytest.mark.parametrize("text, words", [
    ("no tilt line here\n1 2 3", "TILT"),
    (PROFILE.replace("1 1000 1.0 7 5 1 2", "1 1000 1.0 7 5 3 2"), "photometric type 3"),
    (PROFILE.rsplit("\n", 3)[0], "values where its header promises"),
    (PROFILE.replace("0 45 90 135 180", "10 45 90 135 180"), "start at 10 degrees"),
])
def test_a_profile_the_bake_cannot_read_says_why(text, words):
    with pytest.raises(ies.IESError) as info:
        ies.parse(text)
    assert words in str(info.value), str(info.value)


@pytest.mark.parametrize("kind", ["POINT", "SPOT"])
def test_the_photons_carry_the_profile_by_direction(kind):
    """The photons' flux through cones of directions equals the profile's integral over
    each cone (a 2,000 x 2,000 midpoint quadrature), and their total the light's
    emitted flux. 400k photons: each cone holds >= 10 % of the flux, whose Monte Carlo
    error is then below 0.5 % (weights within a factor ~16 of each other); bound 2 %."""
    profile = ies.parse(PROFILE)
    light = lights.Light("L", kind, (100.0, 100.0, 100.0), spot_size=1.6, spot_blend=0.4,
                         profile=profile)
    _, d, flux = lights.sample_photons(light, 400_000, np.random.default_rng(5))
    assert flux[:, 0].sum() == pytest.approx(lights.emitted_flux(light)[0], rel=0.005)
    k = 2000
    v = (np.arange(k) + 0.5) / k * math.pi
    h = (np.arange(k) + 0.5) / k * 2 * math.pi
    vv, hh = np.meshgrid(v, h, indexing="ij")
    local = ies._local_from_angles(vv.ravel(), hh.ravel())
    f = ies.evaluate(profile, local)
    if kind == "SPOT":
        f = f * lights.spot_attenuation(light, -local[:, 2])
    solid = np.sin(vv.ravel()) * (math.pi / k) * (2 * math.pi / k)
    total = 100.0 / (4 * math.pi) * (f * solid).sum()
    assert lights.emitted_flux(light)[0] == pytest.approx(total, rel=0.002)
    for axis, cos_max in [((0, 0, -1), 0.9), ((0.6, 0, -0.8), 0.9), ((0, 0.6, -0.8), 0.9),
                          ((-0.6, 0, -0.8), 0.95)]:
        a = np.array(axis) / np.linalg.norm(axis)
        inside = local @ a > cos_max
        expected = 100.0 / (4 * math.pi) * (f * solid)[inside].sum()
        got = flux[d @ a > cos_max, 0].sum()
        assert expected > 0.1 * total * (0.3 if kind == "POINT" else 1.0)
        assert got == pytest.approx(expected, rel=0.02), (kind, axis)


# ------------------------------------------------------------------ against Cycles

def _floor(size=8.0):
    """A size x size floor at z = 0 whose UV layer 'UV' maps x, y linearly onto [0, 1]."""
    bm = bmesh.new()
    uv = bm.loops.layers.uv.new("UV")
    bmesh.ops.create_grid(bm, x_segments=16, y_segments=16, size=size / 2)
    for face in bm.faces:
        for loop in face.loops:
            loop[uv].uv = ((loop.vert.co.x + size / 2) / size, (loop.vert.co.y + size / 2) / size)
    mesh = bpy.data.meshes.new("Floor")
    bm.to_mesh(mesh)
    ob = bpy.data.objects.new("Floor", mesh)
    bpy.context.scene.collection.objects.link(ob)
    mesh.materials.append(bpy.data.materials.new("Floor"))
    return ob


@pytest.mark.parametrize("rotation", [(0, 0, 0), (25, -15, 40)])
def test_the_profile_lights_a_floor_as_in_cycles(rotation):
    """A point light (radius 0) with the asymmetric profile, turned, 1 m over a floor:
    Cycles' DIRECT bake (E / pi per texel, 128^2 over 8 m) against P/(4 pi) f(w) cos /
    d^2 with f the profile as the bake reads it (light's frame, Cycles' angles, its cubic
    interpolation), on the texels that get over 5 % of the peak. Measured: median ratio
    0.9995, 5-95 % 0.988-1.009 (the spread is a texel-average against a centre value, 4
    samples). Bounds: median within 0.5 %, 90 % of the texels within 2.5 %. A wrong
    angle convention or frame moves the asymmetric beam by tens of percent."""
    floor = _floor()
    lamp = make_light("POINT", location=(0.3, -0.2, 1.0), power=100.0, radius=0.0,
                      rotation=tuple(math.radians(a) for a in rotation))
    _with_profile(lamp)
    bpy.context.view_layer.update()
    (light,) = scene_data.read_lights(bpy.context.view_layer, Warnings())
    w_ = 128
    rgb, covered = cycles_bake([floor], "UV", w_, w_, samples=4, pass_filter=("DIRECT",))
    measured = rgb[..., 0].astype(np.float64) * math.pi
    c = -4.0 + 8.0 * (np.arange(w_) + 0.5) / w_
    x, y = np.meshgrid(c, c)
    points = np.stack([x, y, np.zeros_like(x)], -1).reshape(-1, 3)
    d = points - np.array(lamp.location)
    dist = np.linalg.norm(d, axis=1)
    w = d / dist[:, None]
    expected = (light.color_power[0] / (4 * math.pi) * lights.profile_factor(light, w)
                * np.maximum(-w[:, 2], 0.0) / dist ** 2).reshape(w_, w_)
    lit = covered & (expected > 0.05 * expected.max())
    ratio = measured[lit] / expected[lit]
    print(f"rotation {rotation}: {int(lit.sum())} texels, median {np.median(ratio):.4f}, "
          f"5-95 % {np.percentile(ratio, 5):.4f}-{np.percentile(ratio, 95):.4f}")
    assert lit.sum() > 1000
    assert np.median(ratio) == pytest.approx(1.0, abs=0.005)
    assert np.mean(np.abs(ratio - 1) < 0.025) > 0.9


IES_ROOM_CASES = {
    # (kind, radius, lighting, rotation in degrees): the lamp 0.5 m under the ceiling
    "point_indirect": ("POINT", 0.0, "INDIRECT", (25, -15, 40)),
    "point_full": ("POINT", 0.0, "FULL", (25, -15, 40)),
    "spot_soft_full": ("SPOT", 0.1, "FULL", (20, 0, 70)),
    "area_full": ("AREA", 0.0, "FULL", (15, 10, 0)),
}


@pytest.mark.parametrize("case", sorted(IES_ROOM_CASES))
def test_a_light_with_a_profile_lights_the_room_as_cycles(case):
    """The closed room (albedo 0.5, the block inside) lit by a light with the
    asymmetric profile, against Cycles per texel: point (radius 0), a Soft Falloff spot
    (r = 0.1, 1.6 rad, blend 0.3) and a 0.4 m area light, turned. Before (the profile
    not followed: the Strength socket's 1, with a warning; this test on the previous
    code), energy / RMSE: point INDIRECT 0.098 / 93 %, point FULL 0.102 / 109 %, spot
    0.025 / 155 %, area 0.036 / 126 %. After: 0.996 / 8.5 %, 0.998 / 5.2 %, 1.000 / 6.5 %,
    0.998 / 5.3 %. Bounds
    as for the lamps with a radius (test_bake.py): energy within 2.5 % (both totals'
    Monte Carlo error below 1 %), RMSE below 15 % (Cycles' own noise at 128 samples is
    most of it)."""
    kind, radius, lighting, rotation = IES_ROOM_CASES[case]
    objects = closed_room()
    extra = {"spot_size": 1.6, "spot_blend": 0.3} if kind == "SPOT" else {}
    if kind == "AREA":
        extra = {"size": 0.4}
    lamp = make_light(kind, location=(-0.3, -0.2, 1.5), power=20.0, radius=radius,
                      rotation=tuple(math.radians(a) for a in rotation), **extra)
    if kind != "AREA":
        lamp.data.use_soft_falloff = True
    _with_profile(lamp)
    refs, job = cycles_then_ours(objects, 48, lighting)
    assert not [w for w in job.report.warnings if "IES" in w], job.report.warnings
    ref, covered = refs["Room"]
    ratio, rel_rmse, n = room_agreement(objects[0], ref, covered)
    print(f"{case}: energy ratio {ratio:.4f}, RMSE {rel_rmse:.3f} ({n} texels)")
    assert ratio == pytest.approx(1.0, abs=0.025), case
    assert rel_rmse < 0.15, case


def _cycles_level(objects):
    ref, covered = cycles_bake(objects, "UV", 32, 32, samples=4, pass_filter=("DIRECT",))
    return float(ref[covered][:, 0].astype(np.float64).mean())


@pytest.mark.parametrize("case", ["missing file", "garbled text", "no text"])
def test_a_profile_that_cannot_be_read_lights_as_cycles_does(case):
    """Cycles lights a point light whose profile it cannot read uniformly at 100 times
    the node's Strength (measured here: a missing file, a garbled text, no text chosen,
    each 100.00 of the light without nodes). The bake does the same and says why.
    Bound: Cycles' ratio within 0.5 % of ours (the same 4-sample paths, scaled)."""
    floor = _floor()
    lamp = make_light("POINT", location=(0.3, -0.2, 1.0), power=100.0, radius=0.0)
    plain = _cycles_level([floor])
    node = _with_profile(lamp, strength=0.5)
    if case == "missing file":
        node.mode, node.filepath = "EXTERNAL", "//no/such/profile.ies"
    elif case == "garbled text":
        node.ies.clear()
        node.ies.write("not a profile")
    else:
        node.ies = None
    warnings = Warnings()
    (light,) = scene_data.read_lights(bpy.context.view_layer, warnings)
    assert light.profile is None
    ours = light.color_power[0] / 100.0
    theirs = _cycles_level([floor]) / plain
    print(f"{case}: ours {ours:.4f}, Cycles {theirs:.4f}; {list(warnings)}")
    assert ours == pytest.approx(50.0, rel=1e-9)
    assert theirs == pytest.approx(ours, rel=0.005)
    assert any("IES Texture node" in w and "uniformly at 100" in w for w in warnings), list(warnings)


def test_a_profile_through_a_non_linear_node_is_baked_at_its_mean_with_a_warning():
    """Only products of the profile are followed (the tree folded at Fac 1 and 2 must
    scale by 2); through a Power node the light is baked uniform at the profile's mean
    over the sphere, and the warning says so."""
    _floor()
    lamp = make_light("POINT", location=(0.3, -0.2, 1.0), power=100.0, radius=0.0)
    node = _with_profile(lamp)
    tree = lamp.data.node_tree
    power = tree.nodes.new("ShaderNodeMath")
    power.operation = "POWER"
    power.inputs[1].default_value = 2.0
    tree.links.new(node.outputs["Fac"], power.inputs[0])
    tree.links.new(power.outputs[0], tree.nodes["Emission"].inputs["Strength"])
    bpy.context.view_layer.update()
    warnings = Warnings()
    (light,) = scene_data.read_lights(bpy.context.view_layer, warnings)
    mean = ies.direction_table(ies.parse(PROFILE)).mean
    assert light.profile is None
    assert light.color_power[0] == pytest.approx(100.0 * mean ** 2, rel=1e-9)
    assert any("do not scale it" in w for w in warnings), list(warnings)
