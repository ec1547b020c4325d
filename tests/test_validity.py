"""Invalid texels (engine/validity.py) on scenes built with numpy and a real mathutils
BVHTree: a box standing on a floor (closed, without bottom, sunk, rotated), a single-sided
table top, a closed room seen from inside, walls pushed into walls, a smooth sphere.

Texel maps are grids of texel centres laid over the faces (area = cell area, coverage 1),
side by side in one image with an empty gutter column between surfaces, so the coarse
pass meets several surface ids and empty texels. The geometry is axis-aligned with the
box edges on texel boundaries, so no texel centre lies within a texel/2 of a wall: the
test's answer there is exact (every ray of an enclosed centre sees a back face, every ray
of an open one a front face or nothing), and the tests compare masks exactly. Where a
fraction is asserted it is an exact count of the fixed ray pattern (16 cosine rays in 4
rings of 4 equally spaced azimuths, 8 grazing rays), not a statistic.

Every scene is run twice, coarse (4 x 4 blocks) and every texel, and the two masks must be
equal. ``test_benchmark`` prints seconds and rays at 256^2 and 512^2 (run with -s).
"""
import math

import numpy as np
import pytest

import bpy  # noqa: F401  - makes mathutils importable with the PyPI bpy module
from mathutils.bvhtree import BVHTree

from photon_gather.engine import photon_tracing as pt
from photon_gather.gpu_passes import texel_maps as tm
from photon_gather.engine import validity as V
from support import meshes

X, Y, Z = np.eye(3)


# ----------------------------------------------------------------------------- geometry

def quad(center, u, v, normal):
    """Two triangles of the rectangle center +- u +- v, wound so their normal is +normal."""
    c, u, v = (np.asarray(a, float) for a in (center, u, v))
    a, b, cc, d = c - u - v, c + u - v, c + u + v, c - u + v
    if np.dot(np.cross(b - a, cc - a), normal) < 0:
        b, d = d, b
    return [np.array([a, b, cc]), np.array([a, cc, d])]


