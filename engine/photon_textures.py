"""Photon textures: the per-texel sum of photon flux, in float64.

The photon tracer reports, for every photon hit on a baked surface, the flattened index
``y * W + x`` of the lightmap texel it landed in and the flux it carries. This module
bins those hits into an (H, W, 3) flux map, the "photon texture" the gather filters.

Why float64: a texel of a well-lit wall receives millions of photons. Adding them one by
one in float32 (as an atomic add or an additive blend on the GPU would) stalls once the
running sum is ~2^24 times a single photon's flux and loses energy; ``np.bincount``
adds in float64, whose error stays ~1e-13 relative at those counts.
"""
import numpy as np


def accumulate(texel_index, flux, width, height, out=None):
    """Sum photon flux per texel.

    texel_index: int (n,) flattened ``y * width + x``; entries < 0 are ignored (photons
    that hit surfaces outside this atlas image). flux: (n, 3) watts per photon.
    out: an existing (height, width, 3) float64 map to add into (several tracing
    batches into one image); it is returned. Returns (height, width, 3) float64, row
    y = 0 at v = 0 as in Blender's Image.pixels.
    """
    width = int(width)
    height = int(height)
    count = width * height
    index = np.asarray(texel_index, dtype=np.int64).reshape(-1)
    flux = np.asarray(flux, dtype=np.float64).reshape(-1, 3)
    if index.shape[0] != flux.shape[0]:
        raise ValueError(f"{index.shape[0]} texel indices but {flux.shape[0]} flux rows")
    keep = index >= 0
    if not keep.all():
        index = index[keep]
        flux = flux[keep]
    if index.size and int(index.max()) >= count:
        # An index past the image is an upstream bug (wrong atlas size); binning it
        # would silently grow the array, so refuse.
        raise ValueError(f"texel index {int(index.max())} outside a {width}x{height} image")
    if out is None:
        out = np.zeros((height, width, 3), dtype=np.float64)
    elif out.shape != (height, width, 3) or out.dtype != np.float64:
        raise ValueError(f"out must be ({height}, {width}, 3) float64, got {out.shape} {out.dtype}")
    flat = out.reshape(count, 3)
    for channel in range(3):
        flat[:, channel] += np.bincount(index, weights=flux[:, channel], minlength=count)
    return out
