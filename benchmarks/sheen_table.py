"""Cycles' Principled Sheen, measured (session 15): the tables engine/sheen.py holds.

    .venv/bin/python benchmarks/sheen_table.py [--spp 256] > engine/sheen_table.py

For each Sheen Roughness r of ROUGHNESS, a Principled plane of Sheen Weight 1, Sheen
Tint white, Roughness 1, Specular IOR Level 0 under a sun at theta (the box probe of
benchmarks/coat_albedo.py):
- ``albedo[r][theta]``: the light the plane reflects over what it receives, base 0:
  the sheen's own albedo for light arriving at theta (A_s);
- ``base[r]``: (albedo at base 0.5 at 0 degrees - A_s(0)) / 0.5: the factor Cycles'
  layering leaves the base, 1 - (the sheen's cosine-weighted albedo seen from the
  outgoing side), the same at every incidence (checked at 60 degrees);
- ``reading[r][theta]``: the plane's own DIFFUSE DIRECT bake over E/pi, base 0: what
  Cycles reads of the sheen's light (its lobe seen along the normal, over its colour);
- ``normal[r]``: the sheen's albedo seen along the normal, s in Cycles' DIFFUSE colour,
  solved from the plane's reading at base 0.5, 0 degrees:
  (0.5 (1 - s) + s R0) / (0.5 (1 - s) + s) = R.
Prints the module engine/sheen_table.py (a Python literal table), with the command and
the Blender version."""
import argparse
import math
import pathlib
import sys

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(HERE))

ROUGHNESS = tuple(round(0.05 * i, 2) for i in range(1, 21))  # 0.05 ... 1.0
THETAS = (0.0, 20.0, 35.0, 50.0, 60.0, 70.0, 77.0, 83.0, 87.0)


def own_reading(theta, base, inputs, spp):
    """The probe plane's DIFFUSE DIRECT bake over E/pi."""
    import coat_albedo
    import run
    from devkit.cycles_bake import cycles_bake
    _, plane = coat_albedo.build_probe(theta, base, 1.0, 0.0, 4, inputs)
    mesh = plane.data
    uv = mesh.uv_layers.new(name="Own")
    for loop in mesh.loops:
        v = mesh.vertices[loop.vertex_index].co
        uv.data[loop.index].uv = (v.x + 0.5, v.y + 0.5)
    with run.quiet_stdout():
        rgb, covered = cycles_bake([plane], "Own", 8, 8, samples=spp, pass_filter=("DIRECT",))
    return float(rgb[covered].mean()) / (math.cos(math.radians(theta)) / math.pi)


def measure(spp):
    import coat_albedo
    table = {"albedo": [], "base": [], "reading": [], "normal": []}
    for r in ROUGHNESS:
        inputs = {"Sheen Weight": 1.0, "Sheen Roughness": r}
        alb = [coat_albedo.cycles_albedo(t, 0.0, 1.0, 0.0, spp, inputs=inputs)[0] for t in THETAS]
        half = coat_albedo.cycles_albedo(0.0, 0.5, 1.0, 0.0, spp, inputs=inputs)[0]
        reading = [own_reading(t, 0.0, inputs, spp) for t in THETAS]
        r_half = own_reading(0.0, 0.5, inputs, spp)
        # (0.5 (1 - s) + s R0) / (0.5 (1 - s) + s) = R  ->  s = 0.5 (1 - R) / (0.5 R + 0.5 - R0)
        r0 = reading[0]
        s = 0.5 * (1.0 - r_half) / (0.5 * r_half + 0.5 - r0)
        table["albedo"].append([round(a, 5) for a in alb])
        table["base"].append(round((half - alb[0]) / 0.5, 5))
        table["reading"].append([round(x, 5) for x in reading])
        table["normal"].append(round(s, 5))
        print(f"# r {r}: done", file=sys.stderr, flush=True)
    return table


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--spp", type=int, default=256)
    args = parser.parse_args()
    from devkit import load_addon
    load_addon()
    import bpy
    table = measure(args.spp)
    print('"""Cycles\' Principled Sheen as measured by benchmarks/sheen_table.py (generated:')
    print(f"``.venv/bin/python benchmarks/sheen_table.py --spp {args.spp} > engine/sheen_table.py``,")
    print(f"Blender {bpy.app.version_string}); engine/sheen.py reads it.\"\"\"")
    print(f"ROUGHNESS = {ROUGHNESS!r}")
    print(f"THETAS = {THETAS!r}")
    for key in ("albedo", "base", "reading", "normal"):
        print(f"{key.upper()} = {table[key]!r}")


if __name__ == "__main__":
    main()
