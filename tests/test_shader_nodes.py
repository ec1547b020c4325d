"""Shader nodes besides the Principled BSDF that real files use on their own (session
15): the Glass and Refraction BSDFs (windows and glass props in older files), the
Metallic BSDF (Blender 4.3+) and the Sheen BSDF (fabric). Before, each was "a diffuse
surface of its colour": a white Glass BSDF block was a white wall to the photons, a
Sheen BSDF a Lambertian one. Measured here against Cycles in the closed room of
tests/support with a 0.6 m block of the shader (walls Principled 0.6, area light,
INDIRECT, 48^2, 1M photons against 256 samples, 64 bounces; the room's own texels
compared, the floor under the block left out)."""
import numpy as np
import pytest

from support import bake_helpers as bh

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def _room_with_block(bl_idname, **inputs):
    room, block = bh.closed_room(albedo=0.6)
    mat, node = bh.shader_material("Special", bl_idname)
    for name, value in inputs.items():
        node.inputs[name].default_value = value
    block.data.materials[0] = mat
    bh.make_light("AREA", location=(-0.3, -0.2, 1.9), power=200.0, size=0.5)
    ratio, rmse, n, job = bh.room_against_cycles(room, [room, block], 48, "INDIRECT", 256)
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


# --------------------------------------------------------------------------------------
# A Glossy BSDF inside a Mix Shader (session 16): the classic Diffuse + Glossy material

def _diffuse_glossy(fac, roughness, glossy=(0.9, 0.9, 0.9), diffuse=(0.6, 0.6, 0.6),
                    fac_node=None):
    """A material Mix(Diffuse ``diffuse``, Glossy ``glossy`` of ``roughness``, Fac
    ``fac``), or the Fac fed by a new node of type ``fac_node``; (material, mix node)."""
    mat, out = bh.empty_material("DiffuseGlossy")
    tree = mat.node_tree
    d, g = tree.nodes.new("ShaderNodeBsdfDiffuse"), tree.nodes.new("ShaderNodeBsdfGlossy")
    d.inputs["Color"].default_value = (*diffuse, 1.0)
    g.inputs["Color"].default_value = (*glossy, 1.0)
    g.inputs["Roughness"].default_value = roughness
    mix = tree.nodes.new("ShaderNodeMixShader")
    mix.inputs["Fac"].default_value = fac
    if fac_node is not None:
        tree.links.new(tree.nodes.new(fac_node).outputs[0], mix.inputs["Fac"])
    tree.links.new(d.outputs[0], mix.inputs[1])
    tree.links.new(g.outputs[0], mix.inputs[2])
    tree.links.new(mix.outputs[0], out.inputs["Surface"])
    return mat, mix


def test_a_glossy_bsdf_in_a_mix_sends_its_light_through_its_lobe():
    """The closed room's walls a Mix of a Diffuse (0.6) and a Glossy BSDF (0.9,
    roughness 0.05), Fac 0.5; INDIRECT at 48^2, 1M photons, against two 1,024-sample
    Cycles bakes of different seeds (their mean the reference; their difference its own
    noise, which glossy walls make large: 13.7 % per texel, subtracted in squares). Before
    (the glossy half a diffuse surface of its colour; 2026-12-17, this scene): energy
    1.018, our own error 11.9 %; through the lobe: 1.002, 3.7 %. Bounds: the error under
    7 % (the subtraction's uncertainty, ~±2.5 points at this noise over 474 texels,
    above the 3.7 % measured; the old 11.9 % fails it), the energy within 1 % (the mean
    of 474 texels of 13.7 % / sqrt 2 noise: ~0.5 %; the old 1.8 % fails it)."""
    room, block = bh.closed_room(albedo=0.6)
    room.data.materials[0] = _diffuse_glossy(0.5, 0.05)[0]
    bh.make_light("AREA", location=(-0.3, -0.2, 1.9), power=150.0, size=0.4)
    ratio, rmse, noise, own, n, job = bh.room_own_error(room, [room, block], 48, "INDIRECT",
                                                        1024)
    print(f"diffuse + glossy room: energy {ratio:.4f}, RMSE {rmse:.3f} against the mean "
          f"of two Cycles bakes whose own noise is {noise:.3f}: ours {own:.3f}")
    assert n > 400, n
    assert ratio == pytest.approx(1.0, abs=0.01)
    assert own < 0.07, own
    text = " | ".join(sorted(job.warnings))
    assert "through its GGX lobe" in text and "diffuse surfaces of their colour" not in text


