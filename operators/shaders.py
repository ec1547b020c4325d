"""What the node trees of materials and lights say to the tracer (the Blender adapter):
each material's albedo (a constant, an image texture, an albedo graph, or a colour for
Cycles to evaluate: operators/albedo_bake.py), emission, transport (glass, the
Principled coat, alpha) and BRDF, read once per material (``MaterialTable``); and what
a light's node tree multiplies its power by (``light_node_factor``)."""
import os

import bpy
import math

import numpy as np

from ..engine.bake_run import MaterialInfo

DEFAULT_ALBEDO = (0.8, 0.8, 0.8)  # what Blender renders an object without material with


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


# Colour spaces whose byte pixels this module turns into the bake's linear Rec.709 itself
# (sRGB decoded, the others as they are); a byte image in any other (ACEScg, Display P3,
# Rec.2020, ...) is evaluated by Cycles, which converts it (measured: ACEScg read raw was
# 0.25 off, Display P3 0.34; tests/test_albedo_nodes.py). Float images read as Cycles
# reads them.
READ_COLOUR_SPACES = ("sRGB", "sRGB OETF", "Linear Rec.709", "Non-Color", "scene_linear",
                      "Raw", "Linear")


def cycles_reads_better(image):
    """Why an image's colours must come from Cycles' evaluation rather than its pixels
    here ('' where they need not): UDIM tiles (only the first tile's pixels reach
    Python), or a byte image in a colour space outside READ_COLOUR_SPACES."""
    if image.source == "TILED":
        return f"reads the UDIM tiles of '{image.name}'"
    if not image.is_float and image.colorspace_settings.name not in READ_COLOUR_SPACES:
        return f"reads '{image.name}' in the {image.colorspace_settings.name} colour space"
    return ""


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
    from .material import analysed_surface_shader
    shader = analysed_surface_shader(material)  # behind the add-on's own nodes, if baked
    info = MaterialInfo(material.name, tuple(material.diffuse_color[:3]))
    info.bump_correction = bool(getattr(getattr(material, "cycles", None),
                                        "use_bump_map_correction", True))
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
    if shader.type in ("BSDF_PRINCIPLED", "BSDF_DIFFUSE", "BSDF_TRANSLUCENT"):
        _normal_map(material, shader, info, warnings, pending)
    if shader.type == "BSDF_PRINCIPLED":
        color_socket = shader.inputs["Base Color"]
        _emission(material, shader.inputs["Emission Color"],
                  shader.inputs["Emission Strength"], info, warnings, pending)
        if max(info.emission) > 0:
            info.emission = tuple(float(v) for v in np.asarray(info.emission)
                                  * coat_tint_emission(shader, material, warnings))
        _principled_transport(material, shader, info, warnings, pending)
    elif shader.type == "BSDF_DIFFUSE":
        color_socket = shader.inputs["Color"]
    elif shader.type == "BSDF_TRANSLUCENT":
        color_socket = shader.inputs["Color"]
        info.translucency = 1.0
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
    elif shader.type in ("BSDF_GLASS", "BSDF_REFRACTION", "BSDF_METALLIC"):
        # Glass as a Principled BSDF of Transmission 1 is (_principled_transport), a
        # metal as one of Metallic 1 (read_brdf: its GGX lobe); no diffuse closure.
        glass = shader.type != "BSDF_METALLIC"
        color_socket = shader.inputs["Color" if glass else "Base Color"]
        info.transmission = 1.0 if glass else 0.0
        info.diffuse = False
        does = ("pass straight through it, tinted by its colour, as through a thin pane "
                "(no refraction, no Fresnel reflection)" if glass else
                "reflect off it through its GGX lobe (its Base Color as the reflectance, "
                "isotropic)")
        warnings.add(f"Material '{material.name}': photons {does}; the own Specular "
                     f"Diffuse lightmap of '{shader.name}' is black, as Cycles' DIFFUSE "
                     f"bake of {'glass' if glass else 'a metal'} is")
    elif shader.type == "BSDF_SHEEN":
        # A sheen alone: its albedo and Cycles' reading of it from the measured tables
        # (_coat: MaterialInfo.coat and reading).
        color_socket = shader.inputs["Color"]
    elif shader.type in ("BSDF_GLOSSY", "BSDF_ANISOTROPIC"):
        color_socket = shader.inputs.get("Color")
        info.diffuse = False
        warnings.add(f"Material '{material.name}': photons reflect off glossy shader "
                     f"'{shader.name}' through its GGX lobe (isotropic, its Roughness "
                     "as a constant), and its own Specular Diffuse lightmap is black, as "
                     "Cycles' DIFFUSE bake of it is")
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
            if (placed is not None and placed.type != "UVMAP") or source.projection != "FLAT" \
                    or cycles_reads_better(image) or source.extension != "REPEAT":
                # Placed by a Mapping node, object coordinates, box projection..., UDIM
                # tiles, a colour space this module does not convert
                # (cycles_reads_better), or an Extension other than Repeat: what the
                # tracer would sample per hit differs from what Cycles shows. The
                # colour graph follows an Extension; the rest it refuses, and Cycles
                # evaluates it (albedo_bake).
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
    info.mixed_lobe, glossy = _mixed_lobe(shader, material, warnings)
    if glossy is not None:
        approximated = [name for name in approximated if name != glossy]
        warnings.add(f"Material '{material.name}': photons reflect off glossy shader "
                     f"'{glossy}' inside '{shader.name}' through its GGX lobe (isotropic), "
                     "in proportion to its weight in the mix; the other shaders "
                     "diffusely")
    if approximated:
        warnings.add(f"Material '{material.name}': shader(s) "
                     f"{', '.join(repr(n) for n in approximated)} inside '{shader.name}' are "
                     "baked as diffuse surfaces of their colour")
    _albedo_graph(material, recipe, info, warnings, pending)
    info.translucency = albedo_nodes.translucent_share(shader)
    info.emission = tuple(float(v) for v in _mixed_emission(material, shader, warnings,
                                                            pending))


