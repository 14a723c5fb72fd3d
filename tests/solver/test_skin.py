"""solver.skin: the polygonised skin lies on f = 0.5, stays within max_faces, its weights are
each bone's field share (<= 4, sum 1), UVs in their tiles; binding at another pose is exact
there under linear blend skinning."""

import numpy as np
import pytest

from metaball_mocap.solver import body, skin
from metaball_mocap.solver.field import THRESHOLD, field
from metaball_mocap.solver.state import StateLayout


@pytest.fixture(scope="module")
def tracking():
    model = body.default_body("tracking")
    return model, StateLayout(model).default_state()


@pytest.fixture(scope="module")
def rest_skin(tracking):
    model, x = tracking
    return skin.rest_skin(model, x, None, max_faces=6000)


def test_field_gradient_matches_finite_differences(tracking):
    model, x = tracking
    fr = skin._frames(model, x)
    rng = np.random.default_rng(1)
    P = fr.prim_c[rng.integers(0, model.n_primitives, 50)] + rng.normal(0, 0.05, (50, 3))
    f, g = skin.field_and_gradient(fr, P)
    assert np.allclose(f, field(model, x, P), rtol=1e-9, atol=1e-12)
    h = 1e-6
    num = np.stack([(field(model, x, P + h * e) - field(model, x, P - h * e)) / (2 * h)
                    for e in np.eye(3)], 1)
    assert np.allclose(g, num, rtol=1e-5, atol=1e-6)


def test_skin_is_on_the_isosurface_within_max_faces(tracking, rest_skin):
    model, x = tracking
    s = rest_skin
    assert 4000 < len(s.faces) <= 6000
    f = field(model, x, s.vertices)
    assert np.abs(f - THRESHOLD).max() < 1e-6
    d = skin.distance_to_skin(model, x, s.vertices)
    assert d.max() < 1e-5
    rms, _mx = skin.chord_error(model, x, s.vertices, s.faces)
    assert rms < 0.003                             # between the vertices too
    # closed, consistently oriented (outward) surface: each edge used twice, opposite ways
    E = np.concatenate([s.faces[:, [0, 1]], s.faces[:, [1, 2]], s.faces[:, [2, 0]]])
    fwd = {tuple(e) for e in E}
    assert len(fwd) == len(E) and all((b, a) in fwd for a, b in E)
    n = np.cross(s.vertices[s.faces[:, 1]] - s.vertices[s.faces[:, 0]],
                 s.vertices[s.faces[:, 2]] - s.vertices[s.faces[:, 0]])
    c = s.vertices[s.faces].mean(axis=1)
    _f, g = skin.field_and_gradient(skin._frames(model, x), c)
    assert np.mean(np.sum(n * g, axis=1) < 0) > 0.99        # normals point down the field


def test_weights_are_field_shares(tracking, rest_skin):
    model, x = tracking
    s = rest_skin
    assert s.weight_index.shape[1] == 4
    assert np.allclose(s.weight_value.sum(axis=1), 1.0)
    assert np.all((s.weight_index >= 0) == (s.weight_value > 0))
    # a vertex on the middle of the left forearm belongs (almost) only to the elbow bone
    j = s.bone_names.index("l_elbow")
    share = np.where(s.weight_index == j, s.weight_value, 0.0).sum(axis=1)
    assert share.max() > 0.99
    # the dominant bone of every vertex is the bone of the dominant primitive's field sum
    fr = skin._frames(model, x)
    _f, _g, pp = skin.field_and_gradient(fr, s.vertices, per_primitive=True)
    bone_to_art = {last: k for k, (_n, _f0, last) in enumerate(model.articulations)}
    prim_art = np.array([bone_to_art[int(b)] for b in model.arrays.prim_bone])
    W = np.stack([pp[:, prim_art == k].sum(axis=1) for k in range(len(s.bone_names))], 1)
    assert np.mean(np.argmax(W, axis=1) == s.weight_index[:, 0]) == 1.0


def test_uvs_in_part_tiles(rest_skin):
    s = rest_skin
    assert s.uv.shape == (len(s.faces), 3, 2)
    assert s.uv.min() >= 0.0 and s.uv.max() <= 1.0
    tile = np.floor(s.uv.mean(axis=1) * skin.ATLAS).astype(int)
    assert np.all(tile[:, 0] + skin.ATLAS * tile[:, 1] == s.face_part)
    span = s.uv.max(axis=1) - s.uv.min(axis=1)
    assert np.percentile(span, 99) < 0.05            # no face stretched across a tile


def test_bound_skin_is_exact_at_the_bind_pose(tracking):
    model, x = tracking
    layout = StateLayout(model)
    xb = x.copy()
    pose = (("l_shoulder.rz", -1.1), ("r_shoulder.rz", 1.1), ("l_elbow.rz", 0.6), ("l_knee.rx", 0.5))
    for name, value in pose:
        k = model.dof_names.index(name)
        xb[k] = np.clip(value, layout.lower[k], layout.upper[k])
    s = skin.bound_skin(model, x, xb, None, max_faces=4000)
    mats = skin.skinning_matrices(model, x, xb)
    posed, _A = skin.linear_blend(s.weight_index, s.weight_value, mats, s.bone_names, s.vertices)
    assert skin.distance_to_skin(model, xb, posed).max() < 1e-6
    # the rest mesh itself is then no longer exactly the rest isosurface
    assert skin.distance_to_skin(model, x, s.vertices).max() > 0.005
    assert skin.bind_pose(model, x, None) is not x and np.allclose(skin.bind_pose(model, x, None), x)


def test_detailed_model_skin(tracking):
    model = body.default_body("shape")
    x = StateLayout(model).default_state()
    s = skin.rest_skin(model, x, 0.03, max_faces=20000, smooth_iterations=2)
    assert len(s.faces) > 1000
    assert skin.distance_to_skin(model, x, s.vertices).max() < 1e-5
