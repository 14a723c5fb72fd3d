"""Metaball Mocap: a Blender extension (4.2 LTS - 5.0) for markerless motion capture and
body modelling with articulated ellipsoidal metaballs (Plankers & Fua, CVIU 2001).

The repo root is the extension package.  Importing it loads nothing heavy and does not
import bpy, so `solver/` and `capture/` are usable (and tested) without Blender; the
Blender-side modules (`operators/`, `ui/`, `scene/`) are imported by `register()`.
"""

import os

# Blender-side modules, registered in this order and unregistered in reverse.
_BLENDER_MODULES = ("scene", "ui", "operators")
_CLI_ID = None


def _configure_numba_cache():
    """Numba's cache lives in the extension's user folder; must run before numba loads."""
    import sys

    import bpy

    if "numba" in sys.modules or not __package__.startswith("bl_ext."):
        # Too late, or loaded from a checkout by ./mocap, which sets NUMBA_CACHE_DIR itself.
        return
    from .solver import kernel_cache  # no numba: solver/__init__ keys the folder by the sources

    path = bpy.utils.extension_path_user(__package__, path="numba_cache", create=True)
    os.environ["NUMBA_CACHE_DIR"] = path
    kernel_cache.prune(path)  # other versions' kernels
    kernel_cache.configure()


def register():
    import importlib

    import bpy

    global _CLI_ID
    _configure_numba_cache()
    for name in _BLENDER_MODULES:
        importlib.import_module("." + name, __package__).register()
    from . import cli

    _CLI_ID = bpy.utils.register_cli_command("mocap", cli.blender_command)


def unregister():
    import importlib

    import bpy

    global _CLI_ID
    if _CLI_ID is not None:
        bpy.utils.unregister_cli_command(_CLI_ID)
        _CLI_ID = None
    for name in reversed(_BLENDER_MODULES):
        importlib.import_module("." + name, __package__).unregister()
