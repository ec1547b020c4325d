"""Ray casting for the tracer, the direct term and the invalid-texel test: one interface,
two implementations.

- ``BVHTREE``: Blender's mathutils ``BVHTree.ray_cast``, one Python call per ray. Always
  there (the Blender adapter builds the tree), and the reference.
- ``EMBREE``: Intel Embree through the ``embreex`` wheel, one call per batch of rays
  (numpy in, numpy out). 5-8x the rays per second of the BVHTree loop, where the wheel
  loads.

Where the scene has transparent surfaces (TraceScene.cutout), ``caster`` wraps either in
``cutout.CutoutCaster``, which sees through them.

A caster answers two queries over the triangles of a ``photon_tracing.TraceScene`` (the
triangle index is the row of ``tri_positions``; directions are unit vectors, so
distances are along the ray):

- ``cast(origins, directions) -> (tri, dist)``: the first hit, tri (n,) int64 (-1 = miss)
  and dist (n,) float64 (0 where missed);
- ``unblocked(origins, directions, reach) -> (n,) bool``: True where nothing is hit before
  distance ``reach`` (the shadow ray; reach <= 0 is unblocked).

Fork safety: the photon tracer forks its worker processes, and oneTBB's state (Embree
builds a scene's BVH with TBB threads) does not survive a fork: a worker that built its
own Embree scene after the fork hung once in ``rtcCommitScene``, on a TBB lock the
parent's threads held at the fork. So the scene is built and committed in the process
that forks, before it forks (``caster(scene)``, cached on the TraceScene; an
``EmbreeCaster`` commits as it is made), and the workers only cast rays through the copy
they inherit: a committed scene is read-only memory to ``rtcIntersect1`` /
``rtcOccluded1``, which never enter TBB. A process that finds no caster on its
TraceScene builds one (a worker forked before any was built: the old way, still
correct). The BVHTree is plain memory that the workers inherit, as before.

This module never imports bpy.
"""
import gc

import numpy as np

from .errors import BakeError

TRACERS = ("AUTO", "EMBREE", "BVHTREE")
# Display names (the bake report, the panel).
LABELS = {"EMBREE": "Embree", "BVHTREE": "BVHTree"}


def embree_available():
    """True where the embreex wheel imports (its shared libraries load)."""
    try:
        from embreex import mesh_construction, rtcore_scene  # noqa: F401
    except Exception:  # noqa: BLE001 - ImportError, or OSError from a library that fails to load
        return False
    return True


def resolve(tracer):
    """The tracer a bake uses for setting ``tracer``: 'AUTO' is Embree where embreex
    imports, else BVHTree; 'EMBREE' without embreex is a BakeError that says what to do."""
    tracer = str(tracer).upper()
    if tracer not in TRACERS:
        raise BakeError(f"Setting 'tracer' is '{tracer}'; choose one of {', '.join(TRACERS)}")
    if tracer == "AUTO":
        return "EMBREE" if embree_available() else "BVHTREE"
    if tracer == "EMBREE" and not embree_available():
        raise BakeError(
            "Tracer 'EMBREE' was asked for, but the embreex module does not load here (its "
            "wheel is bundled for Linux x64, Windows x64 and macOS; reinstall the extension "
            "for this platform): set Tracer to Auto or BVHTree")
    return tracer


