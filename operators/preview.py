"""``photon_gather.preview`` (the live viewport preview, issue 12) and
``photon_gather.preview_keep``.

The Blender side of ``engine/preview_loop.py``: it reads the scene through the bake's
own stages (``pipeline.BakeJob``), starts the engine (tracing workers, and in the UI the
gather server), copies each finished picture into the lightmap images in place, watches
edits through a depsgraph handler and restarts the tracing where they change the light:
a light's power or colour rescales its photons, a light moved, added or deleted
re-traces that light only (``Controller._light_edit``), a material or mesh edit
restarts all of it.

The bake's stages it runs (``prepare``, ``_commit``, ``Controller.keep``): the adapter's
``BakeJob._read_scene``, ``_build_uvs``, ``_texel_maps`` and ``_commit`` (with
``write_files`` False until Keep); the engine's ``BakeRun.prepare_lights`` (a light
changed), ``_groups``, ``trace_scene``, ``find_invalid_texels``, and
``bake_gather._surface_inputs``, ``direct_term`` (FULL) and ``gather`` (Keep).

Headless (``--background`` / the bpy module) ``preview(duration=S)`` runs the loop in this
process for S seconds (S must be > 0: with no window there is nothing to stop it, so 0 is
refused with a clear error) and leaves the preview lightmaps in ``ob.photon_gather.lightmap``,
wired into the materials like a bake (``photon_gather.clear`` undoes it), nothing written
to disk. ``preview_keep`` turns the last preview into the bake: its photons gathered with
the bake's settings, written and wired like a bake.
"""
import dataclasses
import time

import bpy
import numpy as np
from bpy.app.handlers import persistent

from ..engine import preview_loop
from ..engine.errors import BakeError, Warnings
from . import images as images_mod
from . import pipeline, scene_data
from .properties import to_settings

# What a change needs, lightest first: re-read the lights only; re-read meshes and
# materials (albedo) and rebuild the BVH; also re-rasterise the texel maps (an object
# moved, its topology unchanged: the atlas is kept); everything (topology changed, an
# object added or deleted).
LIGHTS, MATERIALS, GEOMETRY, TOPOLOGY = "LIGHTS", "MATERIALS", "GEOMETRY", "TOPOLOGY"
_ORDER = (LIGHTS, MATERIALS, GEOMETRY, TOPOLOGY)
DEBOUNCE_SECONDS = 0.1  # a drag sends many updates: re-read once they pause this long
MAX_DIRTY_SECONDS = 0.5  # ... or this long after the first one (a long drag)

_ACTIVE = None  # the running Controller (one preview at a time)
_LAST = None    # the last stopped Controller, for Keep
TICK_SECONDS = []  # main-thread seconds of every modal tick (the benchmark reads them)


# ----------------------------------------------------------------------------- edits

def _light_key(light):
    values = dataclasses.asdict(light)
    values.pop("name", None)
    return tuple(sorted((k, v if not isinstance(v, list) else tuple(v))
                        for k, v in values.items()))


def _material_key(material):
    """The values a material's nodes hold and how they are linked, leaving out what the
    bake (and so the preview itself) adds: its own nodes, and the link into the Material
    Output's Surface that it reroutes through them."""
    from . import material as material_mod
    if material is None:
        return None
    out = [tuple(material.diffuse_color)]
    tree = material.node_tree
    if tree is not None:
        for node in tree.nodes:
            if material_mod._is_ours(node):
                continue
            values = []
            for socket in node.inputs:
                v = getattr(socket, "default_value", None)
                if v is None or isinstance(v, str):
                    continue
                try:
                    values.append(tuple(v))
                except TypeError:
                    values.append(v)
            image = getattr(node, "image", None)
            out.append((node.name, node.bl_idname, tuple(values), image.name if image else None))
        out.append(tuple(sorted(
            (l.from_node.name, l.from_socket.identifier, l.to_node.name, l.to_socket.identifier)
            for l in tree.links
            if not (material_mod._is_ours(l.from_node) or material_mod._is_ours(l.to_node)
                    or l.to_node.type == "OUTPUT_MATERIAL"))))
    return tuple(out)


def _colour_key(mesh):
    """The mesh's colour attributes (what albedo graphs read: vertex painting while
    the preview runs changes the bounces), hashed; () without any."""
    out = []
    for attr in mesh.color_attributes:
        values = np.empty(len(attr.data) * 4, dtype=np.float32)
        attr.data.foreach_get("color", values)
        out.append((attr.name, attr.domain, hash(values.tobytes())))
    return tuple(out)


