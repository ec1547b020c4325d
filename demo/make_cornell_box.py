"""Build the bundled demo scene: the Cornell box of tools/devkit/scenes.py, saved as a
small .blend (no packed images, no lightmap UVs: the add-on generates those).

    .venv/bin/python demo/make_cornell_box.py demo/cornell_box.blend
"""
import argparse
import pathlib
import sys

import bpy

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from devkit import scenes  # noqa: E402


def build(path):
    scenes.reset()
    made = scenes.cornell_box(light_power=30.0)  # 30 W: readable under the AgX view transform
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.render.resolution_x = 400
    scene.render.resolution_y = 400
    scene.render.resolution_percentage = 100
    # Bake only the box itself by default: select its meshes, one of them active.
    for ob in scene.objects:
        ob.select_set(ob.type == "MESH")
    bpy.context.view_layer.objects.active = made["Floor"]
    path = pathlib.Path(path).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.context.preferences.filepaths.save_version = 0  # no .blend1 backup beside it
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=True, check_existing=False)
    return path


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("output", help="the .blend to write")
    args = parser.parse_args(argv)
    path = build(args.output)
    print(f"wrote {path} ({path.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
