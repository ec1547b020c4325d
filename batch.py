"""Run the batch command where only the PyPI ``bpy`` module is installed:

    python batch.py FILE.blend bake [--photons N] [--resolution R] [--output DIR] ...

the same arguments as ``blender --background FILE.blend --command photon_gather bake``
(and the farm's ``farm-prepare``, ``farm-trace``, ``farm-merge``; ``python batch.py -b
FILE.blend --command photon_gather ACTION ...``, a farm worker's line, works too).
It loads this folder as the ``photon_gather`` package (whatever the folder is called),
registers it, opens FILE.blend and runs ``operators.batch.main``."""
import importlib.util
import pathlib
import sys


def load_package():
    """Load this folder as the ``photon_gather`` package (docs/interface.md), once: the way
    scripts, the tests and the benchmark load the add-on without installing it."""
    if "photon_gather" in sys.modules:
        return sys.modules["photon_gather"]
    root = pathlib.Path(__file__).resolve().parent
    spec = importlib.util.spec_from_file_location(
        "photon_gather", root / "__init__.py", submodule_search_locations=[str(root)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["photon_gather"] = module
    spec.loader.exec_module(module)
    return module


def _unreadable(blend):
    """Why ``blend`` cannot be read at all (before Blender tries), or None."""
    if not blend.exists():
        return "no such file"
    if blend.is_dir():
        return "it is a folder, not a .blend file"
    try:
        with open(blend, "rb") as f:
            f.read(1)
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    return None


# Blender's own options that a farm worker puts before the .blend file (Flamenco's
# {blenderArgs}); without a Blender executable there is nothing for them to do.
BLENDER_FLAGS = ("-b", "--background", "-y", "--enable-autoexec", "--factory-startup",
                 "-noaudio")


def blender_style(argv):
    """``[-b] [-y] FILE.blend --command photon_gather ACTION ...`` (the command line a
    farm worker runs Blender with) as ``FILE.blend ACTION ...``; other lines unchanged."""
    argv = list(argv)
    while argv and argv[0] in BLENDER_FLAGS:
        argv.pop(0)
    if len(argv) >= 3 and argv[1] in ("--command", "-c") and argv[2] == "photon_gather":
        argv = [argv[0]] + argv[3:]
    return argv


def run(argv):
    """Open ``argv[0]`` and run the batch command on it; returns the exit status. Every
    failure is the one line ``photon_gather: error: ...`` on stderr (never a traceback):
    a file Blender cannot open says so with Blender's reason. A Blender-style line
    (``blender_style``) is taken too."""
    argv = blender_style(argv)
    if len(argv) < 2 or not argv[0].endswith(".blend"):
        print("usage: python batch.py FILE.blend bake [options]  (see 'bake --help')",
              file=sys.stderr)
        return 2
    blend = pathlib.Path(argv[0])
    problem = _unreadable(blend)
    if problem == "no such file":  # the wording the tests and scripts know
        print(f"photon_gather: error: no such file '{blend}'", file=sys.stderr)
        return 1
    if problem is not None:
        print(f"photon_gather: error: could not open '{blend}': {problem}", file=sys.stderr)
        return 1
    import bpy

    package = load_package()
    package.register()
    try:
        from photon_gather.operators import batch
        try:
            bpy.ops.wm.open_mainfile(filepath=str(blend.resolve()))
        except Exception as exc:  # noqa: BLE001 - RuntimeError: not a .blend, truncated, ...
            reason = batch.one_line(exc)
            if blend.stat().st_size == 0:
                reason += " (the file is empty)"
            return batch.fail(f"could not open '{blend}' as a .blend file: {reason}")
        return batch.main(argv[1:])
    finally:
        package.unregister()


if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