def _mesh_key(ob):
    """An object's entry in the fingerprint's meshes: topology (counts, modifiers, ray
    visibility), geometry (transform, vertex positions), colour attributes, materials."""
    mesh = ob.data
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    return {
        "topology": (len(mesh.vertices), len(mesh.polygons), len(mesh.loops),
                     tuple(m.type for m in ob.modifiers),
                     # ray visibility: both off leaves the object out of the tracer
                     getattr(ob, "visible_diffuse", True),
                     getattr(ob, "visible_shadow", True)),
        "geometry": (tuple(round(v, 7) for row in ob.matrix_world for v in row),
                     hash(co.tobytes())),
        "colours": _colour_key(mesh),
        "materials": tuple(s.material.session_uid if s.material else None
                           for s in ob.material_slots)}


def _instancer_key(ob, materials):
    """A collection instance's entry: its transform, and every mesh of the instanced
    collection as _mesh_key gives it (their materials join ``materials``)."""
    parts = [(src.session_uid, _mesh_key(src)) for src in ob.instance_collection.all_objects
             if src.type == "MESH"]
    for _, part in parts:
        materials.update(part["materials"])
    return {"topology": tuple((uid, k["topology"]) for uid, k in parts),
            "geometry": (tuple(round(v, 7) for row in ob.matrix_world for v in row),
                         tuple((uid, k["geometry"]) for uid, k in parts)),
            "colours": tuple(k["colours"] for _, k in parts),
            "materials": tuple(k["materials"] for _, k in parts)}


def fingerprint(view_layer):
    """What the photons see, keyed by session_uid (so renaming changes nothing): every
    visible light (and portal) as the tracer reads it, every visible mesh's transform,
    topology and vertex positions and materials, every collection instance's transform
    and its collection's meshes, every used material's node values. (Geometry Nodes and
    particle instances are seen through their emitter mesh only.)"""
    fp = {"lights": {}, "meshes": {}, "materials": {}}
    read = {light.name: light for light in scene_data.read_lights(view_layer, Warnings())
            + scene_data.read_lights(view_layer, Warnings(), portals=True)}
    for ob in view_layer.objects:
        if ob.type == "LIGHT" and ob.visible_get() and ob.name in read:
            fp["lights"][ob.session_uid] = _light_key(read[ob.name])
    used = set()
    for ob in scene_data.visible_meshes(view_layer):
        fp["meshes"][ob.session_uid] = _mesh_key(ob)
        used.update(fp["meshes"][ob.session_uid]["materials"])
    for ob in view_layer.objects:
        if ob.visible_get() and ob.instance_type == "COLLECTION" and ob.instance_collection:
            fp["meshes"][("instance", ob.session_uid)] = _instancer_key(ob, used)
    for mat in bpy.data.materials:
        if mat.session_uid in used:
            fp["materials"][mat.session_uid] = _material_key(mat)
    return fp


def classify_changes(old, new):
    """The heaviest kind of change between two fingerprints (LIGHTS < MATERIALS <
    GEOMETRY < TOPOLOGY), or None: nothing the photons see changed (a rename, a
    selection, the camera, a hidden helper...). Pure: tests call it directly."""
    if old is None or new is None:
        return TOPOLOGY
    kinds = set()
    if old["lights"] != new["lights"]:
        kinds.add(LIGHTS)
    if old["materials"] != new["materials"]:
        kinds.add(MATERIALS)
    if set(old["meshes"]) != set(new["meshes"]):
        kinds.add(TOPOLOGY)
    else:
        for key, a in old["meshes"].items():
            b = new["meshes"][key]
            if a["topology"] != b["topology"]:
                kinds.add(TOPOLOGY)
            elif a["geometry"] != b["geometry"]:
                kinds.add(GEOMETRY)
            if a["materials"] != b["materials"] or a.get("colours") != b.get("colours"):
                kinds.add(MATERIALS)  # colour attributes: what albedo graphs read
    for kind in reversed(_ORDER):
        if kind in kinds:
            return kind
    return None


# ----------------------------------------------------------------------------- adapter

def _topology(job):
    return [(r.ob.session_uid, r.n_loops, r.n_polygons, len(r.positions)) for r in job.records]


