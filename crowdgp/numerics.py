"""Numerical guards: crowdgp's GP algebra needs float64."""

from __future__ import annotations

import jax

from crowdgp.errors import CrowdGPError


def require_x64() -> None:
    """Refuse to run GP algebra in float32 (Cholesky of near-duplicate grids fails silently there).

    Raises:
        CrowdGPError: JAX is in float32 mode; call ``crowdgp.enable_x64()`` (or set
            ``JAX_ENABLE_X64=1``) before fitting or predicting.
    """
    if not jax.config.jax_enable_x64:
        raise CrowdGPError(
            "crowdgp needs float64 for its GP algebra: call crowdgp.enable_x64() "
            "(or set JAX_ENABLE_X64=1) before fitting or predicting"
        )