def _constant_socket(socket):
    """(3,) the value of an input that is a constant (its own value, or nodes that fold
    to one), else None."""
    from . import albedo_nodes
    if albedo_nodes._source(socket) is None:
        return np.asarray(_socket_value(socket), np.float64)
    folded = albedo_nodes.socket_constant(socket)
    return None if folded is None else np.asarray(folded, np.float64).reshape(-1)[:3]


def _mixed_lobe(shader, material, warnings):
    """(ggx.MixedLobe, the glossy node's name) of a Mix or Add Shader surface that holds
    one Glossy BSDF (in nested mixes too) whose colour, roughness and every factor on
    the way to it are constants: its weight is the product of the factors, its colour
    its Fresnel (as Cycles sets up a Multiscatter GGX glossy closure). (None, None)
    otherwise: no glossy shader, or more than one, or one whose weight varies over the
    surface (a Fresnel or Layer Weight factor, a texture), which stays a diffuse surface
    of its colour (warned by _mixed_surface). The closed room with walls Mix(Diffuse
    0.6, Glossy 0.9, Fac 0.5, roughness 0.05) baked as diffuse of the mixed colour read
    energy 1.018 and 11.9 % error of our own against Cycles (the light in the wrong
    places); through the lobe 1.002 and 3.7 % (tests/test_shader_nodes.py)."""
    from ..engine import ggx
    found = []

    def walk(node, weight):
        kind = node.type
        if kind == "BSDF_GLOSSY":  # also the Anisotropic BSDF (Blender 4+)
            colour = _constant_socket(node.inputs["Color"])
            rough = _constant_socket(node.inputs["Roughness"])
            found.append((node, None if colour is None or rough is None or weight is None
                          else (weight, np.clip(colour, 0.0, 1.0), float(rough[0]))))
            return
        if kind not in ("MIX_SHADER", "ADD_SHADER"):
            return
        weights = (1.0, 1.0)
        if kind == "MIX_SHADER":
            fac = _constant_socket(node.inputs["Fac"])
            fac = None if fac is None else float(np.clip(fac[0], 0.0, 1.0))
            weights = (None, None) if fac is None else (1.0 - fac, fac)
        for k, child in _mix_inputs(node):
            w = weights[k]
            walk(child, None if w is None or weight is None else weight * w)

    walk(shader, 1.0)
    if len(found) != 1 or found[0][1] is None:
        return None, None
    node, (weight, colour, rough) = found[0]
    if not (weight * colour).max() > 0:
        return None, None
    multiscatter = getattr(node, "distribution", "MULTI_GGX") == "MULTI_GGX"
    return ggx.MixedLobe(float(weight), tuple(float(v) for v in colour),
                         float(np.clip(rough, 0.0, 1.0)), multiscatter), node.name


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
            constant = albedo_nodes.socket_constant(socket)
            if constant is not None:  # nodes that give a constant (a Light Path output ...)
                return constant if socket.type == "RGBA" else constant[:1]
            linked.append(socket.node.name)
        return np.array(_socket_value(socket), np.float64)

    def walk(node):
        kind = node.type
        if kind == "EMISSION":
            return value(node.inputs["Color"]) * value(node.inputs["Strength"])[0]
        if kind == "BSDF_PRINCIPLED":
            return value(node.inputs["Emission Color"]) * \
                value(node.inputs["Emission Strength"])[0] * \
                coat_tint_emission(node, material, warnings)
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
        inside = _inside_group(recipe)
        if pending is not None and why.bakeable and inside is None:
            pending.append(albedo_bake.pending(material, warning))
        else:
            if inside is not None:  # Cycles' colour bake cannot link into a group
                warning += f" (it is made inside node group '{inside}')"
            warnings.add(warning)
        return
    constant = albedo_graph.constant_value(graph)
    if constant is not None:
        info.albedo = tuple(float(v) for v in constant)
    else:
        info.albedo_graph = graph


def _inside_group(recipe):
    """The name of the node group in which a recipe's colour is made (a socket inside a
    group: material.GroupedSocket), or None at the material's own level."""
    from .material import GroupedSocket
    parts = [recipe] if recipe[0] == "socket" else [p for p in recipe[1:] if isinstance(p, tuple)]
    for part in parts:
        if part[0] == "socket" and isinstance(part[1], GroupedSocket):
            return part[1].groups[-1].node_tree.name
        if part[0] != "socket":
            found = _inside_group(part)
            if found is not None:
                return found
    return None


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
        if image is not None and image_problem(image) is None \
                and not cycles_reads_better(image) and colour.node.extension == "REPEAT":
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


