"""Pointwise log-likelihoods of a GP's non-factorised Gaussian density, one term per group.

The training pairs of one pedestrian are not independent of each other, nor of the other
pedestrians' pairs: ``y ~ N(m, Sigma)`` with ``Sigma = K + sigma_n^2 I`` (eqs. 3-4) has no
per-observation factorisation. The units a statistician can defend are whole pedestrians (all
of a pedestrian's pairs held out together), with two closed forms for a Gaussian model
(Burkner, Gabry & Vehtari 2021, "Efficient leave-one-out cross-validation for Bayesian
non-factorized normal and Student-t models"):

- **Leave one group out**: ``log p(y_S | y_-S, theta)``. With ``Q = Sigma^-1`` and
  ``g = Q (y - m)``, the conditional of block ``S`` has covariance ``Q_SS^-1`` and residual
  ``y_S - E[y_S | y_-S] = Q_SS^-1 g_S``, so

      log p(y_S | y_-S) = -1/2 g_S' Q_SS^-1 g_S + 1/2 log det Q_SS - |S|/2 log(2 pi).

  One ``n x n`` inverse for all groups, then one ``|S| x |S|`` solve per group (masked to a fixed
  shape, so the groups are a ``vmap``).
- **Chain rule**: ``log p(y_g | y_<g, theta)`` for the groups in index order, from the Cholesky
  factor of ``Sigma`` with rows sorted by group: each row's whitened term is the conditional
  density of that observation given every earlier row, so the terms of a group sum to the
  group's conditional and all terms sum to ``log N(y | m, Sigma)``.

Padded rows (``group = -1``) belong to no group; the covariances here treat them as independent
unit-variance entries (:func:`crowdgp.models.gp.masked_cov`), so they change no term.

:func:`collapsed_group_terms` computes the leave-one-group-out terms (and the per-pair ones)
through the collapsed distinct inputs by Woodbury, the form used on posteriors: one ``U x U``
Cholesky per draw instead of ``n x n`` (ETH, goal 0: 132 distinct grids for some 500 pairs).

Shapes: ``y, mean (n,)``, ``cov (n, n)``, ``groups (n,)`` ints in ``[0, num_groups)`` or -1;
results ``(num_groups,)`` in nats (0 for a group without rows). Velocities in px/step.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from crowdgp.models.gp import LOG_2PI, Collapsed, Hyper, PairLayout, masked_cov
from crowdgp.models.kernels import se_ard_matrix

Array = jax.Array


@functools.partial(jax.jit, static_argnames=("num_groups",))
def group_loo_log_density(y: ArrayLike, mean: ArrayLike, cov: ArrayLike, groups: ArrayLike,
                          num_groups: int) -> Array:
    """``log p(y_S | y_-S)`` of every group ``S`` (module docstring)."""
    chol = jnp.linalg.cholesky(cov)
    eye = jnp.eye(cov.shape[0], dtype=cov.dtype)
    precision = jax.scipy.linalg.cho_solve((chol, True), eye)
    g = precision @ (y - mean)

    def one(k):
        s = groups == k
        block = jnp.where(s[:, None] & s[None, :], precision, 0.0) + jnp.diag(jnp.where(s, 0.0, 1.0))
        c = jnp.linalg.cholesky(block)
        gs = jnp.where(s, g, 0.0)
        x = jax.scipy.linalg.cho_solve((c, True), gs)
        logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(c)))  # the identity rows add 0
        return -0.5 * gs @ x + 0.5 * logdet - 0.5 * jnp.sum(s) * LOG_2PI

    return jax.vmap(one)(jnp.arange(num_groups))


@functools.partial(jax.jit, static_argnames=("num_groups",))
def group_sequential_log_density(y: ArrayLike, mean: ArrayLike, cov: ArrayLike, groups: ArrayLike,
                                 num_groups: int) -> Array:
    """``log p(y_g | y_<g)`` of every group ``g`` in index order (module docstring)."""
    key = jnp.where(groups < 0, num_groups, groups)  # padded rows last: they condition nothing
    order = jnp.argsort(key, stable=True)
    chol = jnp.linalg.cholesky(cov[order][:, order])
    z = jax.scipy.linalg.solve_triangular(chol, (y - mean)[order], lower=True)
    rows = -0.5 * z**2 - jnp.log(jnp.diagonal(chol)) - 0.5 * LOG_2PI
    return jax.ops.segment_sum(rows, key[order], num_segments=num_groups + 1)[:num_groups]


@functools.partial(jax.jit, static_argnames=("num_groups", "jitter"))
def gp_group_terms(hyper: Hyper, x: ArrayLike, y: ArrayLike, groups: ArrayLike, num_groups: int,
                   jitter: float) -> tuple[Array, Array]:
    """Both pointwise forms for one GP of eq. 3 on raw pairs: ``x (n, D)`` grids, ``y (n,)`` one
    velocity axis, ``groups (n,)`` pedestrian indices (-1 padded). Returns ``(loo, sequential)``,
    each ``(num_groups,)``; ``sequential.sum()`` is eq. 4's log marginal likelihood."""
    mask = groups >= 0
    cov = masked_cov(hyper, x, jnp.full(y.shape, hyper.sigma_n**2), mask, jitter)
    mean = jnp.where(mask, hyper.mean, 0.0)
    y = jnp.where(mask, y, 0.0)
    return (group_loo_log_density(y, mean, cov, groups, num_groups),
            group_sequential_log_density(y, mean, cov, groups, num_groups))


