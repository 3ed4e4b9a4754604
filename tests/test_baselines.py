"""Constant velocity and Social Force baselines: hand-computed cases, the library's quirks, no peek."""

from __future__ import annotations

import io
import logging
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from crowdgp.inference.baseline_predictors import (
    ConstantVelocityPredictor,
    SocialForcePredictor,
)
from crowdgp.inference.crowd import observe_crowd
from crowdgp.inference.predictors import REGISTRY
from crowdgp.models import social_force as sf
from crowdgp.models.constant_velocity import constant_velocity
from crowdgp.models.features import train_split
from scenes import write_scene

from crowdgp.config import Config
from crowdgp.geometry import pixel_to_world
from crowdgp.scene import read_scene

H = 20
DT = 0.4
#: tests/scenes.SIMPLE_H: 1 m = 20 px on both axes
PX_PER_M = 20.0


def crowd_of(tmp_path, tracks, frame_index, *, starts=None, name="scene", **kw):
    """Write ``tracks`` (world metres, one row per 0.4 s step) and observe at step ``frame_index``."""
    scene = read_scene(write_scene(tmp_path / name, tracks, starts))
    return scene, observe_crowd(scene, int(scene.frames[frame_index]), **kw)


def straight(start, velocity, steps):
    """``steps`` positions from ``start`` with ``velocity`` metres per step."""
    return np.asarray(start, float) + np.asarray(velocity, float) * np.arange(steps)[:, None]


# --- constant velocity ------------------------------------------------------------------------


def test_constant_velocity_hand_computed():
    current = np.array([[3.0, 3.0], [0.0, 0.0]])
    velocity = np.array([[2.0, 1.0], [0.0, -1.0]])
    pred = constant_velocity(current, velocity, 3)
    expected = np.array(
        [[[5.0, 4.0], [0.0, -1.0]], [[7.0, 5.0], [0.0, -2.0]], [[9.0, 6.0], [0.0, -3.0]]]
    )
    np.testing.assert_array_equal(pred, expected)
    # errors against a hand-made truth: agent 0 is off by 1, 2, 0; agent 1 by 3, 0, 4 (3-4-5)
    truth = np.array(
        [[[5.0, 5.0], [3.0, -1.0]], [[7.0, 7.0], [0.0, -2.0]], [[9.0, 6.0], [4.0, -3.0]]]
    )
    err = np.linalg.norm(pred - truth, axis=-1)  # (H, N)
    np.testing.assert_allclose(err.mean(axis=0), [1.0, 7.0 / 3.0])  # ADE per agent
    np.testing.assert_allclose(err[-1], [0.0, 4.0])  # FDE per agent


def test_constant_velocity_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        constant_velocity(np.zeros((2, 3)), np.zeros((2, 3)), 2)
    with pytest.raises(ValueError, match="horizon"):
        constant_velocity(np.zeros((2, 2)), np.zeros((2, 2)), 0)


def test_constant_velocity_predictor_on_a_scene(tmp_path):
    # world track (1, 1), (1.5, 1.25), (2, 1.5): 10 px, 5 px per step in pixels
    _, crowd = crowd_of(tmp_path, {1: straight([1.0, 1.0], [0.5, 0.25], 6)}, 2)
    pred = ConstantVelocityPredictor().predict(crowd, 3, None)
    assert pred.samples_px is None
    expected = np.array([[[50.0, 35.0]], [[60.0, 40.0]], [[70.0, 45.0]]])
    np.testing.assert_allclose(pred.mean_px, expected, atol=1e-9)


# --- goal placement ---------------------------------------------------------------------------


def test_heading_goals_hand_computed():
    nan = np.nan
    history = np.array(
        [
            # steps (1, 0), (1, 0), (0, 1), (0, 1): last 2 steps average (0, 1)
            [[0, 0], [1, 0], [2, 0], [2, 1], [2, 2]],
            # not observed at column 2: steps counted are (3 -> 4) only ... and (0 -> 1)
            [[0, 0], [0, 1], [nan, nan], [5, 5], [8, 9]],
            # standing still: no direction, the goal is the current position
            [[4, 4], [4, 4], [4, 4], [4, 4], [4, 4]],
        ],
        dtype=float,
    )
    observed = ~np.isnan(history[..., 0])
    goals = sf.heading_goals(history, observed, 2, 10.0)
    np.testing.assert_allclose(goals[0], [2.0, 12.0])
    np.testing.assert_allclose(goals[1], [8.0 + 6.0, 9.0 + 8.0])  # (3, 4) / 5 * 10
    np.testing.assert_allclose(goals[2], [4.0, 4.0])
    # k = 4 for agent 0: mean step (0.5, 0.5)
    np.testing.assert_allclose(
        sf.heading_goals(history[:1], observed[:1], 4, np.sqrt(2))[0], [3, 3]
    )


