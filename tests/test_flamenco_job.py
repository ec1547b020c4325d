"""The Flamenco job type flamenco/photon_gather_bake.js, tested the way Flamenco tests its own:
compiled in goja (the Manager's JS engine) with stand-ins for the Manager's ``author`` and
``path`` (tools/flamenco_test: its Go tests assert task names, types, commands, args and
dependencies), then end to end: the compiled tasks' commands run in dependency order on
this machine, ``{blender}`` mapped to the bpy-module runner (``python batch.py``) and
``{blenderArgs}`` to ``-b``, and the merged lightmap compared with a plain bake, byte for
byte."""
import json
import os
import pathlib
import shlex
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
HARNESS = ROOT / "tools" / "flamenco_test"
BLEND = ROOT / "demo" / "cornell_box.blend"
EXR = "PhotonGather_Scene.exr"

pytestmark = pytest.mark.skipif(
    shutil.which("go") is None,
    reason="the job type is compiled in goja, a Go module: needs the go tool (CI has it)")

# The harness is built inside this git checkout; no VCS stamp is needed (or wanted where
# git cannot read the checkout).
GO_ENV = {**os.environ, "GOFLAGS": "-buildvcs=false"}

# What a Worker's variables {blender} and {blenderArgs} stand for on this machine.
BLENDER = [sys.executable, str(ROOT / "batch.py")]
BLENDER_ARGS = "-b"


def test_go_job_type_tests_pass():
    out = subprocess.run(["go", "test", "./..."], cwd=HARNESS, capture_output=True,
                         text=True, timeout=900, env=GO_ENV)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "ok" in out.stdout


def compile_job(settings, tmp_path):
    settings_file, tasks_file = tmp_path / "settings.json", tmp_path / "tasks.json"
    settings_file.write_text(json.dumps(settings))
    out = subprocess.run(["go", "run", ".", "-script", str(ROOT / "flamenco" /
                                                            "photon_gather_bake.js"),
                          "-settings", str(settings_file), "-out", str(tasks_file)],
                         cwd=HARNESS, capture_output=True, text=True, timeout=900,
                         env=GO_ENV)
    assert out.returncode == 0, out.stderr
    return json.loads(tasks_file.read_text())["tasks"]


def command_line(command):
    """A blender-render command as the Worker runs it: exe, exeArgs, argsBefore,
    blendfile, args."""
    p = command["parameters"]
    assert p["exe"] == "{blender}" and p["exeArgs"] == "{blenderArgs}"
    assert all(isinstance(a, str) for a in p["args"] + p["argsBefore"])
    return BLENDER + shlex.split(BLENDER_ARGS) + p["argsBefore"] + [p["blendfile"]] + p["args"]


def run_in_dependency_order(tasks):
    """Run every task once all it depends on has run (each a fresh process, as on a
    farm); returns the order. A task whose dependency does not exist, or a cycle, fails."""
    names = {t["name"] for t in tasks}
    assert len(names) == len(tasks)
    done, order = set(), []
    while len(done) < len(tasks):
        ready = [t for t in tasks if t["name"] not in done
                 and all(d in done for d in t["depends_on"])]
        assert ready, f"tasks {sorted(names - done)} wait on each other or on missing tasks"
        # Run the ready ones last-first: any order of independent tasks must do.
        for task in reversed(ready):
            for command in task["commands"]:
                out = subprocess.run(command_line(command), capture_output=True, text=True,
                                     timeout=600)
                assert out.returncode == 0, (task["name"], out.stderr)
            done.add(task["name"])
            order.append(task["name"])
    return order


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    plain = tmp_path_factory.mktemp("plain")
    out = subprocess.run(BLENDER + [str(BLEND), "bake", "--photons", "200000",
                                    "--resolution", "64", "--output", str(plain)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return plain


def test_compiled_job_bakes_the_plain_bakes_lightmap(plain, tmp_path):
    farm = tmp_path / "farm"
    tasks = compile_job({"blendfile": str(BLEND), "output_dir": str(farm),
                         "photons": 200000, "resolution": 64, "tasks": 3}, tmp_path)
    order = run_in_dependency_order(tasks)
    assert order[0] == "prepare" and order[-1] == "merge" and len(order) == 5
    assert (farm / EXR).read_bytes() == (plain / EXR).read_bytes()
    assert (farm / "cornell_box_baked.blend").is_file()


def test_files_mode_bakes_every_file(plain, tmp_path):
    files = []
    for stem in ("level_a", "level_b"):
        files.append(tmp_path / f"{stem}.blend")
        shutil.copy(BLEND, files[-1])
    out = tmp_path / "out"
    tasks = compile_job({"mode": "FILES", "blendfile": str(BLEND),
                         "blendfiles": ";".join(str(f) for f in files),
                         "output_dir": str(out), "photons": 200000, "resolution": 64,
                         "tasks": 2}, tmp_path)
    assert [t["name"] for t in tasks][:4] == ["level_a-prepare", "level_a-trace-1-of-2",
                                              "level_a-trace-2-of-2", "level_a-merge"]
    run_in_dependency_order(tasks)
    for stem in ("level_a", "level_b"):
        assert (out / stem / EXR).read_bytes() == (plain / EXR).read_bytes()
        assert (out / stem / f"{stem}_baked.blend").is_file()
