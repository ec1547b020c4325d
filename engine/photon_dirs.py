"""Photon directions per texel (the paper's ``photondir`` texture) with section 6's
luminance-proportional resampling, as K weighted reservoirs per texel (issue 11).

Every photon hit i binned into a texel is given one of the texel's K reservoirs (a
uniform random slot). Each reservoir keeps ONE of its hits, hit i with probability
L(Phi_i) / sum_l L(Phi_l) over the reservoir's hits, and that hit's power scaled to
sum_l L(Phi_l) / L(Phi_i): the kept photon carries the reservoir's whole luminance,
so the K reservoirs together keep the texel's total power exactly (in luminance; each
channel is kept in expectation), and any statistic g of the kept directions is
unbiased: E[sum_k W_k chroma_k g(w_k)] = sum_i Phi_i g(w_i).

The pick is an exponential race (Efraimidis-Spirakis with one item): hit i draws
e_i = X_i / L(Phi_i), X_i ~ Exp(1), and the reservoir keeps the hit with the smallest
e. P(i smallest) = L_i / sum L exactly. Two reservoirs merge by keeping the smaller key
and summing the weights: the same as picking between them with probability in
proportion to their weight sums (the smaller of Exp(W_a) and Exp(W_b) races is a's with
probability W_a / (W_a + W_b)), and associative, so chunks, processes and rounds merge
to the same reservoir whatever their grouping. The X_i come from a generator keyed by
the chunk (``chunk_rng``), apart from the photons' own stream, so collecting directions
changes no photon path: the flux maps stay bit-identical to a bake without them.

What is stored per reservoir: the key e (float64, inf = empty), the weight W = sum L
(float64, summed in chunk order like the flux maps: bit-identical for any process
count), the kept hit's chroma Phi_i / L(Phi_i) (float32 rgb) and its incoming
direction (float32, unit, pointing from the surface towards where the photon came
from). The resampled photon's power is chroma * W. Memory: 40 bytes x K per texel
(``reservoirs_for``: at most 168 MiB for a bake, K = 16 up to 512^2, 4 from 1024^2);
only bakes that need directions collect them. This module never imports bpy.
"""
from dataclasses import dataclass

import numpy as np

from .lights import LUMINANCE

RESERVOIRS = 4  # K per texel where none is named (tests, reduce's default)
# A bake keeps as many reservoirs per texel as fit SLOT_BUDGET slots over all its images
# (40 bytes each: 168 MiB), between RESERVOIRS and MAX_RESERVOIRS: 16 up to 512^2, 4 at
# 1024^2. More reservoirs lower the lobe's resampling noise (README, Specular (View)):
# the Cornell box's metallic floor against Cycles, 65 % RMSE with 4, 38 % with 16.
MAX_RESERVOIRS = 16
SLOT_BUDGET = 1 << 22
_TAG = 1 << 21  # spawn-key tag of the reservoir generators (photons: (k,) / (k, round))


