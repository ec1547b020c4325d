"""A light's node tree (Cycles): the Emission node's Strength and Color multiply the
light's power, a Blackbody node colours it, nothing linked to the Light Output emits
nothing. The reference is Cycles' DIRECT bake of the same room with and without the
nodes: at one seed its ratio is the factor Cycles applies, exactly (the same paths,
scaled), so the bake's read of the light (scene_data.read_lights, what BakeJob reads)
is checked against it within 0.5 % (Blackbody: the locus fit of shaders.blackbody,
0.3 % from Cycles' own table)."""
import bpy
import numpy as np
import pytest

from photon_gather.engine.errors import Warnings
from photon_gather.operators import scene_data
from devkit.cycles_bake import cycles_bake
from support.bake_helpers import bake_error, closed_room, configure, make_light, select_only

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def _blackbody(tree, kelvin):
    node = tree.nodes.new("ShaderNodeBlackbody")
    node.inputs["Temperature"].default_value = kelvin
    return node.outputs[0]


def _rgb(tree, colour):
    node = tree.nodes.new("ShaderNodeRGB")
    node.outputs[0].default_value = colour
    return node.outputs[0]


def _value(tree, v):
    node = tree.nodes.new("ShaderNodeValue")
    node.outputs[0].default_value = v
    return node.outputs[0]


def _times(tree, socket, factor):
    node = tree.nodes.new("ShaderNodeMath")
    node.operation = "MULTIPLY"
    tree.links.new(socket, node.inputs[0])
    node.inputs[1].default_value = factor
    return node.outputs[0]


def _falloff(tree, strength):
    node = tree.nodes.new("ShaderNodeLightFalloff")
    node.inputs["Strength"].default_value = strength
    return node.outputs["Quadratic"]


CASES = {
    "strength 3": lambda t, em: setattr(em.inputs["Strength"], "default_value", 3.0),
    "colour": lambda t, em: setattr(em.inputs["Color"], "default_value", (1.0, 0.5, 0.25, 1.0)),
    "rgb node": lambda t, em: t.links.new(_rgb(t, (0.2, 0.9, 0.6, 1.0)), em.inputs["Color"]),
    "value node strength": lambda t, em: t.links.new(_value(t, 0.4), em.inputs["Strength"]),
    "blackbody 3000 K": lambda t, em: t.links.new(_blackbody(t, 3000.0), em.inputs["Color"]),
    "blackbody 9000 K": lambda t, em: t.links.new(_blackbody(t, 9000.0), em.inputs["Color"]),
    "math strength": lambda t, em: t.links.new(_times(t, _value(t, 2.0), 1.5), em.inputs["Strength"]),
    "light falloff quadratic": lambda t, em: t.links.new(_falloff(t, 2.5), em.inputs["Strength"]),
    "output unlinked": lambda t, em: t.links.remove(
        t.nodes["Light Output"].inputs["Surface"].links[0]),
}


def test_light_nodes_scale_the_power_as_cycles_does():
    objects = closed_room()
    light = make_light("POINT", location=(0.0, 0.0, 1.5), power=100.0)
    configure(resolution=32, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}

    def cycles_level():
        ref, covered = cycles_bake(objects, "PhotonLightmap", 32, 32, samples=16,
                                   pass_filter=("DIRECT",))
        return ref[covered].mean(axis=0).astype(np.float64)

    def our_power(warnings):
        (read,) = scene_data.read_lights(bpy.context.view_layer, warnings)
        return np.array(read.color_power)

    base, base_power = cycles_level(), our_power(Warnings())
    light.data.use_nodes = True
    tree = light.data.node_tree
    defaults = {n.name for n in tree.nodes}
    failures = []
    for name, edit in CASES.items():
        for node in [n for n in tree.nodes if n.name not in defaults]:
            tree.nodes.remove(node)
        emission, output = tree.nodes["Emission"], tree.nodes["Light Output"]
        emission.inputs["Strength"].default_value = 1.0
        emission.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
        if not output.inputs["Surface"].is_linked:
            tree.links.new(emission.outputs[0], output.inputs["Surface"])
        edit(tree, emission)
        warnings = Warnings()
        ours, theirs = our_power(warnings) / base_power, cycles_level() / base
        print(f"{name}: ours {ours.round(4)}, Cycles {theirs.round(4)}")
        if not np.allclose(ours, theirs, rtol=0.005, atol=1e-6):
            failures.append((name, ours.round(4), theirs.round(4)))
        if name == "output unlinked":
            assert any("nothing linked" in w for w in warnings), list(warnings)
        else:
            assert not list(warnings), (name, list(warnings))
    assert not failures, failures


