"""Specular 'VIEW' against Cycles' view bake, error and time in one run (issue 11): the
Cornell box with a metallic floor (tests/test_specular.py's scene: every object baked
into its own 32^2 lightmap, camera at (0, -1.6, 1.2)), the floor's lightmap against
Cycles' COMBINED {INDIRECT, DIFFUSE, GLOSSY} bake from the same camera.

    .venv/bin/python benchmarks/glossy_view.py [--roughness 0.3] [--photons 1000000 300000]
        [--seed 0]

Prints, per photon count, our bake's wall time and its relative RMSE against the mean
of two 1024-sample Cycles bakes (their noise subtracted), then Cycles' own time for the
same error: the sample count whose noise equals our error (noise ~ samples^-1/2, from
the two references' spread), baked and timed. Timings are wall clock on a shared
machine: read them as ratios within one run. Nothing is asserted."""
import argparse
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT / "tests"))

from devkit import load_addon  # noqa: E402

load_addon()

import numpy as np  # noqa: E402
from devkit import cycles_bake as cb  # noqa: E402
from devkit import scenes  # noqa: E402

import photon_gather  # noqa: E402
from photon_gather.engine.lights import LUMINANCE  # noqa: E402
from photon_gather.operators import images as images_mod  # noqa: E402
from support import bake_helpers as bh  # noqa: E402
from test_specular import _cornell  # noqa: E402


def bake(roughness, photons, seed):
    """(floor object, its group, our lightmap (H, W, 3), seconds)."""
    scenes.reset()
    made, objects = _cornell(floor=(1.0, roughness))
    made["Camera"].location = (0.0, -1.6, 1.2)
    bh.select_only(objects)
    bh.configure(photons=photons, resolution=32, seed=seed, atlas="OBJECT")
    start = time.perf_counter()
    job = bh.run_job(objects, specular="VIEW")
    seconds = time.perf_counter() - start
    floor = made["Floor"]
    group = next(g for g in job.engine.groups if any(r.name == "Floor" for r in g.records))
    rgb = images_mod.read_pixels(floor.photon_gather.lightmap)[..., :3].astype(np.float64)
    return floor, group, rgb, seconds


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--roughness", type=float, default=0.3)
    parser.add_argument("--photons", type=int, nargs="+", default=[1_000_000, 300_000])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    photon_gather.register()
    rows = []
    reference = None
    for photons in args.photons:
        floor, group, ours, seconds = bake(args.roughness, photons, args.seed)
        if reference is None:
            t0 = time.perf_counter()
            a, covered = cb.cycles_view_bake([floor], "PhotonLightmap", 32, 32, 1024, seed=1)
            t_1024 = time.perf_counter() - t0
            b, _ = cb.cycles_view_bake([floor], "PhotonLightmap", 32, 32, 1024, seed=2)
            m = covered & group.valid & (group.maps.coverage >= 0.999)
            ra, rb = a[m] @ LUMINANCE, b[m] @ LUMINANCE
            ref = (ra + rb) / 2
            noise2 = np.mean((ra - rb) ** 2) / 4  # of the mean of the two
            single = np.sqrt(np.mean((ra - rb) ** 2) / 2) / ref.mean()  # one 1024 bake
            reference = (m, ref, noise2)
        m, ref, noise2 = reference
        o = ours[m] @ LUMINANCE
        error = np.sqrt(max(np.mean((o - ref) ** 2) - noise2, 0.0)) / ref.mean()
        samples = max(1, int(round(1024 * (single / error) ** 2)))
        t0 = time.perf_counter()
        cb.cycles_view_bake([floor], "PhotonLightmap", 32, 32, samples, seed=3)
        t_same = time.perf_counter() - t0
        rows.append((photons, seconds, error, o.mean() / ref.mean(), samples, t_same))
    print(f"Metal floor, roughness {args.roughness}, 32^2, seed {args.seed}; Cycles 1024 "
          f"samples: {t_1024:.2f} s, noise {single:.1%} per bake")
    print("| photons | ours (s) | RMSE | level | Cycles samples for that error | Cycles (s) | "
          "Cycles / ours |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for photons, seconds, error, level, samples, t_same in rows:
        print(f"| {photons:,} | {seconds:.2f} | {error:.1%} | {level:.3f} | {samples} | "
              f"{t_same:.2f} | {t_same / seconds:.2f} |")


if __name__ == "__main__":
    main()
