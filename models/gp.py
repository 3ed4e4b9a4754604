"""GP algebra of the interaction model: marginal likelihood (eq. 4), conditioning, prediction.

Written for one GP (one goal, one axis); callers ``vmap`` over goals, axes and agents.

Exact collapse of repeated inputs
---------------------------------
Occupancy grids are small integer counts that repeat a lot (ETH, first 50 pedestrians: 1109 pairs,
191 distinct grids). With independent Gaussian noise, ``n_k`` observations ``y_ki`` at the same
input ``u_k`` carry the same information about ``f`` as their mean ``ybar_k`` observed with noise
``sigma_n^2 / n_k``; the rest is a within-group term that does not involve the kernel:

    log N(y | m, K + s^2 I) = log N(ybar | m, K_uu + s^2 diag(1/n))
                              + sum_k [ -(n_k - 1)/2 log(2 pi s^2) - 1/2 log n_k - S_k / (2 s^2) ]

with ``S_k = sum_i (y_ki - ybar_k)^2``. This is an identity, not an approximation (tested against
the dense computation and scikit-learn). Predictions from the collapsed data are identical too.

Masks
-----
Arrays are padded to fixed sizes so that ``jit``/``vmap`` do not recompile; padded entries carry
``mask = False``. A padded entry gets a unit diagonal and no covariance with anything, and its
contribution ``-1/2 log(2 pi)`` to the log-density is removed, so padding changes nothing.

Numerics: float64; ``jitter`` is added to the noise variance of every observation (so the dense and
collapsed forms stay identical); raise it if a Cholesky factorisation returns NaN.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.scipy.linalg import cho_solve, solve_triangular
from jax.typing import ArrayLike
from numpy.typing import NDArray

from crowdgp.models.kernels import se_ard_gram, se_ard_matrix

LOG_2PI = float(np.log(2.0 * np.pi))


class Hyper(NamedTuple):
    """Hyperparameters of one GP (eq. 3) plus its constant mean.

    Attributes:
        sigma_f: signal standard deviation, px/step.
        lengthscale: ``(D,)`` one per grid cell, in neighbour counts.
        sigma_n: noise standard deviation, px/step.
        mean: constant mean, px/step (0 for the paper-literal zero mean).
    """

    sigma_f: Array
    lengthscale: Array
    sigma_n: Array
    mean: Array


def data_mean(data: "Collapsed") -> Array:
    """The count-weighted mean target of collapsed data, batch shape of ``data.mean[..., 0]``:
    ``sum_k n_k ybar_k / sum_k n_k`` over the real inputs (the mean of the raw pairs)."""
    w = jnp.where(data.mask, data.counts, 0.0)
    return jnp.sum(w * data.mean, axis=-1) / jnp.sum(w, axis=-1)


class Collapsed(NamedTuple):
    """Training data of one GP with repeated inputs collapsed (padded to a fixed size).

    Attributes:
        inputs: ``(U, D)`` distinct inputs. mean: ``(U,)`` mean target per input.
        counts: ``(U,)`` observations per input (0 on padding). within_ss: ``(U,)`` S_k.
        mask: ``(U,)`` bool, real entries.
    """

    inputs: Array
    mean: Array
    counts: Array
    within_ss: Array
    mask: Array


class PairLayout(NamedTuple):
    """Where the raw training pairs of one GP sit in its collapsed data (padded to a fixed size).

    Attributes:
        index: ``(n,)`` int, the distinct input of each pair (a row of :attr:`Collapsed.inputs`;
            0 on padding).
        group: ``(n,)`` int, the pedestrian of each pair, ``0..P-1`` within the GP (-1 on padding).
        mask: ``(n,)`` bool, real pairs.
    """

    index: Array
    group: Array
    mask: Array


def collapse(inputs: NDArray, targets: NDArray, size: int | None = None) -> Collapsed:
    """Group identical rows of ``inputs`` ``(n, D)``; targets ``(n,)``; pad to ``size`` rows."""
    inputs = np.asarray(inputs, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    if inputs.ndim != 2 or targets.shape != (inputs.shape[0],):
        raise ValueError(f"expected inputs (n, D) and targets (n,), got {inputs.shape}, {targets.shape}")
    return _collapse(inputs, targets, size)[0]


def collapse_pairs(inputs: NDArray, targets: NDArray, groups: NDArray, size: int | None = None,
                   num_pairs: int | None = None) -> tuple[Collapsed, PairLayout, Array]:
    """:func:`collapse` plus the raw pairs: ``groups (n,)`` labels each pair's pedestrian (any
    integers; renumbered ``0..P-1`` in sorted order). Returns ``(collapsed, layout, values)`` with
    ``values (num_pairs,)`` the targets padded with 0 to ``num_pairs`` (default ``n``)."""
    inputs = np.asarray(inputs, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    groups = np.asarray(groups)
    n = inputs.shape[0] if inputs.ndim == 2 else -1
    if inputs.ndim != 2 or targets.shape != (n,) or groups.shape != (n,):
        raise ValueError(f"expected inputs (n, D), targets (n,) and groups (n,), got {inputs.shape}, "
                         f"{targets.shape}, {groups.shape}")
    num_pairs = n if num_pairs is None else num_pairs
    if num_pairs < n:
        raise ValueError(f"pad size {num_pairs} is smaller than the {n} pairs")
    data, inverse = _collapse(inputs, targets, size)
    group = np.unique(groups, return_inverse=True)[1].reshape(-1)
    pad = num_pairs - n
    layout = PairLayout(
        index=jnp.asarray(np.concatenate([inverse, np.zeros(pad, np.int64)])),
        group=jnp.asarray(np.concatenate([group, np.full(pad, -1, np.int64)])),
        mask=jnp.asarray(np.concatenate([np.ones(n, bool), np.zeros(pad, bool)])),
    )
    return data, layout, jnp.asarray(np.concatenate([targets, np.zeros(pad)]))


def _collapse(inputs: NDArray, targets: NDArray, size: int | None) -> tuple[Collapsed, NDArray]:
    uniq, inverse, counts = np.unique(inputs, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.bincount(inverse, weights=targets, minlength=len(uniq))
    mean = sums / counts
    ss = np.bincount(inverse, weights=(targets - mean[inverse]) ** 2, minlength=len(uniq))
    u = len(uniq)
    size = u if size is None else size
    if size < u:
        raise ValueError(f"pad size {size} is smaller than the {u} distinct inputs")
    pad = size - u

    def p(a, fill=0.0):
        return np.concatenate([a, np.full((pad,) + a.shape[1:], fill, dtype=a.dtype)])

    return Collapsed(
        inputs=jnp.asarray(p(uniq)),
        mean=jnp.asarray(p(mean)),
        counts=jnp.asarray(p(counts.astype(np.float64))),
        within_ss=jnp.asarray(p(ss)),
        mask=jnp.asarray(p(np.ones(u, bool), False)),
    ), inverse


def collapse_values(data: Collapsed, layout: PairLayout, values: ArrayLike) -> Collapsed:
    """``data`` with its targets replaced by the raw ``values (n,)`` of the pairs in ``layout``:
    the per-input means and within-input sums of squares recomputed (one GP; ``vmap`` for more).
    The inputs, counts and mask are the layout's, so they stay."""
    values = jnp.where(layout.mask, jnp.asarray(values), 0.0)
    size = data.mean.shape[-1]
    sums = jax.ops.segment_sum(values, layout.index, num_segments=size)
    mean = jnp.where(data.mask, sums / jnp.where(data.mask, data.counts, 1.0), 0.0)
    dev = jnp.where(layout.mask, values - mean[layout.index], 0.0)
    ss = jax.ops.segment_sum(dev**2, layout.index, num_segments=size)
    return data._replace(mean=mean, within_ss=ss)


