"""crowdgp's residual model: log density vs. a dense computation, features, rollout invariants."""

from __future__ import annotations

import numpy as np
import pytest

import jax
import jax.numpy as jnp
from numpyro.infer.util import log_density
from scipy.stats import lognorm, multivariate_normal, norm

from crowdgp.config import Config
from crowdgp.inference.crowd import Crowd
from crowdgp.inference.residual_fit import ResidualPairs, fit_residual, mean_velocity
from crowdgp.inference.residual_predictor import ResidualPredictor
from crowdgp.inference.residual_rollout import residual_features, simulate_residual
from crowdgp.models import kernels
from crowdgp.models.residual_model import (
    PRIOR_LOC,
    PRIOR_SCALE,
    MEAN_PRIOR_SCALE,
    ResidualOptions,
    dtc_precompute,
    dtc_predict_one,
    heading_grid,
    residual_model,
    se_ard_matrix,
    target_of,
    velocity_of,
    heading,
)
from crowdgp.analysis.ablation import gaussian_hdr_inside

CFG = Config(num_samples=8, grid_size=2, window_px=40.0)


def _params(d, rng):
    return {
        "sigma_f": jnp.asarray(rng.uniform(0.5, 2, 2)),
        "lengthscale": jnp.asarray(rng.uniform(0.5, 3, (2, d))),
        "sigma_n": jnp.asarray(rng.uniform(0.3, 1, 2)),
        "mean": jnp.asarray(rng.normal(size=2)),
    }


def test_log_density_matches_dense_scipy():
    rng = np.random.default_rng(0)
    n, m, d = 12, 5, 3
    x, z = rng.normal(size=(n, d)), rng.normal(size=(m, d))
    y = rng.normal(size=(n, 2))
    p = _params(d, rng)
    got, _ = log_density(residual_model, (x, y, z), {"jitter": 1e-8}, p)
    want = 0.0
    for a in range(2):
        sf, ls, sn, mu = (float(p["sigma_f"][a]), np.asarray(p["lengthscale"][a]),
                          float(p["sigma_n"][a]), float(p["mean"][a]))

        def k(u, v):
            r = (u[:, None] - v[None]) / ls
            return sf**2 * np.exp(-0.5 * (r**2).sum(-1))

        q = k(x, z) @ np.linalg.solve(k(z, z) + 1e-8 * np.eye(m), k(z, x))
        want += multivariate_normal(np.full(n, mu), q + sn**2 * np.eye(n)).logpdf(y[:, a])
        want += lognorm(PRIOR_SCALE["sigma_f"], scale=PRIOR_LOC["sigma_f"]).logpdf(sf)
        want += lognorm(PRIOR_SCALE["sigma_n"], scale=PRIOR_LOC["sigma_n"]).logpdf(sn)
        want += lognorm(PRIOR_SCALE["lengthscale"], scale=PRIOR_LOC["lengthscale"]).logpdf(ls).sum()
        want += norm(0, MEAN_PRIOR_SCALE).logpdf(mu)
    np.testing.assert_allclose(float(got), want, rtol=1e-8)


def test_kernel_matches_project_kernel():
    rng = np.random.default_rng(1)
    a, b, ls = rng.normal(size=(4, 3)), rng.normal(size=(5, 3)), rng.uniform(0.5, 2, 3)
    np.testing.assert_allclose(se_ard_matrix(a, b, 1.3, ls), kernels.se_ard_matrix(a, b, 1.3, ls),
                               rtol=1e-10, atol=1e-12)


def test_dtc_with_all_points_inducing_is_exact_gp():
    rng = np.random.default_rng(2)
    x, y, d = rng.normal(size=(8, 2)), rng.normal(size=(8, 2)), 2
    p = _params(d, rng)
    from crowdgp.models.residual_model import GPHyper

    pred = dtc_precompute(GPHyper(**p), x, y, x, 1e-10)
    xs = rng.normal(size=2)
    mu, var = dtc_predict_one(pred, xs)
    for a in range(2):
        sf, ls, sn, m0 = p["sigma_f"][a], p["lengthscale"][a], p["sigma_n"][a], p["mean"][a]
        kk = np.asarray(se_ard_matrix(x, x, sf, ls)) + float(sn) ** 2 * np.eye(8)
        ks = np.asarray(se_ard_matrix(x, xs[None], sf, ls))[:, 0]
        np.testing.assert_allclose(mu[a], m0 + ks @ np.linalg.solve(kk, y[:, a] - m0), rtol=1e-5)
        np.testing.assert_allclose(var[a], sf**2 - ks @ np.linalg.solve(kk, ks), rtol=1e-4, atol=1e-8)


