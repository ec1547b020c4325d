"""Base colours from node graphs (engine/albedo_graph.py, operators/albedo_nodes.py):
the photons bounce off each triangle with the colour the material shows there.

The reference is Cycles itself: its DIFFUSE bake of the COLOR pass alone is the colour
it evaluates from the same nodes, texel by texel, through the same UV layout. Every case
is one tile of one Cycles bake; ours is the per-triangle albedo the tracer gets
(bake_run.triangle_albedo over the records the bake reads)."""
import math

import bmesh
import bpy
import numpy as np
import pytest

from photon_gather.engine import albedo_graph
from photon_gather.engine import bake_run
from photon_gather.engine.errors import Warnings
from photon_gather.operators import scene_data, shaders
from devkit import scenes
from devkit.cycles_bake import cycles_albedo_bake
from support.bake_helpers import lightmap_level, run_job, select_only, shader_material

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")

TILE = 128     # texels per case tile side: 32 per face
FACES = 4      # faces per side of each case's grid: 16 texels per face
RNG_SEED = 11
EXACT = 1e-3   # face-constant colours: float32 rounding in Cycles


def _grid(name, tile, tiles, rng):
    """A 1 m grid of FACES x FACES quads whose 'LM' layer maps it onto tile ``tile`` of
    a tiles x tiles atlas, 'TexUV' onto [0, 1]^2; colour attributes 'A', 'B' (CORNER,
    one random colour and alpha per face) and 'P' (POINT, random per vertex)."""
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=FACES, y_segments=FACES, size=0.5)
    mesh = bpy.data.meshes.new(name)
    bm.to_mesh(mesh)
    bm.free()
    ob = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(ob)
    ob.location = (2.0 * tile, 0.0, 0.0)
    lm, tex = mesh.uv_layers.new(name="LM"), mesh.uv_layers.new(name="TexUV")
    tx, ty = tile % tiles, tile // tiles
    co = np.array([v.co[:2] for v in mesh.vertices]) + 0.5  # [0, 1]^2
    for poly in mesh.polygons:
        for li in poly.loop_indices:
            u, v = co[mesh.loops[li].vertex_index]
            tex.data[li].uv = (u, v)
            lm.data[li].uv = ((tx + u) / tiles, (ty + v) / tiles)
    for attr_name in ("A", "B"):
        attr = mesh.color_attributes.new(attr_name, "FLOAT_COLOR", "CORNER")
        colours = rng.uniform(0.05, 0.95, (len(mesh.polygons), 4))
        for poly in mesh.polygons:
            for li in poly.loop_indices:
                attr.data[li].color = colours[poly.index]
    attr = mesh.color_attributes.new("P", "FLOAT_COLOR", "POINT")
    colours = rng.uniform(0.05, 0.95, (len(mesh.vertices), 4))
    for i, value in enumerate(colours):
        attr.data[i].color = value
    mesh.color_attributes.render_color_index = mesh.color_attributes.find("A")
    return ob


def _gradient_image():
    image = bpy.data.images.new("Gradient", 32, 32, float_buffer=True)
    u, v = np.meshgrid((np.arange(32) + 0.5) / 32, (np.arange(32) + 0.5) / 32)
    rgba = np.stack([0.1 + 0.8 * u, 0.2 + 0.6 * v, 0.9 - 0.7 * u * v, np.ones_like(u)], -1)
    image.pixels.foreach_set(rgba.astype(np.float32).ravel())
    return image


def _attr(tree, name, output="Color", kind="ShaderNodeVertexColor"):
    node = tree.nodes.new(kind)
    if kind == "ShaderNodeVertexColor":
        node.layer_name = name
    else:
        node.attribute_name = name
    return node.outputs[output]


def _mix(tree, blend, fac=0.6, clamp=False):
    return _node(tree, "ShaderNodeMix", [("Factor_Float", fac), ("A_Color", _attr(tree, "A")),
                                         ("B_Color", _attr(tree, "B"))],
                 data_type="RGBA", blend_type=blend, clamp_result=clamp).outputs[2]


def _socket(sockets, key):
    """A node socket by identifier (the Mix node's names repeat), else by name or index."""
    if isinstance(key, int):
        return sockets[key]
    return next((s for s in sockets if s.identifier == key), None) or sockets[key]


def _node(tree, idname, inputs=(), **props):
    node = tree.nodes.new(idname)
    for key, value in props.items():
        setattr(node, key, value)
    for key, value in inputs:
        socket = _socket(node.inputs, key)
        if isinstance(value, bpy.types.NodeSocket):
            tree.links.new(value, socket)
        else:
            socket.default_value = value
    return node


def _ramp(tree, interpolation):
    node = _node(tree, "ShaderNodeValToRGB", [("Fac", _attr(tree, "A", "Fac", "ShaderNodeAttribute"))])
    ramp = node.color_ramp
    ramp.interpolation = interpolation
    ramp.elements[0].color = (0.9, 0.1, 0.2, 1.0)
    ramp.elements[1].position = 0.7
    ramp.elements[1].color = (0.1, 0.8, 0.4, 1.0)
    mid = ramp.elements.new(0.45)
    mid.color = (0.3, 0.3, 0.9, 1.0)
    return node.outputs["Color"]


