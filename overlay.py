"""What a person looks at to judge a result: the fitted model's outline and skeleton drawn
over each camera's images, a contact sheet, and a plot of the residual per frame."""

import os

import cv2
import numpy as np

from .progress import call

OUTLINE = (60, 220, 255)  # BGR
SKELETON = (255, 120, 40)
HIDDEN = (255, 0, 255)  # joints no camera sees (pipeline.joint_visibility)
STATUS_COLOURS = {"tracked": (80, 200, 80), "recovered": (0, 200, 255), "lost": (40, 40, 230)}


def skin_points(model, state, per_primitive=80):
    """Points on every primitive's lone skin (d_i = d_T, Eq. 6-7): a quick outline of the model."""
    from .solver.field import SQRT_D_SKIN
    from .solver.kinematics import frames

    fr = frames(model, state)
    golden = np.pi * (3.0 - np.sqrt(5.0))
    k = np.arange(per_primitive) + 0.5
    z = 1 - 2 * k / per_primitive
    r = np.sqrt(1 - z * z)
    u = np.column_stack([r * np.cos(golden * k), r * np.sin(golden * k), z])      # unit sphere
    local = u[None, :, :] * fr.prim_l[:, None, :] * SQRT_D_SKIN                   # [n_prim, k, 3]
    return (np.einsum("nij,nkj->nki", fr.prim_R, local) + fr.prim_c[:, None, :]).reshape(-1, 3)


