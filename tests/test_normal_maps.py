"""Normal maps (engine/normal_maps.py): a tangent-space Normal Map node on the BSDF
bends each texel's shading normal, and Cycles' DIFFUSE bake gives the irradiance about
it. The model that scales the photons' irradiance (numpy, against numerical
integration), and the whole bake against Cycles on a room whose walls carry a strong
normal map."""
import math

import bmesh

import bpy
import numpy as np
import pytest

from photon_gather.engine import normal_maps
from photon_gather.engine.errors import Warnings
from photon_gather.operators import shaders
from devkit.cycles_bake import cycles_bake
from support.bake_helpers import (closed_room, configure, make_light, room_agreement, run_job,
                                  select_only)

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


# ------------------------------------------------------------------ the model (numpy)

def _hemisphere(k=400):
    """Directions over the upper hemisphere (z > 0) and their solid angles (midpoint
    rule in cos theta and phi)."""
    mu = (np.arange(k) + 0.5) / k
    phi = (np.arange(2 * k) + 0.5) / (2 * k) * 2 * math.pi
    mm, pp = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1 - mm ** 2)
    w = np.stack([s * np.cos(pp), s * np.sin(pp), mm], -1).reshape(-1, 3)
    return w, np.full(w.shape[0], (1.0 / k) * (math.pi / k))


def _exact(radiance, w, dw, n, bent):
    """E(bent) / E(n) as Cycles defines it (the bent cosine times its bump shadowing
    term, normal_maps.shadowing, over the smooth normal's hemisphere) and the
    flux-weighted mean direction for ``radiance`` (over w)."""
    e_n = (radiance * np.maximum(w @ n, 0) * dw).sum()
    s = normal_maps.shadowing(np.broadcast_to(n, w.shape), np.broadcast_to(bent, w.shape), w)
    e_b = (radiance * np.maximum(w @ bent, 0) * s * dw).sum()
    d = ((radiance * np.maximum(w @ n, 0) * dw)[:, None] * w).sum(0) / e_n
    return e_b / e_n, d


def _tilted(theta, phi):
    return np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                     math.cos(theta)])


def test_the_ratio_is_exact_for_one_distant_light_and_for_uniform_light():
    """A distant light from w0: E(N') / E(N) = max(0, N'.w0) S(w0) / N.w0 exactly (S the
    shadowing term); uniform light over the hemisphere: its integral (numerical, 400 x
    800 cells, against the model's 64 x 128 table interpolated over 181 angles: within
    1e-3). Normals bent by up to 60 degrees in any azimuth."""
    n = np.array([0.0, 0.0, 1.0])
    w, dw = _hemisphere()
    uniform = np.ones(w.shape[0])
    rng = np.random.default_rng(2)
    for _ in range(20):
        bent = _tilted(rng.uniform(0, math.pi / 3), rng.uniform(0, 2 * math.pi))
        w0 = _tilted(rng.uniform(0, 1.2), rng.uniform(0, 2 * math.pi))
        got = normal_maps.ratio(n[None], w0[None], bent[None])[0]
        s = normal_maps.shadowing(n[None], bent[None], w0[None])[0]
        assert got == pytest.approx(max(0.0, bent @ w0) * s / (n @ w0), rel=1e-9, abs=1e-12)
        exact, d = _exact(uniform, w, dw, n, bent)
        assert np.linalg.norm(d - 2 / 3 * n) < 1e-4
        assert normal_maps.ratio(n[None], d[None], bent[None])[0] == pytest.approx(exact, abs=1e-3)


def test_the_shadowing_term_is_cycles():
    """Cycles' bump shadowing term (Blender 5.0, Bump Map Correction on): 1 for an
    unbent normal, 0 for light behind the bent normal, GGX G1 of alpha^2 = tan^2(d) / 8
    at the light's cosine to the smooth normal otherwise: for a 30 degree bend and light
    80 degrees off the smooth normal, alpha^2 = 1/24, Lambda = (sqrt(1 + alpha^2
    tan^2 80) - 1) / 2."""
    n = np.array([[0.0, 0.0, 1.0]])
    bent = np.array([[math.sin(math.pi / 6), 0.0, math.cos(math.pi / 6)]])
    w = np.array([[math.sin(math.radians(80)), 0.0, math.cos(math.radians(80))]])
    lam = 0.5 * (math.sqrt(1 + (1 / 24) * math.tan(math.radians(80)) ** 2) - 1)
    assert normal_maps.shadowing(n, bent, w)[0] == pytest.approx(1 / (1 + lam), rel=1e-6)
    assert normal_maps.shadowing(n, n, w)[0] == 1.0
    behind = np.array([[-math.sin(math.radians(80)), 0.0, math.cos(math.radians(80))]])
    assert normal_maps.shadowing(n, bent, behind)[0] == 0.0


