"""``BakeSettings``: every setting of one bake, frozen, validated, built once from the
Scene's PropertyGroup (``operators/properties.py``) or from batch arguments.

This module is the one source of each setting's default (the dataclass), range (the
``*_RANGE`` pairs) and allowed values (the tuples below, in display order): the Scene's
properties, the batch command's choices and the engine's stages take them from here."""
from dataclasses import dataclass, fields, replace

from .errors import BakeError

RESOLUTION_RANGE = (16, 8192)
KERNEL_RADIUS_RANGE = (0, 32)
PHOTONS_RANGE = (1, 1_000_000_000)
MAX_BOUNCES_RANGE = (1, 1024)
TARGET_NOISE_RANGE = (0.001, 0.5)
NORMAL_THRESHOLD_RANGE = (-1.0, 1.0)  # a cosine
DIRECT_SAMPLES_RANGE = (1, 4096)
PROCESSES_RANGE = (0, 1024)
# The seed keys numpy's SeedSequence, which takes no negative number (a bare
# "ValueError: expected non-negative integer" from the tracer otherwise); the top is the
# scene property's (a 32-bit int).
SEED_RANGE = (0, 2**31 - 1)

ATLAS_MODES = ("SCENE", "OBJECT")
UV_SOURCES = ("GENERATE", "EXISTING")
LIGHTING_MODES = ("INDIRECT", "FULL")
# DIFFUSE: every surface baked as diffuse, the lightmap E/pi; VIEW: the paper's
# view-dependent gather for the scene camera, the lightmap the outgoing radiance toward
# it with each material's BRDF applied (gpu_passes/view_gather.py).
SPECULAR_MODES = ("DIFFUSE", "VIEW")
# NONE: the lightmap only; DOMINANT: also Unity's directional lightmap (dominant incoming
# direction); SH_L1: also Godot 4 LightmapGI's L1 spherical harmonics (engine/directional.py).
DIRECTIONAL_MODES = ("NONE", "DOMINANT", "SH_L1")
KERNEL_SHAPES = ("EPANECHNIKOV", "GAUSSIAN", "BOX")
GATHER_METHODS = ("SURFACE", "LOOP", "BLEND", "NUMPY")
UV_GATHER_METHODS = GATHER_METHODS[1:]  # the paper's fixed-radius forms (gpu_passes/gather)
SURFACE_MAX_RADIUS = 16  # the surface gather's bins (gpu_passes/surface_gather.NMAX)
MAX_KERNEL_RADIUS_RANGE = (1, SURFACE_MAX_RADIUS)
DEFAULT_PADDING = 4  # texels between generated charts (dilation and bilinear room)
BAKE_UNTIL = ("PHOTONS", "NOISE", "TIME")
# The ray caster (engine/raycast.py): AUTO = Embree where the embreex wheel loads, else
# Blender's BVHTree; EMBREE where embreex does not load is an error at bake time.
TRACERS = ("AUTO", "EMBREE", "BVHTREE")
# AUTO: OIDN's RTLightmap filter where the pyoidn wheel loads, else none; OIDN: that or a
# BakeError; NONE: the gather's kernel only (engine/denoise.py).
DENOISERS = ("AUTO", "OIDN", "NONE")
TIME_BUDGET_RANGE = (0.1, 86400.0)


