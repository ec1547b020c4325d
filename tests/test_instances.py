"""Geometry that Cycles renders and that is not a visible mesh object: collection
instances (their collection excluded, as kitbashed props are), and curve / text objects.
They cast shadows and bounce light in the bake as the same geometry does as a plain mesh:
for the instance, the lightmap of the room around it is the plain mesh's, bit for bit
(same seed, same triangles in the same order); the text reaches the tracer as the same
triangles as its converted mesh."""
import bpy
import numpy as np
import pytest

from photon_gather.operators import images as images_mod
from photon_gather.operators import scene_data
from devkit import scenes
from support.bake_helpers import (bake_error, closed_room, configure, make_light, run_job,
                                  select_only)

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def _room_with(mode):
    """The closed room and its block as a mesh ('mesh'), as a collection instance of an
    excluded collection ('instance') or left out ('none'); the room baked alone."""
    scenes.reset()
    room, block = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    if mode == "instance":
        props = bpy.data.collections.new("Props")
        bpy.context.scene.collection.children.link(props)
        for coll in block.users_collection:
            coll.objects.unlink(block)
        props.objects.link(block)
        bpy.context.view_layer.layer_collection.children["Props"].exclude = True
        empty = bpy.data.objects.new("PropsInstance", None)
        empty.instance_type = "COLLECTION"
        empty.instance_collection = props
        bpy.context.scene.collection.objects.link(empty)
    elif mode == "none":
        bpy.data.objects.remove(block)
    configure(photons=100_000, resolution=32, seed=2)
    select_only([room])
    job = run_job()
    return images_mod.read_pixels(room.photon_gather.lightmap)[..., :3].copy(), job


def test_a_collection_instance_casts_and_bounces_as_the_mesh_does():
    plain, _ = _room_with("mesh")
    instanced, job = _room_with("instance")
    assert [r.name for r in job.engine.scene.records] == ["Room", "PropsInstance/Block"]
    np.testing.assert_array_equal(instanced, plain)
    # Without the block the room's light differs by far more than nothing (its shadow
    # and its bounce): so the equality above is the block's doing.
    alone, _ = _room_with("none")
    assert np.abs(alone - plain).max() > 0.1


def _text(name, location):
    curve = bpy.data.curves.new(name, "FONT")
    curve.body = "PG"
    curve.extrude = 0.05
    curve.size = 0.6
    ob = bpy.data.objects.new(name, curve)
    ob.location = location
    ob.rotation_euler = (1.5708, 0.0, 0.3)
    bpy.context.scene.collection.objects.link(ob)
    ob.data.materials.append(scenes.make_material("Letters", 0.6))
    return ob


def test_a_text_object_reaches_the_tracer_as_its_mesh():
    """A text object's evaluated mesh (Blender hands it over as an instance of itself),
    against the same mesh converted (``new_from_object``) into a plain mesh object: the
    tracer gets the same triangles, corner normals and material. (Its lightmap is not
    compared bit for bit: the instance's matrix is applied here in float64, the
    converted object's vertices hold it in float32, 2e-8 m apart, enough for some
    photon paths to part.)"""
    def records(as_mesh):
        scenes.reset()
        room, block = closed_room()
        bpy.data.objects.remove(block)
        make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
        text = _text("Sign", (0.2, 0.0, 0.8))
        if as_mesh:
            bpy.context.view_layer.update()
            depsgraph = bpy.context.evaluated_depsgraph_get()
            mesh = bpy.data.meshes.new_from_object(text.evaluated_get(depsgraph))
            solid = bpy.data.objects.new("SignMesh", mesh)
            solid.matrix_world = text.matrix_world.copy()
            bpy.context.scene.collection.objects.link(solid)
            bpy.data.objects.remove(text)
        configure(photons=1_000, resolution=32, seed=2)
        select_only([room])
        job = run_job()
        return job.engine.scene

    converted, as_text = records(True), records(False)
    assert [r.name for r in as_text.records] == ["Room", "Sign"]
    a, b = converted.records[1], as_text.records[1]
    assert len(b.triangles) > 500
    np.testing.assert_array_equal(a.triangles, b.triangles)
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-6)
    np.testing.assert_allclose(a.corner_normals, b.corner_normals, atol=1e-6)
    assert [converted.materials[i].name for i in np.unique(a.material)] == \
        [as_text.materials[i].name for i in np.unique(b.material)] == ["Letters"]


