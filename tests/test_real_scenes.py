"""Scenes users bring (issue 9): the two small Cornell boxes of ``$PHOTON_GATHER_DATA/scenes``
(made outside this project) baked at the default settings against Cycles' bake of the same
layout, and the fixes for what those scenes showed, each on a small scene built here."""
import importlib.util
import math
import os
import pathlib
import sys

import bmesh
import bpy
import numpy as np
import pytest

from photon_gather.engine.lights import LUMINANCE
from photon_gather.operators import images as images_mod
from devkit import scenes
from devkit.cycles_bake import cycles_bake
from support.bake_helpers import closed_room, configure, run_job, select_only

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _benchmark(name):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(name, module)
    spec.loader.exec_module(module)
    return sys.modules[name]


def _lamp_under_ceiling(gap, size=0.6, strength=20.0):
    """A Principled quad (base 0.78, emission ``strength``), ``size`` m square, facing
    down ``gap`` m under the closed room's ceiling (z = 2): the McGuire box's lamp."""
    mat = bpy.data.materials.new("Lamp")
    p = mat.node_tree.nodes["Principled BSDF"]
    p.inputs["Base Color"].default_value = (0.78, 0.78, 0.78, 1.0)
    p.inputs["Specular IOR Level"].default_value = 0.0
    p.inputs["Roughness"].default_value = 1.0
    p.inputs["Emission Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    p.inputs["Emission Strength"].default_value = strength
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=size / 2)
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])  # facing down
    bmesh.ops.translate(bm, vec=(0.0, 0.0, 2.0 - gap), verts=bm.verts)
    return scenes._object_from_bmesh("Lamp", bm, mat)