# --- social force: the library's quirks -------------------------------------------------------


def test_sf_config_refuses_zero_which_the_library_would_replace():
    psf, _ = sf._library()
    # the quirk: a configured 0 becomes the default
    assert psf.utils.Config({"relaxation_time": 0})("relaxation_time", 0.5) == 0.5
    with pytest.raises(ValueError, match="relaxation_time"):
        sf.sf_config(sf.SocialForceParams(relaxation_time=0.0), DT)
    with pytest.raises(ValueError, match="seconds_per_step"):
        sf.sf_config(sf.DEFAULT_PARAMS, 0.0)


def test_configuration_reaches_the_library():
    """Every value we pass is the value the simulator uses (no silent default)."""
    params = sf.SocialForceParams(relaxation_time=0.7, social_factor=3.3, goal_threshold=0.25)
    state = np.array([[0.0, 0.0, 1.0, 0.0, 10.0, 0.0], [3.0, 0.0, -1.0, 0.0, -10.0, 0.0]])
    sim = sf._simulator(state, params, 0.8)
    assert sim.peds.step_width == 0.8
    assert sim.peds.max_speed_multiplier == 1.0
    assert not sim.scene_config("enable_group")
    desired, social = sim.forces[0], sim.forces[1]
    assert desired.config("relaxation_time") == 0.7 and desired.config("goal_threshold") == 0.25
    assert social.factor == 3.3


def test_fast_simulator_equals_the_library_constructor():
    psf, toml = sf._library()
    rng = np.random.default_rng(3)
    pos = rng.uniform(0, 6, (7, 2))
    vel = rng.normal(0, 1, (7, 2))
    state = np.concatenate([pos, vel, pos + 10 * vel], axis=1)
    text = toml.dumps(sf.sf_config(sf.DEFAULT_PARAMS, DT))
    ref = psf.Simulator(state.copy(), config_file=io.StringIO(text)).step(H).get_states()[0]
    ours = sf._simulator(state.copy(), sf.DEFAULT_PARAMS, DT).step(H).get_states()[0]
    np.testing.assert_array_equal(ours, ref)


def test_lone_walker_keeps_speed_and_line_not_1_3x():
    v = np.array([[1.0, 0.2]])  # m/s, 1.02 m/s
    speed = np.linalg.norm(v)
    pos = np.array([[2.0, 3.0]])
    goal = pos + 100.0 * v / speed
    out = sf.simulate(pos, v, goal, seconds_per_step=DT, horizon=H)
    assert out.shape == (H, 1, 2)
    steps = np.diff(np.concatenate([pos[None], out]), axis=0)[:, 0]
    # speed after H steps: within 1 % of the observed speed (the library default drives to 1.3x)
    np.testing.assert_allclose(np.linalg.norm(steps[-1]) / DT, speed, rtol=0.01)
    # straight: every position within 1 mm of the line through pos along v
    rel = out[:, 0] - pos[0]
    cross = rel[:, 0] * v[0, 1] - rel[:, 1] * v[0, 0]
    assert np.max(np.abs(cross / speed)) < 1e-3
    # the quirk itself, for contrast: the library's multiplier 1.3 gives 1.3x
    fast = sf.simulate(
        pos,
        v,
        goal,
        seconds_per_step=DT,
        horizon=H,
        params=sf.DEFAULT_PARAMS._replace(max_speed_multiplier=1.3),
    )
    fast_speed = np.linalg.norm(fast[-1, 0] - fast[-2, 0]) / DT
    np.testing.assert_allclose(fast_speed, 1.3 * speed, rtol=0.01)


def test_step_is_the_data_step_not_one_second():
    pos, v, goal = np.zeros((1, 2)), np.array([[1.2, 0.0]]), np.array([[100.0, 0.0]])
    for dt in (0.4, 0.8):
        out = sf.simulate(pos, v, goal, seconds_per_step=dt, horizon=3)
        np.testing.assert_allclose(out[0, 0], [1.2 * dt, 0.0], rtol=1e-9)


