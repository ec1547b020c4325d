"""The headline benchmark: what a user gets at the DEFAULT settings, against Cycles.

    .venv/bin/python benchmarks/run.py --headline            # the headline table
    .venv/bin/python benchmarks/run.py --headline --quick    # smoke run (~1-2 min)
    .venv/bin/python benchmarks/run.py --headline --report-only

Photon Gather is driven only through its public names (docs/interface.md): the scene's
``scene.photon_gather`` settings, of which only ``photons`` and ``resolution`` are set
(plus ``uv_source='EXISTING'`` and ``uv_map`` where the scene brings its own lightmap
UVs), and ``bpy.ops.photon_gather.bake()`` / ``clear()`` / ``unwrap()``; the result is read
from ``ob.photon_gather.lightmap``. Everything else (atlas, kernel, bounces, gather,
processes) is the add-on's default, whatever the engine's defaults are on the day.

Per case (scene x layout x resolution):

1. the scene (benchmarks/scenes.py) and its lightmap layout: the add-on's own
   ``unwrap()`` at the defaults (the layout a default bake generates; the bake's layout
   is checked against it), Blender's Lightmap Pack, or Blender's Smart UV Project; one UV
   space for all objects (the default scene atlas);
2. the reference: Cycles DIFFUSE / INDIRECT, 64 bounces, no clamping / denoising /
   adaptive sampling, as two half references of ``ref_spp`` samples (seeds 1001, 1002),
   whose noise is subtracted (metrics.py); cached in benchmarks/cache/ keyed by a hash of
   the layout, meshes, materials and lights;
3. Cycles' error curve: bakes at ``cycles_spp`` samples (seed 0), cached the same way
   (the images depend only on the layout). Their seconds are modelled for the machine
   as it is during this run: a fresh timing probe (two small sample counts, fitted
   seconds = t0 + k * samples; a fixed-sample bake is linear in samples) gives the
   seconds at every sample count. The seconds measured when the cache was made are kept
   too. The probe's larger count is 8x its smaller one (8 and 64 samples; 4 and 32 at
   1352^2), each baked twice and the faster kept, so a load spike does not set the slope.
   ``--fresh-cycles`` bakes and times the whole curve again instead;
4. Photon Gather at the defaults for each photon count of ``photons``, timed around
   ``bpy.ops.photon_gather.bake()``, cleared right after;
5. per run: the error over the compared texels (interior texels Cycles covers, less those
   hidden under objects resting on a floor): relative
   RMSE (noise-subtracted), energy ratio ours / Cycles, the relative RMSE per surface
   (object) and max / median over surfaces (where objects rest on a floor, without the
   floor's 1.5-texel band around them: there a texel average and Cycles' texel-centre
   sample differ by definition, as issue 9 measures the floor; the band's own error is
   its own column), and where objects rest on a floor the floor's
   error outside a 1.5-texel band around them (texels under them excluded; footprints
   from the geometry) against the other surfaces' error. Per case: time to 5 % for both
   bakers and their ratio; for a Lightmap-Pack layout, the error ratio to the generated
   atlas's case at equal photons.

Writes headline.json and headline_error_vs_time.png into --out and puts the headline
tables at the top of results.md (the tuned sweep of ``run.py`` stays below them).
"""
import datetime
import json
import math
import os
import pathlib
import platform
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent

TARGET = 0.05
REF_SEEDS = (1001, 1002)
CYCLES_SEED = 0
BAND_TEXELS = 1.5
CONTACT_TEXELS = 0.5  # vertices within half a floor texel of the floor: where it rests

# Goals of issue 9 (reported met / missed in results.md).
GOAL_ENERGY = 0.02
GOAL_SURFACE_SPREAD = 1.5
GOAL_SPEEDUP = {"cornell_gen_128": 10.0, "cornell_gen_512": 30.0,
                # issue 10: the daylight rooms
                "window_sky_128": 10.0, "window_sun_128": 10.0}
GOAL_LAYOUT_RATIO = 1.3
# Goals of issue 16: against Cycles + OIDN (the bake users pick), energy within 1 %.
GOAL_SPEEDUP_OIDN = {"cornell_gen_128": 3.0, "cornell_gen_512": 5.0}
GOAL_ENERGY_OIDN = 0.01
# Cycles + OIDN as a lightmapper does it: every chart dilated into the empty texels
# (Blender's bake margin, 16 texels by default), then OIDN's RTLightmap filter (HDR,
# autoexposure) over the whole image.
OIDN_MARGIN = 16

# Resolutions: the default atlas is ONE image for the scene, so "128^2 per object" is an
# image with as many texels as N objects of 128^2 each: side 128 sqrt(N), rounded to 8
# (Cornell box and the bunny room: 7 objects, 336^2 = 0.98 x 7 x 128^2; 1352^2 = 0.997 x
# 7 x 512^2). The charts get texels by their area, as a default bake gives them.
# From 10k photons: the default automatic radius makes even small bakes smooth, so the
# curve must start low for its 5 % crossing to be measured rather than bounded.
PHOTONS_128 = [10_000, 30_000, 100_000, 300_000, 1_000_000, 3_000_000, 10_000_000]
PHOTONS_SPHERE = [3_000, 10_000, 30_000, 100_000, 300_000, 1_000_000, 3_000_000]
CYCLES_SPP = [4, 16, 64, 256, 1024]
CASES = [
    # 200k too: the default bake denoises from ~150k photons here (AUTO's rule) and
    # crosses 5 % there, so the crossing is measured, not interpolated from the kernel's
    # 100k to the denoiser's 300k (issue 16).
    dict(key="cornell_gen_128", scene="cornell", layout="generated", res=336,
         per_object=128, ref_spp=2048, cycles_spp=CYCLES_SPP,
         photons=sorted(PHOTONS_128 + [200_000]), probe_spp=(8, 64)),
    dict(key="cornell_lm_128", scene="cornell", layout="lightmap_pack", res=336,
         per_object=128, ref_spp=2048, cycles_spp=CYCLES_SPP, photons=PHOTONS_128,
         probe_spp=(8, 64), compare_to="cornell_gen_128"),
    dict(key="sphere_gen_128", scene="sphere", layout="generated", res=128,
         per_object=128, ref_spp=2048, cycles_spp=CYCLES_SPP,
         photons=PHOTONS_SPHERE, probe_spp=(8, 64)),
    dict(key="sphere_lm_128", scene="sphere", layout="lightmap_pack", res=128,
         per_object=128, ref_spp=2048, cycles_spp=CYCLES_SPP,
         photons=PHOTONS_SPHERE, probe_spp=(8, 64), compare_to="sphere_gen_128"),
    # Up to 3M: paths in the bright closed room are long (1M photons trace in ~22 s), and
    # the error has levelled off at the default target noise by then.
    dict(key="bunny_room_128", scene="bunny_room", layout="smart_project", res=336,
         per_object=128, ref_spp=2048, cycles_spp=CYCLES_SPP,
         photons=PHOTONS_128[:-1], probe_spp=(8, 64)),
    # 1 and 2 samples too: Cycles + OIDN is at 2.9 % from 4 samples here, so without
    # them its time to 5 % would be an upper bound, not a crossing; 500k photons: the
    # default bake's own 5 % crossing (issue 16).
    dict(key="cornell_gen_512", scene="cornell", layout="generated", res=1352,
         per_object=512, ref_spp=128, cycles_spp=[1, 2] + CYCLES_SPP,
         photons=[100_000, 300_000, 500_000, 1_000_000, 4_000_000, 16_000_000],
         probe_spp=(4, 32)),
    # 2048^2 per object (issue 16): a 5416^2 atlas (0.9995 x 7 x 2048^2). Not in the
    # default headline run (``--only cornell_gen_2048``): its reference of 2 x 32
    # samples takes ~20 min here (per-texel noise ~18 %, subtracted; the 512^2 case's
    # 2 x 128 would take over an hour), and a bake takes ~7 GB (1M photons: 6.9 GB).
    dict(key="cornell_gen_2048", scene="cornell", layout="generated", res=5416,
         per_object=2048, ref_spp=32, cycles_spp=[1, 2, 4],
         photons=[1_000_000, 2_000_000, 4_000_000, 8_000_000],
         probe_spp=(1, 2), on_request=True),
    # Issue 10's daylight rooms (room + cabinet, 2 objects: 184^2 = 1.03 x 2 x 128^2).
    # Measured 2026-12-16 at load ~2: one Cycles bake at 256 samples has 31 % noise per
    # texel in ~30 s in the sky room (portal and map sampling), 19 % in ~7 s in the sun
    # room, so 5 % takes ~9,600 / ~3,700 samples; at the load of 5-6 of the day every
    # sample takes ~3x as long. References of 2 x 4,096 samples (noise of the mean ~5 %
    # and ~3.4 %, subtracted); the sun room's curve goes on to 4,096 samples (~3 %), the
    # sky room's stops at 1,024 (~15 %; 4,096 would take ~20 min more) and is extrapolated.
    # Photons up to 3M: 5 % is reached below 1M, and 3M has 1-2 % left (a check against
    # 2 x 256 samples).
    dict(key="window_sky_128", scene="window_sky_room", layout="generated", res=184,
         per_object=128, ref_spp=4096, cycles_spp=CYCLES_SPP, photons=PHOTONS_128[:-1],
         probe_spp=(8, 64)),
    dict(key="window_sun_128", scene="window_room", layout="generated", res=184,
         per_object=128, ref_spp=4096, cycles_spp=CYCLES_SPP + [4096],
         photons=PHOTONS_128[:-1], probe_spp=(8, 64)),
]
QUICK_PHOTONS = [10_000, 30_000, 100_000, 300_000]
QUICK_CASES = [
    dict(key="sphere_gen_64", scene="sphere", layout="generated", res=64, per_object=64,
         ref_spp=512, cycles_spp=[4, 16, 64, 256], photons=QUICK_PHOTONS, probe_spp=(4, 16)),
    dict(key="sphere_lm_64", scene="sphere", layout="lightmap_pack", res=64, per_object=64,
         ref_spp=512, cycles_spp=[4, 16, 64, 256], photons=QUICK_PHOTONS, probe_spp=(4, 16),
         compare_to="sphere_gen_64"),
    dict(key="cornell_gen_64", scene="cornell", layout="generated", res=168, per_object=64,
         ref_spp=512, cycles_spp=[4, 16, 64, 256], photons=QUICK_PHOTONS,
         probe_spp=(4, 16)),
    dict(key="cornell_lm_64", scene="cornell", layout="lightmap_pack", res=168,
         per_object=64, ref_spp=512, cycles_spp=[4, 16, 64, 256],
         photons=QUICK_PHOTONS, probe_spp=(4, 16), compare_to="cornell_gen_64"),
]


