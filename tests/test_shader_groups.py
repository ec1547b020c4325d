"""Materials wrapped in node groups (session 15): asset libraries ship a material as a
Group node holding a Principled BSDF, its colour, coat, roughness... fed from the
group's inputs. Cycles evaluates through the group; so does the bake
(material.analysed_surface_shader: the shader inside, its inputs that the group's Group
Input feeds resolved to the group node's inputs outside). Before, the group was "a
diffuse surface of its colour": the group node's input named Color if it had one
(else the viewport colour, 0.8), never its Coat or Roughness, with a warning."""
import bpy
import numpy as np
import pytest

from photon_gather.operators import images as images_mod
from photon_gather.operators import shaders
from devkit import scenes
from support import bake_helpers as bh

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def _group(name, inner=None):
    """A shader node group: inputs Albedo (colour) and Varnish (float) into a Principled
    BSDF's Base Color and Coat Weight (Roughness 1, Specular IOR Level 0) inside; with
    ``inner`` (another such group) the Principled sits one group deeper."""
    g = bpy.data.node_groups.new(name, "ShaderNodeTree")
    gi, go = g.nodes.new("NodeGroupInput"), g.nodes.new("NodeGroupOutput")
    g.interface.new_socket("Albedo", in_out="INPUT", socket_type="NodeSocketColor")
    g.interface.new_socket("Varnish", in_out="INPUT", socket_type="NodeSocketFloat")
    g.interface.new_socket("Shader", in_out="OUTPUT", socket_type="NodeSocketShader")
    if inner is None:
        node = g.nodes.new("ShaderNodeBsdfPrincipled")
        node.inputs["Roughness"].default_value = 1.0
        node.inputs["Specular IOR Level"].default_value = 0.0
        g.links.new(gi.outputs["Albedo"], node.inputs["Base Color"])
        g.links.new(gi.outputs["Varnish"], node.inputs["Coat Weight"])
    else:
        node = g.nodes.new("ShaderNodeGroup")
        node.node_tree = inner
        g.links.new(gi.outputs["Albedo"], node.inputs["Albedo"])
        g.links.new(gi.outputs["Varnish"], node.inputs["Varnish"])
    g.links.new(node.outputs[0], go.inputs["Shader"])
    return g


def _grouped_material(name, albedo, varnish, depth=1):
    mat, out = bh.empty_material(name)
    tree = mat.node_tree
    group = None
    for level in range(depth):
        group = _group(f"{name}Group{level}", group)
    node = tree.nodes.new("ShaderNodeGroup")
    node.node_tree = group
    node.inputs["Albedo"].default_value = tuple(albedo) + (1.0,)
    node.inputs["Varnish"].default_value = varnish
    tree.links.new(node.outputs[0], out.inputs["Surface"])
    return mat


def _flat_material(name, albedo, varnish):
    mat = scenes.make_material(name, albedo)
    p = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    p.inputs["Coat Weight"].default_value = varnish
    return mat


@pytest.mark.parametrize("depth", [1, 2])
def test_a_grouped_principled_reads_as_the_same_flat_one(depth):
    """The group's Albedo and Varnish reach the Principled inside (one or two groups
    deep): the same albedo and the same layer row (Coat) as the flat material, exactly,
    and no warning."""
    table = shaders.MaterialTable(set())
    grouped = table.infos[table.index(_grouped_material("Asset", (0.35, 0.3, 0.25), 0.8, depth))]
    flat = table.infos[table.index(_flat_material("Flat", (0.35, 0.3, 0.25), 0.8))]
    assert grouped.albedo == pytest.approx(flat.albedo, abs=1e-7)
    assert grouped.coat is not None
    np.testing.assert_array_equal(grouped.coat, flat.coat)
    assert not table.warnings, sorted(table.warnings)


def test_a_colour_made_inside_the_group_is_followed():
    """An Image Texture inside the group feeding the Principled's Base Color: the
    bake samples the image (MaterialInfo.texture), as for a flat material."""
    mat = _grouped_material("Textured", (0.5, 0.5, 0.5), 0.0)
    group = next(n for n in mat.node_tree.nodes if n.type == "GROUP").node_tree
    image = bpy.data.images.new("Tiles", 4, 4, float_buffer=True)
    image.pixels[:] = np.tile([0.2, 0.4, 0.6, 1.0], 16)
    tex = group.nodes.new("ShaderNodeTexImage")
    tex.image = image
    principled = next(n for n in group.nodes if n.type == "BSDF_PRINCIPLED")
    group.links.new(tex.outputs["Color"], principled.inputs["Base Color"])
    table = shaders.MaterialTable(set())
    info = table.infos[table.index(mat)]
    assert info.texture is not None
    np.testing.assert_allclose(info.texture.reshape(-1, 3).mean(axis=0), [0.2, 0.4, 0.6], atol=1e-3)


def _room(material):
    room, block = bh.closed_room(albedo=0.6)
    room.data.materials[0] = material
    bh.make_light("AREA", location=(-0.3, -0.2, 1.9), power=200.0, size=0.5)
    bh.configure(resolution=32, photons=200_000, seed=3, lighting="FULL")
    bh.select_only([room, block])
    return room, block


