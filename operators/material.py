"""Material wiring of the bake: shows each object's lightmap in Eevee and Cycles.

Owns the nodes the add-on adds to a material, all inside one frame named and labelled
``FRAME_NAME``::

    UV Map -> Image Texture(s) [-> per-object switch] -> x base colour -> Emission ─┐
                                               original surface shader ─> Add Shader -> Output

and their exact removal (``remove_lightmap_nodes`` leaves the tree as it was, which
``snapshot_material`` lets tests and the bake's rollback check). This is the Blender
adapter: it uses bpy and never touches the engine (``engine``, ``gpu_passes``).

Choices made here (the lead may revisit them):
- The base colour is the 'Base Color' of a Principled BSDF or the 'Color' of a Diffuse
  BSDF feeding the active output's Surface (reroutes followed); if the socket is linked,
  its source is linked too. A Mix or Add Shader gets Mix nodes of ours that mix its
  shaders' colours by its factor (albedo_nodes.surface_recipe: Emission, Transparent and
  Holdout add black). Any other shader (a group, ...) or an unlinked Surface uses
  ``material.diffuse_color`` (the viewport colour, 0.8 grey by default): the lightmap
  holds E/pi without colour, so something has to supply the albedo.
- A Surface with nothing linked gets the emission alone (the Add Shader's other input
  stays empty); removal leaves Surface unlinked again. A tree with no Material Output
  gets one of ours, removed again with the rest.
- Blender < 5.0, ``use_nodes`` False: nodes are switched on (Blender may create its
  default Principled + Output; those are recorded and deleted on removal) and the flag is
  restored. Blender 5.0 always uses nodes, so this path is untested here.
- Several images on one material: an Attribute node (type 'OBJECT') reads the object's
  integer property ``photon_gather_lightmap_index``; Math COMPARE nodes (epsilon 0.5)
  drive a chain of Mix nodes, so object k shows image k (index 0 or out of range: image 0).
"""
import bpy

FRAME_NAME = "Photon Gather"
INDEX_PROPERTY = "photon_gather_lightmap_index"
_PREFIX = FRAME_NAME + " "
_MARK = "photon_gather"          # custom property on every node the add-on adds
_ORIG_OUTPUT = "pg_output"       # frame properties: what removal needs to undo
_ORIG_USE_NODES = "pg_use_nodes"
_ORIG_CREATED = "pg_created"     # nodes Blender made when we switched use_nodes on
_UV_MAP = "pg_uv_map"

_SHADERS_WITH_COLOUR = {"ShaderNodeBsdfPrincipled": "Base Color", "ShaderNodeBsdfDiffuse": "Color",
                        "ShaderNodeBsdfTranslucent": "Color"}
_COLOUR = "Colour"  # the name of our nodes that mix a Mix Shader's colours


# ---------------------------------------------------------------------------- helpers
def _uses_nodes(material):
    # Blender 5.0 deprecates use_nodes (always True, reading it warns); keep 4.2+ working.
    if bpy.app.version >= (5, 0, 0):
        return material.node_tree is not None
    return bool(material.use_nodes) and material.node_tree is not None


def _is_ours(node):
    return bool(node.get(_MARK, False))


def _frame(tree):
    # Found by mark, not name: a user's node already called FRAME_NAME pushes ours to
    # "Photon Gather.001", and a second bake must still find it.
    return next((n for n in tree.nodes if n.bl_idname == "NodeFrame" and _is_ours(n)), None)


def _ours_named(tree, name):
    node = tree.nodes.get(_PREFIX + name)
    return node if node is not None and _is_ours(node) else None


def _find_output(tree):
    """The active Material Output (target 'ALL' first, as Blender renders it)."""
    for target in ("ALL", "EEVEE", "CYCLES"):
        node = tree.get_output_node(target)
        if node is not None:
            return node
    return None


def _source_skipping_reroutes(socket, muted=False):
    """The output socket that really feeds ``socket`` (an input), or None; with
    ``muted``, a muted or invalid link on the way feeds nothing (what a render sees,
    albedo_nodes' reading)."""
    while socket is not None and socket.is_linked:
        link = socket.links[0]
        if muted and (getattr(link, "is_muted", False) or not getattr(link, "is_valid", True)):
            return None
        if link.from_node.bl_idname == "NodeReroute":
            socket = link.from_node.inputs[0]
            continue
        return link.from_socket
    return None