def _cases(image):
    """name -> (builder(tree) -> the socket feeding Color, tolerance). Face-constant
    attributes: Cycles' texels hold exactly the face's colour (float32), 1e-3 (measured
    0.00003 at most). Per vertex (interpolated) and image cases average a varying
    colour, ours over 9 points of the triangle, Cycles' over the texels inside it: 0.02,
    measured 0.004-0.009 at 32 texels a face side, 0.009-0.017 at 16 (the reference's
    discretisation, which halves with the texel; nearest against linear image lookups
    adds up to half a pixel of the gradient)."""
    exact, smooth = EXACT, 0.02
    cases = {f"mix {b.lower()}": ((lambda t, b=b: _mix(t, b)), exact)
             for b in albedo_graph.BLENDS}
    cases.update({
        "mix add clamped": (lambda t: _mix(t, "ADD", 0.9, clamp=True), exact),
        "color attribute (render)": (lambda t: _attr(t, ""), exact),
        "attribute node alpha": (lambda t: _attr(t, "B", "Alpha", "ShaderNodeAttribute"), exact),
        "missing attribute": (lambda t: _attr(t, "Nope"), exact),
        "legacy mix multiply": (lambda t: _node(t, "ShaderNodeMixRGB", [
            ("Fac", 0.8), ("Color1", _attr(t, "A")), ("Color2", _attr(t, "B"))],
            blend_type="MULTIPLY", use_clamp=True).outputs[0], exact),
        "hue saturation value": (lambda t: _node(t, "ShaderNodeHueSaturation", [
            ("Hue", 0.3), ("Saturation", 1.4), ("Value", 0.8), ("Fac", 0.9),
            ("Color", _attr(t, "A"))]).outputs[0], exact),
        "invert": (lambda t: _node(t, "ShaderNodeInvert", [
            ("Fac", 0.7), ("Color", _attr(t, "A"))]).outputs[0], exact),
        "bright contrast": (lambda t: _node(t, "ShaderNodeBrightContrast", [
            ("Color", _attr(t, "A")), ("Bright", 0.1), ("Contrast", 0.3)]).outputs[0], exact),
        "gamma": (lambda t: _node(t, "ShaderNodeGamma", [
            ("Color", _attr(t, "A")), ("Gamma", 2.2)]).outputs[0], exact),
        "math power of a colour (luminance)": (lambda t: _node(t, "ShaderNodeMath", [
            (0, _attr(t, "A")), (1, 0.5)], operation="POWER").outputs[0], exact),
        "math multiply add clamped": (lambda t: _node(t, "ShaderNodeMath", [
            (0, _attr(t, "A", "Alpha")), (1, 1.5), (2, 0.2)], operation="MULTIPLY_ADD",
            use_clamp=True).outputs[0], exact),
        "rgb to bw": (lambda t: _node(t, "ShaderNodeRGBToBW", [
            ("Color", _attr(t, "B"))]).outputs[0], exact),
        "color ramp linear": (lambda t: _ramp(t, "LINEAR"), exact),
        "color ramp constant": (lambda t: _ramp(t, "CONSTANT"), exact),
        "separate combine": (lambda t: _combine(t), exact),
        "clamp range": (lambda t: _node(t, "ShaderNodeClamp", [
            ("Value", _attr(t, "A", "Fac", "ShaderNodeAttribute")), ("Min", 0.6),
            ("Max", 0.3)], clamp_type="RANGE").outputs[0], exact),
        "map range": (lambda t: _node(t, "ShaderNodeMapRange", [
            ("Value", _attr(t, "B", "Fac", "ShaderNodeAttribute")), ("From Min", 0.2),
            ("From Max", 0.8), ("To Min", 0.9), ("To Max", 0.1)], clamp=True).outputs[0],
            exact),
        "per-vertex colour through a ramp": (lambda t: _node(t, "ShaderNodeValToRGB", [
            ("Fac", _attr(t, "P", "Fac", "ShaderNodeAttribute"))]).outputs[0], smooth),
        "per-vertex colour": (lambda t: _attr(t, "P"), smooth),
        "image through a uv map, multiplied": (lambda t: _image_times(t, image), smooth),
        "node group, nested": (lambda t: _grouped(t), exact),
    })
    return cases


def _combine(tree):
    sep_a = _node(tree, "ShaderNodeSeparateColor", [("Color", _attr(tree, "A"))])
    sep_b = _node(tree, "ShaderNodeSeparateColor", [("Color", _attr(tree, "B"))])
    return _node(tree, "ShaderNodeCombineColor", [
        ("Red", sep_b.outputs["Green"]), ("Green", sep_a.outputs["Red"]),
        ("Blue", sep_a.outputs["Blue"])]).outputs[0]


def _group_tree(name, inner=None):
    """A node group 'Tint' -> Overlay of its input with an RGB inside (through a
    reroute); with ``inner``, that group's output is then inverted by half."""
    group = bpy.data.node_groups.new(name, "ShaderNodeTree")
    group.interface.new_socket("In", in_out="INPUT", socket_type="NodeSocketColor")
    group.interface.new_socket("Out", in_out="OUTPUT", socket_type="NodeSocketColor")
    g_in, g_out = group.nodes.new("NodeGroupInput"), group.nodes.new("NodeGroupOutput")
    reroute = group.nodes.new("NodeReroute")
    group.links.new(g_in.outputs[0], reroute.inputs[0])
    if inner is None:
        result = _node(group, "ShaderNodeMix", [("Factor_Float", 0.8), ("A_Color", reroute.outputs[0]),
                                                ("B_Color", _rgb_out(group, (0.7, 0.3, 0.5, 1.0)))],
                       data_type="RGBA", blend_type="OVERLAY").outputs[2]
    else:
        nested = _node(group, "ShaderNodeGroup", [(0, reroute.outputs[0])], node_tree=inner)
        result = _node(group, "ShaderNodeInvert", [("Fac", 0.5), ("Color", nested.outputs[0])]).outputs[0]
    group.links.new(result, g_out.inputs[0])
    return group


def _rgb_out(tree, colour):
    node = tree.nodes.new("ShaderNodeRGB")
    node.outputs[0].default_value = colour
    return node.outputs[0]


def _grouped(tree):
    outer = _group_tree("Outer", inner=_group_tree("Tint"))
    return _node(tree, "ShaderNodeGroup", [(0, _attr(tree, "A"))], node_tree=outer).outputs[0]


