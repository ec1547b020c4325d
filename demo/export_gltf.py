"""Export a baked .blend to glTF with its lightmaps (MOZ_lightmap, docs/gltf.md).

    .venv/bin/python demo/export_gltf.py BAKED.blend OUT.gltf   (or OUT.glb)

Loads this folder as the ``photon_gather`` package and registers it (so Blender's exporter
finds the hook), opens the file and runs ``bpy.ops.export_scene.gltf``: ``.gltf`` writes
separate .bin and PNG files beside it, ``.glb`` one binary file. Prints which objects got
a lightmap and the MOZ_lightmap of each material. docs/gltf_example.html shows the result
in three.js (serve the folder over HTTP, open gltf_example.html?src=cornell_box.gltf).
"""
import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main(argv):
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    blend, out = pathlib.Path(argv[0]), pathlib.Path(argv[1])
    sys.path.insert(0, str(ROOT))
    import batch
    import bpy

    package = batch.load_package()
    package.register()
    try:
        bpy.ops.wm.open_mainfile(filepath=str(blend.resolve()))
        out.parent.mkdir(parents=True, exist_ok=True)
        fmt = "GLB" if out.suffix.lower() == ".glb" else "GLTF_SEPARATE"
        bpy.ops.export_scene.gltf(filepath=str(out.resolve()), export_format=fmt,
                                  export_cameras=True)
        from photon_gather.operators.gltf import export
        report = export.last_report
        print(f"{out}: MOZ_lightmap on {len(report['objects'])} objects "
              f"({', '.join(report['objects'])})")
        for name, why in report["skipped"].items():
            print(f"  {name}: not exported: {why}")
        if fmt == "GLTF_SEPARATE":
            doc = json.loads(out.read_text())
            for mat in doc.get("materials", []):
                moz = mat.get("extensions", {}).get("MOZ_lightmap")
                if moz:
                    print(f"  material {mat['name']!r}: {json.dumps(moz)}")
    finally:
        package.unregister()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
