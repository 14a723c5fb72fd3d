"""Silhouettes without a clean plate (issue 9; the paper's §4 future work): a background model
learned over the sequence, refined by the body model.

Background models, per camera, from the sequence's own frames:

- `temporal_median`: the per-pixel median of (up to `max_frames`) frames sampled evenly;
  with `exclude` masks (e.g. the body model's projection, dilated, per frame) a pixel's median
  is taken only over the frames in which it is *not* excluded, so a person who stands in a
  region for most of the sequence does not leave a "ghost" in the model (pixels excluded in
  every frame fall back to the plain median);
- `Mog2`: OpenCV's Gaussian-mixture background subtractor (Zivkovic 2004/2006,
  `cv2.createBackgroundSubtractorMOG2`), trained over the sequence for a few passes, then
  applied with the model frozen (learning rate 0), shadows (value 127) counted as background.

Refinement by the model (`refine_with_prior`): the caller projects its current body model
into the camera (a boolean "prior" mask; capture/ never imports the solver) and
`cv2.grabCut` is initialised from it: definite foreground = the eroded prior (where the
background difference agrees, when one is given), probable foreground = the dilated prior
that differs from the background, probable background = the rest of a band around the
prior, definite background = everything farther from the prior.  The result keeps only the
connected components that overlap the prior (`reject_unexplained`): other people, shadows
and background changes that no body hypothesis explains are dropped.
`model_refined_masks(images, priors)` does it all for one camera over a sequence.

numpy + OpenCV only.
"""

import cv2
import numpy as np

from ..errors import InputError
from .foreground import clean_mask, difference_mask


def _check_images(images, what="images"):
    images = list(images)
    if not images:
        raise InputError(f"no {what} for the background model")
    shape = images[0].shape
    for i, img in enumerate(images):
        if img is None or img.shape != shape or img.dtype != np.uint8:
            raise InputError(f"{what}: frame {i} is not a uint8 image of shape {shape}")
    return images


def sample_indices(n, max_frames=25):
    """Up to `max_frames` frame indices spread evenly over 0..n-1."""
    if n <= max_frames:
        return list(range(n))
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, max_frames)})


def temporal_median(images, exclude=None, max_frames=25, min_frames=1):
    """Per-pixel median background of `images` (list of BGR uint8).

    `exclude`: per-image bool masks (True = a person may be here: not background); a pixel's
    median is over the images where it is not excluded, if there are at least `min_frames`,
    else over all images.  Returns (background uint8 image, count of the frames used per
    pixel, int (H, W))."""
    images = _check_images(images)
    idx = sample_indices(len(images), max_frames)
    stack = np.stack([images[i] for i in idx]).astype(np.float32)
    if exclude is None:
        return np.median(stack, axis=0).round().astype(np.uint8), np.full(stack.shape[1:3], len(idx))
    exclude = list(exclude)
    if len(exclude) != len(images):
        raise InputError(f"{len(exclude)} exclusion masks for {len(images)} images")
    ex = np.stack([np.asarray(exclude[i], bool) for i in idx])
    if ex.shape != stack.shape[:3]:
        raise InputError(f"exclusion masks of shape {ex.shape[1:]} for images of {stack.shape[1:3]}")
    count = np.count_nonzero(~ex, axis=0)
    masked = stack.copy()
    masked[ex] = np.nan
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)       # all-NaN pixels: filled below
            med = np.nanmedian(masked, axis=0)
    plain = np.median(stack, axis=0)
    few = count < min_frames
    med[few] = plain[few]
    return med.round().astype(np.uint8), count


class Mog2:
    """cv2's MOG2 background subtractor trained over a whole sequence, then frozen."""

    def __init__(self, images, passes=2, history=None, var_threshold=16.0, shadows=True, max_frames=50,
                 background_ratio=0.5):
        """`background_ratio`: the weight of the mixture components that make the background
        (cv2's default 0.9 would make a person standing on a pixel for > 10 % of the sequence
        part of the background)."""
        images = _check_images(images)
        idx = sample_indices(len(images), max_frames)
        self.subtractor = cv2.createBackgroundSubtractorMOG2(history=history or len(idx) * passes,
                                                             varThreshold=var_threshold,
                                                             detectShadows=shadows)
        self.subtractor.setBackgroundRatio(background_ratio)
        for _ in range(passes):
            for i in idx:
                self.subtractor.apply(images[i], learningRate=-1)

    def background(self):
        return self.subtractor.getBackgroundImage()

    def mask(self, image, min_area=0.001):
        """bool (H, W): foreground of `image` under the frozen model (shadows are background)."""
        return clean_mask(self.subtractor.apply(image, learningRate=0) == 255, min_area)


def median_mask(image, background, threshold=30.0, shadows=True):
    """Foreground by difference to a (median) background: foreground.difference_mask."""
    return difference_mask(image, background, threshold=threshold, shadows=shadows)


def _disk(r):
    r = max(int(round(r)), 0)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def prior_scale(prior):
    """Height in pixels of the prior's bounding box (0 if empty)."""
    v = np.flatnonzero(np.any(prior, axis=1))
    return 0 if len(v) == 0 else int(v[-1] - v[0] + 1)