@dataclass(frozen=True)
class BakeSettings:
    photons: int = 500_000  # the count; with bake_until NOISE / TIME the most to emit
    # PHOTONS: emit `photons`; NOISE: trace in rounds until the estimated noise is at most
    # `target_noise`; TIME: trace in rounds for about `time_budget` seconds of bake.
    bake_until: str = "PHOTONS"
    time_budget: float = 10.0  # seconds, the whole bake (bake_until TIME)
    resolution: int = 256
    atlas: str = "SCENE"
    uv_source: str = "GENERATE"
    uv_map: str = "PhotonLightmap"
    kernel_radius: int = 2  # the fixed kernel (auto_kernel off), texels
    # Each texel picks its own radius (1..max_kernel_radius) for target_noise (SURFACE
    # gather); the paper's LOOP/BLEND/NUMPY gathers pick one radius for the bake.
    auto_kernel: bool = True
    max_kernel_radius: int = 16
    target_noise: float = 0.03  # relative noise aimed at: automatic radius, bake_until NOISE
    normal_threshold: float = 0.9
    # Paths end by Russian roulette (unbiased); the cap only guards against endless
    # paths (albedo 1). At 128 it cuts rho^128 of the indirect light: 1e-16 at 0.75,
    # 1.4e-6 at 0.9; the bake warns when it cuts more than 0.5 % (BakeReport.energy_cut).
    max_bounces: int = 128
    seed: int = 0
    lighting: str = "INDIRECT"
    specular: str = "DIFFUSE"
    # Directional lightmaps for engines, written beside the lightmap (engine/directional.py).
    directional: str = "NONE"
    kernel_shape: str = "EPANECHNIKOV"
    gather_method: str = "SURFACE"
    # The learned denoiser on the photon map (SURFACE gather): AUTO, OIDN or NONE.
    denoiser: str = "AUTO"
    direct_samples: int = 16
    padding: int = 0  # texels between charts; 0 = automatic
    processes: int = 0  # photon-tracing worker processes; 0 = one per core
    tracer: str = "AUTO"  # ray caster: AUTO (Embree where it loads), EMBREE, BVHTREE
    keep_debug_maps: bool = False
    # Trace the World's light (Background colour, HDRI, sky) as photons, through the
    # Cycles light portals where the scene has them.
    world_light: bool = True
    output_dir: str = "//photon_gather"

    @property
    def chart_padding(self):
        """Texels between generated charts, and the rounds of dilation. The surface gather
        crosses chart borders in world space, so its padding is only room for bilinear
        filtering (DEFAULT_PADDING, whatever the radius: the generated layout does not
        depend on the kernel; lightmaps under 64 texels get resolution / 16, at least 2).
        The paper's UV gathers stop at a chart's border and keep at least the radius plus
        two texels, as before."""
        if self.gather_method == "SURFACE":
            return max(self.padding, min(DEFAULT_PADDING, max(2, self.resolution // 16)))
        return max(self.padding, self.kernel_radius + 2)

    def validated(self):
        """Return self, or raise BakeError naming the first setting out of range."""
        def in_range(name, value, lo, hi):
            if not (lo <= value <= hi):
                raise BakeError(f"Setting '{name}' is {value}; it must be between {lo} and {hi}")

        in_range("resolution", self.resolution, *RESOLUTION_RANGE)
        in_range("kernel_radius", self.kernel_radius, *KERNEL_RADIUS_RANGE)
        in_range("max_kernel_radius", self.max_kernel_radius, *MAX_KERNEL_RADIUS_RANGE)
        if self.gather_method == "SURFACE" and not self.auto_kernel and \
                self.kernel_radius > SURFACE_MAX_RADIUS:
            raise BakeError(f"Setting 'kernel_radius' is {self.kernel_radius}; the surface "
                            f"gather takes at most {SURFACE_MAX_RADIUS} (the LOOP, BLEND and "
                            "NUMPY gathers take up to 32)")
        in_range("photons", self.photons, *PHOTONS_RANGE)
        in_range("max_bounces", self.max_bounces, *MAX_BOUNCES_RANGE)
        in_range("direct_samples", self.direct_samples, *DIRECT_SAMPLES_RANGE)
        in_range("processes", self.processes, *PROCESSES_RANGE)
        in_range("seed", self.seed, *SEED_RANGE)
        in_range("target_noise", self.target_noise, *TARGET_NOISE_RANGE)
        if not (TIME_BUDGET_RANGE[0] <= self.time_budget <= TIME_BUDGET_RANGE[1]):
            raise BakeError(f"Setting 'time_budget' is {self.time_budget} s; it must be "
                            f"between {TIME_BUDGET_RANGE[0]} and {TIME_BUDGET_RANGE[1]:.0f} s")
        if not (NORMAL_THRESHOLD_RANGE[0] <= self.normal_threshold <= NORMAL_THRESHOLD_RANGE[1]):
            raise BakeError(
                f"Setting 'normal_threshold' is {self.normal_threshold}; it is a cosine "
                "and must be between -1 and 1")
        for name, allowed in (("atlas", ATLAS_MODES), ("uv_source", UV_SOURCES),
                              ("lighting", LIGHTING_MODES), ("kernel_shape", KERNEL_SHAPES),
                              ("gather_method", GATHER_METHODS), ("bake_until", BAKE_UNTIL),
                              ("tracer", TRACERS), ("denoiser", DENOISERS),
                              ("specular", SPECULAR_MODES),
                              ("directional", DIRECTIONAL_MODES)):
            value = getattr(self, name)
            if value not in allowed:
                raise BakeError(f"Setting '{name}' is '{value}'; choose one of {', '.join(allowed)}")
        if not self.uv_map.strip():
            raise BakeError("Setting 'uv_map' is empty; name the lightmap UV layer")
        if 2 * self.kernel_radius + 1 > self.resolution:
            raise BakeError(
                f"Kernel radius {self.kernel_radius} is wider than the {self.resolution}-texel "
                "lightmap; lower 'kernel_radius' or raise 'resolution'")
        return self

    def with_changes(self, **changes):
        return replace(self, **changes)

    @classmethod
    def field_names(cls):
        return [f.name for f in fields(cls)]
