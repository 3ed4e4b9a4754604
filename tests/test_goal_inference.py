"""Goal inference (eq. 5): normalisation, symmetry, a closed form, the prior rules, scipy by hand,
and the accuracy analysis against the predictor's own features."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
import scipy.stats
from crowdgp.analysis.goal_accuracy import accuracy_csv, goal_accuracy
from crowdgp.inference.crowd import observe_crowd
from crowdgp.inference.features import crowd_features
from crowdgp.inference.map_fit import InteractionFit
from crowdgp.inference.rollout import goal_posterior
from crowdgp.inference.rollout_reference import goal_posterior_reference
from crowdgp.models.gp import Hyper
from scenes import write_scene

from crowdgp.config import Config
from crowdgp.scene import read_scene

M, W, D = 4, 80.0, 16
JITTER = 1e-8
DESTINATIONS = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]])  # metres; 1 m = 20 px
G = len(DESTINATIONS)
#: unit directions from the square's centre to each destination (px): goal 3 is down-right
DIRS = np.array([[-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]]) / np.sqrt(2.0)

posterior = jax.jit(goal_posterior, static_argnums=(2, 3))


def hyper_of(speed=8.0, sigma_f=2.0, sigma_n=3.0, lengthscale=None) -> Hyper:
    """One draw, batch ``(G, 2)``: goal g's constant mean is ``speed * DIRS[g]`` px/step."""
    ls = np.full((G, 2, D), 1.5) if lengthscale is None else lengthscale
    return Hyper(jnp.full((G, 2), sigma_f), jnp.asarray(ls), jnp.full((G, 2), sigma_n),
                 jnp.asarray(speed * DIRS))


def crowd_tracks(seed=1, num=5, steps=10):
    rng = np.random.default_rng(seed)
    tracks = {}
    for pid in range(1, num + 1):
        start = np.array([10.0, 10.0]) + rng.uniform(-1.0, 1.0, 2)
        goal = DESTINATIONS[pid % G]
        v = (goal - start) / np.linalg.norm(goal - start) * 0.25
        tracks[pid] = start + v * np.arange(steps)[:, None] + rng.normal(0.0, 0.1, (steps, 2))
    return tracks


def make_scene(folder, tracks, starts=None):
    return read_scene(write_scene(folder, tracks, starts, destinations=DESTINATIONS))


@pytest.fixture(scope="module")
def crowd_scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("crowd") / "scene", crowd_tracks())


def post_of(feats, hyper, min_pairs=1):
    p, used = posterior(hyper, feats, JITTER, min_pairs)
    return np.asarray(p)[: feats.num_agents], np.asarray(used)[: feats.num_agents]


def test_posteriors_sum_to_one_and_ignore_agent_order(crowd_scene):
    crowd = observe_crowd(crowd_scene, int(crowd_scene.frames[4]), robot=2, robot_goal=1)
    hyper = hyper_of()
    p, used = post_of(crowd_features(crowd, M, W), hyper)
    np.testing.assert_allclose(p.sum(1), 1.0, rtol=0, atol=1e-12)
    assert np.all(p >= 0) and not used.any()
    perm = np.array([3, 0, 4, 2, 1])
    permuted = crowd._replace(
        agent_ids=crowd.agent_ids[perm], history_px=crowd.history_px[perm], observed=crowd.observed[perm],
        robot=int(np.flatnonzero(perm == crowd.robot)[0]),
    )
    pp, _ = post_of(crowd_features(permuted, M, W), hyper)
    np.testing.assert_allclose(pp, p[perm], rtol=0, atol=1e-12)
    assert not np.allclose(p[perm], p)  # the permutation does move distinct rows


