"""The learned denoiser: Open Image Denoise's ``RTLightmap`` filter (HDR) on the photon
map, chart by chart (issue 16).

The photons carry more information than the gather's box-like kernel keeps: OIDN's
lightmap network, run on the ungathered photon map, measures closer to Cycles than the
kernel-only gather at the same photons from ~3 photons per texel on (README,
benchmarks). What it does, per lightmap:

1. **Input**: the ungathered photon map (``INPUT_MAX_RADIUS`` 0: the surface gather at
   radius 0, flux / area of each texel), E per texel; invalid texels (inside other
   geometry) are left out like empty ones. The network is trained on independent
   per-pixel noise: a gathered map's noise is blotchy (correlated over the kernel), and
   the network keeps blotches as detail. Measured on the Cornell box at 128^2 per object
   against Cycles (README, "Choices"): radius 0 gives 3.8 % at 300 k photons and 2.6 %
   at 1 M, radius <= 1 gives 10 % at 1 M, the default gather without OIDN 4.5 % / 3.5 %.
2. **Per chart** (one surface id = one UV island): the chart is cut out with a margin of
   ``MARGIN`` texels, grown by ``GROW`` texels of dilation (``lightmap.dilate``: its own
   values, never another chart's; the rest of the crop is black), denoised, and only the
   chart's own valid texels are kept. No chart ever sees another chart's light, so a dark
   box side next to a bright wall in UV space stays dark (``tests/test_denoise.py``).
   (Measured: growing each chart over its whole crop, as a lightmapper dilates before
   denoising, smears its noisiest texels, the part-covered edge ones, into blotches:
   5.9 % instead of 3.8 % at 300 k; 2 texels is best, 1 and 3 within 0.3 %.)
   One filter call per chart, at the chart's own exposure (its mean luminance scaled to
   1, OIDN's autoexposure off: ``INPUT_SCALE``); a call costs ~2.6 us per texel plus
   ~2 ms, so the charts' calls cost about one call over the atlas.
3. **Level kept**: the network may move a chart's level a little; each chart is scaled
   back to its input's energy (sum of E x area over its valid texels: the photons it
   received, unbiased), so the denoiser changes where light is within a chart, never
   how much (energy within 0.5 %, tested).
4. **Tiny charts** (``charts_fit``, ``MIN_CHART_TEXELS``): an image whose median texel
   lies in a chart of fewer than 64 texels (Lightmap Pack's one island per face) is left
   to the kernel by the AUTO setting.

The library is the one the ``pyoidn`` wheel ships (``pyoidn/oidn/lib`` or ``bin``),
called through ``ctypes``: pyoidn's own Python layer needs ``cffi``, which Blender does
not ship, and the C API needed here is a dozen functions. ``available()`` says whether it
loads and why not; ``resolve`` turns the ``denoiser`` setting into what runs.

The noise figure of a denoised bake (``denoised_noise``): the two photon halves A and B,
each scaled to a whole bake, are denoised the same way and compared, exactly as
``noise.estimate_from_halves`` compares the gathered halves; the spread of two
independent denoised bakes of n/2 photons is scaled to n photons by 1/2 in variance,
as for any estimator whose error falls as photons^-1/2 (the denoiser's residual falls
more slowly, so the figure errs high, never low, on that count). Like the gather's
figure it holds noise only, not the filter's blur.
"""
import ctypes
import importlib.util
import os
import sys
import threading

import numpy as np

from . import lightmap
from .errors import BakeError
from .lights import LUMINANCE

DENOISERS = ("AUTO", "OIDN", "NONE")