def prepare(context, settings, objects, previous=None, kind=TOPOLOGY):
    """A BakeJob read up to the photons (atlas, texel maps, invalid texels, BVH), reusing
    what ``previous`` built where the change ``kind`` leaves it valid."""
    from ..engine import bake_gather
    if previous is not None and kind == LIGHTS:
        job = previous
        engine = job.engine
        engine.warnings = Warnings()
        engine.scene.lights = scene_data.read_lights(job.view_layer, engine.warnings)
        engine.prepare_lights()
        engine.measure_daylight()
        if job.settings.lighting == "FULL":  # the direct term is the lights' too
            for group in job.groups:
                group.direct = None
                bake_gather.direct_term(engine, group)
        return job
    job = pipeline.BakeJob(context, settings, objects=objects)
    job.engine.resample = False  # refreshes gather on the user's layout as it is
    engine = job.engine
    job.write_files = False
    engine.t0 = time.perf_counter()
    job._read_scene()
    reuse = previous is not None and kind in (MATERIALS, GEOMETRY) and \
        _topology(previous) == _topology(job) and \
        [r.name for r in previous.bake_records] == [r.name for r in job.bake_records]
    if reuse:
        job.groups = engine._groups()
        for new, old in zip(job.groups, previous.groups):
            new.uvs, new.chart_ids, new.base_uvs = old.uvs, old.chart_ids, old.base_uvs
            if kind == MATERIALS:
                new.maps, new.valid, new.seams, new.objects = \
                    old.maps, old.valid, old.seams, old.objects
    else:
        job._build_uvs()
    if not reuse or kind == GEOMETRY:
        job._texel_maps()
    engine.tscene = engine.trace_scene()
    engine.measure_daylight()
    s = job.settings
    if not reuse or kind == GEOMETRY:
        engine.find_invalid_texels()
        for group in job.groups:
            bake_gather._surface_inputs(
                group, s, s.max_kernel_radius if s.auto_kernel else s.kernel_radius)
    if s.lighting == "FULL":
        for group in job.groups:
            bake_gather.direct_term(engine, group)
    return job


def engine_inputs(job):
    """The engine's view of a prepared job: per-group inputs, trace arguments, refresh
    settings."""
    from ..engine import bake_gather, photon_dirs
    from ..gpu_passes import view_gather
    s = job.settings
    view = s.specular == "VIEW"
    groups = [preview_loop.GroupInputs(
        area=g.maps.area, surface_id=g.maps.surface_id, normal=g.maps.normal,
        position=g.maps.position, coverage=g.maps.coverage, valid=g.valid, seams=g.seams,
        objects=g.objects, direct=g.direct, shading=g.shading,
        dark=None if view and job.engine.scene.eye is not None else
        bake_gather.no_diffuse_texels(job.engine.scene.materials, g),
        view_params=dict(vars(view_gather.group_params(job.engine.scene, g)))
        if view else None) for g in job.groups]
    # Specular View with a baked lobe: the bake's direction reservoirs per texel.
    directions = photon_dirs.reservoirs_for(sum(
        int(w) * int(h) for w, h in job.tscene.image_sizes)) \
        if view_gather.collects_directions(s, job.engine.scene) else 0
    trace_args = dict(scene=job.tscene, lights=job.lights, emitters=job.emitters,
                      max_bounces=s.max_bounces, seed=s.seed,
                      image_sizes=job.tscene.image_sizes, daylight=job.engine.daylight,
                      directions=directions)
    refresh = preview_loop.RefreshSettings(
        n_max=min(s.max_kernel_radius, preview_loop.PREVIEW_MAX_RADIUS) if s.auto_kernel
        else s.kernel_radius,
        normal_threshold=s.normal_threshold, chart_padding=s.chart_padding,
        # The bake's target until the preview holds the bake's photons, then Knaus &
        # Zwicker's schedule (preview_loop.noise_target).
        start_noise=s.target_noise, unit=max(preview_loop.ROUND_PHOTONS, int(s.photons)),
        denoise=preview_denoiser(s), seed=s.seed, directions=directions)
    return groups, trace_args, refresh


def preview_denoiser(s):
    """The refreshes' denoiser, the bake's rule (BakeRun.choose_denoiser): 'AUTO' with
    the default gather (SURFACE, automatic radius), 'OIDN' asked for, else 'NONE'. Where
    OIDN does not load the refreshes use the kernel (preview_loop.denoises; Keep says
    why, as the bake does). The library is loaded by whoever refreshes (the gather
    server), never here: Blender's process forks the tracing workers, and a fork of a
    process holding OIDN's libraries took ~0.15 s longer."""
    if s.denoiser == "NONE" or (s.denoiser == "AUTO" and not (
            s.gather_method == "SURFACE" and s.auto_kernel)):
        return "NONE"
    return s.denoiser


