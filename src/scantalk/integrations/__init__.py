"""Integrations of scantalk into other applications (each imports its host's API only inside it).

* :mod:`scantalk.integrations.blender`: the Blender add-on (``bpy`` is imported only there);
  ``scantalk blender-addon OUT.zip`` packs it as an installable add-on.
"""
