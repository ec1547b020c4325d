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
