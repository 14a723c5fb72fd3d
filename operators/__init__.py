"""Operators (bpy): thin wrappers that parse properties, call capture/solver, report."""

from . import system

# Registered in this order, unregistered in reverse.
_MODULES = (system,)


def register():
    for module in _MODULES:
        module.register()


def unregister():
    for module in reversed(_MODULES):
        module.unregister()
