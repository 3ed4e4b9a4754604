"""The squared-exponential ARD kernel of the interaction model (Vemula et al. 2017, eq. 3).

    k(O, O') = sigma_f^2 exp(-1/2 sum_d (O_d - O'_d)^2 / l_d^2)

The noise term ``sigma_n^2 delta`` of eq. 3 is independent per *observation* (GPML's covNoise):
it is added by the GP algebra in :mod:`crowdgp.models.gp`, not here, so that two observations with
the same occupancy grid are still two noisy observations.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike


def se_ard(x1: ArrayLike, x2: ArrayLike, sigma_f: ArrayLike, lengthscale: ArrayLike) -> Array:
    """Kernel value of one pair of inputs ``(D,)``, ``(D,)`` -> scalar (eq. 3 without noise)."""
    r = (jnp.asarray(x1) - jnp.asarray(x2)) / lengthscale
    return sigma_f**2 * jnp.exp(-0.5 * jnp.sum(r * r))


def se_ard_matrix(x1: ArrayLike, x2: ArrayLike, sigma_f: ArrayLike, lengthscale: ArrayLike) -> Array:
    """Kernel matrix ``(n, D)``, ``(m, D)`` -> ``(n, m)`` (exact differences; see
    :func:`se_ard_gram` for the fast form used inside the marginal likelihood)."""
    x1 = jnp.asarray(x1)
    x2 = jnp.asarray(x2)
    if x1.ndim != 2 or x2.ndim != 2 or x1.shape[1] != x2.shape[1]:
        raise ValueError(f"expected inputs (n, D) and (m, D), got {x1.shape} and {x2.shape}")
    row = jax.vmap(se_ard, in_axes=(None, 0, None, None))
    return jax.vmap(row, in_axes=(0, None, None, None))(x1, x2, sigma_f, lengthscale)


def se_ard_gram(x: ArrayLike, sigma_f: ArrayLike, lengthscale: ArrayLike) -> Array:
    """Kernel matrix of ``x (n, D)`` with itself through one matrix product.

    Squared distances ``|z_i|^2 + |z_j|^2 - 2 z_i . z_j`` with ``z = x / l`` (clipped at 0,
    symmetrised, zero diagonal): on XLA's CPU backend 5x faster than the ``(n, n, D)``
    difference tensor of :func:`se_ard_matrix` (measured at n = 128, D = 16). Rounding differs
    from the exact form at ~1e-15 relative (tested); the marginal likelihood (NUTS, MAP) uses it,
    conditioning and prediction keep the exact form.
    """
    x = jnp.asarray(x)
    z = x / lengthscale
    norm = jnp.sum(z * z, axis=1)
    sq = norm[:, None] + norm[None, :] - 2.0 * (z @ z.T)
    sq = jnp.maximum(0.5 * (sq + sq.T), 0.0) * (1.0 - jnp.eye(x.shape[0], dtype=sq.dtype))
    return sigma_f**2 * jnp.exp(-0.5 * sq)


def squared_differences(x1: ArrayLike, x2: ArrayLike) -> Array:
    """Per-dimension squared differences ``(n, D)``, ``(m, D)`` -> ``(n, m, D)``: the part of the
    kernel that every GP reading the same inputs shares (all goals and axes of one agent)."""
    x1 = jnp.asarray(x1)
    x2 = jnp.asarray(x2)
    return (x1[:, None, :] - x2[None, :, :]) ** 2


def se_ard_from_squared_differences(sq_diff: ArrayLike, sigma_f: ArrayLike, lengthscale: ArrayLike) -> Array:
    """Eq. 3 from :func:`squared_differences` ``(..., D)`` -> ``(...)``: ``sigma_f^2 exp(-1/2
    sum_d sq_d / l_d^2)``, the sum a contraction with ``1 / l^2``.

    Given the squared differences once per agent, each of its ``2G`` GPs costs one matrix-vector
    product instead of a divide per entry and dimension: on XLA CPU the per-step predictive of the
    11-agent benchmark crowd (16 padded agents x 8 GPs x 16 distinct grids x D = 16) took 6 us
    instead of 26-29 us (measured side by side). Rounding differs from :func:`se_ard_matrix` at
    ~1e-16 relative (tested).
    """
    inv_sq = 1.0 / jnp.square(jnp.asarray(lengthscale))
    return sigma_f**2 * jnp.exp(-0.5 * jnp.einsum("...d,d->...", jnp.asarray(sq_diff), inv_sq))
