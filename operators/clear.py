"""``photon_gather.clear``: removes what the bake added to the selected objects'
materials (and the objects' lightmap and directional-map pointers), leaving the materials exactly as before.
The lightmap UV layer and the images stay: they are data the user may still want."""
import bpy

from . import material
from .pipeline import DIRECTIONAL_POINTERS


class PHOTON_GATHER_OT_clear(bpy.types.Operator):
    bl_idname = "photon_gather.clear"
    bl_label = "Clear Lightmaps"
    bl_description = "Remove the baked lightmap nodes from the selected objects' materials"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not any(ob.type == "MESH" for ob in context.selected_objects):
            cls.poll_message_set("Select one or more mesh objects")
            return False
        return True

    def execute(self, context):
        count = 0
        for ob in context.selected_objects:
            if ob.type != "MESH":
                continue
            material.clear_object(ob)
            if ob.photon_gather.lightmap is not None:
                ob.photon_gather.lightmap = None
                count += 1
            for keys in DIRECTIONAL_POINTERS.values():  # the directional maps' too
                for key in keys:
                    setattr(ob.photon_gather, key, None)
        self.report({"INFO"}, f"Cleared {count} object{'s' * (count != 1)}")
        return {"FINISHED"}


classes = (PHOTON_GATHER_OT_clear,)

register, unregister = bpy.utils.register_classes_factory(classes)
