"""The bundled benchmark scenes and the shared UV layout both bakers use.

Every builder starts from an empty factory scene and returns a ``BenchScene``: the mesh
objects to bake (each gets its own lightmap image: the benchmark bakes with
``atlas='OBJECT'``, so "resolution 128" means 128 x 128 texels per object, literally),
and, where there is one, the analytic value of the indirect lighting.

* ``cornell`` - the Cornell box of tools/devkit/scenes.py (7 meshes, one square area
  light under the ceiling, open at the front).
* ``sphere`` - the closed diffuse sphere of docs/physics.md (point light at the
  centre); its indirect level is known exactly, E_ind / pi = Phi / A_mesh * rho / (1 - rho)
  / pi, uniform over the sphere.
* ``window_room`` - a closed 4 x 3 x 2.5 m room with a 1.2 x 1.0 m window hole in its
  front wall, a sun shining in through the window at an angle, a spot light under the
  ceiling pointed at a wall, and a cabinet standing on the floor; all diffuse.

``shared_unwrap`` builds the lightmap UV layer ONCE with the add-on's own unwrap operator
(xatlas), so Photon Gather (uv_source 'EXISTING') and Cycles bake through the same layer.

The headline benchmark (benchmarks/headline.py) adds:

* ``bunny_room`` - a closed bright room (walls, floor and ceiling albedo 0.75, one object
  each) with the Stanford bunny (``stanford-bunny.obj``, outside data: see ``data_dir``; 69,451 triangles)
  sitting on the floor, lit by a disk area light under the ceiling and a point light.
* ``sphere`` and ``cornell`` again, with other lightmap layouts;
* ``window_room`` (issue 10's sun-through-window room) and ``window_sky_room``: the same
  room and cabinet lit ONLY by an HDR sky (``window_sky_hdri``, an Environment Texture)
  through the window, which a Cycles light portal covers.

and three layouts, all in ONE shared UV space for all objects of a scene (the add-on's
default is one scene atlas, ``atlas='SCENE'``):

* ``generated_layout`` - what ``bpy.ops.photon_gather.unwrap()`` gives at the default
  settings with only ``resolution`` set (the layout a default bake generates).
* ``lightmap_pack_layout`` - Blender's own Lightmap Pack at its operator defaults (one
  island per face, triangles paired into boxes, margin 0.1 %: islands that touch).
* ``smart_project_layout`` - Blender's Smart UV Project (66 deg, islands 2 texels apart)
  and Pack Islands over all objects together.

``layout_hash`` keys the reference cache: every object's lightmap UVs, vertices and
transform, its materials' colours, and the lights; where a scene has a World or portals,
the World's nodes and images and which lights are portals.
"""
import hashlib
import math
import os
import pathlib
from dataclasses import dataclass, field

import bmesh
import bpy
import numpy as np
from mathutils import Euler, Matrix, Vector

from devkit import scenes as base

ROOT = pathlib.Path(__file__).resolve().parents[1]

UV_MAP = "PhotonLightmap"


@dataclass
class BenchScene:
    name: str
    objects: list                       # the mesh objects to bake
    analytic: float = None              # exact E/pi of the indirect light, where known
    notes: str = ""
    extra: dict = field(default_factory=dict)


def cornell():
    base.reset()
    made = base.cornell_box(with_camera=False)
    objects = [ob for ob in made.values() if ob.type == "MESH"]
    return BenchScene("cornell", objects,
                      notes="Cornell box, area light 80 W, 7 objects",
                      extra={"floor": "Floor", "resting": ["ShortBox", "TallBox"]})


def sphere(albedo=0.5, power=100.0):
    base.reset()
    ob, _, mesh_area = base.closed_sphere(radius=1.0, albedo=albedo, subdivisions=3,
                                          power=power)
    level = power / mesh_area * albedo / (1.0 - albedo) / math.pi
    return BenchScene("sphere", [ob], analytic=level,
                      notes=f"closed sphere, rho {albedo}, point light {power} W")


