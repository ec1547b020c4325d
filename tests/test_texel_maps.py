"""texel_maps: surface id, normal, position, world area and coverage per texel, on the GPU
(moderngl) and with the numpy reference; both against analytic values."""
import math

import numpy as np
import pytest

from photon_gather.engine import atlas

from photon_gather.gpu_passes import gl_context, texel_maps
from photon_gather.gpu_passes.texel_maps import choose_supersample, rasterize
from support.meshes import cube, uv_sphere

METHODS = ["GPU", "NUMPY"]


def world_areas(p):
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def square(uv0, uv1):
    """Unit square (world z = 0) split along its diagonal, mapped to the UV rectangle
    uv0..uv1 (an affine map, so world position is linear in UV)."""
    c = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    tri = np.array([[0, 1, 2], [0, 2, 3]])
    uvs = (np.asarray(uv0) + c * (np.asarray(uv1) - np.asarray(uv0)))[tri]
    pos = np.concatenate([c, np.zeros((4, 1))], axis=1)[tri]
    nrm = np.zeros_like(pos)
    nrm[..., 2] = 1.0
    return uvs, pos, nrm


def boundary_length_texels(f, uvs, width, height):
    """Total UV length (texels) of chart borders: edges without a UV-matching twin."""
    e = uvs[:, [1, 2, 0]] - uvs
    total = np.linalg.norm(e * [width, height], axis=2).sum()
    a, b = atlas._edge_pairs(f, uvs)
    # Each matched pair is an interior edge counted twice in `total`; remove both.
    inner = 0.0
    for tri_a, tri_b in zip(a, b):
        va, vb = set(f[tri_a]), set(f[tri_b])
        shared = list(va & vb)
        ka = [list(f[tri_a]).index(s) for s in shared]
        inner += np.linalg.norm((uvs[tri_a, ka[0]] - uvs[tri_a, ka[1]]) * [width, height])
    return total - 2 * inner


def fine_raster(uvs, width, height, s):
    """Independent reference: index+1 of a triangle whose closed UV triangle holds each
    of the s x s sample centres per texel (0 where none)."""
    img = np.zeros((height * s, width * s), dtype=np.int64)
    for k, tri in enumerate(np.asarray(uvs, float) * [width * s, height * s]):
        lo = np.floor(tri.min(0) - 0.5).astype(int)
        hi = np.ceil(tri.max(0) - 0.5).astype(int)
        xs = np.arange(max(lo[0], 0), min(hi[0], width * s - 1) + 1)
        ys = np.arange(max(lo[1], 0), min(hi[1], height * s - 1) + 1)
        if not len(xs) or not len(ys):
            continue
        px, py = np.meshgrid(xs + 0.5, ys + 0.5)
        (ax, ay), (bx, by), (cx, cy) = tri
        det = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
        l1 = ((px - ax) * (cy - ay) - (cx - ax) * (py - ay)) / det
        l2 = ((bx - ax) * (py - ay) - (px - ax) * (by - ay)) / det
        inside = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
        img[py[inside].astype(int), px[inside].astype(int)] = k + 1
    return img


def position_tolerance(maps):
    """numpy: float64 rounding. GPU: GL snaps vertices to 1/256 of a pixel (llvmpipe's
    8 sub-pixel bits) and keeps positions in float32; through the thin triangles of a
    lat-long sphere (aspect up to ~4) that moves an interpolated position by a few
    1/256 of a sample, so allow 2 % (5/256) of one sample's world size."""
    if maps.method_used == "NUMPY":
        return 1e-9
    return 0.02 * math.sqrt(maps.area.max()) / maps.supersample


def sample_area_max(maps):
    """World area of one sample of a fully covered texel, the most one sample that
    GL's and numpy's edge rules give to different triangles can move."""
    return maps.area.max() / maps.supersample ** 2


def check_gl(method):
    if method == "GPU":
        ctx = gl_context.get_context()
        assert ctx.error == "GL_NO_ERROR"


@pytest.fixture(params=METHODS)
def method(request):
    if request.param == "GPU":
        request.getfixturevalue("gl_ctx")
    return request.param


def test_supersample_choice():
    # The spec: S = 4 where 4 W <= 4096, else smaller, at least 1.
    assert [choose_supersample(w, w) for w in (16, 1024, 1500, 2048, 4096, 8192)] == \
        [4, 4, 2, 2, 1, 1]
    assert choose_supersample(256, 2048) == 2


