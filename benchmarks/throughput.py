"""Photon-tracing throughput for 1 and 2 (or more) worker processes on the demo Cornell box.

    .venv/bin/python benchmarks/throughput.py [PHOTONS] [PROCESSES ...]

Bakes demo/cornell_box.blend (256² atlas) once per process count and prints photons per
second of the trace stage, the share of the tracing processes' time spent in the
BVHTree.ray_cast loop, and every stage's seconds. One run per count on a shared
machine: compare the counts within one invocation."""
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from devkit import load_addon  # noqa: E402


def main(argv):
    photons = int(argv[0]) if argv else 2_000_000
    counts = [int(v) for v in argv[1:]] or [1, 2]
    package = load_addon()
    package.register()
    import bpy
    from photon_gather.operators import pipeline
    from photon_gather.operators.properties import to_settings

    bpy.ops.wm.open_mainfile(filepath=str(ROOT / "demo" / "cornell_box.blend"))
    objects = [ob for ob in bpy.context.scene.objects if ob.type == "MESH"]
    for processes in counts:
        settings = to_settings(bpy.context.scene.photon_gather, photons=photons,
                               resolution=256, processes=processes)
        job = pipeline.BakeJob(bpy.context, settings, objects=objects)
        report = job.run()
        trace = job.trace_result
        stages = {k: round(v, 2) for k, v in report.stage_seconds.items()}
        share = trace.cast_seconds / max(trace.chunk_seconds, 1e-9)
        print(f"{processes} process(es): {report.photons / report.stage_seconds['photons']:,.0f} "
              f"photons/s in the trace stage; {trace.rays_cast / max(trace.cast_seconds, 1e-9):,.0f} "
              f"rays/s per process inside the ray_cast loop, which is {share:.0%} of the "
              f"workers' chunk time; stages {stages}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