def reservoirs_for(texels):
    """K for a bake of ``texels`` lightmap texels in all (see SLOT_BUDGET)."""
    return int(max(RESERVOIRS, min(MAX_RESERVOIRS, SLOT_BUDGET // max(int(texels), 1))))


def chunk_rng(seed, chunk, round_index=0):
    """The reservoirs' generator for chunk ``chunk`` of round ``round_index``."""
    return np.random.default_rng(np.random.SeedSequence(
        int(seed), spawn_key=(_TAG, int(chunk), int(round_index))))


def _luminance(flux):
    lum = flux[:, 0] * LUMINANCE[0]  # no matrix product: no BLAS threads in the workers
    lum += flux[:, 1] * LUMINANCE[1]
    lum += flux[:, 2] * LUMINANCE[2]
    return lum


@dataclass
class DirectionMaps:
    """K reservoirs per texel of one image, arrays (H, W, K[, 3])."""
    key: np.ndarray
    weight: np.ndarray
    chroma: np.ndarray
    direction: np.ndarray

    @classmethod
    def empty(cls, width, height, k=RESERVOIRS):
        h, w = int(height), int(width)
        return cls(key=np.full((h, w, k), np.inf), weight=np.zeros((h, w, k)),
                   chroma=np.zeros((h, w, k, 3), np.float32),
                   direction=np.zeros((h, w, k, 3), np.float32))

    @property
    def reservoirs(self):
        return self.key.shape[2]

    def power(self):
        """(H, W, K, 3) float64 watts: each kept photon's power, chroma x W."""
        return self.chroma.astype(np.float64) * self.weight[..., None]

    def merge(self, texel_slot, key, weight, chroma, direction):
        """Add one chunk's reservoirs (``reduce``: unique flat indices texel * K + slot)."""
        flat_w = self.weight.reshape(-1)
        flat_k = self.key.reshape(-1)
        flat_w[texel_slot] += weight
        better = key < flat_k[texel_slot]
        sel = texel_slot[better]
        flat_k[sel] = key[better]
        self.chroma.reshape(-1, 3)[sel] = chroma[better]
        self.direction.reshape(-1, 3)[sel] = direction[better]

    def merge_maps(self, other):
        """Merge a whole DirectionMaps (another round, scaled alike beforehand)."""
        idx = np.flatnonzero(other.weight.reshape(-1) > 0)
        self.merge(idx, other.key.reshape(-1)[idx], other.weight.reshape(-1)[idx],
                   other.chroma.reshape(-1, 3)[idx], other.direction.reshape(-1, 3)[idx])
        return self

    def scaled(self, factor):
        """Every photon's power times ``factor`` > 0 (rounds are photon-weighted): the
        weights scale by it and the race keys by its inverse, as if every hit had
        carried factor x its power."""
        f = float(factor)
        return DirectionMaps(key=self.key / f, weight=self.weight * f,
                             chroma=self.chroma, direction=self.direction)


def reduce(texel, flux, direction, rng, k=RESERVOIRS):
    """One chunk's hits on one image, reduced to their reservoirs: (texel_slot, key,
    weight, chroma, direction), one row per non-empty reservoir, sorted by texel_slot.
    texel (n,) flat texel indices, flux (n, 3), direction (n, 3) unit incoming."""
    texel = np.asarray(texel, dtype=np.int64)
    flux = np.asarray(flux, dtype=np.float64).reshape(-1, 3)
    n = texel.shape[0]
    slot = rng.integers(0, k, size=n) if k > 1 else np.zeros(n, np.int64)
    x = rng.standard_exponential(size=n)
    lum = _luminance(flux)
    keep = lum > 0
    if not keep.all():
        texel, flux, slot, x, lum = texel[keep], flux[keep], slot[keep], x[keep], lum[keep]
        direction = np.asarray(direction)[keep]
    idx = texel * k + slot
    race = x / lum
    # Per reservoir the hit with the smallest race key (ties: the earlier hit).
    order = np.lexsort((race, idx))
    idx_sorted = idx[order]
    first = np.ones(order.size, dtype=bool)
    first[1:] = idx_sorted[1:] != idx_sorted[:-1]
    winners = order[first]
    uniq = idx_sorted[first]
    # Weight sums per reservoir, in hit order within the chunk (float64).
    inverse = np.cumsum(first) - 1
    weight = np.bincount(inverse, weights=lum[order], minlength=uniq.size)
    chroma = (flux[winners] / lum[winners, None]).astype(np.float32)
    return uniq, race[winners], weight, chroma, np.asarray(direction, np.float32)[winners]


class ChunkSink:
    """Collects one chunk's hits at the deposit site of ``photon_tracing._trace_chunk``
    (image, texel, flux, incoming direction) and reduces them at the end of the chunk."""

    def __init__(self, rng, k=RESERVOIRS):
        self.rng, self.k, self.parts = rng, k, {}

    def append(self, image, texel, flux, direction):
        self.parts.setdefault(int(image), []).append((texel, flux, direction))

    def packed(self):
        """[(image, texel_slot, key, weight, chroma, direction)] in image order; the hits
        of each image concatenated in the order they were deposited."""
        out = []
        for ii in sorted(self.parts):
            parts = self.parts[ii]
            texel = np.concatenate([p[0] for p in parts])
            flux = np.concatenate([p[1] for p in parts])
            direction = np.concatenate([p[2] for p in parts])
            out.append((ii,) + reduce(texel, flux, direction, self.rng, self.k))
        return out


def merge_rounds(old, new, before, n):
    """A progressive bake's direction maps after a round (``progressive.merge_flux``):
    the ``before`` photons' reservoirs scaled by before / after, the round's ``n`` by
    n / after, then merged."""
    if old is None or before == 0:
        return new
    if new is None:
        return old
    after = before + n
    return [a.scaled(before / after).merge_maps(b.scaled(n / after))
            for a, b in zip(old, new)]