def test_aligned_square_exact(method):
    uvs, pos, nrm = square((0.25, 0.25), (0.75, 0.75))
    maps = rasterize(uvs, pos, nrm, [1, 1], 64, 64, method=method)
    check_gl(method)
    assert maps.method_used == method and maps.warning is None
    assert maps.area.shape == (64, 64) and maps.normal.shape == (64, 64, 3)
    assert maps.surface_id.dtype == np.int32 and maps.coverage.dtype == np.float32
    assert maps.position.dtype == np.float64 and maps.area.dtype == np.float64
    inside = np.zeros((64, 64), bool)
    inside[16:48, 16:48] = True
    # Chart edges lie on texel borders, between sample centres: every texel is fully in
    # or out, and the diagonal's samples are each counted once (edge rule), so coverage
    # is exact and each texel holds 1/32^2 m^2. GPU sums are float32 per sample: 1e-6.
    assert np.array_equal(maps.coverage, inside.astype(np.float32))
    np.testing.assert_allclose(maps.area[inside], 1.0 / 32 ** 2, rtol=1e-6)
    assert (maps.area[~inside] == 0).all()
    assert maps.area.sum() == pytest.approx(1.0, rel=1e-6)
    # World position is affine in UV: a full texel's mean is the world point at its
    # centre, x = ((i + 0.5) / 64 - 0.25) * 2. GPU positions are float32: 1e-6 m.
    y, x = np.nonzero(inside)
    expect = np.stack([((x + 0.5) / 64 - 0.25) * 2, ((y + 0.5) / 64 - 0.25) * 2,
                       np.zeros(len(x))], axis=1)
    np.testing.assert_allclose(maps.position[y, x], expect, atol=1e-6)
    assert (maps.normal[inside] == [0, 0, 1]).all() and (maps.normal[~inside] == 0).all()
    assert (maps.surface_id[inside] == 1).all() and (maps.surface_id[~inside] == 0).all()


def test_shared_texels_belong_to_one_island(method):
    """Two islands (ids 1, 2) that touch along the square's diagonal: a diagonal texel
    is shared. It belongs to the island that covers most of its samples (its owner) and
    holds that island's area alone, so flux binned by owner and area agree (issue 9)."""
    uvs, pos, nrm = square((0.25, 0.25), (0.75, 0.75))
    maps = rasterize(uvs, pos, nrm, [1, 2], 64, 64, method=method)
    check_gl(method)
    inside = np.zeros((64, 64), bool)
    inside[16:48, 16:48] = True
    ids = maps.surface_id
    assert (ids[~inside] == 0).all()
    yy, xx = np.mgrid[0:64, 0:64]
    diagonal = inside & (yy == xx)
    # Off the diagonal a texel lies in one triangle: triangle 1 is the lower right half.
    assert (ids[inside & (yy < xx)] == 1).all()
    assert (ids[inside & (yy > xx)] == 2).all()
    assert (maps.coverage[inside & ~diagonal] == 1.0).all()
    # On the diagonal each island covers part of the S x S samples; the owner covers
    # at least half. The texel's area is the owner's exact share of the texel square,
    # which the diagonal through its corners halves: 0.5 x 1/32^2 m^2 (exact clipping,
    # gpu_passes/texel_area.py; float64 sums: 1e-9).
    s2 = float(maps.supersample ** 2)
    share = maps.coverage[diagonal]
    assert (share >= 0.5).all() and (share < 1.0).all()
    assert np.array_equal(np.rint(share * s2), share * s2)  # whole samples
    np.testing.assert_allclose(maps.area[diagonal], 0.5 / 32 ** 2, rtol=1e-9)
    assert np.isin(ids[diagonal], [1, 2]).all()


@pytest.mark.parametrize("size", [(256, 192)])
def test_unaligned_square_area(method, size):
    width, height = size
    u0, v0, u1, v1 = 0.13, 0.21, 0.71, 0.83
    uvs, pos, nrm = square((u0, v0), (u1, v1))
    maps = rasterize(uvs, pos, nrm, [1, 1], width, height, method=method)
    check_gl(method)
    s = maps.supersample
    assert s == 4

    # The area is each texel's exact share of the square (clipped, not counted in
    # samples), so the sum is the true 1 m^2 to float64 rounding (1e-9), and every edge
    # texel holds its covered fraction: the square's edges cut the texels at known
    # offsets. Left column: the edge at u0 W = 33.28 leaves 1 - 0.28 of texel 33.
    assert maps.area.sum() == pytest.approx(1.0, rel=1e-9)
    texel = 1.0 / ((u1 - u0) * width * (v1 - v0) * height)  # m^2 of a whole texel
    x_edge = u0 * width
    col = int(math.floor(x_edge))
    rows = slice(int(math.ceil(v0 * height)), int(math.floor(v1 * height)))
    np.testing.assert_allclose(maps.area[rows, col], (col + 1 - x_edge) * texel, rtol=1e-9)
    assert maps.coverage.max() == 1.0 and maps.coverage.min() == 0.0