def coat_tint_emission(shader, material, warnings):
    """(3,) the share of a Principled BSDF's emitted power that leaves through its Coat
    Tint: Cycles emits under the coat, through a tinted coat as tint^d with d = 1 /
    cos(theta_t) the path through the coat refracted at Coat IOR, mixed by Coat Weight:
    (1 - w) + w * the cosine-weighted mean of tint^d over the hemisphere. An untinted
    coat and a sheen do not dim the emission in Cycles (measured: a 0.5 m panel over a
    floor, DIRECT, reads 1.000 with Coat Weight 1; the closed room with a sheen-covered
    emitter 1.001). Tint (0.5, 0.7, 0.9), weight 1, IOR 1.5: 0.453 / 0.665 / 0.886
    here, Cycles' floor 0.453 / 0.665 / 0.886 (tests/test_coat.py)."""
    if shader.inputs.get("Coat Tint") is None:
        return np.ones(3)
    w = float(np.clip(_scalar(shader, "Coat Weight", 0.0, warnings, material), 0.0, 1.0))
    tint = np.clip(np.asarray(shader.inputs["Coat Tint"].default_value[:3], np.float64),
                   0.0, 1.0)
    if w <= 0 or np.all(tint >= 1.0):
        return np.ones(3)
    ior = max(float(_scalar(shader, "Coat IOR", 1.5, warnings, material)), 1.0)
    mu = (np.arange(256) + 0.5) / 256  # cos(theta) on a midpoint grid
    cos_t = np.sqrt(1.0 - (1.0 - mu * mu) / (ior * ior))
    mean = (2.0 * mu[None, :] * np.power(np.maximum(tint, 1e-12)[:, None],
                                         1.0 / cos_t[None, :])).mean(axis=1)
    return (1.0 - w) + w * mean


def _normal_map(material, shader, info, warnings, pending=None):
    """MaterialInfo.normal_map from the shader's Normal input: a Normal Map node in
    Tangent Space fed by an image texture (through its UV Map node, or the render
    layer), read as Cycles reads it (its colour space). Anything else there (a Bump
    node, object or world space, procedural colours) Cycles evaluates itself, where the
    bake can ask it (``pending``: albedo_bake's 'normal' kind, the material's own NORMAL
    bake in tangent space of a temporary UV layer); the warning that names it is given
    only where that fails, and the smooth normal is baked."""
    from . import albedo_nodes
    what = f"Material '{material.name}'"
    smooth = "the bake keeps the smooth normal there (Cycles bends it)"

    def by_cycles(warning):
        if pending is not None:
            from . import albedo_bake
            pending.append(albedo_bake.pending(material, warning, kind="normal"))
        else:
            warnings.add(warning)

    displacement = _displacement(material)
    if displacement is not None:
        method = getattr(material, "displacement_method", "BUMP")
        if method in ("DISPLACEMENT", "BOTH"):
            warnings.add(f"{what}: its Displacement moves the surface in Cycles (method "
                         f"{method.title()}); the bake keeps the undisplaced surface"
                         + (" and follows the displacement as bump" if method == "BOTH"
                            else ""))
        if method in ("BUMP", "BOTH"):
            # Cycles bumps the shading normal by it (every closure's default Normal):
            # its NORMAL bake holds that and any Normal input together. The surface's
            # own normal is then the bumped one, so a closure on it has no bump
            # shadowing term (measured: the Wave room 0.918 / 0.957 of Cycles with it).
            normal_in = shader.inputs.get("Normal")
            if normal_in is None or albedo_nodes._source(normal_in) is None:
                info.bump_correction = False
            by_cycles(f"{what}: its Displacement output bumps the shading normal in "
                      f"Cycles ('{displacement.node.name}'), which Cycles could not "
                      f"evaluate for the bake; {smooth}")
            return
    socket = shader.inputs.get("Normal")
    source = albedo_nodes._source(socket) if socket is not None else None
    if source is None:
        return
    node = source.node

    if node.type != "NORMAL_MAP" or node.space != "TANGENT":
        kind = node.type if node.type != "NORMAL_MAP" else f"a Normal Map in {node.space} space"
        by_cycles(f"{what}: the Normal of '{shader.name}' comes from '{node.name}' "
                  f"({kind}), which Cycles could not evaluate for the bake; {smooth}")
        return
    color = albedo_nodes._source(node.inputs["Color"])
    if color is None:
        return  # a constant colour: the default (0.5, 0.5, 1) bends nothing
    tex = color.node
    if tex.type != "TEX_IMAGE" or tex.image is None or color.identifier != "Color":
        by_cycles(f"{what}: the colour of Normal Map node '{node.name}' comes from "
                  f"'{tex.name}', not an image texture's Color, and Cycles could not "
                  f"evaluate it for the bake; {smooth}")
        return
    vector = albedo_nodes._source(tex.inputs["Vector"])
    if vector is not None and (vector.node.type != "UVMAP"
                               or (vector.node.uv_map or "") != (node.uv_map or "")):
        warnings.add(f"{what}: the normal map image '{tex.image.name}' is looked up through "
                     f"'{vector.node.name}', not the Normal Map node's UV map; the bake "
                     f"reads it through that UV map")
    problem = image_problem(tex.image)
    pixels = _linear_rgb(tex.image, np.float32) if problem is None else None
    if pixels is None:
        warnings.add(f"{what}: the normal map image '{tex.image.name}' cannot be read"
                     f"{' (' + problem + ')' if problem else ''}; {smooth}")
        return
    strength = node.inputs["Strength"]
    folded = albedo_nodes.socket_constant(strength) if albedo_nodes._source(strength) else None
    value = float(folded[0]) if folded is not None else float(strength.default_value)
    if value <= 0:
        return
    info.normal_map = (np.ascontiguousarray(pixels[..., :3], np.float32), node.uv_map or "", value)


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
    info.diffuse = (1.0 - metallic) * (1.0 - transmission) > 0.0
    alpha = shader.inputs.get("Alpha")
    if alpha is not None:
        _opacity(material, alpha, info, warnings, pending=pending)
    if metallic >= 0.5:
        warnings.add(f"Material '{material.name}' is metallic ({metallic:.2g}): photons "
                     "reflect off it through its GGX lobe, as in Cycles"
                     + (", and its own Specular Diffuse lightmap is black, as Cycles' "
                        "DIFFUSE bake of a metal is" if metallic >= 1.0 else ""))
    if info.transmission > 0:
        warnings.add(f"Material '{material.name}' transmits ({info.transmission:.2g}): "
                     "photons pass straight through it, tinted by its base colour, as "
                     "through a thin pane (no refraction, no Fresnel reflection)"
                     + ("; its own Specular Diffuse lightmap is black, as Cycles' DIFFUSE "
                        "bake of glass is" if not info.diffuse else ""))


