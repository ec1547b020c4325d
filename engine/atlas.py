"""The UV atlas: lightmap UVs made with xatlas, UV islands, and checks of existing layers.

Owns ``pack`` (all meshes of a bake into ONE xatlas atlas of resolution x resolution
texels, charts at least ``padding`` texels apart), ``chart_ids`` (UV islands of a UV
layer, vectorised union-find) and ``check_layout`` (warnings for a user's own layer).

UVs are (T, 3, 2) float32 per triangle corner in [0, 1]; texel (x, y) covers UV
((x + 0.5) / W, (y + 0.5) / H) with y = 0 at v = 0. xatlas' texel coordinates use the same
orientation (its chart image row y is v = y / height), so no flip is needed.
"""
import numpy as np

from .errors import BakeError

UV_MATCH = 1e-6  # corner UVs closer than this are the same (chart_ids)
SHRINK = 0.95  # texels_per_unit factor per repack while charts spill into a second atlas
MAX_TRIES = 40  # 0.95^40 = 0.13: far beyond any overshoot seen
PROBE_AFTER = 3  # runs of the scale search before its smallest scale is tried


def _generate(meshes, resolution, padding, texels_per_unit):
    """One xatlas run over all meshes into one atlas."""
    import xatlas

    atlas = xatlas.Atlas()
    # xatlas reads a mesh's arrays in a background task that add_mesh only starts (it
    # is joined inside generate), so the arrays handed to it must outlive generate():
    # temporaries freed early made the process crash at random (a segfault in generate).
    keep = []
    for positions, triangles in meshes:
        keep.append((np.ascontiguousarray(positions, dtype=np.float32),
                     np.ascontiguousarray(triangles, dtype=np.uint32)))
        atlas.add_mesh(*keep[-1])
    chart = xatlas.ChartOptions()
    pack_opts = xatlas.PackOptions()
    pack_opts.resolution = int(resolution)
    pack_opts.padding = int(padding)
    pack_opts.bilinear = True  # one more texel around charts for bilinear lookups
    pack_opts.rotate_charts = True  # tighter packing; lightmaps have no orientation
    pack_opts.texels_per_unit = float(texels_per_unit)
    atlas.generate(chart, pack_opts)
    del keep  # only now may the arrays go
    return atlas


def _first_scale(meshes, resolution):
    """Texels per unit length that would fill about half of a resolution^2 atlas with
    the meshes' surface (their charts, padding and packing take the rest)."""
    area = 0.0
    for positions, triangles in meshes:
        p = positions[triangles]
        area += 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
    return float(resolution) * np.sqrt(0.5 / area) if area > 0 else 1.0


