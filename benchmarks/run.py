"""Error against run time, Photon Gather against Cycles, on the bundled benchmark scenes.

    .venv/bin/python benchmarks/run.py --headline [--quick]   # the DEFAULT settings:
                                                              # benchmarks/headline.py
    .venv/bin/python benchmarks/run.py [--quick] [--out benchmarks/results] [--only NAME]

Without --headline: the tuned sweep below (results.md shows it under the headline).

For every case (scene x resolution) it
1. builds the scene (benchmarks/scenes.py) and its lightmap UV layer ONCE with the
   add-on's unwrap (xatlas, per-object atlas: ``res`` x ``res`` texels per object), which
   both bakers then bake through;
2. bakes the reference with Cycles (DIFFUSE bake, INDIRECT pass, no clamping, no
   denoising, 64 bounces) as two half references A and B of ``ref_spp`` samples each with
   different seeds, cached in benchmarks/cache/ keyed by scene, resolution, samples and a
   hash of the UV layout, meshes and lights; the reference is (A + B) / 2, and its own
   noise variance mean((A - B)^2) / 4 is subtracted from every squared error (see
   metrics.py). The closed sphere uses its analytic level instead (no noise at all); its
   Cycles reference is still baked, as a check of the reference itself;
3. sweeps Cycles over sample counts (seed 0, all before any Photon Gather bake: the
   lightmap nodes a bake adds would light Cycles' scene), then Photon Gather over photon
   counts x kernel radii (uv_source 'EXISTING', max_bounces 32 so that truncation is
   negligible like the reference's 64; every bake is cleared again right after), each
   row with the bake's own noise estimate (``report.noise``, as ``est_noise``);
4. the quality control: ``bake_until='NOISE'`` at each target noise (photons capped at
   20 M) and ``bake_until='TIME'`` at each time budget, at one radius (the one that
   reached 5 % first in the sweep, else the largest; ``--qc-radius`` sets it), kept in
   their own list (results.json "quality_control"), never in the time-to-5 % curves;
5. writes results.md (tables), results.json (every row) and error_vs_time.png (log-log,
   one panel per case, one line per baker / radius) into --out, and prints the time to
   reach 5 % error per baker and their ratio, how the noise estimate compares with the
   measured error, and the quality-control bakes.

The error of a run is the relative RMSE of the luminance over the compared texels:
the texels Cycles covers whose 8 neighbours it covers too (interior texels: a texel cut
by a chart edge is an area average for Photon Gather and a centre sample for Cycles, a
difference of definition, not of accuracy), every object's texels pooled, each texel
weighted equally.

Timings: the wall-clock seconds of the bake call, from scene data to the finished image
(Photon Gather: ``BakeJob.run()`` - scene read, layout check, texel maps, photons,
gather, image write; Cycles: ``bpy.ops.object.bake`` for each object, since per-object
images with shared materials need one call per object, plus its setup). The UV unwrap is
shared and not counted. Peak memory: the process's peak resident set size during the
bake, from /proc/self/status VmHWM after resetting it (echo 5 > /proc/self/clear_refs),
reported as the rise above the resident size before the bake (peak_mem_MB) and as the
absolute peak (peak_rss_MB). It counts C/C++ (Cycles, llvmpipe) and numpy memory alike;
where the reset is not possible it falls back to resource.getrusage's ru_maxrss (the
peak of the whole process so far) and says so in results.json.
"""
import argparse
import contextlib
import datetime
import json
import math
import os
import pathlib
import platform
import resource
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT / "tools"))   # tools/devkit: scene builders, Cycles bake
sys.path.insert(0, str(HERE))             # benchmarks/: metrics, scenes

import numpy as np  # noqa: E402

TARGET = 0.05
PG_MAX_BOUNCES = 32
REF_SEEDS = (1001, 1002)

# Quality control sweep (after the photons x radius sweep, at one radius per case, see
# run_case): bake_until NOISE at these targets (photons capped), TIME at these budgets.
# A case may set its own qc_targets / qc_budgets / qc_cap / qc_radius.
QC_TARGETS = (0.10, 0.05, 0.03)
QC_BUDGETS = (2.0, 5.0, 10.0)
QC_PHOTON_CAP = 20_000_000

# scene, resolution per object, reference samples per half, Cycles samples, photons
# (one list, or {radius: list}), kernel radii. Measured 2026-12-13: 47 minutes on the
# shared 2-core machine, 32 of them Cycles at 512^2, 3 baking the two references not
# cached yet (cached until the UV layout changes); quality control ~1 minute per case.
FULL_CASES = [
    dict(scene="sphere", res=128, ref_spp=1024,
         cycles_spp=[4, 16, 64, 256, 1024],
         photons=[50_000, 200_000, 800_000, 3_200_000], radii=[1, 2, 4]),
    dict(scene="window_room", res=128, ref_spp=1024,
         cycles_spp=[4, 16, 64, 256, 1024],
         photons=[50_000, 200_000, 800_000, 3_200_000, 8_000_000], radii=[1, 2, 4]),
    dict(scene="cornell", res=128, ref_spp=1024,
         cycles_spp=[4, 16, 64, 256, 1024],
         photons=[50_000, 200_000, 800_000, 3_200_000, 8_000_000], radii=[1, 2, 4]),
    # 16 x the texels: the reference gets fewer samples (its noise is subtracted, and
    # 1.2 M compared texels make that subtraction precise), Photon Gather more photons.
    dict(scene="cornell", res=512, ref_spp=64,
         # Up to 1,024 samples so Cycles' time to 5 % is measured, not extrapolated
         # (3.7 % at 1,024 samples, 1,474 s, in the run of 2026-12-13).
         cycles_spp=[4, 16, 64, 256, 1024],
         # The same world-space kernel as r = 2 at 128^2 is r = 8 here (texels 4x
         # smaller): that is the radius the photon density calls for.
         photons={2: [2_000_000, 8_000_000],
                  4: [2_000_000, 8_000_000, 20_000_000],
                  8: [500_000, 2_000_000, 8_000_000]}, radii=[2, 4, 8]),
]
QUICK_CASES = [
    dict(scene="sphere", res=64, ref_spp=0, cycles_spp=[4, 16, 64, 256, 1024],
         photons=[20_000, 50_000, 200_000, 800_000], radii=[1, 2],
         # Small: one NOISE bake of a few rounds (the 131k-photon pilot gives ~2.3 % at
         # r=2 here), one TIME bake.
         qc_targets=[0.015], qc_budgets=[1.5], qc_cap=400_000),
]