def test_instances_beyond_the_limit_are_left_out_and_said(monkeypatch):
    monkeypatch.setattr(scene_data, "INSTANCE_TRIANGLES", 1)
    # The default is read when read_instances is called: pass the patched one.
    real = scene_data.read_instances
    monkeypatch.setattr(scene_data, "read_instances",
                        lambda d, m, w, limit=1: real(d, m, w, limit=limit))
    scenes.reset()
    room, block = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    for k in range(3):
        empty = bpy.data.objects.new(f"Copy{k}", None)
        empty.instance_type = "COLLECTION"
        props = bpy.data.collections.get("Props") or bpy.data.collections.new("Props")
        if block.name not in props.objects:
            props.objects.link(block)
        empty.instance_collection = props
        empty.location = (0.0, -0.5 * k, 0.0)
        bpy.context.scene.collection.objects.link(empty)
    configure(photons=20_000, resolution=32)
    select_only([room])
    job = run_job()
    # The first instance is read (the limit counts what is read before it), the other
    # two are left out, and the warning says so.
    text = " ".join(job.report.warnings)
    assert "2 instances were left out" in text, text
    assert sum("/" in r.name for r in job.engine.scene.records) == 1


def test_a_selected_text_object_is_named_not_baked():
    scenes.reset()
    room, block = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    text = _text("Sign", (0.2, 0.0, 0.8))
    configure(photons=20_000, resolution=32)
    select_only([text])
    message = bake_error()
    assert "Nothing to bake" in message and "'Sign' is a text object" in message, message
    select_only([room, text])
    job = run_job()
    assert job.report.objects == 1
    assert any("'Sign' is a text object" in s and "Convert" in s for s in job.report.skipped)


def test_what_the_viewport_and_the_render_disagree_on_is_named():
    """The bake traces what the viewport shows. A block hidden in the viewport that the
    render shows, and a blocker shown that the render leaves out (its collection
    disabled in renders), are named; so is nothing else."""
    scenes.reset()
    room, block = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    block.hide_set(True)
    helpers = bpy.data.collections.new("Helpers")
    bpy.context.scene.collection.children.link(helpers)
    blocker = bpy.data.objects.new("Blocker", bpy.data.meshes.new("Blocker"))
    blocker.data.from_pydata([(0, 0, 1), (0.2, 0, 1), (0, 0.2, 1)], [], [(0, 1, 2)])
    helpers.objects.link(blocker)
    helpers.hide_render = True
    configure(photons=20_000, resolution=32)
    select_only([room])
    job = run_job()
    text = " ".join(job.report.warnings)
    assert "Hidden in the viewport but enabled for renders: 'Block';" in text, text
    assert "Shown in the viewport but disabled in renders: 'Blocker';" in text, text
    assert "'Room'" not in text and "'Point'" not in text
    # The baked object itself is traced however it is hidden: never named.
    room.hide_set(True)
    block.hide_set(False)
    helpers.hide_render = False
    job = run_job(objects=[room])
    assert not any("viewport" in w for w in job.report.warnings), job.report.warnings


def _room_and_block(room, block, lighting):
    """(room energy ratio, RMSE, block energy ratio, RMSE) against Cycles (the room
    without the floor under the block, the block without its bottom face: never
    seen), after support's cycles_then_ours of both; no light linking warning."""
    from photon_gather.engine import noise as noise_mod
    from support.bake_helpers import (cycles_agreement, cycles_then_ours, lightmap_and_maps,
                                      room_agreement, texel_positions)

    refs, job = cycles_then_ours([room, block], 48, lighting, compared=[room, block])
    assert not any("Light linking" in w for w in job.report.warnings), job.report.warnings
    room_ratio, room_rmse, _ = room_agreement(room, *refs["Room"])
    ours, ids, area = lightmap_and_maps(block)
    ref, covered = refs["Block"]
    compared = (ids > 0) & covered & noise_mod.interior_texels(ids) & \
        (texel_positions(block)[..., 2] > 0.01)
    block_ratio, block_rmse = cycles_agreement(ours, ref, compared, area)
    return room_ratio, room_rmse, block_ratio, block_rmse