def test_lone_agent_first_step_matches_observed_step(tmp_path):
    # 0.5 m per 0.4 s step = 10 px per step in x; 0.1 m = 2 px in y
    _, crowd = crowd_of(tmp_path, {1: straight([1.0, 2.0], [0.5, 0.1], 8)}, 6)
    assert crowd.seconds_per_step == DT
    pred = SocialForcePredictor(Config().igp_heading_steps).predict(crowd, H, None)
    first = pred.mean_px[0, 0] - crowd.current_px[0]
    np.testing.assert_allclose(first, crowd.last_velocity_px[0], rtol=1e-6)
    steps = np.diff(np.concatenate([crowd.current_px[None], pred.mean_px]), axis=0)[:, 0]
    np.testing.assert_allclose(steps, np.broadcast_to([10.0, 2.0], steps.shape), rtol=1e-3)


def test_zero_speed_agent_stands_and_still_repels():
    # quirk 3: the initial velocity becomes min_speed towards the goal, or 0 at the goal
    iv = sf.initial_velocities(
        np.zeros((3, 2)),
        np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]),
        np.array([[0.0, 5.0], [0.0, 0.0], [9.0, 9.0]]),
        1e-3,
    )
    np.testing.assert_allclose(iv, [[0.0, 1e-3], [0.0, 0.0], [1.0, 0.0]])
    # a standing agent in the path of a walker: stays within 1 cm, and the walker deflects
    pos = np.array([[0.0, 0.0], [4.0, 0.05]])
    vel = np.array([[1.2, 0.0], [0.0, 0.0]])
    goals = np.array([[100.0, 0.0], [-96.0, 0.05]])  # the standing one faces the walker
    out = sf.simulate(pos, vel, goals, seconds_per_step=DT, horizon=H)
    assert np.all(np.isfinite(out))
    assert np.max(np.linalg.norm(out[:, 1] - pos[1], axis=-1)) < 0.01
    assert np.max(np.abs(out[:, 0, 1])) > 0.2  # the walker went around it


def test_head_on_agents_deflect(tmp_path):
    tracks = {
        1: straight([1.0, 5.0], [0.5, 0.0], 8),
        2: straight([12.0, 5.1], [-0.5, 0.0], 8),
    }
    _, crowd = crowd_of(tmp_path, tracks, 4)

    def min_distance(pred):
        return np.min(np.linalg.norm(pred.mean_px[:, 0] - pred.mean_px[:, 1], axis=-1))

    cv = min_distance(ConstantVelocityPredictor().predict(crowd, H, None))
    social = min_distance(SocialForcePredictor(5).predict(crowd, H, None))
    assert cv < 0.1 * PX_PER_M + 1e-6  # constant velocity passes 0.1 m apart
    assert social > cv + 0.3 * PX_PER_M  # social force keeps them at least 0.3 m further


def test_robot_heads_to_its_destination(tmp_path):
    # destination 3 of tests/scenes is (20, 20) m; the robot walks along +x but is told (20, 20)
    tracks = {1: straight([2.0, 2.0], [0.5, 0.0], 6), 2: straight([2.0, 15.0], [0.5, 0.0], 6)}
    _, crowd = crowd_of(tmp_path, tracks, 5, robot=1, robot_goal=3)
    predictor = SocialForcePredictor(5)
    history_m = crowd.history_px / PX_PER_M
    goals = predictor.goals_world(crowd, history_m)
    np.testing.assert_allclose(goals[crowd.robot], [20.0, 20.0], atol=1e-9)
    np.testing.assert_allclose(goals[1 - crowd.robot], [4.5 + 100.0, 15.0], atol=1e-9)
    pred = predictor.predict(crowd, H, None).mean_px[:, crowd.robot]
    heading = pred[-1] - pred[-5]
    to_goal = np.array([20.0, 20.0]) * PX_PER_M - pred[-1]
    cos = heading @ to_goal / (np.linalg.norm(heading) * np.linalg.norm(to_goal))
    assert cos > 0.99


def test_coincident_agents_stay_finite():
    # two agents on the same spot make the library's pair force 0/0; they are moved 1 mm apart
    # (walking side by side with equal velocities: without the guard every output is NaN)
    pos = np.array([[1.0, 1.0], [1.0, 1.0], [3.0, 1.0]])
    vel = np.array([[1.0, 0.0], [1.0, 0.0], [-1.0, 0.0]])
    goals = pos + [[100, 0], [100, 0], [-100, 0]]
    out = sf.simulate(pos, vel, goals, seconds_per_step=DT, horizon=H)
    assert np.all(np.isfinite(out))
    # they push apart hard (1 mm is deep overlap) but no faster than the speed cap
    steps = np.diff(np.concatenate([pos[None], out]), axis=0)
    assert np.all(np.linalg.norm(steps, axis=-1) <= 1.0 * DT + 2e-3)  # + the 1 mm shift


