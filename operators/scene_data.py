"""Reads what the bake needs out of Blender into numpy arrays: evaluated world-space
triangles of every visible mesh, their corner normals and UV layers, the materials'
albedo and emission, and the lights. Bulk data crosses with ``foreach_get``."""
import os
from dataclasses import dataclass

import bpy
import numpy as np

from ..engine.bake_run import MaterialInfo, MeshData  # noqa: F401 (MaterialInfo: re-exported)
from ..engine.errors import BakeError

DEFAULT_ALBEDO = (0.8, 0.8, 0.8)  # what Blender renders an object without material with


@dataclass
class MeshRecord(MeshData):
    """One evaluated mesh object (the engine's ``MeshData``) and what the adapter needs
    to write its results back: the object, and the evaluated mesh's loop and polygon
    counts (where they differ from the base mesh's, its modifiers change the topology
    and a generated UV layer is packed on the base mesh: pipeline.BakeJob._build_uvs)."""
    ob: object = None
    n_loops: int = 0
    n_polygons: int = 0


# Blender stores an infinite coordinate as FLT_MAX (3.4e38), which is finite: the bake
# then ran with a 1e38 m scene radius (offsets and areas overflowing float32) and gave a
# silently wrong lightmap. Anything beyond this bound is treated as infinite; 1e18 m
# keeps triangle areas (~1e36 m^2) inside float32 (stability suite, geometry).
MAX_COORDINATE = 1e18


def _finite_or_raise(name, array):
    if not np.all(np.isfinite(array)) or np.abs(array).max(initial=0.0) > MAX_COORDINATE:
        raise BakeError(f"Object '{name}' has NaN or infinite vertex coordinates (or beyond "
                        f"{MAX_COORDINATE:g} m); fix the mesh (or its modifiers) before baking")


def _socket_value(socket):
    value = socket.default_value
    try:
        return tuple(float(v) for v in value[:3])
    except TypeError:
        return (float(value),) * 3


def _srgb_to_linear(c):
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def image_problem(image):
    """Why ``image`` has no pixels to bake with ("the file ... is missing", ...), or None
    when it has them. Reading ``size`` makes Blender load the image, so ``has_data`` is
    only trusted after it. Packed and generated images have their pixels in the .blend
    (or made by Blender) and are never missing; a packed one whose data is corrupt is
    reported as unreadable."""
    w, h = image.size
    if w > 0 and h > 0 and image.has_data and image.channels > 0 and \
            len(image.pixels) == w * h * image.channels:
        return None
    if image.packed_file is not None:
        return "its packed data could not be read"
    if image.source == "GENERATED":
        return "Blender could not generate its pixels"
    stored = image.filepath or image.filepath_raw
    if not stored:
        return "it has no file path"
    resolved = bpy.path.abspath(stored, library=image.library)
    where = f"'{stored}'" + (f" = '{os.path.normpath(resolved)}'"
                             if os.path.normpath(resolved) != stored else "")
    if not os.path.exists(resolved):
        return f"its file {where} is missing"
    if os.path.isdir(resolved):
        return f"its file {where} is a folder"
    if image.source in ("SEQUENCE", "MOVIE", "TILED"):
        return f"its file {where} ({image.source.lower()}) could not be read"
    return (f"its file {where} could not be read (not an image Blender can open, or no "
            "read permission)")


def _linear_rgb(image, dtype):
    """(h, w, 3) linear RGB of ``image`` (a byte sRGB image linearised) as ``dtype``, or
    None when it has no pixels (``image_problem`` says why)."""
    if image_problem(image) is not None:
        return None
    w, h = image.size
    buf = np.empty(w * h * image.channels, dtype=np.float32)
    image.pixels.foreach_get(buf)
    rgb = buf.reshape(h, w, image.channels)[..., :3].astype(dtype)
    if not image.is_float and image.colorspace_settings.name in ("sRGB", "sRGB OETF"):
        rgb = _srgb_to_linear(rgb).astype(dtype)
    return rgb


