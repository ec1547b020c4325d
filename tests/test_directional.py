"""Directional lightmaps for engines (issue 11, item 4; engine/directional.py): Unity's
dominant direction (``directional`` 'DOMINANT') and Godot 4's L1 spherical harmonics
('SH_L1'), from the bake's own photons.

Decoded with the engines' own formulas (``directional.decode_unity`` /
``decode_godot``, transcribed from UnityCG.cginc and Godot's scene shaders: README,
Directional lightmaps), the maps must give the non-directional lightmap at the texel's
normal and point at a single light; inside the closed sphere (uniform radiance over the
hemisphere) the mean direction is n x 2/3 (the mean cosine of a cosine-weighted
hemisphere), with no tangential part. The direction sums must be bit-identical for any
process count and must not change the photons.
"""
import math

import numpy as np
import pytest

from photon_gather.engine import directional as dl
from photon_gather.engine import lights as L
from photon_gather.engine import photon_tracing as pt
from photon_gather.engine.errors import BakeError
from support.meshes import icosphere
from support.trace_scenes import make_scene


# ------------------------------------------------------------------ the engine side

@pytest.fixture(scope="module")
def sphere():
    verts, faces = icosphere(3)  # 1280 triangles, one texel each
    return verts, faces[:, ::-1].copy()


def test_direction_sums_change_no_photon_and_are_identical_for_any_process_count(sphere):
    """The sums are taken at the deposit site from the photons the flux maps get (no
    random number drawn), chunk by chunk as fixed-point words: the flux maps are
    bit-identical to a trace without them, and the sums bit-identical for 1, 2 and 3
    processes and for the same seed twice."""
    scene = make_scene(*sphere, 0.5)
    light = L.Light("P", "POINT", (10.0, 10.0, 10.0))
    plain = pt.trace(scene, [light], [], 140_000, 8, 3, False)
    runs = [pt.trace(scene, [light], [], 140_000, 8, 3, False, processes=p, directional=2)
            for p in (1, 2, 3, 1)]
    assert plain.dir_sums is None and plain.first_dir_sums is None
    assert np.array_equal(plain.flux[0], runs[0].flux[0])
    for other in runs[1:]:
        assert np.array_equal(runs[0].dir_sums[0], other.dir_sums[0])
        for a, b in zip(runs[0].first_dir_sums[0], other.first_dir_sums[0]):
            assert np.array_equal(a, b)
    # A sum of unit vectors weighted by flux is at most the flux (the first hits carry
    # their own flux: everything the light emits onto the sphere, at the first hit).
    size = np.linalg.norm(runs[0].dir_sums[0], axis=-1)
    assert np.all(size <= runs[0].flux[0] * (1 + 1e-12) + 1e-300)
    first_s, first_flux, hits = runs[0].first_dir_sums[0]
    assert hits.sum() > 0 and np.all(hits == np.round(hits))
    assert np.isclose(first_flux.sum(), pt.trace(
        scene, [light], [], 140_000, 0, 3, True).flux[0].sum(), rtol=1e-12)


def _plane(n=16):
    """An n x n grid of quads in z = 0, normals up: 2 n^2 triangles, one texel each."""
    g = np.linspace(-1.0, 1.0, n + 1)
    verts = np.array([[x, y, 0.0] for y in g for x in g])
    faces = []
    for j in range(n):
        for i in range(n):
            a = j * (n + 1) + i
            faces += [[a, a + 1, a + n + 2], [a, a + n + 2, a + n + 1]]
    return verts, np.array(faces)


def test_rounds_merge_like_the_flux_maps():
    """A sun straight down onto a plane (first hits deposited): every photon arrives
    from +Z, so each round's sums are its flux times (0, 0, 1), and two rounds merged
    photon-weighted (merge_rounds) are the merged flux map (progressive.merge_flux)
    times (0, 0, 1), to float64 rounding."""
    from photon_gather.engine import progressive

    scene = make_scene(*_plane(), 0.5)
    sun = L.Light("S", "SUN", (3.0, 2.0, 1.0))
    one = pt.trace(scene, [sun], [], 70_000, 4, 9, True, directional=1)
    two = pt.trace(scene, [sun], [], 30_000, 4, 9, True, round_index=1, directional=1)
    sums = dl.merge_rounds(dl.merge_rounds(None, one.dir_sums[0], 0, 70_000),
                           two.dir_sums[0], 70_000, 30_000)
    flux, _, _ = progressive.merge_flux((one.flux[0], one.flux_a[0], one.flux_sq[0]),
                                        (two.flux[0], two.flux_a[0], two.flux_sq[0]),
                                        70_000, 30_000)
    assert flux.sum() > 0
    assert np.allclose(sums[..., 2], flux, rtol=1e-12, atol=1e-15 * flux.max())
    assert np.abs(sums[..., :2]).max() <= 1e-7 * flux.max()  # float32 directions


