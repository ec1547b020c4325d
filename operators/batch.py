"""The batch command: ``blender --background FILE.blend --command photon_gather bake
[--photons N] [--resolution R] [--objects NAME ...] [--output DIR] ...``.

Registered with ``bpy.utils.register_cli_command``; ``batch.py`` at the repository root
runs the same ``main()`` where only the PyPI ``bpy`` module is installed. Exit status 0 on
success, 1 with a one-line reason on stderr otherwise."""
import argparse
import os
import sys

import bpy

from ..gpu_passes.errors import BakeError
from ..gpu_passes.settings import BakeSettings

_handle = None


def _parser():
    d = BakeSettings()
    parser = argparse.ArgumentParser(
        prog="blender --background FILE.blend --command photon_gather",
        description="Bake Photon Gather lightmaps and save the .blend file.")
    sub = parser.add_subparsers(dest="action", required=True)
    bake = sub.add_parser("bake", help="bake lightmaps and save")
    bake.add_argument("--photons", type=int, default=None, help=f"photons in all (scene setting, default {d.photons})")
    bake.add_argument("--resolution", type=int, default=None, help="lightmap side in texels")
    bake.add_argument("--objects", nargs="+", default=None,
                      help="names of the mesh objects to bake (default: every visible mesh)")
    bake.add_argument("--output", default=None,
                      help="folder for the EXR lightmaps and the baked copy FILE_baked.blend "
                           "(default: EXRs in //photon_gather, the .blend saved in place)")
    bake.add_argument("--atlas", choices=("SCENE", "OBJECT"))
    bake.add_argument("--uv-source", dest="uv_source", choices=("GENERATE", "EXISTING"))
    bake.add_argument("--uv-map", dest="uv_map")
    bake.add_argument("--kernel-radius", dest="kernel_radius", type=int)
    bake.add_argument("--auto-kernel", dest="auto_kernel", action="store_true", default=None,
                      help="choose the kernel radius from the photons per texel")
    bake.add_argument("--target-noise", dest="target_noise", type=float,
                      help="relative noise to aim at (0.05 = 5 %%): where --bake-until NOISE "
                           "stops, and what --auto-kernel aims at")
    bake.add_argument("--bake-until", dest="bake_until", choices=("PHOTONS", "NOISE", "TIME"),
                      help="PHOTONS: emit --photons; NOISE: trace in rounds until the "
                           "estimated noise is at most --target-noise; TIME: trace in rounds "
                           "for about --time-budget seconds (--photons is then the most)")
    bake.add_argument("--time-budget", dest="time_budget", type=float,
                      help="seconds the whole bake may take (--bake-until TIME)")
    bake.add_argument("--normal-threshold", dest="normal_threshold", type=float)
    bake.add_argument("--max-bounces", dest="max_bounces", type=int,
                      help=f"guard against endless photon paths (scene setting, default "
                           f"{d.max_bounces}); paths end by Russian roulette, and the bake "
                           "warns when the cap cuts more than 0.5 %% of the light")
    bake.add_argument("--seed", type=int)
    bake.add_argument("--lighting", choices=("INDIRECT", "FULL"))
    bake.add_argument("--gather", dest="gather_method", choices=("LOOP", "BLEND", "NUMPY"))
    bake.add_argument("--processes", type=int, help="photon-tracing processes (0 = one per core)")
    bake.add_argument("--no-save", action="store_true", help="bake but do not save the .blend")
    return parser


class _ArgumentError(Exception):
    pass


def _settings(scene, args):
    from .properties import to_settings
    overrides = {name: getattr(args, name) for name in BakeSettings.field_names()
                 if getattr(args, name, None) is not None}
    if args.output:
        overrides["output_dir"] = os.path.abspath(args.output)
    return to_settings(scene.photon_gather, **overrides)


def _objects(view_layer, names):
    if names is None:
        return [ob for ob in view_layer.objects if ob.type == "MESH" and ob.visible_get()]
    result = []
    for name in names:
        ob = bpy.data.objects.get(name)
        if ob is None:
            raise BakeError(f"There is no object '{name}' in the file")
        if ob.type != "MESH":
            raise BakeError(f"Object '{name}' is a {ob.type.lower()}, not a mesh")
        result.append(ob)
    return result


def main(argv):
    """Run the batch command on the open file; returns the exit status."""
    from . import pipeline

    parser = _parser()
    parser.exit = lambda status=0, message=None: (_ for _ in ()).throw(
        _ArgumentError((message or "").strip() or f"exit {status}"))
    parser.error = lambda message: (_ for _ in ()).throw(_ArgumentError(message))
    try:
        args = parser.parse_args(argv)
    except _ArgumentError as exc:
        print(f"photon_gather: error: {exc}", file=sys.stderr)
        return 2
    context = bpy.context
    try:
        settings = _settings(context.scene, args)
        objects = _objects(context.view_layer, args.objects)
        report = pipeline.BakeJob(context, settings, objects=objects).run()
        if not args.no_save:
            if args.output:
                os.makedirs(args.output, exist_ok=True)
                stem = os.path.splitext(os.path.basename(bpy.data.filepath) or "untitled.blend")[0]
                target = os.path.join(os.path.abspath(args.output), f"{stem}_baked.blend")
                bpy.ops.wm.save_as_mainfile(filepath=target, copy=False, relative_remap=True)
            elif bpy.data.filepath:
                bpy.ops.wm.save_mainfile()
            else:
                raise BakeError("The file was never saved; pass --output DIR to save the result")
    except BakeError as exc:
        print(f"photon_gather: error: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - one line, non-zero, never a traceback dump
        print(f"photon_gather: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    for message in report.warnings:
        print(f"photon_gather: warning: {message}")
    print(f"photon_gather: {report.summary()}")
    for path in report.paths:
        print(f"photon_gather: wrote {path}")
    return 0


def register():
    global _handle
    if hasattr(bpy.utils, "register_cli_command"):
        _handle = bpy.utils.register_cli_command("photon_gather", main)


def unregister():
    global _handle
    if _handle is not None:
        bpy.utils.unregister_cli_command(_handle)
        _handle = None
