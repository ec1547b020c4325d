"""One bake on the engine side: the stages from the scene's description to the finished
lightmaps, in the paper's order, never touching Blender.

The adapter (``operators/pipeline.py``) reads Blender into a ``SceneDescription``
(meshes as ``MeshData``, materials as ``MaterialInfo``, lights as ``lights.Light``),
hands it to a ``BakeRun`` and drives its stages: ``prepare_lights`` (emitters, the scene
bounds, lights without power skipped), ``choose_radius`` (``auto_kernel`` for the
one-radius gathers), ``build_uvs`` (atlas), ``texel_maps``, then ``trace_and_gather``
(invalid texels, photon rounds, gather: ``bake_gather``). The adapter then writes
``groups`` (one ``AtlasGroup`` per lightmap image) and ``report`` into Blender inside its
transaction.
"""
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from . import bake_gather, normal_maps
from .errors import BakeCancelled, BakeError, Warnings

# The bake warns when max_bounces cut more than this share of the light
# (TraceResult.energy_cut).
ENERGY_CUT_WARNING = 0.005


@dataclass
class MeshData:
    """One evaluated mesh object, triangulated, in world space (the adapter's
    ``scene_data.MeshRecord`` adds what it needs to write back)."""
    name: str
    positions: np.ndarray        # (V, 3) float64 world
    triangles: np.ndarray        # (T, 3) int64 vertex indices
    loops: np.ndarray            # (T, 3) int64 loop (corner) indices
    corner_normals: np.ndarray   # (T, 3, 3) float64 world, unit
    material: np.ndarray         # (T,) int64 index into SceneDescription.materials
    uv_layers: dict = field(default_factory=dict)  # name -> (L, 2) float32 loop UVs
    # What identifies the mesh data (objects that share a mesh share its UV layers);
    # None: its own.
    mesh_key: object = None
    # Attributes the materials' albedo graphs read: name -> (T, 3, 4) float32 RGBA at
    # each triangle's corners (albedo_graph; '' the render colour attribute).
    attributes: dict = field(default_factory=dict)
    # Where Cycles evaluated the material's colour (operators/albedo_bake.py): (image
    # (h, w, 3) float32 linear, (T, 3, 2) float32 corner UVs into it, NaN for the
    # triangles of other materials); the tracer samples it at each hit as an albedo
    # texture. None: the materials' own colours.
    albedo_texture: tuple = None
    # The same for an emission Cycles evaluated (its EMIT pass): each triangle emits the
    # image's mean over it.
    emission_texture: tuple = None
    # ... and an opacity (an alpha no image texture gives): (h, w) float32 in [0, 1].
    opacity_texture: tuple = None
    # The Blender object the mesh is (an instance's: the instanced object), which light
    # linking names; "": ``name``.
    object_name: str = ""
    # Its light linking where its material emits (lights.Light's receivers / blockers).
    receivers: tuple = None
    blockers: tuple = None
    # Where a material's normal map bends the shading normal (engine/normal_maps.py):
    # (T, 3, 6) float64 per corner the map's UV, the world MikkTSpace tangent and the
    # bitangent sign; NaN rows for the triangles of other materials. None: no map.
    normal_frames: np.ndarray = None

    @property
    def corner_positions(self):
        return self.positions[self.triangles]


@dataclass
class MaterialInfo:
    name: str
    albedo: tuple                # linear RGB
    texture: object = None       # (h, w, 3) float32 linear, or None
    texture_uv_map: str = ""     # "" = the mesh's active render UV layer
    emission: tuple = (0.0, 0.0, 0.0)  # radiance (strength x colour)
    # An image texture on the emission colour: (h, w, 3) float32 linear (emission is
    # then strength x texture, texture mean per emitting triangle), and its UV layer.
    emission_texture: object = None
    emission_uv_map: str = ""
    brdf: object = None          # view_gather.Brdf for specular 'VIEW'; None = diffuse
    # The lobe the photons of a DIFFUSE bake reflect through (a metal, a Glossy BSDF:
    # view_gather.Brdf, ggx.bounce); None: they reflect diffusely (a dielectric's
    # specular layer is its ``coat``).
    transport: object = None
    # A Glossy BSDF inside a Mix / Add Shader (ggx.MixedLobe): its photons take its
    # lobe, the transport of a DIFFUSE bake; None.
    mixed_lobe: object = None
    # False where the surface has no diffuse closure for Cycles' DIFFUSE bake to read (a
    # Principled BSDF of Metallic 1 or Transmission 1, a Glossy BSDF): its own lightmap
    # is then black in a DIFFUSE bake, as Cycles bakes it (bake_gather.gather_and_estimate).
    diffuse: bool = True
    # The share of photons that pass straight through (glass): (1 - metallic) *
    # Transmission Weight of a Principled BSDF, tinted by the albedo; the rest reflects.
    transmission: float = 0.0
    # The share of the bounced light a Translucent BSDF sends through to the other side
    # (diffusely, into the far hemisphere; albedo_nodes.translucent_share).
    translucency: float = 0.0
    # A Principled BSDF's layers (a ggx layer row, ggx.principled_layers: its Coat,
    # specular layer and Oren-Nayar base): a photon arriving at incidence mu reflects
    # albedo K(mu) + S(mu) (TraceScene.coats). None: Lambertian.
    coat: object = None
    # Where Cycles' DIFFUSE bake of the surface is not E/pi (an Oren-Nayar base, which it
    # reads looking along the normal): ggx.oren_nayar_reading, (3, N) the factor on the
    # light arriving at mu. None: E/pi.
    reading: object = None
    # An Oren-Nayar base's ggx.oren_nayar_row (its photons leave along the lobe); None.
    oren: object = None
    # A base colour from nodes (engine/albedo_graph.py): each triangle's albedo is the
    # graph's mean over it (albedo then only the BRDF's colour); None: ``albedo``.
    albedo_graph: object = None
    # The emission as a graph (Color x Strength from nodes): each triangle emits the
    # graph's mean over it (``emission`` then only marks the material as emitting).
    emission_graph: object = None
    # Alpha (engine/cutout.py): the share of light the surface stops, times an alpha
    # texture ((h, w) float32, through UV layer opacity_uv_map) where there is one; rays
    # pass straight through the rest.
    opacity: float = 1.0
    opacity_texture: object = None
    opacity_uv_map: str = ""
    # A tangent-space normal map on the BSDF's Normal (engine/normal_maps.py): (image
    # (h, w, 3) float32 as stored (Non-Color), UV map name, strength); None: none.
    normal_map: tuple = None
    # The material's Bump Map Correction (Cycles' default on): the shadowing term's
    # softening of light reaching a bent normal (normal_maps.shadowing).
    bump_correction: bool = True