def _corner_uvs(triangles, vmapping, indices, uvs_texels, resolution):
    """Per input corner UV from xatlas' output mesh, matched face by face.

    xatlas keeps its faces in input order, but the match is made by vertex triples anyway,
    so a dropped or reordered face cannot shift all later ones. Faces without a match, or
    degenerate ones, get a point UV (at a UV of one of their vertices), which covers no
    texel."""
    triangles = np.asarray(triangles, dtype=np.int64)
    t = triangles.shape[0]
    out_faces = vmapping[indices].astype(np.int64)  # (F, 3) input vertex per output corner
    out_uv = uvs_texels[indices]  # (F, 3, 2)
    result = np.full((t, 3, 2), np.nan)

    fast = (out_faces.shape[0] == t) and np.array_equal(out_faces, triangles)
    if fast:
        result[:] = out_uv
    else:
        key_in = np.sort(triangles, axis=1)
        key_out = np.sort(out_faces, axis=1)
        both = np.concatenate([key_out, key_in])
        _, inv = np.unique(both, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        inv_out, inv_in = inv[:len(key_out)], inv[len(key_out):]
        first_out = np.full(inv.max() + 1 if inv.size else 0, -1, dtype=np.int64)
        first_out[inv_out[::-1]] = np.arange(len(inv_out))[::-1]
        match = first_out[inv_in]
        ok = match >= 0
        for k in range(3):  # the input corner k is the output corner with the same vertex
            for j in range(3):
                same = ok & (out_faces[np.maximum(match, 0), j] == triangles[:, k])
                sel = same & np.isnan(result[:, k, 0])
                result[sel, k] = out_uv[match[sel], j]

    # Degenerate in UV (xatlas' way of skipping zero-area faces) or unmatched: a point.
    e1 = result[:, 1] - result[:, 0]
    e2 = result[:, 2] - result[:, 0]
    uv_area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    bad = ~np.isfinite(result).all(axis=(1, 2)) | ~(uv_area > 0)
    if bad.any():
        # A UV any good corner of the same vertex has; else the centre of texel (0, 0).
        vert_uv = np.full((int(triangles.max()) + 1, 2), 0.5)
        good = ~bad
        vert_uv[triangles[good].reshape(-1)] = result[good].reshape(-1, 2)
        result[bad] = vert_uv[triangles[bad, 0]][:, None, :]
    return result / float(resolution)


XATLAS_ATTEMPTS = 3


def pack(meshes, resolution, padding):
    """All meshes into one xatlas atlas of resolution x resolution texels (see _pack).

    xatlas 0.0.11 crashes the process now and then (a segfault inside generate, seen in
    about one run in a few hundred with the same input, and not with a fixed scale in a
    loop): a crash must never take Blender down, so on Linux the packing runs in a
    forked child process, and a child that dies of a signal is retried. Elsewhere (no
    fork) it runs here."""
    import sys
    if not sys.platform.startswith("linux"):
        return _pack(meshes, resolution, padding)
    import multiprocessing
    context = multiprocessing.get_context("fork")
    for _ in range(XATLAS_ATTEMPTS):
        receive, send = context.Pipe(duplex=False)
        child = context.Process(target=_pack_child, args=(send, meshes, resolution, padding),
                                daemon=True)
        child.start()
        send.close()
        try:
            kind, value = receive.recv()
        except EOFError:  # the child died before answering: xatlas crashed
            kind, value = "crash", None
        finally:
            receive.close()
            child.join()
        if kind == "ok":
            return value
        if kind == "error":
            raise BakeError(value)
    raise BakeError(f"xatlas crashed {XATLAS_ATTEMPTS} times while packing the lightmap UVs; "
                    "try another resolution, or unwrap the meshes yourself and bake with "
                    "UV source Existing")


def _pack_child(send, meshes, resolution, padding):
    import faulthandler
    faulthandler.disable()  # a crash here is expected now and then: the parent retries
    try:
        send.send(("ok", _pack(meshes, resolution, padding)))
    except BakeError as exc:
        send.send(("error", str(exc)))
    except Exception as exc:  # noqa: BLE001 - reported to the parent as a BakeError
        send.send(("error", f"Packing the lightmap UVs failed: {type(exc).__name__}: {exc}"))
    finally:
        send.close()


def _pack(meshes, resolution, padding):
    """All meshes into one xatlas atlas of resolution x resolution texels.

    meshes: list of (positions (V, 3) world-space, triangles (T, 3) int), one per object.
    Returns per mesh the corner UVs (T, 3, 2) float32 in [0, 1]. Charts never overlap and
    are at least ``padding`` texels apart. Every triangle gets UVs; degenerate ones a
    single point. Raises BakeError where the charts cannot fit one atlas."""
    resolution = int(resolution)
    padding = int(padding)
    results = [np.zeros((0, 3, 2), dtype=np.float32) for _ in meshes]
    live = [i for i, (_, tris) in enumerate(meshes) if len(tris)]
    if not live:
        return results
    todo = [(np.asarray(meshes[i][0], dtype=np.float64).reshape(-1, 3),
             np.asarray(meshes[i][1], dtype=np.int64).reshape(-1, 3)) for i in live]
    for positions, tris in todo:
        if tris.min() < 0 or tris.max() >= len(positions):
            raise BakeError("A mesh has a triangle index outside its vertex list")
    # xatlas works in float32 with absolute epsilons (a face below ~1e-7 of area is
    # "degenerate"), so a scene modelled at 1e-4 m lost every chart and one at 1e5 m loses
    # float32 digits. The layout is scale-invariant, so hand xatlas the scene moved to the
    # origin and scaled to a unit extent (stability suite, tests/test_stability_scale.py).
    all_pos = np.concatenate([p for p, _ in todo])
    lo, hi = all_pos.min(axis=0), all_pos.max(axis=0)
    extent = float((hi - lo).max())
    centre = (lo + hi) / 2
    unit = 1.0 / extent if extent > 0 else 1.0
    todo = [((p - centre) * unit, t) for p, t in todo]

    # xatlas is always asked for ONE atlas of free size at a pinned scale (resolution 0,
    # texels_per_unit > 0), and the scale is fitted here until the atlas fits the image.
    # Not its "exact resolution" mode (resolution and scale both set): when the charts
    # spill over, that mode makes several atlases and crashed the process (segfault,
    # reproduced in a loop); nor the repack of earlier charts (use_input_mesh_uvs, broken
    # upstream: jpcy/xatlas#142). Chart finding is deterministic: each run makes the same
    # charts, only scaled.
    tpu = _first_scale(todo, resolution)
    probed = None  # the atlas at the search's smallest scale, once the search is long
    for k in range(MAX_TRIES):
        atlas = _generate(todo, 0, padding, tpu)
        size = max(atlas.width, atlas.height)
        if atlas.atlas_count == 0 or size == 0:
            # Only zero-area triangles: nothing to pack, every triangle becomes a point.
            for i, (_, tris) in zip(live, todo):
                results[i] = np.full((len(tris), 3, 2), 0.5 / resolution, dtype=np.float32)
            return results
        if _fits(atlas, resolution):
            break
        if _floor_area(padding, atlas.chart_count) > float(resolution + padding) ** 2:
            _refuse(resolution, padding, atlas.chart_count)
        # Padding does not scale with the charts, so aim a little under the ratio.
        tpu *= min(SHRINK, 0.98 * resolution / size)
        if k + 1 == PROBE_AFTER:
            # Each run over a scene of 100k+ triangles takes seconds (6-10 s for the
            # 143k-triangle Grey & White Room here, whose charts never fit 256^2: 40
            # runs for each of 3 paddings took half an hour). Try the smallest scale
            # the search could reach first: where even that does not fit, none does
            # (the atlas shrinks with the scale, if not at every step).
            probed = _generate(todo, 0, padding, tpu * SHRINK ** (MAX_TRIES - k - 2))
            if not _fits(probed, resolution):
                _refuse(resolution, padding, probed.chart_count)
    else:
        if probed is None:
            _refuse(resolution, padding, atlas.chart_count)
        atlas = probed  # nothing denser fitted: the smallest scale did
    vmaps, faces = [], []
    for slot in range(len(todo)):
        vmapping, indices, _ = atlas[slot]
        vmaps.append(vmapping.astype(np.int64))
        faces.append(indices.reshape(-1, 3))

    scale = np.array([atlas.width, atlas.height], dtype=np.float64)
    for slot, (i, (positions, tris)) in enumerate(zip(live, todo)):
        uvs = atlas[slot][2]
        # The binding divides by the atlas' own width/height; back to texels, then to
        # our resolution (the atlas can be smaller than the image: it sits at (0, 0)).
        texels = uvs.astype(np.float64) * scale
        results[i] = np.clip(_corner_uvs(tris, vmaps[slot], faces[slot], texels, resolution),
                             0.0, 1.0).astype(np.float32)
    return results


def _fits(atlas, resolution):
    return atlas.atlas_count == 1 and max(atlas.width, atlas.height) <= resolution


def _floor_area(padding, charts):
    """Texels the charts take however small they are scaled: each is at least one
    texel, and neighbours share the padding between them (a lower bound; xatlas adds
    its bilinear texel)."""
    return float(charts) * (1.0 + padding) ** 2


def _refuse(resolution, padding, charts):
    raise BakeError(
        f"The lightmap UVs do not fit one {resolution} x {resolution} atlas with "
        f"{padding} texel{'s' if padding != 1 else ''} padding ({charts:,} charts); "
        "raise 'resolution', or bake one image per object (Atlas: Per Object); with the "
        "fixed-radius gathers, lower 'kernel_radius'")


def _edge_pairs(triangles, uvs):
    """Pairs of triangles that share an edge whose UVs match at both ends."""
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    uvs = np.asarray(uvs, dtype=np.float64).reshape(-1, 3, 2)
    t = triangles.shape[0]
    k0 = np.array([0, 1, 2])
    k1 = np.array([1, 2, 0])
    va, vb = triangles[:, k0].reshape(-1), triangles[:, k1].reshape(-1)
    ua, ub = uvs[:, k0].reshape(-1, 2), uvs[:, k1].reshape(-1, 2)
    face = np.repeat(np.arange(t), 3)
    swap = va > vb  # order each edge by vertex index so both half-edges agree
    lo = np.where(swap, vb, va)
    hi = np.where(swap, va, vb)
    ulo = np.where(swap[:, None], ub, ua)
    uhi = np.where(swap[:, None], ua, ub)
    keep = lo != hi
    lo, hi, ulo, uhi, face = lo[keep], hi[keep], ulo[keep], uhi[keep], face[keep]
    order = np.lexsort((uhi[:, 1], uhi[:, 0], ulo[:, 1], ulo[:, 0], hi, lo))
    lo, hi, ulo, uhi, face = lo[order], hi[order], ulo[order], uhi[order], face[order]
    # Sorted, equal edges sit next to each other; neighbours with matching UVs connect.
    same = ((lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1])
            & (np.abs(ulo[1:] - ulo[:-1]) <= UV_MATCH).all(axis=1)
            & (np.abs(uhi[1:] - uhi[:-1]) <= UV_MATCH).all(axis=1))
    return face[:-1][same], face[1:][same]


