"""The Principled BSDF's single-bounce albedo per incidence, measured in Cycles (issue 9):
how much of the light arriving at angle theta a Principled surface (base colour b,
roughness r, Specular IOR Level s) reflects, against the tracer's model
base (1 - E_avg) + E(mu_i) (engine/ggx.py ``coat_table``) and the fold of every
incidence into base (1 - E_avg) + E_avg (what the bounce used before, then with
E_avg from Schlick's Fresnel and the separable Smith G: 0.053 at roughness 0.5).

    .venv/bin/python benchmarks/coat_albedo.py [--spp 256] [--tile 24]

The probe: a 1 x 1 m Principled plane lit by a sun (strength 1) at theta from its
normal, inside a closed 1.6 m box that only receives (its shadow, diffuse and glossy ray
visibility off: the sun passes through it, and no light comes back off it), the World
black. Cycles' DIFFUSE / INDIRECT bake of the box (a box texel's INDIRECT is what the
plane sends it, E/pi) summed over its six faces is the power the plane reflects; over
the power it receives (cos theta) that is the albedo at theta. Two seeds per case; the
standard error is from their difference. The Lambertian rows (s = 0) check the probe
(b exactly). Bakes are cached in benchmarks/cache (atomic writes)."""
import argparse
import hashlib
import json
import math
import pathlib
import sys

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402

HALF = 0.8          # the box's half side (the plane is 1 x 1 at its centre)
SEEDS = (1, 2)
THETAS = (0.0, 45.0, 70.0, 85.0)
ROUGHNESS = (0.2, 0.5, 1.0)
BASES = (0.0, 0.5)


def _principled_plane(base, roughness, level, inputs=None):
    import bmesh
    import bpy
    from devkit import scenes
    mat = bpy.data.materials.new("Probe")
    p = mat.node_tree.nodes["Principled BSDF"]
    p.inputs["Base Color"].default_value = (base, base, base, 1.0)
    p.inputs["Roughness"].default_value = roughness
    p.inputs["Specular IOR Level"].default_value = level
    for name, value in (inputs or {}).items():  # e.g. Coat Weight, Diffuse Roughness
        p.inputs[name].default_value = value
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.5)
    return scenes._object_from_bmesh("ProbePlane", bm, mat)