@dataclass
class SceneDescription:
    """What the engine bakes. ``records``: every visible mesh (casts shadows, bounces
    light); ``bake_records``: the ones baked (a subset, same objects). ``build_bvh(verts,
    tris)``: the adapter's ray-cast structure over vertex and triangle lists (Blender's
    ``BVHTree``). Lightmap images are named ``{image_prefix}_{scene_name}`` (scene atlas)
    or ``{image_prefix}_{object name}``."""
    records: list
    bake_records: list
    materials: list
    lights: list = field(default_factory=list)
    build_bvh: object = None
    image_prefix: str = "PhotonGather"
    scene_name: str = "Scene"
    # The World's light (world_light.World, None: none to trace) and the Cycles light
    # portals (lights.Light, AREA; they emit nothing themselves).
    world: object = None
    portals: list = field(default_factory=list)
    eye: tuple = None  # the scene camera's world position (specular 'VIEW')


@dataclass
class AtlasGroup:
    """One lightmap image and the objects baked into it."""
    image_name: str
    records: list
    uvs: list = field(default_factory=list)       # per record (T, 3, 2) corner UVs
    chart_ids: list = field(default_factory=list)  # per record (T,) surface ids
    # UV source Generate, modifiers that change the topology: per record the base mesh's
    # loop UVs the lightmap layer stores (None for the others; empty: none such).
    base_uvs: list = field(default_factory=list)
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
    denoise: bool = False   # this image goes through the learned denoiser (denoise.py)
    denoised_halves: object = None  # (level, D_A, D_B, mask): denoise.denoise_bake
    dirs: object = None     # photon_dirs.DirectionMaps (specular 'VIEW', a lobe baked)
    view: object = None     # (H, W, 3) L toward the camera (specular 'VIEW')
    # Directional lightmaps (settings.directional, engine/directional.py): the photons'
    # direction sums (H, W, 3, 3), the first hits' (lighting FULL), and the finished
    # extra images, (H, W, 4) float32 each in directional.SUFFIXES order.
    dir_sums: object = None
    first_dir_sums: object = None
    directional: object = None
    # Normal maps (engine/normal_maps.py): (bent normals (H, W, 3), mapped (H, W)) or None.
    shading: object = None
    view_direct: object = None  # 'VIEW' with INDIRECT lighting: the direct irradiance per
    #                             covered texel, for the final gather's lookups (computed once)
    final_gathered: object = None  # (H, W) bool: texels whose lobe took the final gather
    # A user's fragmented layout baked in an internal atlas (engine/resample.py): its
    # resample.Layout while the bake runs on the internal uvs, chart_ids and maps; once
    # delivered the group holds the user's again and ``internal`` the internal (maps,
    # uvs, chart_ids, valid).
    layout: object = None
    internal: object = None


@dataclass
class BakeReport:
    objects: int = 0
    images: int = 0
    photons: int = 0
    seconds: float = 0.0
    # Seconds per stage, each counted once, in the order they ran: read scene, atlas,
    # texel maps, trace scene, [daylight pilot], invalid texels, [pilot: a progressive
    # bake's first round], photons (the rounds), gather, [denoise], noise figure,
    # [directional], write (gather, denoise and noise figure summed over the rounds;
    # stage_text says them).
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
    # One sigma of ``noise`` from measuring some charts only (relative; 0: every chart
    # measured; None: not estimable): noise.NoiseEstimate.sampling_error.
    noise_sampling_error: float = 0.0
    target_noise: float = 0.0
    photons_for_target: int = 0
    rounds: int = 0  # photon-tracing rounds (1 unless bake_until is NOISE or TIME)
    # Estimated fraction of the lightmaps' light that max_bounces cut off
    # (TraceResult.energy_cut: rho^max_bounces in a closed room of albedo rho); the
    # bake warns above ENERGY_CUT_WARNING.
    energy_cut: float = 0.0
    # The ray caster that traced ('EMBREE' or 'BVHTREE', engine/raycast.py) and the
    # rays it cast per second of photon tracing, all processes together.
    tracer: str = ""
    rays_per_second: float = 0.0
    # The learned denoiser that ran (engine.denoise): 'OIDN RTLightmap' or 'none';
    # with OIDN the noise figure is that of the denoised lightmap (denoise.denoised_noise).
    denoiser: str = "none"
    # Daylight (the World, suns, portals): the fraction of its photons whose first hit is
    # the front of a baked surface (the pilot's measure, photon-weighted; None: no
    # daylight), and per source that fraction (name -> fraction).
    daylight_reach: float = None
    daylight_sources: dict = field(default_factory=dict)
    # With portals: the share of the outside discs' photons that still reach a baked
    # surface (openings no portal covers let daylight in too; None: no portals, or none).
    daylight_uncovered: float = None
    # Lightmaps of a user's layout baked in an internal atlas and resampled into it
    # (engine/resample.py): "image (internal S x S)" each.
    resampled: list = field(default_factory=list)
    # Objects that share a mesh, each baked into an image of its own in the scene atlas
    # (BakeRun._groups): "object (image)" each.
    own_images: list = field(default_factory=list)

    def stage_text(self):
        """Where the seconds went: "read scene 0.01 s, atlas 0.03 s, ..." (each stage
        once; the rest of ``seconds`` is the adapter's own work between stages)."""
        return ", ".join(f"{name} {t:.2f} s" for name, t in self.stage_seconds.items())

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
            if self.noise_sampling_error:
                text += (f"; on sampled cells, "
                         f"±{self.noise_sampling_error * self.noise:.1%}")
            if self.noise > self.target_noise > 0:
                text += (f"; {self.target_noise:.1%} needs ~"
                         f"{self.photons_for_target / 1e6:.2f} M photons")
            text += ")"
        if self.tracer:
            from .raycast import LABELS
            text += f", traced with {LABELS.get(self.tracer, self.tracer)}"
            if self.rays_per_second > 0:
                text += f" ({self.rays_per_second / 1e6:.2f} M rays/s)"
        if self.daylight_reach is not None:
            text += f", {self.daylight_reach:.0%} of the daylight photons reach a baked surface"
        if self.daylight_uncovered is not None:
            text += (f" (openings without a portal let daylight in too: "
                     f"{self.daylight_uncovered:.1%} of the photons from outside reach a baked "
                     "surface; a portal over them would aim more photons there)")
        if self.denoiser != "none":
            text += ", ungathered photon map denoised"
        if self.resampled:
            text += ("; UV layout resampled from an internal atlas (its islands are too "
                     "small for the denoiser): " + ", ".join(self.resampled))
        if self.own_images:
            text += ("; objects that share a mesh (and so its UV layout) baked into "
                     "lightmaps of their own: " + ", ".join(self.own_images))
        text += f"; denoiser: {self.denoiser}"
        if self.skipped:
            text += "; skipped: " + "; ".join(self.skipped)
        return text