def connected_components(n, a, b):
    """Labels (n,) of the graph with edges (a[i], b[i]): hook roots to the smaller root,
    then compress paths fully; repeat until every edge joins equal labels."""
    parent = np.arange(n, dtype=np.int64)
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    while a.size:
        pa, pb = parent[a], parent[b]
        differ = pa != pb
        if not differ.any():
            break
        a, b, pa, pb = a[differ], b[differ], pa[differ], pb[differ]
        np.minimum.at(parent, np.maximum(pa, pb), np.minimum(pa, pb))
        while True:
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand
    return parent


def chart_ids(triangles, uvs):
    """UV island per triangle, (T,) int32 >= 1, numbered in order of first triangle."""
    triangles = np.asarray(triangles).reshape(-1, 3)
    t = triangles.shape[0]
    if t == 0:
        return np.zeros(0, dtype=np.int32)
    a, b = _edge_pairs(triangles, uvs)
    roots = connected_components(t, a, b)
    _, labels = np.unique(roots, return_inverse=True)
    return (labels.reshape(-1) + 1).astype(np.int32)


def chart_texels(uvs, charts, resolution):
    """(flat texel index, chart id) pairs, unique, for every texel centre inside a
    triangle (each centre in exactly one triangle of a watertight chart: top-left rule)."""
    from ..gpu_passes.texel_maps import iter_samples

    uvs = np.asarray(uvs, dtype=np.float64).reshape(-1, 3, 2)
    charts = np.asarray(charts, dtype=np.int64).reshape(-1)
    pts = uvs * float(resolution)
    e1 = pts[:, 1] - pts[:, 0]
    e2 = pts[:, 2] - pts[:, 0]
    signed = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    ok = np.isfinite(pts).all(axis=(1, 2)) & (signed != 0)
    pts, charts, signed = pts[ok], charts[ok], signed[ok]
    cw = signed < 0
    pts[cw, 1], pts[cw, 2] = pts[cw, 2].copy(), pts[cw, 1].copy()
    texel, chart = [], []
    for tri, sx, sy, _ in iter_samples(pts, resolution, resolution):
        texel.append(sy * resolution + sx)
        chart.append(charts[tri])
    if not texel:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = np.stack([np.concatenate(texel), np.concatenate(chart)], axis=1)
    return np.unique(pairs, axis=0)


