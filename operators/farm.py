"""One bake spread over a render farm, on the Blender side: the batch sub-commands
``farm-prepare``, ``farm-trace`` and ``farm-merge`` (``flamenco/photon_gather_bake.js``
runs them as Flamenco tasks) and ``FarmJob``, a ``BakeJob`` whose stages are split over
them.

- ``farm-prepare [bake options] --output DIR``: reads the scene, builds the atlas, the
  texel maps and the valid texels once and writes them, with the settings and the photon
  chunk count, to ``DIR/photon_gather_farm/layout.npz``. The .blend is not changed.
- ``farm-trace --output DIR (--part I --parts N | --chunks A:B)``: traces its range of
  photon chunks against the prepared layout into a partial file beside it.
- ``farm-merge --output DIR``: checks that the partial files cover every chunk once,
  adds them up (exactly: ``engine/photon_sums.py``), gathers, writes the EXRs and
  ``DIR/<name>_baked.blend``, like ``bake --output DIR`` with the same settings, whose
  lightmaps it equals bit for bit.

The engine side (layout and partial files, their checks) is ``engine/farm.py``."""
import os
import time

from ..engine import farm as farm_engine
from ..engine import photon_tracing
from ..engine.errors import BakeError
from ..engine.settings import BakeSettings
from . import pipeline

ACTIONS = ("farm-prepare", "farm-trace", "farm-merge")


def add_parsers(sub):
    """The three sub-commands, on the batch command's sub-parsers."""
    from . import batch

    prepare = sub.add_parser(
        "farm-prepare", help="farm step 1: write the bake's layout (atlas, texel maps, "
        "settings) to OUTPUT/photon_gather_farm")
    batch.add_bake_options(prepare)  # --output among them; farm-prepare requires it
    trace = sub.add_parser(
        "farm-trace", help="farm step 2: trace one part of the photons into a partial file")
    _require_output(trace)
    trace.add_argument("--part", type=int, help="which part, 1 to --parts")
    trace.add_argument("--parts", type=int, help="how many parts the photons are split into")
    trace.add_argument("--chunks", help="or a range of photon chunks A:B (A to B-1; "
                       "farm-prepare prints how many there are)")
    trace.add_argument("--processes", type=int, default=None,
                       help="photon-tracing processes of this task (0 = one per core; "
                            "default: the prepared setting)")
    merge = sub.add_parser(
        "farm-merge", help="farm step 3: add up the partial files, gather, write the "
        "lightmaps and OUTPUT/<name>_baked.blend")
    _require_output(merge)
    merge.add_argument("--no-save", action="store_true",
                       help="write the EXRs but not the baked .blend")


def _require_output(parser):
    parser.add_argument("--output", required=True,
                        help="the bake's output folder, shared by every task of the job "
                             "(the layout and partial files go to OUTPUT/photon_gather_farm)")


class FarmJob(pipeline.BakeJob):
    """A BakeJob whose stages run in separate processes, on separate machines."""

    def __init__(self, context, settings, output, objects=None):
        super().__init__(context, settings, objects=objects)
        # The saved layout is the user's as it is: a farm bake keeps the direct path.
        self.engine.resample = False
        self.folder = farm_engine.farm_folder(output)
        self.requested = settings

    def _plan(self):
        s = self.settings
        return photon_tracing.plan(self.engine.tscene, self.engine.lights,
                                   self.engine.emitters, s.photons, s.max_bounces,
                                   self.engine.daylight)

    def _fingerprint(self):
        e = self.engine
        return farm_engine.scene_fingerprint(e.scene, e.lights, e.emitters, e.daylight)

    def prepare(self):
        """Read, build the atlas and texel maps, find the invalid texels, write the
        layout. Returns the chunk count."""
        engine = self.engine
        engine.t0 = time.perf_counter()
        self._read_scene()
        fingerprint = self._fingerprint()  # of the scene as read (as every task reads it)
        if self.requested.denoiser == "AUTO":
            # What AUTO runs here (OIDN where it loads) is what the merge must run.
            self.requested = self.requested.with_changes(denoiser=engine.denoiser)
        self._build_uvs()
        self._texel_maps()
        engine.tscene = engine.trace_scene()
        engine.measure_daylight()
        engine.find_invalid_texels()
        n_chunks = self._plan().n_chunks
        farm_engine.save_layout(self.folder, engine, self.requested,
                                [r.name for r in self.bake_records], n_chunks,
                                fingerprint)
        return n_chunks

    def load(self, meta, arrays):
        """Read the scene and take the prepared layout (refused where the .blend is not
        the prepared one)."""
        engine = self.engine
        engine.t0 = time.perf_counter()
        self._read_scene()
        if self._fingerprint() != meta["fingerprint"]:
            raise BakeError("This .blend is not the one the farm bake was prepared from (its "
                            "meshes, materials or lights differ); run 'farm-prepare' again")
        farm_engine.apply_layout(engine, meta, arrays)
        engine.tscene = engine.trace_scene()
        # The daylight pilot (deterministic: the seed's rays) sets each daylight source's
        # photon share, so every task measures it as the prepare did.
        engine.measure_daylight()

    def trace(self, meta, first, last, name):
        s = self.settings
        sums = photon_tracing.trace_chunks(
            self.engine.tscene, self.engine.lights, self.engine.emitters, s.photons,
            s.max_bounces, s.seed, store_first_hit=False, chunks=range(first, last),
            processes=photon_tracing.available_processes(s.processes),
            daylight=self.engine.daylight)
        return farm_engine.save_partial(self.folder, name, sums, meta, first, last)

    def merge(self, meta):
        """Add up the partial files, gather and write into Blender (in a transaction,
        as a bake does). Returns the BakeReport."""
        sums, _ = farm_engine.load_partials(self.folder, meta)
        # The trace's seconds: the tasks' chunk seconds added up (so the report's rays/s
        # is one tracing process's rate).
        result = photon_tracing.finish(sums, self._plan(), sums.chunk_seconds, 1,
                                       self.report.tracer)
        try:
            self.engine.gather_traced(result)
            self._commit()
            self.transaction.commit()
        except BaseException:
            self.transaction.rollback()
            raise
        self.report.seconds = time.perf_counter() - self.engine.t0
        self.report.warnings = list(self.warnings)
        return self.report


