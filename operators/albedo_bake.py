"""Blender adapter: base colours the albedo graph cannot follow (procedural textures,
Mapping, Object attributes...), evaluated by Cycles itself.

For the meshes whose materials have such a colour, Cycles bakes the colour's own graph
(the colour socket's source, or the mix of a Mix Shader's colours, through a temporary
Emission shader on the material's output, bake type EMIT:
the colour as the node tree computes it, no BSDF weighting) into one temporary image,
through a temporary UV layer that gives each polygon of those materials a cell of its
own (the polygon projected on its plane, stretched to fill the cell). The tracer then
samples that image at each photon hit, as it samples an image texture (the layer goes
through the modifiers as any UV layer does, so every evaluated triangle finds its
place in it). Everything is put back: the links, the nodes, the
UV layer, the image, the render engine and its settings; a failure on the way keeps the
socket's own colour and says why."""
import math
import time

import bpy
import numpy as np


UV_NAME = "photon_gather_albedo"
IMAGE_NAME = "photon_gather_albedo"
CELL_MAX = 64          # texels per cell side, at most
CELL_MIN = 4           # ... and at least: below it a polygon's colour is a few samples
TEXEL_BUDGET = 4_000_000  # texels of the temporary image at most (a 2048² image)
CELL_TARGET = 32       # ... and at first this many a cell side (a small mesh: a small image)
MIN_TEXELS = 256 * 256
SAMPLES = 4            # Cycles samples per texel (the colour's own pattern inside it)
# Shading normals (the 'normal' kind) vary within a polygon where colours mostly do not
# (a Bump node on a wall): larger cells.
NORMAL_CELL_TARGET = 256
NORMAL_CELL_MAX = 256
NORMAL_SAMPLES = 4



class _Pending:
    """A material whose colour ('albedo') or emission ('emission') the graph could not
    follow, and the warning to give if Cycles cannot evaluate it either. Its colour is
    found again when it is baked (the surface shader's albedo_nodes.surface_recipe); an
    emission is the material's own EMIT pass."""

    def __init__(self, material, warning, kind="albedo", socket=None, invert=False):
        self.material = material
        self.warning = warning
        self.kind = kind
        # 'opacity': the alpha-like input (found again by node name and identifier) and
        # whether it is the transparent share (a Mix factor towards a Transparent BSDF).
        self.node = socket.node.name if socket is not None else None
        self.socket = socket.identifier if socket is not None else None
        self.invert = invert


def pending(material, warning, kind="albedo", socket=None, invert=False):
    return _Pending(material, warning, kind, socket, invert)


def _targets(records, pend):
    """{mesh: [records]} for the plain mesh objects whose triangles use a pending
    material (instances, curves and text keep the socket's colour: they have no mesh
    of their own to unwrap), and the records left out."""
    by_mesh, left = {}, []
    for r in records:
        mats = {int(m) for m in np.unique(r.material)} & set(pend)
        if not mats:
            continue
        ob = r.ob
        if ob is None or ob.type != "MESH" or r.name != ob.name or ob.hide_render:
            left.append(r)  # Cycles bakes no object it does not render
            continue
        by_mesh.setdefault(ob.data, []).append(r)
    return by_mesh, left


def bake_pending(context, records, table, warnings):
    """Give ``records`` (MeshRecords) whose materials are pending in ``table``
    (MaterialTable.pending: index -> _Pending, colours; MaterialTable.pending_emission,
    emissions) their Cycles-baked albedo texture (MeshData.albedo_texture) and emission
    texture (MeshData.emission_texture). Returns the seconds it took (0 when nothing
    was pending)."""
    jobs = [(kind, pend) for kind, pend in (("albedo", table.pending),
                                            ("emission", table.pending_emission),
                                            ("opacity", table.pending_opacity),
                                            ("normal", table.pending_normal))
            if pend]
    if not jobs:
        return 0.0
    start = time.perf_counter()
    for kind, pend in jobs:
        field = kind + "_texture"
        by_mesh, left = _targets(records, pend)
        if by_mesh:
            try:
                _bake(context, by_mesh, table, pend, kind, warnings)
            except Exception as why:  # noqa: BLE001 - whatever fails, the socket's stays
                reason = str(why) if isinstance(why, _Refused) else \
                    f"{type(why).__name__}: {str(why).strip()}"
                what = {"albedo": "base colours", "emission": "emissions",
                        "opacity": "transparencies", "normal": "shading normals"}[kind]
                warnings.add(f"The {what} Cycles was to evaluate could not be baked: "
                             f"{reason}")
                for rs in by_mesh.values():
                    for r in rs:
                        setattr(r, field, None)
        for r in left + [r for rs in by_mesh.values() for r in rs
                         if getattr(r, field) is None]:
            for m in {int(m) for m in np.unique(r.material)} & set(pend):
                warnings.add(pend[m].warning)
        if kind == "normal":
            _normal_maps(records, table, pend)
    return time.perf_counter() - start


