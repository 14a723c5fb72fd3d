"""Operators (bpy): thin wrappers that parse properties, call capture/solver/pipeline and
write results through scene/ (scene.build).  Idnames are a public API:

    mocap.check_dependencies, mocap.import_sequence, mocap.create_body, mocap.track
    (+ mocap.track_pause, mocap.track_stop for the modal run), mocap.fit, mocap.build_skin,
    mocap.retarget (+ mocap.retarget_fill for the mapping list), mocap.export

Each takes keyword arguments, runs synchronously with EXEC_DEFAULT (and in background
mode), reports MocapErrors as {'ERROR'} + {'CANCELLED'}, supports undo, only touches the
add-on's collection (plus the scene's frame range / fps and its "lost N" / "recovered N"
timeline markers) and replaces its own previous result when run again.
"""

from . import body, export, fit, retarget, sequence, skin, system, track

# Registered in this order, unregistered in reverse.
_MODULES = (system, sequence, body, track, fit, skin, retarget, export)


def register():
    for module in _MODULES:
        module.register()


def unregister():
    for module in reversed(_MODULES):
        module.unregister()
