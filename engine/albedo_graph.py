"""A material's base colour as a small graph of colour operations, evaluated per
triangle for the photons' bounces (the adapter, ``operators/albedo_nodes.py``, compiles
Blender's shader nodes into it).

A graph is nested tuples, plain data (no bpy), so it travels with the MaterialInfo:

- ``("const", rgb)``: a colour (or a float as ``(v, v, v)``);
- ``("attr", name, channel)``: a mesh attribute per corner (``MeshData.attributes``,
  (L, 4) RGBA per loop), channel 'color' (RGB), 'alpha', 'fac' (mean of RGB, as Cycles'
  Attribute node) or 'gray' (luminance); missing on a mesh: 0, as Cycles renders it;
- ``("image", texture, uv_name[, extension])``: an image texture's colour (h, w, 3)
  float32 linear, sampled nearest at the triangle's points through UV layer ``uv_name``
  ('' the active render layer), beyond [0, 1] as Blender's Extension says: 'REPEAT' (the
  default), 'EXTEND' (the edge texels), 'CLIP' (black), 'MIRROR';
- ``(op, params, *inputs)``: one of ``OPS`` on the inputs' values.

Every value is an (n, 3) array: a float socket carries (v, v, v). Colour-to-float
conversion is the luminance (what Cycles does where a colour meets a float socket,
measured in tests/test_albedo_nodes.py). A triangle's albedo is the mean of the graph
over SIDE² points stratified on it (attributes interpolated linearly, as Cycles
interpolates them), so a colour ramp on a vertex colour is averaged after the ramp."""
import numpy as np

SIDE = 3        # points per side: 9 per triangle
CHUNK = 65536   # triangles evaluated at once (memory: ~CHUNK x 9 x 3 floats per node)
LUMA = np.array([0.2126, 0.7152, 0.0722])  # Rec.709, Blender's default scene-linear


def triangle_points(side=SIDE):
    """(side², 3) barycentric weights: the centroids of the side² equal triangles of a
    regular subdivision, so every point is strictly inside (none on an edge, where a
    repeated texture would wrap to its other side) and each stands for the same area."""
    up = [((i + 1 / 3) / side, (j + 1 / 3) / side)
          for i in range(side) for j in range(side - i)]
    down = [((i + 2 / 3) / side, (j + 2 / 3) / side)
            for i in range(side - 1) for j in range(side - 1 - i)]
    a, b = np.array(up + down).T
    return np.stack([1 - a - b, a, b], axis=1)


def gray(v):
    return np.repeat((v @ LUMA)[:, None], 3, axis=1)


def _rgb_to_hsv(c):
    r, g, b = c[:, 0], c[:, 1], c[:, 2]
    v = c.max(axis=1)
    delta = v - c.min(axis=1)
    s = np.divide(delta, v, out=np.zeros_like(v), where=v != 0)
    safe = np.where(delta != 0, delta, 1.0)
    cr, cg, cb = (v - r) / safe, (v - g) / safe, (v - b) / safe
    h = np.where(r == v, cb - cg, np.where(g == v, 2.0 + cr - cb, 4.0 + cg - cr))
    h = h / 6.0
    h = np.where(h < 0, h + 1.0, h)
    h = np.where(s != 0, h, 0.0)
    return np.stack([h, s, v], axis=1)


def _hsv_to_rgb(hsv):
    h, s, v = hsv[:, 0], hsv[:, 1], hsv[:, 2]
    h = np.where(h == 1.0, 0.0, h) * 6.0
    i = np.floor(h)
    f = h - i
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    i = i.astype(np.int64) % 6
    table = np.stack([np.stack(x, axis=1) for x in (
        (v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))], axis=0)
    rgb = table[i, np.arange(len(h))]
    return np.where((s != 0)[:, None], rgb, v[:, None].repeat(3, axis=1))


def _lerp(t, a, b):
    return a + (b - a) * t


