"""The exporter hook: Blender's glTF exporter (io_scene_gltf2) writes the lightmaps.

The exporter builds one ``glTF2ExportUserExtension()`` per export for every module named in
``bpy.context.preferences.addons`` whose ``sys.modules`` entry has that attribute (its
``__init__.py``: ``for addon_name in preferences.addons.keys(): module =
sys.modules[addon_name]; if hasattr(module, 'glTF2ExportUserExtension') ...``). The
package's ``__init__.py`` re-exports the class below;
``operators.gltf.ensure_discoverable`` names the package in the preferences where Blender
did not (a script that loaded the folder with importlib, the tests).

For every exported node whose object has ``photon_gather.lightmap`` (``gather_node_hook``):

- its mesh is replaced by a copy whose primitives list the lightmap UV layer as
  ``TEXCOORD_1``: the exporter writes UV layer i as ``TEXCOORD_i`` (v already flipped,
  v_gltf = 1 - v_blender), the copy reorders the same accessors (``texcoord_order``) and
  keeps TEXCOORD_0; a layer that is the only one is listed as both TEXCOORD_0 and
  TEXCOORD_1 (one accessor);
- its materials are replaced by copies (one per glTF material, lightmap image and UV
  order: objects of one atlas share them): the material as the exporter writes it without
  the add-on's "Photon Gather" nodes (gathered from a temporary copy of the Blender
  material with the nodes removed, ``material.remove_lightmap_nodes``: no lightmap as an
  8-bit emissive texture), texture ``texCoord`` indices moved with the UV order, and the
  extension ``MOZ_lightmap`` ``{"index", "texCoord": 1, "intensity"}``;
- the lightmap becomes one texture per Blender image (``encoding``: 16-bit linear PNG,
  ``intensity`` = its scale), shared by every material of the atlas.

Objects without a lightmap, their meshes and their materials are left exactly as the
exporter made them, but for a material they share with baked objects: that one is written
as without the add-on's nodes too (the plain exporter would give them the lightmap as an
emissive texture on a UV layer they do not have: a file the glTF validator rejects).
``Scene.photon_gather_gltf.lightmaps`` off (the checkbox in the exporter's panel) leaves
the whole export untouched.
"""
import copy

import bpy

from .. import images as images_mod
from .. import material as material_mod
from . import encoding

EXTENSION_NAME = "MOZ_lightmap"
LIGHTMAP_TEXCOORD = 1
_TMP_MARK = "photon_gather_gltf_tmp"  # custom property on the temporary clean materials

# glTF sampler constants: LINEAR filtering without mipmaps (a mip level would mix texels
# of neighbouring charts), CLAMP_TO_EDGE.
LINEAR, CLAMP_TO_EDGE = 9729, 33071


def texcoord_order(n_layers, lightmap_layer):
    """Which Blender UV layer (the exporter's TEXCOORD_i = layer i) each glTF TEXCOORD_j
    takes so that the lightmap layer is TEXCOORD_1: the first other layer stays
    TEXCOORD_0, the rest follow in their order. One layer: [0, 0]."""
    if not 0 <= lightmap_layer < n_layers:
        raise ValueError("lightmap layer out of range")
    if n_layers == 1:
        return [0, 0]
    others = [i for i in range(n_layers) if i != lightmap_layer]
    return [others[0], lightmap_layer] + others[1:]


def lightmap_uv_name(ob):
    """The UV layer the object's lightmap is sampled through: what the bake wrote into its
    materials (the frame remembers it), else the scene's ``uv_map``."""
    for slot in getattr(ob, "material_slots", ()):
        mat = slot.material
        tree = mat.node_tree if mat is not None else None
        if tree is None:
            continue
        frame = material_mod._frame(tree)
        if frame is not None and frame.get(material_mod._UV_MAP):
            return str(frame[material_mod._UV_MAP])
    props = getattr(bpy.context.scene, "photon_gather", None)
    return props.uv_map if props is not None else "PhotonLightmap"


def remove_temporary_materials():
    """Delete the clean material copies an export made (also ones an aborted export left)."""
    for mat in [m for m in bpy.data.materials if m.get(_TMP_MARK)]:
        bpy.data.materials.remove(mat)


def _texture_infos(node, seen=None):
    """Every texture-info object (anything with ``tex_coord`` and ``index``) inside a glTF
    material, extensions included."""
    if seen is None:
        seen = set()
    if node is None or id(node) in seen or isinstance(node, (str, bytes, int, float, bool)):
        return
    seen.add(id(node))
    if hasattr(node, "tex_coord") and hasattr(node, "index"):
        yield node
        return
    if isinstance(node, dict):
        values = node.values()
    elif isinstance(node, (list, tuple)):
        values = node
    elif hasattr(node, "extension") and hasattr(node, "name"):  # gltf2_io_extensions.Extension
        values = [node.extension]
    elif hasattr(node, "__dict__"):
        values = [v for k, v in vars(node).items() if not k.startswith("_")]
    else:
        return
    for value in values:
        yield from _texture_infos(value, seen)