class BVHTreeCaster:
    """mathutils BVHTree.ray_cast, one call per ray.

    The cyclic garbage collector is paused meanwhile: the loop allocates millions of
    small acyclic lists/tuples, which otherwise trigger collections that cost as much as
    the ray casts themselves (measured: 280k -> 545k rays/s)."""
    name = "BVHTREE"

    def __init__(self, bvh):
        if bvh is None:
            raise BakeError("The BVHTree tracer needs the scene's BVHTree (TraceScene.bvh)")
        self.bvh = bvh

    def cast(self, origins, directions):
        rc = self.bvh.ray_cast
        was_enabled = gc.isenabled()
        gc.disable()
        try:
            hits = [rc(o, d)[2:] for o, d in zip(np.asarray(origins).tolist(),
                                                   np.asarray(directions).tolist())]
            idx = np.fromiter((-1 if h[0] is None else h[0] for h in hits), dtype=np.int64,
                              count=len(hits))
            dist = np.fromiter((0.0 if h[1] is None else h[1] for h in hits), dtype=np.float64,
                               count=len(hits))
        finally:
            if was_enabled:
                gc.enable()
        return idx, dist

    def unblocked(self, origins, directions, reach):
        reach = np.asarray(reach, dtype=np.float64).reshape(-1)
        out = reach <= 0
        todo = np.flatnonzero(~out)
        if not todo.size:
            return out
        rc = self.bvh.ray_cast
        was_enabled = gc.isenabled()
        gc.disable()
        try:
            hit = [rc(o, d, m)[2] for o, d, m in zip(np.asarray(origins)[todo].tolist(),
                                                     np.asarray(directions)[todo].tolist(),
                                                     reach[todo].tolist())]
        finally:
            if was_enabled:
                gc.enable()
        out[todo] = np.fromiter((h is None for h in hit), dtype=bool, count=len(hit))
        return out


class EmbreeCaster:
    """Embree (embreex) over the triangles, as one triangle mesh: primID is the row of
    ``tri_positions``. Robust mode (watertight edges: no ray slips between two triangles
    of a closed room). Rays in float32, as the BVHTree's; each batch is one call into
    Embree (single-threaded per call: every tracing process casts its own rays)."""
    name = "EMBREE"
    BIG = np.float32(1e37)  # embreex's own 'no limit'

    def __init__(self, tri_positions):
        from embreex import mesh_construction, rtcore_scene
        tri = np.ascontiguousarray(np.asarray(tri_positions).reshape(-1, 3, 3), dtype=np.float32)
        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = mesh_construction.TriangleMesh(self._scene, tri)
        self.triangles = tri.shape[0]
        if self.triangles:
            # embreex commits on the first query: one ray now, so the BVH is built here
            # and a forked worker inherits it committed (the module's fork note).
            self._scene.run(np.zeros((1, 3), np.float32),
                            np.array([[0.0, 0.0, 1.0]], np.float32), output=1)

    @staticmethod
    def _f32(a):
        return np.ascontiguousarray(a, dtype=np.float32).reshape(-1, 3)

    def cast(self, origins, directions):
        o, d = self._f32(origins), self._f32(directions)
        if not o.shape[0] or not self.triangles:
            return np.full(o.shape[0], -1, np.int64), np.zeros(o.shape[0])
        r = self._scene.run(o, d, output=1)
        tri = r["primID"].astype(np.int64)
        dist = r["tfar"].astype(np.float64)
        dist[tri < 0] = 0.0
        return tri, dist

    def unblocked(self, origins, directions, reach):
        reach = np.asarray(reach, dtype=np.float64).reshape(-1)
        out = reach <= 0
        todo = np.flatnonzero(~out)
        if not todo.size or not self.triangles:
            out[:] = True
            return out
        o = self._f32(np.asarray(origins).reshape(-1, 3).take(todo, axis=0))
        d = self._f32(np.asarray(directions).reshape(-1, 3).take(todo, axis=0))
        far = np.minimum(reach[todo], float(self.BIG)).astype(np.float32)
        # OCCLUDED: 0 where some triangle lies within [0, far], -1 where none does.
        out[todo] = self._scene.run(o, d, dists=far, query="OCCLUDED") < 0
        return out


def caster(scene):
    """The caster of scene.tracer ('AUTO', 'EMBREE' or 'BVHTREE'), built on first use and
    cached on the scene; call it before forking workers, which then inherit it (see the
    module's fork note)."""
    tracer = resolve(getattr(scene, "tracer", "AUTO"))
    cache = scene.__dict__.setdefault("_casters", {})
    key = tracer
    found = cache.get(key)
    if found is None:
        found = (EmbreeCaster(scene.tri_positions) if tracer == "EMBREE"
                 else BVHTreeCaster(scene.bvh))
        if getattr(scene, "cutout", None) is not None:
            from .cutout import CutoutCaster
            found = CutoutCaster(found, scene)  # sees through alpha (engine/cutout.py)
        cache[key] = found
    return found
