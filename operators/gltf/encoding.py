"""The lightmap image of the glTF export: a 16-bit linear RGB PNG, scaled.

A lightmap holds E/pi per texel (linear float, any range). The export divides it by one
scale ``s`` per image (the largest channel value of the atlas) and stores
``q = round(v / s * 65535)`` in a 16-bit-per-channel RGB PNG (no gamma, no sRGB chunk);
``MOZ_lightmap.intensity`` is ``s``, so ``texel * intensity`` is E/pi again:

    decoded = q / 65535 * s,    |decoded - v| <= s / 131070   (half a step)

Rows are written top first, as PNG and glTF want: PNG row 0 is Blender's top row
(Blender's pixel row 0 is the bottom), which is where glTF's v = 0 (v_gltf = 1 - v_blender)
samples. Negative and non-finite texels (none in a finished bake) are written as 0.

Pure numpy and zlib (no bpy): the tests decode with ``decode_png`` and, independently,
with Blender's image loader.
"""
import struct
import zlib

import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
LEVELS = 65535


def _chunk(kind, payload):
    return (struct.pack(">I", len(payload)) + kind + payload
            + struct.pack(">I", zlib.crc32(kind + payload) & 0xFFFFFFFF))


def scale_of(rgb):
    """The image's scale: its largest finite channel value (1.0 for a black image, so
    the intensity stays a positive number)."""
    finite = np.asarray(rgb, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    peak = float(finite.max()) if finite.size else 0.0
    return peak if peak > 0.0 else 1.0


def quantize(rgb, scale):
    """(H, W, 3) values -> uint16 codes (rows as given)."""
    v = np.nan_to_num(np.asarray(rgb, dtype=np.float64), nan=0.0, posinf=scale, neginf=0.0)
    return np.rint(np.clip(v / scale, 0.0, 1.0) * LEVELS).astype(np.uint16)


def dequantize(codes, scale):
    return codes.astype(np.float64) / LEVELS * scale


def encode_png16(rgb_bottom_up, scale=None):
    """Encode Blender-ordered pixels (row 0 at the bottom, (H, W, >=3), linear) as a
    16-bit RGB PNG. Returns (png bytes, scale)."""
    rgb = np.asarray(rgb_bottom_up)[..., :3]
    if scale is None:
        scale = scale_of(rgb)
    codes = quantize(rgb, scale)[::-1]  # top row first
    h, w, _ = codes.shape
    rows = codes.astype(">u2").reshape(h, w * 3).view(np.uint8).reshape(h, w * 6)
    raw = np.concatenate([np.zeros((h, 1), dtype=np.uint8), rows], axis=1)  # filter 0
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0)  # 16 bit, colour type 2 (RGB)
    data = (PNG_SIGNATURE + _chunk(b"IHDR", ihdr)
            + _chunk(b"IDAT", zlib.compress(raw.tobytes(), 6)) + _chunk(b"IEND", b""))
    return data, float(scale)


def _unfilter(raw, h, stride, bpp):
    """Undo PNG's per-row filters (all five types)."""
    out = np.zeros((h, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.int32)
    pos = 0
    for y in range(h):
        kind = raw[pos]
        line = np.frombuffer(raw, dtype=np.uint8, count=stride, offset=pos + 1).astype(np.int32)
        pos += 1 + stride
        cur = np.zeros(stride, dtype=np.int32)
        if kind == 0:
            cur = line
        elif kind == 2:
            cur = (line + prev) & 0xFF
        else:
            for x in range(stride):
                a = cur[x - bpp] if x >= bpp else 0
                b = prev[x]
                c = prev[x - bpp] if x >= bpp else 0
                if kind == 1:
                    pred = a
                elif kind == 3:
                    pred = (a + b) // 2
                elif kind == 4:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
                else:
                    raise ValueError(f"PNG filter type {kind}")
                cur[x] = (line[x] + pred) & 0xFF
        out[y] = cur
        prev = cur
    return out


def decode_png(data):
    """A non-interlaced 8- or 16-bit grey/RGB/RGBA PNG -> (codes (H, W, C) top row first,
    bit depth)."""
    if data[:8] != PNG_SIGNATURE:
        raise ValueError("not a PNG")
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        payload = data[pos + 8:pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", payload)
        elif kind == b"IDAT":
            idat += payload
        elif kind == b"IEND":
            break
    w, h, depth, colour, _, _, interlace = header
    channels = {0: 1, 2: 3, 4: 2, 6: 4}[colour]
    if interlace or depth not in (8, 16):
        raise ValueError("only non-interlaced 8/16-bit PNGs")
    bpp = channels * depth // 8
    rows = _unfilter(zlib.decompress(idat), h, w * bpp, bpp)
    if depth == 16:
        codes = rows.view(">u2").astype(np.uint16)
    else:
        codes = rows
    return codes.reshape(h, w, channels), depth


def decode_lightmap(data, intensity):
    """PNG bytes + MOZ_lightmap intensity -> E/pi as (H, W, 3) float64, Blender row
    order (bottom first), to compare with ``Image.pixels``."""
    codes, depth = decode_png(data)
    levels = (1 << depth) - 1
    return (codes[..., :3].astype(np.float64) / levels * intensity)[::-1]