def _image_times(tree, image):
    uv = _node(tree, "ShaderNodeUVMap", uv_map="TexUV")
    # EXTEND: Cycles' linear lookup would blend the last half pixel with the first.
    tex = _node(tree, "ShaderNodeTexImage", [("Vector", uv.outputs[0])], image=image,
                extension="EXTEND")
    mix = _node(tree, "ShaderNodeMix", [("Factor_Float", 1.0), ("A_Color", tex.outputs["Color"]),
                                        ("B_Color", _attr(tree, "A"))],
                data_type="RGBA", blend_type="MULTIPLY")
    return mix.outputs[2]


def _material(name, build):
    mat, bsdf = shader_material(name, "ShaderNodeBsdfDiffuse")
    mat.node_tree.links.new(build(mat.node_tree), bsdf.inputs["Color"])
    return mat


def _interior_means(cycles, covered, lm_corners, res, margin):
    """(k, 3) Cycles' mean colour over the texels of each triangle (UV corners (k, 3, 2)
    in [0, 1]) whose centre lies more than ``margin`` texels inside it, and their
    counts."""
    ys, xs = np.mgrid[0:res, 0:res]
    centres = np.stack([(xs + 0.5), (ys + 0.5)], -1).reshape(-1, 2)
    means, counts = [], []
    for tri in np.asarray(lm_corners, np.float64) * res:
        inside = np.ones(len(centres), bool)
        for i in range(3):
            a, b, c = tri[i], tri[(i + 1) % 3], tri[(i + 2) % 3]
            edge = b - a
            normal = np.array([-edge[1], edge[0]]) / np.linalg.norm(edge)
            if np.dot(c - a, normal) < 0:
                normal = -normal
            inside &= (centres - a) @ normal > margin
        sel = inside & covered.reshape(-1)
        counts.append(int(sel.sum()))
        means.append(cycles.reshape(-1, 3)[sel].mean(axis=0) if sel.any() else np.zeros(3))
    return np.array(means), np.array(counts)


def _read(ob, light=True):
    """(the BakeJob, ``ob``'s record, its per-triangle albedo) after the bake reads the
    scene (Cycles' colour evaluation included), ``ob`` alone selected under a light
    (added here unless ``light`` is False)."""
    from photon_gather.operators import pipeline
    from support.bake_helpers import settings

    if light:
        scenes.add_light("POINT", location=(0.0, 0.0, 1.0), power=10.0)
    select_only([ob])
    job = pipeline.BakeJob(bpy.context, settings(photons=10_000, resolution=64), objects=[ob])
    job._read_scene()
    (record,) = [r for r in job.engine.scene.records if r.name == ob.name]
    return job, record, bake_run.triangle_albedo(record, job.engine.scene.materials)


def _cycles_means(ob, record, margin):
    """Cycles' colour bake of ``ob`` through 'LM', each triangle's mean (_interior_means)."""
    cycles, covered = cycles_albedo_bake([ob], "LM", TILE, TILE, samples=4)
    ref, _ = _interior_means(cycles, covered, record.uv_layers["LM"][record.loops], TILE, margin)
    return ref


def test_node_graphs_give_the_colour_cycles_evaluates_per_triangle():
    rng = np.random.default_rng(RNG_SEED)
    image = _gradient_image()
    cases = _cases(image)
    tiles = math.ceil(math.sqrt(len(cases)))
    res = tiles * TILE
    objects, tolerance = [], {}
    for i, (name, (build, tol)) in enumerate(cases.items()):
        ob = _grid(f"Case{i}", i, tiles, rng)
        ob.data.materials.append(_material(name, build))
        objects.append(ob)
        tolerance[ob.name] = (name, tol)
    cycles, covered = cycles_albedo_bake(objects, "LM", res, res, samples=1)
    warnings = Warnings()
    table = shaders.MaterialTable(warnings)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    failures = []
    for ob in objects:
        name, tol = tolerance[ob.name]
        record = scene_data.read_mesh(ob, depsgraph, table, ("LM",))
        ours = bake_run.triangle_albedo(record, table.infos)
        # Face-constant colours: texels 1.5 inside, whose samples stay on the face. A
        # varying colour: every texel centre inside, so the texels' mean is the
        # triangle's (the shrunk triangle's is not: its centre is the incentre).
        margin = 1.5 if tol == EXACT else 0.0
        ref, counts = _interior_means(cycles, covered, record.uv_layers["LM"][record.loops],
                                      res, margin)
        assert counts.min() > 200, (name, counts.min())  # 260-500 texels a triangle
        error = np.abs(ours - np.clip(ref, 0.0, 1.0)).max()
        print(f"{name}: max |ours - Cycles| {error:.5f} over {len(ours)} triangles")
        if not error < tol:
            failures.append((name, round(float(error), 4)))
    assert not list(warnings), list(warnings)
    # Cycles' colours span the range: the comparison is not between two near-constants.
    assert np.ptp(cycles[covered]) > 0.5
    assert not failures, failures


def _procedural(tree):
    """A colour no graph here follows: a Noise texture's colour mixed by a Checker's
    factor with a colour attribute, through a Mapping node."""
    coords = tree.nodes.new("ShaderNodeTexCoord")
    mapping = _node(tree, "ShaderNodeMapping", [("Vector", coords.outputs["Object"])])
    mapping.inputs["Scale"].default_value = (3.0, 3.0, 3.0)
    noise = _node(tree, "ShaderNodeTexNoise", [("Vector", mapping.outputs[0]), ("Scale", 2.0)])
    checker = _node(tree, "ShaderNodeTexChecker", [("Vector", coords.outputs["UV"]), ("Scale", 6.0)])
    return _node(tree, "ShaderNodeMix", [("Factor_Float", checker.outputs["Fac"]),
                                         ("A_Color", noise.outputs["Color"]),
                                         ("B_Color", _attr(tree, "A"))],
                 data_type="RGBA").outputs[2]