def test_sphere_directions_are_the_cosine_hemisphere(sphere):
    """Inside the closed sphere the bounced light is uniform, so each texel's photons
    arrive cosine-distributed about its normal: the flux-weighted mean direction is
    2/3 n with no tangential part (per texel, no kernel: texel = facet). Over 1280
    texels of ~500 photon hits each the mean of n . D has a noise of ~0.02 % (spread of
    cos under cos-weighting 0.24 / sqrt(640,000)); 1.5 % also allows the flux weights'
    spread (Russian roulette scales survivors, so the effective count is smaller)."""
    scene = make_scene(*sphere, 0.5)
    light = L.Light("P", "POINT", (10.0, 10.0, 10.0))
    result = pt.trace(scene, [light], [], 700_000, 64, 1, False, directional=1)
    flux, sums = result.flux[0], result.dir_sums[0]
    n = np.asarray(scene.tri_normals).reshape(flux.shape)  # texel i = triangle i
    d = np.divide(sums, flux[..., None], out=np.zeros_like(sums), where=flux[..., None] > 0)
    along = np.einsum("...k,...ck->...c", n, d)
    assert abs(along.mean() / (2 / 3) - 1) < 0.015, along.mean()
    tangential = d - along[..., None] * n[..., None, :]
    mean_tangential = np.linalg.norm(tangential, axis=-1).mean()
    # Per texel the tangential part is noise: sqrt(E|t|^2) = sqrt((1 - 1/2) / N) ~ 0.03
    # (E sin^2 under cos-weighting = 1/2); its mean over texels is below that.
    assert mean_tangential < 0.05, mean_tangential
    # And the encodings give the lightmap back at the normal (float64 here: 1e-9).
    e_pi = flux / np.pi  # any positive level: the encoding is linear in it
    normal = n
    l0, *planes = dl.encode("SH_L1", e_pi, d, normal)
    godot = dl.decode_godot(l0, *planes, dl.to_godot(normal))
    assert np.allclose(godot, e_pi, rtol=1e-9)
    (dir_tex,) = dl.encode("DOMINANT", e_pi, d, normal)
    assert np.allclose(dl.decode_unity(e_pi, dir_tex, normal), e_pi, rtol=1e-9)
    # L1 relative to L0 is the same as Godot's own bake of even light: (D / 2) packed.
    l1 = (np.stack([p[..., :3] for p in planes]) - 0.5) * 2.0
    assert np.allclose(np.linalg.norm(l1, axis=0).mean(), np.linalg.norm(d, axis=-1).mean())


def test_ratio_gather_of_one_direction_is_that_direction():
    """Every texel's photons from one direction: the gathered ratio is exactly that unit
    vector per channel, whatever the flux, kernel radius and acceptance."""
    rng = np.random.default_rng(0)
    h, w = 12, 10
    flux = rng.uniform(0.1, 2.0, (h, w, 3))
    u = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])
    sums = flux[..., None] * u
    sid = np.ones((h, w), np.int32)
    sid[:, :3] = 2
    normal = np.broadcast_to([0.0, 0.0, 1.0], (h, w, 3))
    got = dl.gather_ratio(flux, sums, sid, normal, None,
                          rng.integers(1, 4, (h, w)), 0.9)
    assert np.allclose(got, np.broadcast_to(u, (h, w, 3, 3)), atol=1e-12)


def test_gpu_kernel_sums_match_the_numpy_reference(gl_ctx):
    """The shader sums what the float64 reference sums (same neighbours, weights and
    radii, invalid texels out), to float32 rounding (1e-5 of the largest sum)."""
    from photon_gather.gpu_passes import directional_gather as dg

    rng = np.random.default_rng(3)
    h, w = 23, 31
    sid = rng.integers(0, 3, (h, w))
    normal = np.zeros((h, w, 3))
    normal[..., 2] = 1.0
    tilt = rng.random((h, w)) < 0.3
    normal[tilt] = [0.0, 0.6, 0.8]
    values = rng.normal(size=(h, w, 13))
    valid = rng.random((h, w)) > 0.1
    radius = rng.integers(0, 6, (h, w))
    for threshold in (0.9, 1.0):
        ref = dg.kernel_sum_numpy(values, sid, normal, valid, radius, threshold)
        with gl_ctx:
            got = dg.kernel_sum_gpu(gl_ctx, values, sid, normal, valid, radius, threshold)
        assert np.abs(got - ref).max() <= 1e-5 * np.abs(ref).max()
        assert np.all(ref[(sid == 0) | (radius == 0)] == 0)


