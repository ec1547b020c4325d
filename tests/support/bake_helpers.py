"""Helpers the whole-bake tests share (``test_bake``, ``test_bad_input``,
``test_energy``, ``test_stability_*``, ...): set the scene's settings, select, build the
closed room and its lights, snapshot everything a bake may change, bake through
``pipeline.BakeJob`` and read the result back. They need the add-on registered (the
``fresh_blender_scene`` fixture of conftest.py)."""
import math

import bmesh
import bpy
import numpy as np
import pytest

from photon_gather.engine.errors import BakeError
from photon_gather.engine.lights import LUMINANCE
from photon_gather.operators import images as images_mod
from photon_gather.operators import material as material_mod
from photon_gather.operators import pipeline
from photon_gather.operators.properties import to_settings

from devkit import scenes


# ------------------------------------------------------------------ settings, selection

def configure(**values):
    """Set ``values`` on the scene's PropertyGroup; returns it."""
    props = bpy.context.scene.photon_gather
    for key, value in values.items():
        setattr(props, key, value)
    return props


def select_only(objects):
    """Select exactly ``objects``, the first one active."""
    bpy.context.view_layer.update()  # new objects reach view_layer.objects on update
    for ob in bpy.context.view_layer.objects:
        ob.select_set(ob in objects)
    bpy.context.view_layer.objects.active = objects[0]


def settings(**values):
    """BakeSettings from the scene's PropertyGroup with ``values`` changed."""
    return to_settings(bpy.context.scene.photon_gather, **values)


# ------------------------------------------------------------------ scenes

def closed_room(albedo=0.5, open_top=False):
    """A 2 m cube room, normals inward (the side Cycles bakes), one object per wall pair
    so the atlas holds several objects; with a 0.6 m box standing inside."""
    mat = scenes.make_material("Room", albedo)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=2.0)
    if open_top:
        bmesh.ops.delete(bm, geom=[f for f in bm.faces if f.normal.z > 0.5], context="FACES")
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    bmesh.ops.translate(bm, vec=(0, 0, 1), verts=bm.verts)
    room = scenes._object_from_bmesh("Room", bm, mat)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=0.6)
    bmesh.ops.translate(bm, vec=(0.4, 0.3, 0.3), verts=bm.verts)
    block = scenes._object_from_bmesh("Block", bm, scenes.make_material("Block", 0.7))
    return [room, block]


def make_light(kind, **kw):
    """``scenes.add_light`` plus the light data a test may set: radius, area shape and
    size_y, area spread, sun angle, colour."""
    ob = scenes.add_light(kind, **{k: v for k, v in kw.items() if k in (
        "location", "power", "size", "spot_size", "spot_blend", "rotation")})
    data = ob.data
    if "radius" in kw:
        data.shadow_soft_size = kw["radius"]
    if "shape" in kw:
        data.shape = kw["shape"]
        data.size_y = kw.get("size_y", data.size)
    if "angle" in kw:
        data.angle = kw["angle"]
    if "spread" in kw:
        data.spread = kw["spread"]
    if "color" in kw:
        data.color = kw["color"]
    return ob


def empty_material(name):
    """(material, its Material Output): a new material with no other node."""
    mat = bpy.data.materials.new(name)
    tree = mat.node_tree
    for node in list(tree.nodes):
        if node.type != "OUTPUT_MATERIAL":
            tree.nodes.remove(node)
    return mat, next(n for n in tree.nodes if n.type == "OUTPUT_MATERIAL")


def shader_material(name, shader):
    """(material, its shader node): a material whose Surface is one new node of type
    ``shader`` (a bl_idname) and nothing else."""
    mat, out = empty_material(name)
    tree = mat.node_tree
    node = tree.nodes.new(shader)
    tree.links.new(node.outputs[0], out.inputs["Surface"])
    return mat, node


def emission_material(name, strength):
    """(material, its Emission node): a material that is only an Emission shader of
    ``strength``."""
    mat, em = shader_material(name, "ShaderNodeEmission")
    em.inputs["Strength"].default_value = strength
    return mat, em


