"""Add-on preferences: how to reach scantalk (in-process or the user's own install)."""

from __future__ import annotations

import bpy

ADDON_ID = __package__


class ScantalkPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    runner: bpy.props.EnumProperty(
        name="Run scantalk",
        items=[("AUTO", "Automatic", "in Blender's Python when scantalk is importable, else the install below"),
               ("IN_PROCESS", "In Blender", "import scantalk in Blender's own Python"),
               ("SUBPROCESS", "External install", "run the Python of your scantalk install")],
        default="AUTO",
    )
    python_path: bpy.props.StringProperty(
        name="scantalk Python",
        description="Python interpreter of a scantalk install (empty: the one behind `scantalk` on PATH)",
        subtype="FILE_PATH",
        default="",
    )

    def draw(self, context: bpy.types.Context) -> None:
        col = self.layout.column()
        col.prop(self, "runner")
        col.prop(self, "python_path")


def get(context: bpy.types.Context) -> ScantalkPreferences | None:
    """This add-on's preferences, or None when it is not registered as an add-on."""
    addon = context.preferences.addons.get(ADDON_ID)
    return addon.preferences if addon is not None else None


def register() -> None:
    bpy.utils.register_class(ScantalkPreferences)


def unregister() -> None:
    bpy.utils.unregister_class(ScantalkPreferences)