def test_the_ratio_of_mixed_light_is_close_to_the_exact_one():
    """Light that is neither: a sky brighter at the zenith (cos^2), a sky plus a sun, a
    wall-lit hemisphere brighter to one side. The model from the mean direction alone
    against the exact ratio (Cycles' shadowing term included), normals bent by up to 45
    degrees, 12 each. Measured: worst 4.6 %, mean 1.3 %, where the smooth normal's value
    (the bake before) is off by up to 68 %. Bounds: worst 10 %, mean 6 %; the smooth
    normal's worst above 30 %."""
    n = np.array([0.0, 0.0, 1.0])
    w, dw = _hemisphere()
    skies = {
        "zenith sky": w[:, 2] ** 2,
        "sky and sun": 0.3 + 40.0 * (w @ _tilted(0.6, 1.0) > math.cos(0.05)),
        "one side": 1.0 + 2.0 * np.maximum(w[:, 0], 0.0),
    }
    rng = np.random.default_rng(4)
    errors, smooth = [], []
    for name, radiance in skies.items():
        for _ in range(12):
            bent = _tilted(rng.uniform(0, math.pi / 4), rng.uniform(0, 2 * math.pi))
            exact, d = _exact(radiance, w, dw, n, bent)
            got = normal_maps.ratio(n[None], d[None], bent[None])[0]
            errors.append(abs(got / exact - 1))
            smooth.append(abs(1 / exact - 1))
    print(f"model error worst {max(errors):.3f}, mean {np.mean(errors):.3f}; the smooth "
          f"normal's worst {max(smooth):.3f}")
    assert max(errors) < 0.10 and np.mean(errors) < 0.06
    assert max(smooth) > 0.3


