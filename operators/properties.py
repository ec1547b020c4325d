"""The settings the user edits (``Scene.photon_gather``) and the per-object result
(``Object.photon_gather.lightmap``), and their translation into the engine's frozen
``BakeSettings``."""
import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty,
                       PointerProperty, StringProperty)

from ..engine import settings as S
from ..engine.settings import BakeSettings

_DEFAULT = BakeSettings()


def _items(allowed, labels):
    """EnumProperty items for the values ``engine.settings`` allows, in its order;
    ``labels`` maps each value to its (name, tooltip). A value added there without a
    label here (or a label for a value it does not allow) fails at import."""
    if set(labels) != set(allowed):
        raise ValueError(f"enum labels {sorted(labels)} do not match the settings' {allowed}")
    return tuple((value, *labels[value]) for value in allowed)


def _fixed_kernel(settings, _context):
    """A script or the panel that sets Kernel Radius asks for that radius: the fixed
    kernel (docs/interface.md's `kernel_radius`), so automatic radius goes off."""
    if settings.auto_kernel:
        settings.auto_kernel = False


def _setting(kind, key, name, description, bounds=None, **options):
    """The property for BakeSettings' field ``key``: its default, and its range
    ``bounds`` (a ``engine.settings`` *_RANGE pair), from the one source."""
    if bounds is not None:
        options.update(min=bounds[0], max=bounds[1])
    return kind(name=name, description=description, default=getattr(_DEFAULT, key),
                **options)


def _enum(key, name, description, allowed, labels):
    """The enum property for BakeSettings' field ``key`` over the values ``allowed``."""
    return _setting(EnumProperty, key, name, description, items=_items(allowed, labels))



# The lighting and specular choices' labels and tooltips (the values are
# settings.LIGHTING_MODES and settings.SPECULAR_MODES).
_LIGHTING_CHOICES = {
    "INDIRECT": ("Indirect", "Indirect light only; the renderer adds direct light"),
    "FULL": ("Full", "Direct and indirect light"),
}
_SPECULAR_CHOICES = {
    "DIFFUSE": ("Diffuse", "Every surface baked as diffuse: the lightmap holds E/pi, the "
                "material multiplies it by its base colour (any camera)"),
    "VIEW": ("View (Camera)", "The paper's view-dependent gather for the scene camera: the "
             "lightmap holds the light reflected toward the camera, each material's BRDF "
             "applied (glossy floors, metals; stills from that camera)"),
}
_DIRECTIONAL_CHOICES = {
    "NONE": ("None", "The lightmap only"),
    "DOMINANT": ("Dominant Direction (Unity)",
                 "Also Unity's directional lightmap: the dominant incoming direction per "
                 "texel, RGB = direction x 0.5 + 0.5, A = rebalancing coefficient (image "
                 "<lightmap>_dir)"),
    "SH_L1": ("L1 SH (Godot)",
              "Also Godot 4 LightmapGI's L1 spherical harmonics: L0 and three L1 planes "
              "(images <lightmap>_L0, _L1n1, _L1_0, _L1p1)"),
}