def sample_pairs(key: Array, hyper: Hyper, data: Collapsed, layout: PairLayout, jitter: float) -> Array:
    """One draw of the raw targets ``(n,)`` from eq. 4, ``y ~ N(m, K + (sigma_n^2 + jitter) I)``
    (0 on padding), exactly and without factorising the raw ``n x n`` covariance.

    With ``y_ki = f(u_k) + e_ki``, the per-input means ``ybar_k = f(u_k) + ebar_k`` are
    ``N(m, K_uu + s^2 diag(1/n_k))`` and the deviations ``e_ki - ebar_k`` are independent of them,
    so ``y_ki = ybar_k + e_ki - ebar_k`` with fresh ``e ~ N(0, s^2)``, ``s^2 = sigma_n^2 + jitter``.
    """
    k_mean, k_dev = jax.random.split(key)
    s2 = hyper.sigma_n**2 + jitter
    n = jnp.where(data.mask, data.counts, 1.0)
    cov = masked_cov(hyper, data.inputs, s2 / n - jitter, data.mask, jitter)
    ybar = hyper.mean + jnp.linalg.cholesky(cov) @ jax.random.normal(k_mean, data.mean.shape, cov.dtype)
    e = jnp.where(layout.mask, jnp.sqrt(s2) * jax.random.normal(k_dev, layout.mask.shape, cov.dtype), 0.0)
    ebar = jax.ops.segment_sum(e, layout.index, num_segments=data.mean.shape[-1]) / n
    return jnp.where(layout.mask, ybar[layout.index] + e - ebar[layout.index], 0.0)