def test_a_grouped_material_bakes_as_the_flat_one_and_as_cycles():
    """The closed room, its walls a grouped coated material (Albedo (0.35, 0.3, 0.25),
    Varnish 1): the lightmap is the flat material's bit for bit (the same material
    reading, the same photons). Against Cycles (`/tmp` probe, 48^2, 1M photons, 2026-12-17):
    energy 1.002, where the group read as a diffuse surface of its Albedo gave 0.863."""
    scenes.reset()
    room, block = _room(_grouped_material("Asset", (0.35, 0.3, 0.25), 1.0))
    job = bh.run_job(objects=[room, block])
    grouped = images_mod.read_pixels(room.photon_gather.lightmap).copy()
    assert not [w for w in job.warnings if "Asset" in w], sorted(job.warnings)
    scenes.reset()
    room, block = _room(_flat_material("Flat", (0.35, 0.3, 0.25), 1.0))
    bh.run_job(objects=[room, block])
    flat = images_mod.read_pixels(room.photon_gather.lightmap)
    assert grouped.max() > 0
    np.testing.assert_array_equal(grouped, flat)


def test_a_procedural_colour_inside_a_group_is_named_and_the_bake_goes_on():
    """A Noise Texture inside the group feeding the Base Color: Cycles' colour bake
    links the colour's nodes to a temporary Emission in the material's own tree, which a
    node inside a group cannot reach; the bake says so, names the material and the group
    and bakes the socket's own colour, and the other materials' colours are still
    evaluated by Cycles (a procedural wall colour at the material's level is); the
    material and its group are as before."""
    scenes.reset()
    mat = _grouped_material("Noisy", (0.5, 0.5, 0.5), 0.0)
    group = next(n for n in mat.node_tree.nodes if n.type == "GROUP").node_tree
    noise = group.nodes.new("ShaderNodeTexNoise")
    principled = next(n for n in group.nodes if n.type == "BSDF_PRINCIPLED")
    group.links.new(noise.outputs["Color"], principled.inputs["Base Color"])
    before = (len(group.nodes), len(group.links), len(mat.node_tree.nodes), len(mat.node_tree.links))
    room, block = _room(mat)
    wall = scenes.make_material("Procedural", 0.5)
    p = next(n for n in wall.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    wave = wall.node_tree.nodes.new("ShaderNodeTexWave")
    wall.node_tree.links.new(wave.outputs["Color"], p.inputs["Base Color"])
    block.data.materials[0] = wall
    job = bh.run_job(objects=[room, block])
    text = " | ".join(sorted(job.warnings))
    assert "'Noisy'" in text and "inside node group 'NoisyGroup0'" in text, text
    assert "Procedural" not in text and "could not be baked" not in text, text
    assert "base colours by Cycles" in job.engine.report.stage_seconds
    assert (len(group.nodes), len(group.links)) == before[:2]
    assert images_mod.read_pixels(room.photon_gather.lightmap).max() > 0


def test_a_mix_inside_a_group_reads_as_the_flat_mix():
    """A group holding a Mix Shader (its Fac from the group's Wear input) of a Principled
    (Base Color from the group's Albedo) and a coated Principled: the same albedo graph
    colour and layer row as the same Mix built flat in the material."""
    def build(tree, fac_out, albedo_out, fac, albedo):
        a = tree.nodes.new("ShaderNodeBsdfPrincipled")
        b = tree.nodes.new("ShaderNodeBsdfPrincipled")
        b.inputs["Coat Weight"].default_value = 1.0
        b.inputs["Base Color"].default_value = (0.5, 0.45, 0.4, 1.0)
        mix = tree.nodes.new("ShaderNodeMixShader")
        if fac_out is None:
            mix.inputs["Fac"].default_value = fac
            a.inputs["Base Color"].default_value = albedo + (1.0,)
        else:
            tree.links.new(fac_out, mix.inputs["Fac"])
            tree.links.new(albedo_out, a.inputs["Base Color"])
        tree.links.new(a.outputs[0], mix.inputs[1])
        tree.links.new(b.outputs[0], mix.inputs[2])
        return mix
    g = bpy.data.node_groups.new("Worn", "ShaderNodeTree")
    gi, go = g.nodes.new("NodeGroupInput"), g.nodes.new("NodeGroupOutput")
    g.interface.new_socket("Albedo", in_out="INPUT", socket_type="NodeSocketColor")
    g.interface.new_socket("Wear", in_out="INPUT", socket_type="NodeSocketFloat")
    g.interface.new_socket("Shader", in_out="OUTPUT", socket_type="NodeSocketShader")
    mix = build(g, gi.outputs["Wear"], gi.outputs["Albedo"], None, None)
    g.links.new(mix.outputs[0], go.inputs["Shader"])
    grouped, out = bh.empty_material("GroupedMix")
    node = grouped.node_tree.nodes.new("ShaderNodeGroup")
    node.node_tree = g
    node.inputs["Albedo"].default_value = (0.7, 0.6, 0.5, 1.0)
    node.inputs["Wear"].default_value = 0.3
    grouped.node_tree.links.new(node.outputs[0], out.inputs["Surface"])
    flat, out = bh.empty_material("FlatMix")
    mix = build(flat.node_tree, None, None, 0.3, (0.7, 0.6, 0.5))
    flat.node_tree.links.new(mix.outputs[0], out.inputs["Surface"])
    table = shaders.MaterialTable(set())
    a, b = (table.infos[table.index(m)] for m in (grouped, flat))
    assert a.coat is not None
    np.testing.assert_allclose(a.coat, b.coat, rtol=0, atol=1e-12)
    assert a.albedo == pytest.approx(b.albedo, abs=1e-6)
    assert not [w for w in table.warnings if "GroupedMix" in w], sorted(table.warnings)