def test_straight_walker_closed_form_and_convergence(tmp_path):
    """A lone pedestrian walking exactly at goal 3's mean velocity, (1, 1) px/step.

    Its grids are all empty, so its kernel matrix is ``sf^2 11^T``. Against goal 1 (mean (1, -1))
    only the y axis differs, by d = 2 px/step, and the log odds after k pairs are the closed form
    ``k d^2 / (2 (k sf^2 + sn^2 + jitter))``: increasing in k, to the limit ``d^2 / (2 sf^2)``.
    """
    steps = 21
    walker = np.array([10.0, 10.0]) + np.array([0.05, 0.05]) * np.arange(steps)[:, None]  # 1 px/step
    scene = make_scene(tmp_path / "s", {1: walker})
    sf, sn = 0.5, 1.0
    hyper = hyper_of(speed=np.sqrt(2.0), sigma_f=sf, sigma_n=sn)
    p3, log_odds = [], []
    for k in range(1, steps):
        feats = crowd_features(observe_crowd(scene, int(scene.frames[k])), M, W)
        assert feats.pair_mask[0].sum() == k and not feats.pair_grids.any()
        p, _ = post_of(feats, hyper)
        p3.append(p[0, 3])
        log_odds.append(np.log(p[0, 3]) - np.log(p[0, 1]))
        np.testing.assert_allclose(p[0, 1], p[0, 2], rtol=1e-9)  # symmetric goals
    k = np.arange(1, steps)
    closed = k * 4.0 / (2.0 * (k * sf**2 + sn**2 + JITTER))
    np.testing.assert_allclose(log_odds, closed, rtol=1e-7)
    p3 = np.asarray(p3)
    assert np.all(np.diff(p3) > 0)
    assert p3[0] < 0.95 and p3[-1] > 0.99


def test_too_few_pairs_keep_the_prior(tmp_path):
    tracks = crowd_tracks(seed=2, num=3, steps=10)
    tracks[4] = np.array([10.5, 10.5]) + 0.2 * np.arange(2)[:, None]  # seen at t-1 and t only: 1 pair
    starts = {1: 0, 2: 0, 3: 0, 4: 6 * 5}
    scene = make_scene(tmp_path / "s", tracks, starts)
    crowd = observe_crowd(scene, int(scene.frames[6]))
    prior = np.array([0.1, 0.2, 0.3, 0.4])
    feats = crowd_features(crowd, M, W, goal_prior=prior)
    newcomer = int(np.flatnonzero(crowd.agent_ids == 4)[0])
    assert feats.pair_mask[newcomer].sum() == 1
    hyper = hyper_of()
    p, used = post_of(feats, hyper, min_pairs=2)
    np.testing.assert_allclose(p[newcomer], prior, rtol=1e-12)
    assert used[newcomer] and used.sum() == 1
    assert not np.allclose(p[0], prior)
    p1, used1 = post_of(feats, hyper, min_pairs=1)  # one pair is enough with min_pairs = 1
    assert not used1.any() and not np.allclose(p1[newcomer], prior)


def test_robot_is_one_hot_at_its_goal(crowd_scene):
    crowd = observe_crowd(crowd_scene, int(crowd_scene.frames[5]), robot=3, robot_goal=2)
    feats = crowd_features(crowd, M, W, goal_prior=np.array([0.7, 0.1, 0.1, 0.1]))
    assert feats.known_goal[crowd.robot] == 2
    p, used = post_of(feats, hyper_of())
    np.testing.assert_array_equal(p[crowd.robot], np.eye(G)[2])
    assert not used[crowd.robot]


def test_user_prior_multiplies_the_likelihood(crowd_scene):
    crowd = observe_crowd(crowd_scene, int(crowd_scene.frames[2]))
    hyper = hyper_of(sigma_n=6.0)  # broad likelihoods: the prior visibly matters
    prior = np.array([0.55, 0.05, 0.15, 0.25])
    uniform, _ = post_of(crowd_features(crowd, M, W), hyper)
    user, _ = post_of(crowd_features(crowd, M, W, goal_prior=prior), hyper)
    expected = uniform * prior
    np.testing.assert_allclose(user, expected / expected.sum(1, keepdims=True), rtol=1e-10)
    assert np.abs(user - uniform).max() > 0.01
    with pytest.raises(ValueError, match="goal_prior"):
        crowd_features(crowd, M, W, goal_prior=np.array([0.5, 0.5, 0.5, -0.5]))
    with pytest.raises(ValueError, match="goal_prior"):
        crowd_features(crowd, M, W, goal_prior=np.array([0.5, 0.5, 0.5, 0.5]))


