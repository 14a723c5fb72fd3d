"""scene.collection: one "Metaball Mocap" collection with a child per kind; replacing a
result removes exactly the add-on's objects and the data-blocks only they used."""

import numpy as np
import pytest

pytestmark = pytest.mark.blender


def test_collections_are_found_by_tag_not_name(blender):
    bpy = blender
    from metaball_mocap.scene import collection

    scene = bpy.context.scene
    assert collection.root_collection(create=False) is None
    decoy = bpy.data.collections.new("Mocap Cameras")     # a user's collection with our name
    scene.collection.children.link(decoy)
    cams = collection.kind_collection("cameras")
    root = collection.root_collection()
    assert root.name == "Metaball Mocap" and cams != decoy and cams.name != "Mocap Cameras"
    assert cams.name in root.children and root.name in scene.collection.children
    assert collection.kind_collection("cameras") == cams
    assert collection.root_collection() == root and len(bpy.data.collections) == 3


def test_clear_kind_removes_objects_and_their_data_only(blender):
    bpy = blender
    from metaball_mocap.scene import animation, collection

    # The user's things, one of which shares nothing with ours.
    user_mesh = bpy.data.meshes.new("UserMesh")
    user = bpy.data.objects.new("User", user_mesh)
    bpy.context.scene.collection.objects.link(user)
    user_action = animation.new_action("UserAction")
    animation.write_channels(user, user_action, {("location", 0): [0.0, 1.0]}, [1, 2])

    arm = collection.new_object("Skeleton", bpy.data.armatures.new("Skeleton"), "armature")
    animation.write_channels(arm, animation.new_action("Take"), {("location", 0): [0.0, 1.0]}, [1, 2])
    body = collection.new_object("Body", bpy.data.metaballs.new("Body"), "body")
    shared = collection.new_object("Shared", bpy.data.meshes.new("SharedMesh"), "body")
    adopted = collection.new_object("Adopted", bpy.data.meshes.new("AdoptedMesh"), "body")
    bpy.context.scene.collection.objects.link(adopted)            # the user linked it elsewhere too
    user_copy = bpy.data.objects.new("UserCopy", shared.data)     # the user reuses our mesh
    bpy.context.scene.collection.objects.link(user_copy)
    assert collection.is_owned(body) and not collection.is_owned(user)

    assert collection.clear_kind("body") == 2
    assert "Body" not in bpy.data.objects and "Body" not in bpy.data.metaballs
    assert "Shared" not in bpy.data.objects and "SharedMesh" in bpy.data.meshes   # still used by the user
    assert "Adopted" in bpy.data.objects and not collection.is_owned(bpy.data.objects["Adopted"])
    assert "Skeleton" in bpy.data.objects                        # other kinds untouched

    collection.clear_all()
    assert sorted(o.name for o in bpy.data.objects) == ["Adopted", "User", "UserCopy"]
    assert sorted(a.name for a in bpy.data.actions) == ["UserAction"]
    assert "Skeleton" not in bpy.data.armatures
    assert collection.root_collection(create=False) is None
    assert len(bpy.data.collections) == 0


def test_replace_object_keeps_the_name(blender):
    bpy = blender
    from metaball_mocap.scene import collection

    for i in range(3):
        mesh = bpy.data.meshes.new("tmp")
        mesh.from_pydata([(0.0, 0.0, float(i))], [], [])
        obj = collection.replace_object("Points", mesh, "points")
    assert obj.name == "Points" and obj.data.name == "Points"
    assert len(bpy.data.objects) == 1 and len(bpy.data.meshes) == 1
    co = np.empty(3)
    obj.data.vertices.foreach_get("co", co)
    assert co[2] == 2.0
