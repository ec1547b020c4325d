"""Alpha cutouts (engine/cutout.py): rays pass straight through a surface where it is
transparent, as Cycles' light passes through alpha (a Principled Alpha, an image's
alpha channel, a Transparent BSDF mixed in).

The ray queries against the exact geometry of two parallel quads (both tracers), then
the whole bake of a room whose floor lies in the shadow of a cut-out card, against
Cycles' bake of the same layout."""
import math

import bmesh
import bpy
import numpy as np
import pytest

from photon_gather.engine import raycast
from photon_gather.engine.cutout import Cutout
from devkit import scenes
from support.bake_helpers import closed_room, configure, make_light, room_agreement
from support.daylight import unwrap_then_cycles
from support.trace_scenes import make_scene

TRACERS = ["BVHTREE"] + (["EMBREE"] if raycast.embree_available() else [])


def _two_quads():
    """Quads at z = 1 (triangles 0, 1) and z = 2 (2, 3), 2 x 2 m, UVs [0, 1]^2."""
    verts = np.array([[-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1],
                      [-1, -1, 2], [1, -1, 2], [1, 1, 2], [-1, 1, 2]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    scene = make_scene(verts, faces, 0.5)
    uv = (verts[faces][..., :2] + 1.0) / 2.0
    return scene, uv.astype(np.float32)


def _rays(n, seed=0):
    rng = np.random.default_rng(seed)
    origins = np.column_stack([rng.uniform(-0.9, 0.9, (n, 2)), np.zeros(n)])
    return origins, np.tile([0.0, 0.0, 1.0], (n, 1))


@pytest.mark.parametrize("tracer", TRACERS)
def test_rays_pass_where_the_surface_is_transparent(tracer):
    scene, uv = _two_quads()
    scene.tracer = tracer
    origins, directions = _rays(4000)
    # Opacity 0 on the near quad: every ray hits the far one, 2 m away (exactly).
    scene.cutout = Cutout(opacity=np.array([0, 0, 1, 1], np.float32),
                          texture_index=np.full(4, -1, np.int32), uv=uv)
    tri, dist = raycast.caster(scene).cast(origins, directions)
    assert set(tri.tolist()) <= {2, 3}
    np.testing.assert_allclose(dist, 2.0, atol=1e-4)
    caster = raycast.caster(scene)
    assert caster.unblocked(origins, directions, np.full(len(origins), 1.5)).all()
    assert not caster.unblocked(origins, directions, np.full(len(origins), 2.5)).any()
    # Opacity 0.3: 30 % stop at the near quad (binomial, 4 sigma of 4,000 draws: 2.9 %).
    scene.__dict__.pop("_casters")
    scene.cutout = Cutout(opacity=np.array([0.3, 0.3, 1, 1], np.float32),
                          texture_index=np.full(4, -1, np.int32), uv=uv)
    tri, _ = raycast.caster(scene).cast(origins, directions)
    assert abs(np.isin(tri, [0, 1]).mean() - 0.3) < 4 * math.sqrt(0.3 * 0.7 / 4000)
    # An alpha texture: a 4 x 4 checker, opaque where (i + j) is even.
    scene.__dict__.pop("_casters")
    i, j = np.meshgrid(np.arange(4), np.arange(4))
    checker = ((i + j) % 2 == 0).astype(np.float32)
    scene.cutout = Cutout(opacity=np.ones(4, np.float32),
                          texture_index=np.array([0, 0, -1, -1], np.int32),
                          textures=[checker], uv=uv)
    tri, dist = raycast.caster(scene).cast(origins, directions)
    u, v = (origins[:, 0] + 1) / 2, (origins[:, 1] + 1) / 2
    opaque = checker[(v * 4).astype(int), (u * 4).astype(int)] > 0
    np.testing.assert_array_equal(np.isin(tri, [0, 1]), opaque)
    np.testing.assert_allclose(dist, np.where(opaque, 1.0, 2.0), atol=1e-4)


def _checker_alpha(size=64, squares=4):
    image = bpy.data.images.new("Leaves", size, size, alpha=True, float_buffer=True)
    y, x = np.mgrid[0:size, 0:size] * squares // size
    alpha = ((x + y) % 2 == 0).astype(np.float32)
    rgba = np.stack([np.full_like(alpha, 0.5)] * 3 + [alpha], axis=-1)
    image.pixels.foreach_set(rgba.ravel())
    return image


def _card(kind, image):
    """A 1 x 1 m card at z = 1.1 over the floor's far corner, facing up, its colour 0.5
    and its alpha a 4 x 4 checker: 'principled', the image's Alpha into the Principled
    Alpha; 'mix', the same alpha as the factor of a Mix Shader from a Transparent BSDF
    to the Principled; 'opaque', no alpha (what the bake did before)."""
    mat = scenes.make_material("Card", 0.5)
    tree = mat.node_tree
    bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    tex = tree.nodes.new("ShaderNodeTexImage")
    tex.image = image
    tex.interpolation = "Closest"
    alpha = tex.outputs["Alpha"]
    if kind.startswith("procedural"):  # the same 4 x 4 checker, from a Checker texture
        coords = tree.nodes.new("ShaderNodeTexCoord")
        checker = tree.nodes.new("ShaderNodeTexChecker")
        checker.inputs["Scale"].default_value = 4.0
        tree.links.new(coords.outputs["UV"], checker.inputs["Vector"])
        alpha = checker.outputs["Fac"]
        kind = "mix" if kind == "procedural_mix" else "principled"
    if kind == "principled":
        tree.links.new(alpha, bsdf.inputs["Alpha"])
    elif kind == "mix":
        out = next(n for n in tree.nodes if n.type == "OUTPUT_MATERIAL")
        mix = tree.nodes.new("ShaderNodeMixShader")
        clear = tree.nodes.new("ShaderNodeBsdfTransparent")
        tree.links.new(alpha, mix.inputs["Fac"])
        tree.links.new(clear.outputs[0], mix.inputs[1])
        tree.links.new(bsdf.outputs[0], mix.inputs[2])
        tree.links.new(mix.outputs[0], out.inputs["Surface"])
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.5)
    bmesh.ops.translate(bm, vec=(-0.4, -0.4, 1.1), verts=bm.verts)
    card = scenes._object_from_bmesh("Card", bm, mat)
    uv = card.data.uv_layers.new(name="UVMap")
    for loop in card.data.loops:
        co = card.data.vertices[loop.vertex_index].co
        uv.data[loop.index].uv = (co.x + 0.9, co.y + 0.9)
    return card


@pytest.mark.usefixtures("fresh_blender_scene")
@pytest.mark.parametrize("kind", ["principled", "mix", "procedural", "procedural_mix"])
def test_a_cut_out_card_lets_light_through_as_in_cycles(kind):
    """The room (FULL lighting: the card's shadow is mostly direct light) under an area
    light, the card between them; the room's lightmap against Cycles' DIRECT + INDIRECT
    bake of the same layout (card not baked, only traced). The alpha from an image
    (traced through its UV map) or from a Checker texture (Cycles evaluates it into the
    temporary cells, traced as an alpha texture). Energy within 3 % and the
    floor under the card within 10 % (~100 texels, each a few % noise in both bakes);
    with the card opaque, as before (tried by hand), the floor under it is ~0.5 of
    Cycles' there."""
    objects = closed_room()
    _card(kind, _checker_alpha())
    make_light("AREA", location=(0.0, 0.0, 1.95), power=300.0, size=0.5)
    ref, covered = unwrap_then_cycles(objects, 128, 256, pass_filter=("DIRECT", "INDIRECT"))
    configure(photons=400_000, keep_debug_maps=True, seed=3, lighting="FULL",
              direct_samples=64)
    from support.bake_helpers import select_only
    select_only(objects)
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    ratio, rel_rmse, compared = room_agreement(objects[0], ref, covered)
    floor = _under_card(objects[0], ref, covered)
    print(f"{kind}: energy {ratio:.4f}, RMSE {rel_rmse:.3f}, under the card {floor:.3f}")
    assert ratio == pytest.approx(1.0, abs=0.03)
    assert floor == pytest.approx(1.0, abs=0.10)
    report = str(bpy.context.scene.get("photon_gather_last_bake", ""))
    assert "Alpha" not in report and "transparency" not in report, report


def _under_card(room, ref, covered):
    """Ours / Cycles over the floor texels under the card's middle (x, y in
    (-0.8, -0.0), away from the block)."""
    from photon_gather.engine import noise as noise_mod
    from photon_gather.operators import images as images_mod
    from support.bake_helpers import cycles_agreement, lightmap_and_maps

    ours, ids, area = lightmap_and_maps(room)
    position = images_mod.read_pixels(
        bpy.data.images[room.photon_gather.lightmap.name + "_position"])[..., :3]
    under = ((position[..., 0] > -0.8) & (position[..., 0] < -0.05) & (position[..., 1] > -0.8)
             & (position[..., 1] < -0.05) & (position[..., 2] < 0.01))
    sel = (ids > 0) & covered & noise_mod.interior_texels(ids) & under
    assert sel.sum() > 60, int(sel.sum())
    return cycles_agreement(ours, ref, sel, area)[0]


@pytest.mark.usefixtures("fresh_blender_scene")
def test_a_half_transparent_card_bakes_the_light_it_receives():
    """The card itself baked, its Alpha a constant 0.5: half the photons arriving stop
    there, weighted 2, so its lightmap holds the irradiance of all that arrive, as
    Cycles' bake of it does. Card and room against Cycles' INDIRECT bake: the card's
    energy within 5 % (289 texels, each ~6 % noise; measured 0.997). Unweighted (tried
    by hand) it holds half."""
    from support.bake_helpers import cycles_agreement, lightmap_and_maps, select_only
    from photon_gather.engine import noise as noise_mod
    from photon_gather.operators import images as images_mod

    objects = closed_room()
    card = _card("opaque", _checker_alpha())
    bsdf = next(n for n in card.material_slots[0].material.node_tree.nodes
                if n.type == "BSDF_PRINCIPLED")
    bsdf.inputs["Alpha"].default_value = 0.5
    make_light("AREA", location=(0.0, 0.0, 1.95), power=300.0, size=0.5)
    ref, covered = unwrap_then_cycles(objects + [card], 128, 256)
    configure(photons=600_000, keep_debug_maps=True, seed=3)
    select_only(objects + [card])
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    ours, ids, area = lightmap_and_maps(card)
    position = images_mod.read_pixels(
        bpy.data.images[card.photon_gather.lightmap.name + "_position"])[..., :3]
    on_card = np.abs(position[..., 2] - 1.1) < 1e-3
    # Cycles writes the card's texels with alpha 0.5 (its opacity), so `covered` (alpha
    # above 0.5) leaves them out; the card's charts are whole, its interior texels all
    # baked.
    sel = (ids > 0) & noise_mod.interior_texels(ids) & on_card
    ratio, rel_rmse = cycles_agreement(ours, ref, sel, area)
    print(f"half-transparent card: energy {ratio:.4f}, RMSE {rel_rmse:.3f}, {int(sel.sum())} texels")
    assert sel.sum() > 200
    assert ratio == pytest.approx(1.0, abs=0.05)


@pytest.mark.usefixtures("fresh_blender_scene")
def test_the_lightmap_is_masked_by_the_alpha_it_shows_through():
    """A cut-out material shows its lightmap only where it is opaque: our Opacity
    multiply feeds the lightmap Emission's strength from the Principled Alpha's own
    source (or its value), so the holes do not glow; removing the lightmap leaves the
    material as it was."""
    from photon_gather.operators import material as material_mod

    card = _card("principled", _checker_alpha())
    mat = card.material_slots[0].material
    before = material_mod.snapshot_material(mat)
    material_mod.ensure_lightmap_nodes(mat, "UVMap", [bpy.data.images.new("LM", 8, 8)])
    tree = mat.node_tree
    mask = tree.nodes.get("Photon Gather Opacity")
    emission = tree.nodes.get("Photon Gather Emission")
    assert mask is not None and emission.inputs["Strength"].links[0].from_node == mask
    assert mask.inputs[1].links[0].from_node.type == "TEX_IMAGE"
    assert mask.inputs[1].links[0].from_socket.name == "Alpha"
    assert material_mod.remove_lightmap_nodes(mat)
    assert material_mod.snapshot_material(mat) == before
    # Opaque: Is Camera Ray feeds the strength directly, as before.
    plain = scenes.make_material("Plain", 0.5)
    material_mod.ensure_lightmap_nodes(plain, "UVMap", [bpy.data.images.new("LM2", 8, 8)])
    assert plain.node_tree.nodes.get("Photon Gather Opacity") is None
    strength = plain.node_tree.nodes["Photon Gather Emission"].inputs["Strength"]
    assert strength.links[0].from_node.type == "LIGHT_PATH"


@pytest.mark.usefixtures("fresh_blender_scene")
@pytest.mark.parametrize("kind", ["volume", "unlinked"])
def test_a_surface_without_a_shader_is_what_cycles_makes_of_it(kind):
    """Cycles (measured by its DIRECT bake of the room around the block): a block whose
    material has only a Volume (density 0) shadows nothing, as if hidden; one whose
    Surface has nothing linked is opaque black. The room's energy against Cycles' bake
    of the same scene within 3 % (measured 1.001 and 1.004), the floor under the volume
    block (lit in both bakes, ~60 texels) within 15 % (0.999). As before, both blocks an
    opaque box of the viewport colour (tried by hand): energy 0.984 and 1.056, the floor
    under the volume 0.536. The volume object is left out of the tracer, not made
    transparent: its bottom face lies on the floor, and a ray stepping past a
    transparent face there would miss the floor (0.85 under it, measured)."""
    objects = closed_room()
    room, block = objects
    tree = block.material_slots[0].material.node_tree
    out = next(n for n in tree.nodes if n.type == "OUTPUT_MATERIAL")
    tree.links.remove(out.inputs["Surface"].links[0])
    if kind == "volume":
        vol = tree.nodes.new("ShaderNodeVolumePrincipled")
        vol.inputs["Density"].default_value = 0.0
        tree.links.new(vol.outputs[0], out.inputs["Volume"])
    make_light("POINT", location=(-0.3, -0.2, 1.6), power=200.0)
    ref, covered = unwrap_then_cycles([room], 128, 256, pass_filter=("DIRECT", "INDIRECT"))
    configure(photons=400_000, keep_debug_maps=True, seed=3, lighting="FULL",
              direct_samples=64)
    from support.bake_helpers import block_floor_agreement, select_only
    select_only([room])
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    ratio, _, floor, _ = block_floor_agreement(room, ref, covered)
    print(f"{kind}: energy {ratio:.4f}, under the block {floor:.3f}")
    assert ratio == pytest.approx(1.0, abs=0.03)
    if kind == "volume":  # lit there in both; in the shadow the ratio of two small values
        assert floor == pytest.approx(1.0, abs=0.15)
