"""The benchmark's error metrics: pure numpy, no bpy (tests/test_benchmark_metrics.py
checks them on fields whose error is known).

All functions take the values at the compared texels only, or a whole image plus a
boolean ``covered`` mask of the texels to compare. A value may be a scalar per texel
(e.g. luminance) or an RGB triple; the means then run over texels and channels alike.

Definitions (r = result, f = reference, N = number of compared texels):

    relative RMSE   sqrt(max(0, mean((r - f)^2) - var_f)) / mean(f)
    energy ratio    mean(r) / mean(f)
    bias part       |mean(r) / mean(f) - 1|           (the error of the mean)

where var_f is the reference's own noise variance per texel (0 for an exact reference).
"""
import math

import numpy as np


def _select(values, covered):
    values = np.asarray(values, dtype=np.float64)
    if covered is None:
        return values.reshape(-1)
    covered = np.asarray(covered, dtype=bool)
    return values[covered].reshape(-1)


def reference_noise_var(half_a, half_b, covered=None):
    """The noise variance per texel of the full reference (A + B) / 2, estimated from its
    two independent half-sample references A and B (same scene, same sample count,
    different seeds).

    Derivation: write A = T + a and B = T + b, with T the true (converged) value of a
    texel and a, b the two halves' independent, zero-mean Monte Carlo errors of equal
    variance s^2 (same number of samples). Then

        A - B = a - b                 E[(A - B)^2] = 2 s^2
        (A + B) / 2 = T + (a + b)/2   Var[(A + B)/2] = s^2 / 2 = E[(A - B)^2] / 4

    so var_ref = mean over texels of (A - B)^2, divided by 4, is an unbiased estimate of
    the full reference's noise variance averaged over the texels. Averaged over many
    texels it is also precise: its own relative spread is about sqrt(2 / N).
    """
    a = _select(half_a, covered)
    b = _select(half_b, covered)
    return float(np.mean((a - b) ** 2) / 4.0)


def mean_squared_error(result, reference, covered=None, reference_noise_var=None):
    """Noise-corrected mean squared error: max(0, mean((r - f)^2) - var_f).

    A result r independent of the reference f = T + n (noise n of variance var_f) has
    E[(r - f)^2] = E[(r - T)^2] + var_f: the reference's noise adds var_f to the raw MSE,
    and subtracting it leaves the MSE against the truth T. The max(0, ...) keeps a result
    that is closer to the truth than the estimate can resolve at exactly 0."""
    r = _select(result, covered)
    f = _select(reference, covered)
    if r.size == 0:
        raise ValueError("no texels to compare")
    mse = float(np.mean((r - f) ** 2))
    if reference_noise_var is not None:
        mse = max(0.0, mse - float(reference_noise_var))
    return mse


def relative_rmse(result, reference, covered=None, reference_noise_var=None):
    """sqrt(noise-corrected mean squared error over the covered texels) / mean(reference).

    ``reference_noise_var``: the reference's own noise variance per texel, from
    ``reference_noise_var(A, B)`` for a reference (A + B) / 2 made of two half-sample
    bakes, or None (0) for an exact (analytic) reference. See ``mean_squared_error``."""
    f = _select(reference, covered)
    mean_ref = float(np.mean(f))
    if not mean_ref > 0:
        raise ValueError("the reference's mean is not positive")
    return math.sqrt(mean_squared_error(result, reference, covered, reference_noise_var)) / mean_ref


def energy_ratio(result, reference, covered=None):
    """mean(result) / mean(reference) over the covered texels: 1 when the total light
    agrees (texels weighted equally)."""
    r = _select(result, covered)
    f = _select(reference, covered)
    return float(np.mean(r) / np.mean(f))


def bias_part(result, reference, covered=None):
    """The bias part of the error, taken as the error of the mean:
    |mean(r) / mean(f) - 1|, i.e. |energy ratio - 1|.

    It is the part of the relative RMSE that no amount of per-texel noise explains: the
    relative RMSE is at least this large (mean((r - f)^2) >= (mean(r - f))^2), and noise
    averages out of it as 1/sqrt(N). It does not see local bias that keeps the total,
    such as the blur of a wide gather kernel; that shows in the relative RMSE instead
    (which levels off above the noise as photons grow)."""
    return abs(energy_ratio(result, reference, covered) - 1.0)


