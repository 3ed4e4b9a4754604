"""Online recalibration of a sampled predictive from the scene's own recent errors.

Beyond the paper. A predictive distribution of a 2-D position is calibrated when the
highest-density level of the truth, ``u``, is uniform on (0, 1): then the ``p`` region holds the
truth a fraction ``p`` of the time, at every ``p`` (the coverage of ``table.csv``). This module
measures ``u`` on windows whose truth has already been observed and remaps the Monte Carlo
samples of a new prediction so that their levels follow the same distribution (quantile
recalibration, Kuleshov, Fenner & Ermon 2018, ICML; in the HDR form for multivariate outputs of
Chung, Char & Schneider 2024, ICML, "Sampling-based multi-dimensional recalibration").

Everything is written for one step of one agent and ``vmap``-ed by the caller; arrays are
``float64``; distances in pixels.

**Reference predictive.** ``N(mu, diag(var_along, var_lateral))`` in the agent's heading frame (the
motion prior's closed-form moments, :func:`crowdgp.models.motion_gp.prior.window_moments`). Its
``p`` highest-density region is the ellipse ``r^2 <= -2 log(1 - p)``, ``r^2`` the squared
Mahalanobis distance, so the level of a point is ``u = 1 - exp(-r^2 / 2)`` (the chi-square(2)
CDF, :func:`gaussian_level`).

**Calibration map** (:func:`calibration_cdf`). The past levels ``u_i`` at one horizon step,
with weights ``w_i`` (0: not observed), define the posterior mean of the levels' CDF under a
Dirichlet-process prior with base ``B`` and concentration ``n0`` (Ferguson 1973):
``G(p) = (n0 B(p) + sum_i w_i 1[u_i <= p]) / (n0 + sum_i w_i)``. The base is the uniform ("the
reference is calibrated") at every step, or, with ``chain`` (:func:`calibration_cdfs`), step
``k - 1``'s map for step ``k``: a crowd's history is short, so long horizons have few past windows
and would inherit the map of the steps that were measured (off by default: on the training folds
it over-corrected the long horizons).

**Remap** (:func:`recalibrate_step`). Each sample's level under the reference (centred on the
samples' mean: the point prediction) is ranked among the ``S`` samples, ``p_s = (rank_s + 1/2) /
S``; its new level is ``G^-1(p_s)`` and its new Mahalanobis radius ``sqrt(-2 log(1 - G^-1(p_s)))``,
along its own direction. The remapped samples' reference levels are then ``G``-distributed, as the
truth's were in the past; the samples' order, their directions and (after recentring) their mean
are kept, so the point prediction and its ADE / FDE do not move.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike


def gaussian_level(r2: ArrayLike) -> Array:
    """HDR level ``1 - exp(-r^2 / 2)`` of a point at squared Mahalanobis distance ``r2`` from a
    2-D Gaussian's mean (the fraction of the Gaussian's mass that is denser than the point)."""
    return -jnp.expm1(-0.5 * jnp.asarray(r2))


def level_radius2(level: ArrayLike) -> Array:
    """Inverse of :func:`gaussian_level`: the squared Mahalanobis radius of the ``level`` region."""
    return -2.0 * jnp.log1p(-jnp.asarray(level))


#: levels at which the calibration maps' CDFs are kept (``LEVEL_GRID`` points on [0, 1])
LEVEL_GRID = 1025


def level_grid() -> Array:
    """``(LEVEL_GRID,)`` the levels ``j / (LEVEL_GRID - 1)`` at which a map's CDF is kept."""
    return jnp.linspace(0.0, 1.0, LEVEL_GRID)


