"""overlay.draw: the model's outline and skeleton over a camera image; joints no camera sees
(pipeline.joint_visibility below solver.visibility.SEEN) are drawn as rings."""

import numpy as np

from metaball_mocap import overlay
from metaball_mocap.capture.calibration import Camera
from metaball_mocap.solver import body, visibility
from metaball_mocap.solver.kinematics import named_joint_positions
from metaball_mocap.solver.state import StateLayout
from metaball_mocap.synth.render import look_at_rotation


def test_hidden_joints_are_rings_and_seen_ones_dots():
    tracking_model = body.default_body("tracking")
    x = StateLayout(tracking_model).default_state()
    centre = np.array([3.0, 0.0, 1.0])  # on the subject's left: the right arm is behind the torso
    R = look_at_rotation(centre, [0.0, 0.0, 1.0])
    camera = Camera("side", (320, 240), np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]]),
                    np.zeros(5), R, -R @ centre)
    seen = visibility.joint_visibility(tracking_model, x, [centre])
    names = tracking_model.named_joint_names
    hidden = [j for j, v in zip(names, seen, strict=True) if v < visibility.SEEN]
    assert "r_wrist" in hidden and "l_wrist" not in hidden
    image = np.zeros((240, 320, 3), np.uint8)
    out = overlay.draw(image, tracking_model, x, camera, "tracked", "test", seen)
    plain = overlay.draw(image, tracking_model, x, camera, "tracked", "test")
    uv = camera.project(named_joint_positions(tracking_model, x))
    for name in hidden:
        u, v = np.round(uv[names.index(name)]).astype(int)
        ring = out[v - 6:v + 7, u - 6:u + 7].reshape(-1, 3)
        assert np.any(np.all(ring == overlay.HIDDEN, axis=1)), name
    # every joint seen, or no visibility given: no ring anywhere, white dots
    all_seen = overlay.draw(image, tracking_model, x, camera, "tracked", "test", np.ones(len(names)))
    for img in (all_seen, plain):
        assert not np.any(np.all(img == overlay.HIDDEN, axis=2))
        u, v = np.round(uv[names.index("l_wrist")]).astype(int)
        assert np.all(img[v, u] == 255)