def _room_with_window(size, window, material):
    """A closed box room (x, y, z extents ``size``, floor at z = 0, centred on x and y),
    normals inward, with a rectangular hole ``window`` = (width, height, sill) centred in
    the front wall (y = -size[1]/2). The front wall is a 3 x 3 grid of quads whose middle
    one is left out, so the mesh has no T-junctions."""
    sx, sy, sz = size
    hx, hy = sx / 2.0, sy / 2.0
    ww, wh, sill = window
    bm = bmesh.new()

    def quad(corners):
        verts = [bm.verts.new(c) for c in corners]
        bm.faces.new(verts)

    # Corners counter-clockwise seen from inside, so the normals point into the room.
    quad([(-hx, -hy, 0), (hx, -hy, 0), (hx, hy, 0), (-hx, hy, 0)])          # floor
    quad([(-hx, -hy, sz), (-hx, hy, sz), (hx, hy, sz), (hx, -hy, sz)])      # ceiling
    quad([(-hx, hy, 0), (hx, hy, 0), (hx, hy, sz), (-hx, hy, sz)])          # back
    quad([(-hx, -hy, 0), (-hx, hy, 0), (-hx, hy, sz), (-hx, -hy, sz)])      # left
    quad([(hx, -hy, 0), (hx, -hy, sz), (hx, hy, sz), (hx, hy, 0)])          # right
    xs = (-hx, -ww / 2.0, ww / 2.0, hx)
    zs = (0.0, sill, sill + wh, sz)
    for i in range(3):
        for j in range(3):
            if i == 1 and j == 1:
                continue  # the window
            x0, x1, z0, z1 = xs[i], xs[i + 1], zs[j], zs[j + 1]
            # Front wall at y = -hy seen from inside (looking -Y): counter-clockwise is
            # x decreasing along the bottom edge.
            quad([(x1, -hy, z0), (x0, -hy, z0), (x0, -hy, z1), (x1, -hy, z1)])
    bmesh.ops.remove_doubles(bm, verts=bm.verts[:], dist=1e-6)
    bm.normal_update()
    return base._object_from_bmesh("Room", bm, material)


def _cabinet(center, size, angle_deg, material):
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bmesh.ops.scale(bm, vec=size, verts=bm.verts)
    bmesh.ops.translate(bm, vec=(0.0, 0.0, size[2] / 2.0), verts=bm.verts)
    ob = base._object_from_bmesh("Cabinet", bm, material)
    ob.location = center
    ob.rotation_euler = (0.0, 0.0, math.radians(angle_deg))
    return ob


# The sun of ``window_room`` (rotation (55, 0, 25) deg: 35 deg above the horizon, in
# front of the window, 25 deg to the side), shared by the sky room's sun-like region.
WINDOW_SUN_ROTATION = (math.radians(55.0), 0.0, math.radians(25.0))
WINDOW_ROOM_SIZE = (4.0, 3.0, 2.5)
WINDOW_ROOM_WINDOW = (1.2, 1.0, 0.9)  # width, height, sill
# The room's floor (part of the Room mesh, z = 0) and the cabinet standing on it: the
# headline leaves the texels under the cabinet out (Cycles has them black).
ROOM_FLOOR = {"floor": "Room", "floor_z": 0.0, "resting": ["Cabinet"]}