class BakeRun:
    """The state of one bake on the engine side and its stages (see the module's
    docstring for the order). ``warnings`` and ``report`` are shared with the adapter,
    which adds what it finds while reading and writing."""

    def __init__(self, settings, should_cancel=None, threaded=False, warnings=None,
                 report=None):
        self.settings = settings.validated()
        self.warnings = warnings if warnings is not None else Warnings()
        self.report = report if report is not None else BakeReport()
        self.should_cancel = should_cancel or (lambda: False)
        self.threaded = threaded
        self.t0 = time.perf_counter()  # the bake's start (the adapter resets it)
        self.scene = None         # SceneDescription
        self.groups = []          # AtlasGroup per lightmap image
        self.lights, self.emitters = [], []
        self.scene_center, self.scene_radius = np.zeros(3), 1.0
        self.tscene = None        # photon_tracing.TraceScene
        self.daylight = None      # world_light.Daylight: the World, suns and portals
        self.trace_result = None  # the photon trace of all rounds so far (TraceResult)
        self.gl_warning = None    # the texel maps' "no OpenGL" warning, said by the gather
        self.denoiser = "NONE"    # what the denoiser setting runs (choose_denoiser)
        self.directions = 0       # photon direction reservoirs per texel the trace keeps
        # A fragmented user layout is baked in an internal atlas and resampled
        # (engine/resample.py); the farm and the live preview keep the direct path.
        self.resample = True

    # -- helpers -----------------------------------------------------------------
    def check_cancel(self):
        if self.should_cancel():
            raise BakeCancelled("Bake cancelled; nothing was changed")

    def timed(self, name, start):
        self.report.stage_seconds[name] = self.report.stage_seconds.get(name, 0.0) + \
            time.perf_counter() - start

    # -- lights and the automatic radius (part of reading the scene) -----------------
    def prepare_lights(self):
        """The scene's bounds (suns and photon offsets need them), the lights that emit,
        and the meshes whose materials emit, as ``lights.MeshEmitter``."""
        from . import lights as lights_mod

        d = self.scene
        all_pos = np.concatenate([r.positions for r in d.records])
        lo, hi = all_pos.min(axis=0), all_pos.max(axis=0)
        self.scene_center = (lo + hi) / 2
        self.scene_radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-12)
        world = d.world if self.settings.world_light else None
        if d.world is not None and world is None:
            self.report.skipped.append(f"World '{d.world.name}' (World Light is off)")
        self.lights = []
        for light in d.lights:
            flux = lights_mod.emitted_flux(light, self.scene_center, self.scene_radius)
            if lights_mod.luminance(flux) <= 0:
                self.report.skipped.append(f"light '{light.name}' (emits no power)")
                continue
            self.lights.append(light)
        self.emitters = []
        for record in d.records:
            radiance = np.array([d.materials[m].emission for m in range(
                len(d.materials))])[record.material]
            if (radiance.max(axis=1) > 0).any():
                radiance = radiance * self._emission_textures(record)
            baked = _baked_means(record.emission_texture)
            if baked is not None:
                # Cycles' EMIT bake of a material no graph follows: the radiance itself.
                radiance[baked[0]] = baked[1]
            emitting = radiance.max(axis=1) > 0
            if emitting.any():
                emitter = lights_mod.MeshEmitter(
                    name=record.name, triangles=record.corner_positions[emitting],
                    radiance=radiance[emitting], receivers=record.receivers,
                    blockers=record.blockers)
                if lights_mod.luminance(lights_mod.emitter_flux(emitter)) > 0:
                    self.emitters.append(emitter)
        self._prepare_daylight(world)
        if not self.lights and not self.emitters and self.daylight is None:
            skipped = [s for s in self.report.skipped if s.startswith("light ")]
            raise BakeError("The scene has no light to bake: add a light with power, an "
                            "emitting material (Emission strength above 0) or a World that "
                            "emits" + (f" (left out: {', '.join(skipped)})" if skipped else ""))

    def _emission_textures(self, record):
        """(T, 3): each triangle's mean of its material's emission texture (1 where the
        material has none): EMISSION_SAMPLES² points per triangle, nearest texel, the
        texture repeated as Blender's Image Texture node repeats it. A triangle's light
        leaves it as its mean: the lightmaps around a screen see its light, not its
        picture."""
        d = self.scene
        out = np.ones((len(record.triangles), 3))
        for m in np.unique(record.material):
            info = d.materials[int(m)]
            if info.emission_graph is not None:
                out[np.flatnonzero(record.material == m)] = _graph_means(
                    info.emission_graph, record, record.material == m, upper=None)
                continue
            texture = info.emission_texture
            if texture is None:
                continue
            tris = np.flatnonzero(record.material == m)
            layer = record.uv_layers.get(info.emission_uv_map)
            if layer is None:
                self.warnings.add(
                    f"Material '{info.name}': its emission texture's UV layer "
                    f"'{info.emission_uv_map or 'render'}' is missing on '{record.name}'; "
                    "its mean colour is used")
                out[tris] = np.asarray(texture, np.float64).reshape(-1, 3).mean(axis=0)
                continue
            corners = np.asarray(layer, np.float64)[record.loops[tris]]  # (k, 3, 2)
            out[tris] = triangle_texture_means(texture, corners)
        return out

    def _prepare_daylight(self, world):
        """The World, the suns and the portals as ``world_light.Daylight`` (photons aimed
        at the bounding sphere of the baked objects); portals without sky or sun are
        ignored, and the report says so."""
        from . import world_light

        d = self.scene
        suns = [l for l in self.lights if l.kind == "SUN"]
        portals = list(d.portals)
        if portals and world is None and not suns:
            names = ", ".join(f"'{p.name}'" for p in portals)
            self.report.skipped.append(
                f"portal{'s' * (len(portals) > 1)} {names} (no World light or sun to let in)")
            portals = []
        self.daylight = None
        if world is None and not suns:
            return
        recv = np.concatenate([r.positions for r in d.bake_records])
        rlo, rhi = recv.min(axis=0), recv.max(axis=0)
        # 1 % larger than the baked objects' bounding sphere: room for float error only
        # (the discs' mixture is unbiased whatever this radius).
        self.daylight = world_light.Daylight(
            world=world, suns=suns, portals=portals, receivers_center=(rlo + rhi) / 2,
            receivers_radius=max(float(np.linalg.norm(rhi - rlo)) / 2 * 1.01, 1e-12))

    def choose_radius(self):
        """Settings.auto_kernel for the one-radius gathers (``gather.bake_radius``); the
        surface gather picks a radius per texel instead."""
        from ..gpu_passes import gather

        s = self.settings
        if not s.auto_kernel or s.gather_method == "SURFACE":
            return
        images = len(self._groups())
        radius = gather.bake_radius(s.photons, s.resolution, images, s.target_noise,
                                    s.kernel_shape)
        self.settings = s.with_changes(kernel_radius=radius)
        self.report.kernel_radius = radius

    def choose_denoiser(self):
        """What the ``denoiser`` setting runs (engine.denoise.resolve): AUTO is OIDN
        with the default gather (SURFACE, automatic radius); a fixed kernel or a paper
        gather asked for is kept as it is. OIDN asked for takes the ungathered photon
        map whatever the radius, and says so; where it cannot load, a BakeError."""
        from . import denoise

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

    # -- atlas and texel maps ------------------------------------------------------
    def _groups(self):
        """The lightmap images and their objects: one scene atlas, or one image per
        object. Objects that share a mesh share its UV layers, so in the scene atlas
        their copies of one layout would fall on the same texels: each of them gets an
        image of its own (the layout packed once per mesh, ``build_uvs``), the other
        objects share the atlas."""
        d = self.scene
        per_object = lambda r: AtlasGroup(f"{d.image_prefix}_{r.name}", [r])
        if self.settings.atlas != "SCENE":
            return [per_object(r) for r in d.bake_records]
        shared = shared_mesh_keys(d.bake_records)
        atlas = [r for r in d.bake_records if r.mesh_key not in shared]
        groups = [AtlasGroup(f"{d.image_prefix}_{d.scene_name}", atlas)] if atlas else []
        for r in d.bake_records:
            if r.mesh_key in shared:
                group = per_object(r)
                if any(g.image_name == group.image_name for g in groups):
                    group.image_name += "_own"
                groups.append(group)
        return groups

    def build_uvs(self):
        from . import atlas

        start = time.perf_counter()
        s = self.settings
        self.groups = self._groups()
        shared = shared_mesh_keys(self.scene.bake_records)
        packed = {}  # mesh_key -> its layout, packed once for all the objects sharing it
        own = []
        for group in self.groups:
            key = group.records[0].mesh_key if len(group.records) == 1 else None
            if key in shared and s.atlas == "SCENE":  # per object, every image is its own
                own.append(f"{group.records[0].name} ({group.image_name})")
            if s.uv_source == "GENERATE":
                if key in shared and key in packed:
                    group.uvs = [np.array(u) for u in packed[key]]
                else:
                    group.uvs = self._pack(group)
                    if key in shared:
                        packed[key] = group.uvs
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
            group.chart_ids = _chart_ids(group.records, group.uvs)
        self.report.own_images = own
        self.timed("atlas", start)

    def _pack(self, group):
        """xatlas at the chart padding; where the charts do not fit (a scene of thousands
        of charts in a small image: 4 texels of padding around each is more than the
        image), the surface gather takes 2, then 1 texel (it crosses chart borders
        anyway; padding is only room for bilinear filtering) and says so."""
        from . import atlas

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

    def texel_maps(self):
        from . import memory

        start = time.perf_counter()
        res = self.settings.resolution
        memory.check(len(self.groups), res)
        for group in self.groups:
            group.maps = _rasterize(group, res)
            if getattr(group.maps, "warning", None):
                self.gl_warning = group.maps.warning  # reported once, by the gather
            if self.settings.uv_source == "EXISTING":
                self._warn_touching(group)
            group.shading = normal_maps.group_shading(group, self.scene.materials, res)
        self.timed("texel maps", start)
        if self._resamples():
            from . import resample
            s = self.settings
            texels = sum(int((g.maps.surface_id > 0).sum()) for g in self.groups)
            scarce = s.bake_until == "PHOTONS" and resample.scarce(s.photons, texels)
            for group in self.groups:
                if resample.fragmented(group.maps.surface_id):
                    self._internal_atlas(group)
                elif scarce:
                    # Charts that fit the denoiser, photons few for their texels: the
                    # internal atlas where it is coarser (resample.SCARCE_PHOTONS_PER_TEXEL).
                    self._internal_atlas(group, only_coarser=True)

    def _resamples(self):
        """Whether a fragmented user layout is baked in an internal atlas: the user's
        own layout (``uv_source`` EXISTING), denoised (its islands are what keeps the
        denoiser off), the lightmap alone (specular VIEW and the directional maps are
        gathered on the user's layout, as before), not on a farm or in the preview."""
        s = self.settings
        return (self.resample and s.uv_source == "EXISTING" and self.denoiser == "OIDN"
                and s.specular == "DIFFUSE" and s.directional == "NONE"
                and not any(g.shading is not None for g in self.groups))

    def _internal_atlas(self, group, only_coarser=False):
        """The group re-laid in an internal xatlas atlas (``_pack``: the atlas GENERATE
        would make, at the user's resolution), the user's layout kept in
        ``group.layout`` for the resampling. Nothing is written to the objects: the
        internal UVs live in this bake only. ``only_coarser``: a try, kept only where
        the internal atlas covers fewer texels than the user's layout
        (``resample.COARSER``); else (or where it does not fit at the chart padding, or
        the meshes are too many triangles for a cheap try) the group stays in the user's
        layout, as if never tried."""
        from . import atlas, resample

        start = time.perf_counter()
        res = self.settings.resolution
        user_maps, user_uvs, user_charts = group.maps, group.uvs, group.chart_ids
        if not only_coarser:
            uvs = self._pack(group)
        elif sum(len(r.triangles) for r in group.records) > resample.TRY_TRIANGLES:
            return
        else:
            try:
                uvs = atlas.pack([(r.positions, r.triangles) for r in group.records], res,
                                 self.settings.chart_padding)
            except BakeError:
                return
        group.uvs = uvs
        group.chart_ids = _chart_ids(group.records, uvs)
        self.timed("atlas", start)
        start = time.perf_counter()
        group.maps = _rasterize(group, res)
        self.timed("texel maps", start)
        if only_coarser and (group.maps.surface_id > 0).sum() > \
                resample.COARSER * (user_maps.surface_id > 0).sum():
            group.maps, group.uvs, group.chart_ids = user_maps, user_uvs, user_charts
            return
        start = time.perf_counter()
        triangle, point = resample.sample_points(user_uvs, uvs, res, res)
        self.timed("atlas", start)
        group.layout = resample.Layout(maps=user_maps, uvs=user_uvs, chart_ids=user_charts,
                                       triangle=triangle, point=point)
        self.report.resampled.append(f"'{group.image_name}' (internal {res} x {res})")

    def deliver(self):
        """After the last gather: every resampled group holds the user's layout again
        (its maps, UVs, islands, the resampled irradiance and which texels have a
        source), the internal atlas kept in ``group.internal``."""
        for group in self.groups:
            layout = group.layout
            if layout is None or group.internal is not None:
                continue
            group.internal = (group.maps, group.uvs, group.chart_ids, group.valid)
            group.irradiance = layout.apply(group.irradiance)
            group.maps, group.uvs, group.chart_ids = layout.maps, layout.uvs, layout.chart_ids
            group.valid = layout.valid

    def _warn_touching(self, group):
        """A user's layout whose islands touch (Lightmap Pack with no margin): the bake
        keeps them apart (texel owners, the world pass across seams), but a renderer's
        bilinear filter mixes neighbouring texels of different islands."""
        from . import atlas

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

    # -- photons and the gather ------------------------------------------------------
    def trace_scene(self):
        """The engine's TraceScene over every visible mesh (baked or not). The ray caster
        first: 'EMBREE' where embreex does not load fails here, before any work (the
        BVHTree is built either way: the invalid-texel test's nearest-point queries use
        it)."""
        from . import raycast

        tracer = raycast.resolve(self.settings.tracer)
        self.report.tracer = tracer
        tscene = build_trace_scene(self.scene, self.groups, self.settings.resolution,
                                   self.scene_center, self.scene_radius, tracer=tracer)
        from . import ggx
        if self.settings.specular == "VIEW" and self.scene.eye is not None:
            # (Without a camera VIEW bakes E/pi as DIFFUSE does, the same photons.)
            tscene.lobes = ggx.lobe_table([getattr(m, "brdf", None) for m in self.scene.materials])
        else:
            # Metals and Glossy BSDFs send the light on where Cycles sends it (their
            # GGX lobe) in a DIFFUSE bake too; no lobe anywhere: None, nothing to do.
            tscene.lobes = ggx.lobe_table([getattr(m, "transport", None)
                                           for m in self.scene.materials])
        if tscene.lobes is not None:
            tscene.tri_material = np.concatenate(
                [np.asarray(r.material, np.int64) for r in self.scene.records])
        return tscene

    def trace_and_gather(self):
        """Trace and gather: once (bake_until PHOTONS), or in rounds until the noise
        estimate meets target_noise (NOISE) or the time budget is spent (TIME). Rounds
        draw independent photon streams and are combined photon-weighted, so N photons in
        rounds estimate the same lightmap as N photons at once. Yields (fraction,
        message) like the adapter's steps."""
        from . import photon_tracing, progressive

        s = self.settings
        start = time.perf_counter()
        self.tscene = self.trace_scene()
        self.timed("trace scene", start)
        self.measure_daylight()
        self.find_invalid_texels()
        cap = int(s.photons)
        planned = progressive.first_round(
            s.bake_until, cap, photon_tracing.available_processes(s.processes),
            photon_tracing.CHUNK)
        done = 0
        while True:
            total = done + planned
            yield from self.trace_round(planned, self.report.rounds, done, total)
            done = total
            self.check_cancel()
            yield 0.8, ("Gathering on the GPU" if s.bake_until == "PHOTONS" else
                        f"Gathering on the GPU (round {self.report.rounds})")
            gather_start = time.perf_counter()
            bake_gather.gather(self)
            gather_seconds = time.perf_counter() - gather_start
            self.check_cancel()
            planned = self.next_round(done, cap, gather_seconds)
            if planned <= 0:
                break
        self.deliver()
        bake_gather.gather_directional(self)
        for group in self.groups:
            bake_gather.warn_black_objects(self, group)
        self.warn_energy_cut()

    def measure_daylight(self):
        """The daylight pilot (``world_light.measure_reach``): which share of each
        daylight source's photons reaches a baked surface; sets the photon shares and the
        report's figures, and warns about portals that see no sky."""
        from . import lights as lights_mod, world_light

        if self.daylight is None:
            return
        start = time.perf_counter()
        sources = world_light.measure_reach(self.daylight, self.tscene, self.settings.seed)
        r = self.report
        r.daylight_sources = dict(self.daylight.reach)
        weights = np.array([max(0.0, lights_mod.luminance(s[2].weight)) for s in sources])
        reach = np.array([self.daylight.reach[s[0]] for s in sources])
        if weights.sum() > 0:
            r.daylight_reach = float((weights * reach).sum() / weights.sum())
        if self.daylight.portals:
            outside = [reach[i] for i, s in enumerate(sources) if "through portal" not in s[0]]
            if outside and max(outside) > 1e-3:
                r.daylight_uncovered = float(max(outside))
        for portal in self.daylight.portals:
            through = [reach[i] for i, s in enumerate(sources)
                       if s[0].endswith(f"through portal '{portal.name}'")]
            if through and max(through) < 0.01:
                self.warnings.add(
                    f"Portal '{portal.name}' lets almost no sky or sun into baked surfaces: "
                    "it may face the wrong way (its light direction, local -Z, must point "
                    "into the room) or be blocked; the bake stays correct, its photons are "
                    "wasted")
        self.timed("daylight pilot", start)

    def find_invalid_texels(self):
        """Texels whose surface point lies inside or under other geometry (a box standing
        on the floor) never receive photons: found with short back-face ray tests
        (engine.validity), they are left out of the gather and filled by dilation."""
        from . import validity

        start = time.perf_counter()
        invalid = 0
        for group in self.groups:
            bad = validity.invalid_texels(self.tscene, group.maps, seed=self.settings.seed)
            group.valid = (group.maps.surface_id > 0) & ~bad
            invalid += int(bad.sum())
        self.report.invalid_texels = invalid
        self.timed("invalid texels", start)

    def warn_energy_cut(self):
        r, cap = self.report, self.settings.max_bounces
        r.energy_cut = self.trace_result.energy_cut()
        if r.energy_cut > ENERGY_CUT_WARNING:
            self.warnings.add(
                f"Max Bounces {cap} cut photon paths that still carried light: the lightmaps "
                f"miss ~{r.energy_cut:.1%} of it (estimated); raise 'max_bounces' or lower "
                "albedos near 1 (base colours close to white)")

    def next_round(self, done, cap, gather_seconds):
        """Photons for the next round (0 = stop), from the noise and timing so far
        (``engine.progressive``)."""
        from . import progressive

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
        elapsed = time.perf_counter() - self.t0
        reserve = progressive.time_reserve(gather_seconds,
                                           r.stage_seconds.get("read scene", 0.0),
                                           len(self.groups))
        if s.directional != "NONE":
            reserve += gather_seconds  # the directional maps: about one more gather
        if r.rounds == 1 and elapsed + reserve > s.time_budget:
            self.warnings.add(
                f"Time budget {s.time_budget:g} s is shorter than the smallest progressive "
                f"bake ({elapsed:.1f} s for {done:,} photons)")
        if r.noise is None:
            return 0  # nothing to measure (a black lightmap): more photons will not help
        return progressive.next_time_round(done, cap, s.time_budget, elapsed,
                                           self.trace_result.seconds, reserve, r.rounds)

    def trace_round(self, photons, round_index, done, total):
        """Trace one round of ``photons`` and merge it into the groups' maps (yields
        progress while a worker thread traces, when ``threaded``)."""
        from . import photon_dirs, photon_tracing

        from ..gpu_passes import view_gather
        start = time.perf_counter()
        s = self.settings
        directions = photon_dirs.reservoirs_for(sum(
            int(w) * int(h) for w, h in self.tscene.image_sizes)) \
            if view_gather.collects_directions(s, self.scene) else 0
        self.directions = directions
        progress = [0.0]
        outcome = {}

        def run():
            try:
                outcome["result"] = photon_tracing.trace(
                    self.tscene, self.lights, self.emitters, photons, s.max_bounces,
                    s.seed, store_first_hit=False,
                    progress=lambda f: progress.__setitem__(0, f),
                    should_cancel=self.should_cancel,
                    processes=photon_tracing.available_processes(s.processes),
                    round_index=round_index, daylight=self.daylight,
                    directions=directions, directional=self.directional_level())
            except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
                outcome["error"] = exc

        if self.threaded:
            # The UI stays responsive (progress, Esc) while the tracer works; the tracer
            # touches only numpy arrays, Embree and the BVHTree, never bpy data.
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
        if outcome["result"].stalled:
            self.warnings.add(
                "A photon-tracing worker process stopped answering, so the photons were "
                "traced again in Blender's own process (the same result, slower); if this "
                "repeats, set Processes to 1 or the tracer to BVHTree")
        self._merge_round(outcome["result"])
        # A progressive bake's first round is its pilot (what the next rounds are
        # planned from): timed apart from the rounds after it.
        pilot = s.bake_until != "PHOTONS" and round_index == 0
        self.timed("pilot" if pilot else "photons", start)
        self._note_first_round()

    def directional_level(self):
        """What the trace sums for the directional lightmaps: 0 nothing (NONE), 1 every
        deposit's direction, 2 the first hits' too (lighting FULL: the direct light)."""
        s = self.settings
        if s.directional == "NONE":
            # normal maps scale the indirect light by its mean direction
            return 1 if any(g.shading is not None for g in self.groups) else 0
        return 2 if s.lighting == "FULL" else 1

    def _note_first_round(self):
        if self.report.rounds == 1:
            if self.settings.lighting == "INDIRECT":
                self.report.skipped.append("direct term (Indirect lighting: the renderer adds it)")
            # Directions are kept only for VIEW with a baked material that is not diffuse
            # (never by a farm's tasks: ``gather_traced``).
            if not self.directions:
                self.report.skipped.append(
                    "photon directions (every baked material is diffuse: View is albedo x "
                    "E/pi)" if self.settings.specular == "VIEW" else
                    "photon directions (all materials are baked as diffuse)")

    def gather_traced(self, result):
        """The end of a one-round (PHOTONS) bake whose photons were traced elsewhere (a
        farm's merged partial files, ``engine.farm``): the steps ``trace_and_gather``
        takes after its trace, so the lightmaps are the same bit for bit."""
        start = time.perf_counter()
        self._merge_round(result)
        self.timed("photons", start)
        self._note_first_round()
        bake_gather.gather(self)
        bake_gather.gather_directional(self)
        for group in self.groups:
            bake_gather.warn_black_objects(self, group)
        self.warn_energy_cut()

    def _merge_round(self, result):
        """The round's maps into the groups', photon-weighted (``progressive.merge_flux``),
        and one TraceResult for all rounds (``progressive.merge_trace``)."""
        from . import progressive

        n = result.photons_emitted
        before = self.report.photons
        for group, flux, flux_a, flux_sq in zip(self.groups, result.flux, result.flux_a,
                                                result.flux_sq):
            group.flux, group.flux_a, group.flux_sq = progressive.merge_flux(
                (group.flux, group.flux_a, group.flux_sq), (flux, flux_a, flux_sq), before, n)
        if result.dir_sums is not None:
            from . import directional
            for gi, group in enumerate(self.groups):
                group.dir_sums = directional.merge_rounds(group.dir_sums, result.dir_sums[gi],
                                                          before, n)
                if result.first_dir_sums is not None:
                    group.first_dir_sums = directional.merge_rounds(
                        group.first_dir_sums, result.first_dir_sums[gi], before, n)
        if result.dirs is not None:
            from . import photon_dirs
            for group, dirs in zip(self.groups, result.dirs):
                group.dirs = photon_dirs.merge_rounds([group.dirs], [dirs], before, n)[0] \
                    if group.dirs is not None else dirs
        self.report.photons = before + n
        self.report.rounds += 1
        self.trace_result = progressive.merge_trace(
            self.trace_result, result, ([g.flux for g in self.groups],
                                        [g.flux_a for g in self.groups],
                                        [g.flux_sq for g in self.groups]))
        self.report.rays_per_second = (self.trace_result.rays_cast
                                       / max(self.trace_result.seconds, 1e-9))


