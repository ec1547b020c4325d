"""Blender adapter: a material's base colour node graph compiled into the engine's
``albedo_graph`` (plain data), so the photons bounce off each triangle with the colour
the material shows there, not with the socket's own flat colour.

Compiled: colours and values (RGB, Value), Color Attribute and Attribute (geometry)
nodes, node groups, image textures (through the render UV layer or a UV Map node), Mix (colour,
float and uniform vector; every colour blend), Mix (legacy), Hue/Saturation/Value,
Invert, Bright/Contrast, Gamma, Math (the common operations), RGB to BW, Color Ramp,
Separate and Combine Color (RGB), Clamp, Map Range (linear), reroutes. Anything else
(procedural textures, mapping nodes, ...) raises ``Unsupported`` naming the
node; the caller then bakes the socket's own colour and says so."""
import numpy as np

from ..engine import albedo_graph
from .material import GroupedShader, GroupedSocket, _source_skipping_reroutes

RAMP_POINTS = 1025  # a Color Ramp sampled at this many positions, interpolated linearly

# What a material's Light Path node reads where its surface lights, bounces or stops the
# light a baked diffuse surface receives: the surface met by a diffuse ray from a baked
# texel (measured in Cycles 5.0, DIRECT bake of a floor under an emitter mixed by each
# output: tests/test_albedo_nodes.py). Cycles' EMIT bake, through which the bake lets
# Cycles evaluate what no graph follows, reads camera values (Is Camera Ray 1), so the
# graph compiles these outputs as constants and Cycles' evaluations read them too
# (LightPathConstants). Where Cycles itself mixes two values, the bake takes the
# bounce ray's: an emitter's Is Diffuse Ray, Is Reflection Ray and Diffuse Depth read 0
# for Cycles' light sampling and 1 for its bounce rays, which it weights 0.42 / 0.58 in
# that measurement; a cut-out's Is Shadow Ray reads 1 for shadow rays. Ray Length is
# not a constant and stays unsupported.
SURFACE_LIGHT_PATH = {
    "Is Camera Ray": 0.0, "Is Shadow Ray": 0.0, "Is Diffuse Ray": 1.0, "Is Glossy Ray": 0.0,
    "Is Singular Ray": 0.0, "Is Reflection Ray": 1.0, "Is Transmission Ray": 0.0,
    "Is Volume Scatter Ray": 0.0, "Ray Depth": 1.0, "Diffuse Depth": 1.0,
    "Glossy Depth": 0.0, "Transparent Depth": 0.0, "Transmission Depth": 0.0,
}


def _light_path_links(tree, table, seen):
    """(tree, link) of every unmuted link from a Light Path output named in ``table``,
    in ``tree`` and the node groups it uses (each tree once)."""
    if tree is None or tree.name_full in seen:
        return []
    seen.add(tree.name_full)
    out = [(tree, link) for link in tree.links
           if link.from_node.type == "LIGHT_PATH" and not link.is_muted
           and link.from_socket.name in table]
    for node in tree.nodes:
        if node.type == "GROUP" and node.node_tree is not None:
            out.extend(_light_path_links(node.node_tree, table, seen))
    return out


class LightPathConstants:
    """While open, every Light Path output named in ``table`` in the node ``trees`` (and
    the groups they use) reads its constant, through a temporary Value node: what Cycles
    gives it for the light a diffuse surface receives, where Cycles evaluates the nodes
    through a camera (the World's map) or a bake (albedo_bake). Closing puts every link
    back and removes those nodes. ``used``: the names in ``watch`` that were linked."""

    def __init__(self, trees, table, watch=()):
        self.trees, self.table, self.watch = list(trees), table, watch
        self.swapped = []
        self.used = []

    def __enter__(self):
        seen = set()
        try:
            for tree in self.trees:
                for tree_, link in _light_path_links(tree, self.table, seen):
                    name = link.from_socket.name
                    source, target = link.from_socket, link.to_socket
                    value = tree_.nodes.new("ShaderNodeValue")
                    value.outputs[0].default_value = self.table[name]
                    self.swapped.append((tree_, source, target, value))
                    tree_.links.new(value.outputs[0], target)
                    if name in self.watch and name not in self.used:
                        self.used.append(name)
        except Exception:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc):
        for tree, source, target, value in reversed(self.swapped):
            tree.links.new(source, target)
            tree.nodes.remove(value)
        self.swapped = []
        return False