def _image_array(image):
    """(h, w, 3) float32 linear albedo texels of ``image``, or None when it has none
    (``image_problem`` says why)."""
    rgb = _linear_rgb(image, np.float32)
    if rgb is None:
        return None
    # A float image can hold inf / NaN / negative texels; one of them would make every
    # photon that lands there carry NaN or growing flux (stability suite, materials).
    return np.clip(np.nan_to_num(rgb, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0).astype(np.float32)


def _physical_albedo(info, warnings):
    """Clamp the albedo into [0, 1]: above 1 a diffuse bounce creates energy, and with
    roulette probability 1 the flux grows as albedo^bounces (a base colour of 3 gave a
    level 1e5 times too high); below 0 (or NaN) it is not a reflectance at all."""
    albedo = np.nan_to_num(np.asarray(info.albedo, dtype=np.float64), nan=0.0)
    clamped = np.clip(albedo, 0.0, 1.0)
    if np.any(clamped != albedo):
        warnings.add(f"Material '{info.name}': base colour "
                     f"{tuple(round(float(v), 3) for v in albedo)} is outside [0, 1] (above 1 "
                     "a surface reflects more light than it receives); it is baked clamped "
                     "to [0, 1]")
    info.albedo = tuple(float(v) for v in clamped)
    return info


def analyse_material(material, warnings, pending=None):
    """Albedo (constant, image texture or node graph) and emission of a material, as
    the photon tracer models it: a diffuse surface. ``pending``: a list that collects
    the colours Cycles is to evaluate (_albedo_graph)."""
    if material is None:
        return MaterialInfo("(none)", DEFAULT_ALBEDO)
    from .material import original_surface_shader
    shader = original_surface_shader(material)  # behind the add-on's own nodes, if baked
    info = MaterialInfo(material.name, tuple(material.diffuse_color[:3]))
    volume = _has_volume(material)
    if shader is None:
        # Cycles (measured): a surface without a shader is opaque black; with only a
        # Volume it lets light through its boundary (a fog box of density 0 shadows
        # nothing), attenuated by the volume, which the tracer does not follow.
        info.albedo = (0.0, 0.0, 0.0)
        if volume:
            info.opacity = 0.0
            warnings.add(f"Material '{material.name}' has only a Volume: light passes "
                         "through its objects unattenuated in the bake (Cycles attenuates "
                         "it by the volume's density)")
        return info
    if volume:
        warnings.add(f"Material '{material.name}': its Volume is not traced (the bake "
                     "sees its surface only)")
    return _analyse_shader(material, shader, info, warnings, pending)


def _has_volume(material):
    """True where the active Material Output's Volume has a shader linked."""
    from . import albedo_nodes
    from .material import _find_output
    tree = material.node_tree
    output = _find_output(tree) if tree is not None else None
    socket = output.inputs.get("Volume") if output is not None else None
    return socket is not None and albedo_nodes._source(socket) is not None


def _analyse_shader(material, shader, info, warnings, pending):
    """analyse_material's reading of the surface shader node ``shader`` into ``info``."""
    color_socket = None
    if shader.type == "BSDF_PRINCIPLED":
        color_socket = shader.inputs["Base Color"]
        _emission(material, shader.inputs["Emission Color"],
                  shader.inputs["Emission Strength"], info, warnings, pending)
        _principled_transport(material, shader, info, warnings, pending)
    elif shader.type == "BSDF_DIFFUSE":
        color_socket = shader.inputs["Color"]
    elif shader.type == "EMISSION":
        info.albedo = (0.0, 0.0, 0.0)
        _emission(material, shader.inputs["Color"], shader.inputs["Strength"], info, warnings,
                  pending)
        return info
    elif shader.type in ("MIX_SHADER", "ADD_SHADER"):
        opaque = _transparent_mix(material, shader, info, warnings, pending)
        if opaque is not None:  # an alpha cutout: the photons meet the other shader
            return _analyse_shader(material, opaque, info, warnings, pending)
        _mixed_surface(material, shader, info, warnings, pending)
        return info
    else:
        color_socket = shader.inputs.get("Color")
        warnings.add(f"Material '{material.name}': shader '{shader.name}' is baked as a "
                     "diffuse surface of its colour")
    if color_socket is None:
        return info
    info.albedo = _socket_value(color_socket)
    if color_socket.is_linked:
        source = color_socket.links[0].from_node
        if source.type == "TEX_IMAGE":
            # Without pixels (no image, or a missing or unreadable file) the bounces use
            # the socket's own colour: what the material shows with the texture
            # unplugged, the artist's flat colour (0.8 grey unless they set it). Cycles
            # renders a missing image magenta; a magenta bounce would tint the whole
            # lightmap, which nobody wants baked in (README, "Choices made").
            fallback = (f"its bounces are baked with the {color_socket.name} socket's own "
                        f"colour {tuple(round(v, 3) for v in info.albedo)} instead")
            image = source.image
            if image is None:
                warnings.add(f"Material '{material.name}': its {color_socket.name} comes "
                             f"from image texture node '{source.name}', which has no image; "
                             f"{fallback}")
                return info
            problem = image_problem(image)
            if problem is not None:
                warnings.add(f"Material '{material.name}': image '{image.name}' of node "
                             f"'{source.name}' has no pixels: {problem}. Cycles renders it "
                             f"magenta; {fallback}. Find or repack the image (File > "
                             "External Data > Find Missing Files) and bake again")
                return info
            vector = source.inputs["Vector"]
            placed = vector.links[0].from_node if vector.is_linked else None
            if (placed is not None and placed.type != "UVMAP") or source.projection != "FLAT":
                # Placed by a Mapping node, object coordinates, box projection...: what
                # the tracer samples through a UV layer would be elsewhere; Cycles
                # evaluates it (the graph refuses it, albedo_bake takes it).
                _albedo_graph(material, color_socket, info, warnings, pending)
                return info
            info.texture = _image_array(image)
            info.albedo = (1.0, 1.0, 1.0)
            if placed is not None:
                info.texture_uv_map = placed.uv_map
        else:
            _albedo_graph(material, color_socket, info, warnings, pending)
    return info


def _mixed_surface(material, shader, info, warnings, pending):
    """A Mix or Add Shader surface: its diffuse colour is the mix (or sum) of its
    shaders' colours (albedo_nodes.surface_recipe), compiled as any colour graph; a
    glossy, glass or other shader inside is taken as diffuse of its colour and named."""
    from . import albedo_nodes
    approximated = []
    recipe = albedo_nodes.surface_recipe(shader, approximated)
    if approximated:
        warnings.add(f"Material '{material.name}': shader(s) "
                     f"{', '.join(repr(n) for n in approximated)} inside '{shader.name}' are "
                     "baked as diffuse surfaces of their colour")
    _albedo_graph(material, recipe, info, warnings, pending)
    info.emission = tuple(float(v) for v in _mixed_emission(material, shader, warnings,
                                                            pending))


def _transparent_mix(material, shader, info, warnings, pending=None):
    """A Mix Shader of a Transparent BSDF and another shader (the alpha cutout of older
    files and of many exporters, albedo_nodes.transparent_mix): its factor becomes the
    opacity (engine/cutout.py) and the other shader is the surface the photons meet,
    which it returns; None for any other surface."""
    from . import albedo_nodes
    found = albedo_nodes.transparent_mix(shader)
    if found is None:
        return None
    other, first = found
    # Mix = (1 - fac) A + fac B: with Transparent as A the factor is the opacity.
    _opacity(material, shader.inputs["Fac"], info, warnings, invert=not first,
             pending=pending)
    return other


def _mixed_emission(material, shader, warnings, pending=None):
    """(3,) the radiance a Mix or Add Shader surface emits, as Cycles weights the
    closures: an Emission shader's Color x Strength, a Principled BSDF's emission, mixed
    by the factor or added. Linked colours, strengths and factors: with a ``pending``
    list, Cycles' EMIT bake of the material (operators/albedo_bake.py); else their
    socket's own value, and a warning (only where something emits)."""
    from . import albedo_nodes
    linked = []

    def value(socket):
        if albedo_nodes._source(socket) is not None:
            linked.append(socket.node.name)
        return np.array(_socket_value(socket), np.float64)

    def walk(node):
        kind = node.type
        if kind == "EMISSION":
            return value(node.inputs["Color"]) * value(node.inputs["Strength"])[0]
        if kind == "BSDF_PRINCIPLED":
            return value(node.inputs["Emission Color"]) * \
                value(node.inputs["Emission Strength"])[0]
        if kind not in ("MIX_SHADER", "ADD_SHADER"):
            return np.zeros(3)
        parts = []
        for socket in [s for s in node.inputs if s.type == "SHADER"][:2]:
            source = albedo_nodes._source(socket)
            parts.append(walk(source.node) if source is not None else np.zeros(3))
        if kind == "ADD_SHADER":
            return parts[0] + parts[1]
        fac = float(np.clip(value(node.inputs["Fac"])[0], 0.0, 1.0))
        return (1.0 - fac) * parts[0] + fac * parts[1]

    radiance = np.maximum(walk(shader), 0.0)
    if radiance.max() > 0 and linked:
        warning = (f"Material '{material.name}': the light of its mixed shaders uses the "
                   f"own values of sockets fed by nodes ({', '.join(sorted(set(linked)))}); "
                   f"it is baked as {tuple(round(float(v), 3) for v in radiance)}")
        if pending is not None:
            from . import albedo_bake
            pending.append(albedo_bake.pending(material, warning, kind="emission"))
        else:
            warnings.add(warning)
    return radiance


def _albedo_graph(material, socket, info, warnings, pending=None):
    """A base colour from nodes other than one image texture: compiled into the
    engine's albedo_graph (per-triangle albedo of the bounces, MaterialInfo.albedo_graph);
    a graph that reads no mesh data is a constant. A node the graph cannot follow: with
    a ``pending`` list, the material joins it for Cycles to evaluate
    (operators/albedo_bake.py, which gives the warning if it cannot); otherwise, and
    for a missing image, the socket's own colour and a warning naming the node."""
    from . import albedo_bake, albedo_nodes
    from ..engine import albedo_graph
    recipe = socket if isinstance(socket, tuple) else ("socket", socket)
    try:
        graph = albedo_nodes.compile_recipe(recipe, _image_array)
    except albedo_nodes.Unsupported as why:
        what = (f"its {socket.name}" if recipe[0] == "socket" else
                "the colour of its mixed shaders")
        own = ("the socket's own colour" if recipe[0] == "socket" else "the viewport colour")
        warning = (f"Material '{material.name}': {what} comes from nodes the bake cannot "
                   f"follow ({why}); its bounces are baked with {own} "
                   f"{tuple(round(v, 3) for v in info.albedo)}, though the lightmap shows "
                   "the material's colour")
        if pending is not None and why.bakeable:
            pending.append(albedo_bake.pending(material, warning))
        else:
            warnings.add(warning)
        return
    constant = albedo_graph.constant_value(graph)
    if constant is not None:
        info.albedo = tuple(float(v) for v in constant)
    else:
        info.albedo_graph = graph


def _emission(material, socket, strength_socket, info, warnings, pending=None):
    """A material's emission: Color x Strength. An image texture on the colour (and a
    constant strength): MaterialInfo.emission_texture, the engine taking its mean over
    each emitting triangle. Other nodes on either (a colour attribute, a Mix, a Value or
    Math on the strength...): the albedo graph of their product
    (MaterialInfo.emission_graph, its mean per triangle). Nodes the graph cannot
    follow: with a ``pending`` list, Cycles' EMIT bake of the material
    (operators/albedo_bake.py, its mean per triangle); else the sockets' own values, and
    a warning. A strength of 0 from no node emits nothing, and nothing is read."""
    from . import albedo_nodes
    from ..engine import albedo_graph
    strength = float(strength_socket.default_value)
    strength_fed = albedo_nodes._source(strength_socket) is not None
    info.emission = tuple(float(v) for v in np.array(_socket_value(socket)) * strength)
    if not strength_fed and not strength > 0:
        return
    colour = albedo_nodes._source(socket)
    if colour is None and not strength_fed:
        return
    if colour is not None and colour.node.type == "TEX_IMAGE" and not strength_fed:
        image = colour.node.image
        if image is not None and image_problem(image) is None:
            rgb = _linear_rgb(image, np.float32)
            info.emission_texture = np.clip(
                np.nan_to_num(rgb, nan=0.0, posinf=0.0, neginf=0.0), 0.0, None).astype(np.float32)
            info.emission = (strength,) * 3
            vector = albedo_nodes._source(colour.node.inputs["Vector"])
            if vector is not None and vector.node.type == "UVMAP":
                info.emission_uv_map = vector.node.uv_map
            return
    try:
        graph = ("mix", {"blend": "MULTIPLY", "clamp_factor": True, "clamp_result": False},
                 ("const", (1.0, 1.0, 1.0)), albedo_nodes.compile_socket(socket, _image_array),
                 albedo_nodes.compile_socket(strength_socket, _image_array))
    except albedo_nodes.Unsupported as why:
        warning = (f"Material '{material.name}': its emission comes from nodes the bake "
                   f"cannot follow ({why}); its light is baked from the sockets' own "
                   f"colour times strength, {tuple(round(v, 3) for v in info.emission)}")
        if pending is not None and why.bakeable:
            from . import albedo_bake
            pending.append(albedo_bake.pending(material, warning, kind="emission"))
        else:
            warnings.add(warning)
        return
    constant = albedo_graph.constant_value(graph)
    if constant is not None:
        info.emission = tuple(float(v) for v in np.maximum(constant, 0.0))
        return
    info.emission_graph = graph
    info.emission = (1.0, 1.0, 1.0)  # emits: the graph gives each triangle its radiance


def _principled_transport(material, shader, info, warnings, pending=None):
    """What of a Principled BSDF besides its base colour the photons follow: glass
    (Transmission) lets photons pass straight through (MaterialInfo.transmission), and
    so does its Alpha, untinted (MaterialInfo.opacity: engine/cutout.py); a metal is
    named, since photons reflect off it diffusely."""
    def value(name):
        v = _scalar(shader, name, None, warnings, material)
        return None if v is None else float(np.clip(v, 0.0, 1.0))

    metallic = value("Metallic") or 0.0
    transmission = value("Transmission Weight") or 0.0
    info.transmission = (1.0 - metallic) * transmission
    alpha = shader.inputs.get("Alpha")
    if alpha is not None:
        _opacity(material, alpha, info, warnings, pending=pending)
    if metallic >= 0.5:
        warnings.add(f"Material '{material.name}' is metallic ({metallic:.2g}): photons "
                     "reflect off it diffusely with its base colour (Cycles: a glossy "
                     "lobe), and its own lightmap holds the light it receives (Cycles' "
                     "DIFFUSE bake of a metal is black)")
    if info.transmission > 0:
        warnings.add(f"Material '{material.name}' transmits ({info.transmission:.2g}): "
                     "photons pass straight through it, tinted by its base colour, as "
                     "through a thin pane (no refraction, no Fresnel reflection)")


def _opacity(material, socket, info, warnings, invert=False, pending=None):
    """MaterialInfo.opacity (and opacity_texture) from an Alpha-like input ``socket``
    (``invert``: the socket is the transparent share, as a Mix Shader's factor towards
    a Transparent BSDF): a constant, or an image texture's Alpha output (through its UV
    Map node or the render layer). Any other source: with a ``pending`` list, Cycles'
    evaluation of it (operators/albedo_bake.py, traced as an alpha texture); else the
    socket's own value, and a warning."""
    from . import albedo_nodes
    source = albedo_nodes._source(socket)
    value = float(np.clip(socket.default_value, 0.0, 1.0))
    value = 1.0 - value if invert else value
    if source is None:
        info.opacity *= value  # times a Transparent mix's around it, if any
        return
    node = source.node
    alpha = None
    if node.type == "TEX_IMAGE" and source.identifier == "Alpha" and node.image is not None:
        vector = albedo_nodes._source(node.inputs["Vector"])
        if vector is None or vector.node.type == "UVMAP":
            alpha = _image_alpha(node.image)
            uv_map = vector.node.uv_map if vector is not None else ""
    if alpha is None:
        warning = (f"Material '{material.name}': its transparency comes from "
                   f"'{node.name}', which the bake cannot follow (it follows an image "
                   f"texture's Alpha through its UV map); it is baked with opacity "
                   f"{info.opacity * value:.3g}")
        missing = node.type == "TEX_IMAGE" and (node.image is None
                                                or image_problem(node.image) is not None)
        if pending is not None and not missing:
            from . import albedo_bake
            pending.append(albedo_bake.pending(material, warning, kind="opacity",
                                               socket=socket, invert=invert))
            return  # the opacity is the baked texture's (info.opacity stays a factor)
        info.opacity *= value
        warnings.add(warning)
        return
    alpha = (1.0 - alpha) if invert else alpha
    if info.opacity_texture is None:
        info.opacity_texture, info.opacity_uv_map = alpha, uv_map
    elif info.opacity_texture.shape == alpha.shape and info.opacity_uv_map == uv_map:
        info.opacity_texture = info.opacity_texture * alpha
    else:
        warnings.add(f"Material '{material.name}': two alpha textures of different sizes "
                     "or UV maps; the bake follows the first")


def _image_alpha(image):
    """(h, w) float32 alpha of ``image`` in [0, 1] (1 where it has no alpha, or its
    Alpha Mode is None), or None without pixels."""
    if image_problem(image) is not None:
        return None
    w, h = image.size
    if image.channels < 4 or getattr(image, "alpha_mode", "STRAIGHT") == "NONE":
        return np.ones((h, w), np.float32)
    buf = np.empty(w * h * image.channels, dtype=np.float32)
    image.pixels.foreach_get(buf)
    alpha = buf.reshape(h, w, image.channels)[..., 3]
    return np.clip(np.nan_to_num(alpha, nan=1.0), 0.0, 1.0).astype(np.float32)


def _scalar(shader, name, default, warnings, material):
    socket = shader.inputs.get(name)
    if socket is None:
        return default
    if socket.is_linked:
        warnings.add(f"Material '{material.name}': its {name} is linked to a node; the "
                     f"bake uses the socket's own value {socket.default_value:.3g}")
    return float(socket.default_value)


def read_brdf(material, info, warnings):
    """The material's BRDF for specular 'VIEW' (gpu_passes.view_gather.Brdf): the
    Principled BSDF's base colour, metallic, roughness, IOR, specular IOR level and tint;
    the Glossy BSDF's colour and roughness; anything else diffuse of ``info.albedo``. The
    colour is the albedo the tracer uses (an image texture's mean colour)."""
    from ..gpu_passes.view_gather import Brdf
    from .material import original_surface_shader

    color = tuple(float(v) for v in info.albedo)
    if info.texture is not None:
        color = tuple(float(v) for v in np.asarray(info.texture, np.float64).reshape(-1, 3).mean(axis=0))
    shader = original_surface_shader(material) if material is not None else None
    if shader is None:
        return Brdf("DIFFUSE", color)
    if shader.type == "BSDF_PRINCIPLED":
        tint = shader.inputs.get("Specular Tint")
        tint = tuple(float(v) for v in tint.default_value[:3]) if tint is not None and \
            hasattr(tint.default_value, "__len__") else (1.0, 1.0, 1.0)
        return Brdf("PRINCIPLED", color,
                    metallic=_scalar(shader, "Metallic", 0.0, warnings, material),
                    roughness=_scalar(shader, "Roughness", 0.5, warnings, material),
                    ior=_scalar(shader, "IOR", 1.5, warnings, material),
                    specular_level=_scalar(shader, "Specular IOR Level", 0.5, warnings, material),
                    specular_tint=tint)
    if shader.type in ("BSDF_GLOSSY", "BSDF_ANISOTROPIC"):
        return Brdf("GLOSSY", color,
                    roughness=_scalar(shader, "Roughness", 0.5, warnings, material))
    return Brdf("DIFFUSE", color)


def _coat(info, brdf):
    """A Principled BSDF's dielectric specular layer (Specular IOR Level > 0, Blender's
    default 0.5) reflects light the base colour alone does not: Cycles reflects E(mu)
    of the light arriving at incidence mu off the layer and attenuates the base by the
    layer's albedo on the outgoing side, base (1 - E_avg) of any light. The photons of
    a DIFFUSE bake bounce diffusely with that albedo per hit (MaterialInfo.coat, a
    ggx.coat_table row; photon_tracing applies it).
    Metals and glass keep their base colour (they are named in the warnings)."""
    from ..engine import ggx

    if brdf.kind != "PRINCIPLED" or brdf.metallic > 0 or info.transmission > 0:
        return
    info.coat = ggx.principled_coat(brdf.roughness, brdf.ior, brdf.specular_level,
                                    brdf.specular_tint)


class MaterialTable:
    """Materials of the scene, each analysed once."""

    view = False  # specular 'VIEW': also read each material's BRDF (read_brdf)

    def __init__(self, warnings):
        self.warnings = warnings
        self.infos = []
        self._index = {}
        # index -> albedo_bake._Pending: colours for Cycles to evaluate
        # (albedo_bake.bake_pending, which the bake calls once the meshes are read).
        self.pending = {}
        self.pending_emission = {}  # the same for emissions no graph follows
        self.pending_opacity = {}   # ... and for alpha no image texture gives

    def index_of(self, material):
        """The index of a material already read, or None."""
        return self._index.get(material.name if material is not None else None)

    def index(self, material):
        key = material.name if material is not None else None
        if key not in self._index:
            self._index[key] = len(self.infos)
            pend = []
            info = _physical_albedo(analyse_material(material, self.warnings, pend),
                                    self.warnings)
            for p in pend:
                table = {"albedo": self.pending, "emission": self.pending_emission,
                         "opacity": self.pending_opacity}[p.kind]
                table[self._index[key]] = p
            brdf = read_brdf(material, info, self.warnings)
            if self.view:
                info.brdf = brdf
            else:
                _coat(info, brdf)
            self.infos.append(info)
        return self._index[key]


def read_mesh(ob, depsgraph, materials, uv_names=()):
    """Evaluate ``ob`` (modifiers applied) and read it into a MeshRecord, or None when it
    has no faces."""
    ob_eval = ob.evaluated_get(depsgraph)
    mesh = ob_eval.to_mesh()
    try:
        return _mesh_record(ob, ob.name, mesh, np.array(ob_eval.matrix_world, dtype=np.float64),
                            ob_eval.material_slots, materials, uv_names, ob.data.session_uid)
    finally:
        ob_eval.to_mesh_clear()


def _mesh_record(ob, name, mesh, matrix, material_slots, materials, uv_names, mesh_key):
    """``mesh`` (triangulated here) placed by ``matrix`` (4 x 4) as a MeshRecord, or None
    without faces. ``materials``: the MaterialTable the slots index (None: every
    triangle gets material 0)."""
    mesh.calc_loop_triangles()
    n_tri = len(mesh.loop_triangles)
    if n_tri == 0:
        return None
    n_vert = len(mesh.vertices)
    co = np.empty(n_vert * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3).astype(np.float64)
    positions = co @ matrix[:3, :3].T + matrix[:3, 3]
    _finite_or_raise(name, positions)
    tri_v = np.empty(n_tri * 3, dtype=np.int32)
    mesh.loop_triangles.foreach_get("vertices", tri_v)
    tri_l = np.empty(n_tri * 3, dtype=np.int32)
    mesh.loop_triangles.foreach_get("loops", tri_l)
    tri_m = np.empty(n_tri, dtype=np.int32)
    mesh.loop_triangles.foreach_get("material_index", tri_m)
    n_loops = len(mesh.loops)
    cn = np.empty(n_loops * 3, dtype=np.float32)
    mesh.corner_normals.foreach_get("vector", cn)
    normal_matrix = np.linalg.inv(matrix[:3, :3]).T
    cn = cn.reshape(-1, 3).astype(np.float64) @ normal_matrix.T
    length = np.linalg.norm(cn, axis=1, keepdims=True)
    cn = np.divide(cn, length, out=np.zeros_like(cn), where=length > 0)
    if materials is None:  # read_base_mesh: geometry only
        tri_m = np.zeros(n_tri, np.int64)
    else:
        slots = [materials.index(getattr(slot.material, "original", slot.material))
                 for slot in material_slots] or [materials.index(None)]
        slot_map = np.array(slots, dtype=np.int64)
        tri_m = slot_map[np.clip(tri_m, 0, len(slots) - 1)]
    uv_layers = {}
    # Every layer: the lightmap layer, and whichever layers the albedo textures use.
    wanted = set(uv_names) | {layer.name for layer in mesh.uv_layers}
    render_layer = next((l for l in mesh.uv_layers if l.active_render), None)
    if render_layer is not None:
        wanted.add("")  # the active render layer, for image textures without a UV node
    for uv_name in wanted:
        layer = mesh.uv_layers.get(uv_name) if uv_name else render_layer
        if layer is None:
            continue
        uv = np.empty(n_loops * 2, dtype=np.float32)
        layer.uv.foreach_get("vector", uv)
        uv_layers[uv_name] = uv.reshape(-1, 2)
    triangles = tri_v.reshape(-1, 3).astype(np.int64)
    loops = tri_l.reshape(-1, 3).astype(np.int64)
    if np.linalg.det(matrix[:3, :3]) < 0:
        # A mirrored object (a negative scale): its world corners turn the other way, so
        # the geometric normal would point to the back; Blender flips the winding of such
        # an object, and so does the bake (the corner normals already follow the mirror).
        triangles, loops = triangles[:, [0, 2, 1]], loops[:, [0, 2, 1]]
    return MeshRecord(ob=ob, name=name, positions=positions, triangles=triangles,
                      loops=loops, corner_normals=cn[loops], material=tri_m,
                      n_loops=n_loops, n_polygons=len(mesh.polygons),
                      uv_layers=uv_layers, mesh_key=mesh_key,
                      attributes=_graph_attributes(mesh, materials, tri_m, loops, triangles))


def _graph_attributes(mesh, materials, tri_m, loops, triangles):
    """The attributes the albedo graphs of the mesh's materials read, per triangle
    corner (albedo_nodes.attribute_corners); {} when none reads any."""
    if materials is None:
        return {}
    from . import albedo_nodes
    from ..engine import albedo_graph
    names = set()
    for m in np.unique(tri_m):
        info = materials.infos[int(m)]
        for graph in (info.albedo_graph, info.emission_graph):
            if graph is not None:
                names |= albedo_graph.attributes(graph)
    if not names:
        return {}
    return albedo_nodes.attribute_corners(mesh, sorted(names), loops, triangles)


def linked_problems(objects, uv_source):
    """Why baking ``objects`` would write to data linked from a library (which the file
    does not save: the lightmap would be gone when it is opened again): the object
    itself linked, its mesh linked where a generated UV layer is stored on it, a
    material linked whose nodes would show the lightmap. One message per object, []
    when none."""
    out = []
    for ob in objects:
        what = []
        if ob.library is not None:
            what.append(f"is linked from '{ob.library.filepath}'")
        elif ob.data is not None and ob.data.library is not None and uv_source == "GENERATE":
            what.append(f"has its mesh '{ob.data.name}' linked from "
                        f"'{ob.data.library.filepath}'")
        linked = sorted({s.material.name for s in ob.material_slots
                         if s.material is not None and s.material.library is not None})
        if linked and ob.library is None:
            what.append(f"uses linked material(s) {', '.join(repr(n) for n in linked)}")
        if what:
            out.append(f"'{ob.name}' {' and '.join(what)}")
    return out


# Object types whose evaluated geometry Cycles renders as triangles beside meshes.
GEOMETRY_TYPES = ("CURVE", "FONT", "SURFACE", "META")
# Instances beyond this many triangles in all are left out of the tracer (a warning
# says how many): a scattered forest would otherwise fill the memory.
INSTANCE_TRIANGLES = 20_000_000


def read_instances(depsgraph, materials, warnings, limit=INSTANCE_TRIANGLES):
    """What Cycles renders that is not a visible mesh object: instances (collection
    instances, particle and Geometry Nodes instances of objects) and visible curves,
    text, surfaces and metaballs. Each becomes a MeshRecord that casts shadows and
    bounces light; none is baked. In the depsgraph's order (deterministic)."""
    out = []
    total = left = 0
    counts = {}
    for inst in depsgraph.object_instances:
        # Every extra piece of geometry is an instance of a mesh: collection, particle and
        # Geometry Nodes instances, and a curve, text, surface or metaball object's own
        # evaluated mesh too (an instance of itself). A mesh object's own mesh is not an
        # instance: visible_meshes reads it.
        obj = inst.object
        if not inst.is_instance or obj.type != "MESH":
            continue
        original = obj.original
        parent = inst.parent.original if inst.parent is not None else None
        if parent is None or (parent == original and parent.type in GEOMETRY_TYPES):
            name = original.name
        else:
            name = f"{parent.name}/{original.name}"
        counts[name] = counts.get(name, 0) + 1
        if counts[name] > 1:
            name = f"{name}#{counts[name]}"
        if total >= limit:
            left += 1
            continue
        mesh = obj.to_mesh()
        try:
            record = _mesh_record(original, name, mesh,
                                  np.array(inst.matrix_world, dtype=np.float64),
                                  obj.material_slots, materials, (), None)
        finally:
            obj.to_mesh_clear()
        if record is None:
            continue
        total += len(record.triangles)
        out.append(record)
    if left:
        warnings.add(f"{left} instances were left out of the photons' scene (beyond "
                     f"{limit:,} triangles of instances): they cast no shadow and bounce "
                     "no light in this bake; make fewer of them visible while baking")
    return out


def read_base_mesh(ob):
    """The base mesh of ``ob`` (its own data, no modifiers) in world space, triangulated:
    a MeshRecord for packing a lightmap UV layer that is stored on that mesh (its
    materials all index 0: packing reads none)."""
    return _mesh_record(ob, ob.name, ob.data, np.array(ob.matrix_world, dtype=np.float64),
                        (), None, (), ob.data.session_uid)


def uvs_through_modifiers(context, items, name):
    """Per (object, base loop UVs (L_base, 2), evaluated loop count) of ``items``: the
    UVs the object's modifiers make of that layout, (L_eval, 2) float32 per evaluated
    loop. Each base mesh holds the layout in its UV layer ``name`` for one evaluation
    (Subdivision Surface, Mirror, Array... interpolate or copy every UV layer); then the
    layer is as before (removed where the bake added it, its old UVs back otherwise)
    and the active and render layers too. A modifier stack that drops UV layers (a
    Geometry Nodes tree that builds new geometry) is a BakeError naming the object."""
    touched = []  # (mesh, old loop UVs or None: the layer was added, active, render)
    try:
        for ob, loop_uv, _ in items:
            mesh = ob.data
            if any(mesh is t[0] for t in touched):
                continue
            active = mesh.uv_layers.active.name if mesh.uv_layers.active else None
            render = next((l.name for l in mesh.uv_layers if l.active_render), None)
            layer = mesh.uv_layers.get(name)
            old = None
            if layer is None:
                layer = mesh.uv_layers.new(name=name, do_init=False)
                if layer is None:
                    raise BakeError(f"Mesh '{mesh.name}' cannot take another UV layer "
                                    "(Blender allows 8); remove one or use UV source Existing")
            else:
                old = np.empty(len(mesh.loops) * 2, dtype=np.float32)
                layer.uv.foreach_get("vector", old)
            touched.append((mesh, old, active, render))
            layer.uv.foreach_set("vector", np.ascontiguousarray(loop_uv, np.float32).reshape(-1))
            mesh.update()
        context.view_layer.update()
        depsgraph = context.evaluated_depsgraph_get()
        out = []
        for ob, _, n_loops in items:
            ob_eval = ob.evaluated_get(depsgraph)
            em = ob_eval.to_mesh()
            try:
                layer = em.uv_layers.get(name)
                if layer is None or len(em.loops) != n_loops:
                    raise BakeError(
                        f"Object '{ob.name}': its modifiers do not carry UV layers through "
                        f"({', '.join(m.name for m in ob.modifiers)}), so a generated lightmap "
                        "layer cannot reach the mesh that is baked; apply the modifiers, or "
                        "give the modified mesh a lightmap UV attribute and bake with UV "
                        "source Existing")
                uv = np.empty(n_loops * 2, dtype=np.float32)
                layer.uv.foreach_get("vector", uv)
                out.append(uv.reshape(-1, 2))
            finally:
                ob_eval.to_mesh_clear()
        return out
    finally:
        for mesh, old, active, render in touched:
            if old is None:
                if name in mesh.uv_layers:
                    mesh.uv_layers.remove(mesh.uv_layers[name])
            else:
                mesh.uv_layers[name].uv.foreach_set("vector", old)
            if active is not None and active in mesh.uv_layers:
                mesh.uv_layers.active = mesh.uv_layers[active]
            if render is not None and render in mesh.uv_layers:
                mesh.uv_layers[render].active_render = True
            mesh.update()
        if touched:
            context.view_layer.update()


def camera_eye(scene):
    """The scene camera's world position (specular 'VIEW'), or None without a camera."""
    if scene.camera is None:
        return None
    return tuple(float(v) for v in scene.camera.matrix_world.translation)


def ray_visibility(ob, baked):
    """(leave it out of the tracer, a warning or None) for an object's Cycles ray
    visibility: invisible to both diffuse and shadow rays it lights and shadows nothing
    in a bake of the others, so it is left out (unless it is baked itself: its own
    lightmap needs its surface, and it then casts shadows, with a warning); invisible
    to one kind only, it is traced fully, with a warning (the tracer has one kind of
    ray)."""
    diffuse = getattr(ob, "visible_diffuse", True)
    shadow = getattr(ob, "visible_shadow", True)
    if diffuse and shadow:
        return False, None
    if not diffuse and not shadow and not baked:
        return True, None
    off = " and ".join(k for k, on in (("diffuse", diffuse), ("shadow", shadow)) if not on)
    return False, (f"Object '{ob.name}' is invisible to {off} rays in Cycles (Object > "
                   "Visibility); the bake traces it fully: it casts shadows and bounces "
                   "light in these lightmaps" + (", and is baked itself" if baked else ""))


def visible_meshes(view_layer):
    return [ob for ob in view_layer.objects if ob.type == "MESH" and ob.visible_get()]


def render_enabled_names(view_layer):
    """The names of the objects a final render of ``view_layer`` may show: those in a
    collection that is enabled for renders along the whole path from the scene's
    collection (neither excluded from the view layer nor disabled in renders). An object
    also needs its own Disable in Renders off."""
    names = set()

    def walk(layer_collection, root=False):
        if not root and (layer_collection.exclude or layer_collection.collection.hide_render):
            return
        names.update(ob.name for ob in layer_collection.collection.objects)
        for child in layer_collection.children:
            walk(child)

    walk(view_layer.layer_collection, root=True)
    return names


def visibility_warnings(view_layer, baked, warnings):
    """The bake traces what the viewport shows; a render shows what is enabled for
    renders. Where the two differ for a mesh, light or other geometry, say which objects
    and what it does to the lightmaps (``baked`` objects are traced however hidden)."""
    kinds = ("MESH", "LIGHT") + GEOMETRY_TYPES
    enabled = render_enabled_names(view_layer)
    hidden, shown = [], []
    for ob in view_layer.objects:
        if ob.type not in kinds or ob in baked:
            continue
        visible, rendered = ob.visible_get(), not ob.hide_render and ob.name in enabled
        if rendered and not visible:
            hidden.append(ob.name)
        elif visible and not rendered:
            shown.append(ob.name)

    def names(found):
        text = ", ".join(f"'{n}'" for n in found[:5])
        return text + (f" and {len(found) - 5} more" if len(found) > 5 else "")

    if hidden:
        warnings.add(f"Hidden in the viewport but enabled for renders: {names(hidden)}; the "
                     "bake traces what the viewport shows, so they cast no shadow and give "
                     "or bounce no light in these lightmaps, though the render shows them: "
                     "unhide them while baking")
    if shown:
        warnings.add(f"Shown in the viewport but disabled in renders: {names(shown)}; they "
                     "cast shadows and give or bounce light in these lightmaps, though the "
                     "render does not show them: hide them while baking")
    linking = [ob.name for ob in view_layer.objects if ob.type in ("LIGHT", "MESH")
               and ob.visible_get() and getattr(ob, "light_linking", None) is not None
               and (ob.light_linking.receiver_collection is not None
                    or ob.light_linking.blocker_collection is not None)]
    if linking:
        warnings.add(f"Light linking on {names(linking)}: Cycles lights (or shadows) only "
                     "the linked collections; the bake's light reaches every object and "
                     "every object shadows it")


def _light_color(light):
    color = np.array(light.color[:3], dtype=np.float64)
    if getattr(light, "use_temperature", False):
        color = color * np.array(light.temperature_color[:3])
    color = color * 2.0 ** getattr(light, "exposure", 0.0)
    color = color * getattr(light, "diffuse_factor", 1.0)
    return color


def light_node_factor(name, light, warnings):
    """(3,) what a light's node tree multiplies its power by in Cycles (measured:
    tests/test_light_nodes.py): the Emission node's Strength times its Color (a constant,
    an RGB node or a Blackbody node of constant temperature); nothing linked to the Light
    Output emits nothing. Other nodes: their socket's own value, and a warning. Eevee
    ignores light nodes; the bake follows Cycles."""
    from . import albedo_nodes
    tree = light.node_tree if getattr(light, "use_nodes", False) else None
    if tree is None:
        return np.ones(3)
    outputs = [n for n in tree.nodes if n.type == "OUTPUT_LIGHT"]
    active = [n for n in outputs if getattr(n, "is_active_output", True)
              and getattr(n, "target", "ALL") in ("ALL", "CYCLES")]
    output = (active or outputs or [None])[0]
    source = albedo_nodes._source(output.inputs["Surface"]) if output is not None else None
    if source is None:
        warnings.add(f"Light '{name}': its node tree has nothing linked to the Light "
                     "Output's Surface, so it emits nothing (as in Cycles)")
        return np.zeros(3)
    node = source.node
    if node.type != "EMISSION":
        warnings.add(f"Light '{name}': its node tree's surface is '{node.name}', not an "
                     "Emission node; it is baked with its own colour and power")
        return np.ones(3)

    def constant(socket, what):
        feed = albedo_nodes._source(socket)
        if feed is None:
            return _socket_value(socket)
        if feed.node.type in ("RGB", "VALUE"):
            return _socket_value(feed.node.outputs[0])
        if feed.node.type == "BLACKBODY" and albedo_nodes._source(
                feed.node.inputs["Temperature"]) is None:
            return tuple(blackbody(feed.node.inputs["Temperature"].default_value))
        warnings.add(f"Light '{name}': the {what} of its Emission node comes from "
                     f"'{feed.node.name}', which the bake cannot follow; the socket's own "
                     "value is used")
        return _socket_value(socket)

    color = np.array(constant(node.inputs["Color"], "Color"), np.float64)
    strength = constant(node.inputs["Strength"], "Strength")[0]
    return np.maximum(color * strength, 0.0)


def blackbody(kelvin):
    """(3,) linear Rec.709 colour of a black body at ``kelvin``, at luminance 1: the
    Planckian locus's chromaticity (Kang et al. 2002 cubic fits, 1667-25000 K; clamped
    to that range) to XYZ with Y = 1, then to Rec.709. Cycles' Blackbody node gives the
    same within 0.3 % (tests/test_light_nodes.py)."""
    t = float(np.clip(kelvin, 1667.0, 25000.0))
    if t <= 4000.0:
        x = -0.2661239e9 / t ** 3 - 0.2343589e6 / t ** 2 + 0.8776956e3 / t + 0.179910
    else:
        x = -3.0258469e9 / t ** 3 + 2.1070379e6 / t ** 2 + 0.2226347e3 / t + 0.240390
    if t <= 2222.0:
        y = -1.1063814 * x ** 3 - 1.34811020 * x ** 2 + 2.18555832 * x - 0.20219683
    elif t <= 4000.0:
        y = -0.9549476 * x ** 3 - 1.37418593 * x ** 2 + 2.09137015 * x - 0.16748867
    else:
        y = 3.0817580 * x ** 3 - 5.87338670 * x ** 2 + 3.75112997 * x - 0.37001483
    xyz = np.array([x / y, 1.0, (1.0 - x - y) / y])
    to_rec709 = np.array([[3.2404542, -1.5371385, -0.4985314],
                          [-0.9692660, 1.8760108, 0.0415560],
                          [0.0556434, -0.2040259, 1.0572252]])
    return np.maximum(to_rec709 @ xyz, 0.0)


def is_portal(light):
    """A Cycles light portal (an area light with ``cycles.is_portal``, Blender 4.x and
    5.0): it emits nothing in Cycles, it only shows where the sky comes in."""
    cycles = getattr(light, "cycles", None)
    return light.type == "AREA" and bool(getattr(cycles, "is_portal", False))


def read_lights(view_layer, warnings, portals=False):
    """Every visible light object as the engine's ``lights.Light``; light portals are
    left out (they emit nothing), or with ``portals`` only they are read."""
    from ..engine.lights import Light

    result = []
    for ob in view_layer.objects:
        if ob.type != "LIGHT" or not ob.visible_get():
            continue
        if is_portal(ob.data) != bool(portals):
            continue
        light = ob.data
        matrix = np.array(ob.matrix_world, dtype=np.float64)
        scale = np.linalg.norm(matrix[:3, :3], axis=0)
        rotation = matrix.copy()
        rotation[:3, :3] = matrix[:3, :3] / np.where(scale > 0, scale, 1.0)
        power = _light_color(light) * light.energy * light_node_factor(ob.name, light, warnings)
        if not getattr(ob, "visible_diffuse", True):
            # Cycles: such a light lights no diffuse surface (direct and indirect light
            # of a diffuse bake both 0, measured): it only shows in glossy reflections.
            if power.max() > 0:
                warnings.add(f"Light '{ob.name}' is invisible to diffuse rays (Object > "
                             "Visibility), so it lights no diffuse surface in Cycles: it is "
                             "left out of the lightmaps")
            power = power * 0.0
        elif not getattr(light, "use_shadow", True) and light.energy > 0:
            warnings.add(f"Light '{ob.name}' casts no shadows in Cycles (its Shadow is off); "
                         "the bake's light is blocked by geometry as usual")
        size = size_y = 0.0
        shape = "SQUARE"
        if light.type == "AREA":
            shape = light.shape
            size = light.size * scale[0]
            size_y = (light.size_y if shape in ("RECTANGLE", "ELLIPSE") else light.size) * scale[1]
            if not getattr(light, "normalize", True):
                area = size * size_y * (np.pi / 4 if shape in ("DISK", "ELLIPSE") else 1.0)
                power = power * area
        if light.type == "SPOT" and getattr(light, "use_square", False):
            warnings.add(f"Light '{ob.name}': square spot cone is baked as a round cone")
        result.append(Light(
            name=ob.name, kind=light.type,
            color_power=tuple(float(v) for v in power),
            matrix_world=tuple(float(v) for v in rotation.reshape(-1)),
            radius=float(getattr(light, "shadow_soft_size", 0.0)) if light.type in ("POINT", "SPOT") else 0.0,
            spot_size=float(getattr(light, "spot_size", 0.0)),
            spot_blend=float(getattr(light, "spot_blend", 0.0)),
            shape=shape, size=float(size), size_y=float(size_y),
            angle=float(getattr(light, "angle", 0.0)),
            spread=float(light.spread) if light.type == "AREA" else np.pi))
    return result


def world_emits(scene):
    """True when the World's background would light the scene (not traced: warn)."""
    world = scene.world
    if world is None:
        return False
    tree = world.node_tree
    if tree is None:
        return max(world.color[:3]) > 0
    for node in tree.nodes:
        if node.type == "BACKGROUND":
            strength = node.inputs["Strength"].default_value
            color = node.inputs["Color"]
            if strength > 0 and (color.is_linked or max(color.default_value[:3]) > 0):
                if any(link.to_node.type == "OUTPUT_WORLD" for link in node.outputs[0].links):
                    return True
    return False



# --------------------------------------------------------------------------- the World

# The map a World that is not a plain colour or an equirectangular HDRI (a Sky Texture,
# a gradient, any node tree) is evaluated into by Cycles, once per bake: width x height
# pixels, samples per pixel (the pixel's mean radiance, so a sun disc smaller than a
# pixel keeps its energy).
WORLD_MAP_SIZE = (512, 256)
WORLD_MAP_SAMPLES = 32
SUN_SAMPLES = 4096  # samples of the pixels around a sun disc (render_world_map)


def _env_pixels(image):
    """(h, w, 3) float64 linear radiance of an HDRI (or a byte image, linearised), NaN
    and negative texels 0, inf the largest finite float32; None without pixels."""
    rgb = _linear_rgb(image, np.float64)
    if rgb is None:
        return None
    rgb = np.nan_to_num(rgb, nan=0.0, posinf=float(np.finfo(np.float32).max), neginf=0.0)
    return np.clip(rgb, 0.0, None)


def _mapping_rotation(node):
    """The map direction = R @ world direction of a Mapping node, or None where it does
    more than rotate (scale, a linked input: evaluate the World instead)."""
    from mathutils import Euler

    if any(sock.is_linked for sock in node.inputs if sock.name != "Vector"):
        return None
    kind = node.vector_type
    rot = node.inputs["Rotation"].default_value if "Rotation" in node.inputs else (0, 0, 0)
    scale = node.inputs["Scale"].default_value if "Scale" in node.inputs else (1, 1, 1)
    if not np.allclose(np.asarray(scale[:3]), np.asarray(scale[:3]).mean()) or \
            np.asarray(scale[:3]).mean() <= 0:
        return None  # a non-uniform (or negative) scale bends directions
    r = np.array(Euler(tuple(rot[:3]), "XYZ").to_matrix(), dtype=np.float64)
    # Location does nothing to a direction an Environment Texture normalises for VECTOR
    # and NORMAL; for POINT/TEXTURE it shifts the vector before normalising, which we
    # do not model.
    if kind in ("POINT", "TEXTURE") and "Location" in node.inputs and \
            np.any(np.asarray(node.inputs["Location"].default_value[:3]) != 0):
        return None
    return r.T if kind == "TEXTURE" else r


def _environment_map(tex):
    """(radiance, rotation) of an Environment Texture node whose vector is the view
    direction, optionally through a Mapping node; None where Cycles must evaluate it."""
    if tex.projection != "EQUIRECTANGULAR" or tex.image is None:
        return None
    rotation = np.eye(3)
    vector = tex.inputs["Vector"]
    if vector.is_linked:
        node = vector.links[0].from_node
        if node.type == "MAPPING":
            rotation = _mapping_rotation(node)
            if rotation is None:
                return None
            inner = node.inputs["Vector"]
            if inner.is_linked:
                src = inner.links[0]
                if src.from_node.type != "TEX_COORD" or src.from_socket.name != "Generated":
                    return None
        elif not (node.type == "TEX_COORD" and vector.links[0].from_socket.name == "Generated"):
            return None
    pixels = _env_pixels(tex.image)
    if pixels is None:
        return None
    return pixels, rotation


def _world_output(tree):
    outputs = [n for n in tree.nodes if n.type == "OUTPUT_WORLD"]
    active = [n for n in outputs if getattr(n, "is_active_output", True)
              and getattr(n, "target", "ALL") in ("ALL", "CYCLES")]
    return (active or outputs or [None])[0]


def render_world_map(world, size=WORLD_MAP_SIZE, samples=WORLD_MAP_SAMPLES):
    """The World as Cycles sees it, rendered into a (h, w, 3) equirectangular radiance
    map in Cycles' layout (an equirectangular panoramic camera looking along +X, up +Z, a
    one-pixel box filter:
    measured, tests/test_world_light.py), in a temporary scene that holds nothing else."""
    import math
    import shutil
    import tempfile

    width, height = size
    folder = tempfile.mkdtemp(prefix="photon_gather_world_")
    tmp = bpy.data.scenes.new("PhotonGatherWorldMap")
    cam_data = bpy.data.cameras.new("PhotonGatherWorldMap")
    cam = None
    try:
        tmp.world = world
        tmp.render.engine = "CYCLES"
        c = tmp.cycles
        c.device = "CPU"
        c.samples = int(samples)
        c.use_denoising = False
        c.use_adaptive_sampling = False
        # A box filter one pixel wide: every pixel is the mean of its own directions
        # (a sun disc smaller than a pixel keeps its energy), none of its neighbours'.
        if hasattr(c, "pixel_filter_type"):
            c.pixel_filter_type = "BOX"
        if hasattr(tmp.render, "filter_size"):
            tmp.render.filter_size = 1.0
        if hasattr(c, "filter_width"):
            c.filter_width = 1.0
        tmp.render.resolution_x, tmp.render.resolution_y = int(width), int(height)
        tmp.render.resolution_percentage = 100
        tmp.render.film_transparent = False
        cam_data.type = "PANO"
        if hasattr(cam_data, "panorama_type"):
            cam_data.panorama_type = "EQUIRECTANGULAR"
        else:  # Blender < 4.0
            cam_data.cycles.panorama_type = "EQUIRECTANGULAR"
        cam = bpy.data.objects.new("PhotonGatherWorldMap", cam_data)
        tmp.collection.objects.link(cam)
        tmp.camera = cam
        cam.rotation_euler = (math.pi / 2, 0.0, -math.pi / 2)
        settings = tmp.render.image_settings
        settings.file_format = "OPEN_EXR"
        settings.color_depth = "32"
        images = []

        def render(name):
            tmp.render.filepath = f"{folder}/{name}.exr"
            bpy.ops.render.render(write_still=True, scene=tmp.name)
            image = bpy.data.images.load(tmp.render.filepath)
            images.append(image)
            buf = np.empty(width * height * image.channels, dtype=np.float32)
            image.pixels.foreach_get(buf)
            rgb = buf.reshape(height, width, image.channels)[..., :3].astype(np.float64)
            return np.clip(np.nan_to_num(rgb, nan=0.0, posinf=0.0), 0.0, None)

        rgb = render("world")
        # A sun disc (a Sky Texture's) is smaller than a pixel: the few pixels it touches
        # hold most of the energy and 'samples' leave them a few % off. Render just their
        # neighbourhood again (a render border) with SUN_SAMPLES, and paste it in.
        lum = rgb @ np.array([0.2126, 0.7152, 0.0722])
        peak, median = float(lum.max()), float(np.median(lum))
        if peak > 1000 * max(median, 1e-30):
            ys, xs = np.nonzero(lum > peak * 1e-3)
            y0, y1 = max(0, ys.min() - 2), min(height, ys.max() + 3)
            x0, x1 = max(0, xs.min() - 2), min(width, xs.max() + 3)
            if (y1 - y0) * (x1 - x0) <= 64 * 64:
                tmp.render.use_border = True
                tmp.render.use_crop_to_border = False
                tmp.render.border_min_x, tmp.render.border_max_x = x0 / width, x1 / width
                tmp.render.border_min_y, tmp.render.border_max_y = y0 / height, y1 / height
                c.samples = SUN_SAMPLES
                sun = render("sun")
                region = sun[y0:y1, x0:x1]
                if region.max() > 0:
                    rgb[y0:y1, x0:x1] = region
        return rgb
    finally:
        for image in locals().get("images", []):
            bpy.data.images.remove(image)
        if cam is not None:
            bpy.data.objects.remove(cam)
        bpy.data.cameras.remove(cam_data)
        bpy.data.scenes.remove(tmp)
        shutil.rmtree(folder, ignore_errors=True)


def read_world(scene, warnings):
    """The World's light as the engine's ``world_light.World``, or (None, why) where it
    gives none: no World, black, strength 0, or hidden from diffuse rays (Ray Visibility
    Diffuse off). A Background of a colour or an equirectangular Environment Texture
    (through a Mapping node's rotation) is read directly; anything else (a Sky Texture,
    other nodes) is evaluated by Cycles into an equirectangular map once."""
    from ..engine.world_light import EnvMap, World

    world = scene.world
    if world is None:
        return None, "no World"
    visibility = getattr(world, "cycles_visibility", None)
    if visibility is not None and not getattr(visibility, "diffuse", True):
        return None, (f"World '{world.name}' (its Ray Visibility leaves diffuse rays out, "
                      "so it lights no diffuse surface)")
    black = (None, f"World '{world.name}' (black or strength 0: no World photons)")
    tree = world.node_tree
    # Blender 5.0 always uses the World's nodes (use_nodes is deprecated there).
    uses_nodes = tree is not None and (bpy.app.version >= (5, 0, 0) or world.use_nodes)
    if not uses_nodes:
        color = np.array(world.color[:3], dtype=np.float64)
        if color.max() <= 0:
            return black
        return World(world.name, EnvMap(color)), None
    out = _world_output(tree)
    if out is None or not out.inputs["Surface"].is_linked:
        return black
    node = out.inputs["Surface"].links[0].from_node
    env = None
    if node.type == "BACKGROUND" and not node.inputs["Strength"].is_linked:
        strength = float(node.inputs["Strength"].default_value)
        color = node.inputs["Color"]
        if strength <= 0:
            return black
        if not color.is_linked:
            rgb = np.array(color.default_value[:3], dtype=np.float64) * strength
            if rgb.max() <= 0:
                return black
            return World(world.name, EnvMap(rgb)), None
        link = color.links[0]
        if link.from_node.type == "TEX_ENVIRONMENT" and link.from_socket.name == "Color":
            found = _environment_map(link.from_node)
            if found is not None:
                env = EnvMap(found[0] * strength, found[1])
    if env is None:
        env = EnvMap(render_world_map(world))
        warnings.add(f"World '{world.name}': its light was evaluated by Cycles into a "
                     f"{WORLD_MAP_SIZE[0]} x {WORLD_MAP_SIZE[1]} equirectangular map "
                     "(a Sky Texture or a node tree other than a colour or an "
                     "equirectangular Environment Texture)")
    if env.radiance.max() <= 0:
        return black
    return World(world.name, env), None