def window_room(sun_strength=4.0, spot_power=400.0):
    """The room lit by a sun through a window plus a spot light (see the module doc).

    The sun points down its -Z: rotation (55 deg, 0, 25 deg) sends it towards +Y (into
    the room through the front-wall window), 35 deg below the horizon and 25 deg sideways,
    so a sunlit patch lands on the floor. The spot (60 deg cone, blend 0.3) hangs under the
    ceiling near the back-left corner and points at the left wall."""
    base.reset()
    room, cabinet = _window_room_geometry()
    sun = base.add_light("SUN", power=sun_strength, name="Sun", rotation=WINDOW_SUN_ROTATION)
    sun.data.angle = math.radians(1.0)
    base.add_light("SPOT", location=(-1.2, 1.0, 2.3), power=spot_power, name="Spot",
                   spot_size=math.radians(60.0), spot_blend=0.3,
                   rotation=(math.radians(50.0), 0.0, math.radians(110.0)))
    return BenchScene("window_room", [room, cabinet],
                      notes=f"closed room, window, sun {sun_strength} W/m2 + spot {spot_power} W",
                      extra=dict(ROOM_FLOOR))


def window_sky_hdri(width=512, height=256, sun_radiance=1000.0, sun_radius_deg=3.0):
    """An equirectangular HDR sky (h, w, 3), row 0 at the bottom (Blender's pixel order),
    in the map convention of Cycles (u = 0.5 - atan2(y, x) / 2 pi, v = 0.5 + asin(z) / pi):
    a blue-white sky 0.4 at the zenith to 1.0 at the horizon, a ground of 0.15 below it,
    and a disc of ``sun_radiance`` and radius ``sun_radius_deg`` where ``window_room``'s
    sun is (solid angle 8.6 msr at 3 deg: 8.6 W/m2 at normal incidence, the sky ~2.2 W/m2
    on a horizontal surface)."""
    v = (np.arange(height) + 0.5) / height
    u = (np.arange(width) + 0.5) / width
    z = np.sin(np.pi * (v - 0.5))[:, None] * np.ones(width)
    phi = (2 * np.pi * (0.5 - u))[None, :] * np.ones((height, 1))
    r = np.sqrt(1 - z * z)
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)
    up = np.clip(z, 0.0, 1.0)[..., None]
    img = np.where(z[..., None] >= 0.0, (1.0 - 0.6 * up) * np.array([0.8, 0.9, 1.0]), 0.15)
    # towards the sun: against the direction the sun light shines (its -Z)
    sun = -np.array(Euler(WINDOW_SUN_ROTATION).to_matrix() @ Vector((0.0, 0.0, -1.0)))
    img[dirs @ sun >= math.cos(math.radians(sun_radius_deg))] = sun_radiance
    return img.astype(np.float32)


def _window_room_geometry():
    """``window_room``'s room and cabinet (the same names, sizes and materials)."""
    walls = base.make_material("Walls", 0.7)
    wood = base.make_material("Wood", (0.55, 0.35, 0.2))
    room = _room_with_window(WINDOW_ROOM_SIZE, WINDOW_ROOM_WINDOW, walls)
    cabinet = _cabinet((0.9, 0.6, 0.0), (0.8, 0.5, 1.2), 15.0, wood)
    return [room, cabinet]


def window_sky_room():
    """``window_room``'s room and cabinet lit ONLY by the World: the HDR sky of
    ``window_sky_hdri`` (an Environment Texture, nearest-pixel lookup) through the window,
    which a Cycles light portal (an area light with ``cycles.is_portal``, 1.2 x 1.0 m,
    facing into the room) covers exactly. No other light."""
    base.reset()
    objects = _window_room_geometry()
    base.set_world(image=window_sky_hdri())
    ww, wh, sill = WINDOW_ROOM_WINDOW
    portal = base.add_light("AREA", location=(0.0, -WINDOW_ROOM_SIZE[1] / 2.0, sill + wh / 2.0),
                            power=1.0, name="Portal", rotation=(math.radians(90.0), 0.0, 0.0))
    portal.data.shape = "RECTANGLE"
    portal.data.size, portal.data.size_y = ww, wh
    portal.data.cycles.is_portal = True
    return BenchScene("window_sky_room", objects,
                      notes="closed room, window with a portal, HDR sky (sun disc 3 deg) only",
                      extra=dict(ROOM_FLOOR, portal=portal.name))


