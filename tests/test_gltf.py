"""glTF export of the lightmaps (issue 14, docs/gltf.md) through Blender's own exporter.

One small bake (the Cornell box's five walls and a poster quad in one scene atlas; the two
boxes stay unbaked: the short one with a material of its own, the tall one sharing the
walls' white material) is exported three times:
with the hook, with the export option off, and with the hook not discoverable at all (the
package's entry taken out of ``preferences.addons``: what the exporter does without the
add-on). The files are read back with json and numpy only."""
import base64
import hashlib
import json
import math
import os
import pathlib
import shutil
import subprocess
import sys

import bmesh
import bpy
import mathutils
import numpy as np
import pytest

import photon_gather
from photon_gather.operators import gltf as gltf_mod
from photon_gather.operators.gltf import encoding
from photon_gather.operators.gltf.export import texcoord_order
from photon_gather.operators import images as images_mod
from devkit import scenes
from support.bake_helpers import configure, select_only

ROOT = pathlib.Path(photon_gather.__file__).resolve().parent
WALLS = ("Floor", "Ceiling", "BackWall", "LeftWall", "RightWall")
UNBAKED = ("ShortBox", "TallBox")
BAKED = WALLS + ("Poster",)
# float32 UVs: the exporter computes 1 - v in float32, so a coordinate differs from the
# float64 1 - v by at most one float32 ulp at 1.0 (6e-8); 1e-6 leaves room and is still
# a thousandth of a texel at 1024^2.
UV_TOL = 1e-6
COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16,
             5125: np.uint32, 5126: np.float32}
WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


