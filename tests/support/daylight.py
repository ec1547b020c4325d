"""Daylight scenes and helpers shared by tests/test_world_light.py and
tests/test_stability_daylight.py (issue 10): a room with a window, portals, a World of a
colour or an HDRI, first-hit fluxes, Cycles comparisons."""
import math

import bmesh
import bpy
import numpy as np

from photon_gather.engine import noise as noise_mod
from photon_gather.engine import photon_tracing
from photon_gather.engine.lights import LUMINANCE
from devkit import scenes
from devkit.scenes import set_world  # noqa: F401  (the tests' World)
from devkit.cycles_bake import cycles_bake
from support.bake_helpers import (area_total, configure, lightmap_and_maps, make_light,
                                  run_job, select_only)

WINDOW = 2.0 / 3.0  # side of the window: the middle cell of a 3 x 3 wall


# ------------------------------------------------------------------ scenes

def patch_hdri(u, v, size=(64, 32), patch=3, value=200.0, base=0.05):
    """An equirectangular map of ``base`` with a ``patch`` x ``patch`` pixel square of
    ``value`` centred on (u, v)."""
    w, h = size
    img = np.full((h, w, 3), base, dtype=np.float64)
    x, y = int(u * w), int(v * h)
    img[max(0, y - patch // 2):y + patch // 2 + 1, max(0, x - patch // 2):x + patch // 2 + 1] = value
    return img


def window_room(albedo=0.5, window=True):
    """A 2 m room (normals inward, the side Cycles bakes) whose +X wall is a 3 x 3 grid
    with the middle cell open (a window of WINDOW x WINDOW m at x = 1, centre z = 1), and
    a 0.6 m block inside, 5 cm above the floor (a face coplanar with the floor would
    catch the photons that meet the floor from below). With ``window`` False the room is closed."""
    mat = scenes.make_material("Room", albedo)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=2.0)
    bmesh.ops.delete(bm, geom=[f for f in bm.faces if f.normal.x > 0.5], context="FACES")
    grid = bmesh.ops.create_grid(bm, x_segments=3, y_segments=3, size=1.0)
    verts = grid["verts"]
    # The grid lies in z = 0 over [-1, 1]^2: turn it into the x = 1 wall.
    for v in verts:
        y, z = v.co.x, v.co.y
        v.co = (1.0, y, z)
    bm.faces.ensure_lookup_table()
    if window:
        centre = [f for f in bm.faces if abs(f.calc_center_median().x - 1) < 1e-6
                  and abs(f.calc_center_median().y) < 0.1 and abs(f.calc_center_median().z) < 0.1]
        bmesh.ops.delete(bm, geom=centre, context="FACES")
    bmesh.ops.remove_doubles(bm, verts=bm.verts, dist=1e-6)
    bm.normal_update()
    bmesh.ops.recalc_face_normals(bm, faces=bm.faces[:])
    # recalc makes them point out of the closed-ish volume; the room needs them inward.
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    bmesh.ops.translate(bm, vec=(0, 0, 1), verts=bm.verts)
    room = scenes._object_from_bmesh("Room", bm, mat)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=0.6)
    bmesh.ops.translate(bm, vec=(-0.3, 0.2, 0.35), verts=bm.verts)  # 5 cm off the floor
    block = scenes._object_from_bmesh("Block", bm, scenes.make_material("Block", 0.7))
    return [room, block]


def add_portal(size=WINDOW, x=1.0, facing_in=True, name="Portal"):
    """A square Cycles light portal over the window, its -Z (light direction) into the
    room (-X), or out of it with ``facing_in`` False."""
    ob = make_light("AREA", location=(x, 0.0, 1.0), power=1000.0, size=size,
                    rotation=(0.0, math.radians(90 if facing_in else -90), 0.0))
    ob.name = name
    ob.data.cycles.is_portal = True
    return ob


def open_scene():
    """An open 3 m ground plane with a 0.6 m block on 5 cm feet (no coplanar faces): the
    ground's indirect light is what the block reflects, the block's what the ground does."""
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=1.5)
    ground = scenes._object_from_bmesh("Ground", bm, scenes.make_material("Ground", 0.6))
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=0.6)
    bmesh.ops.translate(bm, vec=(0.2, -0.1, 0.35), verts=bm.verts)
    block = scenes._object_from_bmesh("Block", bm, scenes.make_material("Block", 0.7))
    return [ground, block]


def first_hit_flux(job, photons, seed=5):
    """(3,) the flux the daylight photons of ``job``'s scene deposit at their first hit
    (the front of a baked surface), traced again with the first hit stored."""
    res = photon_tracing.trace(job.tscene, [], [], photons, 1, seed, True,
                               daylight=job.engine.daylight, processes=2)
    return res.deposited_by_bounce[0], res


def unwrap_then_cycles(objects, res, samples, pass_filter=("INDIRECT",)):
    """Our lightmap UV layer, Cycles baked through it, then our bake set to reuse it."""
    configure(resolution=res, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    ref = cycles_bake(objects, "PhotonLightmap", res, res, samples=samples,
                      pass_filter=pass_filter, diffuse_bounces=12, max_bounces=12)
    configure(uv_source="EXISTING")
    return ref


def compare_with_cycles(objects, ref, covered, photons=300_000, seed=1, **settings):
    """Bake ours through the same layout; (energy ratio ours / Cycles over the interior
    texels, the per-texel relative RMSE, the job)."""
    configure(photons=photons, kernel_radius=2, max_bounces=12, keep_debug_maps=True,
              seed=seed, **settings)
    select_only(objects)
    job = run_job(objects=objects)
    ours, ids, area = lightmap_and_maps(objects[0])
    interior = (ids > 0) & covered & noise_mod.interior_texels(ids)
    ratio = (area_total(ours, interior, area) @ LUMINANCE) / (area_total(ref, interior, area) @ LUMINANCE)
    diff = ours[interior] @ LUMINANCE - ref[interior] @ LUMINANCE
    rel_rmse = math.sqrt(np.mean(diff ** 2)) / (ref[interior] @ LUMINANCE).mean()
    return float(ratio), rel_rmse, job


# ------------------------------------------------------------------ the convention
