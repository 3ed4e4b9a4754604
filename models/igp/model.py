"""Interacting Gaussian processes (IGP; Trautman & Krause 2010), the ICRA 2017 paper's variant.

Joint density over the future paths of all agents (Trautman & Krause 2010, eq. 3):

    p(f^1..f^N | z) = (1/Z) psi(f^1..f^N) prod_i p(f^i | z^i)

- ``p(f^i | z^i)``: independent GP posteriors per agent and axis over time (kernel in
  :mod:`crowdgp.models.igp.kernels`), conditioned on the agent's own observed prefix and on one
  extra noisy *goal observation* at its estimated arrival time.
- Goal (Vemula et al. 2017, Sec. V-B): a pedestrian's goal is unknown; it is placed along the
  average heading of its last ``heading_steps`` observed steps, ``D`` pixels ahead (``D`` chosen
  on the training pedestrians, :mod:`crowdgp.inference.igp.fit`), reached at
  ``T = t + D / speed`` (speed: mean observed speed, px/step). The goal is therefore a point of the
  constant-velocity line at time ``T``: ``D`` sets how far out that anchor sits. The robot knows
  its goal. Below :data:`MIN_SPEED_PX` (a standing agent) no goal is placed.
- Interaction potential over unordered pairs and the future steps ``tau = t+1..t+H``:

      log psi = sum_{i<j} sum_tau log(1 - alpha exp(-|f^i(tau) - f^j(tau)|^2 / (2 h^2)))

- Inference: ``K`` samples from each agent's posterior (joint over the ``H`` steps); sample ``k``
  of every agent is joint sample ``k``, weighted by ``psi`` (importance weights, since the samples
  come from the product of the independent posteriors). Point: the highest-weight sample
  (``"map"``, Trautman's formulation) or the weighted mean. Weight degeneracy is reported as the
  effective sample size ``1 / sum w_k^2``.

Conventions (measured on the 50 ETH training pedestrians, :func:`crowdgp.inference.igp.fit.
design_study`): time is relative to the prediction step (``tau = s - t``: the linear kernel's
origin is ``t``) and positions are centred on the mean of the agent's *observed* positions (its
prefix up to ``t``; zero prior mean). Training-set error of the goal-free GP mean extrapolation,
hyperparameters refit for each convention, 248 cases, mean over H in {1, 2, 5, 10, 20} of the
ADE (px): centre mean / origin t 9.30 (chosen); mean / first step 9.48; last position / first
step 9.68; last / centroid time 9.74; mean / centroid time 9.99; last / t 10.01 (the "straight
line through the current position" prior); none / first 12.99; none / t 14.00. The winner's fitted
Matern part is long and large (y: l = 30.7 steps, 11238 px^2), close to the public IGP values,
which suggests that code did not centre on the last position either.

All arrays are padded to fixed sizes by the caller (masks say what is real); everything here is
pure JAX, float64, written for one agent or one sample and vmapped.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from crowdgp.models.igp.kernels import AxisHyper, cross_covariance, gram
from jax import Array
from jax.scipy.linalg import cho_solve, solve_triangular
from jax.typing import ArrayLike

#: diagonal jitter on posterior covariances before their Cholesky factor, px^2 (0.001 px sd)
JITTER_PX2 = 1e-6
#: below this mean observed speed (px/step) an agent is standing: no goal observation is placed
MIN_SPEED_PX = 0.5
LOG_2PI = float(np.log(2.0 * np.pi))


class IGPHyperparams(NamedTuple):
    """Hyperparameters of both axes; each field is ``(2,)``: index 0 = x (column), 1 = y (row).

    Attributes:
        lengthscale: Matern 5/2 lengthscale, steps.
        matern_var: Matern variance, px^2.
        linear_var: variance of the linear trend's slope, px^2 / step^2.
        noise_var: observation noise variance, px^2.
    """

    lengthscale: ArrayLike
    matern_var: ArrayLike
    linear_var: ArrayLike
    noise_var: ArrayLike

    def axis(self, i: int) -> AxisHyper:
        """The :class:`AxisHyper` of axis ``i`` (0 = x, 1 = y)."""
        return AxisHyper(*(jnp.asarray(v)[i] for v in self))

    def as_axes(self) -> AxisHyper:
        """An :class:`AxisHyper` whose leaves have a leading axis of size 2 (for ``vmap``)."""
        return AxisHyper(*(jnp.asarray(v, dtype=jnp.float64) for v in self))

    def to_dict(self) -> dict[str, list[float]]:
        return {name: np.asarray(v, dtype=float).tolist() for name, v in self._asdict().items()}


class GoalSpec(NamedTuple):
    """How an unknown goal is placed (the paper's variant of IGP).

    Attributes:
        distance_px: ``D``, how far ahead along the heading, pixels (``inf``: to the box edge).
        noise_var: variance of the goal observation, px^2.
        box_lo, box_hi: ``(2,)`` the scene's extent, pixels; the goal is never placed beyond it
            (``-inf`` / ``inf``: no box).
    """

    distance_px: ArrayLike
    noise_var: ArrayLike
    box_lo: ArrayLike
    box_hi: ArrayLike


class Goal(NamedTuple):
    """One agent's goal observation. ``position`` ``(2,)`` px; ``arrival`` steps after ``t``;
    ``valid`` whether it is used (``False`` for a standing agent)."""

    position: Array
    arrival: Array
    valid: Array


class IGPResult(NamedTuple):
    """Everything one IGP prediction computes. ``Hp`` is the padded horizon, ``Np`` the padded
    number of agents (callers slice ``[:H, :N]``); positions in pixels.

    Attributes:
        map_px: ``(Hp, Np, 2)`` the highest-weight joint sample.
        weighted_mean_px: ``(Hp, Np, 2)`` the psi-weighted mean of the joint samples.
        gp_mean_px: ``(Hp, Np, 2)`` the independent GP posterior means (no interaction).
        samples_px: ``(K, Hp, Np, 2)`` the joint samples before weighting.
        resampled_px: ``(K, Hp, Np, 2)`` samples drawn by weight (multinomial, with replacement).
        log_weights: ``(K,)`` normalised log importance weights (``logsumexp == 0``).
        log_psi: ``(K,)`` unnormalised ``log psi`` of each joint sample.
        ess: effective sample size ``1 / sum w^2`` (1..K).
        goals: the goal observation of every agent (fields ``(Np, 2)``, ``(Np,)``, ``(Np,)``).
    """

    map_px: Array
    weighted_mean_px: Array
    gp_mean_px: Array
    samples_px: Array
    resampled_px: Array
    log_weights: Array
    log_psi: Array
    ess: Array
    goals: Goal


# --- GP algebra (one axis) ------------------------------------------------------------------


def log_marginal_likelihood(tau: ArrayLike, y: ArrayLike, mask: ArrayLike, hp: AxisHyper) -> Array:
    """``log N(y | 0, K + s_n^2 I)`` of one track's axis; padded entries (``mask`` False) ignored.

    Args:
        tau: ``(n,)`` times, steps. y: ``(n,)`` centred positions, px (any value where masked).
        mask: ``(n,)`` bool. hp: one axis' hyperparameters.

    Returns:
        scalar; ``-inf`` instead of NaN when the Cholesky factor fails.
    """
    mask = jnp.asarray(mask, dtype=bool)
    y = jnp.where(mask, jnp.asarray(y), 0.0)
    chol = jnp.linalg.cholesky(gram(tau, hp, mask))
    alpha = cho_solve((chol, True), y)
    value = (
        -0.5 * y @ alpha
        - jnp.sum(jnp.log(jnp.diag(chol)))
        - 0.5 * jnp.sum(mask) * LOG_2PI
    )
    return jnp.where(jnp.isfinite(value), value, -jnp.inf)


def posterior(
    tau_obs: ArrayLike,
    y_obs: ArrayLike,
    mask: ArrayLike,
    noise: ArrayLike,
    tau_test: ArrayLike,
    hp: AxisHyper,
) -> tuple[Array, Array]:
    """GP posterior of the latent path at ``tau_test``: mean ``(m,)`` and covariance ``(m, m)``.

    Args:
        tau_obs, y_obs, mask, noise: ``(n,)`` observation times (steps), values (px), validity
            and per-observation noise variance (px^2).
        tau_test: ``(m,)`` prediction times, steps.
    """
    mask = jnp.asarray(mask, dtype=bool)
    y = jnp.where(mask, jnp.asarray(y_obs), 0.0)
    chol = jnp.linalg.cholesky(gram(tau_obs, hp, mask, noise))
    k_ns = jnp.where(mask[:, None], cross_covariance(tau_obs, tau_test, hp), 0.0)
    mean = k_ns.T @ cho_solve((chol, True), y)
    v = solve_triangular(chol, k_ns, lower=True)
    cov = cross_covariance(tau_test, tau_test, hp) - v.T @ v
    return mean, 0.5 * (cov + cov.T)


# --- goal of one agent ------------------------------------------------------------------------


def observed_mean(positions: ArrayLike, observed: ArrayLike) -> Array:
    """Mean ``(2,)`` of the observed positions ``(T, 2)`` (mask ``(T,)``), px: the GP's centre."""
    observed = jnp.asarray(observed, dtype=bool)
    total = jnp.sum(jnp.where(observed[:, None], jnp.asarray(positions), 0.0), axis=0)
    return total / jnp.maximum(jnp.sum(observed), 1)


def mean_speed(positions: ArrayLike, observed: ArrayLike) -> Array:
    """Mean length of the observed one-step moves (consecutive observed columns), px/step."""
    positions = jnp.asarray(positions)
    observed = jnp.asarray(observed, dtype=bool)
    pair = observed[1:] & observed[:-1]
    steps = jnp.linalg.norm(jnp.where(pair[:, None], jnp.diff(positions, axis=0), 0.0), axis=-1)
    return jnp.sum(steps) / jnp.maximum(jnp.sum(pair), 1)


def heading_velocity(positions: ArrayLike, observed: ArrayLike, heading_steps: int) -> Array:
    """Average velocity ``(2,)`` px/step over the last ``heading_steps`` observed steps.

    Uses the last observed position and the one ``k = min(heading_steps, n_obs - 1)`` observed
    positions earlier (fewer steps where fewer exist); history right-aligned, ``(T, 2)`` / ``(T,)``.
    """
    positions = jnp.asarray(positions)
    observed = jnp.asarray(observed, dtype=bool)
    t_len = observed.shape[0]
    rank = jnp.cumsum(observed[::-1])[::-1] - 1  # observed columns after this one
    k = jnp.minimum(heading_steps, jnp.sum(observed) - 1)
    pick = observed & (rank == k)
    cols = jnp.arange(t_len)
    back = jnp.sum(jnp.where(pick[:, None], positions, 0.0), axis=0)
    back_col = jnp.sum(jnp.where(pick, cols, 0))
    last_col = jnp.max(jnp.where(observed, cols, -1))
    last = positions[last_col]
    return (last - back) / jnp.maximum(last_col - back_col, 1)


def distance_to_box(point: ArrayLike, direction: ArrayLike, lo: ArrayLike, hi: ArrayLike) -> Array:
    """Distance along the unit ``direction`` from ``point`` to the edge of the box ``[lo, hi]``
    (px); ``inf`` for an unbounded box, ``<= 0`` when the point is already past the edge."""
    point, direction = jnp.asarray(point), jnp.asarray(direction)
    edge = jnp.where(direction > 0, hi, lo)
    safe = jnp.where(direction == 0, 1.0, direction)
    s = jnp.where(direction == 0, jnp.inf, (edge - point) / safe)
    return jnp.min(s)


def heading_goal(
    positions: ArrayLike,
    observed: ArrayLike,
    known_goal: ArrayLike,
    has_known_goal: ArrayLike,
    spec: GoalSpec,
    heading_steps: int,
) -> Goal:
    """The goal observation of one agent (position px, arrival steps after ``t``, validity).

    Unknown goal: ``current + D * heading / |heading|`` with ``D = min(spec.distance_px, distance
    to the box edge)``, at least one step's travel. Known goal (the robot): ``known_goal``.
    Arrival ``T = |goal - current| / speed`` with the mean observed speed; no goal (``valid``
    False) when the speed or the heading is below :data:`MIN_SPEED_PX`.
    """
    positions = jnp.asarray(positions)
    observed = jnp.asarray(observed, dtype=bool)
    current = positions[-1]
    speed = mean_speed(positions, observed)
    velocity = heading_velocity(positions, observed, heading_steps)
    heading_norm = jnp.linalg.norm(velocity)
    direction = velocity / jnp.maximum(heading_norm, 1e-12)
    ahead = jnp.minimum(spec.distance_px, distance_to_box(current, direction, spec.box_lo, spec.box_hi))
    ahead = jnp.maximum(ahead, speed)
    guessed = current + ahead * direction
    goal = jnp.where(has_known_goal, jnp.asarray(known_goal), guessed)
    moving = speed >= MIN_SPEED_PX
    valid = moving & (has_known_goal | (heading_norm >= MIN_SPEED_PX))
    arrival = jnp.linalg.norm(goal - current) / jnp.maximum(speed, MIN_SPEED_PX)
    return Goal(goal, jnp.maximum(arrival, 1.0), valid)


def agent_posterior_cov(
    positions: ArrayLike,
    observed: ArrayLike,
    goal: Goal,
    hyper: IGPHyperparams,
    goal_noise_var: ArrayLike,
    horizon: int,
) -> tuple[Array, Array]:
    """Independent GP posterior of one agent over the next ``horizon`` steps.

    Args:
        positions: ``(T, 2)`` right-aligned history (column ``T-1`` is ``t``, observed), px;
            any finite value where not observed.
        observed: ``(T,)`` bool.
        goal: this agent's goal observation (used when ``goal.valid``).
        hyper: both axes' hyperparameters. goal_noise_var: px^2. horizon: static ``H``.

    Returns:
        mean ``(H, 2)`` px (absolute), and each axis' posterior covariance ``(2, H, H)``; the
        leading ``h x h`` block is the covariance over the first ``h`` steps.
    """
    positions = jnp.asarray(positions)
    observed = jnp.asarray(observed, dtype=bool)
    t_len = observed.shape[0]
    centre = observed_mean(positions, observed)
    tau_hist = jnp.arange(t_len, dtype=jnp.float64) - (t_len - 1)
    tau_obs = jnp.concatenate([tau_hist, goal.arrival[None]])
    y_obs = jnp.concatenate([positions - centre, (goal.position - centre)[None]], axis=0)
    mask = jnp.concatenate([observed, goal.valid[None]])
    tau_test = jnp.arange(1, horizon + 1, dtype=jnp.float64)

    def one_axis(y, hp):
        noise = jnp.concatenate([jnp.full(t_len, hp.noise_var), jnp.asarray(goal_noise_var)[None]])
        return posterior(tau_obs, y, mask, noise, tau_test, hp)

    mean, cov = jax.vmap(one_axis, in_axes=(1, 0))(y_obs, hyper.as_axes())
    return mean.T + centre, cov


def agent_posterior(
    positions: ArrayLike,
    observed: ArrayLike,
    goal: Goal,
    hyper: IGPHyperparams,
    goal_noise_var: ArrayLike,
    horizon: int,
) -> tuple[Array, Array]:
    """:func:`agent_posterior_cov` with the Cholesky factors ``(2, H, H)`` of each axis' posterior
    covariance (plus :data:`JITTER_PX2`) instead of the covariance."""
    mean, cov = agent_posterior_cov(positions, observed, goal, hyper, goal_noise_var, horizon)
    return mean, jnp.linalg.cholesky(cov + JITTER_PX2 * jnp.eye(horizon))


# --- interaction potential -------------------------------------------------------------------


def log_interaction_potential(
    paths: ArrayLike, agent_mask: ArrayLike, step_mask: ArrayLike, alpha: float, h: float
) -> Array:
    """``log psi`` of one joint sample (Trautman & Krause 2010, eq. 4), each unordered pair once.

    Args:
        paths: ``(H, N, 2)`` positions of every agent at the future steps, px.
        agent_mask: ``(N,)`` bool, real agents. step_mask: ``(H,)`` bool, steps counted.
        alpha: depth of the potential in [0, 1). h: its width, px.

    Returns:
        ``sum_{i<j} sum_tau log(1 - alpha exp(-|f_i(tau) - f_j(tau)|^2 / (2 h^2)))`` (<= 0).
    """
    paths = jnp.asarray(paths)
    n = paths.shape[1]
    agent_mask = jnp.asarray(agent_mask, dtype=bool)
    if n < 2:
        return jnp.zeros((), paths.dtype)
    # the unordered pairs (i, i + k) for k = 1 .. N-1, by static slices: half the exp / log1p of
    # the full (H, N, N) square, which dominated IGP's time on XLA CPU
    diff = jnp.concatenate([paths[:, k:] - paths[:, :-k] for k in range(1, n)], axis=1)  # (H, N(N-1)/2, 2)
    both = jnp.concatenate([agent_mask[k:] & agent_mask[:-k] for k in range(1, n)])
    terms = jnp.log1p(-alpha * jnp.exp(-jnp.sum(diff**2, axis=-1) / (2.0 * h**2)))
    use = both[None, :] & jnp.asarray(step_mask, dtype=bool)[:, None]
    return jnp.sum(jnp.where(use, terms, 0.0))


def effective_sample_size(log_weights: ArrayLike) -> Array:
    """``1 / sum_k w_k^2`` of (possibly unnormalised) log weights ``(K,)``: K when all are equal,
    1 when one sample carries all the weight."""
    log_w = jnp.asarray(log_weights)
    log_w = log_w - jax.scipy.special.logsumexp(log_w)
    return 1.0 / jnp.sum(jnp.exp(2.0 * log_w))


# --- the joint prediction --------------------------------------------------------------------


@partial(jax.jit, static_argnames=("num_samples", "horizon_pad", "heading_steps"))
def igp_predict(
    history: ArrayLike,
    observed: ArrayLike,
    agent_mask: ArrayLike,
    known_goal: ArrayLike,
    has_known_goal: ArrayLike,
    hyper: IGPHyperparams,
    spec: GoalSpec,
    alpha: ArrayLike,
    h: ArrayLike,
    horizon: ArrayLike,
    key: Array,
    *,
    num_samples: int,
    horizon_pad: int,
    heading_steps: int,
) -> IGPResult:
    """IGP joint prediction of a (padded) crowd.

    Args:
        history: ``(Np, Tp, 2)`` right-aligned histories, px; finite everywhere (0 where not
            observed); padded agents may hold anything.
        observed: ``(Np, Tp)`` bool; every real agent is observed at column ``Tp-1`` (frame t).
        agent_mask: ``(Np,)`` bool, real agents.
        known_goal: ``(Np, 2)`` px, the goal of agents that know it (the robot).
        has_known_goal: ``(Np,)`` bool.
        hyper: GP hyperparameters. spec: how unknown goals are placed.
        alpha, h: interaction potential depth and width (px).
        horizon: ``H <= horizon_pad``, the steps that enter psi (traced: no recompile per H).
        key: PRNG key; the same key gives the same result.
        num_samples: ``K`` (static). horizon_pad: padded ``H`` (static). heading_steps: static.

    Returns:
        :class:`IGPResult` (padded: slice ``[:H, :N]``).
    """
    goals, mean, cov = _prepare(history, observed, agent_mask, known_goal, has_known_goal, hyper, spec,
                                heading_steps, horizon_pad)
    chol = jnp.linalg.cholesky(cov + JITTER_PX2 * jnp.eye(horizon_pad))
    return _weigh(goals, mean, chol, agent_mask, alpha, h, horizon, key, num_samples, horizon_pad)


def _prepare(history, observed, agent_mask, known_goal, has_known_goal, hyper, spec, heading_steps, horizon_pad):
    """Goals and the independent posteriors ``(Np, Hp, 2)``, ``(Np, 2, Hp, Hp)`` of a padded crowd."""
    agent_mask = jnp.asarray(agent_mask, dtype=bool)
    real = jnp.asarray(observed, dtype=bool) & agent_mask[:, None]
    history = jnp.where(real[..., None], jnp.asarray(history, dtype=jnp.float64), 0.0)
    # a padded agent is "observed" at t alone, at 0: every factorisation stays well posed
    observed = real.at[:, -1].set(True)
    goals = jax.vmap(heading_goal, in_axes=(0, 0, 0, 0, None, None))(
        history, observed, known_goal, has_known_goal, spec, heading_steps
    )
    goals = goals._replace(valid=goals.valid & agent_mask)
    mean, cov = jax.vmap(agent_posterior_cov, in_axes=(0, 0, 0, None, None, None))(
        history, observed, goals, hyper, spec.noise_var, horizon_pad
    )  # (Np, Hp, 2), (Np, 2, Hp, Hp)
    return goals, mean, cov


def _joint_samples(mean, chol, key, num_samples, horizon_pad):
    """``(K, Hp, Np, 2)`` joint samples of the independent posteriors (``mean`` ``(Np, Hp, 2)``,
    ``chol`` ``(Np, 2, Hp, Hp)``) and the key of the resampling draw."""
    n_pad = mean.shape[0]
    key_draw, key_resample = jax.random.split(key)
    eps = jax.random.normal(key_draw, (num_samples, n_pad, 2, horizon_pad), dtype=jnp.float64)
    dev = jnp.einsum("naij,knaj->kina", chol, eps)  # (K, Hp, Np, 2)
    return jnp.transpose(mean, (1, 0, 2))[None] + dev, key_resample


def _weigh_samples(goals, mean, samples, key_resample, agent_mask, alpha, h, horizon, num_samples) -> IGPResult:
    """psi weights of joint ``samples`` over their first ``horizon`` steps, the points and the
    resampled set."""
    agent_mask = jnp.asarray(agent_mask, dtype=bool)
    if isinstance(horizon, int):  # a static H: the steps past it are not computed at all
        weighed, steps = samples[:, :horizon], jnp.ones(horizon, dtype=bool)
    else:  # a traced H (igp_predict): every padded step, masked
        weighed, steps = samples, jnp.arange(1, samples.shape[1] + 1) <= horizon
    log_psi = jax.vmap(log_interaction_potential, in_axes=(0, None, None, None, None))(
        weighed, agent_mask, steps, alpha, h
    )
    log_w = log_psi - jax.scipy.special.logsumexp(log_psi)
    w = jnp.exp(log_w)
    picks = jax.random.categorical(key_resample, log_w, shape=(num_samples,))
    return IGPResult(
        map_px=samples[jnp.argmax(log_w)],
        weighted_mean_px=jnp.einsum("k,kina->ina", w, samples),
        gp_mean_px=jnp.transpose(mean, (1, 0, 2)),
        samples_px=samples,
        resampled_px=samples[picks],
        log_weights=log_w,
        log_psi=log_psi,
        ess=1.0 / jnp.sum(w**2),
        goals=goals,
    )


def _weigh(goals, mean, chol, agent_mask, alpha, h, horizon, key, num_samples, horizon_pad) -> IGPResult:
    """Joint samples from the posteriors and their psi weights over the first ``horizon`` steps."""
    samples, key_resample = _joint_samples(mean, chol, key, num_samples, horizon_pad)
    return _weigh_samples(goals, mean, samples, key_resample, agent_mask, alpha, h, horizon, num_samples)


def horizon_pad_of(horizon: int, minimum: int = 8) -> int:
    """The padded horizon of ``H``: the smallest power of two ``>= max(H, minimum)``."""
    n = max(int(horizon), minimum)
    return 1 << (n - 1).bit_length()


@partial(jax.jit, static_argnames=("num_samples", "horizons", "heading_steps", "min_horizon_pad"))
def igp_predict_horizons(
    history: ArrayLike,
    observed: ArrayLike,
    agent_mask: ArrayLike,
    known_goal: ArrayLike,
    has_known_goal: ArrayLike,
    hyper: IGPHyperparams,
    spec: GoalSpec,
    alpha: ArrayLike,
    h: ArrayLike,
    key: Array,
    *,
    num_samples: int,
    horizons: tuple[int, ...],
    heading_steps: int,
    min_horizon_pad: int = 8,
) -> tuple[IGPResult, ...]:
    """:func:`igp_predict` for several horizons in one call: one :class:`IGPResult` per ``H``.

    The same numbers as one :func:`igp_predict` call per ``H`` with ``horizon_pad =
    horizon_pad_of(H)`` and the same key (up to float round-off): the goals and the history's
    factorisation are shared, the posterior over ``Hp`` steps is the leading block of the one over
    the longest padded horizon, and each padded horizon draws its own normals from the key as
    :func:`igp_predict` does. Result ``i`` is padded to ``horizon_pad_of(horizons[i])`` steps.
    """
    pads = sorted({horizon_pad_of(hz, min_horizon_pad) for hz in horizons})
    goals, mean, cov = _prepare(history, observed, agent_mask, known_goal, has_known_goal, hyper, spec,
                                heading_steps, pads[-1])
    by_pad = {}
    for hp in pads:
        chol = jnp.linalg.cholesky(cov[..., :hp, :hp] + JITTER_PX2 * jnp.eye(hp))
        by_pad[hp] = (mean[:, :hp],) + _joint_samples(mean[:, :hp], chol, key, num_samples, hp)
    out = []
    for hz in horizons:
        m, samples, key_resample = by_pad[horizon_pad_of(hz, min_horizon_pad)]
        out.append(_weigh_samples(goals, m, samples, key_resample, agent_mask, alpha, h, hz, num_samples))
    return tuple(out)
