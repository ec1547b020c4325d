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
- **Slots** (``Slot``): one shared-memory block per worker process, holding the sums of
  the rounds it traced (sum n_r flux_r, sum n_r flux_a_r, sum n_r^2 flux_sq_r, photons),
  written under a sequence lock. The reader (the refresh) sums the slots; nothing is
  pickled per round and the Blender process does no merging at all.
- **Workers** (``TraceWorkers``): forked processes (they inherit the BVHTree, as the bake's
  workers do) that claim round numbers from a shared counter until told to stop. With
  one process (or off Linux) the rounds are traced in the calling process between
  refreshes (``Session.step``).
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
  ``serve()`` runs it in a separate Python process (the UI path: the gather holds the
  GIL for its whole readback, hundreds of ms at 512^2 on llvmpipe, so a thread would
  stall Blender), writing the lightmaps into a shared double buffer the Blender process
  copies into its images.
"""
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
FIRST_ROUNDS = 2             # ... but the first rounds are a quarter of it (first picture)


def round_photons(r):
    """Photons of preview round r (the bake that Keep equals traces the same list)."""
    return ROUND_PHOTONS // 4 if int(r) < FIRST_ROUNDS else ROUND_PHOTONS
REFRESH_SECONDS = 0.5        # how often the preview re-gathers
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


def _layout(image_sizes):
    """(name, shape) of the float64 arrays of one slot, per image."""
    out = []
    for k, (w, h) in enumerate(image_sizes):
        out += [(("flux", k), (int(h), int(w), 3)), (("flux_a", k), (int(h), int(w), 3)),
                (("flux_sq", k), (int(h), int(w)))]
    return out


class Slot:
    """One worker's sums of the rounds it traced, in shared memory (module docstring).
    header: [seq, rounds, photons, photons_a, ...] int64; seq is odd while writing."""

    def __init__(self, image_sizes, name=None):
        self.image_sizes = [tuple(map(int, s)) for s in image_sizes]
        layout = _layout(self.image_sizes)
        size = _HEADER * 8 + sum(8 * int(np.prod(shape)) for _, shape in layout)
        self.owner = name is None
        self.shm = _Block(size, name)
        self.name = self.shm.name
        buf = self.shm.buf
        self.header = np.ndarray((_HEADER,), dtype=np.int64, buffer=buf)
        self.arrays = {}
        offset = _HEADER * 8
        for key, shape in layout:
            self.arrays[key] = np.ndarray(shape, dtype=np.float64, buffer=buf, offset=offset)
            offset += 8 * int(np.prod(shape))
        # A fresh block is zero already (ftruncate, anonymous mapping).

    def add(self, result):
        """Add one round's TraceResult (photon-weighted sums, as the bake combines)."""
        n = float(result.photons_emitted)
        self.header[0] += 1
        try:
            for k in range(len(self.image_sizes)):
                self.arrays[("flux", k)] += result.flux[k] * n
                self.arrays[("flux_a", k)] += np.asarray(result.flux_a[k], np.float64) * n
                self.arrays[("flux_sq", k)] += result.flux_sq[k] * (n * n)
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


def combine(slots):
    """Sum the slots into Totals (None if a slot could not be read or nothing traced)."""
    rounds = photons = photons_a = 0
    sums = None
    for slot in slots:
        snap = slot.snapshot()
        if snap is None:
            return None
        r, p, pa, arrays = snap
        rounds, photons, photons_a = rounds + r, photons + p, photons_a + pa
        if sums is None:
            sums = arrays
        else:
            for key in sums:
                sums[key] += arrays[key]
    if not photons or sums is None:
        return None
    n = len(slots[0].image_sizes)
    return Totals(rounds, photons, photons_a,
                  [sums[("flux", k)] / photons for k in range(n)],
                  [(sums[("flux_a", k)] / photons).astype(np.float32) for k in range(n)],
                  [sums[("flux_sq", k)] / float(photons) ** 2 for k in range(n)])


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


def _worker_main(index, counter, stop, limit):
    """A forked worker: the job and its slot are inherited (the shared mapping too), so
    nothing is attached by name here (that would confuse the resource tracker the
    worker shares with its parent) and nothing is closed (the parent owns the block)."""
    from . import photon_tracing
    job = _JOB
    slot = job["slots"][index]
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
            with counter.get_lock():
                r = counter.value
                counter.value += 1
            if limit and r >= limit:
                break
            result = photon_tracing.trace(
                job["scene"], job["lights"], job["emitters"], round_photons(r),
                job["max_bounces"], job["seed"], store_first_hit=False, processes=1,
                round_index=r, daylight=job.get("daylight"))
            # A terminate (SIGTERM) waits for the add to end: the slot is never left
            # half written, so a stop without drain still reads whole rounds.
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
            try:
                slot.add(result)
            finally:
                signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
    except KeyboardInterrupt:
        pass


