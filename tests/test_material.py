"""Material wiring (operators/material.py) through the bpy module: the node chain the bake
adds, its idempotence, the per-object image switch, and exact removal (a full snapshot
of the tree before ensure equals the one after remove).

Socket defaults are float32: a colour set from Python doubles (0.2) reads back as the
nearest float32, so those comparisons use rel=1e-7 (float32 rounding is at most 6e-8
relative); copies between sockets and the structure checks are exact."""
import bpy
import pytest

from photon_gather.operators import material as pgm


@pytest.fixture(autouse=True)
def empty_file():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _image(name):
    return bpy.data.images.new(name, 4, 4, alpha=True, float_buffer=True)


def _object(name, mat):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [], [(0, 1, 2, 3)])
    mesh.materials.append(mat)
    ob = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def _new_material(name):
    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):   # 5.0 always uses nodes (and deprecates the flag)
        mat.use_nodes = True
    return mat


def _principled(name="Mat", colour=(0.2, 0.4, 0.6, 1.0)):
    mat = _new_material(name)
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = colour
    return mat


def _diffuse_with_texture():
    mat = _new_material("Tex")
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.remove(nodes["Principled BSDF"])
    diffuse = nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.location = (-300, 40)
    tex = nodes.new("ShaderNodeTexImage")
    tex.image = _image("albedo")
    tex.location = (-700, 0)
    links.new(tex.outputs["Color"], diffuse.inputs["Color"])
    links.new(diffuse.outputs["BSDF"], nodes["Material Output"].inputs["Surface"])
    return mat


def _unlinked_surface():
    mat = _principled("Unlinked")
    tree = mat.node_tree
    tree.links.remove(tree.nodes["Material Output"].inputs["Surface"].links[0])
    mat.diffuse_color = (0.1, 0.5, 0.9, 1.0)
    return mat


def _no_output():
    mat = _principled("NoOutput")
    mat.node_tree.nodes.remove(mat.node_tree.nodes["Material Output"])
    return mat


def _mix_with_reroute():
    mat = _principled("Mixed")
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    out = nodes["Material Output"]
    mix = nodes.new("ShaderNodeMixShader")
    mix.inputs["Fac"].default_value = 0.3
    links.new(nodes["Principled BSDF"].outputs["BSDF"], mix.inputs[1])
    reroute = nodes.new("NodeReroute")
    links.new(mix.outputs["Shader"], reroute.inputs[0])
    links.new(reroute.outputs[0], out.inputs["Surface"])
    nodes.active = mix
    return mat


def _name_clash():
    # The user already has a frame called like ours.
    mat = _principled("Clash")
    frame = mat.node_tree.nodes.new("NodeFrame")
    frame.name = "Photon Gather"
    frame.label = "mine"
    return mat


MATERIALS = [_principled, _diffuse_with_texture, _unlinked_surface, _no_output,
             _mix_with_reroute, _name_clash]


def _ours(mat):
    return [n for n in mat.node_tree.nodes if n.get("photon_gather")]


def _output(mat):
    return next(n for n in mat.node_tree.nodes
                if n.bl_idname == "ShaderNodeOutputMaterial" and n.is_active_output)


def _source(socket):
    assert socket.is_linked, f"{socket.node.name}.{socket.identifier} is not linked"
    return socket.links[0].from_node


def test_single_image_chain():
    mat = _principled()
    principled = mat.node_tree.nodes["Principled BSDF"]
    image = _image("LM")
    pgm.ensure_lightmap_nodes(mat, "PhotonLightmap", [image])

    frame = mat.node_tree.nodes[pgm.FRAME_NAME]
    assert frame.bl_idname == "NodeFrame" and frame.label == pgm.FRAME_NAME
    assert all(n.parent == frame for n in _ours(mat) if n != frame)

    add = _source(_output(mat).inputs["Surface"])
    assert add.bl_idname == "ShaderNodeAddShader"
    assert _source(add.inputs[0]) == principled
    emission = _source(add.inputs[1])
    assert emission.bl_idname == "ShaderNodeEmission"
    assert emission.inputs["Strength"].default_value == 1.0
    mul = _source(emission.inputs["Color"])
    assert tuple(mul.inputs[1].default_value) == pytest.approx((0.2, 0.4, 0.6), rel=1e-7)
    tex = _source(mul.inputs[0])
    assert tex.bl_idname == "ShaderNodeTexImage" and tex.image == image
    assert tex.interpolation == "Linear" and tex.extension == "EXTEND"
    uv = _source(tex.inputs["Vector"])
    assert uv.bl_idname == "ShaderNodeUVMap" and uv.uv_map == "PhotonLightmap"
    # One image: no switch.
    assert not [n for n in _ours(mat) if n.bl_idname == "ShaderNodeAttribute"]


