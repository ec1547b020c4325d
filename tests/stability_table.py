"""The stability suite's table: every ``tests/test_stability_*.py`` case records one row
(case, what is checked, tolerance, measured result) as a JSON line, and
``tools/stability_table.py`` turns those lines into the README's markdown table, so the
table is the tests' own output and never written by hand.

Rows go to the file named by the environment variable PHOTON_GATHER_STABILITY_TABLE, or
to ``build/stability.jsonl`` in the repository. A row is keyed by (family, case); the
tool keeps the newest row of each key, so re-running one module updates its rows only.

Also the few bake helpers the stability modules share (scene reset, settings, a bake
through ``pipeline.BakeJob``).
"""
import json
import os
import pathlib
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
ENV = "PHOTON_GATHER_STABILITY_TABLE"


def table_path():
    return pathlib.Path(os.environ.get(ENV) or ROOT / "build" / "stability.jsonl")


def record(case, checked, tolerance, result, passed=True, family=None, see=None):
    """Append one row and return ``passed`` (so a test can ``assert record(...)``).

    case: short name of the scene/setting; checked: the property tested; tolerance: the
    bound and where it comes from; result: what was measured (a string, numbers
    formatted by the caller); see: an existing test that covers the case at another level.
    family: defaults to the calling module's name without ``test_stability_``.
    """
    if family is None:
        import inspect
        frame = inspect.stack()[1]
        family = pathlib.Path(frame.filename).stem.replace("test_stability_", "")
    row = {"family": family, "case": case, "checked": checked, "tolerance": tolerance,
           "result": result, "passed": bool(passed), "see": see or "",
           "time": time.time()}
    path = table_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(row) + "\n")
    return bool(passed)


# ------------------------------------------------------------------ shared bake helpers

def settings(**values):
    """BakeSettings from the scene's PropertyGroup with ``values`` changed."""
    import bpy

    from photon_gather.operators.properties import to_settings
    return to_settings(bpy.context.scene.photon_gather, **values)


def run_job(objects=None, **values):
    """Bake through pipeline.BakeJob (synchronous); returns the finished job."""
    import bpy

    from photon_gather.operators import pipeline
    job = pipeline.BakeJob(bpy.context, settings(**values), objects=objects)
    job.run()
    return job


def lightmap_level(job, ob):
    """(rgb float64, texel maps, area-weighted level of the red channel) of ``ob``'s
    lightmap after ``job``: the level the closed-sphere cases compare with the exact one."""
    import numpy as np

    from photon_gather.operators import images as images_mod
    rgb = images_mod.read_pixels(ob.photon_gather.lightmap)[..., :3].astype(np.float64)
    maps = job.groups[0].maps
    covered = maps.surface_id > 0
    level = (rgb[covered, 0] * maps.area[covered]).sum() / maps.area[covered].sum()
    return rgb, maps, level


def fmt(x):
    """A number for the table: 3 significant digits."""
    return f"{x:.3g}"