def test_ceiling_above_a_lamp_quad_is_valid_and_lit_as_cycles_bakes_it():
    """The McGuire box's lamp hangs 1 cm under the ceiling: its back (it emits from both
    sides) once made the ceiling above it look 'inside' (back faces all round) and the
    bake filled it from the darker ceiling around, 5 % short on the ceiling there.
    Now the back of an emitter is not an enclosure: the texels are valid and their light
    is what Cycles bakes."""
    room, block = closed_room(albedo=0.7)
    lamp = _lamp_under_ceiling(0.01)
    objects = [room, block]
    res = 128
    configure(resolution=res, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    a, cov = cycles_bake(objects, "PhotonLightmap", res, res, samples=128, seed=1)
    b, _ = cycles_bake(objects, "PhotonLightmap", res, res, samples=128, seed=2)
    job = run_job(photons=1_000_000, resolution=res, uv_source="EXISTING")
    group = job.groups[0]
    maps = group.maps
    ours = images_mod.read_pixels(room.photon_gather.lightmap)[..., :3].astype(float) @ LUMINANCE
    la, lb = a @ LUMINANCE, b @ LUMINANCE
    # Texels of the ceiling over the lamp, fully covered, 1 texel in from its edge
    # (texels ~4.5 cm at this resolution).
    pos = maps.position
    over = ((maps.coverage >= 0.999) & cov & (np.abs(pos[..., 2] - 2.0) < 1e-3)
            & (np.abs(pos[..., 0]) < 0.27) & (np.abs(pos[..., 1]) < 0.27))
    assert over.sum() >= 50
    assert group.valid[over].all(), "the ceiling above the lamp was marked invalid"
    ref = 0.5 * (la + lb)
    ratio = ours[over].sum() / ref[over].sum()
    # Standard error of the reference's sum from its halves; the photons' own noise at
    # 1M photons over these texels is of the same order (~1 %). 5 %: what the fill
    # from the surrounding ceiling cost (0.95 on the McGuire box's whole ceiling) lies
    # well outside; 3 sigma of the reference on top.
    sd = math.sqrt(np.sum(((la - lb)[over] / 2) ** 2)) / ref[over].sum()
    assert abs(ratio - 1.0) < 0.05 + 3 * sd, (ratio, sd)


def _energy_against_cycles(objects, res, photons, samples, where=None):
    """(ours / Cycles over the covered texels (those whose position p (H, W, 3) passes
    ``where(p)``), area weighted by the bake's texel areas; the reference's relative
    standard error from its two halves)."""
    configure(resolution=res, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    a, cov = cycles_bake(objects, "PhotonLightmap", res, res, samples=samples, seed=1)
    b, _ = cycles_bake(objects, "PhotonLightmap", res, res, samples=samples, seed=2)
    job = run_job(photons=photons, resolution=res, uv_source="EXISTING")
    maps = job.groups[0].maps
    ours = images_mod.read_pixels(objects[0].photon_gather.lightmap)[..., :3].astype(float)
    la, lb, lo = a @ LUMINANCE, b @ LUMINANCE, ours @ LUMINANCE
    m = cov & (maps.coverage >= 0.999) & job.groups[0].valid
    if where is not None:
        m &= where(maps.position)
    w = maps.area[m]
    ref = 0.5 * (la + lb)[m]
    sd = math.sqrt(np.sum((w * (la - lb)[m] / 2) ** 2)) / np.sum(w * ref)
    return float(np.sum(w * lo[m]) / np.sum(w * ref)), sd


def _coat(objects, roughness=0.5):
    """Blender's default dielectric coat (Specular IOR Level 0.5) on the objects'
    Principled materials, at ``roughness``."""
    for ob in objects:
        p = ob.material_slots[0].material.node_tree.nodes["Principled BSDF"]
        p.inputs["Specular IOR Level"].default_value = 0.5
        p.inputs["Roughness"].default_value = roughness
    return objects


def test_principled_coat_carries_its_light_as_in_cycles():
    """The Mitsuba scenes' importer (and Blender's default material) leaves every diffuse
    material at the Principled BSDF's Specular IOR Level 0.5, a dielectric coat: Cycles
    reflects E(mu) of the light arriving at mu off the coat and attenuates the base by
    the coat's albedo on the outgoing side, so a bright room gets more indirect light
    than its base colour alone gives (the Modern Hall baked 0.917 of Cycles' energy).
    The bounce albedo is now base (1 - E_avg) + E(mu) per hit (shaders._coat,
    photon_tracing._coated). A closed room lit by a point light from inside."""
    objects = _coat(closed_room(albedo=0.75))
    scenes.add_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    ratio, sd = _energy_against_cycles(objects, 64, 600_000, 64)
    # 2 %: the energy goal; 3 sigma of the reference on top. Measured 1.007;
    # the fold of every incidence into base (1 - E_avg) + E_avg 1.019, the base colour
    # alone 0.949.
    assert abs(ratio - 1.0) < 0.02 + 3 * sd, (ratio, sd)


def _window_room(albedo):
    """The closed room's 2 m cube without its box, the wall at x = -1 open from the
    floor up to z = 0.5 (a window slot), normals inward."""
    mat = scenes.make_material("Room", albedo)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=2.0)
    bmesh.ops.delete(bm, geom=[f for f in bm.faces if f.normal.x < -0.5], context="FACES")
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    wall = bm.faces.new([bm.verts.new(c) for c in
                         ((-1, -1, -0.5), (-1, 1, -0.5), (-1, 1, 1), (-1, -1, 1))])
    bm.normal_update()
    if wall.normal.x < 0:
        bmesh.ops.reverse_faces(bm, faces=[wall])
    bmesh.ops.translate(bm, vec=(0, 0, 1), verts=bm.verts)
    return scenes._object_from_bmesh("Room", bm, mat)


def test_principled_coat_at_grazing_incidence_as_in_cycles():
    """Light from the side: a sun 75 deg from the vertical through a window slot at the
    floor lands on the floor at 75 deg incidence, where the coat reflects twice its
    average (E(cos 75 deg) 0.118 against E_avg 0.060 at roughness 0.5); the far wall
    then gets the floor's light. The coat per incidence carries it as Cycles does; the fold
    into one albedo cannot (it gave 0.927, the base colour alone 0.859)."""
    room = _coat([_window_room(0.75)])
    sun = scenes.add_light("SUN", power=3.0, rotation=(0.0, math.radians(-75.0), 0.0))
    sun.data.angle = 0.0
    ratio, sd = _energy_against_cycles(room, 64, 600_000, 64)
    # 2 %: the energy goal; 3 sigma of the reference on top. Measured 0.994.
    assert abs(ratio - 1.0) < 0.02 + 3 * sd, (ratio, sd)


def test_a_face_coincident_with_a_wall_neither_traps_nor_loses_light():
    """The Mitsuba box's ceiling mesh has a second face, facing up, coincident with it
    over the luminaire. Cycles' rays end there (its bake of that ceiling is black
    although the luminaire's back emits onto it, and with that face deleted its room
    gets 1.4 % more light: README, Limits); the tracer's offset rays see one
    opaque ceiling. A closed room's ceiling, 1 x 1 m of it over a point light, doubled
    by such a face: the room's light is the plain room's. The same seed traces the same
    photons until they reach the doubled part, so the two differ only by the paths
    that hit it: 1 % is ~5 of the sum's standard errors at 300k photons (~0.2 %), while
    light ending there would cut the room's light far more (a black square 1 mm under
    that part of the ceiling, measured: 0.72 of the plain room's)."""
    def room_light():
        job = run_job(photons=300_000, resolution=48)
        maps = job.groups[0].maps
        ours = images_mod.read_pixels(room.photon_gather.lightmap)[..., :3].astype(float)
        keep = (maps.coverage >= 0.999) & job.groups[0].valid
        return float(np.sum((ours @ LUMINANCE)[keep] * maps.area[keep]) / maps.area[keep].sum())

    room, block = closed_room(albedo=0.75)
    scenes.add_light("POINT", location=(0.0, 0.0, 1.4), power=100.0)
    select_only([room, block])
    plain = room_light()
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.5)  # 1 x 1 m, facing +z
    bmesh.ops.translate(bm, vec=(0.0, 0.0, 2.0), verts=bm.verts)
    scenes._object_from_bmesh("Cover", bm, room.material_slots[0].material)
    select_only([room, block])
    doubled = room_light()
    assert doubled == pytest.approx(plain, rel=0.01), (doubled, plain)