def test_horizon_independent():
    rng = np.random.default_rng(5)
    pos = rng.uniform(0, 5, (4, 2))
    vel = rng.normal(0, 1, (4, 2))
    long = sf.simulate(pos, vel, pos + 100 * vel, seconds_per_step=DT, horizon=H)
    short = sf.simulate(pos, vel, pos + 100 * vel, seconds_per_step=DT, horizon=5)
    np.testing.assert_array_equal(long[:5], short)


def test_running_keeps_root_logger_and_working_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    sf._library()
    sf.simulate(
        np.zeros((1, 2)), np.ones((1, 2)), np.full((1, 2), 9.0), seconds_per_step=DT, horizon=3
    )
    assert root.level == level and root.handlers == handlers
    assert os.listdir(tmp_path) == []


def test_first_import_keeps_root_logger_and_working_folder(tmp_path):
    """In a fresh interpreter, so that the import really happens (it is cached in this one)."""
    code = textwrap.dedent(
        """
        import logging, os, sys
        logging.getLogger().setLevel(logging.ERROR)
        before = list(logging.getLogger().handlers)
        from crowdgp.models import social_force as sf
        assert "pysocialforce" not in sys.modules
        sf._library()
        assert "pysocialforce" in sys.modules
        root = logging.getLogger()
        assert root.level == logging.ERROR, root.level
        assert root.handlers == before, root.handlers
        assert logging.root.manager.disable == logging.NOTSET
        print(sorted(os.listdir(".")))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        check=False,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
    assert "DEBUG" not in out.stderr
    assert os.listdir(tmp_path) == []


# --- no peek, registry, the real scene -------------------------------------------------------


@pytest.mark.parametrize("method", ["constant_velocity", "social_force"])
def test_no_peek(tmp_path, method):
    tracks = {
        1: straight([1.0, 5.0], [0.5, 0.0], 10),
        2: straight([9.0, 5.3], [-0.5, 0.05], 10),
        3: straight([4.0, 1.0], [0.0, 0.4], 10),
    }
    t = 5
    _, crowd = crowd_of(tmp_path, tracks, t, name="a")
    rng = np.random.default_rng(0)
    perturbed = {pid: tr.copy() for pid, tr in tracks.items()}
    for tr in perturbed.values():
        tr[t + 1 :] += rng.normal(0, 2.0, tr[t + 1 :].shape)
    _, crowd2 = crowd_of(tmp_path, perturbed, t, name="b")
    predictor = REGISTRY[method](None, None, Config())
    a = predictor.predict(crowd, H, None).mean_px
    b = predictor.predict(crowd2, H, None).mean_px
    np.testing.assert_array_equal(a, b)
    # and the perturbation is visible to the scene (the test would be empty otherwise)
    _, later = crowd_of(tmp_path, perturbed, t + 2, name="b")
    _, later0 = crowd_of(tmp_path, tracks, t + 2, name="a")
    assert not np.allclose(later.current_px, later0.current_px)


def test_registered():
    for name, cls in (
        ("constant_velocity", ConstantVelocityPredictor),
        ("social_force", SocialForcePredictor),
    ):
        predictor = REGISTRY[name](None, None, Config())
        assert isinstance(predictor, cls)
        assert predictor.name == name and predictor.horizon_independent is True


def test_eth_end_to_end(eth_scene):
    config = Config()
    split = train_split(eth_scene, config.num_train)
    fi = eth_scene.frame_index(split.test_start_frame) + 40
    crowd = observe_crowd(eth_scene, int(eth_scene.frames[fi]))
    assert crowd.num_agents >= 2
    preds = {}
    for name in ("constant_velocity", "social_force"):
        pred = REGISTRY[name](eth_scene, split, config).predict(crowd, H, None)
        assert pred.mean_px.shape == (H, crowd.num_agents, 2)
        assert np.all(np.isfinite(pred.mean_px))
        preds[name] = pred.mean_px
    k = np.arange(1, H + 1)[:, None, None]
    np.testing.assert_allclose(
        preds["constant_velocity"], crowd.current_px + k * crowd.last_velocity_px, atol=1e-9
    )
    # Social Force in metres: no step is faster than the agent's observed speed (the cap, x1.0)
    world = pixel_to_world(
        np.concatenate(
            [crowd.history_px[None, :, -2], crowd.history_px[None, :, -1], preds["social_force"]]
        ),
        crowd.homography,
    )
    speeds = np.linalg.norm(np.diff(world, axis=0), axis=-1)  # (H + 1, N): observed, predicted
    assert np.all(speeds[1:] <= speeds[0] * (1 + 1e-6) + 1e-9)
    assert np.mean(speeds[1:]) > 0.5 * np.mean(speeds[0])  # and they do walk