def test_bend_follows_the_tangent_frame_and_the_strength():
    """The map's flat colour (0.5, 0.5, 1) bends nothing; (1, 0.5, 0.5) turns the normal
    onto the tangent, (0.5, 1, 0.5) onto sign x (N x T); strength 0.5 goes half way
    (before normalising), as Cycles' normal map node."""
    n = np.array([[0.0, 0.0, 1.0]] * 4)
    t = np.array([[1.0, 0.0, 0.0]] * 4)
    colour = np.array([[0.5, 0.5, 1.0], [1.0, 0.5, 0.5], [0.5, 1.0, 0.5], [1.0, 0.5, 0.5]])
    sign = np.array([1.0, 1.0, -1.0, 1.0])
    got = normal_maps.bend(n, t, sign, colour, np.array([1.0, 1.0, 1.0, 0.5]))
    np.testing.assert_allclose(got[0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(got[1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(got[2], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(got[3], np.array([0.5, 0, 0.5]) / math.sqrt(0.5), atol=1e-12)


# ------------------------------------------------------------------ against Cycles

def _bump_image(size=256, cycles=6, slope=0.6):
    """A Non-Color tangent-space normal map of sinusoidal ridges along u and v (slopes
    up to ``slope``: ~31 degrees)."""
    u = (np.arange(size) + 0.5) / size
    x, y = np.meshgrid(u, u)
    k = 2 * math.pi * cycles
    dx, dy = slope * np.cos(k * x), 0.5 * slope * np.cos(k * y)
    n = np.stack([-dx, -dy, np.ones_like(dx)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    image = bpy.data.images.new("Bumps", size, size, float_buffer=True)
    image.colorspace_settings.name = "Non-Color"
    rgba = np.concatenate([n * 0.5 + 0.5, np.ones((size, size, 1))], -1)
    image.pixels.foreach_set(rgba.astype(np.float32).ravel())
    return image


def _normal_mapped(material, image, uv_map="PhotonLightmap", strength=1.0):
    tree = material.node_tree
    bsdf = next(n for n in tree.nodes if n.type in ("BSDF_PRINCIPLED", "BSDF_DIFFUSE"))
    tex = tree.nodes.new("ShaderNodeTexImage")
    tex.image = image
    uv = tree.nodes.new("ShaderNodeUVMap")
    uv.uv_map = uv_map
    tree.links.new(uv.outputs["UV"], tex.inputs["Vector"])
    node = tree.nodes.new("ShaderNodeNormalMap")
    node.uv_map = uv_map
    node.inputs["Strength"].default_value = strength
    tree.links.new(tex.outputs["Color"], node.inputs["Color"])
    tree.links.new(node.outputs["Normal"], bsdf.inputs["Normal"])
    return node


def _ridged_room():
    """The closed room and its block, a point light under the ceiling, the room's
    lightmap UVs generated at 64^2 (the normal map reads them) and then the ridged map
    on the room's material."""
    room, block = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.6), power=100.0, radius=0.0)
    configure(resolution=64, uv_source="GENERATE")
    select_only([room, block])
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    _normal_mapped(room.material_slots[0].material, _bump_image())
    return room, block


def _against_cycles(room, block, lighting):
    """(job, room_agreement) of the room against Cycles' 128-sample bake of it
    (``lighting`` INDIRECT or FULL), our bake at 300k photons, seed 1."""
    passes = ("DIRECT", "INDIRECT") if lighting == "FULL" else ("INDIRECT",)
    ref, covered = cycles_bake([room], "PhotonLightmap", 64, 64, samples=128,
                               pass_filter=passes, diffuse_bounces=12, max_bounces=12)
    configure(uv_source="EXISTING", photons=300_000, keep_debug_maps=True,
              lighting=lighting, seed=1)
    select_only([room, block])
    job = run_job(objects=[room, block])
    return job, room_agreement(room, ref, covered)


@pytest.mark.parametrize("lighting", ["INDIRECT", "FULL"])
def test_a_normal_mapped_room_bakes_as_cycles(lighting):
    """The closed room (albedo 0.5) whose walls carry the ridged normal map (through the
    lightmap UVs, ~10 texels a period at 64^2), a point light under the ceiling, against
    Cycles per texel. The map moves Cycles' room by 0.842 (INDIRECT) / 0.924 (FULL) in
    energy. Before (the smooth normal baked: the map left out of our bake only),
    energy / RMSE: INDIRECT 1.173 / 23.5 %, FULL 1.067 / 20.4 %. After: 0.999 / 9.0 %,
    0.998 / 4.2 % (4 x 4 sub-texel normals; 1.000 / 4.1 % at the texel centres),
    where the same room without the map bakes 1.001 / 7.8 % and 1.000 / 3.9 %
    (Cycles' own noise at 128 samples is most of that). Bounds: energy within
    1.5 % (both totals' Monte Carlo error below 0.5 %), RMSE below 12 % / 6 % (the
    map-free room's plus what the indirect light's model adds, ~1.3 % mean)."""
    room, block = _ridged_room()
    job, (ratio, rel_rmse, n) = _against_cycles(room, block, lighting)
    assert not [w for w in job.report.warnings if "Normal" in w], job.report.warnings
    print(f"{lighting}: energy ratio {ratio:.4f}, RMSE {rel_rmse:.3f} ({n} texels)")
    assert ratio == pytest.approx(1.0, abs=0.015)
    assert rel_rmse < (0.12 if lighting == "INDIRECT" else 0.06)


def _unfollowed_normal(material, case):
    """Put on ``material``'s BSDF a Normal the adapter does not read itself: a Bump node
    on a Noise texture, a Normal Map in Object space, a Normal Map fed by a procedural
    texture. Returns the node on the Normal."""
    tree = material.node_tree
    bsdf = next(n for n in tree.nodes if n.type in ("BSDF_PRINCIPLED", "BSDF_DIFFUSE"))
    if case == "bump node":
        node = tree.nodes.new("ShaderNodeBump")
        tree.links.new(tree.nodes.new("ShaderNodeTexNoise").outputs["Fac"], node.inputs["Height"])
    else:
        node = tree.nodes.new("ShaderNodeNormalMap")
        if case == "object space":
            node.space = "OBJECT"
            tex = tree.nodes.new("ShaderNodeTexImage")
            tex.image = _bump_image()
        else:
            tex = tree.nodes.new("ShaderNodeTexNoise")
        tree.links.new(tex.outputs["Color"], node.inputs["Color"])
    tree.links.new(node.outputs["Normal"], bsdf.inputs["Normal"])
    return node


@pytest.mark.parametrize("case", ["bump node", "object space", "procedural colour"])
def test_a_normal_the_adapter_cannot_read_goes_to_cycles(case):
    """A Bump node, a Normal Map in Object space, a Normal Map fed by a procedural
    texture: the material is pending for Cycles' NORMAL bake (albedo_bake's 'normal'
    kind), no warning yet; the warning it keeps names the material and the node and
    says the smooth normal is baked, for the case Cycles cannot evaluate it (below)."""
    room, _ = closed_room()
    material = room.material_slots[0].material
    node = _unfollowed_normal(material, case)
    warnings = Warnings()
    table = shaders.MaterialTable(warnings)
    index = table.index(material)
    assert table.infos[index].normal_map is None
    assert not [w for w in warnings if "ormal" in w], list(warnings)
    pend = table.pending_normal[index]
    assert material.name in pend.warning and node.name in pend.warning \
        and "smooth normal" in pend.warning


def test_where_cycles_cannot_evaluate_the_normal_the_warning_names_it():
    """The room's mesh already holds Blender's 8 UV layers, so the temporary layer of
    Cycles' NORMAL bake cannot be added: the bake goes on with the smooth normal, and
    the report says why and names the material and the Bump node; the mesh keeps its
    layers."""
    room, block = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.6), power=100.0, radius=0.0)
    configure(resolution=32, uv_source="GENERATE")
    select_only([room, block])
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    while len(room.data.uv_layers) < 8:
        room.data.uv_layers.new(name=f"extra{len(room.data.uv_layers)}")
    layers = [l.name for l in room.data.uv_layers]
    node = _unfollowed_normal(room.material_slots[0].material, "bump node")
    configure(uv_source="EXISTING", photons=20_000, lighting="FULL")
    select_only([room, block])
    job = run_job(objects=[room, block])
    assert any("cannot take another UV layer" in w for w in job.report.warnings), \
        job.report.warnings
    assert any("'Room'" in w and node.name in w and "smooth normal" in w
               for w in job.report.warnings), job.report.warnings
    assert job.engine.groups[0].shading is None
    assert [l.name for l in room.data.uv_layers] == layers


def test_cycles_normal_bake_gives_the_normal_map_nodes_normals():
    """The ridged room's normal map read by the adapter (its image through the Normal
    Map node), and the same map behind a Mix node (factor 0) the adapter does not
    follow, so Cycles bakes the material's shading normal in tangent space of a
    temporary cell layout and the bake reads that: the two bent normals per texel agree
    (measured: median 0.03 degrees, the largest 0.35, where the map tilts them by 25
    degrees median). Bound: 0.2 degrees median, 1.5 the largest (Cycles' 4 jittered
    samples per cell texel and the cells' bilinear lookup against the map's own)."""
    room, block = _ridged_room()
    configure(uv_source="EXISTING", photons=20_000, keep_debug_maps=True, lighting="FULL",
              seed=1)
    select_only([room, block])
    job = run_job(objects=[room, block])
    direct, mapped = job.engine.groups[0].shading
    tree = room.material_slots[0].material.node_tree
    node = next(n for n in tree.nodes if n.type == "NORMAL_MAP")
    mix = tree.nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    mix.inputs["Factor"].default_value = 0.0
    tree.links.new(node.inputs["Color"].links[0].from_node.outputs["Color"], mix.inputs["A"])
    tree.links.new(mix.outputs["Result"], node.inputs["Color"])
    layers = [l.name for l in room.data.uv_layers]
    select_only([room, block])
    job = run_job(objects=[room, block])
    assert not [w for w in job.report.warnings if "ormal" in w], job.report.warnings
    baked, mapped_b = job.engine.groups[0].shading
    assert (mapped_b == mapped).all()
    cos = np.clip((direct[mapped] * baked[mapped]).sum(-1), -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    tilt = np.degrees(np.arccos(np.clip((direct[mapped] * job.engine.groups[0].maps.normal[
        mapped][:, None]).sum(-1), -1.0, 1.0)))
    print(f"angle between the two: median {np.median(angle):.3f}, max {angle.max():.3f} deg; "
          f"tilt median {np.median(tilt):.1f} deg")
    assert np.median(tilt) > 10.0  # the map does bend them
    assert np.median(angle) < 0.2 and angle.max() < 1.5
    assert [l.name for l in room.data.uv_layers] == layers  # the temporary layer is gone


def _bumped_room(texture, scale, distance):
    """The closed room, a point light under the ceiling, its lightmap UVs generated at
    64^2, and on the room's material a Bump node (``distance``) on ``texture`` (Wave:
    diagonal bands; Noise) at ``scale`` in object space."""
    room, block = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.6), power=100.0, radius=0.0)
    configure(resolution=64, uv_source="GENERATE")
    select_only([room, block])
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    tree = room.material_slots[0].material.node_tree
    bsdf = next(n for n in tree.nodes if n.type in ("BSDF_PRINCIPLED", "BSDF_DIFFUSE"))
    coords, height = tree.nodes.new("ShaderNodeTexCoord"), tree.nodes.new(texture)
    if texture == "ShaderNodeTexWave":
        height.wave_type, height.bands_direction = "BANDS", "DIAGONAL"
    height.inputs["Scale"].default_value = scale
    tree.links.new(coords.outputs["Object"], height.inputs["Vector"])
    bump = tree.nodes.new("ShaderNodeBump")
    bump.inputs["Distance"].default_value = distance
    tree.links.new(height.outputs["Fac"], bump.inputs["Height"])
    tree.links.new(bump.outputs["Normal"], bsdf.inputs["Normal"])
    return room, block


@pytest.mark.parametrize("lighting,distance", [("INDIRECT", 0.4), ("FULL", 0.4),
                                               ("FULL", 0.15)])
def test_a_bump_node_bakes_as_cycles(lighting, distance):
    """The closed room whose walls carry a Bump node on a procedural height (a Wave
    texture's diagonal bands in object space, ~1 m a period: ~10 texels at 64^2),
    against Cycles per texel. Cycles' bumped room over its smooth one: 0.709 INDIRECT /
    0.809 FULL at Distance 0.4, 0.967 FULL at 0.15. Before (the smooth normal, with the
    warning), energy / RMSE: 1.395 / 43.2 %, 1.220 / 37.7 %, 1.029 / 11.4 %. After:
    1.001 / 9.1 %, 1.000 / 4.0 %, 1.002 / 4.0 % (the map-free room: ~7.8 % / 3.9 %,
    Cycles' own noise at 128 samples most of it). Bounds as for the normal map above:
    energy within 1.5 %, RMSE below 12 % / 6 %."""
    room, block = _bumped_room("ShaderNodeTexWave", 0.3, distance)
    job, (ratio, rel_rmse, n) = _against_cycles(room, block, lighting)
    assert not [w for w in job.report.warnings if "ormal" in w], job.report.warnings
    print(f"{lighting}, distance {distance}: energy ratio {ratio:.4f}, RMSE {rel_rmse:.3f} "
          f"({n} texels)")
    assert ratio == pytest.approx(1.0, abs=0.015)
    assert rel_rmse < (0.12 if lighting == "INDIRECT" else 0.06)


def test_the_live_preview_bends_the_normal_mapped_room_too():
    """The live preview keeps no photon directions: its texels are scaled by the uniform
    model, its photons bounce by the map as a bake's do. Its lightmap's level over the
    room (2 rounds) is the bake's of the same photons within 3 % (measured 1.012: the
    models differ by ~1 % here, the photons are the same; before the preview scaled its
    texels at all it read 1.099)."""
    from photon_gather.operators import preview, images as images_mod
    from photon_gather.operators.properties import to_settings

    room, block = _ridged_room()
    from photon_gather.engine import preview_loop
    configure(uv_source="EXISTING", photons=sum(preview_loop.round_photons(r) for r in range(2)),
              lighting="INDIRECT", seed=1)
    select_only([room, block])

    def level(image, maps):
        rgb = images_mod.read_pixels(image)[..., :3].astype(np.float64)
        covered = maps.surface_id > 0
        return (rgb[covered, 0] * maps.area[covered]).sum() / maps.area[covered].sum()

    ctl = preview.Controller(bpy.context, to_settings(bpy.context.scene.photon_gather),
                             [room, block], use_server=False, limit=2, processes=1)
    while not ctl.workers.done():
        ctl.tick()
    ctl.finish()
    group = ctl.job.groups[0]
    assert group.shading is not None and group.shading[1].any()
    ours = level(room.photon_gather.lightmap, group.maps)
    job = run_job(objects=[room, block])
    baked = level(room.photon_gather.lightmap, job.engine.groups[0].maps)
    print(f"preview level {ours:.4f}, bake {baked:.4f}, ratio {ours / baked:.4f}")
    assert ours == pytest.approx(baked, rel=0.03)


@pytest.mark.parametrize("mapping", ["u=x v=y", "u=y v=x"])
def test_a_face_of_many_corners_gets_the_tangent_frame_of_its_uvs(mapping):
    """Mesh.calc_tangents refuses faces of more than four corners, which Cycles maps
    all the same: such a mesh takes each triangle's own frame from its positions and
    UVs (scene_data._triangle_tangents). On a flat floor, as one octagon and as a grid
    of quads with the same planar UVs (u = x, v = y; or swapped, which mirrors the
    frame: bitangent sign -1), the frames agree with calc_tangents' (MikkTSpace) to
    1e-5."""
    import bmesh
    from photon_gather.operators import scene_data

    def floor(name, ngon):
        bm = bmesh.new()
        uv = bm.loops.layers.uv.new("UV")
        if ngon:
            bmesh.ops.create_circle(bm, cap_ends=True, segments=8, radius=1.0)
        else:
            bmesh.ops.create_grid(bm, x_segments=4, y_segments=4, size=1.0)
        for face in bm.faces:
            for loop in face.loops:
                x, y = loop.vert.co.x, loop.vert.co.y
                loop[uv].uv = (x, y) if mapping == "u=x v=y" else (y, x)
        mesh = bpy.data.meshes.new(name)
        bm.to_mesh(mesh)
        ob = bpy.data.objects.new(name, mesh)
        bpy.context.scene.collection.objects.link(ob)
        material = bpy.data.materials.new(name)
        mesh.materials.append(material)
        _normal_mapped(material, _bump_image(size=8), uv_map="UV")
        return ob

    table = shaders.MaterialTable(Warnings())
    frames = {}
    for name, ngon in (("Octagon", True), ("Quads", False)):
        ob = floor(name, ngon)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        frames[name] = scene_data.read_mesh(ob, depsgraph, table).normal_frames
    tangent = np.array([1.0, 0.0, 0.0]) if mapping == "u=x v=y" else np.array([0.0, 1.0, 0.0])
    sign = 1.0 if mapping == "u=x v=y" else -1.0
    for name, f in frames.items():
        assert f is not None and np.isfinite(f).all(), name
        np.testing.assert_allclose(f[:, :, 2:5].reshape(-1, 3), np.broadcast_to(tangent, (f.shape[0] * 3, 3)),
                                   atol=1e-5, err_msg=name)
        np.testing.assert_allclose(f[:, :, 5], sign, atol=1e-6, err_msg=name)


def test_a_bump_finer_than_a_texel_is_averaged_over_the_texel():
    """A Bump node on fine noise (a Noise texture at Scale 40 in object space: features
    of ~2.5 cm and finer octaves, under the 64^2 room's ~10 cm texels; Distance 0.05):
    Cycles' bake averages the light over each texel's bent normals, so the bake samples
    each texel's bent normal on a 4 x 4 grid (normal_maps.group_shading) and averages
    the direct term's cosine and the indirect model over it. FULL against Cycles:
    measured RMSE 16 % (35 % from the texel centre's normal alone, 43 % with the
    smooth normal), energy 1.11 (1.38 smooth). The level is not Cycles': Cycles' own
    bake of this material depends on its resolution (its Bump node differentiates over
    the bake texel's footprint: the room reads 0.615 of its smooth self at 64^2, 0.506
    at 256^2, INDIRECT), and our cells (~0.9 cm) resolve what the bilinear lookup
    smooths. Asserted: RMSE below 25 %, energy between 0.9 and 1.2 (the smooth normal's
    1.38 fails both)."""
    room, block = _bumped_room("ShaderNodeTexNoise", 40.0, 0.05)
    job, (ratio, rel_rmse, n) = _against_cycles(room, block, "FULL")
    bent, mapped = job.engine.groups[0].shading
    assert bent.ndim == 4 and bent.shape[2] == 16
    print(f"fine bump, FULL: energy ratio {ratio:.4f}, RMSE {rel_rmse:.3f} ({n} texels)")
    assert 0.9 < ratio < 1.2
    assert rel_rmse < 0.25


@pytest.mark.parametrize("sky", ["uniform", "low sun"])
def test_the_worlds_direct_light_on_a_normal_map_is_cycles(sky):
    """An open floor carrying the ridged map under the World alone (lighting FULL: the
    World's direct term, world_light.environment_irradiance), against Cycles per texel:
    the cosine about each bent normal with Cycles' shadowing term, and no light from
    below the floor's own plane (a bent normal faces some of it). ``uniform``: a
    constant World; ``low sun``: an equirectangular map with a bright patch 20 degrees
    over the horizon (grazing light, where the shadowing term matters most). 256 World
    samples a texel, so the sampling noise is small. Measured energy / RMSE: 1.001 /
    3.4 % and 0.999 / 4.5 %; before (the centre's bent cosine alone, over every
    direction the map sends, light from below the floor's plane included): 1.041 /
    10.0 % and 1.053 / 9.3 %. Asserted: within 2 % and below 6 % (Cycles' 64 samples
    and our 256)."""
    from devkit import scenes as dscenes
    from photon_gather.engine.lights import LUMINANCE

    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=1.0)
    plane = dscenes._object_from_bmesh("Floor", bm, dscenes.make_material("F", 0.5))
    if sky == "uniform":
        dscenes.set_world((1.0, 1.0, 1.0), 1.0)
    else:
        h, w = 64, 128
        image = np.full((h, w, 3), 0.05, np.float32)
        rows = (np.arange(h) + 0.5) / h * 180.0 - 90.0  # elevation, row 0 at the bottom
        cols = (np.arange(w) + 0.5) / w * 360.0
        patch = (np.abs(rows - 20.0) < 6.0)[:, None] & (np.abs(cols - 90.0) < 8.0)[None, :]
        image[patch] = 40.0
        dscenes.set_world(image=image)
    dscenes.uv_unwrap_simple([plane], "UV", 48)
    _normal_mapped(plane.material_slots[0].material, _bump_image(), uv_map="UV")
    ref, covered = cycles_bake([plane], "UV", 48, 48, samples=64,
                               pass_filter=("DIRECT", "INDIRECT"))
    configure(uv_source="EXISTING", uv_map="UV", resolution=48, photons=50_000,
              lighting="FULL", keep_debug_maps=True, seed=1, direct_samples=256)
    select_only([plane])
    job = run_job(objects=[plane])
    from photon_gather.operators import images as images_mod
    ours = images_mod.read_pixels(plane.photon_gather.lightmap)[..., :3].astype(np.float64)
    maps = job.engine.groups[0].maps
    from photon_gather.engine.noise import interior_texels
    m = covered & (maps.surface_id > 0) & interior_texels(maps.surface_id)
    o, r = ours[m] @ LUMINANCE, ref[m] @ LUMINANCE
    energy = (o * maps.area[m]).sum() / (r * maps.area[m]).sum()
    rmse = math.sqrt(np.mean((o - r) ** 2)) / r.mean()
    print(f"{sky}: energy {energy:.4f}, RMSE {rmse:.3f} ({m.sum()} texels)")
    assert abs(energy - 1.0) < 0.02
    assert rmse < 0.06


@pytest.mark.parametrize("lighting", ["INDIRECT", "FULL"])
def test_bump_map_correction_off_bakes_as_cycles(lighting):
    """The ridged room with its material's Bump Map Correction off
    (``material.cycles.use_bump_map_correction``): Cycles then keeps light reaching a
    bent normal at grazing angles (its room reads 1.066 INDIRECT / 1.034 FULL of the
    corrected one), and so does the bake: the shadowing term's softening is left out
    of every part (normal_maps.shadowing ``corrected``, the model's tables without it,
    the photons' bounces, the direct term). Measured energy / RMSE: 0.996 / 9.1 %
    INDIRECT, 0.997 / 4.3 % FULL; before (baked as if it were on) 0.938 / 11.2 % and
    0.968 / 5.6 %. Asserted as for the corrected room: energy within 1.5 %, RMSE below
    12 % / 6 %."""
    room, block = _ridged_room()
    room.material_slots[0].material.cycles.use_bump_map_correction = False
    job, (ratio, rel_rmse, n) = _against_cycles(room, block, lighting)
    print(f"correction off, {lighting}: energy ratio {ratio:.4f}, RMSE {rel_rmse:.3f} "
          f"({n} texels)")
    assert ratio == pytest.approx(1.0, abs=0.015)
    assert rel_rmse < (0.12 if lighting == "INDIRECT" else 0.06)


@pytest.mark.parametrize("lighting", ["INDIRECT", "FULL"])
def test_a_displacement_output_bumps_the_normal_as_in_cycles(lighting):
    """The Wave bands' height into a Displacement node (Scale 0.4) on the Material
    Output's Displacement, the material's method Bump Only (Blender's default): Cycles
    bumps the surface's own shading normal by it (so no bump shadowing term: the
    closure's normal is the surface's), and the bake follows it through the same NORMAL
    bake. Measured energy / RMSE: 0.998 / 9.2 % INDIRECT, 0.998 / 4.3 % FULL (0.918 /
    0.957 with the shadowing term kept); before (not followed, and not warned either)
    1.279 / 32 % and 1.168 / 34 %. Asserted as for the Bump node: energy within 1.5 %,
    RMSE below 12 % / 6 %."""
    from photon_gather.operators.material import _find_output

    room, block = _bumped_room("ShaderNodeTexWave", 0.3, 0.4)
    tree = room.material_slots[0].material.node_tree
    bump = next(n for n in tree.nodes if n.type == "BUMP")
    height = bump.inputs["Height"].links[0].from_socket
    bsdf = next(n for n in tree.nodes if n.type in ("BSDF_PRINCIPLED", "BSDF_DIFFUSE"))
    for link in list(bsdf.inputs["Normal"].links):
        tree.links.remove(link)
    tree.nodes.remove(bump)
    disp = tree.nodes.new("ShaderNodeDisplacement")
    disp.inputs["Scale"].default_value = 0.4
    tree.links.new(height, disp.inputs["Height"])
    tree.links.new(disp.outputs["Displacement"], _find_output(tree).inputs["Displacement"])
    assert room.material_slots[0].material.displacement_method == "BUMP"
    job, (ratio, rel_rmse, n) = _against_cycles(room, block, lighting)
    assert not [w for w in job.report.warnings if "isplacement" in w], job.report.warnings
    assert job.engine.groups[0].shading is not None
    print(f"displacement as bump, {lighting}: energy ratio {ratio:.4f}, RMSE {rel_rmse:.3f} "
          f"({n} texels)")
    assert ratio == pytest.approx(1.0, abs=0.015)
    assert rel_rmse < (0.12 if lighting == "INDIRECT" else 0.06)


def test_a_bake_through_cycles_normal_bake_is_the_same_twice():
    """Same seed, same scene, same settings: the same lightmap, bit for bit, where the
    shading normal comes from Cycles' NORMAL bake (a Bump node on noise): Cycles' bake
    of the cells is deterministic, so the farm's tasks, each baking it again, agree."""
    from photon_gather.operators import images as images_mod

    room, block = _bumped_room("ShaderNodeTexNoise", 10.0, 0.02)
    configure(uv_source="EXISTING", photons=50_000, lighting="FULL", seed=3)
    images = []
    for _ in range(2):
        select_only([room, block])
        job = run_job(objects=[room, block])
        assert job.engine.groups[0].shading is not None
        images.append(images_mod.read_pixels(room.photon_gather.lightmap).copy())
    assert np.array_equal(images[0], images[1])
