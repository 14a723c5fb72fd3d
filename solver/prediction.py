"""Motion prediction of §3.5: a smoothed constant-velocity model over the previous n frames.

The paper first extrapolated linearly from the two preceding frames, found it too noisy
("small errors in the tracking are immediately extrapolated and, thus, exaggerated"), and
used instead a constant-velocity model fitted to the previous n = 5 frames.  Here that fit
is a least-squares line per state entry, x(k) ≈ a + b k over the last n frames, evaluated one
frame ahead; with fewer than two frames the prediction is the last state.
"""

import numpy as np

HISTORY = 5  # n of §3.5


def constant_velocity(history, n=HISTORY, lower=None, upper=None):
    """Predicted next state from `history` (a sequence of equal-length state vectors, oldest
    first), using the last `n`; clipped to [lower, upper] when given."""
    recent = np.asarray(history[-n:], dtype=float)
    if len(recent) == 0:
        raise ValueError("no history to predict from")
    if len(recent) == 1:
        predicted = recent[0].copy()
    else:
        k = np.arange(len(recent), dtype=float)
        k_mean = k.mean()
        centred = k - k_mean
        velocity = centred @ (recent - recent.mean(axis=0)) / (centred @ centred)  # per-entry slope
        predicted = recent.mean(axis=0) + velocity * (len(recent) - k_mean)
    if lower is not None or upper is not None:
        predicted = np.clip(predicted, lower, upper)
    return predicted
