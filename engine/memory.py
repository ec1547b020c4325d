"""The memory a bake needs, checked before its texel maps are allocated: a lightmap of
8192 x 8192 texels holds ~18 GB of maps while it bakes, and a process that runs out of
memory is killed by the system, Blender with it ("Nothing crashes Blender").

The model: a fixed part (the GL context, Open Image Denoise, Embree, the photon buffers)
plus a cost per lightmap texel (texel maps, photon sums, gather and denoiser arrays,
float64 copies). Peak resident memory of whole bakes of the closed room (1 M photons,
scene atlas, `benchmarks`-free: a fresh process each, ru_maxrss, 2026-12-17):

    512^2  628 MB   1024^2  903 MB   2048^2  1,524 MB   4096^2  4,249 MB

so ~216 bytes per texel between 2048^2 and 4096^2 over ~280 MB fixed, and 8192^2 had
passed 18 GB (268 per texel) when it was stopped. ``BYTES_PER_TEXEL`` takes the largest
seen. This module never imports bpy.
"""
import os

from .errors import BakeError

FIXED_BYTES = 400 << 20
BYTES_PER_TEXEL = 280


def needed_bytes(texels):
    """The bytes a bake of ``texels`` lightmap texels in all is expected to need at its
    peak (``BYTES_PER_TEXEL``, ``FIXED_BYTES``)."""
    return FIXED_BYTES + BYTES_PER_TEXEL * int(texels)


def available_bytes():
    """The memory the system can give this process now (Linux: MemAvailable, which
    counts reclaimable caches; elsewhere the free physical pages where the system says;
    Windows: the available physical memory), or None where it cannot be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    if os.name == "nt":
        try:
            import ctypes

            class Status(ctypes.Structure):
                _fields_ = [("length", ctypes.c_ulong), ("load", ctypes.c_ulong),
                            ("total_phys", ctypes.c_ulonglong),
                            ("avail_phys", ctypes.c_ulonglong),
                            ("total_page", ctypes.c_ulonglong),
                            ("avail_page", ctypes.c_ulonglong),
                            ("total_virtual", ctypes.c_ulonglong),
                            ("avail_virtual", ctypes.c_ulonglong),
                            ("avail_extended", ctypes.c_ulonglong)]
            status = Status()
            status.length = ctypes.sizeof(Status)
            if ctypes.windll.kernel32.GlobalMemoryStatusEx(ctypes.byref(status)):
                return int(status.avail_phys)
        except (AttributeError, OSError):
            return None
        return None
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


def check(images, resolution, available=None):
    """A BakeError, before anything is allocated, where ``images`` lightmaps of
    ``resolution``^2 texels need more memory than the system has available; it names
    the largest resolution that fits. ``available``: bytes (None: ``available_bytes``;
    where that is unknown nothing is checked)."""
    available = available_bytes() if available is None else available
    if available is None:
        return
    texels = int(images) * int(resolution) ** 2
    need = needed_bytes(texels)
    if need <= available:
        return
    fit = 0
    room = (available - FIXED_BYTES) / (BYTES_PER_TEXEL * max(int(images), 1))
    if room > 0:
        fit = int(room ** 0.5) // 16 * 16
    advice = (f"lower 'resolution' to {fit} or less" if fit >= 16 else
              "free memory (close other programs)")
    raise BakeError(
        f"{images} lightmap image{'s' * (images != 1)} of {resolution} x {resolution} "
        f"texels {'needs' if images == 1 else 'need'} about {need / 2 ** 30:.1f} GB of memory while baking, and "
        f"{available / 2 ** 30:.1f} GB is available: {advice}, or bake fewer objects "
        "at once")