def _blend(kind, t, a, b):
    """Cycles' Mix node colour blends: t the factor (n, 1), a and b (n, 3)."""
    one = np.ones_like(a)
    if kind == "MIX":
        return _lerp(t, a, b)
    if kind == "ADD":
        return a + t * b
    if kind == "MULTIPLY":
        return a * (1 - t + t * b)
    if kind == "SUBTRACT":
        return a - t * b
    if kind == "SCREEN":
        return one - (1 - t + t * (one - b)) * (one - a)
    if kind == "DIVIDE":
        safe = np.where(b != 0, b, 1.0)
        return np.where(b != 0, (1 - t) * a + t * a / safe, a)
    if kind == "DIFFERENCE":
        return _lerp(t, a, np.abs(a - b))
    if kind == "EXCLUSION":
        return np.maximum(_lerp(t, a, a + b - 2 * a * b), 0.0)
    if kind == "DARKEN":
        return _lerp(t, a, np.minimum(a, b))
    if kind == "LIGHTEN":
        return _lerp(t, a, np.maximum(a, b))
    if kind == "OVERLAY":
        return np.where(a < 0.5, a * (1 - t + 2 * t * b),
                        one - (1 - t + 2 * t * (one - b)) * (one - a))
    if kind == "DODGE":
        tmp = 1 - t * b
        safe = np.where(tmp > 0, tmp, 1.0)
        out = np.where(tmp <= 0, 1.0, np.minimum(a / safe, 1.0))
        return np.where(a != 0, out, a)
    if kind == "BURN":
        tmp = (1 - t) + t * b
        safe = np.where(tmp > 0, tmp, 1.0)
        return np.where(tmp <= 0, 0.0, np.clip(1 - (1 - a) / safe, 0.0, 1.0))
    if kind == "SOFT_LIGHT":
        screen = one - (one - b) * (one - a)
        return _lerp(t, a, (one - a) * b * a + a * screen)
    if kind == "LINEAR_LIGHT":
        return a + t * (2 * b - 1)
    if kind in ("HUE", "SATURATION", "VALUE", "COLOR"):
        return _hsv_blend(kind, t, a, b)
    raise ValueError(f"unknown blend {kind}")


def _hsv_blend(kind, t, a, b):
    ha, hb = _rgb_to_hsv(a), _rgb_to_hsv(b)
    t1 = t[:, 0]
    if kind == "VALUE":
        ha[:, 2] = _lerp(t1, ha[:, 2], hb[:, 2])
        return _hsv_to_rgb(ha)
    if kind == "SATURATION":
        keep = ha[:, 1] == 0
        ha[:, 1] = _lerp(t1, ha[:, 1], hb[:, 1])
        return np.where(keep[:, None], a, _hsv_to_rgb(ha))
    ha[:, 0] = hb[:, 0]
    if kind == "COLOR":
        ha[:, 1] = hb[:, 1]
    return np.where((hb[:, 1] == 0)[:, None], a, _lerp(t, a, _hsv_to_rgb(ha)))


BLENDS = ("MIX", "ADD", "MULTIPLY", "SUBTRACT", "SCREEN", "DIVIDE", "DIFFERENCE",
          "EXCLUSION", "DARKEN", "LIGHTEN", "OVERLAY", "DODGE", "BURN", "SOFT_LIGHT",
          "LINEAR_LIGHT", "HUE", "SATURATION", "VALUE", "COLOR")


def _math(op, a, b, c):
    """Cycles' Math node on floats (columns of (n, 3) values, all equal)."""
    if op == "ADD":
        return a + b
    if op == "SUBTRACT":
        return a - b
    if op == "MULTIPLY":
        return a * b
    if op == "DIVIDE":
        return np.divide(a, b, out=np.zeros_like(a), where=b != 0)
    if op == "MULTIPLY_ADD":
        return a * b + c
    if op == "POWER":
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.power(np.abs(a), b)
        return np.nan_to_num(np.where(a >= 0, out, 0.0), nan=0.0, posinf=0.0)
    if op == "MINIMUM":
        return np.minimum(a, b)
    if op == "MAXIMUM":
        return np.maximum(a, b)
    if op == "ABSOLUTE":
        return np.abs(a)
    if op == "SQRT":
        return np.sqrt(np.maximum(a, 0.0))
    if op == "INVERSE_SQRT":
        return np.divide(1.0, np.sqrt(np.maximum(a, 0.0)), out=np.zeros_like(a), where=a > 0)
    if op == "LESS_THAN":
        return (a < b).astype(np.float64)
    if op == "GREATER_THAN":
        return (a > b).astype(np.float64)
    if op == "ROUND":
        return np.floor(a + 0.5)
    if op == "FLOOR":
        return np.floor(a)
    if op == "CEIL":
        return np.ceil(a)
    if op == "FRACT":
        return a - np.floor(a)
    if op == "SINE":
        return np.sin(a)
    if op == "COSINE":
        return np.cos(a)
    if op == "EXPONENT":
        return np.exp(np.minimum(a, 700.0))
    raise ValueError(f"unknown math {op}")


