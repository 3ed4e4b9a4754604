"""The interaction model's observed site is a real likelihood of the raw velocities: its value
counts, ``Predictive`` draws replicated velocities with the model's analytic moments."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from crowdgp.models.gp import Hyper, collapse_pairs, collapse_values, log_marginal_dense, sample_pairs
from crowdgp.models.interaction import GPMarginal, interaction_model
from crowdgp.models.kernels import se_ard_matrix

JITTER = 1e-8


def _gp(seed=0, n=24, pad=3):
    rng = np.random.default_rng(seed)
    x = rng.integers(0, 2, size=(n, 2)).astype(np.float64)  # 4 distinct grids, repeated
    y = 2.0 + x.sum(1) + rng.normal(scale=0.5, size=n)
    data, layout, values = collapse_pairs(x, y, np.arange(n) // 4, size=6, num_pairs=n + pad)
    hyper = Hyper(jnp.asarray(1.5), jnp.asarray([0.8, 2.0]), jnp.asarray(0.6), jnp.asarray(1.0))
    return x, y, data, layout, values, hyper


def test_log_prob_is_the_dense_density_of_its_value():
    x, y, data, layout, values, hyper = _gp()
    d = GPMarginal(jax.tree.map(lambda a: a[None, None], hyper), jax.tree.map(lambda a: a[None, None], data),
                   jax.tree.map(lambda a: a[None, None], layout), JITTER)
    for shift in (0.0, 1.5, -20.0):
        v = values.at[: len(y)].add(shift)
        expect = log_marginal_dense(hyper, x, y + shift, np.ones(len(y), bool), JITTER)
        assert float(d.log_prob(v[None, None])[0, 0]) == pytest.approx(float(expect), rel=1e-11)
    # padded entries are never read; leading sample dims are mapped over
    v = values.at[len(y):].set(99.0)
    assert float(d.log_prob(v[None, None])[0, 0]) == pytest.approx(float(d.log_prob(values[None, None])[0, 0]))
    assert d.log_prob(jnp.stack([values, values + 1])[:, None, None]).shape == (2, 1, 1)


def test_collapse_values_recomputes_the_sufficient_statistics():
    x, y, data, layout, values, _ = _gp(seed=1)
    again = collapse_values(data, layout, values)
    np.testing.assert_allclose(np.asarray(again.mean), np.asarray(data.mean), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(np.asarray(again.within_ss), np.asarray(data.within_ss), rtol=1e-12, atol=1e-12)


def test_replicated_velocities_have_the_analytic_moments():
    """Mean m and covariance K + s^2 I of eq. 4 within Monte Carlo error (20000 draws)."""
    x, y, data, layout, _, hyper = _gp(seed=2, n=10, pad=2)
    keys = jax.random.split(jax.random.key(0), 20000)
    draws = np.asarray(jax.vmap(lambda k: sample_pairs(k, hyper, data, layout, JITTER))(keys))
    assert np.all(draws[:, 10:] == 0.0)
    draws = draws[:, :10]
    cov = np.asarray(se_ard_matrix(x, x, hyper.sigma_f, hyper.lengthscale)) + (0.36 + JITTER) * np.eye(10)
    se_mean = np.sqrt(np.diag(cov) / len(draws))
    assert np.all(np.abs(draws.mean(0) - 1.0) < 4.5 * se_mean)
    emp = np.cov(draws.T)
    se_cov = np.sqrt((cov**2 + np.outer(np.diag(cov), np.diag(cov))) / len(draws))
    assert np.all(np.abs(emp - cov) < 4.5 * se_cov)


def test_predictive_draws_replicated_data_not_the_observations():
    from numpyro.infer import Predictive

    _, y, data, layout, values, hyper = _gp(seed=3)
    b = lambda a: jnp.broadcast_to(a, (2, 2) + jnp.shape(a))  # noqa: E731
    args = (jax.tree.map(b, data), jax.tree.map(b, layout))
    post = {"sigma_f": jnp.full((50, 2, 2), 1.5), "lengthscale": jnp.broadcast_to(hyper.lengthscale, (50, 2, 2, 2)),
            "sigma_n": jnp.full((50, 2, 2), 0.6), "mean": jnp.full((50, 2, 2), 1.0)}
    rep = np.asarray(Predictive(interaction_model, posterior_samples=post)(jax.random.key(1), *args)["velocity"])
    assert rep.shape == (50, 2, 2, len(values))
    real = rep[..., : len(y)]
    assert not np.any(np.isclose(real, np.asarray(y)))  # fresh draws, never the data
    assert len(np.unique(real[:, 0, 0, 0])) == 50
    prior = Predictive(interaction_model, num_samples=30)(jax.random.key(2), *args)
    assert prior["velocity"].shape == (30, 2, 2, len(values)) and prior["sigma_f"].shape == (30, 2, 2)
