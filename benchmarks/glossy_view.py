"""Specular 'VIEW' against Cycles' view bake, error and time in one run (issue 11): the
Cornell box with a metallic floor (tests/test_specular.py's scene, camera at (0, -1.6,
1.2)), the floor's lightmap against Cycles' COMBINED {INDIRECT, DIFFUSE, GLOSSY} bake
from the same camera into the same UV layout.

    .venv/bin/python benchmarks/glossy_view.py [--setup 32|128|default] [--roughness 0.3]
        [--photons N ...] [--seed 0] [--reference-samples 1024]

``--setup``: 32 (every object in its own 32^2 lightmap, atlas OBJECT; photons 1 M and
300 k unless named), 128 (the same at 128^2), default (the product's default settings,
only specular 'VIEW' set: resolution 256, atlas SCENE, its default photons and
denoiser). Prints, per photon count, our bake's wall time (and its stages; after a first, untimed
bake that pays the process's one-time costs) and its
relative RMSE against the mean of two Cycles bakes of ``--reference-samples`` samples
(their noise subtracted), then Cycles' own time for the same error: the sample count
whose noise equals our error (noise ~ samples^-1/2, from the two references' spread),
baked and timed. Timings are wall clock on a shared machine: read them as ratios
within one run. Nothing is asserted."""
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


SETUPS = ("32", "128", "default")


def bake(setup, roughness, photons, seed):
    """(floor object, its group, our lightmap (H, W, 3), seconds, stage seconds)."""
    scenes.reset()
    made, objects = _cornell(floor=(1.0, roughness))
    made["Camera"].location = (0.0, -1.6, 1.2)
    bh.select_only(objects)
    props = bh.configure()
    for key in ("photons", "resolution", "processes", "atlas", "seed"):
        # _cornell's test settings back to the product's defaults.
        setattr(props, key, props.bl_rna.properties[key].default)
    if setup != "default":
        bh.configure(resolution=int(setup), atlas="OBJECT")
    if photons:
        bh.configure(photons=photons)
    bh.configure(seed=seed)
    start = time.perf_counter()
    job = bh.run_job(objects, specular="VIEW")
    seconds = time.perf_counter() - start
    floor = made["Floor"]
    group = next(g for g in job.engine.groups if any(r.name == "Floor" for r in g.records))
    rgb = images_mod.read_pixels(floor.photon_gather.lightmap)[..., :3].astype(np.float64)
    return floor, group, rgb, seconds, dict(job.report.stage_seconds)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--setup", choices=SETUPS, default="32")
    parser.add_argument("--roughness", type=float, default=0.3)
    parser.add_argument("--photons", type=int, nargs="+", default=None,
                        help="0 = the default setting's")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reference-samples", type=int, default=1024)
    args = parser.parse_args()
    photons_list = args.photons or ([1_000_000, 300_000] if args.setup == "32" else [0])
    ref_samples = args.reference_samples
    photon_gather.register()
    # A first bake pays the process's one-time costs (imports, the GL context and its
    # shaders, the GGX albedo tables); timed apart, as Cycles' first (reference) bake.
    *_, cold, _ = bake(args.setup, args.roughness, photons_list[0], args.seed)
    print(f"first bake in the process: {cold:.2f} s (not in the table)")
    rows = []
    reference = None
    for photons in photons_list:
        floor, group, ours, seconds, stages = bake(args.setup, args.roughness, photons,
                                                   args.seed)
        photons = photons or bh.configure().photons
        size = tuple(floor.photon_gather.lightmap.size)
        print(f"{photons:,} photons, {size[0]}x{size[1]}: {seconds:.2f} s; stages "
              + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()), flush=True)
        if reference is None:
            t0 = time.perf_counter()
            a, covered = cb.cycles_view_bake([floor], "PhotonLightmap", *size, ref_samples,
                                             seed=1)
            t_ref = time.perf_counter() - t0
            b, _ = cb.cycles_view_bake([floor], "PhotonLightmap", *size, ref_samples, seed=2)
            m = covered & group.valid & (group.maps.coverage >= 0.999)
            ra, rb = a[m] @ LUMINANCE, b[m] @ LUMINANCE
            ref = (ra + rb) / 2
            noise2 = np.mean((ra - rb) ** 2) / 4  # of the mean of the two
            single = np.sqrt(np.mean((ra - rb) ** 2) / 2) / ref.mean()  # one reference bake
            reference = (m, ref, noise2)
        m, ref, noise2 = reference
        o = ours[m] @ LUMINANCE
        error = np.sqrt(max(np.mean((o - ref) ** 2) - noise2, 0.0)) / ref.mean()
        samples = max(1, int(round(ref_samples * (single / error) ** 2)))
        t0 = time.perf_counter()
        cb.cycles_view_bake([floor], "PhotonLightmap", *size, samples, seed=3)
        t_same = time.perf_counter() - t0
        rows.append((photons, seconds, error, o.mean() / ref.mean(), samples, t_same))
    print(f"Metal floor, roughness {args.roughness}, setup {args.setup} ({size[0]}x{size[1]}, "
          f"{int(m.sum())} floor texels compared), seed {args.seed}; Cycles {ref_samples} "
          f"samples: {t_ref:.2f} s, noise {single:.1%} per bake")
    print("| photons | ours (s) | RMSE | level | Cycles samples for that error | Cycles (s) | "
          "Cycles / ours |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for photons, seconds, error, level, samples, t_same in rows:
        print(f"| {photons:,} | {seconds:.2f} | {error:.1%} | {level:.3f} | {samples} | "
              f"{t_same:.2f} | {t_same / seconds:.2f} |")


if __name__ == "__main__":
    main()
