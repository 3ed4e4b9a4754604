"""A plain NumPy oracle of goal inference (eq. 5) and the joint rollout (Algorithm 1).

The same algorithm as :func:`crowdgp.inference.rollout.simulate`, written as explicit loops over
steps, samples and agents: one Cholesky factorisation per (draw, agent, goal, axis) with SciPy,
occupancy grids by counting neighbours one by one. It is slow and it is meant to be: it is the
independent implementation the tests (and benchmarks) compare the jitted simulator against.

Randomness is an input, not a key: given the same standard normals ``eps (H, S, N, 2)`` and the
same drawn goals ``(S, N)`` it must give the numbers ``simulate`` gives. :func:`draws_from_key`
recomputes those draws from ``simulate``'s key (the only JAX in this module), exactly as
``simulate`` derives them: ``key_goal, key_eps = jax.random.split(key)``; goals from
``jax.random.categorical(key_goal, log P(g | path)[s mod K])``, the known goal overriding; and
``eps = jax.random.normal(key_eps, (H, S, N, 2))``.

Units: pixels and pixels per step. Shapes: ``K`` hyperparameter draws, ``G`` goals, ``N`` (padded)
agents, ``P`` (padded) pairs, ``D = M^2`` grid cells, ``S`` samples, ``H`` steps.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg
import scipy.special
from numpy.typing import NDArray

GRID_MODES = ("mean", "per_sample", "frozen")


class ReferenceRollout(NamedTuple):
    """Result of :func:`simulate_reference`.

    Attributes:
        samples: ``(S, H, N, 2)`` sampled positions, pixels, steps ``t+1 .. t+H``.
        goal_posterior: ``(K, N, G)`` P(g | observed path) under each hyperparameter draw (eq. 5).
        used_prior: ``(N,)`` bool, too few observed pairs (the robot: False).
    """

    samples: NDArray[np.float64]
    goal_posterior: NDArray[np.float64]
    used_prior: NDArray[np.bool_]


def _np(tree):
    return type(tree)(*(np.asarray(a, dtype=np.float64) for a in tree))


def se_ard(x1: NDArray, x2: NDArray, sigma_f: float, lengthscale: NDArray) -> NDArray:
    """Eq. 3 without noise: ``(n, D)``, ``(m, D)`` -> ``(n, m)``."""
    out = np.empty((len(x1), len(x2)))
    for i in range(len(x1)):
        for j in range(len(x2)):
            r = (x1[i] - x2[j]) / lengthscale
            out[i, j] = sigma_f**2 * np.exp(-0.5 * np.sum(r * r))
    return out


def log_marginal(x: NDArray, y: NDArray, noise_var: NDArray, sigma_f, lengthscale, mean, jitter) -> float:
    """``log N(y | mean, K(x, x) + diag(noise_var + jitter))`` for ``n`` real observations."""
    n = len(y)
    if n == 0:
        return 0.0
    cov = se_ard(x, x, sigma_f, lengthscale) + np.diag(noise_var + jitter)
    chol = np.linalg.cholesky(cov)
    z = scipy.linalg.solve_triangular(chol, y - mean, lower=True)
    return float(-0.5 * z @ z - np.sum(np.log(np.diag(chol))) - 0.5 * n * np.log(2.0 * np.pi))


class GP(NamedTuple):
    """One conditioned GP: enough to predict the latent velocity at a grid."""

    x: NDArray
    cho: tuple | None
    alpha: NDArray
    sigma_f: float
    lengthscale: NDArray
    mean: float
    sigma_n: float


def condition(x, y, noise_var, sigma_f, lengthscale, mean, sigma_n, jitter) -> GP:
    """Condition on ``y (n,)`` at ``x (n, D)`` with noise ``noise_var (n,)`` (+ jitter)."""
    if len(y) == 0:
        return GP(x, None, np.zeros(0), sigma_f, lengthscale, mean, sigma_n)
    cov = se_ard(x, x, sigma_f, lengthscale) + np.diag(noise_var + jitter)
    cho = scipy.linalg.cho_factor(cov, lower=True)
    return GP(x, cho, scipy.linalg.cho_solve(cho, y - mean), sigma_f, lengthscale, mean, sigma_n)


def predict(gp: GP, grid: NDArray) -> tuple[float, float]:
    """Predictive mean and variance of the latent ``f`` at one grid ``(D,)`` (clipped at 0)."""
    if gp.cho is None:
        return gp.mean, gp.sigma_f**2
    ks = se_ard(gp.x, grid[None, :], gp.sigma_f, gp.lengthscale)[:, 0]
    var = gp.sigma_f**2 - ks @ scipy.linalg.cho_solve(gp.cho, ks)
    return gp.mean + ks @ gp.alpha, max(var, 0.0)


def occupancy(positions: NDArray, real: NDArray, grid_size: int, window_px: float) -> NDArray:
    """``(N, M*M)`` neighbour counts of every real agent (eq. 2) by counting one pair at a time."""
    n = len(positions)
    cell = window_px / grid_size
    grids = np.zeros((n, grid_size * grid_size))
    for i in range(n):
        if not real[i]:
            continue
        for j in range(n):
            if j == i or not real[j]:
                continue
            a = int(np.floor((positions[j, 0] - positions[i, 0] + window_px / 2.0) / cell))
            b = int(np.floor((positions[j, 1] - positions[i, 1] + window_px / 2.0) / cell))
            if 0 <= a < grid_size and 0 <= b < grid_size:
                grids[i, a + grid_size * b] += 1.0
    return grids


def _own_pairs(feats, i):
    keep = np.asarray(feats.pair_mask[i], bool)
    return np.asarray(feats.pair_grids[i])[keep], np.asarray(feats.pair_velocities[i])[keep]


def goal_posterior_reference(hyper, feats, jitter: float, min_pairs: int = 1) -> tuple[NDArray, NDArray]:
    """Eq. 5 under one hyperparameter draw (batch ``(G, 2)``): ``(N, G)`` and ``(N,)`` used-prior."""
    hyper = _np(hyper)
    n, g_count = np.shape(feats.goal_prior)
    post = np.zeros((n, g_count))
    used = np.zeros(n, bool)
    for i in range(n):
        x, v = _own_pairs(feats, i)
        with np.errstate(divide="ignore"):  # a one-hot prior (the robot) has log 0 = -inf
            log_prior = np.log(np.asarray(feats.goal_prior[i], dtype=np.float64))
        known = int(feats.known_goal[i]) >= 0
        if known or len(v) < min_pairs:
            logp = log_prior
            used[i] = not known
        else:
            ll = np.array([
                sum(
                    log_marginal(x, v[:, a], np.full(len(v), hyper.sigma_n[g, a] ** 2), hyper.sigma_f[g, a],
                                 hyper.lengthscale[g, a], hyper.mean[g, a], jitter)
                    for a in range(2)
                )
                for g in range(g_count)
            ])
            logp = log_prior + ll
        logp = logp - scipy.special.logsumexp(logp)
        post[i] = np.exp(logp)
    return post, used


def draws_from_key(key, goal_posterior, known_goal, *, horizon: int, num_samples: int):
    """The goals ``(S, N)`` and standard normals ``(H, S, N, 2)`` that ``simulate`` draws from ``key``.

    Args:
        key: the PRNG key given to ``simulate``.
        goal_posterior: ``(K, N, G)`` the goal posterior per hyperparameter draw.
        known_goal: ``(N,)`` the known goal index, -1 where unknown.
    """
    import jax
    import jax.numpy as jnp

    post = jnp.asarray(goal_posterior)
    num_draws, n, _ = post.shape
    key_goal, key_eps = jax.random.split(key)
    draw_of_sample = jnp.arange(num_samples) % num_draws
    goals = jax.random.categorical(key_goal, jnp.log(post[draw_of_sample]), axis=-1)
    known = jnp.asarray(known_goal)
    goals = jnp.where(known[None, :] >= 0, known[None, :], goals)
    eps = jax.random.normal(key_eps, (horizon, num_samples, n, 2), dtype=post.dtype)
    return np.asarray(goals), np.asarray(eps)


def simulate_reference(
    hyper,
    feats,
    eps: NDArray,
    goals: NDArray,
    *,
    horizon: int,
    grid_mode: str,
    grid_size: int,
    window_px: float,
    jitter: float,
    train=None,
    min_pairs: int = 1,
) -> ReferenceRollout:
    """Algorithm 1 with given random draws, as loops (see the module docstring).

    Args:
        hyper: :class:`~crowdgp.models.gp.Hyper` with batch ``(K, G, 2)``.
        feats: :class:`~crowdgp.inference.features.CrowdFeatures`.
        eps: ``(H, S, N, 2)`` standard normals. goals: ``(S, N)`` each sample's goal per agent.
        train: collapsed training pairs, batch ``(G, 2)`` (``"own+train"`` conditioning) or ``None``.
        min_pairs: fewer observed pairs: the goal posterior is the prior.

    Returns:
        :class:`ReferenceRollout`.
    """
    if grid_mode not in GRID_MODES:
        raise ValueError(f"grid_mode must be one of {GRID_MODES}, got {grid_mode!r}")
    hyper = _np(hyper)
    eps = np.asarray(eps, dtype=np.float64)
    goals = np.asarray(goals)
    num_draws, g_count = hyper.sigma_f.shape[:2]
    _, num_samples, n, _ = eps.shape
    if eps.shape[0] != horizon or goals.shape != (num_samples, n):
        raise ValueError(f"expected eps ({horizon}, S, {n}, 2) and goals (S, {n}), got {eps.shape}, {goals.shape}")
    real = np.asarray(feats.agent_mask, bool)
    tr = None if train is None else type(train)(*(np.asarray(a) for a in train))

    # eq. 5 under every draw
    posts = [goal_posterior_reference(type(hyper)(*(a[k] for a in hyper)), feats, jitter, min_pairs)
             for k in range(num_draws)]

    # one conditioned GP per (draw, agent, goal, axis), on the agent's own pairs (+ its goal's training pairs)
    gps = {}
    for k in range(num_draws):
        for i in range(n):
            x, v = _own_pairs(feats, i)
            for g in range(g_count):
                for a in range(2):
                    sf, ls = hyper.sigma_f[k, g, a], hyper.lengthscale[k, g, a]
                    mu, sn = hyper.mean[k, g, a], hyper.sigma_n[k, g, a]
                    xx, yy, noise = x, v[:, a], np.full(len(v), sn**2)
                    if tr is not None:
                        keep = tr.mask[g, a].astype(bool)
                        xx = np.concatenate([tr.inputs[g, a][keep], x])
                        yy = np.concatenate([tr.mean[g, a][keep], v[:, a]])
                        noise = np.concatenate([sn**2 / tr.counts[g, a][keep], noise])
                    gps[k, i, g, a] = condition(xx, yy, noise, sf, ls, mu, sn, jitter)

    samples = np.zeros((num_samples, horizon, n, 2))
    pos = np.repeat(np.asarray(feats.current, np.float64)[None], num_samples, axis=0)  # (S, N, 2)
    grid = np.repeat(np.asarray(feats.grid_now, np.float64)[None], num_samples, axis=0)  # (S, N, D)
    for h in range(horizon):
        new_pos = np.zeros_like(pos)
        for s in range(num_samples):
            k = s % num_draws
            for i in range(n):
                g = int(goals[s, i])
                for a in range(2):
                    gp = gps[k, i, g, a]
                    mean, var = predict(gp, grid[s, i])
                    vel = mean + np.sqrt(var + gp.sigma_n**2) * eps[h, s, i, a]
                    new_pos[s, i, a] = pos[s, i, a] + vel
        pos = new_pos
        samples[:, h] = pos
        if grid_mode == "frozen":
            continue
        per_sample = np.stack([occupancy(pos[s], real, grid_size, window_px) for s in range(num_samples)])
        if grid_mode == "mean":  # line 8 of Algorithm 1: every sample reads the mean grid
            grid = np.repeat(per_sample.mean(axis=0)[None], num_samples, axis=0)
        else:
            grid = per_sample
    return ReferenceRollout(samples, np.stack([p for p, _ in posts]), posts[0][1])
