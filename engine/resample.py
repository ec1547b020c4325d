"""A user's fragmented UV layout baked in an internal atlas, then resampled (issue 9).

Blender's Lightmap Pack gives every face its own island of ~15 texels: too small for the
denoiser (``denoise.charts_fit``), so ``AUTO`` would leave such a layout to the kernel,
which is noisier than the generated atlas denoised (README, "Choices"). Here the bake
runs in an internal xatlas atlas of the same meshes (never written to the file), and the
finished (denoised, undilated) irradiance is resampled into the user's layout texel by
texel; dilation and writing are the user layout's, as for any bake.

``Layout`` holds the user's side of one lightmap image: its texel maps, UVs and islands,
and per user texel the internal triangle it samples (the owner triangle of the texel,
rasterised with triangle ids) and the mean barycentric of that triangle's samples in the
texel (rasterised one-hot corners). The internal point is the same barycentric mix of
the triangle's internal corner UVs; its value is the bilinear mix of the internal texels
around it that are valid, of the triangle's own internal chart and inside it (weights
renormalised), or the nearest such texel within ``FALLBACK_TEXELS``, then the same over
the chart's edge texels (``Layout.settle``); a user texel with none (it lies under a
box, as its internal texels do) is invalid and filled by the user layout's dilation.

The noise figure is carried the same way: the two photon halves (or their denoised
versions) are resampled with the same weights and compared on the user's texels, so it
is the noise of what is delivered (a bilinear mix of independent texels is a little
quieter than one texel, and the figure says so).
"""
from dataclasses import dataclass

import numpy as np

FALLBACK_TEXELS = 2.0  # internal texels a user texel's sample may lie from its chart's
# The internal atlas is the generated one at the user's resolution (the texel density
# of a GENERATE bake), not as dense as the user's layout: on the closed sphere's
# Lightmap Pack layout, whose islands cover 2.4x the texels of the generated atlas, an
# internal atlas as dense (208^2 for 128^2) spread the photons over 2.8x the texels and
# the denoiser, short of photons per texel, erred 2.3x the generated atlas at 100k
# photons (4.9 % against 2.1 %; README "Choices").


# A compact user layout (islands that fit the denoiser, but packed denser than the
# internal atlas would be) is baked in the internal atlas too while the photons are
# scarce: below SCARCE_PHOTONS_PER_TEXEL photons per user texel (a PHOTONS bake, whose
# count is known before the trace). Measured on the Cornell box's Lightmap Pack layout
# at 336^2 (96,782 texels, 1.84x the generated atlas's), error over the generated
# atlas's at equal photons (README "Lightmap Pack resampled"): resampled 1.12 / 1.14 /
# 1.19 / 1.22 / 1.23 / 1.26 / 1.31 from 10k to 10M photons, in its own layout 1.38 /
# 1.34 / 1.15 / 1.43 / 1.34 / 1.25 / 1.19: the coarser internal atlas wins while the
# noise dominates (up to 1M photons, ~10 per texel) and loses its detail beyond (10M,
# ~100 per texel); the two meet at 3M (~31). 20: between.
SCARCE_PHOTONS_PER_TEXEL = 20.0
# ... tried only on meshes of up to this many triangles, where xatlas is quick (the
# Cornell box: 0.3 s here; the Modern Hall's 31k triangles at 512^2: 0.6 s), for a gain
# of ~1.2x in error: over a scanned mesh it is not (the room with the 69k-triangle
# Stanford bunny: 111 s), nor over the Grey & White Room's 143k (6-10 s a run).
TRY_TRIANGLES = 40_000
# ... and kept where the internal atlas covers at most this share of the user's texels
# (1.12x fewer noise at equal photons, or more): nearer 1 the resampling's own
# interpolation is not worth it.
COARSER = 0.8


def scarce(photons, texels):
    """Whether ``photons`` spread over a user layout's ``texels`` (covered texels of all
    its images) are few enough that the internal atlas, when it is coarser, is the
    better estimator (SCARCE_PHOTONS_PER_TEXEL)."""
    return texels > 0 and float(photons) < SCARCE_PHOTONS_PER_TEXEL * float(texels)