def group_rows(groups: ArrayLike, num_groups: int | None = None) -> np.ndarray:
    """The rows of every group, ``(num_groups, P)`` ints padded with -1 (``P`` the largest group;
    NumPy, static shapes for :func:`collapsed_group_terms`). ``groups (n,)``: -1 on padding."""
    groups = np.asarray(groups)
    num_groups = int(groups.max()) + 1 if num_groups is None else int(num_groups)
    members = [np.flatnonzero(groups == k) for k in range(num_groups)]
    width = max([1] + [len(m) for m in members])
    out = np.full((num_groups, width), -1, np.int64)
    for k, m in enumerate(members):
        out[k, : len(m)] = m
    return out


@functools.partial(jax.jit, static_argnames=("jitter",))
def collapsed_group_terms(hyper: Hyper, data: Collapsed, layout: PairLayout, values: ArrayLike,
                          rows: ArrayLike, jitter: float) -> tuple[Array, Array]:
    """Leave-one-out terms of one GP on its raw pairs, computed through the collapsed inputs.

    The raw covariance is ``Sigma = Z K Z' + s^2 I`` (``Z (n, U)`` maps pairs to distinct grids,
    ``s^2 = sigma_n^2 + jitter``), so by Woodbury its precision is
    ``Q = I / s^2 - Z W Z' / s^4`` with ``W = (K^-1 + C / s^2)^-1 = K - K C^1/2 M^-1 C^1/2 K``,
    ``C = Z'Z = diag(n_k)`` and ``M = s^2 I + C^1/2 K C^1/2`` (no inverse of ``K``). One ``U x U``
    Cholesky, then the blocks ``Q_SS`` of :func:`group_loo_log_density` from rows of ``W``; the
    same numbers as the dense form at a fraction of its ``n^3`` cost.

    Args:
        hyper: one GP's hyperparameters. data: its collapsed grids (inputs, counts, mask).
        layout: its raw pairs. values: ``(n,)`` raw velocities, px/step.
        rows: ``(num_groups, P)`` rows of each group, -1 padded (:func:`group_rows`).

    Returns:
        ``(groups, pairs)``: ``log p(y_S | y_-S, theta)`` per group ``(num_groups,)`` (0 for an
        empty group) and ``log p(y_j | y_-j, theta)`` per pair ``(n,)`` (0 on padding), nats.
    """
    w, g, s2 = _woodbury(hyper, data, layout, values, jitter)
    q_diag = 1.0 / s2 - w[layout.index, layout.index] / s2**2
    q_diag = jnp.where(layout.mask, q_diag, 1.0)
    pairs = jnp.where(layout.mask, -0.5 * g**2 / q_diag + 0.5 * jnp.log(q_diag) - 0.5 * LOG_2PI, 0.0)

    def one(r):
        ok, c, gs = _block(r, w, g, s2, layout)
        x = jax.scipy.linalg.cho_solve((c, True), gs)
        return -0.5 * gs @ x + jnp.sum(jnp.log(jnp.diagonal(c))) - 0.5 * jnp.sum(ok) * LOG_2PI

    return jax.vmap(one)(jnp.asarray(rows)), pairs