def _new(tree, frame, bl_idname, name, location, label=""):
    node = tree.nodes.new(bl_idname)
    node.name = _PREFIX + name
    node.label = label or name
    node[_MARK] = True
    node.location = location
    if frame is not None:
        node.parent = frame
    node.select = False
    return node


def _by_id(sockets, identifier):
    # Mix node sockets share names ('A' for float, vector and colour); pick by identifier.
    return next(s for s in sockets if s.identifier == identifier)


def _our_nodes(tree):
    return [n for n in tree.nodes if _is_ours(n)]


def _add_shader(tree):
    return _ours_named(tree, "Add")


# ---------------------------------------------------------------------------- build
def ensure_lightmap_nodes(material, uv_map, lightmaps, view=False):
    """Wire ``lightmaps`` (list of bpy Images, one per atlas used by this material's
    objects) into ``material``, sampled through UV layer ``uv_map``. Idempotent: a second
    call with the same number of images reuses every node and only updates the images,
    the UV map and the base colour; a different number rebuilds the add-on's nodes.
    ``view``: the lightmap holds the light toward the camera with the BRDF applied
    (specular 'VIEW'), so it is multiplied by 1, not by the base colour."""
    lightmaps = list(lightmaps)
    if not lightmaps:
        raise ValueError("ensure_lightmap_nodes needs at least one image")
    tree = material.node_tree
    frame = _frame(tree) if tree is not None else None
    if frame is not None:
        textures = sorted((n for n in _our_nodes(tree) if n.bl_idname == "ShaderNodeTexImage"),
                          key=lambda n: n.name)
        complete = all(_ours_named(tree, name) is not None for name in ("UV Map", "Multiply", "Add"))
        if _uses_nodes(material) and complete and len(textures) == len(lightmaps):
            _update(material, tree, uv_map, lightmaps, textures, view)
            return
        # Another number of images, nodes the user deleted, or nodes switched off since:
        # rebuild from the original state rather than patch.
        remove_lightmap_nodes(material)
    _build(material, uv_map, lightmaps, view)


def _update(material, tree, uv_map, lightmaps, textures, view=False):
    for node, image in zip(textures, lightmaps):
        node.image = image
    _ours_named(tree, "UV Map").uv_map = uv_map
    _frame(tree)[_UV_MAP] = uv_map
    _wire_base_colour(material, tree, _ours_named(tree, "Multiply"), view)
    _wire_opacity(tree)


