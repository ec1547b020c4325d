"""atlas: xatlas packing into one atlas, UV islands, checks of existing UV layers.

Charts are checked with a small independent rasteriser (texel centres, inclusive
barycentric test) written here, not with the engine's own rasteriser."""
import sys
import time

import numpy as np
import pytest

from photon_gather.engine import atlas
from photon_gather.engine.errors import BakeError
from support.meshes import cube, uv_sphere


def centre_raster(uvs, values, resolution):
    """Independent reference: value of the triangle whose closed UV triangle contains
    each texel centre; -1 where two different values claim one texel."""
    img = np.zeros((resolution, resolution), dtype=np.int64)
    for tri, val in zip(np.asarray(uvs, float) * resolution, values):
        lo = np.floor(tri.min(0) - 0.5).astype(int)
        hi = np.ceil(tri.max(0) - 0.5).astype(int)
        xs = np.arange(max(lo[0], 0), min(hi[0], resolution - 1) + 1)
        ys = np.arange(max(lo[1], 0), min(hi[1], resolution - 1) + 1)
        if not len(xs) or not len(ys):
            continue
        px, py = np.meshgrid(xs + 0.5, ys + 0.5)
        (ax, ay), (bx, by), (cx, cy) = tri
        det = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
        if det == 0:
            continue
        l1 = ((px - ax) * (cy - ay) - (cx - ax) * (py - ay)) / det
        l2 = ((bx - ax) * (py - ay) - (px - ax) * (by - ay)) / det
        inside = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
        yy, xx = py[inside].astype(int), px[inside].astype(int)
        old = img[yy, xx]
        img[yy, xx] = np.where((old != 0) & (old != val), -1, val)
    return img


def min_chart_distance(img, limit):
    """Smallest Chebyshev distance (1..limit) between texels of two different charts,
    or None if none is that close (a dilation of each chart by `limit`)."""
    h, w = img.shape
    for d in range(1, limit + 1):
        for dy in range(-d, d + 1):
            for dx in range(-d, d + 1):
                if max(abs(dx), abs(dy)) != d:
                    continue
                a = img[max(0, dy):h + min(0, dy), max(0, dx):w + min(0, dx)]
                b = img[max(0, -dy):h + min(0, -dy), max(0, -dx):w + min(0, -dx)]
                if ((a > 0) & (b > 0) & (a != b)).any():
                    return d
    return None


def uv_area(uvs):
    e1 = uvs[:, 1] - uvs[:, 0]
    e2 = uvs[:, 2] - uvs[:, 0]
    return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


@pytest.fixture(scope="module")
def scene():
    """Three objects in one atlas: a cube with an extra degenerate triangle, a sphere,
    a big cube (charts of different sizes)."""
    v1, f1 = cube()
    f1 = np.concatenate([f1, [[0, 0, 1]], [[2, 3, 3]]])  # two zero-area triangles
    v2, f2 = uv_sphere(12)
    v3, f3 = cube(3.0, (5, 0, 0))
    meshes = [(v1, f1), (v2, f2), (v3, f3)]
    resolution, padding = 256, 3
    return meshes, resolution, padding, atlas.pack(meshes, resolution, padding)


def test_every_triangle_gets_uvs_in_unit_square(scene):
    meshes, resolution, padding, uvs = scene
    assert len(uvs) == len(meshes)
    for (v, f), uv in zip(meshes, uvs):
        assert uv.shape == (len(f), 3, 2) and uv.dtype == np.float32
        assert np.isfinite(uv).all()
        assert uv.min() >= 0.0 and uv.max() <= 1.0
        world = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]),
                                     axis=1)
        # Every real triangle has UV area; the degenerate ones are single points, so they
        # cover no texel.
        assert (uv_area(uv.astype(np.float64))[world > 0] > 0).all()
        assert (uv_area(uv.astype(np.float64))[world == 0] == 0).all()