def test_a_colour_the_graph_cannot_follow_is_evaluated_by_cycles_and_everything_put_back():
    """Ours: the albedo the bake reads per triangle (BakeJob's scene reading, where
    Cycles bakes the colour into its temporary cells); the reference: Cycles' colour
    bake through the object's own layout, the mean over each triangle's texels.
    Tolerance 0.03: the colour varies inside each triangle (a checker's edges, noise):
    ours is the mean of 64 nearest samples of its cell (up to 64 texels a side), the
    reference's of ~500 texels (measured: worst 0.014, mean 0.006). Baked with the
    socket's own colour instead (the old behaviour, 0.2 / 0.4 / 0.6) the worst triangle
    is off by 0.56."""
    from support.bake_helpers import file_state

    rng = np.random.default_rng(RNG_SEED)
    ob = _grid("Procedural", 0, 1, rng)
    ob.data.uv_layers.active = ob.data.uv_layers["TexUV"]  # the Checker's UV: the active layer
    mat = _material("Procedural", _procedural)
    mat.node_tree.nodes["Diffuse BSDF"].inputs["Color"].default_value = (0.2, 0.4, 0.6, 1.0)
    ob.data.materials.append(mat)
    scene = bpy.context.scene
    scene.render.engine = "BLENDER_EEVEE" if "BLENDER_EEVEE" in {
        e.identifier for e in scene.render.bl_rna.properties["engine"].enum_items} else scene.render.engine
    engine_before, samples_before = scene.render.engine, scene.cycles.samples
    scenes.add_light("POINT", location=(0.0, 0.0, 1.0), power=10.0)
    before = file_state()
    job, record, ours = _read(ob, light=False)
    assert file_state() == before
    assert (scene.render.engine, scene.cycles.samples) == (engine_before, samples_before)
    assert ob.data.uv_layers.active.name == "TexUV" and len(ob.data.uv_layers) == 2
    assert not [w for w in job.warnings if "Procedural" in w], list(job.warnings)
    assert "base colours by Cycles" in job.engine.report.stage_seconds
    ref = _cycles_means(ob, record, 0.0)
    error = np.abs(ours - np.clip(ref, 0.0, 1.0)).max(axis=1)
    socket = np.abs(np.array([0.2, 0.4, 0.6]) - np.clip(ref, 0.0, 1.0)).max(axis=1)
    print(f"Cycles-evaluated colour: max error {error.max():.4f}, mean {error.mean():.4f}; "
          f"the socket's colour: max {socket.max():.4f}")
    assert np.ptp(ref) > 0.3  # the colour really varies
    assert error.max() < 0.03, error.max()


def test_a_colour_cycles_cannot_evaluate_is_named_and_its_socket_colour_used():
    """A mesh with Blender's 8 UV layers cannot take the temporary layer: the
    material's warning names the node, and the socket's own colour is used."""
    rng = np.random.default_rng(RNG_SEED)
    ob = _grid("Full", 0, 1, rng)
    while len(ob.data.uv_layers) < 8:
        ob.data.uv_layers.new(name=f"Extra{len(ob.data.uv_layers)}")
    mat = _material("Noisy", _procedural)
    mat.node_tree.nodes["Diffuse BSDF"].inputs["Color"].default_value = (0.2, 0.4, 0.6, 1.0)
    ob.data.materials.append(mat)
    job, record, ours = _read(ob)
    np.testing.assert_allclose(ours, [[0.2, 0.4, 0.6]] * len(ours), atol=1e-6)
    messages = [w for w in job.warnings if "Noisy" in w]
    assert len(messages) == 1 and "cannot follow" in messages[0] and "Texture" in messages[0], \
        list(job.warnings)
    assert any("UV layer" in w for w in job.warnings), list(job.warnings)
    assert len(ob.data.uv_layers) == 8


@pytest.mark.parametrize("kind", ["graph", "cycles"])
def test_a_closed_room_coloured_by_nodes_bounces_the_colour_it_shows(kind):
    """The closed sphere of docs/physics.md with its albedo from nodes: 'graph', a
    colour attribute 0.9 times an RGB 0.8, mixed by Multiply (rho = 0.72, followed by
    the graph); 'cycles', a Mix whose factor is a Noise texture between two greys of
    0.6 (rho = 0.6, evaluated by Cycles' bake). The level is the analytic
    Phi/A rho/(1 - rho). Baked with the socket's own colour (0.8, the old behaviour) it
    would be 4.0 / 2.571 = 1.56 and 4.0 / 1.5 = 2.67 times higher. Tolerance 1 %: the
    photon count gives the total 0.2 % noise (test_energy's bound, N rho = 250k)."""
    power = 100.0
    sphere, _, mesh_area = scenes.closed_sphere(radius=1.0, albedo=0.8, subdivisions=3,
                                                power=power)
    tree = sphere.material_slots[0].material.node_tree
    bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    if kind == "graph":
        attr = sphere.data.color_attributes.new("Tint", "BYTE_COLOR", "POINT")
        for item in attr.data:
            item.color = (0.9, 0.9, 0.9, 1.0)  # linear (Blender stores sRGB bytes)
        stored = np.empty(len(attr.data) * 4, np.float32)
        attr.data.foreach_get("color", stored)
        tint = float(stored.reshape(-1, 4)[:, 0].mean())  # the byte rounding: 0.9 +- 0.002
        rgb = _rgb_out(tree, (0.8, 0.8, 0.8, 1.0))
        mix = _node(tree, "ShaderNodeMix", [("Factor_Float", 1.0), ("A_Color", _attr(tree, "Tint")),
                                            ("B_Color", rgb)],
                    data_type="RGBA", blend_type="MULTIPLY")
        rho = tint * 0.8
    else:
        noise = tree.nodes.new("ShaderNodeTexNoise")
        mix = _node(tree, "ShaderNodeMix", [("Factor_Float", noise.outputs["Fac"]),
                                            ("A_Color", (0.6, 0.6, 0.6, 1.0)),
                                            ("B_Color", (0.6, 0.6, 0.6, 1.0))],
                    data_type="RGBA")
        rho = 0.6
    tree.links.new(mix.outputs[2], bsdf.inputs["Base Color"])
    select_only([sphere])
    job = run_job(photons=int(250_000 / rho), resolution=64)
    _, _, level = lightmap_level(job, sphere)
    expected = power / mesh_area * rho / (1 - rho) / math.pi
    print(f"{kind}: level / exact {level / expected:.4f}")
    assert level == pytest.approx(expected, rel=0.01), level / expected - 1
    assert not [w for w in job.report.warnings if "Tint" in w or "cannot follow" in w]
    assert ("base colours by Cycles" in job.report.stage_seconds) == (kind == "cycles")


