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
around it that are valid and of the triangle's own internal chart (weights renormalised),
or, where none of the four is, the nearest such texel within ``FALLBACK_TEXELS``; a user
texel with none (it lies under a box, as its internal texels do) is invalid and filled
by the user layout's dilation.

The noise figure is carried the same way: the two photon halves (or their denoised
versions) are resampled with the same weights and compared on the user's texels, so it
is the noise of what is delivered (a bilinear mix of independent texels is a little
quieter than one texel, and the figure says so).
"""
from dataclasses import dataclass

import numpy as np

FALLBACK_TEXELS = 2.0  # internal texels a user texel's sample may lie from its chart's
DENSITY_SLACK = 0.03  # internal density this much under the user's is taken as equal
PACK_TRIES = 4        # xatlas packs at most, looking for the internal side


def fragmented(surface_id):
    """Whether ``AUTO`` would leave this layout to the kernel: the chart of the median
    texel is smaller than the denoiser needs (``denoise.charts_fit``)."""
    from . import denoise

    return bool((np.asarray(surface_id) > 0).any()) and not denoise.charts_fit(surface_id)


def internal_side(user_uvs, internal_uvs, resolution, side):
    """(whether an internal atlas of ``side`` with ``internal_uvs`` has a texel density
    at least the user layout's, the side to try next). The density is UV area x side^2
    over the same world area, so the next side is ``side`` scaled by sqrt(user density
    / this density), rounded up to 8 texels; xatlas fills a larger atlas a little more
    fully (its padding is in texels), so the caller tries a few sides and keeps the
    smallest that is dense enough."""
    need = _uv_area(user_uvs) * float(resolution) ** 2
    have = _uv_area(internal_uvs) * float(side) ** 2
    nxt = int(np.ceil(side * np.sqrt(need / max(have, 1e-30)) / 8.0)) * 8
    return have >= need * (1.0 - DENSITY_SLACK), max(nxt, int(resolution))


def _uv_area(uvs):
    total = 0.0
    for uv in uvs:
        uv = np.asarray(uv, np.float64).reshape(-1, 3, 2)
        e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        total += 0.5 * float(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum())
    return total


@dataclass
class Layout:
    """The user's layout of one lightmap image (see the module docstring)."""
    maps: object         # texel_maps.TexelMaps of the user's UVs (island ids)
    uvs: list            # per record (T, 3, 2) the user's corner UVs
    chart_ids: list      # per record (T,) the user's island ids
    triangle: np.ndarray  # (H, W) int: the internal triangle each texel samples, -1 none
    point: np.ndarray    # (H, W, 2) its internal texel coordinates (x, y)
    internal_size: tuple  # (width, height) of the internal atlas
    index: np.ndarray = None   # (H, W, 4) flat internal texel indices (``settle``)
    weight: np.ndarray = None  # (H, W, 4) their weights, summing to 1 where valid
    valid: np.ndarray = None   # (H, W) bool: user texels with a valid internal source
    chart: np.ndarray = None   # (H, W) the internal chart each user texel samples

    def settle(self, internal_sid, internal_valid, tri_chart):
        """The bilinear weights over the internal texels that are valid and of the
        sampled triangle's chart (``internal_valid`` is known after the invalid-texel
        test; computed once)."""
        h, w = internal_sid.shape
        ok_int = internal_sid > 0
        if internal_valid is not None:
            ok_int &= internal_valid
        has = self.triangle >= 0
        chart = np.where(has, tri_chart[np.maximum(self.triangle, 0)], 0)
        x, y = self.point[..., 0] - 0.5, self.point[..., 1] - 0.5
        x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        fx, fy = x - x0, y - y0
        xs = np.stack([x0, x0 + 1, x0, x0 + 1], axis=-1)
        ys = np.stack([y0, y0, y0 + 1, y0 + 1], axis=-1)
        wt = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=-1)
        inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
        index = np.clip(ys, 0, h - 1) * w + np.clip(xs, 0, w - 1)
        good = inside & ok_int.reshape(-1)[index] & \
            (internal_sid.reshape(-1)[index] == chart[..., None]) & has[..., None]
        wt = np.where(good, wt, 0.0)
        total = wt.sum(axis=-1)
        # Weights of a few 1e-9 (a sample on a texel's edge) would amplify nothing
        # but are not a source either: the nearest texel takes those.
        lone = has & (total <= 1e-6)
        wt = np.divide(wt, total[..., None], out=np.zeros_like(wt), where=total[..., None] > 1e-6)
        valid = has & ~lone
        # The nearest valid texel of the same chart (a sample just past its chart's
        # edge, between two texel centres that are outside it).
        if lone.any():
            ly, lx = np.nonzero(lone)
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
                    take = inb & ok_int.reshape(-1)[q] & \
                        (internal_sid.reshape(-1)[q] == chart[ly, lx]) & \
                        (d <= FALLBACK_TEXELS) & (d < best)
                    best = np.where(take, d, best)
                    best_index = np.where(take, q, best_index)
            found = np.isfinite(best)
            index[ly[found], lx[found]] = best_index[found, None]
            wt[ly[found], lx[found]] = np.array([1.0, 0.0, 0.0, 0.0])
            valid[ly[found], lx[found]] = True
        self.index, self.weight, self.valid, self.chart = index, wt, valid, chart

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
        charts, sizes]) of internal texels, resampled to the user's: where only some
        internal charts were measured, a user texel is measured where its internal
        chart was, and the sizes count the user texels of every internal chart."""
        level, d_a, d_b, mask = (self.apply(group[0]), self.apply(group[1]),
                                 self.apply(group[2]), self.noise_mask())
        if len(group) <= 4:
            return level, d_a, d_b, mask
        picked = np.unique(np.asarray(group[4])[np.asarray(group[4]) > 0])
        some = np.isin(self.chart, picked)
        sizes = np.bincount(np.where(mask, self.chart, 0).ravel(),
                            minlength=len(group[5]))
        return level, d_a, d_b, mask & some, np.where(mask & some, self.chart, 0), sizes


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
