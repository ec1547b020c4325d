"""The live preview's engine (issue 12): photons traced in rounds by background worker
processes, accumulated in shared memory, and re-gathered about every half second with a
progressive noise target, so the preview keeps converging. No bpy here: the Blender side
(``operators/preview.py``) reads the scene through the bake's own stages and hands this
module arrays.

The pieces:

- **Rounds.** The preview traces rounds of ``round_photons(r)`` photons (the first
  FIRST_ROUNDS a quarter of ROUND_PHOTONS, for a quick first picture); round r is
  ``photon_tracing.trace(..., photons=round_photons(r), round_index=r)``, exactly the round r
  of a progressive bake (the same stream: round 0 is the bake's first round). The maps of
  the rounds are combined photon-weighted as the bake combines its rounds, so K rounds of
  the preview hold the photon map of a bake that traced those K rounds: "Keep" gathers it
  with the bake's settings and gives that bake's lightmap.
- **Light groups** (``LightGroup``, selective re-tracing): each light the tracer emits
  from by itself has its own photons, rounds and seed (the World, its suns and the
  emitting meshes are one more group); a power or colour edit rescales a group's map,
  moving, adding or deleting a light re-traces its group only (``regroup``). One group
  alone is exactly the bake's trace.
- **Slots** (``Slot``): one shared-memory block per worker process and group, holding
  the sums of the rounds it traced (sum n_r flux_r, sum n_r flux_a_r, sum n_r^2
  flux_sq_r, photons), written under a sequence lock. The reader (the refresh) sums the
  slots per group, normalises and scales each group's map and adds them (``combine``);
  nothing is pickled per round and the Blender process does no merging at all.
- **Workers** (``TraceWorkers``): forked processes (they inherit the BVHTree, as the bake's
  workers do) that claim (group, round) from shared counters until told to stop, the
  group furthest behind its share of the photons first. With one process (or off
  Linux) the rounds are traced in the calling process between refreshes
  (``Session.step``).
- **The progressive radius** (``noise_target``): the surface gather picks each texel's
  radius as the smallest whose noise is at most a target; with a fixed target (the
  bake's ``target_noise``) its radius shrinks like N^-1/2 and its error levels off at the
  target. The preview gathers exactly like the bake until it holds the bake's photons
  (``unit`` = ``photons``: at N = photons the picture IS that bake's lightmap), then
  lowers the target so that each texel's radius follows Knaus & Zwicker's schedule
  r^2_{i+1} = r^2_i (i + alpha) / (i + 1), alpha = 2/3 (r^2 ~ i^(alpha - 1)), i = N / unit:
  at radius r a texel gathers ~N r^2 photons, so noise^2 ~ 1 / (N r^2); with r^2_i =
  r^2_1 k(i), k(i) = prod_{j<i} (j + alpha) / (j + 1), the target that gives that radius
  is target_1 / sqrt(i k(i)) ~ i^(-1/3). Noise^2 and bias^2 (~r^4) then both fall as
  N^(-2/3): the error keeps falling past the bake's. Per texel, not global: the surface
  gather's radius already follows each texel's photon density (dark corners wide,
  bright walls sharp), and the schedule scales every texel's radius^2 by the same
  factor k(i): the global schedule applied to each texel's own start radius.
- **The refresh** (``refresh``): the accumulated map through the surface gather, the
  direct term (FULL), dilation, and the noise estimate from the two photon halves.
  The gather's GL objects are kept between refreshes (``surface_gather.Gatherer``: only
  the photon map is uploaded), and while the noise target alone needs a kernel of
  COARSE_RADIUS texels or more the refresh gathers at half (or a quarter) resolution,
  2x2 blocks, and interpolates back (``coarsen``, ``upsample``): a sixteenth of the cost
  where the kernel blurs over more than the block anyway.
  Past the bake's denoiser rule (``denoises``) the refresh is the bake's denoised
  lightmap of the photons so far instead (``_denoise_input``, ``_denoise_run``).
  With Specular View the slots also hold the photons' direction reservoirs
  (``photon_dirs``), merged like the flux, and the refresh gathers the view for an eye
  (``view_rgba``), again for a new eye without re-tracing (``review``).
  ``serve()`` runs it in a separate Python process (the UI path: the gather holds the
  GIL for its whole readback, hundreds of ms at 512^2 on llvmpipe, so a thread would
  stall Blender), writing the lightmaps into a shared double buffer the Blender process
  copies into its images.
"""
import dataclasses
import itertools
import math
import os
import pickle
import signal
import struct
import sys
import time
from dataclasses import dataclass, field

import numpy as np

ROUND_PHOTONS = 1 << 16      # photons per round (one tracing chunk)
# ... but the first rounds are a quarter of it: a quick first picture, and new photons
# for every fast refresh after a start or an edit (FAST_SECONDS) on a loaded machine.
FIRST_ROUNDS = 6


def round_photons(r):
    """Photons of preview round r (the bake that Keep equals traces the same list)."""
    return ROUND_PHOTONS // 4 if int(r) < FIRST_ROUNDS else ROUND_PHOTONS
REFRESH_SECONDS = 0.45       # how often the preview re-gathers (>= 2 a second with the
                             # slack of polling every 10 ms)
# While the eye moves (Specular View) the lobe is gathered at radii of at most this many
# texels: 21 neighbours' reservoirs instead of 81 at the bake's radius 4 (K = 16), ~4x
# faster and noisier; the full picture follows when the eye stops (README, Live preview).
QUICK_VIEW_RADIUS = 2
VIEW_SETTLE_SECONDS = 0.25  # the eye still this long after a quick picture: it stopped
ALPHA = 2.0 / 3.0            # Knaus & Zwicker's alpha
START_NOISE = 0.03           # the default noise target before the schedule (the bake's)
SCHEDULE_UNIT = 2 * ROUND_PHOTONS  # photons per schedule step i
# The widest radius a refresh may pick (the bake's max_kernel_radius, at most this): the
# gather's cost grows with the radius squared, and the widest kernels are only picked in
# the darkest texels of the first pictures. Keep gathers with the bake's own setting.
PREVIEW_MAX_RADIUS = 8
_HEADER = 16                 # int64/float64 header words of a shared block


# ----------------------------------------------------------------------------- schedule

def kz_ratio(i, alpha=ALPHA):
    """r^2_i / r^2_1 of Knaus & Zwicker's schedule, prod_{j=1}^{i-1} (j + alpha)/(j + 1)
    = Gamma(i + alpha) / (Gamma(1 + alpha) Gamma(i + 1)), continuous in i >= 1."""
    i = max(1.0, float(i))
    return math.exp(math.lgamma(i + alpha) - math.lgamma(1.0 + alpha) - math.lgamma(i + 1.0))


def noise_target(photons, start_noise=START_NOISE, unit=SCHEDULE_UNIT, alpha=ALPHA,
                 floor=0.0):
    """The surface gather's noise target after ``photons`` photons: start_noise at the
    first step (i = photons / unit, at least 1), then start_noise / sqrt(i k(i)), which
    makes every texel's radius^2 follow k(i) (module docstring). ``floor``: never
    below it (0: keeps falling)."""
    i = max(1.0, float(photons) / float(unit))
    return max(float(floor), float(start_noise) / math.sqrt(i * kz_ratio(i, alpha)))


# ----------------------------------------------------------------------------- slots

class _Block:
    """Shared memory without multiprocessing's resource tracker (it is a child process
    of its own that outlives the preview): on Linux a file in /dev/shm (memory, not
    disk) that the gather server opens by name, unlinked on close; elsewhere an
    anonymous mapping, inherited by forked children only."""

    _count = 0

    def __init__(self, size, name=None):
        import mmap
        size = max(int(size), 1)
        self.owner = name is None
        self.path = None
        if name is None and os.path.isdir("/dev/shm"):
            _Block._count += 1
            name = f"photon_gather_preview_{os.getpid()}_{_Block._count}_{time.monotonic_ns()}"
            self.path = os.path.join("/dev/shm", name)
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
            try:
                os.ftruncate(fd, size)
                self.mmap = mmap.mmap(fd, size)
            finally:
                os.close(fd)
        elif name is None:
            self.mmap = mmap.mmap(-1, size)
        else:
            path = os.path.join("/dev/shm", name)
            fd = os.open(path, os.O_RDWR)
            try:
                self.mmap = mmap.mmap(fd, size)
            finally:
                os.close(fd)
        self.name = name
        self.buf = memoryview(self.mmap)

    def close(self):
        try:
            self.buf.release()
            self.mmap.close()
        except (BufferError, ValueError):
            pass
        if self.owner and self.path is not None:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass
            self.path = None


