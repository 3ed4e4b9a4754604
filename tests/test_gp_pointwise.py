"""Pointwise log-likelihoods of the GP per pedestrian (models/gp_pointwise.py): the leave-one-
pedestrian-out terms against brute-force reconditioning with scikit-learn, the chain-rule terms
against the whole density, and invariants under reordering and padding."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from crowdgp.models.gp import Hyper, log_marginal_dense
from crowdgp.models.gp_pointwise import gp_group_terms, group_loo_log_density, group_sequential_log_density

JITTER = 1e-8


def _problem(seed: int, peds: int = 6, dim: int = 4, sizes=None):
    rng = np.random.default_rng(seed)
    sizes = rng.integers(1, 6, peds) if sizes is None else np.asarray(sizes)
    groups = np.repeat(np.arange(peds), sizes)
    x = rng.poisson(0.8, size=(len(groups), dim)).astype(np.float64)
    y = 2.0 + np.sin(x.sum(1)) + rng.normal(scale=0.4, size=len(groups))
    hyper = Hyper(sigma_f=jnp.asarray(1.3), lengthscale=jnp.asarray(rng.uniform(0.5, 3.0, dim)),
                  sigma_n=jnp.asarray(0.5), mean=jnp.asarray(1.7))
    return hyper, x, y, groups


def _sklearn_loo(hyper, x, y, groups):
    """Refit nothing: condition scikit-learn's GP on every other pedestrian at fixed theta and
    score the held-out pedestrian's pairs jointly (the noise included, WhiteKernel's diagonal)."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    kernel = (ConstantKernel(float(hyper.sigma_f) ** 2) * RBF(np.asarray(hyper.lengthscale))
              + WhiteKernel(float(hyper.sigma_n) ** 2 + JITTER))
    out = []
    for k in np.unique(groups):
        held = groups == k
        gp = GaussianProcessRegressor(kernel, optimizer=None, normalize_y=False)
        gp.fit(x[~held], y[~held] - float(hyper.mean))
        mu, cov = gp.predict(x[held], return_cov=True)
        out.append(stats.multivariate_normal(mu + float(hyper.mean), cov).logpdf(y[held]))
    return np.asarray(out)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_leave_one_pedestrian_out_equals_reconditioning(seed):
    hyper, x, y, groups = _problem(seed)
    loo, _ = gp_group_terms(hyper, x, y, groups, 6, JITTER)
    np.testing.assert_allclose(np.asarray(loo), _sklearn_loo(hyper, x, y, groups), rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("seed", [0, 3])
def test_chain_rule_terms_sum_to_the_log_marginal_likelihood(seed):
    hyper, x, y, groups = _problem(seed)
    _, seq = gp_group_terms(hyper, x, y, groups, 6, JITTER)
    whole = log_marginal_dense(hyper, x, y, np.ones(len(y), bool), JITTER)
    assert float(jnp.sum(seq)) == pytest.approx(float(whole), rel=1e-10)
    # the first group's chain-rule term is its marginal; the last one's is its leave-one-out term
    loo, _ = gp_group_terms(hyper, x, y, groups, 6, JITTER)
    first = groups == 0
    cov = (float(hyper.sigma_f) ** 2 * np.exp(-0.5 * (((x[first, None] - x[None, first]) / np.asarray(hyper.lengthscale))
                                                        ** 2).sum(-1))
           + (float(hyper.sigma_n) ** 2 + JITTER) * np.eye(first.sum()))
    assert float(seq[0]) == pytest.approx(stats.multivariate_normal(np.full(first.sum(), 1.7), cov).logpdf(y[first]),
                                          rel=1e-9)
    assert float(seq[-1]) == pytest.approx(float(loo[-1]), rel=1e-9)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_terms_do_not_depend_on_the_row_order_and_padding_changes_nothing(seed):
    """Fixed shapes (the values vary), so the jitted terms compile once."""
    pad = 3
    hyper, x, y, groups = _problem(seed, peds=4, dim=3, sizes=(3, 1, 4, 2))
    loo, seq = gp_group_terms(hyper, x, y, groups, 4, JITTER)
    perm = np.random.default_rng(seed).permutation(len(y))
    loo_p, seq_p = gp_group_terms(hyper, x[perm], y[perm], groups[perm], 4, JITTER)
    np.testing.assert_allclose(loo_p, loo, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(seq_p, seq, rtol=1e-9, atol=1e-9)  # rows are sorted by group first
    xp = np.concatenate([x, np.full((pad, x.shape[1]), 7.0)])
    yp = np.concatenate([y, np.full(pad, 99.0)])  # padded values are never read
    gp_ = np.concatenate([groups, np.full(pad, -1)])
    loo_pad, seq_pad = gp_group_terms(hyper, xp, yp, gp_, 5, JITTER)  # one group more: empty
    np.testing.assert_allclose(loo_pad[:4], loo, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(seq_pad[:4], seq, rtol=1e-9, atol=1e-9)
    assert float(loo_pad[4]) == 0.0 and float(seq_pad[4]) == 0.0


def test_independent_groups_reduce_to_their_marginals():
    """A block-diagonal covariance: each group's leave-one-out and chain-rule terms are its own
    marginal density."""
    rng = np.random.default_rng(4)
    blocks = [rng.normal(size=(k, k)) for k in (2, 3, 1)]
    covs = [b @ b.T + np.eye(len(b)) for b in blocks]
    n = sum(len(c) for c in covs)
    cov = np.zeros((n, n))
    groups = np.repeat(np.arange(3), [len(c) for c in covs])
    start = 0
    for c in covs:
        cov[start:start + len(c), start:start + len(c)] = c
        start += len(c)
    y, m = rng.normal(size=n), rng.normal(size=n)
    expect = [stats.multivariate_normal(m[groups == k], covs[k]).logpdf(y[groups == k]) for k in range(3)]
    np.testing.assert_allclose(group_loo_log_density(y, m, cov, groups, 3), expect, rtol=1e-10)
    np.testing.assert_allclose(group_sequential_log_density(y, m, cov, groups, 3), expect, rtol=1e-10)


def _collapsed_problem(seed: int, pad_pairs: int = 0, pad_inputs: int = 0):
    """Repeated grids (counts 0..1 in 3 cells: at most 8 distinct), 6 pedestrians."""
    from crowdgp.models.gp import collapse_pairs

    hyper, _, _, groups = _problem(seed, dim=3)
    rng = np.random.default_rng(seed + 100)
    x = rng.integers(0, 2, size=(len(groups), 3)).astype(np.float64)
    y = 1.0 + x.sum(1) + rng.normal(scale=0.5, size=len(groups))
    data, layout, values = collapse_pairs(x, y, groups, size=len(np.unique(x, axis=0)) + pad_inputs,
                                          num_pairs=len(y) + pad_pairs)
    return hyper, x, y, groups, data, layout, values


@pytest.mark.parametrize("seed,pad_pairs,pad_inputs", [(0, 0, 0), (1, 4, 3), (2, 1, 0)])
def test_collapsed_terms_equal_the_dense_form_and_reconditioning(seed, pad_pairs, pad_inputs):
    """The Woodbury form on collapsed inputs: per pedestrian as scikit-learn's reconditioning
    without that pedestrian, per pair as the dense leave-one-out with singleton groups."""
    from crowdgp.models.gp import masked_cov
    from crowdgp.models.gp_pointwise import collapsed_group_terms, group_rows

    hyper, x, y, groups, data, layout, values = _collapsed_problem(seed, pad_pairs, pad_inputs)
    rows = group_rows(np.asarray(layout.group), 6)
    per_ped, per_pair = collapsed_group_terms(hyper, data, layout, values, rows, JITTER)
    np.testing.assert_allclose(np.asarray(per_ped), _sklearn_loo(hyper, x, y, groups), rtol=1e-8, atol=1e-8)
    n = len(y)
    cov = masked_cov(hyper, jnp.asarray(x), jnp.full(n, float(hyper.sigma_n) ** 2), jnp.ones(n, bool), JITTER)
    dense = group_loo_log_density(jnp.asarray(y), jnp.full(n, float(hyper.mean)), cov, jnp.arange(n), n)
    np.testing.assert_allclose(np.asarray(per_pair)[:n], np.asarray(dense), rtol=1e-9, atol=1e-9)
    assert np.all(np.asarray(per_pair)[n:] == 0.0)


def test_group_rows_lists_each_groups_rows():
    from crowdgp.models.gp_pointwise import group_rows

    rows = group_rows(np.array([1, 0, 1, -1, 2, 1]), 4)
    np.testing.assert_array_equal(rows, [[1, -1, -1], [0, 2, 5], [4, -1, -1], [-1, -1, -1]])


@pytest.mark.parametrize("seed,pad_pairs,pad_inputs", [(0, 0, 0), (1, 4, 3)])
def test_standardised_residuals_are_those_of_the_reconditioned_predictive(seed, pad_pairs, pad_inputs):
    """Each pair's z under its pedestrian's leave-one-out predictive equals scikit-learn's GP
    conditioned on the other pedestrians (its noisy predictive mean and variance)."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    from crowdgp.models.gp_pointwise import collapsed_group_standardised, group_rows

    hyper, x, y, groups, data, layout, values = _collapsed_problem(seed, pad_pairs, pad_inputs)
    rows = group_rows(np.asarray(layout.group), 6)
    z = np.asarray(collapsed_group_standardised(hyper, data, layout, values, rows, JITTER))
    kernel = (ConstantKernel(float(hyper.sigma_f) ** 2) * RBF(np.asarray(hyper.lengthscale))
              + WhiteKernel(float(hyper.sigma_n) ** 2 + JITTER))
    expected = np.zeros(len(y))
    for k in np.unique(groups):
        held = groups == k
        gp = GaussianProcessRegressor(kernel, optimizer=None, normalize_y=False)
        gp.fit(x[~held], y[~held] - float(hyper.mean))
        mu, cov = gp.predict(x[held], return_cov=True)
        expected[held] = (y[held] - float(hyper.mean) - mu) / np.sqrt(np.diag(cov))
    order = np.asarray(layout.group)[: len(y)]  # collapse_pairs keeps the pairs' order
    assert np.array_equal(order, groups)
    np.testing.assert_allclose(z[: len(y)], expected, rtol=1e-7, atol=1e-8)
    assert np.all(z[len(y):] == 0.0)
