"""Lightmap finishing: irradiance to the stored quantity E/pi, and chart dilation.

The gather gives E (W/m^2) on texels covered by a chart. Blender samples the lightmap
bilinearly, so texels just outside a chart's edge are read too; ``dilate`` grows every
chart outward, one texel per round, so those reads see the chart's own values. A gap
texel takes values from ONE chart only (the smallest surface id among its filled
neighbours): charts never bleed into each other.
"""
import math

import numpy as np

# The 8-neighbourhood, as (dy, dx).
_NEIGHBOURS = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0))


def _shifted(array, dy, dx, fill):
    """array[y + dy, x + dx] at (y, x), ``fill`` outside the image (no wrap-around)."""
    height, width = array.shape[:2]
    out = np.full_like(array, fill)
    ys, yd = slice(max(0, dy), height + min(0, dy)), slice(max(0, -dy), height + min(0, -dy))
    xs, xd = slice(max(0, dx), width + min(0, dx)), slice(max(0, -dx), width + min(0, -dx))
    out[yd, xd] = array[ys, xs]
    return out


def dilate(values, surface_id, iterations, in_place=False):
    """Grow charts into empty texels (surface_id 0), ``iterations`` rounds.

    Each round, an empty texel with filled 8-neighbours takes the mean of those that
    belong to the smallest surface id among them, and joins that chart. A round only
    reads texels filled before it. Returns (new_values, new_surface_id); the inputs are
    not modified (``in_place``: float ``values`` are grown where they are) and covered
    texels keep their values exactly.
    """
    values = np.array(values, dtype=np.float64 if values.dtype.kind != "f" else values.dtype,
                      copy=not (in_place and values.dtype.kind == "f"))
    squeeze = values.ndim == 2
    if squeeze:
        values = values[..., None]
    sid = np.array(surface_id, dtype=np.int64)
    if sid.shape != values.shape[:2]:
        raise ValueError(f"surface_id {sid.shape} does not match values {values.shape}")
    height, width = sid.shape
    never = np.iinfo(np.int64).max  # "no filled neighbour" in the minimum
    for _ in range(int(iterations)):
        filled = sid != 0
        if filled.all():
            break
        # Only the empty texels next to a filled one can grow: work on that band (a
        # chart's outline), not on the whole image, every round.
        near = np.zeros_like(filled)
        for dy, dx in _NEIGHBOURS:
            near |= _shifted(filled, dy, dx, False)
        ys, xs = np.nonzero(near & ~filled)
        if not ys.size:
            break
        neighbour_ids = []
        for dy, dx in _NEIGHBOURS:
            ny, nx = ys + dy, xs + dx
            inside = (ny >= 0) & (ny < height) & (nx >= 0) & (nx < width)
            ny, nx = np.clip(ny, 0, height - 1), np.clip(nx, 0, width - 1)
            neighbour_ids.append((np.where(inside, sid[ny, nx], 0), ny, nx))
        chosen = np.full(ys.shape, never)
        for ids, _, _ in neighbour_ids:
            chosen = np.where(ids > 0, np.minimum(chosen, ids), chosen)
        total = np.zeros((ys.size,) + values.shape[2:], dtype=np.float64)
        count = np.zeros(ys.shape, dtype=np.int64)
        for ids, ny, nx in neighbour_ids:
            match = ids == chosen
            total[match] += values[ny[match], nx[match]]
            count[match] += 1
        values[ys, xs] = (total / count[:, None]).astype(values.dtype)
        sid[ys, xs] = chosen
    if squeeze:
        values = values[..., 0]
    return values, sid.astype(np.asarray(surface_id).dtype)


def finish(irradiance, surface_id, dilate_texels):
    """The image to store: (H, W, 4) float32, rgb = E / pi dilated by ``dilate_texels``
    rounds, alpha = 1 everywhere; texels no chart reaches have rgb 0."""
    irradiance = np.asarray(irradiance, dtype=np.float64)
    radiance = irradiance / math.pi  # Cycles' DIFFUSE bake stores E/pi
    radiance[np.asarray(surface_id) == 0] = 0.0
    # In place, and no whole-image temporaries: at 1352^2 each costs more in fresh
    # memory than the arithmetic.
    radiance, grown = dilate(radiance, surface_id, dilate_texels, in_place=True)
    out = np.empty(irradiance.shape[:2] + (4,), dtype=np.float32)
    out[..., :3] = radiance
    out[grown == 0, :3] = 0.0
    out[..., 3] = 1.0
    return out