def log(text):
    print(text, flush=True)


def lum(rgb):
    import run
    return run.luminance(rgb)


# --------------------------------------------------------------------------------------
# Texel bookkeeping: which surface each texel is, and where it is in the world

class Texels:
    """Per texel of the shared W x H layout: the object index (labels, -1 none), the
    world position, the world size of a texel there, from a numpy rasterisation of every
    object's lightmap UV triangles at the texel centres (metrics.rasterize_uv)."""

    def __init__(self, objects, uv_map, res):
        import bpy
        import metrics
        bpy.context.view_layer.update()  # current world matrices
        uvs, worlds, owner = [], [], []
        for i, ob in enumerate(objects):
            uv, world = _triangles(ob, uv_map)
            uvs.append(uv)
            worlds.append(world)
            owner.append(np.full(len(uv), i))
        uv = np.concatenate(uvs)
        world = np.concatenate(worlds)
        owner = np.concatenate(owner)
        tri, bary = metrics.rasterize_uv(uv, res, res)
        hit = tri >= 0
        self.labels = np.where(hit, owner[np.maximum(tri, 0)], -1)
        self.world = np.einsum("hwk,hwkc->hwc", bary, world[np.maximum(tri, 0)])
        area3 = 0.5 * np.linalg.norm(np.cross(world[:, 1] - world[:, 0],
                                              world[:, 2] - world[:, 0]), axis=1)
        e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        area_uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) * res * res
        size = np.sqrt(area3 / np.maximum(area_uv, 1e-300))
        self.texel_size = np.where(hit, size[np.maximum(tri, 0)], 0.0)
        self.names = [ob.name for ob in objects]


def _triangles(ob, uv_map):
    """(uv (T, 3, 2), world positions (T, 3, 3)) of a mesh object's loop triangles."""
    me = ob.data
    me.calc_loop_triangles()
    n = len(me.loop_triangles)
    loops = np.empty(n * 3, dtype=np.int64)
    me.loop_triangles.foreach_get("loops", loops)
    verts = np.empty(n * 3, dtype=np.int64)
    me.loop_triangles.foreach_get("vertices", verts)
    uv = np.empty(len(me.loops) * 2, dtype=np.float32)
    me.uv_layers[uv_map].uv.foreach_get("vector", uv)
    co = np.empty(len(me.vertices) * 3, dtype=np.float64)
    me.vertices.foreach_get("co", co)
    m = np.array(ob.matrix_world, dtype=np.float64)
    world = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
    return (uv.reshape(-1, 2)[loops].reshape(n, 3, 2).astype(np.float64),
            world[verts].reshape(n, 3, 3))


def world_vertices(ob):
    co = np.empty(len(ob.data.vertices) * 3, dtype=np.float64)
    ob.data.vertices.foreach_get("co", co)
    m = np.array(ob.matrix_world, dtype=np.float64)
    return co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


def floor_masks(bench, texels, compared):
    """The floor-band split of the compared texels, or None where the scene names no
    floor: (floor_outside, floor_near, floor_under, others) boolean (H, W) masks and a
    description. The floor must be horizontal (z = const), an object of its own or, where
    the scene gives ``floor_z``, the texels of that object at that height (a room made
    as one mesh); an object rests on it where
    its vertices are within CONTACT_TEXELS floor texels of it (a gap the lightmap cannot
    resolve); its footprint is the convex hull of those vertices seen from above (exact
    for the boxes, whose next vertices are 0.3 m up)."""
    import metrics
    floor_name = bench.extra.get("floor")
    if not floor_name:
        return None
    by_name = {ob.name: ob for ob in bench.objects}
    fi = texels.names.index(floor_name)
    if "floor_z" in bench.extra:
        # The floor is part of a larger object (a room in one mesh): its texels at the
        # floor's height (a wall texel's centre is half a texel above it).
        z0 = float(bench.extra["floor_z"])
        on_floor = (texels.labels == fi) & (np.abs(texels.world[..., 2] - z0) <= 1e-4)
    else:
        fz = world_vertices(by_name[floor_name])[:, 2]
        if np.ptp(fz) > 1e-6:
            return None
        z0 = float(fz.mean())
        on_floor = texels.labels == fi
    contact = CONTACT_TEXELS * float(np.median(texels.texel_size[on_floor]))
    footprints, notes = [], []
    for name in bench.extra.get("resting", []):
        v = world_vertices(by_name[name])
        touch = v[np.abs(v[:, 2] - z0) <= contact][:, :2]
        hull = metrics.convex_hull_2d(touch)
        if len(hull) >= 3:
            footprints.append(hull)
            area = 0.5 * abs(np.sum(hull[:, 0] * np.roll(hull[:, 1], -1)
                                    - np.roll(hull[:, 0], -1) * hull[:, 1]))
            notes.append(f"{name} {area:.3f} m2 ({len(touch)} vertices within "
                         f"{contact * 1000:.1f} mm)")
    is_floor = compared & on_floor
    pts = texels.world[is_floor][:, :2]
    under, near, outside = metrics.floor_band_masks(pts, footprints,
                                                    texels.texel_size[is_floor], BAND_TEXELS)
    def scatter(sel):
        m = np.zeros(compared.shape, dtype=bool)
        m[is_floor] = sel
        return m
    others = compared & (texels.labels >= 0) & ~on_floor  # none is under
    # A resting object's own underside (its texels at the height of its lowest vertex,
    # which touches the floor): never seen, like the floor under it (Cycles bakes 0).
    undersides = np.zeros(compared.shape, dtype=bool)
    for name in bench.extra.get("resting", []):
        v = world_vertices(by_name[name])
        if abs(v[:, 2].min() - z0) <= contact:
            undersides |= (compared & (texels.labels == texels.names.index(name))
                           & (np.abs(texels.world[..., 2] - v[:, 2].min()) <= 1e-4))
    return {"outside": scatter(outside), "near": scatter(near), "under": scatter(under),
            "others": others, "undersides": undersides,
            "footprints": "; ".join(notes) or "none found"}


# --------------------------------------------------------------------------------------
# Cache

def _save(path, **arrays):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def _meta_now():
    return {"date": datetime.datetime.now().isoformat(timespec="seconds"),
            "loadavg": round(os.getloadavg()[0], 2), "nice": os.nice(0)}


