"""``bpy.ops.scantalk.animate``: animate the active mesh object from speech or text.

Run from a script (``EXEC``) it works synchronously; from the UI (``INVOKE``) it runs in the
background with Blender's progress bar, Esc cancels. Either way a failure is reported in Blender
(``self.report({'ERROR'}, ...)``) and the object is left untouched.
"""

from __future__ import annotations

import bpy

from . import apply, preferences
from .runner import JobError, JobRunner

APPLY_ITEMS = [
    ("SHAPE_KEYS", "Shape keys", "a PCA basis of shape keys with keyframed values (the glTF compression)"),
    ("MESH_CACHE", "Point cache", "a Mesh Cache modifier playing a PC2 file (light)"),
    ("RIG", "Your rig", "keyframe the object's own shape keys (blendshape solve; e.g. ARKit)"),
]


class SCANTALK_OT_animate(bpy.types.Operator):
    """Animate the active face mesh from speech (an audio file) or text (espeak-ng)"""

    bl_idname = "scantalk.animate"
    bl_label = "Animate from speech"
    bl_options = {"REGISTER", "UNDO"}

    audio_path: bpy.props.StringProperty(name="Audio", subtype="FILE_PATH", default="",
                                         description="wav / flac / ogg / mp3 file")
    text: bpy.props.StringProperty(name="Text", default="",
                                   description="synthesise this text instead of an audio file")
    fps: bpy.props.FloatProperty(name="fps", default=0.0, min=0.0,
                                 description="animation frame rate (0: the scene's)")
    apply_as: bpy.props.EnumProperty(name="Apply as", items=APPLY_ITEMS, default="SHAPE_KEYS")

    _runner: JobRunner | None = None
    _timer = None
    _object_name = ""

    def _prepare(self, context: bpy.types.Context) -> JobRunner | None:
        obj = context.active_object
        why = apply.refusal(context, obj, self.apply_as)
        if why is None and not (self.audio_path or self.text):
            why = "give an audio file or a text"
        if why is None and self.audio_path and self.text:
            why = "give either an audio file or a text, not both"
        if why is None and self.audio_path.startswith("//") and not bpy.data.filepath:
            why = (f"the audio path {self.audio_path} is relative to the .blend, which is not saved: "
                   "save the file or give an absolute path")
        if why is not None:
            self.report({"ERROR"}, why)
            return None
        self._object_name = obj.name
        prefs = preferences.get(context)
        try:
            request = apply.build_request(context, obj, audio_path=self.audio_path, text=self.text,
                                          fps=self.fps, apply_as=self.apply_as)
            return JobRunner(request, runner=prefs.runner if prefs else "AUTO",
                             python=prefs.python_path if prefs else "")
        except JobError as exc:
            self.report({"ERROR"}, str(exc))
            return None

    def _finish(self, context: bpy.types.Context, runner: JobRunner) -> set[str]:
        if runner.error is not None:
            self.report({"ERROR"}, f"scantalk: {runner.error}")
            return {"CANCELLED"}
        obj = bpy.data.objects.get(self._object_name)
        if obj is None:
            self.report({"ERROR"}, f"scantalk: the object '{self._object_name}' is gone")
            return {"CANCELLED"}
        try:
            summary = apply.apply_result(context, obj, runner.result, self.apply_as)
        except Exception as exc:  # noqa: BLE001 - shown in Blender, never a stack trace
            self.report({"ERROR"}, f"scantalk: could not apply the result: {exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, f"scantalk: {summary['frames']} frames at {summary['fps']:g} fps "
                              f"applied as {self.apply_as.lower().replace('_', ' ')} on '{obj.name}'")
        return {"FINISHED"}

    def execute(self, context: bpy.types.Context) -> set[str]:
        runner = self._prepare(context)
        if runner is None:
            return {"CANCELLED"}
        try:
            runner.run()
        except JobError:
            pass  # runner.error is set; reported by _finish
        return self._finish(context, runner)

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        if bpy.app.background or context.window_manager is None or context.window is None:
            return self.execute(context)
        runner = self._prepare(context)
        if runner is None:
            return {"CANCELLED"}
        self._runner = runner
        runner.start()
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        runner = self._runner
        assert runner is not None
        if event.type == "ESC":
            runner.cancel()
        if event.type != "TIMER" and event.type != "ESC":
            return {"PASS_THROUGH"}
        wm = context.window_manager
        if runner.total:
            wm.progress_update(int(100 * runner.done / runner.total))
        if not runner.poll():
            context.workspace.status_text_set(
                f"scantalk: animating ({runner.done}/{runner.total or '?'} windows), Esc to cancel")
            return {"RUNNING_MODAL"}
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)
        return self._finish(context, runner)


def register() -> None:
    bpy.utils.register_class(SCANTALK_OT_animate)


def unregister() -> None:
    bpy.utils.unregister_class(SCANTALK_OT_animate)
