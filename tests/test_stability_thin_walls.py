"""Stability, thin walls: a single-sided plane between a lit and a dark room. No photon
crosses it, and the gather does not pull the lit side's photons into the dark room: the
rooms' surfaces are separate charts (surface id), and the wall's own texels differ in
normal from the floors'. A floor that runs continuously under the wall is one chart, so
the texture-space gather blurs across the wall within its N-texel kernel only; that
limit is measured and recorded (the paper's estimator has no visibility test)."""
import bmesh
import bpy
import numpy as np
import pytest

from photon_gather.operators import images as images_mod
from devkit import scenes
from support.bake_helpers import configure, make_light, run_job, select_only
from support.stability_record import fmt, record

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def room(name, x0, x1, skip_side, mat):
    """An open box x0..x1 x -1..1 x 0..2, normals inward, without its face at x = skip_side."""
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bmesh.ops.scale(bm, vec=(x1 - x0, 2.0, 2.0), verts=bm.verts)
    bmesh.ops.translate(bm, vec=((x0 + x1) / 2, 0, 1), verts=bm.verts)
    bm.normal_update()
    sign = 1 if skip_side > (x0 + x1) / 2 else -1
    bmesh.ops.delete(bm, geom=[f for f in bm.faces if f.normal.x * sign > 0.5], context="FACES")
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    return scenes._object_from_bmesh(name, bm, mat)


def wall():
    """Single-sided plane at x = 0 facing +x (the lit room), slightly larger than the
    rooms' opening so its edges meet the floor and ceiling without a crack."""
    bm = bmesh.new()
    verts = [bm.verts.new(c) for c in [(0, -1, 0), (0, 1, 0), (0, 1, 2), (0, -1, 2)]]
    face = bm.faces.new(verts)
    bm.normal_update()
    if face.normal.x < 0:
        bmesh.ops.reverse_faces(bm, faces=[face])
    return scenes._object_from_bmesh("Wall", bm, scenes.make_material("WallMat", 0.7))


@pytest.mark.parametrize("lighting", ["INDIRECT", "FULL"])
def test_dark_room_gets_nothing_through_a_single_sided_wall(lighting):
    mat = scenes.make_material("RoomMat", 0.7)
    lit = room("LitRoom", 0.0, 2.0, 0.0, mat)
    dark = room("DarkRoom", -2.0, 0.0, 0.0, mat)
    w = wall()
    make_light("POINT", location=(1.0, 0.0, 1.0), power=200.0)
    configure(photons=60_000, resolution=64, kernel_radius=2, lighting=lighting, direct_samples=4,
              keep_debug_maps=True)
    select_only([lit, dark, w])
    job = run_job()
    group = job.groups[0]
    dark_flux = float(group.flux[np.isin(group.maps.surface_id, np.unique(group.chart_ids[1]))].sum())
    lit_rgb = images_mod.read_pixels(lit.photon_gather.lightmap)[..., :3]
    sid = group.maps.surface_id
    dark_texels = np.isin(sid, np.unique(group.chart_ids[1]))
    dark_level = float(group.irradiance[dark_texels].max())
    ok = dark_flux == 0 and dark_level == 0 and lit_rgb.max() > 0
    assert record(f"single-sided wall, separate rooms ({lighting.lower()})", "no photon and no "
                  "gathered light in the dark room", "exact 0",
                  f"dark photon flux {fmt(dark_flux)}, dark max E {fmt(dark_level)}", ok), \
        (dark_flux, dark_level)


def test_continuous_floor_blurs_only_within_the_kernel():
    """One floor object spanning both rooms under the wall: no photon lands on its dark
    half, and the gather reaches across the wall at most N texels (then exact zero)."""
    mat = scenes.make_material("RoomMat", 0.7)
    lit = room("LitRoom", 0.0, 2.0, 0.0, mat)
    dark = room("DarkRoom", -2.0, 0.0, 0.0, mat)
    for ob in (lit, dark):  # drop both floors; one shared floor instead
        bm = bmesh.new()
        bm.from_mesh(ob.data)
        bmesh.ops.delete(bm, geom=[f for f in bm.faces if f.normal.z > 0.5], context="FACES")
        bm.to_mesh(ob.data)
        bm.free()
    bm = bmesh.new()
    verts = [bm.verts.new(c) for c in [(-2, -1, 0), (2, -1, 0), (2, 1, 0), (-2, 1, 0)]]
    bm.faces.new(verts)
    floor = scenes._object_from_bmesh("Floor", bm, mat)
    w = wall()
    make_light("POINT", location=(1.0, 0.0, 1.0), power=200.0)
    radius = 2
    configure(photons=60_000, resolution=64, kernel_radius=radius)
    select_only([lit, dark, floor, w])
    job = run_job()
    group = job.groups[0]
    k = [r.name for r in group.records].index("Floor")
    maps = group.maps
    on_floor = np.isin(maps.surface_id, np.unique(group.chart_ids[k]))
    x = maps.position[..., 0]
    texel = float(np.sqrt(np.median(maps.area[on_floor])))
    photons_dark = float(group.flux[on_floor & (x < -0.5 * texel)].sum())
    lit_e = group.irradiance[..., 0]
    far_dark = on_floor & (x < -(radius + 1.5) * texel)
    near_dark = on_floor & (x < 0) & ~far_dark
    far = float(lit_e[far_dark].max())
    near = float(lit_e[near_dark].max() / lit_e[on_floor & (x > 0)].mean())
    ok = photons_dark == 0 and far == 0
    assert record("continuous floor under the wall", "no photon on the dark half; gathered "
                  f"light reaches at most N = {radius} texels past the wall", "exact 0 beyond N",
                  f"dark-half photons {fmt(photons_dark)}, beyond N {fmt(far)}, within N up to "
                  f"{fmt(100 * near)} % of the lit mean (known limit)", ok), (photons_dark, far, near)