class Unsupported(Exception):
    """A node the graph cannot follow; the message names it and says why. ``bakeable``:
    Cycles can evaluate it (operators/albedo_bake.py); not for a missing image, which
    Cycles renders magenta."""

    def __init__(self, message, bakeable=True):
        super().__init__(message)
        self.bakeable = bakeable


def _source(socket):
    """The output socket feeding input ``socket`` (reroutes and muted links skipped), or
    None: material.py's walk, muted links counted."""
    return _source_skipping_reroutes(socket, muted=True)


def _const(socket):
    value = socket.default_value
    try:
        rgb = [float(v) for v in value[:3]]
    except TypeError:
        rgb = [float(value)] * 3
    return ("const", tuple(rgb))


def _input(node, identifier, ctx):
    socket = next(s for s in node.inputs if s.identifier == identifier)
    return _compile(socket, ctx)


class _NoImages:
    """The images callable of a constant fold (no pixels); ``ies_value``: what an IES
    Texture node's output reads (None: the node stops the fold)."""

    def __init__(self, ies_value=None):
        self.ies_value = ies_value

    def __call__(self, image):
        return None


def socket_constant(socket, ies_value=None):
    """(3,) what feeds input ``socket`` where the graph follows it to a constant (values,
    math, Light Path outputs ...), else None. ``ies_value``: the value an IES Texture
    node's output stands for (a light's profile is factored out of its tree by folding
    the tree at two such values: shaders.light_node_factor)."""
    try:
        graph = compile_socket(socket, _NoImages(ies_value))
    except (Unsupported, StopIteration, KeyError):
        return None
    if albedo_graph.attributes(graph) or albedo_graph.uv_maps(graph):
        return None
    return albedo_graph.constant_value(graph)


def compile_socket(socket, images):
    """The albedo_graph of what feeds input ``socket``; ``images`` maps an image to its
    (h, w, 3) linear pixels (a callable returning None where they are missing)."""
    if isinstance(socket, GroupedSocket):  # inside node groups: their inputs resolve outside
        return _compile(socket.socket, (images, tuple(socket.groups)))
    return _compile(socket, (images, ()))


def _compile(socket, ctx):
    """compile_socket inside ``ctx`` = (images, the group nodes entered, outermost
    first): a Group Input node's socket is the entered group node's input."""
    source = _source(socket)
    if source is None:
        return _const(socket)
    value = _output(source, ctx)
    if socket.type == "VALUE" and source.type == "RGBA":
        return ("gray", {}, value)
    if socket.type == "VALUE" and source.type == "VECTOR":
        return ("average", {}, value)
    return value