def build_trace_scene(scene, groups, resolution, scene_center, scene_radius, tracer="AUTO"):
    """The tracer's TraceScene over every mesh of ``scene`` (a SceneDescription): per
    triangle its corners, geometric normal, albedo (and albedo texture), and for baked
    meshes its lightmap image, UVs and chart; the BVHTree from ``scene.build_bvh``, and
    ``tracer`` (raycast: 'AUTO', 'EMBREE', 'BVHTREE') for the ray casts."""
    from . import photon_tracing

    positions, normals, albedo, texture, texture_uv, image, lm_uv = [], [], [], [], [], [], []
    emitting, passing, coat, translucent = [], [], [], []
    textures, texture_index = [], {}
    group_of = {}
    for gi, group in enumerate(groups):
        for r, uv, ids in zip(group.records, group.uvs, group.chart_ids):
            group_of[r.name] = (gi, uv, ids)
    charts, tri_object, object_names = [], [], {}
    verts, tris, base = [], [], 0
    infos = scene.materials
    for r in scene.records:
        key = r.object_name or r.name
        tri_object.append(np.full(len(r.triangles), object_names.setdefault(
            key, len(object_names)), np.int32))
        corners = r.corner_positions
        geo = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        length = np.linalg.norm(geo, axis=1, keepdims=True)
        normals.append(np.divide(geo, length, out=np.zeros_like(geo), where=length > 0))
        positions.append(corners)
        verts.append(r.positions)
        tris.append(r.triangles + base)
        base += len(r.positions)
        albedo.append(triangle_albedo(r, infos))
        emitting.append(np.array([max(infos[m].emission) > 0 for m in range(len(infos))],
                                 dtype=bool)[r.material])
        passing.append(np.array([infos[m].transmission for m in range(len(infos))])[r.material])
        translucent.append(np.array([infos[m].translucency for m in range(len(infos))])[r.material])
        coat.append(np.asarray(r.material, np.int64))
        tex, tuv = _texture_rows(r, infos, lambda i: (i.texture, i.texture_uv_map),
                                 textures, texture_index)
        baked = _add_baked(r.albedo_texture, tex, tuv, textures, texture_index)
        if baked is not None:  # Cycles' colour bake: the tracer samples it per hit
            albedo[-1][baked] = 1.0  # albedo = texture x tri_albedo
        texture.append(tex)
        texture_uv.append(tuv)
        gi, uv, ids = group_of.get(r.name, (-1, None, None))
        image.append(np.full(len(r.triangles), gi, dtype=np.int32))
        charts.append(ids if ids is not None else np.zeros(len(r.triangles), np.int64))
        lm_uv.append(uv.astype(np.float32) if uv is not None else
                     np.zeros((len(r.triangles), 3, 2), dtype=np.float32))
    bvh = scene.build_bvh(np.concatenate(verts).tolist(), np.concatenate(tris).tolist())
    cutout = _cutout(scene.records, infos)
    return photon_tracing.TraceScene(
        bvh=bvh, tri_positions=np.concatenate(positions),
        tri_normals=np.concatenate(normals), tri_albedo=np.concatenate(albedo),
        tri_texture=np.concatenate(texture), textures=textures,
        tri_texture_uv=np.concatenate(texture_uv), tri_image=np.concatenate(image),
        tri_lightmap_uv=np.concatenate(lm_uv),
        image_sizes=[(resolution, resolution)] * len(groups),
        scene_center=scene_center, scene_radius=scene_radius,
        tri_chart=np.concatenate(charts).astype(np.int64),
        texel_owner=[g.maps.surface_id for g in groups], tracer=tracer,
        tri_emitting=np.concatenate(emitting),
        tri_passing=_passing(np.concatenate(passing)), cutout=cutout,
        tri_object=np.concatenate(tri_object), object_names=list(object_names),
        tri_translucent=_passing(np.concatenate(translucent)),
        **_normal_map_rows(scene.records, infos),
        **_coats(infos, np.concatenate(coat)))


