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
    """Kernel matrix ``(n, D)``, ``(m, D)`` -> ``(n, m)``."""
    x1 = jnp.asarray(x1)
    x2 = jnp.asarray(x2)
    if x1.ndim != 2 or x2.ndim != 2 or x1.shape[1] != x2.shape[1]:
        raise ValueError(f"expected inputs (n, D) and (m, D), got {x1.shape} and {x2.shape}")
    row = jax.vmap(se_ard, in_axes=(None, 0, None, None))
    return jax.vmap(row, in_axes=(0, None, None, None))(x1, x2, sigma_f, lengthscale)