def cycles_timed(objects, uv_map, res, spp, seed):
    """One Cycles bake of all objects into the shared image: (rgb, covered, wall s, cpu s)."""
    import run
    from devkit.cycles_bake import cycles_bake
    cpu0 = time.process_time()
    with run.quiet_stdout():
        start = time.perf_counter()
        rgb, covered = cycles_bake(objects, uv_map, res, res, samples=spp, seed=seed)
        seconds = time.perf_counter() - start
    return rgb, covered, seconds, time.process_time() - cpu0


def cycles_oidn(value, covered, labels, margin=OIDN_MARGIN):
    """Cycles' bake denoised as lightmappers do (The Lightmapper, Bakery, Unity): each
    object's charts dilated ``margin`` texels into the empty texels, then OIDN
    ``RTLightmap`` over the whole image. ``value``: the cached luminance (H, W), filtered
    as a grey image (the cache keeps luminance only). The filter is the Open Image
    Denoise library of the pyoidn wheel, through the add-on's own binding
    (engine.denoise.run_filter). Returns (denoised luminance (H, W), seconds)."""
    from photon_gather.engine import denoise, lightmap
    start = time.perf_counter()
    ids = np.where(covered, np.maximum(labels, 0) + 1, 0)
    grey = np.where(covered, np.asarray(value, np.float64), 0.0)
    filled, _ = lightmap.dilate(np.repeat(grey[..., None], 3, axis=2), ids, margin)
    out = denoise.run_filter(np.maximum(filled, 0.0))
    seconds = time.perf_counter() - start
    return out.astype(np.float64).mean(axis=2), seconds


class NotCached(Exception):
    """--cached-only: a reference or curve point that would have to be baked now."""


def reference(case, bench, uv_map, layout_hash, cache_dir, cached_only=False):
    path = cache_dir / f"H_{case['key']}_{case['res']}_{case['ref_spp']}x2_{layout_hash}.npz"
    if cached_only and not path.is_file():
        raise NotCached(path.name)
    if path.is_file():
        d = np.load(path)
        meta = json.loads(str(d["meta"]))
        return d["A"], d["B"], d["covered"], meta, True, path
    log(f"  reference: Cycles 2 x {case['ref_spp']} samples (not cached yet) ...")
    a, cov, sa, ca = cycles_timed(bench.objects, uv_map, case["res"], case["ref_spp"], REF_SEEDS[0])
    b, _, sb, cb = cycles_timed(bench.objects, uv_map, case["res"], case["ref_spp"], REF_SEEDS[1])
    meta = dict(_meta_now(), seconds=round(sa + sb, 2), cpu_seconds=round(ca + cb, 2))
    _save(path, A=a.astype(np.float32), B=b.astype(np.float32), covered=cov,
          meta=np.array(json.dumps(meta)))
    return a, b, cov, meta, False, path


def cycles_point(case, bench, uv_map, layout_hash, cache_dir, spp, fresh, cached_only=False):
    """Cycles at ``spp`` samples (seed 0): (luminance (H, W), meta, cached)."""
    path = cache_dir / f"HC_{case['key']}_{case['res']}_{spp}_s{CYCLES_SEED}_{layout_hash}.npz"
    if cached_only and not fresh and not path.is_file():
        raise NotCached(path.name)
    if path.is_file() and not fresh:
        d = np.load(path)
        return d["lum"], json.loads(str(d["meta"])), True
    rgb, _, s, c = cycles_timed(bench.objects, uv_map, case["res"], spp, CYCLES_SEED)
    meta = dict(_meta_now(), seconds=round(s, 3), cpu_seconds=round(c, 3))
    value = lum(rgb).astype(np.float32)
    _save(path, lum=value, meta=np.array(json.dumps(meta)))
    return value, meta, False


# --------------------------------------------------------------------------------------
# Photon Gather through its public interface

class ReportTap:
    """Diagnostics only: keeps the engine's BakeReport of the bake that runs inside the
    block (noise estimate, radius, stage seconds), where the engine has one. Nothing is
    changed in what the bake does; with another engine the fields are just missing."""

    def __enter__(self):
        self.report = None
        self._cls = None
        try:
            from photon_gather.operators import pipeline
            cls = pipeline.BakeJob
            original = cls.run
        except Exception:  # noqa: BLE001 - an engine without it: no diagnostics
            return self
        tap = self

        def run(job, *args, **kwargs):
            result = original(job, *args, **kwargs)
            tap.report = result
            return result
        self._cls, self._original = cls, original
        cls.run = run
        return self

    def __exit__(self, *exc):
        if self._cls is not None:
            self._cls.run = self._original
        return False

    def fields(self):
        r = self.report
        if r is None:
            return {}
        out = {}
        for name in ("noise", "noise_sampling_error", "kernel_radius", "rounds",
                     "gather_method", "photons", "daylight_reach", "denoiser"):
            value = getattr(r, name, None)
            if isinstance(value, (int, float, str)) or value is None:
                out[{"noise": "est_noise", "photons": "photons_emitted"}.get(name, name)] = \
                    None if value is None else (round(value, 5) if isinstance(value, float)
                                                else value)
        stages = getattr(r, "stage_seconds", None)
        if isinstance(stages, dict):
            out["stage_seconds"] = {k: round(float(v), 3) for k, v in stages.items()}
        warnings = getattr(r, "warnings", None)
        if warnings:
            out["warnings"] = [str(w) for w in warnings]
        return out


# run.py --denoiser: the denoiser every Photon Gather bake of this run uses (None: the
# default). A diagnostic; the report says so.
DENOISER_OVERRIDE = [None]


def cached_case(key, cache_dir):
    """A headline case set up against its cached reference (the side scripts'
    --cached-only setup): (case, bench, uv_map, texels, luminance of the two half
    references A and B, the compared texels: interior, on a surface, not under an
    object resting on the floor). Raises NotCached where the reference is not cached."""
    import bpy
    import metrics
    import scenes
    case = next(c for c in CASES if c["key"] == key)
    if not hasattr(bpy.types.Scene, "photon_gather"):
        sys.modules["photon_gather"].register()
    bench = scenes.BUILDERS[case["scene"]]()
    uv_map = scenes.LAYOUTS[case["layout"]](bench, case["res"])
    texels = Texels(bench.objects, uv_map, case["res"])
    a, b, covered, *_ = reference(case, bench, uv_map, scenes.layout_hash(bench.objects, uv_map),
                                  cache_dir, cached_only=True)
    compared = metrics.interior_texels(covered) & (texels.labels >= 0)
    floor = floor_masks(bench, texels, compared)
    if floor is not None:
        compared &= ~floor["under"]
    return case, bench, uv_map, texels, lum(a), lum(b), compared


def bake_photon_gather(bench, case, uv_map, photons):
    """One bake at the defaults: only photons and resolution (and the existing layer)
    set. Returns (luminance (H, W) per the shared layout, seconds, diagnostics, uv hash
    after the bake) or raises RuntimeError when the operator cancels."""
    import bpy
    import run
    import scenes
    props = bpy.context.scene.photon_gather
    props.photons = int(photons)
    props.resolution = int(case["res"])
    if DENOISER_OVERRIDE[0]:
        props.denoiser = DENOISER_OVERRIDE[0]
    if case["layout"] != "generated":
        props.uv_source = "EXISTING"
        props.uv_map = uv_map
    scenes.select_only(bench.objects)
    with ReportTap() as tap, run.quiet_stdout():
        start = time.perf_counter()
        result = bpy.ops.photon_gather.bake()
        seconds = time.perf_counter() - start
    if result != {"FINISHED"}:
        raise RuntimeError(f"bake returned {result}")
    images = {}
    for ob in bench.objects:
        img = ob.photon_gather.lightmap
        if img is None:
            raise RuntimeError(f"no lightmap on {ob.name}")
        if img.name not in images:
            w, h = img.size
            px = np.empty(w * h * 4, dtype=np.float32)
            img.pixels.foreach_get(px)
            images[img.name] = px.reshape(h, w, 4)[..., :3]
    layout_after = scenes.uv_hash(bench.objects, uv_map)
    per_object = [images[ob.photon_gather.lightmap.name] for ob in bench.objects]
    with run.quiet_stdout():
        bpy.ops.photon_gather.clear()
    return per_object, seconds, tap.fields(), layout_after


# --------------------------------------------------------------------------------------
# One case

