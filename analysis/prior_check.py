"""Prior predictive check of the weak priors on the real training grids (Gabry et al. 2019 style).

Hyperparameters are drawn from the weak priors of :func:`crowdgp.models.interaction.interaction_model`
with ``numpyro.infer.Predictive``; for each draw, the per-distinct-grid mean velocities are drawn
from the model's own observation distribution (:meth:`CollapsedGPMarginal.sample`, eq. 4 on the
collapsed data: ``ybar ~ N(m, K_uu + sigma_n^2 diag(1/n))``). ``Predictive`` alone would return the
observed values for the observed site ``velocity``, hence the explicit second step.

The figure compares, per axis, the distribution of these simulated per-grid mean velocities with
the observed ones (px/step), pooled over goals and weighted by the number of pairs per grid; the
printed numbers say how much prior predictive mass lies beyond the observed range.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from numpy.typing import NDArray

from crowdgp.atomic import atomic_path
from crowdgp.inference.map_fit import AXES
from crowdgp.models.gp import Collapsed, Hyper
from crowdgp.models.interaction import CollapsedGPMarginal, interaction_model


class PriorCheck(NamedTuple):
    """Result of :func:`prior_predictive`.

    Attributes:
        simulated: ``(N, G, 2, U)`` prior predictive per-grid mean velocities, px/step (0 on padding).
        mask: ``(G, 2, U)`` real entries. counts: ``(G, 2, U)`` pairs per grid.
        observed: ``(G, 2, U)`` observed per-grid means, px/step.
        beyond: ``(2,)`` per axis, the weighted fraction of simulated values outside the observed
            ``[min, max]``.
    """

    simulated: NDArray[np.float64]
    mask: NDArray[np.bool_]
    counts: NDArray[np.float64]
    observed: NDArray[np.float64]
    beyond: NDArray[np.float64]


def prior_predictive(data: Collapsed, key, *, num_samples: int = 200, mean_function: str = "constant",
                     jitter: float = 1e-8) -> PriorCheck:
    """Simulate per-grid mean velocities from the weak priors on the collapsed data (batch ``(G, 2)``)."""
    from numpyro.infer import Predictive

    from crowdgp.inference.nuts_fit import blas_one_thread

    with blas_one_thread():
        return _prior_predictive(data, key, num_samples, mean_function, jitter, Predictive)


def _prior_predictive(data, key, num_samples, mean_function, jitter, Predictive) -> PriorCheck:
    k_hyper, k_vel = jax.random.split(key)
    kwargs = {"mean_function": mean_function, "prior": "weak", "jitter": jitter}
    prior = Predictive(interaction_model, num_samples=num_samples,
                       return_sites=["sigma_f", "lengthscale", "sigma_n"] + (["mean"] if mean_function == "constant" else []))
    draws = prior(k_hyper, data, **kwargs)
    mean = draws["mean"] if "mean" in draws else jax.numpy.zeros_like(draws["sigma_f"])
    hyper = Hyper(draws["sigma_f"], draws["lengthscale"], draws["sigma_n"], mean)
    # CollapsedGPMarginal.sample reshapes keys assuming the raw uint32 layout: pass raw key data
    keys = jax.random.key_data(jax.random.split(k_vel, num_samples))
    sim = jax.vmap(lambda h, k: CollapsedGPMarginal(h, data, jitter).sample(k))(hyper, keys)
    sim = np.asarray(sim)
    mask = np.asarray(data.mask)
    counts = np.asarray(data.counts)
    obs = np.asarray(data.mean)
    beyond = np.zeros(2)
    for a in range(2):
        o = obs[:, a][mask[:, a]]
        s = sim[:, :, a][:, mask[:, a]]
        w = np.broadcast_to(counts[:, a][mask[:, a]], s.shape)
        out = (s < o.min()) | (s > o.max())
        beyond[a] = float(np.sum(w * out) / np.sum(w))
    return PriorCheck(sim, mask, counts, obs, beyond)


def plot_prior_check(check: PriorCheck, path: str | Path, *, clip: float = 60.0) -> Path:
    """Per axis: weighted histograms of observed vs prior predictive per-grid mean velocity."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    bins = np.linspace(-clip, clip, 81)
    for a, ax in enumerate(axes):
        m = check.mask[:, a]
        o = check.observed[:, a][m]
        w_o = check.counts[:, a][m]
        s = check.simulated[:, :, a][:, m]
        w_s = np.broadcast_to(w_o, s.shape)
        ax.hist(np.clip(s.ravel(), -clip, clip), bins=bins, weights=w_s.ravel(), density=True, alpha=0.5,
                color="tab:blue", label=f"prior predictive ({s.shape[0]} draws)")
        ax.hist(np.clip(o, -clip, clip), bins=bins, weights=w_o, density=True, histtype="step", lw=2,
                color="k", label="observed")
        ax.set_yscale("log")
        ax.set_xlabel(f"mean velocity per distinct grid, {AXES[a]} (px/step; clipped at +-{clip:g})")
        ax.set_title(f"axis {AXES[a]}: {check.beyond[a]:.0%} of prior mass beyond the observed range", fontsize=10)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("density (weighted by pairs)")
    fig.suptitle("Prior predictive check of the weak priors on the training grids")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return path


def run_prior_check(scene, config, out_path: str | Path, *, num_samples: int = 200,
                    seed: int = 0) -> tuple[Path, PriorCheck]:
    """The paper's training split of ``scene`` -> prior predictive figure at ``out_path``."""
    from crowdgp.inference.map_fit import collapse_goal_data
    from crowdgp.models.features import pairs_by_goal, train_split

    split = train_split(scene, config.num_train)
    data = collapse_goal_data(pairs_by_goal(scene, config, split.train_ids))
    check = prior_predictive(data, jax.random.key(seed), num_samples=num_samples,
                             mean_function=config.mean_function, jitter=config.jitter)
    return plot_prior_check(check, out_path), check
