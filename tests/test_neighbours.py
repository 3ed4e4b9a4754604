"""Neighbour-local grids: the table is a superset of every sample's window, grows until complete,
and the grids and rollouts over it are the all-pairs ones bit for bit (Algorithm 1 and crowdgp's
heading-frame rollout), on crowds larger than the packed-word counter takes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from crowdgp.config import Config
from crowdgp.inference.crowd import Crowd
from crowdgp.inference.features import crowd_features
from crowdgp.inference.motion_gp.correction_fit import ResidualPairs, fit_residual
from crowdgp.inference.motion_gp.prior_fit import MotionFit
from crowdgp.inference.motion_gp.predictor import MotionGPPredictor
from crowdgp.inference.motion_gp.rollout import motion_features, residual_features, simulate_motion
from crowdgp.inference.rollout import initial_capacity, simulate, simulate_exact
from crowdgp.models import grids
from crowdgp.models.motion_gp import prior as motion_prior
from crowdgp.models.gp import Hyper
from crowdgp.models.motion_gp.options import MotionGPOptions
from crowdgp.models.neighbours import LOCAL_FROM, capacity_for, neighbour_table, run_complete, starting_capacity

W = 80.0
_table = jax.jit(neighbour_table, static_argnums=(2, 3))
_mean_all = jax.jit(grids.mean_frame_grids, static_argnums=(2, 3))
_mean_local = jax.jit(grids.mean_frame_grids_local, static_argnums=(2, 3, 4))
_per_sample_local = jax.jit(grids.frame_grids_local, static_argnums=(2, 3, 4))
_frame_all = jax.jit(grids.frame_grids, static_argnums=(2, 3))


def sampled_crowd(seed: int, k: int, s: int, *, spread=20.0, side=300.0, nan_rate=0.05):
    """``(S, K, 2)`` positions snapped to 5 px (many on cell edges), some NaN, and presence."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, side, (k, 2))[None] + rng.normal(0, spread, (s, k, 2))
    pos = np.round(pos / 5.0) * 5.0
    pos[rng.random((s, k)) < nan_rate] = np.nan
    return pos, rng.random(k) < 0.85


def bits(a) -> np.ndarray:
    return np.asarray(a).view(np.uint64)


@pytest.mark.parametrize("seed", range(3))
def test_table_holds_everyone_inside_any_samples_box(seed):
    pos, present = sampled_crowd(seed, 40, 7)
    r = W / 2
    table = _table(pos, present, r, 40)
    index, ok = np.asarray(table.index), np.asarray(table.ok)
    with np.errstate(invalid="ignore"):
        off = np.abs(pos[:, None, :, :] - pos[:, :, None, :])  # (S, ego, other, 2)
        near = np.any(np.all(off <= r, axis=-1), axis=0)
    near &= present[:, None] & present[None, :] & ~np.eye(40, dtype=bool)
    for i in range(40):
        have = set(index[i][ok[i]].tolist())
        assert set(np.flatnonzero(near[i]).tolist()) <= have
        assert i not in have and all(present[j] for j in have)
    assert int(table.found) == int(ok.sum(axis=1).max())


def test_a_small_table_says_it_missed_someone():
    pos, present = sampled_crowd(0, 40, 5, side=100.0)
    full = _table(pos, present, W / 2, 40)
    small = _table(pos, present, W / 2, 4)
    assert int(full.found) > 4 and int(small.found) == int(full.found)
    with pytest.raises(ValueError, match="capacity"):
        neighbour_table(pos, present, W / 2, 41)


# 16: a row's fields outgrow a word (one-hot counts)
@pytest.mark.parametrize("grid_size, seed", [(2, 0), (4, 1), (5, 2), (16, 3)])
def test_local_grids_are_the_all_pairs_grids_bit_for_bit(grid_size, seed):
    rng = np.random.default_rng(seed)
    k, s = int(rng.integers(20, 70)), int(rng.integers(1, 12))
    pos, present = sampled_crowd(seed, k, s)
    want = _mean_all(pos, present, grid_size, W)
    found = int(_table(pos, present, W / 2, k).found)
    got, seen = _mean_local(pos, present, grid_size, W, max(1, found))
    assert int(seen) == found
    np.testing.assert_array_equal(bits(got), bits(want))
    per, _ = _per_sample_local(pos, present, grid_size, W, max(1, found))
    want_per = np.stack([np.asarray(_frame_all(p, present, grid_size, W)) for p in pos])
    np.testing.assert_array_equal(bits(per), bits(want_per))


def test_capacity_is_a_bounded_power_of_two():
    assert [capacity_for(f, 100) for f in (0, 1, 8, 9, 16, 17, 70, 99)] == [8, 8, 8, 16, 16, 32, 100, 100]
    assert starting_capacity(np.zeros((1, 2)), [True], W / 2) == 1
    pos = np.array([[0.0, 0.0], [10.0, 0.0], [500.0, 0.0]])
    assert starting_capacity(pos, [True, True, True], W / 2) == 3  # 4 x 1 neighbour, bounded by K


