"""The observed past of one agent -> the inputs of crowdgp's model (pixels, px/step).

Both training (:mod:`crowdgp.inference.motion_gp.prior_fit`, ``correction_fit``) and prediction
(:mod:`crowdgp.inference.motion_gp.rollout`, the recalibration's past windows) read an agent's
past through these functions, so the two read it the same way. Every input uses positions up to
the prediction step only.

- :func:`mean_velocity`: the mean of the last ``K`` steps (the correction's mean function ``u_s``);
- :func:`frame_of_history`: the heading frame of that mean and the Kalman filter's input, the last
  ``L`` positions relative to ``z_t`` in that frame (:mod:`crowdgp.models.motion_gp.prior`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from crowdgp.models.motion_gp.correction import MIN_SPEED


def mean_velocity(vel: NDArray, window: int) -> NDArray:
    """``(T-1, 2)`` steps -> ``(T-1, 2)``: row ``s`` is the mean of steps ``s-window+1 .. s``."""
    c = np.cumsum(np.vstack([np.zeros((1, 2)), vel]), axis=0)
    idx = np.arange(1, len(vel) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)[:, None]


def frame_of_history(z: NDArray, history_steps: int, velocity_window: int,
                     heading_frame: bool = True) -> tuple[NDArray, NDArray, NDArray, NDArray, float]:
    """Heading frame and filter input of one observed run ``z (T, 2)`` px ending at ``z_t``.

    Returns ``(h (2,), n (2,), hist (L, 2), mask (L,), speed)``: unit heading of the mean of the last
    ``min(K, T-1)`` steps (image x axis when slower than ``MIN_SPEED`` or ``heading_frame`` is
    off) and its normal; the last ``L`` positions relative to ``z_t`` as ``(along, lateral)``,
    left-padded (mask false) when the run is shorter; the mean's speed px/step. Requires ``T >= 2``.
    """
    z = np.asarray(z, np.float64)
    if len(z) < 2:
        raise ValueError(f"frame_of_history: need at least 2 positions, got {len(z)}")
    k = min(velocity_window, len(z) - 1)
    u = (z[-1] - z[-1 - k]) / k
    speed = float(np.hypot(*u))
    h = u / speed if (heading_frame and speed > MIN_SPEED) else np.array([1.0, 0.0])
    n = np.array([-h[1], h[0]])
    rel = z[-history_steps:] - z[-1]
    hist = np.zeros((history_steps, 2))
    mask = np.zeros(history_steps, bool)
    hist[history_steps - len(rel):] = np.stack([rel @ h, rel @ n], -1)
    mask[history_steps - len(rel):] = True
    return h, n, hist, mask, speed
