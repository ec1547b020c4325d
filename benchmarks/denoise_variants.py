"""Issue 16's measured-and-not-taken variants of the denoised bake, beside the default, at
equal photons on a headline case (its cached Cycles reference, --cached-only style):

    .venv/bin/python benchmarks/denoise_variants.py cornell_gen_128 200000,300000,1000000
        [--variants default,mean_of_halves,margin=3]

``mean_of_halves``: the delivered lightmap is f D_A + (1 - f) D_B, the two denoised photon
halves the noise figure already filters (one filter call per chart fewer, and the figure
then estimates exactly what is delivered); ``margin=N``: the charts' crops with N texels
around them instead of ``denoise.MARGIN``. Per bake: seconds, relative RMSE (the
headline's: interior texels, noise-subtracted, texels under the boxes left out), energy,
the noise figure and the stage seconds. Bakes alternate per photon count, so a change of
the machine's load hits every variant alike."""
import os
import pathlib
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tools"))
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402


def mean_of_halves(run, group, irradiance):
    """bake_gather.denoise_group delivering the mean of the two denoised halves."""
    from photon_gather.engine import denoise
    from photon_gather.engine.lights import LUMINANCE

    start = time.perf_counter()
    maps = group.maps
    f = run.trace_result.photons_a / max(run.report.photons, 1)
    keep = denoise._keep(maps.surface_id, group.valid)
    irradiance = np.asarray(irradiance, np.float64)
    lum = irradiance @ LUMINANCE
    share = np.divide(group.lum_a, lum, out=np.zeros_like(lum), where=lum > 0)
    d_a, d_b = denoise.denoise_charts([irradiance * (share / f)[..., None],
                                       irradiance * ((1 - share) / (1 - f))[..., None]],
                                      maps.surface_id, keep, maps.area)
    out = irradiance.copy()
    out[keep] = f * d_a[keep] + (1 - f) * d_b[keep]
    run.report.denoiser = "OIDN RTLightmap"
    run.timed("denoise", start)
    mask = (maps.surface_id > 0) & (maps.coverage >= 0.999)
    group.denoised_halves = (out @ LUMINANCE, d_a @ LUMINANCE, d_b @ LUMINANCE, mask)
    return out


def main(argv):
    import run
    run.load_addon()
    import headline
    import metrics
    from photon_gather.engine import bake_gather, denoise

    key, counts = argv[0], [int(v) for v in argv[1].split(",")]
    variants = argv[argv.index("--variants") + 1].split(",") if "--variants" in argv else \
        ["default", "mean_of_halves"]
    case, bench, uv_map, texels, la, lb, compared = headline.cached_case(key, HERE / "cache")
    ref, ref_var = (la + lb) / 2, metrics.reference_noise_var(la, lb, compared)
    group_fn, margin = bake_gather.denoise_group, denoise.MARGIN
    defaults = denoise.denoise_charts.__defaults__
    for n in counts:
        for variant in variants:
            m = int(variant.split("=")[1]) if variant.startswith("margin=") else margin
            denoise.MARGIN = m
            denoise.denoise_charts.__defaults__ = (defaults[0], m) + defaults[2:]
            bake_gather.denoise_group = mean_of_halves if variant == "mean_of_halves" \
                else group_fn
            try:
                per_object, seconds, diag, _ = headline.bake_photon_gather(bench, case,
                                                                           uv_map, n)
            finally:
                bake_gather.denoise_group, denoise.MARGIN = group_fn, margin
                denoise.denoise_charts.__defaults__ = defaults
            values = np.zeros(ref.shape)
            for i, img in enumerate(per_object):
                values[texels.labels == i] = headline.lum(img)[texels.labels == i]
            stages = diag.get("stage_seconds", {})
            print(f"{key} {n:>10,} {variant:15s} {seconds:6.2f} s, rel RMSE "
                  f"{metrics.relative_rmse(values, ref, compared, ref_var):.4f}, energy "
                  f"{metrics.energy_ratio(values, ref, compared):.4f}, est. noise "
                  f"{diag.get('est_noise')}, load {os.getloadavg()[0]:.1f}", flush=True)
            print("    stages: " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()),
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
