"""IGP baseline: kernel, likelihood, posterior, potential, goals, predictor, no-peek, ETH smoke."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from crowdgp.inference.crowd import observe_crowd
from crowdgp.inference.igp.fit import fit_hyperparams, training_tracks
from crowdgp.inference.igp.predictor import IGPPredictor, bucket, build_igp
from crowdgp.models.features import train_split
from crowdgp.models.igp.model import (
    GoalSpec,
    IGPHyperparams,
    effective_sample_size,
    heading_goal,
    horizon_pad_of,
    igp_predict,
    igp_predict_horizons,
    log_interaction_potential,
    log_marginal_likelihood,
    posterior,
)
from crowdgp.models.igp.kernels import AxisHyper, cross_covariance, gram
from scenes import straight_tracks, write_scene

from crowdgp.config import Config
from crowdgp.scene import read_scene

HP = AxisHyper(lengthscale=7.0, matern_var=80.0, linear_var=3.0, noise_var=1.2)
HYPER = IGPHyperparams(
    lengthscale=np.array([11.4, 30.7]),
    matern_var=np.array([498.0, 11238.0]),
    linear_var=np.array([1.7, 118.0]),
    noise_var=np.array([1.3, 1.4]),
)
SPEC = GoalSpec(25.0, 100.0, np.full(2, -np.inf), np.full(2, np.inf))


def _predictor(**changes) -> IGPPredictor:
    return IGPPredictor(HYPER, SPEC, Config().replace(**changes))


# --- kernel, likelihood, posterior -------------------------------------------------------------


def test_kernel_matches_sklearn():
    kernels = pytest.importorskip("sklearn.gaussian_process.kernels")
    ref = (
        kernels.ConstantKernel(HP.matern_var, "fixed")
        * kernels.Matern(length_scale=HP.lengthscale, length_scale_bounds="fixed", nu=2.5)
        + kernels.ConstantKernel(HP.linear_var, "fixed")
        * kernels.DotProduct(sigma_0=0.0, sigma_0_bounds="fixed")
        + kernels.WhiteKernel(HP.noise_var, "fixed")
    )
    tau = np.array([-9.0, -7.5, -3.0, -1.0, 0.0, 2.5, 14.0])
    test = np.array([1.0, 4.0, 20.0])
    np.testing.assert_allclose(gram(tau, HP, np.ones(7, bool)), ref(tau[:, None]), rtol=1e-12)
    np.testing.assert_allclose(
        cross_covariance(tau, test, HP), ref(tau[:, None], test[:, None]), rtol=1e-12
    )


def test_log_marginal_likelihood_matches_scipy_and_ignores_padding():
    rng = np.random.default_rng(0)
    tau = np.arange(-11.0, 1.0)
    y = np.cumsum(rng.normal(0, 3, size=tau.size))
    cov = np.asarray(gram(tau, HP, np.ones(tau.size, bool)))
    expected = scipy.stats.multivariate_normal(np.zeros(tau.size), cov).logpdf(y)
    got = log_marginal_likelihood(tau, y, np.ones(tau.size, bool), HP)
    np.testing.assert_allclose(got, expected, rtol=1e-10)
    # left padding with garbage values, masked out
    tau_p = np.concatenate([np.arange(-16.0, -11.0), tau])
    y_p = np.concatenate([rng.normal(0, 100, 5), y])
    mask = np.arange(tau_p.size) >= 5
    np.testing.assert_allclose(log_marginal_likelihood(tau_p, y_p, mask, HP), expected, rtol=1e-10)


def test_posterior_matches_closed_form_with_per_observation_noise():
    rng = np.random.default_rng(1)
    tau = np.array([-5.0, -4.0, -3.0, -2.0, -1.0, 0.0, 6.0])  # the last one: a goal observation
    y = rng.normal(0, 5, size=tau.size)
    noise = np.array([1.2] * 6 + [100.0])
    test = np.arange(1.0, 6.0)
    k = np.asarray(cross_covariance(tau, tau, HP)) + np.diag(noise)
    ks = np.asarray(cross_covariance(tau, test, HP))
    kss = np.asarray(cross_covariance(test, test, HP))
    mean_ref = ks.T @ np.linalg.solve(k, y)
    cov_ref = kss - ks.T @ np.linalg.solve(k, ks)
    mean, cov = posterior(tau, y, np.ones(tau.size, bool), noise, test, HP)
    np.testing.assert_allclose(mean, mean_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(cov, cov_ref, rtol=1e-8, atol=1e-8)
    # a masked-out goal observation is the same as none
    mean_m, _ = posterior(tau, y, np.arange(7) < 6, noise, test, HP)
    mean_n, _ = posterior(tau[:6], y[:6], np.ones(6, bool), noise[:6], test, HP)
    np.testing.assert_allclose(mean_m, mean_n, rtol=1e-10)


# --- interaction potential ---------------------------------------------------------------------


def _pair_term(d2, alpha, h):
    return np.log(1.0 - alpha * np.exp(-d2 / (2.0 * h**2)))


def test_log_psi_two_agents_hand_computed():
    alpha, h = 0.99, 20.0
    # agent 1 at distance 0, h, 2h from agent 0 at steps 1, 2, 3
    a0 = np.zeros((3, 2))
    a1 = np.array([[0.0, 0.0], [h, 0.0], [0.0, 2 * h]])
    paths = np.stack([a0, a1], axis=1)  # (H, N, 2)
    expected = np.log(1 - alpha) + np.log(1 - alpha * np.exp(-0.5)) + np.log(1 - alpha * np.exp(-2))
    got = log_interaction_potential(paths, np.ones(2, bool), np.ones(3, bool), alpha, h)
    np.testing.assert_allclose(got, expected, rtol=1e-12)  # one pair, once: not psi squared
    # the step mask drops step 3, the agent mask drops the pair
    got2 = log_interaction_potential(paths, np.ones(2, bool), np.array([1, 1, 0], bool), alpha, h)
    np.testing.assert_allclose(got2, np.log(1 - alpha) + np.log(1 - alpha * np.exp(-0.5)))
    assert log_interaction_potential(paths, np.array([1, 0], bool), np.ones(3, bool), alpha, h) == 0


def test_log_psi_three_agents_each_unordered_pair_once():
    rng = np.random.default_rng(2)
    alpha, h = 0.9, 15.0
    paths = rng.normal(0, 20, size=(4, 3, 2))
    expected = 0.0
    for i in range(3):
        for j in range(i + 1, 3):
            d2 = np.sum((paths[:, i] - paths[:, j]) ** 2, axis=-1)
            expected += _pair_term(d2, alpha, h).sum()
    got = log_interaction_potential(paths, np.ones(3, bool), np.ones(4, bool), alpha, h)
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    # a padded fourth agent sitting on top of agent 0 changes nothing
    padded = np.concatenate([paths, paths[:, :1]], axis=1)
    got_p = log_interaction_potential(padded, np.array([1, 1, 1, 0], bool), np.ones(4, bool), alpha, h)
    np.testing.assert_allclose(got_p, expected, rtol=1e-12)


def test_effective_sample_size():
    assert effective_sample_size(jnp.zeros(10)) == pytest.approx(10.0)
    assert effective_sample_size(jnp.array([0.0, -1e4, -1e4])) == pytest.approx(1.0)


# --- goals ------------------------------------------------------------------------------------


def test_heading_goal_straight_walker_robot_and_standing():
    t = np.arange(8.0)
    walk = np.stack([100 + 4 * t, 50 + 3 * t], axis=1)  # 5 px/step along (0.8, 0.6)
    obs = np.ones(8, bool)
    g = heading_goal(walk, obs, np.zeros(2), False, SPEC, 5)
    np.testing.assert_allclose(g.position, walk[-1] + 25.0 * np.array([0.8, 0.6]), rtol=1e-12)
    np.testing.assert_allclose(g.arrival, 5.0)  # 25 px at 5 px/step
    assert bool(g.valid)
    # the robot knows its goal: 100 px away at 5 px/step -> 20 steps
    goal = walk[-1] + np.array([0.0, 100.0])
    g = heading_goal(walk, obs, goal, True, SPEC, 5)
    np.testing.assert_allclose(g.position, goal)
    np.testing.assert_allclose(g.arrival, 20.0)
    # the box caps the distance: edge 10 px ahead in x
    boxed = SPEC._replace(box_lo=np.zeros(2), box_hi=np.array([walk[-1, 0] + 8.0, 1e4]))
    g = heading_goal(walk, obs, np.zeros(2), False, boxed, 5)
    np.testing.assert_allclose(g.position, walk[-1] + 10.0 * np.array([0.8, 0.6]), rtol=1e-12)
    # standing agent: no goal observation
    g = heading_goal(np.full((8, 2), 30.0), obs, np.zeros(2), False, SPEC, 5)
    assert not bool(g.valid)


def test_heading_uses_fewer_steps_when_history_is_short():
    hist = np.zeros((8, 2))
    hist[-2:] = [[10.0, 10.0], [10.0, 16.0]]  # two observations, 6 px in y
    obs = np.arange(8) >= 6
    g = heading_goal(hist, obs, np.zeros(2), False, SPEC, 5)
    np.testing.assert_allclose(g.position, [10.0, 16.0 + 25.0])
    np.testing.assert_allclose(g.arrival, 25.0 / 6.0)


# --- the predictor ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def toy_scene(tmp_path_factory):
    tracks, starts = straight_tracks(num=8, length=14, seed=3)
    rng = np.random.default_rng(3)
    steps = np.arange(14)[:, None]
    for pid in tracks:  # a smooth sway and annotation noise (metres; 20 px per metre)
        sway = 0.3 * np.sin(2 * np.pi * steps / 9 + pid) * np.array([[1.0, -0.5]])
        tracks[pid] = tracks[pid] + sway + rng.normal(0, 0.05, size=(14, 2))
    return read_scene(write_scene(tmp_path_factory.mktemp("igp") / "scene", tracks, starts))


def test_alpha_zero_equal_weights_and_gp_mean(toy_scene):
    crowd = observe_crowd(toy_scene, 42)
    pred = _predictor(igp_alpha=0.0, igp_samples=400, igp_point="weighted_mean")
    out = pred.predict_detailed(crowd, 10, jax.random.PRNGKey(0))
    np.testing.assert_allclose(out.log_weights, -np.log(400), rtol=1e-12)
    assert out.ess == pytest.approx(400.0)
    np.testing.assert_allclose(out.prediction.mean_px, out.weighted_mean_px)
    # the weighted mean of the joint samples estimates the independent GP posterior means
    raw = igp_predict(*_inputs(crowd, 16), HYPER, SPEC, 0.0, 20.0, 10, jax.random.PRNGKey(0),
                      num_samples=400, horizon_pad=16, heading_steps=5)
    np.testing.assert_allclose(raw.samples_px.mean(0)[:10, : crowd.num_agents], out.weighted_mean_px)
    sd = np.asarray(raw.samples_px.std(0))[:10, : crowd.num_agents]
    err = np.abs(out.weighted_mean_px - out.gp_mean_px)
    assert np.all(err <= 5 * sd / np.sqrt(400) + 1e-9)


def _inputs(crowd, t_pad, n_pad=8):
    n, t = crowd.observed.shape
    hist = np.zeros((n_pad, t_pad, 2))
    obs = np.zeros((n_pad, t_pad), bool)
    hist[:n, t_pad - t :] = np.nan_to_num(crowd.history_px)
    obs[:n, t_pad - t :] = crowd.observed
    return hist, obs, np.arange(n_pad) < n, np.zeros((n_pad, 2)), np.zeros(n_pad, bool)


def test_same_key_same_output_and_shapes(toy_scene):
    crowd = observe_crowd(toy_scene, 42)
    pred = _predictor(igp_samples=32)
    a = pred.predict(crowd, 5, jax.random.PRNGKey(3))
    b = pred.predict(crowd, 5, jax.random.PRNGKey(3))
    c = pred.predict(crowd, 5, jax.random.PRNGKey(4))
    n = crowd.num_agents
    assert a.mean_px.shape == (5, n, 2) and a.samples_px.shape == (32, 5, n, 2)
    np.testing.assert_array_equal(a.mean_px, b.mean_px)
    np.testing.assert_array_equal(a.samples_px, b.samples_px)
    assert not np.array_equal(a.samples_px, c.samples_px)
    assert pred.horizon_independent is False and pred.name == "igp"


def test_map_is_highest_weight_sample_and_interaction_pushes_apart():
    # two agents walking head-on along the same line: psi favours samples that pass apart
    t = np.arange(6.0)
    hist = np.zeros((4, 8, 2))
    hist[0, 2:] = np.stack([100 + 5 * t, 100 + 0 * t], 1)
    hist[1, 2:] = np.stack([200 - 5 * t, 100 + 0 * t], 1)
    obs = np.zeros((4, 8), bool)
    obs[:2, 2:] = True
    args = (hist, obs, np.arange(4) < 2, np.zeros((4, 2)), np.zeros(4, bool), HYPER, SPEC)
    out = igp_predict(*args, 0.99, 20.0, 16, jax.random.PRNGKey(0), num_samples=200,
                      horizon_pad=16, heading_steps=5)
    best = int(np.argmax(out.log_weights))
    np.testing.assert_array_equal(out.map_px, out.samples_px[best])
    gap = lambda p: np.min(np.linalg.norm(p[:, 0] - p[:, 1], axis=-1))
    assert gap(out.map_px) > gap(np.asarray(out.gp_mean_px))
    assert 1.0 <= float(out.ess) < 200.0


def test_no_peek_future_changes_nothing(toy_scene):
    frame = 42
    fi = toy_scene.frame_index(frame)
    px = toy_scene.px.copy()
    world = toy_scene.world.copy()
    px[fi + 1 :] += 37.0
    world[fi + 1 :] += 1.85
    future_changed = dataclasses.replace(toy_scene, px=px, world=world)
    pred = _predictor(igp_samples=32)
    key = jax.random.PRNGKey(5)
    a = pred.predict(observe_crowd(toy_scene, frame), 10, key)
    b = pred.predict(observe_crowd(future_changed, frame), 10, key)
    np.testing.assert_array_equal(a.mean_px, b.mean_px)
    np.testing.assert_array_equal(a.samples_px, b.samples_px)
    # the test can see a change: moving the past does move the prediction
    px_past = toy_scene.px.copy()
    px_past[fi - 2] += 5.0
    c = pred.predict(observe_crowd(dataclasses.replace(toy_scene, px=px_past), frame), 10, key)
    assert not np.allclose(a.mean_px, c.mean_px)


def test_buckets_avoid_recompiling(toy_scene):
    assert [bucket(n, 4) for n in (1, 2, 4, 5, 11, 16, 17, 30)] == [4, 4, 4, 8, 16, 16, 32, 32]
    pred = _predictor(igp_samples=16)
    crowd = observe_crowd(toy_scene, 42)
    pred.predict(crowd, 3, 0)
    size = igp_predict_horizons._cache_size()
    pred.predict(crowd, 3, 1)  # another key
    other = observe_crowd(toy_scene, 54, max_history=6)  # other N and T, same buckets
    assert other.observed.shape != crowd.observed.shape
    pred.predict(other, 3, 2)
    assert igp_predict_horizons._cache_size() == size


@pytest.mark.slow
def test_all_horizons_in_one_call_equal_one_call_per_horizon(toy_scene):
    """igp_predict_horizons (shared goals, factorisation, leading blocks) = igp_predict per H."""
    crowd = observe_crowd(toy_scene, 42)
    crowd = crowd._replace(robot=0, robot_goal=0)
    horizons = (1, 2, 5, 10, 20)
    inputs = list(_inputs(crowd, 16))
    inputs[3][0], inputs[4][0] = crowd.destinations_px[0], True  # a robot with a known goal
    key = jax.random.PRNGKey(7)
    many = igp_predict_horizons(*inputs, HYPER, SPEC, 0.99, 20.0, key, num_samples=64,
                                horizons=horizons, heading_steps=5)
    for hz, out in zip(horizons, many):
        one = igp_predict(*inputs, HYPER, SPEC, 0.99, 20.0, hz, key, num_samples=64,
                          horizon_pad=horizon_pad_of(hz), heading_steps=5)
        assert out.samples_px.shape == one.samples_px.shape
        for name in ("map_px", "weighted_mean_px", "gp_mean_px", "samples_px", "resampled_px"):
            np.testing.assert_allclose(getattr(out, name), getattr(one, name), rtol=0, atol=1e-8, err_msg=name)
        np.testing.assert_allclose(out.log_weights, one.log_weights, rtol=0, atol=1e-8)
    # and the predictor's per-horizon answers are these
    pred = _predictor(igp_samples=64)
    both = pred.predict_horizons(crowd, horizons, key)
    for hz in horizons:
        single = pred.predict(crowd, hz, key)
        np.testing.assert_allclose(both[hz].mean_px, single.mean_px, rtol=0, atol=1e-8)
        assert both[hz].mean_px.shape == (hz, crowd.num_agents, 2)


def test_fit_on_toy_tracks_increases_likelihood(toy_scene):
    fit = fit_hyperparams(toy_scene, toy_scene.ped_ids[:6])
    assert fit.num_tracks == 6 and np.all(fit.converged)
    tracks = training_tracks(toy_scene, toy_scene.ped_ids[:6])
    y = tracks.px[..., 0] - (tracks.px[..., 0] * tracks.observed).sum(1, keepdims=True) / 14
    tau = np.broadcast_to(np.arange(14.0) - 13, y.shape)
    init = AxisHyper(10.0, 100.0, 1.0, 1.0)
    ll0 = sum(float(log_marginal_likelihood(tau[b], y[b], tracks.observed[b], init)) for b in range(6))
    assert fit.log_likelihood[0] > ll0
    for v in fit.hyper:
        assert np.all(np.isfinite(v)) and np.all(np.asarray(v) > 0)


# --- the real scene ---------------------------------------------------------------------------


def test_build_and_predict_on_eth(eth_scene):
    config = Config(igp_samples=8, num_train=20)  # fewer training tracks: a quicker fit
    split = train_split(eth_scene, config.num_train)
    pred = build_igp(eth_scene, split, config)
    frame = int(eth_scene.frames[np.searchsorted(eth_scene.frames, split.test_start_frame) + 40])
    crowd = observe_crowd(eth_scene, frame)
    out = pred.predict_detailed(crowd, 5, jax.random.PRNGKey(0))
    n = crowd.num_agents
    assert out.prediction.mean_px.shape == (5, n, 2)
    assert out.prediction.samples_px.shape == (8, 5, n, 2)
    assert np.all(np.isfinite(out.prediction.mean_px))
    assert np.all(np.isfinite(out.prediction.samples_px))
    assert 1.0 <= out.ess <= 8.0 + 1e-9
    assert np.all(np.isfinite(pred.fit.hyper.lengthscale))
