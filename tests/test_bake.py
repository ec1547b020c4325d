"""The whole bake through the operators on real Blender scenes (bpy module): the closed
sphere's exact level, agreement with Cycles for every light type, re-bake, clear, cancel,
failure, bad input and the batch command."""
import math
import pathlib
import subprocess
import sys

import bpy
import numpy as np
import pytest

import photon_gather
from photon_gather.gpu_passes import gather as gather_mod
from photon_gather.engine import noise as noise_mod
from photon_gather.engine.errors import BakeCancelled, BakeError
from photon_gather.operators import images as images_mod
from photon_gather.operators import material as material_mod
from photon_gather.engine.lights import LUMINANCE
from photon_gather.operators import pipeline
from photon_gather.operators.properties import to_settings
from devkit import scenes
from support.bake_helpers import (area_total, bake_error, closed_room, configure, cycles_agreement,
                                  cycles_then_ours, file_state, lightmap_and_maps, run_job,
                                  texel_positions,
                                  make_emitter, make_light, room_agreement, select_only,
                                  shader_material, small_scene)
from devkit.cycles_bake import cycles_bake

ROOT = pathlib.Path(photon_gather.__file__).resolve().parent


pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


# --------------------------------------------------------------------------------------
# Physics: the closed sphere (docs/physics.md), exact

def test_closed_sphere_level_is_exact_and_uniform():
    rho, power = 0.5, 100.0
    sphere, _, mesh_area = scenes.closed_sphere(radius=1.0, albedo=rho, subdivisions=3,
                                                power=power)
    photons, radius = 400_000, 2
    configure(photons=photons, resolution=96, kernel_radius=radius, max_bounces=24,
              keep_debug_maps=True, seed=3)
    select_only([sphere])
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    rgb, ids, area = lightmap_and_maps(sphere)
    covered = ids > 0
    # Truncating at 24 bounces leaves rho^25 / (1 - rho) ~ 3e-8 of the series: exact.
    expected = power / mesh_area * rho / (1 - rho) / math.pi
    level = rgb[covered].mean(axis=0)
    # Level: mean over ~thousands of texels of ~N photons: Monte Carlo error of the mean
    # is ~1/sqrt(deposits) = 0.16 %; 2 % is the bound and leaves room for the
    # area map's edge error (< 0.5 %, tests/test_texel_maps.py).
    np.testing.assert_allclose(level, expected, rtol=0.02)
    # Uniformity: each texel gathers photons from (sum w)^2/sum w^2 texels' worth of area;
    # deposits are equal-flux (rho / p = 1 under roulette), so the relative std per texel
    # is 1/sqrt(photons landing in that effective area). Allow 1.5x for texels at chart
    # borders, whose neighbourhood is cut by the chart edge.
    deposits = photons * rho / (1 - rho)
    texel_area = area[covered].mean()
    n_eff = deposits * gather_mod.effective_texels(radius, "EPANECHNIKOV") * texel_area / mesh_area
    predicted = 1 / math.sqrt(n_eff)
    measured = rgb[covered][:, 0].std() / rgb[covered][:, 0].mean()
    assert measured < 1.5 * predicted, (measured, predicted)
    assert np.isfinite(rgb).all()


# --------------------------------------------------------------------------------------
# Every light type against Cycles, same UV layout