def _build(material, uv_map, lightmaps, view=False):
    use_nodes_before = _uses_nodes(material)
    created = []
    if not use_nodes_before:
        had_tree = material.node_tree is not None
        before = set(material.node_tree.nodes.keys()) if had_tree else set()
        material.use_nodes = True
        if material.node_tree is None:
            from ..engine.errors import BakeError
            raise BakeError(f"Material '{material.name}' has no node tree; open it in the "
                            "Shader Editor once and bake again")
        created = [n for n in material.node_tree.nodes.keys() if n not in before]
        # Without nodes Blender rendered the viewport colour; keep showing that albedo.
        for name in created:
            node = material.node_tree.nodes[name]
            if node.bl_idname in _SHADERS_WITH_COLOUR:
                node.inputs[_SHADERS_WITH_COLOUR[node.bl_idname]].default_value = \
                    tuple(material.diffuse_color)
    tree = material.node_tree

    output = _find_output(tree)
    original = None
    if output is not None:
        surface = output.inputs["Surface"]
        original = surface.links[0].from_socket if surface.is_linked else None
        x0, y0 = output.location.x, output.location.y - 450.0
    else:
        x0, y0 = 300.0, -450.0

    frame = tree.nodes.new("NodeFrame")
    frame.name = FRAME_NAME
    frame.label = FRAME_NAME
    frame[_MARK] = True
    frame[_ORIG_USE_NODES] = use_nodes_before
    frame[_ORIG_CREATED] = created
    frame[_UV_MAP] = uv_map
    frame.select = False
    if output is None:
        output = _new(tree, None, "ShaderNodeOutputMaterial", "Output", (x0 + 200.0, y0 + 450.0))
        original = None
    frame[_ORIG_OUTPUT] = output.name

    n = len(lightmaps)
    uv = _new(tree, frame, "ShaderNodeUVMap", "UV Map", (x0 - 1400.0, y0))
    uv.uv_map = uv_map
    textures = []
    for k, image in enumerate(lightmaps):
        tex = _new(tree, frame, "ShaderNodeTexImage", f"Lightmap {k:03d}",
                   (x0 - 1200.0, y0 - 280.0 * k), label=f"Lightmap {k}")
        tex.image = image
        tex.interpolation = "Linear"
        tex.extension = "EXTEND"   # no wrap: a chart at the atlas edge must not sample the opposite edge
        tree.links.new(uv.outputs["UV"], tex.inputs["Vector"])
        textures.append(tex)

    colour = textures[0].outputs["Color"]
    if n > 1:
        index = _new(tree, frame, "ShaderNodeAttribute", "Index", (x0 - 1400.0, y0 - 300.0))
        index.attribute_type = "OBJECT"
        index.attribute_name = INDEX_PROPERTY
        for k in range(1, n):
            cmp = _new(tree, frame, "ShaderNodeMath", f"Select {k:03d}",
                       (x0 - 900.0, y0 - 280.0 * k))
            cmp.operation = "COMPARE"
            tree.links.new(index.outputs["Fac"], cmp.inputs[0])
            cmp.inputs[1].default_value = float(k)
            cmp.inputs[2].default_value = 0.5   # indices are integers: +-0.5 selects exactly one
            mix = _new(tree, frame, "ShaderNodeMix", f"Switch {k:03d}",
                       (x0 - 700.0, y0 - 280.0 * k))
            mix.data_type = "RGBA"
            mix.blend_type = "MIX"
            mix.clamp_factor = True
            mix.clamp_result = False   # lightmaps are HDR
            tree.links.new(cmp.outputs["Value"], _by_id(mix.inputs, "Factor_Float"))
            tree.links.new(colour, _by_id(mix.inputs, "A_Color"))
            tree.links.new(textures[k].outputs["Color"], _by_id(mix.inputs, "B_Color"))
            colour = _by_id(mix.outputs, "Result_Color")

    # Vector Math multiply: exact and unclamped (HDR lightmap x albedo), alpha dropped.
    mul = _new(tree, frame, "ShaderNodeVectorMath", "Multiply", (x0 - 450.0, y0),
               label="Lightmap x Base Color")
    mul.operation = "MULTIPLY"
    tree.links.new(colour, mul.inputs[0])
    emission = _new(tree, frame, "ShaderNodeEmission", "Emission", (x0 - 250.0, y0))
    emission.inputs["Strength"].default_value = 1.0
    tree.links.new(mul.outputs["Vector"], emission.inputs["Color"])
    # The baked light is seen, never re-emitted: camera rays only. Otherwise Cycles (and
    # Eevee's ray tracing) would light the scene with the lightmap a second time.
    path = _new(tree, frame, "ShaderNodeLightPath", "Light Path", (x0 - 450.0, y0 + 250.0))
    tree.links.new(path.outputs["Is Camera Ray"], emission.inputs["Strength"])
    add = _new(tree, frame, "ShaderNodeAddShader", "Add", (x0 - 50.0, y0))
    if original is not None:
        tree.links.new(original, add.inputs[0])
    tree.links.new(emission.outputs["Emission"], add.inputs[1])
    tree.links.new(add.outputs["Shader"], output.inputs["Surface"])
    _wire_base_colour(material, tree, mul, view)
    _wire_opacity(tree)


def _wire_opacity(tree):
    """A Principled BSDF with an Alpha (a cutout): the lightmap's emission is masked by
    the same alpha (an Opacity multiply of ours between Is Camera Ray and the
    Emission's Strength), or it would glow in the holes. Without one, Is Camera Ray
    feeds the Strength as before."""
    emission, path = _ours_named(tree, "Emission"), _ours_named(tree, "Light Path")
    old = _ours_named(tree, "Opacity")
    if old is not None:
        tree.nodes.remove(old)
    if emission is None or path is None:
        return
    strength = emission.inputs["Strength"]
    add = _add_shader(tree)
    shader = _source_skipping_reroutes(add.inputs[0]) if add is not None else None
    alpha = shader.node.inputs.get("Alpha") if shader is not None and \
        shader.node.bl_idname == "ShaderNodeBsdfPrincipled" else None
    source = _source_skipping_reroutes(alpha) if alpha is not None else None
    if alpha is None or (source is None and alpha.default_value >= 1.0):
        tree.links.new(path.outputs["Is Camera Ray"], strength)
        return
    mask = _new(tree, _frame(tree), "ShaderNodeMath", "Opacity",
                (emission.location.x - 200.0, emission.location.y + 250.0),
                label="Lightmap x Alpha")
    mask.operation = "MULTIPLY"
    tree.links.new(path.outputs["Is Camera Ray"], mask.inputs[0])
    if source is not None:
        tree.links.new(source, mask.inputs[1])
    else:
        mask.inputs[1].default_value = alpha.default_value
    tree.links.new(mask.outputs["Value"], strength)


