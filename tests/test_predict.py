"""The prediction API on the real ETH scene: named results, netCDF output, figures, user errors."""

from __future__ import annotations

import jax
import numpy as np
import pytest
import xarray as xr
from crowdgp.analysis.figures import plot_forecast, plot_learned_behaviour
from crowdgp.inference.predict import CrowdForecast, load_forecast, predict, save_forecast
from crowdgp.inference.training import train

from crowdgp.config import Config
from crowdgp.errors import DataError
from crowdgp.provenance import stamp

FRAME, HORIZON, ROBOT, ROBOT_GOAL, SAMPLES = 4325, 5, 75, 1, 8
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def config():
    return Config(map_restarts=0)


@pytest.fixture(scope="module")
def eth_fit(eth_scene, config):
    """One MAP fit (no restarts) shared by the module."""
    return train(eth_scene, config).fit


@pytest.fixture(scope="module")
def forecast(eth_fit, eth_scene, config):
    return predict(eth_fit, eth_scene, FRAME, HORIZON, key=jax.random.key(0), robot=ROBOT, robot_goal=ROBOT_GOAL,
                   num_samples=SAMPLES, config=config)


def test_forecast_fields_and_shapes(forecast, eth_scene):
    fc = forecast
    assert isinstance(fc, CrowdForecast)
    assert fc._fields == ("agent_ids", "frame", "frames", "samples_px", "samples_m", "mean_px", "mean_m",
                          "goal_posterior", "used_prior", "robot", "robot_goal", "history_px", "method")
    assert fc.method == "ours"
    fi = eth_scene.frame_index(FRAME)
    expected_ids = eth_scene.ped_ids[eth_scene.present[fi] & eth_scene.present[fi - 1]]
    np.testing.assert_array_equal(np.sort(fc.agent_ids), np.sort(expected_ids))
    n, g = len(fc.agent_ids), eth_scene.num_goals
    assert n >= 2
    assert fc.frame == FRAME
    np.testing.assert_array_equal(fc.frames, FRAME + eth_scene.frames_per_step * np.arange(1, HORIZON + 1))
    assert fc.samples_px.shape == fc.samples_m.shape == (SAMPLES, HORIZON, n, 2)
    assert fc.mean_px.shape == fc.mean_m.shape == (HORIZON, n, 2)
    assert fc.goal_posterior.shape == (n, g) and fc.used_prior.shape == (n,) and fc.used_prior.dtype == bool
    assert np.all(np.isfinite(fc.samples_px)) and np.all(np.isfinite(fc.samples_m))
    np.testing.assert_allclose(fc.mean_px, fc.samples_px.mean(0), rtol=0, atol=1e-9)
    np.testing.assert_allclose(fc.samples_m, eth_scene.to_world(fc.samples_px), rtol=0, atol=1e-12)
    np.testing.assert_allclose(fc.goal_posterior.sum(1), 1.0, rtol=0, atol=1e-12)
    assert fc.agent_ids[fc.robot] == ROBOT and fc.robot_goal == ROBOT_GOAL
    np.testing.assert_array_equal(fc.goal_posterior[fc.robot], np.eye(g)[ROBOT_GOAL])
    # histories end at the prediction frame, at the scene's positions
    assert fc.history_px.shape[0] == n and fc.history_px.shape[2] == 2
    cols = [eth_scene.ped_index(int(p)) for p in fc.agent_ids]
    np.testing.assert_array_equal(fc.history_px[:, -1], eth_scene.px[fi, cols])


def test_one_step_forecast_is_near_the_truth(forecast, eth_scene):
    """A sanity check against the data: after one step (0.4 s) the mean is within a few pixels."""
    fi = eth_scene.frame_index(FRAME)
    cols = np.array([eth_scene.ped_index(int(p)) for p in forecast.agent_ids])
    there = eth_scene.present[fi + 1, cols]
    err = np.linalg.norm(forecast.mean_px[0, there] - eth_scene.px[fi + 1, cols[there]], axis=-1)
    assert there.sum() >= 2 and np.median(err) < 10.0


def test_same_key_same_forecast(eth_fit, eth_scene, config, forecast):
    again = predict(eth_fit, eth_scene, FRAME, HORIZON, key=jax.random.key(0), robot=ROBOT, robot_goal=ROBOT_GOAL,
                    num_samples=SAMPLES, config=config)
    np.testing.assert_array_equal(again.samples_px, forecast.samples_px)