def time_to_error(times, errors, target=0.05):
    """Seconds at which the measured error curve first reaches ``target``, by log-log
    interpolation between the two measured points that bracket it.

    The points are taken in order of time (a baker's sweep: more photons or samples, more
    seconds). Returns None where no measured point reaches the target. Where even the
    fastest point is already at or below the target, its time is returned (an upper bound:
    the curve was not measured below it). Points with a non-positive time or error (an
    error of exactly 0 is below any target) are handled: log interpolation needs both
    ends positive, so a bracket whose lower end is 0 returns the time of that point."""
    pairs = sorted((float(t), float(e)) for t, e in zip(times, errors)
                   if t is not None and e is not None and np.isfinite(e) and np.isfinite(t))
    if not pairs:
        return None
    if pairs[0][1] <= target:
        return pairs[0][0]
    for (t0, e0), (t1, e1) in zip(pairs, pairs[1:]):
        if e1 <= target < e0:
            if e1 <= 0 or t0 <= 0 or t1 <= 0:
                return t1
            # log e is linear in log t between the two points.
            frac = (math.log(target) - math.log(e0)) / (math.log(e1) - math.log(e0))
            return math.exp(math.log(t0) + frac * (math.log(t1) - math.log(t0)))
    return None


def extrapolated_time_to_error(times, errors, target=0.05, exponent=0.5):
    """An ESTIMATE for a curve that stops above ``target``: continue it from its slowest
    measured point at the Monte Carlo rate, error ~ time^-exponent (1/2: error ~
    1/sqrt(samples) with time ~ samples), so t = t_last * (e_last / target)^(1/exponent).

    Optimistic for a method whose error levels off (bias), and a fixed-rate continuation
    rather than a fit: a fit to the first points is skewed by the fixed per-bake cost that
    dominates short runs. None where there is no positive point. Reported apart from
    ``time_to_error``, which only reads the measured curve."""
    pairs = sorted((float(t), float(e)) for t, e in zip(times, errors)
                   if t is not None and e is not None and t > 0 and e > 0
                   and np.isfinite(t) and np.isfinite(e))
    if not pairs:
        return None
    t_last, e_last = pairs[-1]
    if e_last <= target:
        return time_to_error(times, errors, target)
    return float(t_last * (e_last / target) ** (1.0 / exponent))


def equal_time_losses(reference_curve, curves, t_min=1.0, points=40):
    """Where the best of ``curves`` is not below ``reference_curve`` at equal time.

    Each curve is a list of (seconds, error). Both are interpolated log-log at ``points``
    log-spaced times from ``t_min`` to the reference's last time, wherever the reference
    and at least one curve were measured; returns [(t, reference_error, best_error)] for
    the times where best_error >= reference_error (empty: lower at every compared time),
    and the number of times compared."""
    def at(curve, t):
        curve = sorted(curve)
        ts = [c[0] for c in curve]
        if not curve or t < ts[0] or t > ts[-1]:
            return None
        return float(np.exp(np.interp(np.log(t), np.log(ts), np.log([c[1] for c in curve]))))

    losses, compared = [], 0
    t_max = max(t for t, _ in reference_curve)
    if t_max <= t_min:
        return losses, compared
    for t in np.geomspace(t_min, t_max, points):
        ref = at(reference_curve, t)
        best = [e for e in (at(c, t) for c in curves) if e is not None]
        if ref is None or not best:
            continue
        compared += 1
        if min(best) >= ref:
            losses.append((float(t), ref, min(best)))
    return losses, compared


