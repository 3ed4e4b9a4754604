"""Online recalibration (:mod:`crowdgp.models.motion_gp.recalibration`,
:mod:`crowdgp.inference.motion_gp.recalibrated_predictor`): the map against a brute-force CDF, the remap's
invariants, the calibration it promises, and the past windows against the training windows."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import numpy as np
import pytest
import scenes
from crowdgp.inference.crowd import observe_crowd
from crowdgp.inference.motion_gp.recalibrated_predictor import (
    RecalibratedPredictor,
    past_levels,
    past_windows,
)
from crowdgp.models.motion_gp.options import RecalibrationOptions
from crowdgp.inference.motion_gp.prior_fit import fit_motion, motion_windows
from crowdgp.inference.motion_gp.predictor import MotionGPPredictor
from crowdgp.models.motion_gp.recalibration import (
    LEVEL_GRID,
    calibration_cdf,
    calibration_cdfs,
    calibration_quantiles,
    gaussian_level,
    level_grid,
    level_radius2,
    recalibrate,
    recalibrate_step,
)
from crowdgp.models.motion_gp.options import MotionGPOptions
from crowdgp.models.motion_gp.prior import window_moments
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdgp.config import Config
from crowdgp.scene import read_scene


def _brute_cdf(levels, weights, n0, p):
    """``G(p)`` written out: prior mass ``n0 p`` plus the weights of the levels at or below ``p``."""
    levels, weights = np.asarray(levels), np.asarray(weights)
    return np.array([(n0 * q + weights[levels <= q].sum()) / (n0 + weights.sum()) for q in np.atleast_1d(p)])


def test_gaussian_level_is_the_chi_square_cdf_and_inverts():
    from scipy.stats import chi2

    r2 = np.array([0.0, 0.3, 1.386, 4.6, 20.0])
    np.testing.assert_allclose(gaussian_level(r2), chi2(2).cdf(r2), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(level_radius2(gaussian_level(r2)), r2, rtol=1e-10, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 1.0, allow_subnormal=False), min_size=1, max_size=30),
       st.floats(0.5, 100.0), st.data())
def test_the_map_is_the_brute_force_cdf_on_the_grid(levels, n0, data):
    weights = data.draw(st.lists(st.sampled_from([0.0, 1.0, 2.5]), min_size=len(levels),
                                 max_size=len(levels)))
    grid = np.asarray(level_grid())
    cdf = np.asarray(calibration_cdf(np.asarray(levels), np.asarray(weights), n0))
    # a level is counted at the first grid point at or above it
    snapped = np.ceil(np.asarray(levels) * (LEVEL_GRID - 1) - 1e-9) / (LEVEL_GRID - 1)
    np.testing.assert_allclose(cdf, _brute_cdf(snapped, weights, n0, grid), atol=1e-12)
    assert np.all(np.diff(cdf) > 0) and abs(cdf[0] - _brute_cdf(snapped, weights, n0, 0.0)[0]) < 1e-12
    probs = np.linspace(0.0, 1.0, 41)
    q = np.asarray(calibration_quantiles(cdf, probs))
    above = probs >= cdf[0]  # below G(0) (an atom at level 0) the inverse is 0
    np.testing.assert_allclose(np.interp(q, grid, cdf)[above], probs[above], atol=1e-9)  # G(G^-1(t)) = t
    assert np.all(q[~above] == 0.0)


def test_the_chain_carries_the_last_measured_map_to_unmeasured_steps():
    rng = np.random.default_rng(4)
    levels = np.vstack([rng.uniform(0.0, 0.5, size=(2, 30)), np.zeros((2, 30))])
    weights = np.vstack([np.ones((2, 30)), np.zeros((2, 30))])
    chained = np.asarray(calibration_cdfs(levels, weights, 10.0))
    flat = np.asarray(calibration_cdfs(levels, weights, 10.0, chain=False))
    np.testing.assert_allclose(chained[2], chained[1], atol=1e-15)
    np.testing.assert_allclose(chained[3], chained[1], atol=1e-15)
    np.testing.assert_allclose(flat[2], level_grid(), atol=1e-15)  # unchained: back to calibrated
    np.testing.assert_allclose(flat[0], chained[0], atol=1e-15)
    # step 2's prior is step 1's map: G_2 = (n0 G_1 + counts_2) / (n0 + n_2), where the uniform
    # prior's map of the same levels is (n0 p + counts_2) / (n0 + n_2)
    grid = np.asarray(level_grid())
    counts = 40.0 * np.asarray(calibration_cdf(levels[1], weights[1], 10.0)) - 10.0 * grid
    np.testing.assert_allclose(chained[1], (10.0 * chained[0] + counts) / 40.0, atol=1e-12)


def test_no_past_window_is_the_identity():
    probs = np.linspace(0, 1, 11)
    cdf = calibration_cdf(np.full(5, 0.99), np.zeros(5), 10.0)
    np.testing.assert_allclose(calibration_quantiles(cdf, probs), probs, atol=1e-12)
    x = np.random.default_rng(0).normal(size=(64, 2)) * [3.0, 1.0]
    y = recalibrate_step(x, np.eye(2), np.array([9.0, 1.0]), cdf)
    # ranks (k + 1/2) / S put the radii on the reference's quantiles, not the samples' own: the
    # identity map keeps each sample's direction and its rank among the samples
    r2 = (x - x.mean(0)) ** 2 / [9.0, 1.0]
    r2y = (np.asarray(y) - x.mean(0)) ** 2 / [9.0, 1.0]
    np.testing.assert_array_equal(np.argsort(r2.sum(1)), np.argsort(r2y.sum(1)))


@pytest.mark.parametrize("scale", [0.6, 1.0, 1.7])
def test_remap_keeps_mean_order_and_directions(scale):
    rng = np.random.default_rng(1)
    axes = np.array([[0.6, 0.8], [-0.8, 0.6]])
    var = np.array([4.0, 0.5])
    x = rng.normal(size=(100, 2)) @ (np.sqrt(var)[:, None] * axes) + [10.0, -3.0]
    truth = rng.normal(size=(400, 2)) * np.sqrt(var) * scale  # past errors, heading frame
    levels = gaussian_level(np.sum(truth**2 / var, axis=1))
    y = np.asarray(recalibrate_step(x, axes, var, calibration_cdf(levels, np.ones(400), 20.0)))
    np.testing.assert_allclose(y.mean(0), x.mean(0), atol=1e-12)
    d, e = x - x.mean(0), y - y.mean(0)
    cos = np.sum(d * e, 1) / np.linalg.norm(d, axis=1) / np.linalg.norm(e, axis=1)
    np.testing.assert_allclose(cos, 1.0, atol=5e-3)  # exact before the recentring's small shift
    ratio = np.linalg.norm(e, axis=1) / np.linalg.norm(d, axis=1)
    assert abs(np.median(ratio) - scale) < 0.2 * scale  # the spread follows the past errors


def test_remapped_samples_cover_new_truths_at_the_nominal_rate():
    """Reference too narrow by 1.6x: after the remap the truth's level among the samples is uniform."""
    rng = np.random.default_rng(2)
    var = np.array([1.0, 4.0])
    past = rng.normal(size=(3000, 2)) * np.sqrt(var) * 1.6
    levels = gaussian_level(np.sum(past**2 / var, axis=1))
    x = rng.normal(size=(400, 2)) * np.sqrt(var)
    y = np.asarray(recalibrate_step(x, np.eye(2), var, calibration_cdf(levels, np.ones(3000), 20.0)))
    new = rng.normal(size=(4000, 2)) * np.sqrt(var) * 1.6 + y.mean(0)
    r2s = np.sum((y - y.mean(0)) ** 2 / var, 1)
    r2t = np.sum((new - y.mean(0)) ** 2 / var, 1)
    u = np.mean(r2s[None, :] < r2t[:, None], axis=1)
    before = np.mean(np.sum(x**2 / var, 1)[None, :] < r2t[:, None], axis=1)
    for p in (0.5, 0.9):
        assert abs(np.mean(u <= p) - p) < 0.03
        assert np.mean(before <= p) < p - 0.15  # the raw samples were far too narrow


