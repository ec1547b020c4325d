"""The batch command: ``blender --background FILE.blend --command photon_gather bake
[--photons N] [--resolution R] [--objects NAME ...] [--output DIR] ...``.

Registered with ``bpy.utils.register_cli_command``; ``batch.py`` at the repository root
runs the same ``main()`` where only the PyPI ``bpy`` module is installed. Exit status 0 on
success (and for ``--help``), 2 for a bad command line, 1 for any other failure; every
failure is one line ``photon_gather: error: <reason>`` on stderr, never a traceback."""
import argparse
import os
import sys

import bpy

from ..engine.errors import BakeError
from ..engine import settings as S
from ..engine.settings import BakeSettings

_handle = None
PREFIX = "photon_gather: error: "


def one_line(exc):
    """The reason an exception gives, as one line: a BakeError's whole message (its lines
    joined), otherwise the first line of the message (Blender's operator errors end in a
    newline and start with "Error: ", which is dropped), or the exception's type name."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    if isinstance(exc, BakeError):
        return " ".join(lines) or type(exc).__name__
    if not lines:
        return type(exc).__name__
    first = lines[0]
    return first[len("Error: "):] if first.startswith("Error: ") else first


def fail(message, status=1):
    """Print the one error line on stderr and return ``status``."""
    text = " ".join(line.strip() for line in str(message).splitlines() if line.strip())
    print(PREFIX + text, file=sys.stderr)
    return status


class _ArgumentError(Exception):
    pass


class _Exit(Exception):
    """argparse finished (``--help``): the status to return."""

    def __init__(self, status):
        super().__init__(status)
        self.status = status


class _Parser(argparse.ArgumentParser):
    """argparse without ``sys.exit`` (it would end Blender, not this command) and without
    the multi-line usage dump: an error is the one line (and the sub-parser ``bake`` is
    of this class too, so its errors are as well)."""

    def exit(self, status=0, message=None):
        if status and message:
            raise _ArgumentError(message.strip())
        raise _Exit(status)

    def error(self, message):
        raise _ArgumentError(f"{message} (see '{self.prog} --help')")


def _parser():
    parser = _Parser(
        prog="blender --background FILE.blend --command photon_gather",
        description="Bake Photon Gather lightmaps and save the .blend file.")
    sub = parser.add_subparsers(dest="action", required=True)
    bake = sub.add_parser("bake", help="bake lightmaps and save")
    add_bake_options(bake)
    bake.add_argument("--no-save", action="store_true", help="bake but do not save the .blend")
    from . import farm
    farm.add_parsers(sub)
    return parser


def add_bake_options(bake):
    """The settings options of ``bake`` (``farm-prepare`` takes the same)."""
    d = BakeSettings()
    bake.add_argument("--photons", type=int, default=None, help=f"photons in all (scene setting, default {d.photons})")
    bake.add_argument("--resolution", type=int, default=None, help="lightmap side in texels")
    bake.add_argument("--objects", nargs="+", default=None,
                      help="names of the mesh objects to bake (default: every visible mesh)")
    bake.add_argument("--output", default=None,
                      help="folder for the EXR lightmaps and the baked copy FILE_baked.blend "
                           "(default: EXRs in //photon_gather, the .blend saved in place)")
    bake.add_argument("--atlas", choices=S.ATLAS_MODES)
    bake.add_argument("--uv-source", dest="uv_source", choices=S.UV_SOURCES)
    bake.add_argument("--uv-map", dest="uv_map")
    bake.add_argument("--kernel-radius", dest="kernel_radius", type=int,
                      help="a fixed kernel of (2N+1)^2 texels (turns the automatic radius "
                           "off unless --auto-kernel is given too)")
    bake.add_argument("--auto-kernel", dest="auto_kernel", action="store_true", default=None,
                      help="every texel picks its own radius for --target-noise (default)")
    bake.add_argument("--max-kernel-radius", dest="max_kernel_radius", type=int,
                      help="the widest radius the automatic kernel may pick (texels)")
    bake.add_argument("--target-noise", dest="target_noise", type=float,
                      help="relative noise to aim at (0.05 = 5 %%): where --bake-until NOISE "
                           "stops, and what --auto-kernel aims at")
    bake.add_argument("--bake-until", dest="bake_until", choices=S.BAKE_UNTIL,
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
    bake.add_argument("--lighting", choices=S.LIGHTING_MODES)
    bake.add_argument("--specular", choices=S.SPECULAR_MODES,
                      help="DIFFUSE (default: E/pi, any camera) or VIEW (the light reflected "
                           "toward the scene camera, BRDFs applied)")
    bake.add_argument("--directional", choices=S.DIRECTIONAL_MODES,
                      help="directional lightmaps beside the lightmap: NONE (default), "
                           "DOMINANT (Unity's dominant direction), SH_L1 (Godot 4's L1 "
                           "spherical harmonics)")
    bake.add_argument("--gather", dest="gather_method",
                      choices=S.GATHER_METHODS)
    bake.add_argument("--denoiser", choices=S.DENOISERS,
                      help="learned denoiser on the photon map: AUTO (Open Image Denoise "
                           "where it loads, the default), OIDN (an error where it cannot "
                           "load), NONE (the gather's kernel only)")
    bake.add_argument("--processes", type=int, help="photon-tracing processes (0 = one per core)")
    bake.add_argument("--tracer", choices=S.TRACERS,
                      help="ray caster: AUTO (default: Embree where it loads, else BVHTree), "
                           "EMBREE (an error where it does not load), BVHTREE")
    bake.add_argument("--world-light", dest="world_light", action="store_true", default=None,
                      help="trace the World's light (Background, HDRI, sky) as photons, "
                           "through the Cycles light portals (scene setting, default on)")
    bake.add_argument("--no-world-light", dest="world_light", action="store_false",
                      help="do not trace the World's light")


def _settings(scene, args):
    from .properties import to_settings
    overrides = {name: getattr(args, name) for name in BakeSettings.field_names()
                 if getattr(args, name, None) is not None}
    if args.output:
        overrides["output_dir"] = os.path.abspath(args.output)
    if args.kernel_radius is not None and args.auto_kernel is None:
        overrides["auto_kernel"] = False  # a radius on the command line is a fixed kernel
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
    try:
        args = parser.parse_args(argv)
    except _ArgumentError as exc:
        return fail(exc, 2)
    except _Exit as exc:
        return exc.status
    context = bpy.context
    if args.action != "bake":
        from . import farm
        return farm.main(context, args)
    try:
        settings = _settings(context.scene, args)
        objects = _objects(context.view_layer, args.objects)
        report = pipeline.BakeJob(context, settings, objects=objects).run()
        if not args.no_save:
            save_result(args.output)
    except BakeError as exc:
        return fail(one_line(exc))
    except Exception as exc:  # noqa: BLE001 - one line, non-zero, never a traceback dump
        return fail(f"{type(exc).__name__}: {one_line(exc)}")
    print_report(report)
    return 0


def save_result(output):
    """Save the baked file: as ``output/<name>_baked.blend``, or in place without
    ``output``."""
    if output:
        os.makedirs(output, exist_ok=True)
        stem = os.path.splitext(os.path.basename(bpy.data.filepath) or "untitled.blend")[0]
        target = os.path.join(os.path.abspath(output), f"{stem}_baked.blend")
        bpy.ops.wm.save_as_mainfile(filepath=target, copy=False, relative_remap=True)
    elif bpy.data.filepath:
        bpy.ops.wm.save_mainfile()
    else:
        raise BakeError("The file was never saved; pass --output DIR to save the result")


def print_report(report):
    for message in report.warnings:
        print(f"photon_gather: warning: {message}")
    print(f"photon_gather: {report.summary()}")
    if report.stage_seconds:
        print(f"photon_gather: stages: {report.stage_text()}")
    for path in report.paths:
        print(f"photon_gather: wrote {path}")


def register():
    global _handle
    if hasattr(bpy.utils, "register_cli_command"):
        _handle = bpy.utils.register_cli_command("photon_gather", main)


def unregister():
    global _handle
    if _handle is not None:
        bpy.utils.unregister_cli_command(_handle)
        _handle = None
