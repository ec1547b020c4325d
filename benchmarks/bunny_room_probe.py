"""What the bunny room's per-surface error is (issue 9's surface spread): two probes on
the headline case ``bunny_room_128`` (its cached Cycles reference, --cached-only style;
needs PHOTON_GATHER_DATA for the bunny scan):

    .venv/bin/python benchmarks/bunny_room_probe.py reference [SPP] [PHOTONS,...]
        A Cycles bake of the bunny alone at 4 x the resolution (1344^2, 2 x SPP samples,
        default 64), box-averaged to 336^2: a texel-average reference. Prints how the
        336^2 centre-sample reference differs from it over the bunny's compared texels,
        and each Photon Gather bake (default 1M photons) against both.
    .venv/bin/python benchmarks/bunny_room_probe.py final-gather PHOTONS,... RAYS,...
        The bunny's texels re-gathered after the bake with RAYS cosine rays each into
        the baked lightmaps (final_gather.Radiance: a wall's E, direct included, times
        its albedo over pi), the rays that find no lightmap keeping the bake's value:
        the bunny's error against the reference per ray count (0: the bake as it is).

Nothing here changes the add-on; the final gather is a monkeypatch of
bake_gather.gather for this run only."""
import pathlib
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tools"))
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402

KEY = "bunny_room_128"
BUNNY = "Bunny"


def _setup():
    import run
    run.load_addon()
    import headline
    return headline.cached_case(KEY, HERE / "cache")


def _bunny_values(bench, case, uv_map, texels, photons):
    import headline
    per_object, seconds, _, _ = headline.bake_photon_gather(bench, case, uv_map, photons)
    return headline.lum(per_object[texels.names.index(BUNNY)]), seconds


def reference(spp, counts):
    case, bench, uv_map, texels, la, lb, compared = _setup()
    import headline
    import metrics
    import run
    from devkit.cycles_bake import cycles_bake
    bunny = [ob for ob in bench.objects if ob.name == BUNNY]
    res, factor = case["res"], 4
    halves = []
    for seed in (2001, 2002):
        with run.quiet_stdout():
            rgb, cov = cycles_bake(bunny, uv_map, res * factor, res * factor, samples=spp,
                                   seed=seed)
        halves.append(headline.lum(rgb).reshape(res, factor, res, factor).mean(axis=(1, 3)))
    full = cov.reshape(res, factor, res, factor).all(axis=(1, 3))
    m = compared & (texels.labels == texels.names.index(BUNNY)) & full
    ref, ref_var = (la + lb) / 2, metrics.reference_noise_var(la, lb, m)
    avg, avg_var = (halves[0] + halves[1]) / 2, metrics.reference_noise_var(*halves, m)
    print(f"bunny texels compared: {int(m.sum())}")
    print(f"336^2 reference against the texel average: rel RMSE "
          f"{metrics.relative_rmse(ref, avg, m, ref_var + avg_var):.4f}, energy "
          f"{metrics.energy_ratio(ref, avg, m):.4f}")
    for n in counts:
        values, seconds = _bunny_values(bench, case, uv_map, texels, n)
        print(f"{n:>10,} photons ({seconds:.1f} s): against the 336^2 reference "
              f"{metrics.relative_rmse(values, ref, m, ref_var):.4f}, against the texel "
              f"average {metrics.relative_rmse(values, avg, m, avg_var):.4f}", flush=True)


def _cosine_gather(run_, group, mask, rays, seed=7):
    """(ys, xs, E (k, 3), share of rays without a lightmap (k,)) at the masked texels."""
    from photon_gather.engine import photon_tracing as pt
    from photon_gather.engine import raycast
    from photon_gather.gpu_passes import view_gather
    radiance = view_gather.hit_radiance(run_)
    ys, xs = np.nonzero(mask)
    p = np.asarray(group.maps.position, np.float64)[ys, xs]
    n = np.asarray(group.maps.normal, np.float64)[ys, xs]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    side = int(np.ceil(np.sqrt(rays)))
    rays = side * side
    rng = np.random.default_rng(seed)
    eps = pt.EPS_RELATIVE * float(run_.tscene.scene_radius)
    cast = raycast.caster(run_.tscene).cast
    a = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    t = np.cross(n, a)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    b = np.cross(n, t)
    total, lost = np.zeros((len(ys), 3)), np.zeros(len(ys))
    per, cell = max((1 << 17) // rays, 1), np.arange(rays)
    for lo in range(0, len(ys), per):
        idx = np.repeat(np.arange(lo, min(lo + per, len(ys))), rays)
        j = np.tile(cell, idx.size // rays)
        u1 = (j // side + rng.random(idx.size)) / side
        u2 = (j % side + rng.random(idx.size)) / side
        r, phi = np.sqrt(u1), 2 * np.pi * u2
        d = (t[idx] * (r * np.cos(phi))[:, None] + b[idx] * (r * np.sin(phi))[:, None]
             + n[idx] * np.sqrt(np.maximum(1 - u1, 0))[:, None])
        o = p[idx] + n[idx] * eps
        tri, dist = cast(o, d)
        light, fallback = radiance.at(tri, o + d * dist[:, None], -d)
        k = idx.size // rays
        total[lo:lo + k] += light.reshape(k, rays, 3).sum(axis=1)
        lost[lo:lo + k] += fallback.reshape(k, rays).sum(axis=1)
    return ys, xs, np.pi * total / rays, lost / rays


def final_gather(counts, ray_counts):
    case, bench, uv_map, texels, la, lb, compared = _setup()
    import metrics
    from photon_gather.engine import bake_gather, lightmap
    m = compared & (texels.labels == texels.names.index(BUNNY))
    ref, ref_var = (la + lb) / 2, metrics.reference_noise_var(la, lb, m)
    original = bake_gather.gather
    rays_now = [0]

    def gather(run_):
        original(run_)
        if not rays_now[0]:
            return
        start = time.perf_counter()
        for g in run_.groups:
            mine = np.zeros(g.maps.surface_id.shape, bool)
            for r, ids in zip(g.records, g.chart_ids):
                if r.name == BUNNY:
                    mine |= np.isin(g.maps.surface_id, np.unique(ids))
            if g.valid is not None:
                mine &= g.valid
            ys, xs, e, lost = _cosine_gather(run_, g, mine, rays_now[0])
            irradiance = np.array(g.irradiance, np.float64)
            irradiance[ys, xs] = e + lost[:, None] * irradiance[ys, xs]
            g.irradiance = irradiance
            g.rgba = lightmap.finish(irradiance, bake_gather._finish_ids(g),
                                     run_.settings.chart_padding)
        print(f"    final gather of the bunny: {time.perf_counter() - start:.2f} s",
              flush=True)

    bake_gather.gather = gather
    try:
        for n in counts:
            for rays in ray_counts:
                rays_now[0] = rays
                values, seconds = _bunny_values(bench, case, uv_map, texels, n)
                print(f"{n:>10,} photons, {rays:>5} rays: bunny rel RMSE "
                      f"{metrics.relative_rmse(values, ref, m, ref_var):.4f} "
                      f"({seconds:.1f} s)", flush=True)
    finally:
        bake_gather.gather = original


def main(argv):
    if argv and argv[0] == "reference":
        spp = int(argv[1]) if len(argv) > 1 else 64
        counts = [int(v) for v in argv[2].split(",")] if len(argv) > 2 else [1_000_000]
        reference(spp, counts)
        return 0
    if argv and argv[0] == "final-gather" and len(argv) == 3:
        final_gather([int(v) for v in argv[1].split(",")],
                     [int(v) for v in argv[2].split(",")])
        return 0
    print(__doc__)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