class LightmapExport:
    """What one export shares between nodes: lightmap textures per Blender image, clean
    materials per Blender material, material copies, mesh copies."""

    def __init__(self):
        self.textures = {}    # Blender image name -> (gltf2_io.Texture, scale)
        self.clean = {}       # Blender material name -> temporary clean copy
        self.materials = {}   # (id(glTF material), image name, order) -> copy with MOZ_lightmap
        self.meshes = {}      # (id(glTF mesh), image name, order) -> mesh copy
        self.report = {"objects": [], "cleaned": [], "skipped": {}}

    # ------------------------------------------------------------------ lightmap texture
    def texture(self, image, export_settings):
        if image.name in self.textures:
            return self.textures[image.name]
        from io_scene_gltf2.io.com import gltf2_io
        from io_scene_gltf2.io.exp.binary_data import BinaryData
        from io_scene_gltf2.io.exp.image_data import ImageData

        rgba = images_mod.read_pixels(image)
        data, scale = encoding.encode_png16(rgba[..., :3])
        name = image.name + "_lightmap"
        uri = buffer_view = None
        if export_settings["gltf_format"] == "GLTF_SEPARATE":
            from io_scene_gltf2.blender.exp.material.image import set_real_uri
            uri = ImageData(data=data, mime_type="image/png", name=name)
            set_real_uri(uri, export_settings)  # file name in the texture folder
        else:
            buffer_view = BinaryData(data=data)
        gltf_image = gltf2_io.Image(buffer_view=buffer_view, extensions=None, extras=None,
                                    mime_type="image/png", name=name, uri=uri)
        sampler = gltf2_io.Sampler(extensions=None, extras=None, mag_filter=LINEAR,
                                   min_filter=LINEAR, name=None, wrap_s=CLAMP_TO_EDGE,
                                   wrap_t=CLAMP_TO_EDGE)
        texture = gltf2_io.Texture(extensions=None, extras=None, name=None, sampler=sampler,
                                   source=gltf_image)
        self.textures[image.name] = (texture, scale)
        return self.textures[image.name]

    # ------------------------------------------------------------------ materials
    def _clean_material(self, blender_material):
        """A temporary copy of ``blender_material`` without the add-on's nodes (None when
        the material has none: it exports as it is)."""
        if blender_material.name in self.clean:
            return self.clean[blender_material.name]
        clean = None
        tree = blender_material.node_tree
        if tree is not None and material_mod._our_nodes(tree):
            clean = blender_material.copy()
            clean[_TMP_MARK] = True
            clean.use_fake_user = False
            material_mod.remove_lightmap_nodes(clean)
        self.clean[blender_material.name] = clean
        return clean

    def _base_material(self, gltf_material, blender_material, blender_mesh, export_settings):
        """The glTF material the exporter writes for ``blender_material`` on this mesh
        without the lightmap nodes (texCoord per Blender UV layer)."""
        clean = self._clean_material(blender_material) if blender_material is not None else None
        if clean is None:
            return gltf_material
        from io_scene_gltf2.blender.exp.material.materials import (gather_material,
                                                                    get_final_material)
        base, info = gather_material(clean, export_settings)
        if base is None:
            return gltf_material
        try:
            final = get_final_material(blender_mesh, clean, {}, base, info["uv_info"],
                                       export_settings)
        except (KeyError, IndexError):  # a UV from a custom attribute: keep the exporter's
            final = base
        final.name = gltf_material.name  # the temporary copy's name is 'Name.001'
        return final

    def material(self, gltf_material, blender_material, blender_mesh, image, order,
                 export_settings):
        from io_scene_gltf2.io.com.gltf2_io_extensions import Extension
        from io_scene_gltf2.blender.exp.material.materials import \
            get_new_material_texture_shared

        base = self._base_material(gltf_material, blender_material, blender_mesh,
                                   export_settings)
        key = (id(base), image.name, tuple(order))
        if key in self.materials:
            return self.materials[key]
        result = copy.deepcopy(base)
        get_new_material_texture_shared(base, result)  # share textures, not copies
        new_of_old = {}
        for new, old in enumerate(order):
            new_of_old.setdefault(old, new)
        for info in _texture_infos(result):
            info.tex_coord = new_of_old.get(info.tex_coord or 0, info.tex_coord) or None
        texture, scale = self.texture(image, export_settings)
        result.extensions = dict(result.extensions or {})
        result.extensions[EXTENSION_NAME] = Extension(
            name=EXTENSION_NAME,
            extension={"index": texture, "texCoord": LIGHTMAP_TEXCOORD, "intensity": scale},
            required=False)
        self.materials[key] = result
        return result

    # ------------------------------------------------------------------ nodes
    def node(self, gltf_node, blender_object, export_settings):
        ob = getattr(blender_object, "original", blender_object)
        if gltf_node.mesh is None or ob is None or ob.type != "MESH":
            return
        pg = getattr(ob, "photon_gather", None)
        image = pg.lightmap if pg is not None else None
        if image is None:
            self._unbaked(gltf_node, ob, export_settings)
            return
        log = export_settings["log"]
        if 0 in tuple(image.size):
            self._skip(ob, f"its lightmap image '{image.name}' has no pixels (file missing?)", log)
            return
        uv_name = lightmap_uv_name(ob)
        layers = ob.data.uv_layers
        k = layers.find(uv_name)
        if k < 0:
            self._skip(ob, f"no UV layer '{uv_name}'", log)
            return
        n = len(layers)
        mesh = gltf_node.mesh
        names = [f"TEXCOORD_{i}" for i in range(n)]
        if any(not all(name in p.attributes for name in names) for p in mesh.primitives):
            self._skip(ob, "the export has no UV coordinates (turn on Include > Data > UVs)", log)
            return
        order = texcoord_order(n, k)
        key = (id(mesh), image.name, tuple(order))
        if key not in self.meshes:
            self.meshes[key] = self._mesh_copy(mesh, ob, export_settings, image, order)
        gltf_node.mesh = self.meshes[key]
        self.report["objects"].append(ob.name)

    def _unbaked(self, gltf_node, ob, export_settings):
        """An object without a lightmap keeps its mesh and materials exactly, unless one of
        its materials carries the add-on's nodes (a material shared with baked objects):
        that one is exported without them, as before the bake. The plain exporter would
        write the lightmap as its emissive texture, read through a UV layer this object
        does not have (the glTF validator's MESH_PRIMITIVE_TOO_FEW_TEXCOORDS)."""
        wired = [slot.material for slot in ob.material_slots
                 if slot.material is not None and slot.material.node_tree is not None
                 and material_mod._our_nodes(slot.material.node_tree)]
        if not wired:
            return
        key = (id(gltf_node.mesh), None, None)
        if key not in self.meshes:
            self.meshes[key] = self._mesh_copy(gltf_node.mesh, ob, export_settings)
        gltf_node.mesh = self.meshes[key]
        self.report["cleaned"].append(ob.name)

    def _mesh_copy(self, mesh, ob, export_settings, image=None, order=None):
        """A copy of the glTF mesh: with ``image``, TEXCOORDs in ``order`` and materials
        with MOZ_lightmap; without, only the materials cleaned of the add-on's nodes."""
        by_name = {slot.material.name: slot.material for slot in ob.material_slots
                   if slot.material is not None}
        new_mesh = copy.copy(mesh)
        new_mesh.primitives = []
        for prim in mesh.primitives:
            q = copy.copy(prim)
            if order is not None:
                n_old = len(set(order))
                texcoords = [prim.attributes[f"TEXCOORD_{i}"] for i in range(n_old)]
                attributes, placed = {}, False
                for name, accessor in prim.attributes.items():
                    if not name.startswith("TEXCOORD_"):
                        attributes[name] = accessor
                    elif not placed:  # all TEXCOORDs where the first one was, in glTF order
                        for j, old in enumerate(order):
                            attributes[f"TEXCOORD_{j}"] = texcoords[old]
                        placed = True
                q.attributes = attributes
            if prim.material is not None:
                blender_material = by_name.get(prim.material.name)
                if image is not None:
                    q.material = self.material(prim.material, blender_material, ob.data,
                                               image, order, export_settings)
                else:
                    q.material = self._base_material(prim.material, blender_material,
                                                     ob.data, export_settings)
            elif image is not None:
                self._skip(ob, "a primitive without material (MOZ_lightmap is a material "
                           "extension)", export_settings["log"])
            new_mesh.primitives.append(q)
        return new_mesh

    def _skip(self, ob, why, log):
        self.report["skipped"][ob.name] = why
        log.warning(f"Photon Gather: lightmap of '{ob.name}' not exported: {why}")


def export_enabled(scene):
    """The export option (``Scene.photon_gather_gltf.lightmaps``); False while the add-on
    is not registered."""
    props = getattr(scene, "photon_gather_gltf", None) if scene is not None else None
    return bool(props is not None and props.lightmaps)


#: what the last export did: {"objects": [with MOZ_lightmap], "cleaned": [unbaked objects
#: whose shared material lost the lightmap nodes], "skipped": {name: why}}
last_report = {"objects": [], "cleaned": [], "skipped": {}}


class glTF2ExportUserExtension:
    """The user extension io_scene_gltf2 instantiates once per export."""

    def __init__(self):
        self.enabled = export_enabled(bpy.context.scene)
        self.state = LightmapExport()

    def pre_export_hook(self, export_settings):
        if self.enabled:
            remove_temporary_materials()  # left by an export that failed half-way

    def gather_node_hook(self, gltf2_node, blender_object, export_settings):
        if self.enabled:
            self.state.node(gltf2_node, blender_object, export_settings)

    def post_export_hook(self, export_settings):
        global last_report
        if self.enabled:
            remove_temporary_materials()
            last_report = self.state.report
