"""Is a GP's fitted constant mean where its training data are? A check of every fit.

With a large ``sigma_f`` and long lengthscales a GP's constant mean ``m`` is weakly identified:
type-II ML can trade it against the kernel and leave it far from the velocities it was fitted on.
Where the rollout's grids are far from every training grid (the fractional mean grids of
Algorithm 1), the prediction falls back to ``m``, so such a mean shows in multi-step errors that
no one-step criterion sees.

For each goal ``g`` and axis ``a`` (px/step):

- the data mean ``ybar``: the count-weighted mean of the goal's training velocities (every pair
  weighs one; the same as the collapsed grids' means weighted by their counts);
- its standard error clustered by pedestrian (the pairs of one pedestrian are not independent):
  ``se^2 = C / (C - 1) * sum_c (sum_{i in c} (y_i - ybar))^2 / n^2`` over the ``C`` pedestrians
  and ``n`` pairs (the CR1 sandwich of an intercept-only regression; with one pair per
  pedestrian it is the classical ``s^2 / n``);
- ``z = (m - ybar) / se``; ``|z| > threshold`` (3 by default) is flagged.

A flag says the mean is not the data's; whether that matters is for the rollout to show.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from crowdgp.inference.map_fit import AXES, InteractionFit
from crowdgp.models.features import GoalData

#: |fitted - data mean| in clustered standard errors above which a GP's mean is flagged
THRESHOLD = 3.0


class MeanCheck(NamedTuple):
    """The fitted constant means against the data's, per goal and axis.

    Attributes:
        fitted: ``(G, 2)`` the fit's constant mean, px/step.
        data_mean: ``(G, 2)`` the count-weighted mean training velocity, px/step.
        se: ``(G, 2)`` its standard error clustered by pedestrian, px/step (NaN with one
            pedestrian).
        z: ``(G, 2)`` ``(fitted - data_mean) / se``.
        num_peds: ``(G,)`` pedestrians (clusters) per goal.
        flagged: ``(G, 2)`` ``|z| > threshold``.
        threshold: the flag's threshold in standard errors.
    """

    fitted: NDArray[np.float64]
    data_mean: NDArray[np.float64]
    se: NDArray[np.float64]
    z: NDArray[np.float64]
    num_peds: NDArray[np.int64]
    flagged: NDArray[np.bool_]
    threshold: float


def clustered_mean(values: NDArray, clusters: NDArray) -> tuple[NDArray, NDArray]:
    """The mean of ``values (n, d)`` and its CR1 standard error with ``clusters (n,)`` (module
    docstring); ``(d,)`` each, the error NaN with fewer than two clusters."""
    values = np.asarray(values, np.float64)
    mean = values.mean(axis=0)
    ids, inverse = np.unique(np.asarray(clusters), return_inverse=True)
    c, n = len(ids), len(values)
    sums = np.zeros((c, values.shape[1]))
    np.add.at(sums, inverse, values - mean)
    if c < 2:
        return mean, np.full(values.shape[1], np.nan)
    return mean, np.sqrt(c / (c - 1) * np.sum(sums**2, axis=0)) / n


def check_means(fit: InteractionFit, goal_data: GoalData, threshold: float = THRESHOLD) -> MeanCheck:
    """:class:`MeanCheck` of ``fit`` against the pairs it was fitted on."""
    fitted = np.asarray(fit.hyper.mean, np.float64)
    stats = [clustered_mean(p.velocities, p.ped_ids) for p in goal_data.pairs]
    data_mean = np.stack([m for m, _ in stats])
    se = np.stack([s for _, s in stats])
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (fitted - data_mean) / se
    flagged = np.abs(np.nan_to_num(z, nan=0.0)) > threshold
    peds = np.asarray([len(np.unique(p.ped_ids)) for p in goal_data.pairs], np.int64)
    return MeanCheck(fitted, data_mean, se, z, peds, flagged, float(threshold))


def mean_check_table(check: MeanCheck) -> str:
    """Plain text, one row per GP: fitted mean, data mean +- clustered SE, z, flag."""
    head = f"{'goal':>4} {'axis':>4} {'peds':>5} {'fitted':>8} {'data mean':>10} {'se':>7} {'z':>7}"
    lines = [head, "-" * (len(head) + 5)]
    for g in range(check.fitted.shape[0]):
        for a, name in enumerate(AXES):
            lines.append(f"{g:>4} {name:>4} {int(check.num_peds[g]):>5} {check.fitted[g, a]:>8.2f} "
                         f"{check.data_mean[g, a]:>10.2f} {check.se[g, a]:>7.2f} {check.z[g, a]:>7.1f}"
                         f"{'  FLAG' if check.flagged[g, a] else ''}")
    return "\n".join(lines)


def mean_warnings(check: MeanCheck) -> list[str]:
    """One sentence per flagged GP (empty when every mean is within the threshold)."""
    return [
        f"goal {g} axis {AXES[a]}: fitted mean {check.fitted[g, a]:.2f} px/step is "
        f"{abs(check.z[g, a]):.1f} clustered standard errors from its training data's "
        f"{check.data_mean[g, a]:.2f} +- {check.se[g, a]:.2f} ({int(check.num_peds[g])} pedestrians): "
        "the mean is weakly identified and traded against the kernel"
        for g, a in zip(*np.nonzero(check.flagged))
    ]