_DIRS = ("key", "weight", "chroma", "direction")  # photon_dirs.DirectionMaps' arrays


def _layout(image_sizes, directions=0):
    """(name, shape, dtype) of the arrays of one slot, per image: the flux sums, and
    with ``directions`` (K > 0) the K direction reservoirs per texel (photon_dirs)."""
    out = []
    for k, (w, h) in enumerate(image_sizes):
        h, w = int(h), int(w)
        out += [(("flux", k), (h, w, 3), np.float64), (("flux_a", k), (h, w, 3), np.float64),
                (("flux_sq", k), (h, w), np.float64)]
        if directions:
            n = int(directions)
            out += [(("key", k), (h, w, n), np.float64), (("weight", k), (h, w, n), np.float64),
                    (("chroma", k), (h, w, n, 3), np.float32),
                    (("direction", k), (h, w, n, 3), np.float32)]
    return out


def _dir_maps(arrays, k):
    """The DirectionMaps of image ``k`` over a slot's (or a snapshot's) arrays."""
    from .photon_dirs import DirectionMaps
    return DirectionMaps(*(arrays[(name, k)] for name in _DIRS))


class Slot:
    """One worker's sums of the rounds it traced, in shared memory (module docstring).
    header: [seq, rounds, photons, photons_a, ...] int64; seq is odd while writing.
    ``directions``: K direction reservoirs per texel (Specular View), each round's
    scaled by its photons like the flux (photon_dirs.DirectionMaps.scaled)."""

    def __init__(self, image_sizes, name=None, directions=0):
        self.image_sizes = [tuple(map(int, s)) for s in image_sizes]
        self.directions = int(directions)
        layout = _layout(self.image_sizes, self.directions)
        size = _HEADER * 8 + sum(np.dtype(t).itemsize * int(np.prod(shape))
                                 for _, shape, t in layout)
        self.owner = name is None
        self.shm = _Block(size, name)
        self.name = self.shm.name
        buf = self.shm.buf
        self.header = np.ndarray((_HEADER,), dtype=np.int64, buffer=buf)
        self.arrays = {}
        offset = _HEADER * 8
        for key, shape, dtype in layout:
            self.arrays[key] = np.ndarray(shape, dtype=dtype, buffer=buf, offset=offset)
            offset += np.dtype(dtype).itemsize * int(np.prod(shape))
        # A fresh block is zero already (ftruncate, anonymous mapping); an empty
        # reservoir's race key is infinite.
        if self.owner:
            for k in range(len(self.image_sizes) if self.directions else 0):
                self.arrays[("key", k)][...] = np.inf

    def add(self, result):
        """Add one round's TraceResult (photon-weighted sums, as the bake combines)."""
        n = float(result.photons_emitted)
        self.header[0] += 1
        try:
            for k in range(len(self.image_sizes)):
                if result.touched is not None:
                    # Only the touched texels (the others would add zeros): the same
                    # floats as the dense maps' adds, at a fraction of the cost.
                    texels, flux, flux_a, flux_sq = result.touched[k]
                    self.arrays[("flux", k)].reshape(-1, 3)[texels] += flux * n
                    self.arrays[("flux_a", k)].reshape(-1, 3)[texels] += \
                        flux_a.astype(np.float64) * n
                    self.arrays[("flux_sq", k)].reshape(-1)[texels] += flux_sq * (n * n)
                    continue
                self.arrays[("flux", k)] += result.flux[k] * n
                self.arrays[("flux_a", k)] += np.asarray(result.flux_a[k], np.float64) * n
                self.arrays[("flux_sq", k)] += result.flux_sq[k] * (n * n)
                if self.directions:
                    _dir_maps(self.arrays, k).merge_maps(result.dirs[k].scaled(n))
            self.header[1] += 1
            self.header[2] += int(result.photons_emitted)
            self.header[3] += int(result.photons_a)
        finally:
            self.header[0] += 1

    def snapshot(self, tries=200):
        """A consistent copy: (rounds, photons, photons_a, {key: array}); None while a
        writer keeps writing (or died half way) for ``tries`` attempts."""
        for _ in range(tries):
            seq = int(self.header[0])
            if seq % 2 == 0:
                copy = {key: a.copy() for key, a in self.arrays.items()}
                counts = [int(x) for x in self.header[1:4]]
                if int(self.header[0]) == seq:
                    return (*counts, copy)
            time.sleep(0.002)
        return None

    def close(self):
        self.header = None
        self.arrays = {}
        self.shm.close()


@dataclass
class Totals:
    """The photon map of all rounds so far: per image flux, flux_a, flux_sq, normalised
    like the bake's (TraceResult's meaning)."""
    rounds: int
    photons: int
    photons_a: int
    flux: list
    flux_a: list
    flux_sq: list
    dirs: list = None  # photon_dirs.DirectionMaps per image (Specular View), or None


def _scaled_dirs(dirs, photons, scale):
    """A group's reservoirs normalised by its photons and shown at its rgb ``scale``
    (as combine scales its flux): every weight times the scale's luminance s, the race
    keys over s, the chroma times scale / s, so each kept photon's power is scaled by
    ``scale`` exactly and the merge with other groups stays a race in luminance."""
    from .lights import LUMINANCE
    out = dirs.scaled(1.0 / float(photons))
    s = float(np.asarray(scale, np.float64) @ np.asarray(LUMINANCE))
    if np.all(np.asarray(scale) == 1.0):
        return out
    if s <= 0.0:
        out.weight[...] = 0.0
        out.key[...] = np.inf
        return out
    out.weight *= s
    out.key /= s
    out.chroma = (out.chroma * (np.asarray(scale, np.float64) / s)).astype(np.float32)
    return out


def combine(parts):
    """Sum the photon maps of the light groups into Totals (None if a slot could not be
    read or nothing was traced). ``parts``: per group (its slots, its rgb scale): each
    group's map is normalised by its own photons and shown scaled (a power or colour
    edit, LightGroup.scale); the squared sums by the scale's luminance squared (exact
    for a power edit; for a colour edit as if the photons were white: they only size
    the kernel and estimate the noise)."""
    from .lights import LUMINANCE
    rounds = photons = photons_a = 0
    out = None
    dirs = None
    for slots, scale in parts:
        sums, n = None, 0
        k_images = len(slots[0].image_sizes) if slots else 0
        with_dirs = bool(slots) and slots[0].directions > 0
        for slot in slots:
            snap = slot.snapshot()
            if snap is None:
                return None
            r, p, pa, arrays = snap
            rounds, n, photons_a = rounds + r, n + p, photons_a + pa
            if sums is None:
                sums = arrays
            else:
                for key in sums:
                    if key[0] in ("flux", "flux_a", "flux_sq"):
                        sums[key] += arrays[key]
                for k in range(k_images if with_dirs else 0):
                    _dir_maps(sums, k).merge_maps(_dir_maps(arrays, k))
        photons += n
        if not n or sums is None:
            continue
        scale = np.asarray(scale, np.float64)
        sq = float(scale @ np.asarray(LUMINANCE)) ** 2
        if with_dirs:
            maps = [_scaled_dirs(_dir_maps(sums, k), n, scale) for k in range(k_images)]
            dirs = maps if dirs is None else [a.merge_maps(b) for a, b in zip(dirs, maps)]
        for k in range(k_images):  # in place: the snapshot's copies are ours
            sums[("flux", k)] /= n
            sums[("flux_a", k)] /= n
            sums[("flux_sq", k)] /= float(n) ** 2
            if np.any(scale != 1.0):
                sums[("flux", k)] *= scale
                sums[("flux_a", k)] *= scale
                sums[("flux_sq", k)] *= sq
        maps = tuple([sums[(name, k)] for k in range(k_images)]
                     for name in ("flux", "flux_a", "flux_sq"))
        if out is None:
            out = maps
        else:
            for xs, ys in zip(out, maps):
                for x, y in zip(xs, ys):
                    x += y
    if not photons or out is None:
        return None
    return Totals(rounds, photons, photons_a, out[0],
                  [f.astype(np.float32) for f in out[1]], out[2], dirs)


# ----------------------------------------------------------------------------- light groups
# Selective re-tracing: every light the tracer emits from on its own is a group with
# its own photons (slots and round counter); the World, the suns it takes over and the
# emitting meshes are one more. Photon paths do not depend on the power they carry (the
# roulette reads the albedo), so a power or colour edit of a light rescales its group's
# map exactly; moving, adding or deleting a light re-traces its group only, the others
# keep their photons and go on accumulating. One group alone traces exactly what a
# bake traces (its seed and rounds), so Keep still equals the bake of those rounds.

