"""The sidebar panels draw in every workflow state, with real properties and operators
(a recording stand-in for `layout` checks every prop / operator name they use)."""

import pytest

pytestmark = pytest.mark.blender


class _Layout:
    """Stand-in for UILayout: sub-layouts, and checks of prop() / operator() arguments."""

    def __init__(self, bpy, log):
        self._bpy, self._log = bpy, log
        self.enabled = True

    def _sub(self, *args, **kwargs):
        return _Layout(self._bpy, self._log)

    row = column = box = split = _sub

    def template_list(self, list_type, list_id, data, prop, active_data, active_prop, **kwargs):
        assert prop in data.bl_rna.properties and active_prop in active_data.bl_rna.properties
        self._log.append(("list", list_type))

    def label(self, text="", **kwargs):
        self._log.append(("label", text))

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, name
        self._log.append(("prop", name))

    def operator(self, idname, **kwargs):
        module, name = idname.split(".")
        op = getattr(getattr(self._bpy.ops, module), name)
        props = op.get_rna_type().properties
        self._log.append(("operator", idname, self.enabled))
        return _OperatorProps(props)


class _OperatorProps:
    def __init__(self, props):
        object.__setattr__(self, "_props", props)

    def __setattr__(self, name, value):
        assert name in self._props, name


def _draw_all(bpy):
    import metaball_mocap.ui.panels as panels

    log = []
    for cls in panels.classes:
        layout = _Layout(bpy, log)
        cls.draw(type("P", (), {"layout": layout})(), bpy.context)
    return log


def _enabled(log, idname):
    return [e for kind, *rest in log if kind == "operator" for name, e in [rest] if name == idname]


def test_panels_follow_the_workflow(blender, tmp_path):
    bpy = blender
    log = _draw_all(bpy)
    assert _enabled(log, "mocap.import_sequence") == [False]          # no folder yet
    assert _enabled(log, "mocap.track") == [False]
    assert _enabled(log, "mocap.fit") == [False]
    assert _enabled(log, "mocap.export") == [False]
    assert _enabled(log, "mocap.create_body") == [True]               # a rest-pose body needs nothing
    assert _enabled(log, "mocap.build_skin") == [False]               # no body yet
    assert _enabled(log, "mocap.retarget") == [False]
    assert bpy.ops.mocap.create_body(model='SIMPLE') == {'FINISHED'}
    bpy.context.scene.mocap.sequence.directory = str(tmp_path)
    log = _draw_all(bpy)
    assert _enabled(log, "mocap.import_sequence") == [True]
    assert _enabled(log, "mocap.track") == [False]                    # not imported yet
    assert _enabled(log, "mocap.build_skin") == [True]                # Skin: the body exists
    assert _enabled(log, "mocap.retarget") == [False]                 # Retarget: no target chosen


def test_panels_show_status_once_tracked(blender):
    import numpy as np

    from metaball_mocap.operators.common import armature_of
    from metaball_mocap.scene import build

    bpy = blender
    scene = bpy.context.scene
    assert bpy.ops.mocap.create_body(model='SIMPLE') == {'FINISHED'}
    arm = armature_of(scene)
    model, x = build.armature_model(arm)
    scene.mocap.sequence.directory, scene.mocap.sequence.loaded = "/nowhere", True
    build.write_states(arm, model, [1, 2], [x, x])
    build.store_states(arm, model, [0, 1], [x, x], level="tracking", statuses=["tracked", "lost"],
                       distances=[0.01, np.inf], held=[["l_elbow.rz", "l_wrist.ry"], []])
    # the DoFs no observation saw, for the fit (its unseen parts take no silhouette rays)
    assert build.stored_held(arm) == [["l_elbow.rz", "l_wrist.ry"], []]
    t = scene.mocap.track
    t.frames_tracked, t.frames_lost, t.last_residual = 1, 1, 0.0123
    log = _draw_all(bpy)
    for idname in ("mocap.track", "mocap.fit", "mocap.export"):
        assert _enabled(log, idname) == [True], idname
    labels = " | ".join(t for kind, t, *_ in log if kind == "label")
    assert "2 frames: 1 tracked, 0 recovered, 1 lost" in labels and "12.3 mm" in labels