def box(lo, hi, skip=(), inward=False):
    """Triangles of an axis-aligned box; faces named '-x', '+x', ... ; normals outward
    (inward=True: a room seen from inside)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c, h = (lo + hi) / 2, (hi - lo) / 2
    tris = []
    for k in range(3):
        i, j = [a for a in range(3) if a != k]
        for sign in (-1, 1):
            if f"{'-+'[sign > 0]}{'xyz'[k]}" in skip:
                continue
            n = np.eye(3)[k] * sign
            tris += quad(c + n * h[k], np.eye(3)[i] * h[i], np.eye(3)[j] * h[j], -n if inward else n)
    return tris


def rotate_z(tris, deg, about=(0.0, 0.0, 0.0)):
    a = math.radians(deg)
    r = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    about = np.asarray(about, float)
    return [(t - about) @ r.T + about for t in tris]


def scene_of(tris):
    """TraceScene over the triangles (tracer-only fields filled with placeholders)."""
    tri = np.asarray(tris, float).reshape(-1, 3, 3)
    T = tri.shape[0]
    verts = tri.reshape(-1, 3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    return pt.TraceScene(
        bvh=BVHTree.FromPolygons(verts.tolist(), np.arange(3 * T).reshape(T, 3).tolist()),
        tri_positions=tri, tri_normals=cross / np.linalg.norm(cross, axis=1)[:, None],
        tri_albedo=np.full((T, 3), 0.5), tri_image=np.full(T, -1, np.int32),
        tri_lightmap_uv=np.zeros((T, 3, 2), np.float32), image_sizes=[],
        scene_center=(lo + hi) / 2, scene_radius=float(np.linalg.norm(hi - lo) / 2))


# ----------------------------------------------------------------------------- texel maps

class Grid:
    """nu x nv texel centres over the rectangle origin + [0, 1] u + [0, 1] v."""

    def __init__(self, origin, u, v, nu, nv, normal):
        self.origin, self.u, self.v = (np.asarray(a, float) for a in (origin, u, v))
        self.nu, self.nv = nu, nv
        self.normal = np.asarray(normal, float)
        i = (np.arange(nu) + 0.5) / nu
        j = (np.arange(nv) + 0.5) / nv
        self.position = (self.origin + j[:, None, None] * self.v
                         + i[None, :, None] * self.u)  # (nv, nu, 3), row = v
        self.area = np.linalg.norm(np.cross(self.u, self.v)) / (nu * nv)


def atlas(grids, gutter=1):
    """One TexelMaps with the grids side by side (surface ids 1, 2, ...), an empty
    column between them; returns maps and per grid its (rows, cols) slices."""
    h = max(g.nv for g in grids)
    w = sum(g.nu for g in grids) + gutter * (len(grids) - 1)
    sid = np.zeros((h, w), np.int32)
    pos = np.zeros((h, w, 3))
    nrm = np.zeros((h, w, 3), np.float32)
    area = np.zeros((h, w))
    cov = np.zeros((h, w), np.float32)
    where, x = [], 0
    for k, g in enumerate(grids):
        sl = (slice(0, g.nv), slice(x, x + g.nu))
        sid[sl], pos[sl], nrm[sl], area[sl], cov[sl] = k + 1, g.position, g.normal, g.area, 1.0
        where.append(sl)
        x += g.nu + gutter
    return tm.TexelMaps(surface_id=sid, normal=nrm, position=pos, area=area, coverage=cov,
                        method_used="NUMPY"), where


def floor_grid(half=2.0, n=64, z=0.0):
    return Grid((-half, -half, z), 2 * half * X, 2 * half * Y, n, n, Z)


def check(scene, maps, **kw):
    """The coarse/fine mask, asserted equal to the every-texel mask."""
    fine = V.invalid_texels(scene, maps, block=1, **kw)
    coarse = V.invalid_texels(scene, maps, **kw)
    assert coarse.dtype == bool and coarse.shape == maps.surface_id.shape
    np.testing.assert_array_equal(coarse, fine)
    return coarse


def inside_footprint(positions, lo, hi):
    p = positions[..., :2]
    return np.all((p > lo) & (p < hi), axis=-1)


# ----------------------------------------------------------------------------- the cases

@pytest.mark.parametrize("skip", [(), ("-z",)], ids=["closed", "no_bottom"])
def test_box_standing_on_floor(skip):
    """Floor texels under the 1 x 1 m box (16 x 16 of them) are invalid, all others valid,
    including the ring right next to the box; the box's side and top are valid."""
    scene = scene_of(quad((0, 0, 0), 2 * X, 2 * Y, Z) + box((-0.5, -0.5, 0), (0.5, 0.5, 1), skip=skip))
    floor = floor_grid()
    side = Grid((0.5, -0.5, 0), Y, Z, 16, 16, X)
    top = Grid((-0.5, -0.5, 1), X, Y, 16, 16, Z)
    maps, (fs, ss, ts) = atlas([floor, side, top])
    bad = check(scene, maps)
    want = inside_footprint(floor.position, -0.5, 0.5)
    assert want.sum() == 256
    np.testing.assert_array_equal(bad[fs], want)
    assert not bad[ss].any() and not bad[ts].any()
    # The texels next to the box: the 1-texel ring around the footprint is valid.
    ring = inside_footprint(floor.position, -0.5 - 1 / 16, 0.5 + 1 / 16) & ~want
    assert ring.sum() == 18 * 18 - 256 and not bad[fs][ring].any()


