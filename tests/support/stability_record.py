"""The stability suite's records: every ``tests/test_stability_*.py`` case records one row
(case, what is checked, tolerance, measured result) as a JSON line, and
``tools/stability_table.py`` turns those lines into the README's markdown table, so the
table is the tests' own output and never written by hand.

Rows go to the file named by the environment variable PHOTON_GATHER_STABILITY_TABLE, or
to ``build/stability.jsonl`` in the repository. A row is keyed by (family, case); the
tool keeps the newest row of each key, so re-running one module updates its rows only.
"""
import json
import os
import pathlib
import time

ROOT = pathlib.Path(__file__).resolve().parents[2]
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


def fmt(x):
    """A number for the table: 3 significant digits."""
    return f"{x:.3g}"
