"""Per-scene settings of the workflow steps, `scene.mocap`."""

import bpy
from bpy.props import FloatProperty, PointerProperty, StringProperty


class MOCAP_PG_sequence(bpy.types.PropertyGroup):
    directory: StringProperty(name="Sequence", subtype="DIR_PATH",
                              description="Sequence folder with calibration.toml and images/ or videos/")


class MOCAP_PG_track(bpy.types.PropertyGroup):
    stereo_weight: FloatProperty(name="Stereo Weight", default=1.0, min=0.0, max=1.0,
                                 description="λ of stereo points in the type normalisation (Eq. 13)")
    silhouette_weight: FloatProperty(name="Silhouette Weight", default=1.0, min=0.0, max=1.0,
                                     description="λ of silhouette rays in the type normalisation (Eq. 13)")


class MOCAP_PG_settings(bpy.types.PropertyGroup):
    sequence: PointerProperty(type=MOCAP_PG_sequence)
    track: PointerProperty(type=MOCAP_PG_track)


classes = (
    MOCAP_PG_sequence,
    MOCAP_PG_track,
    MOCAP_PG_settings,
)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.mocap = PointerProperty(type=MOCAP_PG_settings)


def unregister():
    del bpy.types.Scene.mocap
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
