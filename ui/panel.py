"""The "Photon Gather" tab of the 3D View sidebar: the settings and the Bake button."""
import bpy

from ..operators.images import NOISE_PROPERTY


class PHOTON_GATHER_PT_bake(bpy.types.Panel):
    bl_label = "Photon Gather"
    bl_idname = "PHOTON_GATHER_PT_bake"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Photon Gather"

    def draw(self, context):
        layout = self.layout
        props = context.scene.photon_gather
        layout.use_property_split = True
        layout.use_property_decorate = False
        col = layout.column()
        col.prop(props, "bake_until")
        col.prop(props, "photons", text="Photons" if props.bake_until == "PHOTONS" else "Most Photons")
        if props.bake_until == "NOISE":
            col.prop(props, "target_noise")
        elif props.bake_until == "TIME":
            col.prop(props, "time_budget")
        col.prop(props, "resolution")
        col.prop(props, "lighting")
        col.prop(props, "atlas")
        col.prop(props, "uv_source")
        col.prop(props, "uv_map")
        col.separator()
        col.prop(props, "auto_kernel")
        if props.auto_kernel:
            if props.bake_until != "NOISE":
                col.prop(props, "target_noise")
            col.prop(props, "max_kernel_radius")
        else:
            col.prop(props, "kernel_radius")
        col.prop(props, "kernel_shape")
        col.prop(props, "normal_threshold")
        col.prop(props, "gather_method")
        col.separator()
        col.prop(props, "max_bounces")
        col.prop(props, "seed")
        col.prop(props, "processes")
        if props.lighting == "FULL":
            col.prop(props, "direct_samples")
        col.prop(props, "output_dir")
        col.prop(props, "keep_debug_maps")
        layout.separator()
        row = layout.row(align=True)
        row.scale_y = 1.5
        row.operator("photon_gather.bake", icon="RENDER_STILL")
        row.operator("photon_gather.bake", text="Preview", icon="HIDE_OFF").preview = True
        row = layout.row(align=True)
        row.operator("photon_gather.unwrap", icon="UV")
        row.operator("photon_gather.clear", icon="X")
        ob = context.active_object
        if ob is not None and ob.type == "MESH" and ob.photon_gather.lightmap is not None:
            image = ob.photon_gather.lightmap
            layout.label(text=f"Lightmap: {image.name}", icon="IMAGE_DATA")
            noise = image.get(NOISE_PROPERTY)
            if noise is not None:
                layout.label(text=f"Noise ~{float(noise):.1%} (estimated at bake)")


classes = (PHOTON_GATHER_PT_bake,)

register, unregister = bpy.utils.register_classes_factory(classes)
