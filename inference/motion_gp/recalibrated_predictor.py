"""crowdgp with online recalibration: ``crowdgp_cal`` and ``crowdgp_nuts_cal``.

The wrapped method's samples are remapped (:mod:`crowdgp.models.motion_gp.recalibration`) so that their
highest-density levels follow the distribution that the truth's levels had in the scene's
recent past. The past is what the crowd object already holds (observed positions up to ``t``):

- **windows** (:func:`past_windows`): every agent of the crowd (predicted or gone) and every
  observed position ``z_j`` of it that has a later observed position in the same contiguous run;
  the window's history is the run up to ``z_j`` (the motion prior's input, in ``z_j``'s heading
  frame, :func:`crowdgp.models.motion_gp.inputs.frame_of_history`), its future the run's
  next ``H`` positions, all at or before ``t``;
- **levels** (:func:`past_levels`): at each step ``k`` the level of the observed ``z_{j+k}`` under
  the motion prior's closed-form predictive (its MAP, the same reference the remap uses);
- **recency**: a level enters step ``k``'s map when its truth ``z_{j+k}`` was observed in the
  last ``lookback`` steps (``t - lookback < j + k <= t``); every window of the crowd counts once.

Nothing after ``t`` is read: the errors are those of windows whose truth was already seen. The
point prediction is the wrapped method's, so ADE / FDE are unchanged; only the spread moves.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import NDArray

from crowdgp.config import Config
from crowdgp.inference.crowd import Crowd
from crowdgp.inference.features import bucket
from crowdgp.inference.predictors import Prediction, register
from crowdgp.inference.motion_gp.prior_fit import MotionWindows
from crowdgp.inference.motion_gp.rollout import motion_features
from crowdgp.models.features import Split
from crowdgp.models.motion_gp.recalibration import calibration_cdfs, gaussian_level, recalibrate
from crowdgp.models.motion_gp.correction import MIN_SPEED
from crowdgp.models.motion_gp.options import MotionGPOptions, RecalibrationOptions
from crowdgp.models.motion_gp.prior import MotionParams, window_moments
from crowdgp.scene import Scene


def _runs(observed: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` of the contiguous ``True`` runs of ``observed (T,)``."""
    edges = np.diff(np.concatenate([[0], observed.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def run_windows(z: NDArray[np.float64], ends: NDArray[np.int64], opts: MotionGPOptions,
                horizon: int) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """The windows of one observed run ``z (m, 2)`` px ending at the positions ``ends (W,)``
    (local indices, ``1 <= e <= m - 2``): what :func:`~crowdgp.models.motion_gp.inputs.frame_of_history`
    gives for ``z[: e + 1]`` and the next ``horizon`` positions of the run, for every ``e`` at once.

    Returns ``hist (W, L, 2)``, ``hist_mask (W, L)``, ``speed (W,)``, ``future (W, H, 2)``,
    ``future_mask (W, H)`` (heading frame of each window, relative to ``z_e``; zeros where masked).
    """
    L, K = opts.history_steps, opts.velocity_window
    e = np.asarray(ends, np.int64)
    k = np.minimum(K, e)
    u = (z[e] - z[e - k]) / k[:, None]
    speed = np.hypot(u[:, 0], u[:, 1])
    moving = (speed > MIN_SPEED) & opts.heading_frame
    h = np.where(moving[:, None], u / np.where(moving, speed, 1.0)[:, None], [1.0, 0.0])
    n = np.stack([-h[:, 1], h[:, 0]], -1)

    def frame(idx, valid):  # positions z[idx] relative to z_e in (along, lateral), zero where not valid
        rel = z[np.clip(idx, 0, len(z) - 1)] - z[e][:, None]
        out = np.stack([rel[..., 0] * h[:, None, 0] + rel[..., 1] * h[:, None, 1],
                        rel[..., 0] * n[:, None, 0] + rel[..., 1] * n[:, None, 1]], -1)
        return np.where(valid[..., None], out, 0.0)

    hist_idx = e[:, None] + np.arange(-L + 1, 1)[None]
    hist_mask = hist_idx >= 0
    fut_idx = e[:, None] + np.arange(1, horizon + 1)[None]
    future_mask = fut_idx <= len(z) - 1
    return frame(hist_idx, hist_mask), hist_mask, speed, frame(fut_idx, future_mask), future_mask


def past_windows(crowd: Crowd, opts: MotionGPOptions, horizon: int,
                 lookback: int) -> tuple[MotionWindows, NDArray[np.int64]]:
    """The crowd's windows with a truth observed in the last ``lookback`` steps (module docstring).

    Returns ``(windows, end)``: :class:`~crowdgp.inference.motion_gp.prior_fit.MotionWindows` (px,
    each in its own heading frame; ``ped_ids`` the agents' ids, ``-1`` for the crowd's others)
    and ``end (W,)``, the history column of each window's last observed position ``z_j``.
    """
    t_last = crowd.history_px.shape[1] - 1
    tracks = [(int(a), crowd.history_px[i], crowd.observed[i]) for i, a in enumerate(crowd.agent_ids)]
    tracks += [(-1, crowd.others_px[i], crowd.others_observed[i]) for i in range(len(crowd.others_px))]
    parts, ends, ids = [], [], []
    for pid, pos, obs in tracks:
        for a, b in _runs(obs):
            j = np.arange(max(a + 1, t_last - lookback - horizon + 1), b - 1)
            if j.size:
                parts.append(run_windows(pos[a:b], j - a, opts, horizon))
                ends.append(j)
                ids.append(np.full(j.size, pid))
    if not ends:
        empty = MotionWindows(np.zeros((0, opts.history_steps, 2)), np.zeros((0, opts.history_steps), bool),
                              np.zeros(0), np.zeros((0, horizon, 2)), np.zeros((0, horizon), bool),
                              np.zeros(0, np.int64))
        return empty, np.zeros(0, np.int64)
    cols = [np.concatenate(c) for c in zip(*parts)]
    return MotionWindows(*cols, np.concatenate(ids)), np.concatenate(ends)


@jax.jit
def _window_levels(params: MotionParams, hist, hist_mask, speed, future) -> jax.Array:
    """``(W, H)`` levels of each window's future under its closed-form predictive."""

    def one(h, m, s, f):
        mu, var = window_moments(params, h, m, s, f.shape[0])
        return gaussian_level(jnp.sum((f - mu) ** 2 / var, axis=-1))

    return jax.vmap(one)(hist, hist_mask, speed, future)


@partial(jax.jit, static_argnums=4)
def _reference_variances(params: MotionParams, hist, hist_mask, speed, horizon: int) -> jax.Array:
    """``(N, H, 2)`` the closed-form predictive variances of the current agents (the reference)."""
    return jax.vmap(lambda h, m, s: window_moments(params, h, m, s, horizon)[1])(hist, hist_mask, speed)


def past_levels(params: MotionParams, crowd: Crowd, opts: MotionGPOptions, horizon: int,
                lookback: int, min_history: int = 2) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(levels, weights)``, each ``(H, W)``: step ``k``'s past levels and their 0/1 weights
    (observed truth within the lookback, at least ``min_history`` observed history positions;
    module docstring)."""
    w, end = past_windows(crowd, opts, horizon, lookback)
    n, size = len(end), bucket(len(end), 64)
    hist = np.zeros((size,) + w.hist.shape[1:])
    mask = np.zeros((size, opts.history_steps), bool)
    mask[:, -2:] = True  # padding: two observations at rest (a proper filtered state)
    speed = np.zeros(size)
    future = np.zeros((size, horizon, 2))
    hist[:n], mask[:n], speed[:n], future[:n] = w.hist, w.hist_mask, w.speed, w.future
    levels = np.asarray(_window_levels(params, hist, mask, speed, future))[:n]
    t_last = crowd.history_px.shape[1] - 1
    truth_col = end[:, None] + np.arange(1, horizon + 1)[None]
    full = w.hist_mask.sum(axis=1) >= min(min_history, opts.history_steps)
    weights = w.future_mask & (truth_col > t_last - lookback) & full[:, None]
    lv = np.full((horizon, size), 0.5)
    wt = np.zeros((horizon, size))
    lv[:, :n], wt[:, :n] = levels.T, weights.T
    return lv, wt


class RecalibratedPredictor:
    """A crowdgp predictor whose samples are recalibrated online (module docstring).

    Args:
        base: the wrapped :class:`~crowdgp.inference.motion_gp.predictor.MotionGPPredictor`
            (its ``motion`` MAP is the reference predictive).
        options: :class:`RecalibrationOptions`. name: the method's name.
    """

    horizon_independent = True  # the base is, and each step's map depends only on the past

    def __init__(self, base, options: RecalibrationOptions, *, name: str):
        if base.motion is None or not base.opts.motion:
            raise ValueError("RecalibratedPredictor: the base needs the motion prior (opts.motion)")
        self.base = base
        self.options = options
        self.name = name

    def predict(self, crowd: Crowd, horizon: int, key) -> Prediction:
        pred = self.base.predict(crowd, horizon, key)
        params, opts = self.base.motion.params, self.base.opts
        levels, weights = past_levels(params, crowd, opts, horizon, self.options.lookback,
                                      self.options.min_history)
        n = crowd.num_agents
        n_pad = bucket(n, 8)  # padded agents: at rest, all samples at one point (left unchanged)
        mf = motion_features(crowd, opts, n_pad)
        var = _reference_variances(params, mf.hist, mf.hist_mask, mf.speed, horizon)  # (N, H, 2)
        axes = np.stack([mf.h0, mf.n0], axis=1)  # (N, 2, 2)
        cdfs = calibration_cdfs(levels, weights, self.options.prior_count, self.options.chain)
        x = np.zeros(pred.samples_px.shape[:2] + (n_pad, 2))
        x[:, :, :n] = pred.samples_px
        samples = np.asarray(recalibrate(x, axes, var, cdfs))[:, :, :n]
        return Prediction(pred.mean_px, samples, pred.goal_posterior)


@register("crowdgp_cal", sampled=True, cost=7)
def build_cal(scene: Scene, split: Split, config: Config, *, options: RecalibrationOptions | None = None,
              **kw) -> RecalibratedPredictor:
    """``crowdgp`` (MAP) with online recalibration (``options``: default the config's
    ``recalibration_*`` keys)."""
    from crowdgp.inference.motion_gp.predictor import build

    options = RecalibrationOptions.from_config(config) if options is None else options
    return RecalibratedPredictor(build(scene, split, config, **kw), options, name="crowdgp_cal")


@register("crowdgp_nuts_cal", reads="motion_posterior", sampled=True, cost=9,
          bayes_twin_of="crowdgp_cal")
def build_nuts_cal(scene: Scene, split: Split, config: Config, *,
                   options: RecalibrationOptions | None = None, **kw) -> RecalibratedPredictor:
    """``crowdgp_nuts`` (the motion prior's posterior predictive) with online recalibration."""
    from crowdgp.inference.motion_gp.predictor import build_nuts

    options = RecalibrationOptions.from_config(config) if options is None else options
    return RecalibratedPredictor(build_nuts(scene, split, config, **kw), options,
                                 name="crowdgp_nuts_cal")
