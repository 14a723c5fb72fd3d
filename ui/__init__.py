"""Sidebar tab "Mocap" and the add-on's property groups (bpy)."""

from . import panels, properties

# Registered in this order, unregistered in reverse.
_MODULES = (properties, panels)


def register():
    for module in _MODULES:
        module.register()


def unregister():
    for module in reversed(_MODULES):
        module.unregister()
