"""World (metres) <-> pixel conversion through a scene's homography.

Convention used everywhere in crowdgp: pixel coordinates are named in the usual image
convention, ``x = column``, ``y = row`` (origin top-left, y grows downwards). The ewap ``H.txt``
however maps homogeneous image coordinates **(row, col, 1)** to world ``(x, y, 1)`` — row first —
so the swap happens here and nowhere else.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def _apply(h: NDArray, pts: NDArray) -> NDArray:
    pts = np.asarray(pts, dtype=np.float64)
    homog = np.concatenate([pts, np.ones(pts.shape[:-1] + (1,))], axis=-1)
    out = homog @ h.T
    return out[..., :2] / out[..., 2:3]


def pixel_to_world(px: ArrayLike, homography: ArrayLike) -> NDArray[np.float64]:
    """Pixels ``(..., 2)`` as (x=col, y=row) -> world metres ``(..., 2)`` as (x, y)."""
    px = np.asarray(px, dtype=np.float64)
    row_col = px[..., ::-1]
    return _apply(np.asarray(homography, dtype=np.float64), row_col)


def world_to_pixel(world: ArrayLike, homography: ArrayLike) -> NDArray[np.float64]:
    """World metres ``(..., 2)`` as (x, y) -> pixels ``(..., 2)`` as (x=col, y=row)."""
    h_inv = np.linalg.inv(np.asarray(homography, dtype=np.float64))
    row_col = _apply(h_inv, world)
    return row_col[..., ::-1]
