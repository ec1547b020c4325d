"""A room built as users build theirs (session 15), every material kind of this session
in one scene, against Cycles: plaster walls (Principled, Diffuse Roughness 0.6, Specular
IOR Level 0.5, a Bump on Wave bands), a sofa block whose fabric is a Sheen Principled
inside a node group fed from outside, a coated varnished table top, a Glass BSDF pane, a
Metallic BSDF lamp body, and two lamps that are one lamp asset (an excluded collection
holding an area light) instanced by Empties."""
import bmesh
import bpy
import pytest

from devkit import scenes
from support import bake_helpers as bh

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def _box(name, material, size, centre):
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bmesh.ops.scale(bm, vec=size, verts=bm.verts)
    bmesh.ops.translate(bm, vec=centre, verts=bm.verts)
    return scenes._object_from_bmesh(name, bm, material)


def _user_room():
    room, block = bh.closed_room(albedo=0.6)
    tree = room.data.materials[0].node_tree
    walls = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    for name, value in (("Base Color", (0.75, 0.7, 0.62, 1.0)), ("Diffuse Roughness", 0.6),
                        ("Specular IOR Level", 0.5), ("Roughness", 0.8)):
        walls.inputs[name].default_value = value
    wave, bump = tree.nodes.new("ShaderNodeTexWave"), tree.nodes.new("ShaderNodeBump")
    wave.inputs["Scale"].default_value = 3.0
    bump.inputs["Distance"].default_value = 0.2
    bump.inputs["Strength"].default_value = 0.3
    tree.links.new(wave.outputs["Fac"], bump.inputs["Height"])
    tree.links.new(bump.outputs["Normal"], walls.inputs["Normal"])
    # The sofa: a fabric group (Tone -> a Sheen Principled's Base Color).
    fabric = bpy.data.node_groups.new("Fabric", "ShaderNodeTree")
    gi, go = fabric.nodes.new("NodeGroupInput"), fabric.nodes.new("NodeGroupOutput")
    fabric.interface.new_socket("Tone", in_out="INPUT", socket_type="NodeSocketColor")
    fabric.interface.new_socket("Shader", in_out="OUTPUT", socket_type="NodeSocketShader")
    cloth = fabric.nodes.new("ShaderNodeBsdfPrincipled")
    cloth.inputs["Sheen Weight"].default_value = 1.0
    cloth.inputs["Sheen Roughness"].default_value = 0.4
    cloth.inputs["Roughness"].default_value = 0.9
    fabric.links.new(gi.outputs["Tone"], cloth.inputs["Base Color"])
    fabric.links.new(cloth.outputs[0], go.inputs["Shader"])
    sofa, out = bh.empty_material("Sofa")
    group = sofa.node_tree.nodes.new("ShaderNodeGroup")
    group.node_tree = fabric
    group.inputs["Tone"].default_value = (0.2, 0.25, 0.45, 1.0)
    sofa.node_tree.links.new(group.outputs[0], out.inputs["Surface"])
    block.data.materials[0] = sofa
    varnish = scenes.make_material("Varnish", (0.45, 0.3, 0.18))
    top = next(n for n in varnish.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    for name, value in (("Coat Weight", 1.0), ("Specular IOR Level", 0.5), ("Roughness", 0.4)):
        top.inputs[name].default_value = value
    table = _box("Table", varnish, (1.2, 0.6, 0.04), (-0.3, -0.5, 0.6))
    glass, _ = bh.shader_material("Pane", "ShaderNodeBsdfGlass")
    pane = _box("Pane", glass, (0.02, 0.8, 0.8), (-0.5, 0.3, 0.8))
    brass, metal = bh.shader_material("Brass", "ShaderNodeBsdfMetallic")
    metal.inputs["Base Color"].default_value = (0.9, 0.7, 0.4, 1.0)
    body = _box("LampBody", brass, (0.15, 0.15, 0.15), (0.6, -0.6, 1.5))
    lamp = bh.make_light("AREA", location=(0.0, 0.0, 0.0), power=120.0, size=0.4)
    bh.instanced_lamps(lamp, [(-0.4, -0.3, 1.9), (0.5, 0.4, 1.9)])
    return room, [room, block, table, body, pane]


@pytest.mark.parametrize("lighting", ["FULL", "INDIRECT"])
def test_a_room_built_as_users_build_theirs_matches_cycles(lighting):
    """The room's walls (the floor under the sofa left out, the texels Cycles leaves
    dark) against Cycles' 512-sample, 64-bounce bake of the same 64^2 layout; ours at
    1M photons, the defaults otherwise. Before session 15 the bake refused the scene
    ("no light to bake": it did not see the instanced lamps); with the lamps placed
    directly it read energy 1.267 / 1.384 (FULL / INDIRECT), RMSE 26.8 % / 39.6 %. Now
    (2026-12-17): 0.990 / 0.989, RMSE 6.6 % / 9.2 %. Tolerance: issue 9's 2 % plus the
    noise of 210 compared texels (~0.5 %); RMSE below 1.5x the measured (one seed)."""
    room, objects = _user_room()
    ratio, rmse, n, job = bh.room_against_cycles(room, objects, 64, lighting, 512)
    print(f"user room {lighting}: energy {ratio:.4f}, RMSE {rmse:.3f} over {n} texels")
    assert n > 150, n
    assert ratio == pytest.approx(1.0, abs=0.025)
    assert rmse < {"FULL": 0.10, "INDIRECT": 0.14}[lighting]
    text = " | ".join(sorted(job.warnings))
    assert "Sofa" not in text and "Varnish" not in text and "'Room'" not in text, text


@pytest.mark.parametrize("layout", ["LIGHTMAP_PACK", "SMART"])
def test_the_user_room_on_the_layouts_users_make(layout):
    """The same room through a layout made in Blender over all five objects at once
    (Lightmap Pack, Share Texture Space: one island per face, islands touching; Smart
    UV Project: islands packed 2 texels apart), 128^2, FULL lighting, 1M photons,
    against Cycles' 256-sample, 64-bounce bake of that layout. Measured (2026-12-17,
    session 16): energy 0.9895 / 0.9888, RMSE 7.7 % / 7.8 % over 9.7k / 8.3k texels (the
    generated layout at 64^2 above: 0.990, 6.6 %): the session-15 materials hold on the
    layouts users bring. Tolerance as above: issue 9's 2 % plus the compared texels'
    noise; RMSE below 1.5x the measured (one seed; Cycles' 256 samples are most of it)."""
    room, objects = _user_room()
    ratio, rmse, n, job = bh.room_against_cycles(room, objects, 128, "FULL", 256,
                                                 layout=layout)
    print(f"user room, {layout}: energy {ratio:.4f}, RMSE {rmse:.3f} over {n} texels")
    assert n > 4000, n
    assert ratio == pytest.approx(1.0, abs=0.025)
    assert rmse < 0.12, rmse
