"""crowdgp: cooperative navigation in dense crowds as a Bayesian study.

Reproduces and extends Vemula, Muelling & Oh, "Modeling Cooperative Navigation in Dense Human
Crowds" (ICRA 2017). The package is laid out in layers:

- ``crowdgp`` (this core): configuration, scene reading, geometry, provenance, file I/O, CLI;
- ``crowdgp.models``: occupancy grids (eq. 2), kernels (eq. 3), GP algebra (eq. 4), the NumPyro
  interaction model, and the baselines (IGP, constant velocity, social force);
- ``crowdgp.inference``: MAP / type-II ML fits, goal inference (eq. 5), joint Monte Carlo
  prediction (eqs. 6-8, Algorithm 1);
- ``crowdgp.analysis``: metrics, the evaluation protocol, tables, figures, the reproduction.

GP algebra needs float64: call :func:`enable_x64` (the CLI does) before using the models.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("crowdgp")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0+unknown"


def enable_x64() -> None:
    """Switch JAX to float64 (needed for the GP Cholesky factorisations).

    This is a process-wide JAX setting; crowdgp never flips it behind the user's back, it only
    checks it (see :func:`crowdgp.numerics.require_x64`).
    """
    import jax

    jax.config.update("jax_enable_x64", True)


__all__ = ["__version__", "enable_x64"]