def _normal_map_rows(records, infos):
    """TraceScene.tri_normal_map, normal_maps and tri_normal_frames (the frames of
    MeshData.normal_frames with the corner normals), or nothing where no triangle has a
    normal map."""
    if not any(getattr(r, "normal_frames", None) is not None for r in records):
        return {}
    rows = [i for i, m in enumerate(infos) if getattr(m, "normal_map", None) is not None]
    index = np.full(len(infos) + 1, -1, np.int64)
    index[rows] = np.arange(len(rows))
    tri_rows, frames = [], []
    for r in records:
        t = len(r.triangles)
        f = np.zeros((t, 3, 9), np.float32)  # 108 bytes a triangle, every triangle
        row = np.full(t, -1, np.int64)
        nf = getattr(r, "normal_frames", None)
        if nf is not None:
            mapped = np.isfinite(nf[:, 0, 0])
            f[mapped, :, :6] = nf[mapped]
            f[:, :, 6:9] = r.corner_normals
            row[mapped] = index[np.asarray(r.material)[mapped]]
        tri_rows.append(row)
        frames.append(f)
    return dict(tri_normal_map=np.concatenate(tri_rows),
                normal_maps=[(infos[i].normal_map[0], infos[i].normal_map[2],
                              bool(getattr(infos[i], "bump_correction", True))) for i in rows],
                tri_normal_frames=np.concatenate(frames))