def test_farm_refuses_directional_maps(tmp_path):
    from photon_gather.engine import farm
    from photon_gather.engine.settings import BakeSettings
    with pytest.raises(BakeError, match="no directional lightmaps"):
        farm.save_layout(str(tmp_path), None, BakeSettings(directional="SH_L1"), [], 1, "")
    with pytest.raises(BakeError, match="directional"):
        BakeSettings(directional="SH2").validated()


# ------------------------------------------------------------------ whole bakes

def _floor_scene(light):
    """A 2 m floor (one object, normal up) under one light: with Full lighting its
    lightmap is the light's direct irradiance (a plane sees no other surface)."""
    import bmesh

    from devkit import scenes
    from support import bake_helpers as bh
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=4, y_segments=4, size=1.0)
    floor = scenes._object_from_bmesh("Floor", bm, scenes.make_material("Floor", 0.5))
    if light == "POINT":
        lamp = bh.make_light("POINT", location=(0.6, -0.3, 1.2), power=300.0)
    elif light == "SPOT":
        lamp = bh.make_light("SPOT", location=(-0.4, 0.5, 1.0), power=300.0,
                             spot_size=math.radians(150.0),
                             rotation=(math.radians(20), 0.0, 0.0))
    else:  # a small square area light far away: one direction across the floor
        lamp = bh.make_light("AREA", location=(3.0, 2.0, 8.0), power=30000.0, size=0.5,
                             rotation=(0.0, math.radians(20), math.radians(30)))
        lamp.rotation_mode = "XYZ"
        # aim it at the floor's centre (-Z of the light towards the origin)
        from mathutils import Vector
        lamp.rotation_euler = (-Vector(lamp.location)).to_track_quat("-Z", "Y").to_euler()
    bh.configure(photons=300_000, resolution=32, lighting="FULL", direct_samples=4,
                 denoiser="NONE", seed=2)
    bh.select_only([floor])
    return floor, lamp


def _texels(job, ob):
    from photon_gather.operators import images
    group = job.groups[0]
    maps = group.maps
    e_pi = images.read_pixels(ob.photon_gather.lightmap)[..., :3].astype(np.float64)
    inner = (maps.surface_id > 0) & (maps.coverage >= 0.999)
    if group.valid is not None:
        inner &= group.valid
    return maps, e_pi, inner


def _angle_to_light(direction, maps, lamp):
    """Degrees between unit ``direction`` (..., 3) and the direction from each texel to
    the light's centre."""
    to_light = np.asarray(lamp.location)[None, None, :] - maps.position
    to_light /= np.linalg.norm(to_light, axis=-1, keepdims=True)
    unit = direction / np.maximum(np.linalg.norm(direction, axis=-1, keepdims=True), 1e-300)
    return np.degrees(np.arccos(np.clip(np.einsum("...k,...k->...", unit, to_light), -1, 1)))