# The input the network gets: the surface gather with the automatic radius capped at
# INPUT_MAX_RADIUS texels (0: ungathered) and aiming at INPUT_TARGET_NOISE (chosen by
# measurement, README "Choices": Cornell box 128^2, 1 M and 3 M photons, against Cycles).
INPUT_MAX_RADIUS = 0
INPUT_TARGET_NOISE = 0.03
MARGIN = 8          # texels around a chart in its crop (black beyond GROW)
GROW = 2            # texels the chart is dilated by before denoising
MIN_CHART_TEXELS = 64  # AUTO denoises an image whose median texel's chart has as many
NOISE_TEXELS = 1 << 16  # texels whose denoised halves give the noise figure
# AUTO denoises an image from this many photons per texel (photons_per_texel). Measured
# on the Cornell box at 128^2 per object (README "Numbers"): the ungathered map denoised
# is worse than the kernel at 100k photons (~1.3 per texel: 6.5 % against 5.9 %) and
# better from 300k (~4: 3.8 % against 4.6 %).
MIN_PHOTONS_PER_TEXEL = 2.5
INPUT_SCALE = 0.18  # OIDN's inputScale for charts at mean 1: its autoexposure's key
MAX_SCALE = 4.0     # a chart's level correction is clamped to [1/4, 4] (never reached
                    # on a chart with light; guards a chart the network zeroes)

_lock = threading.Lock()
_library = None       # ctypes.CDLL, once loaded
_load_error = None    # why it does not load


class DenoiserUnavailable(Exception):
    pass


def _library_dir():
    spec = importlib.util.find_spec("pyoidn")
    if spec is None or not spec.submodule_search_locations:
        raise DenoiserUnavailable("the pyoidn package is not installed")
    root = list(spec.submodule_search_locations)[0]
    return os.path.join(root, "oidn", "bin" if os.name == "nt" else "lib")


def _names():
    if os.name == "nt":
        return ["OpenImageDenoise_device_cpu.dll", "OpenImageDenoise.dll"]
    if sys.platform == "darwin":
        return ["libOpenImageDenoise.dylib"]
    return ["libOpenImageDenoise.so.2", "libOpenImageDenoise.so"]


def _load():
    global _library, _load_error
    with _lock:
        if _library is not None:
            return _library
        try:
            folder = _library_dir()
            lib = None
            for name in _names():
                path = os.path.join(folder, name)
                if os.path.exists(path):
                    lib = ctypes.CDLL(path)  # Windows: the device dll first, then the API
            if lib is None:
                raise DenoiserUnavailable(f"no Open Image Denoise library in {folder}")
            vp, cp, sz = ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t
            for name, res, args in (
                    ("oidnNewDevice", vp, [ctypes.c_int]),
                    ("oidnSetDeviceInt", None, [vp, cp, ctypes.c_int]),
                    ("oidnCommitDevice", None, [vp]),
                    ("oidnReleaseDevice", None, [vp]),
                    ("oidnNewFilter", vp, [vp, cp]),
                    ("oidnSetSharedFilterImage", None,
                     [vp, cp, vp, ctypes.c_int, sz, sz, sz, sz, sz]),
                    ("oidnSetFilterBool", None, [vp, cp, ctypes.c_bool]),
                    ("oidnSetFilterFloat", None, [vp, cp, ctypes.c_float]),
                    ("oidnCommitFilter", None, [vp]),
                    ("oidnExecuteFilter", None, [vp]),
                    ("oidnReleaseFilter", None, [vp]),
                    ("oidnGetDeviceError", ctypes.c_int, [vp, ctypes.POINTER(cp)])):
                fn = getattr(lib, name)
                fn.restype, fn.argtypes = res, args
            _library = lib
            _load_error = None
            return lib
        except (DenoiserUnavailable, OSError, AttributeError, ImportError, ValueError) as exc:
            _load_error = str(exc) or type(exc).__name__
            raise DenoiserUnavailable(_load_error) from exc


def available():
    """(True, '') where OIDN loads, else (False, why)."""
    try:
        _load()
        return True, ""
    except DenoiserUnavailable as exc:
        return False, str(exc)


