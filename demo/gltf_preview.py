"""Render an exported .gltf the way three.js shades MOZ_lightmap, headless (moderngl).

    .venv/bin/python demo/gltf_preview.py out/demo/gltf/cornell_box.gltf out/demo/gltf_preview.png

A minimal glTF viewer for the one question: does the file carry the lightmap right (UVs,
image orientation, scale)? It reads the .gltf with json and numpy only, the lightmap PNG
with Pillow (which, like a browser, keeps the top 8 bits of each 16-bit channel), and draws
every mesh primitive from the file's first camera with three.js's lightmap term alone:

    colour = baseColorFactor x (lightMap x intensity x pi) x 1/pi  (BRDF_Lambert)
           = baseColor x texel x intensity

no direct light, no tone mapping beyond x / (1 + x) and sRGB encoding. It is not three.js:
it checks the file, not an engine.
"""
import json
import math
import pathlib
import struct
import sys
import zlib

import numpy as np

VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 position;
in vec2 uv1;
out vec2 v_uv1;
void main() { v_uv1 = uv1; gl_Position = mvp * vec4(position, 1.0); }
"""
FRAGMENT = """
#version 330
uniform sampler2D lightmap;
uniform vec3 base_color;
uniform float intensity;
uniform int has_lightmap;
in vec2 v_uv1;
out vec4 colour;
void main() {
    vec3 irradiance_over_pi = has_lightmap == 1 ? texture(lightmap, v_uv1).rgb * intensity
                                                : vec3(0.0);
    vec3 c = base_color * irradiance_over_pi;
    c = c / (1.0 + c);
    colour = vec4(mix(12.92 * c, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c)),
                  1.0);
}
"""
COMPONENT = {5123: np.uint16, 5125: np.uint32, 5126: np.float32, 5121: np.uint8}
WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _accessor(doc, buffers, index):
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = np.dtype(COMPONENT[acc["componentType"]]).newbyteorder("<")
    width = WIDTH[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    stride = view.get("byteStride", dtype.itemsize * width)
    raw = np.frombuffer(buffers[view["buffer"]], dtype=np.uint8)
    rows = np.lib.stride_tricks.as_strided(
        raw[start:], shape=(acc["count"], dtype.itemsize * width), strides=(stride, 1))
    return np.ascontiguousarray(rows).view(dtype).reshape(acc["count"], width)


def _quat_matrix(q):
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), 0],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), 0],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), 0],
                     [0, 0, 0, 1]])


def _local(node):
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T
    t = np.eye(4)
    t[:3, 3] = node.get("translation", [0, 0, 0])
    s = np.diag(list(node.get("scale", [1, 1, 1])) + [1])
    return t @ _quat_matrix(node.get("rotation", [0, 0, 0, 1])) @ s


def _world_matrices(doc):
    world = {}

    def visit(i, parent):
        world[i] = parent @ _local(doc["nodes"][i])
        for c in doc["nodes"][i].get("children", []):
            visit(c, world[i])

    scene = doc["scenes"][doc.get("scene", 0)]
    for i in scene["nodes"]:
        visit(i, np.eye(4))
    return world


def _perspective(yfov, aspect, near, far):
    f = 1.0 / math.tan(yfov / 2)
    return np.array([[f / aspect, 0, 0, 0], [0, f, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)],
                     [0, 0, -1, 0]])


def _write_png8(path, rgb):
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, w * 3)], axis=1)

    def chunk(kind, payload):
        return (struct.pack(">I", len(payload)) + kind + payload
                + struct.pack(">I", zlib.crc32(kind + payload) & 0xFFFFFFFF))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
                     + chunk(b"IDAT", zlib.compress(raw.tobytes(), 9)) + chunk(b"IEND", b""))


def render(gltf_path, out_path, size=400):
    import moderngl
    from PIL import Image

    gltf_path = pathlib.Path(gltf_path)
    doc = json.loads(gltf_path.read_text())
    buffers = [(gltf_path.parent / b["uri"]).read_bytes() for b in doc["buffers"]]
    world = _world_matrices(doc)
    cam_node = next(i for i in world if "camera" in doc["nodes"][i])
    cam = doc["cameras"][doc["nodes"][cam_node]["camera"]]["perspective"]
    view = np.linalg.inv(world[cam_node])
    proj = _perspective(cam["yfov"], 1.0, cam.get("znear", 0.05), cam.get("zfar", 100.0))

    ctx = moderngl.create_standalone_context(backend="egl")
    prog = ctx.program(vertex_shader=VERTEX, fragment_shader=FRAGMENT)
    fbo = ctx.framebuffer(color_attachments=[ctx.texture((size, size), 4)],
                          depth_attachment=ctx.depth_texture((size, size)))
    fbo.use()
    ctx.enable(moderngl.DEPTH_TEST)
    fbo.clear(0.0, 0.0, 0.0, 1.0)
    textures = {}
    for i, matrix in world.items():
        node = doc["nodes"][i]
        if "mesh" not in node:
            continue
        for prim in doc["meshes"][node["mesh"]]["primitives"]:
            mat = doc["materials"][prim["material"]] if "material" in prim else {}
            moz = mat.get("extensions", {}).get("MOZ_lightmap")
            base = mat.get("pbrMetallicRoughness", {}).get("baseColorFactor", [1, 1, 1, 1])[:3]
            pos = _accessor(doc, buffers, prim["attributes"]["POSITION"]).astype("f4")
            uv1 = (_accessor(doc, buffers, prim["attributes"]["TEXCOORD_1"]).astype("f4")
                   if "TEXCOORD_1" in prim["attributes"] else np.zeros((len(pos), 2), "f4"))
            idx = _accessor(doc, buffers, prim["indices"]).astype("u4")
            if moz is not None:
                t = moz["index"]
                if t not in textures:
                    image = doc["images"][doc["textures"][t]["source"]]
                    rgb = np.asarray(Image.open(gltf_path.parent / image["uri"]).convert("RGB"))
                    tex = ctx.texture((rgb.shape[1], rgb.shape[0]), 3,
                                      (rgb.astype("f4") / 255.0).tobytes(), dtype="f4")
                    tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
                    textures[t] = tex  # row 0 of the image is t = 0, as glTF's v = 0
                textures[t].use(0)
                prog["intensity"].value = float(moz["intensity"])
            prog["has_lightmap"].value = int(moz is not None)
            prog["lightmap"].value = 0
            prog["base_color"].value = tuple(float(c) for c in base)
            prog["mvp"].write((proj @ view @ matrix).T.astype("f4").tobytes())
            vbo = ctx.buffer(np.hstack([pos, uv1]).astype("f4").tobytes())
            ibo = ctx.buffer(idx.tobytes())
            vao = ctx.vertex_array(prog, [(vbo, "3f 2f", "position", "uv1")], ibo)
            vao.render(moderngl.TRIANGLES)
    pixels = np.frombuffer(fbo.read(components=3), dtype=np.uint8).reshape(size, size, 3)
    _write_png8(pathlib.Path(out_path), pixels[::-1])  # GL's row 0 is the bottom


if __name__ == "__main__":
    if len(sys.argv) != 3:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        sys.exit(2)
    render(sys.argv[1], sys.argv[2])
