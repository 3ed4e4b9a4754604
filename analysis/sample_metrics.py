"""Scores of a predictive *distribution* given by Monte Carlo samples (beyond Table I).

Written for one prediction (one agent, one ``t0``): ``samples (S, T, 2)`` sampled positions at
steps ``1..T`` after ``t0`` and ``truth (T, 2)``, metres; only the first ``m <= T`` steps are scored
(the track may end earlier). Batched versions take a leading prediction axis ``P`` and a
``truth_steps (P,)`` array. Pure NumPy; every function has an independent reference in the tests
(``scipy.stats.gaussian_kde``, brute-force loops).

Kernel density estimate (as in the trajectory-forecasting literature, e.g. Trajectron++):
at each step the ``S`` sampled positions define a Gaussian KDE with Scott's bandwidth,
``Sigma = cov(samples) * S^(-2 / (d + 4))`` with ``d = 2`` (scipy's default), plus a floor of
:data:`COV_FLOOR_M2` on the diagonal so that identical samples still give a density.

- **NLL** (nats): ``-mean_{k<=m} max(log p_k(y_k), -20)`` (the clip at -20 is the field's).
- **HDR level of the truth** (Hyndman 1996): ``q_k = mean_s [p_k^(-s)(x_ks) > p_k(y_k)]``, the
  mass of the sample density above the truth's density (each sample's density leaves its own
  kernel out, :func:`kde_log_density`). The truth is inside the ``p`` highest-density
  region iff ``q_k <= p``; the coverage of the ``p``-HDR is the fraction of predictions with
  ``q <= p`` (read at step ``min(H, m)``).
- **minADE_k / minFDE_k**: ADE / FDE of the best of the first ``k`` samples (20 in the field).
- **Energy score** (Gneiting & Raftery 2007), on the whole scored trajectory flattened to
  ``2m`` dimensions: ``ES = mean_s ||X_s - y|| - 1/2 mean_{s,s'} ||X_s - X_s'||`` (metres; lower
  is better; a proper scoring rule).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: log-density clip of the NLL (nats), as in the field
LOG_DENSITY_CLIP = -20.0
#: added to the diagonal of every KDE bandwidth matrix, m^2 ((0.1 mm)^2: only matters when all
#: samples coincide)
COV_FLOOR_M2 = 1e-8
#: samples of the best-of-k metrics
MIN_K = 20


def kde_bandwidth(samples: ArrayLike) -> NDArray[np.float64]:
    """Scott's bandwidth matrix of ``samples (..., S, 2)`` -> ``(..., 2, 2)``, m^2."""
    x = np.asarray(samples, dtype=np.float64)
    s = x.shape[-2]
    if s < 2:
        raise ValueError(f"a KDE needs at least 2 samples, got {s}")
    c = x - x.mean(axis=-2, keepdims=True)
    cov = np.einsum("...si,...sj->...ij", c, c) / (s - 1)
    return cov * s ** (-2.0 / (2 + 4)) + COV_FLOOR_M2 * np.eye(2)


def kde_log_density(samples: ArrayLike, points: ArrayLike | None = None) -> NDArray[np.float64]:
    """Log-density of the Gaussian KDE of ``samples (..., S, 2)`` at ``points (..., Q, 2)`` ->
    ``(..., Q)`` (leading axes broadcast), log m^-2.

    ``points=None``: at the samples themselves, each *leaving itself out* (``S - 1`` kernels,
    same bandwidth): with its own kernel a sample would look denser than a new point from the
    same distribution, and HDR coverage would be biased low.
    """
    x = np.asarray(samples, dtype=np.float64)
    loo = points is None
    q = x if loo else np.asarray(points, dtype=np.float64)
    bw = kde_bandwidth(x)
    # whiten with the bandwidth's Cholesky factor L (bw = L L^T): maha = |L^-1 (q - x)|^2, as two
    # broadcast differences (several times faster than an einsum with the 2 x 2 inverse)
    l11 = np.sqrt(bw[..., 0, 0])
    l21 = bw[..., 1, 0] / l11
    l22 = np.sqrt(bw[..., 1, 1] - l21 * l21)
    centre = x.mean(axis=-2, keepdims=True)

    def white(p):  # (..., K, 2) -> the two whitened coordinates (..., K)
        p = p - centre
        u = p[..., 0] / l11[..., None]
        return u, (p[..., 1] - l21[..., None] * u) / l22[..., None]

    xu, xv = white(x)
    qu, qv = (xu, xv) if loo else white(q)
    du = qu[..., :, None] - xu[..., None, :]  # (..., Q, S)
    dv = qv[..., :, None] - xv[..., None, :]
    log_k = du * du
    log_k += dv * dv
    log_k *= -0.5  # -maha / 2
    s = x.shape[-2]
    if loo:
        log_k[..., np.arange(s), np.arange(s)] = -np.inf
    top = log_k.max(axis=-1, keepdims=True)
    log_k -= top
    np.exp(log_k, out=log_k)
    log_norm = np.log(2 * np.pi) + np.log(l11) + np.log(l22)  # + 0.5 log det(bw)
    return top[..., 0] + np.log(log_k.sum(axis=-1)) - log_norm[..., None] - np.log(s - 1 if loo else s)


def _step_mask(truth_steps: NDArray, num_steps: int) -> NDArray[np.bool_]:
    return np.arange(num_steps)[None, :] < np.asarray(truth_steps)[:, None]