def resolve(requested):
    """What the ``denoiser`` setting runs: 'OIDN' or 'NONE'. AUTO takes OIDN where it
    loads; OIDN asked for and not loadable is a BakeError saying why."""
    if requested == "NONE":
        return "NONE"
    ok, why = available()
    if ok:
        return "OIDN"
    if requested == "OIDN":
        raise BakeError(f"Denoiser 'OIDN' cannot be used: Open Image Denoise does not load "
                        f"({why}); install the extension's pyoidn wheel, or set Denoiser to "
                        "Auto or None")
    return "NONE"


def _check(lib, device):
    message = ctypes.c_char_p()
    code = lib.oidnGetDeviceError(device, ctypes.byref(message))
    if code:
        text = message.value.decode(errors="replace") if message.value else ""
        raise BakeError(f"Open Image Denoise failed (error {code}: {text})")


_device = {}  # threads -> OIDN device, made once (a device costs ~0.1 s to create)


def _get_device(lib, threads):
    device = _device.get(threads)
    if device is None:
        device = lib.oidnNewDevice(1)  # CPU: the lightmap is already in memory
        if not device:
            raise BakeError("Open Image Denoise could not create a CPU device")
        if threads:
            lib.oidnSetDeviceInt(device, b"numThreads", int(threads))
        lib.oidnCommitDevice(device)
        _check(lib, device)
        _device[threads] = device
    return device


def run_filter(color, threads=0, input_scale=None, kind="RTLightmap"):
    """OIDN ``RTLightmap`` (HDR, colour only) on (H, W, 3) linear values; returns float32
    (H, W, 3). ``input_scale``: OIDN's inputScale (None: its autoexposure over the whole
    image). ``kind``: the filter ('RT' is the one Blender's Denoise node runs, here with
    hdr on). Raises DenoiserUnavailable where the library does not load."""
    lib = _load()
    color = np.ascontiguousarray(color, dtype=np.float32)
    h, w = color.shape[:2]
    out = np.empty_like(color)
    with _lock:
        device = _get_device(lib, int(threads))
        flt = lib.oidnNewFilter(device, kind.encode())
        _check(lib, device)
        try:
            fmt = 3  # OIDN_FORMAT_FLOAT3
            lib.oidnSetSharedFilterImage(flt, b"color", color.ctypes.data, fmt, w, h, 0, 0, 0)
            lib.oidnSetSharedFilterImage(flt, b"output", out.ctypes.data, fmt, w, h, 0, 0, 0)
            if kind == "RT":
                lib.oidnSetFilterBool(flt, b"hdr", True)
            if input_scale is not None:
                lib.oidnSetFilterFloat(flt, b"inputScale", float(input_scale))
            lib.oidnCommitFilter(flt)
            _check(lib, device)
            lib.oidnExecuteFilter(flt)
            _check(lib, device)
        finally:
            lib.oidnReleaseFilter(flt)
    return out


# ----------------------------------------------------------------------------- charts

def _chart_boxes(surface_id):
    """{id: (y0, y1, x0, x1)} bounding boxes (inclusive-exclusive) of every chart."""
    sid = np.asarray(surface_id)
    ys, xs = np.nonzero(sid > 0)
    ids = sid[ys, xs]
    order = np.argsort(ids, kind="stable")
    ids, ys, xs = ids[order], ys[order], xs[order]
    uniq, start = np.unique(ids, return_index=True)
    end = np.append(start[1:], ids.size)
    return {int(i): (int(ys[a:b].min()), int(ys[a:b].max()) + 1,
                     int(xs[a:b].min()), int(xs[a:b].max()) + 1)
            for i, a, b in zip(uniq, start, end)}


