"""The real scenes: Photon Gather at its DEFAULT settings against Cycles on scenes made
outside this project (issue 9), the four of ``$PHOTON_GATHER_DATA/scenes``.

    PHOTON_GATHER_DATA=/work/shared/data .venv/bin/python benchmarks/real_scenes.py
    ... benchmarks/real_scenes.py --only cornell_box_mcguire --only cornell_box_mitsuba

Each scene is loaded with the data folder's own loader (``scenes/import_check.py``: OBJ +
MTL, Mitsuba XML -> Principled materials, emissive quads/disks, envmap -> World; imported
from the data folder, never copied here). The lightmap layout is the add-on's own
``unwrap()`` at the defaults with only ``resolution`` set (what pressing Bake generates),
one scene atlas of every non-emitting mesh. Then:

* the reference: Cycles DIFFUSE with the pass filter of the default ``lighting``
  (INDIRECT), 64 bounces, as two half references of ``ref_spp`` samples (seeds 1001,
  1002) whose noise is subtracted (metrics.py), cached in benchmarks/cache (atomic
  writes) keyed by the layout, materials, lights and World;
* Photon Gather: ``bpy.ops.photon_gather.bake()`` with only ``photons`` and
  ``resolution`` set, timed, its warnings kept.

Printed per scene: energy ratio (ours / Cycles, area-weighted over the compared texels:
interior texels Cycles covers, less those of surfaces whose DIFFUSE pass is not
comparable, see below), relative RMSE (noise-subtracted), per-surface (object x
material) relative RMSE and energy, max / median over surfaces, the seconds of each, the
bake's warnings. Surfaces of a metallic or transmissive material have no diffuse closure
in Cycles (its DIFFUSE pass is 0 there) and are left out of the figures and listed.
"""
import argparse
import importlib.util
import json
import math
import os
import pathlib
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(HERE))

REF_SEEDS = (1001, 1002)

# Atlas side: ~128^2 texels per object (the headline's "128^2 per object") for the two
# Cornell boxes (1 and 7 objects); the hall and the room get 512^2 / 1024^2 for 19 / 65
# objects (low: minutes here; the room's 3,459 charts do not fit 256^2). Reference
# samples: 2 x 1,024 for the boxes (474 s and 1,202 s at load ~8), 2 x 32 for the hall
# (288 s; its noise is subtracted and the energy's standard error is 0.1 %), 2 x 16 for
# the room (envmap through windows).
SCENES = [
    dict(key="cornell_box_mcguire", res=336, photons=[300_000, 1_000_000], ref_spp=1024),
    dict(key="cornell_box_mitsuba", res=360, photons=[300_000, 1_000_000], ref_spp=1024),
    dict(key="modern_hall", res=512, photons=[1_000_000, 3_000_000], ref_spp=32),
    dict(key="grey_white_room", res=1024, photons=[1_000_000, 3_000_000], ref_spp=16),
]


def log(text):
    print(text, flush=True)


def scenes_dir():
    """$PHOTON_GATHER_DATA/scenes (benchmarks/scenes.py::data_dir), or None when unset."""
    data = os.environ.get("PHOTON_GATHER_DATA")
    return pathlib.Path(data) / "scenes" if data else None


def load_import_check(folder):
    """The data folder's own loader, imported from there (never copied here)."""
    spec = importlib.util.spec_from_file_location("import_check", folder / "import_check.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_scene(folder, key):
    """Load one scene into an empty Blender file; returns the loader's info dict."""
    ic = load_import_check(folder)
    kind, fn = ic.SCENES[key]
    ic.reset()
    path = str(folder / key / fn)
    return ic.import_obj_mtl(path) if kind == "obj" else ic.import_mitsuba(path)


def is_emitter(ob):
    """A mesh whose every material emits and has no other use (the Mitsuba emitter quads)."""
    mats = [s.material for s in ob.material_slots]
    if not mats or any(m is None for m in mats):
        return False
    return all("_emit_" in m.name for m in mats)


def comparable(mat):
    """False for a material with no diffuse closure in Cycles' DIFFUSE bake (metal,
    glass): its DIFFUSE pass is 0 there, nothing to compare."""
    if mat is None or mat.node_tree is None:
        return True
    p = mat.node_tree.nodes.get("Principled BSDF")
    if p is None:
        return True
    return (p.inputs["Metallic"].default_value < 0.5
            and p.inputs["Transmission Weight"].default_value < 0.5)


def surface_labels(objects, uv_map, res):
    """Per texel of the shared layout: surface label (object x material slot, -1 none),
    world area of the texel, and the label names."""
    import headline
    import metrics
    uvs, worlds, owner, names = [], [], [], []
    index = {}
    for ob in objects:
        uv, world = headline._triangles(ob, uv_map)
        mi = np.empty(len(ob.data.loop_triangles), dtype=np.int64)
        ob.data.loop_triangles.foreach_get("material_index", mi)
        slots = [s.material.name if s.material else "-" for s in ob.material_slots] or ["-"]
        lab = np.empty(len(mi), dtype=np.int64)
        for k in np.unique(mi):
            name = f"{ob.name}/{slots[min(k, len(slots) - 1)]}"
            index.setdefault(name, len(names))
            if index[name] == len(names):
                names.append(name)
            lab[mi == k] = index[name]
        uvs.append(uv)
        worlds.append(world)
        owner.append(lab)
    uv, world, owner = np.concatenate(uvs), np.concatenate(worlds), np.concatenate(owner)
    tri, _ = metrics.rasterize_uv(uv, res, res)
    hit = tri >= 0
    labels = np.where(hit, owner[np.maximum(tri, 0)], -1)
    area3 = 0.5 * np.linalg.norm(np.cross(world[:, 1] - world[:, 0],
                                          world[:, 2] - world[:, 0]), axis=1)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area_uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) * res * res
    texel_area = np.where(hit, (area3 / np.maximum(area_uv, 1e-300))[np.maximum(tri, 0)], 0.0)
    return labels, texel_area, names