def _woodbury(hyper: Hyper, data: Collapsed, layout: PairLayout, values: ArrayLike, jitter: float):
    """``(W, g, s^2)`` of :func:`collapsed_group_terms`: ``Q = I / s^2 - Z W Z' / s^4`` and
    ``g = Q (y - m)`` per pair (0 on padding)."""
    s2 = hyper.sigma_n**2 + jitter
    counts = jnp.where(data.mask, data.counts, 0.0)
    root = jnp.sqrt(counts)
    mm = data.mask[:, None] & data.mask[None, :]
    k = jnp.where(mm, se_ard_matrix(data.inputs, data.inputs, hyper.sigma_f, hyper.lengthscale), 0.0)
    b = root[:, None] * k
    m = s2 * jnp.eye(k.shape[0], dtype=k.dtype) + b * root[None, :]
    v = jax.scipy.linalg.solve_triangular(jnp.linalg.cholesky(m), b, lower=True)
    w = k - v.T @ v
    resid = jnp.where(layout.mask, jnp.asarray(values) - hyper.mean, 0.0)
    t = jax.ops.segment_sum(resid, layout.index, num_segments=k.shape[0])
    g = jnp.where(layout.mask, resid / s2 - (w @ t)[layout.index] / s2**2, 0.0)
    return w, g, s2


def _block(r, w, g, s2, layout: PairLayout):
    """Group rows ``r (P,)`` (-1 padded): ``(ok, chol(Q_SS), g_S)``, the padded rows as identity."""
    ok = r >= 0
    idx = layout.index[jnp.where(ok, r, 0)]
    both = ok[:, None] & ok[None, :]
    eye = jnp.eye(r.shape[0], dtype=w.dtype)
    block = jnp.where(both, eye / s2 - w[idx][:, idx] / s2**2, 0.0) + jnp.diag(jnp.where(ok, 0.0, 1.0))
    return ok, jnp.linalg.cholesky(block), jnp.where(ok, g[jnp.where(ok, r, 0)], 0.0)


@functools.partial(jax.jit, static_argnames=("jitter",))
def collapsed_group_standardised(hyper: Hyper, data: Collapsed, layout: PairLayout, values: ArrayLike,
                                 rows: ArrayLike, jitter: float) -> Array:
    """Each pair's standardised residual under its pedestrian's leave-one-out predictive:
    ``z_j = (y_j - E[y_j | y_-S]) / sd(y_j | y_-S)`` with ``S`` the pedestrian of pair ``j``
    (``Q_SS^-1`` is the block's conditional covariance, ``Q_SS^-1 g_S`` its residual). Its
    ``Phi(z_j)`` is the pair's LOO-PIT at ``theta``. Arguments as :func:`collapsed_group_terms`;
    returns ``(n,)``, 0 on padding."""
    w, g, s2 = _woodbury(hyper, data, layout, values, jitter)

    def one(r):
        ok, c, gs = _block(r, w, g, s2, layout)
        resid = jax.scipy.linalg.cho_solve((c, True), gs)
        cov_diag = jnp.diagonal(jax.scipy.linalg.cho_solve((c, True), jnp.eye(r.shape[0], dtype=w.dtype)))
        return jnp.where(ok, resid / jnp.sqrt(cov_diag), 0.0)

    rows = jnp.asarray(rows)
    z = jax.vmap(one)(rows)
    n = layout.mask.shape[0]
    flat = jnp.where(rows >= 0, rows, n)  # padded slots land past the end and are dropped
    return jnp.zeros(n + 1, w.dtype).at[flat.ravel()].set(z.ravel())[:n]