def test_owner_area_skips_only_whole_squares():
    """owner_area gives the squares wholly inside a triangle its density and skips those
    wholly outside an edge without clipping them: on random triangles from a tenth of a
    texel to 40 texels wide, the same areas as clipping every (triangle, texel) pair of
    the boxes (_clipped_area alone), to float64 rounding (1e-12 of a texel: the sums
    differ only by the clipped value of a whole square, 1 to a few ulps)."""
    from photon_gather.gpu_passes import texel_area

    rng = np.random.default_rng(3)
    size = 48
    centres = rng.uniform(4, size - 4, (60, 1, 2))
    pts = centres + rng.uniform(-1, 1, (60, 3, 2)) * rng.choice([0.1, 1.5, 20.0], (60, 1, 1))
    pts = np.clip(pts, 0, size)
    e1, e2 = pts[:, 1] - pts[:, 0], pts[:, 2] - pts[:, 0]
    cw = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    pts[cw, 1], pts[cw, 2] = pts[cw, 2].copy(), pts[cw, 1].copy()
    ids = np.arange(1, 61)
    density = rng.uniform(0.5, 2.0, 60)
    for owner_id in ids:  # one triangle at a time: every texel of its box is its own
        k = owner_id - 1
        owner = np.full((size, size), owner_id)
        got = texel_area.owner_area(pts[k:k + 1], ids[k:k + 1], density[k:k + 1], owner)
        ys, xs = np.mgrid[0:size, 0:size]
        exact = texel_area._clipped_area(np.repeat(pts[k:k + 1], size * size, axis=0),
                                         xs.ravel().astype(float), ys.ravel().astype(float))
        np.testing.assert_allclose(got.ravel(), exact * density[k], rtol=0, atol=1e-12)


def test_zero_uv_area_triangles_are_skipped(method):
    uvs, pos, nrm = square((0.2, 0.2), (0.8, 0.8))
    base = rasterize(uvs, pos, nrm, [1, 1], 32, 32, method=method)
    point = np.full((1, 3, 2), 0.5)  # all corners at one UV, world area 5e5 m^2
    sliver = np.array([[[0.5, 0.5], [0.5 + 1e-9, 0.5], [0.5, 0.5 + 1e-9]]])  # 5e-14 texel^2
    nan = np.array([[[0.1, 0.1], [np.nan, 0.2], [0.3, 0.3]]])
    big = np.array([[[0, 0, 0], [1000, 0, 0], [0, 1000, 0]]], float)
    all_uvs = np.concatenate([uvs, point, sliver, nan])
    all_pos = np.concatenate([pos, big, big, big])
    all_nrm = np.concatenate([nrm, nrm[:1], nrm[:1], nrm[:1]])
    maps = rasterize(all_uvs, all_pos, all_nrm, [1, 1, 2, 3, 4], 32, 32, method=method)
    check_gl(method)
    for name in ("area", "position", "normal", "coverage"):
        assert np.isfinite(getattr(maps, name)).all(), name
    # The skipped triangles add nothing: the maps equal those of the square alone.
    np.testing.assert_array_equal(maps.area, base.area)
    np.testing.assert_array_equal(maps.surface_id, base.surface_id)


def _packed_sphere(resolution):
    """The 24-ring UV sphere packed by xatlas into a ``resolution``-texel atlas."""
    v, f = uv_sphere(24)
    (uv,) = atlas.pack([(v, f)], resolution, 3)
    return v, f, uv.astype(np.float64), resolution


@pytest.fixture(scope="module")
def packed_sphere():
    return _packed_sphere(256)


@pytest.fixture(scope="module")
def sphere_maps(packed_sphere):
    v, f, uv, res = packed_sphere
    out = {"NUMPY": rasterize(uv, v[f], v[f], atlas.chart_ids(f, uv), res, res,
                              method="NUMPY")}
    ctx = gl_context.get_context()
    if ctx is not None:
        out["GPU"] = rasterize(uv, v[f], v[f], atlas.chart_ids(f, uv), res, res)
        assert ctx.error == "GL_NO_ERROR"
    return out


@pytest.fixture(scope="module")
def big_sphere():
    return _packed_sphere(1024)