def test_rotated_box_boundary_tracked():
    """A box turned 30 degrees about z, off the texel grid: the diagonal footprint edge
    crosses blocks; coarse/fine still equals every-texel, and a texel is invalid exactly
    where its centre lies inside the footprint. The nearest centre is 2.5e-4 m from a
    wall, 80 x the ray offset eps (3e-6 m) and far above float32 rounding (~2e-7 m):
    asserted (> 1e-4 m), so the exact comparison is not luck."""
    c = np.array([0.3, -0.2, 0.0])
    tris = quad((0, 0, 0), 2 * X, 2 * Y, Z) + rotate_z(box(c + (-0.6, -0.4, 0), c + (0.6, 0.4, 0.8)), 30, c)
    scene = scene_of(tris)
    floor = floor_grid()
    maps, (fs,) = atlas([floor])
    bad = check(scene, maps)
    a = math.radians(-30)
    q = floor.position[..., :2] - c[:2]
    local = np.stack([q[..., 0] * math.cos(a) - q[..., 1] * math.sin(a),
                      q[..., 0] * math.sin(a) + q[..., 1] * math.cos(a)], axis=-1)
    margin = np.minimum(0.6 - np.abs(local[..., 0]), 0.4 - np.abs(local[..., 1]))
    assert np.abs(margin).min() > 1e-4
    np.testing.assert_array_equal(bad[fs], margin > 0)
    assert (margin > 0).sum() > 200


def test_box_sunk_into_floor():
    """A box sunk 0.1 m into a floor. Single-plane floor: the floor under the box is
    invalid, outside valid; the box's side below the floor sees the floor's back face in
    at most half of each ring (not exactly half: the floor is finite) and void in the
    rest, the same as ground behind a single-sided wall, so it stays valid by the rule
    (a documented limit); the bottom face sees only void. Floor as a closed 0.3 m slab:
    the sunk side and the bottom lie inside the slab and are invalid, the side above
    the floor valid."""
    cube = box((-0.5, -0.5, -0.1), (0.5, 0.5, 0.9))
    floor = floor_grid()
    side = Grid((0.5, -0.5, -0.1), Y, Z, 20, 20, X)  # rows 0, 1: below z = 0
    bottom = Grid((-0.5, -0.5, -0.1), X, Y, 16, 16, -Z)
    maps, (fs, ss, bs) = atlas([floor, side, bottom])
    below = side.position[..., 2] < 0
    assert below.sum() == 40

    plane = scene_of(quad((0, 0, 0), 2 * X, 2 * Y, Z) + cube)
    bad = check(plane, maps)
    np.testing.assert_array_equal(bad[fs], inside_footprint(floor.position, -0.5, 0.5))
    assert not bad[ss].any() and not bad[bs].any()
    fc, fr = V.backface_fractions(plane, maps)
    # At most half: the floor ends 1.5 m away, and the few rays that climb less than the
    # 0.05-0.075 m to it on the way pass under its edge into the void.
    assert np.all((fc[ss][below] <= 0.5) & (fc[ss][below] >= 6 / 16))
    assert np.all((fr[ss][below] <= 0.5) & (fr[ss][below] >= 3 / 8))
    assert np.all(fc[bs] == 0) and np.all(fr[bs] == 0)

    slab = scene_of(box((-2, -2, -0.3), (2, 2, 0)) + cube)
    bad = check(slab, maps)
    np.testing.assert_array_equal(bad[fs], inside_footprint(floor.position, -0.5, 0.5))
    np.testing.assert_array_equal(bad[ss], below)
    assert bad[bs].all()


def test_single_sided_table_top_keeps_floor_valid():
    """A 2 x 2 m single-sided top (normal up) 0.5 m above the floor. Under it the cosine
    rays mostly see its back face (the centre: >= 12 of 16), but every grazing ray (85
    degrees: it reaches the top's height 5.7 m away, past the edge) escapes, so the whole
    floor stays valid. Without the grazing rays (ring_rays=0, Unity's test) the floor
    under the top would be marked; a top 0.05 m high (20 x wider than high) is enclosed
    for the grazing rays too and its centre is marked (a documented limit)."""
    floor = floor_grid()
    top = Grid((-1, -1, 0.5), 2 * X, 2 * Y, 32, 32, Z)
    maps, (fs, ts) = atlas([floor, top])
    scene = scene_of(quad((0, 0, 0), 2 * X, 2 * Y, Z) + quad((0, 0, 0.5), X, Y, Z))
    bad = check(scene, maps)
    assert not bad.any()
    fc, fr = V.backface_fractions(scene, maps)
    centre = (slice(30, 34), slice(30, 34))
    assert np.all(fc[fs][centre] >= 0.75)
    under = inside_footprint(floor.position, -1, 1)
    assert np.all(fr[fs][under] == 0)
    unity = check(scene, maps, ring_rays=0)
    assert unity[fs][centre].all() and not unity[ts].any()
    assert unity[fs][under].sum() > 0.3 * under.sum()

    low = scene_of(quad((0, 0, 0), 2 * X, 2 * Y, Z) + quad((0, 0, 0.05), X, Y, Z))
    maps_low, (fl,) = atlas([floor])
    bad = check(low, maps_low)
    assert bad[fl][centre].all()
    assert not bad[fl][~under].any()