# --------------------------------------------------------------------------------------
# Loading the add-on the way a script does (docs/interface.md)

from devkit import load_addon  # noqa: E402,F401  (used by headline.py too)


# --------------------------------------------------------------------------------------
# Measuring

def _status_kb(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise KeyError(key)


class PeakMemory:
    """Peak resident memory of this process while the block runs (see the module doc)."""
    method = None

    def __enter__(self):
        try:
            self.rss0 = _status_kb("VmRSS")
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            PeakMemory.method = "VmHWM after clear_refs reset (per bake)"
            self._hwm = True
        except OSError:
            self.rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            PeakMemory.method = "ru_maxrss (peak of the whole process so far)"
            self._hwm = False
        return self

    def __exit__(self, *exc):
        peak = _status_kb("VmHWM") if self._hwm else \
            resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        self.peak_mb = peak / 1024.0
        self.delta_mb = max(0, peak - self.rss0) / 1024.0
        return False


@contextlib.contextmanager
def quiet_stdout():
    """Silence Blender's C-level prints ("Info: Baking map saved ...") during a bake."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def log(text):
    print(text, flush=True)


def luminance(rgb):
    from photon_gather.engine.lights import LUMINANCE  # the add-on is loaded by then
    return np.asarray(rgb, dtype=np.float64)[..., :3] @ LUMINANCE


def interior_mask(covered):
    """Covered texels whose 8 neighbours are covered too: the engine's chart-interior
    rule (``noise.interior_texels``) with one id for "covered", so the benchmark compares
    the texels the noise estimate speaks of."""
    from photon_gather.engine import noise
    return noise.interior_texels(np.asarray(covered).astype(np.int32))


# --------------------------------------------------------------------------------------
# The two bakers

def bake_cycles(objects, res, spp, seed):
    """Cycles into one image per object; returns ({name: rgb}, {name: covered}, seconds)."""
    from devkit.cycles_bake import cycles_bake_timed
    from scenes import UV_MAP

    rgbs, covers, seconds = {}, {}, 0.0
    with quiet_stdout():
        for ob in objects:
            rgb, covered, s = cycles_bake_timed([ob], UV_MAP, res, res, samples=spp, seed=seed)
            rgbs[ob.name], covers[ob.name] = rgb, covered
            seconds += s
    return rgbs, covers, seconds


def bake_photon_gather(objects, photons, radius, seed=0, **quality):
    """One Photon Gather bake through the shared layer, read back and cleared again.
    ``quality``: bake_until / target_noise / time_budget, passed on to the settings
    (``photons`` is then the cap). Returns ({name: rgb}, seconds, report, trace stats)."""
    import bpy
    from photon_gather.operators import images as images_mod
    from photon_gather.operators import pipeline
    from photon_gather.operators.properties import to_settings
    import scenes

    settings = to_settings(bpy.context.scene.photon_gather, photons=int(photons),
                           kernel_radius=int(radius), atlas="OBJECT", uv_source="EXISTING",
                           uv_map=scenes.UV_MAP, max_bounces=PG_MAX_BOUNCES, seed=seed,
                           lighting="INDIRECT", keep_debug_maps=False, **quality)
    scenes.select_only(objects)
    with quiet_stdout():
        start = time.perf_counter()
        job = pipeline.BakeJob(bpy.context, settings, objects=objects)
        report = job.run()
        seconds = time.perf_counter() - start
    rgbs = {ob.name: images_mod.read_pixels(ob.photon_gather.lightmap)[..., :3].copy()
            for ob in objects}
    trace = getattr(job, "trace_result", None)
    stats = {"rays": int(trace.rays_cast), "deposits": int(trace.deposits)} if trace else {}
    with quiet_stdout():
        bpy.ops.photon_gather.clear()
    return rgbs, seconds, report, stats


# --------------------------------------------------------------------------------------
# Reference

def reference(case, bench, layout_hash, cache_dir):
    """(A, B, covered, seconds, cached) per object name, from the cache or baked now."""
    objects = bench.objects
    key = f"{case['scene']}_{case['res']}_{case['ref_spp']}x2_{layout_hash}.npz"
    path = cache_dir / key
    if path.is_file():
        data = np.load(path)
        out = {ob.name: (data[f"{ob.name}/A"], data[f"{ob.name}/B"], data[f"{ob.name}/covered"])
               for ob in objects}
        return out, float(data["seconds"]), True, path
    log(f"  reference: Cycles 2 x {case['ref_spp']} samples (not cached yet) ...")
    a, cov, sa = bake_cycles(objects, case["res"], case["ref_spp"], REF_SEEDS[0])
    b, _, sb = bake_cycles(objects, case["res"], case["ref_spp"], REF_SEEDS[1])
    cache_dir.mkdir(parents=True, exist_ok=True)
    arrays = {"seconds": np.array(sa + sb)}
    for ob in objects:
        arrays[f"{ob.name}/A"] = a[ob.name]
        arrays[f"{ob.name}/B"] = b[ob.name]
        arrays[f"{ob.name}/covered"] = cov[ob.name]
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
    return {ob.name: (a[ob.name], b[ob.name], cov[ob.name]) for ob in objects}, sa + sb, False, path


# --------------------------------------------------------------------------------------
# One case

def run_case(case, cache_dir):
    import bpy
    import metrics
    import scenes

    photon_gather = sys.modules["photon_gather"]
    if not hasattr(bpy.types.Scene, "photon_gather"):
        photon_gather.register()
    name, res = case["scene"], case["res"]
    log(f"== {name} at {res}x{res} per object")
    bench = scenes.BUILDERS[name]()
    max_radius = max(case["radii"])
    layout_hash = scenes.shared_unwrap(bench, res, max_radius)
    objects = bench.objects

    info = {"scene": name, "res": res, "objects": [ob.name for ob in objects],
            "notes": bench.notes, "layout_hash": layout_hash}
    ref_halves = None
    if case["ref_spp"] > 0:
        ref_halves, ref_seconds, cached, path = reference(case, bench, layout_hash, cache_dir)
        info.update(ref_spp_per_half=case["ref_spp"], ref_seconds=round(ref_seconds, 2),
                    ref_cached=cached, ref_cache=str(path.relative_to(ROOT))
                    if path.is_relative_to(ROOT) else str(path))
        log(f"  reference: {'cached' if cached else 'baked'}, Cycles 2 x {case['ref_spp']} "
            f"samples, {ref_seconds:.1f} s to bake")

    rows = []
    cycles_runs = []
    for spp in case["cycles_spp"]:
        with PeakMemory() as mem:
            rgbs, covers, seconds = bake_cycles(objects, res, spp, seed=0)
        cycles_runs.append((spp, rgbs, seconds, mem))
        log(f"  cycles {spp:5d} samples: {seconds:7.2f} s")
        if ref_halves is None:
            ref_halves = {n: (None, None, c) for n, c in covers.items()}

    masks = {ob.name: interior_mask(ref_halves[ob.name][2]) for ob in objects}
    n_texels = int(sum(m.sum() for m in masks.values()))
    info["compared_texels"] = n_texels

    def pooled(images):
        return np.concatenate([luminance(images[ob.name])[masks[ob.name]] for ob in objects])

    if bench.analytic is not None:
        ref = np.full(n_texels, bench.analytic)
        ref_var = None
        info["reference"] = f"analytic E_ind/pi = {bench.analytic:.6g}"
        if ref_halves[objects[0].name][0] is not None:
            a = pooled({n: v[0] for n, v in ref_halves.items()})
            b = pooled({n: v[1] for n, v in ref_halves.items()})
            full = (a + b) / 2
            var = metrics.reference_noise_var(a, b)
            info["cycles_reference_check"] = {
                "energy_ratio": round(metrics.energy_ratio(full, ref), 5),
                "rel_rmse_corrected": round(metrics.relative_rmse(full, ref, None, var), 5),
                "rel_noise": round(math.sqrt(var) / ref.mean(), 5),
            }
    else:
        a = pooled({n: v[0] for n, v in ref_halves.items()})
        b = pooled({n: v[1] for n, v in ref_halves.items()})
        ref = (a + b) / 2
        ref_var = metrics.reference_noise_var(a, b)
        info["reference"] = f"Cycles (A + B) / 2, 2 x {case['ref_spp']} samples"
        info["reference_rel_noise"] = round(math.sqrt(ref_var) / ref.mean(), 5)

    def row(baker, amount, radius, seconds, values, mem, extra=None):
        r = {"baker": baker, "scene": name, "res": res,
             "photons" if baker.startswith("photon_gather") else "samples": int(amount),
             "radius": radius, "seconds": round(seconds, 3),
             "rel_rmse": round(metrics.relative_rmse(values, ref, None, ref_var), 5),
             "rel_rmse_raw": round(metrics.relative_rmse(values, ref), 5),
             "energy_ratio": round(metrics.energy_ratio(values, ref), 5),
             "bias": round(metrics.bias_part(values, ref), 5),
             "peak_mem_MB": round(mem.delta_mb, 1), "peak_rss_MB": round(mem.peak_mb, 1)}
        if extra:
            r.update(extra)
        return r

    for spp, rgbs, seconds, mem in cycles_runs:
        rows.append(row("cycles", spp, None, seconds, pooled(rgbs), mem))
        log(f"  cycles {spp:5d} samples: rel RMSE {rows[-1]['rel_rmse']:.4f}")

    for radius in ([] if case.get("skip_photon_gather") else case["radii"]):
        counts = case["photons"]
        for photons in (counts[radius] if isinstance(counts, dict) else counts):
            with PeakMemory() as mem:
                rgbs, seconds, report, stats = bake_photon_gather(objects, photons, radius)
            rows.append(row("photon_gather", photons, radius, seconds, pooled(rgbs), mem,
                            pg_extra(report, stats)))
            log(f"  photon gather r={radius} {photons:9d} photons: {seconds:7.2f} s, "
                f"rel RMSE {rows[-1]['rel_rmse']:.4f}, est. noise "
                f"{fmt_noise(rows[-1]['est_noise'])}, energy {rows[-1]['energy_ratio']:.4f}")

    # Quality control: bake_until NOISE / TIME at one radius. Kept apart from `rows` (own
    # list, own baker names), so these bakes never enter the time-to-5 % curves or the
    # equal-time comparison.
    qc_rows = []
    if not case.get("skip_photon_gather"):
        radius, why = qc_radius(case, rows)
        info["qc_radius"], info["qc_radius_choice"] = radius, why
        log(f"  quality control at r={radius} ({why})")
        cap = int(case.get("qc_cap", QC_PHOTON_CAP))
        runs = [("NOISE", dict(bake_until="NOISE", target_noise=float(t)))
                for t in case.get("qc_targets", QC_TARGETS)]
        runs += [("TIME", dict(bake_until="TIME", time_budget=float(b)))
                 for b in case.get("qc_budgets", QC_BUDGETS)]
        for mode, quality in runs:
            with PeakMemory() as mem:
                rgbs, seconds, report, stats = bake_photon_gather(objects, cap, radius,
                                                                  **quality)
            extra = pg_extra(report, stats)
            extra.update(mode=mode, photons_cap=cap, photons=int(report.photons),
                         target_noise=quality.get("target_noise"),
                         time_budget=quality.get("time_budget"),
                         warnings=list(report.warnings))
            r = row(f"photon_gather_{mode.lower()}", report.photons, radius, seconds,
                    pooled(rgbs), mem, extra)
            qc_rows.append(r)
            goal = (f"target {quality['target_noise']:.1%}" if mode == "NOISE" else
                    f"budget {quality['time_budget']:g} s")
            log(f"  quality control {mode} {goal}: {seconds:7.2f} s, "
                f"{report.photons:,} photons in {report.rounds} rounds, est. noise "
                f"{fmt_noise(r['est_noise'])}, rel RMSE {r['rel_rmse']:.4f}"
                + "".join(f"\n    warning: {w}" for w in qc_warnings(r)))
    return info, rows, qc_rows


def pg_extra(report, stats):
    """The Photon Gather fields of a row beyond the error: stages, counts, noise estimate."""
    return {"stage_seconds": {k: round(v, 3) for k, v in report.stage_seconds.items()},
            "photons_emitted": int(report.photons), **stats,
            "gather_method": report.gather_method,
            "est_noise": None if report.noise is None else round(float(report.noise), 5),
            "photons_for_target": int(report.photons_for_target),
            "target_noise_setting": float(report.target_noise),
            "rounds": int(report.rounds)}


def qc_radius(case, rows):
    """The radius of the quality-control sweep and why: the case's ``qc_radius`` (or
    --qc-radius) where set, else the radius that reached 5 % first in the photons x
    radius sweep, else (none reached it) the largest radius."""
    if case.get("qc_radius") is not None:
        return int(case["qc_radius"]), "set for this run"
    ttt = time_to_target(rows)
    reached = {int(k.split("=")[1]): v for k, v in ttt.items()
               if k.startswith("Photon Gather r=") and "(" not in k and v is not None}
    if reached:
        best = min(reached, key=reached.get)
        return best, f"reached {TARGET:.0%} first in the sweep, {reached[best]:.2f} s"
    return max(case["radii"]), f"largest radius (none reached {TARGET:.0%} in the sweep)"


def qc_warnings(r):
    """The warnings of a quality-control bake that speak of its goal (target not reached,
    budget too short), not the scene's."""
    return [w for w in r.get("warnings", []) if "not reached" in w or "Time budget" in w]


