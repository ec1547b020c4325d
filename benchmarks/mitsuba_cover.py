"""The Mitsuba Cornell box (issue 9, real scenes) as given and with its ceiling's second
face deleted: that face faces up, coincident with the ceiling over the luminaire, and
Cycles' rays end on it. Prints, for each, our energy against Cycles' (64 bounces, the
same layout) per surface and over the room. Asserts nothing.

    PHOTON_GATHER_DATA=/work/shared/data .venv/bin/python benchmarks/mitsuba_cover.py
        [--res 184] [--spp 1024] [--photons 300000 1000000]

The references are baked into a temporary folder each run (2 x spp samples; ~70 s at
184^2 and 1,024 here), not into benchmarks/cache: the scene without its face is not
the data folder's scene.
"""
import argparse
import pathlib
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import real_scenes  # noqa: E402  (puts tools/ on the path too)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, default=184)
    ap.add_argument("--spp", type=int, default=1024)
    ap.add_argument("--photons", type=int, nargs="+", default=[300_000, 1_000_000])
    args = ap.parse_args(argv)
    folder = real_scenes.scenes_dir()
    if folder is None:
        print("no scenes: set PHOTON_GATHER_DATA to the folder whose scenes/ holds them")
        return 0
    import importlib.util
    spec = importlib.util.spec_from_file_location("photon_gather_batch",
                                                  real_scenes.ROOT / "batch.py")
    batch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(batch)
    batch.load_package()
    import bmesh
    import bpy

    load = real_scenes.load_scene
    for delete in (False, True):
        def load_scene(folder, key, delete=delete):
            out = load(folder, key)
            if delete:
                ob = bpy.data.objects["cbox_ceiling"]
                bm = bmesh.new()
                bm.from_mesh(ob.data)
                up = [f for f in bm.faces if (ob.matrix_world.to_3x3() @ f.normal).y > 0.5]
                bmesh.ops.delete(bm, geom=up, context="FACES")
                bm.to_mesh(ob.data)
                bm.free()
            return out
        real_scenes.load_scene = load_scene
        case = dict(key="cornell_box_mitsuba", res=args.res, photons=args.photons,
                    ref_spp=args.spp)
        with tempfile.TemporaryDirectory() as cache:
            info = real_scenes.run_scene(case, folder, pathlib.Path(cache))
        last = info["bakes"][-1]
        print(f"{'without' if delete else 'with'} the ceiling's upward face: energy "
              f"{last['energy']:.4f} at {last['photons']:,} photons, rel RMSE "
              f"{last['rel_rmse']:.4f}, reference noise {info['reference']['rel_noise']:.4f}, "
              f"energy sd {info['energy_sd']:.4f}", flush=True)
    real_scenes.load_scene = load
    return 0


if __name__ == "__main__":
    sys.exit(main())
