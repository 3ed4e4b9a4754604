"""The check of a GP's fitted constant mean against its training data (inference/mean_check.py):
the clustered standard error against a brute-force sandwich and the classical one, and the flag
on a synthetic GP whose mean is pushed away from its data."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdgp.config import Config
from crowdgp.inference.map_fit import fit_map
from crowdgp.inference.mean_check import check_means, clustered_mean, mean_check_table, mean_warnings
from crowdgp.models.features import GoalData, Pairs


def _sandwich_se(y, clusters):
    """Cluster-robust (CR1) standard error of the intercept of ``y ~ 1``, written as the matrix
    sandwich ``(X'X)^-1 (sum_c X_c' u_c u_c' X_c) (X'X)^-1 * C / (C - 1)``."""
    x = np.ones((len(y), 1))
    beta = np.linalg.solve(x.T @ x, x.T @ y)
    u = y - x @ beta
    meat = np.zeros((1, 1))
    ids = np.unique(clusters)
    for c in ids:
        xc, uc = x[clusters == c], u[clusters == c]
        meat += xc.T @ np.outer(uc, uc) @ xc
    bread = np.linalg.inv(x.T @ x)
    return float(np.sqrt(len(ids) / (len(ids) - 1) * (bread @ meat @ bread)[0, 0]))


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 8), st.integers(0, 2**31 - 1))
def test_clustered_se_is_the_cr1_sandwich(num_clusters, seed):
    rng = np.random.default_rng(seed)
    sizes = rng.integers(1, 6, num_clusters)
    clusters = np.repeat(np.arange(num_clusters) * 7 + 3, sizes)
    y = rng.normal(size=(len(clusters), 2)) + rng.normal(size=num_clusters).repeat(sizes)[:, None]
    mean, se = clustered_mean(y, clusters)
    np.testing.assert_allclose(mean, y.mean(axis=0), rtol=1e-12)
    for a in range(2):
        assert se[a] == pytest.approx(_sandwich_se(y[:, a], clusters), rel=1e-10)


def test_one_pair_per_cluster_gives_the_classical_standard_error():
    from scipy import stats

    y = np.random.default_rng(1).normal(size=(40, 2))
    _, se = clustered_mean(y, np.arange(40))
    np.testing.assert_allclose(se, stats.sem(y, axis=0), rtol=1e-12)
    _, one = clustered_mean(y, np.zeros(40))
    assert np.isnan(one).all()  # one pedestrian: no standard error


def _goal_data(rng, mean=(3.0, -8.0), peds=12, per_ped=15, noise=0.5) -> GoalData:
    ids = np.repeat(np.arange(peds), per_ped)
    grids = rng.poisson(0.7, size=(len(ids), 16)).astype(np.float64)
    vel = np.asarray(mean) + rng.normal(scale=noise, size=(len(ids), 2))
    pairs = Pairs(grids, vel, ids, np.arange(len(ids)))
    return GoalData((pairs,), np.asarray([peds]))


@pytest.fixture(scope="module")
def identified():
    gd = _goal_data(np.random.default_rng(5))
    fit = fit_map(gd, Config(map_restarts=0), threads=1)
    return gd, fit


def test_a_well_identified_mean_is_silent(identified):
    gd, fit = identified
    check = check_means(fit, gd)
    np.testing.assert_allclose(check.fitted, fit.hyper.mean)
    assert not check.flagged.any() and mean_warnings(check) == []
    assert np.all(np.abs(check.z) < 3)
    assert "FLAG" not in mean_check_table(check)


def test_a_mean_pushed_away_from_its_data_is_flagged(identified):
    gd, fit = identified
    check = check_means(fit, gd)
    pushed = np.asarray(fit.hyper.mean).copy()
    pushed[0, 1] = check.data_mean[0, 1] + 4 * check.se[0, 1]
    moved = fit._replace(hyper=fit.hyper._replace(mean=pushed))
    flagged = check_means(moved, gd)
    assert flagged.flagged.tolist() == [[False, True]]
    assert flagged.z[0, 1] == pytest.approx(4.0)
    (warning,) = mean_warnings(flagged)
    assert "goal 0 axis y" in warning and "4.0 clustered standard errors" in warning
    assert "FLAG" in mean_check_table(flagged)
    assert check_means(moved, gd, threshold=5).flagged.sum() == 0


@pytest.fixture(scope="module")
def well_fitted():
    """A GP whose every hyperparameter is identified: 20 distinct grids, each seen ~9 times (the
    noise is the within-grid spread), velocities a smooth function of the grid plus noise."""
    rng = np.random.default_rng(3)
    distinct = rng.poisson(0.7, size=(20, 16)).astype(np.float64)
    ids = np.repeat(np.arange(12), 15)
    grids = distinct[rng.integers(0, 20, len(ids))]
    signal = np.stack([np.sin(grids[:, :4].sum(1)), np.cos(grids[:, 4:8].sum(1))], axis=1)
    vel = np.asarray([3.0, -8.0]) + signal + rng.normal(scale=0.3, size=(len(ids), 2))
    gd = GoalData((Pairs(grids, vel, ids, np.arange(len(ids))),), np.asarray([12]))
    return gd, fit_map(gd, Config(), threads=1)


@pytest.fixture(scope="module")
def profile(well_fitted):
    from crowdgp.inference.mean_check import profile_means

    gd, fit = well_fitted
    return profile_means(fit, gd, Config(), num=7)


def test_the_profile_at_the_fitted_mean_is_at_least_the_fit(well_fitted, profile):
    """Each point re-maximises from the fit's own kernel, so it never falls below the fit (it can
    rise above it: with 16 lengthscales the surface has several optima)."""
    _, fit = well_fitted
    for a in range(2):
        v, l = profile.values[0, a], profile.log_marginal[0, a]
        at = l[np.flatnonzero(v == profile.check.fitted[0, a])[0]]
        assert at >= float(fit.log_marginal[0, a]) - 1e-6
        assert profile.check.data_mean[0, a] in v and np.all(np.diff(v[np.isfinite(v)]) > 0)
        assert np.all(np.isfinite(l[np.isfinite(v)]))


def test_each_profile_point_beats_the_fitted_kernel_at_that_mean(well_fitted, profile):
    """Against scikit-learn on the raw (uncollapsed) pairs: the log marginal likelihood of the
    velocities with the mean held at m and the fit's own kernel hyperparameters is a lower bound
    of the profile at m (which re-maximises them), and at the fitted mean it is the fit's."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    gd, fit = well_fitted
    x = gd.pairs[0].grids
    for a in range(2):
        h = fit.hyper
        kernel = (ConstantKernel(float(h.sigma_f[0, a]) ** 2) * RBF(np.asarray(h.lengthscale[0, a]))
                  + WhiteKernel(float(h.sigma_n[0, a]) ** 2))
        for m, best in zip(profile.values[0, a], profile.log_marginal[0, a]):
            if not np.isfinite(m):
                continue
            gp = GaussianProcessRegressor(kernel, optimizer=None, normalize_y=False)
            gp.fit(x, gd.pairs[0].velocities[:, a] - m)
            assert gp.log_marginal_likelihood_value_ <= best + 1e-6
            if m == profile.check.fitted[0, a]:
                assert gp.log_marginal_likelihood_value_ == pytest.approx(float(fit.log_marginal[0, a]), abs=1e-6)