def _output(out, ctx):
    node = out.node
    kind = node.type
    name = out.identifier
    if node.mute:
        raise Unsupported(f"node '{node.name}' is muted")
    if kind == "GROUP":
        return _group(node, name, ctx)
    if kind == "GROUP_INPUT":
        if not ctx[1]:
            raise Unsupported(f"group input '{node.name}' outside a group")
        outer = ctx[1][-1]
        socket = next(s for s in outer.inputs if s.identifier == name)
        return _compile(socket, (ctx[0], ctx[1][:-1]))
    if kind in ("RGB", "VALUE"):
        return _const(node.outputs[0])
    if kind == "LIGHT_FALLOFF":
        # Quadratic is Strength x d^2 / (d^2 + Smooth): Strength itself at Smooth 0.
        smooth = next(s for s in node.inputs if s.identifier == "Smooth")
        if name != "Quadratic" or _source(smooth) is not None or smooth.default_value != 0:
            raise Unsupported(f"light falloff node '{node.name}' ({out.name}, smooth "
                              f"{smooth.default_value:g})")
        return _input(node, "Strength", ctx)
    if kind == "TEX_IES":
        value = getattr(ctx[0], "ies_value", None)
        if value is None:
            raise Unsupported(f"IES texture node '{node.name}' (a direction-dependent light)")
        return ("const", (float(value),) * 3)
    if kind == "LIGHT_PATH":
        if out.name not in SURFACE_LIGHT_PATH:
            raise Unsupported(f"light path node '{node.name}' ({out.name})")
        return ("const", (SURFACE_LIGHT_PATH[out.name],) * 3)
    if kind == "VERTEX_COLOR":
        return ("attr", node.layer_name, "color" if name == "Color" else "alpha")
    if kind == "ATTRIBUTE":
        if node.attribute_type != "GEOMETRY":
            raise Unsupported(f"attribute node '{node.name}' reads an "
                              f"{node.attribute_type.lower()} attribute")
        if not node.attribute_name or node.attribute_name == "position":
            raise Unsupported(f"attribute node '{node.name}' reads a built-in attribute")
        channel = {"Color": "color", "Vector": "color", "Fac": "fac", "Alpha": "alpha"}[name]
        return ("attr", node.attribute_name, channel)
    if kind == "TEX_IMAGE":
        return _image(node, name, ctx)
    if kind == "MIX":
        return _mix(node, ctx)
    if kind == "MIX_RGB":
        return ("mix", {"blend": node.blend_type, "clamp_factor": True,
                        "clamp_result": bool(node.use_clamp)},
                _input(node, "Fac", ctx), _input(node, "Color1", ctx),
                _input(node, "Color2", ctx))
    if kind == "HUE_SAT":
        return ("hue_sat", {}, *(_input(node, i, ctx)
                                 for i in ("Hue", "Saturation", "Value", "Fac", "Color")))
    if kind == "INVERT":
        return ("invert", {}, _input(node, "Fac", ctx), _input(node, "Color", ctx))
    if kind == "BRIGHTCONTRAST":
        return ("bright_contrast", {}, *(_input(node, i, ctx)
                                         for i in ("Color", "Bright", "Contrast")))
    if kind == "GAMMA":
        return ("gamma", {}, _input(node, "Color", ctx), _input(node, "Gamma", ctx))
    if kind == "MATH":
        if node.operation not in albedo_graph.MATH_OPS:
            raise Unsupported(f"math node '{node.name}' ({node.operation.lower()})")
        return ("math", {"op": node.operation, "clamp": bool(node.use_clamp)},
                *(_compile(s, ctx) for s in node.inputs[:3]))
    if kind == "RGBTOBW":
        return ("gray", {}, _input(node, "Color", ctx))
    if kind == "VALTORGB":
        ramp = node.color_ramp
        table = np.array([ramp.evaluate(p)[:] for p in np.linspace(0.0, 1.0, RAMP_POINTS)],
                         np.float64)
        return ("ramp", {"table": table, "channel": "color" if name == "Color" else "alpha"},
                _input(node, "Fac", ctx))
    if kind == "SEPARATE_COLOR":
        if node.mode != "RGB":
            raise Unsupported(f"separate color node '{node.name}' in {node.mode} mode")
        return ("separate", {"channel": ("Red", "Green", "Blue").index(name)},
                _input(node, "Color", ctx))
    if kind == "COMBINE_COLOR":
        if node.mode != "RGB":
            raise Unsupported(f"combine color node '{node.name}' in {node.mode} mode")
        return ("combine", {}, *(_input(node, i, ctx) for i in ("Red", "Green", "Blue")))
    if kind == "CLAMP":
        return ("clamp", {"range": node.clamp_type == "RANGE"},
                *(_input(node, i, ctx) for i in ("Value", "Min", "Max")))
    if kind == "MAP_RANGE":
        if node.data_type != "FLOAT" or node.interpolation_type != "LINEAR":
            raise Unsupported(f"map range node '{node.name}' ({node.data_type.lower()}, "
                              f"{node.interpolation_type.lower()})")
        return ("map_range", {"clamp": bool(node.clamp)},
                *(_input(node, i, ctx) for i in
                  ("Value", "From Min", "From Max", "To Min", "To Max")))
    raise Unsupported(f"'{node.name}' ({node.bl_label or kind.lower()} node) cannot be "
                      "followed")


