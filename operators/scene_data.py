"""Reads what the bake needs out of Blender into numpy arrays: evaluated world-space
triangles of every visible mesh, their corner normals and UV layers and attributes, the
lights and the World (what materials and light nodes say: operators/shaders.py). Bulk
data crosses with ``foreach_get``."""
from dataclasses import dataclass

import bpy
import numpy as np

from ..engine.bake_run import MeshData
from ..engine.errors import BakeError
from ..engine import ies as ies_mod
from .shaders import _linear_rgb, light_node_factor


@dataclass
class MeshRecord(MeshData):
    """One evaluated mesh object (the engine's ``MeshData``) and what the adapter needs
    to write its results back: the object, and the evaluated mesh's loop and polygon
    counts (where they differ from the base mesh's, its modifiers change the topology
    and a generated UV layer is packed on the base mesh: pipeline.BakeJob._build_uvs)."""
    ob: object = None
    n_loops: int = 0
    n_polygons: int = 0
    # Where Cycles evaluated the material's shading normal (albedo_bake's 'normal'
    # kind): (image (h, w, 3), (T, 3, 2) corner UVs); the engine reads it through
    # ``normal_frames`` (the tangent frames of that layout) and MaterialInfo.normal_map.
    normal_texture: tuple = None


# Blender stores an infinite coordinate as FLT_MAX (3.4e38), which is finite: the bake
# then ran with a 1e38 m scene radius (offsets and areas overflowing float32) and gave a
# silently wrong lightmap. Anything beyond this bound is treated as infinite; 1e18 m
# keeps triangle areas (~1e36 m^2) inside float32 (stability suite, geometry).
MAX_COORDINATE = 1e18


def _finite_or_raise(name, array):
    if not np.all(np.isfinite(array)) or np.abs(array).max(initial=0.0) > MAX_COORDINATE:
        raise BakeError(f"Object '{name}' has NaN or infinite vertex coordinates (or beyond "
                        f"{MAX_COORDINATE:g} m); fix the mesh (or its modifiers) before baking")


def _triangle_tangents(corners, corner_normals, uv):
    """(T, 3, 3) world tangents and (T, 3) bitangent signs per triangle corner from each
    triangle's own positions (T, 3, 3) and UVs (T, 3, 2), made orthogonal to the corner
    normals: where Mesh.calc_tangents refuses (faces of more than four corners), the
    tangent frame MikkTSpace gives a flat-mapped face, without its smoothing across
    faces. Degenerate UVs give no tangent (the smooth normal is kept)."""
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    d1, d2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = np.abs(det) > 1e-20
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    t = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * inv
    b = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * inv
    n = corner_normals
    tc = t[:, None, :] - n * np.einsum("tk,tck->tc", t, n)[..., None]
    length = np.linalg.norm(tc, axis=2, keepdims=True)
    tc = np.divide(tc, length, out=np.zeros_like(tc), where=length > 0)
    sign = np.where(np.einsum("tck,tk->tc", np.cross(n, tc), b) < 0, -1.0, 1.0)
    return tc, sign


def _normal_frames(mesh, matrix, materials, tri_m, loops, uv_layers, corners, corner_normals):
    """MeshData.normal_frames: per corner of the triangles whose material has a normal
    map (MaterialInfo.normal_map) its UV (from ``uv_layers``, the loop UVs already read,
    '' the render layer) and the world MikkTSpace tangent and bitangent sign of that UV
    map (Mesh.calc_tangents, what Cycles' normal map node uses; a mesh with faces of
    more than four corners, which it refuses, ``_triangle_tangents`` from the world
    ``corners`` and ``corner_normals``); None where no material of the mesh has one."""
    infos = getattr(materials, "infos", None) or []
    wanted = {}
    for m in np.unique(tri_m):
        spec = getattr(infos[int(m)], "normal_map", None) if 0 <= m < len(infos) else None
        if spec is not None:
            wanted.setdefault(spec[1], []).append(int(m))
    if not wanted:
        return None
    frames = np.full(loops.shape + (6,), np.nan)
    render = next((l.name for l in mesh.uv_layers if l.active_render), None)
    for uv_name, mats in wanted.items():
        layer_name = uv_name or render
        uv = uv_layers.get(uv_name)
        if layer_name is None or uv is None:
            continue  # no such layer: the smooth normal (Cycles has no tangent either)
        # (calc_tangents reallocates the mesh's layers: a UV layer reference taken
        # before it reads freed memory after it, so the UVs come from uv_layers)
        rows = np.isin(tri_m, mats)
        corner = loops[rows]
        tri_uv = np.asarray(uv, np.float64).reshape(-1, 2)[corner]
        frames[rows, :, :2] = tri_uv
        tangents = loop_tangents(mesh, layer_name, matrix)
        if tangents is None:  # faces of more than four corners
            tangent, sign = _triangle_tangents(corners[rows], corner_normals[rows], tri_uv)
            frames[rows, :, 2:5] = tangent
            frames[rows, :, 5] = sign
            continue
        frames[rows, :, 2:5] = tangents[0][corner]
        frames[rows, :, 5] = tangents[1][corner]
    return frames if np.isfinite(frames[:, 0, 0]).any() else None