def masked_cov(hyper: Hyper, x: Array, noise_var: Array, mask: Array, jitter: float) -> Array:
    return masked_noisy(se_ard_matrix(x, x, hyper.sigma_f, hyper.lengthscale), noise_var, mask, jitter)


def masked_noisy(k: Array, noise_var: Array, mask: Array, jitter: float) -> Array:
    """``K + diag(noise_var + jitter)`` over the masked entries of a kernel matrix ``k (n, n)``;
    padded rows and columns are those of the identity."""
    mm = mask[:, None] & mask[None, :]
    k = jnp.where(mm, k, 0.0)
    diag = jnp.where(mask, noise_var + jitter, 1.0)
    return k + jnp.diag(diag)


def mvn_log_density(
    hyper: Hyper, x: ArrayLike, y: ArrayLike, noise_var: ArrayLike, mask: ArrayLike, jitter: float
) -> Array:
    """``log N(y | mean, K(x, x) + diag(noise_var + jitter))`` over the masked entries.

    Args:
        x: ``(n, D)``. y: ``(n,)``. noise_var: ``(n,)`` per-observation noise variance.
        mask: ``(n,)`` bool.

    Returns:
        scalar; ``-inf`` instead of NaN when the factorisation fails.

    Gradients (with respect to every argument but the mask) are analytic, GPML eq. 5.9:
    ``d log p / d theta = 1/2 tr((alpha alpha^T - C^-1) dC/dtheta)`` with ``C = K + diag(noise)``,
    evaluated once for all hyperparameters (:func:`_mvn_log_density_bwd`); reverse-mode through
    the Cholesky factorisation cost ~3x more on the ETH training grids (measured in
    ``tests/test_gp.py``, which also checks the two against each other).
    """
    x, y, mask = jnp.asarray(x), jnp.asarray(y), jnp.asarray(mask)
    return _mvn_log_density(hyper.sigma_f, hyper.lengthscale, hyper.mean, jnp.asarray(noise_var), x, y, mask,
                            float(jitter))


def mvn_log_density_autodiff(
    hyper: Hyper, x: ArrayLike, y: ArrayLike, noise_var: ArrayLike, mask: ArrayLike, jitter: float
) -> Array:
    """:func:`mvn_log_density` with JAX's own reverse mode (the reference of the analytic gradient)."""
    x, y, mask = jnp.asarray(x), jnp.asarray(y), jnp.asarray(mask)
    val, _ = _mvn_forward(hyper.sigma_f, hyper.lengthscale, hyper.mean, jnp.asarray(noise_var), x, y, mask, jitter)
    return val