def _check(samples: NDArray, truth: NDArray, truth_steps: NDArray) -> None:
    if samples.ndim != 4 or samples.shape[-1] != 2:
        raise ValueError(f"samples must be (P, S, T, 2), got {samples.shape}")
    p, _, t, _ = samples.shape
    if truth.shape != (p, t, 2):
        raise ValueError(f"truth must be {(p, t, 2)}, got {truth.shape}")
    if truth_steps.shape != (p,) or np.any(truth_steps < 1) or np.any(truth_steps > t):
        raise ValueError(f"truth_steps must be (P,) in 1..{t}")


class StepScores:
    """Per-(prediction, step) scores that every horizon reads (computed once).

    Attributes:
        log_density: ``(P, T)`` KDE log-density of the truth (unclipped; NaN past the track).
        hdr_level: ``(P, T)`` the truth's HDR level ``q`` (NaN past the track).
    """

    def __init__(self, samples: ArrayLike, truth: ArrayLike, truth_steps: ArrayLike, *, chunk: int = 64):
        x = np.asarray(samples, dtype=np.float64)
        y = np.asarray(truth, dtype=np.float64)
        m = np.asarray(truth_steps, dtype=np.int64)
        _check(x, np.nan_to_num(y), m)
        p, s, t, _ = x.shape
        self.log_density = np.full((p, t), np.nan)
        self.hdr_level = np.full((p, t), np.nan)
        # only the (prediction, step) cells within the track: the KDEs past it are never read
        cell_p, cell_t = np.nonzero(_step_mask(m, t))
        rows = chunk * t
        for lo in range(0, len(cell_p), rows):
            ip, it = cell_p[lo : lo + rows], cell_t[lo : lo + rows]
            xs = x[ip, :, it]  # (c, S, 2)
            ys = y[ip, it][:, None, :]  # (c, 1, 2)
            at_truth = kde_log_density(xs, ys)[..., 0]  # (c,)
            at_samples = kde_log_density(xs)  # (c, S), each sample left out
            self.log_density[ip, it] = at_truth
            self.hdr_level[ip, it] = np.mean(at_samples > at_truth[..., None], axis=-1)
        self.truth_steps = m


def nll(scores: StepScores, horizon: int) -> NDArray[np.float64]:
    """``(P,)`` NLL over the scored steps ``<= horizon``, nats (log-density clipped at -20)."""
    ld = scores.log_density[:, :horizon]
    clipped = np.where(np.isnan(ld), np.nan, np.maximum(ld, LOG_DENSITY_CLIP))
    return -np.nanmean(clipped, axis=1)


def hdr_level_at(scores: StepScores, horizon: int) -> NDArray[np.float64]:
    """``(P,)`` the truth's HDR level at step ``min(horizon, m)``."""
    k = np.minimum(horizon, scores.truth_steps) - 1
    return scores.hdr_level[np.arange(len(k)), k]


def coverage(levels: ArrayLike, p: float) -> NDArray[np.bool_]:
    """``(P,)`` "the truth lies in the ``p`` highest-density region" from HDR levels."""
    return np.asarray(levels) <= p


def min_displacement(samples: ArrayLike, truth: ArrayLike, truth_steps: ArrayLike, horizon: int,
                     k: int = MIN_K) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(minADE_k, minFDE_k)``, each ``(P,)``, over the first ``k`` samples, steps ``<= horizon``.

    minADE and minFDE each take their own best sample (the field's convention).
    """
    x = np.asarray(samples, dtype=np.float64)[:, :k, :horizon]
    y = np.asarray(truth, dtype=np.float64)[:, :horizon]
    m = np.minimum(np.asarray(truth_steps), horizon)
    err = np.linalg.norm(x - np.nan_to_num(y)[:, None], axis=-1)  # (P, k, h)
    mask = _step_mask(m, err.shape[-1])[:, None, :]
    ade = np.where(mask, err, 0.0).sum(-1) / m[:, None]
    fde = err[np.arange(len(m)), :, m - 1]
    return ade.min(axis=1), fde.min(axis=1)


def energy_score(samples: ArrayLike, truth: ArrayLike, truth_steps: ArrayLike, horizon: int) -> NDArray[np.float64]:
    """``(P,)`` energy score of the scored trajectory (steps ``<= min(horizon, m)``), metres."""
    x = np.asarray(samples, dtype=np.float64)[:, :, :horizon]
    y = np.nan_to_num(np.asarray(truth, dtype=np.float64)[:, :horizon])
    m = np.minimum(np.asarray(truth_steps), horizon)
    mask = _step_mask(m, x.shape[2])[:, None, :, None]
    xm = np.where(mask, x, 0.0).reshape(x.shape[0], x.shape[1], -1)  # (P, S, 2h)
    ym = np.where(mask[:, 0], y, 0.0).reshape(y.shape[0], -1)
    centre = xm.mean(axis=1, keepdims=True)  # translation-invariant; keeps the Gram trick accurate
    xm, ym = xm - centre, ym - centre[:, 0]
    to_truth = np.linalg.norm(xm - ym[:, None], axis=-1).mean(axis=1)
    sq = np.einsum("psd,psd->ps", xm, xm)
    gram = np.einsum("psd,pqd->psq", xm, xm)
    pair = np.sqrt(np.maximum(sq[:, :, None] + sq[:, None, :] - 2 * gram, 0.0))
    return to_truth - 0.5 * pair.mean(axis=(1, 2))