def _opacity(material, socket, info, warnings, invert=False, pending=None):
    """MaterialInfo.opacity (and opacity_texture) from an Alpha-like input ``socket``
    (``invert``: the socket is the transparent share, as a Mix Shader's factor towards
    a Transparent BSDF): a constant, or an image texture's Alpha output (through its UV
    Map node or the render layer). Any other source: with a ``pending`` list, Cycles'
    evaluation of it (operators/albedo_bake.py, traced as an alpha texture); else the
    socket's own value, and a warning."""
    from . import albedo_nodes
    source = albedo_nodes._source(socket)
    constant = albedo_nodes.socket_constant(socket) if source is not None else None
    if constant is not None:  # nodes that give a constant (a Light Path output ...)
        source = None
        value = float(np.clip(constant[0], 0.0, 1.0))
    else:
        value = float(np.clip(socket.default_value, 0.0, 1.0))
    value = 1.0 - value if invert else value
    if source is None:
        info.opacity *= value  # times a Transparent mix's around it, if any
        return
    node = source.node
    alpha = None
    if node.type == "TEX_IMAGE" and source.identifier == "Alpha" and node.image is not None \
            and node.image.source != "TILED" and node.extension == "REPEAT":
        # (UDIM tiles, and Clip / Extend / Mirror extensions: Cycles evaluates them)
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
    """``_read_scalar`` with a value that is not a number (NaN or infinite, which Python
    can set on a socket) replaced by ``default`` (0 where there is none), warned."""
    value = _read_scalar(shader, name, default, warnings, material)
    if value is None or math.isfinite(value):
        return value
    fallback = 0.0 if default is None else float(default)
    warnings.add(f"Material '{getattr(material, 'name', '?')}': its {name} is {value}; the "
                 f"bake uses {fallback:g}")
    return fallback


def _read_scalar(shader, name, default, warnings, material):
    """The shader's input ``name`` as one number: its own value; where it is linked,
    what the nodes fold to (albedo_nodes.socket_constant: a Value node, Math, ...), or
    an Image Texture's mean (Cycles' colour-to-float: the luminance; its Alpha's mean),
    named in a warning since Cycles varies it over the surface; else the socket's own
    value, warned."""
    socket = shader.inputs.get(name)
    if socket is None:
        return default
    if socket.is_linked:
        value, image = _linked_scalar(socket)
        if value is not None:
            if image is not None:
                warnings.add(f"Material '{material.name}': its {name} comes from image "
                             f"'{image}'; the bake uses the image's mean {value:.3g} "
                             "(Cycles varies it over the surface)")
            return value
        warnings.add(f"Material '{material.name}': its {name} is linked to a node; the "
                     f"bake uses the socket's own value {socket.default_value:.3g}")
    return float(socket.default_value)


def _displacement(material):
    """The output socket feeding the active Material Output's Displacement, or None."""
    from . import albedo_nodes
    from .material import _find_output
    tree = material.node_tree
    output = _find_output(tree) if tree is not None else None
    socket = output.inputs.get("Displacement") if output is not None else None
    return albedo_nodes._source(socket) if socket is not None else None


def _linked_scalar(socket):
    """(value, image name or None) of a linked scalar input, or (None, None) where
    neither the folded graph nor an Image Texture gives one (``_scalar``)."""
    from . import albedo_nodes
    folded = albedo_nodes.socket_constant(socket)
    if folded is not None:
        folded = np.asarray(folded, np.float64)
        return float(folded[0] if np.ptp(folded) == 0 else folded @ _LUMINANCE), None
    source = albedo_nodes._source(socket)
    node = source.node if source is not None else None
    if node is None or node.type != "TEX_IMAGE" or node.image is None or \
            source.identifier not in ("Color", "Alpha") or image_problem(node.image):
        return None, None
    image = node.image
    if source.identifier == "Alpha":
        return float(_image_alpha(image).mean()), image.name
    rgb = _linear_rgb(image, np.float64)
    return float(np.nan_to_num(rgb.reshape(-1, 3) @ _LUMINANCE).mean()), image.name