def run_case(case, cache_dir, fresh_cycles=False, skip_photon_gather=False, probe=True,
             cached_only=False):
    import bpy
    import metrics
    import scenes

    pg = sys.modules["photon_gather"]
    if not hasattr(bpy.types.Scene, "photon_gather"):
        pg.register()
    key, res = case["key"], case["res"]
    log(f"== {key}: {case['scene']}, {case['layout']} layout, {res}x{res} "
        f"(~{case['per_object']}^2 per object)")
    t_case = time.perf_counter()
    bench = scenes.BUILDERS[case["scene"]]()
    start = time.perf_counter()
    uv_map = scenes.LAYOUTS[case["layout"]](bench, res)
    layout_seconds = time.perf_counter() - start
    layout_hash = scenes.layout_hash(bench.objects, uv_map)
    uv_before = scenes.uv_hash(bench.objects, uv_map)
    texels = Texels(bench.objects, uv_map, res)
    info = {"key": key, "scene": case["scene"], "layout": case["layout"], "res": res,
            "per_object": case["per_object"], "objects": texels.names, "notes": bench.notes,
            "uv_map": uv_map, "layout_hash": layout_hash,
            "layout_seconds": round(layout_seconds, 2), "compare_to": case.get("compare_to")}

    a, b, covered, ref_meta, cached, path = reference(case, bench, uv_map, layout_hash,
                                                      cache_dir, cached_only)
    info["reference"] = dict(ref_meta, spp_per_half=case["ref_spp"], cached=cached,
                             file=path.name)
    log(f"  reference 2 x {case['ref_spp']} spp: {'cached' if cached else 'baked'} "
        f"({ref_meta['seconds']:.0f} s to bake)")
    la, lb = lum(a), lum(b)
    ref = (la + lb) / 2
    compared = metrics.interior_texels(covered) & (texels.labels >= 0)
    # Texels under objects resting on a floor are never seen (Cycles has them black,
    # a gather may not): left out of every figure, counted in info.
    floor = floor_masks(bench, texels, compared)
    hidden = floor["under"] if floor is not None else np.zeros_like(compared)
    with_hidden = compared
    compared = compared & ~hidden
    n = int(compared.sum())
    info["compared_texels"] = n
    info["hidden_texels"] = int(hidden.sum())
    info["covered_texels"] = int(covered.sum())
    ref_var = metrics.reference_noise_var(la, lb, compared)
    mean = float(ref[compared].mean())
    var_sd = metrics.reference_noise_var_sd(la, lb, compared)
    info["reference"].update(
        rel_noise=round(math.sqrt(ref_var) / mean, 5),
        # What the subtraction's own uncertainty does to a measured 5 % error.
        subtraction_sd_at_5pct=round(var_sd / (2 * TARGET * mean ** 2), 6))
    if floor is not None:
        info["floor"] = {"footprints": floor["footprints"],
                         "texels_outside": int(floor["outside"].sum()),
                         "texels_near": int(floor["near"].sum()),
                         "texels_under": int(floor["under"].sum()),
                         "undersides": int(floor["undersides"].sum())}
    if bench.analytic is not None:
        info["analytic"] = {"level": bench.analytic,
                            "reference_over_analytic": round(mean / bench.analytic, 5)}

    def evaluate(values):
        values = np.nan_to_num(values, nan=0.0, posinf=0.0)
        r = {"rel_rmse": metrics.relative_rmse(values, ref, compared, ref_var),
             "rel_rmse_raw": metrics.relative_rmse(values, ref, compared),
             "energy_ratio": metrics.energy_ratio(values, ref, compared)}
        if floor is not None:
            r["rel_rmse_with_hidden"] = metrics.relative_rmse(
                values, ref, with_hidden, metrics.reference_noise_var(la, lb, with_hidden))
        # The band around resting objects, where a texel average and a centre sample
        # differ by definition, is left out of the per-surface figures (it has its own),
        # and so are their undersides (never seen: a surface's error is over what can
        # be seen of it; Cycles bakes them 0).
        spread_mask = compared if floor is None else \
            compared & ~floor["near"] & ~floor["undersides"]
        per = metrics.surface_errors(values, ref, texels.labels, spread_mask, la, lb)
        r["surfaces"] = {texels.names[i]: e for i, e in per.items()}
        r["surface_max_over_median"] = metrics.max_over_median(per) if len(per) > 1 else None
        r["surface_energy"] = {
            texels.names[i]: metrics.energy_ratio(values, ref, spread_mask & (texels.labels == i))
            for i in per}
        if floor is not None:
            def sub(m):
                if not m.any():
                    return None
                return metrics.relative_rmse(values, ref, m,
                                             metrics.reference_noise_var(la, lb, m))
            r["floor_outside_band"] = sub(floor["outside"])
            r["floor_band"] = sub(floor["near"])
            r["other_surfaces"] = sub(floor["others"])
            r["floor_ratio"] = (r["floor_outside_band"] / r["other_surfaces"]
                                if r["floor_outside_band"] is not None and r["other_surfaces"]
                                else None)
        return _rounded(r)

    info["settings"] = settings_snapshot(bpy.context.scene.photon_gather, case, uv_map)
    rows = []
    # Cycles first: no Photon Gather lightmap node may exist while Cycles bakes.
    cyc = []
    for spp in case["cycles_spp"]:
        value, meta, was_cached = cycles_point(case, bench, uv_map, layout_hash, cache_dir,
                                               spp, fresh_cycles, cached_only)
        cyc.append((spp, value, meta, was_cached))
    probe_fit = None
    if probe and not fresh_cycles:
        lo, hi = case["probe_spp"]
        times = []
        for spp in (lo, hi, lo, hi):  # twice each, the smaller of each pair counts
            _, _, s, _ = cycles_timed(bench.objects, uv_map, res, spp, CYCLES_SEED + 7)
            times.append((spp, s))
        best = {spp: min(s for p, s in times if p == spp) for spp in (lo, hi)}
        t0, k = metrics.linear_time_fit(list(best), list(best.values()))
        probe_fit = {"t0": round(t0, 3), "per_sample": round(k, 5),
                     "probe": {str(p): round(s, 3) for p, s in best.items()}}
    cached_fit = None
    if len(cyc) >= 2:
        spps = [c[0] for c in cyc]
        secs = [c[2]["seconds"] for c in cyc]
        t0, k = metrics.linear_time_fit(spps, secs)
        # relative deviation where the bake took a second or more (below, a few ms of
        # jitter are a large fraction)
        dev = max((abs(t0 + k * p - s) / s for p, s in zip(spps, secs) if s >= 1.0),
                  default=0.0)
        cached_fit = {"t0": round(t0, 3), "per_sample": round(k, 5),
                      "max_rel_deviation": round(dev, 3)}
    info["cycles_timing"] = {"probe_fit": probe_fit, "cached_fit": cached_fit,
                             "fresh": fresh_cycles}
    for spp, value, meta, was_cached in cyc:
        if probe_fit is not None:
            seconds = probe_fit["t0"] + probe_fit["per_sample"] * spp
            timing = "probe model"
        else:
            seconds = meta["seconds"]
            timing = "measured now" if not was_cached else "measured when cached"
        row = {"baker": "cycles", "samples": spp, "seconds": round(seconds, 3),
               "timing": timing, "seconds_when_cached": meta["seconds"],
               "cached_date": meta.get("date"), "cached_loadavg": meta.get("loadavg"),
               **evaluate(value)}
        rows.append(row)
        log(f"  cycles {spp:5d} spp: {seconds:8.2f} s ({timing}), rel RMSE "
            f"{row['rel_rmse']:.4f}, energy {row['energy_ratio']:.4f}")
        # The same bake denoised: Cycles' seconds plus the dilation and filter, measured.
        denoised, oidn_seconds = cycles_oidn(value, covered, texels.labels)
        row = {"baker": "cycles_oidn", "samples": spp, "cycles_seconds": round(seconds, 3),
               "oidn_seconds": round(oidn_seconds, 3), "timing": timing + " + OIDN measured",
               **evaluate(denoised)}
        rows.append(row)
        log(f"  cycles {spp:5d} spp + OIDN: OIDN {oidn_seconds:.2f} s, rel RMSE "
            f"{row['rel_rmse']:.4f}, energy {row['energy_ratio']:.4f}")
    # The filter does the same work at every sample count (one image of the same size):
    # every point gets the median of its measured seconds, so a load spike during one
    # filter call does not bend the curve (at 1352^2 it read 8.4-12.5 s at load ~10,
    # which put 2 samples before 1 in time).
    oidn_rows = [r for r in rows if r["baker"] == "cycles_oidn"]
    if oidn_rows:
        median = float(np.median([r["oidn_seconds"] for r in oidn_rows]))
        for r in oidn_rows:
            r["seconds"] = round(r["cycles_seconds"] + median, 3)
            r["timing"] += f" (median {median:.2f} s at every point)"

    if not skip_photon_gather:
        for photons in case["photons"]:
            try:
                per_object, seconds, diag, after = bake_photon_gather(bench, case, uv_map, photons)
            except RuntimeError as exc:
                rows.append({"baker": "photon_gather", "photons": int(photons),
                             "failed": str(exc)})
                log(f"  photon gather {photons:>10,}: FAILED {exc}")
                continue
            values = np.zeros(ref.shape)
            for i, img in enumerate(per_object):
                if img.shape[:2] != ref.shape:
                    raise RuntimeError(f"lightmap of {texels.names[i]} is {img.shape[:2]}, "
                                       f"the layout {ref.shape}")
                m = texels.labels == i
                values[m] = lum(img)[m]
            row = {"baker": "photon_gather", "photons": int(photons),
                   "seconds": round(seconds, 3), **evaluate(values), **diag}
            if not isinstance(row.get("kernel_radius"), int) or row["kernel_radius"] < 0:
                st = info["settings"]
                row["kernel_radius"] = (f"auto (<= {st.get('max_kernel_radius', '?')})"
                                        if st.get("auto_kernel") else st.get("kernel_radius"))
            if after != uv_before:
                # The default bake generated another layout than unwrap() gave: the
                # reference is not of this layout, so the error is meaningless.
                row["layout_mismatch"] = after
            rows.append(row)
            log(f"  photon gather {photons:>10,}: {seconds:7.2f} s, rel RMSE "
                f"{row['rel_rmse']:.4f}, energy {row['energy_ratio']:.4f}, surfaces "
                f"max/median {_f(row['surface_max_over_median'])}"
                + (f", floor/others {_f(row.get('floor_ratio'))}" if floor is not None else "")
                + (f", est. noise {_f(row.get('est_noise'))}, r={row.get('kernel_radius')}"
                   if "est_noise" in row else "")
                + ("  LAYOUT MISMATCH" if "layout_mismatch" in row else ""))
            if row.get("stage_seconds"):
                log("      stages: " + ", ".join(f"{k} {v:.2f}"
                                                 for k, v in row["stage_seconds"].items()))
    info["seconds"] = round(time.perf_counter() - t_case, 1)
    return info, rows


