"""Blender tests: they run in headless ``bpy`` (Blender 4.5 LTS from PyPI, the ``blender`` extra).

``bpy`` is one Blender per process: every test starts from empty factory settings. Blender's user
folders (add-ons installed by the tests, preferences) go to a temporary folder, never the
user's own Blender configuration; that must be set before ``bpy`` is first imported.
"""

from __future__ import annotations

import os
import tempfile

import pytest

_USER = tempfile.mkdtemp(prefix="scantalk-blender-user-")
os.environ.setdefault("BLENDER_USER_SCRIPTS", os.path.join(_USER, "scripts"))
os.environ.setdefault("BLENDER_USER_CONFIG", os.path.join(_USER, "config"))
os.environ.setdefault("BLENDER_USER_EXTENSIONS", os.path.join(_USER, "extensions"))
os.environ.setdefault("BLENDER_USER_DATAFILES", os.path.join(_USER, "datafiles"))


def _import_bpy():
    try:
        import bpy
    except ImportError as exc:
        pytest.skip(f"needs bpy (Blender as a Python module: pip install -e '.[blender]'): {exc}",
                    allow_module_level=False)
    return bpy


@pytest.fixture
def bpy():
    """A fresh, empty Blender scene; skips when bpy is not installed."""
    b = _import_bpy()
    b.ops.wm.read_factory_settings(use_empty=True)
    return b