def fragmented(surface_id):
    """Whether ``AUTO`` would leave this layout to the kernel: the chart of the median
    texel is smaller than the denoiser needs (``denoise.charts_fit``)."""
    from . import denoise

    return bool((np.asarray(surface_id) > 0).any()) and not denoise.charts_fit(surface_id)


@dataclass
class Layout:
    """The user's layout of one lightmap image (see the module docstring)."""
    maps: object         # texel_maps.TexelMaps of the user's UVs (island ids)
    uvs: list            # per record (T, 3, 2) the user's corner UVs
    chart_ids: list      # per record (T,) the user's island ids
    triangle: np.ndarray  # (H, W) int: the internal triangle each texel samples, -1 none
    point: np.ndarray    # (H, W, 2) its internal texel coordinates (x, y)
    index: np.ndarray = None   # (H, W, 4) flat internal texel indices (``settle``)
    weight: np.ndarray = None  # (H, W, 4) their weights, summing to 1 where valid
    valid: np.ndarray = None   # (H, W) bool: user texels with a valid internal source
    chart: np.ndarray = None   # (H, W) the internal chart each user texel samples

    def settle(self, internal_sid, internal_valid, tri_chart, internal_coverage=None):
        """The sources of every user texel, among the internal texels that are valid
        and of the sampled triangle's chart: the bilinear weights over those of the
        four around the point that lie inside their chart (whole, and their eight
        neighbours of the chart too), renormalised; else the nearest such texel within
        ``FALLBACK_TEXELS``; else the same over the whole texels, then over any. The
        texels at a chart's edge are the worst of a denoised lightmap (those cut by
        the edge, ``internal_coverage`` < 1, hold the photons of their small part only,
        and the filter sees the chart end there): on the closed sphere at 100k photons
        they err 20 % where the chart's inner texels err 2.5 % (README "Choices").
        ``internal_valid`` is known after the invalid-texel test; computed once."""
        h, w = internal_sid.shape
        ok = internal_sid > 0
        if internal_valid is not None:
            ok = ok & internal_valid
        whole = ok if internal_coverage is None else ok & (internal_coverage >= 0.999)
        inner = whole & _surrounded(internal_sid)
        has = self.triangle >= 0
        chart = np.where(has, tri_chart[np.maximum(self.triangle, 0)], 0)
        x, y = self.point[..., 0] - 0.5, self.point[..., 1] - 0.5
        x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        fx, fy = x - x0, y - y0
        xs = np.stack([x0, x0 + 1, x0, x0 + 1], axis=-1)
        ys = np.stack([y0, y0, y0 + 1, y0 + 1], axis=-1)
        bilinear = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy],
                            axis=-1)
        inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h) & has[..., None]
        index = np.clip(ys, 0, h - 1) * w + np.clip(xs, 0, w - 1)
        mine = inside & (internal_sid.reshape(-1)[index] == chart[..., None])
        wt = np.zeros_like(bilinear)
        valid = np.zeros(has.shape, dtype=bool)
        for source in (inner, whole, ok):
            good = mine & source.reshape(-1)[index] & ~valid[..., None]
            part = np.where(good, bilinear, 0.0)
            total = part.sum(axis=-1)
            take = total > 0
            wt[take] = part[take] / total[take, None]
            valid |= take
            ly, lx = np.nonzero(has & ~valid)
            q, found = self._nearest(ly, lx, source, internal_sid, chart)
            index[ly[found], lx[found]] = q[found, None]
            wt[ly[found], lx[found]] = np.array([1.0, 0.0, 0.0, 0.0])
            valid[ly[found], lx[found]] = True
        self.index, self.weight, self.valid, self.chart = index, wt, valid, chart

    def _nearest(self, ly, lx, source, internal_sid, chart):
        """For the user texels (ly, lx): the flat index of the nearest internal texel
        of ``source`` and of their chart within ``FALLBACK_TEXELS`` of their point, and
        whether there is one."""
        h, w = internal_sid.shape
        px, py = self.point[ly, lx, 0], self.point[ly, lx, 1]
        best = np.full(ly.size, np.inf)
        best_index = np.zeros(ly.size, np.int64)
        reach = int(np.ceil(FALLBACK_TEXELS))
        cx, cy = np.floor(px).astype(np.int64), np.floor(py).astype(np.int64)
        for dy in range(-reach, reach + 1):
            for dx in range(-reach, reach + 1):
                qx, qy = cx + dx, cy + dy
                inb = (qx >= 0) & (qx < w) & (qy >= 0) & (qy < h)
                q = np.clip(qy, 0, h - 1) * w + np.clip(qx, 0, w - 1)
                d = np.hypot(qx + 0.5 - px, qy + 0.5 - py)
                take = inb & source.reshape(-1)[q] & \
                    (internal_sid.reshape(-1)[q] == chart[ly, lx]) & \
                    (d <= FALLBACK_TEXELS) & (d < best)
                best = np.where(take, d, best)
                best_index = np.where(take, q, best_index)
        return best_index, np.isfinite(best)

    def apply(self, values):
        """Internal (h, w, ...) values at the user's texels (H, W, ...); 0 where a user
        texel has no valid source."""
        values = np.asarray(values)
        flat = values.reshape((-1,) + values.shape[2:]).astype(np.float64)
        got = flat[self.index]  # (H, W, 4, ...)
        wt = self.weight.reshape(self.weight.shape + (1,) * (values.ndim - 2))
        out = (got * wt).sum(axis=2)
        out[~self.valid] = 0.0
        return out

    def noise_mask(self):
        """The user texels the noise figure measures: whole, with a valid source."""
        return (self.maps.surface_id > 0) & (self.maps.coverage >= 0.999) & self.valid

    def noise_group(self, group):
        """One image's tuple for ``noise.relative_noise_rms`` (level, D_A, D_B, mask[,
        charts, sizes] or [, cells, odds, population, draws]) of internal texels,
        resampled to the user's: where only some internal charts (cells) were measured,
        a user texel is measured where its internal chart (cell) was, and the sizes
        count the user texels of every internal chart."""
        level, d_a, d_b, mask = (self.apply(group[0]), self.apply(group[1]),
                                 self.apply(group[2]), self.noise_mask())
        if len(group) <= 4:
            return level, d_a, d_b, mask
        if len(group) > 6:
            # Drawn cells (denoise.noise_cells): a user texel is of the cell of its
            # main source, and measured where that cell was drawn (its other sources
            # lie within a texel of it: the denoised ring around every drawn cell).
            main = np.take_along_axis(self.index, np.argmax(self.weight, axis=-1)[..., None],
                                      axis=-1)[..., 0]
            units = np.where(self.valid, np.asarray(group[4]).reshape(-1)[main], 0)
            drawn = mask & np.isin(units, group[7])
            return level, d_a, d_b, drawn, units, group[5], mask, group[7]
        picked = np.unique(np.asarray(group[4])[np.asarray(group[4]) > 0])
        some = np.isin(self.chart, picked)
        sizes = np.bincount(np.where(mask, self.chart, 0).ravel(),
                            minlength=len(group[5]))
        return level, d_a, d_b, mask & some, np.where(mask & some, self.chart, 0), sizes