def denoise_charts(maps_list, surface_id, keep, area=None, margin=MARGIN, threads=0,
                   grow=None):
    """Denoise several (H, W, 3) maps of one layout chart by chart (see the module
    docstring). ``keep``: (H, W) bool, the texels whose values count (covered and
    valid); every other texel is input-free and output-unchanged. ``area``: (H, W)
    texel areas for the per-chart energy correction (None: texel count weights).
    Returns the list of denoised maps (float64)."""
    m = int(margin)
    # Pad the layout by the margin, so every crop holds its chart with m texels of its
    # own light on every side (a chart at the image's edge too).
    sid = np.where(np.asarray(keep, dtype=bool), np.asarray(surface_id), 0).astype(np.int64)
    sid = np.pad(sid, m)
    stack = np.concatenate([np.asarray(v, dtype=np.float64) for v in maps_list], axis=-1)
    stack = np.pad(stack, ((m, m), (m, m), (0, 0)))
    weight = np.ones(sid.shape) if area is None else np.pad(np.asarray(area, np.float64), m)
    n = len(maps_list)
    boxes = _chart_boxes(sid)
    outs = [stack[..., 3 * k:3 * k + 3].copy() for k in range(n)]
    for i in sorted(boxes):
        y0, y1, x0, x1 = boxes[i]
        y0, y1, x0, x1 = y0 - m, y1 + m, x0 - m, x1 + m
        own = sid[y0:y1, x0:x1] == i
        crop = np.where(own[..., None], stack[y0:y1, x0:x1], 0.0)
        # Grow the chart by GROW texels (its own light only, never a neighbour's); the
        # rest of its crop stays black.
        # (Invalid texels inside a chart, the floor under a box, stay black but for
        # the GROW ring: filling them with the chart's light measured the same on the
        # Cornell floor, 3.7 % vs 3.65 % away from the boxes at 1 M photons.)
        crop, _ = lightmap.dilate(crop, own.astype(np.int64), GROW if grow is None else grow)
        wt = weight[y0:y1, x0:x1][own]
        for k in range(n):
            part = crop[..., 3 * k:3 * k + 3]
            src = stack[y0:y1, x0:x1, 3 * k:3 * k + 3][own]
            # Each chart at its own exposure (mean luminance 1, OIDN's autoexposure
            # off): one filter call per chart, so nothing of another chart, not even
            # its brightness, reaches it.
            mean = float(np.mean(src @ LUMINANCE))
            if not mean > 0:
                continue  # a black chart stays black
            got = run_filter(np.maximum(part / mean, 0.0), threads, INPUT_SCALE)
            got = np.maximum(got[own].astype(np.float64), 0.0) * mean
            # The level kept: the chart's energy (sum of E x area) is its input's.
            e_in = float(np.sum(wt * (src @ LUMINANCE)))
            e_out = float(np.sum(wt * (got @ LUMINANCE)))
            scale = min(max(e_in / e_out, 1.0 / MAX_SCALE), MAX_SCALE) if e_out > 0 else 1.0
            region = outs[k][y0:y1, x0:x1]
            region[own] = got * scale
    return [out[m:-m, m:-m] if m else out for out in outs]


def denoised_noise(groups, fraction_a):
    """The noise of what a denoised bake delivers, from its two photon halves denoised
    separately. ``groups``: per image (denoised luminance of the whole bake (H, W),
    denoised luminance of half A scaled to a whole bake, A / f, (H, W), the same of half
    B, B / (1 - f), and the bool mask of the texels to measure). The figure is, like
    ``noise.estimate_from_halves``, the RMS of the per-texel relative noise,
    sqrt(mean(Var_i / level_i^2)), with Var = f (1 - f) (D_A - D_B)^2: the variance of
    a bake of n photons from two of f n and (1 - f) n. Returns a NoiseEstimate or None."""
    from .noise import relative_noise_rms

    return relative_noise_rms(groups, fraction_a)


def photons_per_texel(flux, flux_sq, surface_id, valid=None):
    """The mean number of photon deposits per covered (valid) texel of one lightmap, each
    texel's read as lum^2 / (sum of squared photon luminance): exact where its photons
    carry equal luminance, a little under where they differ. 0 without photons."""
    keep = np.asarray(surface_id) > 0
    if valid is not None:
        keep &= np.asarray(valid, bool)
    if flux_sq is None or not keep.any():
        return 0.0
    lum = np.asarray(flux, np.float64)[keep] @ np.asarray(LUMINANCE)
    sq = np.asarray(flux_sq, np.float64)[keep]
    n = np.divide(lum * lum, sq, out=np.zeros_like(lum), where=sq > 0)
    return float(n.mean())


