"""Photon-tracing throughput per tracer (Embree, BVHTree) and process count.

    .venv/bin/python benchmarks/throughput.py [PHOTONS] [PROCESSES ...]
        [--tracers EMBREE,BVHTREE] [--scenes cornell,sphere] [--repeat R]

Scenes: ``cornell``, the demo Cornell box (demo/cornell_box.blend, 7 meshes, 34
triangles, area light, open front, 256² scene atlas); ``sphere``, the closed diffuse
sphere of benchmarks/scenes.py (albedo 0.5, 320 triangles, point light at the centre,
128²). Copied into an older tree (before the tracer setting), it measures that tree's
BVHTree tracer: the baseline. Each
scene is set up once by a small bake (UVs, texel maps, the TraceScene), then
``photon_tracing.trace`` runs PHOTONS photons (default 1 M) for every tracer and process
count (default 1 and 2), ``repeat`` times (default 1; the best run is printed), the
tracers interleaved so a change in the machine's load hits both alike.

Printed per run: photons/s and rays/s of the whole trace (emission, casting, binning,
every process together: what a bake gets), photons per CPU second (this process and the
workers: the per-core rate, which a machine shared with other work changes least), the
rays/s of one process inside the cast alone, and the share of the processes' chunk time
spent casting; the table's speed-up is per CPU second against the BVHTree at the same
process count. One invocation on a shared machine: compare numbers within it."""
import argparse
import dataclasses
import os
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from devkit import load_addon  # noqa: E402


def _setup(name, bpy, pipeline, to_settings):
    """(BakeJob after a small bake, its TraceScene, lights, emitters, max_bounces)."""
    if name == "cornell":
        bpy.ops.wm.open_mainfile(filepath=str(ROOT / "demo" / "cornell_box.blend"))
        objects = [ob for ob in bpy.context.scene.objects if ob.type == "MESH"]
        resolution = 256
    elif name == "sphere":
        sys.path.insert(0, str(ROOT / "benchmarks"))
        import scenes
        objects = scenes.sphere().objects
        resolution = 128
    else:
        raise SystemExit(f"unknown scene {name!r} (cornell, sphere)")
    settings = to_settings(bpy.context.scene.photon_gather, photons=20_000,
                           resolution=resolution, processes=1)
    job = pipeline.BakeJob(bpy.context, settings, objects=objects)
    job.run()
    return job


def _cpu_seconds():
    """CPU seconds of this process and of its finished children (the forked workers are
    joined when trace() returns)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def main(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("photons", nargs="?", type=int, default=1_000_000)
    parser.add_argument("processes", nargs="*", type=int)
    parser.add_argument("--tracers", default="EMBREE,BVHTREE")
    parser.add_argument("--scenes", default="cornell,sphere")
    parser.add_argument("--repeat", type=int, default=1)
    args = parser.parse_args(argv)
    counts = args.processes or [1, 2]
    tracers = [t.strip().upper() for t in args.tracers.split(",") if t.strip()]

    package = load_addon()
    package.register()
    import bpy
    from photon_gather.engine import photon_tracing
    try:
        from photon_gather.engine import raycast
        labels = raycast.LABELS
    except ImportError:  # a tree from before the tracer setting: BVHTree only (baseline)
        raycast, labels, tracers = None, {"BVHTREE": "BVHTree"}, ["BVHTREE"]
    from photon_gather.operators import pipeline
    from photon_gather.operators.properties import to_settings

    rows = []
    for name in [s.strip() for s in args.scenes.split(",") if s.strip()]:
        job = _setup(name, bpy, pipeline, to_settings)
        s = job.settings
        triangles = job.tscene.tri_positions.shape[0]
        best = {}
        for _ in range(max(1, args.repeat)):
            for processes in counts:
                for tracer in tracers:
                    scene = job.tscene
                    if raycast is not None:
                        raycast.resolve(tracer)  # a clear error where Embree does not load
                        scene = dataclasses.replace(job.tscene, tracer=tracer)
                    cpu = _cpu_seconds()
                    r = photon_tracing.trace(scene, job.lights, job.emitters, args.photons,
                                             s.max_bounces, s.seed, store_first_hit=False,
                                             processes=processes)
                    cpu = _cpu_seconds() - cpu
                    key = (tracer, processes)
                    if key not in best or r.seconds < best[key][0].seconds:
                        best[key] = (r, cpu)
        for (tracer, processes), (r, cpu) in best.items():
            row = dict(scene=name, triangles=triangles, tracer=tracer, processes=r.processes,
                       photons_per_s=r.photons_emitted / r.seconds,
                       photons_per_cpu_s=r.photons_emitted / cpu,
                       rays_per_s=r.rays_cast / r.seconds,
                       cast_rays_per_s=r.rays_cast / max(r.cast_seconds, 1e-9),
                       cast_share=r.cast_seconds / max(r.chunk_seconds, 1e-9),
                       rays_per_photon=r.rays_cast / r.photons_emitted)
            rows.append(row)
            print(f"{name} ({triangles:,} triangles) {labels[tracer]:8s} "
                  f"{r.processes} process(es): {row['photons_per_s'] / 1e6:6.3f} M photons/s "
                  f"({row['photons_per_cpu_s'] / 1e6:6.3f} M per CPU second), "
                  f"{row['rays_per_s'] / 1e6:6.2f} M rays/s ({row['rays_per_photon']:.2f} rays "
                  f"per photon); inside the cast {row['cast_rays_per_s'] / 1e6:6.2f} M rays/s "
                  f"per process, {row['cast_share']:.0%} of the chunk time", flush=True)
    print("\n| scene | tracer | processes | M photons/s | M rays/s | M photons per CPU s | speed-up |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for row in rows:
        ref = next((x for x in rows if x["scene"] == row["scene"] and x["tracer"] == "BVHTREE"
                    and x["processes"] == row["processes"]), None)
        gain = f"{row['photons_per_cpu_s'] / ref['photons_per_cpu_s']:.1f}×" if ref else "–"
        print(f"| {row['scene']} | {labels[row['tracer']]} | {row['processes']} | "
              f"{row['photons_per_s'] / 1e6:.3f} | {row['rays_per_s'] / 1e6:.2f} | "
              f"{row['photons_per_cpu_s'] / 1e6:.3f} | {gain} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