def fmt_noise(v):
    return "-" if v is None else f"{v:.4f}"


# --------------------------------------------------------------------------------------
# Summaries, table, plot

def curves(rows):
    """{label: (times, errors)} for one case: Cycles, and Photon Gather per radius (the
    photons x radius sweep only: any other baker, e.g. a quality-control bake, is left
    out)."""
    out = {}
    for r in rows:
        if r["baker"] not in ("cycles", "photon_gather"):
            continue
        label = "Cycles" if r["baker"] == "cycles" else f"Photon Gather r={r['radius']}"
        out.setdefault(label, ([], []))
        out[label][0].append(r["seconds"])
        out[label][1].append(r["rel_rmse"])
    return out


def time_to_target(rows, target=TARGET):
    import metrics

    result = {}
    for label, (t, e) in curves(rows).items():
        result[label] = metrics.time_to_error(t, e, target)
        if result[label] is None:
            result[label + " (extrapolated)"] = metrics.extrapolated_time_to_error(t, e, target)
    # The best Photon Gather setting: the radius that gets there first.
    radii = [k for k in result if k.startswith("Photon Gather r=") and "(" not in k]
    if radii:
        reached = [result[k] for k in radii if result[k] is not None]
        result["Photon Gather (best radius)"] = min(reached) if reached else None
        if not reached:
            result["Photon Gather (best radius) (extrapolated)"] = min(
                (result[k + " (extrapolated)"] for k in radii
                 if result.get(k + " (extrapolated)") is not None), default=None)
    cyc, best = result.get("Cycles"), result.get("Photon Gather (best radius)")
    result["ratio Cycles / Photon Gather"] = (cyc / best) if cyc and best else None
    # Where a baker stopped short of the target: the same ratio with its extrapolated
    # time (an estimate, never mixed into the measured figure above).
    cyc_e = cyc or result.get("Cycles (extrapolated)")
    best_e = best or result.get("Photon Gather (best radius) (extrapolated)")
    if result["ratio Cycles / Photon Gather"] is None and cyc_e and best_e:
        result["ratio (with extrapolation)"] = cyc_e / best_e
    return result


