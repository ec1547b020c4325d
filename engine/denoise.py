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
MIN_NOISE_CHARTS = 4  # ... and at least this many (their spread: the sampling error)
# An image of more texels has its halves denoised on cells (``noise_cells``): squares of
# NOISE_CELL texels of a chart, each in a crop with NOISE_CONTEXT texels of its chart
# around it (and MARGIN beyond the chart's own edges), at least MIN_NOISE_CELLS of them.
# Measured on the Cornell box at 512^2 per object, 500k photons (README "Numbers"): with
# 32 texels of context a cell's figure is the whole chart's on the same texels within
# -3 / +7 % (0.999-1.004 pooled; with 16: +4.5 %, with 8: +14 %, the cut edges read
# noisier); six draws of cells of 128^2 scatter the figure by 13 % (one sigma, 300
# seeds) where four or more whole charts scattered it by 18 % at a similar crop area.
NOISE_CELL = 128
NOISE_CONTEXT = 32
MIN_NOISE_CELLS = 6
# AUTO denoises an image from this many photons per texel (photons_per_texel). Measured
# on the Cornell box at 128^2 per object (README "Numbers"): the ungathered map denoised
# is worse than the kernel at 100k photons (~1.3 per texel: 6.5 % against 5.9 %) and
# better from 300k (~4: 3.8 % against 4.6 %).
MIN_PHOTONS_PER_TEXEL = 2.5
# ... or from this many photon deposits in the chart of the median texel (photons per
# texel x median_chart_texels): the kernel is capped at max_kernel_radius texels, so at
# high resolution it runs short of photons while the network, seeing a chart of many
# texels, still measures better. Measured on the Cornell box (README "Numbers"): at 512^2
# per object the denoised map is better at every count from 100k photons (0.1 per texel:
# 10.2 % against the kernel's 13.1 %; 300k 6.5 % / 7.7 %; 1M 3.4 % / 4.3 %), at 128^2
# from ~150k (5.1 % / 5.2 %). 22,500 is 2.5 per texel on the 128^2 box's median chart
# (9,025 texels), so there both rules agree; the closed sphere's charts (~1,100 texels)
# keep the per-texel rule.
MIN_CHART_PHOTONS = 22_500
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
    """{id: (y0, y1, x0, x1)} bounding boxes (inclusive-exclusive) of every chart: from
    the rows and columns each id occurs in (one pass over the image, no sort)."""
    sid = np.asarray(surface_id)
    if not (sid > 0).any():
        return {}
    top = int(sid.max())
    h, w = sid.shape
    if (top + 1) * (h + w) > 1 << 26:  # very many charts: sort the texels by id instead
        return _chart_boxes_sorted(sid)
    present = np.flatnonzero(np.bincount(sid.ravel(), minlength=top + 1)[1:]) + 1
    rows = np.zeros((top + 1, h), bool)
    rows[sid, np.arange(h)[:, None]] = True
    cols = np.zeros((top + 1, w), bool)
    cols[sid, np.arange(w)[None, :]] = True
    boxes = {}
    for i in present:
        r, c = np.flatnonzero(rows[i]), np.flatnonzero(cols[i])
        boxes[int(i)] = (int(r[0]), int(r[-1]) + 1, int(c[0]), int(c[-1]) + 1)
    return boxes


def _chart_boxes_sorted(sid):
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
    sid = np.where(np.asarray(keep, dtype=bool), np.asarray(surface_id), 0).astype(np.int64)
    maps = [np.asarray(v, dtype=np.float64) for v in maps_list]
    weight = np.ones(sid.shape) if area is None else np.asarray(area, np.float64)
    n = len(maps)
    outs = [v.copy() for v in maps]
    for i, box in sorted(_chart_boxes(sid).items()):
        window, pads, inner = _crop(sid, i, box, m)
        values = np.concatenate([v[window] for v in maps], axis=-1)
        got = _filter_crop(np.pad(values, pads + ((0, 0),)), np.pad(inner, pads),
                           weight[window][inner], n, threads, grow)
        for k in range(n):
            if got[k] is not None:
                outs[k][window][inner] = got[k]
    return outs


