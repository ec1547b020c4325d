"""The correctness reference: Cycles' own DIFFUSE bake of a UV layout, read back as numpy.

``cycles_bake`` bakes a set of mesh objects into one float image through the UV layer the
caller names, with settings that make Cycles an unbiased reference (no clamping, no
denoising, deep bounce limits), and restores everything it touched: the temporary Image
Texture nodes, the image, the materials it had to add, the selection, the render engine,
the Cycles settings and the scene's bake settings.

Like Blender's ``Image.pixels``, row y = 0 of the result is v = 0 (the bottom).
"""
import time

import bpy
import numpy as np

# Deep enough that the truncated bounce series is negligible: the energy left after n
# diffuse bounces is rho^n of the total, 0.8^64 < 1e-6 even for a bright room. Cycles'
# Russian roulette ends most paths long before, so deep limits cost little time.
DEFAULT_MAX_BOUNCES = 64
DEFAULT_DIFFUSE_BOUNCES = 64

_IMAGE_NAME = "CyclesReferenceBake"
_MATERIAL_NAME = "CyclesReferenceDefault"

# Cycles settings the bake changes; each is saved and put back. Names missing in the
# running Blender (e.g. blur_glossy, which was filter_glossy before 4.x) are skipped.
_CYCLES_KEYS = ("device", "samples", "use_denoising", "use_adaptive_sampling",
                "sample_clamp_direct", "sample_clamp_indirect", "max_bounces",
                "diffuse_bounces", "glossy_bounces", "transmission_bounces",
                "transparent_max_bounces", "blur_glossy", "filter_glossy", "seed",
                "use_animated_seed", "time_limit", "light_sampling_threshold",
                "use_sample_subset")
_BAKE_KEYS = ("margin", "use_clear", "target", "use_selected_to_active",
              "use_pass_direct", "use_pass_indirect", "use_pass_color", "view_from")


def _snapshot(struct, keys):
    return {k: getattr(struct, k) for k in keys if hasattr(struct, k)}


def _restore(struct, values):
    for key, value in values.items():
        setattr(struct, key, value)


def cycles_bake(objects, uv_map, width, height, samples=256, pass_filter=("INDIRECT",),
                diffuse_bounces=DEFAULT_DIFFUSE_BOUNCES, seed=0,
                max_bounces=DEFAULT_MAX_BOUNCES):
    """Bake ``objects`` (mesh objects that have the UV layer ``uv_map``) with Cycles'
    DIFFUSE bake into one width x height float image.

    ``pass_filter``: any of 'DIRECT', 'INDIRECT' ('COLOR' is never added, so the result is
    lighting only, E/pi). Returns (rgb, covered): rgb (H, W, 3) float32, covered (H, W)
    bool, the texels Cycles wrote. The image is cleared to alpha 0 and Cycles writes alpha
    1 on every texel it bakes (checked in tests/test_cycles_reference.py), so covered is
    alpha > 0.5. Texels outside every face hold 0.

    Objects without any material get a temporary grey 0.8 Diffuse BSDF material (what
    Cycles renders a material-less object with), removed again afterwards; empty material
    slots are not supported (BakeError-like ValueError).
    """
    objects = list(objects)
    if not objects:
        raise ValueError("cycles_bake: no objects")
    for ob in objects:
        if ob.type != "MESH":
            raise ValueError(f"cycles_bake: '{ob.name}' is not a mesh")
        if uv_map not in ob.data.uv_layers:
            raise ValueError(f"cycles_bake: '{ob.name}' has no UV layer '{uv_map}'")
        if any(slot.material is None for slot in ob.material_slots):
            raise ValueError(f"cycles_bake: '{ob.name}' has an empty material slot")
    filters = set(pass_filter)
    if not filters <= {"DIRECT", "INDIRECT"} or not filters:
        raise ValueError(f"cycles_bake: pass_filter must be DIRECT and/or INDIRECT, got {filters}")
    return _bake(objects, uv_map, width, height, samples, "DIFFUSE", filters,
                 diffuse_bounces, seed, max_bounces)


def cycles_view_bake(objects, uv_map, width, height, samples=1024, seed=0):
    """Cycles' bake of what specular 'VIEW' stores (issue 11), texel by texel: COMBINED
    with {INDIRECT, DIFFUSE, GLOSSY} seen from the active camera (Diffuse Indirect x
    Diffuse Color + Glossy Indirect x Glossy Color), 64 bounces of each kind. Cycles
    bends the view direction where its cosine to the normal is below 0.2: keep cameras
    clear of grazing views. Returns (rgb, covered) as ``cycles_bake``."""
    return _bake(list(objects), uv_map, width, height, samples, "COMBINED",
                 {"INDIRECT", "DIFFUSE", "GLOSSY"}, DEFAULT_DIFFUSE_BOUNCES, seed,
                 DEFAULT_MAX_BOUNCES, view_from="ACTIVE_CAMERA")