def _group(node, name, ctx):
    """A node group's output: what feeds its active Group Output inside, with the
    group's inputs fed from outside."""
    tree = node.node_tree
    if tree is None:
        raise Unsupported(f"group node '{node.name}' has no node tree")
    if len(ctx[1]) > 32:
        raise Unsupported(f"group node '{node.name}' nests too deep")
    outputs = [n for n in tree.nodes if n.type == "GROUP_OUTPUT"]
    output = next((n for n in outputs if n.is_active_output), outputs[0] if outputs else None)
    socket = next((s for s in output.inputs if s.identifier == name), None) if output else None
    if socket is None:
        raise Unsupported(f"group node '{node.name}' has no output '{name}' inside")
    return _compile(socket, (ctx[0], ctx[1] + (node,)))


def _mix(node, ctx):
    data_type = node.data_type
    if data_type == "RGBA":
        a, b, blend = "A_Color", "B_Color", node.blend_type
    elif data_type == "FLOAT":
        a, b, blend = "A_Float", "B_Float", "MIX"
    elif data_type == "VECTOR" and node.factor_mode == "UNIFORM":
        a, b, blend = "A_Vector", "B_Vector", "MIX"
    else:
        raise Unsupported(f"mix node '{node.name}' ({data_type.lower()})")
    return ("mix", {"blend": blend, "clamp_factor": bool(node.clamp_factor),
                    "clamp_result": data_type == "RGBA" and bool(node.clamp_result)},
            _input(node, "Factor_Float", ctx), _input(node, a, ctx),
            _input(node, b, ctx))


def _image(node, output, ctx):
    if output != "Color":
        raise Unsupported(f"image texture node '{node.name}' feeds its alpha")
    if node.image is None:
        raise Unsupported(f"image texture node '{node.name}' has no image", bakeable=False)
    from .shaders import cycles_reads_better
    why = cycles_reads_better(node.image)
    if why:
        # UDIM tiles (only the first tile's pixels reach Python) or a colour space not
        # converted here: Cycles evaluates it (albedo_bake).
        raise Unsupported(f"image texture node '{node.name}' {why}")
    pixels = ctx[0](node.image)
    if pixels is None:
        raise Unsupported(f"image '{node.image.name}' of node '{node.name}' has no pixels",
                          bakeable=False)
    vector = _source(node.inputs["Vector"])
    uv_map = ""
    if vector is not None:
        if vector.node.type != "UVMAP":
            raise Unsupported(f"image texture node '{node.name}' is placed by "
                              f"'{vector.node.name}', not by its UV map")
        uv_map = vector.node.uv_map
    if node.projection != "FLAT":
        raise Unsupported(f"image texture node '{node.name}' uses {node.projection.lower()} "
                          "projection")
    return ("image", pixels, uv_map, node.extension)


def attribute_corners(mesh, names, loops, triangles):
    """{name: (T, 3, 4) float32 RGBA at the corners of the T triangles} for the names a
    mesh has ('' its render colour attribute; a colour attribute or a generic float,
    vector or colour attribute), from ``loops`` and ``triangles`` (T, 3) (loop and vertex
    indices). Names the mesh lacks are left out: Cycles reads them as 0."""
    out = {}
    for name in names:
        attr = None
        if name == "":  # the Color Attribute node's default: the render colour
            default = getattr(mesh.color_attributes, "default_color_name", "")
            attr = mesh.color_attributes.get(default) if default else None
        else:
            attr = mesh.attributes.get(name)
        if attr is None or attr.domain not in ("POINT", "CORNER", "FACE"):
            continue
        width = {"FLOAT": 1, "INT": 1, "FLOAT2": 2, "FLOAT_VECTOR": 3,
                 "FLOAT_COLOR": 4, "BYTE_COLOR": 4, "BOOLEAN": 1}.get(attr.data_type)
        if width is None:
            continue
        field = {"FLOAT2": "vector", "FLOAT_VECTOR": "vector", "FLOAT_COLOR": "color",
                 "BYTE_COLOR": "color"}.get(attr.data_type, "value")
        n = len(attr.data)
        buf = np.empty(n * width, dtype=np.float32 if attr.data_type not in ("INT", "BOOLEAN")
                       else (np.int32 if attr.data_type == "INT" else bool))
        attr.data.foreach_get(field, buf)
        values = buf.astype(np.float32).reshape(n, width)
        rgba = np.zeros((n, 4), np.float32)
        rgba[:, 3] = 1.0
        if width == 1:
            rgba[:, :3] = values
        else:
            rgba[:, :min(width, 4)] = values[:, :4]
        if attr.domain == "POINT":
            corners = rgba[triangles]
        elif attr.domain == "CORNER":
            corners = rgba[loops]
        else:
            polygon = np.empty(len(mesh.loop_triangles), np.int32)
            mesh.loop_triangles.foreach_get("polygon_index", polygon)
            corners = np.repeat(rgba[polygon][:, None, :], 3, axis=1)
        out[name] = np.nan_to_num(corners, nan=0.0, posinf=0.0, neginf=0.0)
    return out