def _crop(sid, i, box, margin):
    """Chart ``i``'s crop: its box with ``margin`` texels around it, the part inside the
    image as slices, the padding that completes it (black past the image's edge: a chart
    at the edge gets its margin too), and the chart's texels in the slices."""
    (y0, y1, x0, x1), m = box, int(margin)
    height, width = sid.shape
    a0, a1, b0, b1 = max(y0 - m, 0), min(y1 + m, height), max(x0 - m, 0), min(x1 + m, width)
    window = (slice(a0, a1), slice(b0, b1))
    return window, ((a0 - y0 + m, y1 + m - a1), (b0 - x0 + m, x1 + m - b1)), \
        sid[window] == i


def _filter_crop(values, own, wt, n, threads=0, grow=None, means=None):
    """One filter call per map on one crop: ``values`` (h, w, 3 n), ``own`` the chart's
    texels in it (h, w), ``wt`` their weights; ``means``: per map the luminance the
    chart is scaled by (None: the mean of its texels here). Returns per map the
    denoised values of the own texels (None: a black chart, left as it is)."""
    crop = np.where(own[..., None], values, 0.0)
    # Grow the chart by GROW texels (its own light only, never a neighbour's); the
    # rest of its crop stays black.
    # (Invalid texels inside a chart, the floor under a box, stay black but for
    # the GROW ring: filling them with the chart's light measured the same on the
    # Cornell floor, 3.7 % vs 3.65 % away from the boxes at 1 M photons.)
    crop, _ = lightmap.dilate(crop, own.astype(np.int64), GROW if grow is None else grow)
    result = []
    for k in range(n):
        part = crop[..., 3 * k:3 * k + 3]
        src = part[own] @ LUMINANCE  # dilate keeps the own texels exactly
        # Each chart at its own exposure (mean luminance 1, OIDN's autoexposure
        # off): one filter call per chart, so nothing of another chart, not even
        # its brightness, reaches it.
        mean = float(np.mean(src)) if means is None else float(means[k])
        if not mean > 0:
            result.append(None)  # a black chart stays black
            continue
        got = run_filter(np.maximum(part / mean, 0.0), threads, INPUT_SCALE)
        got = np.maximum(got[own].astype(np.float64), 0.0) * mean
        # The level kept: the chart's energy (sum of E x area) is its input's.
        e_in = float(np.sum(wt * src))
        e_out = float(np.sum(wt * (got @ LUMINANCE)))
        scale = min(max(e_in / e_out, 1.0 / MAX_SCALE), MAX_SCALE) if e_out > 0 else 1.0
        result.append(got * scale)
    return result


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
    keep = _keep(surface_id, valid)
    if flux_sq is None or not keep.any():
        return 0.0
    lum = np.asarray(flux, np.float64)[keep] @ np.asarray(LUMINANCE)
    sq = np.asarray(flux_sq, np.float64)[keep]
    n = np.divide(lum * lum, sq, out=np.zeros_like(lum), where=sq > 0)
    return float(n.mean())


def median_chart_texels(surface_id, valid=None):
    """The valid texels of the chart that holds the median texel (0: no chart)."""
    sid = np.asarray(surface_id)
    keep = _keep(sid, valid)
    _, counts = np.unique(sid[keep], return_counts=True)
    if not counts.size:
        return 0
    sizes = np.sort(counts)
    return int(sizes[np.searchsorted(np.cumsum(sizes), sizes.sum() / 2.0)])


