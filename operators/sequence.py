"""`mocap.import_sequence`: cameras, backgrounds, the point preview, frame range and fps.

Frame mapping: sequence frame index i (0-based) is scene frame i + 1 (scene.build.FRAME_OFFSET);
the scene's range becomes 1..n_frames.
"""

import os

import bpy
from bpy.props import StringProperty

from .common import MocapError, fail

POINTS_NAME = "Mocap Points"


class ObservationSource:
    """Point-preview source: scene frame -> (points, colours) of that frame's capture
    observations, computed (or loaded from the observation cache) when first shown."""

    def __init__(self, seq, keep=32):
        self.seq = seq
        self.keep = keep
        self.cache = {}

    def __call__(self, frame):
        from ..capture import observations
        from ..scene.build import sequence_index

        i = sequence_index(frame)
        if not 0 <= i < self.seq.n_frames:
            return None
        if i not in self.cache:
            obs = observations.frame_observations(self.seq, i)
            if len(self.cache) >= self.keep:
                self.cache.pop(next(iter(self.cache)))
            self.cache[i] = (obs.points, obs.colours / 255.0)
        return self.cache[i]


def backgrounds_of(seq):
    out = {}
    for cam in seq.cameras:
        if cam in seq.videos:
            out[cam] = seq.videos[cam]
        elif seq.images.get(cam):
            out[cam] = os.path.dirname(seq.images[cam][0])
    return out


class MOCAP_OT_import_sequence(bpy.types.Operator):
    """Read a calibrated sequence folder: cameras with their footage as background, a preview
    of each frame's 3-D points, the scene's frame range (frame i -> scene frame i + 1) and fps"""

    bl_idname = "mocap.import_sequence"
    bl_label = "Import Sequence"
    bl_options = {'REGISTER', 'UNDO'}

    directory: StringProperty(name="Sequence", subtype='DIR_PATH',
                              description="Folder with calibration.toml and images/ or videos/")
    show_points: bpy.props.BoolProperty(name="Show Points", default=True,
                                        description="Preview each frame's 3-D points")

    def invoke(self, context, event):
        if not self.directory:
            self.directory = context.scene.mocap.sequence.directory
        if self.directory:
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        from ..scene import build, cameras, collection, points

        scene = context.scene
        directory = self.directory or scene.mocap.sequence.directory
        try:
            from .common import open_sequence

            seq = open_sequence(directory)
            collection.clear_kind("cameras", scene)
            for obj in collection.objects_of("points", scene):
                points.remove_points(obj)
            scene.frame_start = build.scene_frame(0)
            scene.frame_end = build.scene_frame(seq.n_frames - 1)
            fps = float(seq.fps or 25.0)
            scene.render.fps = max(1, int(round(fps)))
            scene.render.fps_base = scene.render.fps / fps
            cameras.cameras_from_rig(seq.rig, scene=scene, backgrounds=backgrounds_of(seq))
            scene.frame_set(scene.frame_start)
            if self.show_points:
                points.show_points(POINTS_NAME, ObservationSource(seq), scene=scene)
        except MocapError as err:
            return fail(self, err)
        s = scene.mocap.sequence
        s.directory = directory
        s.loaded, s.n_frames, s.n_cameras, s.fps = True, seq.n_frames, len(seq.cameras), fps
        self.report({'INFO'}, f"{seq.path}: {seq.n_frames} frames, {len(seq.cameras)} cameras, {fps:g} fps")
        return {'FINISHED'}


classes = (
    MOCAP_OT_import_sequence,
)


# registered in order, unregistered in reverse
register, unregister = bpy.utils.register_classes_factory(classes)
