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

The profile (:func:`profile_means`) shows how weakly: for each GP, the log marginal likelihood
(Eq. 4) with the mean held at each of a grid of values and the other hyperparameters
(``sigma_f``, the lengthscales, ``sigma_n``) re-maximised within the config's bounds. A constant
mean ``m`` is a shift of the targets: ``log p(y | m, theta) = log p(y - m | 0, theta)``, so each
point is a zero-mean fit of the shifted collapsed data (the group means shift, the within-group
sums of squares do not).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import NDArray

from crowdgp.config import Config
from crowdgp.inference.map_fit import AXES, InteractionFit, _initial_point, _optimise, own_data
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


class MeanProfile(NamedTuple):
    """The profile log marginal likelihood along each GP's constant mean (module docstring).

    Attributes:
        values: ``(G, 2, K)`` the means held fixed, px/step (sorted; the fitted mean and the data
            mean among them).
        log_marginal: ``(G, 2, K)`` the maximised log marginal likelihood (Eq. 4) at each, nats.
        check: the :class:`MeanCheck` the grid was laid around.
    """

    values: NDArray[np.float64]
    log_marginal: NDArray[np.float64]
    check: MeanCheck


def _profile_grid(fitted: float, data_mean: float, se: float, num: int) -> NDArray[np.float64]:
    lo, hi = min(fitted, data_mean), max(fitted, data_mean)
    pad = max(3.0 * (se if np.isfinite(se) else 0.0), 0.25 * (hi - lo), 0.5)
    return np.unique(np.concatenate([np.linspace(lo - pad, hi + pad, num), [fitted, data_mean]]))


def profile_means(fit: InteractionFit, goal_data: GoalData, config: Config, num: int = 11) -> MeanProfile:
    """:class:`MeanProfile` of every GP of ``fit`` (``num`` evenly spaced values plus the fitted and
    the data mean). Each point takes the best of three L-BFGS-B starts: the fit's own kernel
    hyperparameters, the data-scaled start of :mod:`crowdgp.inference.map_fit`, and the optimum
    of its neighbour towards the fitted mean (the grid is swept outward from it)."""
    check = check_means(fit, goal_data)
    zero = config.replace(mean_function="zero")
    g_count, d = fit.num_goals, fit.hyper.lengthscale.shape[-1]
    grids = [[_profile_grid(check.fitted[g, a], check.data_mean[g, a], check.se[g, a], num) for a in range(2)]
             for g in range(g_count)]
    k = max(len(v) for row in grids for v in row)
    values = np.full((g_count, 2, k), np.nan)
    logml = np.full((g_count, 2, k), np.nan)
    for g in range(g_count):
        for a in range(2):
            one = own_data(jax.tree.map(lambda x: x[g:g + 1, a:a + 1], fit.data))
            warm = np.concatenate([[np.log(float(fit.hyper.sigma_f[g, a]))],
                                   np.log(np.asarray(fit.hyper.lengthscale[g, a], np.float64)),
                                   [np.log(float(fit.hyper.sigma_n[g, a]))]])
            grid = grids[g][a]
            centre = int(np.argmin(np.abs(grid - check.fitted[g, a])))
            # outward from the fitted mean, each point also started from its inner neighbour's optimum
            for side in (range(centre, len(grid)), range(centre, -1, -1)):
                previous = warm
                for i in side:
                    shifted = one._replace(mean=jnp.where(one.mask, one.mean - grid[i], 0.0))
                    starts = (warm, previous, _initial_point(shifted, d, "zero"))
                    best = min((_optimise(shifted, zero, u) for u in starts), key=lambda r: r.fun)
                    if np.isnan(logml[g, a, i]) or -best.fun > logml[g, a, i]:
                        values[g, a, i], logml[g, a, i] = grid[i], -float(best.fun)
                    previous = best.x
    return MeanProfile(values, logml, check)


def profile_csv(profile: MeanProfile) -> str:
    """The profile as CSV text: ``goal,axis,mean_px_per_step,log_marginal,fitted,data_mean,se``."""
    lines = ["goal,axis,mean_px_per_step,log_marginal,fitted,data_mean,se"]
    c = profile.check
    for g, a, i in zip(*np.nonzero(np.isfinite(profile.values))):
        lines.append(f"{g},{AXES[a]},{profile.values[g, a, i]!r},{profile.log_marginal[g, a, i]!r},"
                     f"{c.fitted[g, a]!r},{c.data_mean[g, a]!r},{c.se[g, a]!r}")
    return "\n".join(lines) + "\n"


def profile_summary(profile: MeanProfile) -> list[str]:
    """Per GP, how much log marginal likelihood moving the mean to its data's costs (nats)."""
    c, out = profile.check, []
    for g in range(profile.values.shape[0]):
        for a in range(2):
            v, l = profile.values[g, a], profile.log_marginal[g, a]
            at = {float(x): float(y) for x, y in zip(v, l) if np.isfinite(x)}
            drop = at[float(c.fitted[g, a])] - at[float(c.data_mean[g, a])]
            out.append(f"goal {g} {AXES[a]}: log ML {at[float(c.fitted[g, a])]:.2f} at the fitted mean "
                       f"{c.fitted[g, a]:.2f}, {at[float(c.data_mean[g, a])]:.2f} at the data mean "
                       f"{c.data_mean[g, a]:.2f} (a drop of {drop:.2f} nats)")
    return out