def _pane(name, z_rot=0.0, **inputs):
    """A 1.8 x 1.8 m square facing x, through the closed room's middle (x = -0.2), of a
    Principled material with ``inputs`` set."""
    mat = bpy.data.materials.new(name)
    p = mat.node_tree.nodes["Principled BSDF"]
    for key, value in inputs.items():
        p.inputs[key].default_value = value
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.9)
    bmesh.ops.rotate(bm, verts=bm.verts, cent=(0, 0, 0),
                     matrix=__import__("mathutils").Matrix.Rotation(math.pi / 2, 3, "Y"))
    bmesh.ops.translate(bm, vec=(-0.2, 0.0, 1.0), verts=bm.verts)
    return scenes._object_from_bmesh(name, bm, mat)


def test_glass_lets_photons_through_as_in_cycles():
    """The Modern Hall's glass balustrade (Transmission 1): photons used to bounce off it
    as off a white diffuse wall. A pane through the middle of a closed room, the light on
    one side: the room's light against Cycles'. IOR 1: Cycles' glass is then exactly
    a pane that lets everything through, the tracer's model of transmission (no
    refraction, no Fresnel reflection)."""
    room, block = closed_room(albedo=0.6)
    _pane("Pane", **{"Transmission Weight": 1.0, "IOR": 1.0, "Roughness": 0.0,
                     "Base Color": (1, 1, 1, 1)})
    # An area light: Cycles' shadow rays stop at glass, so light crosses it only on
    # paths that hit the light, which a point light cannot be.
    scenes.add_light("AREA", location=(-0.6, -0.2, 1.6), power=100.0, size=0.5)
    # The far side of the pane, which only light through the glass reaches first (a
    # closed room keeps its total either way: a white pane only moves the light).
    job_ratio, sd = _energy_against_cycles([room, block], 64, 600_000, 256,
                                           where=lambda p: p[..., 0] > -0.1)
    # 2 %: the energy goal; 3 sigma of the reference on top. The pane as a
    # white diffuse wall (before) measured 0.16 here.
    assert abs(job_ratio - 1.0) < 0.02 + 3 * sd, (job_ratio, sd)


