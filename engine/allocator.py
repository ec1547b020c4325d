"""glibc's malloc, kept from handing the bake's numpy temporaries back to the system
between one bounce and the next.

Every stage of a bake allocates and frees arrays of 0.1–30 MB many times over (the
tracer: a dozen per bounce, each photon chunk tracing ~20 bounces). glibc's defaults
serve an allocation of 128 KiB or more with a fresh ``mmap`` and trim the heap's top as
soon as more than twice the largest freed block lies free there, so most of those arrays
land on pages the kernel must fault in and zero again, every time: a quarter to a third
of the tracer's time on this machine (the demo Cornell box, 1 M photons, one process:
0.64–0.68 M photons per CPU second with the defaults, 0.94–0.98 M with the thresholds
below, alternating in one session; ``benchmarks/throughput.py``). glibc raises the two
thresholds by itself after a large block is freed, up to 32 MiB and 64 MiB
(``DEFAULT_MMAP_THRESHOLD_MAX`` on 64-bit): ``settle`` sets those values at once, so a
bake's arrays are reused from the heap, and ``release`` gives the free pages back to the
system when a bake is over (``malloc_trim``), so Blender does not keep them.

Only where the C library is glibc (Linux); elsewhere (Windows, macOS, musl) both do
nothing. The values are process-wide and forked workers inherit them; they are glibc's
own upper values, which any long Blender session that freed a large image has anyway.
"""
import ctypes
import sys

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # glibc's DEFAULT_MMAP_THRESHOLD_MAX on 64-bit systems
TRIM_THRESHOLD = 2 * MMAP_THRESHOLD  # what glibc's dynamic rule pairs with it

_STATE = {"libc": False, "settled": False}


def _glibc():
    """The process's glibc (ctypes), or None where the C library is another."""
    if _STATE["libc"] is False:
        libc = None
        if sys.platform.startswith("linux"):
            try:
                own = ctypes.CDLL(None)
                if hasattr(own, "gnu_get_libc_version") and hasattr(own, "mallopt"):
                    libc = own
            except OSError:
                libc = None
        _STATE["libc"] = libc
    return _STATE["libc"]


def settle():
    """Set glibc's mmap and trim thresholds to MMAP_THRESHOLD / TRIM_THRESHOLD (once per
    process). True where they are set (now or before), False where this is not glibc."""
    libc = _glibc()
    if libc is None:
        return False
    if not _STATE["settled"]:
        ok = libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
        ok = libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1 and ok
        _STATE["settled"] = ok
    return _STATE["settled"]


def release():
    """Give the heap's free pages back to the system (glibc's malloc_trim(0)); True
    where some were. Nothing elsewhere."""
    libc = _glibc()
    if libc is None or not hasattr(libc, "malloc_trim"):
        return False
    return bool(libc.malloc_trim(0))