def _commit(job, rgba, photons, noise):
    """Write the preview into Blender like a bake (UV layer, image, material nodes), with
    no file written; the scene's "last bake" report is left as it was."""
    for group, pixels in zip(job.groups, rgba):
        group.rgba = pixels
    job.report.photons = photons
    job.report.noise = noise
    old = job.scene.get(pipeline.LAST_BAKE_PROPERTY)
    job.transaction = pipeline.Transaction()
    job._commit()
    job.transaction.commit()
    pipeline._restore_prop(job.scene, pipeline.LAST_BAKE_PROPERTY, old)


def _update_images(job, rgba, noise):
    """The refresh: pixels in place, float32 straight into foreach_set."""
    for group, pixels in zip(job.groups, rgba):
        image = bpy.data.images.get(group.image_name)
        if image is None or len(image.pixels) != pixels.size:
            return False
        image.pixels.foreach_set(np.ascontiguousarray(pixels, dtype=np.float32).reshape(-1))
        image.update()
        if noise is not None:
            image[images_mod.NOISE_PROPERTY] = float(noise)
    return True


class Controller:
    """One live preview: prepares the job, runs the engine, applies frames, follows
    edits, stops cleanly. ``use_server``: the gather runs in the gather server process
    (the UI); otherwise in this process between rounds (headless)."""

    def __init__(self, context, settings, objects, use_server=False, duration=0.0, limit=0,
                 processes=None):
        self.settings = settings
        self.limit = int(limit)  # rounds to trace at most (0: no limit; tests)
        self.objects = list(objects)
        self.object_names = [ob.name for ob in self.objects]
        self.use_server = use_server
        self.duration = float(duration)
        self.processes = preview_loop_processes(settings) if processes is None else processes
        self.restarts = 0
        self.rescales = 0  # light edits that only rescaled photons (power, colour)
        self.retraced = 0  # light groups traced anew after a light edit
        self.frame_stats = {}
        self.frames_applied = 0
        self.committed = False
        self.started = time.perf_counter()
        self.first_picture = None
        self.dirty_since = None
        self.last_update = 0.0
        self.force_kind = None  # set by the undo handler: a full re-read
        self.server = None
        self.server_failure = None
        self.session_id = 0
        self.buffer = None
        self.session = None
        self.totals = None
        self.eye = None  # Specular View: the eye the engine gathers for (follow_eye)
        if use_server:
            try:  # its Python, numpy, moderngl and GL context start while the scene is read
                self.server = preview_loop.GatherServer()
            except Exception as exc:  # noqa: BLE001 - _start_engine falls back
                self.server_failure = f"{type(exc).__name__}: {exc}"
        try:
            self.job = prepare(context, settings, self.objects)
            self.fingerprint = fingerprint(context.view_layer)
            self._start_engine()
        except BaseException:
            self.workers = getattr(self, "workers", None)
            self.close()
            raise

    # -- engine ------------------------------------------------------------------
    def _start_engine(self, same_inputs=False, light_groups=None):
        """Start the workers (and the server's session). ``light_groups``: a light edit's
        groups (preview_loop.regroup), the kept ones with their photons; same_inputs: the
        texel maps and the direct term are those of the last start."""
        groups, trace_args, refresh = engine_inputs(self.job)
        if self.use_server:
            self.session = None
            # Tracing always in worker processes here (at least one), never in Blender's.
            self.workers = preview_loop.TraceWorkers(
                **trace_args, processes=self.processes, fork=True, limit=self.limit,
                nice=preview_loop.WORKER_NICE, groups=light_groups)
            if self.buffer is None:
                self.buffer = preview_loop.FrameBuffer(trace_args["image_sizes"])
            try:
                if self.server is None:
                    self.server = preview_loop.GatherServer()
                self.session_id = self.server.start(groups, refresh, self.workers.parts(),
                                                    self.buffer, same_inputs=same_inputs)
            except Exception as exc:  # noqa: BLE001 - no server: gather here instead
                self.server_failure = f"{type(exc).__name__}: {exc}"
                if self.server is not None:
                    self.server.close()
                    self.server = None
                self.workers.close()
                self.use_server = False
                self._start_engine()
                return
            self._seen_frame = self.buffer.frame_number()
            if self.eye is not None:  # a new server, or the eye before a restart
                self.server.set_eye(self.eye)
        elif light_groups is not None and self.session is not None:
            # A light edit: the same loop (its refresh cache) with the new workers.
            self.session.groups = groups
            self.session.edited()
            self.session.workers = preview_loop.TraceWorkers(
                **trace_args, processes=self.processes, limit=self.limit,
                groups=light_groups)
            self.workers = self.session.workers
        else:
            self.session = preview_loop.Session(groups, trace_args, refresh,
                                                processes=self.processes, limit=self.limit)
            self.workers = self.session.workers
        if self.session is not None:
            self.session.eye = self.eye
        self.engine_started = time.perf_counter()

    def _stop_engine(self, drain=False, reap=True, timeout=30.0):
        if self.server is not None:
            self.server.stop()
        self.workers.stop(drain=drain, reap=reap, timeout=timeout)

    # -- frames ------------------------------------------------------------------
    def _apply(self, rgba, stats):
        if not self.committed:
            _commit(self.job, rgba, stats["photons"], stats["noise"])
            self.committed = True
        else:
            _update_images(self.job, rgba, stats["noise"])
        self.frame_stats = stats
        self.frames_applied += 1
        if self.first_picture is None:
            self.first_picture = time.perf_counter() - self.started

    def follow_eye(self, context):
        """Specular View: hand the engine the eye to gather for when it moved (the
        viewport's, or the scene camera's headless); the same photons are gathered again
        for it at once, nothing is re-traced. Returns the eye."""
        if self.job.settings.specular != "VIEW":
            return None
        eye = viewport_eye(context)
        if eye is not None and eye != self.eye:
            self.eye = eye
            if self.server is not None:
                self.server.set_eye(eye)
            if self.session is not None:
                self.session.eye = eye
        return self.eye

    def tick(self, context=None):
        """One step of the loop; True when a new picture went into the images."""
        self.follow_eye(context or bpy.context)
        if self.session is not None:
            frame = self.session.step()
            if frame is None:
                return False
            self._apply(frame.rgba, _frame_stats(frame))
            return True
        number = self.buffer.frame_number()
        if number == self._seen_frame:
            return False
        self._seen_frame = number
        stats = self.buffer.stats()
        if stats["session"] != self.session_id:
            return False  # gathered before the last restart: stale
        self._apply(self.buffer.front(), stats)
        return True

    # -- edits -------------------------------------------------------------------
    def mark_dirty(self):
        now = time.perf_counter()
        if self.dirty_since is None:
            self.dirty_since = now
        self.last_update = now

    def check_edits(self, context, force=False):
        """Re-read the scene's fingerprint and restart where the light changed; returns
        the kind of change (None: nothing the photons see). Checked once updates pause
        for DEBOUNCE_SECONDS, and during a long drag every MAX_DIRTY_SECONDS."""
        preview_loop.reap_workers()
        now = time.perf_counter()
        if not force and (self.dirty_since is None or (
                now - self.last_update < DEBOUNCE_SECONDS and
                now - self.dirty_since < MAX_DIRTY_SECONDS)):
            return None
        self.dirty_since = None
        new = fingerprint(context.view_layer)
        kind = classify_changes(self.fingerprint, new)
        if self.force_kind is not None:
            kind, self.force_kind = self.force_kind, None
        if kind is None:
            return None
        self.fingerprint = new
        self.restart(context, kind)
        return kind

    def restart(self, context, kind):
        # Not waiting for the terminated workers (reaped on later ticks): the tick stays
        # short. A light edit re-traces that light only (or nothing).
        if kind == LIGHTS:
            self._light_edit(context)
            return
        self._stop_engine(reap=False)
        if self.session is not None:
            self.session.close()
        else:
            self.workers.close()
        objects = [bpy.data.objects.get(n) for n in self.object_names]
        objects = [ob for ob in objects if ob is not None]
        if not objects:
            raise BakeError("The previewed objects were deleted")
        self.objects = objects
        self.job = prepare(context, self.settings, objects, previous=self.job, kind=kind)
        if kind == TOPOLOGY:
            self.committed = False  # a new atlas: the UV layers are written again
        self.restarts += 1
        self._start_engine()

    def _light_edit(self, context):
        """Selective re-tracing (preview_loop.regroup): a light whose power or colour
        changed is rescaled, with no tracing; a light moved, added or deleted gets new
        photons (its group only) while the other groups keep theirs and go on."""
        self.job = prepare(context, self.settings, self.objects, previous=self.job,
                           kind=LIGHTS)
        parts = preview_loop.split_sources(self.job.lights, self.job.emitters,
                                           self.job.engine.daylight)
        old = list(self.workers.groups)
        groups, dropped = preview_loop.regroup(old, parts)
        same_inputs = self.job.settings.lighting != "FULL"
        if not dropped and all(any(g is o for o in old) for g in groups):
            # Only powers or colours: the same photons, shown at the new scale.
            self.rescales += 1
            self.workers.groups = groups
            if self.server is not None:
                groups_in, _, refresh = engine_inputs(self.job)
                self.session_id = self.server.start(groups_in, refresh, self.workers.parts(),
                                                    self.buffer, same_inputs=same_inputs)
            elif self.session is not None:
                self.session.groups = engine_inputs(self.job)[0]
                self.session.edited()
            return
        # The workers hold the old lights: stopped (and joined, so none still writes a
        # kept slot), forked again with the kept groups' slots and round counters.
        if self.server is not None:
            self.server.stop()
        self.workers.stop(reap=True)
        self.workers.close(keep=[g for g in groups if any(g is o for o in old)])
        self.restarts += 1
        self.retraced += sum(1 for g in groups if not any(g is o for o in old))
        self._start_engine(same_inputs=same_inputs, light_groups=groups)

    # -- the end -----------------------------------------------------------------
    def finish(self, final_picture=True, drain_timeout=30.0):
        """Stop tracing and keep the photon map for Keep: drained (the workers finish
        their rounds, so the rounds are 0..K-1) for up to ``drain_timeout`` s, then
        terminated (a round cut short is not in the map: the rounds are then the ones
        finished). ``final_picture``: gather everything traced and show it (headless:
        the result holds every photon; the UI keeps the last picture instead of
        blocking Blender for one more gather)."""
        self._stop_engine(drain=True, timeout=drain_timeout)
        self.totals = self.workers.totals()
        if self.totals is not None and final_picture:
            groups, _, refresh = engine_inputs(self.job)
            frame = preview_loop.refresh(groups, self.totals, refresh, eye=self.eye)
            self._apply(frame.rgba, _frame_stats(frame))
        self.close()

    def close(self):
        if self.session is not None:
            self.session.close()
        elif getattr(self, "workers", None) is not None:
            self.workers.close()
        preview_loop.reap_workers(wait=True)
        if self.server is not None:
            self.server.close()
            self.server = None
        if self.buffer is not None:
            self.buffer.close()
            self.buffer = None

    def keep(self):
        """The preview's photons as a bake: gathered with the bake's settings
        (bake_gather.gather), written (EXR) and wired (BakeJob._commit)."""
        from ..engine import bake_gather
        t = self.totals
        if t is None:
            raise BakeError("The preview has no photons to keep yet")
        job = self.job
        for group, flux, flux_a, flux_sq in zip(job.groups, t.flux, t.flux_a, t.flux_sq):
            group.flux, group.flux_a, group.flux_sq = flux, flux_a, flux_sq
        engine = job.engine
        engine.trace_result = _KeptTrace(photons_emitted=t.photons, photons_a=t.photons_a)
        if job.settings.specular == "VIEW":
            # The bake's Specular View: its directions, for the scene camera as it is now.
            for group, dirs in zip(job.groups, t.dirs or [None] * len(job.groups)):
                group.dirs = dirs
            engine.scene.eye = scene_data.camera_eye(job.scene)
        job.report.photons = t.photons
        job.report.rounds = t.rounds
        engine.t0 = self.started  # the "last bake" seconds: since the preview started
        engine.warnings = Warnings()
        bake_gather.gather(engine)
        job.write_files = True
        job.transaction = pipeline.Transaction()
        try:
            job._commit()
        except BaseException:
            job.transaction.rollback()
            raise
        job.transaction.commit()
        job.report.warnings = list(job.warnings)
        return job