def test_closed_room_from_inside_all_valid():
    """A 4 x 3 x 2.5 m room with inward normals: every texel of its six faces sees only
    front faces (fractions exactly 0) and is valid, corners included."""
    scene = scene_of(box((0, 0, 0), (4, 3, 2.5), inward=True))
    grids = [Grid((0, 0, 0), 4 * X, 3 * Y, 40, 30, Z), Grid((0, 0, 2.5), 4 * X, 3 * Y, 40, 30, -Z),
             Grid((0, 0, 0), 3 * Y, 2.5 * Z, 30, 25, X), Grid((4, 0, 0), 3 * Y, 2.5 * Z, 30, 25, -X),
             Grid((0, 0, 0), 4 * X, 2.5 * Z, 40, 25, Y), Grid((0, 3, 0), 4 * X, 2.5 * Z, 40, 25, -Y)]
    maps, _ = atlas(grids)
    assert not check(scene, maps).any()
    fc, fr = V.backface_fractions(scene, maps)
    ok = maps.surface_id > 0
    assert np.all(fc[ok] == 0) and np.all(fr[ok] == 0)


def doubled(tris):
    """Each triangle twice, the copy flipped: planes made two-sided by duplication."""
    return list(tris) + [t[::-1] for t in tris]


def test_doubled_planes_room_ties_count_neither_way():
    """A room whose six faces are each doubled with a flipped copy: every ray hits a
    coincident pair, which the BVH resolves its own way (the back face for some walls).
    Those rays count neither way, so the room stays valid; a closed box standing in it
    still marks the floor under it, and a single-sided top in it keeps the floor
    under it valid (its grazing rays all hit doubled walls: no ray of the ring counts)."""
    room = doubled(box((0, 0, 0), (4, 3, 2.5), inward=True))
    floor = Grid((0, 0, 0), 4 * X, 3 * Y, 64, 48, Z)
    wall = Grid((0, 0, 0), 3 * Y, 2.5 * Z, 48, 40, X)
    maps, (fs, ws) = atlas([floor, wall])
    # The BVH's own answer from the room's centre along the six axes: some back faces.
    o = np.full((6, 3), (2.0, 1.5, 1.0))
    d = np.concatenate([np.eye(3), -np.eye(3)])
    tri, _ = pt._cast_all(scene_of(room).bvh, o, d)
    assert (np.einsum("ij,ij->i", scene_of(room).tri_normals[tri], d) > 0).sum() >= 1
    assert not check(scene_of(room), maps).any()
    raw = V._Tester(scene_of(room), maps, 16, 0, 0, True)
    idx = np.flatnonzero(maps.surface_id.ravel() > 0)[:50]
    back, counted, _, _ = raw.counts(idx)
    assert np.all(counted == 0)  # every ray met a tie ...
    assert raw.stats["tie_checks"] == 16 * idx.size  # ... found by the tie check

    scene = scene_of(room + box((1.0, 1.0, 0), (2.0, 1.75, 0.8)) + quad((3.0, 2.0, 0.6), 0.5 * X, 0.5 * Y, Z))
    bad = check(scene, maps)
    np.testing.assert_array_equal(bad[fs], inside_footprint(floor.position, (1.0, 1.0), (2.0, 1.75)))
    assert not bad[ws].any()


