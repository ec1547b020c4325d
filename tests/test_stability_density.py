"""Stability, texel density: resolution 16 and 8192, charts smaller than a texel, one
object of 200k triangles, 1,000 objects (the cost grows linearly: printed and recorded,
not asserted)."""
import math
import time

import bmesh
import bpy
import numpy as np
import pytest

from photon_gather.engine.errors import BakeError
from photon_gather.operators import images as images_mod
from photon_gather.operators import pipeline
from devkit import scenes
from support.bake_helpers import (closed_room, configure, make_light, run_job, select_only,
                                  settings)
from support.stability_record import fmt, record

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def test_resolution_16():
    objects = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    configure(photons=10_000, resolution=16, kernel_radius=0)
    select_only(objects)
    try:
        job = run_job()
        rgb = images_mod.read_pixels(objects[0].photon_gather.lightmap)[..., :3]
        ok = bool(np.isfinite(rgb).all()) and rgb.max() > 0
        result = f"baked, finite, max {fmt(rgb.max())}"
    except BakeError as exc:  # a clear refusal is also acceptable
        ok = "resolution" in str(exc)
        result = f"refused: {exc}"
    assert record("resolution 16", "bakes finite, or refuses naming the setting", "exact",
                  result, ok), result


def test_resolution_8192_atlas_texel_maps_gather():
    """Atlas, texel maps and gather of one quad at 8192^2 (photons traced straight into
    the texel maps' flux: 67M texels; the Blender image stages are not run)."""
    from photon_gather.engine import photon_tracing
    from photon_gather.gpu_passes import gather
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=1.0)
    plane = scenes._object_from_bmesh("Plane", bm, scenes.make_material("P", 0.5))
    make_light("POINT", location=(0.0, 0.0, 0.5), power=10.0)
    select_only([plane])
    job = pipeline.BakeJob(bpy.context, settings(resolution=8192, kernel_radius=1, photons=20_000))
    t0 = time.perf_counter()
    job._read_scene()
    job._build_uvs()
    try:
        job._texel_maps()
    except BakeError as refused:
        # engine/memory.py refuses what would not fit (~18 GB here): a machine whose
        # other work leaves less cannot run this case (tests/test_memory.py checks the
        # refusal itself).
        if "memory" not in str(refused):
            raise
        pytest.skip(f"not enough memory free for an 8192² bake now: {refused}")
    t1 = time.perf_counter()
    maps = job.groups[0].maps
    covered = maps.surface_id > 0
    area_err = abs(maps.area.sum() / 4.0 - 1)
    result = photon_tracing.trace(job.trace_scene(), job.lights, [], 20_000, 1, 1, True)
    flux = result.flux[0]
    t2 = time.perf_counter()
    g = gather.gather(flux, maps.area, maps.surface_id, maps.normal, 1, 0.9)
    t3 = time.perf_counter()
    e = g.irradiance
    finite = bool(np.isfinite(e).all())
    kept = float((e[..., 0].astype(np.float64) * maps.area).sum() / flux[..., 0].sum())
    print(f"8192^2: atlas + texel maps {t1 - t0:.1f} s, trace {t2 - t1:.1f} s, gather "
          f"({g.method_used}) {t3 - t2:.1f} s")
    # The area map sums to the quad's 4 m^2 (edge error only); the gather is a ratio of
    # kernel sums, so sum E A equals the photon total to the kernel's smoothing at the
    # chart edge (a few texels of 8192: < 0.1 %) and float32 (1e-4).
    ok = finite and area_err < 1e-3 and abs(kept - 1) < 2e-3 and covered.mean() > 0.5
    del e, g, flux, maps
    job.groups = []
    assert record("resolution 8192 (one quad)", "area map sums to the mesh area; gathered "
                  "flux = photon flux; finite", "area 1e-3, flux 2e-3",
                  f"area {fmt(area_err)}, flux ratio {fmt(kept)}, texel maps {t1 - t0:.1f} s, "
                  f"gather {t3 - t2:.1f} s", ok), (area_err, kept)


def test_charts_smaller_than_a_texel_are_reported():
    objects = closed_room()
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=0.002)
    bmesh.ops.translate(bm, vec=(-0.5, 0.5, 0.5), verts=bm.verts)
    speck = scenes._object_from_bmesh("Speck", bm, scenes.make_material("S", 0.5))
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    configure(photons=10_000, resolution=64, kernel_radius=1)
    select_only(objects + [speck])
    job = run_job()
    rgb = images_mod.read_pixels(speck.photon_gather.lightmap)[..., :3]
    warned = [w for w in job.report.warnings if "'Speck'" in w]
    ok = bool(np.isfinite(rgb).all()) and bool(warned)
    assert record("2 mm cube in a 2 m room at 64^2", "finite; an object left without texels "
                  "(or black) is named", "a warning", warned[0] if warned else "no warning", ok), \
        job.report.warnings