def test_metal_glass_and_alpha_are_named_in_the_warnings():
    """What the tracer does not model, or models simply, is said, naming the material;
    a constant Alpha is traced (engine/cutout.py) and needs no word."""
    room, block = closed_room(albedo=0.6)
    _pane("Chrome", **{"Metallic": 1.0, "Roughness": 0.2})
    _pane("Leaves", **{"Alpha": 0.5})
    _pane("Glass", **{"Transmission Weight": 1.0})
    scenes.add_light("POINT", location=(-0.6, -0.2, 1.4), power=100.0)
    select_only([room, block])
    job = run_job(photons=20_000, resolution=32)
    text = " ".join(str(w) for w in job.warnings)
    assert "Material 'Chrome' is metallic" in text, text
    assert "Leaves" not in text, text
    assert "Material 'Glass' transmits" in text, text


def _data_scene(key):
    data = os.environ.get("PHOTON_GATHER_DATA")
    folder = pathlib.Path(data) / "scenes" if data else None
    if folder is None or not (folder / key).is_dir():
        pytest.skip(f"the real scene '{key}' is not here: set PHOTON_GATHER_DATA to the "
                    "folder whose scenes/ holds it (outside data, not in the repository)")
    return folder


# Energy tolerance per scene. McGuire's MTL materials are Lambertian (Ks 0: Specular IOR
# Level 0), the tracer's model exactly: the 2 % goal. Mitsuba's importer leaves
# Blender's Principled coat (Specular IOR Level 0.5, roughness 1) on every material,
# which the bounce carries per incidence (shaders._coat); this box measured +2.9 %
# at 360^2 against 2 x 1024 samples (+0.3 % without the coat, which the closed rooms
# and the Modern Hall need): not the coat but Cycles' rays ending on the ceiling's
# second face, coincident with it over the luminaire (with that face deleted, in both
# bakes: 1.014; with an absorbing quad in the gap: 1.003; README, Limits). The scene is
# tested as given, so 3.5 %.
REAL_CORNELLS = [("cornell_box_mcguire", 168, 0.02), ("cornell_box_mitsuba", 184, 0.035)]


@pytest.mark.parametrize("key,res,tolerance", REAL_CORNELLS)
def test_real_cornell_box_at_the_defaults_against_cycles(key, res, tolerance, tmp_path):
    """The two Cornell boxes other people made (McGuire's OBJ + MTL with its lamp quad
    1 cm under the ceiling; Mitsuba's cbox, the Principled materials its XML gives),
    loaded with the data folder's own loader, baked at the defaults with only photons
    and resolution set (~64^2 per object), against Cycles' DIFFUSE / INDIRECT bake of
    the same layout: the energy over the compared texels (area weighted)."""
    folder = _data_scene(key)
    real_scenes = _benchmark("real_scenes")
    info = real_scenes.run_scene(dict(key=key, res=res, photons=[300_000], ref_spp=128),
                                 folder, tmp_path)
    bake = info["bakes"][0]
    # The scene's tolerance (above); 3 sigma of the 2 x 128-sample reference's sum on
    # top (info["energy_sd"], from its two halves). The photons' own noise in the sum
    # at 300k photons is ~0.2 % (the 300k and 1M bakes of benchmarks/real_scenes.py
    # agree to 0.2 %).
    assert abs(bake["energy"] - 1.0) < tolerance + 3 * info["energy_sd"], \
        (bake, info["energy_sd"])
    assert not bake["layout_mismatch"]
