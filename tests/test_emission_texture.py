"""An emissive material whose colour is an image texture (a screen, a lit sign): its
light is strength x the texture, each emitting triangle sending its mean. Against Cycles
in the closed room, and the emitter's flux against the texture's exact mean."""
import bmesh
import bpy
import numpy as np
import pytest

from photon_gather.operators import pipeline
from photon_gather.operators.properties import to_settings
from devkit import scenes
from support.bake_helpers import (assert_matches_cycles, closed_room, configure,
                                  emission_material, select_only)
from devkit.cycles_bake import cycles_bake

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")

STRENGTH = 60.0


def _screen(image_mode="half"):
    """A 0.4 m panel under the ceiling (8 x 8 quads, facing down), emitting through an
    Emission shader whose colour is a 16 x 16 image: the half u < 0.5 white, the other
    black ('half'); or its colour linked from an RGB node ('node')."""
    mat, em = emission_material("Screen", STRENGTH)
    tree = mat.node_tree
    if image_mode == "noise":
        noise = tree.nodes.new("ShaderNodeTexNoise")
        tree.links.new(noise.outputs["Color"], em.inputs["Color"])
    elif image_mode == "half":
        image = bpy.data.images.new("ScreenImage", 16, 16, float_buffer=True)
        px = np.zeros((16, 16, 4), np.float32)
        px[:, :8, :3] = 1.0
        px[..., 3] = 1.0
        image.pixels.foreach_set(px.ravel())
        tex = tree.nodes.new("ShaderNodeTexImage")
        tex.image = image
        tree.links.new(tex.outputs["Color"], em.inputs["Color"])
    else:
        # A colour attribute (a random colour per face) times an RGB node, the strength
        # a Value node times 2 (Math).
        attr = tree.nodes.new("ShaderNodeVertexColor")
        attr.layer_name = "Glow"
        rgb = tree.nodes.new("ShaderNodeRGB")
        rgb.outputs[0].default_value = (1.0, 0.6, 0.3, 1.0)
        mix = tree.nodes.new("ShaderNodeMix")
        mix.data_type, mix.blend_type = "RGBA", "MULTIPLY"
        mix.inputs["Factor"].default_value = 1.0
        tree.links.new(attr.outputs["Color"], mix.inputs[6])
        tree.links.new(rgb.outputs[0], mix.inputs[7])
        tree.links.new(mix.outputs[2], em.inputs["Color"])
        value = tree.nodes.new("ShaderNodeValue")
        value.outputs[0].default_value = STRENGTH / 2
        double = tree.nodes.new("ShaderNodeMath")
        double.operation = "MULTIPLY"
        double.inputs[1].default_value = 2.0
        tree.links.new(value.outputs[0], double.inputs[0])
        tree.links.new(double.outputs[0], em.inputs["Strength"])
    bm = bmesh.new()
    uv_layer = bm.loops.layers.uv.new("UVMap")
    bmesh.ops.create_grid(bm, x_segments=8, y_segments=8, size=0.2, calc_uvs=True)
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])  # facing down, into the room
    bmesh.ops.translate(bm, vec=(-0.3, -0.2, 1.7), verts=bm.verts)
    assert uv_layer is not None
    screen = scenes._object_from_bmesh("Screen", bm, mat)
    if image_mode == "node":
        glow = screen.data.color_attributes.new("Glow", "FLOAT_COLOR", "CORNER")
        colours = np.random.default_rng(5).uniform(0.1, 1.0, (len(screen.data.polygons), 4))
        for poly in screen.data.polygons:
            for li in poly.loop_indices:
                glow.data[li].color = colours[poly.index]
    return screen