MATH_OPS = ("ADD", "SUBTRACT", "MULTIPLY", "DIVIDE", "MULTIPLY_ADD", "POWER", "MINIMUM",
            "MAXIMUM", "ABSOLUTE", "SQRT", "INVERSE_SQRT", "LESS_THAN", "GREATER_THAN",
            "ROUND", "FLOOR", "CEIL", "FRACT", "SINE", "COSINE", "EXPONENT")


def _op(kind, params, x):
    """The value (n, 3) of operation ``kind`` on the input values ``x``."""
    if kind == "mix":        # params: blend, clamp_factor, clamp_result; x: fac, a, b
        t = x[0][:, :1]
        if params["clamp_factor"]:
            t = np.clip(t, 0.0, 1.0)
        out = _blend(params["blend"], t, x[1], x[2])
        return np.clip(out, 0.0, 1.0) if params["clamp_result"] else out
    if kind == "hue_sat":    # x: hue, saturation, value, fac, color
        hsv = _rgb_to_hsv(x[4])
        hsv[:, 0] = np.mod(hsv[:, 0] + x[0][:, 0] + 0.5, 1.0)
        hsv[:, 1] = np.clip(hsv[:, 1] * x[1][:, 0], 0.0, 1.0)
        hsv[:, 2] = hsv[:, 2] * x[2][:, 0]
        return np.maximum(_lerp(x[3][:, :1], x[4], _hsv_to_rgb(hsv)), 0.0)
    if kind == "invert":     # x: fac, color
        return _lerp(x[0][:, :1], x[1], 1.0 - x[1])
    if kind == "bright_contrast":  # x: color, bright, contrast
        a = 1.0 + x[2][:, :1]
        b = x[1][:, :1] - x[2][:, :1] * 0.5
        return np.maximum(a * x[0] + b, 0.0)
    if kind == "gamma":      # x: color, gamma
        with np.errstate(invalid="ignore"):
            out = np.power(np.maximum(x[0], 0.0), x[1][:, :1])
        return np.where(x[0] > 0, out, x[0])
    if kind == "math":       # params: op, clamp; x: a, b, c (floats)
        out = _math(params["op"], x[0][:, 0], x[1][:, 0], x[2][:, 0])
        if params["clamp"]:
            out = np.clip(out, 0.0, 1.0)
        return np.repeat(out[:, None], 3, axis=1)
    if kind == "gray":
        return gray(x[0])
    if kind == "average":    # a vector where a float is wanted
        return np.repeat(x[0].mean(axis=1, keepdims=True), 3, axis=1)
    if kind == "ramp":       # params: table (k, 4) RGBA at k evenly spaced positions
        table = params["table"]
        pos = np.clip(x[0][:, 0], 0.0, 1.0) * (len(table) - 1)
        i = np.minimum(pos.astype(np.int64), len(table) - 2)
        f = (pos - i)[:, None]
        rgba = table[i] * (1 - f) + table[i + 1] * f
        return rgba[:, :3] if params["channel"] == "color" else np.repeat(rgba[:, 3:], 3, axis=1)
    if kind == "separate":   # params: channel 0..2 of the RGB
        return np.repeat(x[0][:, params["channel"]:params["channel"] + 1], 3, axis=1)
    if kind == "combine":    # x: r, g, b
        return np.stack([x[0][:, 0], x[1][:, 0], x[2][:, 0]], axis=1)
    if kind == "clamp":      # params: range; x: value, min, max
        lo, hi = x[1][:, 0], x[2][:, 0]
        if params["range"]:
            lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
        return np.repeat(np.minimum(np.maximum(x[0][:, 0], lo), hi)[:, None], 3, axis=1)
    if kind == "map_range":  # params: clamp; x: value, from_min, from_max, to_min, to_max
        v, f0, f1, t0, t1 = (xi[:, 0] for xi in x)
        span = f1 - f0
        u = np.divide(v - f0, span, out=np.zeros_like(v), where=span != 0)
        out = t0 + u * (t1 - t0)
        if params["clamp"]:
            out = np.clip(out, np.minimum(t0, t1), np.maximum(t0, t1))
        return np.repeat(out[:, None], 3, axis=1)
    raise ValueError(f"unknown operation {kind}")