_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


def _principled_brdf(shader, color, warnings, material):
    """The Brdf of a Principled BSDF node of colour ``color``: its metallic, roughness,
    IOR, specular IOR level and tint."""
    from ..gpu_passes.view_gather import Brdf
    tint = shader.inputs.get("Specular Tint")
    tint = tuple(float(v) for v in tint.default_value[:3]) if tint is not None and \
        hasattr(tint.default_value, "__len__") else (1.0, 1.0, 1.0)
    return Brdf("PRINCIPLED", color,
                metallic=_scalar(shader, "Metallic", 0.0, warnings, material),
                roughness=_scalar(shader, "Roughness", 0.5, warnings, material),
                ior=_scalar(shader, "IOR", 1.5, warnings, material),
                specular_level=_scalar(shader, "Specular IOR Level", 0.5, warnings, material),
                specular_tint=tint)


def read_brdf(material, info, warnings):
    """The material's BRDF for specular 'VIEW' (gpu_passes.view_gather.Brdf): the
    Principled BSDF's base colour, metallic, roughness, IOR, specular IOR level and tint;
    the Glossy BSDF's colour and roughness; anything else diffuse of ``info.albedo``. The
    colour is the albedo the tracer uses (an image texture's mean colour)."""
    from ..gpu_passes.view_gather import Brdf
    from .material import analysed_surface_shader

    color = tuple(float(v) for v in info.albedo)
    if info.texture is not None:
        color = tuple(float(v) for v in np.asarray(info.texture, np.float64).reshape(-1, 3).mean(axis=0))
    shader = analysed_surface_shader(material) if material is not None else None
    if shader is None:
        return Brdf("DIFFUSE", color)
    if shader.type == "BSDF_PRINCIPLED":
        return _principled_brdf(shader, color, warnings, material)
    if shader.type in ("BSDF_GLOSSY", "BSDF_ANISOTROPIC"):
        return Brdf("GLOSSY", color,
                    roughness=_scalar(shader, "Roughness", 0.5, warnings, material))
    if shader.type == "BSDF_METALLIC":  # a metal: the Principled BSDF's of Metallic 1
        return Brdf("PRINCIPLED", color, metallic=1.0,
                    roughness=_scalar(shader, "Roughness", 0.5, warnings, material))
    return Brdf("DIFFUSE", color)


def _coat(info, brdf, material=None, warnings=None):
    """A Principled BSDF's layers reflect light the base colour alone does not, and
    an Oren-Nayar base less: Cycles reflects Ec(mu) of the light arriving at incidence
    mu off its Coat and Es(mu) off its specular layer (Specular IOR Level > 0, Blender's
    default 0.5), attenuates what lies below by those layers' albedo (and the Coat Tint)
    on the outgoing side, and its Oren-Nayar base (Diffuse Roughness > 0; a Diffuse
    BSDF's Roughness) reflects E(mu) plus its compensation term. The photons of a
    DIFFUSE bake bounce diffusely with that albedo per hit (MaterialInfo.coat, a
    ggx.principled_layers row; photon_tracing applies it), and an Oren-Nayar surface's
    own lightmap is what Cycles' DIFFUSE bake reads of it (MaterialInfo.reading,
    ggx.oren_nayar_reading). Metals and glass keep their base colour (they are named in
    the warnings); a Sheen is followed from Cycles' measured tables (ggx._sheen_rows),
    its own share of the DIFFUSE bake's reading too; Subsurface and Thin Film are named
    and left out."""
    if info.transmission > 0:
        return
    shader = None
    if material is not None:
        from .material import analysed_surface_shader
        shader = analysed_surface_shader(material)
    if shader is None:
        return
    if brdf.kind == "PRINCIPLED" and brdf.metallic > 0:
        return
    info.coat, info.reading, info.oren = _shader_layers(
        shader, tuple(float(v) for v in brdf.color), material, warnings)


