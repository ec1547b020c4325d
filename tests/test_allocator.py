"""glibc's thresholds for the bake's numpy temporaries (engine/allocator.py): with them a
round of large arrays freed and made again reuses the heap's pages instead of faulting
in fresh ones from the system, and ``release`` gives the free pages back afterwards.

Each case runs in a fresh Python (no bpy), so what the test process did before cannot
have moved glibc's thresholds already."""
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Four arrays of 12 MB alive at once (a bounce's temporaries, scaled up), all freed,
# ten rounds; prints the page faults per round after the first and what release() did
# to the resident memory.
_PROBE = r"""
import importlib.util, resource, sys
import numpy as np
np.core.multiarray._set_madvise_hugepage(False)  # count 4 KiB pages, not 2 MiB ones
spec = importlib.util.spec_from_file_location("allocator", sys.argv[1])
allocator = importlib.util.module_from_spec(spec); spec.loader.exec_module(allocator)
settled = allocator.settle() if sys.argv[2] == "settle" else None
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
def rounds(n):
    for _ in range(n):
        arrays = [np.ones(1_500_000) for _ in range(4)]
        del arrays
rounds(1)
start = faults()
rounds(10)
per_round = (faults() - start) / 10
def resident():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1])
before = resident()
released = allocator.release()
print(settled, per_round, released, before - resident())
"""

PAGES_PER_ROUND = 4 * 1_500_000 * 8 // 4096  # 11,718 pages of 4 KiB


def _probe(mode):
    out = subprocess.run([sys.executable, "-c", _PROBE, str(ROOT / "engine" / "allocator.py"),
                          mode], capture_output=True, text=True, timeout=120, check=True)
    settled, per_round, released, freed = out.stdout.split()
    return settled, float(per_round), released == "True", int(freed)


def _glibc():
    import ctypes
    try:
        return hasattr(ctypes.CDLL(None), "gnu_get_libc_version")
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux") or not _glibc(),
                    reason="the thresholds are glibc's (Linux)")
def test_settled_rounds_of_large_arrays_reuse_the_heap_and_release_gives_it_back():
    settled, per_round, released, freed = _probe("settle")
    plain = _probe("plain")
    print(f"page faults per round: {per_round:.0f} settled, {plain[1]:.0f} with glibc's "
          f"defaults ({PAGES_PER_ROUND} pages of arrays); release freed {freed} pages")
    assert settled == "True"
    # glibc's defaults fault every round's pages in again (the heap's top is trimmed as
    # the 48 MB come free): the probe shows what the settlement changes ...
    assert plain[1] >= 0.5 * PAGES_PER_ROUND, plain
    # ... settled, a round's pages are the last round's: a few stray faults at most
    # (numpy's own small allocations), under 5 % of them.
    assert per_round <= 0.05 * PAGES_PER_ROUND, per_round
    # The free 48 MB stay in the heap until release() hands them back: at least 90 % of
    # the arrays' pages leave the resident set.
    assert released and freed >= 0.9 * PAGES_PER_ROUND, (released, freed)


def test_elsewhere_both_calls_do_nothing(monkeypatch):
    from photon_gather.engine import allocator
    monkeypatch.setitem(allocator._STATE, "libc", None)
    assert allocator.settle() is False
    assert allocator.release() is False