def _prepared(meta, args):
    """The prepared settings (every task bakes with the same ones)."""
    # The output folder as this Worker reaches it (the shared storage may be mounted
    # elsewhere than on the machine that prepared); it does not change the lightmaps.
    settings = BakeSettings(**meta["settings"]).with_changes(
        output_dir=os.path.abspath(args.output))
    if getattr(args, "processes", None) is not None:
        settings = settings.with_changes(processes=args.processes)
    return settings


def _trace_range(meta, args):
    n = int(meta["n_chunks"])
    if args.chunks is not None:
        if args.part is not None or args.parts is not None:
            raise BakeError("Give either --chunks or --part and --parts, not both")
        try:
            first, last = (int(v) for v in args.chunks.split(":"))
        except ValueError:
            raise BakeError(f"--chunks is '{args.chunks}'; write it A:B (chunks A to B-1)") \
                from None
        if not 0 <= first < last <= n:
            raise BakeError(f"--chunks {args.chunks} is outside the bake's {n} chunks "
                            f"(0:{n})")
        return first, last, farm_engine.partial_name(first, last)
    if args.part is None or args.parts is None:
        raise BakeError("farm-trace needs --part I and --parts N (or --chunks A:B)")
    first, last = farm_engine.part_range(n, args.part, args.parts)
    return first, last, farm_engine.partial_name(first, last, args.part, args.parts)


def main(context, args):
    """Run one farm sub-command on the open file; returns the exit status."""
    from . import batch

    if not args.output:
        return batch.fail(f"{args.action} needs --output DIR (the folder every task of the "
                          "job shares)", 2)
    try:
        if args.action == "farm-prepare":
            settings = batch._settings(context.scene, args)
            if settings.bake_until != "PHOTONS":
                print(f"photon_gather: warning: Bake Until {settings.bake_until.title()} "
                      "runs on one machine only; the farm bakes --photons "
                      f"({settings.photons:,}) photons")
                settings = settings.with_changes(bake_until="PHOTONS")
            # Every task traces with the ray caster the prepare resolved (Embree and the
            # BVHTree hit alike, not bit for bit): a Worker without it says so.
            from ..engine import raycast
            settings = settings.with_changes(tracer=raycast.resolve(settings.tracer))
            objects = batch._objects(context.view_layer, args.objects)
            job = FarmJob(context, settings, args.output, objects=objects)
            n_chunks = job.prepare()
            for message in job.warnings:
                print(f"photon_gather: warning: {message}")
            print(f"photon_gather: prepared {len(job.bake_records)} objects, "
                  f"{settings.photons:,} photons in {n_chunks} chunks "
                  f"({photon_tracing.CHUNK:,} photons each)")
            print(f"photon_gather: wrote {os.path.join(job.folder, farm_engine.LAYOUT_FILE)}")
            return 0
        folder = farm_engine.farm_folder(args.output)
        meta, arrays = farm_engine.load_layout(folder)
        objects = batch._objects(context.view_layer, meta["objects"])
        job = FarmJob(context, _prepared(meta, args), args.output, objects=objects)
        if args.action == "farm-trace":
            first, last, name = _trace_range(meta, args)
            start = time.perf_counter()
            job.load(meta, arrays)
            path = job.trace(meta, first, last, name)
            print(f"photon_gather: traced chunks {first}..{last - 1} of {meta['n_chunks']} "
                  f"in {time.perf_counter() - start:.1f} s")
            print(f"photon_gather: wrote {path}")
            return 0
        job.load(meta, arrays)
        report = job.merge(meta)
        if not args.no_save:
            batch.save_result(args.output)
    except BakeError as exc:
        return batch.fail(batch.one_line(exc))
    except Exception as exc:  # noqa: BLE001 - one line, non-zero, never a traceback dump
        return batch.fail(f"{type(exc).__name__}: {batch.one_line(exc)}")
    batch.print_report(report)
    return 0
