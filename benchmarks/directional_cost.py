"""The extra cost of the directional lightmaps (setting ``directional``, issue 11 item 4).

    .venv/bin/python benchmarks/directional_cost.py [PHOTONS] [--resolution R]
        [--lighting INDIRECT,FULL] [--repeat N] [--trace-only]

Bakes the demo Cornell box (demo/cornell_box.blend, scene atlas) at the default settings
with ``photons`` (default 1 M) and ``resolution`` (default 256), once per directional
mode (NONE, DOMINANT, SH_L1) and lighting, the modes interleaved ``repeat`` times (best
of each printed) so a change in the machine's load hits them alike, nothing written to
disk. Printed per bake: the whole bake's seconds and the stages that change: the photon
trace ('photons'), the gather ('gather') and, after the last round, the directional
maps (their kernel sums, the radius a denoised image needs, the encoding and dilation:
'directional'), and the ratios against NONE in the same run. ``--trace-only``: only ``photon_tracing.trace`` of PHOTONS in one process
with the direction sums off, on (1) and with the first hits (2), best of ``repeat``."""
import argparse
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from devkit import load_addon  # noqa: E402


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("photons", nargs="?", type=int, default=1_000_000)
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--lighting", default="INDIRECT")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--trace-only", action="store_true")
    args = parser.parse_args()
    photon_gather = load_addon()
    import bpy
    photon_gather.register()
    from photon_gather.operators import pipeline
    from photon_gather.operators.properties import to_settings

    bpy.ops.wm.open_mainfile(filepath=str(ROOT / "demo" / "cornell_box.blend"))
    objects = [ob for ob in bpy.context.scene.objects if ob.type == "MESH"]
    if args.trace_only:
        return trace_only(bpy, pipeline, to_settings, objects, args)
    best = {}
    for _ in range(args.repeat):
        for lighting in args.lighting.split(","):
            for mode in ("NONE", "DOMINANT", "SH_L1"):
                settings = to_settings(bpy.context.scene.photon_gather, photons=args.photons,
                                       resolution=args.resolution, lighting=lighting,
                                       directional=mode)
                job = pipeline.BakeJob(bpy.context, settings, objects=objects)
                job.write_files = False
                start = time.perf_counter()
                report = job.run()
                total = time.perf_counter() - start
                st = report.stage_seconds
                row = (total, st.get("photons", 0.0), st.get("gather", 0.0),
                       st.get("directional", 0.0))
                key = (lighting, mode)
                if key not in best or row[0] < best[key][0]:
                    best[key] = row
    print(f"Cornell box (demo), {args.photons:,} photons, {args.resolution}^2 scene atlas, "
          f"best of {args.repeat}")
    print("| lighting | directional | bake s | photons s | gather s | directional s "
          "| bake / NONE | photons / NONE | gather + directional / NONE |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for (lighting, mode), (total, photons, gather, direc) in best.items():
        base = best[(lighting, "NONE")]
        print(f"| {lighting} | {mode} | {total:.2f} | {photons:.2f} | {gather:.2f} | "
              f"{direc:.2f} | {total / base[0]:.2f} | {photons / base[1]:.2f} | "
              f"{(gather + direc) / base[2]:.2f} |")


def trace_only(bpy, pipeline, to_settings, objects, args):
    from photon_gather.engine import photon_tracing

    settings = to_settings(bpy.context.scene.photon_gather, photons=20_000,
                           resolution=args.resolution, processes=1)
    job = pipeline.BakeJob(bpy.context, settings, objects=objects)
    job.write_files = False
    job.run()  # the UVs, texel maps and TraceScene
    e, best = job.engine, {}
    for _ in range(args.repeat):
        for level in (0, 1, 2):
            start = time.perf_counter()
            photon_tracing.trace(e.tscene, e.lights, e.emitters, args.photons,
                                 settings.max_bounces, 0, False, processes=1,
                                 directional=level)
            best[level] = min(best.get(level, 1e9), time.perf_counter() - start)
    print(f"trace of {args.photons:,} photons, one process, best of {args.repeat}: "
          + ", ".join(f"directional {k}: {v:.2f} s ({v / best[0]:.2f}x)"
                      for k, v in best.items()))


if __name__ == "__main__":
    main()
