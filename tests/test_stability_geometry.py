"""Stability, geometry: unusual meshes bake to finite, non-negative lightmaps with finite
area maps (or stop with a clear error naming the object): zero-area triangles, slivers,
duplicate vertices, n-gons, non-manifold edges, flipped normals, coplanar overlapping
faces, a mesh without faces, an object without material, NaN or infinite coordinates,
zero-UV-area triangles."""
import bmesh
import bpy
import numpy as np
import pytest

from photon_gather.engine.errors import BakeError
from photon_gather.operators import images as images_mod
from devkit import scenes
from support.bake_helpers import (bake_error, closed_room, configure, make_light, run_job,
                                  select_only)
from support.stability_record import fmt, record

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def mesh_object(name, verts, faces, material=True):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(verts, [], faces)
    mesh.validate()
    ob = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(ob)
    if material:
        mesh.materials.append(scenes.make_material(name + "Mat", 0.6))
    return ob


def _zero_area():
    return mesh_object("ZeroArea", [(0, 0, .5), (.5, 0, .5), (.25, 0, .5), (0, .5, .5), (.5, .5, .5)],
                       [(0, 1, 2), (0, 1, 3), (1, 4, 3), (3, 3, 4)])


def _sliver():
    return mesh_object("Sliver", [(-.5, 0, .5), (.5, 0, .5), (0, 1e-7, .5), (0, .3, .5)],
                       [(0, 1, 2), (0, 1, 3)])


def _duplicate_vertices():
    v = [(0, 0, .5), (.4, 0, .5), (.4, .4, .5), (0, .4, .5)]
    return mesh_object("Duplicates", v + v + [(0, 0, .5)], [(0, 1, 2, 3), (4, 5, 6, 7), (8, 1, 2)])


def _ngon():
    import math
    v = [(0.3 * math.cos(a), 0.3 * math.sin(a), 0.6) for a in np.linspace(0, 2 * math.pi, 13)[:-1]]
    return mesh_object("NGon", v, [tuple(range(12))])


def _non_manifold():
    return mesh_object("NonManifold", [(0, 0, .4), (0, .4, .4), (.4, 0, .4), (-.4, 0, .4), (0, 0, .8)],
                       [(0, 1, 2), (0, 1, 3), (0, 1, 4)])


def _coplanar_overlap():
    return mesh_object("Overlap", [(0, 0, .5), (.4, 0, .5), (.4, .4, .5), (0, .4, .5),
                                   (.1, .1, .5), (.5, .1, .5), (.5, .5, .5), (.1, .5, .5)],
                       [(0, 1, 2, 3), (4, 5, 6, 7)])


def _no_material():
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=0.2)
    bmesh.ops.translate(bm, vec=(-0.5, 0.5, 0.3), verts=bm.verts)
    return scenes._object_from_bmesh("NoMaterial", bm, None)


CASES = {"zero-area triangles": _zero_area, "sliver (1e-7 wide)": _sliver,
         "duplicate vertices": _duplicate_vertices, "12-gon": _ngon,
         "non-manifold edge (3 faces)": _non_manifold,
         "coplanar overlapping faces": _coplanar_overlap, "object without material": _no_material}


@pytest.mark.parametrize("case", list(CASES))
def test_unusual_mesh_bakes_finite(case):
    objects = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    extra = CASES[case]()
    configure(photons=20_000, resolution=48, kernel_radius=1, keep_debug_maps=True,
              lighting="FULL", direct_samples=2)
    select_only(objects + [extra])
    job = run_job()
    maps = job.groups[0].maps
    rgb = images_mod.read_pixels(extra.photon_gather.lightmap)[..., :3]
    finite = bool(np.isfinite(rgb).all() and np.isfinite(maps.area).all())
    negative = bool((rgb < 0).any())
    total_area = sum(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()
                     for t in (r.corner_positions for r in job.bake_records))
    area_ratio = float(maps.area.sum() / total_area)
    # The area map integrates the baked surface: its sum is the mesh area to the
    # rasteriser's edge error (< 1 %, tests/test_texel_maps.py); 3 % allows the sliver.
    ok = finite and not negative and abs(area_ratio - 1) < 0.03
    assert record(case, "bake finishes; lightmap and area map finite, >= 0; area map sums "
                  "to the mesh area", "area 3 % (rasteriser edge error)",
                  f"finite {finite}, area sum / mesh area {fmt(area_ratio)}", ok,
                  see=("tests/test_bake.py::test_degenerate_triangles_and_no_material_still_bake"
                       if case in ("zero-area triangles", "object without material") else None)), \
        (finite, negative, area_ratio)