def _coats(infos, tri_material):
    """TraceScene.coats and tri_coat: the layer rows of the materials that have one (a
    Principled BSDF's layers, MaterialInfo.coat) and each triangle's row (-1: none),
    and the same for the readings (MaterialInfo.reading: readings, tri_reading) and the
    Oren-Nayar rows (MaterialInfo.oren: oren, tri_oren); none where no material has one
    (every bounce then as before, Lambertian, read as E/pi)."""
    from . import ggx
    out = {}
    for attr, rows_name, tri_name, as_row in (
            ("coat", "coats", "tri_coat", None),
            ("reading", "readings", "tri_reading", lambda r: ggx.layer_row(r, 0.0)),
            ("oren", "oren", "tri_oren", None)):
        rows = [i for i, m in enumerate(infos) if getattr(m, attr, None) is not None]
        if not rows:
            continue
        index = np.full(len(infos) + 1, -1, np.int64)
        index[rows] = np.arange(len(rows))
        values = [getattr(infos[i], attr) for i in rows]
        out[rows_name] = np.array([as_row(v) if as_row else v for v in values], dtype=np.float64)
        out[tri_name] = index[tri_material]
    return out


def _cutout(records, infos):
    """The scene's cutout.Cutout (each triangle's material's opacity and alpha texture,
    through its UV layer), or None where every material is opaque."""
    from .cutout import Cutout

    if all(i.opacity >= 1.0 and i.opacity_texture is None for i in infos) and \
            all(r.opacity_texture is None for r in records):
        return None
    opacity, index, uvs, textures, known = [], [], [], [], {}
    for r in records:
        opacity.append(np.array([i.opacity for i in infos], np.float32)[r.material])
        tex, uv = _texture_rows(r, infos, lambda i: (i.opacity_texture, i.opacity_uv_map),
                                textures, known)
        _add_baked(r.opacity_texture, tex, uv, textures, known)  # Cycles' evaluation
        index.append(tex)
        uvs.append(uv)
    return Cutout(opacity=np.concatenate(opacity), texture_index=np.concatenate(index),
                  textures=textures, uv=np.concatenate(uvs))


