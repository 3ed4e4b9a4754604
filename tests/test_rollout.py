"""The joint Monte Carlo prediction (Algorithm 1): against the NumPy oracle, scikit-learn, Monte Carlo
moments, and its invariants (keys, padding, grid modes, no peek at the future)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from crowdgp.inference.crowd import observe_crowd
from crowdgp.inference.features import crowd_features, group_bucket
from crowdgp.inference.map_fit import InteractionFit
from crowdgp.inference.ours_predictor import OursPredictor
from crowdgp.inference.predict import predict
from crowdgp.inference.rollout import condition_agents, condition_collapsed, predict_shared_grid, simulate
from crowdgp.inference.rollout_reference import draws_from_key, simulate_reference
from crowdgp.models.gp import Collapsed, Hyper, collapse, predict_one
from crowdgp.models.grids import mean_frame_grids
from scenes import write_scene

from crowdgp.config import Config
from crowdgp.geometry import pixel_to_world
from crowdgp.scene import read_scene

M, W = 4, 80.0  # grid cells per side, window (px); tests/scenes.SIMPLE_H: 1 m = 20 px
D = M * M
JITTER = 1e-8
#: world metres; px = 20 * metres (x = col, y = row)
DESTINATIONS = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]])
G = len(DESTINATIONS)


def hand_hyper(num_draws: int = 1, *, speed=8.0, sigma_f=2.0, lengthscale=1.5, sigma_n=3.0) -> Hyper:
    """Hyperparameters ``(K, G, 2)``: goal g's constant mean points from the centre to g at ``speed``
    px/step; draw k scales every value by ``1 + 0.1 k`` (so draws differ)."""
    dest_px = DESTINATIONS * 20.0
    direction = dest_px - np.array([200.0, 200.0])
    mean = direction / np.linalg.norm(direction, axis=1, keepdims=True) * speed
    f = 1.0 + 0.1 * np.arange(num_draws)[:, None, None]
    ones = np.ones((num_draws, G, 2))
    return Hyper(
        sigma_f=jnp.asarray(sigma_f * f * ones),
        lengthscale=jnp.asarray(lengthscale * f[..., None] * np.ones((num_draws, G, 2, D))),
        sigma_n=jnp.asarray(sigma_n * f * ones),
        mean=jnp.asarray(mean[None] * f),
    )


def one_draw(hyper: Hyper, k: int = 0) -> Hyper:
    return Hyper(*(a[k] for a in hyper))


def hand_fit(hyper: Hyper, data: Collapsed | None = None) -> InteractionFit:
    """An :class:`InteractionFit` with hand-set hyperparameters (batch ``(G, 2)``), no optimiser."""
    data = data if data is not None else training_data()
    z = np.zeros((G, 2))
    return InteractionFit(hyper, data, z, z, np.ones((G, 2), bool), np.ones(G, np.int64),
                          np.ones(G, np.int64), np.ones(G, np.int64), "constant", "flat")


def training_data(seed: int = 0) -> Collapsed:
    """Collapsed 'training pairs' batch ``(G, 2)``: small integer grids with repeats."""
    rng = np.random.default_rng(seed)
    per_goal = []
    for g in range(G):
        grids = rng.integers(0, 2, size=(12, D)).astype(float)
        grids[6:] = grids[:6]  # repeated inputs, collapsed
        vel = rng.normal(0.0, 3.0, size=(12, 2))
        per_goal.append([collapse(grids, vel[:, a], 12) for a in range(2)])
    stack = lambda *xs: jnp.stack(xs)
    return jax.tree.map(stack, *[jax.tree.map(stack, *axes) for axes in per_goal])


def crowd_tracks(seed: int = 1, num: int = 5, steps: int = 10, spread=1.0, speed=0.25, noise=0.1):
    """``num`` pedestrians near the square's centre, each walking (noisily) towards a destination."""
    rng = np.random.default_rng(seed)
    tracks = {}
    for pid in range(1, num + 1):
        start = np.array([10.0, 10.0]) + rng.uniform(-spread, spread, 2)
        goal = DESTINATIONS[pid % G]
        v = (goal - start) / np.linalg.norm(goal - start) * speed
        tracks[pid] = start + v * np.arange(steps)[:, None] + rng.normal(0.0, noise, (steps, 2))
    return tracks


