"""The memory check before the texel maps (engine/memory.py): a bake whose lightmaps
would not fit in the memory the system has is a clear BakeError that changes nothing,
instead of the process being killed by the system; the model bounds a real bake's peak."""
import pathlib
import subprocess
import sys

import pytest

from photon_gather.engine import memory
from photon_gather.engine.errors import BakeError
from support.bake_helpers import bake_error, small_scene

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_too_large_a_lightmap_names_the_resolution_that_fits():
    available = 4 << 30
    with pytest.raises(BakeError) as info:
        memory.check(1, 8192, available=available)
    text = str(info.value)
    assert "1 lightmap image of 8192 x 8192 texels needs about 17.9 GB" in text, text
    assert "4.0 GB is available" in text
    fit = int(text.split("lower 'resolution' to ")[1].split(" ")[0])
    assert fit % 16 == 0
    assert memory.needed_bytes(fit ** 2) <= available < memory.needed_bytes((fit + 16) ** 2)
    memory.check(1, fit, available=available)  # that one passes


def test_nothing_is_checked_where_the_memory_cannot_be_read(monkeypatch):
    monkeypatch.setattr(memory, "available_bytes", lambda: None)
    memory.check(64, 8192)


def test_this_machine_reports_its_memory():
    avail = memory.available_bytes()
    assert avail is not None and 1 << 27 < avail < 1 << 45


@pytest.mark.usefixtures("fresh_blender_scene")
def test_a_bake_that_would_not_fit_changes_nothing(monkeypatch):
    small_scene()  # one 32^2 scene atlas
    monkeypatch.setattr(memory, "available_bytes", lambda: memory.FIXED_BYTES - 1)
    message = bake_error()
    assert "32 x 32 texels needs about" in message and "free memory" in message, message


_PEAK = """
import sys


def hwm():
    # the process's own peak resident set (VmHWM, bytes): ru_maxrss would carry the
    # forking parent's peak across the exec (a large pytest process read 0 here)
    with open("/proc/self/status") as fh:
        line = next(l for l in fh if l.startswith("VmHWM:"))
    return int(line.split()[1]) * 1024


sys.path.insert(0, sys.argv[1] + "/tests"); sys.path.insert(0, sys.argv[1] + "/tools")
from devkit import load_addon
load_addon().register()
import bpy
from devkit import scenes
from support.bake_helpers import closed_room, configure, make_light, select_only
scenes.reset()
objects = closed_room()
make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
configure(photons=1_000_000, resolution=1024)
select_only(objects)
before = hwm()
assert bpy.ops.photon_gather.bake() == {"FINISHED"}
print("PEAK", hwm() - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/self/status: Linux")
def test_the_model_bounds_a_real_bake(tmp_path):
    """A 1024^2 bake of the closed room in a fresh process (1 M photons): its own peak
    (VmHWM over what importing bpy took) is at most the model's ~694 MB, so the
    check never lets through a bake it underestimates. The peak moves between runs
    (627 MB when the model was measured, 304 MB in a full test run: where the photons
    are traced in worker processes their sums are theirs), so how much room the model
    leaves is a README number, not asserted here."""
    script = tmp_path / "peak.py"
    script.write_text(_PEAK)
    out = subprocess.run([sys.executable, str(script), str(ROOT)], capture_output=True,
                         text=True, timeout=600)
    line = [x for x in out.stdout.splitlines() if x.startswith("PEAK")]
    assert line, out.stderr[-2000:]
    peak = int(line[0].split()[1])
    model = memory.needed_bytes(1024 * 1024)
    print(f"peak {peak / 2 ** 20:.0f} MB, model {model / 2 ** 20:.0f} MB")
    assert 0 < peak <= model, (peak, model)