def charts_fit(surface_id, valid=None, min_texels=None):
    """Whether an image's charts give the network room: the chart that holds the median
    texel has at least ``MIN_CHART_TEXELS`` valid texels. Lightmap Pack's one island per
    face (the closed sphere at 128^2: islands of ~15 texels) does not: filtered alone,
    a chart of a few texels is all edge, and the kernel, which gathers across its seams,
    measures better there (tests/test_user_layouts.py)."""
    sid = np.asarray(surface_id)
    keep = sid > 0
    if valid is not None:
        keep &= np.asarray(valid, bool)
    _, counts = np.unique(sid[keep], return_counts=True)
    if not counts.size:
        return False
    sizes = np.sort(counts)
    median_texel_chart = sizes[np.searchsorted(np.cumsum(sizes), sizes.sum() / 2.0)]
    return int(median_texel_chart) >= int(MIN_CHART_TEXELS if min_texels is None
                                          else min_texels)


def input_gather(n_min, n_max, target_noise):
    """The surface gather's (n_min, n_max, target_noise) for the denoiser's input: the
    automatic radius capped at INPUT_MAX_RADIUS, aiming at INPUT_TARGET_NOISE."""
    cap = int(INPUT_MAX_RADIUS)
    return min(int(n_min), cap), min(int(n_max), cap), max(float(target_noise),
                                                          INPUT_TARGET_NOISE)


def noise_charts(surface_id, keep, budget=NOISE_TEXELS, seed=0):
    """The charts whose halves are denoised for the noise figure: all of them up to
    ``budget`` texels, else charts in a seeded random order until the budget is met (the
    figure is an RMS over texels; a quarter-million of them pins it to well under 1 %,
    while two more filter calls over a 1352^2 atlas would cost seconds)."""
    sid = np.where(np.asarray(keep, bool), np.asarray(surface_id), 0)
    ids, counts = np.unique(sid[sid > 0], return_counts=True)
    if counts.sum() <= budget:
        return ids
    order = np.random.default_rng(int(seed)).permutation(ids.size)
    take = order[:int(np.searchsorted(np.cumsum(counts[order]), budget)) + 1]
    return np.sort(ids[take])


def denoise_bake(irradiance, lum_a, fraction_a, surface_id, valid, area, mask, threads=0,
                 seed=0):
    """The pipeline's call: the gathered indirect irradiance (H, W, 3) of one lightmap,
    half A's luminance share of it (H, W; None: no noise figure), f = n_A / n, the texel
    maps' surface ids and areas, ``valid`` (None: every covered texel) and the texels
    the noise figure measures. Returns (denoised irradiance (H, W, 3), the tuple for
    ``denoised_noise`` or None)."""
    sid = np.asarray(surface_id)
    keep = sid > 0
    if valid is not None:
        keep &= np.asarray(valid, bool)
    irradiance = np.asarray(irradiance, np.float64)
    out = denoise_charts([irradiance], sid, keep, area, threads=threads)[0]
    f = float(fraction_a)
    if lum_a is None or not 0.0 < f < 1.0:
        return out, None
    lum = irradiance @ LUMINANCE
    share = np.divide(np.asarray(lum_a, np.float64), lum, out=np.zeros_like(lum),
                      where=lum > 0)
    # Each half as a whole bake, with the colour of the whole (the figure is of the
    # luminance): A / f and B / (1 - f).
    halves = [irradiance * (share / f)[..., None],
              irradiance * ((1.0 - share) / (1.0 - f))[..., None]]
    some = keep & np.isin(sid, noise_charts(sid, keep, seed=seed))
    d_a, d_b = denoise_charts(halves, sid, some, area, threads=threads)
    return out, (out @ LUMINANCE, d_a @ LUMINANCE, d_b @ LUMINANCE,
                 np.asarray(mask, bool) & some)