def test_save_forecast_netcdf_reads_back(forecast, eth_scene, config, tmp_path):
    path = save_forecast(tmp_path / "sub" / "p.nc", forecast, stamp(config, eth_scene.data_hash))
    assert path.is_file() and not list(path.parent.glob("*.tmp*"))
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        ds = ds.load()
    n, g = len(forecast.agent_ids), eth_scene.num_goals
    assert dict(ds["samples_px"].sizes) == {"sample": SAMPLES, "step": HORIZON, "agent": n, "xy": 2}
    assert ds["samples_m"].dims == ("sample", "step", "agent", "xy")
    assert ds["goal_posterior"].dims == ("agent", "goal") and ds.sizes["goal"] == g
    np.testing.assert_array_equal(ds["samples_px"].values, forecast.samples_px)
    np.testing.assert_array_equal(ds["mean_m"].values, forecast.mean_m)
    np.testing.assert_array_equal(ds["goal_posterior"].values, forecast.goal_posterior)
    np.testing.assert_array_equal(ds["agent"].values, forecast.agent_ids)
    np.testing.assert_array_equal(ds["frame"].values, forecast.frames)
    assert list(ds["xy"].values) == ["x", "y"]
    assert ds["is_robot"].values.sum() == 1 and ds["agent"].values[ds["is_robot"].values == 1][0] == ROBOT
    assert ds.attrs["robot_id"] == ROBOT and ds.attrs["robot_goal"] == ROBOT_GOAL
    assert ds.attrs["prediction_frame"] == FRAME
    assert ds.attrs["data_sha256"] == eth_scene.data_hash
    assert Config.from_json(ds.attrs["config"]) == config
    back = load_forecast(path)
    np.testing.assert_array_equal(back["samples_px"].values, forecast.samples_px)


def test_damaged_or_foreign_forecast_files_are_refused(forecast, eth_scene, config, tmp_path):
    from crowdgp.errors import ModelFileError

    path = save_forecast(tmp_path / "p.nc", forecast, stamp(config, eth_scene.data_hash))
    data = path.read_bytes()
    cut = tmp_path / "cut.nc"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="cut.nc"):
        load_forecast(cut)
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        ds = ds.load()
    tampered = ds.copy(deep=True)
    tampered["samples_px"].values[0, 0, 0, 0] += 1.0
    tampered.to_netcdf(tmp_path / "tampered.nc", engine="h5netcdf")
    with pytest.raises(ModelFileError, match="checksum"):
        load_forecast(tmp_path / "tampered.nc")
    newer = ds.copy()
    newer.attrs["format_version"] = 2
    newer.to_netcdf(tmp_path / "newer.nc", engine="h5netcdf")
    with pytest.raises(ModelFileError, match="format version 2,"):
        load_forecast(tmp_path / "newer.nc")
    with pytest.raises(ModelFileError, match="does not exist"):
        load_forecast(tmp_path / "missing.nc")


def _is_png(path, min_bytes=2000):
    data = path.read_bytes()
    return data[:8] == PNG_MAGIC and len(data) > min_bytes


def test_figures_are_written(forecast, eth_fit, eth_scene, config, tmp_path):
    out = plot_forecast(eth_scene, forecast, tmp_path / "forecast.png")
    assert _is_png(out)
    centre = np.nanmean(eth_scene.px[eth_scene.present], axis=0)
    out2 = plot_learned_behaviour(eth_fit, 0, eth_scene.destinations_px, centre, config.grid_size,
                                  tmp_path / "figs" / "behaviour.png", config.jitter)
    assert _is_png(out2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"frame": 4326}, "not annotated"),
        ({"robot": 9999, "robot_goal": 0}, "robot 9999"),
        ({"robot": ROBOT, "robot_goal": 7}, "robot goal 7"),
        ({"robot": ROBOT}, "robot goal None"),
    ],
)
def test_user_errors_are_data_errors(eth_fit, eth_scene, kwargs, match):
    kw = {"frame": FRAME} | kwargs
    frame = kw.pop("frame")
    with pytest.raises(DataError, match=match):
        predict(eth_fit, eth_scene, frame, HORIZON, key=jax.random.key(0), num_samples=2, **kw)