def grid_object(n, name="Dense"):
    """A wavy (n x n)-quad grid, 2 n^2 triangles, with a planar UV layer 'PhotonLightmap'."""
    x, y = np.meshgrid(np.linspace(-0.9, 0.9, n + 1), np.linspace(-0.9, 0.9, n + 1))
    z = 0.3 + 0.02 * np.sin(12 * x) * np.cos(12 * y)
    verts = np.stack([x, y, z], -1).reshape(-1, 3)
    i = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    quads = np.stack([i[:-1, :-1], i[:-1, 1:], i[1:, 1:], i[1:, :-1]], -1).reshape(-1, 4)
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(verts.tolist(), [], quads.tolist())
    layer = mesh.uv_layers.new(name="PhotonLightmap")
    loop_v = np.empty(len(mesh.loops), dtype=np.int64)
    mesh.loops.foreach_get("vertex_index", loop_v)
    uv = (verts[loop_v, :2] / 1.8 + 0.5) * 0.96 + 0.02
    layer.uv.foreach_set("vector", uv.astype(np.float32).ravel())
    ob = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(ob)
    mesh.materials.append(scenes.make_material(name + "Mat", 0.5))
    return ob


def test_one_object_of_200k_triangles():
    """Existing UVs: xatlas' own chart search on a 200k-triangle wavy grid ran for more
    than 5 minutes here (reported, not fixed), so the dense object brings its UVs."""
    objects = closed_room()
    dense = grid_object(316)
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    configure(photons=20_000, resolution=128, kernel_radius=1, uv_source="EXISTING")
    select_only([dense])
    t0 = time.perf_counter()
    job = run_job()
    seconds = time.perf_counter() - t0
    tris = len(job.bake_records[0].triangles)
    rgb = images_mod.read_pixels(dense.photon_gather.lightmap)[..., :3]
    maps = job.groups[0].maps
    area_err = abs(maps.area.sum() / job_area(job) - 1)
    stages = ", ".join(f"{k} {v:.1f}" for k, v in job.report.stage_seconds.items())
    print(f"200k triangles: {seconds:.1f} s ({stages})")
    ok = tris >= 199_000 and bool(np.isfinite(rgb).all()) and rgb.max() > 0 and area_err < 0.01
    assert record(f"one object, {tris:,} triangles (existing UVs)", "finite, lit; area map "
                  "sums to the mesh area", "1 % (rasteriser edge error)",
                  f"area {fmt(area_err)}; {seconds:.1f} s ({stages} s)", ok), area_err


def job_area(job):
    t = job.bake_records[0].corner_positions
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()


def cubes(count):
    mat = scenes.make_material("CubeMat", 0.6)
    side = int(math.ceil(count ** 0.5))
    made = []
    for k in range(count):
        bm = bmesh.new()
        bmesh.ops.create_cube(bm, size=0.05)
        bmesh.ops.translate(bm, vec=(-0.9 + 1.8 * (k % side) / side, -0.9 + 1.8 * (k // side) / side,
                                     0.03), verts=bm.verts)
        made.append(scenes._object_from_bmesh(f"Cube{k:04d}", bm, mat))
    return made


def test_thousand_objects_cost_grows_linearly():
    timings = {}
    for count in (250, 500, 1000):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        obs = cubes(count)
        make_light("POINT", location=(0.0, 0.0, 1.0), power=100.0)
        configure(photons=5_000, resolution=1024, kernel_radius=0)
        select_only(obs)
        t0 = time.perf_counter()
        job = run_job()
        timings[count] = (time.perf_counter() - t0, dict(job.report.stage_seconds))
        rgb = images_mod.read_pixels(obs[0].photon_gather.lightmap)[..., :3]
        assert np.isfinite(rgb).all() and job.report.objects == count
    per = {c: t / c * 1000 for c, (t, _) in timings.items()}
    for c, (t, st) in timings.items():
        print(f"{c} objects: {t:.1f} s = {per[c]:.1f} ms/object "
              f"({', '.join(f'{k} {v:.1f}' for k, v in st.items())})")
    ratio = per[1000] / per[250]
    assert record("250 / 500 / 1,000 objects", "all baked, finite; cost per object "
                  "(printed, not asserted)", "linear: ms/object flat",
                  f"{timings[250][0]:.1f} / {timings[500][0]:.1f} / {timings[1000][0]:.1f} s = "
                  f"{per[250]:.1f} / {per[500]:.1f} / {per[1000]:.1f} ms/object "
                  f"(1000 vs 250: x{ratio:.2f} per object)", True)
