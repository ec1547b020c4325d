"""The photon tracer's input built from numpy meshes: a ``photon_tracing.TraceScene`` over
a real mathutils BVHTree (``bpy`` makes mathutils importable with the PyPI module) and
tracer 'AUTO' (Embree where embreex loads), for the engine tests that trace without a
Blender scene."""
import bpy  # noqa: F401  - makes mathutils importable with the PyPI bpy module
import numpy as np
from mathutils.bvhtree import BVHTree

from photon_gather.engine import photon_tracing as pt


def make_scene(verts, faces, albedo, image=None, lm_uv=None, sizes=None, center=None, radius=None):
    """TraceScene over the triangles; default lightmap: one texel per triangle (every
    UV corner at that texel's centre), so texel flux = triangle flux."""
    tri = verts[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = cross / np.linalg.norm(cross, axis=1)[:, None]
    T = len(faces)
    if lm_uv is None:
        W = 128
        H = (T + W - 1) // W
        idx = np.arange(T)
        uv = np.stack([(idx % W + 0.5) / W, (idx // W + 0.5) / H], axis=1)
        lm_uv = np.repeat(uv[:, None, :], 3, axis=1)
        sizes = [(W, H)]
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    return pt.TraceScene(
        bvh=BVHTree.FromPolygons(verts.tolist(), faces.tolist()),
        tri_positions=tri, tri_normals=normals,
        tri_albedo=np.broadcast_to(np.asarray(albedo, float), (T, 3)).copy(),
        tri_image=np.zeros(T, np.int32) if image is None else image,
        tri_lightmap_uv=np.asarray(lm_uv, np.float32), image_sizes=sizes,
        scene_center=(lo + hi) / 2 if center is None else center,
        scene_radius=float(np.linalg.norm(hi - lo) / 2) if radius is None else radius)


def hang_a_worker(monkeypatch, chunk):
    """Make every forked tracing worker sleep for good on chunk ``chunk`` (the calling
    process traces it as usual), with the stall limit at ~2 s whatever the load
    (STALL_SECONDS 2, STALL_FACTOR 1): the watchdog's tests."""
    import os
    import time

    parent = os.getpid()
    run_chunk = pt._run_chunk

    def hangs_in_a_worker(k):
        if os.getpid() != parent and k == chunk:
            time.sleep(3600)
        return run_chunk(k)
    monkeypatch.setattr(pt, "_run_chunk", hangs_in_a_worker)
    monkeypatch.setattr(pt, "STALL_SECONDS", 2.0)
    monkeypatch.setattr(pt, "STALL_FACTOR", 1.0)