def _mvn_forward(sigma_f, lengthscale, mean, noise_var, x, y, mask, jitter):
    mm = mask[:, None] & mask[None, :]
    k = jnp.where(mm, se_ard_gram(x, sigma_f, lengthscale), 0.0)
    cov = k + jnp.diag(jnp.where(mask, noise_var + jitter, 1.0))
    r = jnp.where(mask, y - mean, 0.0)
    chol = jnp.linalg.cholesky(cov)
    z = solve_triangular(chol, r, lower=True)
    n = jnp.sum(mask)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol)))  # padded diagonal entries are 1
    val = -0.5 * jnp.dot(z, z) - 0.5 * logdet - 0.5 * n * LOG_2PI
    return jnp.where(jnp.isfinite(val), val, -jnp.inf), (chol, k)


@functools.partial(jax.custom_vjp, nondiff_argnums=(7,))
def _mvn_log_density(sigma_f, lengthscale, mean, noise_var, x, y, mask, jitter):
    return _mvn_forward(sigma_f, lengthscale, mean, noise_var, x, y, mask, jitter)[0]


def _mvn_log_density_fwd(sigma_f, lengthscale, mean, noise_var, x, y, mask, jitter):
    val, (chol, k) = _mvn_forward(sigma_f, lengthscale, mean, noise_var, x, y, mask, jitter)
    return val, (sigma_f, lengthscale, mean, noise_var, x, y, mask, chol, k, val)


def _mvn_log_density_bwd(jitter, res, g):
    sigma_f, lengthscale, mean, noise_var, x, y, mask, chol, k, val = res
    n = x.shape[0]
    r = jnp.where(mask, y - mean, 0.0)
    l_inv = solve_triangular(chol, jnp.eye(n, dtype=chol.dtype), lower=True)
    alpha = l_inv.T @ (l_inv @ r)
    w = jnp.outer(alpha, alpha) - l_inv.T @ l_inv  # d log p / dC = W / 2
    wk = w * k  # k is zero off the mask
    ok = jnp.isfinite(val)
    scale = jnp.where(ok, g, 0.0)
    # sum_ij wk_ij (x_id - x_jd)^2 and sum_j wk_ij (x_id - x_jd), through matrix products (wk symmetric)
    row = jnp.sum(wk, axis=1)
    wkx = wk @ x
    d_sigma_f = jnp.sum(wk) / sigma_f
    d_lengthscale = (row @ (x * x) - jnp.sum(x * wkx, axis=0)) / lengthscale**3
    d_mean = jnp.sum(jnp.where(mask, alpha, 0.0))
    d_noise = jnp.where(mask, 0.5 * jnp.diagonal(w), 0.0)
    d_x = -(row[:, None] * x - wkx) / lengthscale**2
    d_y = -jnp.where(mask, alpha, 0.0)
    clean = lambda t: jnp.where(ok, scale * t, 0.0)  # noqa: E731  (no NaN cotangent from a failed factorisation)
    return (clean(d_sigma_f), clean(d_lengthscale), clean(d_mean), clean(d_noise), clean(d_x), clean(d_y), None)


_mvn_log_density.defvjp(_mvn_log_density_fwd, _mvn_log_density_bwd)


def log_marginal_dense(hyper: Hyper, x: ArrayLike, y: ArrayLike, mask: ArrayLike, jitter: float) -> Array:
    """Eq. 4 on the raw pairs: ``log N(y | mean, K + (sigma_n^2 + jitter) I)``; shapes as above."""
    noise = jnp.full(jnp.shape(y), hyper.sigma_n**2)
    return mvn_log_density(hyper, x, y, noise, mask, jitter)