def test_linked_base_colour_is_linked_too():
    mat = _diffuse_with_texture()
    albedo = mat.node_tree.nodes["Image Texture"]
    pgm.ensure_lightmap_nodes(mat, "UVMap", [_image("LM")])
    mul = mat.node_tree.nodes[pgm.FRAME_NAME + " Multiply"]
    assert mul.inputs[1].links[0].from_socket == albedo.outputs["Color"]


def test_fallback_base_colour_is_the_viewport_colour():
    mat = _unlinked_surface()
    pgm.ensure_lightmap_nodes(mat, "UVMap", [_image("LM")])
    add = _source(_output(mat).inputs["Surface"])
    assert not add.inputs[0].is_linked   # nothing was rendered before: emission alone
    mul = mat.node_tree.nodes[pgm.FRAME_NAME + " Multiply"]
    assert tuple(mul.inputs[1].default_value) == pytest.approx((0.1, 0.5, 0.9), rel=1e-7)


def test_missing_output_gets_one():
    mat = _no_output()
    pgm.ensure_lightmap_nodes(mat, "UVMap", [_image("LM")])
    outputs = [n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial"]
    assert len(outputs) == 1 and outputs[0].get("photon_gather")
    assert _source(outputs[0].inputs["Surface"]).bl_idname == "ShaderNodeAddShader"


def test_original_surface_shader_looks_behind_the_add_shader():
    mat = _principled()
    principled = mat.node_tree.nodes["Principled BSDF"]
    assert pgm.original_surface_shader(mat) == principled
    pgm.ensure_lightmap_nodes(mat, "UVMap", [_image("LM")])
    assert pgm.original_surface_shader(mat) == principled


@pytest.mark.parametrize("make", [_principled, _name_clash], ids=lambda f: f.__name__)
def test_second_bake_reuses_the_nodes(make):
    mat = make()
    first, second = _image("A"), _image("B")
    pgm.ensure_lightmap_nodes(mat, "PhotonLightmap", [first])
    nodes, links = len(mat.node_tree.nodes), len(mat.node_tree.links)
    names = sorted(n.name for n in mat.node_tree.nodes)
    for image in (first, second, second):
        pgm.ensure_lightmap_nodes(mat, "PhotonLightmap", [image])
        assert len(mat.node_tree.nodes) == nodes and len(mat.node_tree.links) == links
        assert sorted(n.name for n in mat.node_tree.nodes) == names
    tex = [n for n in _ours(mat) if n.bl_idname == "ShaderNodeTexImage"]
    assert len(tex) == 1 and tex[0].image == second
    # The base colour follows edits made between bakes.
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (1, 0, 0, 1)
    pgm.ensure_lightmap_nodes(mat, "Other", [second])
    assert len(mat.node_tree.nodes) == nodes
    mul = mat.node_tree.nodes[pgm.FRAME_NAME + " Multiply"]
    assert tuple(mul.inputs[1].default_value) == (1.0, 0.0, 0.0)
    if make is _name_clash:   # the user's frame is left alone, ours is found by its mark
        user = mat.node_tree.nodes["Photon Gather"]
        assert user.label == "mine" and user.get("photon_gather") is None
    assert mat.node_tree.nodes[pgm.FRAME_NAME + " UV Map"].uv_map == "Other"


@pytest.mark.parametrize("make", MATERIALS, ids=lambda f: f.__name__)
def test_remove_restores_the_exact_tree(make):
    mat = make()
    before = pgm.snapshot_material(mat)
    pgm.ensure_lightmap_nodes(mat, "PhotonLightmap", [_image("LM")])
    assert pgm.snapshot_material(mat) != before   # the snapshot sees the change
    pgm.ensure_lightmap_nodes(mat, "PhotonLightmap", [_image("LM2"), _image("LM3")])
    assert pgm.remove_lightmap_nodes(mat) is True
    assert pgm.snapshot_material(mat) == before
    assert pgm.remove_lightmap_nodes(mat) is False   # nothing left to remove
    assert pgm.snapshot_material(mat) == before


def test_snapshot_sees_small_edits():
    # Guards the test above against a snapshot too coarse to notice anything.
    mat = _diffuse_with_texture()
    before = pgm.snapshot_material(mat)
    mat.node_tree.nodes["Diffuse BSDF"].inputs["Roughness"].default_value = 0.25
    assert pgm.snapshot_material(mat) != before
    before = pgm.snapshot_material(mat)
    mat.node_tree.nodes["Image Texture"].interpolation = "Closest"
    assert pgm.snapshot_material(mat) != before
    before = pgm.snapshot_material(mat)
    mat.node_tree.nodes["Diffuse BSDF"].location.x += 1.0
    assert pgm.snapshot_material(mat) != before
    before = pgm.snapshot_material(mat)
    mat.node_tree.links.remove(mat.node_tree.nodes["Diffuse BSDF"].inputs["Color"].links[0])
    assert pgm.snapshot_material(mat) != before


def _selected_image(mat, index):
    """Evaluate the switch independently of the module: follow the Multiply's colour input
    back through Mix (RGBA MIX) and Math COMPARE nodes for an object whose index property
    is ``index``, and return the image that reaches the multiply."""
    def value(socket):
        node = _source(socket)
        if node.bl_idname == "ShaderNodeAttribute":
            assert node.attribute_type == "OBJECT"
            assert node.attribute_name == "photon_gather_lightmap_index"
            return float(index)
        if node.bl_idname == "ShaderNodeMath":
            assert node.operation == "COMPARE"
            a = value(node.inputs[0]) if node.inputs[0].is_linked else node.inputs[0].default_value
            b = value(node.inputs[1]) if node.inputs[1].is_linked else node.inputs[1].default_value
            return 1.0 if abs(a - b) <= node.inputs[2].default_value else 0.0
        raise AssertionError(node.bl_idname)

    def colour(socket):
        node = _source(socket)
        if node.bl_idname == "ShaderNodeTexImage":
            return node.image
        assert node.bl_idname == "ShaderNodeMix" and node.data_type == "RGBA"
        assert node.blend_type == "MIX"
        inputs = {s.identifier: s for s in node.inputs}
        factor = value(inputs["Factor_Float"])
        assert factor in (0.0, 1.0)
        return colour(inputs["B_Color" if factor == 1.0 else "A_Color"])

    mul = mat.node_tree.nodes[pgm.FRAME_NAME + " Multiply"]
    return colour(mul.inputs[0])


def test_shared_material_with_two_images_switches_per_object():
    mat = _principled()
    a, b = _object("A", mat), _object("B", mat)
    images = [_image("LM_A"), _image("LM_B"), _image("LM_C")]
    pgm.ensure_lightmap_nodes(mat, "PhotonLightmap", images[:2])
    pgm.set_object_lightmap_index(a, 0)
    pgm.set_object_lightmap_index(b, 1)
    assert a["photon_gather_lightmap_index"] == 0 and b["photon_gather_lightmap_index"] == 1
    assert isinstance(b["photon_gather_lightmap_index"], int)
    assert _selected_image(mat, a["photon_gather_lightmap_index"]) == images[0]
    assert _selected_image(mat, b["photon_gather_lightmap_index"]) == images[1]
    assert len([n for n in _ours(mat) if n.bl_idname == "ShaderNodeAttribute"]) == 1

    count = len(mat.node_tree.nodes)
    pgm.ensure_lightmap_nodes(mat, "PhotonLightmap", images[1:])   # re-bake, new images
    assert len(mat.node_tree.nodes) == count
    assert _selected_image(mat, 0) == images[1] and _selected_image(mat, 1) == images[2]

    pgm.ensure_lightmap_nodes(mat, "PhotonLightmap", images)        # a third object's atlas
    assert [_selected_image(mat, k) for k in range(3)] == images


def test_clear_object():
    mat = _principled()
    other = _diffuse_with_texture()
    ob = _object("A", mat)
    ob.data.materials.append(other)
    before = (pgm.snapshot_material(mat), pgm.snapshot_material(other))
    pgm.ensure_lightmap_nodes(mat, "PhotonLightmap", [_image("LM")])
    pgm.ensure_lightmap_nodes(other, "PhotonLightmap", [_image("LM")])
    pgm.set_object_lightmap_index(ob, 0)
    pgm.clear_object(ob)
    assert "photon_gather_lightmap_index" not in ob.keys()
    assert (pgm.snapshot_material(mat), pgm.snapshot_material(other)) == before
    pgm.clear_object(ob)   # clearing twice is harmless
    assert (pgm.snapshot_material(mat), pgm.snapshot_material(other)) == before


def test_restore_material_rolls_back_a_first_and_a_second_bake():
    mat = _principled()
    untouched = pgm.snapshot_material(mat)
    pgm.ensure_lightmap_nodes(mat, "PhotonLightmap", [_image("LM")])
    pgm.restore_material(mat, untouched)
    assert pgm.snapshot_material(mat) == untouched

    first = _image("first")
    pgm.ensure_lightmap_nodes(mat, "PhotonLightmap", [first])
    baked = pgm.snapshot_material(mat)
    pgm.ensure_lightmap_nodes(mat, "Other", [_image("x"), _image("y")])   # failed re-bake
    pgm.restore_material(mat, baked)
    assert pgm.snapshot_material(mat) == baked
    pgm.remove_lightmap_nodes(mat)
    assert pgm.snapshot_material(mat) == untouched


def test_cycles_shows_each_objects_image(tmp_path):
    """What the symbolic walk above cannot show: that Cycles' Attribute node (type
    'OBJECT') really reads the object's custom property. Two emission-only planes share
    one material with two constant lightmaps; an orthographic render must show each
    plane's own value times the base colour (the viewport colour here, as the Surface
    is unlinked). Tolerance 1e-6: interior pixels see only a constant emission (no
    world, no denoiser), so the film averages equal values; 1e-6 covers float32
    accumulation."""
    import numpy as np

    scene = bpy.context.scene
    mat = _unlinked_surface()
    mat.diffuse_color = (0.5, 1.0, 1.0, 1.0)
    values = (0.25, 0.75)
    for k, x in enumerate((-1.1, 1.1)):
        ob = _object(f"P{k}", mat)
        ob.scale = (2.0, 2.0, 1.0)   # the quad spans [0, 1]^2: now [x-1, x+1] x [-1, 1]
        ob.location = (x - 1.0, -1.0, 0.0)
        ob.data.uv_layers.new(name="PhotonLightmap")
        pgm.set_object_lightmap_index(ob, k)
    lightmaps = []
    for k, v in enumerate(values):
        image = _image(f"LM{k}")
        image.pixels.foreach_set(np.full(4 * 4 * 4, v, np.float32))
        lightmaps.append(image)
    pgm.ensure_lightmap_nodes(mat, "PhotonLightmap", lightmaps)

    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 5.0
    cam.location = (0.0, 0.0, 5.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 4
    scene.cycles.use_denoising = False
    scene.render.resolution_x, scene.render.resolution_y = 20, 10
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.filepath = str(tmp_path / "render.exr")
    bpy.ops.render.render(write_still=True)

    render = bpy.data.images.load(str(tmp_path / "render.exr"))
    w, h = render.size
    pixels = np.empty(w * h * render.channels, np.float32)
    render.pixels.foreach_get(pixels)
    pixels = pixels.reshape(h, w, render.channels)
    # 0.25 units per pixel; pixel c is centred on x = -2.5 + 0.25 (c + 0.5), so columns
    # 3..7 lie inside the left plane [-2.1, -0.1] and 12..16 inside the right one, both
    # more than the 1.5-pixel filter width from an edge; rows 3..6 likewise.
    for k, cols in enumerate((slice(3, 8), slice(12, 17))):
        patch = pixels[3:7, cols, :3]
        np.testing.assert_allclose(patch[..., 0], values[k] * 0.5, atol=1e-6)
        np.testing.assert_allclose(patch[..., 1:], values[k], atol=1e-6)
