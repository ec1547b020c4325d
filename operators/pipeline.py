"""Plans and runs one bake: reads the scene, runs the engine's stages in the paper's
order, and only then changes Blender (UV layers, images, materials) inside a
``Transaction`` that puts everything back if any step fails or is cancelled.

``BakeJob.steps()`` is a generator: each ``next()`` runs one stage and yields
``(fraction, message)``, so the modal operator can show progress and cancel between
stages (and inside the photon trace, which polls ``should_cancel``)."""
import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from ..gpu_passes.errors import BakeCancelled, BakeError, Warnings
from . import scene_data

IMAGE_PREFIX = "PhotonGather"
# Custom property on the scene: a short report of its last bake ("7 objects, 2.00 M
# photons, 5.4 s"), which the panel shows. Written with the lightmaps, inside the
# transaction, so a failed or cancelled bake keeps the previous one's.
LAST_BAKE_PROPERTY = "photon_gather_last_bake"


@dataclass
class AtlasGroup:
    """One lightmap image and the objects baked into it."""
    image_name: str
    records: list
    uvs: list = field(default_factory=list)       # per record (T, 3, 2) corner UVs
    chart_ids: list = field(default_factory=list)  # per record (T,) surface ids
    maps: object = None
    flux: object = None
    irradiance: object = None
    rgba: object = None
    flux_a: object = None  # half A of the photons' flux (the noise estimate)
    direct: object = None  # FULL lighting: direct irradiance per covered texel
    flux_sq: object = None  # (H, W) summed squared photon luminance (adaptive kernel)
    valid: object = None    # (H, W) bool: covered texels not inside other geometry
    radius: object = None   # (H, W) int: the kernel radius each texel chose (SURFACE)
    lum_a: object = None    # (H, W): half A's share of the gathered luminance (SURFACE)
    seams: object = None    # (H, W) texels to the nearest UV seam (surface_gather)
    objects: object = None  # (H, W) 1-based index of the record owning each texel
    denoised_halves: object = None  # (level, D_A, D_B, mask): denoise.denoise_bake
    denoise: bool = False   # this image goes through the learned denoiser


@dataclass
class BakeReport:
    objects: int = 0
    images: int = 0
    photons: int = 0
    seconds: float = 0.0
    stage_seconds: dict = field(default_factory=dict)
    skipped: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    paths: list = field(default_factory=list)
    gather_method: str = ""
    kernel_radius: int = -1  # the radius chosen by auto_kernel, -1 when set by hand
    # The surface gather's per-texel radii (automatic): (smallest, median, largest),
    # and the share of texels gathered across UV seams in world space.
    radius_range: tuple = None
    seam_texels: float = 0.0
    invalid_texels: int = 0  # texels inside or under other geometry, left out
    # Estimated relative noise of the lightmaps (noise.estimate; None where it cannot be
    # measured), and the photons the same kernel needs for target_noise.
    noise: float = None
    target_noise: float = 0.0
    photons_for_target: int = 0
    rounds: int = 0  # photon-tracing rounds (1 unless bake_until is NOISE or TIME)
    # Estimated fraction of the lightmaps' light that max_bounces cut off
    # (TraceResult.energy_cut: rho^max_bounces in a closed room of albedo rho); the
    # bake warns above ENERGY_CUT_WARNING.
    energy_cut: float = 0.0
    # The learned denoiser that ran (gpu_passes.denoise): 'OIDN RTLightmap' or 'none';
    # with OIDN the noise figure is that of the denoised lightmap (denoise.denoised_noise).
    denoiser: str = "none"

    def summary(self):
        text = (f"Baked {self.objects} object{'s' * (self.objects != 1)} into "
                f"{self.images} lightmap{'s' * (self.images != 1)}, "
                f"{self.photons / 1e6:.2f} M photons, {self.seconds:.1f} s")
        if self.rounds > 1:
            text += f" ({self.rounds} rounds)"
        if self.kernel_radius >= 0:
            text += f", kernel radius {self.kernel_radius} (automatic)"
        if self.radius_range is not None:
            lo, mid, hi = self.radius_range
            text += (f", kernel radius {lo}" + (f"-{hi}" if hi > lo else "")
                     + f" texels (automatic, median {mid})")
        if self.noise is not None:
            text += f", noise ~{self.noise:.1%} (estimated" + (
                ", denoised" if self.denoiser != "none" else
                ", per texel" if self.radius_range is not None else "")
            if self.noise > self.target_noise > 0:
                text += (f"; {self.target_noise:.1%} needs ~"
                         f"{self.photons_for_target / 1e6:.2f} M photons")
            text += ")"
        if self.denoiser != "none":
            text += ", ungathered photon map denoised"
        text += f"; denoiser: {self.denoiser}"
        if self.skipped:
            text += "; skipped: " + "; ".join(self.skipped)
        return text


ENERGY_CUT_WARNING = 0.005


class Transaction:
    """Undo actions recorded while the bake changes Blender; ``rollback()`` runs them in
    reverse, so a failed or cancelled bake leaves the file as it was."""

    def __init__(self):
        self._undo = []

    def record(self, undo):
        self._undo.append(undo)

    def rollback(self):
        errors = []
        for undo in reversed(self._undo):
            try:
                undo()
            except Exception as exc:  # noqa: BLE001 - keep undoing the rest
                errors.append(str(exc))
        self._undo.clear()
        return errors

    def commit(self):
        self._undo.clear()


def selected_bake_objects(context):
    objects = [ob for ob in context.selected_objects if ob.type == "MESH"]
    if not objects:
        raise BakeError("Nothing to bake: select one or more mesh objects")
    return objects


