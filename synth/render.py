"""Headless bpy + Cycles (CPU) renderer of the body's skin in a cluttered, textured room.

Scene (world frame = the body model's: metres, +Z up, floor z = 0): a textured floor,
a back wall and two side walls, a few boxes and cylinders as furniture, a sun and an area
light.  The subject is the exact skin f = 0.5 of the model (synth/isosurface.py) re-meshed
every frame, with a cloth-like procedural texture (noise + voronoi + checker) in rest-pose
coordinates of the dominant bone (so it mostly follows the body; it may "swim" a little
near part boundaries), coloured per body part (shirt, trousers, skin, shoes).

Cameras: a converging stereo pair ("left", "right", baseline apart, at `distance` in front
of the subject (-Y), 1.2 m high, both looking at a point 1 m high above the origin) and an
optional third camera ("side", `side_angle` to the subject's left).  `opencv_camera` gives
each camera's exact OpenCV model (K, R, t; no distortion).

Per camera and frame `render_frame` writes the image (Cycles, `samples`), and from a second,
cheap pass (one sample, point-sampled pixels, every material overridden by an emission of
(view z depth, object index, 0) saved as float EXR) the subject mask (object index 1) and
the depth along the optical axis (uint16 millimetres, 0 = no surface).
"""

import math
import os
import tempfile
import time

import bpy
import numpy as np
from mathutils import Matrix

from ..solver.state import StateLayout
from .isosurface import skin_mesh

CV_TO_BLENDER = np.diag([1.0, -1.0, -1.0])
SUBJECT_INDEX = 1
OTHER_INDEX = 2             # the second person (ring4 rig): in the images, not in the masks
BOUNCES = 0
SENSOR_MM = 36.0
LENS_MM = 40.0
CAMERA_HEIGHT = 1.2
LOOK_AT = (0.0, 0.0, 0.95)

# part name prefix -> clothing colour (linear RGB)
CLOTHES = {"pelvis": (0.10, 0.14, 0.35), "torso": (0.55, 0.12, 0.10), "head": (0.75, 0.52, 0.40),
           "upper_arm": (0.55, 0.12, 0.10), "lower_arm": (0.72, 0.48, 0.36), "hand": (0.75, 0.52, 0.40),
           "thigh": (0.10, 0.14, 0.35), "shin": (0.10, 0.14, 0.35), "foot": (0.08, 0.06, 0.05)}


# the second person's clothes: green top, light grey trousers, white shoes, darker skin
CLOTHES_OTHER = {"pelvis": (0.45, 0.45, 0.42), "torso": (0.12, 0.40, 0.15), "head": (0.38, 0.24, 0.16),
                 "upper_arm": (0.12, 0.40, 0.15), "lower_arm": (0.12, 0.40, 0.15), "hand": (0.38, 0.24, 0.16),
                 "thigh": (0.45, 0.45, 0.42), "shin": (0.45, 0.45, 0.42), "foot": (0.8, 0.8, 0.8)}


def part_colours(model, clothes=None):
    """Colour [n_parts, 3] of each body part."""
    clothes = CLOTHES if clothes is None else clothes
    out = []
    for name in model.part_names:
        key = name[2:] if name[:2] in ("l_", "r_") else name
        out.append(clothes.get(key, (0.5, 0.5, 0.5)))
    return np.array(out)


# ----------------------------------------------------------------------------- cameras