SEED_STRIDE = 1_000_003  # group serial s traces with seed + s * SEED_STRIDE


def _light_values(light, power=True):
    values = dataclasses.asdict(light)
    values.pop("name", None)
    if not power:
        values.pop("color_power", None)
    return tuple(sorted((k, v if not isinstance(v, list) else tuple(v))
                        for k, v in values.items()))


@dataclass
class LightGroup:
    """Sources traced together, apart from the others. ``key``: what they are but a
    light's power (the match across an edit); ``traced``: the lights as traced;
    ``scale``: rgb factor of its map (a power or colour edit since: new / traced)."""
    key: tuple
    lights: list
    emitters: list
    daylight: object
    serial: int = 0
    scale: np.ndarray = None
    slots: list = field(default_factory=list)
    rounds: object = None  # shared round counter (the next round index)
    weight: float = 1.0    # luminance of its flux as shown: its share of the photons

    def photons(self):
        """Photons in its slots so far (header read without the lock: a count)."""
        return sum(int(slot.header[2]) for slot in self.slots)


def split_sources(lights, emitters, daylight):
    """[(key, lights, emitters, daylight)]: a group per light the tracer emits from by
    itself, and one for the World (and the suns it takes over) and the emitting meshes."""
    def handled(light):
        return daylight is not None and daylight.handles(light)

    parts = [(("light", _light_values(l, power=False)), [l], [], None)
             for l in lights if not handled(l)]
    rest = [l for l in lights if handled(l)]
    if rest or emitters or daylight is not None:
        parts.append((("rest", tuple(_light_values(l) for l in rest), len(emitters)),
                      rest, list(emitters), daylight))
    return parts


def _rescale(group, lights):
    """The rgb scale that shows ``group``'s photons with ``lights`` (the same lights at
    another power or colour), or None where they cannot (a channel traced at 0)."""
    if group.key[0] != "light":
        return np.ones(3)
    old = np.asarray(group.lights[0].color_power, np.float64)
    new = np.asarray(lights[0].color_power, np.float64)
    if np.any((old <= 0) & (new > 0)):
        return None
    return np.where(old > 0, new / np.where(old > 0, old, 1.0), 0.0)


def regroup(groups, parts):
    """The groups for the sources ``parts`` (split_sources) after an edit: a group whose
    key is unchanged is kept (its photons, rescaled to the new power), the others are new
    (no slots yet; the smallest serials no kept group uses). Returns (groups in the
    order of ``parts``, the groups dropped)."""
    left, out = list(groups), []
    for key, lights, emitters, daylight in parts:
        match = next((g for g in left if g.key == key), None)
        scale = None if match is None else _rescale(match, lights)
        if scale is None:
            out.append(LightGroup(key, list(lights), list(emitters), daylight, serial=-1))
        else:
            left.remove(match)
            match.scale = scale
            out.append(match)
    used = {g.serial for g in out if g.serial >= 0}
    free = (s for s in itertools.count() if s not in used)
    for g in out:
        if g.serial < 0:
            g.serial, g.scale = next(free), np.ones(3)
    return out, left


# ----------------------------------------------------------------------------- workers

WORKER_NICE = 5  # the UI path's tracing workers' niceness, added to Blender's
_JOB = {}  # set before fork: the trace job the workers inherit
_DYING = []  # terminated workers not joined yet (restarts do not wait for them)


def reap_workers(wait=False):
    """Join the terminated workers: those that have exited (wait=False), or all of them
    (killed after 5 s)."""
    for p in list(_DYING):
        p.join(5.0 if wait else 0.0)
        if p.is_alive() and wait:
            p.kill()
            p.join(1.0)
        if not p.is_alive():
            _DYING.remove(p)


def photons_of_rounds(n):
    """Photons of rounds 0..n-1."""
    n = int(n)
    small = min(n, FIRST_ROUNDS)
    return small * round_photons(0) + (n - small) * ROUND_PHOTONS


def _claim(groups, counter, limit):
    """The next (group index, round) to trace: the group furthest behind its share of
    the photons (its weight), or None once ``limit`` rounds are claimed."""
    with counter.get_lock():
        if (limit and counter.value >= limit) or not groups:
            return None
        k = min(range(len(groups)),
                key=lambda j: photons_of_rounds(groups[j].rounds.value) / groups[j].weight)
        r = groups[k].rounds.value
        groups[k].rounds.value = r + 1
        counter.value += 1
    return k, r


def _trace_round(job, k, r):
    from . import photon_tracing
    g = job["groups"][k]
    return photon_tracing.trace(
        job["scene"], g.lights, g.emitters, round_photons(r), job["max_bounces"],
        job["seed"] + SEED_STRIDE * g.serial, store_first_hit=False, processes=1,
        round_index=r, daylight=g.daylight, directions=job.get("directions", 0),
        sparse=not job.get("directions", 0))


def _worker_main(index, counter, stop, limit):
    """A forked worker: the job and its slots are inherited (the shared mapping too), so
    nothing is attached by name here (that would confuse the resource tracker the
    worker shares with its parent) and nothing is closed (the parent owns the blocks)."""
    job = _JOB
    groups = job["groups"]
    if job.get("nice"):
        try:
            # Below Blender and the gather server (the UI path): the UI and the refreshes
            # come first, the photons take what is left (the result does not depend on
            # the timing).
            os.nice(int(job["nice"]))
        except OSError:
            pass
    try:
        while not stop.is_set():
            claim = _claim(groups, counter, limit)
            if claim is None:
                break
            result = _trace_round(job, *claim)
            # A terminate (SIGTERM) waits for the add to end: the slot is never left
            # half written, so a stop without drain still reads whole rounds.
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
            try:
                groups[claim[0]].slots[index].add(result)
            finally:
                signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
    except KeyboardInterrupt:
        pass


class _Counter:
    """multiprocessing.Value's interface in one process (no workers)."""

    def __init__(self, value=0):
        self.value = value

    def get_lock(self):
        import contextlib
        return contextlib.nullcontext()


class TraceWorkers:
    """Forked processes tracing rounds of the light groups into their slots until
    ``stop``; ``processes`` <= 1 (or no fork) traces in the caller through
    ``trace_one``. ``groups``: the LightGroups of a light edit (``regroup``: the kept
    ones bring their slots and round counters); None: a group per source (split_sources)."""

    def __init__(self, scene, lights, emitters, max_bounces, seed, processes, image_sizes,
                 limit=0, fork=False, nice=0, daylight=None, groups=None, directions=0):
        import multiprocessing
        from . import photon_tracing
        from .lights import luminance
        self.scene = scene
        self.max_bounces, self.seed = int(max_bounces), int(seed)
        self.image_sizes = [tuple(map(int, s)) for s in image_sizes]
        self.limit = int(limit)
        self.directions = int(directions)  # direction reservoirs per texel (Specular View)
        self.forked = (processes > 1 or fork) and sys.platform.startswith("linux")
        count = max(1, int(processes)) if self.forked else 1
        if groups is None:
            groups, _ = regroup([], split_sources(lights, list(emitters or ()), daylight))
        ctx = multiprocessing.get_context("fork") if self.forked else None
        for g in groups:
            if not g.slots:
                g.slots = [Slot(self.image_sizes, directions=self.directions)
                           for _ in range(count)]
            elif len(g.slots) != count:
                raise ValueError("a kept light group has slots for another worker count")
            if g.rounds is None or (ctx is not None and isinstance(g.rounds, _Counter)):
                value = 0 if g.rounds is None else g.rounds.value
                g.rounds = ctx.RawValue("q", value) if ctx is not None else _Counter(value)
            flux = sum(f for _, f, _ in photon_tracing._sources(
                scene, g.lights, g.emitters, g.daylight))
            g.weight = max(float(luminance(np.asarray(flux) * g.scale)), 1e-30)
        self.groups = groups
        self.processes = []
        if self.forked:
            from . import raycast
            raycast.caster(scene)  # committed before the fork (raycast's fork note)
            self.counter = ctx.Value("q", 0)
            self.stop_event = ctx.Event()
            _JOB.clear()
            _JOB.update(scene=scene, groups=groups, max_bounces=self.max_bounces,
                        seed=self.seed, nice=int(nice), directions=self.directions)
            try:
                for k in range(count):
                    p = ctx.Process(target=_worker_main, name=f"photon_gather_preview_{k}",
                                    args=(k, self.counter, self.stop_event, self.limit),
                                    daemon=True)
                    p.start()
                    self.processes.append(p)
            finally:
                _JOB.clear()
        else:
            self.counter = _Counter()

    @property
    def slots(self):
        return [slot for g in self.groups for slot in g.slots]

    def parts(self):
        """combine's (slots, scale) per group."""
        return [(g.slots, g.scale) for g in self.groups]

    def rounds_done(self):
        """Rounds added to the slots so far."""
        return sum(int(slot.header[1]) for slot in self.slots)

    def trace_one(self):
        """Trace the next round here (unforked mode); False once ``limit`` is reached."""
        claim = _claim(self.groups, self.counter, self.limit)
        if claim is None:
            return False
        job = dict(scene=self.scene, groups=self.groups, max_bounces=self.max_bounces,
                   seed=self.seed, directions=self.directions)
        self.groups[claim[0]].slots[0].add(_trace_round(job, *claim))
        return True

    def alive(self):
        return any(p.is_alive() for p in self.processes)

    def done(self):
        """True once every round up to ``limit`` is traced (never without a limit)."""
        if self.forked:
            return bool(self.limit) and not self.alive()
        return bool(self.limit) and self.counter.value >= self.limit

    def stop(self, drain=False, timeout=30.0, reap=True):
        """Stop tracing. drain: let every worker finish its round (the rounds traced are
        then exactly 0..K-1, what Keep needs); otherwise terminate at once. reap=False
        (a restart): do not wait for the terminated workers to exit, ``reap()`` joins
        them on later ticks (and ``reap(wait=True)`` at the end)."""
        if not self.processes:
            return
        self.stop_event.set()
        deadline = time.perf_counter() + (timeout if drain else 0.0)
        for p in self.processes:
            if drain:
                p.join(max(0.0, deadline - time.perf_counter()))
            if p.is_alive():
                p.terminate()
        _DYING.extend(self.processes)
        self.processes = []
        if reap:
            reap_workers(wait=True)

    def totals(self):
        return combine(self.parts())

    def close(self, keep=()):
        """Stop, and free the slots of every group but those in ``keep`` (a light edit
        hands them to the next workers)."""
        self.stop()
        for g in self.groups:
            if not any(g is k for k in keep):
                for slot in g.slots:
                    slot.close()
                g.slots = []
        self.groups = [g for g in self.groups if any(g is k for k in keep)]


