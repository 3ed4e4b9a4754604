"""crowdgp's residual model: log density vs. a dense computation, features, rollout invariants."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import jax
import jax.numpy as jnp
from numpyro.infer.util import log_density
from scipy.stats import lognorm, multivariate_normal, norm

from crowdgp.config import Config
from crowdgp.inference.crowd import Crowd
from crowdgp.inference.motion_gp.correction_fit import ResidualPairs, fit_residual
from crowdgp.models.motion_gp.inputs import mean_velocity
from crowdgp.inference.motion_gp.predictor import MotionGPPredictor
from crowdgp.inference.motion_gp.rollout import residual_features, simulate_residual
from crowdgp.models import kernels
from crowdgp.models.motion_gp.correction import (
    PRIOR_LOC,
    PRIOR_SCALE,
    MEAN_PRIOR_SCALE,
    dtc_precompute,
    dtc_predict_one,
    heading_grid,
    residual_model,
    se_ard_matrix,
    target_of,
    velocity_of,
    heading,
)
from crowdgp.models.motion_gp.options import MotionGPOptions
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
    from crowdgp.models.motion_gp.correction import GPHyper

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
    opts = MotionGPOptions()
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
    opts = MotionGPOptions(num_inducing=8, motion=False)  # the GP-only rollout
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
    pred = MotionGPPredictor(small_fit, CFG)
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
    opts = MotionGPOptions(velocity_window=2)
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


# --- the motion prior (models/motion_gp/prior.py) ------------------------------------------------

from crowdgp.models.motion_gp.inputs import frame_of_history  # noqa: E402
from crowdgp.inference.motion_gp.rollout import motion_features, simulate_motion  # noqa: E402
from crowdgp.models.motion_gp import prior as rm  # noqa: E402


def _mp(phi=0.8, q_d=0.5, q_u=0.02, r=1.0, kappa=0.0, pool=rm.NO_POOL, kappa_r=0.0):
    return rm.MotionParams(*(jnp.full(2, float(v)) for v in (phi, q_d, q_u, r, kappa)),
                           jnp.asarray(float(pool)), jnp.full(2, float(kappa_r)))


def test_predictive_variance_matches_closed_form():
    """Var p_k = a^T P0 a + q_u sum_i (k-i+1)^2 + q_d sum_i ((1-phi^(k-i+1))/(1-phi))^2 + r,
    a = (1, k, sum_{j<=k} phi^j): the integrated damped-velocity process written out by hand."""
    rng = np.random.default_rng(5)
    phi, q_d, q_u, r, h = 0.7, 0.4, 0.03, 0.8, 12
    m0 = rng.normal(size=3)
    a = rng.normal(size=(3, 3))
    p0 = a @ a.T + 0.1 * np.eye(3)
    mu, var = rm.predictive_moments(m0, p0, phi, q_d, q_u, r, h)
    for k in range(1, h + 1):
        vec = np.array([1.0, k, sum(phi**j for j in range(1, k + 1))])
        i = np.arange(1, k + 1)
        want = (vec @ p0 @ vec + q_u * np.sum((k - i + 1.0) ** 2)
                + q_d * np.sum(((1 - phi ** (k - i + 1)) / (1 - phi)) ** 2) + r)
        np.testing.assert_allclose(var[k - 1], want, rtol=1e-10)
        np.testing.assert_allclose(mu[k - 1], vec @ m0, rtol=1e-10)
    # phi -> 1 with q_d alone: a velocity random walk, Var grows like k^3 / 3
    _, v_rw = rm.predictive_moments(np.zeros(3), np.zeros((3, 3)), 1.0, 1.0, 0.0, 0.0, 200)
    np.testing.assert_allclose(v_rw[-1] / 200**3, 1 / 3, rtol=0.02)


def _dense_filter(y, phi, q_d, q_u, r):
    """NumPy reference: condition the linear-Gaussian model (diffuse prior) densely."""
    L = len(y)
    f, q = (np.asarray(a) for a in rm.transition(phi, q_d, q_u))
    m0, c0 = (np.asarray(a) for a in rm.initial_state(phi, q_d))
    # state_t = F^t s0 + sum_{i<=t} F^(t-i) w_i: linear map from (s0, w_1..w_{L-1})
    n_in = 3 + 3 * (L - 1)
    maps = []
    for t in range(L):
        g = np.zeros((3, n_in))
        g[:, :3] = np.linalg.matrix_power(f, t)
        for i in range(1, t + 1):
            g[:, 3 * i : 3 * i + 3] = np.linalg.matrix_power(f, t - i)
        maps.append(g)
    prior = np.zeros((n_in, n_in))
    prior[:3, :3] = c0
    for i in range(1, L):
        prior[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = q
    obs = np.stack([g[0] for g in maps])
    cyy = obs @ prior @ obs.T + r * np.eye(L)
    csy = maps[-1] @ prior @ obs.T
    mean = maps[-1] @ np.concatenate([m0, np.zeros(n_in - 3)]) + csy @ np.linalg.solve(cyy, y - obs[:, :3] @ m0)
    cov = maps[-1] @ prior @ maps[-1].T - csy @ np.linalg.solve(cyy, csy.T)
    return mean, cov


def test_kalman_filter_matches_dense_conditioning_and_masks():
    rng = np.random.default_rng(6)
    y = np.cumsum(rng.normal(3.0, 1.0, 7))
    args = (0.6, 0.5, 0.05, 1.2)
    mean, cov, chi2, count = rm.kalman_filter(y, np.ones(7, bool), *args)
    want_m, want_c = _dense_filter(y, *args)
    np.testing.assert_allclose(mean, want_m, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(cov, want_c, rtol=1e-5, atol=1e-6)
    assert int(count) == 5 and float(chi2) > 0
    # left padding changes nothing but the (diffuse, DIFFUSE px^2) prior's spread at the start
    yp = np.concatenate([[123.0, -4.0], y])
    mp, cp, chi2p, countp = rm.kalman_filter(yp, np.r_[False, False, np.ones(7, bool)], *args)
    np.testing.assert_allclose(mp, mean, rtol=1e-5)
    np.testing.assert_allclose(chi2p, chi2, rtol=1e-5)
    assert int(countp) == 5
    # a common variance multiplier leaves the filtered mean alone and divides chi2
    m3, c3, chi3, _ = rm.kalman_filter(y, np.ones(7, bool), 0.6, 1.5, 0.15, 3.6)
    np.testing.assert_allclose(m3, mean, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(chi3, chi2 / 3.0, rtol=1e-4)  # the diffuse prior is not scaled


def test_pooled_scale_is_inverse_gamma_posterior_mean():
    from scipy.stats import invgamma

    pool, chi2, n = 2.5, 17.0, 9
    want = invgamma(pool + 1 + n / 2, scale=pool + chi2 / 2).mean()
    np.testing.assert_allclose(rm.pooled_scale(chi2, n, pool), want, rtol=1e-12)
    np.testing.assert_allclose(rm.pooled_scale(chi2, n, rm.NO_POOL), 1.0, atol=1e-9)


def test_motion_model_log_density_by_hand():
    rng = np.random.default_rng(7)
    w, L, h = 3, 5, 4
    hist = np.cumsum(rng.normal(2.0, 1.0, (w, L, 2)), axis=1)
    hist -= hist[:, -1:]
    hmask = np.ones((w, L), bool)
    hmask[0, :2] = False
    fut = np.cumsum(rng.normal(2.0, 1.0, (w, h, 2)), axis=1)
    fmask = np.ones((w, h), bool)
    fmask[1, 2:] = False
    speed = rng.uniform(0, 10, w)
    sites = {"phi": jnp.array([0.7, 0.9]), "sigma_d": jnp.array([0.6, 0.4]),
             "sigma_u": jnp.array([0.1, 0.2]), "sigma_r": jnp.array([1.1, 0.9]),
             "kappa": jnp.array([0.3, 0.8]), "kappa_r": jnp.array([0.2, 0.5]), "pool": jnp.asarray(3.0)}
    got, _ = log_density(rm.motion_model, (hist, hmask, speed, fut, fmask),
                         {"use_speed_noise": True}, sites)
    params = rm.params_from_sites(sites)
    want = 0.0
    for i in range(w):
        mu, var = rm.window_moments(params, jnp.asarray(hist[i]), jnp.asarray(hmask[i]), speed[i], h)
        want += np.sum(norm(mu, np.sqrt(var)).logpdf(fut[i]) * fmask[i][:, None])
    from scipy.stats import beta as beta_dist

    for a in range(2):
        want += beta_dist(*rm.PHI_PRIOR).logpdf(float(sites["phi"][a]))
        for name, (loc, sc) in (("sigma_d", rm.QD_PRIOR), ("sigma_u", rm.QU_PRIOR),
                                ("sigma_r", rm.R_PRIOR), ("kappa", rm.KAPPA_PRIOR),
                                ("kappa_r", rm.KAPPA_PRIOR)):
            want += lognorm(sc, scale=loc).logpdf(float(sites[name][a]))
    want += lognorm(rm.POOL_PRIOR[1], scale=rm.POOL_PRIOR[0]).logpdf(3.0)
    np.testing.assert_allclose(float(got), want, rtol=1e-8)


def test_frame_of_history_heading_and_padding():
    z = np.array([[0.0, 0.0], [0.0, 2.0], [0.0, 4.0], [0.0, 6.0]])  # walking towards +y
    h, n, hist, mask, speed = frame_of_history(z, 6, 3)
    np.testing.assert_allclose(h, [0.0, 1.0]), np.testing.assert_allclose(n, [-1.0, 0.0])
    assert mask.tolist() == [False, False, True, True, True, True] and speed == pytest.approx(2.0)
    np.testing.assert_allclose(hist[2:, 0], [-6.0, -4.0, -2.0, 0.0])
    np.testing.assert_allclose(hist[:, 1], 0.0, atol=1e-12)


def test_motion_rollout_mean_and_variance_are_closed_form():
    """gp_gain = 0: the antithetic sample mean is the predictive mean exactly, the sample variance
    approaches the predictive variance (rotated into the image), and the key decides the draw."""
    opts = MotionGPOptions(history_steps=6, velocity_window=2)
    params = _mp(kappa=0.4, pool=2.0, kappa_r=0.3)
    crowd = _crowd(_hist())
    feats = residual_features(crowd, opts)
    mf = motion_features(crowd, opts, feats.current.shape[0])
    out = simulate_motion(params, None, feats, mf, jax.random.PRNGKey(0), horizon=6,
                          num_samples=4000, opts=opts, grid_size=2, window_px=40.0)
    s = np.asarray(out.samples)
    for i in range(crowd.num_agents):
        mu, var = rm.window_moments(params, jnp.asarray(mf.hist[i]), jnp.asarray(mf.hist_mask[i]),
                                    mf.speed[i], 6)
        rot = np.stack([mf.h0[i], mf.n0[i]], 1)  # frame -> image
        want = crowd.current_px[i] + np.asarray(mu) @ rot.T
        np.testing.assert_allclose(s[:, :, i].mean(0), want, rtol=1e-9, atol=1e-9)
        cov = np.einsum("ski,skj->kij", s[:, :, i] - want, s[:, :, i] - want) / len(s)
        want_cov = np.einsum("ia,ka,ja->kij", rot, np.asarray(var), rot)
        np.testing.assert_allclose(cov, want_cov, rtol=0.1, atol=0.05 * want_cov.max())
    again = simulate_motion(params, None, feats, mf, jax.random.PRNGKey(0), horizon=6,
                            num_samples=4000, opts=opts, grid_size=2, window_px=40.0)
    np.testing.assert_array_equal(np.asarray(again.samples), s)


def test_motion_predictor_with_gp_correction(small_fit):
    opts = dataclasses.replace(small_fit.opts, motion=True, gp_gain=0.5, history_steps=4)
    from crowdgp.inference.motion_gp.prior_fit import MotionFit

    pred = MotionGPPredictor(small_fit, CFG, motion=MotionFit(_mp(), 0.0, True, 1), opts=opts)
    crowd = _crowd(_hist(), robot=1, robot_goal=1)
    p = pred.predict(crowd, 5, jax.random.PRNGKey(0))
    assert p.samples_px.shape == (8, 5, 3, 2) and np.all(np.isfinite(p.samples_px))
    np.testing.assert_allclose(p.goal_posterior[1], [0.0, 1.0], atol=1e-12)
    off = MotionGPPredictor(None, CFG, motion=MotionFit(_mp(), 0.0, True, 1),
                            opts=dataclasses.replace(opts, gp_gain=0.0))
    q = off.predict(crowd, 5, jax.random.PRNGKey(0))
    assert not np.allclose(p.mean_px, q.mean_px)  # the correction moves the prediction
    with pytest.raises(ValueError, match="GP fit is needed"):
        MotionGPPredictor(None, CFG, motion=MotionFit(_mp(), 0.0, True, 1), opts=opts)