def ratio_summary(numerators, denominators):
    """Summary of the ratios numerator / denominator over pairs (e.g. a bake's estimated
    noise over its measured relative RMSE): {"n", "median", "min", "max"}, or None where
    no pair is usable. A pair is skipped where either value is None or not finite, or
    the denominator is not positive (a measured error clamped to 0 has no ratio); the
    median of an even count is the mean of the middle two (numpy's)."""
    ratios = [float(a) / float(b) for a, b in zip(numerators, denominators)
              if a is not None and b is not None and np.isfinite(a) and np.isfinite(b)
              and b > 0]
    if not ratios:
        return None
    return {"n": len(ratios), "median": float(np.median(ratios)),
            "min": float(min(ratios)), "max": float(max(ratios))}


# --------------------------------------------------------------------------------------
# The headline benchmark (benchmarks/headline.py): which texel is which surface, the error
# per surface, the floor next to objects resting on it, Cycles' time model, equal photons

def reference_noise_var_sd(half_a, half_b, covered=None):
    """The standard error of ``reference_noise_var``: std((A - B)^2 / 4) / sqrt(N), the
    uncertainty the noise subtraction leaves in a noise-corrected mean squared error.
    (On a measured relative RMSE e it is about sd / (2 e mean(ref)^2).)"""
    a = _select(half_a, covered)
    b = _select(half_b, covered)
    q = (a - b) ** 2 / 4.0
    return float(np.std(q) / math.sqrt(max(q.size, 1)))


