"""Stability, faults: a cancel inside the photon trace, an exception inside each stage, a
GL context that cannot be made, a full disk while saving the EXR: each leaves the
.blend's materials, UV layers and images as they were and says what happened. Fifty
bakes in one process keep memory, Blender images and GL objects flat."""
import os

import bpy
import numpy as np
import pytest

from photon_gather.gpu_passes import gl_context
from photon_gather.engine.errors import BakeCancelled
from photon_gather.operators import pipeline
from support.bake_helpers import file_state, settings, small_scene
from support.stability_record import fmt, record

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")

STAGES = {  # module, function: one per stage, in order
    "read scene": ("photon_gather.operators.scene_data", "read_mesh"),
    "atlas": ("photon_gather.engine.atlas", "pack"),
    "texel maps": ("photon_gather.gpu_passes.texel_maps", "rasterize"),
    "trace": ("photon_gather.engine.photon_tracing", "trace"),
    "invalid texels": ("photon_gather.engine.validity", "invalid_texels"),
    "gather": ("photon_gather.gpu_passes.surface_gather", "gather_surface"),
    "lightmap": ("photon_gather.engine.lightmap", "finish"),
    "commit: material nodes": ("photon_gather.operators.material", "ensure_lightmap_nodes"),
    "commit: UV layer": ("photon_gather.operators.pipeline", "BakeJob._write_uv_layer"),
}
TWO_CALLS = ("commit: material nodes", "commit: UV layer", "read scene")


@pytest.mark.parametrize("stage", list(STAGES))
def test_exception_inside_a_stage_changes_nothing(stage, monkeypatch):
    import importlib
    small_scene()
    bpy.ops.photon_gather.bake()  # a previous bake: the failure must keep it
    before = file_state()
    module, name = STAGES[stage]
    mod = importlib.import_module(module)
    if "." in name:  # a method: patch it on its class
        cls_name, name = name.split(".")
        mod = getattr(mod, cls_name)
    real = getattr(mod, name)
    calls = [0]

    def failing(*args, **kwargs):
        calls[0] += 1
        # The second material / mesh, after the first was changed; later calls (the
        # rollback re-wiring the previous bake's nodes) run normally.
        if calls[0] == 2 or (calls[0] == 1 and stage not in TWO_CALLS):
            raise RuntimeError(f"injected failure in {stage}")
        return real(*args, **kwargs)

    monkeypatch.setattr(mod, name, failing)
    with pytest.raises(RuntimeError) as info:  # bpy.ops turns the error report into this
        bpy.ops.photon_gather.bake()
    said = "injected failure" in str(info.value) and "nothing was changed" in str(info.value)
    same = file_state() == before
    assert record(f"exception in {stage}", "file unchanged (materials, UVs, images); the "
                  "report says so", "exact", f"unchanged {same}; report: {str(info.value).strip()}",
                  same and said,
                  see="tests/test_bake.py::test_failure_while_writing_changes_nothing"), info.value


def test_cancel_inside_the_trace():
    small_scene()
    before = file_state()
    calls = [0]

    def cancel():
        calls[0] += 1
        return calls[0] >= 5  # 3 stage checks, then the tracer's second chunk

    job = pipeline.BakeJob(bpy.context, settings(photons=200_000), should_cancel=cancel)
    with pytest.raises(BakeCancelled) as info:
        job.run()
    same = file_state() == before
    inside = "while tracing" in str(info.value)
    assert record("cancel inside the photon trace (chunk 2 of 4)", "file unchanged; says it "
                  "was cancelled", "exact", f"unchanged {same}; {info.value}", same and inside,
                  see="tests/test_bake.py::test_cancel_at_any_stage_changes_nothing (between stages)")


def test_gl_context_that_cannot_be_made(monkeypatch):
    import moderngl
    small_scene()
    bpy.context.scene.photon_gather.keep_debug_maps = True
    gl = pipeline.BakeJob(bpy.context, settings()).run()
    from photon_gather.operators import images as images_mod
    ob = bpy.data.objects["Room"]
    with_gl = images_mod.read_pixels(ob.photon_gather.lightmap).copy()

    def refuse(*args, **kwargs):
        raise RuntimeError("simulated: no EGL display")

    monkeypatch.setattr(moderngl, "create_standalone_context", refuse)
    monkeypatch.setattr(gl_context, "_context", None)
    monkeypatch.setattr(gl_context, "_tried", False)
    monkeypatch.setattr(gl_context, "_failure", None)
    report = pipeline.BakeJob(bpy.context, settings()).run()
    without = images_mod.read_pixels(ob.photon_gather.lightmap)
    said = [w for w in report.warnings if "simulated: no EGL display" in w]
    diff = float(np.abs(without - with_gl).max() / max(with_gl.max(), 1e-30))
    ok = bool(said) and diff < 1e-4 and report.gather_method == "NUMPY"
    assert record("no GL context", "numpy fallback bakes the same lightmap and says why",
                  "1e-4 of max (float32 GPU sums vs float64)",
                  f"max difference {fmt(diff)}; warning: {said[0] if said else 'NONE'}", ok), \
        (report.warnings, diff)


def test_full_disk_while_saving_the_exr(tmp_path):
    """The lightmap's file is a link to /dev/full: every write fails with ENOSPC."""
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    small_scene()
    blend = tmp_path / "room.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    out = tmp_path / "photon_gather"
    out.mkdir()
    os.symlink("/dev/full", out / f"{pipeline.IMAGE_PREFIX}_{bpy.context.scene.name}.exr")
    before = file_state()
    with pytest.raises(RuntimeError) as info:
        bpy.ops.photon_gather.bake()
    same = file_state() == before
    message = str(info.value).strip()
    said = "Cannot save lightmap" in message
    assert record("full disk when saving the EXR", "file unchanged; the error names the file",
                  "exact", f"unchanged {same}; {message}", same and said), message


def _rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def test_fifty_bakes_hold_memory_and_gl_objects_flat(monkeypatch):
    from moderngl import InvalidObject
    small_scene()
    bpy.context.scene.photon_gather.photons = 2_000
    ctx = gl_context.get_context()
    from support import gl_tracking
    created = [] if ctx is None else gl_tracking.track(
        ctx, monkeypatch, ("texture", "framebuffer", "program", "vertex_array", "buffer"))
    rss = []
    for i in range(50):
        assert bpy.ops.photon_gather.bake() == {"FINISHED"}
        rss.append(_rss_mb())
    alive = [o for o in created if not isinstance(o.mglo, InvalidObject)]
    growth = rss[-1] - rss[9]
    images = len(bpy.data.images)
    # After 10 warm-up bakes (allocator pools, first GL compile), 40 more may add noise
    # of a few MB; a leak of one 32x32 float image per bake would be visible in images,
    # a leaked texture in ``alive``.
    ok = not alive and growth < 20 and images <= 6
    assert record("50 bakes in one process", "GL objects all released; RSS and image "
                  "count flat after 10 warm-up bakes", "0 GL objects; RSS growth < 20 MB",
                  f"{len(created)} GL objects made, {len(alive)} alive; RSS bake 10 -> 50: "
                  f"{fmt(rss[9])} -> {fmt(rss[-1])} MB; {images} images", ok), (len(alive), growth)