def make_scene(folder, tracks, starts=None):
    return read_scene(write_scene(folder, tracks, starts, destinations=DESTINATIONS))


@pytest.fixture(scope="module")
def crowd_scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("crowd") / "scene", crowd_tracks())


#: one horizon, sample count and padded crowd size (8 agent rows, 16 pair columns) for most tests:
#: each new combination of static arguments and shapes is a new compilation of ``simulate``
H, S, N_PAD = 4, 6, 8


def features(crowd):
    return crowd_features(crowd, M, W, min_agents=N_PAD)


@jax.jit
def predictive(hyper: Hyper, feats, grids):
    """Latent predictive ``(N, G, 2, T)`` mean and variance of every conditioned GP at grids ``(T, D)``."""
    posts = condition_agents(hyper, feats, None, JITTER)
    at = jax.vmap(predict_one, in_axes=(None, 0))
    return jax.vmap(jax.vmap(jax.vmap(at, in_axes=(0, None)), in_axes=(0, None)), in_axes=(0, None))(posts, grids)


def run(hyper, feats, key, *, horizon=H, samples=S, grid_mode="mean", train=None, min_pairs=1):
    return simulate(hyper, feats, key, train, horizon=horizon, num_samples=samples, grid_mode=grid_mode,
                    grid_size=M, window_px=W, jitter=JITTER, min_pairs=min_pairs)


# --- the NumPy oracle -------------------------------------------------------------------------


