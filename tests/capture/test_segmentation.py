"""capture/segmentation.py: background models learned over a sequence without a clean plate,
and the body-model-refined silhouettes (GrabCut from a prior mask, unexplained blobs rejected).

Scenes are drawn with numpy/OpenCV: a textured room, a "subject" (a textured ellipse body +
head) moving slowly, a second "person" crossing behind it, and a cast shadow."""

import cv2
import numpy as np
import pytest

from metaball_mocap.capture import segmentation
from metaball_mocap.errors import InputError

H, W = 240, 320


def _texture(rng, shape, colours, scale=9):
    low = rng.random((shape[0] // scale + 2, shape[1] // scale + 2, 3)).astype(np.float32)
    low = cv2.resize(low, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    a, b = np.asarray(colours[0], np.float32), np.asarray(colours[1], np.float32)
    img = a + np.clip(low, 0, 1) * (b - a)
    return img


def _body(shape, cx, cy, scale=1.0):
    m = np.zeros(shape, np.uint8)
    cv2.ellipse(m, (int(cx), int(cy)), (int(18 * scale), int(50 * scale)), 0, 0, 360, 1, -1)
    cv2.circle(m, (int(cx), int(cy - 62 * scale)), int(12 * scale), 1, -1)
    arm = (int(6 * scale), int(30 * scale))
    cv2.ellipse(m, (int(cx + 20 * scale), int(cy - 10 * scale)), arm, -25, 0, 360, 1, -1)
    return m > 0


def scene(n=16, seed=0, subject_speed=1.5, other=True, shadow=True):
    """(images, true subject masks, second-person masks)."""
    rng = np.random.default_rng(seed)
    room = _texture(rng, (H, W), ((40, 60, 70), (200, 190, 170)))
    cloth = _texture(rng, (H, W), ((20, 20, 120), (60, 60, 220)), scale=5)
    cloth2 = _texture(rng, (H, W), ((20, 110, 20), (60, 200, 60)), scale=5)
    images, masks, others = [], [], []
    for i in range(n):
        img = room.copy()
        cx = 120 + subject_speed * i
        subj = _body((H, W), cx, 140)
        if shadow:
            sh = np.zeros((H, W), np.uint8)
            cv2.ellipse(sh, (int(cx + 30), 200), (40, 8), 0, 0, 360, 1, -1)
            img[sh > 0] *= 0.7
        oth = np.zeros((H, W), bool)
        if other:
            oth = _body((H, W), 300 - 9 * i, 120, 0.8) & ~subj
            img[oth] = cloth2[oth]
        img[subj] = cloth[subj]
        img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
        images.append(img)
        masks.append(subj)
        others.append(oth)
    return images, masks, others


def test_temporal_median_with_model_exclusion_removes_the_ghost():
    images, masks, _ = scene(other=False, shadow=False)
    plain, count = segmentation.temporal_median(images)
    assert plain.shape == images[0].shape and count.max() == len(images)
    # the subject moves 1.5 px a frame: much of it covers the same pixels in most frames (a ghost)
    exclude = [cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0 for m in masks]
    masked, count = segmentation.temporal_median(images, exclude=exclude)
    assert np.all(count[~np.logical_or.reduce(exclude)] == len(images))
    # where the person uncovered a pixel at least once, the masked median is the room
    room = images[0].astype(int)
    uncovered = (count > 0) & np.logical_or.reduce(masks) & ~masks[0]
    assert uncovered.sum() > 300
    err_masked = np.abs(masked.astype(int) - room)[uncovered].mean()
    err_plain = np.abs(plain.astype(int) - room)[uncovered].mean()
    assert err_masked < 5 < err_plain


def test_mog2_finds_the_moving_people():
    images, masks, others = scene(subject_speed=8.0, shadow=False)
    mog = segmentation.Mog2(images)
    assert mog.background().shape == images[0].shape
    scores = [segmentation.iou(mog.mask(im), m | o) for im, m, o in zip(images, masks, others, strict=True)]
    assert np.median(scores) > 0.6


def test_refine_with_a_shifted_prior_recovers_the_subject_and_rejects_the_second_person():
    images, masks, others = scene()
    exclude = [cv2.dilate(m.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0 for m in masks]
    bg, _ = segmentation.temporal_median(images, exclude=exclude)
    for i in (2, 8, 14):
        prior = np.roll(masks[i], (4, -5), axis=(0, 1))            # a model a few pixels off
        cand = segmentation.median_mask(images[i], bg)
        assert np.any(cand & others[i]), "the second person differs from the background"
        out = segmentation.refine_with_prior(images[i], prior, cand)
        assert segmentation.iou(out, masks[i]) > 0.9 > segmentation.iou(prior, masks[i])
        assert np.count_nonzero(out & others[i]) < 0.05 * others[i].sum()
        # without a background difference it still improves on the prior
        out2 = segmentation.refine_with_prior(images[i], prior)
        assert segmentation.iou(out2, masks[i]) > segmentation.iou(prior, masks[i])


def test_reject_unexplained_drops_blobs_off_the_prior():
    m = np.zeros((50, 80), bool)
    m[10:30, 10:20] = True             # the subject
    m[10:30, 50:60] = True             # someone else
    m[40:45, 15:40] = True             # a shadow touching nothing
    prior = np.zeros_like(m)
    prior[12:32, 11:21] = True
    out = segmentation.reject_unexplained(m, prior)
    assert out[20, 15] and not out[20, 55] and not out[42, 30]
    assert not segmentation.reject_unexplained(m, np.zeros_like(m)).any()


def test_empty_prior_and_bad_input():
    images, _m, _o = scene(n=3)
    assert not segmentation.refine_with_prior(images[0], np.zeros((H, W), bool)).any()
    with pytest.raises(InputError, match="prior mask"):
        segmentation.refine_with_prior(images[0], np.zeros((10, 10), bool))
    with pytest.raises(InputError, match="candidate"):
        segmentation.refine_with_prior(images[0], np.ones((H, W), bool), np.zeros((5, 5), bool))
    with pytest.raises(InputError, match="frame 1"):
        segmentation.temporal_median([images[0], images[1][:10]])
    with pytest.raises(InputError, match="no images"):
        segmentation.temporal_median([])
    with pytest.raises(InputError, match="exclusion masks"):
        segmentation.temporal_median(images, exclude=[np.zeros((H, W), bool)])
    assert segmentation.iou(np.zeros((3, 3), bool), np.zeros((3, 3), bool)) == 1.0


def test_model_refined_masks_over_a_sequence():
    images, masks, others = scene()
    priors = [np.roll(m, (-3, 4), axis=(0, 1)) for m in masks]
    out, bg = segmentation.model_refined_masks(images, priors)
    assert bg.shape == images[0].shape and len(out) == len(images)
    scores = [segmentation.iou(o, m) for o, m in zip(out, masks, strict=True)]
    # measured 0.84-0.99: the moving cast shadow leaves a ghost in the median (first frames) and
    # the second person, where it touches the subject's outline (last frames), is partly kept
    assert np.median(scores) > 0.9 and min(scores) > 0.8
    kept = [np.count_nonzero(o & x) / max(x.sum(), 1) for o, x in zip(out, others, strict=True)]
    assert np.median(kept) == 0 and max(kept) < 0.5
    with pytest.raises(InputError, match="prior masks"):
        segmentation.model_refined_masks(images, priors[:-1])


def test_refine_does_not_depend_on_what_ran_before():
    # grabCut's k-means draws from OpenCV's global RNG: a run must not depend on its history
    images, masks, _ = scene()
    prior = np.roll(masks[8], (4, -5), axis=(0, 1))
    first = segmentation.refine_with_prior(images[8], prior)
    cv2.kmeans(np.random.default_rng(0).random((500, 3)).astype(np.float32), 5, None,
               (cv2.TERM_CRITERIA_MAX_ITER, 5, 1.0), 1, cv2.KMEANS_PP_CENTERS)
    assert np.array_equal(segmentation.refine_with_prior(images[8], prior), first)