def shared_texels(triangles, uvs, resolution):
    """How many texel centres lie in more than one triangle of ``uvs`` (T, 3, 2): faces
    stacked in UV space (a Mirror or Array modifier's copies of one layout). Each
    centre of a layout without overlaps lies in exactly one triangle (top-left rule)."""
    t = np.asarray(uvs).reshape(-1, 3, 2).shape[0]
    pairs = chart_texels(uvs, np.arange(t), resolution)
    if not len(pairs):
        return 0
    return int((np.bincount(pairs[:, 0]) > 1).sum())


def check_layout(triangles, uvs, resolution):
    """Warnings (without the object name) for an existing lightmap UV layer."""
    uvs = np.asarray(uvs, dtype=np.float64).reshape(-1, 3, 2)
    warnings = []
    outside = (~np.isfinite(uvs) | (uvs < 0.0) | (uvs > 1.0)).any(axis=(1, 2))
    if outside.any():
        warnings.append(f"{int(outside.sum())} triangles have UVs outside [0, 1]")
    pairs = chart_texels(uvs, chart_ids(triangles, uvs), int(resolution))
    if len(pairs):
        per_texel = np.bincount(pairs[:, 0])
        shared = int((per_texel > 1).sum())
        if shared:
            warnings.append(
                f"{shared} texels are covered by more than one chart (overlapping UVs): "
                "each such texel holds one island's light, and the others show it; give "
                "every face its own lightmap area (UV > Lightmap Pack, or UV source "
                "Generate)")
    return warnings