def test_charts_do_not_overlap_and_keep_padding(scene):
    meshes, resolution, padding, uvs = scene
    tris = []
    offset = 0
    for (v, f) in meshes:
        tris.append(f + offset)
        offset += len(v)
    tris = np.concatenate(tris)
    uv = np.concatenate(uvs).astype(np.float64)
    charts = atlas.chart_ids(tris, uv)
    # 6 charts per cube (xatlas cuts a cube at its 90 degree edges) plus the degenerate
    # points (their own islands) plus the sphere's charts: more than 13 in all.
    assert charts.max() > 13
    centres = centre_raster(uv, charts, resolution)
    assert (centres >= 0).all(), "two charts claim one texel centre"
    # At texel centres, charts are more than `padding` texels apart: a dilation of each
    # chart by `padding` (>= the spec's padding - 1) reaches no other chart.
    assert min_chart_distance(centres, padding) is None
    # Also where any part of a texel is covered (what the area map sees): sample 4x4
    # points per texel; the distance between the texel sets must still exceed padding - 1
    # plus one texel (the gather needs kernel_radius + 1 for padding = kernel_radius + 2).
    fine = centre_raster(uv, charts, resolution * 4)
    assert (fine >= 0).all()
    covered = fine.reshape(resolution, 4, resolution, 4).max(axis=(1, 3))
    assert min_chart_distance(covered, padding) is None


def test_single_mesh_and_object_atlas():
    v, f = uv_sphere(16)
    (uv,) = atlas.pack([(v, f)], 64, 2)
    assert uv.shape == (len(f), 3, 2)
    assert uv.min() >= 0 and uv.max() <= 1
    # The charts use a fair part of the image (the scale search stops at the first fit
    # below xatlas' own estimate, whose overshoot seen so far is < 40 %): > 25 %.
    assert uv_area(uv.astype(np.float64)).sum() > 0.25
    assert atlas.pack([], 64, 2) == []
    empty = atlas.pack([(v, np.zeros((0, 3), int)), (v, f)], 64, 2)
    assert empty[0].shape == (0, 3, 2) and empty[1].shape == (len(f), 3, 2)
    # A mesh of zero-area triangles only (xatlas packs nothing): points, in [0, 1].
    line = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    (points,) = atlas.pack([(line, np.array([[0, 1, 2], [2, 1, 0]]))], 64, 2)
    assert points.shape == (2, 3, 2) and (uv_area(points.astype(np.float64)) == 0).all()
    assert points.min() >= 0 and points.max() <= 1


def test_bad_index_is_a_bake_error():
    v, f = cube()
    with pytest.raises(BakeError):
        atlas.pack([(v, f + 1)], 64, 2)


def test_chart_ids_of_packed_cube_is_its_chart_count():
    v, f = cube()
    (uv,) = atlas.pack([(v, f)], 64, 2)
    ids = atlas.chart_ids(f, uv)
    # Count the charts independently: xatlas' own count for the same mesh and options.
    reference = atlas._generate([(v, f)], 64, 2, 0.0)
    assert ids.min() == 1 and ids.max() == reference.chart_count == 6
    # Both triangles of a cube face share an edge and its UVs: one chart per face.
    assert (ids[0::2] == ids[1::2]).all()


