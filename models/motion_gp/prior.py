"""crowdgp's motion prior: a damped (Ornstein-Uhlenbeck) velocity process in the heading frame.

Beyond the paper. Each target axis ``a`` (along the heading, lateral to it) of
one pedestrian is a discrete-time linear-Gaussian state-space model, steps of one frame (px):

- preferred velocity ``u_{k+1} = u_k + w_u``, ``w_u ~ N(0, q_u)`` (persistence: a slow random walk);
- deviation ``d_{k+1} = phi d_k + w_d``, ``w_d ~ N(0, q_d)`` (a damped, Ornstein-Uhlenbeck-like
  velocity deviation that decays with ``phi``);
- position ``p_{k+1} = p_k + u_{k+1} + d_{k+1}``;
- observation ``y_k = p_k + e_k``, ``e_k ~ N(0, r)`` (annotation noise).

State ``s = (p, u, d)``: ``s_{k+1} = F s_k + w``, ``F = [[1, 1, phi], [0, 1, 0], [0, 0, phi]]``,
``Q = q_u [[1,1,0],[1,1,0],[0,0,0]] + q_d [[1,0,1],[0,0,0],[1,0,1]]`` (:func:`transition`).

The frame: positions relative to ``z_t`` (the prediction frame's position) in the heading frame of
the mean of the last ``K`` observed steps, which depends on the observed past only
(:func:`crowdgp.models.motion_gp.inputs.frame_of_history`).

History: a Kalman filter over the last ``L`` observed positions (:func:`kalman_filter`) with
diffuse position and preferred-velocity priors (``DIFFUSE`` px^2, px^2/step^2) and the stationary
deviation prior ``N(0, q_d / (1 - phi^2))`` gives the state at ``t``; the predictive moments of
``y_{t+1..t+H}`` follow in closed form (:func:`predictive_moments`; written out in the tests:
``Var p_k = a^T P a + q_u sum_i (k-i+1)^2 + q_d sum_i ((1-phi^(k-i+1))/(1-phi))^2``, ``a = (1, k,
sum_j phi^j)``). The variance grows like ``H^2`` from the velocity's uncertainty, ``H^3`` from the
random walk, ``H`` from the deviation — growth a time-independent noise (the paper) cannot have.

Heteroscedasticity: the innovations scale with the agent's speed (:func:`speed_scaled`,
``kappa``) and each agent's variances carry its own multiplier ``lambda``, partially pooled
(``InvGamma(pool + 1, pool)`` prior, posterior mean from the agent's own standardised history
innovations, :func:`pooled_scale`): the hierarchical answer to persistent per-pedestrian noise.

NumPyro model (:func:`motion_model`): priors below; the likelihood is the composite *marginal*
predictive likelihood ``prod_windows prod_k N(y_{t+k} | mu_k, var_k)`` over training windows —
each horizon's predictive density, which is what the calibration at each ``H`` measures.
Priors (weak): ``phi ~ Beta(2, 1)``, ``sqrt(q_d) ~ LogNormal(log 0.5, 1.5)`` px/step,
``sqrt(q_u) ~ LogNormal(log 0.1, 1.5)``, ``sqrt(r) ~ LogNormal(log 1, 1.5)`` px,
``kappa, kappa_r ~ LogNormal(log 0.5, 1.5)``, ``pool ~ LogNormal(log 5, 1.5)``.
"""

from __future__ import annotations

import contextlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from jax import Array
from jax.typing import ArrayLike

from crowdgp.models.motion_gp.correction import SPEED_UNIT

#: position prior variance of the filter, px^2 (diffuse: the first observation fixes the position)
DIFFUSE = 1e6
PHI_PRIOR = (2.0, 1.0)
QD_PRIOR = (0.5, 1.5)
QU_PRIOR = (0.1, 1.5)
R_PRIOR = (1.0, 1.5)
KAPPA_PRIOR = (0.5, 1.5)
POOL_PRIOR = (5.0, 1.5)
#: ``pool`` of the model without per-agent scales (``lambda = 1`` to 1e-10)
NO_POOL = 1e12


class MotionParams(NamedTuple):
    """Parameters of the two axes (batch ``(2,)``: along, lateral).

    Attributes: phi (unitless, in (0, 1)), q_d (px^2/step^2, deviation innovation), q_u
    (px^2/step^2, preferred-velocity random walk), r (px^2, observation noise), kappa (unitless,
    speed scaling of the innovations, :func:`speed_scaled`; 0 = none), pool (scalar, partial
    pooling of each agent's variance multiplier, :func:`pooled_scale`; ``NO_POOL`` = none),
    kappa_r (unitless, speed scaling of the observation noise; 0 = none).
    """

    phi: Array
    q_d: Array
    q_u: Array
    r: Array
    kappa: Array
    pool: Array
    kappa_r: Array