@pytest.mark.usefixtures("fresh_blender_scene")
@pytest.mark.parametrize("light", ["POINT", "SPOT", "AREA"])
def test_single_light_maps_point_at_it_and_decode_to_the_lightmap(light):
    """Full lighting under one light: the dominant direction (Unity) and the L1 vector
    (Godot) of every lit interior texel point within 5 deg of the light (for the point
    and spot light exactly the direction to its centre; the far area light spans 3.4
    deg), and both decode, at the texel's normal, to the lightmap of a non-directional
    bake of the same seed within 2 % (the encodings make it exact: float32 storage
    leaves 1e-6, so 2 % is the issue's bound, not a noise allowance). Collecting the
    directions changes nothing else: the lightmaps of the three bakes are identical."""
    from photon_gather.operators import images
    from support import bake_helpers as bh

    floor, lamp = _floor_scene(light)
    plain = bh.run_job([floor])
    maps, plain_e, inner = _texels(plain, floor)
    lit = inner & (plain_e @ L.LUMINANCE > 0.02 * (plain_e @ L.LUMINANCE).max())
    assert lit.sum() > 200
    assert floor.photon_gather.lightmap_dir is None and plain.groups[0].dir_sums is None

    unity = bh.run_job([floor], directional="DOMINANT")
    _, e_pi, _ = _texels(unity, floor)
    assert np.array_equal(e_pi, plain_e)
    dir_tex = images.read_pixels(floor.photon_gather.lightmap_dir).astype(np.float64)
    decoded = dl.decode_unity(e_pi, dir_tex, maps.normal)
    rel = np.abs(decoded[lit] - plain_e[lit]) / plain_e[lit].max(axis=1, keepdims=True)
    assert rel.max() < 0.02, rel.max()
    dominant = (dir_tex[..., :3] - 0.5) * 2.0
    angle = _angle_to_light(dominant, maps, lamp)[lit]
    assert np.percentile(angle, 99) < 5.0 and np.median(angle) < 2.0, \
        (np.median(angle), np.percentile(angle, 99), angle.max())
    # One light: (almost) all of it from one direction, so the directionality is ~1.
    assert np.median(np.linalg.norm(dominant[lit], axis=-1)) > 0.95

    godot = bh.run_job([floor], directional="SH_L1")
    _, e_pi, _ = _texels(godot, floor)
    assert np.array_equal(e_pi, plain_e)
    pg = floor.photon_gather
    assert pg.lightmap_dir is None  # the other mode's pointer is cleared
    planes = [images.read_pixels(im).astype(np.float64) for im in
              (pg.lightmap_sh_l0, pg.lightmap_sh_l1n1, pg.lightmap_sh_l1_0, pg.lightmap_sh_l1p1)]
    decoded = dl.decode_godot(*planes, dl.to_godot(maps.normal))
    rel = np.abs(decoded[lit] - plain_e[lit]) / plain_e[lit].max(axis=1, keepdims=True)
    assert rel.max() < 0.02, rel.max()
    # The L1 vector back in Blender's axes: planes (y, z, x) of Godot = (Z, -Y, X).
    l1 = np.einsum("...cj,c->...j", np.stack([(p[..., :3] - 0.5) * 2.0 for p in planes[1:]],
                                             axis=-1), L.LUMINANCE)
    blender = np.stack([l1[..., 2], -l1[..., 1], l1[..., 0]], axis=-1)
    angle = _angle_to_light(blender, maps, lamp)[lit]
    assert np.percentile(angle, 99) < 5.0, (np.median(angle), np.percentile(angle, 99))


@pytest.mark.usefixtures("fresh_blender_scene")
def test_closed_sphere_sh_is_even_light_and_decodes_to_the_lightmap():
    """The closed sphere (indirect only, the default gather and denoiser): L1 along the
    normal is 2/3 of the light's (cosine hemisphere), its tangential part is noise, and
    Godot's decode at the normal is the lightmap (2 %, as the issue bounds it; exact up
    to float32 here). Tolerances: 3 % for the mean n . D over the sphere's texels (the
    per-texel noise averages out; the kernel mixes neighbours on facets ~8 deg apart),
    0.08 for the median tangential length (the kernel's few thousand photons give
    ~0.02-0.05 per texel)."""
    from devkit import scenes
    from photon_gather.operators import images
    from support import bake_helpers as bh

    sphere, _, _ = scenes.closed_sphere(subdivisions=3)
    bh.configure(photons=400_000, resolution=64)
    bh.select_only([sphere])
    job = bh.run_job([sphere], directional="SH_L1")
    maps, e_pi, inner = _texels(job, sphere)
    pg = sphere.photon_gather
    planes = [images.read_pixels(im).astype(np.float64) for im in
              (pg.lightmap_sh_l0, pg.lightmap_sh_l1n1, pg.lightmap_sh_l1_0, pg.lightmap_sh_l1p1)]
    n_godot = dl.to_godot(maps.normal)
    decoded = dl.decode_godot(*planes, n_godot)
    rel = np.abs(decoded[inner] - e_pi[inner]) / e_pi[inner].max(axis=1, keepdims=True)
    assert rel.max() < 0.02, rel.max()
    d = np.stack([(p[..., :3] - 0.5) * 2.0 for p in planes[1:]], axis=-1)  # (..., c, y z x)
    d_godot = d[..., [2, 0, 1]]  # x, y, z of Godot
    along = np.einsum("...k,...ck->...c", n_godot, d_godot)[inner]
    assert abs(along.mean() / (2 / 3) - 1) < 0.03, along.mean()
    tangential = d_godot[inner] - along[..., None] * n_godot[inner][:, None, :]
    assert np.median(np.linalg.norm(tangential, axis=-1)) < 0.08
    assert job.report.stage_seconds.get("directional", 0) > 0