LINKING_CASES = ["receivers_include_block", "receivers_exclude_block", "blockers_room_only"]


@pytest.mark.parametrize("lighting", ["INDIRECT", "FULL"])
@pytest.mark.parametrize("case", LINKING_CASES)
def test_light_linking_lights_and_shadows_what_cycles_does(case, lighting):
    """Light linking (Blender 4.0+, Cycles) over the closed room and its block, a point
    light 0.3 m over the block: the receiver collection holds the block, Include (the
    light lights the block only: the room gets only what the block reflects) or Exclude
    (everything but the block), or the blocker collection holds the room only (the block
    casts no shadow). Cycles measured (DIRECT / INDIRECT, 64 samples): Include gives the
    room no direct light at all, Exclude the block none, and the room-only blockers
    raise the room's direct light by 16 %. The photons walk their first line
    (photon_tracing._first_lines: a copy at every receiver, ended by a blocker) and the
    direct term lights only receivers, its shadow rays stopped only by blockers.
    Against Cycles per object (the room without the floor under the block, the block
    without its bottom face: both never seen): energy within 3 % (measured 0.98-1.02;
    the block reads 0.978 with no linking at all in this near-field setup), RMSE below
    25 % (the room lit only by the block's bounce is dim and Cycles' 128 samples noisy
    there, ~47-60 %, and so is the block's INDIRECT light then, ~93 %: those are held to
    their energy only). Before: the
    light reached every object and every object shadowed it, with a warning (with
    Include the room would read the unlinked light's, ~5x Cycles' INDIRECT and ~10x its
    FULL bake: Cycles' own totals with and without the link)."""
    room, block = closed_room()
    light = make_light("POINT", location=(0.2, 0.3, 0.9), power=200.0)
    linked = bpy.data.collections.new("Linked")
    if case.startswith("receivers"):
        linked.objects.link(block)
        linked.collection_objects[0].light_linking.link_state = \
            "INCLUDE" if "include" in case else "EXCLUDE"
        light.light_linking.receiver_collection = linked
    else:
        linked.objects.link(room)
        light.light_linking.blocker_collection = linked
    room_ratio, room_rmse, block_ratio, block_rmse = _room_and_block(room, block, lighting)
    print(f"{case} {lighting}: room {room_ratio:.4f} / {room_rmse:.3f}, block "
          f"{block_ratio:.4f} / {block_rmse:.3f}")
    assert room_ratio == pytest.approx(1.0, abs=0.03)
    assert block_ratio == pytest.approx(1.0, abs=0.03)
    include = case == "receivers_include_block"
    if not include:
        assert room_rmse < 0.25
    if not (include and lighting == "INDIRECT"):
        assert block_rmse < 0.25


@pytest.mark.parametrize("state", ["INCLUDE", "EXCLUDE", "NONE"])
def test_an_emitting_meshs_light_linking_is_followed(state):
    """An emitting mesh links like a light (Cycles supports it for meshes): the 0.2 m
    glowing quad under the ceiling with the block Included or Excluded as its receiver,
    and no linking (NONE) for the baseline. Energy per object against Cycles' FULL bake:
    the room within 3 %, as above (the dim room of the Include case by energy only), the
    block within 4 % (it reads 1.030 with no linking at all here, 1.019 / 1.026 with
    it: the offset is the setup's, not the linking's). Before, with a warning, the mesh
    lit everything."""
    from support.bake_helpers import make_emitter

    room, block = closed_room()
    glow = make_emitter(60.0)
    linked = bpy.data.collections.new("Linked")
    linked.objects.link(block)
    linked.collection_objects[0].light_linking.link_state = state if state != "NONE" else "INCLUDE"
    glow.light_linking.receiver_collection = linked if state != "NONE" else None
    room_ratio, room_rmse, block_ratio, block_rmse = _room_and_block(room, block, "FULL")
    print(f"emitter {state}: room {room_ratio:.4f} / {room_rmse:.3f}, block "
          f"{block_ratio:.4f} / {block_rmse:.3f}")
    assert room_ratio == pytest.approx(1.0, abs=0.03)
    assert block_ratio == pytest.approx(1.0, abs=0.04)
    assert block_rmse < 0.25
    if state != "INCLUDE":
        assert room_rmse < 0.25


