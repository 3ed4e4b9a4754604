"""Constant-velocity baseline: every agent keeps its last observed step.

For an agent observed at ``z_{t-1}`` and ``z_t`` the forecast is ``z_{t+k} = z_t + k v`` with
``v = z_t - z_{t-1}`` (pixels per step; backward difference only, so nothing after ``t`` is read),
``k = 1..H``. It is the classical reference every learned model has to beat.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def constant_velocity(current: ArrayLike, velocity: ArrayLike, horizon: int) -> NDArray[np.float64]:
    """Roll the last velocity forward ``horizon`` steps.

    Args:
        current: ``(N, 2)`` positions at the prediction step ``t`` (any unit, e.g. pixels).
        velocity: ``(N, 2)`` displacement per step in the same unit (``z_t - z_{t-1}``).
        horizon: ``H >= 1`` steps to predict.

    Returns:
        ``(H, N, 2)``: row ``k-1`` is ``current + k * velocity``.

    Raises:
        ValueError: shapes that are not ``(N, 2)`` alike, or ``horizon < 1``.
    """
    current = np.asarray(current, dtype=np.float64)
    velocity = np.asarray(velocity, dtype=np.float64)
    if current.ndim != 2 or current.shape[-1] != 2 or velocity.shape != current.shape:
        raise ValueError(
            f"expected current and velocity of shape (N, 2), got {current.shape} and "
            f"{velocity.shape}"
        )
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    steps = np.arange(1, int(horizon) + 1, dtype=np.float64)[:, None, None]
    return current[None] + steps * velocity[None]
