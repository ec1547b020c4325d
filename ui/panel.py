"""The "Photon Gather" tab of the 3D View sidebar.

The main panel holds what an artist changes between bakes (when the bake stops, the
resolution, the lighting), the Bake button and the last bake's report; the rest sits in
sub-panels that start closed: Atlas & UVs, Gather, Advanced. Every setting of
``Scene.photon_gather`` is drawn in exactly one of them (``tests/test_panel.py``)."""
import bpy

from ..operators.images import NOISE_PROPERTY
from ..operators.pipeline import LAST_BAKE_PROPERTY


class _Sidebar:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Photon Gather"


def _split(layout):
    layout.use_property_split = True
    layout.use_property_decorate = False
    return layout.column()


def _draw_report(layout, context):
    """The last bake of the scene (photons, seconds) and the active object's lightmap
    with the noise its bake estimated, where the artist looks after pressing Bake."""
    summary = context.scene.get(LAST_BAKE_PROPERTY)
    ob = context.active_object
    image = None
    if ob is not None and ob.type == "MESH":
        image = ob.photon_gather.lightmap
    if summary is None and image is None:
        return
    col = layout.box().column(align=True)
    if summary is not None:
        col.label(text=f"Last bake: {summary}", icon="INFO")
    if image is not None:
        col.label(text=f"Lightmap: {image.name}", icon="IMAGE_DATA")
        noise = image.get(NOISE_PROPERTY)
        if noise is not None:
            col.label(text=f"Noise ~{float(noise):.1%} (estimated at bake)")


def _draw_live_preview(layout):
    """The live preview's toggle, Keep, and its photons so far and noise estimate."""
    from ..operators import preview
    running = preview.active() is not None
    row = layout.row(align=True)
    row.operator("photon_gather.preview", text="Stop Live Preview" if running else "Live Preview",
                 icon="PAUSE" if running else "PLAY", depress=running)
    row.operator("photon_gather.preview_keep", text="Keep", icon="CHECKMARK")
    line = preview.status_line()
    if line:
        layout.label(text=line, icon="LIGHT")


class PHOTON_GATHER_PT_bake(_Sidebar, bpy.types.Panel):
    bl_label = "Photon Gather"
    bl_idname = "PHOTON_GATHER_PT_bake"

    def draw(self, context):
        layout = self.layout
        props = context.scene.photon_gather
        row = layout.row(align=True)
        row.scale_y = 1.5
        row.operator("photon_gather.bake", icon="RENDER_STILL")
        row.operator("photon_gather.bake", text="Preview", icon="HIDE_OFF").preview = True
        _draw_live_preview(layout)
        row = layout.row(align=True)
        row.operator("photon_gather.unwrap", icon="UV")
        row.operator("photon_gather.clear", icon="X")
        _draw_report(layout, context)
        col = _split(layout)
        col.prop(props, "bake_until")
        col.prop(props, "photons", text="Photons" if props.bake_until == "PHOTONS" else "Most Photons")
        if props.bake_until == "NOISE":
            col.prop(props, "target_noise")
        elif props.bake_until == "TIME":
            col.prop(props, "time_budget")
        col.prop(props, "resolution")
        col.prop(props, "lighting")
        col.prop(props, "specular")
        col.prop(props, "directional")


class _SubPanel(_Sidebar):
    bl_parent_id = PHOTON_GATHER_PT_bake.bl_idname
    bl_options = {"DEFAULT_CLOSED"}


def _draw_settings(layout, context, names):
    """One column of the settings ``names(props)`` picks for the scene's state."""
    props = context.scene.photon_gather
    col = _split(layout)
    for name in names(props):
        col.prop(props, name)


def _atlas_settings(props):
    return ("atlas", "uv_source", "uv_map")


def _gather_settings(props):
    names = ["auto_kernel"]
    if props.auto_kernel:
        if props.bake_until != "NOISE":  # with NOISE it is on the main panel
            names.append("target_noise")
        names.append("max_kernel_radius")
    else:
        names.append("kernel_radius")
    return names + ["kernel_shape", "normal_threshold", "gather_method", "denoiser"]


def _advanced_settings(props):
    direct = ["direct_samples"] if props.lighting == "FULL" else []
    return ["world_light", "max_bounces", "seed", "processes", "tracer"] + direct + \
        ["output_dir", "keep_debug_maps"]


class PHOTON_GATHER_PT_atlas(_SubPanel, bpy.types.Panel):
    bl_label = "Atlas & UVs"
    bl_idname = "PHOTON_GATHER_PT_atlas"

    def draw(self, context):
        _draw_settings(self.layout, context, _atlas_settings)


class PHOTON_GATHER_PT_gather(_SubPanel, bpy.types.Panel):
    bl_label = "Gather"
    bl_idname = "PHOTON_GATHER_PT_gather"

    def draw(self, context):
        _draw_settings(self.layout, context, _gather_settings)


class PHOTON_GATHER_PT_advanced(_SubPanel, bpy.types.Panel):
    bl_label = "Advanced"
    bl_idname = "PHOTON_GATHER_PT_advanced"

    def draw(self, context):
        _draw_settings(self.layout, context, _advanced_settings)


# Parent first: a sub-panel registers only once its bl_parent_id exists (unregistered
# in reverse).
classes = (PHOTON_GATHER_PT_bake, PHOTON_GATHER_PT_atlas, PHOTON_GATHER_PT_gather,
           PHOTON_GATHER_PT_advanced)

register, unregister = bpy.utils.register_classes_factory(classes)
