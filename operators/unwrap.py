"""``photon_gather.unwrap``: builds only the lightmap UV layer (xatlas) of the selected
mesh objects, packed as the bake would pack it."""
import bpy

from ..engine.errors import BakeError
from . import pipeline
from .bake import _bake_poll
from .properties import to_settings


class PHOTON_GATHER_OT_unwrap(bpy.types.Operator):
    bl_idname = "photon_gather.unwrap"
    bl_label = "Unwrap Lightmap UVs"
    bl_description = "Build the lightmap UV layer of the selected meshes with xatlas"
    bl_options = {"REGISTER", "UNDO"}

    poll = classmethod(_bake_poll)

    def execute(self, context):
        try:
            settings = to_settings(context.scene.photon_gather, uv_source="GENERATE")
            count = pipeline.BakeJob(context, settings).unwrap()
        except BakeError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Unwrapped {count} object{'s' * (count != 1)} into "
                              f"'{settings.uv_map}'")
        return {"FINISHED"}


classes = (PHOTON_GATHER_OT_unwrap,)

register, unregister = bpy.utils.register_classes_factory(classes)