def test_a_light_whose_nodes_emit_nothing_is_named_in_the_error():
    objects = closed_room()
    light = make_light("POINT", location=(0.0, 0.0, 1.5), power=100.0)
    light.data.use_nodes = True
    tree = light.data.node_tree
    tree.links.remove(tree.nodes["Light Output"].inputs["Surface"].links[0])
    configure(photons=20_000, resolution=32)
    select_only(objects)
    message = bake_error()
    assert "no light to bake" in message and light.name in message, message


def test_an_emission_inside_a_mix_shader_emits_its_weighted_light():
    """A lamp quad whose surface is Mix(0.4, Diffuse, Emission of strength 10) emits as
    an Emission of strength 4 (Cycles weights the closures by the factor): our
    emitter's radiance against the plain Emission's (to the float32 factor), and Cycles' DIRECT bake of
    the room lit by each within 2 % (two different materials: 64 samples each, the
    room's mean over ~1,500 texels, noise well below 1 %)."""
    from photon_gather.operators import pipeline
    from support.bake_helpers import emission_material, make_emitter, settings

    objects = closed_room()
    lamp = make_emitter(10.0)
    mixed = lamp.material_slots[0].material
    tree = mixed.node_tree
    out = next(n for n in tree.nodes if n.type == "OUTPUT_MATERIAL")
    emission = next(n for n in tree.nodes if n.type == "EMISSION")
    mix = tree.nodes.new("ShaderNodeMixShader")
    mix.inputs["Fac"].default_value = 0.4
    diffuse = tree.nodes.new("ShaderNodeBsdfDiffuse")
    tree.links.new(diffuse.outputs[0], mix.inputs[1])
    tree.links.new(emission.outputs[0], mix.inputs[2])
    tree.links.new(mix.outputs[0], out.inputs["Surface"])
    plain, _ = emission_material("Plain", 4.0)
    configure(resolution=32, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}

    def ours_and_cycles():
        job = pipeline.BakeJob(bpy.context, settings(photons=10_000), objects=objects)
        job._read_scene()
        (emitter,) = job.engine.emitters
        ref, covered = cycles_bake(objects, "PhotonLightmap", 32, 32, samples=64,
                                   pass_filter=("DIRECT",))
        return (np.asarray(emitter.radiance, np.float64).mean(axis=0),
                ref[covered].mean(axis=0).astype(np.float64), list(job.warnings))

    mixed_ours, mixed_cycles, warnings = ours_and_cycles()
    assert not [w for w in warnings if mixed.name in w], warnings
    lamp.material_slots[0].material = plain
    plain_ours, plain_cycles, _ = ours_and_cycles()
    print(f"ours {mixed_ours / plain_ours}, Cycles {mixed_cycles / plain_cycles}")
    np.testing.assert_allclose(mixed_ours, plain_ours, rtol=1e-7)  # the factor is a float32
    np.testing.assert_allclose(mixed_cycles / plain_cycles, 1.0, atol=0.02)