def test_a_room_with_a_procedural_wall_colour_matches_cycles():
    """The closed room with its walls coloured by a Checker texture (0.85 / 0.15 on
    Object coordinates, scale 2: big squares), the light a point light under the
    ceiling, baked at the defaults against Cycles' 12-bounce INDIRECT bake of the same
    layout (the floor under the block left out: never seen, README invalid texels).
    Energy within 3 % and per-texel RMSE below 20 % (measured 1.002 and 11.8 %, nearly
    all Cycles' 256-sample noise). Tried by hand with the walls bouncing a uniform 0.5
    (the socket's own colour here; also what each triangle's mean colour gives, the
    walls being one quad each): 0.930 and 16.9 %, the checker square under the light
    decides the first bounce. So the tracer samples the baked colour per hit."""
    from support.bake_helpers import closed_room, configure, make_light, room_agreement
    from support.daylight import unwrap_then_cycles
    objects = closed_room()
    tree = objects[0].material_slots[0].material.node_tree
    bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    coords = tree.nodes.new("ShaderNodeTexCoord")
    checker = _node(tree, "ShaderNodeTexChecker", [("Vector", coords.outputs["Object"]),
                                                    ("Color1", (0.85, 0.85, 0.85, 1.0)),
                                                    ("Color2", (0.15, 0.15, 0.15, 1.0)),
                                                    ("Scale", 2.0)])
    tree.links.new(checker.outputs["Color"], bsdf.inputs["Base Color"])
    make_light("POINT", location=(-0.3, -0.2, 1.6), power=200.0)
    ref, covered = unwrap_then_cycles(objects, 64, 256)
    configure(photons=400_000, keep_debug_maps=True, seed=3)
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    ratio, rel_rmse, compared = room_agreement(objects[0], ref, covered)
    report = bpy.context.scene.get("photon_gather_last_bake", "")
    print(f"procedural walls: energy ratio {ratio:.4f}, per-texel relative RMSE {rel_rmse:.3f}")
    assert compared > 1000
    assert ratio == pytest.approx(1.0, abs=0.03)
    assert rel_rmse < 0.20, rel_rmse
    assert "cannot follow" not in str(report)


def _mixed_material(name, kind):
    """A Mix or Add Shader surface of Diffuse BSDFs (so Cycles' colour pass is their
    colours' mix, with no dielectric layer): 'mix', factor from attribute B's Fac,
    colour attribute A against a constant; 'add', two halves of A and a constant
    added; 'emission', a Mix with an Emission shader (black) at 0.4; 'cycles', a Mix
    whose factor is a Noise texture, a Checker against a constant (Cycles evaluates
    it)."""
    mat, out_node = shader_material(name, "ShaderNodeMixShader" if kind != "add"
                                    else "ShaderNodeAddShader")
    tree = mat.node_tree
    a = _node(tree, "ShaderNodeBsdfDiffuse", [("Color", _attr(tree, "A"))])
    b = _node(tree, "ShaderNodeBsdfDiffuse", [("Color", (0.2, 0.7, 0.1, 1.0))])
    shaders = [s for s in out_node.inputs if s.type == "SHADER"]
    if kind == "add":
        a.inputs["Color"].default_value = (0.5, 0.5, 0.5, 1.0)
        half = _node(tree, "ShaderNodeMix", [("Factor_Float", 0.5), ("A_Color", _attr(tree, "A")),
                                             ("B_Color", (0.0, 0.0, 0.0, 1.0))],
                     data_type="RGBA").outputs[2]
        tree.links.new(half, a.inputs["Color"])
        b.inputs["Color"].default_value = (0.1, 0.3, 0.2, 1.0)
    elif kind == "emission":
        out_node.inputs["Fac"].default_value = 0.4
        b = tree.nodes.new("ShaderNodeEmission")
    elif kind == "cycles":
        noise = tree.nodes.new("ShaderNodeTexNoise")
        tree.links.new(noise.outputs["Fac"], out_node.inputs["Fac"])
        coords = tree.nodes.new("ShaderNodeTexCoord")
        checker = _node(tree, "ShaderNodeTexChecker", [("Vector", coords.outputs["UV"]),
                                                        ("Scale", 6.0)])
        tree.links.new(checker.outputs["Color"], a.inputs["Color"])
    else:
        tree.links.new(_attr(tree, "B", "Fac", "ShaderNodeAttribute"), out_node.inputs["Fac"])
    tree.links.new(a.outputs[0], shaders[0])
    tree.links.new(b.outputs[0], shaders[1])
    return mat


