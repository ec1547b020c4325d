"""Exact sums of the photon deposits, so that any split of the photon chunks, over the
processes of one machine or the machines of a farm, adds up to the same lightmap, bit
for bit.

Floating-point addition is not associative: ((a + b) + c) + d and (a + b) + (c + d)
differ in the last bits, so per-part float sums cannot be merged into the exact result of
one sequential sum. Here each chunk's per-texel sums (float64, from the chunk's own
deposits in their own order: the same in any process) are turned into fixed-point
integers of 96 bits (two int64 words of ``WORD_BITS``), in a unit that is a power of two
above anything a texel can hold (``unit_exponent``), and the words are added as
integers: associative and commutative, so chunks, parts and partial files combine in any
grouping to the same words. Only the final conversion to float64 rounds (once, the same
way everywhere).

Precision: 2^-96 of the unit, which is under 32 x (max_bounces + 1) x the emitted flux
(its largest channel): ~5e-26 of the emitted flux at the default cap, below float64's
own resolution of one photon's deposit for up to 10^9 photons. Memory: two int64 per
value instead of one float64 (7 values per texel: 112 bytes, 7 MB at 256^2).
"""
import math
import mmap

import numpy as np

WORD_BITS = 48
_MASK = (1 << WORD_BITS) - 1
# Values per texel: flux (rgb), half A's flux (rgb), squared luminance.
FLUX, FLUX_A, FLUX_SQ = slice(0, 3), slice(3, 6), slice(6, 7)
VALUES = 7
MAP_ROWS = 1 << 15  # texels converted per block by PhotonSums.maps


def unit_exponent(bound):
    """The exponent e of the unit 2^e: the smallest power of two >= ``bound`` (the most
    a sum can reach), times 2^4 of headroom (albedo textures brighter than 1)."""
    bound = float(bound)
    if not math.isfinite(bound) or bound <= 0:
        return 0
    return int(math.ceil(math.log2(bound))) + 4


def to_words(values, exponent):
    """float64 ``values`` as (hi, lo) int64 words: values ~ (hi 2^-48 + lo 2^-96) 2^e.
    Exact up to the rounding of lo's last bit (scaling by powers of two, floor and the
    subtraction below are exact in float64)."""
    t = np.asarray(values, dtype=np.float64) * math.ldexp(1.0, WORD_BITS - int(exponent))
    hi = np.floor(t)
    t -= hi
    t *= math.ldexp(1.0, WORD_BITS)
    np.rint(t, out=t)
    return hi.astype(np.int64), t.astype(np.int64)


def from_words(hi, lo, exponent):
    """The float64 value of summed words (carries folded first, so equal sums of words
    convert to equal floats however they were grouped)."""
    hi = np.asarray(hi, dtype=np.int64) + (np.asarray(lo, dtype=np.int64) >> WORD_BITS)
    lo = np.asarray(lo, dtype=np.int64) & _MASK
    e = int(exponent)
    return (hi.astype(np.float64) * math.ldexp(1.0, e - WORD_BITS)
            + lo.astype(np.float64) * math.ldexp(1.0, e - 2 * WORD_BITS))


