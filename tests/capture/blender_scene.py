"""A rendered test scene with known geometry (bpy + Cycles), and Blender -> OpenCV cameras.

A figure of capsules and a sphere stands on a textured floor (z = 0) in front of a textured
wall (y = WALL_Y); every material is a high-contrast procedural emission texture, so Cycles
renders it noise-free with a few samples and stereo has texture everywhere.  World frame:
Blender's (Z up), metres.  Imported only by the blender-marked tests.
"""

import numpy as np

WALL_Y = 3.0
# (start, end, radius) capsules and (centre, centre, radius) spheres: the subject's true surface.
SUBJECT = [
    ((0.0, 0.0, 0.55), (0.0, 0.0, 1.2), 0.2),        # torso
    ((0.0, 0.0, 1.58), (0.0, 0.0, 1.58), 0.13),      # head
    ((-0.11, 0.0, 0.08), (-0.11, 0.0, 0.5), 0.08),   # legs, standing on the floor
    ((0.11, 0.0, 0.08), (0.11, 0.0, 0.5), 0.08),
    ((-0.26, 0.02, 1.3), (-0.5, -0.2, 0.8), 0.06),   # arms
    ((0.26, 0.02, 1.3), (0.5, 0.1, 0.85), 0.06),
]


def surface_distance(points, signed=False, offset=(0, 0, 0)):
    """Distance of points (N, 3) to the subject's surface (union of capsules; exact outside,
    negative inside when `signed`), the subject moved by `offset`."""
    points = np.asarray(points, float) - offset
    best = np.full(len(points), np.inf)
    for a, b, r in SUBJECT:
        a, b = np.array(a), np.array(b)
        ab = b - a
        s = np.clip((points - a) @ ab / max(ab @ ab, 1e-12), 0, 1) if ab @ ab > 0 else np.zeros(len(points))
        d = np.linalg.norm(points - (a + s[:, None] * ab), axis=1) - r
        best = np.minimum(best, d)
    return best if signed else np.abs(best)


def _material(bpy, name, scale, colour_a, colour_b, detail=8.0):
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:         # Blender < 5 (use_nodes is deprecated in 5.0)
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    coords = nodes.new("ShaderNodeTexCoord")
    noise = nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = scale
    noise.inputs["Detail"].default_value = detail
    ramp = nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.elements[0].position = 0.42
    ramp.color_ramp.elements[0].color = (*colour_a, 1.0)
    ramp.color_ramp.elements[1].position = 0.58
    ramp.color_ramp.elements[1].color = (*colour_b, 1.0)
    emission = nodes.new("ShaderNodeEmission")
    out = nodes.new("ShaderNodeOutputMaterial")
    links.new(coords.outputs["Object"], noise.inputs["Vector"])
    links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
    links.new(ramp.outputs["Color"], emission.inputs["Color"])
    links.new(emission.outputs["Emission"], out.inputs["Surface"])
    return mat


def _capsule(bpy, a, b, r, material):
    a, b = np.array(a), np.array(b)
    length = float(np.linalg.norm(b - a))
    bpy.ops.mesh.primitive_uv_sphere_add(segments=64, ring_count=33, radius=r)
    obj = bpy.context.active_object
    co = np.zeros(len(obj.data.vertices) * 3)
    obj.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    co[:, 2] += np.sign(co[:, 2]) * length / 2          # a sphere cut at the equator: a capsule
    obj.data.vertices.foreach_set("co", co.ravel())
    obj.data.update()
    axis = (b - a) / length if length > 0 else np.array([0, 0, 1.0])
    from mathutils import Vector
    obj.rotation_mode = "QUATERNION"
    obj.rotation_quaternion = Vector((0, 0, 1)).rotation_difference(Vector(axis))
    obj.location = tuple((a + b) / 2)
    obj.data.materials.append(material)
    return obj