def settings_snapshot(props, case, uv_map):
    """Every scene.photon_gather setting as a bake of this case will have it (photons
    varies per bake): the defaults of the engine on the day, recorded."""
    out = {}
    for prop in props.bl_rna.properties:
        if prop.identifier in ("rna_type", "name"):
            continue
        value = getattr(props, prop.identifier)
        if isinstance(value, (int, float, str, bool)):
            out[prop.identifier] = round(value, 6) if isinstance(value, float) else value
    out["resolution"] = case["res"]
    if case["layout"] != "generated":
        out["uv_source"] = "EXISTING"
        out["uv_map"] = uv_map
    out.pop("photons", None)
    return out


def _rounded(d):
    out = {}
    for k, v in d.items():
        if isinstance(v, float):
            out[k] = round(v, 5)
        elif isinstance(v, dict):
            out[k] = _rounded(v)
        else:
            out[k] = v
    return out


def _f(v, digits=3):
    return "-" if v is None else f"{v:.{digits}f}"


# --------------------------------------------------------------------------------------
# Summaries

def summarize(info, rows, all_rows):
    """Per case: time to 5 % (both bakers, ratio), the figures at the largest photon
    count, and the layout ratio at equal photons."""
    import metrics
    cyc = [r for r in rows if r["baker"] == "cycles"]
    pg = [r for r in rows if r["baker"] == "photon_gather" and "failed" not in r
          and "layout_mismatch" not in r]
    s = {}
    tc = metrics.time_to_error([r["seconds"] for r in cyc], [r["rel_rmse"] for r in cyc], TARGET)
    tp = metrics.time_to_error([r["seconds"] for r in pg], [r["rel_rmse"] for r in pg], TARGET)
    s["cycles_t5"] = tc
    s["pg_t5"] = tp
    # Already at or below the target at the first point: that time is an upper bound.
    s["cycles_t5_upper_bound"] = bool(cyc and tc is not None
                                      and min(cyc, key=lambda r: r["seconds"])["rel_rmse"] <= TARGET)
    s["pg_t5_upper_bound"] = bool(pg and tp is not None
                                  and min(pg, key=lambda r: r["seconds"])["rel_rmse"] <= TARGET)
    if tc is None and cyc:
        s["cycles_t5_extrapolated"] = metrics.extrapolated_time_to_error(
            [r["seconds"] for r in cyc], [r["rel_rmse"] for r in cyc], TARGET)
    top = max(pg, key=lambda r: r["photons"]) if pg else None
    if tp is None and pg:
        # A bias at least as large as the target cannot be averaged away: no estimate.
        if abs(top["energy_ratio"] - 1) >= TARGET:
            s["pg_t5_unreachable"] = f"bias {abs(top['energy_ratio'] - 1):.3f} >= {TARGET}"
        else:
            s["pg_t5_extrapolated"] = metrics.extrapolated_time_to_error(
                [r["seconds"] for r in pg], [r["rel_rmse"] for r in pg], TARGET)
    s["ratio"] = tc / tp if tc and tp else None
    # Against Cycles + OIDN (issue 16): time to 5 %, ratio, and the error at equal time.
    co = [r for r in rows if r["baker"] == "cycles_oidn"]
    if co:
        to = metrics.time_to_error([r["seconds"] for r in co], [r["rel_rmse"] for r in co],
                                   TARGET)
        s["cycles_oidn_t5"] = to
        s["cycles_oidn_t5_upper_bound"] = bool(
            to is not None and min(co, key=lambda r: r["seconds"])["rel_rmse"] <= TARGET)
        if to is None:
            s["cycles_oidn_t5_extrapolated"] = metrics.extrapolated_time_to_error(
                [r["seconds"] for r in co], [r["rel_rmse"] for r in co], TARGET)
        s["ratio_oidn"] = to / tp if to and tp else None
        oe = to or s.get("cycles_oidn_t5_extrapolated")
        pe0 = tp or s.get("pg_t5_extrapolated")
        if s["ratio_oidn"] is None and oe and pe0:
            s["ratio_oidn_extrapolated"] = oe / pe0
        # Equal time: Cycles + OIDN's error (log-log along its curve) at each Photon
        # Gather point's seconds, over Photon Gather's error there (> 1: ours is lower).
        curve = sorted((r["seconds"], r["rel_rmse"]) for r in co)
        ts = [c[0] for c in curve]
        eq = []
        for r in sorted(pg, key=lambda r: r["photons"]):
            if ts[0] <= r["seconds"] <= ts[-1]:
                e = float(np.exp(np.interp(np.log(r["seconds"]), np.log(ts),
                                           np.log([c[1] for c in curve]))))
                eq.append({"photons": r["photons"], "seconds": r["seconds"],
                           "pg": r["rel_rmse"], "cycles_oidn": round(e, 5),
                           "ratio": round(e / r["rel_rmse"], 3)})
        s["equal_time_oidn"] = eq
    ce = tc or s.get("cycles_t5_extrapolated")
    pe = tp or s.get("pg_t5_extrapolated")
    if s["ratio"] is None and ce and pe:
        s["ratio_extrapolated"] = ce / pe
    if top is not None:
        s["top"] = {k: top.get(k) for k in ("photons", "seconds", "rel_rmse", "energy_ratio",
                                            "surface_max_over_median", "floor_ratio",
                                            "floor_outside_band", "other_surfaces",
                                            "floor_band", "est_noise", "kernel_radius",
                                            "daylight_reach")}
        s["top"]["worst_surface"] = max(top["surfaces"], key=top["surfaces"].get) \
            if top["surfaces"] else None
    if info.get("compare_to"):
        other = [r for r in all_rows.get(info["compare_to"], [])
                 if r["baker"] == "photon_gather" and "failed" not in r
                 and "layout_mismatch" not in r]
        ratios = metrics.equal_count_ratios({r["photons"]: r["rel_rmse"] for r in pg},
                                            {r["photons"]: r["rel_rmse"] for r in other})
        s["layout_ratio"] = {str(k): round(v, 4) for k, v in ratios.items()}
    s["mismatch"] = sum(1 for r in rows if "layout_mismatch" in r)
    s["failed"] = sum(1 for r in rows if "failed" in r)
    return s