def fmt(v, digits=2, unit=""):
    if v is None:
        return "not reached"
    return f"{v:.{digits}f}{unit}"


def honesty_summary(rows):
    """metrics.ratio_summary of est_noise / rel_rmse over a case's Photon Gather sweep
    (None where no run has an estimate, e.g. a results.json from before it)."""
    import metrics

    pg = [r for r in rows if r["baker"] == "photon_gather"]
    return metrics.ratio_summary([r.get("est_noise") for r in pg], [r["rel_rmse"] for r in pg])


def fmt_count(n):
    """50k, 3.2M: photon counts in a table cell."""
    if n >= 1_000_000:
        return f"{n / 1e6:g}M"
    if n >= 1000:
        return f"{n / 1e3:g}k"
    return str(n)


def honesty_lines(rows_by_case):
    import metrics

    lines = ["", "## Is the noise estimate honest?", "",
             "Every bake reports `report.noise`, an estimate of the lightmap's relative RMSE "
             "noise over chart-interior texels from two independent photon halves "
             "(`engine/noise.py`). Here: est. noise / measured rel RMSE (the "
             "noise-corrected one) for every Photon Gather run of the photons x radius "
             "sweep. The estimate is noise only; the measured error is noise + kernel blur "
             "(bias), so the ratio is ~1 where noise dominates (the sphere: analytic "
             "reference, uniform lighting, nothing to blur) and < 1 where blur matters "
             "(large radius, many photons, lighting that bends within a kernel). Each ratio is "
             "one sample (a few % spread on a few thousand texels), and the runs of a sweep "
             "share seed 0, so a larger run repeats a smaller one's first photons: their "
             "ratios move together.", "",
             "| case | runs | median ratio | range | median by radius |",
             "| --- | ---: | ---: | --- | --- |"]
    detail = []
    for key, rows in rows_by_case.items():
        pg = [r for r in rows if r["baker"] == "photon_gather"]
        if not pg:
            continue
        s = honesty_summary(rows)
        if s is None:
            lines.append(f"| {key} | 0 | - | - | no estimate recorded (a run before "
                         "`report.noise`) |")
            continue
        by_radius = []
        for radius in sorted({r["radius"] for r in pg}):
            mine = sorted((r for r in pg if r["radius"] == radius), key=lambda r: r["photons"])
            rs = metrics.ratio_summary([r.get("est_noise") for r in mine],
                                       [r["rel_rmse"] for r in mine])
            if rs is not None:
                by_radius.append(f"r={radius}: {rs['median']:.2f}")
            cells = ", ".join(
                f"{fmt_count(r['photons'])}: " + (
                    f"{r['est_noise'] / r['rel_rmse']:.2f}"
                    if r.get("est_noise") is not None and r["rel_rmse"] > 0 else "-")
                for r in mine)
            detail.append(f"| {key} | {radius} | {cells} |")
        lines.append(f"| {key} | {s['n']} | {s['median']:.2f} | {s['min']:.2f} - "
                     f"{s['max']:.2f} | {', '.join(by_radius)} |")
    if detail:
        lines += ["", "Per run (photons: ratio, photons ascending):", "",
                  "| case | radius | est. noise / measured |", "| --- | ---: | --- |", *detail]
    return lines


