"""Prediction metrics (Vemula et al. 2017, Sec. V-A) and bootstrap confidence intervals.

Pure NumPy functions on arrays; no state, no global seeds (a ``numpy.random.Generator`` or an
integer seed is passed in). Units are whatever the inputs are in (pixels or metres).

- displacement error at step ``k``: ``||pred_k - truth_k||_2`` (Euclidean).
- ADE: mean displacement error over the predicted steps of one prediction (Pellegrini et al.
  2009). The paper's text says "mean squared error" but its numbers (ADE = FDE at ``H = 1``) are
  Euclidean distances, as in every later use of the metric.
- FDE: displacement error at the last predicted step (Alahi et al. 2016).
- collision rate: see :func:`collision_flags`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: two-sided coverage of every interval
CI_LEVEL = 0.95


def displacement_errors(pred: ArrayLike, truth: ArrayLike) -> NDArray[np.float64]:
    """Euclidean error per step.

    Args:
        pred, truth: ``(..., H, 2)`` positions.

    Returns:
        ``(..., H)`` distances.
    """
    pred = np.asarray(pred, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if pred.shape != truth.shape or pred.shape[-1:] != (2,):
        raise ValueError(
            f"pred and truth must both be (..., H, 2), got {pred.shape}, {truth.shape}"
        )
    return np.hypot(pred[..., 0] - truth[..., 0], pred[..., 1] - truth[..., 1])


def ade(pred: ArrayLike, truth: ArrayLike) -> NDArray[np.float64] | float:
    """Average displacement error: ``(..., H, 2)`` -> ``(...)``, mean over the ``H`` steps."""
    return displacement_errors(pred, truth).mean(axis=-1)


def fde(pred: ArrayLike, truth: ArrayLike) -> NDArray[np.float64] | float:
    """Final displacement error: ``(..., H, 2)`` -> ``(...)``, error at step ``H``."""
    return displacement_errors(pred, truth)[..., -1]


def collision_flags(paths: ArrayLike, valid: ArrayLike | None, radius: float) -> NDArray[np.bool_]:
    """Which agents come closer than ``radius`` to another agent at the same step.

    Definition used everywhere in crowdgp: for the agents of one prediction frame ``t0``, agent
    ``i`` *collides* if there is a step ``k`` and another agent ``j != i`` with both valid at
    ``k`` and ``||paths[i, k] - paths[j, k]|| < radius`` (strictly closer; centres of the agents).
    Applied to predicted paths it measures how often a method predicts overlapping pedestrians;
    applied to the true paths of the same agents and steps it gives the reference rate of the data.

    Args:
        paths: ``(N, K, 2)`` positions of ``N`` agents over ``K`` steps (metres for the config's
            ``collision_radius_m``).
        valid: ``(N, K)`` bool, the step is scored for the agent (``None``: all valid). Invalid
            steps (NaN positions included) never collide.
        radius: distance threshold, same units as ``paths``.

    Returns:
        ``(N,)`` bool.
    """
    paths = np.asarray(paths, dtype=np.float64)
    if paths.ndim != 3 or paths.shape[-1] != 2:
        raise ValueError(f"paths must be (N, K, 2), got {paths.shape}")
    n, k, _ = paths.shape
    valid = np.ones((n, k), bool) if valid is None else np.asarray(valid, bool)
    if valid.shape != (n, k):
        raise ValueError(f"valid must be {(n, k)}, got {valid.shape}")
    valid = valid & np.all(np.isfinite(paths), axis=-1)
    diff = paths[:, None] - paths[None, :]  # (N, N, K, 2)
    with np.errstate(invalid="ignore"):
        close = np.hypot(diff[..., 0], diff[..., 1]) < radius
    close &= valid[:, None] & valid[None, :]
    close[np.arange(n), np.arange(n)] = False
    return close.any(axis=(1, 2))


def collision_rate(paths: ArrayLike, valid: ArrayLike | None, radius: float) -> float:
    """Fraction of the ``N`` agents that collide (:func:`collision_flags`); NaN for ``N = 0``."""
    flags = collision_flags(paths, valid, radius)
    return float(flags.mean()) if flags.size else float("nan")


class Interval(NamedTuple):
    """A bootstrap percentile interval: ``low``, ``high`` (level :data:`CI_LEVEL`)."""

    low: float
    high: float


def _rng(key_or_seed: int | np.random.Generator) -> np.random.Generator:
    if isinstance(key_or_seed, np.random.Generator):
        return key_or_seed
    return np.random.default_rng(key_or_seed)


def _group_layout(
    values: NDArray, groups: ArrayLike, strata: ArrayLike | None
) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Per-group sums and counts, and each group's stratum (``0..S-1``)."""
    groups = np.asarray(groups)
    if groups.shape != values.shape or values.ndim != 1:
        raise ValueError(f"values and groups must be (n,), got {values.shape}, {groups.shape}")
    strata = np.zeros(len(values), np.int64) if strata is None else np.asarray(strata)
    if strata.shape != values.shape:
        raise ValueError(f"strata must be (n,) like values, got {strata.shape}")
    _, s_index = np.unique(strata, return_inverse=True)
    # a group is identified by (stratum, group): the same id in two strata is two groups
    pairs = np.stack([s_index, np.unique(groups, return_inverse=True)[1]], axis=1)
    keys, g_index = np.unique(pairs, axis=0, return_inverse=True)
    g_index = g_index.ravel()
    sums = np.bincount(g_index, weights=values, minlength=len(keys))
    counts = np.bincount(g_index, minlength=len(keys)).astype(np.float64)
    return sums, counts, keys[:, 0], s_index


