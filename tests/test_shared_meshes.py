"""Objects that share one mesh (Alt+D duplicates, ``ob.copy()`` in a script) baked with the
defaults (scene atlas): the mesh holds one UV layout for all of them, so each gets a
lightmap image of its own through that layout (the material picks it per object), and each
image is that object's light: checked against Cycles baking each object through the same
layer."""
import bpy
import numpy as np
import pytest

from photon_gather.engine.lights import LUMINANCE
from devkit.cycles_bake import cycles_bake
from support.bake_helpers import (assert_matches_cycles, closed_room, configure,
                                  make_light, run_job, select_only)

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def _twin_scene():
    objects = closed_room()
    block = objects[1]
    twin = block.copy()  # shares block.data
    twin.name = "Twin"
    bpy.context.scene.collection.objects.link(twin)
    twin.location = (-0.8, -0.6, 0.0)  # the far corner: other light than the block's
    make_light("POINT", location=(0.3, 0.2, 1.4), power=200.0)
    return objects + [twin]


def _layer(ob):
    uv = np.empty(len(ob.data.loops) * 2, np.float32)
    ob.data.uv_layers["PhotonLightmap"].uv.foreach_get("vector", uv)
    return uv


def test_objects_sharing_a_mesh_get_images_of_their_own_that_match_cycles():
    objects = _twin_scene()
    room, block, twin = objects
    assert block.data is twin.data
    res = 64
    configure(resolution=res, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    layout = _layer(block)
    refs = {ob.name: cycles_bake([ob], "PhotonLightmap", res, res, samples=96,
                                 pass_filter=("INDIRECT",), diffuse_bounces=12,
                                 max_bounces=12)
            for ob in (block, twin)}
    configure(photons=300_000, keep_debug_maps=True, seed=1)
    job = run_job()
    # The layout was packed once for the mesh, as the unwrap packed it.
    np.testing.assert_array_equal(_layer(block), layout)
    names = {ob.name: ob.photon_gather.lightmap.name for ob in objects}
    assert len(set(names.values())) == 3, names
    assert "Block (PhotonGather_Block)" in job.report.own_images
    assert "Twin (PhotonGather_Twin)" in job.report.own_images
    assert "lightmaps of their own" in job.report.summary()
    levels = {}
    for ob in (block, twin):
        ref, covered = refs[ob.name]
        # As tests/test_bake.py's light cases: totals within 3 % (the Monte Carlo error
        # of both below 1 %); per texel below 25 % (Cycles' 96 samples ~10-15 %;
        # measured 9.0 % and 10.8 %).
        assert_matches_cycles(ob, ref, covered, ob.name, rmse=0.25, energy=0.03)
        levels[ob.name] = (ref[covered] @ LUMINANCE).mean()
    # The two objects see different light (the test would not tell their images apart
    # otherwise): the block near the light gets > 10 % more than its twin.
    assert levels["Block"] > 1.1 * levels["Twin"], levels


def test_existing_layers_of_a_shared_mesh_are_baked_apart_too():
    """UV source Existing: the shared layout would put both objects on the same texels
    of the scene atlas; each gets its own image, as with Generate, and no texel of the
    scene atlas is claimed twice."""
    objects = _twin_scene()
    configure(resolution=32, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    configure(photons=30_000, uv_source="EXISTING")
    job = run_job()
    images = [ob.photon_gather.lightmap.name for ob in objects]
    assert images == ["PhotonGather_Scene", "PhotonGather_Block", "PhotonGather_Twin"]
    assert not any("more than one" in w for w in job.report.warnings), job.report.warnings