def test_a_light_invisible_to_diffuse_rays_lights_nothing_as_in_cycles():
    """Cycles' DIRECT and INDIRECT bakes of the room are 0 with its light invisible to
    diffuse rays (measured: exactly 0): the bake reads the light with no power, says so,
    and a scene lit by nothing else is the 'no light' error naming it. A light with its
    Shadow off is read as one (Light.shadow False, without a warning: the bake lights
    through everything for it, tests/test_bake.py)."""
    objects = closed_room()
    light = make_light("POINT", location=(0.0, 0.0, 1.5), power=100.0)
    configure(resolution=32, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    light.visible_diffuse = False
    for passes in (("DIRECT",), ("INDIRECT",)):
        ref, covered = cycles_bake(objects, "PhotonLightmap", 32, 32, samples=4,
                                   pass_filter=passes)
        assert ref[covered].max() == 0.0, passes
    warnings = Warnings()
    (read,) = scene_data.read_lights(bpy.context.view_layer, warnings)
    assert max(read.color_power) == 0.0
    assert any("invisible to diffuse rays" in w for w in warnings), list(warnings)
    configure(photons=20_000)
    message = bake_error()
    assert "no light to bake" in message and light.name in message, message
    light.visible_diffuse = True
    light.data.use_shadow = False
    warnings = Warnings()
    (read,) = scene_data.read_lights(bpy.context.view_layer, warnings)
    assert read.shadow is False and not list(warnings), list(warnings)


def test_a_mix_shaders_emission_weighted_by_nodes_is_evaluated_by_cycles():
    """The lamp's Mix factor from a Noise texture: the constant walk cannot weigh it, so
    Cycles' EMIT bake of the material gives each triangle its light; the panel's mean
    radiance against Cycles' EMIT bake through the panel's UVs within 2 % (the factor
    varies inside each of its 2 triangles: ours is 64 points of each, the reference
    all 2,601 texels; measured 0.01 %). The constant walk alone would read the factor's
    socket value, 0.5: radiance 5.0, 10 % too much here."""
    from photon_gather.operators import pipeline
    from devkit.cycles_bake import _bake
    from support.bake_helpers import make_emitter, settings

    objects = closed_room()
    lamp = make_emitter(10.0)
    tree = lamp.material_slots[0].material.node_tree
    out = next(n for n in tree.nodes if n.type == "OUTPUT_MATERIAL")
    emission = next(n for n in tree.nodes if n.type == "EMISSION")
    mix = tree.nodes.new("ShaderNodeMixShader")
    noise = tree.nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = 3.0
    tree.links.new(noise.outputs["Fac"], mix.inputs["Fac"])
    tree.links.new(tree.nodes.new("ShaderNodeBsdfDiffuse").outputs[0], mix.inputs[1])
    tree.links.new(emission.outputs[0], mix.inputs[2])
    tree.links.new(mix.outputs[0], out.inputs["Surface"])
    uv = lamp.data.uv_layers.get("UVMap") or lamp.data.uv_layers.new(name="UVMap")
    for loop in lamp.data.loops:
        co = lamp.data.vertices[loop.vertex_index].co
        uv.data[loop.index].uv = ((co.x + 0.5) * 2.0, (co.y + 0.4) * 2.0)  # [0, 1]^2 here
    select_only(objects)
    job = pipeline.BakeJob(bpy.context, settings(photons=10_000), objects=objects)
    job._read_scene()
    assert not [w for w in job.warnings if "Glow" in w], list(job.warnings)
    (emitter,) = job.engine.emitters
    corners = np.asarray(emitter.triangles, np.float64)
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0],
                                         corners[:, 2] - corners[:, 0]), axis=1)
    ours = (np.asarray(emitter.radiance, np.float64) * area[:, None]).sum(axis=0) / area.sum()
    rgb, _ = _bake([lamp], "UVMap", 64, 64, 4, "EMIT", set(), 12, 0, 12)
    theirs = rgb[:51, :51].mean(axis=(0, 1))  # the texels under the panel's UVs, [0, 0.8]²
    print(f"mixed emission by nodes: ours {ours.round(3)}, Cycles {theirs.round(3)}")
    assert theirs.max() > 0.5
    np.testing.assert_allclose(ours, theirs, rtol=0.02)