def look_at_rotation(center, target, up=(0.0, 0.0, 1.0)):
    """OpenCV world -> camera rotation of a camera at `center` looking at `target`."""
    z = np.asarray(target, float) - np.asarray(center, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.vstack([x, y, z])


def rig_layout(n_cameras=2, baseline=0.4, distance=3.5, height=CAMERA_HEIGHT, side_angle=40.0,
               look_at=LOOK_AT):
    """[(name, centre, R)] of the cameras (OpenCV R, world -> camera)."""
    target = np.asarray(look_at, float)
    cams = []
    for name, dx in (("left", -baseline / 2), ("right", baseline / 2)):
        c = np.array([dx, -distance, height])
        cams.append((name, c, look_at_rotation(c, target)))
    if n_cameras >= 3:
        a = math.radians(side_angle)
        c = np.array([distance * math.sin(a), -distance * math.cos(a), height])
        cams.append(("side", c, look_at_rotation(c, target)))
    return cams


def add_camera(scene, name, center, R, lens=LENS_MM, sensor=SENSOR_MM):
    """A Blender camera with OpenCV pose (center, R) and no shift, clipping 0.05..50 m."""
    data = bpy.data.cameras.new(name)
    data.lens, data.sensor_width, data.sensor_fit = lens, sensor, "HORIZONTAL"
    data.shift_x = data.shift_y = 0.0
    data.clip_start, data.clip_end = 0.05, 50.0
    data.dof.use_dof = False
    obj = bpy.data.objects.new(name, data)
    scene.collection.objects.link(obj)
    M = np.eye(4)
    M[:3, :3] = R.T @ CV_TO_BLENDER
    M[:3, 3] = center
    obj.matrix_world = Matrix(M.tolist())
    return obj


def opencv_camera(obj, scene):
    """Blender camera object -> (K, R, t, (w, h)), OpenCV convention (x_cam = R X + t).

    Blender's image plane spans [0, w] x [0, h] with pixel centres at +0.5; OpenCV's pixel
    centres are integers, so the principal point is (w/2 - 0.5 - shift_x*s, h/2 - 0.5 +
    shift_y*s), s = the fitted side; f = lens / sensor * fitted side in pixels.
    """
    r = scene.render
    w = r.resolution_x * r.resolution_percentage // 100
    h = r.resolution_y * r.resolution_percentage // 100
    d = obj.data
    fit = d.sensor_fit
    if fit == "AUTO":
        fit = "HORIZONTAL" if w >= h else "VERTICAL"
    aspect = r.pixel_aspect_x / r.pixel_aspect_y
    if fit == "HORIZONTAL":
        side, sensor = w, d.sensor_width
    else:
        side, sensor = h, (d.sensor_height if d.sensor_fit == "VERTICAL" else d.sensor_width)
    f = d.lens / sensor * side
    if aspect != 1.0:
        raise ValueError("non-square pixels are not supported")
    K = np.array([[f, 0.0, w / 2 - 0.5 - d.shift_x * side],
                  [0.0, f, h / 2 - 0.5 + d.shift_y * side],
                  [0.0, 0.0, 1.0]])
    M = np.array(obj.matrix_world)
    R = (M[:3, :3] @ CV_TO_BLENDER).T
    R /= np.linalg.norm(R, axis=1, keepdims=True)
    t = -R @ M[:3, 3]
    return K, R, t, (w, h)


# ----------------------------------------------------------------------------- materials


def _nodes(mat):
    if mat.node_tree is None:          # Blender < 5: node trees are opt-in (use_nodes is deprecated in 5)
        mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    return nt.nodes, nt.links


def _texture_factor(nodes, links, vector, scale, seed_offset=0.0, checker=8.0):
    """A scalar cloth/clutter pattern in [0, 1]: noise + voronoi + checker."""
    mapping = nodes.new("ShaderNodeVectorMath")
    mapping.operation = "ADD"
    mapping.inputs[1].default_value = (seed_offset, 2 * seed_offset, 3 * seed_offset)
    links.new(vector, mapping.inputs[0])
    noise = nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = scale
    noise.inputs["Detail"].default_value = 3.0
    links.new(mapping.outputs[0], noise.inputs["Vector"])
    vor = nodes.new("ShaderNodeTexVoronoi")
    vor.inputs["Scale"].default_value = scale * 1.7
    links.new(mapping.outputs[0], vor.inputs["Vector"])
    chk = nodes.new("ShaderNodeTexChecker")
    chk.inputs["Scale"].default_value = checker
    chk.inputs["Color1"].default_value = (1, 1, 1, 1)
    chk.inputs["Color2"].default_value = (0, 0, 0, 1)
    links.new(mapping.outputs[0], chk.inputs["Vector"])
    m1 = nodes.new("ShaderNodeMath")
    m1.operation = "MULTIPLY_ADD"
    links.new(vor.outputs["Distance"], m1.inputs[0])
    m1.inputs[1].default_value = 0.5
    links.new(noise.outputs["Fac"], m1.inputs[2])
    m2 = nodes.new("ShaderNodeMath")
    m2.operation = "MULTIPLY_ADD"
    links.new(chk.outputs["Fac"], m2.inputs[0])
    m2.inputs[1].default_value = 0.25
    links.new(m1.outputs[0], m2.inputs[2])
    m3 = nodes.new("ShaderNodeMath")
    m3.operation = "MULTIPLY"
    m3.use_clamp = True
    links.new(m2.outputs[0], m3.inputs[0])
    m3.inputs[1].default_value = 1.0 / 1.5
    return m3.outputs[0]


def _ramp(nodes, links, fac, stops):
    ramp = nodes.new("ShaderNodeValToRGB")
    els = ramp.color_ramp.elements
    while len(els) < len(stops):
        els.new(0.5)
    for el, (pos, col) in zip(els, stops, strict=True):
        el.position = pos
        el.color = (*col, 1.0)
    links.new(fac, ramp.inputs["Fac"])
    return ramp.outputs["Color"]


def _bsdf(nodes, links, color, roughness=0.8):
    bsdf = nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.inputs["Roughness"].default_value = roughness
    links.new(color, bsdf.inputs["Base Color"])
    out = nodes.new("ShaderNodeOutputMaterial")
    links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    return bsdf


def body_material():
    """Cloth-like texture in rest coordinates ("rest" attribute) times the part colour ("base")."""
    mat = bpy.data.materials.new("synth_body")
    nodes, links = _nodes(mat)
    rest = nodes.new("ShaderNodeAttribute")
    rest.attribute_name = "rest"
    base = nodes.new("ShaderNodeAttribute")
    base.attribute_name = "base"
    fac = _texture_factor(nodes, links, rest.outputs["Vector"], 9.0, 0.37, checker=14.0)
    pattern = _ramp(nodes, links, fac, [(0.2, (0.25, 0.25, 0.25)), (0.45, (1.0, 1.0, 1.0)),
                                         (0.6, (0.45, 0.45, 0.45)), (0.85, (1.6, 1.6, 1.6))])
    mul = nodes.new("ShaderNodeVectorMath")
    mul.operation = "MULTIPLY"
    links.new(pattern, mul.inputs[0])
    links.new(base.outputs["Color"], mul.inputs[1])
    _bsdf(nodes, links, mul.outputs[0], 0.85)
    return mat


def clutter_material(name, scale, colours, seed=0.0, checker=6.0, coords="Object"):
    mat = bpy.data.materials.new(name)
    nodes, links = _nodes(mat)
    tc = nodes.new("ShaderNodeTexCoord")
    fac = _texture_factor(nodes, links, tc.outputs[coords], scale, seed, checker=checker)
    stops = [(i / (len(colours) - 1), c) for i, c in enumerate(colours)]
    _bsdf(nodes, links, _ramp(nodes, links, fac, stops), 0.7)
    return mat


def aux_material():
    """Emission (view z depth, object index, 0): the mask / depth pass."""
    mat = bpy.data.materials.new("synth_aux")
    nodes, links = _nodes(mat)
    cam = nodes.new("ShaderNodeCameraData")
    info = nodes.new("ShaderNodeObjectInfo")
    comb = nodes.new("ShaderNodeCombineXYZ")
    links.new(cam.outputs["View Z Depth"], comb.inputs[0])
    links.new(info.outputs["Object Index"], comb.inputs[1])
    em = nodes.new("ShaderNodeEmission")
    em.inputs["Strength"].default_value = 1.0
    links.new(comb.outputs[0], em.inputs["Color"])
    out = nodes.new("ShaderNodeOutputMaterial")
    links.new(em.outputs["Emission"], out.inputs["Surface"])
    return mat


# ----------------------------------------------------------------------------- scene


def _box(scene, name, size, location, material, rotation_z=0.0):
    mesh = bpy.data.meshes.new(name)
    sx, sy, sz = (s / 2 for s in size)
    v = [(-sx, -sy, -sz), (sx, -sy, -sz), (sx, sy, -sz), (-sx, sy, -sz),
         (-sx, -sy, sz), (sx, -sy, sz), (sx, sy, sz), (-sx, sy, sz)]
    f = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    mesh.from_pydata(v, [], f)
    mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    obj.rotation_euler = (0.0, 0.0, rotation_z)
    scene.collection.objects.link(obj)
    return obj


def _cylinder(scene, name, radius, height, location, material, n=48):
    mesh = bpy.data.meshes.new(name)
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    v = [(radius * np.cos(t), radius * np.sin(t), z) for z in (0.0, height) for t in a]
    f = [tuple(range(n - 1, -1, -1)), tuple(range(n, 2 * n))]
    f += [(i, (i + 1) % n, n + (i + 1) % n, n + i) for i in range(n)]
    mesh.from_pydata(v, [], f)
    for p in mesh.polygons[2:]:
        p.use_smooth = True
    mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    scene.collection.objects.link(obj)
    return obj


def build_scene(width=640, height=480, samples=16, n_cameras=2, baseline=0.4, distance=3.5, seed=0,
                threads=0, cameras=None):
    """Reset Blender and build the room, lights and cameras; returns {name: camera object}.

    `cameras`: [(name, centre, R, lens_mm)] instead of the stereo layout (36 mm sensor,
    horizontal fit, no shift), e.g. synth/rig.py's ring."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    cy.device = "CPU"
    cy.samples = samples
    cy.use_adaptive_sampling = True
    cy.adaptive_threshold = 0.02
    cy.use_denoising = False
    cy.use_light_tree = False
    cy.max_bounces, cy.diffuse_bounces, cy.glossy_bounces = BOUNCES, 1, 0
    cy.transmission_bounces = cy.volume_bounces = cy.transparent_max_bounces = 0
    cy.caustics_reflective = cy.caustics_refractive = False
    cy.seed = seed
    cy.filter_width = 1.5
    scene.render.use_motion_blur = False
    scene.render.use_persistent_data = True
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    scene.render.use_compositing = False
    scene.render.use_sequencer = False
    scene.render.dither_intensity = 0.0
    if threads:
        scene.render.threads_mode = "FIXED"
        scene.render.threads = threads
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    world = bpy.data.worlds.new("synth_world")
    if world.node_tree is None:
        world.use_nodes = True
    bg = world.node_tree.nodes.get("Background")
    if bg is not None:
        bg.inputs["Color"].default_value = (0.05, 0.05, 0.06, 1.0)
        bg.inputs["Strength"].default_value = 1.0
    scene.world = world
    scene.view_layers[0].use_pass_z = False

    floor = clutter_material("synth_floor", 3.0, [(0.12, 0.09, 0.06), (0.45, 0.33, 0.2), (0.8, 0.7, 0.5)],
                             seed=1.3, checker=4.0)
    wall = clutter_material("synth_wall", 2.5, [(0.35, 0.4, 0.45), (0.75, 0.75, 0.7), (0.2, 0.25, 0.3)],
                            seed=2.1, checker=3.0)
    side_wall = clutter_material("synth_side_wall", 3.5,
                                 [(0.5, 0.45, 0.3), (0.85, 0.8, 0.65), (0.3, 0.2, 0.15)],
                                 seed=4.2, checker=5.0)
    furniture = [clutter_material(f"synth_furniture{i}", s, c, seed=5.0 + i, checker=k) for i, (s, c, k) in
                 enumerate([(6.0, [(0.1, 0.3, 0.15), (0.6, 0.8, 0.4)], 8.0),
                            (9.0, [(0.4, 0.1, 0.4), (0.9, 0.7, 0.2)], 10.0),
                            (5.0, [(0.05, 0.05, 0.2), (0.3, 0.6, 0.9)], 6.0),
                            (7.0, [(0.3, 0.15, 0.05), (0.9, 0.5, 0.2)], 12.0)])]
    _box(scene, "floor", (12.0, 12.0, 0.02), (0.0, 0.0, -0.01), floor)
    _box(scene, "wall_back", (12.0, 0.1, 4.0), (0.0, 3.0, 2.0), wall)
    _box(scene, "wall_left", (0.1, 12.0, 4.0), (-3.6, 0.0, 2.0), side_wall)
    _box(scene, "wall_right", (0.1, 12.0, 4.0), (3.6, 0.0, 2.0), side_wall)
    _box(scene, "cupboard", (0.9, 0.5, 1.8), (-2.2, 2.4, 0.9), furniture[0], 0.1)
    _box(scene, "crate", (0.6, 0.6, 0.6), (1.9, 1.6, 0.3), furniture[1], 0.5)
    _box(scene, "crate2", (0.4, 0.4, 0.4), (1.9, 1.6, 0.8), furniture[3], 0.2)
    _box(scene, "table", (1.2, 0.7, 0.75), (-1.6, 1.2, 0.375), furniture[2], -0.3)
    _cylinder(scene, "bin", 0.22, 0.6, (2.4, 0.4, 0.0), furniture[3])
    _cylinder(scene, "pillar", 0.15, 4.0, (1.2, 2.6, 0.0), furniture[0])
    _cylinder(scene, "stool", 0.2, 0.5, (-2.6, -0.3, 0.0), furniture[1])

    sun = bpy.data.lights.new("synth_sun", "SUN")
    sun.energy = 2.2
    sun.angle = math.radians(5)
    sun_obj = bpy.data.objects.new("synth_sun", sun)
    sun_obj.rotation_euler = (math.radians(40), 0.0, math.radians(-30))
    scene.collection.objects.link(sun_obj)
    area = bpy.data.lights.new("synth_area", "AREA")
    area.energy = 250.0
    area.size = 3.0
    area_obj = bpy.data.objects.new("synth_area", area)
    area_obj.location = (0.5, -2.0, 3.5)
    area_obj.rotation_euler = (math.radians(30), 0.0, 0.0)
    scene.collection.objects.link(area_obj)

    cams = {}
    if cameras is None:
        cameras = [(name, c, R, LENS_MM) for name, c, R in rig_layout(n_cameras, baseline, distance)]
    for name, c, R, lens in cameras:
        cams[name] = add_camera(scene, name, c, R, lens=lens)
    scene.camera = next(iter(cams.values()))
    return cams


class SubjectRenderer:
    """Renders the body at successive states from the scene's cameras."""

    def __init__(self, model, body_state, voxel=0.01, samples=16, tmpdir=None, clothes=None,
                 pass_index=SUBJECT_INDEX, name="synth_subject"):
        self.model = model
        self.pass_index = pass_index
        self.name = name
        self.layout = StateLayout(model)
        self.rest_state = np.array(body_state, float)
        self.rest_state[:self.layout.n_pose] = 0.0
        self.voxel = voxel
        self.samples = samples
        self.colours = part_colours(model, clothes)
        self.material = body_material()
        self.aux = aux_material()
        self.obj = None
        self.tmpdir = tmpdir or tempfile.mkdtemp(prefix="synth_")
        self.mesh_seconds = 0.0
        self.render_seconds = 0.0
        self.aux_seconds = 0.0
        self.n_images = 0

    def set_state(self, x):
        """Re-mesh the subject at state `x`."""
        t0 = time.perf_counter()
        V, F, part, rest = skin_mesh(self.model, x, self.voxel, self.layout, self.rest_state)
        mesh = bpy.data.meshes.new(self.name)
        mesh.vertices.add(len(V))
        mesh.vertices.foreach_set("co", V.astype(np.float32).ravel())
        mesh.loops.add(3 * len(F))
        mesh.loops.foreach_set("vertex_index", F.astype(np.int32).ravel())
        mesh.polygons.add(len(F))
        mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * len(F), 3, dtype=np.int32))
        mesh.update(calc_edges=True)
        mesh.validate(verbose=False)
        mesh.polygons.foreach_set("use_smooth", np.ones(len(mesh.polygons), bool))
        attr = mesh.attributes.new("rest", "FLOAT_VECTOR", "POINT")
        attr.data.foreach_set("vector", rest.astype(np.float32).ravel())
        col = mesh.attributes.new("base", "FLOAT_COLOR", "POINT")
        rgba = np.column_stack([self.colours[part], np.ones(len(part))]).astype(np.float32)
        col.data.foreach_set("color", rgba.ravel())
        mesh.materials.append(self.material)
        scene = bpy.context.scene
        if self.obj is None:
            self.obj = bpy.data.objects.new(self.name, mesh)
            self.obj.pass_index = self.pass_index
            scene.collection.objects.link(self.obj)
        else:
            old = self.obj.data
            self.obj.data = mesh
            bpy.data.meshes.remove(old)
        self.mesh_seconds += time.perf_counter() - t0
        return len(V), len(F)

    def hide_subject(self, hide=True):
        if self.obj is not None:
            self.obj.hide_render = hide

    def render_image(self, camera, path):
        """The textured image (8-bit PNG at `path`)."""
        scene = bpy.context.scene
        t0 = time.perf_counter()
        scene.camera = camera
        scene.cycles.samples = self.samples
        scene.cycles.use_adaptive_sampling = True
        scene.cycles.filter_width = 1.5
        scene.cycles.max_bounces = BOUNCES
        scene.world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.0
        scene.view_layers[0].material_override = None
        s = scene.render.image_settings
        s.file_format = "PNG"
        s.color_mode = "RGB"
        s.color_depth = "8"
        scene.render.filepath = os.fspath(path)
        bpy.ops.render.render(write_still=True)
        self.render_seconds += time.perf_counter() - t0
        self.n_images += 1

    def render_aux(self, camera):
        """(mask bool [h, w], depth float [h, w] in m along the optical axis, 0 = nothing)."""
        index, depth = self.render_aux_index(camera)
        return np.abs(index - self.pass_index) < 0.5, depth

    def render_aux_index(self, camera):
        """(object index float [h, w] (0 = room), depth float [h, w] in m along the optical axis)."""
        scene = bpy.context.scene
        t0 = time.perf_counter()
        scene.camera = camera
        scene.cycles.samples = 1
        scene.cycles.use_adaptive_sampling = False
        scene.cycles.filter_width = 0.01
        scene.cycles.max_bounces = 0
        scene.world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
        scene.view_layers[0].material_override = self.aux
        s = scene.render.image_settings
        s.file_format = "OPEN_EXR"
        s.color_mode = "RGB"
        s.color_depth = "32"
        s.exr_codec = "ZIP"
        path = os.path.join(self.tmpdir, "aux.exr")
        scene.render.filepath = path
        bpy.ops.render.render(write_still=True)
        scene.view_layers[0].material_override = None
        img = bpy.data.images.load(path, check_existing=False)
        w, h = img.size
        px = np.empty(w * h * 4, np.float32)
        img.pixels.foreach_get(px)
        bpy.data.images.remove(img)
        px = px.reshape(h, w, 4)[::-1]
        self.aux_seconds += time.perf_counter() - t0
        return px[..., 1].astype(np.float64), px[..., 0].astype(np.float64)