class TraceWorkers:
    """Forked processes tracing rounds into their slots until ``stop``; ``processes`` <= 1
    (or no fork) traces in the caller through ``trace_one``."""

    def __init__(self, scene, lights, emitters, max_bounces, seed, processes, image_sizes,
                 limit=0, fork=False, nice=0, daylight=None):
        import multiprocessing
        self.scene, self.lights, self.emitters = scene, lights, list(emitters or ())
        self.daylight = daylight  # world_light.Daylight: the World, suns, portals
        self.max_bounces, self.seed = int(max_bounces), int(seed)
        self.image_sizes = [tuple(map(int, s)) for s in image_sizes]
        self.limit = int(limit)
        self.forked = (processes > 1 or fork) and sys.platform.startswith("linux")
        count = max(1, int(processes)) if self.forked else 1
        self.slots = [Slot(self.image_sizes) for _ in range(count)]
        self.processes = []
        self._next = 0
        if self.forked:
            ctx = multiprocessing.get_context("fork")
            self.counter = ctx.Value("q", 0)
            self.stop_event = ctx.Event()
            _JOB.clear()
            _JOB.update(scene=scene, lights=lights, emitters=self.emitters,
                        max_bounces=self.max_bounces, seed=self.seed, slots=self.slots,
                        nice=int(nice), daylight=daylight)
            try:
                for k, slot in enumerate(self.slots):
                    p = ctx.Process(target=_worker_main, name=f"photon_gather_preview_{k}",
                                    args=(k, self.counter, self.stop_event, self.limit),
                                    daemon=True)
                    p.start()
                    self.processes.append(p)
            finally:
                _JOB.clear()

    def trace_one(self):
        """Trace the next round here (unforked mode); False once ``limit`` is reached."""
        from . import photon_tracing
        if self.limit and self._next >= self.limit:
            return False
        result = photon_tracing.trace(self.scene, self.lights, self.emitters,
                                      round_photons(self._next),
                                      self.max_bounces, self.seed, store_first_hit=False,
                                      processes=1, round_index=self._next,
                                      daylight=self.daylight)
        self._next += 1
        self.slots[0].add(result)
        return True

    def alive(self):
        return any(p.is_alive() for p in self.processes)

    def done(self):
        """True once every round up to ``limit`` is traced (never without a limit)."""
        if self.forked:
            return bool(self.limit) and not self.alive()
        return bool(self.limit) and self._next >= self.limit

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
        return combine(self.slots)

    def close(self):
        self.stop()
        for slot in self.slots:
            slot.close()
        self.slots = []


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


@dataclass
class RefreshSettings:
    n_max: int = 16
    normal_threshold: float = 0.9
    chart_padding: int = 4
    start_noise: float = START_NOISE
    unit: int = SCHEDULE_UNIT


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


