"""The settings the user edits (``Scene.photon_gather``) and the per-object result
(``Object.photon_gather.lightmap``), and their translation into the engine's frozen
``BakeSettings``."""
import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty,
                       PointerProperty, StringProperty)

from ..gpu_passes.settings import (BakeSettings, KERNEL_RADIUS_RANGE, MAX_BOUNCES_RANGE,
                                   RESOLUTION_RANGE, SURFACE_MAX_RADIUS, TIME_BUDGET_RANGE)

_DEFAULT = BakeSettings()


def _fixed_kernel(settings, _context):
    """A script or the panel that sets Kernel Radius asks for that radius: the fixed
    kernel (docs/interface.md's `kernel_radius`), so automatic radius goes off."""
    if settings.auto_kernel:
        settings.auto_kernel = False


class PhotonGatherSettings(bpy.types.PropertyGroup):
    photons: IntProperty(
        name="Photons", description="Photons emitted from all lights together",
        default=_DEFAULT.photons, min=1, soft_min=1000, soft_max=50_000_000)
    bake_until: EnumProperty(
        name="Bake Until", description="When the bake stops tracing photons",
        items=(("PHOTONS", "Photon Count", "Emit exactly 'Photons' photons"),
               ("NOISE", "Target Noise",
                "Trace in rounds until the estimated noise is at most 'Target Noise' "
                "('Photons' is the most it emits)"),
               ("TIME", "Time Budget",
                "Trace in rounds for about 'Time Budget' seconds of bake in all "
                "('Photons' is the most it emits)")),
        default=_DEFAULT.bake_until)
    time_budget: FloatProperty(
        name="Time Budget", description="Seconds the whole bake may take (Bake Until: Time Budget)",
        default=_DEFAULT.time_budget, min=TIME_BUDGET_RANGE[0], max=TIME_BUDGET_RANGE[1],
        soft_max=600.0, unit="TIME_ABSOLUTE")
    resolution: IntProperty(
        name="Resolution", description="Side of each lightmap image, in texels",
        default=_DEFAULT.resolution, min=RESOLUTION_RANGE[0], max=RESOLUTION_RANGE[1])
    atlas: EnumProperty(
        name="Atlas", description="How baked objects share lightmap images",
        items=(("SCENE", "Scene", "One atlas image for all baked objects"),
               ("OBJECT", "Per Object", "One image per baked object")),
        default=_DEFAULT.atlas)
    uv_source: EnumProperty(
        name="UV Source", description="Where the lightmap UV layer comes from",
        items=(("GENERATE", "Generate", "Build the lightmap UV layer with xatlas"),
               ("EXISTING", "Existing", "Use the layer named in 'UV Map' exactly as it is")),
        default=_DEFAULT.uv_source)
    uv_map: StringProperty(
        name="UV Map", description="Name of the lightmap UV layer", default=_DEFAULT.uv_map)
    kernel_radius: IntProperty(
        name="Kernel Radius",
        description=("Fixed kernel: gather over (2N+1) x (2N+1) texels; larger is smoother "
                     "and blurrier. Setting it turns Automatic Radius off"),
        default=_DEFAULT.kernel_radius, min=KERNEL_RADIUS_RANGE[0], max=KERNEL_RADIUS_RANGE[1],
        update=_fixed_kernel)
    auto_kernel: BoolProperty(
        name="Automatic Radius",
        description=("Every texel picks its own kernel radius: the smallest whose gather "
                     "has the target noise (dark texels gather wider, bright ones sharper). "
                     "Off: the fixed Kernel Radius"),
        default=_DEFAULT.auto_kernel)
    max_kernel_radius: IntProperty(
        name="Max Radius",
        description="The widest kernel the automatic radius may pick, texels",
        default=_DEFAULT.max_kernel_radius, min=1, max=SURFACE_MAX_RADIUS)
    target_noise: FloatProperty(
        name="Target Noise",
        description=("Relative noise of the lightmap to aim at (0.05 = 5 %): where the bake "
                     "stops with Bake Until: Target Noise, and what the automatic radius aims at"),
        default=_DEFAULT.target_noise, min=0.001, max=0.5, subtype="FACTOR")
    normal_threshold: FloatProperty(
        name="Normal Threshold",
        description="Cosine; neighbours whose normal differs more are not gathered",
        default=_DEFAULT.normal_threshold, min=-1.0, max=1.0)
    max_bounces: IntProperty(
        name="Max Bounces",
        description=("Guard against endless photon paths (diffuse reflections): paths end "
                     "by Russian roulette, this cap only stops those in rooms with albedo "
                     "near 1. The bake warns when it cuts more than 0.5 % of the light"),
        default=_DEFAULT.max_bounces, min=MAX_BOUNCES_RANGE[0], max=MAX_BOUNCES_RANGE[1])
    seed: IntProperty(
        name="Seed", description="Same seed, same scene, same settings: same lightmap",
        default=_DEFAULT.seed, min=0)
    lighting: EnumProperty(
        name="Lighting", description="Which light the lightmap holds",
        items=(("INDIRECT", "Indirect", "Indirect light only; the renderer adds direct light"),
               ("FULL", "Full", "Direct and indirect light")),
        default=_DEFAULT.lighting)
    kernel_shape: EnumProperty(
        name="Kernel", description="Filter kernel of the gather",
        items=(("EPANECHNIKOV", "Epanechnikov", "1 - r^2/R^2: low bias, low noise"),
               ("GAUSSIAN", "Gaussian", "Smooth, a little more blur"),
               ("BOX", "Box", "Uniform weights, as the simplest gather")),
        default=_DEFAULT.kernel_shape)
    gather_method: EnumProperty(
        name="Gather", description="Which implementation of the gather runs",
        items=(("SURFACE", "GPU Surface",
                "The paper's loop with a radius per texel, gathering across UV seams in "
                "world space, invalid texels left out (the default)"),
               ("LOOP", "GPU Loop", "One shader loops over the kernel (the paper's first form)"),
               ("BLEND", "GPU Blend", "The map blended onto itself at each kernel offset"),
               ("NUMPY", "CPU (numpy)", "The numpy reference; no OpenGL needed")),
        default=_DEFAULT.gather_method)
    denoiser: EnumProperty(
        name="Denoiser",
        description=("Learned denoiser on the photon map (Open Image Denoise's lightmap "
                     "filter, chart by chart, the level kept), with the GPU Surface gather"),
        items=(("AUTO", "Auto",
                "Open Image Denoise where its library loads, with the GPU Surface gather "
                "and Automatic Radius; else none"),
               ("OIDN", "Open Image Denoise",
                "OIDN's RTLightmap filter on a lightly gathered photon map; an error where "
                "it cannot load"),
               ("NONE", "None", "The gather's kernel only, no learned filter")),
        default=_DEFAULT.denoiser)
    direct_samples: IntProperty(
        name="Direct Samples",
        description="Shadow rays per texel and light for the direct term (Full lighting)",
        default=_DEFAULT.direct_samples, min=1, max=4096)
    processes: IntProperty(
        name="Processes",
        description=("Worker processes that trace photons (0 = one per CPU core; forked "
                     "workers on Linux, the Blender process elsewhere)"),
        default=_DEFAULT.processes, min=0, max=1024)
    keep_debug_maps: BoolProperty(
        name="Keep Texel Maps",
        description="Keep the area, normal, position and surface-id maps as images to inspect",
        default=_DEFAULT.keep_debug_maps)
    output_dir: StringProperty(
        name="Output Folder", description="Where the lightmap EXR files are written",
        default=_DEFAULT.output_dir, subtype="DIR_PATH")


class PhotonGatherObject(bpy.types.PropertyGroup):
    lightmap: PointerProperty(
        name="Lightmap", type=bpy.types.Image,
        description="Baked lighting (E/pi, linear) sampled through the lightmap UV layer")


def to_settings(props, **overrides):
    """The frozen engine settings from the Scene's PropertyGroup (validated)."""
    values = {name: getattr(props, name) for name in BakeSettings.field_names()
              if hasattr(props, name)}
    if "kernel_radius" in overrides and "auto_kernel" not in overrides:
        values["auto_kernel"] = False  # a radius asked for is a fixed kernel (_fixed_kernel)
    values.update(overrides)
    return BakeSettings(**values).validated()


classes = (PhotonGatherSettings, PhotonGatherObject)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.photon_gather = PointerProperty(type=PhotonGatherSettings)
    bpy.types.Object.photon_gather = PointerProperty(type=PhotonGatherObject)


def unregister():
    del bpy.types.Object.photon_gather
    del bpy.types.Scene.photon_gather
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
