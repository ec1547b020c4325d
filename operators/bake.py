"""``photon_gather.bake``: modal in the UI (progress, Esc cancels), synchronous under
``--background`` and the bpy module. Wires the settings to ``pipeline.BakeJob``; errors
become one report, and a failed bake has changed nothing."""
import bpy

from ..engine.errors import BakeError
from . import pipeline
from .properties import to_settings


def report_result(operator, report):
    for message in report.warnings:
        operator.report({"WARNING"}, message)
    operator.report({"INFO"}, report.summary())


def mesh_selection_poll(cls, context, what="bake"):
    """The operators' poll: the add-on registered and a mesh selected (else the message
    says what to select, for ``what``)."""
    if context.scene is None or not hasattr(context.scene, "photon_gather"):
        return False
    if not any(ob.type == "MESH" for ob in context.selected_objects):
        cls.poll_message_set(f"Select one or more mesh objects to {what}")
        return False
    return True


def _bake_poll(cls, context):
    # Blender wants a poll of exactly (cls, context): no defaulted third argument.
    return mesh_selection_poll(cls, context)


class PHOTON_GATHER_OT_bake(bpy.types.Operator):
    bl_idname = "photon_gather.bake"
    bl_label = "Bake Photon Lightmaps"
    bl_description = ("Trace photons from the scene's lights, gather them on the GPU and "
                      "assign the lightmap to the selected objects' materials")
    bl_options = {"REGISTER"}

    preview: bpy.props.BoolProperty(
        name="Preview",
        description=("Quick look: a tenth of the photons (or of the time budget) at half "
                     "the resolution, with a wider kernel; bake again without it for the "
                     "final lightmap"),
        default=False)

    poll = classmethod(_bake_poll)

    def _make_job(self, context, **kwargs):
        props = context.scene.photon_gather
        overrides = {}
        if self.preview:
            overrides = {"photons": max(1000, props.photons // 10),
                         "resolution": max(16, props.resolution // 2),
                         "kernel_radius": min(props.kernel_radius + 1,
                                                 16 if props.gather_method == "SURFACE" else 32)}
            # A tenth of the effort in the progressive modes too: a tenth of the time, or
            # the noise of a tenth of the photons (noise ~ photons^-1/2).
            if props.bake_until == "TIME":
                overrides["time_budget"] = max(0.1, props.time_budget / 10)
            elif props.bake_until == "NOISE":
                overrides["target_noise"] = min(0.5, props.target_noise * 10 ** 0.5)
        settings = to_settings(props, **overrides)
        return pipeline.BakeJob(context, settings, **kwargs)

    def execute(self, context):
        from . import preview
        preview.stop_active(keepable=False)  # a bake replaces the live preview's images
        try:
            report = self._make_job(context).run()
        except BakeError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except Exception as exc:  # noqa: BLE001 - never crash Blender; nothing changed
            self.report({"ERROR"}, f"Bake failed ({type(exc).__name__}: {exc}); nothing was changed")
            return {"CANCELLED"}
        report_result(self, report)
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        from . import preview
        preview.stop_active(keepable=False)  # a bake replaces the live preview's images
        self._cancel = False
        try:
            self._job = self._make_job(context, should_cancel=lambda: self._cancel,
                                       threaded=True)
        except BakeError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self._steps = self._job.steps()
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.05, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _finish(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)

    def modal(self, context, event):
        if event.type == "ESC":
            self._cancel = True
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            fraction, message = next(self._steps)
        except StopIteration:
            self._finish(context)
            report_result(self, self._job.report)
            return {"FINISHED"}
        except BakeError as exc:
            self._finish(context)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except Exception as exc:  # noqa: BLE001
            self._finish(context)
            self.report({"ERROR"}, f"Bake failed ({type(exc).__name__}: {exc}); nothing was changed")
            return {"CANCELLED"}
        context.window_manager.progress_update(100 * fraction)
        if context.workspace is not None:
            context.workspace.status_text_set(f"Photon Gather: {message} (Esc to cancel)")
        return {"RUNNING_MODAL"}


classes = (PHOTON_GATHER_OT_bake,)

register, unregister = bpy.utils.register_classes_factory(classes)
