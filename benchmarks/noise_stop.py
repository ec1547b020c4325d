"""Where a ``bake_until`` NOISE bake stops on the bunny room (the headline's
``bunny_room_128``: Smart UV Project layout, 336^2): the photons, rounds, seconds and
the noise figure it stopped on. Prints one line; asserts nothing. The bake's error
against Cycles at those photons is in the headline benchmark's rows.

    PHOTON_GATHER_DATA=/work/shared/data .venv/bin/python benchmarks/noise_stop.py
        [--target 0.03] [--cap 10000000]
"""
import argparse
import pathlib
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
for path in (HERE, ROOT / "tools"):
    sys.path.insert(0, str(path))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", type=float, default=0.03)
    ap.add_argument("--cap", type=int, default=10_000_000)
    args = ap.parse_args(argv)
    from devkit import load_addon
    addon = load_addon()
    import bpy
    addon.register()
    import scenes
    bench = scenes.bunny_room()
    uv_map = scenes.smart_project_layout(bench, 336)
    props = bpy.context.scene.photon_gather
    props.resolution = 336
    props.uv_source, props.uv_map = "EXISTING", uv_map
    props.bake_until, props.target_noise, props.photons = "NOISE", args.target, args.cap
    scenes.select_only(bench.objects)
    from photon_gather.operators import pipeline
    from photon_gather.operators.properties import to_settings
    start = time.perf_counter()
    job = pipeline.BakeJob(bpy.context, to_settings(props), objects=bench.objects)
    job.run()
    print(f"bunny room, bake_until NOISE {args.target:.1%}, cap {args.cap:,}: "
          f"{time.perf_counter() - start:.1f} s; {job.report.summary()}")

if __name__ == "__main__":
    main()