def test_heading_grid_ahead_and_left_right():
    ego, u = jnp.zeros(2), jnp.array([0.0, 5.0])  # walking towards +y
    h, n = heading(u)
    others = jnp.array([[-5.0, 10.0], [5.0, -10.0]])  # ahead on the +n side; behind on -n
    g = heading_grid(ego, h, n, others, jnp.array([True, True]), 2, 40.0)
    # n = (-1, 0): (-5, 10) is +5 along n (a = 1), +10 along h (b = 1): index 3;
    # (5, -10) is a = 0, b = 0: index 0. In image axes the two would be cells 2 and 1.
    assert g.tolist() == [1.0, 0.0, 0.0, 1.0]
    opts = ResidualOptions()
    v = jnp.array([1.0, 6.0])
    np.testing.assert_allclose(velocity_of(target_of(v, u, h, n, opts), u, h, n, opts), v)


def test_mean_velocity_window():
    vel = np.array([[1.0, 0], [2, 0], [3, 0], [4, 0]])
    np.testing.assert_allclose(mean_velocity(vel, 2)[:, 0], [1.0, 1.5, 2.5, 3.5])


def _crowd(hist, robot=None, robot_goal=None):
    hist = np.asarray(hist, float)
    n, t, _ = hist.shape
    return Crowd(
        agent_ids=np.arange(n), history_px=hist, observed=np.isfinite(hist[..., 0]),
        others_px=np.zeros((0, t, 2)), others_observed=np.zeros((0, t), bool),
        frames=np.arange(t) * 6, robot=robot, robot_goal=robot_goal,
        destinations_px=np.array([[200.0, 0.0], [-200.0, 0.0]]), homography=np.eye(3),
        seconds_per_step=0.4,
    )


@pytest.fixture(scope="module")
def small_fit():
    rng = np.random.default_rng(3)
    opts = ResidualOptions(num_inducing=8)
    d = opts.input_dim(CFG.num_cells)
    x = np.abs(rng.normal(size=(40, d)))
    y = rng.normal(scale=0.5, size=(40, 2))
    pairs = ResidualPairs(x, y, np.zeros(40, np.int64), np.zeros(40, np.int64))
    return fit_residual(pairs, opts, CFG)


def _hist():
    t = np.arange(6.0)
    a = np.stack([t * 5, np.zeros(6)], -1)
    b = np.stack([100 - t * 5, np.full(6, 10.0)], -1)
    c = np.stack([t * 4, 30 + t], -1)
    c[:2] = np.nan
    return np.stack([a, b, c])


def test_rollout_shapes_key_and_robot_goal(small_fit):
    pred = ResidualPredictor(small_fit, CFG)
    crowd = _crowd(_hist(), robot=1, robot_goal=1)
    p1 = pred.predict(crowd, 5, jax.random.PRNGKey(0))
    p2 = pred.predict(crowd, 5, jax.random.PRNGKey(0))
    p3 = pred.predict(crowd, 5, jax.random.PRNGKey(1))
    assert p1.samples_px.shape == (8, 5, 3, 2) and p1.mean_px.shape == (5, 3, 2)
    np.testing.assert_array_equal(p1.samples_px, p2.samples_px)
    assert not np.allclose(p1.samples_px, p3.samples_px)
    assert np.all(np.isfinite(p1.samples_px))
    np.testing.assert_allclose(p1.goal_posterior.sum(1), 1.0)
    np.testing.assert_allclose(p1.goal_posterior[1], [0.0, 1.0], atol=1e-12)
    feats, out = pred.rollout(crowd, 5, jax.random.PRNGKey(0))
    assert np.all(np.asarray(out.goals)[:, 1] == 1)


def test_no_peek_and_velocity_window():
    opts = ResidualOptions(velocity_window=2)
    hist = _hist()
    f = residual_features(_crowd(hist), opts)
    np.testing.assert_allclose(f.steps[0], [[5, 0], [5, 0]])
    # agent 2 is observed for 4 steps: 3 velocities, 2 pairs (s = 1, 2 of its run)
    assert f.pair_mask[2].sum() == 2 and f.steps_mask[2].all()
    # the features read nothing but the history: appending a "future" column is impossible by
    # construction, and changing positions before the window of agent 2 changes nothing of it
    h2 = hist.copy()
    h2[0, 0] += 50.0  # agent 0's oldest position: outside agent 2's neighbourhood at its steps
    f2 = residual_features(_crowd(h2), opts)
    np.testing.assert_array_equal(f.steps[2], f2.steps[2])


def test_gaussian_hdr_coverage_is_nominal():
    rng = np.random.default_rng(4)
    s = rng.normal(size=(4000, 1, 2))
    truth = rng.normal(size=(3000, 1, 2))
    inside = np.array([gaussian_hdr_inside(s, t) for t in truth])[:, 0]
    np.testing.assert_allclose(inside.mean(0), [0.5, 0.9], atol=0.03)
