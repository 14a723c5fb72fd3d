"""Helpers shared by the operators: finding the add-on's armature, opening sequences,
reporting errors.  Nothing heavy is imported at module level."""

import contextlib

import bpy

from ..errors import InputError, MocapError

__all__ = ("MocapError", "armature_of", "fail", "open_sequence", "require_armature")


def armature_of(scene):
    """The add-on's armature in `scene` (from mocap.create_body), or None."""
    from ..scene import collection

    coll = collection.kind_collection("armature", scene, create=False)
    if coll is None:
        return None
    for obj in coll.objects:
        if obj.type == 'ARMATURE' and obj.get("metaball_mocap_armature"):
            return obj
    return None


def require_armature(scene):
    arm = armature_of(scene)
    if arm is None:
        raise InputError("no body: run Create Body (mocap.create_body) first")
    return arm


def open_sequence(directory):
    """capture.sequence.open on an absolute path (`//` relative paths resolved)."""
    from ..capture import sequence

    if not directory:
        raise InputError("no sequence folder: import a sequence (mocap.import_sequence) first")
    return sequence.open(bpy.path.abspath(directory))


def fail(operator, err):
    operator.report({'ERROR'}, str(err))
    return {'CANCELLED'}


@contextlib.contextmanager
def window_context(context):
    """Give Blender's exporters a window showing the context's scene when the context has no
    window (as in `blender --background` scripts, whose window manager still has the file's
    windows); the window's scene is put back afterwards."""
    wm = context.window_manager
    if getattr(context, "window", None) is not None or wm is None or not len(wm.windows):
        yield
        return
    window, scene = wm.windows[0], context.scene
    previous = window.scene
    if previous != scene:
        window.scene = scene
    try:
        with context.temp_override(window=window):
            yield
    finally:
        if window.scene != previous:
            window.scene = previous