def quality_lines(qc_by_case, infos):
    lines = ["", "## Quality control", ""]
    qc_rows = [r for rows in (qc_by_case or {}).values() for r in rows]
    if not qc_rows:
        return lines + ["Not in this run (a results.json from before `bake_until`, or "
                        "`--skip-photon-gather`)."]
    radii = {f"{i['scene']} {i['res']}": (i.get("qc_radius"), i.get("qc_radius_choice"))
             for i in infos}
    lines += ["`bake_until='NOISE'` (trace in rounds until the estimated noise is at most "
              "`target_noise`; photons capped) and `bake_until='TIME'` (rounds for about "
              "`time_budget` seconds of bake), per case at one radius: "
              + "; ".join(f"{k} r={r} ({why})" for k, (r, why) in radii.items()
                          if k in qc_by_case and qc_by_case[k])
              + ". Measured: the noise-corrected rel RMSE, as in the sweep. These bakes "
              "are not in the time-to-5 % curves or the equal-time comparison.", "",
              "| case | mode | target / budget | radius | seconds | photons | rounds | "
              "est. noise | measured rel RMSE | est. / measured | energy ratio | outcome |",
              "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]
    for key, rows in qc_by_case.items():
        for r in rows:
            est = r.get("est_noise")
            ratio = f"{est / r['rel_rmse']:.2f}" if est is not None and r["rel_rmse"] > 0 \
                else "-"
            if r["mode"] == "NOISE":
                goal = f"{r['target_noise']:.1%}"
                met = est is not None and est <= r["target_noise"]
                outcome = (f"est. {'at or below' if met else 'above'} target; measured "
                           f"{r['rel_rmse'] / r['target_noise']:.2f} x target")
            else:
                goal = f"{r['time_budget']:g} s"
                outcome = f"{r['seconds'] / r['time_budget']:.2f} x budget"
            notes = qc_warnings(r)
            if notes:
                outcome += " (" + "; ".join(notes) + ")"
            lines.append(
                f"| {key} | {r['mode']} | {goal} | {r['radius']} | {r['seconds']:.2f} | "
                f"{r['photons']:,} | {r['rounds']} | {fmt_noise(est)} | {r['rel_rmse']:.4f} | "
                f"{ratio} | {r['energy_ratio']:.4f} | {outcome} |")
    return lines


TUNED_HEADER = ("\n---\n\n# Tuned sweep (not the default settings)\n\nBelow: the sweep of "
                "`benchmarks/run.py` without `--headline`: per-object atlas, kernel radius and "
                "max_bounces 32 set by the benchmark, the engine driven through its internal "
                "BakeJob. It shows what the engine can do when tuned, not what a user gets at "
                "the defaults (that is the headline above).\n\n")


def write_markdown(path, meta, infos, rows_by_case, ttt_by_case, qc_by_case=None):
    """results.md: the headline tables first where ``path``'s folder has a headline.json
    (benchmarks/headline.py), this tuned sweep below them."""
    text = tuned_markdown(meta, infos, rows_by_case, ttt_by_case, qc_by_case)
    headline_json = path.parent / "headline.json"
    if headline_json.is_file():
        import headline
        text = headline.markdown(json.loads(headline_json.read_text())) + TUNED_HEADER + text
    path.write_text(text)


def tuned_markdown_from_json(out):
    """The tuned sweep's markdown from ``out``/results.json, or None where there is none."""
    path = out / "results.json"
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    rows_by_case, qc_by_case = {}, {}
    for r in data["rows"]:
        rows_by_case.setdefault(f"{r['scene']} {r['res']}", []).append(r)
    for r in data.get("quality_control", []):
        qc_by_case.setdefault(f"{r['scene']} {r['res']}", []).append(r)
    ttt_by_case = {key: time_to_target(rows) for key, rows in rows_by_case.items()}
    return tuned_markdown(data["meta"], data["cases"], rows_by_case, ttt_by_case, qc_by_case)


def tuned_markdown(meta, infos, rows_by_case, ttt_by_case, qc_by_case=None):
    lines = ["# Photon Gather vs Cycles: error against run time", "",
             f"Generated by `benchmarks/run.py{' --quick' if meta['quick'] else ''}` on "
             f"{meta['date']} ({meta['machine']}). One run per point on a shared machine: "
             "timings are noisy; compare ratios within this run.", "",
             *[f"Note: {n}" for n in meta.get("notes", [])], *([""] if meta.get("notes") else []),
             "Error: relative RMSE of the luminance over interior covered texels, with the "
             "reference's own noise subtracted (benchmarks/metrics.py); `raw` is without the "
             "subtraction. Bias: |energy ratio - 1| (the error of the mean). Memory: rise of "
             "the process's peak resident set during the bake (peak_mem) / absolute peak.",
             "", "![error vs time](error_vs_time.png)", "",
             f"## Time to reach {TARGET:.0%} error (seconds)", "",
             "| case | Cycles | Photon Gather (best radius) | PG r=1 | PG r=2 | PG r=4 | "
             "PG r=8 | ratio Cycles / PG |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    def cell(ttt, label):
        value = ttt.get(label)
        if value is None and ttt.get(label + " (extrapolated)") is not None:
            return f"not reached (~{ttt[label + ' (extrapolated)']:.0f} extrapolated)"
        return fmt(value) if label in ttt else "-"

    for key, ttt in ttt_by_case.items():
        ratio = fmt(ttt.get("ratio Cycles / Photon Gather"))
        if ttt.get("ratio (with extrapolation)") is not None:
            ratio = f"~{ttt['ratio (with extrapolation)']:.1f} (extrapolated)"
        lines.append(f"| {key} | {cell(ttt, 'Cycles')} | "
                     f"{cell(ttt, 'Photon Gather (best radius)')} | "
                     f"{cell(ttt, 'Photon Gather r=1')} | {cell(ttt, 'Photon Gather r=2')} | "
                     f"{cell(ttt, 'Photon Gather r=4')} | {cell(ttt, 'Photon Gather r=8')} | "
                     f"{ratio} |")
    lines += ["", "Measured: log-log interpolation along the measured curve; best radius: the "
              "radius that gets there first. \"Extrapolated\": an estimate "
              "only, continuing the curve from its slowest point at the Monte Carlo rate "
              "(error ~ time^-1/2; optimistic where the error levels off)."]
    import metrics
    lines += ["", "## Equal time", "",
              "Where Photon Gather (its best radius at each time) is not below Cycles, at 40 "
              "log-spaced times from 1 s on where both were measured "
              "(`metrics.equal_time_losses`):", ""]
    for key, rows in rows_by_case.items():
        cycles = [(r["seconds"], r["rel_rmse"]) for r in rows if r["baker"] == "cycles"]
        radii = sorted({r["radius"] for r in rows if r["baker"] == "photon_gather"})
        curves = [[(r["seconds"], r["rel_rmse"]) for r in rows
                   if r["baker"] == "photon_gather" and r["radius"] == k] for k in radii]
        if not cycles or not curves:
            continue
        losses, compared = metrics.equal_time_losses(cycles, curves)
        text = ", ".join(f"{t:.1f} s ({pg:.3f} vs Cycles {c:.3f})" for t, c, pg in losses)
        lines.append(f"- {key}: compared at {compared} times; "
                     + (f"not lower at {text}" if losses else "lower at every one"))
    lines += honesty_lines(rows_by_case)
    lines += quality_lines(qc_by_case, infos)
    lines += ["", "## References", "",
              "| case | objects | compared texels | reference | reference noise (rel.) | "
              "bake seconds | check |", "| --- | --- | ---: | --- | ---: | ---: | --- |"]
    for info in infos:
        check = info.get("cycles_reference_check")
        check = (f"Cycles 2x{info.get('ref_spp_per_half')} vs analytic: energy "
                 f"{check['energy_ratio']:.4f}, rel RMSE {check['rel_rmse_corrected']:.4f}"
                 if check else "")
        lines.append(f"| {info['scene']} {info['res']} | {len(info['objects'])} | "
                     f"{info['compared_texels']} | {info['reference']} | "
                     f"{info.get('reference_rel_noise', 0):.4f} | "
                     f"{info.get('ref_seconds', '-')}{' (cached)' if info.get('ref_cached') else ''} "
                     f"| {check} |")
    lines += ["", "## Every run", "",
              "| scene | res | baker | photons / samples | radius | seconds | rel RMSE | "
              "raw | est. noise | energy ratio | bias | peak_mem MB | peak RSS MB |",
              "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for rows in rows_by_case.values():
        for r in rows:
            amount = r.get("photons", r.get("samples"))
            lines.append(
                f"| {r['scene']} | {r['res']} | {'Photon Gather' if r['baker'] == 'photon_gather' else 'Cycles'} "
                f"| {amount:,} | {r['radius'] if r['radius'] is not None else '-'} | "
                f"{r['seconds']:.2f} | {r['rel_rmse']:.4f} | {r['rel_rmse_raw']:.4f} | "
                f"{fmt_noise(r.get('est_noise'))} | {r['energy_ratio']:.4f} | {r['bias']:.4f} | "
                f"{r['peak_mem_MB']:.0f} | {r['peak_rss_MB']:.0f} |")
    largest = {}
    for key, rows in rows_by_case.items():
        pg = [r for r in rows if r["baker"] == "photon_gather"]
        if pg:
            top = max(pg, key=lambda r: (r["photons"], r["radius"]))
            largest[key] = top
    if largest:
        lines += ["", "## Photon Gather stage seconds at the largest photon count", "",
                  "| case | photons | radius | " + " | ".join(
                      next(iter(largest.values()))["stage_seconds"].keys()) + " | total |",
                  "| --- | ---: | ---: |" + " ---: |" * (len(next(iter(largest.values()))["stage_seconds"]) + 1)]
        for key, r in largest.items():
            lines.append(f"| {key} | {r['photons']:,} | {r['radius']} | " + " | ".join(
                f"{v:.2f}" for v in r["stage_seconds"].values()) + f" | {r['seconds']:.2f} |")
    return "\n".join(lines) + "\n"


def write_plot(path, rows_by_case):
    import matplotlib
    import metrics
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(rows_by_case)
    cols = min(2, n)
    nrows = (n + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(6.2 * cols, 4.6 * nrows), squeeze=False)
    styles = {"Cycles": dict(color="black", marker="s"),
              "Photon Gather r=1": dict(color="tab:blue", marker="o"),
              "Photon Gather r=2": dict(color="tab:orange", marker="o"),
              "Photon Gather r=4": dict(color="tab:green", marker="o"),
              "Photon Gather r=8": dict(color="tab:red", marker="o")}
    for ax, (key, rows) in zip(axes.ravel(), rows_by_case.items()):
        for label, (t, e) in curves(rows).items():
            order = np.argsort(t)
            t = np.asarray(t)[order]
            e = np.maximum(np.asarray(e)[order], 1e-4)  # a 0 cannot be drawn on a log axis
            ax.plot(t, e, label=label, **styles.get(label, {"marker": "o"}))
        ax.axhline(TARGET, color="grey", linestyle="--", linewidth=1, label=f"{TARGET:.0%}")
        metrics.log_error_axes(ax, key, "wall time (s)", "relative RMSE (reference noise removed)")
    metrics.save_grid(fig, axes, n, path, 110)


def print_summary(ttt_by_case, rows_by_case=None, qc_by_case=None):
    log("")
    log(f"Time to reach {TARGET:.0%} error (wall seconds):")
    for key, ttt in ttt_by_case.items():
        log(f"  {key}: Cycles {fmt(ttt.get('Cycles'), unit=' s')}, Photon Gather "
            f"{fmt(ttt.get('Photon Gather (best radius)'), unit=' s')} (best radius; "
            + ", ".join(f"r={r} {fmt(ttt.get(f'Photon Gather r={r}'), unit=' s')}"
                        for r in (1, 2, 4)
                        if f"Photon Gather r={r}" in ttt)
            + f"), ratio Cycles / Photon Gather {fmt(ttt.get('ratio Cycles / Photon Gather'))}"
            + (f" (with extrapolation ~{ttt['ratio (with extrapolation)']:.1f}: Cycles "
               f"~{fmt(ttt.get('Cycles') or ttt.get('Cycles (extrapolated)'), 0)} s, PG "
               f"~{fmt(ttt.get('Photon Gather (best radius)') or ttt.get('Photon Gather (best radius) (extrapolated)'), 0)} s)"
               if ttt.get("ratio (with extrapolation)") else ""))
    if rows_by_case:
        log("Noise estimate / measured rel RMSE (Photon Gather sweep):")
        for key, rows in rows_by_case.items():
            s = honesty_summary(rows)
            log(f"  {key}: " + ("no estimate recorded" if s is None else
                                f"median {s['median']:.2f}, range {s['min']:.2f}-"
                                f"{s['max']:.2f} over {s['n']} runs"))
    for key, qc in (qc_by_case or {}).items():
        if qc:
            log(f"Quality control, {key} (r={qc[0]['radius']}):")
        for r in qc:
            goal = (f"target {r['target_noise']:.1%}" if r["mode"] == "NOISE" else
                    f"budget {r['time_budget']:g} s")
            log(f"  {r['mode']:5s} {goal:14s} {r['seconds']:7.2f} s, {r['photons']:>11,} "
                f"photons, {r['rounds']} rounds, est. {fmt_noise(r['est_noise'])}, "
                f"measured {r['rel_rmse']:.4f}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--headline", action="store_true",
                        help="the headline benchmark at the DEFAULT settings "
                             "(benchmarks/headline.py); with --quick its smoke run")
    parser.add_argument("--quick", action="store_true",
                        help="one small scene, few points (about 10 s): a smoke run")
    parser.add_argument("--out", default=None,
                        help="folder for results.md, results.json, error_vs_time.png "
                             "(default benchmarks/results; --headline --quick: "
                             "/tmp/photon-gather-headline-quick)")
    parser.add_argument("--photons", default=None,
                        help="--headline: comma-separated photon counts replacing each "
                             "case's list (a check; the headline's figures need the lists)")
    parser.add_argument("--cached-only", action="store_true",
                        help="--headline: skip a case whose Cycles reference or curve is "
                             "not cached, instead of baking it (minutes to half an hour)")
    parser.add_argument("--fresh-cycles", action="store_true",
                        help="--headline: bake and time Cycles' curves again instead of "
                             "the cached images and the timing probe")
    parser.add_argument("--cache", default=str(HERE / "cache"),
                        help="folder of cached Cycles references")
    parser.add_argument("--report-only", action="store_true",
                        help="rewrite results.md and the plot from --out/results.json")
    parser.add_argument("--cycles-samples", default=None,
                        help="comma-separated Cycles sample counts replacing each case's sweep")
    parser.add_argument("--skip-photon-gather", action="store_true",
                        help="run only the Cycles points (to extend a Cycles curve)")
    parser.add_argument("--merge", action="store_true",
                        help="--headline: keep the cases of --out/headline.json this run "
                             "does not run (each case's figures are still from one run)")
    parser.add_argument("--only", action="append", default=None,
                        help="run only the cases named SCENE or SCENE:RES (repeatable; "
                             "--headline: a case key such as cornell_gen_128, or a scene)")
    parser.add_argument("--denoiser", choices=("AUTO", "OIDN", "NONE"), default=None,
                        help="--headline: bake Photon Gather with this denoiser instead of "
                             "the default (a diagnostic, not the headline)")
    parser.add_argument("--qc-radius", type=int, default=None,
                        help="kernel radius of the quality-control (NOISE / TIME) bakes, "
                             "instead of the radius that reached 5 %% first")
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = "/tmp/photon-gather-headline-quick" if (args.headline and args.quick) \
            else str(HERE / "results")
    if args.headline:
        import headline
        return headline.main(args)

    out = pathlib.Path(args.out)
    if args.report_only:
        data = json.loads((out / "results.json").read_text())
        rows_by_case, ttt_by_case, qc_by_case = {}, {}, {}
        for r in data["rows"]:
            rows_by_case.setdefault(f"{r['scene']} {r['res']}", []).append(r)
        for r in data.get("quality_control", []):  # absent in a results.json before it
            qc_by_case.setdefault(f"{r['scene']} {r['res']}", []).append(r)
        for key, rows in rows_by_case.items():
            ttt_by_case[key] = time_to_target(rows)
        data["time_to_target"] = ttt_by_case
        (out / "results.json").write_text(json.dumps(data, indent=1))
        write_markdown(out / "results.md", data["meta"], data["cases"], rows_by_case,
                       ttt_by_case, qc_by_case)
        write_plot(out / "error_vs_time.png", rows_by_case)
        print_summary(ttt_by_case, rows_by_case, qc_by_case)
        return 0

    load_addon()
    cases = QUICK_CASES if args.quick else FULL_CASES
    if args.only:
        cases = [c for c in cases if c["scene"] in args.only or
                 f"{c['scene']}:{c['res']}" in args.only]
    if args.cycles_samples or args.skip_photon_gather or args.qc_radius is not None:
        cases = [dict(c) for c in cases]  # the radii stay: they set the UV padding
        for case in cases:
            if args.cycles_samples:
                case["cycles_spp"] = [int(v) for v in args.cycles_samples.split(",")]
            case["skip_photon_gather"] = args.skip_photon_gather
            if args.qc_radius is not None:
                case["qc_radius"] = args.qc_radius
    out.mkdir(parents=True, exist_ok=True)
    cache_dir = pathlib.Path(args.cache)

    import bpy
    t0 = time.perf_counter()
    infos, rows_by_case, ttt_by_case, qc_by_case = [], {}, {}, {}

    def write_all():
        meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"),
                "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.system()}",
                "blender": bpy.app.version_string, "quick": args.quick,
                "total_seconds": round(time.perf_counter() - t0, 1), "target": TARGET,
                "peak_memory_method": PeakMemory.method,
                "photon_gather_max_bounces": PG_MAX_BOUNCES,
                "photon_gather_processes": getattr(
                    bpy.context.scene.photon_gather, "processes", "n/a"),
                "cycles": "DIFFUSE bake, INDIRECT, no clamping, no denoising, no adaptive "
                          "sampling, 64 bounces, CPU"}
        (out / "results.json").write_text(json.dumps(
            {"meta": meta, "cases": infos, "time_to_target": ttt_by_case,
             "rows": [r for rows in rows_by_case.values() for r in rows],
             # bake_until NOISE / TIME: apart from "rows", never in the time-to-5 % curves
             "quality_control": [r for rows in qc_by_case.values() for r in rows]},
            indent=1))
        write_markdown(out / "results.md", meta, infos, rows_by_case, ttt_by_case,
                       qc_by_case)
        write_plot(out / "error_vs_time.png", rows_by_case)

    for case in cases:
        info, rows, qc_rows = run_case(case, cache_dir)
        key = f"{case['scene']} {case['res']}"
        infos.append(info)
        rows_by_case[key] = rows
        qc_by_case[key] = qc_rows
        ttt_by_case[key] = time_to_target(rows)
        write_all()  # after every case: an interrupted run keeps what it measured
    total = time.perf_counter() - t0

    print_summary(ttt_by_case, rows_by_case, qc_by_case)
    log(f"wrote {out / 'results.md'}, results.json, error_vs_time.png ({total:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
