"""Run the batch command where only the PyPI ``bpy`` module is installed:

    python batch.py FILE.blend bake [--photons N] [--resolution R] [--output DIR] ...

the same arguments as ``blender --background FILE.blend --command photon_gather bake``.
It loads this folder as the ``photon_gather`` package (whatever the folder is called),
registers it, opens FILE.blend and runs ``operators.batch.main``."""
import importlib.util
import pathlib
import sys


def load_package():
    """Load this folder as the ``photon_gather`` package (INTERFACE.md), once: the way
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


def run(argv):
    if len(argv) < 2 or not argv[0].endswith(".blend"):
        print("usage: python batch.py FILE.blend bake [options]  (see 'bake --help')",
              file=sys.stderr)
        return 2
    import bpy

    blend = pathlib.Path(argv[0])
    if not blend.is_file():
        print(f"photon_gather: error: no such file '{blend}'", file=sys.stderr)
        return 1
    package = load_package()
    package.register()
    try:
        bpy.ops.wm.open_mainfile(filepath=str(blend.resolve()))
        from photon_gather.operators import batch
        return batch.main(argv[1:])
    finally:
        package.unregister()


if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
