"""Load the repository root as the ``photon_gather`` package, the way docs/interface.md says a
script does (nothing depends on the folder's own name)."""
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # tests/support: the tests' own helpers
sys.path.insert(0, str(ROOT / "tools"))  # tools/devkit: scene builders, the Cycles reference

from devkit import load_addon  # noqa: E402

photon_gather = load_addon()


@pytest.fixture
def gl_ctx():
    """The shared headless GL context; tests that need it are skipped only where none can
    be made (and then the numpy fallback tests still run). Per test, not per session: a
    test that unregisters the add-on releases the shared context (gl_context.release),
    and the next get_context() makes a new one."""
    from photon_gather.gpu_passes import gl_context
    ctx = gl_context.get_context()
    if ctx is None:
        pytest.skip("no OpenGL context: " + gl_context.failure_reason())
    return ctx


@pytest.fixture
def fresh_blender_scene():
    """The add-on registered and an empty scene before and after the test (whole-bake
    modules use it for every test: ``pytestmark = pytest.mark.usefixtures(...)``)."""
    from devkit import scenes
    import bpy
    if not hasattr(bpy.types.Scene, "photon_gather"):
        photon_gather.register()
    scenes.reset()
    yield
    scenes.reset()
