"""The Blender data layer: the only code of the add-on that writes Blender data (bpy).

Modules (see README.md): `animation` (bulk keyframes, 4.2 and 4.4+/5.0 actions),
`cameras` (OpenCV <-> Blender cameras), `points` (per-frame point preview),
`collection` (the add-on's collection, clean replacement), `export` (glTF/FBX/BVH export,
joint positions).  No operators here.

`register()` / `unregister()` install and remove the point preview's frame-change handler;
the add-on's root `register()` should call them (they are safe to call more than once).
"""


def register():
    from . import points

    points.register()


def unregister():
    from . import points

    points.unregister()
