"""The bundled benchmark scenes and the shared UV layout both bakers use.

Every builder starts from an empty factory scene and returns a ``BenchScene``: the mesh
objects to bake (each gets its own lightmap image: the benchmark bakes with
``atlas='OBJECT'``, so "resolution 128" means 128 x 128 texels per object, literally),
and, where there is one, the analytic value of the indirect lighting.

* ``cornell`` - the Cornell box of tests/support/scenes.py (7 meshes, one square area
  light under the ceiling, open at the front).
* ``sphere`` - the closed diffuse sphere of docs/physics.md (point light at the
  centre); its indirect level is known exactly, E_ind / pi = Phi / A_mesh * rho / (1 - rho)
  / pi, uniform over the sphere.
* ``window_room`` - a closed 4 x 3 x 2.5 m room with a 1.2 x 1.0 m window hole in its
  front wall, a sun shining in through the window at an angle, a spot light under the
  ceiling pointed at a wall, and a cabinet standing on the floor; all diffuse.

``shared_unwrap`` builds the lightmap UV layer ONCE with the add-on's own unwrap operator
(xatlas), so Photon Gather (uv_source 'EXISTING') and Cycles bake through the same layer.
"""
import hashlib
import math
from dataclasses import dataclass, field

import bmesh
import bpy
import numpy as np

from support import scenes as base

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
                      notes="Cornell box, area light 80 W, 7 objects")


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


def window_room(sun_strength=4.0, spot_power=400.0):
    """The room lit by a sun through a window plus a spot light (see the module doc).

    The sun points down its -Z: rotation (55 deg, 0, 25 deg) sends it towards +Y (into
    the room through the front-wall window), 35 deg below the horizon and 25 deg sideways,
    so a sunlit patch lands on the floor. The spot (60 deg cone, blend 0.3) hangs under the
    ceiling near the back-left corner and points at the left wall."""
    base.reset()
    walls = base.make_material("Walls", 0.7)
    wood = base.make_material("Wood", (0.55, 0.35, 0.2))
    room = _room_with_window((4.0, 3.0, 2.5), (1.2, 1.0, 0.9), walls)
    cabinet = _cabinet((0.9, 0.6, 0.0), (0.8, 0.5, 1.2), 15.0, wood)
    sun = base.add_light("SUN", power=sun_strength, name="Sun",
                         rotation=(math.radians(55.0), 0.0, math.radians(25.0)))
    sun.data.angle = math.radians(1.0)
    base.add_light("SPOT", location=(-1.2, 1.0, 2.3), power=spot_power, name="Spot",
                   spot_size=math.radians(60.0), spot_blend=0.3,
                   rotation=(math.radians(50.0), 0.0, math.radians(110.0)))
    return BenchScene("window_room", [room, cabinet],
                      notes=f"closed room, window, sun {sun_strength} W/m2 + spot {spot_power} W")


BUILDERS = {"cornell": cornell, "sphere": sphere, "window_room": window_room}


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
        layer = ob.data.uv_layers[UV_MAP]
        uv = np.empty(len(ob.data.loops) * 2, dtype=np.float32)
        layer.uv.foreach_get("vector", uv)
        digest.update(ob.name.encode())
        digest.update(np.round(uv * 65536).astype(np.int64).tobytes())
        co = np.empty(len(ob.data.vertices) * 3, dtype=np.float32)
        ob.data.vertices.foreach_get("co", co)
        digest.update(np.round(co * 65536).astype(np.int64).tobytes())
        digest.update(np.round(np.array(ob.matrix_world) * 65536).astype(np.int64).tobytes())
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