def loop_tangents(mesh, layer_name, matrix):
    """(world unit tangents (L, 3), bitangent signs (L,)) per loop of ``mesh``: the
    MikkTSpace frame of UV layer ``layer_name`` (Mesh.calc_tangents), turned into world
    space by ``matrix`` (a mirroring matrix flips the signs); None where calc_tangents
    refuses (faces of more than four corners). It reallocates the mesh's layers: take
    no layer reference across it."""
    try:
        mesh.calc_tangents(uvmap=layer_name)
    except RuntimeError:
        return None
    n_loops = len(mesh.loops)
    tangent = np.empty(n_loops * 3, np.float32)
    mesh.loops.foreach_get("tangent", tangent)
    sign = np.empty(n_loops, np.float32)
    mesh.loops.foreach_get("bitangent_sign", sign)
    world = tangent.reshape(-1, 3).astype(np.float64) @ np.asarray(matrix)[:3, :3].T
    length = np.linalg.norm(world, axis=1, keepdims=True)
    world = np.divide(world, length, out=np.zeros_like(world), where=length > 0)
    if np.linalg.det(np.asarray(matrix)[:3, :3]) < 0:
        sign = -sign  # mirrored: the bitangent turns with the winding
    return world, sign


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
    linking = getattr(ob, "light_linking", None)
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
    frames = _normal_frames(mesh, matrix, materials, tri_m, loops, uv_layers,
                            positions[triangles], cn[loops]) if materials is not None else None
    return MeshRecord(ob=ob, name=name, positions=positions, triangles=triangles,
                      loops=loops, corner_normals=cn[loops], material=tri_m,
                      normal_frames=frames,
                      n_loops=n_loops, n_polygons=len(mesh.polygons),
                      uv_layers=uv_layers, mesh_key=mesh_key, object_name=ob.name,
                      receivers=_link_spec(getattr(linking, "receiver_collection", None)),
                      blockers=_link_spec(getattr(linking, "blocker_collection", None)),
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


def _link_spec(collection):
    """A light linking collection as lights.Light's (included object names or None,
    excluded names): its objects and, recursively, its child collections' objects, each
    with the Include / Exclude state of the entry that brings it in (an object's own
    entry over its collection's); None without a collection."""
    if collection is None:
        return None
    state = {}

    def walk(col, inherited, seen):
        if col.name_full in seen:
            return
        seen = seen | {col.name_full}
        for ob, entry in zip(col.objects, col.collection_objects):
            own = entry.light_linking.link_state if inherited is None else inherited
            state.setdefault(ob.name, own)
        for child, entry in zip(col.children, col.collection_children):
            walk(child, entry.light_linking.link_state if inherited is None else inherited,
                 seen)

    walk(collection, None, frozenset())
    include = tuple(sorted(n for n, v in state.items() if v == "INCLUDE"))
    exclude = tuple(sorted(n for n, v in state.items() if v == "EXCLUDE"))
    return (include or None, exclude)


def _light_color(light):
    color = np.array(light.color[:3], dtype=np.float64)
    if getattr(light, "use_temperature", False):
        color = color * np.array(light.temperature_color[:3])
    color = color * 2.0 ** getattr(light, "exposure", 0.0)
    color = color * getattr(light, "diffuse_factor", 1.0)
    return color


def is_portal(light):
    """A Cycles light portal (an area light with ``cycles.is_portal``, Blender 4.x and
    5.0): it emits nothing in Cycles, it only shows where the sky comes in."""
    cycles = getattr(light, "cycles", None)
    return light.type == "AREA" and bool(getattr(cycles, "is_portal", False))


def read_lights(view_layer, warnings, portals=False):
    """Every visible light as the engine's ``lights.Light``: the view layer's light
    objects, then the lights Cycles renders inside instances (a lamp asset's collection
    instanced by an Empty, particle and Geometry Nodes instances of a light object),
    named "instancer/light" ("#2", "#3"... for more instances of one), in the
    depsgraph's order; light portals are left out (they emit nothing), or with
    ``portals`` only they are read."""
    result = []
    for ob in view_layer.objects:
        if ob.type != "LIGHT" or not ob.visible_get():
            continue
        if is_portal(ob.data) != bool(portals):
            continue
        result.append(_light(ob, ob, ob.name, np.array(ob.matrix_world, dtype=np.float64),
                             warnings))
    depsgraph = getattr(view_layer, "depsgraph", None)
    counts = {}
    for inst in (depsgraph.object_instances if depsgraph is not None else ()):
        obj = inst.object
        if not inst.is_instance or obj.type != "LIGHT" or is_portal(obj.data) != bool(portals):
            continue
        original = obj.original
        parent = inst.parent.original if inst.parent is not None else None
        name = original.name if parent is None else f"{parent.name}/{original.name}"
        counts[name] = counts.get(name, 0) + 1
        if counts[name] > 1:
            name = f"{name}#{counts[name]}"
        result.append(_light(obj, original, name,
                             np.array(inst.matrix_world, dtype=np.float64), warnings))
    return result


def _light(ob, original, name, matrix, warnings):
    """``read_lights``' Light of the light object ``ob`` (evaluated or not; its data
    read from it) placed at ``matrix``; ``original``: the object whose visibility and
    light linking Cycles follows; ``name``: the Light's name."""
    from ..engine.lights import Light

    light = ob.data
    linking = getattr(original, "light_linking", None)
    scale = np.linalg.norm(matrix[:3, :3], axis=0)
    rotation = matrix.copy()
    rotation[:3, :3] = matrix[:3, :3] / np.where(scale > 0, scale, 1.0)
    factor, profile = light_node_factor(name, light, warnings)
    power = _light_color(light) * light.energy * factor
    if not getattr(original, "visible_diffuse", True):
        # Cycles: such a light lights no diffuse surface (direct and indirect light
        # of a diffuse bake both 0, measured): it only shows in glossy reflections.
        if power.max() > 0:
            warnings.add(f"Light '{name}' is invisible to diffuse rays (Object > "
                         "Visibility), so it lights no diffuse surface in Cycles: it is "
                         "left out of the lightmaps")
        power = power * 0.0
    if profile is not None and light.type == "SUN":
        # A sun has one direction, its axis (the profile's nadir in its frame).
        warnings.add(f"Light '{name}': an IES profile on a sun scales it by the "
                     "profile's value along its axis")
        power = power * float(ies_mod.evaluate(profile, np.array([[0.0, 0.0, -1.0]]))[0])
        profile = None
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
        warnings.add(f"Light '{name}': square spot cone is baked as a round cone")
    return Light(
        name=name, kind=light.type,
        color_power=tuple(float(v) for v in power),
        matrix_world=tuple(float(v) for v in rotation.reshape(-1)),
        radius=float(getattr(light, "shadow_soft_size", 0.0)) if light.type in ("POINT", "SPOT") else 0.0,
        spot_size=float(getattr(light, "spot_size", 0.0)),
        spot_blend=float(getattr(light, "spot_blend", 0.0)),
        shape=shape, size=float(size), size_y=float(size_y),
        angle=float(getattr(light, "angle", 0.0)),
        spread=float(light.spread) if light.type == "AREA" else np.pi,
        soft_falloff=bool(getattr(light, "use_soft_falloff", True))
        if light.type in ("POINT", "SPOT") else False,
        shadow=bool(getattr(light, "use_shadow", True)),
        profile=profile,
        receivers=_link_spec(getattr(linking, "receiver_collection", None)),
        blockers=_link_spec(getattr(linking, "blocker_collection", None)))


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


# What a World's Light Path node reads for the light it sends to a diffuse surface, as
# Cycles evaluates it in a bake (measured in Cycles 5.0, DIRECT bake of a floor under a
# World mixed by each output: tests/test_world_light.py): the equirectangular map is
# rendered through a camera, where Is Camera Ray would be 1, Is Diffuse Ray 0 and the
# depths 0, so those outputs read these constants while the map is rendered. Ray Length
# is FLT_MAX in both and stays linked.
WORLD_LIGHT_PATH = {
    "Is Camera Ray": 0.0, "Is Shadow Ray": 0.0, "Is Diffuse Ray": 1.0, "Is Glossy Ray": 0.0,
    "Is Singular Ray": 0.0, "Is Reflection Ray": 1.0, "Is Transmission Ray": 0.0,
    "Is Volume Scatter Ray": 0.0, "Ray Depth": 2.0, "Diffuse Depth": 1.0,
    "Glossy Depth": 0.0, "Transparent Depth": 0.0, "Transmission Depth": 0.0,
}
# Outputs whose value Cycles changes with the bounce the light arrives by: the map holds
# the direct light's (warned).
WORLD_LIGHT_PATH_BY_BOUNCE = ("Ray Depth", "Diffuse Depth")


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
        from .albedo_nodes import LightPathConstants
        with LightPathConstants([world.node_tree], WORLD_LIGHT_PATH,
                                WORLD_LIGHT_PATH_BY_BOUNCE) as light_path:
            env = EnvMap(render_world_map(world))
        if light_path.used:
            warnings.add(f"World '{world.name}': its Light Path node's "
                         f"{' and '.join(light_path.used)} were read as for the light "
                         "that reaches a surface directly (Cycles gives the light that "
                         "arrives by a bounce another value)")
        warnings.add(f"World '{world.name}': its light was evaluated by Cycles into a "
                     f"{WORLD_MAP_SIZE[0]} x {WORLD_MAP_SIZE[1]} equirectangular map "
                     "(a Sky Texture or a node tree other than a colour or an "
                     "equirectangular Environment Texture)")
    if env.radiance.max() <= 0:
        return black
    return World(world.name, env), None
