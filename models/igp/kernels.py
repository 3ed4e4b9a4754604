"""Kernels of the IGP baseline's per-agent GPs over time (Trautman & Krause 2010; GPML style).

One GP per agent and axis, ``x(tau)`` and ``y(tau)``, time ``tau`` in steps, positions in pixels:

    k(tau, tau') = s_m^2 * Matern_5/2(|tau - tau'| / l) + s_lin^2 * tau * tau' + s_n^2 [tau == tau']

with ``Matern_5/2(r) = (1 + sqrt(5) r + 5 r^2 / 3) exp(-sqrt(5) r)`` (GPML ``covMaterniso`` with
``d = 5`` plus ``covLINiso`` plus ``covNoise``; scikit-learn: ``ConstantKernel * Matern(nu=2.5) +
ConstantKernel * DotProduct(sigma_0=0) + WhiteKernel``). The linear part has its origin at
``tau = 0``; the callers pass times *relative to the prediction step* (``tau = s - t``) and
positions centred on the mean of the observed prefix (see :mod:`crowdgp.models.igp.model` for the
measurement behind that choice).

Hyperparameters of one axis are an :class:`AxisHyper`; its fields may also carry a leading axis
of size 2 (x, y) as in :class:`crowdgp.models.igp.model.IGPHyperparams`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

SQRT5 = 5.0**0.5


class AxisHyper(NamedTuple):
    """Hyperparameters of one axis' GP (natural units, not logs).

    Attributes:
        lengthscale: Matern lengthscale ``l``, steps.
        matern_var: Matern variance ``s_m^2``, px^2.
        linear_var: linear-kernel variance ``s_lin^2``, px^2 / step^2 (variance of the slope).
        noise_var: observation noise ``s_n^2``, px^2.
    """

    lengthscale: ArrayLike
    matern_var: ArrayLike
    linear_var: ArrayLike
    noise_var: ArrayLike


def matern52(tau1: ArrayLike, tau2: ArrayLike, lengthscale: ArrayLike, variance: ArrayLike) -> Array:
    """Matern nu=5/2 covariance ``(n, m)`` between times ``tau1 (n,)`` and ``tau2 (m,)`` (steps)."""
    r = jnp.abs(jnp.asarray(tau1)[:, None] - jnp.asarray(tau2)[None, :]) / lengthscale
    return variance * (1.0 + SQRT5 * r + (5.0 / 3.0) * r**2) * jnp.exp(-SQRT5 * r)


def linear(tau1: ArrayLike, tau2: ArrayLike, variance: ArrayLike) -> Array:
    """Linear (dot-product) covariance ``variance * tau1 tau2'``, ``(n, m)``; origin at ``tau = 0``."""
    return variance * jnp.asarray(tau1)[:, None] * jnp.asarray(tau2)[None, :]


def cross_covariance(tau1: ArrayLike, tau2: ArrayLike, hp: AxisHyper) -> Array:
    """Noise-free covariance of the latent path, ``(n, m)``: Matern 5/2 + linear."""
    return matern52(tau1, tau2, hp.lengthscale, hp.matern_var) + linear(tau1, tau2, hp.linear_var)


def gram(tau: ArrayLike, hp: AxisHyper, mask: ArrayLike, noise: ArrayLike | None = None) -> Array:
    """Covariance of the observations ``(n, n)`` at ``tau (n,)``, padded entries made inert.

    Args:
        tau: ``(n,)`` times, steps.
        hp: one axis' hyperparameters.
        mask: ``(n,)`` bool, ``False`` for padding: its row and column become those of the
            identity, so with a zero target it adds nothing to the log-determinant or the
            quadratic form, and nothing to a posterior.
        noise: ``(n,)`` per-observation noise variance (px^2); ``None``: ``hp.noise_var`` on all
            (the goal observation of IGP carries its own).
    """
    tau = jnp.asarray(tau)
    mask = jnp.asarray(mask, dtype=bool)
    noise = jnp.full(tau.shape, hp.noise_var) if noise is None else jnp.asarray(noise)
    k = cross_covariance(tau, tau, hp) + jnp.diag(noise)
    both = mask[:, None] & mask[None, :]
    return jnp.where(both, k, jnp.eye(tau.shape[0], dtype=k.dtype))