def test_batched_recalibration_is_the_per_agent_per_step_map():
    rng = np.random.default_rng(3)
    s, h, n, w = 16, 3, 2, 10
    x = rng.normal(size=(s, h, n, 2))
    axes = np.stack([np.eye(2), np.array([[0.0, 1.0], [-1.0, 0.0]])])
    var = rng.uniform(0.5, 2.0, size=(n, h, 2))
    levels = rng.uniform(size=(h, w))
    weights = (rng.uniform(size=(h, w)) > 0.3).astype(float)
    cdfs = calibration_cdfs(levels, weights, 5.0)
    out = np.asarray(recalibrate(x, axes, var, cdfs))
    for k in range(h):
        for i in range(n):
            ref = recalibrate_step(x[:, k, i], axes[i], var[i, k], cdfs[k])
            np.testing.assert_allclose(out[:, k, i], ref, rtol=1e-12, atol=1e-12)


def test_options_refuse_bad_values():
    with pytest.raises(ValueError, match="prior_count"):
        RecalibrationOptions(prior_count=0.0)
    with pytest.raises(ValueError, match="lookback"):
        RecalibrationOptions(lookback=0)
    with pytest.raises(ValueError, match="lookback"):
        RecalibrationOptions(lookback=2.5)
    with pytest.raises(ValueError, match="min_history"):
        RecalibrationOptions(min_history=1)