def _shader_layers(shader, rho, material, warnings):
    """(layer row, reading, Oren-Nayar row) of one surface shader node of base colour
    ``rho`` (see _coat), each None where it is the plain Lambertian one: a Principled
    BSDF's layers, a Diffuse BSDF's Oren-Nayar roughness, and a Mix or Add Shader's
    combination of its two shaders' (below); nothing for other shaders."""
    from ..engine import ggx
    kind = shader.type
    if kind == "BSDF_DIFFUSE":
        sigma = _scalar(shader, "Roughness", 0.0, warnings, material)
        if sigma <= 0:
            return None, None, None
        return (ggx.principled_layers(rho, 1.0, 1.0, 0.0, diffuse_roughness=sigma),
                ggx.oren_nayar_reading(rho, sigma), ggx.oren_nayar_row(rho, sigma))
    if kind in ("MIX_SHADER", "ADD_SHADER"):
        return _mixed_layers(shader, material, warnings), _mixed_reading(shader, material, warnings), None
    if kind == "BSDF_SHEEN":
        # No base under it: K = 0, S = the sheen's albedo times its colour.
        a_s, _, _, r0 = ggx._sheen_rows(_scalar(shader, "Roughness", 0.5, warnings, material))
        colour = np.clip(np.asarray(rho, np.float64).reshape(3), 0.0, 1.0)
        reading = np.broadcast_to(r0, (3, ggx.MU_GRID.size)).copy()
        reading.setflags(write=False)
        return ggx.layer_row(0.0, colour[:, None] * a_s[None, :]), reading, None
    if kind != "BSDF_PRINCIPLED":
        return None, None, None
    if _scalar(shader, "Metallic", 0.0, warnings, material) > 0 or \
            _scalar(shader, "Transmission Weight", 0.0, warnings, material) > 0:
        return None, None, None
    brdf = _principled_brdf(shader, rho, warnings, material)

    def value(name, default):
        return _scalar(shader, name, default, warnings, material) \
            if shader.inputs.get(name) is not None else default
    tint = shader.inputs.get("Coat Tint")
    extra = dict(
        coat_weight=value("Coat Weight", 0.0), coat_roughness=value("Coat Roughness", 0.03),
        coat_ior=value("Coat IOR", 1.5),
        coat_tint=tuple(tint.default_value[:3]) if tint is not None else (1.0, 1.0, 1.0),
        diffuse_roughness=value("Diffuse Roughness", 0.0),
        sheen_weight=value("Sheen Weight", 0.0), sheen_roughness=value("Sheen Roughness", 0.5))
    sheen_tint = shader.inputs.get("Sheen Tint")
    if sheen_tint is not None:
        extra["sheen_tint"] = tuple(sheen_tint.default_value[:3])
    for socket, weight in ((tint, "coat_weight"), (sheen_tint, "sheen_weight")):
        if socket is not None and socket.is_linked and extra[weight] > 0:
            warnings.add(f"Material '{material.name}': its {socket.name} is linked to "
                         "a node; the bake uses the socket's own colour")
    left = [name for name, socket in (("Subsurface", "Subsurface Weight"),
                                      ("Thin Film", "Thin Film Thickness"))
            if shader.inputs.get(socket) is not None
            and (shader.inputs[socket].is_linked or shader.inputs[socket].default_value > 0)]
    if "Subsurface" in left:
        warnings.add(f"Material '{material.name}': its Subsurface is baked as a "
                     "diffuse surface of its base colour (the light it sends on agrees "
                     "with Cycles' within ~1 % on a closed object; its own lightmap "
                     "lacks the scattering's blur, ~10 % a texel)")
    if "Thin Film" in left:
        warnings.add(f"Material '{material.name}': its Thin Film is not followed: "
                     "photons bounce off it as off the film-less surface (Cycles' "
                     "bake of a room of such walls differs by ~9 %)")
    row = ggx.principled_layers(rho, brdf.roughness, brdf.ior, brdf.specular_level,
                                brdf.specular_tint, **extra)
    reading = oren = None
    sigma = float(np.clip(extra["diffuse_roughness"], 0.0, 1.0))
    if sigma > 0:
        reading = ggx.oren_nayar_reading(rho, sigma)
        oren = ggx.oren_nayar_row(rho, sigma)
    if extra["sheen_weight"] > 0:
        reading = ggx.sheen_reading(rho, extra["sheen_weight"], extra["sheen_roughness"],
                                    extra.get("sheen_tint", (1.0, 1.0, 1.0)), reading)
    return row, reading, oren


def _mix_branches(shader, material, warnings):
    """[(weight, node, base colour (3,), whether Cycles' DIFFUSE pass reads it)] of a Mix
    Shader's two shaders (weights 1 - Fac and Fac; an Add Shader's 1 and 1), Fac as one
    number (its constant, or an image's mean; 0.5 where neither); each shader's colour
    its colour socket's constant or image mean, 0.5 where neither."""
    from . import albedo_nodes
    if shader.type == "MIX_SHADER":
        fac_socket = shader.inputs["Fac"]
        fac = float(fac_socket.default_value)
        if fac_socket.is_linked:
            fac, _ = _linked_scalar(fac_socket)
            fac = 0.5 if fac is None else fac
        fac = float(np.clip(fac, 0.0, 1.0))
        weights = (1.0 - fac, fac)
    else:
        weights = (1.0, 1.0)
    out = []
    for k, node in _mix_inputs(shader):
        w = weights[k]
        colour_name = albedo_nodes.COLOUR_SOCKETS.get(node.type)
        colour = node.inputs.get(colour_name) if colour_name else node.inputs.get("Color")
        rgb = np.full(3, 0.5)
        if colour is not None and colour.type == "RGBA":
            folded = albedo_nodes.socket_constant(colour)
            if folded is not None:
                rgb = np.asarray(folded, np.float64)
            elif not colour.is_linked:
                rgb = np.asarray(colour.default_value[:3], np.float64)
        reads = node.type in ("BSDF_DIFFUSE", "BSDF_PRINCIPLED", "BSDF_TRANSLUCENT", "BSDF_SHEEN",
                              "MIX_SHADER", "ADD_SHADER")
        if node.type == "BSDF_PRINCIPLED" and (
                _scalar(node, "Metallic", 0.0, warnings, material) >= 1.0
                or _scalar(node, "Transmission Weight", 0.0, warnings, material) >= 1.0):
            reads = False
        out.append((w, node, np.clip(rgb, 0.0, 1.0), reads))
    return out