class BakeJob:
    def __init__(self, context, settings, objects=None, should_cancel=None, threaded=False):
        self.context = context
        self.scene = context.scene
        self.view_layer = context.view_layer
        self.settings = settings.validated()
        self.warnings = Warnings()
        self.report = BakeReport()
        self._objects = objects
        self._should_cancel = should_cancel or (lambda: False)
        self.transaction = Transaction()
        self.threaded = threaded
        self.trace_result = None  # the photon trace of all rounds so far (TraceResult)

    # -- helpers -----------------------------------------------------------------
    def _check_cancel(self):
        if self._should_cancel():
            raise BakeCancelled("Bake cancelled; nothing was changed")

    def _timed(self, name, start):
        self.report.stage_seconds[name] = self.report.stage_seconds.get(name, 0.0) + \
            time.perf_counter() - start

    # -- the stages ----------------------------------------------------------------
    def steps(self):
        """Run the bake stage by stage; yields (fraction, message). On any exception,
        everything already changed is rolled back before the exception propagates."""
        t0 = self._t0 = time.perf_counter()
        try:
            yield 0.0, "Reading the scene"
            self._read_scene()
            self._check_cancel()
            yield 0.1, "Building lightmap UVs"
            self._build_uvs()
            self._check_cancel()
            yield 0.2, "Rasterising texel maps"
            self._texel_maps()
            self._check_cancel()
            yield 0.3, "Tracing photons"
            yield from self._trace_and_gather()
            self._check_cancel()
            yield 0.95, "Writing lightmaps and materials"
            self._commit()
            self.transaction.commit()
        except BaseException as exc:
            errors = self.transaction.rollback()
            if errors:
                # The operator says "nothing was changed" after a failure; where an undo
                # step itself failed that would be false, so say so (stability suite).
                raise BakeError(f"{exc}; undoing the partial bake also failed "
                                f"({'; '.join(errors)}), so the file may be partly changed: "
                                "revert it (File > Revert)") from exc
            raise
        self.report.seconds = time.perf_counter() - t0
        self.report.warnings = list(self.warnings)
        yield 1.0, self.report.summary()

    def run(self):
        """Run to the end (background / batch) and return the BakeReport."""
        for _ in self.steps():
            pass
        return self.report

    def unwrap(self):
        """Only build and write the lightmap UV layer (the unwrap operator)."""
        try:
            self._read_scene(need_lights=False)
            self._build_uvs()
            for group in self.groups:
                for r, uv in zip(group.records, group.uvs):
                    self._write_uv_layer(r.ob.data, uv, r.loops)
            self.transaction.commit()
        except BaseException:
            self.transaction.rollback()
            raise
        return len(self.bake_records)

    def _read_scene(self, need_lights=True):
        start = time.perf_counter()
        s = self.settings
        self.view_layer.update()  # objects linked since the last update join the layer
        objects = self._objects if self._objects is not None else \
            selected_bake_objects(self.context)
        if not objects:
            raise BakeError("Nothing to bake: select one or more mesh objects")
        depsgraph = self.context.evaluated_depsgraph_get()
        self.materials = scene_data.MaterialTable(self.warnings)
        uv_names = (s.uv_map,) if s.uv_source == "EXISTING" else ()
        bake_names = {ob.name for ob in objects}
        self.records = []      # every visible mesh (casts shadows, bounces light)
        self.bake_records = []
        seen_meshes = {}
        for ob in scene_data.visible_meshes(self.view_layer) + \
                [ob for ob in objects if not ob.visible_get()]:
            if any(r.ob == ob for r in self.records):
                continue
            record = scene_data.read_mesh(ob, depsgraph, self.materials, uv_names)
            if record is None:
                if ob.name in bake_names:
                    self.report.skipped.append(f"'{ob.name}' (mesh has no faces)")
                continue
            self.records.append(record)
            if ob.name in bake_names:
                if s.uv_source == "GENERATE" and s.atlas == "SCENE":
                    other = seen_meshes.get(ob.data.name)
                    if other is not None and ob.data.users > 1:
                        raise BakeError(
                            f"Objects '{other}' and '{ob.name}' share the mesh "
                            f"'{ob.data.name}', so they would share one lightmap UV layer in "
                            "the scene atlas; make them single-user (Object > Relations) or "
                            "use the per-object atlas")
                    seen_meshes[ob.data.name] = ob.name
                self.bake_records.append(record)
        for ob in objects:
            if ob.type == "MESH" and not ob.material_slots:
                self.warnings.add(f"Object '{ob.name}' has no material: its lightmap is baked "
                                  "but cannot be shown until it has one")
        if not self.bake_records:
            raise BakeError("Nothing to bake: the selected objects have no faces")
        if scene_data.world_emits(self.scene):
            self.warnings.add("The World's background light is not traced; only lights and "
                              "emitting materials light the lightmap")
        if need_lights:
            self._read_lights()
        if s.auto_kernel and s.gather_method != "SURFACE":
            self._choose_radius()  # the surface gather picks a radius per texel
        self._choose_denoiser()
        self._timed("read scene", start)

    def _choose_denoiser(self):
        """What the ``denoiser`` setting runs (gpu_passes.denoise.resolve): AUTO is OIDN
        with the default gather (SURFACE, automatic radius); a fixed kernel or a paper
        gather asked for is kept as it is. OIDN asked for takes the ungathered photon
        map whatever the radius, and says so."""
        from ..gpu_passes import denoise

        s = self.settings
        self.denoiser = "NONE"
        if s.denoiser == "NONE" or (s.denoiser == "AUTO" and not (
                s.gather_method == "SURFACE" and s.auto_kernel)):
            return
        if s.gather_method != "SURFACE":
            self.warnings.add(f"Denoiser 'OIDN' runs on the GPU Surface gather; the "
                              f"{s.gather_method.title()} gather was baked without it")
            return
        self.denoiser = denoise.resolve(s.denoiser)
        if self.denoiser == "OIDN" and not s.auto_kernel:
            self.warnings.add(f"Denoiser 'OIDN' filters the ungathered photon map: the fixed "
                              f"Kernel Radius {s.kernel_radius} is not used (set Denoiser to "
                              "None to bake with it)")

    # An atlas fills about half its texels with charts (measured on the demo and the
    # benchmark scenes: 0.45 to 0.6); the automatic radius needs the count before packing.
    ATLAS_FILL = 0.5

    def _choose_radius(self):
        """Settings.auto_kernel: the radius from the photons per texel (gather.auto_radius),
        decided before the atlas so the chart padding fits it."""
        from ..gpu_passes import gather
        s = self.settings
        images = 1 if s.atlas == "SCENE" else len(self.bake_records)
        texels = images * s.resolution ** 2 * self.ATLAS_FILL
        radius = gather.auto_radius(s.photons / texels, s.target_noise, s.kernel_shape,
                                    max_radius=max(1, (s.resolution - 1) // 8))
        self.settings = s.with_changes(kernel_radius=radius)
        self.report.kernel_radius = radius

    def _read_lights(self):
        from ..gpu_passes import lights as lights_mod

        all_pos = np.concatenate([r.positions for r in self.records])
        lo, hi = all_pos.min(axis=0), all_pos.max(axis=0)
        self.scene_center = (lo + hi) / 2
        self.scene_radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-12)
        self.lights = []
        for light in scene_data.read_lights(self.view_layer, self.warnings):
            flux = lights_mod.emitted_flux(light, self.scene_center, self.scene_radius)
            if scene_data.luminance(flux) <= 0:
                self.report.skipped.append(f"light '{light.name}' (emits no power)")
                continue
            self.lights.append(light)
        self.emitters = []
        for record in self.records:
            radiance = np.array([self.materials.infos[m].emission for m in range(
                len(self.materials.infos))])[record.material]
            emitting = radiance.max(axis=1) > 0
            if emitting.any():
                emitter = lights_mod.MeshEmitter(
                    name=record.name, triangles=record.corner_positions[emitting],
                    radiance=radiance[emitting])
                if scene_data.luminance(lights_mod.emitter_flux(emitter)) > 0:
                    self.emitters.append(emitter)
        if not self.lights and not self.emitters:
            raise BakeError("The scene has no light to bake: add a light with power, or an "
                            "emitting material (Emission strength above 0)")

    def _groups(self):
        s = self.settings
        if s.atlas == "SCENE":
            return [AtlasGroup(f"{IMAGE_PREFIX}_{self.scene.name}", list(self.bake_records))]
        return [AtlasGroup(f"{IMAGE_PREFIX}_{r.name}", [r]) for r in self.bake_records]

    def _build_uvs(self):
        from ..gpu_passes import atlas

        start = time.perf_counter()
        s = self.settings
        self.groups = self._groups()
        for group in self.groups:
            if s.uv_source == "GENERATE":
                for r in group.records:
                    if r.n_loops != len(r.ob.data.loops) or r.n_polygons != len(r.ob.data.polygons):
                        raise BakeError(
                            f"Object '{r.name}': its modifiers change the mesh's topology, so "
                            "a generated lightmap UV layer cannot be stored on it; apply the "
                            "modifiers, or unwrap the base mesh and bake with UV source Existing")
                group.uvs = self._pack(group)
            else:
                for r in group.records:
                    if s.uv_map not in r.uv_layers:
                        raise BakeError(
                            f"Object '{r.name}' has no UV layer '{s.uv_map}'; set UV source "
                            "to Generate, or name its lightmap layer in 'UV Map'")
                    uv = r.uv_layers[s.uv_map][r.loops]
                    group.uvs.append(uv)
                    for message in atlas.check_layout(r.triangles, uv, s.resolution):
                        self.warnings.add(f"Object '{r.name}': {message}")
            offset = 0
            for r, uv in zip(group.records, group.uvs):
                ids = atlas.chart_ids(r.triangles, uv).astype(np.int64) + offset
                group.chart_ids.append(ids)
                offset = int(ids.max())
        self._timed("atlas", start)

    def _pack(self, group):
        """xatlas at the chart padding; where the charts do not fit (a scene of thousands
        of charts in a small image: 4 texels of padding around each is more than the
        image), the surface gather takes 2, then 1 texel (it crosses chart borders
        anyway; padding is only room for bilinear filtering) and says so."""
        from ..gpu_passes import atlas

        s = self.settings
        meshes = [(r.positions, r.triangles) for r in group.records]
        paddings = [s.chart_padding]
        if s.padding == 0 and s.gather_method == "SURFACE":
            paddings += [p for p in (2, 1) if p < s.chart_padding]
        for k, padding in enumerate(paddings):
            try:
                uvs = atlas.pack(meshes, s.resolution, padding)
            except BakeError:
                if k == len(paddings) - 1:
                    raise
                continue
            if padding < s.chart_padding:
                self.warnings.add(
                    f"The lightmap charts of '{group.image_name}' fit {s.resolution} x "
                    f"{s.resolution} only with {padding} texel{'s' * (padding != 1)} between "
                    f"them (not {s.chart_padding}): bilinear filtering may mix neighbouring "
                    "charts at their borders; raise 'resolution' for cleaner borders")
            return uvs

    def _texel_maps(self):
        from ..gpu_passes import texel_maps

        start = time.perf_counter()
        res = self.settings.resolution
        for group in self.groups:
            group.maps = texel_maps.rasterize(
                np.concatenate(group.uvs).astype(np.float32),
                np.concatenate([r.corner_positions for r in group.records]),
                np.concatenate([r.corner_normals for r in group.records]),
                np.concatenate(group.chart_ids).astype(np.int32), res, res)
            if getattr(group.maps, "warning", None):
                self._gl_warning = group.maps.warning  # reported once, by _gather
            if self.settings.uv_source == "EXISTING":
                self._warn_touching(group)
        self._timed("texel maps", start)

    def _warn_touching(self, group):
        """A user's layout whose islands touch (Lightmap Pack with no margin): the bake
        keeps them apart (texel owners, the world pass across seams), but a renderer's
        bilinear filter mixes neighbouring texels of different islands."""
        from ..gpu_passes import atlas

        res = self.settings.resolution
        for r, ids in zip(group.records, group.chart_ids):
            n = atlas.touching_texels(group.maps.surface_id, np.unique(ids))
            if n:
                self.warnings.add(
                    f"Object '{r.name}': {n} lightmap texels of its UV islands touch another "
                    f"island (less than a texel of margin at {res} x {res}); the bake keeps "
                    "them apart, but bilinear filtering at render time mixes their light at "
                    "the borders: give the islands a margin of 2 texels or more (Lightmap "
                    f"Pack margin {2.0 / res:.3f} or more) or use UV source Generate")

    def trace_scene(self):
        """The engine's TraceScene over every visible mesh (baked or not)."""
        from mathutils.bvhtree import BVHTree

        from ..gpu_passes import photon_tracing

        positions, normals, albedo, texture, texture_uv, image, lm_uv = [], [], [], [], [], [], []
        textures, texture_index = [], {}
        group_of = {}
        for gi, group in enumerate(self.groups):
            for r, uv, ids in zip(group.records, group.uvs, group.chart_ids):
                group_of[r.name] = (gi, uv, ids)
        charts = []
        verts, tris, base = [], [], 0
        for r in self.records:
            corners = r.corner_positions
            geo = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
            length = np.linalg.norm(geo, axis=1, keepdims=True)
            normals.append(np.divide(geo, length, out=np.zeros_like(geo), where=length > 0))
            positions.append(corners)
            verts.append(r.positions)
            tris.append(r.triangles + base)
            base += len(r.positions)
            infos = self.materials.infos
            albedo.append(np.array([infos[m].albedo for m in range(len(infos))])[r.material])
            tex = np.full(len(r.triangles), -1, dtype=np.int32)
            tuv = np.zeros((len(r.triangles), 3, 2), dtype=np.float32)
            for m in np.unique(r.material):
                info = infos[m]
                if info.texture is None or info.texture_uv_map not in r.uv_layers:
                    continue
                key = id(info.texture)
                if key not in texture_index:
                    texture_index[key] = len(textures)
                    textures.append(info.texture)
                mask = r.material == m
                tex[mask] = texture_index[key]
                tuv[mask] = r.uv_layers[info.texture_uv_map][r.loops[mask]]
            texture.append(tex)
            texture_uv.append(tuv)
            gi, uv, ids = group_of.get(r.name, (-1, None, None))
            image.append(np.full(len(r.triangles), gi, dtype=np.int32))
            charts.append(ids if ids is not None else np.zeros(len(r.triangles), np.int64))
            lm_uv.append(uv.astype(np.float32) if uv is not None else
                         np.zeros((len(r.triangles), 3, 2), dtype=np.float32))
        all_verts = np.concatenate(verts)
        all_tris = np.concatenate(tris)
        bvh = BVHTree.FromPolygons(all_verts.tolist(), all_tris.tolist(), all_triangles=True)
        res = self.settings.resolution
        return photon_tracing.TraceScene(
            bvh=bvh, tri_positions=np.concatenate(positions),
            tri_normals=np.concatenate(normals), tri_albedo=np.concatenate(albedo),
            tri_texture=np.concatenate(texture), textures=textures,
            tri_texture_uv=np.concatenate(texture_uv), tri_image=np.concatenate(image),
            tri_lightmap_uv=np.concatenate(lm_uv),
            image_sizes=[(res, res)] * len(self.groups),
            scene_center=self.scene_center, scene_radius=self.scene_radius,
            tri_chart=np.concatenate(charts).astype(np.int64),
            texel_owner=[g.maps.surface_id for g in self.groups])

    def _trace_and_gather(self):
        """Trace and gather: once (bake_until PHOTONS), or in rounds until the noise
        estimate meets target_noise (NOISE) or the time budget is spent (TIME). Rounds
        draw independent photon streams and are combined photon-weighted, so N photons in
        rounds estimate the same lightmap as N photons at once."""
        from ..gpu_passes import photon_tracing, progressive

        s = self.settings
        start = time.perf_counter()
        self.tscene = self.trace_scene()
        self._timed("photons", start)
        self._find_invalid_texels()
        cap = int(s.photons)
        planned = progressive.first_round(
            s.bake_until, cap, photon_tracing.available_processes(s.processes),
            photon_tracing.CHUNK)
        done = 0
        while True:
            total = done + planned
            yield from self._trace_round(planned, self.report.rounds, done, total)
            done = total
            self._check_cancel()
            yield 0.8, ("Gathering on the GPU" if s.bake_until == "PHOTONS" else
                        f"Gathering on the GPU (round {self.report.rounds})")
            gather_start = time.perf_counter()
            self._gather()
            gather_seconds = time.perf_counter() - gather_start
            self._check_cancel()
            planned = self._next_round(done, cap, gather_seconds)
            if planned <= 0:
                break
        for group in self.groups:
            self._warn_black_objects(group)
        self._warn_energy_cut()

    def _find_invalid_texels(self):
        """Texels whose surface point lies inside or under other geometry (a box standing
        on the floor) never receive photons: found with short back-face ray tests
        (gpu_passes.validity), they are left out of the gather and filled by dilation."""
        from ..gpu_passes import validity

        start = time.perf_counter()
        invalid = 0
        for group in self.groups:
            bad = validity.invalid_texels(self.tscene, group.maps, seed=self.settings.seed)
            group.valid = (group.maps.surface_id > 0) & ~bad
            invalid += int(bad.sum())
        self.report.invalid_texels = invalid
        self._timed("invalid texels", start)

    def _warn_energy_cut(self):
        r, cap = self.report, self.settings.max_bounces
        r.energy_cut = self.trace_result.energy_cut()
        if r.energy_cut > ENERGY_CUT_WARNING:
            self.warnings.add(
                f"Max Bounces {cap} cut photon paths that still carried light: the lightmaps "
                f"miss ~{r.energy_cut:.1%} of it (estimated); raise 'max_bounces' or lower "
                "albedos near 1 (base colours close to white)")

    def _next_round(self, done, cap, gather_seconds):
        """Photons for the next round (0 = stop), from the noise and timing so far
        (``gpu_passes.progressive``)."""
        from ..gpu_passes import progressive

        s, r = self.settings, self.report
        if s.bake_until == "PHOTONS":
            return 0
        if s.bake_until == "NOISE":
            photons, why = progressive.next_noise_round(done, cap, r.noise, s.target_noise,
                                                        r.rounds)
            if why in ("cap", "rounds"):
                self.warnings.add(
                    f"Target noise {s.target_noise:.1%} not reached: {r.noise:.1%} (estimated) "
                    f"after {done:,} photons"
                    + (", the most 'photons' allows" if why == "cap" else
                       f" in {r.rounds} rounds")
                    + f"; ~{r.photons_for_target:,} photons would reach it")
            return photons
        elapsed = time.perf_counter() - self._t0
        stages = r.stage_seconds
        reserve = gather_seconds + stages.get("read scene", 0.0) + 0.02 * len(self.groups)
        if r.rounds == 1 and elapsed + reserve > s.time_budget:
            self.warnings.add(
                f"Time budget {s.time_budget:g} s is shorter than the smallest progressive "
                f"bake ({elapsed:.1f} s for {done:,} photons)")
        if r.noise is None:
            return 0  # nothing to measure (a black lightmap): more photons will not help
        return progressive.next_time_round(done, cap, s.time_budget, elapsed,
                                           self.trace_result.seconds, reserve, r.rounds)

    def _trace_round(self, photons, round_index, done, total):
        from ..gpu_passes import photon_tracing

        start = time.perf_counter()
        s = self.settings
        progress = [0.0]
        outcome = {}

        def run():
            try:
                outcome["result"] = photon_tracing.trace(
                    self.tscene, self.lights, self.emitters, photons, s.max_bounces,
                    s.seed, store_first_hit=False,
                    progress=lambda f: progress.__setitem__(0, f),
                    should_cancel=self._should_cancel,
                    processes=photon_tracing.available_processes(s.processes),
                    round_index=round_index)
            except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
                outcome["error"] = exc

        if self.threaded:
            # The UI stays responsive (progress, Esc) while the tracer works; the tracer
            # touches only numpy arrays and the BVHTree, never bpy data.
            import threading
            worker = threading.Thread(target=run, name="photon_gather_trace", daemon=True)
            worker.start()
            while worker.is_alive():
                worker.join(0.05)
                f = (done + photons * progress[0]) / max(total, 1)
                label = f", round {round_index + 1}" if round_index else ""
                yield 0.3 + 0.5 * f, f"Tracing photons{label} ({f:.0%})"
        else:
            run()
        if "error" in outcome:
            raise outcome["error"]
        result = outcome["result"]
        n = result.photons_emitted
        before = self.report.photons
        after = before + n
        for group, flux, flux_a, flux_sq in zip(self.groups, result.flux, result.flux_a,
                                                result.flux_sq):
            if before == 0:
                group.flux, group.flux_a, group.flux_sq = flux, flux_a, flux_sq
            else:
                # Photon-weighted: each round's flux is normalised to its own count (so
                # each photon's flux is scaled by n / after, its square by that squared).
                group.flux = (group.flux * before + flux * n) / after
                group.flux_a = ((group.flux_a.astype(np.float64) * before + flux_a * n)
                                / after).astype(np.float32)
                group.flux_sq = (group.flux_sq * (before / after) ** 2
                                 + flux_sq * (n / after) ** 2)
        self.report.photons = after
        self.report.rounds += 1
        previous = self.trace_result
        if previous is not None:
            # One account of all rounds: counts and seconds add up, the maps are the
            # combined ones above.
            result = dataclasses.replace(
                result, photons_emitted=after, rays_cast=previous.rays_cast + result.rays_cast,
                deposits=previous.deposits + result.deposits,
                seconds=previous.seconds + result.seconds,
                chunk_seconds=previous.chunk_seconds + result.chunk_seconds,
                cast_seconds=previous.cast_seconds + result.cast_seconds,
                photons_a=previous.photons_a + result.photons_a,
                # Watts of the whole emission in each round, like the maps: photon-weighted.
                deposited_by_bounce=(previous.deposited_by_bounce * before
                                     + result.deposited_by_bounce * n) / after,
                reflected_by_bounce=(previous.reflected_by_bounce * before
                                     + result.reflected_by_bounce * n) / after,
                flux=[g.flux for g in self.groups],
                flux_a=[g.flux_a for g in self.groups],
                flux_sq=[g.flux_sq for g in self.groups])
        self.trace_result = result
        self._timed("photons", start)
        if self.report.rounds == 1:
            if s.lighting == "INDIRECT":
                self.report.skipped.append("direct term (Indirect lighting: the renderer adds it)")
            # Every material is baked as diffuse, so no photon directions are kept per texel.
            self.report.skipped.append("photon directions (all materials are baked as diffuse)")

    def _gather(self):
        from ..gpu_passes import lightmap

        start = time.perf_counter()
        s = self.settings
        surface = s.gather_method == "SURFACE"
        for group in self.groups:
            maps = group.maps
            irradiance = self._gather_surface(group) if surface else self._gather_uv(group)
            if group.denoise:
                irradiance = self._denoise(group, irradiance)
            if s.lighting == "FULL":
                irradiance[maps.surface_id > 0] += self._direct_term(group)
            group.irradiance = irradiance
            # Invalid texels (inside other geometry) take their chart's light from their
            # valid neighbours, as the texels outside the chart do: dilation.
            sid = maps.surface_id if group.valid is None else \
                np.where(group.valid, maps.surface_id, 0)
            group.rgba = lightmap.finish(irradiance, sid, s.chart_padding)
        if surface and all(g.lum_a is not None for g in self.groups):
            self._estimate_noise_surface()
            if any(g.denoise for g in self.groups):
                self._estimate_noise_denoised()
            radii = np.concatenate([g.radius[g.maps.surface_id > 0] for g in self.groups])
            if radii.size and self.settings.auto_kernel and \
                    not any(g.denoise for g in self.groups):
                self.report.radius_range = (int(radii.min()), int(np.median(radii)),
                                            int(radii.max()))
        else:
            self._estimate_noise()
        self._timed("gather", start)

    def _gather_surface(self, group):
        """The default gather (gpu_passes.surface_gather): a radius per texel, across UV
        seams, invalid texels left out. None where there is no GL context."""
        from ..gpu_passes import atlas, gl_context, surface_gather

        s = self.settings
        maps = group.maps
        if s.kernel_shape != "EPANECHNIKOV":
            self.warnings.add(f"The surface gather filters with the Epanechnikov kernel; the "
                              f"{s.kernel_shape.title()} kernel needs Gather: GPU Loop, GPU "
                              "Blend or CPU")
        n_min, n_max = (1, s.max_kernel_radius) if s.auto_kernel else \
            (s.kernel_radius, s.kernel_radius)
        target_noise = s.target_noise
        group.denoise = self.denoiser == "OIDN" and self._denoise_fits(group)
        if group.denoise:
            from ..gpu_passes import denoise
            n_min, n_max, target_noise = denoise.input_gather(n_min, n_max, target_noise)
        if group.seams is None:
            segments = [atlas.seam_segments(r.triangles, uv, r.positions, ids,
                                            s.normal_threshold)
                        for r, uv, ids in zip(group.records, group.uvs, group.chart_ids)]
            group.seams = surface_gather.seam_distance(np.concatenate(segments),
                                                       maps.surface_id.shape, n_max)
            # Object index per texel (1-based), from the chart ids of each record.
            top = max([int(maps.surface_id.max())] + [int(i.max()) for i in group.chart_ids
                                                       if len(i)])
            owner = np.zeros(top + 1, dtype=np.int64)
            for k, ids in enumerate(group.chart_ids):
                owner[np.unique(ids)] = k + 1
            group.objects = owner[maps.surface_id]
        args = (group.flux, maps.area, maps.surface_id, maps.normal, maps.position,
                maps.coverage)
        kwargs = dict(flux_sq=group.flux_sq, flux_a=group.flux_a, valid=group.valid,
                      n_min=n_min, n_max=n_max, target_noise=target_noise,
                      normal_threshold=s.normal_threshold, seams=group.seams,
                      objects=group.objects)
        result = surface_gather.gather_surface(*args, **kwargs)
        if result is None:
            # No GL context: the float64 reference, the same lightmap (slower).
            result = surface_gather.gather_surface_numpy(*args, **kwargs)
            gl_warning = getattr(self, "_gl_warning", None)
            self.warnings.add(
                f"OpenGL unavailable ({gl_context.failure_reason()}): used the numpy "
                + ("texel maps and numpy gather" if gl_warning else "gather"))
        self.report.gather_method = "SURFACE" if result.method_used == "GPU" else "NUMPY"
        group.radius, group.lum_a = result.radius, result.lum_a
        covered = maps.surface_id > 0
        self.report.seam_texels = float(result.world.sum()) / max(int(covered.sum()), 1)
        return result.irradiance.astype(np.float64)

    def _gather_uv(self, group):
        """The paper's UV-space gathers (LOOP, BLEND, NUMPY): one radius for the bake,
        stopped at every chart border; invalid texels left out."""
        from ..gpu_passes import gather

        s = self.settings
        maps = group.maps
        flux, area = group.flux, maps.area
        if group.valid is not None:
            flux = np.where(group.valid[..., None], flux, 0.0)
            area = np.where(group.valid, area, 0.0)
        result = gather.gather(flux, area, maps.surface_id, maps.normal, s.kernel_radius,
                               s.normal_threshold, s.kernel_shape, s.gather_method)
        gl_warning = getattr(self, "_gl_warning", None)
        if result.warning and gl_warning:
            # No GL context: one warning for both stages, not one per stage.
            self.warnings.add(result.warning.replace(
                "used the numpy gather", "used the numpy texel maps and numpy gather"))
        elif result.warning or gl_warning:
            self.warnings.add(result.warning or gl_warning)
        self.report.gather_method = result.method_used
        return result.irradiance.astype(np.float64)

    def _direct_term(self, group):
        """FULL lighting: the direct irradiance of every covered texel, computed once (a
        later round of a progressive bake reuses it: it does not change)."""
        from ..gpu_passes import lights as lights_mod
        from ..gpu_passes import photon_tracing

        if group.direct is not None:
            return group.direct
        s = self.settings
        maps = group.maps
        covered = maps.surface_id > 0
        direct = photon_tracing.direct_lighting(
            self.tscene, self.lights, self.emitters, maps.position[covered],
            maps.normal[covered], s.direct_samples, s.seed)
        # A point sample of 1/r^2 next to a light (a lamp touching a wall) gives one
        # texel 1e8 times the light's flux. No texel can receive more than every source
        # emits, so bound each texel's direct flux E x A by that total: a no-op for any
        # honest texel, a cap on that firefly (stability suite, lights).
        total = sum(float(np.max(lights_mod.emitted_flux(l, self.scene_center,
                                                         self.scene_radius)))
                    for l in self.lights if l.kind != "SUN")
        total += sum(float(np.max(lights_mod.emitter_flux(e))) for e in self.emitters)
        if total > 0 and not any(l.kind == "SUN" for l in self.lights):
            cap = total / np.maximum(maps.area[covered], 1e-300)
            direct = np.minimum(direct, cap[:, None])
        group.direct = direct
        return direct

    def _estimate_noise(self):
        from ..gpu_passes import noise

        s, r = self.settings, self.report
        estimate = noise.estimate(
            [(g.flux, g.flux_a, g.maps, g.irradiance) for g in self.groups],
            self.trace_result.photons_a / max(r.photons, 1), self.settings.kernel_radius,
            s.normal_threshold, s.kernel_shape, seed=s.seed)
        r.noise = None if estimate is None else estimate.relative
        r.target_noise = s.target_noise
        r.photons_for_target = noise.photons_for_noise(r.photons, r.noise, s.target_noise)

    def _estimate_noise_surface(self):
        """The noise of a surface-gather bake from the two photon halves, gathered with
        the same weights (``noise.estimate_from_halves``)."""
        from ..gpu_passes import noise

        s, r = self.settings, self.report
        groups = []
        for g in self.groups:
            indirect = g.irradiance if g.direct is None else g.irradiance - _scatter(g)
            # Whole texels (a renderer reads their centre; part-covered edge texels
            # average a sliver), valid ones.
            mask = (g.maps.surface_id > 0) & (g.maps.coverage >= 0.999)
            if g.valid is not None:
                mask &= g.valid
            groups.append((indirect @ noise.LUMA, g.lum_a, g.irradiance @ noise.LUMA, mask))
        estimate = noise.estimate_from_halves(
            groups, self.trace_result.photons_a / max(r.photons, 1))
        r.noise = None if estimate is None else estimate.relative
        r.target_noise = s.target_noise
        r.photons_for_target = noise.photons_for_noise(r.photons, r.noise, s.target_noise)

    def _denoise(self, group, irradiance):
        """The learned denoiser on one lightmap's gathered light (gpu_passes.denoise):
        chart by chart, level kept; the denoised halves are kept for the noise figure."""
        from ..gpu_passes import denoise

        start = time.perf_counter()
        mask = (group.maps.surface_id > 0) & (group.maps.coverage >= 0.999)
        irradiance, group.denoised_halves = denoise.denoise_bake(
            irradiance, group.lum_a, self.trace_result.photons_a / max(self.report.photons, 1),
            group.maps.surface_id, group.valid, group.maps.area, mask)
        self.report.denoiser = "OIDN RTLightmap"
        self._timed("denoise", start)
        return irradiance

    def _denoise_fits(self, group):
        """AUTO denoises an image whose charts give the network room
        (denoise.charts_fit: Lightmap Pack's one island per face does not); OIDN asked
        for denoises every image."""
        from ..gpu_passes import denoise

        if self.settings.denoiser == "OIDN" or denoise.charts_fit(group.maps.surface_id,
                                                                  group.valid):
            return True
        self.warnings.add(
            f"Lightmap '{group.image_name}': most of its UV charts are smaller than "
            f"{denoise.MIN_CHART_TEXELS} texels, too small for the denoiser: baked with the "
            "gather's kernel only (Denoiser: Open Image Denoise forces it)")
        return False

    def _estimate_noise_denoised(self):
        """The noise figure of what is delivered: the denoised halves compared
        (denoise.denoised_noise); the direct term (FULL) adds to the level only. An image
        baked without the denoiser gives its gathered halves (the same formula)."""
        from ..gpu_passes import denoise, noise

        s, r = self.settings, self.report
        f = self.trace_result.photons_a / max(r.photons, 1)
        groups = []
        for g in self.groups:
            level = g.irradiance @ noise.LUMA
            if g.denoise and g.denoised_halves is not None:
                groups.append((level,) + g.denoised_halves[1:])
            elif not g.denoise and g.lum_a is not None and 0 < f < 1:
                gathered = level if g.direct is None else (g.irradiance - _scatter(g)) @ noise.LUMA
                mask = (g.maps.surface_id > 0) & (g.maps.coverage >= 0.999)
                if g.valid is not None:
                    mask &= g.valid
                groups.append((level, g.lum_a / f, (gathered - g.lum_a) / (1 - f), mask))
        estimate = denoise.denoised_noise(groups, f)
        r.noise = None if estimate is None else estimate.relative
        r.photons_for_target = noise.photons_for_noise(r.photons, r.noise, s.target_noise)

    def _warn_black_objects(self, group):
        """A black lightmap is worse than no bake when it passes silently (stability
        suite): name every object whose charts got no texel, or whose texels got no
        light at all (normals facing away from every light, a light sealed in a mesh)."""
        sid = group.maps.surface_id
        lit = group.irradiance.max(axis=2) > 0
        for r, ids in zip(group.records, group.chart_ids):
            mine = np.isin(sid, np.unique(ids))
            if not mine.any():
                self.warnings.add(
                    f"Object '{r.name}' has no lightmap texel (its UV charts are smaller than "
                    "a texel); raise 'resolution' or give it more room in the UV layout")
            elif not lit[mine].any():
                self.warnings.add(
                    f"Object '{r.name}': its lightmap is black (no light reached the side "
                    "its normals face); if it should be lit, check that its normals point "
                    "towards the light")

    # -- the only stage that changes Blender ------------------------------------------
    def _commit(self):
        from . import images, material as material_mod

        start = time.perf_counter()
        s = self.settings
        tx = self.transaction
        by_material = {}
        for group in self.groups:
            image = self._write_image(group)
            for r, uv in zip(group.records, group.uvs):
                ob = r.ob
                if s.uv_source == "GENERATE":
                    self._write_uv_layer(ob.data, uv, r.loops)
                old = ob.photon_gather.lightmap
                tx.record(lambda ob=ob, old=old: setattr(ob.photon_gather, "lightmap", old))
                ob.photon_gather.lightmap = image
                for slot in ob.material_slots:
                    if slot.material is not None:
                        by_material.setdefault(slot.material.name, (slot.material, []))[1].append(ob)
            if s.keep_debug_maps:
                self._write_debug_maps(group)
        for mat, obs in by_material.values():
            lightmaps = []
            for ob in obs:
                if ob.photon_gather.lightmap not in lightmaps:
                    lightmaps.append(ob.photon_gather.lightmap)
            snapshot = material_mod.snapshot_material(mat)
            tx.record(lambda mat=mat, snap=snapshot: material_mod.restore_material(mat, snap))
            material_mod.ensure_lightmap_nodes(mat, s.uv_map, lightmaps)
            if len(lightmaps) > 1:
                for ob in obs:
                    old = ob.get(material_mod.INDEX_PROPERTY)
                    tx.record(lambda ob=ob, old=old: _restore_prop(ob, material_mod.INDEX_PROPERTY, old))
                    material_mod.set_object_lightmap_index(ob, lightmaps.index(ob.photon_gather.lightmap))
        self.report.objects = len(self.bake_records)
        self.report.images = len(self.groups)
        self._timed("write", start)

    def _write_image(self, group):
        import bpy

        from . import images

        tx = self.transaction
        existing = bpy.data.images.get(group.image_name)
        if existing is not None:
            old_pixels = images.read_pixels(existing)
            old_path = existing.filepath_raw
            old_packed = existing.packed_file is not None

            def undo(image=existing, pixels=old_pixels, path=old_path):
                if tuple(image.size) != (pixels.shape[1], pixels.shape[0]):
                    image.scale(pixels.shape[1], pixels.shape[0])
                image.pixels.foreach_set(pixels.reshape(-1))
                image.filepath_raw = path
                image.update()
            tx.record(undo)
        image = images.make_lightmap_image(group.image_name, group.rgba, existing=existing)
        if existing is None:
            tx.record(lambda image=image: bpy.data.images.remove(image))
        else:
            old = existing.get(images.NOISE_PROPERTY)
            tx.record(lambda image=image, old=old: _restore_prop(image, images.NOISE_PROPERTY, old))
        if self.report.noise is not None:
            image[images.NOISE_PROPERTY] = float(self.report.noise)
        elif images.NOISE_PROPERTY in image:
            del image[images.NOISE_PROPERTY]
        scene = self.scene
        old_summary = scene.get(LAST_BAKE_PROPERTY)
        tx.record(lambda scene=scene, old=old_summary: _restore_prop(scene, LAST_BAKE_PROPERTY, old))
        scene[LAST_BAKE_PROPERTY] = self._last_bake_summary()
        path = images.save_lightmap(image, self.settings.output_dir)
        if path:
            self.report.paths.append(path)
        return image

    def _last_bake_summary(self):
        """Objects, photons and seconds of this bake (LAST_BAKE_PROPERTY); the seconds
        run until its lightmaps are written."""
        count = len(self.bake_records)
        seconds = time.perf_counter() - self._t0
        return (f"{count} object{'s' * (count != 1)}, {self.report.photons / 1e6:.2f} M photons, "
                f"{seconds:.1f} s")

    def _write_uv_layer(self, mesh, uv, loops):
        name = self.settings.uv_map
        layer = mesh.uv_layers.get(name)
        loop_uv = np.zeros((len(mesh.loops), 2), dtype=np.float32)
        loop_uv[loops.reshape(-1)] = uv.reshape(-1, 2)
        if layer is None:
            active = mesh.uv_layers.active.name if mesh.uv_layers.active else None
            render = next((l.name for l in mesh.uv_layers if l.active_render), None)
            layer = mesh.uv_layers.new(name=name, do_init=False)
            if layer is None:
                raise BakeError(f"Mesh '{mesh.name}' cannot take another UV layer (Blender "
                                "allows 8); remove one or use UV source Existing")
            if active is not None:
                mesh.uv_layers.active = mesh.uv_layers[active]
            if render is not None:
                mesh.uv_layers[render].active_render = True

            def undo(mesh=mesh, name=name):
                if name in mesh.uv_layers:
                    mesh.uv_layers.remove(mesh.uv_layers[name])
            self.transaction.record(undo)
        else:
            old = np.empty(len(mesh.loops) * 2, dtype=np.float32)
            layer.uv.foreach_get("vector", old)
            self.transaction.record(
                lambda mesh=mesh, name=name, old=old: mesh.uv_layers[name].uv.foreach_set("vector", old))
        layer.uv.foreach_set("vector", loop_uv.reshape(-1))
        mesh.update()

    def _write_debug_maps(self, group):
        import bpy

        from . import images

        maps = group.maps
        h, w = maps.area.shape
        layers = {
            "area": np.repeat(maps.area[..., None], 3, axis=2),
            "normal": maps.normal * 0.5 + 0.5 * (maps.surface_id > 0)[..., None],
            "position": maps.position,
            "surface_id": np.repeat(maps.surface_id[..., None].astype(np.float64), 3, axis=2),
            "photon_flux": group.flux,
        }
        for key, rgb in layers.items():
            rgba = np.concatenate([rgb, np.ones((h, w, 1))], axis=2).astype(np.float32)
            name = f"{group.image_name}_{key}"
            existing = bpy.data.images.get(name)
            image = images.make_lightmap_image(name, rgba, existing=existing)
            if existing is None:
                self.transaction.record(lambda image=image: bpy.data.images.remove(image))


def _scatter(group):
    """The direct term of a group as an (H, W, 3) map (it is kept per covered texel)."""
    out = np.zeros_like(group.irradiance)
    out[group.maps.surface_id > 0] = group.direct
    return out


def _restore_prop(ob, key, old):
    if old is None:
        if key in ob:
            del ob[key]
    else:
        ob[key] = old