def reduce_chunk(packed, image_sizes, flux_exp, sq_exp, luminance):
    """One chunk's deposits, packed per image as (image, key, flux (n, 3)) in the order the
    tracer made them (key: the texel index for half A, texel index + W H for half B), as
    per image (texels, hi (m, 7), lo (m, 7)) over the texels the chunk touched: the
    chunk's float64 per-texel sums as words. Each half's float sum runs over its deposits
    in their order (np.bincount), and a texel's flux is half A's sum + half B's: the same
    in any process."""
    out = []
    for i, key, fl in packed:
        if not key.size:
            continue
        w, h = image_sizes[i]
        size = int(w) * int(h)
        key = np.asarray(key, dtype=np.int64)
        if key.min() < 0 or key.max() >= 2 * size:
            raise ValueError(f"texel index outside a {w}x{h} image")
        fl = np.asarray(fl, dtype=np.float64)
        lum = fl[:, 0] * luminance[0]  # no matrix product: no BLAS threads per worker
        lum += fl[:, 1] * luminance[1]
        lum += fl[:, 2] * luminance[2]
        lum *= lum
        if 2 * size <= 8 * key.size:
            # Dense bins (cheaper than sorting where the image is small against the
            # chunk's deposits); the same sums.
            sums = np.empty((size, VALUES))
            for c in range(3):
                both = np.bincount(key, weights=fl[:, c], minlength=2 * size)
                sums[:, 3 + c] = both[:size]
                both[:size] += both[size:]  # a texel's flux: half A's sum + half B's
                sums[:, c] = both[:size]
            sq = np.bincount(key, weights=lum, minlength=2 * size)
            sq[:size] += sq[size:]
            sums[:, 6] = sq[:size]
            # Only the touched texels go back (what a worker sends the parent).
            count = np.bincount(key, minlength=2 * size)
            texels = np.flatnonzero(count[:size] + count[size:])
            sums = sums[texels]
        else:
            keys, bins = np.unique(key, return_inverse=True)
            bins, m = bins.reshape(-1), keys.size
            halves = np.empty((m, 4))
            for c in range(3):
                halves[:, c] = np.bincount(bins, weights=fl[:, c], minlength=m)
            halves[:, 3] = np.bincount(bins, weights=lum, minlength=m)
            # keys ascending: each texel at most once in half A (key < size), once in B.
            is_a = keys < size
            texel = keys % size
            texels = np.unique(texel)
            pos = np.searchsorted(texels, texel)
            sums = np.zeros((texels.size, VALUES))
            a, b = pos[is_a], pos[~is_a]
            sums[a, 0:3] = halves[is_a, 0:3]
            sums[a, 3:6] = halves[is_a, 0:3]
            sums[a, 6] = halves[is_a, 3]
            sums[b, 0:3] += halves[~is_a, 0:3]  # half A's sum + half B's, as above
            sums[b, 6] += halves[~is_a, 3]
        hi, lo = np.empty(sums.shape, np.int64), np.empty(sums.shape, np.int64)
        hi[:, :6], lo[:, :6] = to_words(sums[:, :6], flux_exp)
        hi[:, 6:], lo[:, 6:] = to_words(sums[:, 6:], sq_exp)
        out.append((i, texels, hi, lo))
    return out


def merge_parts(parts):
    """(texels, hi, lo) parts of one image (texels ascending and unique within each) as
    one: the words of a texel in several parts added as integers (exact, so any grouping
    of chunks gives the same words)."""
    texels = np.concatenate([t for t, _, _ in parts])
    hi = np.concatenate([h for _, h, _ in parts])
    lo = np.concatenate([low for _, _, low in parts])
    if len(parts) > 1:
        order = np.argsort(texels, kind="stable")
        texels, hi, lo = texels[order], hi[order], lo[order]
        first = np.flatnonzero(np.r_[True, texels[1:] != texels[:-1]])
        texels = texels[first]
        hi, lo = np.add.reduceat(hi, first, axis=0), np.add.reduceat(lo, first, axis=0)
    return texels, hi, lo


# The most memory the worker slots of one trace may take (SharedWords); a trace whose
# slots would take more sends each task's words through the pipe instead.
SHARED_BUDGET = 1 << 30


class SharedWords:
    """A trace's per-image words once per worker process, in memory the parent shares
    with its forked workers (anonymous shared mmap, zero-filled): a worker adds its
    chunks' words into its own slot, and the parent adds the slots into its sums once,
    after the last chunk. No chunk's words then go through a pipe (at 256^2 a chunk's
    words are ~7 MB; unpickling and adding them took the parent a fifth of a 2-process
    trace's CPU). Integer adds: the same words as chunk by chunk."""

    def __init__(self, image_sizes, slots):
        self.hi, self.lo = [], []
        for _ in range(int(slots)):
            his, los = [], []
            for w, h in image_sizes:
                n = int(w) * int(h) * VALUES
                for words in (his, los):  # each array keeps its mmap alive (its base)
                    words.append(np.frombuffer(mmap.mmap(-1, max(8 * n, 8)), np.int64,
                                               count=n).reshape(-1, VALUES))
            self.hi.append(his)
            self.lo.append(los)

    @staticmethod
    def nbytes(image_sizes, slots):
        return int(slots) * sum(int(w) * int(h) for w, h in image_sizes) * VALUES * 16

    def add(self, slot, reduced):
        """A chunk's ``reduce_chunk`` output into worker ``slot``."""
        for i, texels, hi, lo in reduced:
            self.hi[slot][i][texels] += hi
            self.lo[slot][i][texels] += lo

    def add_to(self, sums):
        """Every slot into the (dense) PhotonSums ``sums``."""
        for his, los in zip(self.hi, self.lo):
            for i, (hi, lo) in enumerate(zip(his, los)):
                sums.hi[i] += hi
                sums.lo[i] += lo