def test_eq5_by_hand_with_scipy(crowd_scene):
    """log P(g | path) = log prior + sum_axes log N(v | m_g, K_g(O) + (sn^2 + jitter) I) - log Z."""
    crowd = observe_crowd(crowd_scene, int(crowd_scene.frames[7]), robot=1, robot_goal=0)
    prior = np.array([0.4, 0.3, 0.2, 0.1])
    feats = crowd_features(crowd, M, W, goal_prior=prior)
    rng = np.random.default_rng(3)
    hyper = hyper_of(lengthscale=rng.uniform(0.5, 3.0, (G, 2, D)))._replace(
        sigma_f=jnp.asarray(rng.uniform(1.0, 3.0, (G, 2))), sigma_n=jnp.asarray(rng.uniform(1.0, 4.0, (G, 2))))
    assert feats.pair_grids[feats.pair_mask].any()  # neighbours: the kernel matrix is not constant
    p, _ = post_of(feats, hyper)
    for i in range(feats.num_agents):
        if i == crowd.robot:
            continue
        keep = feats.pair_mask[i]
        x, v = feats.pair_grids[i][keep], feats.pair_velocities[i][keep]
        logp = np.log(prior).copy()
        for g in range(G):
            for a in range(2):
                sf, sn = float(hyper.sigma_f[g, a]), float(hyper.sigma_n[g, a])
                r = (x[:, None, :] - x[None, :, :]) / np.asarray(hyper.lengthscale[g, a])
                cov = sf**2 * np.exp(-0.5 * np.sum(r**2, -1)) + (sn**2 + JITTER) * np.eye(len(x))
                mean = np.full(len(x), float(hyper.mean[g, a]))
                logp[g] += scipy.stats.multivariate_normal(mean, cov).logpdf(v[:, a])
        np.testing.assert_allclose(p[i], np.exp(logp - scipy.special.logsumexp(logp)), rtol=1e-9, atol=1e-12)
    # the NumPy oracle agrees too
    ref, _ = goal_posterior_reference(hyper, feats, JITTER, 1)
    np.testing.assert_allclose(p, ref[: feats.num_agents], rtol=1e-9, atol=1e-12)


def test_goal_accuracy_uses_the_predictors_features(crowd_scene):
    """analysis.goal_accuracy after k pairs = eq. 5 on the crowd observed when the pedestrian has
    k pairs (same grids: every agent observed at each frame)."""
    hyper = hyper_of()
    z = np.zeros((G, 2))
    fit = InteractionFit(hyper, None, z, z, np.ones((G, 2), bool), np.ones(G, np.int64), np.ones(G, np.int64),
                         np.ones(G, np.int64), "constant", "flat")
    config = Config()
    ids = crowd_scene.ped_ids
    acc = goal_accuracy(fit, crowd_scene, ids, config, max_steps=5)
    assert acc.posterior.shape == (len(ids), 5, G) and acc.valid.all()
    np.testing.assert_allclose(acc.posterior.sum(-1), 1.0, rtol=0, atol=1e-12)
    for k in (1, 3, 5):
        crowd = observe_crowd(crowd_scene, int(crowd_scene.frames[k]))
        p, _ = post_of(crowd_features(crowd, M, W), hyper)
        for j, pid in enumerate(acc.ped_ids):
            row = int(np.flatnonzero(crowd.agent_ids == pid)[0])
            np.testing.assert_allclose(acc.posterior[j, k - 1], p[row], rtol=1e-9, atol=1e-12)
    correct = np.argmax(acc.posterior, -1) == acc.true_goal[:, None]
    np.testing.assert_allclose(acc.accuracy, correct.mean(0))
    lines = accuracy_csv({"constant": acc}).splitlines()
    assert lines[0] == "mean_function,observed_steps,num_peds,accuracy,mean_log_p_true" and len(lines) == 6
