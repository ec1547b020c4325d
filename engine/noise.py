"""How noisy a bake is, measured from the bake itself, and what it would take to reach a
target: the quality control in the user's terms.

The tracer splits the photons into two independent halves A and B (``TraceResult.flux_a``,
``photons_a``). The gather is linear in the flux, so the baked irradiance is
G = G_A + G_B. With f = n_A / n, G_A / f and G_B / (1 - f) are independent estimates of
the same irradiance, each with the variance of a bake with that share of the photons, so
the variance of G itself is (photon noise is Poisson: variance ~ 1 / photons)

    Var(G) = f (1 - f) E[(G_A / f - G_B / (1 - f))^2]

(with f = 1/2 this is E[(G_A - G_B)^2]: the benchmark's two-half-reference rule). The
estimate is the relative RMSE of the luminance over the baked texels,
sqrt(mean Var) / mean(luminance of the lightmap): the noise part of the error the
benchmark measures against a converged reference. It does not contain the kernel's blur
(the bias part), so it is a lower bound of the true error wherever the lighting bends
within a kernel; the benchmark shows how close it comes (``benchmarks/results``).

The halves are gathered with the numpy estimator at a random sample of at most
``SAMPLE_TEXELS`` interior texels (the full GPU gather is not repeated), at a cost
independent of the resolution. How precise the figure is depends on the kernel more than
on the sample: neighbouring texels share photons, so a lightmap holds fewer independent
samples than texels. Measured on the closed sphere at 128^2 (seeds 0-5, and 18 bakes in
the benchmark): estimate / exact error 0.97-1.03 at N = 1, 0.94-1.11 at N = 3-4, i.e.
~2 % and ~4-5 % one sigma.

``photons_for_noise``: noise ~ photons^-1/2 at a fixed kernel, so reaching ``target``
takes photons * (noise / target)^2.
"""
from dataclasses import dataclass

import numpy as np

from ..gpu_passes import gather as _gather
from ..gpu_passes import surface_gather as _surface_gather
from .lights import LUMINANCE

SAMPLE_TEXELS = 8192
LUMA = _LUMA = LUMINANCE


@dataclass
class NoiseEstimate:
    relative: float  # relative RMSE noise of the lightmap's luminance (0.05 = 5 %)
    texels: int      # texels the estimate was taken at
    # One sigma of ``relative`` from measuring sampled charts only (relative: 0.02 =
    # 2 % of the figure; 0 where every chart was measured, None where a single chart
    # was): relative_noise_rms.
    sampling_error: float = 0.0


def interior_texels(surface_id):
    """Texels whose 8 neighbours lie on the same surface (chart interiors). Chart-edge
    texels gather from fewer neighbours, so they are noisier, and a renderer's bake
    samples their centre where Photon Gather averages their covered part: the benchmark
    compares interiors, and the estimate speaks of the same texels."""
    sid = np.asarray(surface_id)
    h, w = sid.shape
    pad = np.zeros((h + 2, w + 2), dtype=sid.dtype)
    pad[1:-1, 1:-1] = sid
    inside = sid > 0
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            inside &= pad[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx] == sid
    return inside


def estimate(groups, fraction_a, radius, normal_threshold, kernel_shape, seed=0,
             sample=SAMPLE_TEXELS):
    """Relative noise of a bake. ``groups``: per lightmap image a tuple (flux (H, W, 3),
    flux_a (H, W, 3), maps (TexelMaps), irradiance (H, W, 3): the baked lightmap's
    irradiance, direct term included where there is one). ``fraction_a``: n_A / n.
    Returns a NoiseEstimate, or None when there is nothing to measure (no covered texel,
    a black lightmap, or a half without photons)."""
    f = float(fraction_a)
    if not (0.0 < f < 1.0):
        return None
    covered = [np.flatnonzero(interior_texels(g[2].surface_id).ravel()) for g in groups]
    total = int(sum(c.size for c in covered))
    if total == 0:
        return None
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(2 << 20,)))
    if total > sample:
        pick = np.sort(rng.choice(total, size=int(sample), replace=False))
    else:
        pick = np.arange(total)
    var_sum, level_sum, count, start = 0.0, 0.0, 0, 0
    for (flux, flux_a, maps, irradiance), flat in zip(groups, covered):
        mine = pick[(pick >= start) & (pick < start + flat.size)] - start
        start += flat.size
        if not mine.size:
            continue
        ys, xs = np.unravel_index(flat[mine], maps.surface_id.shape)
        both = np.concatenate([np.asarray(flux_a, dtype=np.float64),
                               np.asarray(flux, dtype=np.float64)], axis=-1)
        g = _gather.gather_numpy_at(both, maps.area, maps.surface_id, maps.normal, radius,
                      normal_threshold, kernel_shape, ys, xs)
        g_a, g_b = g[:, :3], g[:, 3:] - g[:, :3]
        diff = (g_a / f - g_b / (1.0 - f)) @ _LUMA
        var_sum += float(np.sum(f * (1.0 - f) * diff ** 2))
        level_sum += float(np.sum(np.asarray(irradiance, dtype=np.float64)[ys, xs] @ _LUMA))
        count += int(mine.size)
    if count == 0 or level_sum <= 0.0:
        return None
    return NoiseEstimate(relative=float(np.sqrt(var_sum / count) / (level_sum / count)),
                         texels=count)