def touching_texels(surface_id, ids):
    """How many texels of the islands ``ids`` have an 8-neighbour of another island
    (no margin between them): bilinear filtering mixes those islands at render time."""
    sid = np.asarray(surface_id)
    h, w = sid.shape
    pad = np.zeros((h + 2, w + 2), dtype=sid.dtype)
    pad[1:-1, 1:-1] = sid
    touching = np.zeros((h, w), dtype=bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            q = pad[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx]
            touching |= (q > 0) & (q != sid)
    return int((touching & (sid > 0) & np.isin(sid, ids)).sum())


def seam_segments(triangles, uvs, positions, charts, cos_threshold):
    """The UV seams of one mesh: every edge that two triangles of DIFFERENT islands share
    in the mesh (same vertices, other UVs), where their faces' normals agree (dot >=
    ``cos_threshold``: across a sharper crease the gather's normal test rejects the other
    side anyway). Returns (k, 2, 2) UV end points, one segment per side of each seam: the
    places where a texel's kernel, cut at its island's border, has the same surface on
    the other side (``surface_gather.seam_distance``)."""
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    uvs = np.asarray(uvs, dtype=np.float64).reshape(-1, 3, 2)
    charts = np.asarray(charts).reshape(-1)
    t = triangles.shape[0]
    if t == 0:
        return np.zeros((0, 2, 2))
    corners = np.asarray(positions, dtype=np.float64)[triangles]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    k0, k1 = np.array([0, 1, 2]), np.array([1, 2, 0])
    va, vb = triangles[:, k0].reshape(-1), triangles[:, k1].reshape(-1)
    face = np.repeat(np.arange(t), 3)
    seg = np.stack([uvs[:, k0].reshape(-1, 2), uvs[:, k1].reshape(-1, 2)], axis=1)
    lo, hi = np.minimum(va, vb), np.maximum(va, vb)
    keep = lo != hi
    lo, hi, face, seg = lo[keep], hi[keep], face[keep], seg[keep]
    order = np.lexsort((hi, lo))
    lo, hi, face, seg = lo[order], hi[order], face[order], seg[order]
    same_edge = (lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1])
    a, b = np.flatnonzero(same_edge), np.flatnonzero(same_edge) + 1
    fa, fb = face[a], face[b]
    seam = (charts[fa] != charts[fb]) & \
        (np.einsum("ij,ij->i", normal[fa], normal[fb]) >= float(cos_threshold))
    return np.concatenate([seg[a[seam]], seg[b[seam]]])