def test_chart_ids_hand_made_layouts():
    v, f = cube()
    # One chart per face: each face its own square, in a 3 x 2 grid of squares.
    face_uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float) * 0.3
    uvs = np.zeros((12, 3, 2))
    for face in range(6):
        quad = face_uv + [0.33 * (face % 3), 0.5 * (face // 3)]
        # corner k of the two triangles of face `face`: positions of its 4 distinct verts
        verts = list(dict.fromkeys(f[2 * face].tolist() + f[2 * face + 1].tolist()))
        lookup = {vert: quad[i] for i, vert in enumerate(verts)}
        for t in (2 * face, 2 * face + 1):
            uvs[t] = [lookup[x] for x in f[t]]
    assert atlas.chart_ids(f, uvs).max() == 6
    # One UV per vertex (a projection): every shared edge matches, the cube is one island.
    proj = v[:, :2] * 0.5 + v[:, 2:3] * 0.25
    assert (atlas.chart_ids(f, proj[f]) == 1).all()
    # The same with face 0's corners moved: by 1e-7 (< the 1e-6 match) still one island;
    # by 1e-3 face 0 is cut off along its four edges (its diagonal still joins its two
    # triangles).
    for shift, islands in ((1e-7, 1), (1e-3, 2)):
        nudged = proj[f].copy()
        nudged[0:2] += shift
        ids = atlas.chart_ids(f, nudged)
        assert ids.max() == islands
        assert ids[0] == ids[1]


def test_chart_ids_200k_triangles_fast():
    n = 317  # 2 * 316^2 = 199,712 triangles
    idx = np.arange(n * n).reshape(n, n)
    q = np.stack([idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(),
                  idx[1:, :-1].ravel()], 1)
    f = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    y, x = np.divmod(np.arange(n * n), n)
    uv = np.stack([x, y], 1)[f] / (n - 1.0)
    # Four islands: shift the UVs of each quadrant of triangles apart (by their first
    # vertex, so the cut runs along grid lines).
    ty, tx = np.divmod(f[:, 0], n)
    quadrant = (ty >= n // 2) * 2 + (tx >= n // 2)
    uv = uv + quadrant[:, None, None] * 2.0
    start = time.perf_counter()
    ids = atlas.chart_ids(f, uv)
    elapsed = time.perf_counter() - start
    assert ids.max() == 4
    for k in range(4):
        assert len(np.unique(ids[quadrant == k])) == 1
    # Budget from the spec ("a few seconds" for 200k triangles); measured ~0.3 s here.
    assert elapsed < 5.0


def test_check_layout_finds_overlap_and_out_of_range():
    def square(x0, y0, side):
        c = np.array([[x0, y0], [x0 + side, y0], [x0 + side, y0 + side], [x0, y0 + side]])
        return np.array([c[[0, 1, 2]], c[[0, 2, 3]]])

    tris = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    # Squares [0.1, 0.5]^2 and [0.3, 0.7]^2 at 100 texels: texel centres 30.5 .. 49.5
    # lie in both, 20 x 20 = 400 texels (no centre sits on an edge).
    uvs = np.concatenate([square(0.1, 0.1, 0.4), square(0.3, 0.3, 0.4)])
    [message] = atlas.check_layout(tris, uvs, 100)
    assert message.startswith("400 texels are covered by more than one chart (overlapping "
                              "UVs)") and "Lightmap Pack" in message
    # Two islands that only touch along an edge share no texel (each centre on the
    # common edge belongs to one side).
    touching = np.concatenate([square(0.1, 0.1, 0.4), square(0.5, 0.1, 0.4)])
    assert atlas.check_layout(tris, touching, 100) == []
    # Out of range: one triangle's corner at u = 1.2 (and a NaN one counts too).
    bad = touching.copy()
    bad[3, 1, 0] = 1.2
    bad[2, 0, 1] = np.nan
    assert atlas.check_layout(tris, bad, 100) == ["2 triangles have UVs outside [0, 1]"]


def test_check_layout_of_packed_atlas_is_clean(scene):
    meshes, resolution, padding, uvs = scene
    v, f = meshes[1]
    assert atlas.check_layout(f, uvs[1], resolution) == []


def test_xatlas_image_rows_are_our_rows():
    """pack() uses xatlas' UVs without a flip; that is right only if row y of xatlas'
    own chart image is texel row y (v = (y + 0.5) / H) of our convention."""
    import xatlas

    v, f = uv_sphere(6)
    xa = xatlas.Atlas()
    xa.add_mesh(v.astype(np.float32), f.astype(np.uint32))
    opts = xatlas.PackOptions()
    opts.resolution, opts.padding, opts.texels_per_unit = 64, 2, 8.0
    opts.bilinear = opts.create_image = True
    xa.generate(xatlas.ChartOptions(), opts)
    assert (xa.width, xa.height) == (64, 64)
    painted = xa.get_chart_image(0).sum(axis=-1) > 0
    _, indices, uv = xa[0]
    ours = centre_raster(uv[indices].astype(np.float64), np.arange(1, len(indices) + 1), 64)
    inside = ours > 0
    assert inside.sum() > 500
    # Every texel centre we find inside a chart is painted by xatlas; flipped, most are not.
    assert painted[inside].all()
    assert painted[::-1][inside].mean() < 0.5


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="packing forks on Linux only")
def test_a_crashing_xatlas_is_retried_and_never_takes_the_process_down(tmp_path, monkeypatch):
    """xatlas 0.0.11 segfaults now and then: pack() runs it in a forked child, retries a
    child that died of a signal, and turns repeated crashes into a BakeError."""
    import os
    import signal
    from photon_gather.engine.errors import BakeError
    v, f = cube()
    real = atlas._pack
    marker = tmp_path / "crashes"

    def crash_first(meshes, resolution, padding):
        done = len(marker.read_text()) if marker.exists() else 0
        marker.write_text("x" * (done + 1))
        if done < 2:
            os.kill(os.getpid(), signal.SIGSEGV)
        return real(meshes, resolution, padding)

    monkeypatch.setattr(atlas, "_pack", crash_first)
    (uv,) = atlas.pack([(v, f)], 64, 2)  # two crashes, the third child succeeds
    assert marker.read_text() == "xxx"
    assert uv.shape == (len(f), 3, 2) and np.isfinite(uv).all()
    monkeypatch.setattr(atlas, "_pack", lambda *a: os.kill(os.getpid(), signal.SIGSEGV))
    with pytest.raises(BakeError, match="xatlas crashed 3 times"):
        atlas.pack([(v, f)], 64, 2)


def _shards(n, seed=0):
    """n separate, randomly placed and turned 0.1 m quads (two triangles): n charts."""
    rng = np.random.default_rng(seed)
    positions, triangles = [], []
    for i in range(n):
        c = rng.uniform(-1, 1, 3)
        a, b = rng.normal(size=3), rng.normal(size=3)
        a /= np.linalg.norm(a)
        b -= a * (a @ b)
        b /= np.linalg.norm(b)
        positions += [c + 0.05 * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        triangles += [(4 * i, 4 * i + 1, 4 * i + 2), (4 * i, 4 * i + 2, 4 * i + 3)]
    return np.array(positions), np.array(triangles)


def _count_runs(monkeypatch):
    """The scale of every xatlas run ``atlas._pack`` makes, in a list it fills."""
    runs = []
    generate = atlas._generate

    def counted(*args):
        runs.append(args[3])
        return generate(*args)

    monkeypatch.setattr(atlas, "_generate", counted)
    return runs


@pytest.mark.parametrize("charts, resolution, padding, most_runs", [
    # 400 charts of at least 1 + 4 texels a side (the padding shared with a neighbour)
    # need 10,000 texels, over (32 + 4)^2: refused after the one run that counts them.
    (400, 32, 4, 1),
    # 100 charts of 1 + 1 texels a side would fit 32^2 by that bound, but their
    # padding and rounding need a side of ~40 at any scale: three runs of the search,
    # then its smallest scale, which does not fit either.
    (100, 32, 1, 4),
])
def test_charts_that_cannot_fit_are_refused_without_forty_runs(monkeypatch, charts,
                                                               resolution, padding,
                                                               most_runs):
    """Each xatlas run over a big scene takes seconds (6-10 s for the 143k-triangle Grey
    & White Room here), and the scale search used to run 40 of them per padding before
    saying the charts do not fit: half an hour at the defaults. Now the padding floor,
    or the search's smallest scale tried after three runs, ends it early, with the
    chart count in the message."""
    runs = _count_runs(monkeypatch)
    with pytest.raises(BakeError, match=f"{charts:,} charts"):
        atlas._pack([_shards(charts)], resolution, padding)
    # most_runs: the bound each rule gives (above); the old search took MAX_TRIES = 40.
    assert 1 <= len(runs) <= most_runs, runs


def test_scale_search_still_finds_a_fit_for_many_charts(monkeypatch):
    """The same 100 charts fit 64^2 with 1 texel of padding (~40 texels a side): the
    search still finds the scale, every chart inside the image, in the runs it took
    before and at most one more (the smallest-scale probe)."""
    runs = _count_runs(monkeypatch)
    uvs = atlas._pack([_shards(100)], 64, 1)[0]
    assert uvs.shape == (200, 3, 2) and uvs.min() >= 0.0 and uvs.max() <= 1.0
    # The search's own runs (measured 3 here) and the probe; never its 40.
    assert len(runs) <= 12, runs
