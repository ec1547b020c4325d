"""Seconds of the surface gather on a synthetic 512^2 map (two islands side by side, about
one photon per texel): pass 1 alone (no seam) and with the world pass over the seam, at a
fixed radius of 8 and 16 and with the automatic radius; and the paper's fixed LOOP gather
for comparison. Prints numbers; asserts nothing.

    .venv/bin/python benchmarks/gather_speed.py [SIZE]
"""
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from devkit import load_addon  # noqa: E402

load_addon()  # the add-on as photon_gather
import numpy as np  # noqa: E402

from photon_gather.gpu_passes import gather, surface_gather as sg  # noqa: E402


def main(size):
    rng = np.random.default_rng(0)
    h = w = size
    sid = np.ones((h, w), np.int32)
    sid[:, w // 2:] = 2
    area = np.full((h, w), 1e-4)
    cov = np.ones((h, w))
    nrm = np.zeros((h, w, 3), np.float32)
    nrm[..., 2] = 1
    yy, xx = np.mgrid[0:h, 0:w]
    pos = np.stack([xx * 0.01, yy * 0.01, np.zeros((h, w))], -1)
    cnt = rng.poisson(1.0, (h, w)).astype(float)
    flux = np.repeat(cnt[..., None] * 1e-3, 3, 2)
    fsq = cnt * 1e-6
    seam = np.array([[[0.5, 0.0], [0.5, 1.0]]])
    for label, seams in (("no seam", sg.seam_distance(np.zeros((0, 2, 2)), (h, w), 16)),
                         ("seam at x = 1/2", sg.seam_distance(seam, (h, w), 16))):
        for n_min, n_max in ((8, 8), (16, 16), (1, 16)):
            sg.gather_surface(flux, area, sid, nrm, pos, cov, fsq, flux * 0.5, None, n_min,
                              n_max, 0.03, seams=seams)  # warm up
            start = time.perf_counter()
            out = sg.gather_surface(flux, area, sid, nrm, pos, cov, fsq, flux * 0.5, None,
                                    n_min, n_max, 0.03, seams=seams)
            print(f"surface gather {size}^2, {label:15s} radius {n_min}-{n_max}: "
                  f"{time.perf_counter() - start:6.2f} s, world pass {out.world.mean():.1%}")
    for radius in (8, 16):
        start = time.perf_counter()
        gather.gather(flux, area, sid, nrm, radius, 0.9)
        print(f"paper's LOOP gather {size}^2, radius {radius}: "
              f"{time.perf_counter() - start:6.2f} s")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 512)