class PhotonSums:
    """The summed deposits and energy account of some photon chunks (all of a bake, or a
    farm task's range): per image (H*W, 7) hi and lo words, the account's (B + 1, 6)
    words (deposited rgb, reflected rgb per bounce), and the counts. ``chunks``: the
    chunk indices added, as a sorted list of (first, last + 1) ranges.

    ``sparse``: keep only the texels the chunks touched (``touched``), for a trace that
    hits a small part of a large image (a live preview's round of 2^16 photons in a
    1024^2 atlas: the dense words and their conversion cost ~6x the tracing); the same
    integer words, so the same floats, texel for texel."""

    def __init__(self, image_sizes, max_bounces, flux_exp, sq_exp, sparse=False):
        self.image_sizes = [(int(w), int(h)) for w, h in image_sizes]
        self.max_bounces = int(max_bounces)
        self.flux_exp, self.sq_exp = int(flux_exp), int(sq_exp)
        self.sparse = bool(sparse)
        if self.sparse:
            self.parts = [[] for _ in self.image_sizes]  # (texels, hi, lo) per chunk
            self.hi = self.lo = None
        else:
            self.hi = [np.zeros((w * h, VALUES), np.int64) for w, h in self.image_sizes]
            self.lo = [np.zeros((w * h, VALUES), np.int64) for w, h in self.image_sizes]
        self.account_hi = np.zeros((self.max_bounces + 1, 6), np.int64)
        self.account_lo = np.zeros((self.max_bounces + 1, 6), np.int64)
        self.rays = self.deposits = 0
        self.chunk_seconds = self.cast_seconds = 0.0
        self.chunks = []
        # True where the forked workers stopped answering and the chunks were traced
        # again in the calling process (photon_tracing._trace_forked).
        self.stalled = False

    def add_chunk(self, k, reduced, stats):
        """Add chunk ``k``'s ``reduce_chunk`` output and its stats."""
        for i, texels, hi, lo in reduced:
            if self.sparse:
                self.parts[i].append((texels, hi, lo))
                continue
            self.hi[i][texels] += hi
            self.lo[i][texels] += lo
        account = np.concatenate([stats["deposited_by_bounce"],
                                  stats["reflected_by_bounce"]], axis=1)
        hi, lo = to_words(account, self.flux_exp)
        self.account_hi += hi
        self.account_lo += lo
        self.rays += int(stats["rays"])
        self.deposits += int(stats["deposits"])
        self.chunk_seconds += float(stats.get("chunk_seconds", 0.0))
        self.cast_seconds += float(stats.get("cast_seconds", 0.0))
        self._cover(k, k + 1)

    def add(self, other):
        """Add another PhotonSums of the same bake (a farm task's partial)."""
        if (other.image_sizes, other.max_bounces, other.flux_exp, other.sq_exp) != \
                (self.image_sizes, self.max_bounces, self.flux_exp, self.sq_exp):
            raise ValueError("photon sums of different bakes cannot be added")
        for mine, theirs in ((self.hi, other.hi), (self.lo, other.lo)):
            for a, b in zip(mine, theirs):
                a += b
        self.account_hi += other.account_hi
        self.account_lo += other.account_lo
        self.rays += other.rays
        self.deposits += other.deposits
        self.chunk_seconds += other.chunk_seconds
        self.cast_seconds += other.cast_seconds
        for first, last in other.chunks:
            self._cover(first, last)

    def _cover(self, first, last):
        ranges = sorted(self.chunks + [(int(first), int(last))])
        merged = []
        for a, b in ranges:
            if merged and a <= merged[-1][1]:
                merged[-1] = (merged[-1][0], max(merged[-1][1], b))
            else:
                merged.append((a, b))
        self.chunks = merged

    def maps(self):
        """(flux, flux_a, flux_sq) lists per image: (H, W, 3) float64, (H, W, 3) float32,
        (H, W) float64."""
        flux, flux_a, flux_sq = [], [], []
        for (w, h), hi, lo in zip(self.image_sizes, self.hi, self.lo):
            f, fa, sq = np.empty((w * h, 3)), np.empty((w * h, 3), np.float32), np.empty(w * h)
            # In blocks of rows: a dozen whole-image temporaries cost more in fresh
            # memory than the conversion itself (1352^2: ~3 s against ~0.3 s on this
            # project's machine). Elementwise, so the same floats.
            for a in range(0, w * h, MAP_ROWS):
                rows = slice(a, a + MAP_ROWS)
                values = from_words(hi[rows, :6], lo[rows, :6], self.flux_exp)
                f[rows], fa[rows] = values[:, FLUX], values[:, FLUX_A]
                sq[rows] = from_words(hi[rows, 6], lo[rows, 6], self.sq_exp)
            flux.append(f.reshape(h, w, 3))
            flux_a.append(fa.reshape(h, w, 3))
            flux_sq.append(sq.reshape(h, w))
        return flux, flux_a, flux_sq

    def touched(self):
        """Per image (texels (m,) int64 ascending, flux (m, 3) float64, flux_a (m, 3)
        float32, flux_sq (m,) float64) over the texels the chunks touched (a sparse
        PhotonSums): the values ``maps`` gives there (the same words: integer sums of
        every chunk's words per texel, in any order), zero elsewhere."""
        out = []
        for parts in self.parts:
            if not parts:
                out.append((np.zeros(0, np.int64), np.zeros((0, 3)),
                            np.zeros((0, 3), np.float32), np.zeros(0)))
                continue
            texels, hi, lo = merge_parts(parts)
            values = from_words(hi[:, :6], lo[:, :6], self.flux_exp)
            out.append((np.asarray(texels, np.int64), values[:, FLUX],
                        values[:, FLUX_A].astype(np.float32),
                        from_words(hi[:, 6], lo[:, 6], self.sq_exp)))
        return out

    def account(self):
        """(deposited_by_bounce, reflected_by_bounce), (B + 1, 3) float64 each."""
        values = from_words(self.account_hi, self.account_lo, self.flux_exp)
        return values[:, :3].copy(), values[:, 3:].copy()

    # -- a partial file's arrays (engine.farm writes and reads them) ----------------
    def to_arrays(self):
        out = {"image_sizes": np.array(self.image_sizes, np.int64).reshape(-1, 2),
               "exponents": np.array([self.max_bounces, self.flux_exp, self.sq_exp], np.int64),
               "account_hi": self.account_hi, "account_lo": self.account_lo,
               "counts": np.array([self.rays, self.deposits], np.int64),
               "seconds": np.array([self.chunk_seconds, self.cast_seconds]),
               "chunks": np.array(self.chunks, np.int64).reshape(-1, 2)}
        for i, (hi, lo) in enumerate(zip(self.hi, self.lo)):
            out[f"hi_{i}"], out[f"lo_{i}"] = hi, lo
        return out

    @classmethod
    def from_arrays(cls, arrays):
        max_bounces, flux_exp, sq_exp = (int(v) for v in arrays["exponents"])
        sums = cls([tuple(s) for s in arrays["image_sizes"]], max_bounces, flux_exp, sq_exp)
        for i in range(len(sums.image_sizes)):
            sums.hi[i], sums.lo[i] = np.array(arrays[f"hi_{i}"]), np.array(arrays[f"lo_{i}"])
        sums.account_hi = np.array(arrays["account_hi"])
        sums.account_lo = np.array(arrays["account_lo"])
        sums.rays, sums.deposits = (int(v) for v in arrays["counts"])
        sums.chunk_seconds, sums.cast_seconds = (float(v) for v in arrays["seconds"])
        sums.chunks = [tuple(int(v) for v in r) for r in arrays["chunks"]]
        return sums