def _bake(objects, uv_map, width, height, samples, bake_type, filters, diffuse_bounces,
          seed, max_bounces, view_from=None):
    scene = bpy.context.scene
    view_layer = bpy.context.view_layer
    saved_engine = scene.render.engine
    saved_selected = [ob for ob in view_layer.objects if ob.select_get()]
    saved_active = view_layer.objects.active
    added_materials = []  # (object, material) pairs the bake added
    added_nodes = []  # (node_tree, node, previously active node)
    image = None
    try:
        scene.render.engine = "CYCLES"
        saved_cycles = _snapshot(scene.cycles, _CYCLES_KEYS)
        saved_bake = _snapshot(scene.render.bake, _BAKE_KEYS)
        try:
            _configure_cycles(scene.cycles, samples, max_bounces, diffuse_bounces, seed)
            image = bpy.data.images.new(_IMAGE_NAME, width, height, alpha=True,
                                        float_buffer=True)
            image.generated_color = (0.0, 0.0, 0.0, 0.0)

            for ob in objects:
                if not ob.material_slots:
                    mat = _default_material()
                    ob.data.materials.append(mat)
                    added_materials.append((ob, mat))
            for mat in {slot.material for ob in objects for slot in ob.material_slots}:
                if mat.node_tree is None:
                    mat.use_nodes = True  # Blender < 5.0 only; 5.0 always has nodes
                tree = mat.node_tree
                previous = tree.nodes.active
                node = tree.nodes.new("ShaderNodeTexImage")
                node.image = image
                node.location = (-1200, 600)
                tree.nodes.active = node
                added_nodes.append((tree, node, previous))

            for ob in view_layer.objects:
                ob.select_set(ob in objects)
            view_layer.objects.active = objects[0]
            if view_from is not None:
                scene.render.bake.view_from = view_from
            bpy.ops.object.bake(type=bake_type, pass_filter=filters, use_clear=True,
                                margin=0, uv_layer=uv_map, target="IMAGE_TEXTURES",
                                use_selected_to_active=False)
            pixels = np.empty(width * height * 4, dtype=np.float32)
            image.pixels.foreach_get(pixels)
        finally:
            _restore(scene.cycles, saved_cycles)
            _restore(scene.render.bake, saved_bake)
    finally:
        for tree, node, previous in added_nodes:
            tree.nodes.remove(node)
            tree.nodes.active = previous
        for ob, mat in added_materials:
            ob.data.materials.clear()
            bpy.data.materials.remove(mat)
        if image is not None:
            bpy.data.images.remove(image)
        scene.render.engine = saved_engine
        for ob in view_layer.objects:
            ob.select_set(ob in saved_selected)
        view_layer.objects.active = saved_active
    pixels = pixels.reshape(height, width, 4)
    return pixels[:, :, :3].copy(), pixels[:, :, 3] > 0.5


def cycles_bake_timed(*args, **kwargs):
    """``cycles_bake`` that also returns the wall-clock seconds: (rgb, covered, seconds)."""
    start = time.perf_counter()
    rgb, covered = cycles_bake(*args, **kwargs)
    return rgb, covered, time.perf_counter() - start


def _configure_cycles(cycles, samples, max_bounces, diffuse_bounces, seed):
    cycles.device = "CPU"
    cycles.samples = int(samples)
    cycles.use_denoising = False
    cycles.use_adaptive_sampling = False  # a fixed sample count: a known noise level
    cycles.sample_clamp_direct = 0.0  # 0 = no clamping: clamping loses energy
    cycles.sample_clamp_indirect = 0.0
    cycles.max_bounces = int(max_bounces)
    cycles.diffuse_bounces = int(diffuse_bounces)
    cycles.glossy_bounces = int(max_bounces)
    cycles.transmission_bounces = int(max_bounces)
    for name in ("blur_glossy", "filter_glossy"):
        if hasattr(cycles, name):
            setattr(cycles, name, 0.0)
    cycles.seed = int(seed)
    cycles.use_animated_seed = False
    cycles.time_limit = 0.0
    # The light threshold drops weak shadow rays at random; 0 keeps every one.
    cycles.light_sampling_threshold = 0.0
    if hasattr(cycles, "use_sample_subset"):
        cycles.use_sample_subset = False


def _default_material():
    mat = bpy.data.materials.new(_MATERIAL_NAME)
    if mat.node_tree is None:
        mat.use_nodes = True
    nodes = mat.node_tree.nodes
    for node in list(nodes):
        if node.type != "OUTPUT_MATERIAL":
            nodes.remove(node)
    out = next(n for n in nodes if n.type == "OUTPUT_MATERIAL")
    bsdf = nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    mat.node_tree.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    return mat


def cycles_albedo_bake(objects, uv_map, width, height, samples=4, seed=0):
    """Cycles' DIFFUSE bake of the COLOR pass alone through ``uv_map``: each texel's
    diffuse colour (a Principled BSDF's Base Color, times (1 - metallic)(1 -
    transmission)) as Cycles evaluates the material's nodes there. Returns (rgb, covered)
    as ``cycles_bake``."""
    return _bake(list(objects), uv_map, width, height, samples, "DIFFUSE", {"COLOR"},
                 DEFAULT_DIFFUSE_BOUNCES, seed, DEFAULT_MAX_BOUNCES)