def calibration_cdf(levels: ArrayLike, weights: ArrayLike, prior_count: float,
                    base_cdf: ArrayLike | None = None) -> Array:
    """The calibration map's CDF ``G`` on :func:`level_grid` (module docstring).

    Args:
        levels: ``(n,)`` past levels ``u_i`` in [0, 1] (any value where the weight is 0).
        weights: ``(n,)`` non-negative weights ``w_i`` (0: the window is not used).
        prior_count: the concentration ``n0 > 0`` (pseudo-windows of the base).
        base_cdf: ``(LEVEL_GRID,)`` the prior's CDF (``None``: uniform, ``G_0(p) = p``).

    Returns:
        ``(LEVEL_GRID,)`` ``G(p_j) = (n0 B(p_j) + sum_i w_i 1[u_i <= p_j]) / (n0 + sum_i w_i)``,
        each level counted at the first grid point at or above it (the CDF is read between grid
        points by linear interpolation: a jump is spread over one grid cell, 1/1024).
    """
    grid = level_grid()
    base = grid if base_cdf is None else jnp.asarray(base_cdf, jnp.float64)
    w = jnp.asarray(weights, jnp.float64)
    u = jnp.clip(jnp.asarray(levels, jnp.float64), 0.0, 1.0)
    cell = jnp.ceil(u * (LEVEL_GRID - 1) - 1e-9).astype(jnp.int32)
    mass = jnp.cumsum(jnp.zeros(LEVEL_GRID).at[jnp.clip(cell, 0, LEVEL_GRID - 1)].add(w))
    return (prior_count * base + mass) / (prior_count + jnp.sum(w))


@partial(jax.jit, static_argnames="chain")
def calibration_cdfs(levels: ArrayLike, weights: ArrayLike, prior_count: float,
                     chain: bool = True) -> Array:
    """One map per horizon step: ``levels``/``weights (H, n)`` -> CDFs ``(H, LEVEL_GRID)``.

    ``chain``: the prior of step ``k`` is step ``k - 1``'s map (step 1's is uniform), so a step
    with few past windows (long horizons: a crowd's history is short) inherits the last
    measured map instead of falling back to "calibrated"; else every step's prior is uniform.
    """
    if not chain:
        return jax.vmap(lambda u, w: calibration_cdf(u, w, prior_count))(levels, weights)

    def step(base, uw):
        cdf = calibration_cdf(uw[0], uw[1], prior_count, base)
        return cdf, cdf

    _, cdfs = jax.lax.scan(step, level_grid(), (jnp.asarray(levels, jnp.float64),
                                                jnp.asarray(weights, jnp.float64)))
    return cdfs


def calibration_quantiles(cdf: ArrayLike, probs: ArrayLike) -> Array:
    """``G^-1(probs)``: the levels at which the map's CDF ``(LEVEL_GRID,)`` reaches ``probs``."""
    return jnp.interp(jnp.asarray(probs, jnp.float64), jnp.asarray(cdf, jnp.float64), level_grid())


def recalibrate_step(samples: ArrayLike, axes: ArrayLike, variances: ArrayLike,
                     cdf: ArrayLike) -> Array:
    """Remap one agent's samples at one step (module docstring).

    Args:
        samples: ``(S, 2)`` sampled positions, px.
        axes: ``(2, 2)`` rows: the unit along and lateral directions of the reference's frame.
        variances: ``(2,)`` the reference's variance along each row of ``axes``, px^2.
        cdf: ``(LEVEL_GRID,)`` this step's calibration map (:func:`calibration_cdf`).

    Returns:
        ``(S, 2)`` remapped samples with the same mean (to rounding) and order.
    """
    x = jnp.asarray(samples, jnp.float64)
    s = x.shape[0]
    centre = jnp.mean(x, axis=0)
    d = x - centre
    coords = d @ jnp.asarray(axes, jnp.float64).T
    r2 = jnp.sum(coords**2 / jnp.asarray(variances, jnp.float64), axis=-1)
    rank = jnp.argsort(jnp.argsort(r2))
    new_r2 = level_radius2(calibration_quantiles(cdf, (rank + 0.5) / s))
    safe = r2 > 0
    factor = jnp.where(safe, jnp.sqrt(new_r2 / jnp.where(safe, r2, 1.0)), 1.0)
    d = d * factor[:, None]
    return centre + d - jnp.mean(d, axis=0)


@jax.jit
def recalibrate(samples: ArrayLike, axes: ArrayLike, variances: ArrayLike, cdfs: ArrayLike) -> Array:
    """Every agent and step: ``samples (S, H, N, 2)``, ``axes (N, 2, 2)``, ``variances (N, H, 2)``,
    ``cdfs (H, LEVEL_GRID)`` (one map per step, shared by the agents) -> ``(S, H, N, 2)``."""
    per_agent = jax.vmap(recalibrate_step, in_axes=(1, 0, 0, None), out_axes=1)
    per_step = jax.vmap(per_agent, in_axes=(1, None, 1, 0), out_axes=1)
    return per_step(samples, axes, variances, cdfs)