class PhotonGatherSettings(bpy.types.PropertyGroup):
    photons: _setting(IntProperty, "photons", "Photons",
                      "Photons emitted from all lights together",
                      min=S.PHOTONS_RANGE[0], soft_min=1000, soft_max=50_000_000)
    bake_until: _enum("bake_until", "Bake Until", "When the bake stops tracing photons",
                      S.BAKE_UNTIL, {
                          "PHOTONS": ("Photon Count", "Emit exactly 'Photons' photons"),
                          "NOISE": ("Target Noise",
                                    "Trace in rounds until the estimated noise is at most "
                                    "'Target Noise' ('Photons' is the most it emits)"),
                          "TIME": ("Time Budget",
                                   "Trace in rounds for about 'Time Budget' seconds of bake "
                                   "in all ('Photons' is the most it emits)")})
    time_budget: _setting(FloatProperty, "time_budget", "Time Budget",
                          "Seconds the whole bake may take (Bake Until: Time Budget)",
                          S.TIME_BUDGET_RANGE, soft_max=600.0, unit="TIME_ABSOLUTE")
    resolution: _setting(IntProperty, "resolution", "Resolution",
                         "Side of each lightmap image, in texels", S.RESOLUTION_RANGE)
    atlas: _enum("atlas", "Atlas", "How baked objects share lightmap images", S.ATLAS_MODES, {
        "SCENE": ("Scene", "One atlas image for all baked objects"),
        "OBJECT": ("Per Object", "One image per baked object")})
    uv_source: _enum("uv_source", "UV Source", "Where the lightmap UV layer comes from",
                     S.UV_SOURCES, {
                         "GENERATE": ("Generate", "Build the lightmap UV layer with xatlas"),
                         "EXISTING": ("Existing",
                                      "Use the layer named in 'UV Map' exactly as it is")})
    uv_map: _setting(StringProperty, "uv_map", "UV Map", "Name of the lightmap UV layer")
    kernel_radius: _setting(
        IntProperty, "kernel_radius", "Kernel Radius",
        "Fixed kernel: gather over (2N+1) x (2N+1) texels; larger is smoother and blurrier. "
        "Setting it turns Automatic Radius off", S.KERNEL_RADIUS_RANGE, update=_fixed_kernel)
    auto_kernel: _setting(
        BoolProperty, "auto_kernel", "Automatic Radius",
        "Every texel picks its own kernel radius: the smallest whose gather has the target "
        "noise (dark texels gather wider, bright ones sharper). Off: the fixed Kernel Radius")
    max_kernel_radius: _setting(IntProperty, "max_kernel_radius", "Max Radius",
                                "The widest kernel the automatic radius may pick, texels",
                                S.MAX_KERNEL_RADIUS_RANGE)
    target_noise: _setting(
        FloatProperty, "target_noise", "Target Noise",
        "Relative noise of the lightmap to aim at (0.05 = 5 %): where the bake stops with "
        "Bake Until: Target Noise, and what the automatic radius aims at",
        S.TARGET_NOISE_RANGE, subtype="FACTOR")
    normal_threshold: _setting(FloatProperty, "normal_threshold", "Normal Threshold",
                               "Cosine; neighbours whose normal differs more are not gathered",
                               S.NORMAL_THRESHOLD_RANGE)
    max_bounces: _setting(
        IntProperty, "max_bounces", "Max Bounces",
        "Guard against endless photon paths (diffuse reflections): paths end by Russian "
        "roulette, this cap only stops those in rooms with albedo near 1. The bake warns "
        "when it cuts more than 0.5 % of the light", S.MAX_BOUNCES_RANGE)
    seed: _setting(IntProperty, "seed", "Seed",
                   "Same seed, same scene, same settings: same lightmap", S.SEED_RANGE)
    lighting: _enum("lighting", "Lighting", "Which light the lightmap holds", S.LIGHTING_MODES,
                    _LIGHTING_CHOICES)
    specular: _enum("specular", "Specular", "How materials reflect the baked light",
                    S.SPECULAR_MODES, _SPECULAR_CHOICES)
    directional: _enum("directional", "Directional",
                       "Directional lightmaps for game engines, from the same photons, "
                       "written beside the lightmap", S.DIRECTIONAL_MODES, _DIRECTIONAL_CHOICES)
    kernel_shape: _enum("kernel_shape", "Kernel", "Filter kernel of the gather", S.KERNEL_SHAPES, {
        "EPANECHNIKOV": ("Epanechnikov", "1 - r^2/R^2: low bias, low noise"),
        "GAUSSIAN": ("Gaussian", "Smooth, a little more blur"),
        "BOX": ("Box", "Uniform weights, as the simplest gather")})
    gather_method: _enum("gather_method", "Gather", "Which implementation of the gather runs",
                         S.GATHER_METHODS, {
        "SURFACE": ("GPU Surface",
                    "The paper's loop with a radius per texel, gathering across UV seams in "
                    "world space, invalid texels left out (the default)"),
        "LOOP": ("GPU Loop", "One shader loops over the kernel (the paper's first form)"),
        "BLEND": ("GPU Blend", "The map blended onto itself at each kernel offset"),
        "NUMPY": ("CPU (numpy)", "The numpy reference; no OpenGL needed")})
    denoiser: _enum("denoiser", "Denoiser",
                    "Learned denoiser on the photon map (Open Image Denoise's lightmap filter, "
                    "chart by chart, the level kept), with the GPU Surface gather",
                    S.DENOISERS, {
        "AUTO": ("Auto", "Open Image Denoise where its library loads, with the GPU Surface "
                 "gather and Automatic Radius; else none"),
        "OIDN": ("Open Image Denoise", "OIDN's RTLightmap filter on the ungathered photon "
                 "map; an error where it cannot load"),
        "NONE": ("None", "The gather's kernel only, no learned filter")})
    direct_samples: _setting(
        IntProperty, "direct_samples", "Direct Samples",
        "Shadow rays per texel and light for the direct term (Full lighting)",
        S.DIRECT_SAMPLES_RANGE)
    processes: _setting(
        IntProperty, "processes", "Processes",
        "Worker processes that trace photons (0 = one per CPU core; forked workers on "
        "Linux, the Blender process elsewhere)", S.PROCESSES_RANGE)
    tracer: _enum("tracer", "Tracer", "How photon, shadow and invalid-texel rays are cast",
                  S.TRACERS, {
        "AUTO": ("Auto", "Embree where its bundled library loads, else Blender's BVHTree"),
        "EMBREE": ("Embree", "Intel Embree, rays cast in batches (several times faster); an "
                   "error where it does not load"),
        "BVHTREE": ("BVHTree", "Blender's mathutils BVHTree, one Python call per ray: always "
                    "available, the reference")})
    keep_debug_maps: _setting(
        BoolProperty, "keep_debug_maps", "Keep Texel Maps",
        "Keep the area, normal, position and surface-id maps as images to inspect")
    world_light: _setting(
        BoolProperty, "world_light", "World Light",
        "Trace the World's light (Background colour, environment HDRI, Sky Texture) as "
        "photons, entering through the Cycles light portals where the scene has them")
    output_dir: _setting(StringProperty, "output_dir", "Output Folder",
                         "Where the lightmap EXR files are written", subtype="DIR_PATH")


def _image(name, description):
    return PointerProperty(name=name, type=bpy.types.Image, description=description)


_SH_PLANE = "Godot's L1 plane along its {} axis (Blender's {}), packed as L1 / (8 L0) + 0.5"


class PhotonGatherObject(bpy.types.PropertyGroup):
    lightmap: _image("Lightmap",
                     "Baked lighting (E/pi, linear) sampled through the lightmap UV layer")
    lightmap_dir: _image("Dominant Direction",
                         "Unity's directional lightmap of the last bake with Directional: "
                         "Dominant (RGB = direction x 0.5 + 0.5, Blender's axes; A = "
                         "rebalancing coefficient)")
    lightmap_sh_l0: _image("SH L0", "Godot's L0 plane of the last bake with Directional: L1 SH")
    lightmap_sh_l1n1: _image("SH L1n1", _SH_PLANE.format("y", "Z"))
    lightmap_sh_l1_0: _image("SH L1_0", _SH_PLANE.format("z", "-Y"))
    lightmap_sh_l1p1: _image("SH L1p1", _SH_PLANE.format("x", "X"))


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
