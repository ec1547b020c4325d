"""Objects whose modifiers change the mesh's topology (Subdivision Surface, Mirror, ...)
baked with the default UV source, Generate: the layout is packed on the base mesh (where a
UV layer is stored), carried through the modifiers as Cycles and Eevee carry every UV
layer, and the evaluated mesh is baked through it. Checked against the closed surface's
exact level and against Cycles baking through the layer the bake stored."""
import math

import bpy
import numpy as np
import pytest

from photon_gather.engine.errors import BakeCancelled
from photon_gather.operators import pipeline
from photon_gather.operators.properties import to_settings
from devkit import scenes
from devkit.cycles_bake import cycles_bake
from support.bake_helpers import (assert_matches_cycles, bake_error, closed_room,
                                  configure, file_state, lightmap_and_maps, make_light,
                                  run_job, select_only)

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def _subdivide(ob, levels=2):
    m = ob.modifiers.new("Subdivision", "SUBSURF")
    m.levels = m.render_levels = levels
    return m


def _evaluated_area(ob):
    depsgraph = bpy.context.evaluated_depsgraph_get()
    ob_eval = ob.evaluated_get(depsgraph)
    mesh = ob_eval.to_mesh()
    try:
        return sum(p.area for p in mesh.polygons), len(mesh.loops)
    finally:
        ob_eval.to_mesh_clear()


def _layer(ob, name="PhotonLightmap"):
    layer = ob.data.uv_layers[name]
    uv = np.empty(len(ob.data.loops) * 2, np.float32)
    layer.uv.foreach_get("vector", uv)
    return uv.reshape(-1, 2)


def test_a_subdivided_closed_surface_bakes_its_exact_level():
    rho, power = 0.5, 100.0
    # An icosahedron (20 faces) turned inward; subdivided twice it is a rounder, smaller
    # closed surface (6.9 m^2 against the cage's 9.6): baking the cage, or the evaluated
    # mesh with the cage's areas, is 28 % off.
    sphere, _, cage_area = scenes.closed_sphere(radius=1.0, albedo=rho, subdivisions=1,
                                                power=power)
    _subdivide(sphere)
    area_eval, loops_eval = _evaluated_area(sphere)
    assert loops_eval > 4 * len(sphere.data.loops) and area_eval < 0.8 * cage_area
    configure(photons=300_000, resolution=64, keep_debug_maps=True, seed=3)
    select_only([sphere])
    job = run_job()
    # The layer is stored on the base mesh, one UV per base loop, and nothing else stays.
    assert [l.name for l in sphere.data.uv_layers] == ["PhotonLightmap"]
    assert _layer(sphere).shape == (len(sphere.data.loops), 2)
    assert not job.report.warnings, job.report.warnings
    rgb, ids, area = lightmap_and_maps(sphere)
    covered = ids > 0
    # The area map is the evaluated surface's: within 0.5 % (texel_maps' edge error).
    assert area[covered].sum() == pytest.approx(area_eval, rel=0.005)
    # Closed surface, uniform albedo: the area-weighted mean indirect irradiance is
    # Phi / A rho / (1 - rho) exactly, whatever the shape. ~1e5 photons' deposits
    # average over the surface: the Monte Carlo error of the mean is < 0.5 %; 2 % is the
    # closed sphere's bound (tests/test_bake.py).
    level = (rgb[covered] * area[covered, None]).sum(axis=0) / area[covered].sum()
    expected = power / area_eval * rho / (1 - rho) / math.pi
    np.testing.assert_allclose(level, expected, rtol=0.02)


