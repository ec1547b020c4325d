"""Load the repository root as the ``photon_gather`` package, the way INTERFACE.md says a
script does (nothing depends on the folder's own name)."""
import importlib.util
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # tests/support: scene builders, the Cycles reference


def _load_package():
    if "photon_gather" in sys.modules:
        return sys.modules["photon_gather"]
    spec = importlib.util.spec_from_file_location(
        "photon_gather", ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["photon_gather"] = module
    spec.loader.exec_module(module)
    return module


photon_gather = _load_package()


@pytest.fixture(scope="session")
def gl_ctx():
    """The shared headless GL context; tests that need it are skipped only where none can
    be made (and then the numpy fallback tests still run)."""
    from photon_gather.gpu_passes import gl_context
    ctx = gl_context.get_context()
    if ctx is None:
        pytest.skip("no OpenGL context: " + gl_context.failure_reason())
    return ctx
