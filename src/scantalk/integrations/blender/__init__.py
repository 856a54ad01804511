"""scantalk for Blender: animate the active face mesh from speech or text (an add-on).

Install: ``scantalk blender-addon scantalk_blender.zip`` writes the add-on; in Blender,
Edit > Preferences > Add-ons > Install from Disk (or ``bpy.ops.preferences.addon_install``), then
enable "scantalk". The panel is in the 3D view's sidebar (N), tab "scantalk"; the operator is
``bpy.ops.scantalk.animate(audio_path="", text="", fps=0, apply_as="SHAPE_KEYS")``.

The pipeline runs in-process when ``scantalk`` is importable from Blender's Python, otherwise in
a subprocess of the user's own scantalk install (add-on preferences: its Python). Supported:
Blender 4.2 LTS to 4.5 LTS (tested headless with ``bpy`` 4.5 from PyPI).

This module does not import ``bpy`` itself, so ``python -m scantalk.integrations.blender.job``
runs in a plain scantalk install; the Blender parts load in :func:`register`.
"""

from __future__ import annotations

bl_info = {
    "name": "scantalk",
    "author": "scantalk developers",
    "version": (0, 1, 0),
    "blender": (4, 2, 0),
    "location": "3D Viewport > Sidebar > scantalk",
    "description": "Speech-driven face animation on any mesh (ScanTalk): shape keys, a point cache "
                   "or your own rig's shape keys, with the audio in the sequencer",
    "category": "Animation",
}

_modules: list = []


def register() -> None:
    """Register the preferences, operator and panel with Blender."""
    from . import operators, panel, preferences

    _modules[:] = [preferences, operators, panel]
    for m in _modules:
        m.register()


def unregister() -> None:
    """Unregister in reverse order."""
    for m in reversed(_modules):
        m.unregister()
    _modules.clear()