def test_flipped_normals_are_reported():
    """A room whose normals point outward receives no light on its front side, like in
    Cycles; a black lightmap must not pass silently."""
    objects = closed_room()
    me = objects[0].data
    bm = bmesh.new()
    bm.from_mesh(me)
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    bm.to_mesh(me)
    bm.free()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    configure(photons=20_000, resolution=32, kernel_radius=1)
    select_only(objects)
    job = run_job()
    warned = [w for w in job.report.warnings if "'Room'" in w and "normals" in w]
    assert record("flipped normals (room facing out)", "the black lightmap is reported, naming "
                  "the object", "a warning", warned[0] if warned else "no warning",
                  bool(warned)), job.report.warnings


def test_mesh_without_faces_is_skipped():
    objects = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    edges = bpy.data.meshes.new("Edges")
    edges.from_pydata([(0, 0, 0), (1, 0, 0)], [(0, 1)], [])
    ob = bpy.data.objects.new("EdgesOnly", edges)
    bpy.context.scene.collection.objects.link(ob)
    configure(photons=5_000, resolution=32, kernel_radius=1)
    select_only(objects + [ob])
    job = run_job()
    skipped = " ".join(job.report.skipped)
    assert record("mesh with no faces", "skipped and named in the report", "exact",
                  "skipped" if "EdgesOnly" in skipped else "NOT reported", "EdgesOnly" in skipped,
                  see="tests/test_bake.py::test_report_names_what_was_skipped")


BAD_COORDS = {
    "infinite vertex": lambda ob: setattr(ob.data.vertices[0], "co", (float("inf"), 0, 0)),
    "NaN object location": lambda ob: setattr(ob, "location", (float("nan"), 0, 0)),
}


@pytest.mark.parametrize("case", list(BAD_COORDS))
@pytest.mark.parametrize("selected", [True, False], ids=["baked", "only-visible"])
def test_non_finite_coordinates_name_the_object(case, selected):
    objects = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    BAD_COORDS[case](objects[1])
    configure(photons=5_000, resolution=32, kernel_radius=1)
    select_only(objects if selected else objects[:1])
    message = bake_error()
    ok = "'Block'" in message and "NaN or infinite" in message
    assert record(f"{case} ({'baked' if selected else 'visible, not baked'})",
                  "BakeError naming the object; file unchanged", "exact", message, ok,
                  see="tests/test_bake.py::test_nan_coordinates_name_the_object"), message


def test_zero_uv_area_triangles_keep_the_area_map_finite():
    """Existing UV layer with triangles of zero and of 1e-9-texel UV area but real world
    area: they must neither make the area map infinite nor blow a texel's area up."""
    objects = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    configure(resolution=32, uv_source="GENERATE", kernel_radius=1)
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    layer = objects[1].data.uv_layers["PhotonLightmap"]
    poly = objects[1].data.polygons[0]
    first = layer.uv[poly.loop_indices[0]].vector.copy()
    for k, li in enumerate(poly.loop_indices):  # collapse face 0, squash face 1
        layer.uv[li].vector = first
    poly = objects[1].data.polygons[1]
    base = layer.uv[poly.loop_indices[0]].vector.copy()
    for k, li in enumerate(poly.loop_indices):
        layer.uv[li].vector = (base[0] + 1e-6 * (k % 2), base[1] + 3e-11 * (k // 2))
    configure(uv_source="EXISTING", photons=20_000, keep_debug_maps=True)
    job = run_job()
    area = job.groups[0].maps.area
    finite = bool(np.isfinite(area).all())
    # A squashed triangle that kept a sample would give it world area / (tiny UV area):
    # 40 median texels is far above any honest texel (edge texels hold < 2).
    texel_world = 40 * float(np.median(area[area > 0]))
    peak = float(area.max())
    rgb = images_mod.read_pixels(objects[1].photon_gather.lightmap)[..., :3]
    ok = finite and np.isfinite(rgb).all() and peak < texel_world
    assert record("zero / 1e-9 texel UV-area triangles (existing UVs)", "area map finite, no "
                  "texel area blown up; lightmap finite", "max texel area < 40 x median texel",
                  f"max texel area {fmt(peak)} m^2 (bound {fmt(texel_world)})", ok,
                  see="tests/test_texel_maps.py::test_zero_uv_area_triangles_are_skipped"), peak