# ----------------------------------------------------------------------------- refresh

@dataclass
class GroupInputs:
    """The static per-image inputs of the gather (texel maps and what the bake derives
    from them); ``direct``: FULL lighting's direct irradiance per covered texel, or None."""
    area: np.ndarray
    surface_id: np.ndarray
    normal: np.ndarray
    position: np.ndarray
    coverage: np.ndarray
    valid: np.ndarray = None
    seams: np.ndarray = None
    objects: np.ndarray = None
    direct: np.ndarray = None
    # Specular View: the texels' BRDF parameters (gpu_passes.view_gather.TexelParams'
    # fields, a dict: the gather server unpickles plain values), or None (diffuse).
    view_params: dict = None
    # Normal maps: (bent normals, mapped) as AtlasGroup.shading, or None. The preview
    # keeps no photon directions, so its texels take the uniform model
    # (normal_maps.scale_irradiance without directions).
    shading: tuple = None
    # (H, W) bool: texels kept black (no diffuse closure: bake_gather.no_diffuse_texels),
    # or None.
    dark: np.ndarray = None


@dataclass
class RefreshSettings:
    n_max: int = 16
    normal_threshold: float = 0.9
    chart_padding: int = 4
    start_noise: float = START_NOISE
    unit: int = SCHEDULE_UNIT
    denoise: str = "NONE"  # the bake's denoiser rule: 'NONE', 'AUTO' or 'OIDN' (denoises)
    seed: int = 0          # the bake's seed (the denoised noise figure's charts)
    directions: int = 0    # direction reservoirs per texel the slots hold (Specular View)


@dataclass
class Frame:
    """One refresh: the lightmaps (H, W, 4) float32 per image and what the panel shows."""
    rgba: list
    photons: int
    rounds: int
    noise: float = None
    target: float = 0.0
    gather_seconds: float = 0.0
    radius_median: float = 0.0
    irradiance: list = field(default_factory=list)
    level: int = 0  # halvings of the resolution it was gathered at (gather_level)
    denoised: bool = False  # an image of it went through the denoiser (denoises)
    # Per image (irradiance with the direct term, the surface ids finish dilates
    # from): what the view gather (Specular View) starts from.
    views: list = field(default_factory=list)
    dirs: list = None  # the photons' direction reservoirs per image (Specular View)
    eye: tuple = None  # the eye the pictures were gathered for (Specular View)
    quick: float = 0.0  # when its view was gathered quick (perf_counter; 0: fully)


# A refresh gathers at half resolution (2x2 texel blocks, twice the texel size) while
# the noise target alone needs a kernel at least this wide (texels of the image): the
# kernel then blurs over more than the block anyway, and the gather costs a sixteenth
# (a quarter of the texels, a quarter of the neighbours each). Two halvings at most.
COARSE_RADIUS = 4.0
MAX_LEVEL = 2
DENOISE_NOISE_EVERY = 8  # a denoised refresh measures its noise figure this often
# The refresh schedule (``refresh_period``; README, Live preview). For FAST_SECONDS from
# the first picture after the start or an edit, when the picture changes most, a refresh
# every REFRESH_SECONDS with the kernel only (a denoised refresh costs ~3-8x a kernel one
# at 512^2: the edit shows at the kernel's rate). Then each refresh waits
# SPACING_GROWTH x the seconds since that first picture (at most MAX_SPACING) and is
# the bake's denoised lightmap of the photons so far: the refreshes' share of the cores
# falls as 1/t, so the workers trace nearly a bake's photons and the picture keeps a
# bake's error.
FAST_SECONDS = 3.0
SPACING_GROWTH = 0.5
MAX_SPACING = 8.0
# A refresh denoises from this many times the bake's photons per texel: the preview's
# progressive kernel beats the bake's fixed-target one, so the denoiser wins later
# (README, Live preview: measured on the Cornell box at 336^2).
DENOISE_PER_TEXEL_FACTOR = 2.0
# After a denoised refresh the next waits this many times as long as it took (a denoise
# costs ~3-4x a kernel refresh: without the pause the workers, niced below the gather
# server, traced a quarter of the photons; README, Live preview).
DENOISE_PAUSE = 1.0
MAX_PAUSE = 1.0  # s: a slow refresh (its noise figure measured) is not followed by a long gap


def needed_radius(flux, flux_sq, covered, target):
    """The kernel radius (texels) at which the median covered texel would meet the noise
    target from its photons alone: a texel holds m = (sum phi)^2 / sum phi^2 photons'
    worth (luminance), an Epanechnikov kernel of radius r the effective count
    3 pi r^2 m / 4 of m per texel, whose relative noise is 1 / sqrt(that)."""
    from .lights import LUMINANCE
    lum = np.asarray(flux, np.float64)[covered] @ LUMINANCE
    sq = np.asarray(flux_sq, np.float64)[covered]
    m = np.where(sq > 0, lum * lum / np.where(sq > 0, sq, 1.0), 0.0)
    median = float(np.median(m)) if m.size else 0.0
    if median <= 0.0:
        return float("inf")
    return math.sqrt(4.0 / (3.0 * math.pi * median * float(target) ** 2))


def gather_level(flux, flux_sq, covered, target):
    """How many halvings of the resolution a refresh gathers at (COARSE_RADIUS)."""
    r = needed_radius(flux, flux_sq, covered, target)
    level = 0
    while level < MAX_LEVEL and r / 2 ** (level + 1) >= COARSE_RADIUS / 2:
        level += 1
    return level


@dataclass
class Coarse:
    """A half-resolution image of 2x2 texel blocks: its GroupInputs, which fine texels'
    photons go into their block (``member``), and how a fine texel reads the blocks
    back (``upsample``): ``near`` its block's flat index (or, outside its block's island,
    a neighbouring block of its island; ``lost``: none), ``corners`` / ``weights`` the
    four blocks of its bilinear interpolation that are of its island (weights summing
    to 1; all 0 where none is: the texel reads ``near``)."""
    group: GroupInputs
    shape: tuple        # the fine image's (H, W)
    member: np.ndarray  # (H, W) bool
    near: np.ndarray    # (H, W) int64
    lost: np.ndarray    # (H, W) bool
    corners: np.ndarray  # (4, H, W) int64
    weights: np.ndarray  # (4, H, W) float32


def _blocks(a, h2, w2):
    """(h2, w2, 4, ...) the 2x2 blocks of ``a`` (H, W, ...) padded with zeros to even."""
    a = np.asarray(a)
    pad = [(0, 2 * h2 - a.shape[0]), (0, 2 * w2 - a.shape[1])] + [(0, 0)] * (a.ndim - 2)
    a = np.pad(a, pad)
    return a.reshape((h2, 2, w2, 2) + a.shape[2:]).swapaxes(1, 2).reshape(
        (h2, w2, 4) + a.shape[2:])