def test_sphere_area_sums_to_mesh_area(method, big_sphere):
    v, f, uv, res = big_sphere
    maps = rasterize(uv, v[f], v[f], atlas.chart_ids(f, uv), res, res, method=method)
    check_gl(method)
    true_area = world_areas(v[f]).sum()
    rel = maps.area.sum() / true_area - 1
    # Inside a chart triangles tile the plane, so only chart borders err: a border of
    # length L texels can gain or lose at most ~L samples of 1/S^2 texel each, i.e. a
    # relative error below L / (S * chart area in texels). That worst case is computed
    # here and must itself be under the spec's 0.5 % (it is ~1.3 % at 256 texels, so
    # this test uses 1024).
    border = boundary_length_texels(f, uv, res, res)
    uv_area = (0.5 * np.abs(np.cross(uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]))).sum() * res ** 2
    bound = border / (maps.supersample * uv_area)
    assert bound < 0.005
    assert abs(rel) <= bound


def test_cube_area_from_pack(method):
    v, f = cube()
    # 1024 texels: S = 4 and faces of ~300 texels a side, so the border bound below is
    # ~0.3 % (at 128 texels it would be ~3 %).
    res = 1024
    (uv,) = atlas.pack([(v, f)], res, 3)
    uv = uv.astype(np.float64)
    normals = np.repeat(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])[:, None],
                        3, axis=1)
    maps = rasterize(uv, v[f], normals, atlas.chart_ids(f, uv), res, res, method=method)
    check_gl(method)
    # Same border argument as for the sphere, computed for this layout.
    border = boundary_length_texels(f, uv, res, res)
    uv_area = (0.5 * np.abs(np.cross(uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]))).sum() * res ** 2
    bound = border / (maps.supersample * uv_area)
    assert bound < 0.005
    assert abs(maps.area.sum() / 6.0 - 1) <= bound
    # One id per face (chart); each face's texels have that face's axis as normal.
    covered = maps.coverage > 0
    assert np.unique(maps.surface_id[covered]).tolist() == list(range(1, 7))
    assert (np.abs(maps.normal[covered]).max(axis=1) == 1.0).all()


def test_sphere_coverage_normals_positions(method, packed_sphere, sphere_maps):
    v, f, uv, res = packed_sphere
    maps = sphere_maps[method]
    s = maps.supersample
    fine = fine_raster(uv, res, res, s).reshape(res, s, res, s)
    blocks = fine.transpose(0, 2, 1, 3).reshape(res, res, s * s)
    full = (blocks > 0).all(axis=2)
    empty = (blocks == 0).all(axis=2)
    # Where the independent raster finds every sample (or none) inside, coverage is 1
    # (0); texels with a sample exactly on a chart border could differ, hence the
    # margin: these must agree on all but 0.5 % of such texels, and never by more than
    # one sample (1/S^2) per texel.
    cov = maps.coverage
    assert full.sum() > 10000
    assert (cov[full] == 1.0).mean() > 0.995 and (cov[empty] == 0.0).mean() > 0.995
    assert (np.abs(cov[full] - 1.0) <= 1.0 / s ** 2 + 1e-7).all()
    assert (cov[empty] <= 1.0 / s ** 2 + 1e-7).all()
    # Normals: unit where covered (float32 rounding, 1e-6), zero where not.
    covered = cov > 0
    np.testing.assert_allclose(np.linalg.norm(maps.normal[covered], axis=1), 1.0, atol=1e-6)
    assert (maps.normal[~covered] == 0).all()
    # The corner normals are the sphere's radial directions: the texel normal is the
    # normalised position direction, up to the interpolation across one texel (~1 deg).
    radial = maps.position[covered] / np.linalg.norm(maps.position[covered], axis=1)[:, None]
    assert (np.einsum("ij,ij->i", radial, maps.normal[covered]) > 0.999).all()
    # Positions: inside the bounding box of the triangles that cover the texel's samples.
    tol = position_tolerance(maps)
    tri_lo = v[f].min(axis=1)
    tri_hi = v[f].max(axis=1)
    ys, xs = np.nonzero(covered & ~empty)
    for y, x in zip(ys, xs):
        owners = np.unique(blocks[y, x][blocks[y, x] > 0]) - 1
        p = maps.position[y, x]
        assert (p >= tri_lo[owners].min(axis=0) - tol).all()
        assert (p <= tri_hi[owners].max(axis=0) + tol).all()
    # A texel whose samples all fall in one triangle is affine: its position is the
    # triangle's point at the texel centre.
    one = full & (blocks.min(axis=2) == blocks.max(axis=2))
    ys, xs = np.nonzero(one)
    k = blocks[ys, xs, 0] - 1
    t = uv[k] * res
    centre = np.stack([xs + 0.5, ys + 0.5], axis=1)
    m = np.stack([t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]], axis=2)  # columns: edges
    l12 = np.linalg.solve(m, (centre - t[:, 0])[..., None])[..., 0]
    p = v[f[k, 0]] + l12[:, :1] * (v[f[k, 1]] - v[f[k, 0]]) + l12[:, 1:] * (v[f[k, 2]] - v[f[k, 0]])
    err = np.abs(maps.position[ys, xs] - p).max(axis=1)
    if method == "NUMPY":
        assert (err <= tol).all()
    else:
        # GL's edge rule can give a sample that the numpy raster puts in this triangle to
        # its neighbour (see test_gpu_matches_numpy): that moves the mean by at most one
        # sample's share of the texel, on a few texels (3 of ~17,000 seen).
        assert (err > tol).mean() < 1e-3
        texel_size = np.sqrt(maps.area[ys, xs].max())
        assert err.max() <= texel_size / s


