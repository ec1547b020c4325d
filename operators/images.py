"""Lightmap images: numpy (H, W, 4) float32 <-> ``bpy.types.Image``, and saving them.

Owns the Blender side of the bake's output: creating or reusing the float image that
holds an atlas, saving it as 32-bit float OpenEXR beside the .blend (or packing it into
an unsaved .blend) and reading pixels back. Rows are bottom-up in both numpy and
``Image.pixels`` (row y=0 at v=0), so arrays cross with a plain ravel/reshape.

Colour space is 'Non-Color': the pixels are a physical quantity (E/pi in W/m^2/sr, what
Cycles' DIFFUSE bake stores), not a colour. Non-Color makes Blender pass them to the
shader and to the EXR file untouched, whatever the scene's working space or view
transform, so the value baked is the value sampled and saved, bit for bit.
"""
import errno
import os

import bpy
import numpy as np

from ..engine.errors import BakeError

COLORSPACE = "Non-Color"
# Custom property on each lightmap image: the bake's estimated relative noise (0.05 = 5 %).
NOISE_PROPERTY = "photon_gather_noise"


def _check_rgba(rgba):
    rgba = np.ascontiguousarray(rgba, dtype=np.float32)
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.shape[0] < 1 or rgba.shape[1] < 1:
        raise ValueError(f"lightmap pixels must be (H, W, 4); got shape {rgba.shape}")
    return rgba


def make_lightmap_image(name, rgba, existing=None):
    """Return a float RGBA image named ``name`` holding ``rgba`` ((H, W, 4), any float
    dtype, converted to float32; row 0 at the bottom). ``existing`` (the image of an
    earlier bake) is reused and resized when the size changed, so a second bake keeps
    the same datablock, its users and its file path; ``name`` is then ignored. An
    ``existing`` that cannot hold float data (an 8-bit image loaded from a file) is
    left alone and a new image is made."""
    rgba = _check_rgba(rgba)
    height, width = rgba.shape[:2]
    image = existing
    if image is not None and not image.is_float:
        if image.source == "GENERATED":
            image.use_generated_float = True
        else:
            image = None
    if image is None:
        image = bpy.data.images.new(name, width, height, alpha=True, float_buffer=True)
    # Colour space and alpha mode first: changing them makes Blender rebuild the buffer
    # (regenerate a generated image, reload a file), which would undo a resize.
    if image.colorspace_settings.name != COLORSPACE:
        image.colorspace_settings.name = COLORSPACE
    if image.alpha_mode != "STRAIGHT":
        image.alpha_mode = "STRAIGHT"   # alpha is coverage, never premultiplied into the light
    if tuple(image.size) != (width, height):
        if image.source == "GENERATED":
            # scale() would be lost at the next regeneration; the generated size is kept.
            image.generated_width, image.generated_height = width, height
        else:
            image.scale(width, height)
    if len(image.pixels) != rgba.size:
        raise BakeError(f"Image '{image.name}' has {image.channels} channels; remove it "
                        "and bake again")
    image.pixels.foreach_set(rgba.ravel())
    image.update()
    return image


def read_pixels(image):
    """``image``'s pixels as a (H, W, 4) float32 array, row 0 at the bottom. Images with
    fewer channels are widened (grey -> RGB, missing alpha = 1) as Blender displays them."""
    width, height = image.size
    channels = image.channels
    flat = np.empty(width * height * channels, dtype=np.float32)
    image.pixels.foreach_get(flat)
    pixels = flat.reshape(height, width, channels)
    if channels == 4:
        return pixels
    out = np.ones((height, width, 4), dtype=np.float32)
    if channels >= 3:
        out[..., :3] = pixels[..., :3]
    else:
        out[..., :3] = pixels[..., :1]
    if channels == 2:
        out[..., 3] = pixels[..., 1]
    return out


def _file_name(image):
    return bpy.path.clean_name(image.name) + ".exr"


def save_lightmap(image, directory="//photon_gather"):
    """Save ``image`` as 32-bit float OpenEXR in ``directory`` (``//`` = the .blend's
    folder) and return the absolute file path; the image then refers to that file
    (relative to the .blend when ``directory`` is). When the .blend has never been saved
    there is no folder to save beside, so the image is packed into the .blend instead
    and "" is returned. Raises BakeError naming the path and the OS reason when the
    folder cannot be made or the file cannot be written; the image is then left as it
    was before the call."""
    if bpy.data.filepath == "":
        _pack(image)
        return ""

    abs_dir = os.path.normpath(bpy.path.abspath(directory))
    raw_path = directory.rstrip("/\\") + "/" + _file_name(image)
    abs_path = os.path.join(abs_dir, _file_name(image))
    try:
        os.makedirs(abs_dir, exist_ok=True)
    except OSError as error:
        raise BakeError(f"Cannot create the lightmap folder '{abs_dir}': "
                        f"{error.strerror or error}; choose another output folder") from error
    # Fail before touching the image where the OS would refuse anyway (Blender's own
    # error text is less precise, and as root it would create missing folders itself).
    reason = None
    if os.path.isdir(abs_path):
        reason = os.strerror(errno.EISDIR)
    elif not os.access(abs_dir, os.W_OK) or (os.path.exists(abs_path)
                                             and not os.access(abs_path, os.W_OK)):
        reason = os.strerror(errno.EACCES)
    if reason is not None:
        raise BakeError(f"Cannot save lightmap '{image.name}' to '{abs_path}': {reason}; "
                        "choose another output folder")

    before = (image.filepath_raw, image.file_format, image.use_half_precision)
    try:
        image.filepath_raw = raw_path
        image.file_format = "OPEN_EXR"
        image.use_half_precision = False   # lightmaps exceed half's 65504 and need float32 steps
        image.save()
    except RuntimeError as error:
        image.filepath_raw, image.file_format, image.use_half_precision = before
        reason = str(error).strip().replace("\n", " ")
        raise BakeError(f"Cannot save lightmap '{image.name}' to '{abs_path}': {reason}; "
                        "choose another output folder") from error
    if image.packed_file is not None:
        # It was packed by a bake of the unsaved file; the EXR on disk now holds the
        # same pixels, so refer to it instead of carrying a stale copy in the .blend.
        image.unpack(method="REMOVE")
    return abs_path


def _pack(image):
    before = (image.file_format, image.use_half_precision)
    try:
        image.file_format = "OPEN_EXR"
        image.use_half_precision = False
        image.pack()   # float buffers are packed as full-float EXR (checked by the tests)
    except RuntimeError as error:
        image.file_format, image.use_half_precision = before
        raise BakeError(f"Cannot pack lightmap '{image.name}' into the .blend: "
                        f"{str(error).strip()}; save the .blend and bake again") from error