@pytest.mark.parametrize("kind", ["mix", "add", "emission", "cycles"])
def test_a_mix_shader_bounces_and_shows_the_mix_of_its_colours(kind):
    """Per triangle against Cycles' colour bake of the same layout (Cycles sums the
    diffuse closures' colours by their weights). Tolerance: face-constant colours 1e-3;
    'cycles' 0.03, as the Cycles-evaluated procedural case. Then the lightmap node: its
    multiply is fed by our Mix nodes, which give the same colour (compiled by the graph
    validated above), and removing the lightmap leaves the material as it was."""
    from photon_gather.operators import albedo_nodes, material as material_mod

    rng = np.random.default_rng(RNG_SEED)
    ob = _grid("Mixed", 0, 1, rng)
    ob.data.uv_layers.active = ob.data.uv_layers["TexUV"]
    mat = _mixed_material("Mixed", kind)
    ob.data.materials.append(mat)
    snapshot = material_mod.snapshot_material(mat)
    job, record, ours = _read(ob)
    assert not [w for w in job.warnings if "Mixed" in w], list(job.warnings)
    margin, tol = (0.0, 0.03) if kind == "cycles" else (1.5, EXACT)
    ref = _cycles_means(ob, record, margin)
    error = np.abs(ours - np.clip(ref, 0.0, 1.0)).max()
    print(f"{kind}: max |ours - Cycles| {error:.5f}")
    assert np.ptp(ref) > 0.1
    assert error < tol, error
    # The lightmap node shows the same colour.
    material_mod.ensure_lightmap_nodes(mat, "LM", [bpy.data.images.new("LM", 8, 8)])
    mul = next(n for n in mat.node_tree.nodes if n.name.endswith("Multiply"))
    shown = albedo_nodes.compile_socket(mul.inputs[1], lambda image: None) \
        if kind != "cycles" else None
    if shown is not None:
        from photon_gather.engine import albedo_graph
        attrs = {k: v for k, v in record.attributes.items()}
        again = albedo_graph.triangle_albedo(shown, len(record.triangles), attrs, {})
        np.testing.assert_allclose(np.clip(again, 0, 1), ours, atol=1e-9)
    else:
        assert mul.inputs[1].is_linked and mul.inputs[1].links[0].from_node.name.startswith(
            "Photon Gather Colour")
    assert material_mod.remove_lightmap_nodes(mat)
    assert material_mod.snapshot_material(mat) == snapshot


def test_an_image_placed_by_a_mapping_node_is_sampled_where_cycles_shows_it():
    """An image texture on the base colour through a Mapping node (scale 2, so it
    repeats twice on the object's UVs): the tracer cannot sample it through a UV layer,
    Cycles evaluates it. Per triangle against Cycles' colour bake, 0.03 (as the
    procedural case; the gradient varies inside each triangle; measured 0.012). Sampled
    through the UV layer instead (the old path, which ignored the Mapping) the worst
    triangle is off by 0.32 (tried by hand)."""
    rng = np.random.default_rng(RNG_SEED)
    ob = _grid("Mapped", 0, 1, rng)
    ob.data.uv_layers.active = ob.data.uv_layers["TexUV"]
    image = _gradient_image()

    def build(tree):
        coords = tree.nodes.new("ShaderNodeTexCoord")
        mapping = _node(tree, "ShaderNodeMapping", [("Vector", coords.outputs["UV"])])
        mapping.inputs["Scale"].default_value = (2.0, 2.0, 1.0)
        return _node(tree, "ShaderNodeTexImage", [("Vector", mapping.outputs[0])],
                     image=image).outputs["Color"]

    ob.data.materials.append(_material("Mapped", build))
    job, record, ours = _read(ob)
    assert not [w for w in job.warnings if "Mapped" in w], list(job.warnings)
    ref = _cycles_means(ob, record, 0.0)
    error = np.abs(ours - np.clip(ref, 0.0, 1.0)).max()
    print(f"mapped image: max |ours - Cycles| {error:.4f}")
    assert np.ptp(ref) > 0.3
    assert error < 0.03, error


# ------------------------------------------------------------------ Light Path nodes

def _light_path_emitter(fac_source):
    """A material: Mix Shader of a black Emission (factor 0) and a white Emission of
    strength 1 (factor 1), the factor from ``fac_source(tree)`` (an output socket)."""
    mat, _ = shader_material("LP", "ShaderNodeMixShader")
    tree = mat.node_tree
    mix = next(n for n in tree.nodes if n.type == "MIX_SHADER")
    dark = tree.nodes.new("ShaderNodeEmission")
    dark.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    lit = tree.nodes.new("ShaderNodeEmission")
    tree.links.new(dark.outputs[0], mix.inputs[1])
    tree.links.new(lit.outputs[0], mix.inputs[2])
    tree.links.new(fac_source(tree), mix.inputs[0])
    return mat


def test_the_surface_light_path_constants_are_cycles():
    """SURFACE_LIGHT_PATH against Cycles: a floor's DIRECT bake under an emitter that is
    white where a Light Path output equals the constant (Math Compare, epsilon 0.5) and
    black elsewhere. Unambiguous outputs: 1 at the constant, 0 one unit off (the Is ...
    outputs: at 1 - c). Where Cycles mixes its light sampling's value (0) with its bounce
    rays' (1), the two levels add up to 1 and the constant (the bounce ray's) has the
    larger share (measured 0.58)."""
    from photon_gather.operators.albedo_nodes import SURFACE_LIGHT_PATH

    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.5)
    floor = scenes._object_from_bmesh("Floor", bm, scenes.make_material("F", 0.5))
    scenes.uv_unwrap_simple([floor], "UV", 8)
    bpy.context.scene.world = None
    state = {}

    def fac(tree):
        state["lp"] = tree.nodes.new("ShaderNodeLightPath")
        state["cmp"] = cmp = tree.nodes.new("ShaderNodeMath")
        cmp.operation = "COMPARE"
        cmp.inputs[2].default_value = 0.5
        state["tree"] = tree
        return cmp.outputs[0]

    mat = _light_path_emitter(fac)
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=5.0)
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    bmesh.ops.translate(bm, vec=(0, 0, 0.5), verts=bm.verts)
    scenes._object_from_bmesh("Glow", bm, mat)
    from devkit.cycles_bake import cycles_bake

    def level(output, value):
        state["tree"].links.new(state["lp"].outputs[output], state["cmp"].inputs[0])
        state["cmp"].inputs[1].default_value = value
        ref, covered = cycles_bake([floor], "UV", 8, 8, samples=16, pass_filter=("DIRECT",),
                                   diffuse_bounces=0, max_bounces=1)
        return float(ref[covered][:, 0].mean())

    full = level("Is Camera Ray", 0.0)
    assert full > 0.5
    mixed = ("Is Diffuse Ray", "Is Reflection Ray", "Diffuse Depth")
    for output, c in SURFACE_LIGHT_PATH.items():
        at = level(output, c) / full
        if output.startswith("Is "):
            off = level(output, 1.0 - c) / full
        else:  # a depth: one more (unambiguous) or the light sampling's 0 (mixed)
            off = level(output, c - 1.0 if output in mixed else c + 1.0) / full
        if output in mixed:
            assert at + off == pytest.approx(1.0, abs=0.03), output
            assert at > 0.5, (output, at)
        else:
            assert at == pytest.approx(1.0, abs=0.02), output
            assert off == pytest.approx(0.0, abs=1e-6), output