def _wire_base_colour(material, tree, mul, view=False):
    """Feed the multiply's second input from the original shader's base colour (1 for
    a specular 'VIEW' lightmap, which has the material's colour in it)."""
    target = mul.inputs[1]
    for link in list(target.links):
        tree.links.remove(link)
    mul.label = "Lightmap (View: BRDF applied)" if view else "Lightmap x Base Color"
    if view:
        target.default_value = (1.0, 1.0, 1.0)
        return
    for node in [n for n in _our_nodes(tree) if n.name.startswith(_PREFIX + _COLOUR)]:
        tree.nodes.remove(node)  # a mixed surface's colour nodes of an earlier bake
    add = _add_shader(tree)
    shader_out = _source_skipping_reroutes(add.inputs[0]) if add is not None else None
    socket_name = _SHADERS_WITH_COLOUR.get(shader_out.node.bl_idname) if shader_out else None
    if socket_name is not None:
        base = shader_out.node.inputs[socket_name]
        if base.is_linked:
            tree.links.new(base.links[0].from_socket, target)
            return
        rgb = tuple(base.default_value)[:3]
    elif shader_out is not None and shader_out.node.type in ("MIX_SHADER", "ADD_SHADER"):
        rgb = _mixed_colour(tree, shader_out.node, mul, target)
        if rgb is None:
            return
    else:
        rgb = tuple(material.diffuse_color)[:3]
    target.default_value = rgb


def _mixed_colour(tree, shader, mul, target):
    """A Mix or Add Shader's diffuse colour for the multiply: Mix (colour) nodes of
    ours, named _COLOUR..., that mix its shaders' colours as its factor mixes the shaders
    (albedo_nodes.surface_recipe, the same colour the photons bounce). Links ``target``
    and returns None, or returns the constant colour."""
    from . import albedo_nodes
    frame = _frame(tree)
    count = [0]

    def new_node(idname):
        count[0] += 1
        return _new(tree, frame, idname, f"{_COLOUR} {count[0]:03d}",
                    (mul.location.x - 200.0 * count[0], mul.location.y - 300.0))

    out, rgb = albedo_nodes.build_recipe(tree, albedo_nodes.surface_recipe(shader, []),
                                         new_node)
    if out is None:
        return rgb
    tree.links.new(out, target)
    return None


def original_surface_shader(material):
    """The shader node the material renders besides the lightmap: the one linked to the
    active output's Surface, looking behind the add-on's Add Shader after a bake (so a
    second bake analyses the user's shader, not ours). None when there is none."""
    tree = material.node_tree if material is not None else None
    if tree is None:
        return None
    add = _add_shader(tree)
    if add is not None:
        return add.inputs[0].links[0].from_node if add.inputs[0].is_linked else None
    output = _find_output(tree)
    if output is None or not output.inputs["Surface"].is_linked:
        return None
    return output.inputs["Surface"].links[0].from_node


