"""Load the repository root as the ``photon_gather`` package, the way docs/interface.md says a
script does (nothing depends on the folder's own name)."""
import importlib.util
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # tests/support: scene builders, the Cycles reference


def _load_package():
    spec = importlib.util.spec_from_file_location("photon_gather_batch", ROOT / "batch.py")
    batch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(batch)  # batch.py imports nothing heavy at module level
    return batch.load_package()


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


@pytest.fixture
def fresh_blender_scene():
    """The add-on registered and an empty scene before and after the test (whole-bake
    modules use it for every test: ``pytestmark = pytest.mark.usefixtures(...)``)."""
    from support import scenes
    import bpy
    if not hasattr(bpy.types.Scene, "photon_gather"):
        photon_gather.register()
    scenes.reset()
    yield
    scenes.reset()