DATA_ENV = "PHOTON_GATHER_DATA"
_OLD_DATA_ENV = "PHOTON_GATHER_SHARED_DATA"  # the earlier name, still read


class MissingData(FileNotFoundError):
    """Outside data a scene needs is not where ``data_dir`` looks."""


def data_dir():
    """The folder of the outside data the benchmark reads (never copied into the
    repository; README, "Numbers"): ``$PHOTON_GATHER_DATA``, or None where it is not set.
    Only the bunny room needs it; every other scene is built from code."""
    value = os.environ.get(DATA_ENV) or os.environ.get(_OLD_DATA_ENV)
    return pathlib.Path(value) if value else None


def _bunny_path():
    """The Stanford bunny scan (``stanford-bunny.obj``, 69,451 triangles) in
    ``data_dir()``; a clear error where it is not there."""
    folder = data_dir()
    path = None if folder is None else folder / "stanford-bunny.obj"
    if path is None or not path.is_file():
        raise MissingData(f"{path or 'stanford-bunny.obj'} not found: set {DATA_ENV} to the "
                          "folder that holds stanford-bunny.obj (the Stanford bunny scan, PLY "
                          "converted to OBJ)")
    return path


def bunny_room(albedo=0.75, disk_power=150.0, point_power=60.0):
    """A closed 4 x 3 x 2.5 m room (floor at z = 0, centred on x and y; floor, ceiling and
    the four walls one quad object each, normals inward, albedo ``albedo``) with the
    Stanford bunny scaled to 0.77 m high, resting on the floor (its lowest vertex at
    z = 0), albedo ``albedo`` too. Lights: a disk area light (0.6 m across, pointing
    down) 1 cm under the ceiling, off centre, and a point light (radius 0) near a corner.
    The closed room keeps every photon: the indirect light is ~rho / (1 - rho) = 3x the
    direct, the hard case for bounce truncation and for Cycles' noise."""
    base.reset()
    white = base.make_material("RoomWhite", albedo)
    sx, sy, sz = 4.0, 3.0, 2.5
    hx, hy = sx / 2.0, sy / 2.0
    quads = {
        # corners counter-clockwise seen from inside the room: normals point inward
        "Floor": [(-hx, -hy, 0), (hx, -hy, 0), (hx, hy, 0), (-hx, hy, 0)],
        "Ceiling": [(-hx, -hy, sz), (-hx, hy, sz), (hx, hy, sz), (hx, -hy, sz)],
        "BackWall": [(-hx, hy, 0), (hx, hy, 0), (hx, hy, sz), (-hx, hy, sz)],
        "FrontWall": [(hx, -hy, 0), (-hx, -hy, 0), (-hx, -hy, sz), (hx, -hy, sz)],
        "LeftWall": [(-hx, -hy, 0), (-hx, hy, 0), (-hx, hy, sz), (-hx, -hy, sz)],
        "RightWall": [(hx, -hy, 0), (hx, -hy, sz), (hx, hy, sz), (hx, hy, 0)],
    }
    objects = [base._quad(name, corners, white) for name, corners in quads.items()]
    bunny = _import_bunny(height=0.77, location=(0.4, 0.2), yaw_deg=-30.0)
    bunny.data.materials.clear()
    bunny.data.materials.append(base.make_material("BunnyWhite", albedo))
    objects.append(bunny)
    disk = base.add_light("AREA", location=(-0.6, 0.3, sz - 0.01), power=disk_power,
                          name="DiskLight")
    disk.data.shape = "DISK"
    disk.data.size = 0.6
    base.add_light("POINT", location=(1.4, -1.0, 1.8), power=point_power, name="PointLight")
    return BenchScene("bunny_room", objects, notes=(
        f"closed room 4 x 3 x 2.5 m, albedo {albedo}, Stanford bunny on the floor, disk "
        f"area light {disk_power:g} W + point light {point_power:g} W"),
        extra={"floor": "Floor", "resting": ["Bunny"]})