# ------------------------------------------------------------------ reading a .gltf back
class Gltf:
    """A .gltf with separate .bin and images, read back with json and numpy."""

    def __init__(self, path):
        self.path = pathlib.Path(path)
        self.json = json.loads(self.path.read_text())
        self.buffers = [self._uri_bytes(b["uri"]) for b in self.json.get("buffers", [])]

    def _uri_bytes(self, uri):
        if uri.startswith("data:"):
            return base64.b64decode(uri.split(",", 1)[1])
        return (self.path.parent / uri).read_bytes()

    def accessor(self, index):
        acc = self.json["accessors"][index]
        view = self.json["bufferViews"][acc["bufferView"]]
        dtype = np.dtype(COMPONENT[acc["componentType"]]).newbyteorder("<")
        width = WIDTH[acc["type"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        stride = view.get("byteStride", dtype.itemsize * width)
        raw = self.buffers[view["buffer"]]
        rows = [np.frombuffer(raw, dtype=dtype, count=width, offset=start + i * stride)
                for i in range(acc["count"])]
        return np.array(rows).reshape(acc["count"], width)

    def node(self, name):
        return next(n for n in self.json["nodes"] if n.get("name") == name)

    def primitives(self, name):
        return self.json["meshes"][self.node(name)["mesh"]]["primitives"]

    def material(self, index):
        return self.json["materials"][index]

    def image_bytes(self, texture_index):
        return self.image_data(self.json["textures"][texture_index]["source"])

    def image_data(self, image_index):
        image = self.json["images"][image_index]
        if "uri" in image:
            return self._uri_bytes(image["uri"])
        view = self.json["bufferViews"][image["bufferView"]]
        start = view.get("byteOffset", 0)
        return self.buffers[view["buffer"]][start:start + view["byteLength"]]

    def resolved(self, value):
        """``value`` (part of the JSON) with every index into another array replaced by
        what it points to (accessors by their data's hash, images by their bytes' hash):
        two exports compare equal whatever order their arrays are in."""
        return _resolve(self, value)


_REFS = {"mesh": "meshes", "material": "materials", "indices": "accessors",
         "sampler": "samplers", "source": "images", "skin": "skins", "camera": "cameras"}


def _resolve(g, value, key=None):
    j = g.json
    if key == "attributes":
        return {name: _accessor_digest(g, i) for name, i in value.items()}
    if key == "indices":
        return _accessor_digest(g, value)
    if key in _REFS and isinstance(value, int):
        target = j[_REFS[key]][value]
        if key == "source":
            return hashlib.sha256(g.image_data(value)).hexdigest()
        return _resolve(g, target)
    if key == "index" and isinstance(value, int):  # textureInfo.index
        return _resolve(g, j["textures"][value])
    if key == "children":
        return [j["nodes"][i].get("name") for i in value]
    if isinstance(value, dict):
        return {k: _resolve(g, v, k) for k, v in value.items()}
    if isinstance(value, list):
        return [_resolve(g, v) for v in value]
    return value


def _accessor_digest(g, index):
    acc = dict(g.json["accessors"][index])
    acc.pop("bufferView", None)
    acc.pop("byteOffset", None)
    acc["data"] = hashlib.sha256(g.accessor(index).tobytes()).hexdigest()
    return acc


# ------------------------------------------------------------------ the scene
def _poster(name="Poster"):
    """A small quad 1 cm in front of the back wall, facing into the box (-y), with two UV
    layers: the lightmap layer first (made before the bake, the bake re-unwraps it in
    place) and 'Detail' second, through which an image texture gives the base colour."""
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.2)
    bmesh.ops.rotate(bm, verts=bm.verts, cent=(0, 0, 0),
                     matrix=mathutils.Matrix.Rotation(math.radians(90), 3, "X"))
    bmesh.ops.translate(bm, vec=(0.0, 0.49, 0.6), verts=bm.verts)
    mesh = bpy.data.meshes.new(name)
    bm.to_mesh(mesh)
    bm.free()
    mesh.uv_layers.new(name="PhotonLightmap")
    detail = mesh.uv_layers.new(name="Detail")
    for loop_uv in detail.uv:  # a layout of its own: (u, v) -> (0.5 u, 0.25 + 0.5 v)
        u, v = loop_uv.vector
        loop_uv.vector = (0.5 * u, 0.25 + 0.5 * v)
    ob = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(ob)
    mat = scenes.make_material("PosterMat", 0.5)
    art = bpy.data.images.new("PosterArt", 4, 4)
    art.pixels.foreach_set(np.linspace(0.1, 0.9, 64, dtype=np.float32))
    art.pack()
    tree = mat.node_tree
    tex = tree.nodes.new("ShaderNodeTexImage")
    tex.image = art
    uv = tree.nodes.new("ShaderNodeUVMap")
    uv.uv_map = "Detail"
    tree.links.new(uv.outputs["UV"], tex.inputs["Vector"])
    bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    mesh.materials.append(mat)
    return ob


def _blender_corners(ob, layer_names):
    """Per loop: position in glTF axes (x, z, -y; object space) and each named layer's
    UV in glTF convention (u, 1 - v), as one (loops, 3 + 2k) array."""
    mesh = ob.data
    co = np.array([mesh.vertices[l.vertex_index].co[:] for l in mesh.loops])
    cols = [co[:, 0:1], co[:, 2:3], -co[:, 1:2]]
    for name in layer_names:
        uv = np.array([d.vector[:] for d in mesh.uv_layers[name].uv], dtype=np.float64)
        cols += [uv[:, 0:1], 1.0 - uv[:, 1:2]]
    return np.hstack(cols)


def _export(path, **kw):
    # Object-space positions (no transform baked in), separate files.
    result = bpy.ops.export_scene.gltf(filepath=str(path), export_format="GLTF_SEPARATE",
                                       export_yup=True, **kw)
    assert result == {"FINISHED"}
    return Gltf(path)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    if not hasattr(bpy.types.Scene, "photon_gather"):
        photon_gather.register()
    scenes.reset()
    made = scenes.cornell_box()
    made["ShortBox"].data.materials[0] = scenes.make_material("BoxMat", 0.6)
    floor = made["Floor"]
    floor.data.uv_layers.new(name="UVMap")  # a layer before the lightmap's: order [0, 1]
    poster = _poster()                       # lightmap layer first: order [1, 0]
    objects = [made[n] for n in WALLS] + [poster]
    configure(photons=20_000, resolution=32, atlas="SCENE")
    select_only(objects)
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    obs = {n: bpy.data.objects[n] for n in BAKED + UNBAKED}
    image = obs["Floor"].photon_gather.lightmap
    assert all(obs[n].photon_gather.lightmap == image for n in BAKED)
    assert all(obs[n].photon_gather.lightmap is None for n in UNBAKED)
    info = {
        "layers": {n: [l.name for l in obs[n].data.uv_layers] for n in BAKED + UNBAKED},
        "corners": {n: _blender_corners(obs[n], [l.name for l in obs[n].data.uv_layers])
                    for n in BAKED},
        "lightmap": images_mod.read_pixels(image)[..., :3].astype(np.float64),
    }
    out = tmp_path_factory.mktemp("gltf")
    info["with"] = _export(out / "with" / "scene.gltf")
    info["materials_after"] = sorted(m.name for m in bpy.data.materials)
    bpy.context.scene.photon_gather_gltf.lightmaps = False
    info["option_off"] = _export(out / "off" / "scene.gltf")
    bpy.context.scene.photon_gather_gltf.lightmaps = True
    addons = bpy.context.preferences.addons
    entry = addons.get(gltf_mod._PACKAGE)
    addons.remove(entry)  # the exporter no longer finds the hook: the plain exporter
    try:
        info["without"] = _export(out / "without" / "scene.gltf")
    finally:
        gltf_mod.ensure_discoverable()
    info["glb"] = out / "glb" / "scene.glb"
    info["glb"].parent.mkdir()
    assert bpy.ops.export_scene.gltf(filepath=str(info["glb"]), export_format="GLB") == \
        {"FINISHED"}
    gltf_mod.unregister()  # the glTF part of the add-on off: the export is plain again
    try:
        info["unregistered"] = _export(out / "unregistered" / "scene.gltf")
    finally:
        gltf_mod.register()
    info["out"] = out
    yield info
    scenes.reset()


# ------------------------------------------------------------------ unit: UV order
@pytest.mark.parametrize("n, k, order", [(1, 0, [0, 0]), (2, 1, [0, 1]), (2, 0, [1, 0]),
                                         (3, 2, [0, 2, 1]), (3, 0, [1, 0, 2])])
def test_texcoord_order_puts_the_lightmap_layer_at_1(n, k, order):
    assert texcoord_order(n, k) == order
    assert sorted(set(order)) == list(range(n))


# ------------------------------------------------------------------ encoding
def test_png16_round_trip_error_is_half_a_step():
    rng = np.random.default_rng(1)
    # Five decades of range, as between a lit wall and a dark corner.
    rgb = 10.0 ** rng.uniform(-4, 1, size=(37, 53, 3))
    data, scale = encoding.encode_png16(rgb)
    assert scale == pytest.approx(rgb.max())
    decoded = encoding.decode_lightmap(data, scale)
    err = np.abs(decoded - rgb)
    # round(x * 65535) is within half a code of x * 65535, plus float64 rounding.
    assert err.max() <= scale / (2 * encoding.LEVELS) * (1 + 1e-9)
    # ... and the error is not zero: the quantisation is really there (>= 40 % of the bound
    # over 5,883 uniform residuals, whose maximum is within 0.1 % of the bound).
    assert err.max() >= 0.4 * scale / (2 * encoding.LEVELS)
    # Bottom row of Blender's pixels is the PNG's last row (glTF v = 1 - v_blender).
    codes, depth = encoding.decode_png(data)
    assert depth == 16 and codes.shape == (37, 53, 3)
    np.testing.assert_array_equal(codes[-1], encoding.quantize(rgb[0], scale))


def test_blender_reads_the_png_as_the_decoder_does(tmp_path):
    """An independent decoder (Blender's image loader, 16-bit PNG -> float) agrees."""
    rng = np.random.default_rng(2)
    rgb = rng.uniform(0, 3.0, size=(8, 12, 3))
    data, scale = encoding.encode_png16(rgb)
    path = tmp_path / "lm.png"
    path.write_bytes(data)
    image = bpy.data.images.load(str(path))
    try:
        image.colorspace_settings.name = "Non-Color"
        assert image.is_float  # loaded at 16 bits, not cut to 8
        px = images_mod.read_pixels(image)[..., :3].astype(np.float64) * scale
        # Blender stores the float in float32: 6e-8 relative on top of our half step.
        assert np.abs(px - rgb).max() <= scale * (0.5 / encoding.LEVELS + 1e-6)
        np.testing.assert_allclose(px, encoding.decode_lightmap(data, scale),
                                   rtol=0, atol=scale * 1e-6)
    finally:
        bpy.data.images.remove(image)


# ------------------------------------------------------------------ the export
def _moz(g, name):
    """MOZ_lightmap of every primitive of node ``name``."""
    return [g.material(p["material"]).get("extensions", {}).get("MOZ_lightmap")
            for p in g.primitives(name)]


def test_every_baked_material_has_moz_lightmap_on_texcoord_1(exported):
    g = exported["with"]
    assert "MOZ_lightmap" in g.json["extensionsUsed"]
    assert "MOZ_lightmap" not in g.json.get("extensionsRequired", [])
    textures = set()
    for name in BAKED:
        for moz in _moz(g, name):
            assert moz is not None, name
            assert moz["texCoord"] == 1
            assert moz["intensity"] > 0
            textures.add(moz["index"])
    # One atlas, one image: every baked material points at the same texture.
    assert len(textures) == 1
    assert len({g.json["textures"][t]["source"] for t in textures}) == 1


def test_texcoord_1_is_the_lightmap_layer_with_v_flipped(exported):
    g = exported["with"]
    layers = exported["layers"]
    assert layers["Floor"] == ["UVMap", "PhotonLightmap"]
    assert layers["Poster"] == ["PhotonLightmap", "Detail"]
    assert layers["Ceiling"] == ["PhotonLightmap"]
    for name in BAKED:
        names = layers[name]
        k = names.index("PhotonLightmap")
        expected_layers = [names[i] for i in texcoord_order(len(names), k)]
        corners = exported["corners"][name]  # position, then (u, 1 - v) per layer
        blender = np.hstack([corners[:, :3]] + [corners[:, 3 + 2 * names.index(l):
                                                        5 + 2 * names.index(l)]
                                                for l in expected_layers])
        for prim in g.primitives(name):
            attrs = prim["attributes"]
            assert sorted(a for a in attrs if a.startswith("TEXCOORD_")) == \
                [f"TEXCOORD_{j}" for j in range(len(expected_layers))]
            got = np.hstack([g.accessor(attrs["POSITION"])] +
                            [g.accessor(attrs[f"TEXCOORD_{j}"])
                             for j in range(len(expected_layers))]).astype(np.float64)
            # Every exported vertex is one of the mesh's corners (position and all its
            # UVs), and every corner is exported: compare the two sets both ways.
            d = np.abs(got[:, None, :] - blender[None, :, :]).max(axis=2)
            assert d.min(axis=1).max() < UV_TOL, name
            assert d.min(axis=0).max() < UV_TOL, name


def test_decoded_image_equals_the_baked_lightmap(exported):
    g = exported["with"]
    moz = _moz(g, "Floor")[0]
    data = g.image_bytes(moz["index"])
    codes, depth = encoding.decode_png(data)
    assert depth == 16
    lightmap = exported["lightmap"]
    assert codes.shape == lightmap.shape
    decoded = encoding.decode_lightmap(data, moz["intensity"])
    # intensity is the image's peak, and the stored error is at most half a 16-bit step
    # of it (the float32 pixels add ~6e-8 relative).
    assert moz["intensity"] == pytest.approx(lightmap.max(), rel=1e-6)
    err = np.abs(decoded - lightmap)
    assert err.max() <= moz["intensity"] * (0.5 / encoding.LEVELS + 1e-7)
    # The typical relative error: |error| is uniform in [0, half a step] (mean a quarter
    # step, 3.8e-6 s) and the median covered texel is ~0.4 s here, so ~1e-5; 3e-5 is the
    # level the median reaches once two of the 16 bits are lost (4x the step).
    covered = lightmap > 0
    assert covered.mean() > 0.5
    assert np.median(err[covered] / lightmap[covered]) < 3e-5


def test_an_engine_reads_each_triangle_where_blender_does(exported):
    """The two flips together (TEXCOORD_1's v and the PNG's rows): at every triangle's
    centroid an engine's lookup (glTF: texel (floor(u W), floor(v H)) counted from the
    image's top row) hits the texel Blender's lookup does (from the bottom row, Blender's
    UV), so it reads the same value. Either flip alone would read the mirrored row."""
    g = exported["with"]
    lightmap = exported["lightmap"]
    h, w, _ = lightmap.shape
    for name in ("Floor", "Poster", "LeftWall"):
        (prim,) = g.primitives(name)
        moz = g.material(prim["material"])["extensions"]["MOZ_lightmap"]
        png, _ = encoding.decode_png(g.image_bytes(moz["index"]))  # top row first
        uv = g.accessor(prim["attributes"]["TEXCOORD_1"]).astype(np.float64)
        tris = g.accessor(prim["indices"]).reshape(-1, 3)
        centre = uv[tris].mean(axis=1)                              # glTF (u, v)
        x = np.clip((centre[:, 0] * w).astype(int), 0, w - 1)
        engine = png[np.clip((centre[:, 1] * h).astype(int), 0, h - 1), x]
        engine = engine[..., :3] / encoding.LEVELS * moz["intensity"]
        v_blender = 1.0 - centre[:, 1]
        blender = lightmap[np.clip((v_blender * h).astype(int), 0, h - 1), x]
        assert np.abs(engine - blender).max() <= moz["intensity"] * (0.5 / encoding.LEVELS
                                                                     + 1e-7), name
        mirrored = lightmap[h - 1 - np.clip((v_blender * h).astype(int), 0, h - 1), x]
        assert np.abs(mirrored - blender).max() > 0.01 * moz["intensity"], name


def test_baked_material_is_the_original_without_the_lightmap_emission(exported):
    """The add-on's nodes make the plain exporter write the lightmap as an 8-bit emissive
    texture; with the hook the baked material is the material as it was before the bake
    (no emission) plus MOZ_lightmap, and textures follow their UV layer to its new
    TEXCOORD."""
    g, plain = exported["with"], exported["without"]
    for name in BAKED:
        for prim, plain_prim in zip(g.primitives(name), plain.primitives(name)):
            mat = g.material(prim["material"])
            assert "emissiveTexture" not in mat and "emissiveFactor" not in mat, name
            assert "emissiveTexture" in plain.material(plain_prim["material"])
    poster = g.material(g.primitives("Poster")[0]["material"])
    plain_poster = plain.material(plain.primitives("Poster")[0]["material"])
    # 'Detail' is Blender layer 1 (plain TEXCOORD_1) and glTF TEXCOORD_0 with the hook.
    assert plain_poster["pbrMetallicRoughness"]["baseColorTexture"].get("texCoord", 0) == 1
    assert poster["pbrMetallicRoughness"]["baseColorTexture"].get("texCoord", 0) == 0
    floor = g.material(g.primitives("Floor")[0]["material"])
    assert floor["pbrMetallicRoughness"]["baseColorFactor"][:3] == pytest.approx(
        [0.73, 0.73, 0.73], abs=1e-6)
    # The temporary clean materials are gone again.
    assert not [m for m in exported["materials_after"] if "001" in m]


def test_unbaked_objects_export_exactly_as_without_the_extension(exported):
    g, plain = exported["with"], exported["without"]
    # The short box's material is its own: node, mesh, accessors' data, material, all equal.
    assert g.resolved(g.node("ShortBox")) == plain.resolved(plain.node("ShortBox"))
    assert "MOZ_lightmap" not in json.dumps(g.resolved(g.node("ShortBox")))
    # The tall box shares 'White' with the walls: the same node and mesh data, and the
    # material is 'White' as before the bake (the plain exporter gives it the lightmap as
    # emissive texture on a TEXCOORD_0 the box does not have).
    ours, theirs = g.resolved(g.node("TallBox")), plain.resolved(plain.node("TallBox"))
    mat, plain_mat = ours["mesh"]["primitives"][0].pop("material"), \
        theirs["mesh"]["primitives"][0].pop("material")
    assert ours == theirs
    assert "emissiveTexture" in plain_mat and "emissiveTexture" not in mat
    assert "MOZ_lightmap" not in json.dumps(mat)
    for key in ("emissiveTexture", "emissiveFactor"):
        plain_mat.pop(key)
    assert mat == plain_mat
    floor = g.resolved(g.node("Floor"))["mesh"]["primitives"][0]["material"]
    floor["extensions"].pop("MOZ_lightmap")
    assert mat == floor  # the walls' White, minus the lightmap


def test_option_off_is_the_plain_export(exported):
    off, plain = exported["option_off"], exported["without"]
    assert "MOZ_lightmap" not in off.path.read_text()
    assert "MOZ_lightmap" not in off.json.get("extensionsUsed", [])
    assert off.json == plain.json
    assert off.buffers == plain.buffers


def test_unregistered_is_the_plain_export(exported):
    off, plain = exported["unregistered"], exported["without"]
    assert off.json == plain.json
    assert off.buffers == plain.buffers


def test_glb_embeds_the_same_image(exported):
    raw = exported["glb"].read_bytes()
    length = int.from_bytes(raw[12:16], "little")
    doc = json.loads(raw[20:20 + length])
    floor = next(n for n in doc["nodes"] if n["name"] == "Floor")
    material = doc["materials"][doc["meshes"][floor["mesh"]]["primitives"][0]["material"]]
    moz = material["extensions"]["MOZ_lightmap"]
    image = doc["images"][doc["textures"][moz["index"]]["source"]]
    assert image["mimeType"] == "image/png" and "uri" not in image
    view = doc["bufferViews"][image["bufferView"]]
    bin_start = 20 + length + 8
    start = bin_start + view.get("byteOffset", 0)
    decoded = encoding.decode_lightmap(raw[start:start + view["byteLength"]], moz["intensity"])
    assert np.abs(decoded - exported["lightmap"]).max() <= \
        moz["intensity"] * (0.5 / encoding.LEVELS + 1e-7)


def test_the_option_is_drawn_in_the_exporters_panel(exported):
    import io_scene_gltf2
    draw = io_scene_gltf2.exporter_extension_layout_draw[gltf_mod._PANEL_KEY]
    record = []

    class Stub:
        use_property_split = True

        def panel(self, idname, default_closed=False):
            return Stub(), Stub()

        def prop(self, data, name, **kw):
            assert hasattr(data, name)
            record.append((data, name))

        def label(self, **kw):
            pass

    draw(bpy.context, Stub())
    assert record == [(bpy.context.scene.photon_gather_gltf, "lightmaps")]


def test_per_object_atlas_one_image_per_object_shared_material(tmp_path):
    """Per-object atlas, two walls sharing one material: each gets its own image and its
    own copy of the material (same name), each with its own intensity."""
    scenes.reset()
    made = scenes.cornell_box(with_camera=False)
    pair = [made["LeftWall"], made["RightWall"]]
    pair[1].data.materials[0] = pair[0].data.materials[0]  # both red
    configure(photons=20_000, resolution=16, atlas="OBJECT")
    select_only(pair)
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    images = {ob.name: ob.photon_gather.lightmap for ob in pair}
    assert images["LeftWall"] != images["RightWall"]
    g = _export(tmp_path / "scene.gltf")
    seen = {}
    for ob in pair:
        (moz,) = _moz(g, ob.name)
        lightmap = images_mod.read_pixels(images[ob.name])[..., :3].astype(np.float64)
        decoded = encoding.decode_lightmap(g.image_bytes(moz["index"]), moz["intensity"])
        assert np.abs(decoded - lightmap).max() <= \
            moz["intensity"] * (0.5 / encoding.LEVELS + 1e-7)
        seen[ob.name] = (g.primitives(ob.name)[0]["material"], moz["index"], moz["intensity"])
    (m1, t1, s1), (m2, t2, s2) = seen.values()
    assert m1 != m2 and t1 != t2 and s1 != s2
    assert g.material(m1)["name"] == g.material(m2)["name"] == "Red"
    scenes.reset()


def test_objects_sharing_a_mesh_export_their_own_lightmaps(tmp_path):
    """Two boxes sharing one mesh in the scene atlas (each baked into an image of its
    own): each node's primitives get a material with its own image, decoded to its own
    lightmap."""
    scenes.reset()
    made = scenes.cornell_box(with_camera=False)
    tall, short = made["TallBox"], made["ShortBox"]
    old = short.data
    short.data = tall.data  # the short box now is a second tall box
    bpy.data.meshes.remove(old)
    configure(photons=20_000, resolution=16, atlas="SCENE")
    select_only([made["Floor"], tall, short])
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    images = {ob.name: ob.photon_gather.lightmap for ob in (tall, short)}
    assert images["TallBox"] != images["ShortBox"]
    g = _export(tmp_path / "scene.gltf")
    seen = {}
    for ob in (tall, short):
        (moz,) = _moz(g, ob.name)
        lightmap = images_mod.read_pixels(images[ob.name])[..., :3].astype(np.float64)
        decoded = encoding.decode_lightmap(g.image_bytes(moz["index"]), moz["intensity"])
        assert np.abs(decoded - lightmap).max() <= \
            moz["intensity"] * (0.5 / encoding.LEVELS + 1e-7)
        seen[ob.name] = moz["index"]
    assert seen["TallBox"] != seen["ShortBox"]
    if shutil.which("node") is not None and VALIDATOR.is_dir():
        report = _validate(tmp_path / "scene.gltf")
        assert report["issues"]["numErrors"] == 0, report["issues"]["messages"]
    scenes.reset()


_INSTALLED = """
import json, sys
import bpy
import addon_utils, numpy as np
out, module = sys.argv[-2:]
assert addon_utils.enable(module, default_set=True) is not None
assert module in bpy.context.preferences.addons.keys()
package = sys.modules[module]
assert package.operators.gltf._PACKAGE == module
assert not package.operators.gltf._added_addon_entry  # Blender named it there itself
bpy.ops.mesh.primitive_plane_add()
ob = bpy.context.active_object
ob.data.uv_layers.active.name = "PhotonLightmap"
ob.data.materials.append(bpy.data.materials.new("M"))
image = bpy.data.images.new("LM", 4, 4, float_buffer=True)
image.pixels.foreach_set(np.full(64, 0.25, dtype=np.float32))
ob.photon_gather.lightmap = image
def export(name):
    bpy.ops.export_scene.gltf(filepath=out + "/" + name + ".gltf", export_format="GLTF_SEPARATE")
    return json.load(open(out + "/" + name + ".gltf"))
on = export("on")
addon_utils.disable(module, default_set=True)
assert module not in bpy.context.preferences.addons.keys()
off = export("off")
def plane_material(doc):
    node = next(n for n in doc["nodes"] if n["name"] == ob.name)
    return doc["materials"][doc["meshes"][node["mesh"]]["primitives"][0]["material"]]
print(json.dumps({"on": plane_material(on), "off": plane_material(off),
                  "used": on.get("extensionsUsed", []), "off_used": off.get("extensionsUsed", [])}))
"""


@pytest.mark.parametrize("folder, module", [
    ("scripts/addons", "photon_gather"),                                # legacy add-on
    ("extensions/user_default", "bl_ext.user_default.photon_gather"),  # extension
])
def test_installed_addon_is_found_by_the_exporter_and_disabling_turns_it_off(
        tmp_path, folder, module):
    """The real paths: the folder in a user add-on or extension folder, enabled with
    addon_utils (Blender puts it in preferences.addons itself), in a fresh process."""
    (tmp_path / folder).mkdir(parents=True)
    (tmp_path / folder / "photon_gather").symlink_to(ROOT, target_is_directory=True)
    (tmp_path / "scripts").mkdir(exist_ok=True)
    env = dict(os.environ, BLENDER_USER_SCRIPTS=str(tmp_path / "scripts"),
               BLENDER_USER_EXTENSIONS=str(tmp_path / "extensions"),
               BLENDER_USER_CONFIG=str(tmp_path / "config"))
    script = tmp_path / "installed.py"
    script.write_text(_INSTALLED)
    run = subprocess.run([sys.executable, str(script), str(tmp_path), module], env=env,
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    moz = result["on"]["extensions"]["MOZ_lightmap"]
    assert moz["texCoord"] == 1 and moz["intensity"] == pytest.approx(0.25)
    assert "MOZ_lightmap" in result["used"]
    assert "MOZ_lightmap" not in json.dumps(result["off"]) and \
        "MOZ_lightmap" not in result["off_used"]


# ------------------------------------------------------------------ the validator
VALIDATOR = ROOT / "tools" / "gltf_validator" / "node_modules" / "gltf-validator"


@pytest.mark.skipif(shutil.which("node") is None or not VALIDATOR.is_dir(),
                    reason="gltf-validator not installed (make test installs it where npm exists: "
                           "npm ci --prefix tools/gltf_validator)")
def test_khronos_validator_reports_no_errors(exported):
    report = _validate(exported["with"].path)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"]
    assert report["issues"]["numWarnings"] == 0, report["issues"]["messages"]
    assert "MOZ_lightmap" in report["info"]["extensionsUsed"]
    # Without the hook the file is invalid, for the tall box only (shared 'White' with
    # the lightmap as emissive texture, no UVs): what the hook's clean material fixes.
    errors = [m for m in _validate(exported["without"].path)["issues"]["messages"]
              if m["severity"] == 0]
    assert {m["code"] for m in errors} == {"MESH_PRIMITIVE_TOO_FEW_TEXCOORDS"}
    tall = exported["without"].node("TallBox")["mesh"]
    assert {m["pointer"] for m in errors} == {f"/meshes/{tall}/primitives/0/material"}


def _validate(path):
    script = ("const v=require(process.argv[1]);const fs=require('fs');const p=require('path');"
              "const f=process.argv[2];"
              "v.validateBytes(new Uint8Array(fs.readFileSync(f)),{uri:f,maxIssues:100,"
              "externalResourceFunction:(u)=>new Promise((ok,no)=>{fs.readFile(p.join("
              "p.dirname(f),decodeURIComponent(u)),(e,d)=>e?no(e):ok(new Uint8Array(d)))})})"
              ".then(r=>{console.log(JSON.stringify(r))},e=>{console.error(e);process.exit(2)});")
    out = subprocess.run(["node", "-e", script, str(VALIDATOR), str(path)],
                         capture_output=True, text=True, timeout=120, check=True)
    return json.loads(out.stdout)