def _texture_rows(record, infos, texture_of, textures, known):
    """(T,) int32 index into ``textures`` (-1: none) and (T, 3, 2) float32 corner UVs:
    each triangle's material texture, ``texture_of(info)`` = (array or None, UV layer
    name), through that layer of ``record`` (a layer it lacks: none). New arrays join
    ``textures`` (``known``: id -> index)."""
    tex = np.full(len(record.triangles), -1, np.int32)
    uv = np.zeros((len(record.triangles), 3, 2), np.float32)
    for m in np.unique(record.material):
        array, uv_map = texture_of(infos[int(m)])
        layer = record.uv_layers.get(uv_map)
        if array is None or layer is None:
            continue
        key = id(array)
        if key not in known:
            known[key] = len(textures)
            textures.append(array)
        mask = record.material == m
        tex[mask] = known[key]
        uv[mask] = layer[record.loops[mask]]
    return tex, uv


def _add_baked(baked_texture, tex, uv, textures, known):
    """A record's Cycles-evaluated texture (MeshData.albedo_texture / opacity_texture:
    the image and corner UVs, NaN rows where another material is) into the rows of
    ``tex`` and ``uv`` (_texture_rows' arrays) and ``textures``; returns the rows it
    set, or None without one."""
    if baked_texture is None:
        return None
    image, corners = baked_texture
    rows = ~np.isnan(corners[:, 0, 0])
    if id(image) not in known:
        known[id(image)] = len(textures)
        textures.append(image)
    tex[rows] = known[id(image)]
    uv[rows] = corners[rows]
    return rows