def _import_bunny(height, location, yaw_deg):
    """The bunny OBJ through Blender's importer (Y up in the file, Z up here), scaled to
    ``height``, its lowest point on z = 0 at ``location`` (x, y), turned ``yaw_deg``."""
    before = set(bpy.data.objects)
    bpy.ops.wm.obj_import(filepath=str(_bunny_path()))
    new = [ob for ob in bpy.data.objects if ob not in before and ob.type == "MESH"]
    if len(new) != 1:
        raise RuntimeError(f"the bunny OBJ gave {len(new)} mesh objects")
    ob = new[0]
    ob.name = ob.data.name = "Bunny"
    mesh = ob.data
    # Bake the importer's axis rotation into the vertices: the object keeps an identity
    # rotation and a plain scale / translation.
    mesh.transform(ob.matrix_world)
    ob.matrix_world = Matrix.Identity(4)
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    lo, hi = co.min(axis=0), co.max(axis=0)
    scale = height / (hi[2] - lo[2])
    centre = (lo + hi) / 2.0
    co = (co - [centre[0], centre[1], lo[2]]) * scale
    a = math.radians(yaw_deg)
    rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    co = co @ rot.T + [location[0], location[1], 0.0]
    mesh.vertices.foreach_set("co", co.astype(np.float32).ravel())
    for layer in list(mesh.uv_layers):  # the scan has no UVs; drop any the importer made
        mesh.uv_layers.remove(layer)
    mesh.update()
    return ob


BUILDERS = {"cornell": cornell, "sphere": sphere, "window_room": window_room,
            "bunny_room": bunny_room, "window_sky_room": window_sky_room}


# --------------------------------------------------------------------------------------
# Layouts for the headline benchmark: one UV space for all objects of a scene

LIGHTMAP_UV = "Lightmap"  # the layer name of the Blender-made layouts


def _new_layer(objects, name):
    for ob in objects:
        layer = ob.data.uv_layers.get(name) or ob.data.uv_layers.new(name=name)
        ob.data.uv_layers.active = layer


def generated_layout(scene, resolution):
    """The add-on's own layout at its defaults: ``bpy.ops.photon_gather.unwrap()`` with
    only ``resolution`` set (atlas, padding, kernel radius ... as a new scene has them).
    A default bake (uv_source 'GENERATE') builds the same layer again. Returns the UV
    layer name."""
    props = bpy.context.scene.photon_gather
    props.resolution = int(resolution)
    select_only(scene.objects)
    if bpy.ops.photon_gather.unwrap() != {"FINISHED"}:
        raise RuntimeError(f"unwrap of {scene.name} failed")
    return props.uv_map


def lightmap_pack_layout(scene, resolution=None):
    """Blender's Lightmap Pack at the defaults of its operator (``bpy.ops.uv.lightmap_pack``:
    Share Texture Space on, Pack Quality 12, Margin 0.1), all objects in one UV space:
    one island per face (triangles paired into boxes), islands 0.1 % of the UV square
    apart, i.e. touching at lightmap resolutions. The operator's own function
    (``bl_operators.uvcalc_lightmap.lightmap_uvpack``) is called with the arguments the
    operator passes it, because the operator collects the meshes in a Python set: their
    order, and with it the packing, changes from run to run, and a cached reference needs
    one fixed layout. Here the meshes go in the scene's object order. ``resolution`` is
    not used (the layout does not depend on it)."""
    from bl_operators import uvcalc_lightmap

    select_only(scene.objects)  # (updates the view layer: world matrices are current)
    _new_layer(scene.objects, LIGHTMAP_UV)
    margin_div = int(1.0 / (0.1 / 100.0))  # the operator's conversion of its 0.1 default
    with _quiet_stdout():
        uvcalc_lightmap.lightmap_uvpack([ob.data for ob in scene.objects],
                                        PREF_SEL_ONLY=False, PREF_NEW_UVLAYER=False,
                                        PREF_PACK_IN_ONE=True, PREF_BOX_DIV=12,
                                        PREF_MARGIN_DIV=margin_div)
    return LIGHTMAP_UV


