"""Test support shared by every test package: meshes, audio, animations, datasets and tiny models.

Import the submodules (``from tests.support.meshes import icosphere``); nothing here needs ../shared.
"""