def test_a_subdivided_block_matches_cycles_through_the_stored_layer():
    """A room (no modifiers) and a subdivided block, an image each: Cycles bakes the
    block through the layer the unwrap stored on its base mesh (Cycles carries it through
    the modifier itself); the bake (Generate) must give the same light texel by texel.
    UVs carried wrongly scramble the charts: with the evaluated corners' UVs shifted by
    7 triangles (tried once by hand) no interior texel is left where both bakes see a
    chart."""
    objects = closed_room()
    room, block = objects
    _subdivide(block)
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=200.0)
    res = 64
    configure(resolution=res, uv_source="GENERATE", atlas="OBJECT")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    layout = _layer(block)
    ref, covered = cycles_bake([block], "PhotonLightmap", res, res, samples=96,
                               pass_filter=("INDIRECT",), diffuse_bounces=12, max_bounces=12)
    configure(photons=300_000, keep_debug_maps=True, seed=1)
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    # The bake packed the same layout again (xatlas is deterministic) and stored it.
    np.testing.assert_array_equal(_layer(block), layout)
    # As tests/test_bake.py's light cases: totals within 3 % (Monte Carlo error of both
    # below 1 %), per-texel RMSE below 25 % (Cycles' 96 samples ~10-15 %, ours ~5 %;
    # measured 12.4 %).
    assert_matches_cycles(block, ref, covered, "subdivided block", rmse=0.25, energy=0.03)


def test_mirrored_copies_sharing_uvs_are_named():
    objects = closed_room()
    room, block = objects
    mirror = block.modifiers.new("Mirror", "MIRROR")
    mirror.use_axis = (True, False, False)  # the copy at x = -0.4, the same UVs
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    configure(photons=20_000, resolution=32)
    select_only(objects)
    job = run_job()
    text = " ".join(job.report.warnings)
    assert "'Block'" in text and "Mirror (Mirror)" in text and "more than one face" in text, text
    # The room alone has no such warning.
    assert not any("'Room'" in w and "more than one face" in w for w in job.report.warnings)


@pytest.mark.parametrize("cancel_after", [2, 3])
def test_a_cancelled_bake_through_modifiers_changes_nothing(cancel_after):
    """Cancelled right after the layout went through the modifiers (2), or after the
    texel maps (3): no layer added, an existing lightmap layer's UVs as they were."""
    objects = closed_room()
    _subdivide(objects[1])
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    configure(photons=20_000, resolution=32)
    select_only(objects)
    # The room already has a layer of that name, with its own UVs.
    layer = objects[0].data.uv_layers.new(name="PhotonLightmap")
    old = np.random.default_rng(0).random(len(objects[0].data.loops) * 2).astype(np.float32)
    layer.uv.foreach_set("vector", old)
    before = file_state()
    calls = [0]

    def should_cancel():
        calls[0] += 1
        return calls[0] >= cancel_after

    job = pipeline.BakeJob(bpy.context, to_settings(bpy.context.scene.photon_gather),
                           should_cancel=should_cancel)
    with pytest.raises(BakeCancelled):
        job.run()
    assert file_state() == before
    assert "PhotonLightmap" not in objects[1].data.uv_layers
    np.testing.assert_array_equal(_layer(objects[0]).reshape(-1), old)


def test_modifiers_that_drop_the_uv_layers_are_named_and_change_nothing():
    """A Geometry Nodes modifier that builds new geometry (a UV sphere in place of the
    block) carries no layer of the base mesh through: a BakeError naming the object,
    the file as it was."""
    objects = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    tree = bpy.data.node_groups.new("Replace", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    sphere = tree.nodes.new("GeometryNodeMeshUVSphere")
    out = tree.nodes.new("NodeGroupOutput")
    tree.links.new(sphere.outputs["Mesh"], out.inputs[0])
    mod = objects[1].modifiers.new("Replace", "NODES")
    mod.node_group = tree
    configure(photons=20_000, resolution=32)
    select_only(objects)
    message = bake_error()
    assert "Object 'Block'" in message and "do not carry UV layers through" in message, message
    assert "Replace" in message


def test_a_base_mesh_without_faces_is_named_and_changes_nothing():
    """A Skin modifier makes faces from a base mesh of edges only: there are no base
    corners to store a generated layer on, a BakeError naming the object."""
    objects = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    mesh = bpy.data.meshes.new("Stick")
    mesh.from_pydata([(0, 0, 0.5), (0, 0, 1.0)], [(0, 1)], [])
    stick = bpy.data.objects.new("Stick", mesh)
    bpy.context.scene.collection.objects.link(stick)
    stick.modifiers.new("Skin", "SKIN")
    configure(photons=20_000, resolution=32)
    select_only(objects + [stick])
    message = bake_error()
    assert "Object 'Stick': its base mesh has no faces" in message, message