def smart_project_layout(scene, resolution):
    """Blender's Smart UV Project (angle limit 66 deg, the operator's default) over all
    objects together in Edit mode, then Pack Islands over all of them (rotation allowed,
    the packer's default), islands 2 texels of a ``resolution`` image apart."""
    _new_layer(scene.objects, LIGHTMAP_UV)
    select_only(scene.objects)
    base.smart_project_and_pack(resolution)  # rotation allowed, the packer's default
    return LIGHTMAP_UV


LAYOUTS = {"generated": generated_layout, "lightmap_pack": lightmap_pack_layout,
           "smart_project": smart_project_layout}


class _quiet_stdout:
    """Lightmap Pack prints its progress; keep the benchmark's log readable."""
    def __enter__(self):
        import contextlib, io
        self._cm = contextlib.redirect_stdout(io.StringIO())
        self._cm.__enter__()

    def __exit__(self, *exc):
        return self._cm.__exit__(*exc)


def _hash_geometry(digest, ob, uv_map):
    """Feed one object's name, lightmap UVs, vertices and transform to ``digest`` (the
    cache keys of both benchmarks; the byte order is the keys' own, keep it)."""
    layer = ob.data.uv_layers[uv_map]
    uv = np.empty(len(ob.data.loops) * 2, dtype=np.float32)
    layer.uv.foreach_get("vector", uv)
    digest.update(ob.name.encode())
    digest.update(np.round(uv * 65536).astype(np.int64).tobytes())
    co = np.empty(len(ob.data.vertices) * 3, dtype=np.float32)
    ob.data.vertices.foreach_get("co", co)
    digest.update(np.round(co * 65536).astype(np.int64).tobytes())
    digest.update(np.round(np.array(ob.matrix_world) * 65536).astype(np.int64).tobytes())


def layout_hash(objects, uv_map):
    """A hash of everything a Cycles bake of this layout depends on: per object (in
    order) its name, lightmap UVs, vertices, transform and its materials' base colours
    and emission; every light; the World and the portals where there are any. Keys the
    reference cache."""
    bpy.context.view_layer.update()  # world matrices of objects placed since the last update
    digest = hashlib.sha1()
    for ob in objects:
        _hash_geometry(digest, ob, uv_map)
        for slot in ob.material_slots:
            digest.update(repr(_material_key(slot.material)).encode())
    digest.update(_lights_key().encode())
    daylight = _daylight_key()
    if daylight:  # (none in the scenes before the daylight rooms: their keys stay)
        digest.update(daylight.encode())
    return digest.hexdigest()[:16]


def uv_hash(objects, uv_map):
    """A hash of the lightmap UVs alone (what a bake may rewrite: uv_source 'GENERATE'
    builds the layer again), to check a bake used the layout its reference was baked on."""
    digest = hashlib.sha1()
    for ob in objects:
        uv = np.empty(len(ob.data.loops) * 2, dtype=np.float32)
        ob.data.uv_layers[uv_map].uv.foreach_get("vector", uv)
        digest.update(np.round(uv * 65536).astype(np.int64).tobytes())
    return digest.hexdigest()[:16]


def _material_key(mat):
    if mat is None or mat.node_tree is None:
        return None
    values = []
    for node in sorted(mat.node_tree.nodes, key=lambda n: n.name):
        for name in ("Base Color", "Color", "Emission Color", "Emission Strength",
                     "Roughness", "Specular IOR Level", "Metallic"):
            socket = node.inputs.get(name) if hasattr(node, "inputs") else None
            if socket is not None and hasattr(socket, "default_value"):
                v = socket.default_value
                values.append((node.bl_idname, name, [round(x, 6) for x in v]
                               if hasattr(v, "__len__") else round(float(v), 6)))
    return values