def model_mask(model, state, camera):
    """Pixels covered by the model in `camera`: skin points splatted and closed."""
    w, h = camera.size
    X = skin_points(model, state)
    in_front = camera.to_camera(X)[:, 2] > 0.05
    uv = camera.project(X[in_front])
    mask = np.zeros((h, w), np.uint8)
    ok = np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    pix = np.round(uv[ok]).astype(int)
    mask[pix[:, 1], pix[:, 0]] = 255
    radius = max(2, int(round(w / 120)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.erode(cv2.morphologyEx(cv2.dilate(mask, kernel), cv2.MORPH_CLOSE, kernel), kernel)


def draw(image, model, state, camera, status, label, seen=None):
    """The image with the model's outline, its skeleton and a status line; with `seen` (per
    named joint, pipeline.joint_visibility), joints no camera sees are drawn as rings in
    HIDDEN: there the skeleton is the model's guess."""
    from .pipeline import BONES
    from .solver.kinematics import named_joint_positions
    from .solver.visibility import SEEN

    out = image.copy()
    contours, _ = cv2.findContours(
        model_mask(model, state, camera), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE
    )
    cv2.drawContours(out, contours, -1, OUTLINE, 2, cv2.LINE_AA)
    names = list(model.named_joint_names)
    joints = named_joint_positions(model, state)
    uv = camera.project(joints)
    for a, b in BONES:
        pa, pb = uv[names.index(a)], uv[names.index(b)]
        if np.all(np.isfinite([*pa, *pb])) and np.all(np.abs([*pa, *pb]) < 1e5):
            cv2.line(
                out,
                tuple(np.round(pa).astype(int)),
                tuple(np.round(pb).astype(int)),
                SKELETON,
                2,
                cv2.LINE_AA,
            )
    for j, p in enumerate(uv):
        if np.all(np.isfinite(p)) and np.all(np.abs(p) < 1e5):
            centre = tuple(np.round(p).astype(int))
            if seen is not None and seen[j] < SEEN:
                cv2.circle(out, centre, 5, HIDDEN, 2, cv2.LINE_AA)
            else:
                cv2.circle(out, centre, 3, (255, 255, 255), -1, cv2.LINE_AA)
    cv2.rectangle(out, (0, 0), (out.shape[1], 22), (0, 0, 0), -1)
    cv2.putText(
        out,
        label,
        (6, 16),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        STATUS_COLOURS.get(status, (255, 255, 255)),
        1,
        cv2.LINE_AA,
    )
    return out


def residual_plot(tracks, width=800, height=260):
    """Median inlier distance (mm) per frame, points coloured by status."""
    img = np.full((height, width, 3), 255, np.uint8)
    d = np.array([t.distance if np.isfinite(t.distance) else np.nan for t in tracks]) * 1000
    valid = np.isfinite(d)
    top = max(float(np.nanmax(d)) * 1.1 if valid.any() else 1.0, 1.0)
    x0, y0, x1, y1 = 50, 20, width - 15, height - 35
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    n = len(tracks)
    px = [x0 + (x1 - x0) * (k / max(n - 1, 1)) for k in range(n)]
    py = [y1 - (y1 - y0) * (v / top) if np.isfinite(v) else y1 for v in d]
    for k in range(n - 1):
        cv2.line(
            img, (int(px[k]), int(py[k])), (int(px[k + 1]), int(py[k + 1])), (120, 120, 120), 1, cv2.LINE_AA
        )
    for k, t in enumerate(tracks):
        cv2.circle(img, (int(px[k]), int(py[k])), 3, STATUS_COLOURS.get(t.status, (0, 0, 0)), -1, cv2.LINE_AA)
    cv2.putText(img, f"{top:.0f} mm", (2, y0 + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "0", (30, y1), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(
        img,
        f"median distance of the data to the model per frame ({tracks[0].index}..{tracks[-1].index})"
        if tracks
        else "no frames",
        (x0, height - 12),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    return img


def contact_sheet(images, columns=6, thumb_width=240):
    if not images:
        return np.full((10, 10, 3), 255, np.uint8)
    h, w = images[0].shape[:2]
    th = int(round(h * thumb_width / w))
    thumbs = [cv2.resize(im, (thumb_width, th), interpolation=cv2.INTER_AREA) for im in images]
    rows = (len(thumbs) + columns - 1) // columns
    sheet = np.full((rows * th, columns * thumb_width, 3), 255, np.uint8)
    for k, t in enumerate(thumbs):
        r, c = divmod(k, columns)
        sheet[r * th : (r + 1) * th, c * thumb_width : (c + 1) * thumb_width] = t
    return sheet


def write_overlays(result, out_dir, progress=None, sheet_frames=24, seen=None):
    """OUT/overlay/<cam>/NNNNNN.png for every frame and camera, OUT/overlay/contact_sheet.png
    (evenly spaced frames of the first camera) and OUT/overlay/residual.png; `seen`
    ([n_frames, n_named], pipeline.joint_visibility) marks the joints no camera sees."""
    from .capture import sequence

    seq = sequence.open(result.sequence)
    folder = os.path.join(out_dir, "overlay")
    first = seq.cameras[0]
    sheet_at = set(np.linspace(0, len(result.frames) - 1, min(sheet_frames, len(result.frames))).astype(int))
    sheet = []
    total = len(result.frames) * len(seq.cameras)
    done = 0
    for cam in seq.cameras:
        os.makedirs(os.path.join(folder, cam), exist_ok=True)
        camera = result.rig[cam]
        for k, (i, t, x) in enumerate(zip(result.frames, result.tracks, result.states, strict=True)):
            call(progress, done / total, f"{cam} frame {i}")
            done += 1
            if not seq.has_frame(cam, i):  # a short video or an offset camera: missing in this frame
                continue
            label = f"{cam}  frame {i}  {t.status}" + ("  (bridged)" if t.bridged else "")
            img = draw(seq.image(cam, i), result.model, x, camera, t.status, label,
                       None if seen is None else seen[k])
            cv2.imwrite(os.path.join(folder, cam, f"{i:06d}.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
            if cam == first and k in sheet_at:
                sheet.append(img)
    call(progress, 1.0, "overlays")
    cv2.imwrite(os.path.join(folder, "contact_sheet.png"), contact_sheet(sheet))
    cv2.imwrite(os.path.join(folder, "residual.png"), residual_plot(result.tracks))
    return {
        "overlay": folder,
        "contact_sheet.png": os.path.join(folder, "contact_sheet.png"),
        "residual.png": os.path.join(folder, "residual.png"),
    }