def interior_texels(covered):
    """Covered texels whose 8 neighbours are covered too (the image border counts as not
    covered): a texel cut by a chart edge is an area average for Photon Gather but a
    centre sample for Cycles, so the comparison leaves those out. The engine's
    ``noise.interior_texels`` with one id for "covered", in numpy, so the headline
    benchmark depends on no engine internals."""
    c = np.asarray(covered, dtype=bool)
    h, w = c.shape
    p = np.pad(c, 1, constant_values=False)
    out = c.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            out &= p[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
    return out


def _box_count(mask, k):
    """How many texels of ``mask`` lie in each texel's (2k+1)^2 box (outside the image:
    none)."""
    m = np.asarray(mask, dtype=np.int32)
    h, w = m.shape
    p = np.pad(m, k)
    out = np.zeros((h, w), dtype=np.int32)
    for dy in range(2 * k + 1):
        for dx in range(2 * k + 1):
            out += p[dy:dy + h, dx:dx + w]
    return out


UNLIT_BLOCK = 2  # unlit_texels: a dark place holds a whole 5 x 5 block of zeros


def unlit_texels(half_a, half_b, covered, k=UNLIT_BLOCK):
    """Covered texels no light reaches in the reference: zero in both halves, within a
    zero region that holds a whole (2k+1)^2 block of zero (or uncovered) texels, i.e.
    the zero set opened by that block. A lone zero texel among lit ones is the
    reference's luck at few samples (a dim texel none of whose 2 x 16 paths found the
    sky), not a dark place: hiding every zero texel keeps only the texels where the
    reference was lucky, which biases the reference high over what is compared (the
    Grey & White Room at 2 x 16 samples, 3M photons: ours / Cycles 0.935 with every zero
    hidden, 0.991 with this rule; 5 x 5 texels hold 800 of its samples, so a lit block is zero
    with negligible probability). Real dark places (under a box without a bottom face,
    behind furniture against a wall, a slit above a luminaire) are regions of many
    texels and stay hidden whole."""
    c = np.asarray(covered, dtype=bool)
    zero = c & (np.asarray(half_a) == 0) & (np.asarray(half_b) == 0)
    lit = c & ~zero
    core = zero & (_box_count(lit, k) == 0)
    return zero & (_box_count(core, k) > 0)


def rasterize_uv(uv_triangles, width, height):
    """Which triangle covers each texel centre of a ``width`` x ``height`` image, with the
    barycentric coordinates there (pure numpy; for the benchmark's texel bookkeeping).

    ``uv_triangles``: (T, 3, 2) UV corners. Texel (x, y) has its centre at UV
    ((x + 0.5) / W, (y + 0.5) / H), row y = 0 at v = 0 (Blender's Image.pixels). A centre
    on an edge counts as inside (both triangles of an edge may claim it; the later one
    keeps it), degenerate triangles cover nothing. Returns (tri (H, W) int64, -1 where no
    triangle covers the centre; bary (H, W, 3) float64, 0 there)."""
    uv = np.asarray(uv_triangles, dtype=np.float64).reshape(-1, 3, 2)
    tri_map = np.full((height, width), -1, dtype=np.int64)
    bary_map = np.zeros((height, width, 3), dtype=np.float64)
    if uv.shape[0] == 0:
        return tri_map, bary_map
    q = uv * np.array([width, height], dtype=np.float64) - 0.5  # texel centres at integers
    x0 = np.ceil(q[:, :, 0].min(axis=1) - 1e-9).astype(np.int64)
    x1 = np.floor(q[:, :, 0].max(axis=1) + 1e-9).astype(np.int64)
    y0 = np.ceil(q[:, :, 1].min(axis=1) - 1e-9).astype(np.int64)
    y1 = np.floor(q[:, :, 1].max(axis=1) + 1e-9).astype(np.int64)
    x0, y0 = np.maximum(x0, 0), np.maximum(y0, 0)
    x1, y1 = np.minimum(x1, width - 1), np.minimum(y1, height - 1)
    bw, bh = x1 - x0 + 1, y1 - y0 + 1
    a, b, c = q[:, 0], q[:, 1], q[:, 2]
    det = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    live = (bw > 0) & (bh > 0) & (np.abs(det) > 1e-14)
    # Bucket the triangles by their bounding box, rounded up to powers of two, so each
    # bucket tests one (n, h, w) block of candidate centres at once.
    def pow2(n):
        return 1 << (int(n) - 1).bit_length()
    keys = {}
    for t in np.nonzero(live)[0]:
        keys.setdefault((pow2(bh[t]), pow2(bw[t])), []).append(t)
    for (kh, kw), tris in sorted(keys.items()):
        tris = np.array(tris)
        per_chunk = max(1, (1 << 21) // (kh * kw))
        gy, gx = np.mgrid[0:kh, 0:kw]
        for start in range(0, len(tris), per_chunk):
            t = tris[start:start + per_chunk]
            px = x0[t, None, None] + gx[None]
            py = y0[t, None, None] + gy[None]
            ok = (px <= x1[t, None, None]) & (py <= y1[t, None, None])
            ax, ay = a[t, 0, None, None], a[t, 1, None, None]
            bx, by = b[t, 0, None, None], b[t, 1, None, None]
            cx, cy = c[t, 0, None, None], c[t, 1, None, None]
            d = det[t, None, None]
            l1 = ((by - cy) * (px - cx) + (cx - bx) * (py - cy)) / d
            l2 = ((cy - ay) * (px - cx) + (ax - cx) * (py - cy)) / d
            l3 = 1.0 - l1 - l2
            eps = -1e-9
            ok &= (l1 >= eps) & (l2 >= eps) & (l3 >= eps)
            n, yy, xx = np.nonzero(ok)
            tri_map[py[n, yy, xx], px[n, yy, xx]] = t[n]
            bary_map[py[n, yy, xx], px[n, yy, xx]] = np.stack(
                [l1[n, yy, xx], l2[n, yy, xx], l3[n, yy, xx]], axis=1)
    return tri_map, bary_map


def surface_errors(result, reference, labels, compared, half_a=None, half_b=None):
    """The relative RMSE per surface: {label: rel RMSE} over the compared texels of each
    label (labels >= 0; -1 is no surface), each with its own mean and, where the two
    half references are given, its own reference noise subtracted. Surfaces without a
    compared texel, or whose reference mean is not positive (an unlit surface), are left
    out."""
    labels = np.asarray(labels)
    compared = np.asarray(compared, dtype=bool)
    out = {}
    for label in np.unique(labels[compared & (labels >= 0)]):
        m = compared & (labels == label)
        ref = np.asarray(reference)[m]
        if ref.size == 0 or not np.mean(ref) > 0:
            continue
        var = None
        if half_a is not None:
            var = reference_noise_var(np.asarray(half_a)[m], np.asarray(half_b)[m])
        out[int(label)] = relative_rmse(np.asarray(result)[m], ref, None, var)
    return out


def max_over_median(values):
    """max / median of the values (a dict's values or a list): how far the worst surface
    is above the typical one. None where there is no value or the median is 0."""
    v = np.asarray(list(values.values()) if isinstance(values, dict) else list(values),
                   dtype=np.float64)
    if v.size == 0:
        return None
    med = float(np.median(v))
    return float(v.max() / med) if med > 0 else None


def convex_hull_2d(points):
    """The convex hull of 2D points, counter-clockwise, without repeated end point
    (Andrew's monotone chain). Fewer than 3 distinct points: those points."""
    pts = sorted(set(map(tuple, np.asarray(points, dtype=np.float64).reshape(-1, 2))))
    if len(pts) < 3:
        return np.array(pts, dtype=np.float64).reshape(-1, 2)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1], dtype=np.float64)