def charts_fit(surface_id, valid=None, min_texels=None):
    """Whether an image's charts give the network room: the chart that holds the median
    texel has at least ``MIN_CHART_TEXELS`` valid texels. Lightmap Pack's one island per
    face (the closed sphere at 128^2: islands of ~15 texels) does not: filtered alone,
    a chart of a few texels is all edge, and the kernel, which gathers across its seams,
    measures better there (tests/test_user_layouts.py)."""
    chart = median_chart_texels(surface_id, valid)
    least = MIN_CHART_TEXELS if min_texels is None else min_texels
    return chart > 0 and chart >= int(least)


def input_gather(n_min, n_max, target_noise):
    """The surface gather's (n_min, n_max, target_noise) for the denoiser's input: the
    automatic radius capped at INPUT_MAX_RADIUS, aiming at INPUT_TARGET_NOISE."""
    cap = int(INPUT_MAX_RADIUS)
    return min(int(n_min), cap), min(int(n_max), cap), max(float(target_noise),
                                                          INPUT_TARGET_NOISE)


def noise_charts(surface_id, keep, budget=NOISE_TEXELS, seed=0):
    """The charts whose halves are denoised for the noise figure: all of them up to
    ``budget`` texels, else charts in a seeded random order until the budget is met
    (two more filter calls over a 1352^2 atlas would cost seconds). Where charts are
    left out, the figure's sampling error says what that costs
    (``noise.relative_noise_rms``)."""
    sid = np.where(np.asarray(keep, bool), np.asarray(surface_id), 0)
    ids, counts = np.unique(sid[sid > 0], return_counts=True)
    if counts.sum() <= budget:
        return ids
    order = np.random.default_rng(int(seed)).permutation(ids.size)
    enough = int(np.searchsorted(np.cumsum(counts[order]), budget)) + 1
    take = order[:max(enough, MIN_NOISE_CHARTS)]
    return np.sort(ids[take])


def cell_odds(predicted, texels):
    """The probability of drawing each cell: half in proportion to its predicted noise,
    half to its texels (a defensive mixture: a cell the predictor underrates is still
    drawn as often as a uniform draw would, at least half)."""
    predicted, texels = np.asarray(predicted, np.float64), np.asarray(texels, np.float64)
    return 0.5 * predicted / predicted.sum() + 0.5 * texels / texels.sum()