def test_the_mixed_lobe_is_read_only_where_its_weight_is_one_number():
    """The lobe's weight is the product of the factors on the way to the Glossy BSDF
    (nested mixes too), its colour the node's Color; a Fac fed by a Fresnel node (its weight varies
    with the view, which the albedo cannot follow) or two glossy shaders leave the
    surface diffuse of its colour, named in the warning as before."""
    from photon_gather.operators import shaders
    from photon_gather.engine.errors import Warnings

    mat, mix = _diffuse_glossy(0.3, 0.2, glossy=(0.8, 0.6, 0.4))
    lobe, name = shaders._mixed_lobe(mix, mat, Warnings())
    assert name == "Glossy BSDF"
    assert lobe.weight == pytest.approx(0.3)
    np.testing.assert_allclose(lobe.colour, (0.8, 0.6, 0.4), atol=1e-6)
    assert lobe.roughness == pytest.approx(0.2) and lobe.multiscatter
    # Nested: Mix(Fac 0.5) of the mix above and a Diffuse: the weight halves.
    tree = mat.node_tree
    out = next(n for n in tree.nodes if n.type == "OUTPUT_MATERIAL")
    outer = tree.nodes.new("ShaderNodeMixShader")
    outer.inputs["Fac"].default_value = 0.5
    tree.links.new(mix.outputs[0], outer.inputs[1])
    tree.links.new(tree.nodes.new("ShaderNodeBsdfDiffuse").outputs[0], outer.inputs[2])
    tree.links.new(outer.outputs[0], out.inputs["Surface"])
    lobe, _ = shaders._mixed_lobe(outer, mat, Warnings())
    assert lobe.weight == pytest.approx(0.15)
    fresnel, mix = _diffuse_glossy(0.3, 0.2, fac_node="ShaderNodeFresnel")
    assert shaders._mixed_lobe(mix, fresnel, Warnings()) == (None, None)
    two, mix = _diffuse_glossy(0.3, 0.2)
    diffuse = next(n for n in two.node_tree.nodes if n.type == "BSDF_DIFFUSE")
    two.node_tree.nodes.remove(diffuse)
    two.node_tree.links.new(two.node_tree.nodes.new("ShaderNodeBsdfGlossy").outputs[0],
                            mix.inputs[1])
    assert shaders._mixed_lobe(mix, two, Warnings()) == (None, None)
    warnings = Warnings()
    info = shaders.analyse_material(fresnel, warnings)
    assert info.mixed_lobe is None
    assert "diffuse surfaces of their colour" in " | ".join(sorted(warnings))


def test_a_mixed_lobe_bounce_reflects_the_weight_and_the_rest():
    """ggx.bounce with a MixedLobe row of a white Glossy BSDF: the mean reflected flux
    is the lobe's weight (Multiscatter GGX gives the lobe's lost energy back: F = 1
    reflects all) plus the rest of the albedo, diffusely; the lobe is taken with
    probability L(weight) / L(albedo). 200k photons at 0 / 60 / 85 degrees, roughness
    0.05 and 0.7: within 1 % (Monte Carlo noise ~0.3 %; the energy table's
    interpolation ~0.2 %). A coloured glossy (0.6, 0.5, 0.4) at roughness 0.05 (almost
    nothing lost between microfacets to tint) reflects weight x colour."""
    from photon_gather.engine import ggx
    from photon_gather.engine.lights import LUMINANCE
    rng = np.random.default_rng(3)
    k = 200_000
    albedo = np.array([0.6, 0.5, 0.4])
    cases = [(0.05, (1.0, 1.0, 1.0)), (0.7, (1.0, 1.0, 1.0)), (0.05, (0.6, 0.5, 0.4))]
    for roughness, colour in cases:
        table = ggx.lobe_table([ggx.MixedLobe(0.25, colour, roughness)])
        weight = 0.25 * np.asarray(colour)
        for deg in (0.0, 60.0, 85.0):
            t = np.radians(deg)
            wi = np.tile([np.sin(t), 0.0, np.cos(t)], (k, 1))
            n = np.tile([0.0, 0.0, 1.0], (k, 1))
            factor, _, glossy = ggx.bounce(np.repeat(table, k, axis=0),
                                           np.tile(albedo, (k, 1)), wi, n, rng)
            np.testing.assert_allclose(factor.mean(axis=0), albedo, rtol=0.01,
                                       err_msg=f"roughness {roughness}, {colour}, {deg} deg")
            assert glossy.mean() == pytest.approx((weight @ LUMINANCE) / (albedo @ LUMINANCE),
                                                  abs=0.005)