def within_group_log_density(hyper: Hyper, data: Collapsed, jitter: float) -> Array:
    """The kernel-free part of the collapsed marginal likelihood (see module docstring)."""
    s2 = hyper.sigma_n**2 + jitter
    n = jnp.where(data.mask, data.counts, 1.0)
    term = -0.5 * (n - 1.0) * (LOG_2PI + jnp.log(s2)) - 0.5 * jnp.log(n) - data.within_ss / (2.0 * s2)
    return jnp.sum(jnp.where(data.mask, term, 0.0))


def collapsed_noise(hyper: Hyper, data: Collapsed) -> Array:
    """Per-distinct-input noise variance ``sigma_n^2 / n_k`` ``(U,)`` (padding: 1)."""
    return jnp.where(data.mask, hyper.sigma_n**2 / jnp.where(data.mask, data.counts, 1.0), 1.0)


def log_marginal_collapsed(hyper: Hyper, data: Collapsed, jitter: float) -> Array:
    """Eq. 4 computed on collapsed data; equal to :func:`log_marginal_dense` on the raw pairs.

    The jitter is part of each raw observation's noise, so after collapsing it is ``jitter/n_k``.
    """
    n = jnp.where(data.mask, data.counts, 1.0)
    noise = collapsed_noise(hyper, data) + jitter / n - jitter
    between = mvn_log_density(hyper, data.inputs, data.mean, noise, data.mask, jitter)
    return between + within_group_log_density(hyper, data, jitter)


class Posterior(NamedTuple):
    """A GP conditioned on (masked) observations; enough to predict at new inputs.

    Attributes:
        hyper: the hyperparameters. inputs: ``(n, D)``. mask: ``(n,)``.
        chol: ``(n, n)`` lower Cholesky factor of ``K + diag(noise)``.
        alpha: ``(n,)`` ``(K + diag(noise))^-1 (y - mean)`` (zero on padding).
        inverse: ``(n, n)`` ``(K + diag(noise))^-1`` (zero rows/columns on padding): prediction
            then needs matrix-vector products only, which batch well on every backend.
    """

    hyper: Hyper
    inputs: Array
    mask: Array
    chol: Array
    alpha: Array
    inverse: Array


def condition(
    hyper: Hyper, x: ArrayLike, y: ArrayLike, noise_var: ArrayLike, mask: ArrayLike, jitter: float
) -> Posterior:
    """Condition one GP on observations ``y (n,)`` at ``x (n, D)`` with noise ``noise_var (n,)``."""
    x, y, mask = jnp.asarray(x), jnp.asarray(y), jnp.asarray(mask)
    cov = masked_cov(hyper, x, jnp.asarray(noise_var), mask, jitter)
    chol = jnp.linalg.cholesky(cov)
    r = jnp.where(mask, y - hyper.mean, 0.0)
    alpha = jnp.where(mask, cho_solve((chol, True), r), 0.0)
    mm = mask[:, None] & mask[None, :]
    inverse = jnp.where(mm, cho_solve((chol, True), jnp.eye(x.shape[0], dtype=cov.dtype)), 0.0)
    return Posterior(hyper, x, mask, chol, alpha, inverse)


def predict_one(post: Posterior, x_star: ArrayLike) -> tuple[Array, Array]:
    """Predictive mean and variance of the latent ``f(x*)`` at one input ``(D,)`` (no noise).

    The noisy velocity's variance is ``var + sigma_n^2`` (see the rollout).
    """
    x_star = jnp.asarray(x_star)[None, :]
    ks = se_ard_matrix(post.inputs, x_star, post.hyper.sigma_f, post.hyper.lengthscale)[:, 0]
    ks = jnp.where(post.mask, ks, 0.0)
    mean = post.hyper.mean + jnp.dot(ks, post.alpha)
    var = post.hyper.sigma_f**2 - jnp.dot(ks, post.inverse @ ks)
    return mean, jnp.maximum(var, 0.0)


def predict(post: Posterior, x_star: ArrayLike) -> tuple[Array, Array]:
    """Predictive mean and variance of ``f`` at inputs ``(m, D)`` -> ``(m,)``, ``(m,)``."""
    return jax.vmap(predict_one, in_axes=(None, 0))(post, jnp.asarray(x_star))