@pytest.mark.usefixtures("fresh_blender_scene")
def test_none_collects_nothing_and_a_failed_bake_keeps_the_maps(monkeypatch):
    """An all-NONE bake allocates no direction data (the trace is asked for none, and
    no group holds any) and writes no extra image; a directional bake that fails while
    writing leaves the earlier maps as they were (pixels and pointers); Clear Lightmaps
    clears their pointers."""
    import bpy

    from photon_gather.engine import photon_tracing
    from photon_gather.operators import images, material as material_mod
    from support import bake_helpers as bh

    objects = bh.small_scene()
    asked = []
    real = photon_tracing.trace_chunks

    def spy(*args, **kwargs):
        asked.append(kwargs.get("directional", 0))
        sums = real(*args, **kwargs)
        asked.append(sums.dir_sums)
        return sums

    monkeypatch.setattr(photon_tracing, "trace_chunks", spy)
    job = bh.run_job(objects)
    assert asked == [0, None]
    assert all(g.dir_sums is None and g.first_dir_sums is None and g.directional is None
               for g in job.groups)
    assert not [i.name for i in bpy.data.images if i.name.endswith(("_dir", "_L0"))]

    bh.run_job(objects, directional="DOMINANT")
    image = objects[0].photon_gather.lightmap_dir
    before = images.read_pixels(image).copy()
    state = bh.file_state()
    bh.configure(seed=7)
    real_nodes, calls = material_mod.ensure_lightmap_nodes, []

    def failing(*args, **kwargs):  # the first wiring fails; the rollback's runs normally
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("injected")
        return real_nodes(*args, **kwargs)

    monkeypatch.setattr(material_mod, "ensure_lightmap_nodes", failing)
    with pytest.raises(RuntimeError, match="injected"):
        bh.run_job(objects, directional="DOMINANT")
    assert bh.file_state() == state
    assert objects[0].photon_gather.lightmap_dir == image
    assert np.array_equal(images.read_pixels(image), before)
    # Clear Lightmaps drops the directional maps' pointers with the lightmap's.
    bh.select_only(objects)
    assert bpy.ops.photon_gather.clear() == {"FINISHED"}
    assert all(ob.photon_gather.lightmap_dir is None for ob in objects)


@pytest.mark.usefixtures("fresh_blender_scene")
def test_batch_and_panel_take_the_setting():
    import bpy

    from photon_gather.operators import batch
    args = batch._parser().parse_args(["bake", "--directional", "SH_L1"])
    assert batch._settings(bpy.context.scene, args).directional == "SH_L1"
    assert batch._settings(bpy.context.scene,
                           batch._parser().parse_args(["bake"])).directional == "NONE"
    with pytest.raises(Exception):
        batch._parser().parse_args(["bake", "--directional", "SH2"])


@pytest.mark.usefixtures("fresh_blender_scene")
def test_a_progressive_bake_merges_the_directions_of_its_rounds():
    """Bake Until Noise traces rounds: their direction sums are merged photon-weighted
    with the flux (each texel's |sum Phi w| stays at most its flux, exact arithmetic
    up to 1e-9), and the maps still decode to the lightmap at the normal (float32)."""
    from photon_gather.operators import images
    from support import bake_helpers as bh

    objects = bh.small_scene()
    job = bh.run_job(objects, directional="SH_L1", bake_until="NOISE", target_noise=0.02,
                     photons=400_000)
    assert job.report.rounds >= 2
    group = job.groups[0]
    size = np.linalg.norm(group.dir_sums, axis=-1)
    assert np.all(size <= group.flux * (1 + 1e-9) + 1e-300) and size.max() > 0
    pg = objects[0].photon_gather
    planes = [images.read_pixels(im).astype(np.float64) for im in
              (pg.lightmap_sh_l0, pg.lightmap_sh_l1n1, pg.lightmap_sh_l1_0, pg.lightmap_sh_l1p1)]
    maps, e_pi, inner = _texels(job, objects[0])
    decoded = dl.decode_godot(*planes, dl.to_godot(maps.normal))
    assert np.abs(decoded[inner] - e_pi[inner]).max() <= 1e-5 * e_pi[inner].max()


@pytest.mark.usefixtures("fresh_blender_scene")
def test_a_map_named_like_another_lightmap_is_refused():
    """Per-object atlas: the object 'Room_dir' has the lightmap 'PhotonGather_Room_dir',
    the name of Room's direction map: refused with a clear message, nothing changed."""
    from support import bake_helpers as bh

    objects = bh.small_scene()
    objects[1].name = "Room_dir"
    message = bh.bake_error(atlas="OBJECT", directional="DOMINANT")
    assert "would overwrite the lightmap" in message and "Room_dir" in message
    bh.run_job(objects, atlas="OBJECT", directional="SH_L1")  # other suffixes: fine