def reject_unexplained(mask, prior, min_overlap=0.3, connectivity=8):
    """Keep the components of `mask` of which at least `min_overlap` lies inside `prior`
    (bool (H, W) each): blobs no body hypothesis explains (other people, shadows) go."""
    m = np.ascontiguousarray(mask, np.uint8)
    n, labels = cv2.connectedComponents(m, connectivity=connectivity)
    if n <= 1:
        return m > 0
    area = np.bincount(labels.ravel(), minlength=n)
    inside = np.bincount(labels[prior], minlength=n)
    keep = inside >= min_overlap * np.maximum(area, 1)
    keep[0] = False
    return keep[labels]


def refine_with_prior(image, prior, candidate=None, erode=0.02, dilate=0.04, band=0.12, iterations=4,
                      min_overlap=0.3, grow=True):
    """Segment the person in `image` (BGR uint8) from a prior mask (bool (H, W): the body model
    projected into this camera) with cv2.grabCut; returns a bool mask.

    `candidate` (optional bool (H, W)): a background-difference mask (median / MOG2).
    `erode`, `dilate`, `band`: as fractions of the prior's height in pixels: definite
    foreground = prior eroded by `erode` (and in the candidate, when given); probable
    foreground = the prior, and the prior dilated by `dilate` where the candidate says
    foreground; probable background = the rest within `band`
    of the prior, except what is farther than `dilate` and like the background (definite
    background, as is everything farther than `band`).  GrabCut runs on the band's bounding box.
    Components overlapping the prior by less than `min_overlap` are dropped.  `grow=False`:
    only the prior itself is probable foreground (the dilated ring stays probable background)."""
    prior = np.asarray(prior, bool)
    h, w = prior.shape
    if image.shape[:2] != (h, w):
        raise InputError(f"prior mask of shape {(h, w)} for an image of shape {image.shape[:2]}")
    if candidate is not None:
        candidate = np.asarray(candidate, bool)
        if candidate.shape != (h, w):
            raise InputError(f"candidate mask of shape {candidate.shape} for an image of shape {(h, w)}")
    size = prior_scale(prior)
    if size == 0:
        return np.zeros((h, w), bool)
    p8 = prior.astype(np.uint8)
    core = cv2.erode(p8, _disk(erode * size)) > 0
    grown = cv2.dilate(p8, _disk(dilate * size)) > 0
    near = cv2.dilate(p8, _disk(band * size)) > 0
    gc = np.full((h, w), cv2.GC_BGD, np.uint8)
    gc[near] = cv2.GC_PR_BGD
    if candidate is None:
        gc[prior] = cv2.GC_PR_FGD
        gc[core] = cv2.GC_FGD
    else:
        gc[near & ~grown & ~candidate] = cv2.GC_BGD       # beyond the prior's reach and like the background
        gc[(grown & candidate) | prior if grow else prior] = cv2.GC_PR_FGD
        gc[core & candidate] = cv2.GC_FGD
    v, u = np.nonzero(near)
    pad = 4
    y0, y1 = max(v.min() - pad, 0), min(v.max() + pad + 1, h)
    x0, x1 = max(u.min() - pad, 0), min(u.max() + pad + 1, w)
    crop_gc = np.ascontiguousarray(gc[y0:y1, x0:x1])
    crop = np.ascontiguousarray(image[y0:y1, x0:x1])
    if crop.ndim == 2:
        crop = cv2.cvtColor(crop, cv2.COLOR_GRAY2BGR)
    has_bg = np.any((crop_gc == cv2.GC_BGD) | (crop_gc == cv2.GC_PR_BGD))
    has_fg = np.any((crop_gc == cv2.GC_FGD) | (crop_gc == cv2.GC_PR_FGD))
    if has_bg and has_fg:
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        # grabCut seeds its colour models by k-means on OpenCV's global RNG: without a fixed
        # seed a run's masks (and so its tracking) depend on what ran before in the process
        cv2.setRNGSeed(0)
        try:
            cv2.grabCut(crop, crop_gc, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
        except cv2.error as e:            # degenerate colour models: keep the initial labels
            raise InputError(f"grabCut failed on a {crop.shape[1]}x{crop.shape[0]} region: {e}") from None
    fg = np.zeros((h, w), bool)
    fg[y0:y1, x0:x1] = (crop_gc == cv2.GC_FGD) | (crop_gc == cv2.GC_PR_FGD)
    return reject_unexplained(fg, prior, min_overlap)


def model_refined_masks(images, priors, exclude_dilate=0.06, max_frames=25, **refine):
    """One camera's silhouettes over a sequence without a clean plate: the temporal median of
    `images` with each frame's prior (dilated by `exclude_dilate` x its height) excluded, the
    difference to it as the candidate, then `refine_with_prior` per frame.  `priors`: the
    body model projected into this camera, one bool mask per image.  Returns
    (masks, background image)."""
    images = _check_images(images)
    priors = [np.asarray(p, bool) for p in priors]
    if len(priors) != len(images):
        raise InputError(f"{len(priors)} prior masks for {len(images)} images")
    exclude = []
    for p in priors:
        r = int(round(exclude_dilate * prior_scale(p)))
        exclude.append(cv2.dilate(p.astype(np.uint8), _disk(r)) > 0 if r > 0 else p)
    background, _ = temporal_median(images, exclude=exclude, max_frames=max_frames)
    masks = [refine_with_prior(im, p, median_mask(im, background), **refine)
             for im, p in zip(images, priors, strict=True)]
    return masks, background


def iou(a, b):
    """Intersection over union of two bool masks (1.0 when both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union