def estimate_from_halves(groups, fraction_a):
    """The same estimate where the gather already gathered half A with the bake's own
    weights (the surface gather: its radius is chosen per texel from all the photons,
    and both halves are gathered with it). ``groups``: per image (luminance of the
    gathered indirect light (H, W), half A's share of it (H, W), luminance of the whole
    lightmap (H, W), bool mask of the texels to measure). G_B = G - G_A.

    The figure is the RMS of each texel's RELATIVE noise, sqrt(mean(Var_i / level_i^2)):
    what the per-texel radius aims at, and what the eye sees as grain. (One relative
    RMSE over the whole lightmap, sqrt(mean Var) / mean level, is dominated by the
    brightest texels: the McGuire Cornell box, whose ceiling holds texels 60x the mean
    next to its light, reads 13 % that way at 3 % noise in every texel.) On a uniform
    lightmap the two are the same."""
    f = float(fraction_a)
    if not (0.0 < f < 1.0):
        return None
    scaled = []
    for g, g_a, level, mask in groups:
        g, g_a = np.asarray(g, np.float64), np.asarray(g_a, np.float64)
        scaled.append((level, g_a / f, (g - g_a) / (1.0 - f), mask))
    return relative_noise_rms(scaled, f)


# A texel's noise is relative to its level, or to DARK_SHARE of its image's mean level
# (over the texels measured) where that is higher: the surface gather aims its relative
# target at the same share (surface_gather.reference_level, of each object's mean).
# Without it a few texels the denoiser leaves near black divide their noise by ~0: a
# 2M-photon bake at 2048^2 per object reported 397 % where its error was 5.5 %.
DARK_SHARE = _surface_gather.DARK_SHARE


def noise_level(level, texels):
    """(H, W): the level each texel's noise is measured against, max(level_i, DARK_SHARE
    x the mean level over ``texels`` (bool (H, W); those with level > 0))."""
    level = np.asarray(level, np.float64)
    use = np.asarray(texels, bool) & (level > 0)
    if not use.any():
        return level
    return np.maximum(level, DARK_SHARE * float(level[use].mean()))


