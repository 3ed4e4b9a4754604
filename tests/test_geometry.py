"""``crowdgp.geometry``: pixel (x=col, y=row) <-> world through H, which takes (row, col, 1)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from crowdgp.geometry import pixel_to_world, world_to_pixel

#: ETH-like well-conditioned homographies: a scale/rotation/shear block, a shift, a mild
#: perspective row (|h31|, |h32| <= 3e-4, so w stays in [0.5, 1.5] for pixels in -100..740).


@st.composite
def homographies(draw) -> np.ndarray:
    scale = draw(st.floats(0.01, 0.1))
    angle = draw(st.floats(-np.pi, np.pi))
    flip = draw(st.sampled_from([1.0, -1.0]))
    shear = draw(st.floats(-0.3, 0.3))
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    a = scale * rot @ np.array([[1.0, shear], [0.0, flip]])
    h = np.eye(3)
    h[:2, :2] = a
    h[:2, 2] = [draw(st.floats(-20, 20)), draw(st.floats(-20, 20))]
    h[2, :2] = [draw(st.floats(-3e-4, 3e-4)), draw(st.floats(-3e-4, 3e-4))]
    return h * draw(st.floats(0.5, 2.0))  # H is defined up to scale


#: pixel coordinates; subnormal ones (|x| < 2.2e-308) are excluded: their products with the
#: homography lose relative precision, and no image coordinate is one (hypothesis found 2.2e-313)
pixels = arrays(
    np.float64,
    st.tuples(st.integers(1, 5), st.just(2)),
    elements=st.floats(-100.0, 740.0, allow_nan=False, allow_subnormal=False),
)


@settings(max_examples=200, deadline=None)
@given(h=homographies(), px=pixels)
def test_round_trip_pixels(h, px):
    world = pixel_to_world(px, h)
    np.testing.assert_allclose(world_to_pixel(world, h), px, atol=1e-7)


@settings(max_examples=100, deadline=None)
@given(h=homographies(), px=pixels)
def test_round_trip_world(h, px):
    world = pixel_to_world(px, h)
    np.testing.assert_allclose(pixel_to_world(world_to_pixel(world, h), h), world, atol=1e-8)


@settings(max_examples=100, deadline=None)
@given(h=homographies(), px=pixels)
def test_homography_scale_does_not_matter(h, px):
    world = pixel_to_world(px, h)
    # relative to the point's size: a coordinate that cancels to ~1e-7 m keeps only ~1e-18 m of
    # absolute precision (hypothesis found 6.3577511662e-07 against ...64596e-07)
    np.testing.assert_allclose(pixel_to_world(px, 3.7 * h), world, rtol=1e-12,
                               atol=1e-12 * np.abs(world).max())


def test_row_col_convention_hand_computed():
    """H acts on (row, col, 1); a pixel is given as (x=col, y=row).

    H = [[2, 0, 1], [0, 3, 0], [0, 0, 1]] sends (row, col) -> (2 row + 1, 3 col).
    The pixel x=col=4, y=row=7 -> world (2*7 + 1, 3*4) = (15, 12).
    """
    h = np.array([[2.0, 0.0, 1.0], [0.0, 3.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(pixel_to_world([4.0, 7.0], h), [15.0, 12.0])
    np.testing.assert_allclose(world_to_pixel([15.0, 12.0], h), [4.0, 7.0])


def test_perspective_divide_hand_computed():
    """H = [[1,0,0],[0,1,0],[0.1,0,1]]: w = 0.1 row + 1. Pixel (col=3, row=10): w = 2, world =
    (row / w, col / w) = (5, 1.5)."""
    h = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.1, 0.0, 1.0]])
    np.testing.assert_allclose(pixel_to_world([3.0, 10.0], h), [5.0, 1.5])
    np.testing.assert_allclose(world_to_pixel([5.0, 1.5], h), [3.0, 10.0])


def test_shapes_broadcast():
    h = np.array([[0.0, 0.05, 0.0], [0.05, 0.0, 0.0], [0.0, 0.0, 1.0]])
    px = np.arange(24.0).reshape(3, 4, 2)
    world = pixel_to_world(px, h)
    assert world.shape == (3, 4, 2)
    np.testing.assert_allclose(world, 0.05 * px)  # this H: x = 0.05 col, y = 0.05 row
    assert world_to_pixel(world[0, 0], h).shape == (2,)


# --------------------------------------------------------------------------- the ETH homography


def _step_m(h: np.ndarray, px: np.ndarray, direction: np.ndarray) -> float:
    """Metres moved for one pixel along ``direction`` at ``px`` (central difference)."""
    a = pixel_to_world(px - 0.5 * direction, h)
    b = pixel_to_world(px + 0.5 * direction, h)
    return float(np.linalg.norm(b - a))


def test_eth_metres_per_pixel_near_centre(eth_scene):
    """About 0.043 m per pixel near the image centre (README), 0.035..0.07 m across the frame."""
    h = eth_scene.homography
    centre = np.array([320.0, 240.0])
    along_x = _step_m(h, centre, np.array([1.0, 0.0]))
    along_y = _step_m(h, centre, np.array([0.0, 1.0]))
    assert along_x == pytest.approx(0.043, abs=0.001)
    assert 0.04 < along_y < 0.05
    corners = [np.array(c, float) for c in [(0, 0), (639, 0), (0, 479), (639, 479)]]
    steps = [_step_m(h, c, d) for c in corners for d in np.eye(2)]
    assert 0.03 < min(steps) and max(steps) < 0.075


def test_eth_pixels_match_world(eth_scene):
    present = eth_scene.present
    np.testing.assert_allclose(
        pixel_to_world(eth_scene.px[present], eth_scene.homography),
        eth_scene.world[present],
        atol=1e-9,
    )


def test_eth_inverse_h_gives_row_first(eth_scene):
    """``inv(H) (x, y, 1)`` computed by hand: its first component is the row (``px[..., 1]``)."""
    h_inv = np.linalg.inv(eth_scene.homography)
    world = eth_scene.world[eth_scene.present]
    homog = np.c_[world, np.ones(len(world))] @ h_inv.T
    row, col = (homog[:, :2] / homog[:, 2:]).T
    px = eth_scene.px[eth_scene.present]
    np.testing.assert_allclose(px[:, 1], row, atol=1e-9)
    np.testing.assert_allclose(px[:, 0], col, atol=1e-9)
    assert (np.round(row).min(), np.round(row).max()) == (16, 465)