def analysed_surface_shader(material):
    """``original_surface_shader`` as the bake reads it: a node group on the Surface (an
    asset library's material wrapped in a group) is looked into, down to the shader
    node that feeds the group's output (GroupedShader: its inputs that the group's own
    Group Input feeds are the group node's inputs outside, as Cycles evaluates them).
    The node itself where it is no group; None where there is no shader."""
    node = original_surface_shader(material)
    if node is None or node.type != "GROUP":
        return node
    tree = material.node_tree
    add = _add_shader(tree)
    surface = add.inputs[0] if add is not None else _find_output(tree).inputs["Surface"]
    out = _source_skipping_reroutes(surface, muted=True)
    groups = ()
    while out is not None and out.node.type == "GROUP" and out.node.node_tree is not None \
            and len(groups) < 32:
        inner = [n for n in out.node.node_tree.nodes if n.type == "GROUP_OUTPUT"]
        output = next((n for n in inner if n.is_active_output), inner[0] if inner else None)
        socket = next((s for s in output.inputs if s.identifier == out.identifier), None) \
            if output is not None else None
        if socket is None:
            return node
        groups += (out.node,)
        out = _source_skipping_reroutes(socket, muted=True)
        if out is not None and out.node.type == "GROUP_INPUT":
            return node  # a shader handed in from outside: the group is read as a node
    if out is None:
        return None
    return GroupedShader(out.node, groups)


class GroupedSocket:
    """An input socket inside node groups (``groups``: the group nodes entered to reach
    it, outermost first): a bpy socket in every other respect."""

    def __init__(self, socket, groups):
        self._socket = socket
        self.groups = groups

    def __getattr__(self, name):
        return getattr(self._socket, name)

    @property
    def socket(self):
        return self._socket


def group_resolved(socket, groups):
    """The input that really feeds ``socket`` inside ``groups``: where the group's Group
    Input feeds it, the group node's own input outside (outwards through nested
    groups); a GroupedSocket where it stays inside a group, the socket itself at the
    material's level."""
    while groups:
        source = _source_skipping_reroutes(socket, muted=True)
        if source is None or source.node.type != "GROUP_INPUT":
            break
        outer = groups[-1]
        found = next((s for s in outer.inputs if s.identifier == source.identifier), None)
        if found is None:  # (an interface out of step with its node): the socket inside
            break
        socket, groups = found, groups[:-1]
    return GroupedSocket(socket, groups) if groups else socket


class _GroupedInputs:
    def __init__(self, inputs, groups):
        self._inputs, self._groups = inputs, groups

    def __getitem__(self, key):
        socket = self._inputs[key]
        return group_resolved(socket, self._groups)

    def get(self, key, default=None):
        socket = self._inputs.get(key)
        return default if socket is None else group_resolved(socket, self._groups)

    def __iter__(self):
        return (group_resolved(s, self._groups) for s in self._inputs)

    def __len__(self):
        return len(self._inputs)


class GroupedShader:
    """A shader node inside node groups, as the material renders it
    (``analysed_surface_shader``): its ``inputs`` resolved through the groups
    (``group_resolved``); a bpy node in every other respect."""

    def __init__(self, node, groups):
        self._node = node
        self.groups = groups
        self.inputs = _GroupedInputs(node.inputs, groups)

    def __getattr__(self, name):
        return getattr(self._node, name)


def set_object_lightmap_index(ob, k):
    """Which of its material's lightmaps object ``ob`` shows (read by the Attribute node)."""
    ob[INDEX_PROPERTY] = int(k)


# ---------------------------------------------------------------------------- remove
def remove_lightmap_nodes(material):
    """Remove every node the add-on added, re-link the original surface shader (whatever
    now feeds the Add Shader's first input) to the output, and restore ``use_nodes``.
    A material the add-on never touched is left alone. Returns True if anything was
    removed."""
    tree = material.node_tree
    if tree is None:
        return False
    ours = _our_nodes(tree)
    if not ours:
        return False
    frame = _frame(tree)
    add = _add_shader(tree)
    original = add.inputs[0].links[0].from_socket if add is not None and add.inputs[0].is_linked else None
    if original is not None and _is_ours(original.node):
        original = None
    output_name = frame.get(_ORIG_OUTPUT) if frame is not None else None
    use_nodes_before = bool(frame.get(_ORIG_USE_NODES, True)) if frame is not None else True
    created = list(frame.get(_ORIG_CREATED, [])) if frame is not None else []

    for node in ours:
        tree.nodes.remove(node)
    # Look the output up again by name: if it was ours it is gone now, and a removed
    # node's Python object must not be touched.
    output = tree.nodes.get(output_name) if output_name else None
    if output is not None and original is not None:
        tree.links.new(original, output.inputs["Surface"])
    for name in created:
        node = tree.nodes.get(name)
        if node is not None:
            tree.nodes.remove(node)
    if not use_nodes_before and bpy.app.version < (5, 0, 0):
        material.use_nodes = False
    return True


