"""Shader nodes besides the Principled BSDF that real files use on their own (session
15): the Glass and Refraction BSDFs (windows and glass props in older files), the
Metallic BSDF (Blender 4.3+) and the Sheen BSDF (fabric). Before, each was "a diffuse
surface of its colour": a white Glass BSDF block was a white wall to the photons, a
Sheen BSDF a Lambertian one. Measured here against Cycles in the closed room of
tests/support with a 0.6 m block of the shader (walls Principled 0.6, area light,
INDIRECT, 48^2, 1M photons against 256 samples, 64 bounces; the room's own texels
compared, the floor under the block left out)."""
import bpy
import numpy as np
import pytest

from support import bake_helpers as bh

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def _room_with_block(bl_idname, **inputs):
    from devkit.cycles_bake import cycles_bake
    room, block = bh.closed_room(albedo=0.6)
    mat, node = bh.shader_material("Special", bl_idname)
    for name, value in inputs.items():
        node.inputs[name].default_value = value
    block.data.materials[0] = mat
    bh.make_light("AREA", location=(-0.3, -0.2, 1.9), power=200.0, size=0.5)
    objects = [room, block]
    bh.configure(resolution=48, uv_source="GENERATE")
    bh.select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    ref, covered = cycles_bake([room], "PhotonLightmap", 48, 48, samples=256,
                               pass_filter=("INDIRECT",), diffuse_bounces=64, max_bounces=64)
    bh.configure(uv_source="EXISTING", photons=1_000_000, keep_debug_maps=True,
                 lighting="INDIRECT", seed=1)
    bh.select_only(objects)
    job = bh.run_job(objects=objects)
    ratio, rmse, n = bh.room_agreement(room, ref, covered)
    assert n > 400, n
    return ratio, rmse, " | ".join(sorted(job.warnings)), block


CASES = {
    # name: (node, inputs, energy tolerance, before -> now, warning text)
    "glass": ("ShaderNodeBsdfGlass", {}, 0.10, "1.133 -> 1.079", "pass straight through it"),
    "metallic": ("ShaderNodeBsdfMetallic", {"Base Color": (0.9, 0.6, 0.3, 1.0),
                                            "Roughness": 0.3}, 0.025, "0.993 -> 1.014",
                 "through its GGX lobe"),
    "sheen": ("ShaderNodeBsdfSheen", {}, 0.025, "1.187 -> 1.002", None),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_shader_node_block_lights_the_room_as_in_cycles(case):
    """The room's energy against Cycles (before -> now, 2026-12-17, this test): Glass
    BSDF 1.133 -> 1.079 (it now passes light as a thin pane: no Fresnel reflection and
    no refraction in a 0.6 m solid block, within 10 %, as for Principled glass), Metallic
    BSDF 0.993 -> 1.014 (through its GGX lobe with its Base Color as reflectance, as a
    Principled metal: within 2.5 %), Sheen BSDF 1.187 -> 1.002 (its measured albedo
    per incidence, within 2.5 %). The room for a Lambertian block reads 1.002. Glass and
    metal blocks' own lightmaps are black (Cycles' DIFFUSE bake of them is), and the
    warning says what the photons do."""
    node, inputs, tol, _, warning = CASES[case]
    ratio, rmse, text, block = _room_with_block(node, **inputs)
    print(f"{case}: energy {ratio:.4f}, RMSE {rmse:.3f}")
    assert ratio == pytest.approx(1.0, abs=tol), case
    if warning is not None:
        assert warning in text, text
        rgb, ids, _ = bh.lightmap_and_maps(block)
        p = bh.texel_positions(block)
        # The block's sides and top (a 0.6 m cube at (0.4, 0.3, 0.3)): Cycles bakes 0.
        on_block = (ids > 0) & np.all(np.abs(p - [0.4, 0.3, 0.3]) < 0.301, axis=-1) \
            & (p[..., 2] > 0.005)
        assert on_block.sum() > 50, int(on_block.sum())
        assert np.abs(rgb[on_block]).max() == 0.0
    else:
        assert "Special" not in text, text


def test_a_sheen_bsdf_in_a_mix_keeps_its_albedo_and_is_not_named():
    """A Mix Shader (Fac 0.5) of a Diffuse BSDF (0.6) and a Sheen BSDF (white, Roughness
    0.5): the mix's row adds half the sheen's measured albedo per incidence, and the
    bake does not call the sheen "a diffuse surface of its colour"."""
    from photon_gather.engine import ggx
    from photon_gather.operators import shaders
    mat, out = bh.empty_material("Velvet")
    tree = mat.node_tree
    diffuse, sheen = tree.nodes.new("ShaderNodeBsdfDiffuse"), tree.nodes.new("ShaderNodeBsdfSheen")
    diffuse.inputs["Color"].default_value = (0.6, 0.6, 0.6, 1.0)
    sheen.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    mix = tree.nodes.new("ShaderNodeMixShader")
    mix.inputs["Fac"].default_value = 0.5
    tree.links.new(diffuse.outputs[0], mix.inputs[1])
    tree.links.new(sheen.outputs[0], mix.inputs[2])
    tree.links.new(mix.outputs[0], out.inputs["Surface"])
    table = shaders.MaterialTable(set())
    info = table.infos[table.index(mat)]
    a_s = ggx._sheen_rows(0.5)[0]
    np.testing.assert_allclose(info.coat[ggx.LAYER_S], 0.5 * np.broadcast_to(a_s, (3, 32)),
                               atol=1e-12)
    assert not [w for w in table.warnings if "Velvet" in w], sorted(table.warnings)