def test_run_complete_grows_the_table_until_nothing_is_missed():
    calls = []

    class Out:
        def __init__(self, found):
            self.neighbours_found = found

    def run(capacity):
        calls.append(capacity)
        return Out(37)

    assert run_complete(run, 8, 100).neighbours_found == 37 and calls == [8, 64]
    calls.clear()
    run_complete(run, 0, 100)
    assert calls == [0]
    memory = {}  # a predictor's: the next rollout of the size starts with what this one needed
    calls.clear()
    run_complete(run, 8, 100, memory)
    run_complete(run, 8, 100, memory)
    assert calls == [8, 64, 64] and memory == {100: 64}


# --- whole rollouts --------------------------------------------------------------------------

M, G, D = 4, 2, 16


def walkers(n: int, seed: int = 0, steps: int = 6, spacing: float = 30.0) -> Crowd:
    """``n`` walkers on a jittered lattice ``spacing`` px apart, two opposing flows at 5 px/step."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    lattice = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n]
    start = 300.0 + spacing * lattice + rng.uniform(-5, 5, (n, 2))
    vel = np.where(rng.random((n, 1)) < 0.5, 1.0, -1.0) * np.array([5.0, 0.0]) + rng.normal(0, 0.3, (n, 2))
    hist = start[:, None] + (np.arange(steps) - (steps - 1))[None, :, None] * vel[:, None]
    return Crowd(agent_ids=np.arange(n), history_px=hist, observed=np.ones((n, steps), bool),
                 others_px=np.zeros((0, steps, 2)), others_observed=np.zeros((0, steps), bool),
                 frames=np.arange(steps), robot=None, robot_goal=None,
                 destinations_px=np.array([[900.0, 450.0], [-300.0, 450.0]]), homography=np.eye(3),
                 seconds_per_step=0.4)


def hyper() -> Hyper:
    ones = np.ones((1, G, 2))
    return Hyper(sigma_f=jnp.asarray(2.0 * ones), lengthscale=jnp.asarray(1.5 * np.ones((1, G, 2, D))),
                 sigma_n=jnp.asarray(2.0 * ones),
                 mean=jnp.asarray(np.array([[[5.0, 0.0], [-5.0, 0.0]]])))


@pytest.mark.parametrize("grid_mode", ["mean", "per_sample"])
def test_algorithm_1_over_a_growing_table_is_the_all_pairs_rollout(grid_mode):
    crowd = walkers(40, spacing=20.0)
    feats = crowd_features(crowd, M, W)
    assert feats.current.shape[0] >= LOCAL_FROM and initial_capacity(feats, W) > 0
    kw = dict(horizon=6, num_samples=8, grid_mode=grid_mode, grid_size=M, window_px=W)
    key = jax.random.key(3)
    want = simulate(hyper(), feats, key, **kw)
    assert int(want.neighbours_found) == 0
    if grid_mode == "mean":  # a table of 8 overflows: simulate_exact discards it and grows
        small = simulate(hyper(), feats, key, neighbours=8, **kw)
        assert int(small.neighbours_found) > 8
        got = simulate_exact(hyper(), feats, key, neighbours=8, **kw)
    else:  # the table sized from the crowd
        got = simulate_exact(hyper(), feats, key, **kw)
    assert 8 < int(got.neighbours_found) <= feats.current.shape[0]
    np.testing.assert_array_equal(bits(got.samples), bits(want.samples))
    np.testing.assert_array_equal(np.asarray(got.goals), np.asarray(want.goals))


def test_crowdgp_rollout_over_a_growing_table_is_the_all_pairs_rollout():
    cfg = Config(num_samples=8, grid_size=M, window_px=W)
    opts = MotionGPOptions(num_inducing=8, motion=True, gp_gain=0.5, history_steps=4)
    rng = np.random.default_rng(3)
    d = opts.input_dim(cfg.num_cells)
    pairs = ResidualPairs(np.abs(rng.normal(size=(40, d))) * 2, rng.normal(scale=0.5, size=(40, 2)),
                          np.zeros(40, np.int64), np.zeros(40, np.int64))
    fit = fit_residual(pairs, opts, cfg)
    params = motion_prior.MotionParams(*(jnp.full(2, v) for v in (0.8, 0.5, 0.02, 1.0, 0.0)),
                                          jnp.asarray(float(motion_prior.NO_POOL)), jnp.zeros(2))
    pred = MotionGPPredictor(fit, cfg, motion=MotionFit(params, 0.0, True, 1), opts=opts)
    crowd = walkers(40, seed=1, spacing=20.0)
    feats = residual_features(crowd, opts)
    mfeats = motion_features(crowd, opts, feats.current.shape[0])
    key = jax.random.key(5)
    kw = dict(horizon=6, num_samples=8, opts=opts, grid_size=M, window_px=W)
    want = simulate_motion(params, fit.predictor, feats, mfeats, key, **kw)
    small = simulate_motion(params, fit.predictor, feats, mfeats, key, neighbours=8, **kw)
    assert int(small.neighbours_found) > 8
    _, got = pred.rollout(crowd, 6, key)
    assert int(got.neighbours_found) > 0
    np.testing.assert_array_equal(bits(got.samples), bits(want.samples))
    _, again = pred.rollout(crowd, 6, key)  # starts with the table the first rollout needed
    np.testing.assert_array_equal(bits(again.samples), bits(want.samples))
