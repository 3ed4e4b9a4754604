"""Prior predictive check of the weak priors on the real training grids (Gabry et al. 2019 style).

Hyperparameters and replicated training velocities are drawn from the weak priors of
:func:`crowdgp.models.interaction.interaction_model` with ``numpyro.infer.Predictive`` (the observed
site ``velocity`` is sampled when no data are given: eq. 4 on the raw pairs).

The figure compares, per axis, the distribution of the simulated velocities of the training pairs
with the observed ones (px/step), pooled over goals; the printed numbers say how much prior
predictive mass lies beyond the observed range.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from numpy.typing import NDArray

from crowdgp.atomic import atomic_path
from crowdgp.inference.map_fit import AXES
from crowdgp.models.gp import Collapsed, PairLayout
from crowdgp.models.interaction import interaction_model


class PriorCheck(NamedTuple):
    """Result of :func:`prior_predictive`.

    Attributes:
        simulated: ``(N, G, 2, n)`` prior predictive velocities of the training pairs, px/step
            (0 on padding).
        mask: ``(G, 2, n)`` real pairs. observed: ``(G, 2, n)`` observed velocities, px/step.
        beyond: ``(2,)`` per axis, the fraction of simulated values outside the observed
            ``[min, max]``.
    """

    simulated: NDArray[np.float64]
    mask: NDArray[np.bool_]
    observed: NDArray[np.float64]
    beyond: NDArray[np.float64]


def prior_predictive(data: Collapsed, layout: PairLayout, velocity, key, *, num_samples: int = 200,
                     mean_function: str = "constant", jitter: float = 1e-8) -> PriorCheck:
    """Simulate the training velocities from the weak priors (batch ``(G, 2)``; the arguments of
    :func:`crowdgp.models.interaction.interaction_model`, ``velocity (G, 2, n)`` the observed)."""
    from numpyro.infer import Predictive

    from crowdgp.workers import blas_one_thread

    kwargs = {"mean_function": mean_function, "prior": "weak", "jitter": jitter}
    with blas_one_thread():
        sim = Predictive(interaction_model, num_samples=num_samples, return_sites=["velocity"])(
            key, data, layout, **kwargs)["velocity"]
    sim = np.asarray(sim)
    mask = np.asarray(layout.mask)
    obs = np.asarray(velocity)
    beyond = np.zeros(2)
    for a in range(2):
        o = obs[:, a][mask[:, a]]
        s = sim[:, :, a][:, mask[:, a]]
        beyond[a] = float(np.mean((s < o.min()) | (s > o.max())))
    return PriorCheck(sim, mask, obs, beyond)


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
        s = check.simulated[:, :, a][:, m]
        ax.hist(np.clip(s.ravel(), -clip, clip), bins=bins, density=True, alpha=0.5,
                color="tab:blue", label=f"prior predictive ({s.shape[0]} draws)")
        ax.hist(np.clip(o, -clip, clip), bins=bins, density=True, histtype="step", lw=2,
                color="k", label="observed")
        ax.set_yscale("log")
        ax.set_xlabel(f"velocity of a training pair, {AXES[a]} (px/step; clipped at +-{clip:g})")
        ax.set_title(f"axis {AXES[a]}: {check.beyond[a]:.0%} of prior mass beyond the observed range", fontsize=10)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("density")
    fig.suptitle("Prior predictive check of the weak priors on the training grids")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return path


def run_prior_check(scene, config, out_path: str | Path, *, num_samples: int = 200,
                    seed: int = 0) -> tuple[Path, PriorCheck]:
    """The paper's training split of ``scene`` -> prior predictive figure at ``out_path``."""
    from crowdgp.inference.map_fit import goal_pairs
    from crowdgp.models.features import pairs_by_goal, train_split

    split = train_split(scene, config.num_train)
    data, layout, velocity = goal_pairs(pairs_by_goal(scene, config, split.train_ids))
    check = prior_predictive(data, layout, velocity, jax.random.key(seed), num_samples=num_samples,
                             mean_function=config.mean_function, jitter=config.jitter)
    return plot_prior_check(check, out_path), check
