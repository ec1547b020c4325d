"""The closed sphere of docs/physics.md (icosphere 3, rho 0.5, 100 W point light) baked at
the default settings with the add-on's atlas, Blender's Lightmap Pack and Smart UV
Project layouts: level and relative RMSE against the exact value, per layout and photon
count (issue 9's before/after figures: run it in a checkout of each commit).

    .venv/bin/python benchmarks/sphere_layouts.py [PHOTONS ...]    (default 300000 3000000)
"""
import math
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from devkit import load_addon  # noqa: E402
import bpy  # noqa: E402
import numpy as np  # noqa: E402

from devkit import scenes  # noqa: E402



def unwrap(ob, method):
    mesh = ob.data
    mesh.uv_layers.active = mesh.uv_layers.new(name="PhotonLightmap")
    bpy.context.view_layer.objects.active = ob
    ob.select_set(True)
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    if method == "LIGHTMAP":
        bpy.ops.uv.lightmap_pack(PREF_CONTEXT="ALL_FACES", PREF_MARGIN_DIV=0.001)
    else:
        bpy.ops.uv.smart_project(island_margin=0.0)
    bpy.ops.object.mode_set(mode="OBJECT")


def main(photon_counts):
    load_addon().register()
    from photon_gather.engine.lights import LUMINANCE
    from photon_gather.operators import images, pipeline
    from photon_gather.operators.properties import to_settings
    for layout in ("GENERATE", "LIGHTMAP", "SMART"):
        for photons in photon_counts:
            scenes.reset()
            sphere, _, area = scenes.closed_sphere(radius=1.0, albedo=0.5, subdivisions=3,
                                                   power=100.0)
            values = dict(photons=photons, resolution=128)
            if layout != "GENERATE":
                unwrap(sphere, layout)
                values["uv_source"] = "EXISTING"
            start = time.perf_counter()
            job = pipeline.BakeJob(bpy.context, to_settings(bpy.context.scene.photon_gather,
                                                            **values), objects=[sphere])
            job.run()
            seconds = time.perf_counter() - start
            rgb = images.read_pixels(sphere.photon_gather.lightmap)[..., :3].astype(float)
            covered = job.groups[0].maps.surface_id > 0
            exact = 100.0 / area * 0.5 / 0.5 / math.pi
            lum = rgb[covered] @ LUMINANCE
            print(f"{layout:9s} {photons / 1e6:5.2f} M photons: level {lum.mean() / exact:.4f}, "
                  f"rel RMSE {np.sqrt(np.mean((lum - exact) ** 2)) / exact:.4f}, "
                  f"{seconds:.1f} s", flush=True)


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [300_000, 3_000_000])
