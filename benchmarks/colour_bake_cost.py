"""What the base colours Cycles evaluates cost a bake (operators/albedo_bake.py): a grid
of N quads whose material's colour no graph follows (a Noise texture mixed with a
Checker), beside the closed room and a light, read by BakeJob as a bake reads it. Prints
per N the stage "base colours by Cycles" (the temporary UV layer, Cycles' EMIT bake into
the cells, the read back), the temporary image's side, and the whole scene reading.

    .venv/bin/python benchmarks/colour_bake_cost.py [--sizes 1000 10000 100000]

Timings move with the machine's load: quote ratios from one run."""
import argparse
import math
import os
import pathlib
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT / "tests"))


def _grid(n_quads):
    import bmesh
    import bpy
    from devkit import scenes
    side = max(1, int(round(math.sqrt(n_quads))))
    mat = scenes.make_material("Procedural", 0.5)
    tree = mat.node_tree
    bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    noise = tree.nodes.new("ShaderNodeTexNoise")
    checker = tree.nodes.new("ShaderNodeTexChecker")
    mix = tree.nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    tree.links.new(checker.outputs["Fac"], mix.inputs["Factor"])
    tree.links.new(noise.outputs["Color"], mix.inputs[6])
    tree.links.new(mix.outputs[2], bsdf.inputs["Base Color"])
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=side, y_segments=side, size=0.8)
    bmesh.ops.translate(bm, vec=(0.0, 0.0, 0.05), verts=bm.verts)
    return scenes._object_from_bmesh("Grid", bm, mat), side * side


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    args = parser.parse_args(argv)
    from devkit import load_addon
    addon = load_addon()
    import bpy
    from devkit import scenes
    from support.bake_helpers import closed_room, make_light, select_only, settings
    from photon_gather.operators import albedo_bake, pipeline
    if not hasattr(bpy.types.Scene, "photon_gather"):
        addon.register()
    print(f"load {os.getloadavg()[0]:.1f}")
    print(f"{'quads':>8} {'image':>7} {'cells by Cycles s':>18} {'scene read s':>13}")
    for n in args.sizes:
        scenes.reset()
        objects = closed_room()
        grid, quads = _grid(n)
        make_light("POINT", location=(0.0, 0.0, 1.5), power=100.0)
        select_only(objects)
        sizes = []
        real_image = albedo_bake._State.image

        def image(state, size, real=real_image):
            sizes.append(size)
            return real(state, size)

        albedo_bake._State.image = image
        try:
            job = pipeline.BakeJob(bpy.context, settings(photons=10_000, resolution=64),
                                   objects=objects)
            start = time.perf_counter()
            job._read_scene()
            total = time.perf_counter() - start
        finally:
            albedo_bake._State.image = real_image
        cycles = job.engine.report.stage_seconds.get("base colours by Cycles", 0.0)
        print(f"{quads:>8,} {sizes[0] if sizes else 0:>6}² {cycles:>18.2f} {total:>13.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
