"""The developer's kit shared by the tests, the benchmark and the demo scripts; never
imported by the add-on, never in the extension zip (``tools/`` is excluded).

- ``scenes``: bpy scene builders (closed sphere, Cornell box, simple unwrap);
- ``cycles_bake``: the Cycles reference bake the tests and the benchmark compare with;
- ``load_addon()``: the repository loaded as the ``photon_gather`` package, the way
  ``batch.py`` loads it (docs/interface.md), for scripts that are not run by pytest.

Put ``tools/`` on ``sys.path`` to import it (``tests/conftest.py`` and the benchmark
scripts do).
"""
import importlib.util
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[2]


def load_addon():
    """The repository root as the ``photon_gather`` package (once); returns the module."""
    spec = importlib.util.spec_from_file_location("photon_gather_batch", ROOT / "batch.py")
    batch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(batch)  # batch.py imports nothing heavy at module level
    return batch.load_package()