def goals(infos, summaries):
    """[(goal, case, value text, met)] for the issue's goals."""
    out = []
    for info in infos:
        s = summaries[info["key"]]
        top = s.get("top")
        if top is None:
            continue
        e = top["energy_ratio"]
        out.append(("energy within 2 % of Cycles", info["key"], f"{e:.4f}",
                    abs(e - 1) <= GOAL_ENERGY))
        if top["surface_max_over_median"] is not None:
            out.append((f"no surface above {GOAL_SURFACE_SPREAD}x the median error",
                        info["key"], f"{top['surface_max_over_median']:.2f} "
                        f"({top['worst_surface']})",
                        top["surface_max_over_median"] <= GOAL_SURFACE_SPREAD))
    for info in infos:
        s = summaries[info["key"]]
        goal = GOAL_SPEEDUP.get(info["key"])
        if goal is None:
            continue
        if s["ratio"] is not None:
            out.append((f"5 % >= {goal:g}x sooner than Cycles", info["key"],
                        f"{s['ratio']:.1f}x", s["ratio"] >= goal))
        elif s.get("ratio_extrapolated") is not None:
            out.append((f"5 % >= {goal:g}x sooner than Cycles", info["key"],
                        f"~{s['ratio_extrapolated']:.1f}x (extrapolated)",
                        s["ratio_extrapolated"] >= goal))
        else:
            out.append((f"5 % >= {goal:g}x sooner than Cycles", info["key"],
                        "not reached", False))
    for info in infos:
        s = summaries[info["key"]]
        goal = GOAL_SPEEDUP_OIDN.get(info["key"])
        if goal is None or "cycles_oidn_t5" not in s:
            continue
        name = f"5 % >= {goal:g}x sooner than Cycles + OIDN (issue 16)"
        if s.get("ratio_oidn") is not None:
            bound = "<= " if s.get("cycles_oidn_t5_upper_bound") else ""
            out.append((name, info["key"], f"{bound}{s['ratio_oidn']:.1f}x",
                        s["ratio_oidn"] >= goal))
        elif s.get("ratio_oidn_extrapolated") is not None:
            out.append((name, info["key"], f"~{s['ratio_oidn_extrapolated']:.1f}x "
                        "(extrapolated)", s["ratio_oidn_extrapolated"] >= goal))
        else:
            out.append((name, info["key"], "not reached", False))
        top = s.get("top")
        if top is not None:
            e = top["energy_ratio"]
            out.append(("energy within 1 % of Cycles (issue 16)", info["key"], f"{e:.4f}",
                        abs(e - 1) <= GOAL_ENERGY_OIDN))
    for info in infos:
        s = summaries[info["key"]]
        if s.get("layout_ratio"):
            worst = max(s["layout_ratio"].values())
            out.append((f"Lightmap Pack within {GOAL_LAYOUT_RATIO}x the generated atlas's "
                        "error at equal photons", info["key"],
                        f"max {worst:.2f} over {len(s['layout_ratio'])} counts",
                        worst <= GOAL_LAYOUT_RATIO))
    return out


# --------------------------------------------------------------------------------------
# Output