def relative_noise_rms(groups, fraction_a):
    """sqrt(mean(Var_i / L_i^2)) over the masked texels with level > 0, L_i = noise_level:
    the texel's level, floored at DARK_SHARE of the image's mean; Var = f (1 - f)
    (D_A - D_B)^2 the variance of a bake of n photons from two independent ones of f n
    and (1 - f) n photons, each scaled to a whole bake (D_A = A / f, D_B = B / (1 - f)).
    ``groups``: per image (level, D_A, D_B, mask), or one of two forms where only part
    of the image was measured, whose ``sampling_error`` then says how far the figure
    may be from the one over every texel:

    - (level, D_A, D_B, mask, charts, sizes), some charts measured
      (denoise.noise_charts): ``charts`` (H, W) the chart id of each measured texel (0
      elsewhere), ``sizes`` the texels every chart would have been measured at (indexed
      by id). The mean R is a texel-weighted mean of the measured charts' means r_i,
      each r_i = r + e_i with e_i independent of spread s^2 (estimated from the measured
      charts), so R - R_all = sum over measured of x_i e_i (1/X_m - 1/X) - sum over the
      others of x_j e_j / X, whose variance s^2 (sum_m x_i^2 (1/X_m - 1/X)^2 + sum_o
      x_j^2 / X^2) is known from the sizes;
    - (level, D_A, D_B, mask, units, odds, population, draws), cells drawn
      (denoise.noise_cells): ``units`` (H, W) every texel's cell id, ``odds`` per id
      the probability p_c it was drawn with, ``population`` (H, W) the texels the
      figure speaks of (``mask``: those of them measured), ``draws`` the ids drawn
      with replacement. Hansen and Hurwitz's estimate of the image's sum, the mean
      over the draws of y_c / p_c (y_c: the cell's sum), is unbiased whatever the
      odds, and so is its variance, var(y / p) / draws: odds that follow the cells'
      noise only make it small.

    The figure sqrt(R) has half R's relative error. A NoiseEstimate, or None."""
    f = float(fraction_a)
    if not (0.0 < f < 1.0):
        return None
    rel_sum, count = 0.0, 0
    measured, others = [], []  # per chart (sum of squared relative noise, texels)
    cells, population, cell_texels = [], 0, 0  # per image (estimate, its variance)
    for group in groups:
        level, d_a, d_b, mask = group[:4]
        level = np.asarray(level, np.float64)
        mask = np.asarray(mask, bool) & (level > 0)
        # The floor's mean over the texels the figure speaks of: all of them where
        # cells were drawn, not only the drawn ones.
        pop = np.asarray(group[6], bool) & (level > 0) if len(group) > 6 else mask
        floored = noise_level(level, pop)
        diff = np.asarray(d_a, np.float64)[mask] - np.asarray(d_b, np.float64)[mask]
        rel = f * (1.0 - f) * diff ** 2 / floored[mask] ** 2
        if len(group) > 6:
            units, odds = np.asarray(group[4]), np.asarray(group[5], np.float64)
            draws = np.asarray(group[7], np.int64)
            y = np.bincount(units[mask], weights=rel, minlength=odds.size)
            g = y[draws] / odds[draws]  # each draw's estimate of the image's sum
            cells.append((float(g.mean()), None if draws.size < 2 else
                          float(np.var(g, ddof=1)) / draws.size))
            population += int(pop.sum())
            cell_texels += int(mask.sum())
            continue
        rel_sum += float(np.sum(rel))
        count += int(mask.sum())
        if len(group) > 4:
            charts = np.asarray(group[4])[mask]
            sizes = np.asarray(group[5], np.float64)
            y = np.bincount(charts, weights=rel, minlength=sizes.size)
            x = np.bincount(charts, minlength=sizes.size).astype(np.float64)
            seen = x > 0
            seen[0] = False
            measured += list(zip(y[seen], x[seen]))
            rest = ~seen & (sizes > 0)
            rest[0] = False
            others += list(sizes[rest])
    if cells:
        return _cell_estimate(cells, population, rel_sum, count, cell_texels)
    if count == 0:
        return None
    ratio = rel_sum / count
    error = 0.0
    if others and ratio > 0:
        y, x = np.array(measured).T if measured else (np.zeros(0), np.zeros(0))
        x_o = np.asarray(others, np.float64)
        if x.size < 2:
            error = None  # one chart: its spread says nothing of the others
        else:
            spread = float(np.var(y / x, ddof=1))
            big_x = x.sum() + x_o.sum()
            var = spread * (float(np.sum(x ** 2)) * (1.0 / x.sum() - 1.0 / big_x) ** 2
                            + float(np.sum(x_o ** 2)) / big_x ** 2)
            error = float(np.sqrt(var)) / (2.0 * ratio)
    return NoiseEstimate(relative=float(np.sqrt(ratio)), texels=count, sampling_error=error)


def _cell_estimate(cells, population, rel_sum, count, measured):
    """relative_noise_rms's figure where cells were drawn: per image the estimate of its
    sum of squared relative noise and that estimate's variance (None: one draw), over
    ``population`` texels (``measured`` of them denoised), the images measured whole
    adding their exact ``rel_sum`` over ``count`` texels."""
    texels = population + count
    if texels == 0:
        return None
    ratio = (rel_sum + sum(c[0] for c in cells)) / texels
    error = None  # one draw: its spread says nothing of the others
    if ratio > 0 and all(c[1] is not None for c in cells):
        error = float(np.sqrt(sum(c[1] for c in cells))) / texels / (2.0 * ratio)
    return NoiseEstimate(relative=float(np.sqrt(ratio)), texels=count + measured,
                         sampling_error=error)


def photons_for_noise(photons, noise, target):
    """Photons for relative noise ``target`` at the same kernel, from a bake of
    ``photons`` that measured ``noise`` (noise ~ photons^-1/2)."""
    if noise is None or noise <= 0.0 or target <= 0.0:
        return int(photons)
    return int(np.ceil(photons * (float(noise) / float(target)) ** 2))