# ------------------------------------------------------------------ the surface's colour
# What each shader contributes to the diffuse colour (the albedo the photons bounce and
# the lightmap is multiplied by). Shaders that reflect no light diffusely add black.
COLOUR_SOCKETS = {"BSDF_PRINCIPLED": "Base Color", "BSDF_DIFFUSE": "Color",
                  "BSDF_TRANSLUCENT": "Color"}
_LUMA = np.array([0.2126, 0.7152, 0.0722])


def translucent_share(shader):
    """The share of the light a surface shader bounces that its Translucent BSDFs send
    through to the other side (0 without one): each shader's colour luminance, weighted
    as the Mix / Add Shaders weigh it (factors and colours by their constant value, the
    socket's own where nodes feed them)."""
    def walk(node):  # (luminance bounced, of it through)
        kind = node.type
        if kind in COLOUR_SOCKETS:
            socket = node.inputs[COLOUR_SOCKETS[kind]]
            rgb = socket_constant(socket) if _source(socket) is not None else None
            lum = float(np.dot(rgb if rgb is not None else socket.default_value[:3], _LUMA))
            return lum, lum if kind == "BSDF_TRANSLUCENT" else 0.0
        if kind not in ("MIX_SHADER", "ADD_SHADER"):
            return 0.0, 0.0
        parts = []
        for socket in [s for s in node.inputs if s.type == "SHADER"][:2]:
            source = _source(socket)
            parts.append(walk(source.node) if source is not None else (0.0, 0.0))
        if kind == "ADD_SHADER":
            return parts[0][0] + parts[1][0], parts[0][1] + parts[1][1]
        fac_socket = node.inputs["Fac"]
        fac = socket_constant(fac_socket) if _source(fac_socket) is not None else None
        fac = float(np.clip(fac[0] if fac is not None else fac_socket.default_value, 0, 1))
        return ((1 - fac) * parts[0][0] + fac * parts[1][0],
                (1 - fac) * parts[0][1] + fac * parts[1][1])

    total, through = walk(shader)
    return float(np.clip(through / total, 0.0, 1.0)) if total > 0 else 0.0
NO_REFLECTANCE = ("EMISSION", "HOLDOUT", "BSDF_TRANSPARENT", "BACKGROUND")


def transparent_mix(shader):
    """(the other shader, True when the Transparent BSDF is the Mix's first input) for a
    Mix Shader of exactly one Transparent BSDF and another shader (an alpha cutout), or
    None."""
    if shader.type != "MIX_SHADER":
        return None
    parts = [_source(s) for s in shader.inputs if s.type == "SHADER"][:2]
    kinds = [p.node.type if p is not None else None for p in parts]
    if len(kinds) != 2 or kinds.count("BSDF_TRANSPARENT") != 1 or None in kinds:
        return None
    first = kinds[0] == "BSDF_TRANSPARENT"
    return parts[1 if first else 0].node, first


def opaque_surface(shader):
    """The shader the photons meet: behind alpha-cutout mixes (transparent_mix), whose
    transparency the tracer follows as opacity, the opaque shader."""
    found = transparent_mix(shader)
    while found is not None:
        shader = found[0]
        found = transparent_mix(shader)
    return shader


