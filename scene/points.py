"""A preview of per-frame 3-D points that follows the scene's current frame.

`show_points(name, source)` makes a mesh object (in the add-on's "points" collection)
whose vertices are replaced by frame ``f``'s points whenever the frame changes.  `source`
is a mapping or a callable ``frame -> points`` where points is an (N, 3) array, or a pair
``(points, colours)`` / a dict ``{"points": ..., "colors": ...}`` with (N, 3) or (N, 4)
colours in 0..1 written as the colour attribute ``"Col"`` (FLOAT_COLOR, per point).  A frame
the source lacks (KeyError/IndexError, or None) shows no points.

The mesh has only vertices; a geometry-nodes modifier ("Mesh to Points" + a material
that reads ``"Col"``) draws them as a point cloud of radius `radius`, in the viewport and
in renders.

Frame following: one handler, ``bpy.app.handlers.frame_change_pre`` (persistent), writes
the mesh *before* the depsgraph is evaluated for the new frame, so viewport, renders and
``frame_set`` all see the same frame's points (``frame_change_post`` would run after
evaluation and be one frame late in renders).  Sources are Python objects: they live for
the session only (a ``load_pre`` handler forgets them); after re-opening a file the object
keeps the last points written until `show_points` is called again.

Registration: ``register()`` installs the handlers, ``unregister()`` removes them (and
any stale copy left by a module reload) and forgets every source; both are idempotent.
`show_points` registers lazily, so the add-on's ``unregister()`` must call
``scene.unregister()`` (= this module's) to leave no handler behind.
"""

from collections.abc import Mapping

import bpy
import numpy as np
from bpy.app.handlers import persistent

from ..errors import InputError
from . import collection

COLOR_ATTRIBUTE = "Col"
NODE_GROUP_NAME = "Mocap Point Display"
MATERIAL_NAME = "Mocap Points"

#: session_uid of the preview object -> source.
_SOURCES = {}


# --------------------------------------------------------------------------- mesh writing