def test_a_textured_screen_sends_its_texture_mean_and_matches_cycles():
    objects = closed_room()
    _screen()
    res = 64
    configure(resolution=res, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    ref, covered = cycles_bake(objects, "PhotonLightmap", res, res, samples=256,
                               pass_filter=("INDIRECT",), diffuse_bounces=12, max_bounces=12)
    configure(uv_source="EXISTING")
    configure(photons=300_000, kernel_radius=2, max_bounces=12, keep_debug_maps=True, seed=1)
    select_only(objects)
    job = pipeline.BakeJob(bpy.context, to_settings(bpy.context.scene.photon_gather))
    job.run()
    # The emitter's radiance x area summed over its triangles: strength x area x the
    # texture's mean over the panel, 1/2 (the black triangles emit nothing and are left
    # out; the 4 x 4 points of the triangles beside the image's edge split it between
    # them, the sum exact).
    (emitter,) = job.engine.emitters
    tri = np.asarray(emitter.triangles)
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    flux = float((np.asarray(emitter.radiance)[:, 0] * areas).sum())
    assert flux == pytest.approx(STRENGTH * 0.4 * 0.4 * 0.5, rel=1e-6)
    # As the light cases (tests/test_bake.py): totals within 3 % (both below 1 % Monte
    # Carlo error), per texel below 25 % (measured 1.012 and 16.7 %, mostly Cycles'
    # 256-sample noise). The texture left out (the socket's white, as before: tried by
    # hand) the panel's flux doubles, which the flux check above already fails.
    assert_matches_cycles(objects[0], ref, covered, "textured screen", rmse=0.25,
                          energy=0.03)


def _read_panel(mode):
    """(the BakeJob after reading the scene, the panel's emitter radiance (T, 3), the
    panel, its record): the closed room with the panel of ``mode``, nothing warned of
    it."""
    objects = closed_room()
    screen = _screen(mode)
    configure(photons=20_000, resolution=32)
    select_only(objects)
    job = pipeline.BakeJob(bpy.context, to_settings(bpy.context.scene.photon_gather))
    job._read_scene()
    assert not [w for w in job.warnings if "Screen" in w], list(job.warnings)
    (emitter,) = job.engine.emitters
    (record,) = [r for r in job.engine.scene.records if r.name == "Screen"]
    return job, np.asarray(emitter.radiance, np.float64), screen, record


def test_an_emission_from_nodes_is_each_triangles_own_as_cycles_emits_it():
    """Emission Color from a colour attribute times an RGB node, Strength from a Value
    times 2: each emitting triangle's radiance against Cycles' EMIT bake of the panel
    (the emitted radiance per texel, face-constant here: exact to float32, 1e-4
    relative). Read as the sockets' own values (before), the panel emitted white at its
    Strength socket's own value, on every triangle alike."""
    from photon_gather.engine import bake_run

    job, ours, screen, record = _read_panel("node")
    np.testing.assert_allclose(ours, _cycles_emission(screen, record), rtol=1e-4)
    assert np.ptp(ours) > 0.5 * STRENGTH
    assert bake_run.triangle_albedo(record, job.engine.scene.materials).max() == 0.0


def _cycles_emission(screen, record, inset=2):
    """Cycles' EMIT bake of the panel through its own UVs (8 x 8 faces, 16 x 16 texels
    each): per triangle of ``record``, the mean of its face's texels ``inset`` in from
    the face's edges (0: the whole face)."""
    from devkit.cycles_bake import _bake

    rgb, _ = _bake([screen], "UVMap", 128, 128, 4, "EMIT", set(), 12, 0, 12)
    uv = record.uv_layers["UVMap"][record.loops].mean(axis=1)  # each triangle's centroid
    face = np.floor(uv * 8).astype(int)
    return np.array([rgb[fy * 16 + inset:fy * 16 + 16 - inset,
                         fx * 16 + inset:fx * 16 + 16 - inset].reshape(-1, 3).mean(axis=0)
                     for fx, fy in face])


def test_an_emission_no_graph_follows_is_evaluated_by_cycles():
    """A Noise texture on the Emission Color: Cycles' EMIT bake of the material into the
    temporary cells (operators/albedo_bake.py), each triangle emitting its mean. Against
    Cycles' EMIT bake through the panel's own UVs, per face (the two triangles of a
    face share its mean there): the panel's total within 1 %, each face within 5 % (the
    noise varies inside a face; ours is the mean of 64 points of each triangle's cell,
    the reference's of the face's 256 texels; measured 0.9999 and 0.6 %). Read as the
    socket's own white (before), the total was 2.01x."""
    job, ours, screen, record = _read_panel("noise")
    assert "base colours by Cycles" in job.engine.report.stage_seconds
    ref = _cycles_emission(screen, record, inset=0)
    face = ours.reshape(-1, 2, 3).mean(axis=1).repeat(2, axis=0)  # a face's two halves
    total = ours.sum() / ref.sum()
    print(f"noise emission: total {total:.4f}, worst face "
          f"{np.abs(face / ref - 1).max():.3f}, the socket's white {STRENGTH * ref.size / ref.sum():.2f}x")
    assert total == pytest.approx(1.0, abs=0.01)
    assert np.abs(face / ref - 1).max() < 0.05


def test_an_emission_neither_follows_is_named():
    """A mesh with Blender's 8 UV layers cannot take the temporary layer: the warning
    names the node, and the socket's own colour times strength is used."""
    objects = closed_room()
    screen = _screen("noise")
    while len(screen.data.uv_layers) < 8:
        screen.data.uv_layers.new(name=f"Extra{len(screen.data.uv_layers)}")
    configure(photons=20_000, resolution=32)
    select_only(objects)
    job = pipeline.BakeJob(bpy.context, to_settings(bpy.context.scene.photon_gather))
    job.run()
    text = " ".join(job.report.warnings)
    assert "Material 'Screen': its emission comes from nodes the bake cannot follow" in text, \
        text
    assert "Noise Texture" in text


def test_a_second_bake_evaluates_the_emission_without_the_first_lightmap():
    """The noise panel baked itself (its material then carries the lightmap nodes, whose
    Emission adds the lightmap on camera rays): the second bake's Cycles evaluation
    looks behind them, so the panel emits what it emitted the first time, exactly."""
    objects = closed_room()
    screen = _screen("noise")
    configure(photons=20_000, resolution=32)
    select_only(objects + [screen])

    def radiance():
        job = pipeline.BakeJob(bpy.context, to_settings(bpy.context.scene.photon_gather))
        job.run()
        (emitter,) = job.engine.emitters
        return np.asarray(emitter.radiance, np.float64)

    first = radiance()
    assert screen.photon_gather.lightmap is not None
    np.testing.assert_array_equal(radiance(), first)