def test_a_light_plane_hidden_from_the_camera_lights_as_a_plain_emitter():
    """The archviz light plane: Mix Shader by Is Camera Ray of an Emission (the light)
    and a Transparent BSDF (what the camera sees). The Transparent mix is a cut-out whose
    opacity is the factor; it used to read the socket's 0.5 or Cycles' EMIT bake, which
    reads Is Camera Ray 1 (fully transparent: the room measured 1.068 of Cycles where
    the plain emitter bakes 0.981). The graph now reads Light Path outputs as the
    constants Cycles gives a diffuse ray (Is Camera Ray 0): the plane is the opaque
    emitter, and the bake is the plain emitter's to the bit."""
    from support.bake_helpers import closed_room, configure, lightmap_and_maps

    def scene(hidden):
        scenes.reset()
        objects = closed_room()
        mat, em = shader_material("Light", "ShaderNodeEmission")
        em.inputs["Strength"].default_value = 10.0
        if hidden:
            tree = mat.node_tree
            out = next(n for n in tree.nodes if n.type == "OUTPUT_MATERIAL")
            mix = tree.nodes.new("ShaderNodeMixShader")
            tr = tree.nodes.new("ShaderNodeBsdfTransparent")
            lp = tree.nodes.new("ShaderNodeLightPath")
            tree.links.new(lp.outputs["Is Camera Ray"], mix.inputs[0])
            tree.links.new(em.outputs[0], mix.inputs[1])
            tree.links.new(tr.outputs[0], mix.inputs[2])
            tree.links.new(mix.outputs[0], out.inputs["Surface"])
        bm = bmesh.new()
        bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.3)
        bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
        bmesh.ops.translate(bm, vec=(-0.3, -0.2, 1.7), verts=bm.verts)
        scenes._object_from_bmesh("Glow", bm, mat)
        info = shaders.analyse_material(mat, set())
        configure(resolution=32, photons=100_000, keep_debug_maps=True, seed=2)
        select_only(objects)
        job = run_job(objects=objects)
        return info, lightmap_and_maps(objects[0])[0], job

    info, hidden, job = scene(True)
    assert info.opacity == 1.0 and info.emission == (10.0, 10.0, 10.0)
    assert not [w for w in job.report.warnings if "Material" in w], job.report.warnings
    _, plain, _ = scene(False)
    np.testing.assert_array_equal(hidden, plain)


def test_cycles_evaluations_read_light_path_as_a_diffuse_ray():
    """What no graph follows goes to Cycles' EMIT bake, which reads a Light Path node as
    a camera ray. While the bake evaluates, every Light Path output of the materials reads
    SURFACE_LIGHT_PATH (albedo_nodes.LightPathConstants): an emission of Noise x 4 x
    (1 - Is Camera Ray) is the emission of Noise x 4 (Cycles evaluates both, the same
    cells: equal to 1e-6), where it used to read 0. The material's nodes are as before
    afterwards."""
    from support.bake_helpers import closed_room, configure, lightmap_and_maps

    def emitter(with_light_path):
        scenes.reset()
        objects = closed_room()
        mat, em = shader_material("Light", "ShaderNodeEmission")
        tree = mat.node_tree
        noise = tree.nodes.new("ShaderNodeTexNoise")
        times = tree.nodes.new("ShaderNodeMath")
        times.operation = "MULTIPLY"
        times.inputs[1].default_value = 4.0
        tree.links.new(noise.outputs["Fac"], times.inputs[0])
        strength = times.outputs[0]
        if with_light_path:
            lp = tree.nodes.new("ShaderNodeLightPath")
            inv = tree.nodes.new("ShaderNodeMath")
            inv.operation = "SUBTRACT"
            inv.inputs[0].default_value = 1.0
            tree.links.new(lp.outputs["Is Camera Ray"], inv.inputs[1])
            both = tree.nodes.new("ShaderNodeMath")
            both.operation = "MULTIPLY"
            tree.links.new(strength, both.inputs[0])
            tree.links.new(inv.outputs[0], both.inputs[1])
            strength = both.outputs[0]
        tree.links.new(strength, em.inputs["Strength"])
        bm = bmesh.new()
        bmesh.ops.create_grid(bm, x_segments=4, y_segments=4, size=0.3)
        bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
        bmesh.ops.translate(bm, vec=(-0.3, -0.2, 1.7), verts=bm.verts)
        glow = scenes._object_from_bmesh("Glow", bm, mat)
        configure(resolution=32, photons=50_000, seed=2, keep_debug_maps=True)
        select_only(objects)
        links = sorted((l.from_node.name, l.to_node.name) for l in tree.links)
        nodes = sorted(n.name for n in tree.nodes)
        run_job(objects=objects)
        assert sorted((l.from_node.name, l.to_node.name) for l in tree.links) == links
        assert sorted(n.name for n in tree.nodes) == nodes
        return lightmap_and_maps(objects[0])[0]

    lit, plain = emitter(True), emitter(False)
    print(f"the room's mean with the Light Path factor {lit.mean():.5f}, without "
          f"{plain.mean():.5f}")
    assert plain.mean() > 0
    np.testing.assert_allclose(lit, plain, rtol=1e-6, atol=1e-9)