def convex_polygon_distance(points, polygon):
    """Euclidean distance from each 2D point to a convex polygon (counter-clockwise, as
    ``convex_hull_2d`` gives it): 0 inside or on it, else the distance to its nearest
    edge. (N, 2) -> (N,)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    poly = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    if len(poly) == 0:
        return np.full(len(p), np.inf)
    if len(poly) == 1:
        return np.linalg.norm(p - poly[0], axis=1)
    a = poly
    b = np.roll(poly, -1, axis=0)
    e = b - a                                        # (E, 2)
    rel = p[:, None, :] - a[None]                    # (N, E, 2)
    t = np.clip((rel * e[None]).sum(-1) / np.maximum((e * e).sum(-1), 1e-300), 0.0, 1.0)
    nearest = a[None] + t[..., None] * e[None]
    dist = np.linalg.norm(p[:, None, :] - nearest, axis=2).min(axis=1)
    if len(poly) >= 3:
        side = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]  # left of edge >= 0
        dist = np.where((side >= 0).all(axis=1), 0.0, dist)
    return dist


def floor_band_masks(points, footprints, texel_size, band=1.5):
    """Split floor texels by their distance to objects resting on the floor.

    ``points``: (N, 2) floor positions of the texel centres (in the floor's plane);
    ``footprints``: convex polygons (each (K, 2), counter-clockwise) where objects touch
    the floor; ``texel_size``: (N,) or scalar, the world size of a texel there. Returns
    (under, near, outside): boolean (N,) masks, texels whose centre lies in a footprint,
    within ``band`` texels of one (not in it), and the rest."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    size = np.broadcast_to(np.asarray(texel_size, dtype=np.float64), (len(p),))
    dist = np.full(len(p), np.inf)
    for poly in footprints:
        dist = np.minimum(dist, convex_polygon_distance(p, poly))
    under = dist <= 0.0
    near = ~under & (dist < band * size)
    return under, near, ~under & ~near


def linear_time_fit(samples, seconds):
    """Least-squares fit seconds = t0 + k * samples (a fixed-sample Cycles bake: scene sync
    and setup, then a cost per sample). Returns (t0, k)."""
    s = np.asarray(samples, dtype=np.float64)
    t = np.asarray(seconds, dtype=np.float64)
    if s.size < 2 or np.ptp(s) == 0:
        raise ValueError("need two different sample counts")
    k, t0 = np.polyfit(s, t, 1)
    return float(t0), float(k)


def equal_count_ratios(errors_a, errors_b):
    """{count: errors_a[count] / errors_b[count]} at the counts both have (e.g. photons),
    skipping a zero or missing denominator."""
    return {n: float(errors_a[n]) / float(errors_b[n]) for n in sorted(errors_a)
            if n in errors_b and errors_b[n] is not None and errors_a[n] is not None
            and errors_b[n] > 0}


def log_error_axes(ax, title, xlabel, ylabel):
    """The error-against-time plots' axes: log-log, titled, labelled, gridded, legend."""
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def save_grid(fig, axes, used, path, dpi):
    """Hide the unused panels of a plot grid, lay it out, save it and close it."""
    import matplotlib.pyplot as plt
    for ax in axes.ravel()[used:]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