def _lights_key():
    out = []
    for ob in sorted(bpy.context.scene.objects, key=lambda o: o.name):
        if ob.type == "LIGHT":
            d = ob.data
            values = [d.type, d.energy, *d.color, *np.array(ob.matrix_world).ravel(),
                      getattr(d, "shape", ""), getattr(d, "size", 0.0),
                      getattr(d, "size_y", 0.0), getattr(d, "spot_size", 0.0),
                      getattr(d, "spot_blend", 0.0), getattr(d, "angle", 0.0),
                      getattr(d, "shadow_soft_size", 0.0)]
            out.append([round(v, 6) if isinstance(v, float) else v for v in values])
    return repr(out)


def _daylight_key():
    """The World (its nodes' settings and every image's pixels) and which lights are
    Cycles light portals; "" where the scene has no World and no portal."""
    out = [ob.name for ob in sorted(bpy.context.scene.objects, key=lambda o: o.name)
           if ob.type == "LIGHT" and ob.data.cycles.is_portal]
    world = bpy.context.scene.world
    if world is not None and world.node_tree is not None:
        for node in sorted(world.node_tree.nodes, key=lambda n: n.name):
            values = [node.bl_idname]
            for socket in node.inputs:
                v = getattr(socket, "default_value", None)
                if v is not None:
                    values.append([round(x, 6) for x in v] if hasattr(v, "__len__")
                                  else round(float(v), 6))
            image = getattr(node, "image", None)
            if image is not None:
                px = np.empty(len(image.pixels), dtype=np.float32)
                image.pixels.foreach_get(px)
                values.append(hashlib.sha1(px.tobytes()).hexdigest())
            out.append(values)
        out.append(sorted((link.from_node.name, link.from_socket.identifier,
                           link.to_node.name, link.to_socket.identifier)
                          for link in world.node_tree.links))
    return repr(out) if out else ""


def select_only(objects):
    view_layer = bpy.context.view_layer
    view_layer.update()  # new objects reach view_layer.objects on update
    for ob in view_layer.objects:
        ob.select_set(ob in objects)
    view_layer.objects.active = objects[0]


def shared_unwrap(scene, resolution, kernel_radius):
    """Build the lightmap UV layer of ``scene.objects`` once with the add-on's unwrap
    (per-object atlas, ``resolution`` texels a side, chart padding for the largest
    ``kernel_radius`` the sweep uses) and return a hash of the layout (the UVs of every
    object, in order) to key the reference cache by."""
    props = bpy.context.scene.photon_gather
    props.resolution = int(resolution)
    props.atlas = "OBJECT"
    props.uv_source = "GENERATE"
    props.uv_map = UV_MAP
    props.kernel_radius = int(kernel_radius)
    select_only(scene.objects)
    if bpy.ops.photon_gather.unwrap() != {"FINISHED"}:
        raise RuntimeError(f"unwrap of {scene.name} failed")
    props.uv_source = "EXISTING"
    digest = hashlib.sha1()
    for ob in scene.objects:
        _hash_geometry(digest, ob, UV_MAP)
    # The lights too: a changed light must not reuse a cached reference.
    for ob in sorted(bpy.context.scene.objects, key=lambda o: o.name):
        if ob.type == "LIGHT":
            d = ob.data
            values = [d.type, d.energy, *d.color, *np.array(ob.matrix_world).ravel(),
                      getattr(d, "size", 0.0), getattr(d, "spot_size", 0.0),
                      getattr(d, "spot_blend", 0.0), getattr(d, "angle", 0.0),
                      getattr(d, "shadow_soft_size", 0.0)]
            digest.update(repr([round(v, 6) if isinstance(v, float) else v
                                for v in values]).encode())
    return digest.hexdigest()[:16]
