"""bpy scene builders shared by the tests and the demo: the closed diffuse sphere of
docs/physics.md, the Cornell box, and a simple deterministic lightmap unwrap (for the Cycles
reference tests only; the product's own xatlas unwrap lives in the add-on).

Every builder returns the objects it made, so a test can bake exactly those.
"""
import math

import bpy
import bmesh
import numpy as np

WHITE = (0.73, 0.73, 0.73)
RED = (0.63, 0.065, 0.05)
GREEN = (0.14, 0.45, 0.09)


def reset():
    """Start from an empty factory scene (no cube, camera or light)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)


def make_material(name, color, shader="PRINCIPLED"):
    """A purely Lambertian material of base colour ``color`` (RGB or a grey float).

    'PRINCIPLED': Principled BSDF with Specular IOR Level 0 and roughness 1, so it has no
    specular lobe and its albedo is exactly the base colour (the Principled default has a
    4 % dielectric specular that would add glossy paths the DIFFUSE bake counts as light).
    'DIFFUSE': a Diffuse BSDF with roughness 0 (Lambert).
    """
    if isinstance(color, (int, float)):
        color = (color, color, color)
    rgba = (float(color[0]), float(color[1]), float(color[2]), 1.0)
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # Blender < 5.0 makes node-less materials
        mat.use_nodes = True
    nodes = mat.node_tree.nodes
    links = mat.node_tree.links
    for node in list(nodes):
        if node.type != "OUTPUT_MATERIAL":
            nodes.remove(node)
    # Look the output up again: removing nodes can leave older Python references stale.
    out = next(n for n in nodes if n.type == "OUTPUT_MATERIAL")
    if shader == "PRINCIPLED":
        bsdf = nodes.new("ShaderNodeBsdfPrincipled")
        bsdf.inputs["Base Color"].default_value = rgba
        bsdf.inputs["Roughness"].default_value = 1.0
        bsdf.inputs["Specular IOR Level"].default_value = 0.0
    elif shader == "DIFFUSE":
        bsdf = nodes.new("ShaderNodeBsdfDiffuse")
        bsdf.inputs["Color"].default_value = rgba
        bsdf.inputs["Roughness"].default_value = 0.0
    else:
        raise ValueError(f"unknown shader {shader!r}")
    bsdf.location = (-300, 0)
    links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    mat.diffuse_color = rgba  # viewport colour only
    return mat


def _object_from_bmesh(name, bm, material=None):
    mesh = bpy.data.meshes.new(name)
    bm.to_mesh(mesh)
    bm.free()
    ob = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(ob)
    if material is not None:
        mesh.materials.append(material)
    return ob


def add_light(kind, location=(0.0, 0.0, 0.0), power=100.0, name=None, size=0.1,
              spot_size=math.radians(60.0), spot_blend=0.0, rotation=(0.0, 0.0, 0.0)):
    """A light of Blender type ``kind`` ('POINT', 'AREA', 'SPOT', 'SUN').

    Point and spot lights get radius 0 (a true point: a finite radius hides part of the
    indirect light, docs/physics.md). Area lights are squares of side ``size``. All lights
    point down -Z of their rotation (Blender's convention), i.e. down with no rotation.
    """
    name = name or kind.title() + "Light"
    data = bpy.data.lights.new(name, kind)
    data.energy = float(power)
    if kind in ("POINT", "SPOT"):
        data.shadow_soft_size = 0.0
    if kind == "SPOT":
        data.spot_size = float(spot_size)
        data.spot_blend = float(spot_blend)
        data.show_cone = False
    if kind == "AREA":
        data.shape = "SQUARE"
        data.size = float(size)
    ob = bpy.data.objects.new(name, data)
    ob.location = location
    ob.rotation_euler = rotation
    bpy.context.scene.collection.objects.link(ob)
    return ob


def set_world(color=(1.0, 1.0, 1.0), strength=1.0, image=None, rotation=None):
    """The scene's World: a Background of ``color`` x ``strength``, or of an
    equirectangular Environment Texture of the (h, w, 3) float array ``image`` (row 0 at
    the bottom), through a Mapping node of ``rotation`` (Euler XYZ) if given."""
    world = bpy.data.worlds.new("Sky")
    bpy.context.scene.world = world
    tree = world.node_tree
    bg = next(n for n in tree.nodes if n.type == "BACKGROUND")
    bg.inputs["Color"].default_value = (*color, 1.0)
    bg.inputs["Strength"].default_value = strength
    if image is not None:
        h, w = image.shape[:2]
        img = bpy.data.images.new("SkyHDRI", w, h, float_buffer=True)
        rgba = np.concatenate([image, np.ones((h, w, 1))], axis=2).astype(np.float32)
        img.pixels.foreach_set(rgba.reshape(-1))
        img.pack()
        tex = tree.nodes.new("ShaderNodeTexEnvironment")
        tex.image = img
        tex.interpolation = "Closest"
        tree.links.new(tex.outputs["Color"], bg.inputs["Color"])
        if rotation is not None:
            mapping = tree.nodes.new("ShaderNodeMapping")
            mapping.inputs["Rotation"].default_value = rotation
            coords = tree.nodes.new("ShaderNodeTexCoord")
            tree.links.new(coords.outputs["Generated"], mapping.inputs["Vector"])
            tree.links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
    return world


def closed_sphere(radius=1.0, albedo=0.5, subdivisions=3, light="POINT", power=100.0,
                  shader="PRINCIPLED"):
    """The closed diffuse sphere of docs/physics.md: an icosphere with its normals flipped
    inward, albedo ``albedo``, and a light of type ``light`` at its centre ('POINT';
    'AREA': a 0.1 x 0.1 square pointing down; 'SPOT': 60 deg, blend 0, pointing down).

    Returns (sphere_object, light_object, mesh_area) with mesh_area the exact area of the
    polygonal mesh (a little less than 4 pi R^2), which the analytic indirect level uses.
    """
    bm = bmesh.new()
    bmesh.ops.create_icosphere(bm, subdivisions=subdivisions, radius=radius)
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    bm.normal_update()
    mesh_area = float(sum(f.calc_area() for f in bm.faces))
    mat = make_material("SphereMaterial", albedo, shader)
    sphere = _object_from_bmesh("Sphere", bm, mat)
    if light == "POINT":
        lamp = add_light("POINT", power=power)
    elif light == "AREA":
        lamp = add_light("AREA", power=power, size=0.1 * radius)
    elif light == "SPOT":
        lamp = add_light("SPOT", power=power, spot_size=math.radians(60.0), spot_blend=0.0)
    else:
        raise ValueError(f"closed_sphere: unknown light {light!r}")
    return sphere, lamp, mesh_area


def _quad(name, corners, material):
    """One quad object; ``corners`` are listed counter-clockwise seen from the side its
    normal points to (into the box)."""
    bm = bmesh.new()
    verts = [bm.verts.new(c) for c in corners]
    bm.faces.new(verts)
    bm.normal_update()
    return _object_from_bmesh(name, bm, material)


def _box(name, center, size, angle_deg, material):
    """A closed box standing on the floor, normals outward, rotated about Z."""
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bmesh.ops.scale(bm, vec=size, verts=bm.verts)
    bmesh.ops.translate(bm, vec=(0.0, 0.0, size[2] / 2.0), verts=bm.verts)
    ob = _object_from_bmesh(name, bm, material)
    ob.location = center
    ob.rotation_euler = (0.0, 0.0, math.radians(angle_deg))
    return ob


def cornell_box(size=1.0, light_power=80.0, light_size=0.25, with_camera=True):
    """The classic Cornell box, ``size`` metres wide, deep and high, open at the front (-Y).

    x in [-s/2, s/2], y in [-s/2, s/2], z in [0, s]. One object per wall ("Floor",
    "Ceiling", "BackWall", "LeftWall" red, "RightWall" green), normals pointing into the
    box; "ShortBox" and "TallBox" (closed, normals outward); white is 0.73. A square area
    light "CeilingLight" of side ``light_size`` points down just below the ceiling (1 mm,
    so it does not touch it), and a camera "Camera" looks in through the open front.

    Returns a dict name -> object with every object made (meshes, the light, the camera).
    """
    h = size / 2.0
    white = make_material("White", WHITE)
    red = make_material("Red", RED)
    green = make_material("Green", GREEN)
    made = {}
    # Corners counter-clockwise seen from inside the box, so normals point inward.
    made["Floor"] = _quad("Floor", [(-h, -h, 0), (h, -h, 0), (h, h, 0), (-h, h, 0)], white)
    made["Ceiling"] = _quad("Ceiling", [(-h, -h, size), (-h, h, size), (h, h, size),
                                        (h, -h, size)], white)
    made["BackWall"] = _quad("BackWall", [(-h, h, 0), (h, h, 0), (h, h, size),
                                          (-h, h, size)], white)
    made["LeftWall"] = _quad("LeftWall", [(-h, -h, 0), (-h, h, 0), (-h, h, size),
                                          (-h, -h, size)], red)
    made["RightWall"] = _quad("RightWall", [(h, -h, 0), (h, -h, size), (h, h, size),
                                            (h, h, 0)], green)
    made["ShortBox"] = _box("ShortBox", (0.17 * size, -0.12 * size, 0.0),
                            (0.3 * size, 0.3 * size, 0.3 * size), -17.0, white)
    made["TallBox"] = _box("TallBox", (-0.17 * size, 0.14 * size, 0.0),
                           (0.3 * size, 0.3 * size, 0.6 * size), 17.0, white)
    made["CeilingLight"] = add_light("AREA", location=(0.0, 0.0, size - 0.001),
                                     power=light_power, name="CeilingLight", size=light_size)
    if with_camera:
        cam_data = bpy.data.cameras.new("Camera")
        cam_data.lens = 35.0
        cam = bpy.data.objects.new("Camera", cam_data)
        # Rotation (90 deg, 0, 0) looks along +Y; 35 mm on a 36 mm sensor frames the
        # opening from 1.1 box sizes in front of it with a little room.
        cam.location = (0.0, -h - 1.1 * size, 0.5 * size)
        cam.rotation_euler = (math.radians(90.0), 0.0, 0.0)
        bpy.context.scene.collection.objects.link(cam)
        bpy.context.scene.camera = cam
        made["Camera"] = cam
    return made


def uv_unwrap_simple(objects, uv_map, resolution):
    """Give every mesh in ``objects`` a UV layer ``uv_map`` (made active) and lay all of
    them out together, without overlaps, in one [0, 1] atlas: Smart UV Project per object,
    then Pack Islands over all of them at once with a margin of about 2 texels of a
    ``resolution``-texel image. Deterministic: same meshes, same layout.

    For the Cycles reference tests only. Leaves the scene in Object mode with the
    selection as it found it.
    """
    objects = [ob for ob in objects if ob.type == "MESH"]
    if not objects:
        raise ValueError("uv_unwrap_simple: no mesh objects")
    view_layer = bpy.context.view_layer
    old_selected = [ob for ob in view_layer.objects if ob.select_get()]
    old_active = view_layer.objects.active
    for ob in objects:
        layer = ob.data.uv_layers.get(uv_map) or ob.data.uv_layers.new(name=uv_map)
        ob.data.uv_layers.active = layer
    for ob in view_layer.objects:
        ob.select_set(ob in objects)
    view_layer.objects.active = objects[0]
    try:
        smart_project_and_pack(resolution, rotate=False, shape_method="AABB")
    finally:
        for ob in view_layer.objects:
            ob.select_set(ob in old_selected)
        view_layer.objects.active = old_active
    return objects


def smart_project_and_pack(resolution, **pack_options):
    """Blender's Smart UV Project (66 deg) on the selected objects' active UV layers in
    Edit mode, then Pack Islands over all of them (``pack_options`` passed on), islands
    2 texels of a ``resolution``-texel image apart; back in Object mode after."""
    margin = 2.0 / float(resolution)
    try:
        bpy.ops.object.mode_set(mode="EDIT")
        bpy.ops.mesh.select_all(action="SELECT")
        bpy.ops.uv.smart_project(angle_limit=math.radians(66.0), island_margin=margin,
                                 area_weight=0.0, correct_aspect=True, scale_to_bounds=False)
        bpy.ops.uv.select_all(action="SELECT")
        bpy.ops.uv.pack_islands(margin_method="FRACTION", margin=margin, **pack_options)
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


def blender_unwrap(ob, uv_map, method="LIGHTMAP", margin=0.0):
    """A lightmap UV layer made by Blender's own operators, as a user makes one:
    'LIGHTMAP' = UV > Lightmap Pack (one island per face, packed two triangles to a square,
    islands touching where `margin` is 0), 'SMART' = Smart UV Project. The layer is
    added (named `uv_map`) and left as Blender made it."""
    mesh = ob.data
    layer = mesh.uv_layers.get(uv_map) or mesh.uv_layers.new(name=uv_map)
    mesh.uv_layers.active = layer
    for other in list(bpy.context.view_layer.objects):
        other.select_set(False)
    bpy.context.view_layer.objects.active = ob
    ob.select_set(True)
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    if method == "LIGHTMAP":
        bpy.ops.uv.lightmap_pack(PREF_CONTEXT="ALL_FACES", PREF_MARGIN_DIV=max(margin, 0.001))
    elif method == "SMART":
        bpy.ops.uv.smart_project(island_margin=margin)
    else:
        raise ValueError(f"blender_unwrap: unknown method {method!r}")
    bpy.ops.object.mode_set(mode="OBJECT")
    return layer
