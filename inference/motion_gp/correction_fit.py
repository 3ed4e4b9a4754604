"""Training pairs and the MAP fit of crowdgp's heading-frame residual model.

Pairs (:func:`residual_pairs`): for a pedestrian observed at consecutive steps ``z_0 .. z_{T-1}``
one pair per ``s = 1 .. T-2`` (a mean velocity needs ``v_{s-1}``, the target needs ``z_{s+1}``):
input ``x_s`` and target ``y_s`` of :mod:`crowdgp.models.motion_gp.correction`, the neighbours being the
``universe`` pedestrians present at that frame, the goal the pedestrian's true goal
(:func:`crowdgp.models.features.true_goals`, training only). Only frames before ``frame_stop``.

Fit (:func:`fit_residual`): inducing inputs are k-means centres of the training inputs (seeded
Lloyd iterations, ``config.map_seed``); the hyperparameters of both GPs maximise the NumPyro
model's log joint (``numpyro.infer.util.log_density``: DTC marginal likelihood + weak priors) with
scipy's L-BFGS-B on the jitted value and gradient over log-parameters, as
:mod:`crowdgp.inference.map_fit` does for the paper's model.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
from numpy.typing import NDArray
from numpyro.infer.util import log_density

from crowdgp.config import Config
from crowdgp.models.features import true_goals
from crowdgp.models.motion_gp.inputs import mean_velocity
from crowdgp.models.motion_gp.correction import (
    DTCPredictor,
    GPHyper,
    agent_input,
    dtc_precompute,
    residual_model,
    target_of,
)
from crowdgp.models.motion_gp.options import MotionGPOptions
from crowdgp.scene import Scene


class ResidualPairs(NamedTuple):
    """Training pairs: ``x (n, D)``, ``y (n, 2)`` px/step, ``ped_ids (n,)``, ``frames (n,)``."""

    x: NDArray[np.float64]
    y: NDArray[np.float64]
    ped_ids: NDArray[np.int64]
    frames: NDArray[np.int64]


class ResidualFit(NamedTuple):
    """The fitted model.

    Attributes:
        opts: model options. predictor: DTC predictive (hyperparameters inside).
        objective: log joint at the MAP. converged: L-BFGS-B success. num_pairs: training pairs.
        goal_counts: ``(G,)`` training pedestrians per true goal (not used by the predictor).
    """

    opts: MotionGPOptions
    predictor: DTCPredictor
    objective: float
    converged: bool
    num_pairs: int
    goal_counts: NDArray[np.int64]

    @property
    def hyper(self) -> GPHyper:
        return self.predictor.hyper


def residual_pairs(scene: Scene, ped_ids: NDArray, universe_ids: NDArray, opts: MotionGPOptions,
                   config: Config, frame_stop: int | None = None) -> ResidualPairs:
    """Pairs of ``ped_ids`` with neighbours from ``universe_ids`` (module docstring)."""
    goals = true_goals(scene, np.asarray(ped_ids), config.goal_heading_steps, config.goal_stop_rule)
    ucols = np.asarray([scene.ped_index(int(p)) for p in universe_ids])
    stop = len(scene.frames) if frame_stop is None else scene.frame_index(frame_stop)
    ego, u, v, rows_, own, gl, pid_, fr = [], [], [], [], [], [], [], []
    for pid, g in zip(ped_ids, goals):
        col = scene.ped_index(int(pid))
        rows = np.flatnonzero(scene.present[:stop, col])
        if len(rows) < 3 or g < 0:
            continue
        z = scene.px[rows, col]
        vel = np.diff(z, axis=0)
        ubar = mean_velocity(vel, opts.velocity_window)  # ubar[j] averages vel[..j]
        s = np.arange(1, len(z) - 1)
        ego.append(z[s]), u.append(ubar[s - 1]), v.append(vel[s]), rows_.append(rows[s])
        own.append(np.full(len(s), col)), gl.append(np.full(len(s), g))
        pid_.append(np.full(len(s), pid)), fr.append(scene.frames[rows[s]])
    ego, u, v, rows_, own, gl = map(np.concatenate, (ego, u, v, rows_, own, gl))
    valid = scene.present[rows_][:, ucols] & (ucols[None, :] != own[:, None])
    others = np.where(valid[..., None], scene.px[rows_][:, ucols], 0.0)
    x, y = _inputs_targets(ego, u, v, others, valid, scene.destinations_px[gl], opts,
                           config.grid_size, config.window_px)
    return ResidualPairs(np.asarray(x), np.asarray(y), np.concatenate(pid_), np.concatenate(fr))


@functools.partial(jax.jit, static_argnames=("opts", "grid_size", "window_px"))
def _inputs_targets(ego, u, v, others, valid, goal_px, opts, grid_size, window_px):
    def one(e, uu, vv, o, ok, gp):
        x, _, h, n = agent_input(e, uu, o, ok, gp, opts, grid_size, window_px)
        return x, target_of(vv, uu, h, n, opts)

    return jax.vmap(one)(ego, u, v, others, valid, goal_px)


def inducing_points(x: NDArray, num: int, seed: int, iters: int = 15) -> NDArray[np.float64]:
    """``(m, D)`` k-means centres of ``x`` (``m = min(num, distinct rows)``), seeded Lloyd."""
    uniq = np.unique(x, axis=0)
    m = min(num, len(uniq))
    rng = np.random.default_rng(seed)
    centres = uniq[rng.choice(len(uniq), m, replace=False)]
    for _ in range(iters):
        d = ((x[:, None] - centres[None]) ** 2).sum(-1)
        lab = d.argmin(1)
        for k in range(m):
            if np.any(lab == k):
                centres[k] = x[lab == k].mean(0)
    return centres


def _unpack(u, d: int) -> dict:
    u = u.reshape(2, d + 3)
    return {
        "sigma_f": jnp.exp(u[:, 0]),
        "lengthscale": jnp.exp(u[:, 1 : 1 + d]),
        "sigma_n": jnp.exp(u[:, 1 + d]),
        "mean": u[:, 2 + d],
    }


@functools.partial(jax.jit, static_argnames=("jitter",))
def _neg_log_joint(u, x, y, z, jitter):
    params = _unpack(u, x.shape[1])
    logp, _ = log_density(residual_model, (x, y, z), {"jitter": jitter}, params)
    return -logp


_value_and_grad = jax.jit(jax.value_and_grad(_neg_log_joint), static_argnames=("jitter",))


def fit_residual(pairs: ResidualPairs, opts: MotionGPOptions, config: Config,
                 goal_counts: NDArray | None = None) -> ResidualFit:
    """MAP hyperparameters of both GPs and the DTC predictive (module docstring)."""
    x, y = jnp.asarray(pairs.x), jnp.asarray(pairs.y)
    d = x.shape[1]
    z = jnp.asarray(inducing_points(pairs.x, opts.num_inducing, config.map_seed))
    std = np.maximum(pairs.y.std(0), 1e-2)
    u0 = np.concatenate([
        np.concatenate([[np.log(std[a])], np.zeros(d), [np.log(std[a] / 2)], [pairs.y[:, a].mean()]])
        for a in range(2)
    ])
    one = [(np.log(1e-3), np.log(1e3))] + [(np.log(1e-2), np.log(1e3))] * d
    one += [(np.log(1e-3), np.log(1e3)), (-1e3, 1e3)]
    bounds = one * 2

    def fun(u):
        val, grad = _value_and_grad(jnp.asarray(u), x, y, z, opts.jitter)
        if not np.isfinite(float(val)):
            return 1e30, np.zeros_like(u)
        return float(val), np.asarray(grad, np.float64)

    res = scipy.optimize.minimize(fun, u0, jac=True, method="L-BFGS-B", bounds=bounds,
                                  options={"maxiter": 300, "ftol": 1e-9})
    hyper = GPHyper(**_unpack(jnp.asarray(res.x), d))
    pred = dtc_precompute(hyper, x, y, z, opts.jitter)
    counts = np.zeros(0, np.int64) if goal_counts is None else np.asarray(goal_counts)
    return ResidualFit(opts, pred, -float(res.fun), bool(res.success), len(pairs.y), counts)


def fit_on(scene: Scene, ped_ids: NDArray, universe_ids: NDArray, opts: MotionGPOptions,
           config: Config, frame_stop: int | None = None) -> ResidualFit:
    """Pairs of ``ped_ids`` and the fit, in one call."""
    pairs = residual_pairs(scene, ped_ids, universe_ids, opts, config, frame_stop)
    goals = true_goals(scene, np.asarray(ped_ids), config.goal_heading_steps, config.goal_stop_rule)
    counts = np.bincount(goals[goals >= 0], minlength=scene.num_goals)
    return fit_residual(pairs, opts, config, counts)