@pytest.mark.parametrize("num_draws", [1, 6], ids=["K=1", "K=S"])
@pytest.mark.parametrize("grid_mode", ["mean", "per_sample", "frozen"])
def test_simulate_equals_numpy_reference(crowd_scene, grid_mode, num_draws):
    # observed after 3 steps: goal posteriors are not one-hot, so the goal draws matter
    crowd = observe_crowd(crowd_scene, int(crowd_scene.frames[3]), robot=1, robot_goal=3)
    feats = crowd_features(crowd, M, W)
    hyper = hand_hyper(num_draws)
    key = jax.random.key(3)
    out = run(hyper, feats, key, grid_mode=grid_mode)
    goals, eps = draws_from_key(key, out.goal_posterior, feats.known_goal, horizon=H, num_samples=S)
    np.testing.assert_array_equal(goals, out.goals)
    assert np.all(goals[:, crowd.robot] == 3)
    ref = simulate_reference(hyper, feats, eps, goals, horizon=H, grid_mode=grid_mode, grid_size=M,
                             window_px=W, jitter=JITTER)
    np.testing.assert_allclose(np.asarray(out.samples), ref.samples, rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(out.goal_posterior), ref.goal_posterior, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(np.asarray(out.used_prior), ref.used_prior)
    n = feats.num_agents
    assert len(np.unique(goals[:, :n])) > 1  # the goal draws are not all the same


@pytest.mark.slow
@pytest.mark.parametrize(("samples", "num_draws"), [(100, 1), (100, 100)], ids=["S=100 K=1", "S=100 K=S"])
def test_simulate_equals_numpy_reference_at_the_benchmark_size(tmp_path, samples, num_draws):
    """The oracle check at the benchmarked shapes (11 agents padded to 16, S >= 100, ~10 pairs and
    up to 16 distinct grids each; only H is short): XLA:CPU picks its fused kernels (YNNPACK) by
    shape, so the small crowd above does not vouch for the compiled program of a real call."""
    scene = make_scene(tmp_path / "scene", crowd_tracks(seed=5, num=11, steps=14, spread=1.2))
    crowd = observe_crowd(scene, int(scene.frames[11]), robot=2, robot_goal=1)
    feats = crowd_features(crowd, M, W)
    assert feats.current.shape[0] == 16 and feats.own.inputs.shape[1] == 16
    hyper, key, horizon = hand_hyper(num_draws), jax.random.key(7), 3
    out = run(hyper, feats, key, horizon=horizon, samples=samples)
    goals, eps = draws_from_key(key, out.goal_posterior, feats.known_goal, horizon=horizon,
                                num_samples=samples)
    np.testing.assert_array_equal(goals, out.goals)
    ref = simulate_reference(hyper, feats, eps, goals, horizon=horizon, grid_mode="mean", grid_size=M,
                             window_px=W, jitter=JITTER)
    np.testing.assert_allclose(np.asarray(out.samples), ref.samples, rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(out.goal_posterior), ref.goal_posterior, rtol=0, atol=1e-10)
    grids = np.asarray(mean_frame_grids(np.asarray(out.samples)[:, 0], feats.agent_mask, M, W))
    assert 0 < grids[: feats.num_agents].sum() and np.any(grids != np.round(grids))  # crowded, fractional


def test_reference_with_training_pairs(crowd_scene):
    """``"own+train"`` conditioning: the goal's collapsed training pairs join the agent's own."""
    crowd = observe_crowd(crowd_scene, int(crowd_scene.frames[5]))
    feats = crowd_features(crowd, M, W)
    hyper, data = hand_hyper(1), training_data()
    key = jax.random.key(11)
    out = run(hyper, feats, key, train=data, grid_mode="mean")
    goals, eps = draws_from_key(key, out.goal_posterior, feats.known_goal, horizon=H, num_samples=S)
    ref = simulate_reference(hyper, feats, eps, goals, horizon=H, grid_mode="mean", grid_size=M,
                             window_px=W, jitter=JITTER, train=data)
    np.testing.assert_allclose(np.asarray(out.samples), ref.samples, rtol=0, atol=1e-8)
    own_only = run(hyper, feats, key, grid_mode="mean")
    assert not np.allclose(np.asarray(own_only.samples), np.asarray(out.samples))


def test_grid_modes_differ_when_agents_interact(crowd_scene):
    """Sanity of the oracle test: in this crowd the three grid modes give different rollouts."""
    feats = crowd_features(observe_crowd(crowd_scene, int(crowd_scene.frames[6])), M, W)
    hyper, key = hand_hyper(), jax.random.key(0)
    outs = {m: np.asarray(run(hyper, feats, key, grid_mode=m).samples) for m in ("mean", "per_sample", "frozen")}
    assert np.abs(outs["mean"] - outs["frozen"]).max() > 0.1
    assert np.abs(outs["mean"] - outs["per_sample"]).max() > 0.1
    # the first step reads O_t in every mode
    np.testing.assert_array_equal(outs["mean"][:, 0], outs["frozen"][:, 0])
    np.testing.assert_array_equal(outs["mean"][:, 0], outs["per_sample"][:, 0])


def test_unknown_grid_mode_is_an_error(crowd_scene):
    feats = crowd_features(observe_crowd(crowd_scene, int(crowd_scene.frames[6])), M, W)
    with pytest.raises(ValueError, match="grid_mode"):
        run(hand_hyper(), feats, jax.random.key(0), grid_mode="median")


# --- conditioning and the predictive ------------------------------------------------------------


def test_conditioned_gp_matches_scikit_learn(crowd_scene):
    sklearn_gp = pytest.importorskip("sklearn.gaussian_process")
    kernels = pytest.importorskip("sklearn.gaussian_process.kernels")
    crowd = observe_crowd(crowd_scene, int(crowd_scene.frames[8]))
    feats = crowd_features(crowd, M, W)
    # distinct lengthscales per cell and goal: ARD matters
    rng = np.random.default_rng(4)
    base = hand_hyper()
    hyper = one_draw(base)._replace(lengthscale=jnp.asarray(rng.uniform(0.5, 3.0, (G, 2, D))))
    tests = np.concatenate([feats.grid_now[: feats.num_agents], rng.integers(0, 3, (4, D)).astype(float)])
    means, variances = predictive(hyper, feats, jnp.asarray(tests))
    checked = 0
    for i in range(feats.num_agents):
        keep = feats.pair_mask[i]
        x, v = feats.pair_grids[i][keep], feats.pair_velocities[i][keep]
        if len(np.unique(x, axis=0)) < 2:
            continue
        for g in range(G):
            for a in range(2):
                sf, ls = float(hyper.sigma_f[g, a]), np.asarray(hyper.lengthscale[g, a])
                sn, mu = float(hyper.sigma_n[g, a]), float(hyper.mean[g, a])
                kernel = kernels.ConstantKernel(sf**2, "fixed") * kernels.RBF(ls, "fixed")
                gp = sklearn_gp.GaussianProcessRegressor(kernel, alpha=sn**2 + JITTER, optimizer=None)
                gp.fit(x, v[:, a] - mu)
                mean_sk, std_sk = gp.predict(tests, return_std=True)
                np.testing.assert_allclose(np.asarray(means[i, g, a]), mean_sk + mu, rtol=1e-9, atol=1e-9)
                np.testing.assert_allclose(np.asarray(variances[i, g, a]), std_sk**2, rtol=1e-7, atol=1e-9)
                checked += 1
    assert checked >= 2 * G


def test_shared_grid_predictive_equals_predict_one_of_every_gp(crowd_scene):
    """predict_shared_grid, with the agent's own inputs shared by its GPs (squared differences once
    per agent) and without (per GP), = predict_one of each conditioned GP at a fractional grid."""
    crowd = observe_crowd(crowd_scene, int(crowd_scene.frames[8]))
    feats = crowd_features(crowd, M, W)
    rng = np.random.default_rng(9)
    hyper = hand_hyper(2)._replace(lengthscale=jnp.asarray(rng.uniform(0.3, 6.0, (2, G, 2, D))))
    posts, _ = jax.vmap(lambda h: condition_collapsed(h, feats.own, None, JITTER))(hyper)  # (K, N, G, 2)
    grid = jnp.asarray(feats.grid_now + rng.integers(0, 7, feats.grid_now.shape) / 6.0)  # mean-grid values
    shared = predict_shared_grid(posts, grid, jnp.asarray(feats.own.inputs))
    general = predict_shared_grid(posts, grid)
    one = jax.vmap(predict_one, in_axes=(0, None))  # axes
    one = jax.vmap(one, in_axes=(0, None))  # goals
    one = jax.vmap(one, in_axes=(0, 0))  # agents
    per_gp = jax.vmap(one, in_axes=(0, None))(posts, grid)  # draws
    n = feats.num_agents
    for fast in (shared, general):
        for got, want in zip(fast, per_gp):
            np.testing.assert_allclose(np.asarray(got)[:, :n], np.asarray(want)[:, :n], rtol=1e-12, atol=1e-12)
    assert float(jnp.std(per_gp[0][:, :n])) > 0.1  # the grids move the means: not a constant


def test_one_step_moments_match_the_analytic_predictive(tmp_path):
    """H = 1, the goal known (the robot): samples ~ z_t + N(mu*, var* + sigma_n^2) per axis."""
    rng = np.random.default_rng(7)
    tracks = crowd_tracks(seed=7, num=3)
    scene = make_scene(tmp_path / "s", tracks)
    crowd = observe_crowd(scene, int(scene.frames[7]), robot=2, robot_goal=0)
    feats = crowd_features(crowd, M, W)
    hyper = hand_hyper()._replace(lengthscale=jnp.asarray(rng.uniform(0.8, 2.0, (1, G, 2, D))))
    num = 4000
    out = run(hyper, feats, jax.random.key(5), horizon=1, samples=num)
    r = crowd.robot
    velocity = np.asarray(out.samples)[:, 0, r] - feats.current[r]  # (S, 2)
    means, variances = predictive(one_draw(hyper), feats, jnp.asarray(feats.grid_now[r : r + 1]))
    mean, var = means[r, 0, :, 0], variances[r, 0, :, 0]  # goal 0, both axes
    total_var = np.asarray(var) + np.asarray(hyper.sigma_n[0, 0]) ** 2
    assert np.all(np.asarray(var) > 0.05 * total_var)  # the GP term is a visible part of the spread
    se_mean = np.sqrt(total_var / num)
    np.testing.assert_array_less(np.abs(velocity.mean(0) - np.asarray(mean)), 4 * se_mean)
    se_var = total_var * np.sqrt(2.0 / (num - 1))
    np.testing.assert_array_less(np.abs(velocity.var(0, ddof=1) - total_var), 4 * se_var)


# --- invariants ---------------------------------------------------------------------------------


def test_same_key_same_samples_other_key_different(crowd_scene):
    feats = crowd_features(observe_crowd(crowd_scene, int(crowd_scene.frames[6])), M, W)
    hyper = hand_hyper()
    a = np.asarray(run(hyper, feats, jax.random.key(1)).samples)
    b = np.asarray(run(hyper, feats, jax.random.key(1)).samples)
    c = np.asarray(run(hyper, feats, jax.random.key(2)).samples)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_shapes_and_finite(crowd_scene):
    crowd = observe_crowd(crowd_scene, int(crowd_scene.frames[6]), robot=3, robot_goal=1)
    feats = crowd_features(crowd, M, W)
    out = run(hand_hyper(S), feats, jax.random.key(0))
    n_pad = feats.current.shape[0]
    assert n_pad == 8 and feats.num_agents == 5  # padded to the next power of two
    assert out.samples.shape == (S, H, n_pad, 2)
    assert out.goals.shape == (S, n_pad)
    assert out.goal_posterior.shape == (S, n_pad, G)
    assert out.used_prior.shape == (n_pad,)
    assert np.all(np.isfinite(np.asarray(out.samples)))
    np.testing.assert_allclose(np.asarray(out.goal_posterior).sum(-1), 1.0, rtol=0, atol=1e-12)


def test_agent_without_neighbours_is_predicted_as_if_alone(tmp_path):
    """A pedestrian with a second one 50 m away (never in its window) gets exactly the samples it
    gets alone. Both crowds pad to the same agent rows, so the standard normals and the Gumbel
    noise of the goal draw of row 0 are the same numbers; row 0's inputs are identical too."""
    walker = crowd_tracks(seed=3, num=1, steps=9)[1]
    far = walker + np.array([50.0, 0.0])  # same frames, far away
    alone = make_scene(tmp_path / "alone", {1: walker})
    pair = make_scene(tmp_path / "pair", {1: walker, 2: far})
    hyper, key = hand_hyper(), jax.random.key(9)
    frame = int(alone.frames[6])
    fa = features(observe_crowd(alone, frame))
    fp = features(observe_crowd(pair, frame))
    assert fa.current.shape == fp.current.shape  # same padded shape: same random numbers per row
    assert fp.num_agents == 2 and not fp.grid_now[0].any() and not fp.pair_grids[0].any()
    for mode in ("mean", "per_sample"):
        oa, op = run(hyper, fa, key, grid_mode=mode), run(hyper, fp, key, grid_mode=mode)
        np.testing.assert_array_equal(np.asarray(oa.goals)[:, 0], np.asarray(op.goals)[:, 0])
        np.testing.assert_array_equal(np.asarray(oa.samples)[:, :, 0], np.asarray(op.samples)[:, :, 0])
        np.testing.assert_array_equal(np.asarray(oa.goal_posterior)[:, 0], np.asarray(op.goal_posterior)[:, 0])


def test_frozen_equals_mean_mode_when_agents_are_far_apart(tmp_path):
    rng = np.random.default_rng(2)
    # three pedestrians 8 m apart (the window is 4 m), walking in parallel: no grid is ever non-empty
    tracks = {pid: np.array([2.0 + 8.0 * pid, 5.0]) + np.array([0.0, 0.3]) * np.arange(10)[:, None]
              + rng.normal(0, 0.05, (10, 2)) for pid in range(3)}
    scene = make_scene(tmp_path / "s", tracks)
    feats = features(observe_crowd(scene, int(scene.frames[6])))
    assert not feats.grid_now.any() and not feats.pair_grids.any()
    hyper, key = hand_hyper(sigma_n=0.5, sigma_f=0.5), jax.random.key(4)
    outs = {m: np.asarray(run(hyper, feats, key, grid_mode=m).samples) for m in ("mean", "per_sample", "frozen")}
    np.testing.assert_array_equal(outs["frozen"], outs["mean"])
    np.testing.assert_array_equal(outs["frozen"], outs["per_sample"])


def test_no_peek_at_the_future(tmp_path):
    """Changing everything after the prediction frame (positions, a newcomer) changes no prediction."""
    tracks = crowd_tracks(seed=5, num=5, steps=12)
    t_index = 6
    scene = make_scene(tmp_path / "a", tracks)
    changed = {pid: pos.copy() for pid, pos in tracks.items()}
    rng = np.random.default_rng(0)
    for pos in changed.values():
        pos[t_index + 1:] += rng.normal(0, 2.0, pos[t_index + 1:].shape)
    changed[3] = changed[3][: t_index + 3]  # leaves the scene earlier
    changed[9] = np.array([10.0, 10.0]) + 0.1 * np.arange(5)[:, None]  # a newcomer after t
    starts = {pid: 0 for pid in changed} | {9: 6 * (t_index + 1)}
    future = make_scene(tmp_path / "b", changed, starts)
    frame = int(scene.frames[t_index])
    assert frame == int(future.frames[t_index])
    fit = hand_fit(one_draw(hand_hyper()))
    for conditioning in ("own", "own+train"):
        predictor = OursPredictor(fit, Config(num_samples=S, conditioning=conditioning))
        a = predictor.predict(observe_crowd(scene, frame, robot=2, robot_goal=1), H, jax.random.key(0))
        b = predictor.predict(observe_crowd(future, frame, robot=2, robot_goal=1), H, jax.random.key(0))
        np.testing.assert_array_equal(a.samples_px, b.samples_px)
        np.testing.assert_array_equal(a.mean_px, b.mean_px)
        np.testing.assert_array_equal(a.goal_posterior, b.goal_posterior)


def test_predictor_and_predict_api(crowd_scene):
    """OursPredictor / predict: real agents only, mean = sample mean, metres = pixel_to_world(px)."""
    fit = hand_fit(one_draw(hand_hyper()))
    frame = int(crowd_scene.frames[6])
    config = Config(num_samples=S)
    crowd = observe_crowd(crowd_scene, frame, robot=4, robot_goal=2)
    pred = OursPredictor(fit, config).predict(crowd, H, jax.random.key(0))
    assert pred.samples_px.shape == (S, H, 5, 2) and pred.mean_px.shape == (H, 5, 2)
    np.testing.assert_allclose(pred.mean_px, pred.samples_px.mean(0), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(pred.goal_posterior[crowd.robot], np.eye(G)[2])
    fc = predict(fit, crowd_scene, frame, H, key=jax.random.key(0), robot=4, robot_goal=2, num_samples=S,
                 config=config)
    np.testing.assert_array_equal(fc.samples_px, pred.samples_px)  # the API is the predictor
    np.testing.assert_allclose(fc.samples_m, pixel_to_world(fc.samples_px, crowd_scene.homography), rtol=0, atol=1e-12)
    np.testing.assert_allclose(fc.mean_m, pixel_to_world(fc.mean_px, crowd_scene.homography), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(fc.frames, frame + crowd_scene.frames_per_step * np.arange(1, H + 1))
    np.testing.assert_array_equal(fc.agent_ids, crowd.agent_ids)
    assert fc.robot == crowd.robot and fc.robot_goal == 2
    # samples of every mode start from z_t + one velocity step of a few px (not, e.g., from 0)
    step1 = fc.samples_px[:, 0] - crowd.current_px[None]
    assert np.all(np.linalg.norm(step1, axis=-1) < 60.0)


def test_collapsed_pairs_group_each_agents_identical_grids(crowd_scene):
    """crowd_features' collapsed pairs: per agent, gp.collapse of its own raw pairs (same groups,
    means, counts, within sums of squares), padding inert."""
    feats = crowd_features(observe_crowd(crowd_scene, int(crowd_scene.frames[6])), M, W)
    own = feats.own
    assert own.inputs.shape[:2] == own.mask.shape and own.mean.shape == own.mask.shape + (2,)
    for i in range(feats.current.shape[0]):
        keep = feats.pair_mask[i]
        assert own.counts[i].sum() == keep.sum() and not own.counts[i][~own.mask[i]].any()
        if not keep.any():
            continue
        for a in range(2):
            ref = collapse(feats.pair_grids[i][keep], feats.pair_velocities[i][keep, a])
            k = int(np.sum(ref.mask))
            assert k == own.mask[i].sum()
            np.testing.assert_array_equal(own.inputs[i, :k], np.asarray(ref.inputs)[:k])
            np.testing.assert_allclose(own.mean[i, :k, a], np.asarray(ref.mean)[:k], rtol=1e-12, atol=1e-12)
            np.testing.assert_array_equal(own.counts[i, :k], np.asarray(ref.counts)[:k])
            np.testing.assert_allclose(own.within_ss[i, :k, a], np.asarray(ref.within_ss)[:k], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("n", [0, 1, 7, 8, 9, 16, 17, 33, 64])
def test_group_bucket_is_the_next_power_of_two_from_8(n):
    u = group_bucket(n, 64)
    assert u >= max(n, 8) and u & (u - 1) == 0 and u <= 64 and (u == 8 or u < 2 * n)


def _padded_groups(own, size: int):
    """``own`` with masked zero rows appended up to ``size`` groups per agent."""
    u = own.inputs.shape[1]
    return jax.tree.map(lambda a: np.concatenate([a, np.zeros((a.shape[0], size - u) + a.shape[2:], a.dtype)], 1), own)


@pytest.mark.parametrize("layout", ["raw pairs", "groups padded to 64"])
def test_other_pair_layouts_give_the_same_rollout(crowd_scene, layout):
    """The simulator on the raw pairs (``own=None``), or on the collapsed groups padded far beyond
    their bucket (masked rows are exact no-ops): the same numbers as on the collapsed groups."""
    feats = features(observe_crowd(crowd_scene, int(crowd_scene.frames[6])))
    if layout == "raw pairs":
        other = feats._replace(own=None)
    else:
        other = feats._replace(own=_padded_groups(feats.own, 64))
        assert other.own.mask.shape[1] == 64 and other.own.mask.sum() == feats.own.mask.sum()
    hyper = hand_hyper(2)
    kw = dict(horizon=H, num_samples=S, grid_mode="mean", grid_size=M, window_px=W, jitter=JITTER)
    a = simulate(hyper, feats, jax.random.key(2), **kw)
    b = simulate(hyper, other, jax.random.key(2), **kw)
    np.testing.assert_allclose(np.asarray(a.goal_posterior), np.asarray(b.goal_posterior), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(a.samples), np.asarray(b.samples), rtol=0, atol=1e-8)
    np.testing.assert_array_equal(np.asarray(a.goals), np.asarray(b.goals))