def _resampled_stat(
    sums: NDArray, counts: NDArray, g_stratum: NDArray, rng: np.random.Generator, num: int
) -> NDArray[np.float64]:
    """``(num,)`` statistic on resamples: mean over strata of the pooled mean within a stratum,
    groups drawn with replacement within their stratum (as many as the stratum has)."""
    num_strata = int(g_stratum.max()) + 1
    stats = np.zeros(num)
    for s in range(num_strata):
        idx = np.flatnonzero(g_stratum == s)
        draw = idx[rng.integers(0, len(idx), size=(num, len(idx)))]
        stats += sums[draw].sum(axis=1) / counts[draw].sum(axis=1)
    return stats / num_strata


def hierarchical_mean(values: ArrayLike, strata: ArrayLike | None = None) -> float:
    """Mean over strata of the mean within each stratum (the pooled mean without strata)."""
    values = np.asarray(values, dtype=np.float64)
    if strata is None:
        return float(values.mean())
    _, s_index = np.unique(np.asarray(strata), return_inverse=True)
    sums = np.bincount(s_index, weights=values)
    counts = np.bincount(s_index)
    return float(np.mean(sums / counts))


def bootstrap_ci(
    values: ArrayLike,
    groups: ArrayLike,
    key_or_seed: int | np.random.Generator,
    num: int,
    *,
    strata: ArrayLike | None = None,
) -> Interval:
    """95% percentile interval of a mean, resampling whole groups (a cluster bootstrap).

    The statistic is :func:`hierarchical_mean`: the pooled mean of ``values`` (without
    ``strata``), or the mean over strata of the pooled mean within each stratum. A resample
    draws, in each stratum, as many groups as it has, with replacement; all values of a drawn
    group come along (values of one pedestrian are correlated, so the pedestrian is the unit).

    Args:
        values: ``(n,)`` per-point values (e.g. the ADE of one prediction).
        groups: ``(n,)`` the group of each value (e.g. a pedestrian id).
        key_or_seed: an integer seed or a ``numpy.random.Generator``.
        num: number of resamples.
        strata: ``(n,)`` optional stratum of each value (e.g. the scenario); groups are
            resampled within their stratum and the strata are kept.

    Returns:
        :class:`Interval` ``(low, high)``; NaNs for no values.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return Interval(float("nan"), float("nan"))
    sums, counts, g_stratum, _ = _group_layout(values, groups, strata)
    stats = _resampled_stat(sums, counts, g_stratum, _rng(key_or_seed), num)
    tail = 100 * (1 - CI_LEVEL) / 2
    low, high = np.percentile(stats, [tail, 100 - tail])
    return Interval(float(low), float(high))


def paired_bootstrap_ci(
    values_a: ArrayLike,
    values_b: ArrayLike,
    groups: ArrayLike,
    key_or_seed: int | np.random.Generator,
    num: int,
    *,
    strata: ArrayLike | None = None,
) -> Interval:
    """95% interval of ``mean(a) - mean(b)`` for two methods scored on the same points.

    ``values_a[i]`` and ``values_b[i]`` belong to the same point (same pedestrian and time), so
    the difference is the mean of the per-point differences and both methods see the same
    resampled groups (:func:`bootstrap_ci` on ``a - b``).
    """
    a = np.asarray(values_a, dtype=np.float64)
    b = np.asarray(values_b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired values must have one shape, got {a.shape} and {b.shape}")
    return bootstrap_ci(a - b, groups, key_or_seed, num, strata=strata)