def _passing(transmission):
    """(T,) transmission per triangle -> TraceScene.tri_passing, None when all opaque."""
    return transmission if np.any(transmission > 0) else None


def _rasterize(group, res):
    """The texel maps of a group's current layout (its uvs and chart ids)."""
    from ..gpu_passes import texel_maps

    return texel_maps.rasterize(
        np.concatenate(group.uvs).astype(np.float32),
        np.concatenate([r.corner_positions for r in group.records]),
        np.concatenate([r.corner_normals for r in group.records]),
        np.concatenate(group.chart_ids).astype(np.int32), res, res)


def triangle_albedo(record, infos):
    """(T, 3) the albedo of each of ``record``'s triangles: its material's; where the
    material's base colour is a node graph (MaterialInfo.albedo_graph) the graph's mean
    over the triangle; where Cycles evaluated it (MeshData.albedo_texture) that image's
    mean over the triangle (8 x 8 points). Clamped to [0, 1], as a constant albedo is
    (a bounce above 1 would create energy)."""
    albedo = np.array([infos[m].albedo for m in range(len(infos))])[record.material]
    baked = _baked_means(record.albedo_texture)
    if baked is not None:
        albedo[baked[0]] = baked[1]
    for m in np.unique(record.material):
        graph = infos[int(m)].albedo_graph
        if graph is not None:
            albedo[record.material == m] = _graph_means(graph, record, record.material == m)
    return albedo


def _graph_means(graph, record, mask, upper=1.0):
    """(k, 3) an albedo_graph's mean over each of ``record``'s triangles in ``mask``,
    clamped to [0, upper] (None: no upper bound, for an emission)."""
    from . import albedo_graph

    tris = np.flatnonzero(mask)
    attributes = {name: a[tris] for name, a in record.attributes.items()}
    uvs = {name: np.asarray(record.uv_layers[name])[record.loops[tris]]
           for name in albedo_graph.uv_maps(graph) if name in record.uv_layers}
    values = np.nan_to_num(albedo_graph.triangle_albedo(graph, len(tris), attributes, uvs),
                           nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(values, 0.0, upper)


def _baked_means(baked_texture):
    """(the rows, (k, 3) each one's mean over its triangle, 8 x 8 points) of a record's
    Cycles-evaluated texture (MeshData.albedo_texture / emission_texture), or None."""
    if baked_texture is None:
        return None
    image, corners = baked_texture
    rows = np.flatnonzero(~np.isnan(corners[:, 0, 0]))
    return rows, triangle_texture_means(image, corners[rows], side=8)


EMISSION_SAMPLES = 4  # per side: 4 x 4 points per triangle (emission_textures)


def triangle_texture_means(texture, corners, side=EMISSION_SAMPLES):
    """(k, 3) the mean of ``texture`` (h, w, 3) over each of k triangles given by their
    corner UVs (k, 3, 2): side² points of equal area strictly inside the triangle
    (albedo_graph.triangle_points), nearest texel, UVs repeated."""
    from .albedo_graph import triangle_points

    h, w = texture.shape[:2]
    weights = triangle_points(side)
    uv = np.einsum("sc,kcj->ksj", weights, np.asarray(corners, np.float64))
    uv = uv - np.floor(uv)
    x = np.minimum((uv[..., 0] * w).astype(np.int64), w - 1)
    y = np.minimum((uv[..., 1] * h).astype(np.int64), h - 1)
    return np.asarray(texture, np.float64)[y, x, :3].mean(axis=1)


def shared_mesh_keys(records):
    """The mesh keys that more than one of ``records`` has (None never counts)."""
    keys = [r.mesh_key for r in records if r.mesh_key is not None]
    return {k for k in keys if keys.count(k) > 1}


def _chart_ids(records, uvs):
    """Per record the UV islands of its corner UVs, numbered on across the records of
    one image (atlas.chart_ids)."""
    from . import atlas

    out, offset = [], 0
    for r, uv in zip(records, uvs):
        ids = atlas.chart_ids(r.triangles, uv).astype(np.int64) + offset
        out.append(ids)
        offset = int(ids.max())
    return out