@dataclasses.dataclass
class _KeptTrace:
    photons_emitted: int
    photons_a: int


def viewport_eye(context):
    """Where the preview's Specular View looks from: under a window the 3D viewport's
    eye (the inverse of its view matrix: its translation; the scene camera while the
    view looks through it), the one showing materials (Material Preview, Rendered)
    first; headless the scene camera (None without one)."""
    screen = None if bpy.app.background or getattr(context, "window", None) is None else \
        getattr(context, "screen", None)
    spaces = [a.spaces.active for a in (screen.areas if screen is not None else ())
              if a.type == "VIEW_3D"]
    spaces.sort(key=lambda sp: sp.shading.type not in ("MATERIAL", "RENDERED"))
    if spaces and spaces[0].region_3d is not None and \
            spaces[0].region_3d.view_perspective != "CAMERA":
        return tuple(float(v) for v in spaces[0].region_3d.view_matrix.inverted().translation)
    return scene_data.camera_eye(context.scene)


def _frame_stats(frame):
    return {"photons": frame.photons, "rounds": frame.rounds, "noise": frame.noise,
            "target": frame.target, "gather_seconds": frame.gather_seconds,
            "radius_median": frame.radius_median, "denoised": frame.denoised}


def preview_loop_processes(settings):
    from ..engine import photon_tracing
    return photon_tracing.available_processes(settings.processes)