def clear_object(ob):
    """Remove the index property from ``ob`` and the add-on's nodes from all its
    materials. A material shared with another baked object is cleared too: the nodes
    live in the material, not the object, and Clear promises materials exactly as before."""
    if INDEX_PROPERTY in ob.keys():
        del ob[INDEX_PROPERTY]
    for slot in getattr(ob, "material_slots", ()):
        if slot.material is not None:
            remove_lightmap_nodes(slot.material)


# ---------------------------------------------------------------------------- snapshot
_BASE_NODE_PROPS = set(bpy.types.Node.bl_rna.properties.keys())
_NODE_PROPS = ("name", "label", "width", "hide", "mute", "select",
               "use_custom_color", "show_options", "show_preview", "show_texture")


def _value(v):
    """A comparable, hashable plain value for an RNA property value."""
    if isinstance(v, bpy.types.ID):
        return ("ID", v.name)
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, bpy.types.bpy_struct):
        return ("struct", type(v).__name__)
    try:
        return tuple(_value(x) for x in v)
    except TypeError:
        return repr(v)


def _socket(socket):
    default = _value(socket.default_value) if hasattr(socket, "default_value") else None
    return (socket.identifier, socket.name, socket.bl_idname, default, socket.hide,
            socket.enabled, socket.hide_value)


def _node(node):
    state = {p: _value(getattr(node, p)) for p in _NODE_PROPS}
    state["bl_idname"] = node.bl_idname
    state["location"] = tuple(round(c, 4) for c in node.location)
    if hasattr(node, "location_absolute"):
        state["location_absolute"] = tuple(round(c, 4) for c in node.location_absolute)
    state["color"] = tuple(node.color)
    state["parent"] = node.parent.name if node.parent is not None else None
    for prop in node.bl_rna.properties:
        key = prop.identifier
        if key in _BASE_NODE_PROPS or prop.is_readonly and prop.type != "POINTER":
            continue
        if prop.type == "POINTER" and not isinstance(getattr(node, key), (bpy.types.ID, type(None))):
            continue   # nested structs (image_user, ...) are not edited by the add-on
        state["prop:" + key] = _value(getattr(node, key))
    state["inputs"] = tuple(_socket(s) for s in node.inputs)
    state["outputs"] = tuple(_socket(s) for s in node.outputs)
    state["custom"] = tuple(sorted((k, _value(v)) for k, v in node.items()))
    return state


def snapshot_material(material):
    """Everything about ``material``'s node tree the add-on could change, as plain,
    comparable Python data: use_nodes, each node (type, name, label, location, width,
    parent, flags, own properties, every socket default, custom properties), every link
    (as a set: link order carries no meaning) and the active node."""
    tree = material.node_tree
    snap = {"use_nodes": _uses_nodes(material), "nodes": None, "links": None, "active": None}
    if tree is None:
        return snap
    snap["nodes"] = {n.name: _node(n) for n in tree.nodes}
    snap["links"] = frozenset(
        (l.from_node.name, l.from_socket.identifier, l.to_node.name, l.to_socket.identifier,
         l.is_muted) for l in tree.links)
    snap["active"] = tree.nodes.active.name if tree.nodes.active is not None else None
    return snap


def restore_material(material, snapshot):
    """Roll ``material`` back to ``snapshot`` as far as the add-on's nodes go: remove
    them, and if the snapshot had them (an earlier bake), wire the same images again.
    User edits made between the snapshot and now are not undone."""
    remove_lightmap_nodes(material)
    nodes = snapshot.get("nodes") or {}
    frames = [dict(state["custom"]) for state in nodes.values()
              if state["bl_idname"] == "NodeFrame" and dict(state["custom"]).get(_MARK)]
    if not frames:
        return
    custom = frames[0]
    uv_map = custom.get(_UV_MAP, "")
    textures = sorted((name, state) for name, state in nodes.items()
                      if state["bl_idname"] == "ShaderNodeTexImage" and dict(state["custom"]).get(_MARK))
    images = []
    for _, state in textures:
        ref = state.get("prop:image")
        images.append(bpy.data.images.get(ref[1]) if ref else None)
    if images and all(image is not None for image in images):
        ensure_lightmap_nodes(material, uv_map, images)