def _receiver_box(tile):
    """The closed box, normals inward, each face mapped to its own tile x tile square of
    a (3 tile) x (2 tile) image (UV layer 'Probe')."""
    import bmesh
    import bpy
    from devkit import scenes
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=2 * HALF)
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    uv = bm.loops.layers.uv.new("Probe")
    corners = ((0, 0), (1, 0), (1, 1), (0, 1))
    for i, face in enumerate(bm.faces):
        ox, oy = (i % 3) / 3.0, (i // 3) / 2.0
        for loop, (cx, cy) in zip(face.loops, corners):
            loop[uv].uv = (ox + cx / 3.0, oy + cy / 2.0)
    ob = scenes._object_from_bmesh("ProbeBox", bm, scenes.make_material("Receiver", 0.5, "DIFFUSE"))
    ob.visible_shadow = False
    ob.visible_diffuse = False
    ob.visible_glossy = False
    ob.visible_transmission = False
    return ob


def build_probe(theta, base, roughness, level, tile, inputs=None):
    """The probe scene in an empty file: (receiver box, plane); ``inputs``: more of the
    plane's Principled inputs by name."""
    from devkit import scenes
    scenes.reset()
    scenes.set_world(color=(0.0, 0.0, 0.0), strength=0.0)
    box = _receiver_box(tile)
    plane = _principled_plane(base, roughness, level, inputs)
    sun = scenes.add_light("SUN", location=(0.0, 0.0, 0.0), power=1.0)
    sun.data.angle = 0.0
    sun.rotation_euler = (0.0, math.radians(theta), 0.0)
    return box, plane


def _cache_path(cache_dir, theta, base, roughness, level, tile, spp, inputs=None):
    key = [theta, base, roughness, level, tile, spp, HALF, SEEDS]
    if inputs:
        key.append(sorted(inputs.items()))
    key = json.dumps(key)
    digest = hashlib.sha1(key.encode()).hexdigest()[:12]
    return pathlib.Path(cache_dir) / f"COAT_probe_{digest}.npz"


def cycles_albedo(theta, base, roughness, level, spp=256, tile=24, cache_dir=HERE / "cache",
                  inputs=None):
    """(albedo at theta, its standard error, seconds of the two bakes; 0 when cached);
    ``inputs``: more Principled inputs of the plane (build_probe)."""
    import time
    import headline
    import run
    from devkit.cycles_bake import cycles_bake
    path = _cache_path(cache_dir, theta, base, roughness, level, tile, spp, inputs)
    if path.is_file():
        d = np.load(path)
        halves, seconds = d["halves"], 0.0
    else:
        box, _ = build_probe(theta, base, roughness, level, tile, inputs)
        halves, seconds = [], 0.0
        for seed in SEEDS:
            start = time.perf_counter()
            with run.quiet_stdout():
                rgb, covered = cycles_bake([box], "Probe", 3 * tile, 2 * tile, samples=spp,
                                           seed=seed)
            seconds += time.perf_counter() - start
            halves.append(_reflected_power(rgb, covered, tile))
        halves = np.asarray(halves)
        headline._save(path, halves=halves)
    received = math.cos(math.radians(theta))  # sun strength 1 on a 1 m^2 plane
    a = halves / received
    return float(a.mean()), float(abs(a[0] - a[1]) / 2), seconds


def _reflected_power(rgb, covered, tile):
    """pi x the mean grey of each face's tile x the face's area, summed: the power the
    box receives from the plane."""
    if not covered.all():
        raise RuntimeError("the probe box's bake left texels uncovered")
    grey = rgb.mean(axis=2).astype(np.float64)
    area = (2 * HALF) ** 2
    total = 0.0
    for j in range(2):
        for i in range(3):
            total += grey[j * tile:(j + 1) * tile, i * tile:(i + 1) * tile].mean() * area
    return math.pi * total


def model_albedo(theta, base, roughness, level):
    """(the tracer's base (1 - E_avg) + E(mu_i), the fold of every incidence into one
    albedo, base (1 - E_avg) + E_avg, that the bounce used before)."""
    from photon_gather.engine import ggx
    row = ggx.principled_coat(roughness, 1.5, level)
    e = float(np.interp(math.cos(math.radians(theta)), ggx.MU_GRID, row[ggx.COAT_E]))
    e_avg = row[ggx.COAT_AVG]
    return base * (1 - e_avg) + e, base * (1 - e_avg) + e_avg


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--spp", type=int, default=256)
    parser.add_argument("--tile", type=int, default=24)
    parser.add_argument("--cache", default=str(HERE / "cache"))
    args = parser.parse_args()
    from devkit import load_addon
    load_addon()
    print("Lambertian check (Specular IOR Level 0): Cycles / base colour")
    for theta in (0.0, 70.0):
        a, sd, s = cycles_albedo(theta, 0.5, 1.0, 0.0, args.spp, args.tile, args.cache)
        print(f"  theta {theta:4.0f}  b 0.5  {a:.4f} +- {sd:.4f}  ({s:.0f} s)", flush=True)
    print("| theta | r | b | Cycles | +- | ours base(1-Eavg)+E(mu) | ours/Cycles | "
          "fold base(1-Eavg)+Eavg | fold/Cycles |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in ROUGHNESS:
        for b in BASES:
            for theta in THETAS:
                # A sharp lobe at grazing lights few box texels: 16x the samples there.
                spp = args.spp * (16 if r < 0.3 and theta > 80 else 1)
                a, sd, s = cycles_albedo(theta, b, r, 0.5, spp, args.tile, args.cache)
                ours, fold = model_albedo(theta, b, r, 0.5)
                print(f"| {theta:.0f} | {r} | {b} | {a:.4f} | {sd:.4f} | {ours:.4f} | "
                      f"{ours / a:.3f} | {fold:.4f} | {fold / a:.3f} |", flush=True)


if __name__ == "__main__":
    main()