def _principled_emitter(strength):
    """The same glowing quad, emitting through a Principled BSDF (black base colour)."""
    ob = make_emitter(strength)
    mat = bpy.data.materials.new("GlowPrincipled")
    tree = mat.node_tree
    out = next(n for n in tree.nodes if n.type == "OUTPUT_MATERIAL")
    bsdf = next((n for n in tree.nodes if n.type == "BSDF_PRINCIPLED"), None) or \
        tree.nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.inputs["Base Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    bsdf.inputs["Specular IOR Level"].default_value = 0.0
    bsdf.inputs["Emission Color"].default_value = (1.0, 0.8, 0.6, 1.0)
    bsdf.inputs["Emission Strength"].default_value = strength
    tree.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    ob.data.materials.clear()
    ob.data.materials.append(mat)
    return ob


LIGHT_CASES = {
    "point": lambda: make_light("POINT", location=(-0.3, -0.2, 1.4), power=200.0),
    "point_radius": lambda: make_light("POINT", location=(-0.3, -0.2, 1.4), power=200.0, radius=0.2),
    "spot_blend": lambda: make_light("SPOT", location=(-0.2, 0.0, 1.9), power=500.0,
                                     spot_size=math.radians(70), spot_blend=0.4),
    "area_square": lambda: make_light("AREA", location=(0.0, 0.0, 1.95), power=200.0, size=0.5),
    "area_rectangle": lambda: make_light("AREA", location=(0.0, 0.0, 1.95), power=200.0, size=0.6,
                                         shape="RECTANGLE", size_y=0.2),
    "area_disk": lambda: make_light("AREA", location=(0.0, 0.0, 1.95), power=200.0, size=0.5,
                                    shape="DISK"),
    "area_ellipse": lambda: make_light("AREA", location=(0.0, 0.0, 1.95), power=200.0, size=0.6,
                                       shape="ELLIPSE", size_y=0.3),
    "sun": lambda: make_light("SUN", power=3.0, rotation=(math.radians(35), 0, math.radians(20)),
                              angle=math.radians(5)),
    "emission": lambda: make_emitter(40.0),
    "principled_emission": lambda: _principled_emitter(40.0),
}


def unwrap_then_cycles(objects, res, pass_filter):
    """Build our lightmap UV layer, bake Cycles through it (before our bake: the baked
    emission would otherwise light Cycles' scene), then set the bake to reuse that exact
    layer (uv_source EXISTING), so both bakers see one UV layout."""
    configure(resolution=res, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    ref = cycles_bake(objects, "PhotonLightmap", res, res, samples=96,
                      pass_filter=pass_filter, diffuse_bounces=12, max_bounces=12)
    configure(uv_source="EXISTING")
    return ref


@pytest.mark.parametrize("case", sorted(LIGHT_CASES))
def test_light_type_matches_cycles(case):
    objects = closed_room(open_top=(case == "sun"))
    LIGHT_CASES[case]()
    res = 64
    ref, covered = unwrap_then_cycles(objects, res, ("INDIRECT",))
    configure(photons=300_000, kernel_radius=2, max_bounces=12, keep_debug_maps=True, seed=1)
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    ours, ids, area = lightmap_and_maps(objects[0])
    # Compare interior texels only: a texel cut by a chart edge is an area average for
    # us and a centre sample for Cycles. Interior: all 8 neighbours on the same chart,
    # the image's border counting as no chart (noise.interior_texels, the texels the
    # benchmark and the noise estimate compare too).
    full = (ids > 0) & covered
    interior = full & noise_mod.interior_texels(ids)
    ours_e, ref_e = area_total(ours, interior, area), area_total(ref, interior, area)
    # Total energy: both estimates average ~1e5 photons / ~2e5 Cycles paths over the
    # surface, so the Monte Carlo error of the totals is below 1 %; 3 % is the bound.
    lum = lambda a: a @ LUMINANCE
    diff = lum(ours[interior]) - lum(ref[interior])
    rel_rmse = math.sqrt(np.mean(diff ** 2)) / lum(ref[interior]).mean()
    print(f"{case}: energy ratio {ours_e[0] / ref_e[0]:.4f}, per-texel relative RMSE {rel_rmse:.3f}")
    np.testing.assert_allclose(ours_e, ref_e, rtol=0.03, err_msg=case)
    # Per texel: relative RMSE of the luminance over interior texels. Cycles at 96
    # samples has ~10-15 % noise per texel on this indirect-only scene, ours ~5 %; 25 %
    # bounds their sum with room, and a wrong light shape or direction gives > 40 %.
    assert rel_rmse < 0.25, (case, rel_rmse)


LAMP_RADIUS_CASES = {
    # (kind, Soft Falloff, height, lighting): r = 0.3, the lamp 0.4 m under the ceiling
    # (point) or 0.7 m over the floor (a 2-rad spot, blend 0.3, pointing down).
    "point_soft_indirect": ("POINT", True, 1.6, "INDIRECT"),
    "point_soft_full": ("POINT", True, 1.6, "FULL"),
    "point_sphere_indirect": ("POINT", False, 1.6, "INDIRECT"),
    "spot_soft_full": ("SPOT", True, 0.7, "FULL"),
}


@pytest.mark.parametrize("case", sorted(LAMP_RADIUS_CASES))
def test_a_lamp_with_a_radius_lights_the_room_as_cycles(case):
    """A point or spot light of radius 0.3 m close to a wall, with Soft Falloff (Blender's
    default: Cycles' disk facing each lit point, P cos / (4 pi (d^2 + r^2))) and without
    (a sphere: exactly the point light's irradiance outside it), against Cycles per
    texel. Neither lamp blocks light (Cycles' rays pass through it). Before (the radius
    baked as a sphere that absorbed bounced photons, the spot attenuated by its centre's
    direction; this test on the old code), energy / RMSE / the ceiling within 0.6 m of
    the lamp: soft INDIRECT 0.946 / 10.3 % / 0.845, soft FULL 1.043 / 19.1 % / 1.237,
    the sphere INDIRECT 0.838 / 19.0 % / 0.753, the spot FULL 1.025 / 35.7 % / 0.714.
    After: 0.996-1.001, 3.5-10.0 %, 1.000-1.021. Bounds: energy within 2.5 % (both totals'
    Monte Carlo error below 1 %), the ceiling near the lamp within 6 % (26 interior
    texels of ~7 % noise each: ~1.5 % on their mean), RMSE below 15 % (Cycles' own noise
    at 128 samples is most of the 7-10 % here)."""
    kind, soft, z, lighting = LAMP_RADIUS_CASES[case]
    objects = closed_room()
    if kind == "POINT":
        lamp = make_light("POINT", location=(-0.3, -0.2, z), power=200.0, radius=0.3)
    else:
        lamp = make_light("SPOT", location=(-0.3, -0.2, z), power=400.0, radius=0.3,
                          spot_size=2.0, spot_blend=0.3)
    lamp.data.use_soft_falloff = soft
    refs, _ = cycles_then_ours(objects, 48, lighting)
    ref, covered = refs["Room"]
    ratio, rel_rmse, _ = room_agreement(objects[0], ref, covered)
    ours, ids, area = lightmap_and_maps(objects[0])
    position = texel_positions(objects[0])
    near = ((ids > 0) & covered & noise_mod.interior_texels(ids) & (position[..., 2] > 1.99)
            & (np.hypot(position[..., 0] + 0.3, position[..., 1] + 0.2) < 0.6))
    ceiling, _ = cycles_agreement(ours, ref, near, area)
    print(f"{case}: energy ratio {ratio:.4f}, RMSE {rel_rmse:.3f}, the ceiling near the "
          f"lamp {ceiling:.4f} ({int(near.sum())} texels)")
    assert ratio == pytest.approx(1.0, abs=0.025), case
    assert ceiling == pytest.approx(1.0, abs=0.06), case
    assert rel_rmse < 0.15, case


@pytest.mark.parametrize("lighting", ["INDIRECT", "FULL"])
def test_a_light_that_casts_no_shadows_lights_through_everything_as_cycles(lighting):
    """Light > Shadow off: Cycles' shadow rays from the light are never blocked, so it
    lights every surface as if nothing stood in the way (the box casts no shadow, the
    walls behind it are lit, and so is all they reflect). The photons of such a light are
    repeated from just past every surface their line crosses
    (photon_tracing._first_lines), and the direct term casts no shadow rays for it.
    A point light right over the box, against Cycles per texel (the floor under the box
    left out: never seen). Before (the light blocked as usual, with a warning; this test
    on the old code), energy / RMSE / where the box's shadow would fall: INDIRECT 0.915 /
    14.7 % / 0.753, FULL 0.906 / 22.4 % / 0.330. After: 0.996 / 10.1 % / 0.988, 0.999 /
    5.3 % / 0.996. Bounds: energy within 2.5 % (both totals' Monte Carlo error below
    1 %), RMSE below 15 % (Cycles' own noise at 128 samples ~7-10 %), and the 34 texels
    where the box's shadow would fall within 5 % of Cycles (~2 % noise on their mean)."""
    objects = closed_room()
    lamp = make_light("POINT", location=(0.2, 0.3, 0.9), power=200.0)
    lamp.data.use_shadow = False
    refs, job = cycles_then_ours(objects, 48, lighting)
    ref, covered = refs["Room"]
    assert not any("Shadow" in w for w in job.report.warnings), job.report.warnings
    ratio, rel_rmse, _ = room_agreement(objects[0], ref, covered)
    ours, ids, area = lightmap_and_maps(objects[0])
    position = texel_positions(objects[0])
    # The texels the box would shadow (their line to the lamp crosses it: a slab test
    # against the box [0.1, 0.7] x [0, 0.6] x [0, 0.6]), the floor under it left out.
    to = np.array([0.2, 0.3, 0.9]) - position
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (np.array([0.1, 0.0, 0.0]) - position) / to
        t1 = (np.array([0.7, 0.6, 0.6]) - position) / to
    near = np.nanmax(np.minimum(t0, t1), axis=-1)
    far = np.nanmin(np.maximum(t0, t1), axis=-1)
    under = ((position[..., 0] > 0.08) & (position[..., 0] < 0.72) & (position[..., 1] > -0.02)
             & (position[..., 1] < 0.62) & (position[..., 2] < 0.01))
    beside = ((ids > 0) & covered & noise_mod.interior_texels(ids) & ~under
              & (near < far) & (far > 0.02) & (near < 0.98))
    shadow_side, _ = cycles_agreement(ours, ref, beside, area)
    print(f"no shadows, {lighting}: energy ratio {ratio:.4f}, RMSE {rel_rmse:.3f}, where the "
          f"box's shadow would fall {shadow_side:.4f} ({int(beside.sum())} texels)")
    assert ratio == pytest.approx(1.0, abs=0.025)
    assert rel_rmse < 0.15
    assert shadow_side == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("kind", ["translucent", "mix"])
def test_a_lamp_inside_a_translucent_shade_lights_the_room_as_cycles(kind):
    """A point light inside the room's block, whose material is a Translucent BSDF (0.7)
    or a Mix Shader of a Diffuse (0.6) and a Translucent (0.8) BSDF at 0.5 (a lampshade,
    a curtain, a leaf): Cycles sends the Translucent share of each bounce through,
    diffusely into the far side, so the room is lit through the block. The photons do
    the same (TraceScene.tri_translucent: albedo_nodes.translucent_share of the bounce
    goes on into the far hemisphere). Against Cycles' INDIRECT bake of the room (the
    floor under the block left out): energy within 3 % and RMSE below 20 % (Cycles' own
    noise at 256 samples ~10 %): measured 0.996 / 0.990, 13 / 16 %. The block stands 5 cm
    off the floor: resting on it, its bottom face is the floor's coincident twin, where
    the light it sends down goes one way in Cycles and another here (+8 % and +12 %, the
    floor under it left out of the comparison). Before, the Translucent BSDF was a
    diffuse reflector (with a warning, and in a Mix its share reflected too): the light
    stayed in the block (this test on the old code: energy 0.000 of Cycles)."""
    objects = closed_room()
    block = objects[1]
    if kind == "translucent":
        mat, node = shader_material("Shade", "ShaderNodeBsdfTranslucent")
        node.inputs["Color"].default_value = (0.7, 0.7, 0.7, 1.0)
    else:
        mat, mix = shader_material("Shade", "ShaderNodeMixShader")
        tree = mat.node_tree
        diffuse = tree.nodes.new("ShaderNodeBsdfDiffuse")
        diffuse.inputs["Color"].default_value = (0.6, 0.6, 0.6, 1.0)
        translucent = tree.nodes.new("ShaderNodeBsdfTranslucent")
        translucent.inputs["Color"].default_value = (0.8, 0.8, 0.8, 1.0)
        mix.inputs["Fac"].default_value = 0.5
        tree.links.new(diffuse.outputs[0], mix.inputs[1])
        tree.links.new(translucent.outputs[0], mix.inputs[2])
    block.data.materials.clear()
    block.data.materials.append(mat)
    block.location.z = 0.05  # off the floor: its bottom face is not the floor's twin
    make_light("POINT", location=(0.4, 0.3, 0.35), power=200.0)
    refs, job = cycles_then_ours(objects, 48, "INDIRECT", samples=256)
    ref, covered = refs["Room"]
    assert not any("Shade" in w for w in job.report.warnings), job.report.warnings
    ratio, rel_rmse, _ = room_agreement(objects[0], ref, covered)
    print(f"{kind} shade: energy ratio {ratio:.4f}, RMSE {rel_rmse:.3f}")
    assert ratio == pytest.approx(1.0, abs=0.03)
    assert rel_rmse < 0.20


def test_the_direct_term_next_to_an_emitter_samples_where_it_is_noisy():
    """FULL lighting's direct term next to an emitting panel (0.3 m, strength 10, 0.3 m
    under the ceiling, both sides emitting) at the default 16 samples, against Cycles'
    DIRECT bake of 512 samples: each texel takes two estimates of 8 samples, and where
    they differ by more than 6 % of their mean, 128 samples of its own
    (photon_tracing._adaptive). The ceiling over the panel (19 texels): RMSE below 10 %
    and its mean within 5 % (measured 6.6 % and 1.028; 16 plain samples, this test on
    the old code: 15.7 % and 0.918); the whole room's direct energy within 2 % (1.009)."""
    import bmesh

    from photon_gather.engine import bake_gather

    objects = closed_room()
    mat, em = shader_material("Panel", "ShaderNodeEmission")
    em.inputs["Strength"].default_value = 10.0
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.3)
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    bmesh.ops.translate(bm, vec=(-0.3, -0.2, 1.7), verts=bm.verts)
    scenes._object_from_bmesh("Panel", bm, mat)
    configure(resolution=48, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    direct_ref, covered = cycles_bake([objects[0]], "PhotonLightmap", 48, 48, samples=512,
                                      pass_filter=("DIRECT",), diffuse_bounces=12,
                                      max_bounces=12)
    # Only the direct term is compared: few photons.
    configure(uv_source="EXISTING", photons=20_000, keep_debug_maps=True, lighting="FULL",
              direct_samples=16, seed=1)
    select_only(objects)
    job = run_job(objects=objects)
    ours, ids, area = lightmap_and_maps(objects[0])
    direct = bake_gather.scatter(job.engine.groups[0]) / math.pi
    position = texel_positions(objects[0])
    compared = (ids > 0) & covered & noise_mod.interior_texels(ids)
    near = compared & (position[..., 2] > 1.99) & \
        (np.hypot(position[..., 0] + 0.3, position[..., 1] + 0.2) < 0.5)
    level, rmse = cycles_agreement(direct, direct_ref, near, area)
    room, _ = cycles_agreement(direct, direct_ref, compared, area)
    print(f"direct term over the panel: {level:.4f}, RMSE {rmse:.3f} ({int(near.sum())} "
          f"texels); the room's direct energy {room:.4f}")
    assert near.sum() >= 12
    assert rmse < 0.10
    assert level == pytest.approx(1.0, abs=0.05)
    assert room == pytest.approx(1.0, abs=0.02)


def test_full_lighting_matches_cycles_direct_plus_indirect():
    objects = closed_room()
    make_light("AREA", location=(0.0, 0.0, 1.95), power=200.0, size=0.5)
    res = 64
    ref, covered = unwrap_then_cycles(objects, res, ("DIRECT", "INDIRECT"))
    # Same reasoning as the INDIRECT comparison: < 1 % noise on the totals.
    bake_and_compare_totals(objects, ref, covered, photons=200_000, lighting="FULL",
                            direct_samples=16, seed=2)


@pytest.mark.parametrize("lighting", ["INDIRECT", "FULL"])
def test_a_spread_light_matches_cycles_texel_by_texel(lighting):
    """An area light of spread 40 degrees over the room (Cycles' soft-box profile,
    1 - tan / tan h, emitting its full power), per texel against Cycles: the photons
    leave in that profile (INDIRECT) and the direct term sees it (FULL). Baked as a
    plain 180-degree emitter (tried by hand): INDIRECT energy 0.944, RMSE 34.9 %; FULL
    RMSE 205 % (the light spread over the walls, which the cone misses)."""
    objects = closed_room()
    make_light("AREA", location=(0.0, 0.0, 1.95), power=200.0, size=0.4,
               spread=math.radians(40))
    res = 64
    configure(resolution=res, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    passes = ("DIRECT", "INDIRECT") if lighting == "FULL" else ("INDIRECT",)
    ref, covered = cycles_bake(objects, "PhotonLightmap", res, res, samples=384,
                               pass_filter=passes, diffuse_bounces=12, max_bounces=12)
    configure(uv_source="EXISTING", photons=300_000, kernel_radius=2, max_bounces=12,
              keep_debug_maps=True, lighting=lighting, direct_samples=256, seed=4)
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    ratio, rel_rmse, _ = room_agreement(objects[0], ref, covered)
    print(f"spread 40, {lighting}: energy ratio {ratio:.4f}, per-texel relative RMSE "
          f"{rel_rmse:.3f}")
    # Totals within 3 % (both estimates' Monte Carlo error below 1 %, as the light
    # cases). Per texel below 22 %: measured 17.7 % (INDIRECT) and 9.6 % (FULL), nearly
    # all Cycles' own noise (two 384-sample INDIRECT bakes differ by 16.0 % per bake:
    # the spread makes its light sampling noisy), against 35 % / 205 % for the plain
    # emitter; the RMSE over ~3,000 texels is itself good to ~1.5 % of its value.
    assert ratio == pytest.approx(1.0, abs=0.03)
    assert rel_rmse < 0.22, rel_rmse


def test_a_mirrored_room_matches_cycles():
    """The closed room mirrored in x (scale -1 on the room and the block, the light
    moved with them) against Cycles' bake of the same mirrored objects: Blender and the
    bake flip a mirrored object's winding, so the inside stays the lit side. Energy
    within 3 %, RMSE below 20 % (Cycles' 256-sample noise, as the procedural-wall case).
    Before the flip the room baked black."""
    from support.daylight import unwrap_then_cycles

    objects = closed_room()
    for ob in objects:
        ob.scale = (-1.0, 1.0, 1.0)
    make_light("POINT", location=(0.3, -0.2, 1.6), power=200.0)
    ref, covered = unwrap_then_cycles(objects, 64, 256)
    configure(photons=400_000, keep_debug_maps=True, seed=3)
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    ratio, rel_rmse, compared = room_agreement(objects[0], ref, covered, block_x=(-0.72, -0.08))
    print(f"mirrored room: energy ratio {ratio:.4f}, per-texel relative RMSE {rel_rmse:.3f}")
    assert compared > 1000
    assert ratio == pytest.approx(1.0, abs=0.03)
    assert rel_rmse < 0.20, rel_rmse


def bake_and_compare_totals(objects, ref, covered, **settings):
    """Bake (kernel radius 2, 12 bounces) and compare the light of the covered texels
    (area-weighted totals) with the Cycles reference ``ref``: within 3 %."""
    configure(kernel_radius=2, max_bounces=12, keep_debug_maps=True, **settings)
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    ours, ids, area = lightmap_and_maps(objects[0])
    full = (ids > 0) & covered
    np.testing.assert_allclose(area_total(ours, full, area), area_total(ref, full, area),
                               rtol=0.03)


# --------------------------------------------------------------------------------------
# Product behaviour: re-bake, clear, cancel, failure, only what is needed

def test_rebake_reuses_nodes_images_and_uvs_and_is_reproducible():
    objects = small_scene()
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    first = file_state()
    pixels = images_mod.read_pixels(objects[0].photon_gather.lightmap).copy()
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    assert file_state() == first
    # Same seed, same scene, same settings: the same lightmap, bit for bit.
    np.testing.assert_array_equal(images_mod.read_pixels(objects[0].photon_gather.lightmap), pixels)


def test_clear_restores_materials_exactly():
    objects = small_scene()
    before = {m.name: material_mod.snapshot_material(m) for m in bpy.data.materials}
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    assert {m.name: material_mod.snapshot_material(m) for m in bpy.data.materials} != before
    assert bpy.ops.photon_gather.clear() == {"FINISHED"}
    assert {m.name: material_mod.snapshot_material(m) for m in bpy.data.materials} == before
    assert all(ob.photon_gather.lightmap is None for ob in objects)


@pytest.mark.parametrize("cancel_after", [1, 2, 3, 5])
def test_cancel_at_any_stage_changes_nothing(cancel_after):
    small_scene()
    before = file_state()
    calls = [0]

    def should_cancel():
        calls[0] += 1
        return calls[0] >= cancel_after

    settings = to_settings(bpy.context.scene.photon_gather)
    job = pipeline.BakeJob(bpy.context, settings, should_cancel=should_cancel)
    with pytest.raises(BakeCancelled):
        job.run()
    assert file_state() == before


def test_cancel_after_rebake_keeps_the_previous_bake():
    small_scene()
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    before = file_state()
    job = pipeline.BakeJob(bpy.context, to_settings(bpy.context.scene.photon_gather,
                                                    photons=10_000),
                           should_cancel=lambda: True)
    with pytest.raises(BakeCancelled):
        job.run()
    assert file_state() == before


def test_failure_while_writing_changes_nothing(monkeypatch):
    small_scene()
    bpy.context.scene.photon_gather.atlas = "OBJECT"
    before = file_state()
    calls = [0]
    real_save = images_mod.save_lightmap

    def failing_save(image, directory):
        calls[0] += 1
        if calls[0] == 2:  # the first image is already written: the rollback must undo it
            raise BakeError("disk full (simulated)")
        return real_save(image, directory)

    monkeypatch.setattr(images_mod, "save_lightmap", failing_save)
    # The operator reports the error (bpy.ops raises it as RuntimeError) and cancels.
    with pytest.raises(RuntimeError, match="disk full"):
        bpy.ops.photon_gather.bake()
    assert file_state() == before


def test_report_names_what_was_skipped():
    objects = small_scene()
    dark = make_light("POINT", location=(0.5, 0.5, 1.0), power=0.0)
    dark.name = "DarkLamp"
    empty = bpy.data.objects.new("NoFaces", bpy.data.meshes.new("NoFaces"))
    bpy.context.scene.collection.objects.link(empty)
    select_only(objects + [empty])
    job = pipeline.BakeJob(bpy.context, to_settings(bpy.context.scene.photon_gather))
    report = job.run()
    skipped = " ".join(report.skipped)
    assert "DarkLamp" in skipped and "emits no power" in skipped
    assert "NoFaces" in skipped
    assert "direct term" in skipped
    assert report.objects == 2 and report.images == 1


# --------------------------------------------------------------------------------------
# Bad input: a clear message, nothing changed

def test_nothing_selected():
    small_scene()
    for ob in bpy.context.view_layer.objects:
        ob.select_set(False)
    assert "select one or more mesh objects" in bake_error()


def test_no_light_in_scene():
    objects = closed_room()
    select_only(objects)
    assert "no light to bake" in bake_error()


def test_missing_existing_uv_layer_names_the_object():
    small_scene()
    message = bake_error(uv_source="EXISTING", uv_map="NoSuchLayer")
    assert "Room" in message and "NoSuchLayer" in message


def test_nan_coordinates_name_the_object():
    objects = small_scene()
    objects[1].data.vertices[0].co = (float("nan"), 0.0, 0.0)
    assert "'Block'" in bake_error() and "NaN" in bake_error()


def test_degenerate_triangles_and_no_material_still_bake():
    objects = small_scene()
    mesh = bpy.data.meshes.new("Sliver")
    mesh.from_pydata([(0, 0, 0.5), (0.5, 0, 0.5), (0.25, 0, 0.5), (0, 0.5, 0.5)], [],
                     [(0, 1, 2), (0, 1, 3)])  # the first triangle has zero area
    sliver = bpy.data.objects.new("Sliver", mesh)
    bpy.context.scene.collection.objects.link(sliver)
    select_only(objects + [sliver])
    report = pipeline.BakeJob(bpy.context, to_settings(bpy.context.scene.photon_gather)).run()
    assert any("Sliver" in w and "no material" in w for w in report.warnings)
    pixels = images_mod.read_pixels(sliver.photon_gather.lightmap)
    assert np.isfinite(pixels).all()


# --------------------------------------------------------------------------------------
# Batch

def test_batch_command_bakes_a_saved_blend(tmp_path):
    small_scene()
    blend = tmp_path / "room.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, str(ROOT / "batch.py"), str(blend), "bake",
                           "--photons", "20000", "--resolution", "32", "--output", str(out),
                           "--bake-until", "NOISE", "--target-noise", "0.001"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (out / "room_baked.blend").is_file()
    exrs = list(out.glob("*.exr"))
    assert len(exrs) == 1 and exrs[0].stat().st_size > 0
    assert "Baked 2 objects" in proc.stdout
    # The quality options reach the bake: 0.1 % is out of reach of 20,000 photons, and
    # the bake says so and what it measured.
    assert "warning: Target noise 0.1% not reached" in proc.stdout
    assert "noise ~" in proc.stdout


def test_batch_command_fails_with_one_line(tmp_path):
    small_scene()
    blend = tmp_path / "room.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    proc = subprocess.run([sys.executable, str(ROOT / "batch.py"), str(blend), "bake",
                           "--objects", "Nope"], capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    errors = [l for l in proc.stderr.splitlines() if l.startswith("photon_gather: error")]
    assert errors == ["photon_gather: error: There is no object 'Nope' in the file"]


def test_preview_bakes_fewer_photons_at_half_resolution():
    objects = small_scene()
    configure(photons=40_000, resolution=64)
    assert bpy.ops.photon_gather.bake(preview=True) == {"FINISHED"}
    image = objects[0].photon_gather.lightmap
    assert tuple(image.size) == (32, 32)


def test_baked_emission_does_not_relight_cycles():
    """The lightmap emission is for camera rays only: a Cycles bake of the scene after our
    bake equals the one before (same seed, same samples), so renders don't count the
    baked light twice."""
    objects = small_scene()
    configure(resolution=32)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    before, covered = cycles_bake(objects, "PhotonLightmap", 32, 32, samples=16,
                                  pass_filter=("DIRECT", "INDIRECT"))
    configure(uv_source="EXISTING")
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    after, _ = cycles_bake(objects, "PhotonLightmap", 32, 32, samples=16,
                           pass_filter=("DIRECT", "INDIRECT"))
    # Same seed and sampling: without re-emission the two agree to float noise; with it
    # the level rises by the baked indirect share (~50 % here).
    np.testing.assert_allclose(after[covered].mean(), before[covered].mean(), rtol=1e-3)


def textured_block_scene():
    """The closed room with a block whose albedo is an image texture: left half 0.9,
    right half 0.05 (sRGB 8-bit image, so the sRGB decoding is exercised too)."""
    objects = closed_room()
    block = objects[1]
    mesh = block.data
    uv = mesh.uv_layers.new(name="TexUV")
    # Project the block's UVs from world x: its left half (x < 0.4) samples the bright
    # texel, its right half the dark one.
    coords = np.array([mesh.vertices[l.vertex_index].co[:] for l in mesh.loops])
    uv.uv.foreach_set("vector", np.stack([(coords[:, 0] - 0.1) / 0.6, np.full(len(coords), 0.5)],
                                         axis=1).astype(np.float32).ravel())
    image = bpy.data.images.new("Checker", 2, 1, alpha=True)
    image.colorspace_settings.name = "sRGB"
    srgb = lambda c: 1.055 * c ** (1 / 2.4) - 0.055
    image.pixels.foreach_set(np.array([srgb(0.9)] * 3 + [1] + [srgb(0.05)] * 3 + [1],
                                      dtype=np.float32))
    image.pack()
    tree = block.active_material.node_tree
    bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    tex = tree.nodes.new("ShaderNodeTexImage")
    tex.image = image
    tex.interpolation = "Closest"
    uvnode = tree.nodes.new("ShaderNodeUVMap")
    uvnode.uv_map = "TexUV"
    tree.links.new(uvnode.outputs["UV"], tex.inputs["Vector"])
    tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    return objects


def test_image_texture_albedo_matches_cycles():
    objects = textured_block_scene()
    make_light("POINT", location=(0.4, -0.6, 1.0), power=200.0)  # the block's sides differ
    res = 64
    ref, covered = unwrap_then_cycles(objects, res, ("INDIRECT",))
    # Measured: ignoring the texture moves the total by 12 %, reading the sRGB texels as
    # linear by 3.4 %; sampled right it agrees within the same 3 % as the other Cycles
    # comparisons (< 1 % noise on the totals).
    bake_and_compare_totals(objects, ref, covered, photons=300_000, seed=4)


def test_existing_layer_problems_are_warned_with_the_object_name():
    objects = small_scene()
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    layer = objects[0].data.uv_layers["PhotonLightmap"]
    layer.uv[0].vector = (1.5, 0.5)  # one corner outside [0, 1]
    report = pipeline.BakeJob(bpy.context, to_settings(bpy.context.scene.photon_gather,
                                                       uv_source="EXISTING")).run()
    assert any("'Room'" in w and "outside [0, 1]" in w for w in report.warnings), report.warnings
    assert not any("'Block'" in w for w in report.warnings)


def test_generated_charts_keep_the_gather_radius_apart():
    """Chart padding >= kernel radius + 1 texel: no kernel reaches another chart."""
    objects = small_scene()
    configure(kernel_radius=3, resolution=64, keep_debug_maps=True)
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    _, ids, _ = lightmap_and_maps(objects[0])
    ids = ids.astype(np.int64)
    r = 3
    for dy in range(-r - 1, r + 2):
        for dx in range(-r - 1, r + 2):
            shifted = np.full_like(ids, 0)
            ys = slice(max(dy, 0), ids.shape[0] + min(dy, 0))
            yd = slice(max(-dy, 0), ids.shape[0] + min(-dy, 0))
            xs = slice(max(dx, 0), ids.shape[1] + min(dx, 0))
            xd = slice(max(-dx, 0), ids.shape[1] + min(-dx, 0))
            shifted[yd, xd] = ids[ys, xs]
            clash = (ids > 0) & (shifted > 0) & (shifted != ids)
            assert not clash.any(), (dx, dy)


def test_automatic_radius_follows_the_photon_density():
    """Fewer photons per texel, a wider kernel; the padding follows it (no kernel reaches
    another chart), and the chosen radius meets the noise rule of gather.auto_radius."""
    radii = {}
    res = 64
    # gather.bake_radius caps the radius at (resolution - 1) // 8 texels, so that the
    # chart padding it needs fits the atlas: at 64^2 the widest radius is 7, and a count
    # too small for the noise rule even at that radius (5,000 photons here) gets the cap.
    cap = max(1, (res - 1) // 8)
    for photons in (5_000, 50_000, 2_000_000):
        objects = small_scene()
        # The paper's gather (LOOP): one automatic radius for the bake.
        configure(photons=photons, resolution=res, auto_kernel=True, target_noise=0.05,
                  gather_method="LOOP")
        report = pipeline.BakeJob(bpy.context, to_settings(bpy.context.scene.photon_gather)).run()
        radii[photons] = report.kernel_radius
        assert "(automatic)" in report.summary()
        ppt = photons / (res * res * gather_mod.ATLAS_FILL)
        n = report.kernel_radius
        assert n <= cap
        assert ppt * gather_mod.effective_texels(n, "EPANECHNIKOV") >= 1 / 0.05 ** 2 or n == cap
        if n > 1:
            assert ppt * gather_mod.effective_texels(n - 1, "EPANECHNIKOV") < 1 / 0.05 ** 2
        scenes.reset()
    assert radii[5_000] > radii[50_000] > radii[2_000_000] >= 1, radii
