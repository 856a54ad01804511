"""The sidebar panel (3D view > N > scantalk): audio or text, fps, how to apply, and the button."""

from __future__ import annotations

import bpy

from .operators import APPLY_ITEMS


class ScantalkSettings(bpy.types.PropertyGroup):
    audio_path: bpy.props.StringProperty(name="Audio", subtype="FILE_PATH", default="")
    text: bpy.props.StringProperty(name="Text", default="")
    fps: bpy.props.FloatProperty(name="fps", default=0.0, min=0.0, description="0: the scene's fps")
    apply_as: bpy.props.EnumProperty(name="Apply as", items=APPLY_ITEMS, default="SHAPE_KEYS")


class VIEW3D_PT_scantalk(bpy.types.Panel):
    bl_label = "scantalk"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "scantalk"

    def draw(self, context: bpy.types.Context) -> None:
        s = context.scene.scantalk
        col = self.layout.column()
        col.prop(s, "audio_path")
        col.prop(s, "text")
        col.prop(s, "fps")
        col.prop(s, "apply_as")
        obj = context.active_object
        row = col.row()
        row.enabled = obj is not None and obj.type == "MESH"
        op = row.operator("scantalk.animate", icon="SPEAKER")
        op.audio_path, op.text, op.fps, op.apply_as = s.audio_path, s.text, s.fps, s.apply_as


def register() -> None:
    bpy.utils.register_class(ScantalkSettings)
    bpy.types.Scene.scantalk = bpy.props.PointerProperty(type=ScantalkSettings)
    bpy.utils.register_class(VIEW3D_PT_scantalk)


def unregister() -> None:
    bpy.utils.unregister_class(VIEW3D_PT_scantalk)
    del bpy.types.Scene.scantalk
    bpy.utils.unregister_class(ScantalkSettings)
