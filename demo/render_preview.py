"""Render a preview of a baked .blend, and a look at the raw lightmap atlas.

    .venv/bin/python demo/render_preview.py BAKED.blend OUT.png [--samples 32]

The render is Cycles with max_bounces = 0: Cycles computes the direct light of the lamps,
and the indirect light comes only from the baked lightmap, which the baked materials carry
as emission. The lightmap emission must be seen by camera rays only: even at 0 bounces
Cycles traces one BSDF ray per hit for multiple importance sampling and adds whatever
emission it hits, which would count the indirect light a second time (measured on the
demo: +50 % indirect). So, for this render only (the file is not saved), every Emission
node fed by a "PhotonGather*" image gets its strength multiplied by Light Path > Is Camera
Ray, and mesh emission is not sampled as a light (emission_sampling 'NONE'). On an
un-baked file this renders direct light only.

OUT_lightmap.png (beside OUT.png): every image whose name starts with "PhotonGather",
side by side, tone-mapped x / (1 + x) and sRGB-encoded. Uses only bpy (and numpy).
"""
import argparse
import pathlib
import sys

import bpy
import numpy as np

LIGHTMAP_PREFIX = "PhotonGather"
GAP = 4  # texels of black between atlases in the lightmap sheet


def render(out_png, samples=32, size=400):
    scene = bpy.context.scene
    if scene.camera is None:
        raise SystemExit("render_preview: the scene has no camera")
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = int(samples)
    scene.cycles.max_bounces = 0
    scene.cycles.use_denoising = False
    scene.render.resolution_x = size
    scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = str(out_png)
    for mat in bpy.data.materials:
        if mat.node_tree is not None:
            _lightmap_emission_camera_only(mat.node_tree)
        if hasattr(mat, "cycles") and hasattr(mat.cycles, "emission_sampling"):
            mat.cycles.emission_sampling = "NONE"
    bpy.ops.render.render(write_still=True)


def _fed_by_lightmap(node, seen=None):
    """Whether an Image Texture of a "PhotonGather*" image lies upstream of ``node``."""
    seen = set() if seen is None else seen
    if node.name in seen:
        return False
    seen.add(node.name)
    image = getattr(node, "image", None)
    if image is not None and image.name.startswith(LIGHTMAP_PREFIX):
        return True
    return any(_fed_by_lightmap(link.from_node, seen)
               for socket in node.inputs for link in socket.links)


def _lightmap_emission_camera_only(tree):
    """Multiply the strength of every lightmap-fed Emission node by Is Camera Ray."""
    for node in list(tree.nodes):
        if node.bl_idname != "ShaderNodeEmission" or not _fed_by_lightmap(node):
            continue
        strength = node.inputs["Strength"]
        path = tree.nodes.new("ShaderNodeLightPath")
        mul = tree.nodes.new("ShaderNodeMath")
        mul.operation = "MULTIPLY"
        if strength.links:
            tree.links.new(strength.links[0].from_socket, mul.inputs[0])
        else:
            mul.inputs[0].default_value = strength.default_value
        tree.links.new(path.outputs["Is Camera Ray"], mul.inputs[1])
        tree.links.new(mul.outputs["Value"], strength)


def _srgb(linear):
    linear = np.clip(linear, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear,
                    1.055 * np.power(linear, 1.0 / 2.4) - 0.055)


def lightmap_sheet(out_png):
    """Write the tone-mapped lightmaps side by side; returns the number of images."""
    images = sorted((im for im in bpy.data.images if im.name.startswith(LIGHTMAP_PREFIX)),
                    key=lambda im: im.name)
    tiles = []
    for im in images:
        w, h = im.size
        if w == 0 or h == 0:
            continue  # a missing file: nothing to show
        px = np.empty(w * h * im.channels, dtype=np.float32)
        im.pixels.foreach_get(px)
        rgb = px.reshape(h, w, im.channels)[:, :, :3].astype(np.float64)
        tiles.append(_srgb(rgb / (1.0 + rgb)))
    if not tiles:
        return 0
    height = max(t.shape[0] for t in tiles)
    width = sum(t.shape[1] for t in tiles) + GAP * (len(tiles) - 1)
    sheet = np.zeros((height, width, 4), dtype=np.float32)
    sheet[:, :, 3] = 1.0
    x = 0
    for t in tiles:
        sheet[:t.shape[0], x:x + t.shape[1], :3] = t  # row 0 is the bottom, as in Blender
        x += t.shape[1] + GAP
    out = bpy.data.images.new("PreviewLightmapSheet", width, height, alpha=False)
    try:
        # A byte image stores its pixels as given; they are already sRGB-encoded.
        out.pixels.foreach_set(sheet.ravel())
        out.filepath_raw = str(out_png)
        out.file_format = "PNG"
        out.save()
    finally:
        bpy.data.images.remove(out)
    return len(tiles)


def main(argv=None):
    parser = argparse.ArgumentParser(description="Render a preview of a baked .blend")
    parser.add_argument("blend", help="the baked .blend")
    parser.add_argument("output", help="PNG to write; OUT_lightmap.png is written beside it")
    parser.add_argument("--samples", type=int, default=32)
    args = parser.parse_args(argv)
    out = pathlib.Path(args.output).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.open_mainfile(filepath=str(pathlib.Path(args.blend).resolve()))
    render(out, samples=args.samples)
    sheet = out.with_name(out.stem + "_lightmap.png")
    count = lightmap_sheet(sheet)
    print(f"wrote {out}" + (f" and {sheet} ({count} lightmap images)" if count
                            else f"; no '{LIGHTMAP_PREFIX}*' images, so no {sheet.name}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