def transition(phi: ArrayLike, q_d: ArrayLike, q_u: ArrayLike) -> tuple[Array, Array]:
    """``F (3, 3)``, ``Q (3, 3)`` of one axis, state ``(p, u, d)`` (module docstring)."""
    phi = jnp.asarray(phi)
    f = jnp.array([[1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    f = f + phi * jnp.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    qd = q_d * jnp.array([[1.0, 0.0, 1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 1.0]])
    qu = q_u * jnp.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    return f, qd + qu


def initial_state(phi: ArrayLike, q_d: ArrayLike) -> tuple[Array, Array]:
    """Prior of the first step: diffuse ``p`` and ``u`` (``DIFFUSE``), stationary ``d``."""
    var_d = q_d / jnp.maximum(1.0 - jnp.asarray(phi) ** 2, 1e-9)
    return jnp.zeros(3), jnp.diag(jnp.stack([DIFFUSE, DIFFUSE, jnp.minimum(var_d, DIFFUSE)]))


def _predict_entries(m, c, phi, q_d, q_u):
    """One step of the dynamics on the state's mean ``m = (p, u, d)`` and the six entries ``c =
    (pp, pu, pd, uu, ud, dd)`` of its covariance: ``F m``, ``F P F^T + Q`` written out (``F =
    [[1, 1, phi], [0, 1, 0], [0, 0, phi]]``), so that under ``vmap`` a step is a few fused
    elementwise operations rather than batched 3 x 3 products."""
    p, u, d = m
    pp, pu, pd, uu, ud, dd = c
    m = (p + u + phi * d, u, phi * d)
    c = (pp + uu + phi * phi * dd + 2.0 * pu + 2.0 * phi * (pd + ud) + q_u + q_d,
         pu + uu + phi * ud + q_u,
         phi * (pd + ud + phi * dd) + q_d,
         uu + q_u,
         phi * ud,
         phi * phi * dd + q_d)
    return m, c


def _entries(cov: Array) -> tuple:
    return cov[0, 0], cov[0, 1], cov[0, 2], cov[1, 1], cov[1, 2], cov[2, 2]


def _matrix(c) -> Array:
    pp, pu, pd, uu, ud, dd = c
    return jnp.stack([jnp.stack([pp, pu, pd]), jnp.stack([pu, uu, ud]), jnp.stack([pd, ud, dd])])


def kalman_filter(y: ArrayLike, mask: ArrayLike, phi, q_d, q_u, r) -> tuple[Array, Array, Array]:
    """Filter one axis of one history.

    Args:
        y: ``(L,)`` observed positions px (any value where masked). mask: ``(L,)`` observed.
        phi, q_d, q_u, r: scalars of this axis.

    Returns:
        ``(mean (3,), cov (3, 3), chi2, count)``: the filtered state ``(p, u, d)`` after the last
        step; the sum of squared standardised innovations ``innov^2 / s`` of the observations
        after the first two observed ones (the first two only fix the diffuse position and
        velocity) and their number (:func:`pooled_scale` reads them).

    The recursion is written on the mean's three and the covariance's six entries
    (:func:`_predict_entries`; update ``P <- P - P_{.p} P_{p.} / s``), tested against dense
    conditioning of the joint Gaussian.
    """
    y, mask = jnp.asarray(y), jnp.asarray(mask)
    early = mask & (jnp.cumsum(mask) <= 2)
    mean0, cov0 = initial_state(phi, q_d)

    def body(carry, inp):
        m, c = carry  # predicted state of this step
        yi, ok, is_early = inp
        pp, pu, pd, uu, ud, dd = c
        s = pp + r
        innov = yi - m[0]
        k = (pp / s, pu / s, pd / s)
        m_f = tuple(jnp.where(ok, mi + ki * innov, mi) for mi, ki in zip(m, k))
        c_f = (pp - pp * k[0], pu - pp * k[1], pd - pp * k[2], uu - pu * k[1], ud - pu * k[2],
               dd - pd * k[2])
        c_f = tuple(jnp.where(ok, a, b) for a, b in zip(c_f, c))
        used = ok & ~is_early
        chi2 = jnp.where(used, innov**2 / s, 0.0)
        return _predict_entries(m_f, c_f, phi, q_d, q_u), (m_f, c_f, chi2, used)

    carry0 = (tuple(mean0), _entries(cov0))
    _, (m, c, chi2, used) = jax.lax.scan(body, carry0, (y, mask, early))
    mean = jnp.stack([a[-1] for a in m])
    return mean, _matrix(tuple(a[-1] for a in c)), jnp.sum(chi2), jnp.sum(used)


def pooled_scale(chi2: ArrayLike, count: ArrayLike, pool: ArrayLike) -> Array:
    """Posterior mean of an agent's variance multiplier ``lambda`` (partial pooling).

    Every variance of the agent (``q_d``, ``q_u``, ``r``, both axes) is ``lambda`` times the
    population's; ``lambda ~ InvGamma(pool + 1, pool)`` (prior mean 1; ``pool`` -> infinity: no
    per-agent scale, ``pool`` -> 0: the agent's own history alone). A common multiplier leaves the
    Kalman gains unchanged, so the history's standardised innovations are ``N(0, lambda)``:
    ``E[lambda | history] = (pool + chi2 / 2) / (pool + count / 2)``.
    """
    return (pool + 0.5 * jnp.asarray(chi2)) / (pool + 0.5 * jnp.asarray(count))


def predictive_moments(mean: ArrayLike, cov: ArrayLike, phi, q_d, q_u, r,
                       horizon: int) -> tuple[Array, Array]:
    """Mean and variance ``(H,)``, ``(H,)`` of ``y_{t+1..t+H}`` from the state at ``t`` (one axis)."""
    mean, cov = jnp.asarray(mean), jnp.asarray(cov)

    def body(carry, _):
        m, c = _predict_entries(*carry, phi, q_d, q_u)
        return (m, c), (m[0], c[0] + r)

    carry0 = ((mean[0], mean[1], mean[2]), _entries(cov))
    _, (mu, var) = jax.lax.scan(body, carry0, None, length=horizon)
    return mu, var


def speed_scaled(params: MotionParams, speed: ArrayLike) -> MotionParams:
    """The variances of one agent: ``q * (1 + kappa speed / SPEED_UNIT)^2`` (``q_d``, ``q_u``) and
    ``r * (1 + kappa_r speed / SPEED_UNIT)^2``.

    ``speed`` px/step is the mean of the last ``K`` observed steps' velocity (observed past only).
    """
    scale = (1.0 + params.kappa * jnp.asarray(speed) / SPEED_UNIT) ** 2
    scale_r = (1.0 + params.kappa_r * jnp.asarray(speed) / SPEED_UNIT) ** 2
    return params._replace(q_d=params.q_d * scale, q_u=params.q_u * scale, r=params.r * scale_r)


def filter_history(params: MotionParams, hist: ArrayLike, hist_mask: ArrayLike,
                   speed: ArrayLike) -> tuple[MotionParams, Array, Array]:
    """Both axes of one agent: its parameters (speed-scaled, then times its pooled ``lambda``,
    :func:`pooled_scale`, both axes' innovations together) and filtered state ``(2, 3)``,
    ``(2, 3, 3)``."""
    p = speed_scaled(params, speed)
    mean, cov, chi2, count = jax.vmap(
        lambda phi, qd, qu, r, y: kalman_filter(y, hist_mask, phi, qd, qu, r))(
        p.phi, p.q_d, p.q_u, p.r, jnp.asarray(hist).T)
    lam = pooled_scale(jnp.sum(chi2), jnp.sum(count), params.pool)
    p = p._replace(q_d=lam * p.q_d, q_u=lam * p.q_u, r=lam * p.r)
    return p, mean, lam * cov


def window_moments(params: MotionParams, hist: Array, hist_mask: Array, speed: ArrayLike,
                   horizon: int) -> tuple[Array, Array]:
    """``hist (L, 2)``, ``hist_mask (L,)``, speed -> predictive mean, variance ``(H, 2)``."""
    p, mean, cov = filter_history(params, hist, hist_mask, speed)
    mu, var = jax.vmap(lambda m, c, phi, qd, qu, r: predictive_moments(m, c, phi, qd, qu, r, horizon))(
        mean, cov, p.phi, p.q_d, p.q_u, p.r)
    return mu.T, var.T


def window_log_likelihood(params: MotionParams, hist: Array, hist_mask: Array, speed: ArrayLike,
                          future: Array, future_mask: Array) -> Array:
    """One window's composite log-likelihood (scalar, nats): ``sum_k sum_a log N(y_ka | mu_ka,
    var_ka)`` over its observed future steps ``k`` (``future (H, 2)``, ``future_mask (H,)``) —
    the window's share of :func:`motion_model`'s observed site ``y``."""
    future, future_mask = jnp.asarray(future), jnp.asarray(future_mask)
    mu, var = window_moments(params, hist, hist_mask, speed, future_mask.shape[0])
    logp = jax.scipy.stats.norm.logpdf(future, mu, jnp.sqrt(var))
    return jnp.sum(jnp.where(future_mask[:, None], logp, 0.0))


def motion_model(hist: ArrayLike, hist_mask: ArrayLike, speed: ArrayLike, future: ArrayLike | None,
                 future_mask: ArrayLike, *, use_speed: bool = True, use_pool: bool = True,
                 use_speed_noise: bool = False, likelihood_scale: float = 1.0,
                 likelihood_at=None) -> None:
    """NumPyro model of the motion prior (module docstring).

    Args:
        hist: ``(W, L, 2)`` heading-frame histories px (relative to ``z_t``). hist_mask ``(W, L)``.
        speed: ``(W,)`` px/step, speed of the mean of the last K steps.
        future: ``(W, H, 2)`` heading-frame future positions px (``None``: prior predictive).
        future_mask: ``(W, H)`` which future steps exist.
        use_speed: sample ``kappa`` (else ``kappa = 0``). use_pool: sample ``pool`` (else
            ``NO_POOL``: every agent has the population's variances). use_speed_noise: sample
            ``kappa_r`` (else 0).
        likelihood_scale: ``w``, the power of the composite likelihood (``numpyro.handlers.scale``
            on ``y``): 1 for the MAP; the magnitude adjustment ``w = p / tr(H^-1 J)`` for the
            posterior that NUTS samples (:mod:`crowdgp.inference.motion_gp.prior_nuts`).
        likelihood_at: ``None``, or a map ``MotionParams -> MotionParams`` of the parameters at
            which the likelihood is evaluated (the curvature adjustment's affine map around the
            MAP, :func:`crowdgp.inference.motion_gp.prior_nuts.curvature_map`); the prior stays
            on the sampled parameters.

    Sites (batch ``(2,)``): ``phi``, ``sigma_d`` (sqrt q_d), ``sigma_u`` (sqrt q_u), ``sigma_r``
    (sqrt r), ``kappa`` (with ``use_speed``), ``kappa_r`` (with ``use_speed_noise``); scalar ``pool`` (with ``use_pool``); observed ``y`` ``(W, H, 2)`` (masked where
    ``future_mask`` is false).
    """
    hist, hist_mask, future_mask = jnp.asarray(hist), jnp.asarray(hist_mask), jnp.asarray(future_mask)
    horizon = future_mask.shape[1]
    with numpyro.plate("axis", 2, dim=-1):
        phi = numpyro.sample("phi", dist.Beta(*PHI_PRIOR))
        sd = numpyro.sample("sigma_d", dist.LogNormal(jnp.log(QD_PRIOR[0]), QD_PRIOR[1]))
        su = numpyro.sample("sigma_u", dist.LogNormal(jnp.log(QU_PRIOR[0]), QU_PRIOR[1]))
        sr = numpyro.sample("sigma_r", dist.LogNormal(jnp.log(R_PRIOR[0]), R_PRIOR[1]))
        kappa = (numpyro.sample("kappa", dist.LogNormal(jnp.log(KAPPA_PRIOR[0]), KAPPA_PRIOR[1]))
                 if use_speed else jnp.zeros(2))
        kappa_r = (numpyro.sample("kappa_r", dist.LogNormal(jnp.log(KAPPA_PRIOR[0]), KAPPA_PRIOR[1]))
                   if use_speed_noise else jnp.zeros(2))
    pool = (numpyro.sample("pool", dist.LogNormal(jnp.log(POOL_PRIOR[0]), POOL_PRIOR[1]))
            if use_pool else jnp.asarray(NO_POOL))
    params = MotionParams(phi, sd**2, su**2, sr**2, kappa, pool, kappa_r)
    if likelihood_at is not None:
        params = likelihood_at(params)
    mu, var = jax.vmap(lambda h, hm, sp: window_moments(params, h, hm, sp, horizon))(
        hist, hist_mask, jnp.asarray(speed))
    obs_mask = jnp.broadcast_to(future_mask[..., None], mu.shape)
    # w = 1 (the MAP) adds no handler, so the MAP's program is the one without the adjustment
    power = contextlib.nullcontext() if likelihood_scale == 1.0 else numpyro.handlers.scale(
        scale=likelihood_scale)
    with power:
        numpyro.sample("y", dist.Normal(mu, jnp.sqrt(var)).mask(obs_mask),
                       obs=None if future is None else jnp.asarray(future))


def params_from_sites(sites: dict) -> MotionParams:
    """Site values (``phi``, ``sigma_d``, ``sigma_u``, ``sigma_r``, optional ``kappa``, ``pool``,
    ``kappa_r``) -> :class:`MotionParams`."""
    kappa = jnp.asarray(sites["kappa"]) if "kappa" in sites else jnp.zeros_like(sites["phi"])
    pool = jnp.asarray(sites["pool"]) if "pool" in sites else jnp.asarray(NO_POOL)
    kappa_r = jnp.asarray(sites["kappa_r"]) if "kappa_r" in sites else jnp.zeros_like(sites["phi"])
    return MotionParams(jnp.asarray(sites["phi"]), jnp.asarray(sites["sigma_d"]) ** 2,
                        jnp.asarray(sites["sigma_u"]) ** 2, jnp.asarray(sites["sigma_r"]) ** 2,
                        kappa, pool, kappa_r)