def refresh(groups, totals, settings, target=None):
    """Gather ``totals`` (Totals) for every image with the progressive target (or
    ``target``): the preview's picture (Frame)."""
    from . import lightmap, noise
    from ..gpu_passes import surface_gather
    from .lights import LUMINANCE

    start = time.perf_counter()
    if target is None:
        target = noise_target(totals.photons, settings.start_noise, settings.unit)
    rgba, irr_all, noise_groups, radii = [], [], [], []
    for g, flux, flux_a, flux_sq in zip(groups, totals.flux, totals.flux_a, totals.flux_sq):
        args = (flux, g.area, g.surface_id, g.normal, g.position, g.coverage)
        kwargs = dict(flux_sq=flux_sq, flux_a=flux_a, valid=g.valid, n_min=1,
                      n_max=int(settings.n_max), target_noise=float(target),
                      normal_threshold=float(settings.normal_threshold), seams=g.seams,
                      objects=g.objects)
        result = surface_gather.gather_surface(*args, **kwargs)
        if result is None:
            result = surface_gather.gather_surface_numpy(*args, **kwargs)
        irradiance = result.irradiance.astype(np.float64)
        indirect = irradiance.copy()
        covered = g.surface_id > 0
        if g.direct is not None:
            irradiance[covered] += g.direct
        sid = g.surface_id if g.valid is None else np.where(g.valid, g.surface_id, 0)
        rgba.append(lightmap.finish(irradiance, sid, int(settings.chart_padding)))
        irr_all.append(irradiance)
        mask = covered & (g.coverage >= 0.999)
        if g.valid is not None:
            mask &= g.valid
        noise_groups.append((indirect @ LUMINANCE, result.lum_a, irradiance @ LUMINANCE, mask))
        radii.append(result.radius[covered])
    estimate = noise.estimate_from_halves(noise_groups, totals.photons_a / max(totals.photons, 1))
    radii = np.concatenate(radii) if radii else np.zeros(0)
    return Frame(rgba=rgba, photons=totals.photons, rounds=totals.rounds,
                 noise=None if estimate is None else estimate.relative, target=float(target),
                 gather_seconds=time.perf_counter() - start,
                 radius_median=float(np.median(radii)) if radii.size else 0.0,
                 irradiance=irr_all)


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

    def step(self, force=False):
        """Trace (unforked) or wait a little, and refresh when due; returns the new Frame
        or None."""
        if not self.workers.forked:
            self.workers.trace_one()
        else:
            time.sleep(0.01)
        now = time.perf_counter()
        due = self._last_refresh is None or now - self._last_refresh >= self.refresh_seconds
        if not (due or force):
            return None
        totals = self.workers.totals()
        if totals is None:
            return None
        if self.frame is not None and totals.photons == self.frame.photons and not force:
            return None
        self._last_refresh = now
        self.frame = refresh(self.groups, totals, self.settings)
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
            self.frame = refresh(self.groups, totals, self.settings)
            self.frames += 1
            if on_frame is not None:
                on_frame(self.frame)
        return self.frame

    def close(self):
        self.workers.close()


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
    gather seconds, radius median, session]. The writer fills the back copy, then flips."""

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
                "session": int(h[8])}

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
    last = 0.0
    last_photons = -1
    while True:
        with lock:
            messages, inbox[:] = list(inbox), []
        for msg in messages:
            if state is not None:
                for slot in state["slots"]:
                    slot.close()
                state["buffer"].close()
                state = None
            if msg[0] == "start":
                _, block_name, size, session, slot_names = msg
                try:
                    if block_name is not None:  # None: the inputs of the last start
                        block = _Block(size, block_name)
                        try:
                            inputs = pickle.loads(bytes(block.buf[:size]))
                        finally:
                            block.close()
                            _unlink(block_name)
                    groups, settings, sizes, buffer_name = inputs
                    state = {"groups": [GroupInputs(**g) for g in groups],
                             "settings": RefreshSettings(**settings), "session": session,
                             "slots": [Slot(sizes, name=n) for n in slot_names],
                             "buffer": FrameBuffer(sizes, name=buffer_name)}
                except (OSError, TypeError, ValueError):
                    # Its blocks are gone already: the preview was stopped or restarted
                    # again while this gather ran. A later message says what to do.
                    state = None
                last, last_photons = 0.0, -1
            elif msg[0] == "quit":
                try:
                    _send(stdout, ("ok", "quit"))
                except OSError:
                    pass
                return
        if state is None or time.perf_counter() - last < REFRESH_SECONDS:
            closed.wait(0.01)
            continue
        totals = combine(state["slots"])
        if totals is None or totals.photons == last_photons:
            closed.wait(0.01)
            continue
        last, last_photons = time.perf_counter(), totals.photons
        frame = refresh(state["groups"], totals, state["settings"])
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

    def start(self, groups, settings, slots, frame_buffer, same_inputs=False):
        """Start (or restart) refreshing; returns the session id its frames carry.
        same_inputs: the groups and settings of the last start (a light changed: only
        the slots are new), not sent again."""
        self.session += 1
        if same_inputs:
            self._post("start", None, 0, self.session, [s.name for s in slots])
            return self.session
        # Plain dicts: the server loads the engine under another package name, so the
        # dataclasses would not unpickle there.
        data = pickle.dumps(([dict(vars(g)) for g in groups], dict(vars(settings)),
                             slots[0].image_sizes, frame_buffer.name),
                            protocol=pickle.HIGHEST_PROTOCOL)
        block = _Block(len(data))
        block.buf[:len(data)] = data
        name = block.name
        block.path = None  # handed over: the server unlinks it once read
        block.close()
        self._handed = [n for n in self._handed
                        if os.path.exists(os.path.join("/dev/shm", n))] + [name]
        self._post("start", name, len(data), self.session, [s.name for s in slots])
        return self.session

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