def reference(key, objects, uv_map, res, spp, cache_dir):
    """Two half references (cached): (A, B, covered, meta, cached)."""
    import headline
    import scenes
    layout = scenes.layout_hash(objects, uv_map)
    path = cache_dir / f"R_{key}_{res}_{spp}x2_{layout}.npz"
    if path.is_file():
        d = np.load(path)
        return d["A"], d["B"], d["covered"], json.loads(str(d["meta"])), True
    log(f"  reference: Cycles 2 x {spp} samples (not cached yet) ...")
    a, cov, sa, ca = headline.cycles_timed(objects, uv_map, res, spp, REF_SEEDS[0])
    b, _, sb, cb = headline.cycles_timed(objects, uv_map, res, spp, REF_SEEDS[1])
    meta = dict(headline._meta_now(), seconds=round(sa + sb, 2), cpu_seconds=round(ca + cb, 2))
    headline._save(path, A=a.astype(np.float32), B=b.astype(np.float32), covered=cov,
                   meta=np.array(json.dumps(meta)))
    return a, b, cov, meta, False


def energy_sd(la, lb, mask, area):
    """The relative standard error of the reference's area-weighted sum over ``mask``,
    from its two halves (texels independent): sqrt(sum (w (A - B) / 2)^2) / sum w ref."""
    w = area[mask]
    half = (la[mask] - lb[mask]) / 2
    return float(math.sqrt(np.sum((w * half) ** 2)) / np.sum(w * (la[mask] + lb[mask]) / 2))


def area_energy(values, ref, mask, area):
    return float(np.sum(values[mask] * area[mask]) / np.sum(ref[mask] * area[mask]))