def markdown(data):
    meta, infos, summaries = data["meta"], data["cases"], data["summaries"]
    rows_by_case = data["rows"]
    lines = ["# Headline: Photon Gather at its default settings against Cycles", "",
             f"`benchmarks/run.py --headline{' --quick' if meta['quick'] else ''}`, "
             f"{meta['date']}, {meta['machine']}, {meta['total_seconds']:.0f} s in all. "
             "Photon Gather: only `photons` and `resolution` set (and `uv_source='EXISTING'` "
             "+ `uv_map` for Blender-made layouts), everything else the add-on's defaults; "
             "driven through `bpy.ops.photon_gather.bake()`. Cycles: DIFFUSE bake, "
             "INDIRECT, 64 bounces, no clamping / denoising / adaptive sampling, the same "
             "UV layout. Error: relative RMSE of the luminance over the interior texels "
             "Cycles covers, the reference's own noise subtracted. One run per point on a "
             "shared 2-core machine: timings are noisy, compare within the run."
             + (f" **Photon counts overridden (--photons {meta['photons_override']}): a "
                "check, not the headline.**" if meta.get("photons_override") else "")
             + (f" **Denoiser overridden (--denoiser {meta['denoiser_override']}): a "
                "diagnostic, not the headline.**" if meta.get("denoiser_override") else "")
             + (" **Skipped (not cached, --cached-only): " + ", ".join(meta["skipped"])
                + ".**" if meta.get("skipped") else "")
             + (" Kept from earlier runs (`--merge`; each case's figures from one run): "
                + ", ".join(f"{k} ({d})" for k, d in meta["merged"].items()) + "."
                if meta.get("merged") else ""), "",
             "![headline error vs time](headline_error_vs_time.png)", "",
             "## Goals (issues 9, 10 and 16)", "", "| goal | case | value | |",
             "| --- | --- | ---: | --- |"]
    for goal, key, value, met in data["goals"]:
        lines.append(f"| {goal} | {key} | {value} | {'met' if met else '**missed**'} |")
    lines += ["", "Energy and surface spread at each case's largest photon count; time "
              "ratio from the time-to-5 % table; layout ratio = rel RMSE (Lightmap Pack) / "
              "rel RMSE (generated atlas) of the same scene at the same photon count.", "",
              "## Time to 5 % relative RMSE (seconds)", "",
              "| case | layout | resolution | Cycles | Cycles + OIDN | Photon Gather "
              "(defaults) | ratio vs Cycles | **ratio vs Cycles + OIDN** |",
              "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for info in infos:
        s = summaries[info["key"]]
        c = ("<= " if s.get("cycles_t5_upper_bound") else "") + _f(s["cycles_t5"], 2) \
            if s["cycles_t5"] is not None else (
            f"not reached (~{s['cycles_t5_extrapolated']:.0f} extrapolated)"
            if s.get("cycles_t5_extrapolated") else "not reached")
        p = ("<= " if s.get("pg_t5_upper_bound") else "") + _f(s["pg_t5"], 2) \
            if s["pg_t5"] is not None else (
            f"not reached ({s['pg_t5_unreachable']})" if s.get("pg_t5_unreachable") else
            f"not reached (~{s['pg_t5_extrapolated']:.0f} extrapolated)"
            if s.get("pg_t5_extrapolated") else "not reached")
        bound = ">= " if s.get("pg_t5_upper_bound") and not s.get("cycles_t5_upper_bound") \
            else ""
        ratio = f"{bound}{s['ratio']:.1f}" if s["ratio"] else (
            f"~{s['ratio_extrapolated']:.1f} (extrapolated)" if s.get("ratio_extrapolated")
            else "-")
        if "cycles_oidn_t5" in s:
            co = ("<= " if s.get("cycles_oidn_t5_upper_bound") else "") + \
                _f(s["cycles_oidn_t5"], 2) if s["cycles_oidn_t5"] is not None else (
                f"not reached (~{s['cycles_oidn_t5_extrapolated']:.0f} extrapolated)"
                if s.get("cycles_oidn_t5_extrapolated") else "not reached")
            b2 = "<= " if s.get("cycles_oidn_t5_upper_bound") and \
                not s.get("pg_t5_upper_bound") else (
                ">= " if s.get("pg_t5_upper_bound") and
                not s.get("cycles_oidn_t5_upper_bound") else "")
            ro = f"**{b2}{s['ratio_oidn']:.2f}**" if s.get("ratio_oidn") else (
                f"~{s['ratio_oidn_extrapolated']:.2f} (extrapolated)"
                if s.get("ratio_oidn_extrapolated") else "-")
        else:
            co, ro = "-", "-"
        lines.append(f"| {info['key']} | {info['layout']} | {info['res']}² "
                     f"(~{info['per_object']}² per object) | {c} | {co} | {p} | {ratio} | "
                     f"{ro} |")
    lines += ["", "Cycles' seconds: "
              + ("measured in this run." if meta.get("fresh_cycles") else
                 "its images are cached (they depend only on the layout); the seconds are "
                 "modelled for this run's machine state from a fresh timing probe, "
                 "t0 + k x samples (see References: the fit, and the seconds measured when "
                 "the cache was made). ")
              + "\"<=\": the first point of the curve is already at or below 5 %, so its time is "
              "an upper bound. \"Extrapolated\": continued from the last point at error ~ time^-1/2, an "
              "estimate (optimistic where the error levels off); Photon Gather is not "
              "extrapolated where its bias (|energy ratio - 1|) alone exceeds 5 %. "
              f"Cycles + OIDN: each cached Cycles bake, its charts dilated {OIDN_MARGIN} "
              "texels (Blender's default bake margin), then OIDN's RTLightmap filter over the "
              "image (luminance as a grey image: the cache keeps luminance); its seconds "
              "are Cycles' plus the dilation and filter, measured in this run (the median of "
              "the curve's filter calls at every point: each filters one image of the same "
              "size).", ""]
    eq_rows = [(i, summaries[i["key"]].get("equal_time_oidn")) for i in infos]
    if any(e for _, e in eq_rows):
        lines += ["## Equal time against Cycles + OIDN", "",
                  "| case | photons | seconds | Photon Gather rel RMSE | Cycles + OIDN at "
                  "that time | ratio (> 1: Photon Gather lower) |",
                  "| --- | ---: | ---: | ---: | ---: | ---: |"]
        for info, eq in eq_rows:
            for e in eq or []:
                lines.append(f"| {info['key']} | {e['photons']:,} | {e['seconds']:.2f} | "
                             f"{e['pg']:.4f} | {e['cycles_oidn']:.4f} | {e['ratio']:.2f} |")
        lines += ["", "Cycles + OIDN's error is interpolated log-log along its curve at "
                  "each Photon Gather bake's seconds (only within the curve's measured "
                  "times).", ""]
    lines += ["## At the largest photon count", "",
              "| case | photons | seconds | rel RMSE | energy ratio | surfaces max / median "
              "(worst) | floor outside band | other surfaces | floor / others | floor band | "
              "est. noise | radius |",
              "| --- | ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for info in infos:
        t = summaries[info["key"]].get("top")
        if not t:
            continue
        lines.append(f"| {info['key']} | {t['photons']:,} | {t['seconds']:.2f} | "
                     f"{t['rel_rmse']:.4f} | {t['energy_ratio']:.4f} | "
                     f"{_f(t['surface_max_over_median'], 2)} ({t['worst_surface']}) | "
                     f"{_f(t['floor_outside_band'], 4)} | {_f(t['other_surfaces'], 4)} | "
                     f"{_f(t['floor_ratio'], 2)} | {_f(t['floor_band'], 4)} | "
                     f"{_f(t['est_noise'], 4)} | {t['kernel_radius'] if t['kernel_radius'] is not None else '-'} |")
    lines += ["", f"Floor: relative RMSE of the floor's texels farther than {BAND_TEXELS} "
              "texels from where objects rest on it (footprints: the convex hull, seen from "
              f"above, of each resting object's vertices within {CONTACT_TEXELS:g} floor "
              "texel of the floor; texels under them excluded) against all other surfaces pooled; floor "
              "band: the texels within the band (left out of the per-surface errors and "
              "their max / median). Est. noise and radius: the bake's own "
              "report, where the engine gives one (diagnostics only)."]
    lines += daylight_markdown(infos, rows_by_case)
    lm = [i for i in infos if summaries[i["key"]].get("layout_ratio")]
    if lm:
        lines += ["", "## Lightmap Pack against the generated atlas, equal photons", "",
                  "| case | against | compared texels (LM / generated) | rel RMSE ratio "
                  "per photon count |", "| --- | --- | --- | --- |"]
        by_key = {i["key"]: i for i in infos}
        for info in lm:
            other = by_key.get(info["compare_to"], {})
            cells = ", ".join(f"{int(k):,}: {v:.2f}"
                              for k, v in summaries[info["key"]]["layout_ratio"].items())
            lines.append(f"| {info['key']} | {info['compare_to']} | "
                         f"{info['compared_texels']:,} / {other.get('compared_texels', 0):,} "
                         f"| {cells} |")
        lines += ["", "At equal photons and equal image size, a layout that covers more "
                  "texels spreads the same photons over more of them (more noise per texel); "
                  "the texel counts show how much of the ratio that is."]
    lines += ["", "## Cases and references", "",
              "| case | scene | objects | layout (seconds) | compared texels | reference | "
              "own noise (rel.) | subtraction's s.d. on a 5 % error | bake seconds | "
              "Cycles time model (probe) | linear fit of the cached curve |",
              "| --- | --- | ---: | --- | ---: | --- | ---: | ---: | ---: | --- | --- |"]
    for info in infos:
        ref = info["reference"]
        ct = info["cycles_timing"]
        probe = ct.get("probe_fit")
        fit = ct.get("cached_fit")
        lines.append(
            f"| {info['key']} | {info['notes']} | {len(info['objects'])} | {info['layout']} "
            f"({info['layout_seconds']:.1f}) | {info['compared_texels']:,} | Cycles 2 x "
            f"{ref['spp_per_half']} ({ref['date']}) | {ref['rel_noise']:.4f} | "
            f"{ref['subtraction_sd_at_5pct']:.5f} | {ref['seconds']:.0f}"
            f"{' (cached)' if ref['cached'] else ''} | "
            + (f"{probe['t0']:.2f} s + {probe['per_sample'] * 1000:.2f} ms x spp" if probe
               else "measured") + " | "
            + (f"{fit['t0']:.2f} s + {fit['per_sample'] * 1000:.2f} ms x spp (max dev. "
               f"{fit['max_rel_deviation']:.0%})" if fit else "-") + " |")
    extra = [i for i in infos if i.get("analytic") or i.get("floor")]
    for info in extra:
        if info.get("analytic"):
            lines.append(f"- {info['key']}: analytic level {info['analytic']['level']:.5g}; "
                         f"Cycles reference / analytic {info['analytic']['reference_over_analytic']:.4f}")
        if info.get("floor"):
            fl = info["floor"]
            lines.append(f"- {info['key']}: footprints {fl['footprints']}; floor texels "
                         f"outside the band {fl['texels_outside']:,}, in it "
                         f"{fl['texels_near']:,}, under the objects {fl['texels_under']:,} "
                         "(hidden: left out of every figure)"
                         + (f"; the objects' undersides {fl['undersides']:,} (left out of "
                            "the per-surface figures)" if "undersides" in fl else ""))
    lines += ["", "## Every run", "",
              "| case | baker | photons / samples | seconds | rel RMSE | raw | energy | "
              "surfaces max/median | floor / others | per surface |",
              "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]
    for key, rows in rows_by_case.items():
        for r in rows:
            if "failed" in r:
                lines.append(f"| {key} | Photon Gather | {r['photons']:,} | failed: "
                             f"{r['failed']} | | | | | | |")
                continue
            amount = r.get("photons", r.get("samples"))
            per = ", ".join(f"{n} {v:.3f}" for n, v in r["surfaces"].items())
            lines.append(
                f"| {key} | {BAKER_LABELS.get(r['baker'], r['baker'])}"
                f"{' (LAYOUT MISMATCH)' if 'layout_mismatch' in r else ''} | {amount:,} | "
                f"{r['seconds']:.2f} | {r['rel_rmse']:.4f} | {r['rel_rmse_raw']:.4f} | "
                f"{r['energy_ratio']:.4f} | {_f(r['surface_max_over_median'], 2)} | "
                f"{_f(r.get('floor_ratio'), 2)} | {per} |")
    return "\n".join(lines) + "\n"


STAGES = (("photons", "trace"), ("daylight pilot", "pilot"), ("gather", "gather"),
          ("denoise", "denoise"), ("noise figure", "noise figure"))


def daylight_markdown(infos, rows_by_case):
    """Issue 10's rooms: per Photon Gather bake the share of the daylight photons that
    reached a baked surface, where its seconds went (the bake's stage seconds), and how
    much of the error is the bake's own noise estimate (the rest is bias or blur)."""
    keys = [i["key"] for i in infos
            if any(r.get("daylight_reach") is not None for r in rows_by_case[i["key"]])]
    if not keys:
        return []
    lines = ["", "## Daylight rooms (issue 10)", "",
             "| case | photons | seconds | rel RMSE | energy | daylight photons reaching "
             "a baked surface | est. noise | rest sqrt(err^2 - noise^2) | "
             + " | ".join(f"{label} s (share)" for _, label in STAGES) + " |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | "
             + " | ".join("---:" for _ in STAGES) + " |"]
    for key in keys:
        for r in rows_by_case[key]:
            if r["baker"] != "photon_gather" or "failed" in r:
                continue
            stages = r.get("stage_seconds") or {}
            total = sum(stages.values()) or 1.0
            cells = [f"{stages[name]:.2f} ({stages[name] / total:.0%})" if name in stages
                     else "-" for name, _ in STAGES]
            noise = r.get("est_noise")
            rest = (math.sqrt(max(0.0, r["rel_rmse"] ** 2 - noise ** 2))
                    if noise is not None else None)
            reach = r.get("daylight_reach")
            lines.append(f"| {key} | {r['photons']:,} | {r['seconds']:.2f} | "
                         f"{r['rel_rmse']:.4f} | {r['energy_ratio']:.4f} | "
                         f"{'-' if reach is None else f'{reach:.0%}'} | {_f(noise, 4)} | "
                         f"{_f(rest, 4)} | " + " | ".join(cells) + " |")
    return lines + ["", "Shares of the bake's stage seconds (the operator's own overhead "
                    "is outside them); est. noise: the bake's own estimate of its noise; "
                    "the rest of the error is the kernel's blur or a bias."]


BAKER_LABELS = {"photon_gather": "Photon Gather", "cycles": "Cycles",
                "cycles_oidn": "Cycles + OIDN"}


def write_plot(path, data):
    import matplotlib
    import metrics
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker  # noqa: F401
    rows_by_case = data["rows"]
    n = len(rows_by_case)
    cols = min(3, n)
    nrows = (n + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols, 4.0 * nrows), squeeze=False)
    for ax, (key, rows) in zip(axes.ravel(), rows_by_case.items()):
        for baker, label, style in (("cycles", "Cycles", dict(color="black", marker="s")),
                                    ("cycles_oidn", "Cycles + OIDN (RTLightmap)",
                                     dict(color="tab:blue", marker="^")),
                                    ("photon_gather", "Photon Gather (defaults)",
                                     dict(color="tab:orange", marker="o"))):
            pts = sorted((r["seconds"], r["rel_rmse"]) for r in rows
                         if r["baker"] == baker and "failed" not in r
                         and "layout_mismatch" not in r)
            if pts:
                t, e = zip(*pts)
                ax.plot(t, np.maximum(e, 1e-4), label=label, **style)
        ax.axhline(TARGET, color="grey", linestyle="--", linewidth=1)
        metrics.log_error_axes(ax, key, "seconds", "relative RMSE")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    metrics.save_grid(fig, axes, n, path, 100)


def write_results_md(out):
    """results.md: the headline first, the tuned sweep (from results.json) below it."""
    import run
    text = markdown(json.loads((out / "headline.json").read_text()))
    tuned = run.tuned_markdown_from_json(out)
    if tuned is not None:
        text += run.TUNED_HEADER + tuned
    (out / "results.md").write_text(text)


# --------------------------------------------------------------------------------------

def main(args):
    import run
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.report_only:
        data = json.loads((out / "headline.json").read_text())
        data["goals"] = goals(data["cases"], data["summaries"])  # the goals of today
        (out / "headline.json").write_text(json.dumps(data, indent=1))
        write_plot(out / "headline_error_vs_time.png", data)
        write_results_md(out)
        print_goals(data)
        return 0
    run.load_addon()
    import bpy
    every = QUICK_CASES if args.quick else CASES
    cases = [c for c in every if not c.get("on_request")]  # those run by key only
    if args.only:
        chosen = [c for c in every if c["key"] in args.only or
                  (c["scene"] in args.only and not c.get("on_request"))]
        # a Lightmap-Pack case needs its generated counterpart for the layout ratio
        keys = {c["key"] for c in chosen} | {c["compare_to"] for c in chosen
                                              if c.get("compare_to")}
        cases = [c for c in every if c["key"] in keys]
    if getattr(args, "photons", None):
        counts = [int(v) for v in args.photons.split(",")]
        cases = [dict(c, photons=counts) for c in cases]
    DENOISER_OVERRIDE[0] = getattr(args, "denoiser", None)
    cache_dir = pathlib.Path(args.cache)
    t0 = time.perf_counter()
    infos, rows_by_case, summaries = [], {}, {}
    skipped = []
    kept = None
    if getattr(args, "merge", False) and (out / "headline.json").is_file():
        kept = json.loads((out / "headline.json").read_text())
    for case in cases:
        try:
            info, rows = run_case(case, cache_dir, fresh_cycles=args.fresh_cycles,
                                  skip_photon_gather=args.skip_photon_gather,
                                  probe=not args.skip_photon_gather,
                                  cached_only=getattr(args, "cached_only", False))
        except NotCached as exc:
            # The layout changed (or the cache is elsewhere): baking it now would cost
            # minutes to half an hour; --cached-only skips the case instead.
            log(f"  SKIPPED: {exc} is not in {cache_dir} (--cached-only)")
            skipped.append(f"{case['key']} ({exc} not cached)")
            continue
        except FileNotFoundError as exc:  # scenes.MissingData: outside data not given
            log(f"  SKIPPED: {exc}")
            skipped.append(f"{case['key']} ({exc})")
            continue
        infos.append(info)
        rows_by_case[case["key"]] = rows
        data = _write(out, args, bpy, t0, infos, rows_by_case, skipped, kept)  # per case
    if infos:
        data = _write(out, args, bpy, t0, infos, rows_by_case, skipped, kept)  # skips too
    if not infos:
        log("no case ran" + (f" (skipped: {', '.join(skipped)})" if skipped else ""))
        return 1
    if not args.skip_photon_gather:
        print_goals(data)
        log(f"wrote {out / 'results.md'} (headline first), headline.json, "
            f"headline_error_vs_time.png ({time.perf_counter() - t0:.0f} s)")
    else:
        log(f"Cycles references and curves cached ({time.perf_counter() - t0:.0f} s)")
    return 0


def _write(out, args, bpy, t0, infos, rows_by_case, skipped, kept=None):
    """headline.json, the plot and results.md from what has run so far (an interrupted
    run keeps what it measured); returns the data. ``kept`` (--merge): an earlier
    headline.json whose cases this run does not run are kept, in CASES order, with the
    date of their run."""
    merged = {}
    if kept is not None:
        ran = {i["key"] for i in infos}
        old = [i for i in kept["cases"] if i["key"] not in ran]
        merged = {i["key"]: kept["meta"].get("merged", {}).get(i["key"], kept["meta"]["date"])
                  for i in old}
        order = {c["key"]: n for n, c in enumerate(CASES + QUICK_CASES)}
        infos = sorted(old + infos, key=lambda i: order.get(i["key"], len(order)))
        rows_by_case = {i["key"]: (rows_by_case[i["key"]] if i["key"] in ran
                                   else kept["rows"][i["key"]]) for i in infos}
    summaries = {i["key"]: summarize(i, rows_by_case[i["key"]], rows_by_case) for i in infos}
    data = {"meta": {"date": datetime.datetime.now().isoformat(timespec="seconds"),
                     "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, "
                                f"{platform.system()}",
                     "blender": bpy.app.version_string, "quick": args.quick,
                     "fresh_cycles": args.fresh_cycles,
                     "photons_override": getattr(args, "photons", None),
                     "denoiser_override": getattr(args, "denoiser", None),
                     "skipped": list(skipped),
                     "merged": merged,
                     "total_seconds": round(time.perf_counter() - t0, 1),
                     "target": TARGET},
            "cases": infos, "summaries": summaries, "rows": rows_by_case,
            "goals": goals(infos, summaries)}
    if not args.skip_photon_gather:
        (out / "headline.json").write_text(json.dumps(data, indent=1))
        write_plot(out / "headline_error_vs_time.png", data)
        write_results_md(out)
    return data


def print_goals(data):
    log("")
    for info in data["cases"]:
        s = data["summaries"][info["key"]]
        log(f"{info['key']}: time to 5 % Cycles {_f(s['cycles_t5'], 2)} s, Cycles + OIDN "
            f"{_f(s.get('cycles_oidn_t5'), 2)} s, Photon Gather "
            f"{_f(s['pg_t5'], 2)} s, ratio {_f(s['ratio'], 1)}, vs Cycles + OIDN "
            f"{_f(s.get('ratio_oidn'), 2)}"
            + (f" (~{s['ratio_extrapolated']:.1f} extrapolated)" if s.get("ratio_extrapolated") else ""))
    log("Goals:")
    for goal, key, value, met in data["goals"]:
        log(f"  {'met   ' if met else 'MISSED'} {goal}: {key} {value}")
