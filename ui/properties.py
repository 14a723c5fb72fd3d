"""Per-scene settings and status of the workflow steps, `scene.mocap` (one group per step)."""

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from ..pipeline import Options as PipelineOptions  # the fit's defaults are ./mocap track's


class MOCAP_PG_sequence(bpy.types.PropertyGroup):
    directory: StringProperty(name="Sequence", subtype="DIR_PATH",
                              description="Sequence folder with calibration.toml and images/ or videos/")
    # status (set by mocap.import_sequence)
    loaded: BoolProperty(name="Loaded", default=False)
    n_frames: IntProperty(name="Frames", default=0, min=0)
    n_cameras: IntProperty(name="Cameras", default=0, min=0)
    fps: FloatProperty(name="FPS", default=0.0, min=0.0)


class MOCAP_PG_body(bpy.types.PropertyGroup):
    model: EnumProperty(
        name="Model", default="SIMPLE",
        items=(("SIMPLE", "Simple", "The 54-primitive tracking model"),
               ("DETAILED", "Detailed", "The ~230-primitive shape model (used after fitting)")))
    init_file: StringProperty(name="Init File", subtype="FILE_PATH",
                              description="Initial joints (JSON); empty: the sequence's init.json, "
                                          "else automatic from frame 0's points")
    level: StringProperty(name="Body Model", default="")
    init_method: StringProperty(name="Initialisation", default="")


class MOCAP_PG_track(bpy.types.PropertyGroup):
    stereo_weight: FloatProperty(name="Stereo Weight", default=1.0, min=0.0, max=1.0,
                                 description="λ of stereo points in the type normalisation (Eq. 13)")
    silhouette_weight: FloatProperty(name="Silhouette Weight", default=1.0, min=0.0, max=1.0,
                                     description="λ of silhouette rays in the type normalisation (Eq. 13)")
    # status (set by mocap.track)
    running: BoolProperty(name="Running", default=False, options={"SKIP_SAVE"})
    paused: BoolProperty(name="Paused", default=False, options={"SKIP_SAVE"})
    stop: BoolProperty(name="Stop Requested", default=False, options={"SKIP_SAVE"})
    progress_text: StringProperty(name="Progress", default="")
    frames_tracked: IntProperty(name="Tracked", default=0)
    frames_recovered: IntProperty(name="Recovered", default=0)
    frames_lost: IntProperty(name="Lost", default=0)
    last_residual: FloatProperty(name="Last Residual", default=0.0, unit="LENGTH", precision=4,
                                 description="Median inlier distance of the last tracked frame")


class MOCAP_PG_fit(bpy.types.PropertyGroup):
    iterations: IntProperty(name="Iterations", default=PipelineOptions.fit_iterations, min=1, max=200)
    smoothness: FloatProperty(name="Smoothness", default=PipelineOptions.smoothness, min=0.0, max=10.0,
                              description="Relative weight of the velocity and acceleration terms")
    points_per_frame: IntProperty(name="Points per Frame", default=PipelineOptions.fit_points, min=100,
                                  description="Stereo points per frame the fit uses (every silhouette ray)")
    # status (set by mocap.fit)
    fitted: BoolProperty(name="Fitted", default=False)
    status: StringProperty(name="Status", default="")
    cost: FloatProperty(name="Cost", default=0.0)
    initial_cost: FloatProperty(name="Initial Cost", default=0.0)


class MOCAP_PG_export(bpy.types.PropertyGroup):
    filepath: StringProperty(name="File", subtype="FILE_PATH", default="//mocap.glb")
    format: EnumProperty(name="Format", default="GLTF",
                         items=(("GLTF", "glTF (.glb)", ""), ("FBX", "FBX", ""), ("BVH", "BVH", "")))


class MOCAP_PG_settings(bpy.types.PropertyGroup):
    sequence: PointerProperty(type=MOCAP_PG_sequence)
    body: PointerProperty(type=MOCAP_PG_body)
    track: PointerProperty(type=MOCAP_PG_track)
    fit: PointerProperty(type=MOCAP_PG_fit)
    export: PointerProperty(type=MOCAP_PG_export)


classes = (
    MOCAP_PG_sequence,
    MOCAP_PG_body,
    MOCAP_PG_track,
    MOCAP_PG_fit,
    MOCAP_PG_export,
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