def test_wall_pushed_into_wall():
    """Walls as closed 0.2 m slabs: wall A (x in [0, 0.2]) pushed 0.1 m into wall B
    (y in [3, 3.2]). A's +x face is invalid where it lies inside B (y > 3: 2 of 62
    columns), and B's -y face where A covers it (x in [0, 0.2]: one 4-texel column of
    blocks); everything else is valid."""
    a = box((0, 0, 0), (0.2, 3.1, 2.5))
    b = box((-1, 3, 0), (3, 3.2, 2.5))
    scene = scene_of(a + b + quad((1, 1.5, 0), 3 * X, 3 * Y, Z))
    face_a = Grid((0.2, 0, 0), 3.1 * Y, 2.5 * Z, 62, 50, X)
    face_b = Grid((-1, 3, 0), 4 * X, 2.5 * Z, 80, 50, -Y)
    maps, (sa, sb) = atlas([face_a, face_b])
    bad = check(scene, maps)
    np.testing.assert_array_equal(bad[sa], np.broadcast_to(face_a.position[..., 1] > 3, (50, 62)))
    xb = face_b.position[..., 0]
    np.testing.assert_array_equal(bad[sb], (xb > 0) & (xb < 0.2))
    assert bad[sa].sum() == 100 and bad[sb].sum() == 200


def test_single_plane_wall_pushed_through_stays_valid():
    """A room of single planes (inward) whose wall A (x = 0) runs 0.3 m past wall B
    (y = 3). The part of A beyond B sees B's back face in at most half of its rays and
    void in the rest: valid by the rule (it cannot be told from ground behind a
    single-sided wall without the lights; a documented limit). Inside the room A is
    valid."""
    room = box((0, 0, 0), (4, 3, 2.5), inward=True, skip=("-x",))
    wall_a = quad((0, 1.65, 1.25), 1.65 * Y, 1.25 * Z, X)
    scene = scene_of(room + wall_a)
    face_a = Grid((0, 0, 0), 3.3 * Y, 2.5 * Z, 66, 50, X)
    maps, (sa,) = atlas([face_a])
    assert not check(scene, maps).any()
    fc, fr = V.backface_fractions(scene, maps)
    beyond = face_a.position[..., 1] > 3
    assert np.all(fc[sa][beyond] <= 0.5) and np.all(fr[sa][beyond] <= 0.5)
    assert np.all(fc[sa][~beyond] == 0)


def test_intersecting_boxes_limit():
    """Two closed boxes pushed into each other on a floor. Outside both: valid; inside
    both: invalid; inside one box far (> 0.5 m) from the other's face: invalid. Inside
    one box near the other's wall, that wall's front face fills more than a quarter of
    the view, so those texels stay valid (a documented limit: a foreign face in an
    enclosure looks like the open side of a half-open texel). Measured: 76 of 272 and
    72 of 272 texels of the two one-box parts; asserted below 1/3."""
    a, b = ((-1, -0.5, 0), (0.5, 0.5, 1)), ((0, -0.4, 0), (1.5, 0.6, 0.8))
    scene = scene_of(quad((0, 0, 0), 2 * X, 2 * Y, Z) + box(*a) + box(*b))
    floor = floor_grid()
    maps, (fs,) = atlas([floor])
    bad = check(scene, maps)[fs]
    p = floor.position
    in_a = inside_footprint(p, a[0][:2], a[1][:2])
    in_b = inside_footprint(p, b[0][:2], b[1][:2])
    assert not bad[~(in_a | in_b)].any()
    assert bad[in_a & in_b].all() and (in_a & in_b).sum() == 112
    assert bad[in_a & (p[..., 0] < -0.5)].all() and bad[in_b & (p[..., 0] > 1.0)].all()
    for only in (in_a & ~in_b, in_b & ~in_a):
        assert (~bad[only]).sum() < only.sum() / 3