def test_gpu_matches_numpy(gl_ctx, sphere_maps):
    gpu, ref = sphere_maps["GPU"], sphere_maps["NUMPY"]
    assert gpu.method_used == "GPU" and ref.method_used == "NUMPY"
    # Same samples, same estimator: sums agree to float32 rounding (1e-4 is the spec's).
    assert gpu.area.sum() == pytest.approx(ref.area.sum(), rel=1e-4)
    s2 = gpu.supersample ** 2
    diff = np.abs(gpu.coverage - ref.coverage)
    # GL's and numpy's edge rules may disagree on a sample exactly on an edge: one
    # sample per texel (1/S^2), on a small share of texels (< 1 %).
    assert diff.max() <= 1.0 / s2 + 1e-7
    assert (diff > 0).mean() < 0.01
    same = diff == 0
    # Where coverage agrees a sample on an edge inside a chart can still go to the
    # other triangle, moving at most one sample's area (float32 otherwise: 1e-5).
    np.testing.assert_allclose(gpu.area[same], ref.area[same], rtol=1e-5,
                               atol=sample_area_max(ref))
    assert np.array_equal(gpu.surface_id[same], ref.surface_id[same])
    covered = same & (ref.coverage > 0)
    np.testing.assert_allclose(gpu.position[covered], ref.position[covered],
                               atol=position_tolerance(gpu))
    # Normals: one sample of 16 from the neighbour triangle turns the mean normal by
    # at most ~1/16 of the angle between the two (< 8 deg here): 1e-2.
    np.testing.assert_allclose(gpu.normal[covered], ref.normal[covered], atol=1e-2)


def test_gpu_tiles_match_one_pass(gl_ctx, monkeypatch, packed_sphere):
    v, f, uv, _ = packed_sphere
    ids = atlas.chart_ids(f, uv)
    one = rasterize(uv, v[f], v[f], ids, 64, 48)
    # 64 x 48 texels at S = 4 in tiles of 40 samples (10 texels): 7 x 5 tiles, the last
    # ones partial.
    monkeypatch.setattr(texel_maps, "TILE_SAMPLES", 40)
    tiled = rasterize(uv, v[f], v[f], ids, 64, 48)
    assert gl_ctx.error == "GL_NO_ERROR"
    assert np.array_equal(one.coverage, tiled.coverage)
    assert np.array_equal(one.surface_id, tiled.surface_id)
    # A tile's own vertex transform snaps vertices differently, so a sample on an inner
    # edge can change triangle: one sample's area at most (float32 otherwise: 1e-6).
    np.testing.assert_allclose(tiled.area, one.area, rtol=1e-6, atol=sample_area_max(one))
    np.testing.assert_allclose(tiled.position, one.position, atol=position_tolerance(one))


def test_no_gl_falls_back_to_numpy():
    uvs, pos, nrm = square((0.25, 0.25), (0.75, 0.75))
    gl_context.set_forced_no_gl(True)
    try:
        maps = rasterize(uvs, pos, nrm, [1, 1], 16, 16, method="GPU")
    finally:
        gl_context.set_forced_no_gl(False)
    assert maps.method_used == "NUMPY"
    assert "numpy" in maps.warning and "PHOTON_GATHER_NO_GL" in maps.warning
    assert maps.area.sum() == pytest.approx(1.0, rel=1e-12)  # aligned: exact (float64)


def test_bad_ids_are_refused():
    uvs, pos, nrm = square((0.25, 0.25), (0.75, 0.75))
    with pytest.raises(ValueError):
        rasterize(uvs, pos, nrm, [0, 1], 16, 16, method="NUMPY")
    with pytest.raises(ValueError):
        rasterize(uvs, pos, nrm, [1, 1 << 24], 16, 16, method="NUMPY")