def _mix_inputs(shader):
    """[(0 or 1, node)]: the nodes feeding a Mix or Add Shader's two shader inputs (an
    empty one left out), inside node groups resolved to the node that feeds them
    (material.GroupedShader)."""
    from . import albedo_nodes
    from .material import GroupedShader, GroupedSocket
    out = []
    for k, socket in enumerate([s for s in shader.inputs if s.type == "SHADER"][:2]):
        source = albedo_nodes._source(socket)
        if source is None:
            continue
        inner = socket.groups if isinstance(socket, GroupedSocket) else ()
        out.append((k, GroupedShader(source.node, inner) if inner else source.node))
    return out


def _mixed_layers(shader, material, warnings):
    """A Mix or Add Shader's layer row: its shaders' rows (Lambert: K = 1, S = 0) mixed
    by their weights, K weighted by each one's base colour too, since the tracer
    multiplies K into the per-hit mix of the colours: K = sum w_i b_i K_i / sum w_i b_i,
    S = sum w_i S_i. None where no shader has layers. (A Mix of two default Principled
    BSDFs, a layered dirt or wear material, lost their specular layers before: a closed
    room of it read 0.933 of Cycles' energy.)"""
    from ..engine import ggx
    parts = []
    for w, node, rgb, _ in _mix_branches(shader, material, warnings):
        row, _, _ = _shader_layers(node, tuple(rgb), material, warnings)
        parts.append((w, rgb, row))
    if all(row is None for _, _, row in parts):
        return None
    k = _colour_weighted([(w, rgb, None if row is None else row[ggx.LAYER_K])
                          for w, rgb, row in parts], 1.0)
    s = sum(w * row[ggx.LAYER_S] for w, _, row in parts if row is not None)
    return ggx.layer_row(k, s)


def _colour_weighted(parts, fallback):
    """sum w_i b_i X_i / sum w_i b_i, (3, N), over parts (w, b (3,), X (3, N) or None
    for 1); ``fallback`` where the colours sum to 0."""
    from ..engine import ggx
    num = np.zeros((3, ggx.MU_GRID.size))
    den = np.zeros((3, 1))
    for w, rgb, values in parts:
        num += w * rgb[:, None] * (1.0 if values is None else values)
        den += w * rgb[:, None]
    return np.where(den > 1e-9, num / np.maximum(den, 1e-9), fallback)


def _mixed_reading(shader, material, warnings):
    """A Mix or Add Shader's reading (Cycles' DIFFUSE bake over E/pi): the shaders
    whose diffuse closures the DIFFUSE pass reads, each by its weight times its colour
    (the closure's weight in the pass's colour): sum w_i b_i R_i / sum w_i b_i (R_i 1 for
    a Lambertian one); None where none has a reading of its own."""
    parts = []
    for w, node, rgb, reads in _mix_branches(shader, material, warnings):
        if not reads:
            continue
        _, reading, _ = _shader_layers(node, tuple(rgb), material, warnings)
        parts.append((w, rgb, reading))
    if all(r is None for _, _, r in parts):
        return None
    out = _colour_weighted(parts, 1.0)
    out.setflags(write=False)
    return out


def _transport(brdf, info):
    """MaterialInfo.transport: the BRDF whose GGX lobe a DIFFUSE bake's photons reflect
    through (ggx.bounce, as specular 'VIEW' traces them), for a Principled BSDF with
    Metallic above 0 and a Glossy BSDF; None for the rest (diffuse, with a dielectric's
    specular layer as its coat) and for glass (it passes photons on)."""
    if info.transmission > 0:
        return None
    if (brdf.kind == "PRINCIPLED" and brdf.metallic > 0) or brdf.kind == "GLOSSY":
        return brdf
    return info.mixed_lobe  # a Glossy BSDF inside a Mix (ggx.MixedLobe), or None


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
        self.pending_normal = {}    # ... and for shading normals no Normal Map image gives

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
                         "opacity": self.pending_opacity, "normal": self.pending_normal}[p.kind]
                table[self._index[key]] = p
            brdf = read_brdf(material, info, self.warnings)
            if self.view:
                info.brdf = brdf
            else:
                _coat(info, brdf, material, self.warnings)
            # (a VIEW bake without a camera traces as DIFFUSE does: the same lobes)
            info.transport = _transport(brdf, info)
            self.infos.append(info)
        return self._index[key]