def _surrounded(surface_id):
    """Texels whose eight neighbours belong to their own chart."""
    sid = np.asarray(surface_id)
    h, w = sid.shape
    pad = np.pad(sid, 1)
    out = sid > 0
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            out &= pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] == sid
    return out


def sample_points(user_uvs, internal_uvs, user_res, internal_res):
    """Per user texel the internal triangle it samples and the internal point: the
    user layout rasterised once more with surface id = triangle index + 1 and one-hot
    corner "positions", so each texel gets its owner triangle and the mean barycentric
    of that triangle's samples in it (``texel_maps`` keeps only the owner's)."""
    from ..gpu_passes import texel_maps

    uv = np.concatenate(user_uvs).astype(np.float32)
    t = uv.shape[0]
    corners = np.broadcast_to(np.eye(3), (t, 3, 3))
    normals = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (t, 3, 3))
    maps = texel_maps.rasterize(uv, corners, normals, np.arange(1, t + 1), user_res,
                                user_res)
    triangle = maps.surface_id.astype(np.int64) - 1
    bary = maps.position
    bary = bary / np.maximum(bary.sum(axis=-1, keepdims=True), 1e-12)
    inner = np.concatenate(internal_uvs).astype(np.float64)
    has = triangle >= 0
    point = np.zeros(triangle.shape + (2,))
    point[has] = np.einsum("nk,nkj->nj", bary[has], inner[triangle[has]]) * float(internal_res)
    return triangle, point
