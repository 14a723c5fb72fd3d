"""The add-on's collection: everything Metaball Mocap creates lives under one collection.

``"Metaball Mocap"`` (linked to the scene's master collection) holds one child collection
per kind (``KINDS``: cameras, points, armature, body, ...).  Collections are found by a
custom property tag (``collection["metaball_mocap"] = kind``), not by name, so a user
collection that happens to be called "Cameras" is never used or removed.

`clear_kind` / `replace_object` remove a previous result cleanly: the objects of the
add-on's collection and the data-blocks only they used (meshes, armatures, metaballs,
cameras, point clouds, actions, images, movie clips), and nothing outside it.
"""

import bpy

ROOT_NAME = "Metaball Mocap"
TAG = "metaball_mocap"
ROOT_KIND = "root"
#: Child collection kind -> display name.
KINDS = {
    "cameras": "Mocap Cameras",
    "points": "Mocap Points",
    "armature": "Mocap Armature",
    "body": "Mocap Body",
    "export": "Mocap Export",
}


def _scene(scene):
    return scene if scene is not None else bpy.context.scene


def _tagged(collections, kind):
    for coll in collections:
        if coll.get(TAG) == kind:
            return coll
    return None


def root_collection(scene=None, create=True):
    """The "Metaball Mocap" collection of `scene` (created and linked when `create`)."""
    scene = _scene(scene)
    coll = _tagged(scene.collection.children, ROOT_KIND)
    if coll is None and create:
        coll = bpy.data.collections.new(ROOT_NAME)
        coll[TAG] = ROOT_KIND
        scene.collection.children.link(coll)
    return coll


def kind_collection(kind, scene=None, create=True):
    """The child collection for `kind` (a key of `KINDS`, or any other short word)."""
    root = root_collection(scene, create)
    if root is None:
        return None
    coll = _tagged(root.children, kind)
    if coll is None and create:
        coll = bpy.data.collections.new(KINDS.get(kind, f"Mocap {kind.title()}"))
        coll[TAG] = kind
        root.children.link(coll)
    return coll


def link_object(obj, kind, scene=None):
    """Put `obj` in the `kind` collection (and only there); returns `obj`."""
    coll = kind_collection(kind, scene)
    for other in list(obj.users_collection):
        if other != coll:
            other.objects.unlink(obj)
    if obj.name not in coll.objects:
        coll.objects.link(obj)
    obj[TAG] = kind
    return obj


def new_object(name, data, kind, scene=None):
    """A new object called `name` with `data` (None for an empty), in the `kind` collection."""
    obj = bpy.data.objects.new(name, data)
    return link_object(obj, kind, scene)


def owned_collections(scene=None):
    """The add-on's collections of `scene`, root last ([] when it has none)."""
    root = root_collection(scene, create=False)
    if root is None:
        return []
    return list(root.children_recursive) + [root]


def is_owned(obj, scene=None):
    """True when `obj` is in one of the add-on's collections of `scene`."""
    owned = set(owned_collections(scene))
    return any(coll in owned for coll in obj.users_collection)


def objects_of(kind, scene=None):
    """Objects of the `kind` collection (all of the add-on's objects when kind is None)."""
    if kind is None:
        root = root_collection(scene, create=False)
        return list(root.all_objects) if root is not None else []
    coll = kind_collection(kind, scene, create=False)
    return list(coll.all_objects) if coll is not None else []


def _data_blocks_of(obj):
    """Data-blocks `obj` brings with it: its data, actions, background images/clips, and
    the add-on's (tagged) node groups and materials of its modifiers."""
    blocks = []
    if obj.data is not None:
        blocks.append(obj.data)
    for owner in (obj, obj.data):
        anim = getattr(owner, "animation_data", None)
        if anim is not None and anim.action is not None:
            blocks.append(anim.action)
    for mod in obj.modifiers:
        group = getattr(mod, "node_group", None)
        if group is not None and group.get(TAG):
            blocks.append(group)
            for node in group.nodes:       # e.g. the points' material in a Set Material node
                mat = getattr(node.inputs.get("Material"), "default_value", None) if node.inputs else None
                if mat is not None and mat.get(TAG):
                    blocks.append(mat)
    if obj.type == 'CAMERA':
        for bg in obj.data.background_images:
            for block in (bg.image, bg.clip):
                if block is not None:
                    blocks.append(block)
    return blocks


#: ID type -> bpy.data collection, for the data-blocks the add-on may remove.
_POOLS = {
    "MESH": "meshes", "ARMATURE": "armatures", "META": "metaballs", "CAMERA": "cameras",
    "POINTCLOUD": "pointclouds", "CURVES": "hair_curves", "CURVE": "curves", "ACTION": "actions",
    "IMAGE": "images", "MOVIECLIP": "movieclips", "NODETREE": "node_groups", "MATERIAL": "materials",
}


def _pool_of(block):
    """The bpy.data collection holding `block` (None for types the add-on never removes)."""
    attr = _POOLS.get(getattr(block, "id_type", None))
    return getattr(bpy.data, attr, None) if attr else None


def _remove_if_unused(block):
    """Remove `block` from bpy.data when nothing (but a fake user) uses it any more."""
    try:
        pool = _pool_of(block)
        if pool is None or block.users > (1 if block.use_fake_user else 0):
            return False
    except ReferenceError:          # already removed
        return False
    pool.remove(block)
    return True


def remove_objects(objects, scene=None):
    """Remove the add-on's `objects` and the data-blocks only they used.

    An object also linked to a collection outside the add-on's is only unlinked from the
    add-on's collections (the user adopted it).  Returns the number of objects removed.
    """
    owned = set(owned_collections(scene))
    removed = 0
    blocks = []
    for obj in list(objects):
        outside = [c for c in obj.users_collection if c not in owned]
        if outside:
            for coll in obj.users_collection:
                if coll in owned:
                    coll.objects.unlink(obj)
            continue
        blocks.extend(_data_blocks_of(obj))
        bpy.data.objects.remove(obj, do_unlink=True)
        removed += 1
    # Data-blocks in dependency order (data, actions, node groups, materials), each once
    # (deduplicated while they all still exist): remove the ones nothing uses any more.
    unique = {}
    for block in blocks:
        unique.setdefault(block.as_pointer(), block)
    for block in unique.values():
        materials = list(getattr(block, "materials", None) or [])
        if _remove_if_unused(block):
            for mat in materials:
                if mat is not None and mat.get(TAG):
                    _remove_if_unused(mat)
    return removed


def clear_kind(kind, scene=None):
    """Remove every object of the `kind` collection (see `remove_objects`); returns the count."""
    return remove_objects(objects_of(kind, scene), scene)


def clear_all(scene=None):
    """Remove everything the add-on created in `scene`, including its collections."""
    count = remove_objects(objects_of(None, scene), scene)
    for coll in owned_collections(scene):
        if not coll.all_objects:
            bpy.data.collections.remove(coll)
    return count


def replace_object(name, data, kind, scene=None):
    """Remove the add-on's previous object called `name` in `kind` (and its data), then
    create a fresh one with `data`; names stay stable across re-runs."""
    old = [obj for obj in objects_of(kind, scene) if obj.name == name]
    remove_objects(old, scene)
    if data is not None and data.name != name:
        pool = _pool_of(data)
        if pool is None or name not in pool:
            data.name = name
    return new_object(name, data, kind, scene)