@pytest.fixture(scope="module")
def wobbly(tmp_path_factory):
    from test_motion_nuts import _wobbly_tracks

    tracks, starts = _wobbly_tracks(num=6, length=30)
    scene = read_scene(scenes.write_scene(tmp_path_factory.mktemp("wobbly_cal"), tracks, starts))
    opts = MotionGPOptions(gp_gain=0.0)
    w = motion_windows(scene, scene.ped_ids, history_steps=opts.history_steps,
                       velocity_window=opts.velocity_window, horizon=5)
    return scene, opts, fit_motion(w)


def test_past_windows_are_the_training_windows_of_the_observed_past(wobbly):
    """With a long lookback, a crowd's windows are exactly ``motion_windows`` of the tracks cut at t."""
    scene, opts, _ = wobbly
    t = int(scene.frames[len(scene.frames) // 2])
    crowd = observe_crowd(scene, t)
    got, end = past_windows(crowd, opts, horizon=5, lookback=10_000)
    stop = scene.frame_index(t) + 1
    ids = np.concatenate([crowd.agent_ids, [p for p in scene.ped_ids if p not in crowd.agent_ids
                                            and scene.present[:stop, scene.ped_index(p)].any()]])
    ref = motion_windows(scene, ids, history_steps=opts.history_steps,
                         velocity_window=opts.velocity_window, horizon=5,
                         frame_stop=int(scene.frames[stop]) if stop < len(scene.frames) else None)
    keep = ref.future_mask[:, 0]  # the training windows include ones whose truth is not yet seen
    assert len(end) == keep.sum()
    for f in ("hist", "hist_mask", "speed", "future", "future_mask"):
        np.testing.assert_allclose(np.sort(getattr(got, f).reshape(len(end), -1), axis=0),
                                   np.sort(getattr(ref, f)[keep].reshape(keep.sum(), -1), axis=0),
                                   rtol=1e-12, atol=1e-12)  # vectorised here, window by window there
    # no truth after t: every observed future step of every window is at or before t's column
    cols = end[:, None] + np.arange(1, 6)[None]
    assert np.all(cols[got.future_mask] <= crowd.history_px.shape[1] - 1)


def test_past_levels_are_the_closed_form_levels_within_the_lookback(wobbly):
    scene, opts, fit = wobbly
    t = int(scene.frames[len(scene.frames) // 2])
    crowd = observe_crowd(scene, t)
    w, end = past_windows(crowd, opts, horizon=5, lookback=4)
    levels, weights = past_levels(fit.params, crowd, opts, horizon=5, lookback=4, min_history=7)
    t_last = crowd.history_px.shape[1] - 1
    moments = jax.jit(window_moments, static_argnums=4)
    for i in range(len(end)):
        mu, var = moments(fit.params, w.hist[i], w.hist_mask[i], w.speed[i], 5)
        u = gaussian_level(np.sum((w.future[i] - mu) ** 2 / var, -1))
        for k in range(5):
            recent = (t_last - 4 < end[i] + k + 1 <= t_last and w.future_mask[i, k]
                      and w.hist_mask[i].sum() >= 7)
            assert weights[k, i] == float(recent)
            if recent:
                np.testing.assert_allclose(levels[k, i], u[k], rtol=1e-12)
    assert not weights[:, len(end):].any()  # the padding never counts
    assert weights.any() and (w.hist_mask.sum(1) < 7).any()  # both kinds of window were seen


def test_recalibrated_predictor_keeps_the_point_prediction(wobbly):
    scene, opts, fit = wobbly
    base = MotionGPPredictor(None, Config(num_samples=24), motion=fit, opts=opts)
    cal = RecalibratedPredictor(base, RecalibrationOptions(10.0, 20), name="crowdgp_cal")
    t = int(scene.frames[len(scene.frames) // 2])
    crowd = observe_crowd(scene, t)
    key = jax.random.key(0)
    a, b = base.predict(crowd, 6, key), cal.predict(crowd, 6, key)
    np.testing.assert_array_equal(a.mean_px, b.mean_px)
    np.testing.assert_allclose(b.samples_px.mean(0), a.mean_px, atol=1e-9)
    assert b.samples_px.shape == a.samples_px.shape and np.isfinite(b.samples_px).all()
    assert not np.allclose(a.samples_px, b.samples_px)  # the spread did move
    with pytest.raises(ValueError, match="motion prior"):
        RecalibratedPredictor(SimpleNamespace(motion=None, opts=opts), RecalibrationOptions(), name="x")