def coarsen(g):
    """The texel maps of ``g`` (GroupInputs) at half resolution: a block takes the island
    of its largest texel; its area and flux are the sums over its texels of that island
    that are valid (the others' photons are left out of this refresh), its normal and
    position their area-weighted means, its coverage their coverage / 4 (so the texel
    size sqrt(area / coverage) doubles), its seam distance the nearest one halved."""
    h, w = g.surface_id.shape
    h2, w2 = (h + 1) // 2, (w + 1) // 2
    sid = _blocks(g.surface_id, h2, w2)
    area = _blocks(g.area, h2, w2).astype(np.float64)
    first = np.argmax(np.where(sid > 0, area + 1e-300, -1.0), axis=2)
    block_id = np.take_along_axis(sid, first[..., None], axis=2)[..., 0]
    same = (sid == block_id[..., None]) & (block_id[..., None] > 0)
    valid = same if g.valid is None else same & _blocks(g.valid, h2, w2)
    a = np.where(valid, area, 0.0)
    a_sum = a.sum(axis=2)
    weight = np.where(a_sum[..., None] > 0, a, same.astype(np.float64))
    wsum = np.maximum(weight.sum(axis=2), 1e-300)[..., None]
    normal = (_blocks(g.normal, h2, w2) * weight[..., None]).sum(axis=2)
    length = np.linalg.norm(normal, axis=-1, keepdims=True)
    normal = np.where(length > 0, normal / np.where(length > 0, length, 1.0), 0.0)
    position = (_blocks(g.position, h2, w2) * weight[..., None]).sum(axis=2) / wsum
    coverage = np.where(same, _blocks(g.coverage, h2, w2), 0.0).sum(axis=2) / 4.0
    pick = first[..., None]
    objects = None if g.objects is None else \
        np.take_along_axis(_blocks(g.objects, h2, w2), pick, axis=2)[..., 0]
    seams = None if g.seams is None else \
        np.where(same, _blocks(g.seams, h2, w2), np.iinfo(np.int32).max).min(axis=2) // 2
    coarse = GroupInputs(area=a_sum, surface_id=block_id, normal=normal, position=position,
                         coverage=coverage, valid=valid.any(axis=2), seams=seams,
                         objects=objects, direct=None)
    member = same.reshape(h2, w2, 2, 2).swapaxes(1, 2).reshape(2 * h2, 2 * w2)[:h, :w]
    fine = g.surface_id
    yy, xx = np.mgrid[0:h, 0:w]
    near = (yy // 2) * w2 + xx // 2
    # Texels of another island than their block's (where two islands share a block):
    # the value of a neighbouring block of their island.
    ys, xs = np.nonzero((fine > 0) & ~member)
    found = np.zeros(ys.shape, bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            ny, nx = np.clip(ys // 2 + dy, 0, h2 - 1), np.clip(xs // 2 + dx, 0, w2 - 1)
            hit = ~found & (block_id[ny, nx] == fine[ys, xs])
            near[ys[hit], xs[hit]] = ny[hit] * w2 + nx[hit]
            found |= hit
    lost = np.zeros((h, w), bool)
    lost[ys[~found], xs[~found]] = True
    # Bilinear between the centres of the four nearest blocks, those of the texel's
    # island that hold a value.
    holds = np.where(a_sum > 0, block_id, 0)
    y, x = (np.arange(h) + 0.5) / 2 - 0.5, (np.arange(w) + 0.5) / 2 - 0.5
    y0, x0 = np.floor(y).astype(np.int64), np.floor(x).astype(np.int64)
    corners, weights = [], []
    for dy in (0, 1):
        cy = np.clip(y0 + dy, 0, h2 - 1)
        wy = (y - y0) if dy else 1.0 - (y - y0)
        for dx in (0, 1):
            cx = np.clip(x0 + dx, 0, w2 - 1)
            wx = (x - x0) if dx else 1.0 - (x - x0)
            corners.append(cy[:, None] * w2 + cx[None, :])
            weights.append(wy[:, None] * wx[None, :]
                           * ((holds[cy][:, cx] == fine) & (fine > 0)))
    weights = np.array(weights)
    total = weights.sum(axis=0)
    weights = np.where(total > 0, weights / np.where(total > 0, total, 1.0), 0.0)
    weights = weights.astype(np.float32)  # the pictures' precision; twice as fast
    return Coarse(group=coarse, shape=(h, w), member=member, near=near, lost=lost,
                  corners=np.array(corners), weights=weights)


def _block_sums(a, h2, w2):
    """(h2, w2, ...) the sums of the 2x2 blocks of ``a`` (H, W, ...), padded with zeros to
    even: strided adds, no copy of the blocks (~4x faster than ``_blocks`` + sum at 1024^2,
    once per refresh)."""
    if a.shape[0] != 2 * h2 or a.shape[1] != 2 * w2:
        a = np.pad(a, [(0, 2 * h2 - a.shape[0]), (0, 2 * w2 - a.shape[1])]
                   + [(0, 0)] * (a.ndim - 2))
    a = a.reshape((h2, 2, w2, 2) + a.shape[2:])
    return (a[:, 0, :, 0] + a[:, 0, :, 1]) + (a[:, 1, :, 0] + a[:, 1, :, 1])


def coarse_maps(coarse, flux, flux_a, flux_sq):
    """A photon map summed into the blocks of ``coarse`` (the member texels' only)."""
    h2, w2 = coarse.group.surface_id.shape
    m = coarse.member
    return (_block_sums(np.where(m[..., None], flux, 0.0), h2, w2),
            _block_sums(np.where(m[..., None], flux_a, 0.0), h2, w2),
            _block_sums(np.where(m, flux_sq, 0.0), h2, w2))


def upsample(coarse, values, smooth=False):
    """Per fine texel the value of its block (or its island's neighbouring block; 0 for
    the ``lost`` texels, left to the dilation). ``smooth``: interpolated bilinearly
    between the blocks of its island around it (no step at every second texel: the
    blocks' own bias would be a gradient times half a texel)."""
    flat = np.asarray(values)
    flat = flat.reshape((-1,) + flat.shape[2:])
    if not smooth:
        out = np.take(flat, coarse.near, axis=0)
    else:
        out = np.zeros(coarse.shape + flat.shape[1:], np.float32)
        for idx, wgt in zip(coarse.corners, coarse.weights):
            out += (wgt[..., None] if out.ndim == 3 else wgt) * np.take(flat, idx, axis=0)
        alone = coarse.weights.sum(axis=0) == 0
        out[alone] = np.take(flat, coarse.near[alone], axis=0)
    out[coarse.lost] = 0
    return out


def _gatherer(cache, key, g, settings, n_max, n_min=1):
    from ..gpu_passes import surface_gather
    if key not in cache:
        cache[key] = surface_gather.Gatherer(
            g.area, g.surface_id, g.normal, g.position, g.coverage, valid=g.valid,
            n_min=n_min, n_max=n_max, normal_threshold=float(settings.normal_threshold),
            seams=g.seams, objects=g.objects)
    return cache[key]


def prepare_level(cache, k, g, settings, level):
    """The coarse images (``coarsen``) of image ``k`` down to ``level`` and the gather at
    that level, made once into ``cache``: (the chain of Coarse, its Gatherer). The gather
    server makes the first picture's ahead, while the first photons are traced."""
    chain, gg, n_max = [], g, int(settings.n_max)
    for step in range(int(level)):
        if ("coarse", k, step) not in cache:
            cache[("coarse", k, step)] = coarsen(gg)
        chain.append(cache[("coarse", k, step)])
        gg = chain[-1].group
        n_max = max(1, n_max // 2)
    return chain, _gatherer(cache, ("gather", k, int(level)), gg, settings, n_max)


def release(cache):
    """Free the GL objects a refresh ``cache`` holds."""
    for value in cache.values():
        if hasattr(value, "release"):
            value.release()
    cache.clear()


def denoises(settings, g, flux, flux_sq):
    """Whether a refresh denoises this image, the bake's rule (bake_gather._denoise_fits)
    but from DENOISE_PER_TEXEL_FACTOR x its photons per texel (or per chart):
    ``settings.denoise`` 'OIDN' always, 'AUTO' from that many photons in charts that give
    the network room, 'NONE' never; never where OIDN does not load."""
    from . import denoise
    if settings.denoise not in ("AUTO", "OIDN") or not denoise.available()[0]:
        return False
    if settings.denoise == "OIDN":
        return True
    per_texel = denoise.photons_per_texel(flux, flux_sq, g.surface_id, g.valid)
    per_chart = per_texel * denoise.median_chart_texels(g.surface_id, g.valid)
    if per_texel < DENOISE_PER_TEXEL_FACTOR * denoise.MIN_PHOTONS_PER_TEXEL and \
            per_chart < DENOISE_PER_TEXEL_FACTOR * denoise.MIN_CHART_PHOTONS:
        return False
    return denoise.charts_fit(g.surface_id, g.valid)


def _denoise_input(cache, k, g, settings, flux, flux_a, flux_sq):
    """The denoiser's input as the bake gathers it (bake_gather.gather_surface with
    denoise.input_gather: the ungathered map), here in the GL thread: (irradiance
    (H, W, 3) float64, half A's luminance (H, W), radius (H, W))."""
    from . import denoise
    n_min, n_max, target = denoise.input_gather(1, settings.n_max, settings.start_noise)
    gatherer = _gatherer(cache, ("denoise", k), g, settings, n_max, n_min=n_min)
    result = gatherer.gather(flux, flux_sq=flux_sq, flux_a=flux_a, target_noise=target)
    return result.irradiance.astype(np.float64), result.lum_a, result.radius


def _denoise_run(g, settings, irradiance, lum_a, fraction_a):
    """The denoiser on that input, as the bake runs it (bake_gather.denoise_group):
    (denoised irradiance, the denoised halves for the noise figure, or None where
    ``lum_a`` is None)."""
    from . import denoise
    out = denoise.denoise_image(irradiance, g.surface_id, g.valid, g.area)
    mask = (g.surface_id > 0) & (g.coverage >= 0.999)
    halves = None if lum_a is None else denoise.denoise_halves(
        irradiance, out, lum_a, fraction_a, g.surface_id, g.valid, g.area, mask,
        seed=settings.seed)
    return out, halves


def view_rgba(groups, views, dirs, eye, settings, cache=None, quick=False):
    """Specular View (gpu_passes.view_gather, the bake's view_gather.apply): per image
    the light every texel sends toward ``eye``, from a refresh's ``views`` (irradiance,
    surface ids) and direction reservoirs ``dirs``, as lightmaps (H, W, 4). An
    image without view parameters, or no eye, keeps E/pi. ``cache`` (a refresh's) keeps
    each image's view gatherer: a new eye on the same ``dirs`` re-gathers only.
    ``quick``: the lobe at QUICK_VIEW_RADIUS at most (a picture while the eye moves)."""
    from . import lightmap

    out = []
    for k, (g, (irradiance, sid)) in enumerate(zip(groups, views)):
        pad = int(settings.chart_padding)
        if g.view_params is None or eye is None:
            out.append(lightmap.finish(irradiance, sid, pad))
            continue
        d = None if dirs is None else dirs[k]
        viewer = _viewer(cache, k, g, d, settings)
        try:
            if viewer.dirs is not d:
                viewer.photons(d)  # new photons (a refresh), not a new eye
            result = viewer.gather(irradiance, eye, QUICK_VIEW_RADIUS if quick else None)
        finally:
            if cache is None:
                viewer.release()
        # L toward the eye is stored as it is (finish divides by pi), as the bake does.
        out.append(lightmap.finish(np.pi * result.radiance, sid, pad))
    return out


def _viewer(cache, k, g, d, settings):
    """Image k's view_gather.ViewGatherer, kept in ``cache`` (when given) while its
    reservoirs' count stays."""
    from ..gpu_passes import view_gather
    reservoirs = None if d is None else int(d.reservoirs)
    key = ("view", k, reservoirs)
    if cache is not None and key in cache:
        return cache[key]
    # The lobe at the bake's smallest radius for its reservoirs (the bake's radius
    # where it denoises: its input gather's is 0), whatever the kernel picked: the
    # view gather's cost grows with the radius squared, and the first refreshes'
    # kernels are wide. (The diffuse lobe is the refresh's own E.)
    radius = np.full(g.surface_id.shape,
                     view_gather.spec_min_radius(reservoirs) if d is not None else 1)
    viewer = view_gather.ViewGatherer(
        g.area, g.surface_id, g.normal, g.position, g.valid, radius,
        view_gather.TexelParams(**g.view_params), settings.normal_threshold)
    if cache is not None:
        cache[key] = viewer
    return viewer


def review(groups, frame, eye, settings, cache=None):
    """``frame`` gathered again for another ``eye`` (the viewport moved): the view
    gather only, on the same photons (no re-tracing, no new diffuse gather, and with
    ``cache`` the view gatherers' reservoirs kept from the refresh). A new eye is
    gathered quick (``view_rgba``'s ``quick``), the same eye again (it stopped) fully."""
    start = time.perf_counter()
    quick = eye != frame.eye
    rgba = view_rgba(groups, frame.views, frame.dirs, eye, settings, cache, quick=quick)
    return dataclasses.replace(frame, rgba=rgba, eye=None if eye is None else tuple(eye),
                               quick=start if quick else 0.0,
                               gather_seconds=time.perf_counter() - start)


def reviews(groups, frame, eye):
    """Whether ``frame`` is gathered again for ``eye`` (``review``): the eye moved, or
    it stopped after a quick picture (VIEW_SETTLE_SECONDS ago)."""
    return frame is not None and viewing(groups) and (
        eye != frame.eye or
        0.0 < frame.quick <= time.perf_counter() - VIEW_SETTLE_SECONDS)


def moving(frame):
    """Whether the eye still moves: ``frame``'s view was gathered quick (``reviews``
    gathers it fully once the eye stops). No refresh starts then: a View refresh takes
    seconds on llvmpipe and would stall the next eye's picture; the photons traced
    meanwhile come with the first refresh after the eye stops."""
    return frame is not None and frame.quick > 0.0


def viewing(groups):
    """Whether a refresh of ``groups`` gathers for an eye (Specular View)."""
    return any(g.view_params is not None for g in groups)


def refresh(groups, totals, settings, target=None, cache=None, level=None, eye=None,
            wait=False, denoise=True):
    """Gather ``totals`` (Totals) for every image with the progressive target (or
    ``target``): the preview's picture (Frame). An image that passes the bake's
    denoiser rule (``denoises``) is the bake's denoised lightmap of these photons
    instead. ``cache``: a dict kept between refreshes of the same groups (the coarse
    texel maps and the gathers' GL objects live there; ``release(cache)`` frees them);
    ``level``: halvings of the resolution (None: by ``gather_level``, from the photons
    so far). ``wait``: the last picture (a denoised one measures its noise figure).
    ``denoise`` False: the kernel only (the fast refreshes after a start or an edit)."""
    from . import lightmap, noise
    from .lights import LUMINANCE

    start = time.perf_counter()
    own = cache is None
    cache = {} if own else cache
    if target is None:
        target = noise_target(totals.photons, settings.start_noise, settings.unit)
    f = totals.photons_a / max(totals.photons, 1)
    rgba, irr_all, noise_groups, radii, levels, views = [], [], [], [], [], []
    any_denoised = False
    try:
        for k, (g, flux, flux_a, flux_sq) in enumerate(
                zip(groups, totals.flux, totals.flux_a, totals.flux_sq)):
            covered = g.surface_id > 0
            mask = covered & (g.coverage >= 0.999)
            if g.valid is not None:
                mask &= g.valid
            chain = []
            if denoise and denoises(settings, g, flux, flux_sq):
                # The bake's denoised lightmap of these photons. Its noise figure needs
                # both halves denoised too (two more filter calls): every
                # DENOISE_NOISE_EVERY-th denoised refresh from the second (and always
                # without a cache, or with ``wait``: the final picture).
                count = cache.get(("denoises", k), 0)
                cache[("denoises", k)] = count + 1
                measure = own or wait or count % DENOISE_NOISE_EVERY == 1
                any_denoised = True
                lv = 0
                irr0, lum0, radius_map = _denoise_input(cache, k, g, settings, flux, flux_a,
                                                        flux_sq)
                irradiance, halves = _denoise_run(g, settings, irr0, lum0 if measure else None,
                                                  f)
                radius = radius_map[covered]
            else:
                lv = gather_level(flux, flux_sq, covered, target) if level is None else int(level)
                chain, gatherer = prepare_level(cache, k, g, settings, lv)
                gg = chain[-1].group if chain else g
                maps = (flux, flux_a, flux_sq)
                for c in chain:
                    maps = coarse_maps(c, *maps)
                result = gatherer.gather(maps[0], flux_sq=maps[2], flux_a=maps[1],
                                         target_noise=float(target))
                both = np.concatenate([result.irradiance, result.lum_a[..., None]], axis=-1)
                for c in reversed(chain):
                    both = upsample(c, both, smooth=True)
                irradiance = both[..., :3].astype(np.float64)
                lum_a = both[..., 3].astype(np.float64)
                gathered = gg.surface_id > 0  # the radii in texels of this image
                radius = result.radius[gathered] * 2.0 ** lv
                halves = (None, lum_a / f, (irradiance @ LUMINANCE - lum_a) / (1.0 - f),
                          mask) if 0.0 < f < 1.0 else None
            if chain and ("reached", k, lv) not in cache:
                reached = np.ones(chain[-1].group.surface_id.shape, bool)
                for c in reversed(chain):
                    reached = upsample(c, reached)
                cache[("reached", k, lv)] = reached
            levels.append(lv)
            if g.shading is not None:
                from . import normal_maps
                irradiance = normal_maps.scale_irradiance(
                    irradiance, g.normal, None, *g.shading,
                    uncorrected=normal_maps.uncorrected_of(g.shading))
            if g.direct is not None:
                irradiance[covered] += g.direct
            if g.dark is not None:
                irradiance[g.dark] = 0.0
            sid = g.surface_id if g.valid is None else np.where(g.valid, g.surface_id, 0)
            if chain:  # texels no block of their island reaches: dilated
                sid = np.where(cache[("reached", k, lv)], sid, 0)
            views.append((irradiance, sid))
            rgba.append(lightmap.finish(irradiance, sid, int(settings.chart_padding)))
            irr_all.append(irradiance)
            if halves is not None:
                noise_groups.append((irradiance @ LUMINANCE,) + tuple(halves[1:]))
            radii.append(radius)
    finally:
        if own:
            release(cache)
    if eye is not None and viewing(groups):
        rgba = view_rgba(groups, views, totals.dirs, eye, settings, None if own else cache)
    estimate = noise.relative_noise_rms(noise_groups, f)
    relative = None if estimate is None else estimate.relative
    if len(noise_groups) == len(rgba):
        cache["noise"] = relative
    else:
        # A denoised picture whose halves were not denoised this time: the last figure
        # (the kernel's before the first: it errs high, the noise only falls).
        relative = cache.get("noise")
    radii = np.concatenate(radii) if radii else np.zeros(0)
    return Frame(rgba=rgba, photons=totals.photons, rounds=totals.rounds,
                 noise=relative, target=float(target),
                 gather_seconds=time.perf_counter() - start,
                 radius_median=float(np.median(radii)) if radii.size else 0.0,
                 irradiance=irr_all, level=max(levels) if levels else 0,
                 denoised=any_denoised, views=views, dirs=totals.dirs,
                 eye=None if eye is None else tuple(eye))


def schedule_clock(t, edit_time):
    """Seconds from ``edit_time``, the first refresh after the start or the last edit
    (None: none yet, 0), to ``t``: the refresh schedule's clock (``refresh_period``). It
    counts from the first picture, not the press: at 512^2 on a loaded machine the first
    picture alone took ~3 s, the whole fast phase."""
    return 0.0 if edit_time is None else float(t) - float(edit_time)


def fast(since):
    """Whether a refresh ``since`` seconds after the first picture since the start or
    the last edit is a fast one (every REFRESH_SECONDS, the kernel only: FAST_SECONDS)."""
    return float(since) < FAST_SECONDS


def refresh_period(frame, since, seconds=REFRESH_SECONDS):
    """Seconds from the start of ``frame``'s refresh, made ``since`` seconds after the
    first picture since the start or the last edit (``schedule_clock``), to the next
    one's: ``seconds`` while fast, then SPACING_GROWTH x ``since`` (at least
    ``seconds``, at most MAX_SPACING); after a denoised refresh at least what it took
    and DENOISE_PAUSE x that again (at most MAX_PAUSE s more), so the tracing workers
    keep a share of the cores."""
    period = float(seconds)
    if not fast(since):
        period = min(MAX_SPACING, max(period, SPACING_GROWTH * float(since)))
    if frame is None or not frame.denoised:
        return period
    g = float(frame.gather_seconds)
    return max(period, g + min(DENOISE_PAUSE * g, MAX_PAUSE))


# ----------------------------------------------------------------------------- the loop

class Session:
    """The progressive loop in one process: workers trace, ``step()`` refreshes when a
    refresh is due (and traces a round itself when there are no workers). Used headless
    (``preview(duration=S)``) and by the benchmark; the UI runs ``refresh`` in the gather
    server instead (``GatherServer``)."""

    def __init__(self, groups, trace_args, settings, processes=1, limit=0,
                 refresh_seconds=REFRESH_SECONDS):
        self.groups = groups
        self.settings = settings
        self.refresh_seconds = float(refresh_seconds)
        self.workers = TraceWorkers(**trace_args, processes=processes, limit=limit)
        self.frame = None
        self.frames = 0
        self.started = time.perf_counter()
        self._last_refresh = None
        self.cache = {}  # the refreshes' coarse maps and GL objects (refresh)
        self.eye = None  # Specular View: the eye the pictures are gathered for
        # The first refresh after the start or the last edit (None: none yet), where the
        # refresh schedule counts from (refresh_period).
        self.edit_time = None

    def edited(self):
        """A light edit kept the loop: the refresh schedule starts again (fast: every
        REFRESH_SECONDS, the kernel only, for FAST_SECONDS)."""
        self.edit_time = None

    def step(self, force=False):
        """Trace (unforked) or wait a little, and refresh when due; returns the new Frame
        or None."""
        if reviews(self.groups, self.frame, self.eye):
            # The eye moved: the same photons gathered for it, no re-tracing.
            self.frame = review(self.groups, self.frame, self.eye, self.settings, self.cache)
            self.frames += 1
            return self.frame
        if not self.workers.forked:
            self.workers.trace_one()
        else:
            time.sleep(0.01)
        now = time.perf_counter()
        due = not moving(self.frame) and (
            self._last_refresh is None or now - self._last_refresh >= refresh_period(
                self.frame, schedule_clock(self._last_refresh, self.edit_time),
                self.refresh_seconds))
        if not (due or force):
            return None
        totals = self.workers.totals()
        if totals is None:
            return None
        if self.frame is not None and totals.photons == self.frame.photons and not force:
            return None
        self._last_refresh = now
        self.edit_time = now if self.edit_time is None else self.edit_time
        self.frame = refresh(self.groups, totals, self.settings, cache=self.cache,
                             eye=self.eye, denoise=not fast(now - self.edit_time))
        self.frames += 1
        return self.frame

    def run_for(self, seconds, on_frame=None):
        """Run the loop for ``seconds``; the last Frame is gathered from every photon
        traced by then (the workers are stopped and drained first)."""
        deadline = self.started + float(seconds)
        while time.perf_counter() < deadline:
            frame = self.step()
            if frame is not None and on_frame is not None:
                on_frame(frame)
        self.workers.stop(drain=True)
        totals = self.workers.totals()
        if totals is not None:
            self.frame = refresh(self.groups, totals, self.settings, cache=self.cache,
                                 eye=self.eye, wait=True)
            self.frames += 1
            if on_frame is not None:
                on_frame(self.frame)
        return self.frame

    def close(self):
        self.workers.close()
        release(self.cache)


# ----------------------------------------------------------------------------- server

def _send(stream, obj):
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(struct.pack("<Q", len(data)))
    stream.write(data)
    stream.flush()


def _receive(stream):
    head = stream.read(8)
    if len(head) < 8:
        return None
    (n,) = struct.unpack("<Q", head)
    return pickle.loads(stream.read(n))


class FrameBuffer:
    """Two copies of every image's (H, W, 4) float32 lightmap in shared memory, and a
    float64 header [frame, front, photons, rounds, noise (-1: none), target,
    gather seconds, radius median, session, denoised]. The writer fills the back copy, then flips."""

    def __init__(self, image_sizes, name=None):
        self.image_sizes = [tuple(map(int, s)) for s in image_sizes]
        texels = sum(w * h for w, h in self.image_sizes)
        self.owner = name is None
        self.size = _HEADER * 8 + 2 * texels * 4 * 4
        self.shm = _Block(self.size, name)
        self.name = self.shm.name
        self.header = np.ndarray((_HEADER,), dtype=np.float64, buffer=self.shm.buf)
        self.copies = []
        for c in range(2):
            views, offset = [], _HEADER * 8 + c * texels * 16
            for w, h in self.image_sizes:
                views.append(np.ndarray((h, w, 4), dtype=np.float32, buffer=self.shm.buf,
                                        offset=offset))
                offset += w * h * 16
            self.copies.append(views)
        if self.owner:
            self.header[:] = 0.0

    def write(self, frame, session=0):
        back = 1 - int(self.header[1])
        for view, rgba in zip(self.copies[back], frame.rgba):
            view[...] = rgba
        self.header[2:8] = (frame.photons, frame.rounds,
                            -1.0 if frame.noise is None else frame.noise, frame.target,
                            frame.gather_seconds, frame.radius_median)
        self.header[8] = session
        self.header[9] = 1.0 if frame.denoised else 0.0
        self.header[1] = back
        self.header[0] += 1

    def frame_number(self):
        return int(self.header[0])

    def front(self):
        """The newest lightmaps (views into shared memory: copy or use at once)."""
        return self.copies[int(self.header[1])]

    def stats(self):
        h = self.header
        return {"frame": int(h[0]), "photons": int(h[2]), "rounds": int(h[3]),
                "noise": None if h[4] < 0 else float(h[4]), "target": float(h[5]),
                "gather_seconds": float(h[6]), "radius_median": float(h[7]),
                "session": int(h[8]), "denoised": bool(h[9])}

    def close(self):
        self.header = None
        self.copies = []
        self.shm.close()


def serve(stdin, stdout):
    """The gather server: reads ("start", inputs block, size, session), ("stop",) and
    ("quit",) messages from ``stdin``. The inputs (per-group maps, refresh settings, slot
    names, image sizes, frame buffer name) come pickled in a shared block that the server
    unlinks once read, so no message is large and the Blender process never waits on
    this one (it may be inside a gather for seconds). While started it refreshes from
    the slots every REFRESH_SECONDS into the frame buffer, tagged with the session.
    Answers only "quit"; exits when stdin closes (its parent went away)."""
    import threading
    inbox = []
    lock = threading.Lock()
    closed = threading.Event()

    def reader():
        while True:
            msg = _receive(stdin)
            with lock:
                inbox.append(msg if msg is not None else ("quit",))
            if msg is None or msg[0] == "quit":
                closed.set()
                return

    threading.Thread(target=reader, daemon=True).start()
    from ..gpu_passes import gl_context
    gl_context.get_context()  # made while Blender still reads the scene
    state = None
    inputs = None
    cache = {}  # kept while the inputs stay the same (refresh)
    last = 0.0
    last_photons = -1
    eye = None    # Specular View: the viewport's eye, ("eye", xyz) messages
    edit_time = None  # the first refresh since the last start (a restart or an edit)
    frame = None  # the last picture (gathered again for a new eye)
    while True:
        with lock:
            messages, inbox[:] = list(inbox), []
        for msg in messages:
            if msg[0] == "eye":
                eye = tuple(msg[1])
                continue
            frame = None
            if state is not None:
                for slots, _ in state["parts"]:
                    for slot in slots:
                        slot.close()
                state["buffer"].close()
                state = None
            if msg[0] == "start":
                _, block_name, size, session, parts = msg
                try:
                    if block_name is not None:  # None: the inputs of the last start
                        block = _Block(size, block_name)
                        try:
                            inputs = pickle.loads(bytes(block.buf[:size]))
                        finally:
                            block.close()
                            _unlink(block_name)
                        release(cache)
                    groups, settings, sizes, buffer_name = inputs
                    state = {"groups": [GroupInputs(**g) for g in groups],
                             "settings": RefreshSettings(**settings), "session": session,
                             "parts": [([Slot(sizes, name=n, directions=settings["directions"])
                                         for n in names], scale)
                                       for names, scale in parts],
                             "buffer": FrameBuffer(sizes, name=buffer_name)}
                except (OSError, TypeError, ValueError):
                    # Its blocks are gone already: the preview was stopped or restarted
                    # again while this gather ran. A later message says what to do.
                    state = None
                if state is not None and block_name is not None:
                    # The first pictures' level (few photons: the coarsest), made while
                    # the workers trace the first round.
                    for k, g in enumerate(state["groups"]):
                        prepare_level(cache, k, g, state["settings"], MAX_LEVEL)
                last, last_photons = 0.0, -1
                edit_time = None
            elif msg[0] == "quit":
                try:
                    _send(stdout, ("ok", "quit"))
                except OSError:
                    pass
                return
        if state is not None and reviews(state["groups"], frame, eye):
            # The view moved: the same photons gathered for the new eye, no re-tracing.
            frame = review(state["groups"], frame, eye, state["settings"], cache)
            state["buffer"].write(frame, state["session"])
            continue
        if state is None or moving(frame) or \
                time.perf_counter() - last < refresh_period(frame, schedule_clock(last, edit_time)):
            closed.wait(0.01)
            continue
        totals = combine(state["parts"])
        if totals is None or totals.photons == last_photons:
            closed.wait(0.01)
            continue
        last, last_photons = time.perf_counter(), totals.photons
        edit_time = last if edit_time is None else edit_time
        frame = refresh(state["groups"], totals, state["settings"], cache=cache, eye=eye,
                        denoise=not fast(last - edit_time))
        state["buffer"].write(frame, state["session"])


def _unlink(name):
    if name:
        try:
            os.unlink(os.path.join("/dev/shm", name))
        except (FileNotFoundError, OSError):
            pass


class GatherServer:
    """The gather in its own Python process (spawned, not forked: a GL driver does not
    survive a fork of a process that has a context), so the Blender process only copies
    finished lightmaps. Needs numpy and moderngl importable by ``sys.executable`` with
    the parent's ``sys.path``. Nothing here waits for the server but ``close``."""

    def __init__(self):
        import subprocess
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
        here = os.path.dirname(os.path.abspath(__file__))
        self.proc = subprocess.Popen(
            [sys.executable, "-u", os.path.join(here, "preview_loop.py"),
             "--serve"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
            close_fds=True)
        self.session = 0
        self._handed = []  # input blocks the server has not unlinked yet (if it died)

    def _post(self, *msg):
        if self.proc.poll() is not None:
            raise RuntimeError("the preview's gather server exited")
        _send(self.proc.stdin, msg)

    def start(self, groups, settings, parts, frame_buffer, same_inputs=False):
        """Start (or restart) refreshing; returns the session id its frames carry.
        ``parts``: combine's (slots, rgb scale) per light group. same_inputs: the groups
        and settings of the last start (a light changed: only the slots or the scales
        are new), not sent again."""
        self.session += 1
        parts = [([s.name for s in slots], [float(v) for v in scale]) for slots, scale in parts]
        if same_inputs:
            self._post("start", None, 0, self.session, parts)
            return self.session
        # Plain dicts: the server loads the engine under another package name, so the
        # dataclasses would not unpickle there.
        data = pickle.dumps(([dict(vars(g)) for g in groups], dict(vars(settings)),
                             frame_buffer.image_sizes, frame_buffer.name),
                            protocol=pickle.HIGHEST_PROTOCOL)
        block = _Block(len(data))
        block.buf[:len(data)] = data
        name = block.name
        block.path = None  # handed over: the server unlinks it once read
        block.close()
        self._handed = [n for n in self._handed
                        if os.path.exists(os.path.join("/dev/shm", n))] + [name]
        self._post("start", name, len(data), self.session, parts)
        return self.session

    def set_eye(self, eye):
        """Specular View: gather for this eye from now on (the same photons again at
        once, no re-tracing)."""
        self._post("eye", tuple(float(v) for v in eye))

    def stop(self):
        if self.proc.poll() is None:
            try:
                self._post("stop")
            except (BrokenPipeError, RuntimeError, OSError):
                pass

    def close(self, wait=1.0):
        if self.proc.poll() is None:
            try:
                self._post("quit")
                self.proc.wait(wait)
            except Exception:  # noqa: BLE001 - busy in a gather or gone: end it
                pass
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5.0)
        for stream in (self.proc.stdin, self.proc.stdout):
            try:
                stream.close()
            except OSError:
                pass
        for name in self._handed:
            _unlink(name)
        self._handed = []


def _load_engine_package():
    """Run as a script: load the add-on's folder as a bare package ``photon_gather_engine``
    (its ``__init__``, which imports bpy, is not run), so the gather server imports only
    the engine and the GL passes beside it (``engine``, ``gpu_passes``)."""
    import importlib
    import types
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    package = types.ModuleType("photon_gather_engine")
    package.__path__ = [root]
    sys.modules["photon_gather_engine"] = package
    return importlib.import_module("photon_gather_engine.engine.preview_loop")


if __name__ == "__main__" and "--serve" in sys.argv:
    _protocol_out = sys.stdout.buffer
    sys.stdout = sys.stderr  # anything printed must not corrupt the protocol
    engine = _load_engine_package()
    engine.serve(sys.stdin.buffer, _protocol_out)