def make_emitter(strength):
    """A 0.2 m quad under the room's ceiling whose material is an Emission shader of
    ``strength``."""
    mat, _ = emission_material("Glow", strength)
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.2)
    bmesh.ops.translate(bm, vec=(-0.3, -0.2, 1.2), verts=bm.verts)
    return scenes._object_from_bmesh("Glow", bm, mat)


def small_scene():
    """The closed room with a point light, set up for a quick bake, selected."""
    objects = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    configure(photons=20_000, resolution=32, kernel_radius=1)
    select_only(objects)
    return objects


# ------------------------------------------------------------------ baking, reading back

def run_job(objects=None, **values):
    """Bake through pipeline.BakeJob (synchronous); returns the finished job."""
    job = pipeline.BakeJob(bpy.context, settings(**values), objects=objects)
    job.run()
    return job


def bake_error(**values):
    """The BakeError message of a bake with ``values`` changed; asserts that the failed
    bake changed nothing."""
    before = file_state()
    with pytest.raises(BakeError) as info:
        run_job(**values)
    assert file_state() == before
    return str(info.value)


def file_state():
    """Everything a bake may change: materials (full node snapshot), UV layers, images,
    object pointers and custom properties."""
    return {
        "materials": {m.name: material_mod.snapshot_material(m) for m in bpy.data.materials},
        "uv_layers": {m.name: [l.name for l in m.uv_layers] for m in bpy.data.meshes},
        "images": sorted(i.name for i in bpy.data.images),
        "lightmaps": {o.name: (o.photon_gather.lightmap.name if o.photon_gather.lightmap else None)
                      for o in bpy.data.objects},
        "props": {o.name: sorted(o.keys()) for o in bpy.data.objects},
        "image_props": {i.name: {k: i[k] for k in i.keys()} for i in bpy.data.images},
    }