def run_scene(case, folder, cache_dir, maps_dir=None):
    import bpy
    import headline
    import metrics
    import scenes

    key, res = case["key"], case["res"]
    log(f"== {key}: atlas {res}x{res}, photons {case['photons']}")
    t0 = time.perf_counter()
    loaded = load_scene(folder, key)
    for name in case.get("drop_materials", ()):
        # Diagnostics: the scene without the objects of a material, in both bakes (the
        # reference's cache key is the layout's hash, so it is a reference of its own).
        for ob in [o for o in bpy.context.scene.objects if o.type == "MESH" and any(
                s.material is not None and s.material.name == name for s in o.material_slots)]:
            log(f"  dropped '{ob.name}' (material '{name}')")
            bpy.data.objects.remove(ob)
    pg = sys.modules["photon_gather"]
    if not hasattr(bpy.types.Scene, "photon_gather"):
        pg.register()
    meshes = [ob for ob in bpy.context.scene.objects if ob.type == "MESH"]
    objects = [ob for ob in meshes if not is_emitter(ob)]
    log(f"  loaded in {time.perf_counter() - t0:.1f} s: {len(meshes)} meshes, "
        f"{len(objects)} baked, missing images {loaded.get('missing_images', [])}")
    bench = scenes.BenchScene(key, objects)
    t1 = time.perf_counter()
    uv_map = scenes.generated_layout(bench, res)
    layout_seconds = time.perf_counter() - t1
    uv_before = scenes.uv_hash(objects, uv_map)
    labels, area, names = surface_labels(objects, uv_map, res)
    a, b, covered, meta, cached = reference(key, objects, uv_map, res, case["ref_spp"],
                                            cache_dir)
    la, lb = headline.lum(a), headline.lum(b)
    ref = (la + lb) / 2
    left_out = sorted({n for n in names
                       if not comparable(bpy.data.materials.get(n.split("/", 1)[1]))})
    ok = np.array([n not in left_out for n in names] + [False])  # index -1: none
    # Texels no light reaches in Cycles (both halves 0 over a whole 5 x 5 block: the
    # floor inside a box without a bottom face; Mitsuba's 0.5 mm gap above its
    # luminaire; not a lone texel the reference's few samples missed the light in:
    # metrics.unlit_texels) are hidden, and the texels touching them too: there a texel
    # average (ours) and Cycles' centre sample differ by definition (as the headline
    # leaves out the band around boxes).
    hidden = metrics.unlit_texels(la, lb, covered)
    near_hidden = ~metrics.interior_texels(~hidden) & ~hidden
    compared = (metrics.interior_texels(covered) & (labels >= 0) & ok[labels] & ~hidden
                & ~near_hidden)
    ref_var = metrics.reference_noise_var(la, lb, compared)
    info = {"key": key, "res": res, "objects": len(objects), "meshes": len(meshes),
            "triangles": sum(len(ob.data.loop_triangles) for ob in objects),
            "layout_seconds": round(layout_seconds, 1), "left_out": left_out,
            "compared_texels": int(compared.sum()), "hidden_texels": int(hidden.sum()),
            "near_hidden_texels": int((near_hidden & covered).sum()),
            "energy_sd": round(energy_sd(la, lb, compared, area), 5),
            "reference": dict(meta, spp_per_half=case["ref_spp"], cached=cached,
                              rel_noise=round(math.sqrt(ref_var) / float(ref[compared].mean()), 4)),
            "bakes": []}
    log(f"  layout {layout_seconds:.1f} s; reference 2 x {case['ref_spp']} spp "
        f"{'cached' if cached else 'baked'} ({meta['seconds']:.0f} s), noise "
        f"{info['reference']['rel_noise']:.4f}, energy sd {info['energy_sd']:.4f}; "
        f"{info['compared_texels']} texels compared, {info['hidden_texels']} hidden "
        f"(+{info['near_hidden_texels']} beside them); "
        f"left out (metal, glass): {left_out or 'none'}")
    for photons in case["photons"]:
        per_object, seconds, diag, after = headline.bake_photon_gather(
            bench, {"res": res, "layout": "generated"}, uv_map, photons)
        values = np.zeros(ref.shape)
        for i, ob in enumerate(objects):
            m = np.isin(labels, [j for j, n in enumerate(names) if n.split("/")[0] == ob.name])
            values[m] = headline.lum(per_object[i])[m]
        per = metrics.surface_errors(values, ref, labels, compared, la, lb)
        row = {"photons": photons, "seconds": round(seconds, 2),
               "energy": round(area_energy(values, ref, compared, area), 4),
               "rel_rmse": round(metrics.relative_rmse(values, ref, compared, ref_var), 4),
               "surfaces": {names[i]: {"rel_rmse": round(e, 4), "energy": round(
                   area_energy(values, ref, compared & (labels == i), area), 4)}
                   for i, e in per.items()},
               "surface_max_over_median": round(metrics.max_over_median(per) or 0, 3),
               "warnings": diag.get("warnings", []),
               "layout_mismatch": after != uv_before}
        info["bakes"].append(row)
        if maps_dir is not None:  # diagnostics: every map of the comparison
            headline._save(pathlib.Path(maps_dir) / f"{key}_{photons}.npz", ours=values,
                           A=la, B=lb, labels=labels, compared=compared, area=area,
                           names=np.array(names))
        log(f"  photons {photons:>10,}: {seconds:6.1f} s, energy {row['energy']:.4f}, "
            f"rel RMSE {row['rel_rmse']:.4f}, surfaces max/median "
            f"{row['surface_max_over_median']:.2f}"
            + ("  LAYOUT MISMATCH" if row["layout_mismatch"] else ""))
    for name, s in sorted(info["bakes"][-1]["surfaces"].items(), key=lambda kv: kv[1]["energy"]):
        log(f"      {name:40s} energy {s['energy']:.3f}  rmse {s['rel_rmse']:.3f}")
    for w in info["bakes"][-1]["warnings"]:
        log(f"      warning: {w}")
    info["seconds"] = round(time.perf_counter() - t0, 1)
    return info


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", action="append", help="a scene folder name")
    parser.add_argument("--photons", default=None, help="comma-separated photon counts")
    parser.add_argument("--ref-spp", type=int, default=None, help="samples per half reference")
    parser.add_argument("--cache", default=str(HERE / "cache"))
    parser.add_argument("--drop-material", action="append", default=[],
                        help="leave out the objects of this material, in both bakes "
                             "(diagnostics: which surface a difference comes from)")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    parser.add_argument("--maps", default=None,
                        help="a folder to save each bake's maps in (ours, the halves, labels)")
    args = parser.parse_args(argv)
    folder = scenes_dir()
    if folder is None or not folder.is_dir():
        log("real_scenes: skipped, no scenes folder ($PHOTON_GATHER_DATA/scenes; "
            "PHOTON_GATHER_DATA is not set or has no scenes/)")
        return 0
    import run
    run.load_addon()
    cases = [c for c in SCENES if not args.only or c["key"] in args.only]
    if args.photons:
        cases = [dict(c, photons=[int(v) for v in args.photons.split(",")]) for c in cases]
    if args.ref_spp:
        cases = [dict(c, ref_spp=args.ref_spp) for c in cases]
    if args.drop_material:
        cases = [dict(c, drop_materials=args.drop_material) for c in cases]
    infos = []
    for case in cases:
        if not (folder / case["key"]).is_dir():
            log(f"== {case['key']}: skipped, not in {folder}")
            continue
        infos.append(run_scene(case, folder, pathlib.Path(args.cache), args.maps))
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(infos, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