class _Refused(Exception):
    pass


def _bake(context, by_mesh, table, pend, kind, warnings):
    meshes = [m for m in by_mesh if len(m.uv_layers) < 8 and not m.library]
    if not meshes:
        raise _Refused("the meshes cannot take another UV layer (Blender allows 8)")
    full = sorted(m.name for m in by_mesh if m not in meshes)
    if full:
        warnings.add(f"Mesh(es) {', '.join(repr(n) for n in full)} cannot take another UV "
                     "layer (Blender allows 8): Cycles cannot evaluate their base colours")
    cells = {}  # mesh -> (polygon indices in cells, cell numbers)
    total = 1  # cell 0: every polygon that is not baked
    for mesh in meshes:
        slots = _slot_materials(by_mesh[mesh][0].ob)
        index = np.empty(len(mesh.polygons), np.int32)
        mesh.polygons.foreach_get("material_index", index)
        wanted = np.array([table.index_of(m) in pend for m in slots] or [False])
        polys = np.flatnonzero(wanted[np.clip(index, 0, len(wanted) - 1)])
        cells[mesh] = (polys, total + np.arange(len(polys)))
        total += len(polys)
    side = math.ceil(math.sqrt(total))
    target, most = (NORMAL_CELL_TARGET, NORMAL_CELL_MAX) if kind == "normal" else \
        (CELL_TARGET, CELL_MAX)
    budget = min(TEXEL_BUDGET, max(MIN_TEXELS, total * target ** 2))
    cell = min(most, int(math.sqrt(budget) // side))
    if cell < CELL_MIN:
        raise _Refused(f"{total - 1:,} polygons use them, more than "
                       f"{(int(math.sqrt(TEXEL_BUDGET)) // CELL_MIN) ** 2:,}")
    size = side * cell
    state = _State(context)
    try:
        for mesh in meshes:
            # a NORMAL bake's tangent space is the active UV layer's: the cells' here
            state.add_uv_layer(mesh, _cell_uvs(mesh, *cells[mesh], side, cell),
                               make_active=kind == "normal")
        materials = {slot.material for mesh in meshes for r in by_mesh[mesh]
                     for slot in r.ob.material_slots if slot.material is not None}
        image = state.image(size)
        for mat in materials:
            state.prepare_material(mat, image, None if kind == "normal" else
                                   _recipe(mat, pend.get(table.index_of(mat)), kind))
        # Cycles' EMIT bake reads a Light Path node as a camera ray would; the light a
        # baked surface receives reads what a diffuse ray does.
        from .albedo_nodes import SURFACE_LIGHT_PATH, LightPathConstants
        with LightPathConstants([m.node_tree for m in materials], SURFACE_LIGHT_PATH):
            pixels = state.bake([by_mesh[mesh][0].ob for mesh in meshes], image, size,
                                upper=None if kind == "emission" else 1.0,
                                bake_type="NORMAL" if kind == "normal" else "EMIT",
                                samples=NORMAL_SAMPLES if kind == "normal" else None)
        if kind == "opacity":  # Cycles' colour-to-float: the luminance
            pixels = np.ascontiguousarray(
                np.clip(pixels @ np.array([0.2126, 0.7152, 0.0722]), 0.0, 1.0), np.float32)
        context.view_layer.update()
        depsgraph = context.evaluated_depsgraph_get()
        for mesh in meshes:
            for r in by_mesh[mesh]:
                _assign(r, depsgraph, pixels, pend, kind)
    finally:
        state.restore()


def _recipe(mat, pend, kind):
    """What the temporary Emission shows for ``mat`` (an albedo_nodes recipe), or None
    where the material bakes its own emission: a pending colour, the colour of the
    surface the photons meet; a pending opacity, its alpha-like input (1 minus it where
    it is the transparent share)."""
    from . import albedo_nodes
    from .material import analysed_surface_shader
    if pend is None or kind == "emission":
        return None
    if kind == "albedo":
        shader = analysed_surface_shader(mat)
        if shader is None:
            raise _Refused(f"material '{mat.name}' changed while it was read")
        return albedo_nodes.surface_recipe(albedo_nodes.opaque_surface(shader), [])
    node = mat.node_tree.nodes.get(pend.node) if mat.node_tree is not None else None
    socket = next((s for s in node.inputs if s.identifier == pend.socket), None) \
        if node is not None else None
    if socket is None:
        raise _Refused(f"material '{mat.name}' changed while it was read")
    return ("one_minus", ("socket", socket)) if pend.invert else ("socket", socket)


def _slot_materials(ob):
    return [getattr(s.material, "original", s.material) for s in ob.material_slots]


def _cell_uvs(mesh, polys, numbers, side, cell=CELL_MAX):
    """(L, 2) loop UVs: polygon ``polys[i]`` projected on its own plane and stretched
    over cell ``numbers[i]`` of a side x side grid of ``cell``-texel cells, a texel in
    from the cell's edges; every other loop at cell 0's centre. Vectorised per polygon
    size (triangles, quads, ...)."""
    n_loops = len(mesh.loops)
    uv = np.full((n_loops, 2), 0.5 / side, np.float32)
    if not len(polys):
        return uv
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3).astype(np.float64)
    loop_vert = np.empty(n_loops, np.int32)
    mesh.loops.foreach_get("vertex_index", loop_vert)
    start = np.empty(len(mesh.polygons), np.int32)
    total = np.empty(len(mesh.polygons), np.int32)
    normal = np.empty(len(mesh.polygons) * 3, np.float32)
    mesh.polygons.foreach_get("loop_start", start)
    mesh.polygons.foreach_get("loop_total", total)
    mesh.polygons.foreach_get("normal", normal)
    normal = normal.reshape(-1, 3).astype(np.float64)
    polys, numbers = np.asarray(polys), np.asarray(numbers)
    margin = min(0.25, 1.0 / cell)  # of a cell: one texel
    for k in np.unique(total[polys]):
        sel = total[polys] == k
        p, number = polys[sel], numbers[sel]
        loops = start[p][:, None] + np.arange(k)[None, :]          # (m, k)
        pts = co[loop_vert[loops]]                                   # (m, k, 3)
        n = normal[p]
        axis = np.eye(3)[np.argmin(np.abs(n), axis=1)]
        t = np.cross(n, axis)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-30)
        b = np.cross(n, t)
        rel = pts - pts[:, :1]
        flat = np.stack([np.einsum("mkj,mj->mk", rel, t), np.einsum("mkj,mj->mk", rel, b)], -1)
        lo, span = flat.min(axis=1, keepdims=True), np.ptp(flat, axis=1, keepdims=True)
        local = (flat - lo) / np.where(span > 0, span, 1.0)
        corner = np.stack([number % side, number // side], axis=1)[:, None, :]
        uv[loops] = (corner + margin + local * (1 - 2 * margin)) / side
    return uv


def _normal_maps(records, table, pend):
    """After a 'normal' bake: each pending material whose triangles got a baked normal
    reads it as a tangent-space normal map (MaterialInfo.normal_map: the cells' image,
    strength 1: the bake holds the node tree's own strengths) in the cells' layout,
    whose tangent frames ``_assign`` put in the records' normal_frames."""
    for r in records:
        baked = getattr(r, "normal_texture", None)
        if baked is None:
            continue
        for m in {int(m) for m in np.unique(r.material)} & set(pend):
            table.infos[m].normal_map = (baked[0], UV_NAME, 1.0)


def _normal_frames(record, mesh, uv, tris):
    """record.normal_frames with the rows of ``tris`` in the cells' layout: the corner
    UVs and the world MikkTSpace tangents and bitangent signs of the temporary layer
    (what Cycles' NORMAL bake in tangent space used), from the evaluated ``mesh``."""
    from . import scene_data
    frames = record.normal_frames
    if frames is None:
        frames = np.full((len(record.triangles), 3, 6), np.nan)
    corner = record.loops[tris]
    tri_uv = uv[corner].astype(np.float64)
    frames[tris, :, :2] = tri_uv
    tangents = scene_data.loop_tangents(mesh, UV_NAME, np.array(record.ob.matrix_world))
    if tangents is None:  # faces of more than four corners
        tangent, sign = scene_data._triangle_tangents(
            record.corner_positions[tris], record.corner_normals[tris], tri_uv)
    else:
        tangent, sign = tangents[0][corner], tangents[1][corner]
    frames[tris, :, 2:5] = tangent
    frames[tris, :, 5] = sign
    record.normal_frames = frames


def _assign(record, depsgraph, pixels, pend, kind):
    """record.albedo_texture (or emission_texture, by ``kind``): the baked image and,
    for each triangle of a pending material, its corners in it (the evaluated mesh's
    loops carry the temporary layer through the modifiers), so the tracer samples the
    colour where each photon lands (an emission: each triangle's mean)."""
    ob_eval = record.ob.evaluated_get(depsgraph)
    mesh = ob_eval.to_mesh()
    try:
        layer = mesh.uv_layers.get(UV_NAME)
        if layer is None or len(mesh.loops) != record.n_loops:
            return
        uv = np.empty(len(mesh.loops) * 2, np.float32)
        layer.uv.foreach_get("vector", uv)
        uv = uv.reshape(-1, 2)
        tris = np.flatnonzero(np.isin(record.material, list(pend)))
        if kind == "normal":
            _normal_frames(record, mesh, uv, tris)
    finally:
        ob_eval.to_mesh_clear()
    corners = np.full((len(record.triangles), 3, 2), np.nan, np.float32)
    corners[tris] = uv[record.loops[tris]]
    setattr(record, kind + "_texture", (pixels, corners))


class _State:
    """What the bake changes, and its undoing (``restore``, always called)."""

    def __init__(self, context):
        self.context = context
        self.scene = context.scene
        self.layers = []    # (mesh, active name, render name)
        self.nodes = []     # (tree, node)
        self.links = []     # (tree, output socket, original from-socket or None)
        self.active = []    # (tree, previously active node)
        self.image_ = None
        self.render = None

    def add_uv_layer(self, mesh, uv, make_active=False):
        active = mesh.uv_layers.active.name if mesh.uv_layers.active else None
        render = next((l.name for l in mesh.uv_layers if l.active_render), None)
        layer = mesh.uv_layers.new(name=UV_NAME, do_init=False)
        if layer is None:
            raise _Refused(f"mesh '{mesh.name}' cannot take another UV layer")
        self.layers.append((mesh, layer.name, active, render))
        layer.uv.foreach_set("vector", np.ascontiguousarray(uv, np.float32).reshape(-1))
        if make_active:
            mesh.uv_layers.active = layer
        elif active is not None:
            mesh.uv_layers.active = mesh.uv_layers[active]
        if render is not None:
            mesh.uv_layers[render].active_render = True
        mesh.update()

    def image(self, size):
        self.image_ = bpy.data.images.new(IMAGE_NAME, size, size, alpha=True,
                                          float_buffer=True)
        self.image_.generated_color = (0.0, 0.0, 0.0, 0.0)
        return self.image_

    def prepare_material(self, mat, image, recipe):
        """An active Image Texture node holding ``image`` (where Cycles bakes), and with
        a ``recipe`` (albedo_nodes: a pending colour or opacity) an Emission shader of it
        on the output; without, the material bakes its own emission (a pending
        emission, or cell 0's junk)."""
        from . import albedo_nodes
        from .material import _find_output
        tree = mat.node_tree
        if tree is None or mat.library is not None:
            raise _Refused(f"material '{mat.name}' cannot be edited (linked or without nodes)")
        self.active.append((tree, tree.nodes.active))
        node = tree.nodes.new("ShaderNodeTexImage")
        self.nodes.append((tree, node))
        node.image = image
        tree.nodes.active = node
        if recipe is None:
            # The material's own emission: behind the lightmap nodes of an earlier
            # bake, which would add the old lightmap to it.
            from .material import _add_shader
            add = _add_shader(tree)
            output = _find_output(tree)
            if add is not None and add.inputs[0].is_linked and output is not None:
                surface = output.inputs["Surface"]
                original = surface.links[0].from_socket if surface.is_linked else None
                self.links.append((tree, surface, original))
                tree.links.new(add.inputs[0].links[0].from_socket, surface)
            return
        output = _find_output(tree)
        if output is None:
            raise _Refused(f"material '{mat.name}' changed while it was read")
        emission = tree.nodes.new("ShaderNodeEmission")
        self.nodes.append((tree, emission))
        emission.inputs["Strength"].default_value = 1.0

        def new_node(idname):
            node = tree.nodes.new(idname)
            self.nodes.append((tree, node))
            return node

        colour, rgb = albedo_nodes.build_recipe(tree, recipe, new_node)
        if colour is not None:
            tree.links.new(colour, emission.inputs["Color"])
        else:
            emission.inputs["Color"].default_value = (*rgb, 1.0)
        surface = output.inputs["Surface"]
        original = surface.links[0].from_socket if surface.is_linked else None
        self.links.append((tree, surface, original))
        tree.links.new(emission.outputs[0], surface)

    def bake(self, objects, image, size, upper=1.0, bake_type="EMIT", samples=None):
        scene = self.scene
        cycles = getattr(scene, "cycles", None)
        if cycles is None:
            raise _Refused("the Cycles add-on is not enabled")
        bake = scene.render.bake
        self.render = (scene.render.engine, cycles.samples, cycles.use_denoising,
                       getattr(cycles, "use_adaptive_sampling", False), bake.margin,
                       bake.use_clear, bake.target, bake.use_selected_to_active)
        scene.render.engine = "CYCLES"
        cycles.samples = SAMPLES if samples is None else int(samples)
        cycles.use_denoising = False
        if hasattr(cycles, "use_adaptive_sampling"):
            cycles.use_adaptive_sampling = False
        with self.context.temp_override(active_object=objects[0], object=objects[0],
                                        selected_objects=objects,
                                        selected_editable_objects=objects):
            if not bpy.ops.object.bake.poll():
                raise _Refused("Cycles' bake cannot run here (is an object in Edit Mode?)")
            try:
                extra = dict(normal_space="TANGENT", normal_r="POS_X", normal_g="POS_Y",
                             normal_b="POS_Z") if bake_type == "NORMAL" else {}
                bpy.ops.object.bake(type=bake_type, use_clear=True, margin=2,
                                    uv_layer=UV_NAME, target="IMAGE_TEXTURES",
                                    use_selected_to_active=False, **extra)
            except RuntimeError as error:
                raise _Refused(f"Cycles' bake failed ({str(error).strip()})") from None
        pixels = np.empty(size * size * 4, np.float32)
        image.pixels.foreach_get(pixels)
        rgb = pixels.reshape(size, size, 4)[..., :3]
        return np.ascontiguousarray(
            np.clip(np.nan_to_num(rgb, nan=0.0, posinf=0.0, neginf=0.0), 0.0, upper))

    def restore(self):
        scene = self.scene
        if self.render is not None:
            (scene.render.engine, scene.cycles.samples, scene.cycles.use_denoising,
             adaptive, scene.render.bake.margin, scene.render.bake.use_clear,
             scene.render.bake.target, scene.render.bake.use_selected_to_active) = self.render
            if hasattr(scene.cycles, "use_adaptive_sampling"):
                scene.cycles.use_adaptive_sampling = adaptive
        for tree, surface, original in reversed(self.links):
            for link in list(surface.links):
                tree.links.remove(link)
            if original is not None:
                tree.links.new(original, surface)
        for tree, node in reversed(self.nodes):
            tree.nodes.remove(node)
        for tree, previous in reversed(self.active):
            tree.nodes.active = previous
        if self.image_ is not None:
            bpy.data.images.remove(self.image_)
        for mesh, name, active, render in reversed(self.layers):
            if name in mesh.uv_layers:
                mesh.uv_layers.remove(mesh.uv_layers[name])
            if active is not None and active in mesh.uv_layers:
                mesh.uv_layers.active = mesh.uv_layers[active]
            if render is not None and render in mesh.uv_layers:
                mesh.uv_layers[render].active_render = True
            mesh.update()
        if self.layers:
            self.context.view_layer.update()