def light_node_factor(name, light, warnings):
    """((3,), profile): what a light's node tree multiplies its power by in Cycles
    (measured: tests/test_light_nodes.py), and its IES profile (engine.ies.Profile,
    the node's Strength folded in) or None. The factor: the Emission node's Strength
    times its Color (a constant, nodes the colour graph folds to one (RGB, Value, Math,
    Light Falloff's Quadratic at Smooth 0, Light Path ...) or a Blackbody node of
    constant temperature); nothing linked to the Light Output emits nothing. An IES
    Texture node is factored out: the tree is folded with its output at 1 and at 2, and
    where the emission is proportional to it (Fac into Strength or Color, through Math
    products) the light's intensity by direction is the profile's
    (tests/test_ies.py). Other nodes: their socket's own value, and a warning. Eevee
    ignores light nodes; the bake follows Cycles."""
    from . import albedo_nodes
    tree = light.node_tree if getattr(light, "use_nodes", False) else None
    if tree is None:
        return np.ones(3), None
    outputs = [n for n in tree.nodes if n.type == "OUTPUT_LIGHT"]
    active = [n for n in outputs if getattr(n, "is_active_output", True)
              and getattr(n, "target", "ALL") in ("ALL", "CYCLES")]
    output = (active or outputs or [None])[0]
    source = albedo_nodes._source(output.inputs["Surface"]) if output is not None else None
    if source is None:
        warnings.add(f"Light '{name}': its node tree has nothing linked to the Light "
                     "Output's Surface, so it emits nothing (as in Cycles)")
        return np.zeros(3), None
    node = source.node
    if node.type != "EMISSION":
        warnings.add(f"Light '{name}': its node tree's surface is '{node.name}', not an "
                     "Emission node; it is baked with its own colour and power")
        return np.ones(3), None

    def constant(socket, what, ies_value=None, quiet=False):
        feed = albedo_nodes._source(socket)
        if feed is None:
            return _socket_value(socket)
        folded = albedo_nodes.socket_constant(socket, ies_value)  # values, math, Light Falloff ...
        if folded is not None:
            return tuple(folded) if socket.type == "RGBA" else (float(folded[0]),)
        if feed.node.type == "BLACKBODY" and albedo_nodes._source(
                feed.node.inputs["Temperature"]) is None:
            return tuple(blackbody(feed.node.inputs["Temperature"].default_value))
        if not quiet:
            warnings.add(f"Light '{name}': the {what} of its Emission node comes from "
                         f"'{feed.node.name}', which the bake cannot follow; the socket's "
                         "own value is used")
        return _socket_value(socket)

    def factor(ies_value=None, quiet=False):
        color = np.array(constant(node.inputs["Color"], "Color", ies_value, quiet), np.float64)
        strength = constant(node.inputs["Strength"], "Strength", ies_value, quiet)[0]
        return np.maximum(color * strength, 0.0)

    ies_nodes = _ies_nodes(tree)
    if not ies_nodes:
        return factor(), None
    if len(ies_nodes) > 1:
        warnings.add(f"Light '{name}': its node tree has {len(ies_nodes)} IES Texture "
                     "nodes; the bake follows one profile per light, so they are left out")
        return factor(), None
    ies_node = ies_nodes[0]
    profile, strength = _read_ies(name, ies_node, warnings)
    if profile is None:
        # Cycles lights a profile it cannot read as a uniform 100 (times the node's
        # Strength; measured: a missing file, an empty or garbled text)
        return factor(100.0 * strength, True), None
    one, two, zero = factor(1.0, True), factor(2.0, True), factor(0.0, True)
    if not (np.allclose(two, 2 * one, rtol=1e-6, atol=1e-12)
            and np.allclose(zero, 0.0, atol=1e-12)):
        mean = strength * _ies_mean(profile)
        warnings.add(f"Light '{name}': its IES Texture node '{ies_node.name}' feeds the "
                     "emission through nodes that do not scale it (only products of it "
                     "are followed); the light is baked uniform, at the profile's mean")
        return factor(mean, True), None
    return one, profile.scaled(strength)


def _ies_mean(profile):
    from ..engine import ies
    return ies.direction_table(profile).mean


def _ies_nodes(tree, seen=None):
    """Every IES Texture node of a node tree and the groups it uses (unmuted)."""
    seen = set() if seen is None else seen
    if tree is None or tree.name in seen:
        return []
    seen.add(tree.name)
    found = []
    for n in tree.nodes:
        if n.mute:
            continue
        if n.type == "TEX_IES":
            found.append(n)
        elif n.type == "GROUP":
            found += _ies_nodes(n.node_tree, seen)
    return found


def _read_ies(name, node, warnings):
    """(engine.ies.Profile or None, the node's Strength) of an IES Texture node; None
    with a warning that says why where the profile cannot be read."""
    from . import albedo_nodes
    from ..engine import ies
    what = f"Light '{name}': IES Texture node '{node.name}'"
    socket = node.inputs["Strength"]
    strength = albedo_nodes.socket_constant(socket) if albedo_nodes._source(socket) else None
    if strength is None and albedo_nodes._source(socket) is not None:
        warnings.add(f"{what}: its Strength comes from nodes the bake cannot follow; the "
                     "socket's own value is used")
    strength = float(strength[0]) if strength is not None else float(socket.default_value)
    if albedo_nodes._source(node.inputs["Vector"]) is not None:
        warnings.add(f"{what}: its Vector input is linked; the bake looks the profile up "
                     "in the light's own frame (the input's default)")
    uniform = "; Cycles then lights it uniformly at 100 times the node's Strength, and so does the bake"
    if node.mode == "INTERNAL":
        if node.ies is None:
            warnings.add(f"{what} has no text chosen{uniform}")
            return None, strength
        text, where = node.ies.as_string(), f"text '{node.ies.name}'"
    else:
        path = bpy.path.abspath(node.filepath)
        try:
            with open(path, encoding="latin-1") as fh:
                text = fh.read()
        except OSError as exc:
            warnings.add(f"{what}: its file '{node.filepath}' cannot be read "
                         f"({exc.strerror or exc}){uniform}")
            return None, strength
        where = f"file '{node.filepath}'"
    try:
        return ies.parse(text), strength
    except ies.IESError as exc:
        warnings.add(f"{what}: its {where} is not a profile the bake can read ({exc})"
                     f"{uniform}")
        return None, strength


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