def _points_and_colours(value):
    """Normalise a source value to ((N, 3) float32 points, (N, 4) float32 colours or None)."""
    if value is None:
        return np.zeros((0, 3), np.float32), None
    colours = None
    if isinstance(value, Mapping):
        points, colours = value.get("points"), value.get("colors", value.get("colours"))
    elif isinstance(value, (tuple, list)) and len(value) == 2 and np.ndim(value[0]) == 2:
        points, colours = value
    else:
        points = value
    points = np.asarray(points if points is not None else np.zeros((0, 3)), dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must be an (N, 3) array, got shape {points.shape}")
    if colours is not None:
        colours = np.asarray(colours, dtype=np.float32)
        if colours.shape not in ((len(points), 3), (len(points), 4)):
            raise InputError(f"colours must be ({len(points)}, 3) or ({len(points)}, 4), got {colours.shape}")
        if colours.shape[1] == 3:
            colours = np.column_stack([colours, np.ones(len(colours), np.float32)])
        colours = np.clip(colours, 0.0, 1.0)
    return points, colours


def write_points(mesh, points, colours=None):
    """Replace `mesh`'s geometry by loose vertices at `points` (bulk ``foreach_set``), with
    optional per-point colours in the ``"Col"`` colour attribute."""
    points, colours = _points_and_colours((points, colours) if colours is not None else points)
    mesh.clear_geometry()
    mesh.vertices.add(len(points))
    mesh.vertices.foreach_set("co", points.ravel())
    if colours is not None:
        attr = mesh.color_attributes.get(COLOR_ATTRIBUTE)
        if attr is None or attr.domain != 'POINT' or attr.data_type != 'FLOAT_COLOR':
            if attr is not None:
                mesh.color_attributes.remove(attr)
            attr = mesh.color_attributes.new(COLOR_ATTRIBUTE, 'FLOAT_COLOR', 'POINT')
        attr.data.foreach_set("color", colours.ravel())
        mesh.color_attributes.active_color = attr
    mesh.update()
    return len(points)


def _fetch(source, frame):
    try:
        return source(frame) if callable(source) else source[frame]
    except (KeyError, IndexError):
        return None


def update_points(obj, frame=None):
    """Write `obj`'s source's points for `frame` (default: the current frame); returns N."""
    source = _SOURCES.get(obj.session_uid)
    if source is None:
        return 0
    frame = bpy.context.scene.frame_current if frame is None else int(frame)
    points, colours = _points_and_colours(_fetch(source, frame))
    return write_points(obj.data, points, colours)


# --------------------------------------------------------------------------- display


def _display_material():
    mat = bpy.data.materials.get(MATERIAL_NAME)
    if mat is not None and mat.get(collection.TAG):
        return mat
    mat = bpy.data.materials.new(MATERIAL_NAME)
    mat[collection.TAG] = "points"
    if bpy.app.version < (5, 0, 0):      # 5.0 materials always use nodes (use_nodes is deprecated)
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = next(n for n in nodes if n.type == 'BSDF_PRINCIPLED')
    attr = nodes.new("ShaderNodeAttribute")
    attr.attribute_name = COLOR_ATTRIBUTE
    attr.attribute_type = 'GEOMETRY'
    links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def _display_node_group():
    """Geometry nodes: mesh vertices -> point cloud of radius "Radius" with the points material."""
    group = bpy.data.node_groups.get(NODE_GROUP_NAME)
    if group is not None and group.get(collection.TAG):
        return group
    group = bpy.data.node_groups.new(NODE_GROUP_NAME, "GeometryNodeTree")
    group[collection.TAG] = "points"
    group.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
    radius = group.interface.new_socket("Radius", in_out='INPUT', socket_type='NodeSocketFloat')
    radius.default_value, radius.min_value = 0.005, 0.0
    group.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
    nodes, links = group.nodes, group.links
    source = nodes.new("NodeGroupInput")
    to_points = nodes.new("GeometryNodeMeshToPoints")
    set_mat = nodes.new("GeometryNodeSetMaterial")
    set_mat.inputs["Material"].default_value = _display_material()
    out = nodes.new("NodeGroupOutput")
    links.new(source.outputs[0], to_points.inputs["Mesh"])
    links.new(source.outputs[1], to_points.inputs["Radius"])
    links.new(to_points.outputs["Points"], set_mat.inputs["Geometry"])
    links.new(set_mat.outputs["Geometry"], out.inputs[0])
    return group


def _add_display(obj, radius):
    mod = obj.modifiers.new("Mocap Points", 'NODES')
    mod.node_group = _display_node_group()
    identifier = mod.node_group.interface.items_tree["Radius"].identifier
    mod[identifier] = float(radius)
    return mod


# --------------------------------------------------------------------------- public API


def show_points(name, source, *, scene=None, radius=0.005, display=True):
    """A preview object called `name` showing `source`'s points at the current frame and
    following frame changes; replaces the add-on's previous object of that name.

    `source`: mapping or callable ``frame -> points | (points, colours) | dict`` (see the
    module docstring).  `display`: add the point-cloud modifier (else bare vertices).
    Returns the object.
    """
    if not (callable(source) or isinstance(source, Mapping) or hasattr(source, "__getitem__")):
        raise InputError(f"show_points: source of {name!r} must be a mapping or a callable")
    scene = scene if scene is not None else bpy.context.scene
    for old in collection.objects_of("points", scene):
        if old.name == name:
            _SOURCES.pop(old.session_uid, None)
    obj = collection.replace_object(name, bpy.data.meshes.new(name), "points", scene)
    if display:
        _add_display(obj, radius)
    _SOURCES[obj.session_uid] = source
    try:
        update_points(obj, scene.frame_current)
    except Exception:
        remove_points(obj)
        raise
    register()
    return obj


def remove_points(obj):
    """Stop `obj` following the frame and remove it (and its mesh)."""
    _SOURCES.pop(obj.session_uid, None)
    collection.remove_objects([obj])


def is_following(obj):
    """True when `obj` has a live source."""
    return obj.session_uid in _SOURCES


@persistent
def _metaball_mocap_points_frame_change(scene, depsgraph=None):
    """frame_change_pre: refresh every preview object of `scene` with a source."""
    if not _SOURCES:
        return
    frame = scene.frame_current
    for obj in scene.objects:
        source = _SOURCES.get(obj.session_uid)
        if source is None or obj.type != 'MESH':
            continue
        try:
            points, colours = _points_and_colours(_fetch(source, frame))
        except Exception as err:        # a broken source must not fail every frame change
            print(f"Metaball Mocap: point preview {obj.name!r} stopped at frame {frame}: {err}")
            _SOURCES.pop(obj.session_uid, None)
            continue
        write_points(obj.data, points, colours)


@persistent
def _metaball_mocap_points_load_pre(*_args):
    """load_pre: sources belong to the file being closed."""
    _SOURCES.clear()


_HANDLERS = (
    (bpy.app.handlers.frame_change_pre, _metaball_mocap_points_frame_change),
    (bpy.app.handlers.load_pre, _metaball_mocap_points_load_pre),
)


def _remove_handler(handlers, func):
    """Remove `func` and any stale copy of it (same name and module, e.g. after a reload)."""
    for h in list(handlers):
        if h is func or (getattr(h, "__name__", None) == func.__name__ and
                         getattr(h, "__module__", None) == func.__module__):
            handlers.remove(h)


def register():
    """Install the frame-change and load handlers (idempotent)."""
    for handlers, func in _HANDLERS:
        _remove_handler(handlers, func)
        handlers.append(func)


def unregister():
    """Remove the handlers and forget every source (idempotent)."""
    for handlers, func in _HANDLERS:
        _remove_handler(handlers, func)
    _SOURCES.clear()