def active():
    return _ACTIVE


def status_line():
    """The panel's line: photons so far and the noise estimate of the preview."""
    ctl = _ACTIVE or _LAST
    if ctl is None or not ctl.frame_stats:
        return None
    s = ctl.frame_stats
    text = f"{'Live' if ctl is _ACTIVE else 'Preview'}: {s['photons'] / 1e6:.2f} M photons"
    if s.get("noise") is not None:
        text += f", noise ~{s['noise']:.1%}"
    if s.get("denoised"):
        text += ", denoised"
    return text


def stop_active(keepable=True, drain_timeout=0.5):
    """Stop the running preview (toggle, Esc, Keep; load_pre and unregister with
    ``keepable`` False: no photon map kept, nothing drained): no worker left behind.
    The toggle and Esc wait at most ``drain_timeout`` for the rounds in flight; Keep
    waits for them (a bake's rounds 0..K-1)."""
    global _ACTIVE, _LAST
    ctl, _ACTIVE = _ACTIVE, None
    if ctl is not None:
        try:
            if keepable:
                ctl.finish(final_picture=False, drain_timeout=drain_timeout)
            else:
                ctl.close()
        except Exception:  # noqa: BLE001 - stopping must never fail
            ctl.close()
        _LAST = ctl if keepable else None
    return ctl


