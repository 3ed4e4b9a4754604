"""Training windows and the MAP fit of crowdgp's motion prior (:mod:`crowdgp.models.motion_gp.prior`).

Windows (:func:`motion_windows`): for each training pedestrian's observed steps before
``frame_stop`` (consecutive rows of its track, as :func:`crowdgp.inference.motion_gp.correction_fit.residual_pairs`
reads them) and every ``stride``-th step ``t`` with at least one earlier step: the last
``history_steps`` positions up to ``z_t`` and the next ``horizon`` positions, both relative to
``z_t`` in the heading frame of the mean of the last ``velocity_window`` steps before ``t``
(:func:`frame_of_history`, also used at prediction time, so training and prediction read the
past the same way).

Fit (:func:`fit_motion`): the MAP of :func:`crowdgp.models.motion_gp.prior.motion_model`'s log
joint (``numpyro.infer.util.log_density``) with scipy's L-BFGS-B on the jitted value and gradient
over unconstrained parameters (logit phi, log sigma_d, log sigma_u, log sigma_r, log kappa,
log kappa_r, log pool), best of :data:`STARTS`, as in
:mod:`crowdgp.inference.motion_gp.correction_fit`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
from numpy.typing import NDArray
from numpyro.infer.util import log_density

from crowdgp.models.motion_gp.inputs import frame_of_history
from crowdgp.models.motion_gp.prior import MotionParams, motion_model, params_from_sites
from crowdgp.scene import Scene


class MotionWindows(NamedTuple):
    """``hist (W, L, 2)``, ``hist_mask (W, L)``, ``speed (W,)`` px/step, ``future (W, H, 2)``,
    ``future_mask (W, H)`` (px, heading frame, relative to ``z_t``); ``ped_ids (W,)``."""

    hist: NDArray[np.float64]
    hist_mask: NDArray[np.bool_]
    speed: NDArray[np.float64]
    future: NDArray[np.float64]
    future_mask: NDArray[np.bool_]
    ped_ids: NDArray[np.int64]


class MotionFit(NamedTuple):
    """MAP motion prior: ``params``, ``objective`` (log joint), ``converged``, ``num_windows``."""

    params: MotionParams
    objective: float
    converged: bool
    num_windows: int


def motion_windows(scene: Scene, ped_ids: NDArray, *, history_steps: int, velocity_window: int,
                   horizon: int, stride: int = 1, frame_stop: int | None = None,
                   heading_frame: bool = True) -> MotionWindows:
    """Training windows of ``ped_ids`` (module docstring)."""
    stop = len(scene.frames) if frame_stop is None else scene.frame_index(frame_stop)
    out = {k: [] for k in MotionWindows._fields}
    for pid in ped_ids:
        col = scene.ped_index(int(pid))
        z = scene.px[np.flatnonzero(scene.present[:stop, col]), col]
        for j in range(1, len(z) - 1, stride):
            h, n, hist, mask, speed = frame_of_history(z[: j + 1], history_steps, velocity_window,
                                                heading_frame)
            fut = z[j + 1 : j + 1 + horizon] - z[j]
            future = np.zeros((horizon, 2))
            fmask = np.zeros(horizon, bool)
            future[: len(fut)] = np.stack([fut @ h, fut @ n], -1)
            fmask[: len(fut)] = True
            for key, val in zip(MotionWindows._fields, (hist, mask, speed, future, fmask, int(pid))):
                out[key].append(val)
    if not out["hist"]:
        raise ValueError("motion_windows: no pedestrian has 3 observed steps before frame_stop")
    return MotionWindows(*(np.asarray(out[k]) for k in MotionWindows._fields))


def _sites(u, use_speed: bool, use_pool: bool, use_speed_noise: bool) -> dict:
    out = {"phi": jax.nn.sigmoid(u[0:2]), "sigma_d": jnp.exp(u[2:4]), "sigma_u": jnp.exp(u[4:6]),
           "sigma_r": jnp.exp(u[6:8])}
    i = 8
    if use_speed:
        out["kappa"] = jnp.exp(u[i : i + 2])
        i += 2
    if use_speed_noise:
        out["kappa_r"] = jnp.exp(u[i : i + 2])
        i += 2
    if use_pool:
        out["pool"] = jnp.exp(u[i])
    return out


def _neg_log_joint(u, hist, hist_mask, speed, future, future_mask, use_speed, use_pool,
                   use_speed_noise):
    sites = _sites(u, use_speed, use_pool, use_speed_noise)
    kw = {"use_speed": use_speed, "use_pool": use_pool, "use_speed_noise": use_speed_noise}
    logp, _ = log_density(motion_model, (hist, hist_mask, speed, future, future_mask), kw, sites)
    return -logp


_value_and_grad = jax.jit(jax.value_and_grad(_neg_log_joint),
                          static_argnames=("use_speed", "use_pool", "use_speed_noise"))

#: L-BFGS-B starts (logit phi, log sigma_d, log sigma_u, log sigma_r): the likelihood has a second
#: mode with white velocity jitter and no observation noise; the best of both starts is kept
STARTS = ((1.0, np.log(0.5), np.log(0.1), np.log(1.0)), (4.0, np.log(0.3), np.log(0.05), np.log(1.5)))


def fit_motion(windows: MotionWindows, use_speed: bool = True, use_pool: bool = True,
               use_speed_noise: bool = False) -> MotionFit:
    """MAP of the motion prior on ``windows`` (module docstring); ``use_speed``: fit ``kappa``,
    ``use_pool``: fit the per-agent pooling ``pool``, ``use_speed_noise``: fit ``kappa_r``."""
    flags = {"use_speed": use_speed, "use_pool": use_pool, "use_speed_noise": use_speed_noise}
    args = tuple(jnp.asarray(a) for a in windows[:5])

    def fun(u):
        val, grad = _value_and_grad(jnp.asarray(u), *args, **flags)
        if not np.isfinite(float(val)):
            return 1e30, np.zeros_like(u)
        return float(val), np.asarray(grad, np.float64)

    bounds = [(-8.0, 12.0)] * 2 + [(np.log(1e-4), np.log(1e2))] * (6 + 2 * use_speed
                                                                   + 2 * use_speed_noise)
    bounds += [(np.log(1e-2), np.log(1e4))] * use_pool
    best = None
    for start in STARTS:
        u0 = np.concatenate([np.repeat(start, 2)] + [np.log([0.5, 0.5])] * use_speed
                            + [np.log([0.5, 0.5])] * use_speed_noise
                            + ([np.log([5.0])] if use_pool else []))
        res = scipy.optimize.minimize(fun, u0, jac=True, method="L-BFGS-B", bounds=bounds,
                                      options={"maxiter": 500, "ftol": 1e-10})
        if best is None or res.fun < best.fun:
            best = res
    res = best
    params = params_from_sites(_sites(jnp.asarray(res.x), **flags))
    return MotionFit(params, -float(res.fun), bool(res.success), len(windows.hist))
