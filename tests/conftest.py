"""Shared fixtures.  Plain tests (solver/, capture/) never touch bpy; the Blender tier
(tests/blender/, or tests marked `blender`) uses the `blender` fixture."""

import pytest


@pytest.fixture
def blender():
    """bpy after a factory reset, with the add-on registered from this checkout."""
    import bpy

    import metaball_mocap

    bpy.ops.wm.read_factory_settings(use_empty=True)
    metaball_mocap.register()
    try:
        yield bpy
    finally:
        metaball_mocap.unregister()