def test_an_object_invisible_to_diffuse_and_shadow_rays_is_left_out_as_cycles_does():
    """The closed room's block made invisible to diffuse and shadow rays (Object >
    Visibility): Cycles' bake of the room then has neither its shadow nor its bounce,
    and the bake leaves it out. Over the room's interior texels: energy within 3 %, RMSE
    below 20 % (measured 0.990, 5.7 %); the floor under the block, lit in Cycles' bake,
    within 15 % (16 texels, each ~6 % noise: measured 1.018). Traced as before (tried by
    hand): 0.971 and 11.4 % over the room, 0.648 under the block. Invisible to one kind
    of ray only: traced, with a warning."""
    from support.bake_helpers import block_floor_agreement
    from support.daylight import unwrap_then_cycles

    room, block = closed_room()
    block.visible_diffuse = block.visible_shadow = False
    make_light("POINT", location=(-0.3, -0.2, 1.6), power=200.0)
    ref, covered = unwrap_then_cycles([room], 64, 256)
    configure(photons=400_000, keep_debug_maps=True, seed=3)
    select_only([room])
    job = run_job(objects=[room])
    assert any("'Block'" in s and "invisible" in s for s in job.report.skipped), \
        job.report.skipped
    ratio, rel_rmse, floor, n_floor = block_floor_agreement(room, ref, covered)
    print(f"ghost block: energy {ratio:.4f}, RMSE {rel_rmse:.3f}, under it {floor:.3f} "
          f"({n_floor} texels)")
    assert ratio == pytest.approx(1.0, abs=0.03)
    assert rel_rmse < 0.20, rel_rmse
    assert n_floor >= 12
    assert floor == pytest.approx(1.0, abs=0.15)
    block.visible_diffuse = True
    job = run_job(objects=[room], photons=20_000)
    assert any("'Block'" in w and "shadow rays" in w for w in job.report.warnings)


def _lamp_room(instanced):
    """The closed room lit by two 100 W point lights: placed directly, or as two Empties
    instancing an excluded collection that holds one lamp (a lamp asset); FULL, the
    room baked."""
    scenes.reset()
    room, block = closed_room(albedo=0.6)
    spots = [(-0.4, -0.3, 1.5), (0.5, 0.5, 1.6)]
    if instanced:
        from support.bake_helpers import instanced_lamps
        instanced_lamps(make_light("POINT", location=(0.0, 0.0, 0.0), power=100.0), spots)
    else:
        for spot in spots:
            make_light("POINT", location=spot, power=100.0)
    configure(photons=100_000, resolution=32, seed=2, lighting="FULL")
    select_only([room, block])
    return room, block


def test_lights_inside_collection_instances_light_the_bake():
    """A lamp asset (a collection holding a light, excluded, instanced by Empties) lights
    Cycles' render and bake as the same lights placed directly do; before session 15 the
    bake did not see them and refused the scene ("no light to bake"). Now the two
    instanced lamps are read from the depsgraph's instances, named
    "instancer/light", and the lightmap is the directly placed lamps' bit for bit (the
    same lights in the same order: the same photons)."""
    room, block = _lamp_room(instanced=True)
    lights = scene_data.read_lights(bpy.context.view_layer, set())
    assert sorted(l.name for l in lights) == ["Lamp0/PointLight", "Lamp1/PointLight"], \
        [l.name for l in lights]
    np.testing.assert_allclose(sorted(np.array(l.matrix_world).reshape(4, 4)[2, 3] for l in lights),
                               [1.5, 1.6])
    run_job(objects=[room, block])
    instanced = images_mod.read_pixels(room.photon_gather.lightmap).copy()
    room, block = _lamp_room(instanced=False)
    run_job(objects=[room, block])
    direct = images_mod.read_pixels(room.photon_gather.lightmap)
    assert instanced.max() > 0
    np.testing.assert_array_equal(instanced, direct)