def test_a_udim_image_is_read_on_every_tile_as_cycles_shows_it(tmp_path):
    """A UDIM image (two tiles, 1001 a gradient, 1002 flat green) on the base colour,
    the grid's texture UVs spread over both tiles (u in [0, 2]). Only the first tile's
    pixels reach Python, so the tracer used to sample tile 1001 everywhere (wrapped):
    the right half's triangles read the gradient instead of green. UDIM images now go to
    Cycles' evaluation (albedo_bake). Per triangle against Cycles' colour bake within
    0.03 (as the mapped image; the gradient varies inside each triangle): measured
    0.017, the old path 0.90."""
    rng = np.random.default_rng(RNG_SEED)
    ob = _grid("Tiled", 0, 1, rng)
    tex = ob.data.uv_layers["TexUV"]
    for loop in tex.data:
        loop.uv = (loop.uv[0] * 2.0, loop.uv[1])
    tex.active_render = True  # what an Image Texture without a Vector input reads
    gradient = _gradient_image()
    green = bpy.data.images.new("Green", 32, 32, float_buffer=True)
    green.pixels.foreach_set(np.tile([0.1, 0.7, 0.2, 1.0], 32 * 32).astype(np.float32))
    for number, image in ((1001, gradient), (1002, green)):
        image.filepath_raw = str(tmp_path / f"tex.{number}.exr")
        image.file_format = "OPEN_EXR"
        image.save()
    udim = bpy.data.images.load(str(tmp_path / "tex.1001.exr"))
    udim.source = "TILED"
    assert [t.number for t in udim.tiles] == [1001, 1002]

    def build(tree):
        return _node(tree, "ShaderNodeTexImage", image=udim).outputs["Color"]

    ob.data.materials.append(_material("Tiled", build))
    job, record, ours = _read(ob)
    ref = _cycles_means(ob, record, 0.0)
    error = np.abs(ours - np.clip(ref, 0.0, 1.0)).max()
    print(f"UDIM image: max |ours - Cycles| {error:.4f}")
    right = np.abs(ref - np.array([0.1, 0.7, 0.2])).max(axis=1) < 0.02  # the green tile's
    assert right.sum() >= 8 and (~right).sum() >= 8
    assert error < 0.03, error


@pytest.mark.parametrize("extension", ["CLIP", "EXTEND", "MIRROR"])
def test_an_image_clipped_extended_or_mirrored_is_what_cycles_shows(extension):
    """An image texture whose Extension is not Repeat (a decal's Clip: black outside the
    image; Extend: its edge texels; Mirror), on texture UVs spanning [-0.5, 1.5]: the
    tracer samples an image repeated, so such a node is followed by the colour graph,
    whose image leaf samples with the node's Extension (albedo_graph). Per triangle
    against Cycles' colour bake within 0.03 (as the mapped image): measured 0.026 /
    0.002 / 0.003; the repeated sampling of the old path (this test on it): 1.00 / 0.89
    / 0.77."""
    rng = np.random.default_rng(RNG_SEED)
    ob = _grid("Decal", 0, 1, rng)
    tex = ob.data.uv_layers["TexUV"]
    for loop in tex.data:
        loop.uv = (loop.uv[0] * 2.0 - 0.5, loop.uv[1] * 2.0 - 0.5)
    tex.active_render = True
    image = _gradient_image()

    def build(tree):
        node = _node(tree, "ShaderNodeTexImage", image=image)
        node.extension = extension
        return node.outputs["Color"]

    ob.data.materials.append(_material("Decal", build))
    job, record, ours = _read(ob)
    ref = _cycles_means(ob, record, 0.0)
    error = np.abs(ours - np.clip(ref, 0.0, 1.0)).max()
    print(f"{extension} image: max |ours - Cycles| {error:.4f}")
    assert error < 0.03, error


@pytest.mark.parametrize("space,is_float", [("sRGB", False), ("Linear Rec.709", False),
                                           ("Non-Color", False), ("ACEScg", False),
                                           ("Display P3", False), ("Linear Rec.2020", True),
                                           ("sRGB", True)])
def test_an_image_in_any_colour_space_bounces_the_colour_cycles_shows(space, is_float):
    """A base colour image (the gradient, 32 px) in each colour space, byte or float,
    per triangle against Cycles' colour bake. Byte pixels in sRGB are decoded here and
    the linear ones read as they are; a byte image in another space (ACEScg, Display P3,
    ...) used to be read raw, 0.25 and 0.34 off (this test on the old code), and now
    goes to Cycles' evaluation, which converts it (shaders.cycles_reads_better). Bound
    0.05: measured 0.020-0.041, the tracer's nearest texel of the gradient against
    Cycles' linear interpolation."""
    rng = np.random.default_rng(RNG_SEED)
    ob = _grid("CS", 0, 1, rng)
    ob.data.uv_layers["TexUV"].active_render = True
    image = bpy.data.images.new("CS", 32, 32, float_buffer=is_float)
    u, v = np.meshgrid((np.arange(32) + 0.5) / 32, (np.arange(32) + 0.5) / 32)
    rgba = np.stack([0.1 + 0.8 * u, 0.2 + 0.6 * v, 0.9 - 0.7 * u * v, np.ones_like(u)], -1)
    image.colorspace_settings.name = space  # first: a change regenerates the pixels
    image.pixels.foreach_set(rgba.astype(np.float32).ravel())
    image.pack()

    def build(tree):
        return _node(tree, "ShaderNodeTexImage", image=image).outputs["Color"]

    ob.data.materials.append(_material("CS", build))
    job, record, ours = _read(ob)
    info = job.engine.scene.materials[int(record.material[0])]
    if info.texture is not None:  # sampled at each hit: its mean over each triangle
        ours = bake_run.triangle_texture_means(
            info.texture, record.uv_layers["TexUV"][record.loops]) * np.array(info.albedo)
    ref = _cycles_means(ob, record, 0.0)
    error = np.abs(ours - np.clip(ref, 0.0, 1.0)).max()
    print(f"{space} ({'float' if is_float else 'byte'}): max |ours - Cycles| {error:.4f}, "
          f"{'read here' if info.texture is not None else 'evaluated by Cycles'}")
    assert (info.texture is None) == (space in ("ACEScg", "Display P3"))
    assert error < 0.05, error