def _sphere_maps(n, w, h, radius, centre):
    """Latitude-longitude lightmap of meshes.uv_sphere, rasterised with numpy: texel
    positions are means over the covered part, inside the faceted sphere where a texel
    spans a fold."""
    verts, faces = meshes.uv_sphere(n, radius)
    verts = verts + centre
    tri = verts[faces]
    d = verts - centre
    phi = (np.arctan2(d[:, 1], d[:, 0]) / (2 * np.pi)) % 1.0
    theta = np.arccos(np.clip(d[:, 2] / radius, -1, 1)) / np.pi
    u = phi[faces]
    pole = (theta[faces] == 0) | (theta[faces] == 1)
    for t in range(len(faces)):  # unwrap the seam, poles take their neighbours' mean
        q = u[t][~pole[t]]
        if q.max() - q.min() > 0.5:
            u[t] = np.where(u[t] < 0.5, u[t] + 1, u[t])
        u[t][pole[t]] = u[t][~pole[t]].mean()
    uv = np.stack([u, 1 - theta[faces]], axis=-1)
    normals = (tri - centre) / radius
    return tm.rasterize(uv, tri, normals, np.ones(len(faces), int), w, h, method="NUMPY"), verts, faces


def test_smooth_sphere_off_surface_positions_snapped():
    """A faceted sphere (24 x 12 quads, r = 1) on a floor, baked into a 64 x 32 lat-long
    map. Texels spanning a facet fold have their mean position inside the sphere, and
    their rays see its inside: with snap=False many are marked. Moved to the nearest
    surface point first (the default) none is."""
    centre = np.array([0.0, 0.0, 1.0])
    maps, verts, faces = _sphere_maps(12, 64, 32, 1.0, centre)
    tris = list(verts[faces]) + quad((0, 0, 0), 3 * X, 3 * Y, Z)
    scene = scene_of(tris)
    covered = maps.surface_id > 0
    assert covered.sum() > 1500
    raw = V.invalid_texels(scene, maps, block=1, snap=False)
    assert raw.sum() > 50
    assert not check(scene, maps).any()


# ----------------------------------------------------------------------------- contract

def _box_scene_maps():
    scene = scene_of(quad((0, 0, 0), 2 * X, 2 * Y, Z) + box((-0.5, -0.5, 0), (0.5, 0.5, 1)))
    maps, _ = atlas([floor_grid()])
    return scene, maps


def test_empty_zero_area_and_zero_coverage_never_marked():
    scene, maps = _box_scene_maps()
    maps.area[30, 30] = 0.0
    maps.coverage[31, 31] = 0.0
    maps.surface_id[32, 32] = 0
    maps.normal[33, 33] = 0.0
    bad = check(scene, maps)
    assert not bad[30, 30] and not bad[31, 31] and not bad[32, 32] and not bad[33, 33]
    assert bad.sum() == 256 - 4


def test_partly_covered_texels_are_tested_one_by_one():
    """Half-covered texels break their blocks' uniformity: those blocks are tested in
    full, and the answer does not change."""
    scene, maps = _box_scene_maps()
    maps.coverage[::3, ::5] = 0.5
    stats = {}
    bad = V.invalid_texels(scene, maps, stats=stats)
    np.testing.assert_array_equal(bad, V.invalid_texels(scene, maps, block=1))
    assert bad.sum() == 256
    assert stats["texels_tested"] > 0.5 * maps.surface_id.size


def test_deterministic_for_a_seed():
    scene = scene_of(quad((0, 0, 0), 2 * X, 2 * Y, Z) + quad((0, 0, 0.5), X, Y, Z)
                     + box((1.2, 1.2, 0), (1.8, 1.8, 0.5)))
    maps, _ = atlas([floor_grid()])
    a = V.backface_fractions(scene, maps, seed=7)
    b = V.backface_fractions(scene, maps, seed=7)
    c = V.backface_fractions(scene, maps, seed=8)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])  # the pattern does turn with the seed
    np.testing.assert_array_equal(check(scene, maps, seed=7), check(scene, maps, seed=8))


def test_arguments_checked():
    scene, maps = _box_scene_maps()
    for kw in ({"rays": 0}, {"backface_fraction": 0.0}, {"backface_fraction": 1.5},
               {"block": 0}, {"ring_rays": -1}):
        with pytest.raises(ValueError):
            V.invalid_texels(scene, maps, **kw)