def cycles_then_ours(objects, res, lighting, compared=None, samples=128, **values):
    """Our lightmap layout for ``objects`` (res^2, uv_source Generate), Cycles' bake of
    each of ``compared`` (default: the first object) through it (DIRECT + INDIRECT for
    lighting FULL, INDIRECT else; 12 bounces), then our bake of ``objects`` through the
    same layer at ``lighting``, 300k photons, seed 1, debug maps kept, ``values``
    changed. Returns ({object name: (reference, covered)}, the finished job)."""
    from devkit.cycles_bake import cycles_bake

    configure(resolution=res, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    passes = ("DIRECT", "INDIRECT") if lighting == "FULL" else ("INDIRECT",)
    refs = {ob.name: cycles_bake([ob], "PhotonLightmap", res, res, samples=samples,
                                 pass_filter=passes, diffuse_bounces=12, max_bounces=12)
            for ob in (compared or objects[:1])}
    configure(uv_source="EXISTING", photons=300_000, keep_debug_maps=True,
              lighting=lighting, seed=1, **values)
    select_only(objects)
    return refs, run_job(objects=objects)


def user_layout(objects, method, res, uv_map="PhotonLightmap"):
    """A lightmap UV layer ``uv_map`` over all ``objects`` together, made by Blender's
    operators as a user makes one: LIGHTMAP_PACK (UV > Lightmap Pack of every face,
    Share Texture Space, the operator's default margin) or SMART (Smart UV Project,
    then Pack Islands 2 texels of ``res`` apart: devkit.scenes.uv_unwrap_simple)."""
    from devkit import scenes as devkit_scenes
    if method == "SMART":
        devkit_scenes.uv_unwrap_simple(objects, uv_map, res)
        return
    assert method == "LIGHTMAP_PACK", method
    for ob in objects:
        layer = ob.data.uv_layers.get(uv_map) or ob.data.uv_layers.new(name=uv_map)
        ob.data.uv_layers.active = layer
    select_only(objects)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        bpy.ops.mesh.select_all(action="SELECT")
        bpy.ops.uv.lightmap_pack(PREF_CONTEXT="ALL_FACES", PREF_PACK_IN_ONE=True)
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


def instanced_lamps(lamp, spots):
    """Move the light object ``lamp`` into an excluded collection 'LampAsset' (a lamp
    asset) and instance that collection by one Empty per position of ``spots``."""
    asset = bpy.data.collections.new("LampAsset")
    bpy.context.scene.collection.children.link(asset)
    for coll in list(lamp.users_collection):
        coll.objects.unlink(lamp)
    asset.objects.link(lamp)
    bpy.context.view_layer.layer_collection.children["LampAsset"].exclude = True
    for i, spot in enumerate(spots):
        empty = bpy.data.objects.new(f"Lamp{i}", None)
        empty.instance_type = "COLLECTION"
        empty.instance_collection = asset
        empty.location = spot
        bpy.context.scene.collection.objects.link(empty)


def room_against_cycles(room, objects, res, lighting, samples, photons=1_000_000,
                        layout="GENERATE"):
    """The layout of ``objects`` (res^2): generated (``layout`` GENERATE), or made as a
    user makes one in Blender, all objects in one UV space (LIGHTMAP_PACK: UV >
    Lightmap Pack, Share Texture Space; SMART: Smart UV Project, islands packed 2 texels
    apart); Cycles' DIFFUSE bake of ``room`` through it (64 bounces; DIRECT + INDIRECT
    for FULL), then ours of ``objects`` (``photons``, seed 1, debug maps kept): (energy
    ratio, RMSE, texels compared, job) of the room by room_agreement."""
    refs, job = _room_bakes(room, objects, res, lighting, samples, photons, layout, (0,))
    ratio, rmse, n = room_agreement(room, *refs[0])
    return ratio, rmse, n, job


def room_own_error(room, objects, res, lighting, samples, photons=1_000_000):
    """room_against_cycles (generated layout) against two Cycles bakes, seeds 0 and 1:
    (energy ratio and RMSE against their mean, Cycles' own noise in that mean (half the
    RMSE between the two), our own error (the RMSE with that noise subtracted in
    squares), texels compared, job). For surfaces whose Cycles bakes stay noisy."""
    from photon_gather.engine import noise as noise_mod
    refs, job = _room_bakes(room, objects, res, lighting, samples, photons, "GENERATE", (0, 1))
    (a, covered), (b, _) = refs
    ratio, rmse, n = room_agreement(room, (a + b) / 2, covered)
    _, ids, area = lightmap_and_maps(room)
    _, between = cycles_agreement(a, b, (ids > 0) & covered & noise_mod.interior_texels(ids),
                                  area)
    noise = between / 2
    return ratio, rmse, noise, math.sqrt(max(rmse ** 2 - noise ** 2, 0.0)), n, job


def _room_bakes(room, objects, res, lighting, samples, photons, layout, seeds):
    """([(Cycles' bake of ``room``, covered)] for each seed of ``seeds``, our finished
    job) through the layout room_against_cycles describes."""
    from devkit.cycles_bake import cycles_bake
    configure(resolution=res, uv_source="GENERATE")
    select_only(objects)
    if layout == "GENERATE":
        assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    else:
        user_layout(objects, layout, res)
    passes = ("DIRECT", "INDIRECT") if lighting == "FULL" else ("INDIRECT",)
    refs = [cycles_bake([room], "PhotonLightmap", res, res, samples=samples,
                        pass_filter=passes, diffuse_bounces=64, max_bounces=64, seed=seed)
            for seed in seeds]
    configure(uv_source="EXISTING", photons=photons, keep_debug_maps=True,
              lighting=lighting, seed=1)
    select_only(objects)
    return refs, run_job(objects=objects)


def texel_positions(ob):
    """(H, W, 3) the world position of every texel of ``ob``'s lightmap (debug maps kept)."""
    return images_mod.read_pixels(
        bpy.data.images[ob.photon_gather.lightmap.name + "_position"])[..., :3]


def lightmap_and_maps(ob):
    """The baked lightmap of ``ob`` as (H, W, 3) and the debug surface-id / area maps."""
    image = ob.photon_gather.lightmap
    rgb = images_mod.read_pixels(image)[..., :3]
    ids = images_mod.read_pixels(bpy.data.images[image.name + "_surface_id"])[..., 0]
    area = images_mod.read_pixels(bpy.data.images[image.name + "_area"])[..., 0]
    return rgb, ids, area


def area_total(values, mask, area):
    """Σ value × texel area over the masked texels: the total flux (/π) they receive."""
    return (values[mask] * area[mask][:, None]).sum(axis=0)


def assert_matches_cycles(ob, ref, covered, label, rmse=0.25, energy=0.03, min_texels=1000):
    """``ob``'s baked lightmap (debug maps kept) against the Cycles bake ``ref`` of the
    same layout, over the interior texels (a texel cut by a chart edge is an area
    average for us and a centre sample for Cycles): the area-weighted energy within
    ``energy`` of Cycles' and the per-texel relative RMSE below ``rmse``; each caller
    says why its bounds hold. Returns (energy ratio, RMSE)."""
    from photon_gather.engine import noise as noise_mod

    ours, ids, area = lightmap_and_maps(ob)
    interior = (ids > 0) & covered & noise_mod.interior_texels(ids)
    assert interior.sum() > min_texels, (label, int(interior.sum()))
    ratio, rel_rmse = cycles_agreement(ours, ref, interior, area)
    print(f"{label}: energy ratio {ratio:.4f}, relative RMSE {rel_rmse:.3f}")
    assert ratio == pytest.approx(1.0, abs=energy), label
    assert rel_rmse < rmse, label
    return ratio, rel_rmse


def room_agreement(room, ref, covered, block_x=(0.08, 0.72)):
    """(energy ratio, per-texel relative RMSE, texels compared) of the closed room's
    lightmap (debug maps kept) against Cycles' ``ref`` over its interior texels, the
    floor under the block (``block_x``: its x range, with a margin) left out: never
    seen, Cycles bakes 0 there and the bake the lit floor beside it (README, invalid
    texels)."""
    from photon_gather.engine import noise as noise_mod

    ours, ids, area = lightmap_and_maps(room)
    image = room.photon_gather.lightmap.name
    position = images_mod.read_pixels(bpy.data.images[image + "_position"])[..., :3]
    under = ((position[..., 0] > block_x[0]) & (position[..., 0] < block_x[1])
             & (position[..., 1] > -0.02) & (position[..., 1] < 0.62) & (position[..., 2] < 0.01))
    compared = (ids > 0) & covered & noise_mod.interior_texels(ids) & ~under
    ratio, rel_rmse = cycles_agreement(ours, ref, compared, area)
    return ratio, rel_rmse, int(compared.sum())


def block_floor_agreement(room, ref, covered):
    """(energy ratio, per-texel relative RMSE over the room's interior texels, the
    energy ratio over the floor under the middle of the block, those texels' count): for
    the closed room's block when Cycles lights the floor under it (the block left out
    or seen through)."""
    from photon_gather.engine import noise as noise_mod

    ours, ids, area = lightmap_and_maps(room)
    position = images_mod.read_pixels(
        bpy.data.images[room.photon_gather.lightmap.name + "_position"])[..., :3]
    under = ((position[..., 0] > 0.15) & (position[..., 0] < 0.65) & (position[..., 1] > 0.05)
             & (position[..., 1] < 0.55) & (position[..., 2] < 0.01))
    compared = (ids > 0) & covered & noise_mod.interior_texels(ids)
    ratio, rel_rmse = cycles_agreement(ours, ref, compared, area)
    floor, _ = cycles_agreement(ours, ref, compared & under, area)
    return ratio, rel_rmse, floor, int((compared & under).sum())


def cycles_agreement(ours, ref, compared, area):
    """(energy ratio, per-texel relative RMSE of the luminance) of the lightmap ``ours``
    against the Cycles bake ``ref`` (both (H, W, 3)) over the ``compared`` texels; the
    energy weighted by the texel areas ``area``."""
    ratio = area_total(ours, compared, area)[0] / area_total(ref, compared, area)[0]
    diff = ours[compared] @ LUMINANCE - ref[compared] @ LUMINANCE
    return ratio, math.sqrt(np.mean(diff ** 2)) / (ref[compared] @ LUMINANCE).mean()


def lightmap_level(job, ob):
    """(rgb float64, texel maps, area-weighted level of the red channel) of ``ob``'s
    lightmap after ``job``: the level the closed-sphere cases compare with the exact one."""
    rgb = images_mod.read_pixels(ob.photon_gather.lightmap)[..., :3].astype(np.float64)
    maps = job.groups[0].maps
    covered = maps.surface_id > 0
    level = (rgb[covered, 0] * maps.area[covered]).sum() / maps.area[covered].sum()
    return rgb, maps, level