# ----------------------------------------------------------------------------- handlers

@persistent
def _on_depsgraph(scene, depsgraph):
    if _ACTIVE is not None:
        _ACTIVE.mark_dirty()


@persistent
def _on_undo(*_args):
    """Undo / redo reload the data-blocks the prepared job points to: re-read all."""
    if _ACTIVE is not None:
        _ACTIVE.mark_dirty()
        _ACTIVE.force_kind = TOPOLOGY


@persistent
def _on_load_pre(*_args):
    global _LAST
    stop_active(keepable=False)
    _LAST = None  # its job refers to the file being closed


# ----------------------------------------------------------------------------- operators

def _selected(context):
    return pipeline.selected_bake_objects(context)


class PHOTON_GATHER_OT_preview(bpy.types.Operator):
    bl_idname = "photon_gather.preview"
    bl_label = "Live Preview"
    bl_description = ("Live preview: photons keep accumulating in background processes and "
                      "the lightmaps refresh about every half second, following edits to "
                      "lights, objects and materials. Press again (or Esc) to stop")
    bl_options = {"REGISTER"}

    duration: bpy.props.FloatProperty(
        name="Duration", description=("Seconds to run (0: until stopped; with no window, "
                                      "where nothing could stop it, more than 0 is required)"),
        default=0.0, min=0.0)

    @classmethod
    def poll(cls, context):
        if _ACTIVE is not None:
            return True  # the toggle stops it
        from .bake import mesh_selection_poll
        return mesh_selection_poll(cls, context, "preview")

    def _controller(self, context, use_server):
        import sys
        use_server = use_server and sys.platform.startswith("linux")  # forked workers
        # The live preview makes no directional maps: they need a bake (README,
        # Directional lightmaps); Specular View it gathers for the viewport's eye.
        settings = to_settings(context.scene.photon_gather, directional="NONE")
        return Controller(context, settings, _selected(context), use_server=use_server,
                          duration=self.duration)

    def execute(self, context):
        """Headless: the progressive loop in this process for ``duration`` seconds."""
        global _LAST
        if _ACTIVE is not None:
            stop_active()
            return {"FINISHED"}
        if self.duration <= 0.0:
            self.report({"ERROR"}, "Without a window the preview needs duration > 0 (seconds "
                        "to run), e.g. photon_gather.preview(duration=5)")
            return {"CANCELLED"}
        ctl = None
        try:
            ctl = self._controller(context, use_server=False)
            deadline = ctl.engine_started + self.duration
            while time.perf_counter() < deadline:
                ctl.tick()
            ctl.finish()
        except BakeError as exc:
            if ctl is not None:
                ctl.close()
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except BaseException as exc:
            if ctl is not None:
                ctl.close()
            if not isinstance(exc, Exception):
                raise
            self.report({"ERROR"}, f"Preview failed ({type(exc).__name__}: {exc})")
            return {"CANCELLED"}
        _LAST = ctl
        s = ctl.frame_stats
        self.report({"INFO"}, f"Preview: {s.get('photons', 0) / 1e6:.2f} M photons, "
                    f"noise ~{(s.get('noise') or 0):.1%}")
        return {"FINISHED"}

    def invoke(self, context, event):
        global _ACTIVE
        if bpy.app.background or context.window is None:
            return self.execute(context)
        if _ACTIVE is not None:
            stop_active()
            return {"FINISHED"}
        try:
            ctl = self._controller(context, use_server=True)
        except BakeError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except Exception as exc:  # noqa: BLE001
            self.report({"ERROR"}, f"Preview failed ({type(exc).__name__}: {exc})")
            return {"CANCELLED"}
        _ACTIVE = ctl
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.05, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _end(self, context):
        context.window_manager.event_timer_remove(self._timer)
        stop_active()
        for area in context.screen.areas if context.screen else ():
            area.tag_redraw()
        return {"FINISHED"}

    def modal(self, context, event):
        ctl = _ACTIVE
        if ctl is None:  # stopped by the toggle, load_pre or unregister
            context.window_manager.event_timer_remove(self._timer)
            return {"FINISHED"}
        if event.type == "ESC" and event.value == "PRESS":
            return self._end(context)
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        start = time.perf_counter()
        try:
            ctl.check_edits(context)
            changed = ctl.tick()
        except Exception as exc:  # noqa: BLE001
            self.report({"ERROR"}, f"Preview stopped ({type(exc).__name__}: {exc})")
            return self._end(context)
        if changed and context.screen is not None:
            for area in context.screen.areas:
                if area.type in ("VIEW_3D", "IMAGE_EDITOR"):
                    area.tag_redraw()
        TICK_SECONDS.append(time.perf_counter() - start)
        del TICK_SECONDS[:-10000]
        if ctl.duration > 0 and time.perf_counter() - ctl.started >= ctl.duration:
            return self._end(context)
        return {"PASS_THROUGH"}