def test_ray_pattern_is_cosine_weighted():
    """The 16 cosine rays: unit, in the upper hemisphere, 4 rings at the centres of equal
    cosine-weighted strata (sin^2 theta = 1/8, 3/8, 5/8, 7/8), mean cos theta within 1 %
    of the cosine-weighted mean 2/3; the 8 grazing rays at 85 degrees."""
    p = V.ray_pattern(16, 8)
    assert p.shape == (24, 3)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.sort(np.unique(np.round(1 - p[:16, 2] ** 2, 12))),
                               [1 / 8, 3 / 8, 5 / 8, 7 / 8], atol=1e-12)
    assert abs(p[:16, 2].mean() - 2 / 3) < 0.01 * 2 / 3
    np.testing.assert_allclose(p[16:, 2], math.cos(math.radians(85)), atol=1e-12)


def test_validity_does_not_import_bpy():
    import ast
    import inspect
    tree = ast.parse(inspect.getsource(V))
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))
             for a in n.names} | {(n.module or "").split(".")[0] for n in ast.walk(tree)
                                  if isinstance(n, ast.ImportFrom)}
    assert "bpy" not in names and "mathutils" not in names


# ----------------------------------------------------------------------------- cost

def _bench_scene(n):
    """An 8 x 8 m floor filling an n x n lightmap, cut into 4 x 4 cells of 2 m: 12 closed
    boxes of 0.4-1.2 m (turned 0-90 degrees, jittered within their cell, so they do not
    touch), a single-sided 1.6 x 1 m top 0.7 m up, three empty cells."""
    rng = np.random.default_rng(3)
    tris = quad((0, 0, 0), 4 * X, 4 * Y, Z)
    cells = [(-3 + 2 * i, -3 + 2 * j) for i in range(4) for j in range(4)]
    tris += quad(np.array([*cells[5], 0.7]), 0.8 * X, 0.5 * Y, Z)
    for k in [k for k in rng.permutation(16) if k != 5][:12]:
        c = np.array([*cells[k], 0.0]) + np.append(rng.uniform(-0.1, 0.1, 2), 0)
        s = rng.uniform(0.2, 0.6, 2)
        tris += rotate_z(box(c - np.append(s, 0), c + np.append(s, 2 * s.max())), rng.uniform(0, 90), c)
    maps, _ = atlas([floor_grid(4.0, n)])
    return scene_of(tris), maps


@pytest.mark.parametrize("n", [256, 512])
def test_benchmark(n):
    """Seconds and rays, coarse/fine against every texel (printed; no timed assertion).
    The masks must agree."""
    scene, maps = _bench_scene(n)
    coarse_stats, fine_stats = {}, {}
    coarse = V.invalid_texels(scene, maps, stats=coarse_stats)
    fine = V.invalid_texels(scene, maps, block=1, stats=fine_stats)
    np.testing.assert_array_equal(coarse, fine)
    assert coarse.sum() > 0.02 * n * n
    under_top = inside_footprint(maps.position, (-1.8, -1.5), (-0.2, -0.5))
    assert under_top.sum() > 0.02 * n * n and not coarse[under_top].any()
    fine_stats.setdefault("blocks_refined", 0)
    for name, st in (("coarse 4x4", coarse_stats), ("every texel", fine_stats)):
        queries = st["rays"] + st["nearest"] + st["tie_checks"]
        print(f"\n[validity {n}^2 {name}] texels tested {st['texels_tested']:,} of {n * n:,}, "
              f"ray_cast {st['rays']:,} + find_nearest {st['nearest']:,} + tie checks "
              f"{st['tie_checks']:,}: {st['seconds']:.2f} s ({queries / st['query_seconds'] / 1e6:.2f}"
              f" M BVH queries/s); refined blocks {st['blocks_refined']} in {st['rounds']} "
              f"rounds; invalid {int(coarse.sum()):,}")