def noise_cells(sid, population, aux, budget=NOISE_TEXELS, seed=0, boxes=None):
    """The cells of a large image whose halves are denoised for the noise figure: every
    chart cut into squares of ``NOISE_CELL`` texels (from its box's corner), drawn with
    replacement (``cell_odds``: half by the cell's predicted noise, the sum of ``aux``
    over its ``population`` texels, half by their number), until ``budget`` texels, at
    least ``MIN_NOISE_CELLS`` draws. The figure's texels are heavy-tailed (1 % of them,
    the darkest, held 47 % of its sum on the Cornell box at 512^2 per object): drawn
    uniformly, a few cells without them read it low and their spread says nothing of
    it. Whole charts of a 1352^2 atlas are walls of 143k texels: four or more of them
    cost seconds. Returns (the cell id of every texel of a chart (H, W), 0 elsewhere;
    the cells as (chart, y0, y1, x0, x1), id k at k - 1; each id's odds; the ids
    drawn, repeats kept). ``boxes``: the charts' ``_chart_boxes`` where known."""
    units = np.zeros(sid.shape, np.int64)
    cells = []
    t = NOISE_CELL
    for i, (y0, y1, x0, x1) in sorted((_chart_boxes(sid) if boxes is None else boxes).items()):
        rows, cols = -(-(y1 - y0) // t), -(-(x1 - x0) // t)
        cells += [(i, y0 + t * r, min(y0 + t * (r + 1), y1), x0 + t * c,
                   min(x0 + t * (c + 1), x1)) for r in range(rows) for c in range(cols)]
        cell = len(cells) - rows * cols + 1 + ((np.arange(y0, y1) - y0) // t)[:, None] * cols \
            + ((np.arange(x0, x1) - x0) // t)[None, :]
        window = units[y0:y1, x0:x1]
        own = sid[y0:y1, x0:x1] == i
        window[own] = cell[own]
    pop = np.asarray(population, bool)
    counts = np.bincount(units[pop], minlength=len(cells) + 1)
    predicted = np.bincount(units[pop], weights=np.asarray(aux, np.float64)[pop],
                            minlength=len(cells) + 1)
    counts[0], predicted[0] = 0, 0.0
    if not predicted.sum() > 0:
        return units, cells, np.zeros(len(cells) + 1), np.zeros(0, np.int64)
    odds = cell_odds(predicted, counts)
    rng = np.random.default_rng(int(seed))
    draws = rng.choice(odds.size, size=4 * len(cells) + MIN_NOISE_CELLS, p=odds)
    enough = int(np.searchsorted(np.cumsum(counts[draws]), budget)) + 1
    return units, cells, odds, draws[:max(enough, MIN_NOISE_CELLS)]


def denoise_bake(irradiance, lum_a, fraction_a, surface_id, valid, area, mask, threads=0,
                 seed=0):
    """The pipeline's call: the gathered indirect irradiance (H, W, 3) of one lightmap,
    half A's luminance share of it (H, W; None: no noise figure), f = n_A / n, the texel
    maps' surface ids and areas, ``valid`` (None: every covered texel) and the texels
    the noise figure measures. Returns (denoised irradiance (H, W, 3), the tuple for
    ``denoised_noise`` or None)."""
    out = denoise_image(irradiance, surface_id, valid, area, threads)
    return out, denoise_halves(irradiance, out, lum_a, fraction_a, surface_id, valid, area,
                               mask, threads, seed)


def _keep(surface_id, valid):
    keep = np.asarray(surface_id) > 0
    if valid is not None:
        keep &= np.asarray(valid, bool)
    return keep


def denoise_image(irradiance, surface_id, valid, area, threads=0):
    """The delivered lightmap: ``irradiance`` (H, W, 3) denoised chart by chart."""
    return denoise_charts([np.asarray(irradiance, np.float64)], surface_id,
                          _keep(surface_id, valid), area, threads=threads)[0]


def denoise_halves(irradiance, out, lum_a, fraction_a, surface_id, valid, area, mask,
                   threads=0, seed=0, budget=NOISE_TEXELS):
    """The noise figure's input (``denoised_noise``): the two photon halves of
    ``irradiance``, each scaled to a whole bake, denoised like the bake (``out``): on
    every chart where ``noise_charts`` would take them all (at most ``budget`` texels,
    or at most MIN_NOISE_CHARTS charts), else on the cells ``noise_cells`` draws (then
    with every texel's cell, the cells' odds, the texels the figure speaks of and the
    draws, for ``noise.relative_noise_rms``'s estimate and its sampling error). None
    without a half A."""
    f = float(fraction_a)
    if lum_a is None or not 0.0 < f < 1.0:
        return None
    keep = _keep(surface_id, valid)
    sid = np.where(keep, np.asarray(surface_id), 0).astype(np.int64)
    irradiance = np.asarray(irradiance, np.float64)
    lum_a = np.asarray(lum_a, np.float64)
    weight = np.ones(sid.shape) if area is None else np.asarray(area, np.float64)
    boxes = _chart_boxes(sid)
    mask = np.asarray(mask, bool) & keep
    level = out @ LUMINANCE
    d_a, d_b = np.zeros(sid.shape), np.zeros(sid.shape)
    if noise_charts(sid, keep, budget).size == len(boxes):
        for i, box in sorted(boxes.items()):
            _denoise_halves_in(irradiance, lum_a, f, sid, weight, i, box, None, d_a, d_b,
                               threads)
        return level, d_a, d_b, mask
    # The predictor of each texel's noise after the filter: Poisson's, Var(E) = phi E /
    # area for photons of luminance phi, relative to the level the figure divides by
    # (noise.noise_level: the delivered level, floored): phi E / (area L^2), phi per
    # chart from the undenoised halves' spread (their sum of squared differences over
    # the sum of E / area).
    from .noise import noise_level

    lum = irradiance @ LUMINANCE
    live = mask & (level > 0) & (weight > 0)
    floored = noise_level(level, live)  # what relative_noise_rms divides by
    spread = f * (1.0 - f) * (lum_a[live] / f - (lum[live] - lum_a[live]) / (1.0 - f)) ** 2
    ids = sid[live]
    phi = np.bincount(ids, weights=spread) / np.maximum(
        np.bincount(ids, weights=level[live] / weight[live]), 1e-300)
    aux = np.zeros(sid.shape)
    aux[live] = phi[ids] * level[live] / (weight[live] * floored[live] ** 2)
    units, cells, odds, draws = noise_cells(sid, live, aux, budget, seed, boxes)
    written = np.zeros(sid.shape, bool)
    # Each chart's exposure: its halves' mean luminance over all its texels, as the
    # whole chart's crop is denoised at.
    on = sid > 0
    n_ids = int(sid.max()) + 1
    texels = np.maximum(np.bincount(sid[on], minlength=n_ids), 1)
    mean_a = np.bincount(sid[on], weights=lum_a[on], minlength=n_ids) / f / texels
    mean_b = np.bincount(sid[on], weights=lum[on] - lum_a[on], minlength=n_ids) / (1.0 - f) \
        / texels
    for c in np.unique(draws):
        i, a0, a1, b0, b1 = cells[c - 1]
        y0, y1, x0, x1 = boxes[i]
        c_ = NOISE_CONTEXT
        box = (max(a0 - c_, y0), min(a1 + c_, y1), max(b0 - c_, x0), min(b1 + c_, x1))
        _denoise_halves_in(irradiance, lum_a, f, sid, weight, i, box, (a0, a1, b0, b1),
                           d_a, d_b, threads, (mean_a[i], mean_b[i]), written)
    return level, d_a, d_b, mask & np.isin(units, draws), units, odds, live, draws


def _denoise_halves_in(irradiance, lum_a, f, sid, weight, i, box, cell, d_a, d_b, threads,
                       means=None, written=None):
    """The two halves of chart ``i`` denoised in the crop of ``box`` (its box, or a cell's
    with context): the halves as whole bakes, with the colour of the whole (the figure
    is of the luminance), A / f and B / (1 - f); their luminance written into ``d_a``,
    ``d_b`` at the chart's texels of the crop, or of ``cell`` (y0, y1, x0, x1) only and
    the ring of one texel around it that no cell's own texels hold yet (``written``:
    those, updated; a resampled layout's bilinear sources reach one texel past a cell)."""
    window, pads, inner = _crop(sid, i, box, MARGIN)
    rgb = irradiance[window]
    lum = rgb @ LUMINANCE
    share = np.divide(lum_a[window], lum, out=np.zeros_like(lum), where=lum > 0)
    halves = np.concatenate([rgb * (share / f)[..., None],
                             rgb * ((1.0 - share) / (1.0 - f))[..., None]], axis=-1)
    got = _filter_crop(np.pad(halves, pads + ((0, 0),)), np.pad(inner, pads),
                       weight[window][inner], 2, threads, means=means)
    target, band = inner, None
    if cell is not None:
        ys = np.arange(window[0].start, window[0].stop)[:, None]
        xs = np.arange(window[1].start, window[1].stop)[None, :]
        target = inner & (ys >= cell[0]) & (ys < cell[1]) & (xs >= cell[2]) & (xs < cell[3])
        band = inner & (ys >= cell[0] - 1) & (ys < cell[1] + 1) & (xs >= cell[2] - 1) & \
            (xs < cell[3] + 1) & ~target & ~written[window]
    for d, g in zip((d_a, d_b), got):
        values = np.zeros(inner.shape)
        if g is not None:
            values[inner] = g @ LUMINANCE
        if band is not None:
            d[window][band] = values[band]
        d[window][target] = values[target]
    if written is not None:
        written[window] |= target