def surface_recipe(shader, approximated):
    """How the diffuse colour of the surface shader node ``shader`` is made: ('socket',
    colour input) for a Principled or Diffuse BSDF; ('black',) for shaders that reflect
    no diffuse light (Emission, Transparent, Holdout); ('mix', factor input, a, b) for a
    Mix Shader; ('add', a, b) for an Add Shader; any other shader with a Color input is
    taken as a diffuse surface of that colour (its name joins ``approximated``), one
    without as black (and joins it too)."""
    kind = shader.type
    if kind in COLOUR_SOCKETS:
        return ("socket", shader.inputs[COLOUR_SOCKETS[kind]])
    if kind in NO_REFLECTANCE:
        return ("black",)
    if kind in ("MIX_SHADER", "ADD_SHADER"):
        parts = []
        for socket in [s for s in shader.inputs if s.type == "SHADER"][:2]:
            source = _source(socket)
            # Inside node groups (a GroupedShader's input): the node feeding it is too.
            inner = socket.groups if isinstance(socket, GroupedSocket) else ()
            node = None if source is None else (
                GroupedShader(source.node, inner) if inner else source.node)
            parts.append(surface_recipe(node, approximated) if node is not None
                         else ("black",))
        if kind == "ADD_SHADER":
            return ("add", *parts)
        return ("mix", shader.inputs["Fac"], *parts)
    if kind != "BSDF_SHEEN":  # a sheen's bounce is its layer row's (shaders._mixed_layers)
        approximated.append(shader.name)  # (a shader group's insides are not looked into)
    colour = shader.inputs.get("Color")
    return ("socket", colour) if colour is not None and colour.type == "RGBA" else ("black",)


def compile_recipe(recipe, images):
    """The albedo_graph of a surface_recipe."""
    kind = recipe[0]
    if kind == "socket":
        return compile_socket(recipe[1], images)
    if kind == "black":
        return ("const", (0.0, 0.0, 0.0))
    if kind == "add":
        return ("mix", {"blend": "ADD", "clamp_factor": True, "clamp_result": False},
                ("const", (1.0, 1.0, 1.0)), compile_recipe(recipe[1], images),
                compile_recipe(recipe[2], images))
    return ("mix", {"blend": "MIX", "clamp_factor": True, "clamp_result": False},
            compile_socket(recipe[1], images), compile_recipe(recipe[2], images),
            compile_recipe(recipe[3], images))


def build_recipe(tree, recipe, new_node):
    """Nodes in ``tree`` that compute a surface_recipe's colour: returns (output socket
    or None, constant RGB used where it is None). ``new_node(bl_idname)`` makes each
    node (the caller marks and removes them)."""
    kind = recipe[0]
    if kind == "socket":
        source = _source(recipe[1])
        if source is not None and source.id_data != tree:
            raise Unsupported(f"the colour is made inside node group '{source.id_data.name}'")
        if source is not None:
            return source, None
        value = recipe[1].default_value
        try:
            return None, tuple(value)[:3]
        except TypeError:  # a float socket
            return None, (float(value),) * 3
    if kind == "black":
        return None, (0.0, 0.0, 0.0)
    if kind == "one_minus":  # 1 - x of a float (operators/albedo_bake.py's opacity)
        out, rgb = build_recipe(tree, recipe[1], new_node)
        if out is None:
            return None, tuple(1.0 - v for v in rgb)
        node = new_node("ShaderNodeMath")
        node.operation = "SUBTRACT"
        node.inputs[0].default_value = 1.0
        tree.links.new(out, node.inputs[1])
        return node.outputs[0], None
    mix = new_node("ShaderNodeMix")
    mix.data_type, mix.clamp_factor, mix.clamp_result = "RGBA", True, False
    sockets = {s.identifier: s for s in mix.inputs}
    if kind == "add":
        mix.blend_type = "ADD"
        sockets["Factor_Float"].default_value = 1.0
        parts = recipe[1:]
    else:
        mix.blend_type = "MIX"
        fac = _source(recipe[1])
        if fac is not None:
            tree.links.new(fac, sockets["Factor_Float"])
        else:
            sockets["Factor_Float"].default_value = recipe[1].default_value
        parts = recipe[2:]
    for part, name in zip(parts, ("A_Color", "B_Color")):
        out, rgb = build_recipe(tree, part, new_node)
        if out is not None:
            tree.links.new(out, sockets[name])
        else:
            sockets[name].default_value = (*rgb, 1.0)
    return next(s for s in mix.outputs if s.identifier == "Result_Color"), None