def _leaves(graph, kind):
    """The leaves of ``kind`` ('attr', 'image') under ``graph``."""
    if graph[0] == kind:
        return [graph]
    if graph[0] in ("const", "attr", "image"):
        return []
    return [leaf for child in graph[2:] for leaf in _leaves(child, kind)]


def attributes(graph):
    """The attribute names the graph reads ('' the active render colour attribute)."""
    return {leaf[1] for leaf in _leaves(graph, "attr")}


def uv_maps(graph):
    """The UV layers its image textures read ('' the active render layer)."""
    return {leaf[2] for leaf in _leaves(graph, "image")}


def _value(graph, n, weights, data):
    kind = graph[0]
    if kind == "const":
        return np.broadcast_to(np.asarray(graph[1], np.float64), (n, 3))
    if kind == "attr":
        corners = data["attributes"].get(graph[1])  # (k, 3, 4) for the chunk, or None
        if corners is None:
            return np.zeros((n, 3))
        rgba = np.einsum("sc,kcj->ksj", weights, corners).reshape(n, 4)
        channel = graph[2]
        if channel == "color":
            return rgba[:, :3]
        if channel == "alpha":
            return np.repeat(rgba[:, 3:], 3, axis=1)
        if channel == "fac":
            return np.repeat(rgba[:, :3].mean(axis=1, keepdims=True), 3, axis=1)
        return gray(rgba[:, :3])
    if kind == "image":
        texture, uv_name = graph[1], graph[2]
        corners = data["uv"].get(uv_name)  # (k, 3, 2) or None
        if corners is None:
            return np.zeros((n, 3))
        uv = np.einsum("sc,kcj->ksj", weights, corners).reshape(n, 2)
        extension = graph[3] if len(graph) > 3 else "REPEAT"
        outside = None
        if extension == "EXTEND":
            uv = np.clip(uv, 0.0, 1.0)
        elif extension == "CLIP":
            outside = ((uv < 0.0) | (uv > 1.0)).any(axis=1)
            uv = np.clip(uv, 0.0, 1.0)
        elif extension == "MIRROR":
            uv = np.mod(uv, 2.0)
            uv = np.where(uv > 1.0, 2.0 - uv, uv)
        else:
            uv = uv - np.floor(uv)
        h, w = texture.shape[:2]
        x = np.minimum((uv[:, 0] * w).astype(np.int64), w - 1)
        y = np.minimum((uv[:, 1] * h).astype(np.int64), h - 1)
        value = np.asarray(texture[y, x, :3], np.float64)
        if outside is not None:
            value[outside] = 0.0
        return value
    return _op(kind, graph[1], [np.asarray(_value(child, n, weights, data), np.float64)
                                for child in graph[2:]])


def triangle_albedo(graph, k, attributes_per_corner, uv_per_corner, side=SIDE):
    """(k, 3) the graph's mean over each of k triangles: ``attributes_per_corner`` maps
    an attribute name to (k, 3, 4) RGBA at the triangles' corners, ``uv_per_corner`` a
    UV layer name to (k, 3, 2); names the mesh lacks are left out (they read 0)."""
    weights = triangle_points(side)
    s = len(weights)
    out = np.empty((k, 3))
    for start in range(0, k, CHUNK):
        stop = min(k, start + CHUNK)
        data = {"attributes": {name: np.asarray(a[start:stop], np.float64)
                               for name, a in attributes_per_corner.items()},
                "uv": {name: np.asarray(u[start:stop], np.float64)
                       for name, u in uv_per_corner.items()}}
        v = np.asarray(_value(graph, (stop - start) * s, weights, data), np.float64)
        out[start:stop] = v.reshape(stop - start, s, 3).mean(axis=1)
    return out


def constant_value(graph):
    """The graph's colour where it reads no per-triangle data (None otherwise)."""
    if attributes(graph) or uv_maps(graph):
        return None
    return np.asarray(_value(graph, 1, triangle_points(1), {"attributes": {}, "uv": {}}),
                      np.float64)[0]