def build(bpy, width=480, height=360, baseline=0.5, distance=3.0, samples=16, subject=True):
    """Reset Blender and build the scene; returns the two camera objects (left, right).

    The subject's parts are parented to an empty, ``bpy.data.objects["subject"]``: move it to
    move the figure."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.cycles.max_bounces = 0
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.view_settings.view_transform = "Standard"
    scene.render.film_transparent = False
    world = bpy.data.worlds.new("world")
    world.color = (0, 0, 0)
    scene.world = world

    floor_mat = _material(bpy, "floor", 6.0, (0.1, 0.25, 0.1), (0.9, 0.85, 0.6))
    wall_mat = _material(bpy, "wall", 5.0, (0.15, 0.1, 0.3), (0.8, 0.8, 0.9))
    body_mat = _material(bpy, "body", 14.0, (0.6, 0.1, 0.05), (1.0, 0.8, 0.5))
    bpy.ops.mesh.primitive_plane_add(size=10, location=(0, 0, 0))
    bpy.context.active_object.data.materials.append(floor_mat)
    bpy.ops.mesh.primitive_plane_add(size=10, location=(0, WALL_Y, 2.5), rotation=(np.pi / 2, 0, 0))
    bpy.context.active_object.data.materials.append(wall_mat)
    if subject:
        root = bpy.data.objects.new("subject", None)
        scene.collection.objects.link(root)
        for a, b, r in SUBJECT:
            _capsule(bpy, a, b, r, body_mat).parent = root

    cameras = []
    for name, x, yaw in (("left", -baseline / 2, -3.0), ("right", baseline / 2, 3.0)):
        data = bpy.data.cameras.new(name)
        data.lens, data.sensor_width, data.sensor_fit = 30.0, 36.0, "HORIZONTAL"
        data.shift_x, data.shift_y = 0.01, -0.02
        cam = bpy.data.objects.new(name, data)
        scene.collection.objects.link(cam)
        cam.location = (x, -distance, 1.1)
        cam.rotation_euler = (np.radians(90 - 6), 0, np.radians(-yaw))   # look along +y, 6 deg down
        cameras.append(cam)
    return cameras


def render(bpy, camera, path):
    scene = bpy.context.scene
    scene.camera = camera
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)


def opencv_camera(camera, scene):
    """Blender camera object -> (K, R, t, (w, h)) in OpenCV's convention (world -> camera).

    Blender cameras look down -Z with +Y up; OpenCV's look down +Z with +Y down, so the
    camera-to-world rotation gains a diag(1, -1, -1).  Pixel centres are at integer
    coordinates in OpenCV, at +0.5 in Blender: cx = w/2 - 0.5 - shift_x * w.
    """
    w = scene.render.resolution_x * scene.render.resolution_percentage // 100
    h = scene.render.resolution_y * scene.render.resolution_percentage // 100
    data = camera.data
    sensor = data.sensor_width if data.sensor_fit != "VERTICAL" else data.sensor_height
    size = w if data.sensor_fit != "VERTICAL" else h
    f = data.lens / sensor * size
    K = np.array([[f, 0, w / 2 - 0.5 - data.shift_x * max(w, h)],
                  [0, f, h / 2 - 0.5 + data.shift_y * max(w, h)],
                  [0, 0, 1]])
    M = np.array(camera.matrix_world)
    R_c2w = M[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    R = R_c2w.T
    t = -R @ M[:3, 3]
    return K, R, t, (w, h)


def surface_normal(points, offset=(0, 0, 0)):
    """Outward unit normal of the closest primitive of the subject (moved by `offset`) at points (N, 3)."""
    points = np.asarray(points, float) - offset
    best = np.full(len(points), np.inf)
    normal = np.zeros_like(points)
    for a, b, r in SUBJECT:
        a, b = np.array(a), np.array(b)
        ab = b - a
        s = np.clip((points - a) @ ab / (ab @ ab), 0, 1) if ab @ ab > 0 else np.zeros(len(points))
        offset = points - (a + s[:, None] * ab)
        length = np.linalg.norm(offset, axis=1)
        closer = length - r < best
        best[closer] = length[closer] - r
        normal[closer] = offset[closer] / length[closer, None]
    return normal
