"""`mocap.check_dependencies`: import the bundled wheels and report their versions."""

import bpy

from ..errors import MocapError


def dependency_versions():
    """Import the heavy bundled dependencies (only here, never at register time)."""
    import cv2
    import mcubes  # PyMCubes: the skin's marching cubes
    import numba
    import numpy
    import scipy

    return {"numpy": numpy.__version__, "numba": numba.__version__, "scipy": scipy.__version__,
            "opencv": cv2.__version__, "PyMCubes": mcubes.__version__}


class MOCAP_OT_check_dependencies(bpy.types.Operator):
    """Load numba, scipy, OpenCV and PyMCubes from the extension's bundled wheels and report versions"""

    bl_idname = "mocap.check_dependencies"
    bl_label = "Check Dependencies"
    bl_options = {"REGISTER"}

    def execute(self, context):
        try:
            versions = dependency_versions()
        except (ImportError, MocapError) as err:
            self.report({"ERROR"}, f"Metaball Mocap: a bundled dependency failed to load: {err}")
            return {"CANCELLED"}
        self.report({"INFO"}, ", ".join(f"{k} {v}" for k, v in versions.items()))
        return {"FINISHED"}


classes = (
    MOCAP_OT_check_dependencies,
)


# registered in order, unregistered in reverse
register, unregister = bpy.utils.register_classes_factory(classes)