class PHOTON_GATHER_OT_preview_keep(bpy.types.Operator):
    bl_idname = "photon_gather.preview_keep"
    bl_label = "Keep Preview"
    bl_description = ("Turn the preview into the bake: its photons gathered with the bake's "
                      "settings, the lightmaps written and wired like a bake")
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        return _ACTIVE is not None or _LAST is not None

    def execute(self, context):
        global _LAST
        ctl = stop_active(drain_timeout=30.0) or _LAST
        if ctl is None:
            self.report({"ERROR"}, "No preview to keep")
            return {"CANCELLED"}
        try:
            job = ctl.keep()
        except BakeError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except Exception as exc:  # noqa: BLE001 - e.g. its objects were deleted meanwhile
            self.report({"ERROR"}, f"Keep failed ({type(exc).__name__}: {exc}); nothing was "
                        "changed: preview again, or bake")
            return {"CANCELLED"}
        for message in job.report.warnings:
            self.report({"WARNING"}, message)
        self.report({"INFO"}, f"Kept the preview as the bake: {ctl.totals.photons / 1e6:.2f} M "
                    f"photons, noise ~{(job.report.noise or 0):.1%}")
        _LAST = None
        return {"FINISHED"}


classes = (PHOTON_GATHER_OT_preview, PHOTON_GATHER_OT_preview_keep)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.app.handlers.depsgraph_update_post.append(_on_depsgraph)
    bpy.app.handlers.load_pre.append(_on_load_pre)
    bpy.app.handlers.undo_post.append(_on_undo)
    bpy.app.handlers.redo_post.append(_on_undo)


def unregister():
    global _LAST
    stop_active(keepable=False)
    _LAST = None
    for handlers, fn in ((bpy.app.handlers.depsgraph_update_post, _on_depsgraph),
                         (bpy.app.handlers.load_pre, _on_load_pre),
                         (bpy.app.handlers.undo_post, _on_undo),
                         (bpy.app.handlers.redo_post, _on_undo)):
        while fn in handlers:
            handlers.remove(fn)
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
