"""Fitting the IGP baseline on the training pedestrians: GP hyperparameters and the goal rule.

Hyperparameters (:func:`fit_hyperparams`): type-II maximum likelihood, per axis, of the sum of
per-track log marginal likelihoods with shared hyperparameters, over the training pedestrians'
whole tracks (``split.train_ids``), each track in the prediction convention of
:mod:`crowdgp.models.igp.model` (time relative to its last step, positions centred on its mean). Tracks are padded to one length and vmapped; L-BFGS-B (scipy) on ``jax.value_and_grad``
of a jitted objective over log-parameters within :data:`LOG_BOUNDS`.

Goal rule (:func:`goal_study`): among :data:`GOAL_DISTANCES_PX` x
:data:`GOAL_NOISE_SD_PX`, the goal placement with the smallest training-set error of the
independent GP mean extrapolation (every training track, every prediction step with a full
``max(config.horizons)`` future; score: mean over ``config.horizons`` of the ADE, px).
"Edge" is the distance along the heading to the edge of the training pedestrians' bounding box.

Measured on ETH (first 50 pedestrians, fitted hyperparameters, 248 prediction cases = every step
of a training track with >= 2 observations up to it and 20 after it; ADE in px at H = 1, 2, 5, 10,
20 and the score; the noise sd that is best for each distance):

    rule                          H=1   H=2   H=5   H=10  H=20  score
    no goal                       2.48  3.29  6.14  11.32 23.24  9.30
    D = 10 px, sd 10 px (chosen)  2.47  3.28  6.06  11.05 22.57  9.09
    D = 25 px, sd 10              2.48  3.29  6.10  11.17 22.87  9.18
    D = 50 px, sd 30              2.48  3.29  6.12  11.25 23.10  9.25
    D = 100 px, sd 30             2.50  3.32  6.16  11.21 23.04  9.25
    D = 200 px, sd 100            2.49  3.30  6.15  11.26 23.04  9.25
    D = 400 px, sd 100            2.50  3.32  6.22  11.47 23.75  9.45
    to the edge of the box, 100   2.49  3.31  6.17  11.31 23.20  9.29
    (to the edge, sd 3)           2.63  3.58  6.99  13.43 28.67 11.06

Capping a finite distance at the box changes the score by < 0.05 px. A goal far along the heading
hurts (a straight line to the scene's edge is a worse guess than the GP's own extrapolation); the
best is a near anchor: ``D`` is floored at one step's travel (mean speed ~13 px/step), so
``D = 10 px`` is one step ahead, a noisy constant-velocity point at ``T = t + 1`` (sd 10 px). The
gain over no goal is small (0.2 px of score, 0.7 px at H = 20). :func:`goal_study` is run by
``build_igp`` on the given scene's training pedestrians, so another scene gets its own choice.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
from crowdgp.models.igp.model import (
    GoalSpec,
    IGPHyperparams,
    agent_posterior,
    heading_goal,
    log_marginal_likelihood,
    posterior,
)
from crowdgp.models.igp.kernels import AxisHyper
from numpy.typing import NDArray

from crowdgp.config import Config
from crowdgp.scene import Scene

#: bounds of the natural-scale hyperparameters (lengthscale steps; variances px^2, px^2/step^2)
BOUNDS = {
    "lengthscale": (0.5, 1e3),
    "matern_var": (1e-2, 1e6),
    "linear_var": (1e-6, 1e4),
    "noise_var": (1e-4, 1e3),
}
LOG_BOUNDS = [tuple(np.log(b)) for b in BOUNDS.values()]
#: initial point of the optimiser (natural scale), and multiplicative restarts around it. One
#: start by default: on ETH, starts at scales 1, 5 and 0.2 reach the same optimum (summed log
#: likelihood equal to 1e-6), so more starts only cost time; pass ``restart_scales`` for more.
INIT = (10.0, 100.0, 1.0, 1.0)
RESTART_SCALES = (1.0,)

#: candidate goal distances (px); ``inf``: to the edge of the scene box
GOAL_DISTANCES_PX = (10.0, 25.0, 50.0, 100.0, 200.0, 400.0, float("inf"))
#: candidate goal-observation noise standard deviations (px)
GOAL_NOISE_SD_PX = (3.0, 10.0, 30.0, 100.0)


class Tracks(NamedTuple):
    """Training tracks padded to one length, right-aligned (last column = last observation).

    Attributes:
        px: ``(B, L, 2)`` positions, px (0 where padded). observed: ``(B, L)`` bool.
        ped_ids: ``(B,)``.
    """

    px: NDArray[np.float64]
    observed: NDArray[np.bool_]
    ped_ids: NDArray[np.int64]


class FitResult(NamedTuple):
    """Hyperparameters and how the optimiser ended.

    Attributes:
        hyper: the fitted :class:`IGPHyperparams`.
        log_likelihood: ``(2,)`` summed log marginal likelihood per axis at the optimum.
        converged: scipy's ``success`` of the best restart.
        at_bound: names of ``axis.parameter`` that ended on a bound (a warning sign).
        num_tracks: tracks used.
    """

    hyper: IGPHyperparams
    log_likelihood: NDArray[np.float64]
    converged: bool
    at_bound: tuple[str, ...]
    num_tracks: int


def training_tracks(scene: Scene, ped_ids: NDArray[np.int64], min_length: int = 2) -> Tracks:
    """The tracks of ``ped_ids`` (at least ``min_length`` observations), padded and right-aligned."""
    tracks = [scene.track(int(p)) for p in ped_ids]
    tracks = [t for t in tracks if len(t) >= min_length]
    if not tracks:
        raise ValueError(f"no training track has {min_length} or more observations")
    length = max(len(t) for t in tracks)
    px = np.zeros((len(tracks), length, 2))
    obs = np.zeros((len(tracks), length), dtype=bool)
    for b, t in enumerate(tracks):
        px[b, length - len(t) :] = t.px
        obs[b, length - len(t) :] = True
    return Tracks(px, obs, np.asarray([t.ped_id for t in tracks], dtype=np.int64))


def centre_and_times(
    px: NDArray, observed: NDArray, centre: str = "mean", origin: str = "last"
) -> tuple[NDArray, NDArray]:
    """Times ``(B, L)`` (steps) and centred positions ``(B, L, 2)`` of right-aligned tracks.

    Args:
        centre: ``"last"`` (subtract the last position: the prediction convention), ``"mean"``
            (the observed mean), ``"none"``.
        origin: time origin of the linear kernel, ``"last"`` (the last observed step, i.e. the
            prediction step ``t``), ``"first"`` (the track's first observation) or ``"mean"``
            (the mean observed step).
    """
    b, length = observed.shape
    cols = np.broadcast_to(np.arange(length, dtype=float), (b, length))
    if origin == "last":
        tau = cols - (length - 1)
    elif origin == "first":
        tau = cols - np.argmax(observed, axis=1)[:, None]
    elif origin == "mean":
        tau = cols - ((cols * observed).sum(1) / observed.sum(1))[:, None]
    else:
        raise ValueError(f"origin must be 'last', 'first' or 'mean', got {origin!r}")
    if centre == "last":
        offset = px[:, -1]
    elif centre == "mean":
        offset = (px * observed[..., None]).sum(1) / observed.sum(1)[:, None]
    elif centre == "none":
        offset = np.zeros((b, 2))
    else:
        raise ValueError(f"centre must be 'last', 'mean' or 'none', got {centre!r}")
    return tau, np.where(observed[..., None], px - offset[:, None], 0.0)


def _axis_lml(log_params, tau, y, mask):
    """Summed log marginal likelihood of one axis over padded tracks ``(B, L)``."""
    hp = AxisHyper(*jnp.exp(log_params))
    return jnp.sum(jax.vmap(log_marginal_likelihood, in_axes=(0, 0, 0, None))(tau, y, mask, hp))


@jax.jit
def _negative_lml(log_params, tau, y, mask):
    """Minus the summed log marginal likelihood of both axes; ``log_params`` ``(2, 4)`` (axis,
    [lengthscale, matern_var, linear_var, noise_var]), ``y`` ``(B, L, 2)``. The axes share no
    parameter, so one L-BFGS run over the 8 numbers is two independent fits in one (half the
    host round trips of two runs)."""
    per_axis = jax.vmap(_axis_lml, in_axes=(0, None, 2, None))(log_params, tau, y, mask)
    return -jnp.sum(per_axis)


_value_and_grad = jax.jit(jax.value_and_grad(_negative_lml))
_per_axis_lml = jax.jit(jax.vmap(_axis_lml, in_axes=(0, None, 2, None)))


def fit_hyperparams(
    scene: Scene,
    train_ids: NDArray[np.int64],
    *,
    centre: str = "mean",
    origin: str = "last",
    restart_scales: tuple[float, ...] = RESTART_SCALES,
) -> FitResult:
    """Type-II ML hyperparameters of both axes on the training pedestrians' tracks.

    Args:
        scene: the scene. train_ids: the training pedestrians (``split.train_ids``).
        centre, origin: the data convention (:func:`centre_and_times`); the defaults are the one
            IGP predicts with, the others exist for :func:`design_study`.
        restart_scales: one L-BFGS-B run per scale ``s`` from ``INIT`` with lengthscale and
            Matern variance times ``s`` and the linear variance over ``s``; the best is kept.
    """
    tracks = training_tracks(scene, train_ids)
    tau, y = centre_and_times(tracks.px, tracks.observed, centre, origin)
    tau, y, mask = jnp.asarray(tau), jnp.asarray(y), jnp.asarray(tracks.observed)

    def fun(theta):
        value, grad = _value_and_grad(jnp.asarray(theta.reshape(2, 4)), tau, y, mask)
        value = float(value)
        if not np.isfinite(value):
            return 1e300, np.zeros_like(theta)
        return value, np.asarray(grad, dtype=float).ravel()

    bounds = LOG_BOUNDS * 2
    lo, hi = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])
    best = None
    for scale in restart_scales:
        x0 = np.log(np.asarray(INIT) * np.array([scale, scale, 1.0 / scale, 1.0]))
        x0 = np.clip(np.tile(x0, 2), lo, hi)
        res = scipy.optimize.minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=bounds)
        if best is None or res.fun < best.fun:
            best = res
    theta = np.asarray(best.x).reshape(2, 4)
    at_bound = tuple(
        f"{axis}.{name}"
        for a, axis in enumerate("xy")
        for k, name in enumerate(BOUNDS)
        if min(theta[a, k] - LOG_BOUNDS[k][0], LOG_BOUNDS[k][1] - theta[a, k]) < 1e-3
    )
    lls = np.asarray(_per_axis_lml(jnp.asarray(theta), tau, y, mask))
    nat = np.exp(theta)
    hyper = IGPHyperparams(*(nat[:, k] for k in range(4)))
    return FitResult(hyper, lls, bool(best.success), at_bound, len(tracks.ped_ids))


# --- training-set studies ---------------------------------------------------------------------


class Cases(NamedTuple):
    """Prediction cases cut from training tracks: history up to ``t``, then the true future.

    Attributes:
        history: ``(C, L, 2)`` right-aligned px (0 where not observed). observed: ``(C, L)``.
        future: ``(C, Hmax, 2)`` true positions after ``t``, px.
    """

    history: NDArray[np.float64]
    observed: NDArray[np.bool_]
    future: NDArray[np.float64]


def prediction_cases(tracks: Tracks, horizon: int, min_history: int = 2) -> Cases:
    """Every step ``t`` of every track with ``min_history`` observations up to it and ``horizon``
    after it."""
    length = tracks.observed.shape[1]
    hist, obs, fut = [], [], []
    for px, ob in zip(tracks.px, tracks.observed):
        track = px[ob]
        for c in range(min_history - 1, len(track) - horizon):
            h = np.zeros((length, 2))
            o = np.zeros(length, dtype=bool)
            h[length - c - 1 :] = track[: c + 1]
            o[length - c - 1 :] = True
            hist.append(h)
            obs.append(o)
            fut.append(track[c + 1 : c + 1 + horizon])
    if not hist:
        raise ValueError(f"no training track is long enough for a {horizon}-step future")
    return Cases(np.asarray(hist), np.asarray(obs), np.asarray(fut))


def _ade(pred: NDArray, future: NDArray, horizons: tuple[int, ...]) -> NDArray:
    """ADE per horizon ``(len(horizons),)``, px, mean over cases; pred/future ``(C, Hmax, 2)``."""
    err = np.linalg.norm(pred - future, axis=-1)
    return np.asarray([err[:, :h].mean() for h in horizons])


@jax.jit
def _mean_no_goal(history, observed, tau_hist, offset, hyper_axes, tau_test):
    """Goal-free posterior means ``(C, Hmax, 2)``: histories ``(C, L, 2)`` already centred by
    ``offset (C, 2)``, times ``tau_hist (C, L)``, test times ``tau_test (C, Hmax)``."""

    def one(y, obs, tau, c, tt):
        def axis(ya, hp):
            return posterior(tau, ya, obs, jnp.full(tau.shape, hp.noise_var), tt, hp)[0]

        return jax.vmap(axis, in_axes=(1, 0))(y, hyper_axes).T + c

    return jax.vmap(one)(history, observed, tau_hist, offset, tau_test)


#: the data conventions compared by :func:`design_study`, (centre, origin)
CONVENTIONS = (
    ("mean", "last"),
    ("last", "last"),
    ("none", "last"),
    ("mean", "first"),
    ("last", "first"),
    ("none", "first"),
    ("mean", "mean"),
    ("last", "mean"),
)


def design_study(scene: Scene, train_ids: NDArray, config: Config) -> dict[str, NDArray]:
    """Training-set error of the goal-free GP extrapolation for each data convention.

    For each (centre, origin) of :data:`CONVENTIONS` the hyperparameters are refit, then every
    training prediction case is extrapolated by the posterior mean. Returns
    ``{"centre/origin": ADE per config.horizons (px)}``.
    """
    tracks = training_tracks(scene, train_ids)
    hmax = max(config.horizons)
    cases = prediction_cases(tracks, hmax)
    steps = np.arange(1, hmax + 1, dtype=float)
    out = {}
    for centre, origin in CONVENTIONS:
        fit = fit_hyperparams(scene, train_ids, centre=centre, origin=origin)
        tau, y = centre_and_times(cases.history, cases.observed, centre, origin)
        offset = cases.history[:, -1] - y[:, -1]  # the per-case centre
        tau_test = tau[:, -1:] + steps[None]  # test times in the same origin
        pred = _mean_no_goal(y, cases.observed, tau, offset, fit.hyper.as_axes(), tau_test)
        out[f"{centre}/{origin}"] = _ade(np.asarray(pred), cases.future, config.horizons)
    return out


class GoalChoice(NamedTuple):
    """The chosen goal rule and the table it was chosen from.

    Attributes:
        spec: the :class:`GoalSpec` IGP predicts with.
        table: rows ``(distance_px, boxed, noise_sd_px, ADE per config.horizons..., score)``;
            ``boxed`` 1: the distance is capped at the edge of the training box (distance
            ``inf``: exactly to the edge); the first row (distance NaN) is "no goal".
        score: the chosen rule's score (mean ADE over the horizons, px).
        num_cases: prediction cases it was measured on.
    """

    spec: GoalSpec
    table: NDArray[np.float64]
    score: float
    num_cases: int


def scene_box(scene: Scene, train_ids: NDArray) -> tuple[NDArray, NDArray]:
    """Bounding box ``(lo (2,), hi (2,))`` of the training pedestrians' positions, px."""
    px = np.concatenate([scene.track(int(p)).px for p in train_ids])
    return px.min(axis=0), px.max(axis=0)


def _goal_errors_fn(hmax: int, heading_steps: int):
    """A jitted ``(cases, hyper, specs, use_goal) -> (S, C, Hmax)`` displacement errors of the
    goal-conditioned GP mean for every candidate ``spec`` (leading axis ``S``), one XLA call
    (``lax.map`` over candidates keeps memory at one candidate's)."""

    @jax.jit
    def run(history, observed, future, hyper, specs, use_goal):
        def one_spec(args):
            spec, use = args

            def one_case(hist, obs):
                goal = heading_goal(hist, obs, jnp.zeros(2), False, spec, heading_steps)
                goal = goal._replace(valid=goal.valid & use)
                return agent_posterior(hist, obs, goal, hyper, spec.noise_var, hmax)[0]

            pred = jax.vmap(one_case)(history, observed)
            return jnp.linalg.norm(pred - future, axis=-1)

        return jax.lax.map(one_spec, (specs, use_goal))

    return run


def goal_study(
    scene: Scene,
    train_ids: NDArray,
    hyper: IGPHyperparams,
    config: Config,
    distances: tuple[float, ...] = GOAL_DISTANCES_PX,
    noise_sds: tuple[float, ...] = GOAL_NOISE_SD_PX,
) -> GoalChoice:
    """Choose the goal rule on the training pedestrians (see the module docstring).

    Candidates: "no goal", then every distance (finite ones both unbounded and capped at the
    training box; ``inf`` = to the box edge) x noise sd. Ties keep the earlier candidate.
    """
    tracks = training_tracks(scene, train_ids)
    hmax = max(config.horizons)
    cases = prediction_cases(tracks, hmax)
    lo, hi = scene_box(scene, train_ids)
    unbounded = (np.full(2, -np.inf), np.full(2, np.inf))
    rows = [(np.nan, 0.0, np.inf)]  # no goal
    specs = [GoalSpec(1.0, 1.0, *unbounded)]
    for dist in distances:
        for boxed in (False, True) if np.isfinite(dist) else (True,):
            for sd in noise_sds:
                rows.append((float(dist), float(boxed), float(sd)))
                specs.append(GoalSpec(float(dist), float(sd) ** 2, *((lo, hi) if boxed else unbounded)))
    stacked = GoalSpec(*(jnp.asarray(np.stack([np.asarray(f, float) for f in field])) for field in zip(*specs)))
    use_goal = jnp.arange(len(specs)) > 0
    run = _goal_errors_fn(hmax, config.igp_heading_steps)
    err = np.asarray(
        run(jnp.asarray(cases.history), jnp.asarray(cases.observed), jnp.asarray(cases.future),
            hyper, stacked, use_goal)
    )  # (S, C, Hmax)
    ade = np.stack([err[:, :, :h].mean(axis=(1, 2)) for h in config.horizons], axis=1)  # (S, nH)
    score = ade.mean(axis=1)
    best = int(np.argmin(score))
    table = np.column_stack([np.asarray(rows), ade, score])
    spec = GoalSpec(*(jnp.asarray(v, dtype=jnp.float64) for v in specs[best]))
    if best == 0:  # "no goal" wins: a goal that can never matter
        spec = spec._replace(noise_var=jnp.float64(1e12))
    return GoalChoice(spec, table, float(score[best]), len(cases.future))
