"""``crowdgp.config.Config``: the paper's defaults, validation naming the key, replace, JSON."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from crowdgp.config import Config, quick_config
from crowdgp.errors import ConfigError


def test_defaults_are_the_papers_values():
    """Vemula et al. 2017, Sec. V-B: M = 4, 80 x 80 px window, first 50 pedestrians train,
    S = 100 samples, H in {1, 2, 5, 10, 20}, 11-pedestrian scenarios, 5 of them."""
    c = Config()
    assert c.grid_size == 4 and c.num_cells == 16
    assert c.window_px == 80.0 and c.cell_px == 20.0
    assert c.num_train == 50
    assert c.num_samples == 100
    assert c.horizons == (1, 2, 5, 10, 20) and c.max_horizon == 20
    assert c.scenario_size == 11
    assert c.num_scenarios == 5
    assert c.seconds_per_step == 0.4
    assert c.prior == "flat"  # type-II maximum likelihood, as in the paper


def test_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        Config().grid_size = 5  # type: ignore[misc]


INVALID = [
    ("seconds_per_step", 0.0),
    ("seconds_per_step", math.nan),
    ("num_train", 0),
    ("num_train", 2.5),
    ("num_train", True),
    ("goal_heading_steps", 0),
    ("grid_size", 0),
    ("grid_size", -4),
    ("window_px", -80.0),
    ("window_px", math.inf),
    ("mean_function", "linear"),
    ("prior", "strong"),
    ("conditioning", "all"),
    ("igp_point", "median"),
    ("jitter", 0.0),
    ("lengthscale_bounds", (10.0, 1.0)),
    ("lengthscale_bounds", (0.0, 1.0)),
    ("sigma_f_bounds", (1e-3, math.inf)),
    ("sigma_n_bounds", (-1.0, 1.0)),
    ("map_restarts", -1),
    ("num_samples", 0),
    ("horizons", ()),
    ("horizons", (0, 1)),
    ("horizons", (1.5, 2)),
    ("horizons", (5, 2)),
    ("horizons", (1, 1, 2)),
    ("min_pairs_for_goal", -1),
    ("max_pairs", 0),
    ("igp_alpha", 1.0),
    ("igp_alpha", -0.1),
    ("igp_h_px", 0.0),
    ("igp_samples", 0),
    ("igp_heading_steps", 0),
    ("scenario_size", 1),
    ("num_scenarios", 0),
    ("scenario_min_frames", 0),
    ("full_frame_stride", 0),
    ("collision_radius_m", 0.0),
    ("bootstrap_samples", 0),
]


@pytest.mark.parametrize(("key", "value"), INVALID, ids=[f"{k}={v!r}" for k, v in INVALID])
def test_invalid_value_names_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        Config(**{key: value})
    with pytest.raises(ConfigError, match=key):
        Config().replace(**{key: value})


def test_replace_unknown_key_errors():
    with pytest.raises(ConfigError, match="grid_sizee"):
        Config().replace(grid_sizee=5)
    with pytest.raises(ConfigError, match="bogus"):
        Config.from_dict({"bogus": 1})


def test_replace_returns_a_validated_copy():
    c = Config()
    d = c.replace(grid_size=6, window_px=120.0)
    assert (d.grid_size, d.cell_px, d.num_cells) == (6, 20.0, 36)
    assert c.grid_size == 4  # original untouched


@pytest.mark.parametrize("config", [Config(), quick_config(), Config().replace(
    horizons=(1, 3), lengthscale_bounds=(0.5, 50.0), mean_function="zero", prior="weak",
    conditioning="own+train", igp_alpha=0.5)], ids=["default", "quick", "changed"])
def test_json_round_trip(config):
    text = config.to_json()
    json.loads(text)  # valid JSON
    back = Config.from_json(text)
    assert back == config
    assert isinstance(back.horizons, tuple) and isinstance(back.lengthscale_bounds, tuple)
    assert back.to_json() == text
    assert Config.from_dict(config.to_dict()) == config


def test_from_json_validates():
    d = Config().to_dict()
    d["grid_size"] = 0
    with pytest.raises(ConfigError, match="grid_size"):
        Config.from_json(json.dumps(d))


# --- crowdgp's model options: flat prefixed keys of Config -----------------------------------------


def test_every_model_option_is_a_config_key_with_its_default():
    from crowdgp.models.motion_gp.options import MotionGPOptions, RecalibrationOptions, config_fields

    c = Config()
    keys = config_fields()
    assert len(keys) == len(dataclasses.fields(MotionGPOptions)) + len(dataclasses.fields(RecalibrationOptions))
    for key, (cls, field) in keys.items():
        assert getattr(c, key) == field.default, key
        assert key in c.to_dict()
    assert MotionGPOptions.from_config(c) == MotionGPOptions()
    assert RecalibrationOptions.from_config(c) == RecalibrationOptions()


def test_model_options_follow_the_config():
    from crowdgp.models.motion_gp.options import MotionGPOptions, RecalibrationOptions

    c = Config().replace(motion_gp_gp_gain=0.5, motion_gp_grid_mode="mean", recalibration_prior_count=3.0)
    assert MotionGPOptions.from_config(c) == MotionGPOptions(gp_gain=0.5, grid_mode="mean")
    assert RecalibrationOptions.from_config(c) == RecalibrationOptions(prior_count=3.0)
    assert Config.from_json(c.to_json()) == c


@pytest.mark.parametrize("key, value", [
    ("motion_gp_gp_gain", -0.1), ("motion_gp_history_steps", 1), ("motion_gp_target", "speed"),
    ("motion_gp_grid_mode", "frozen"), ("motion_gp_num_inducing", 0), ("motion_gp_motion", "yes"),
    ("motion_gp_velocity_window", 2.5), ("motion_gp_use_grid", 1), ("recalibration_prior_count", 0.0),
    ("recalibration_lookback", 0), ("recalibration_min_history", 1), ("recalibration_chain", "no"),
])
def test_invalid_model_options_name_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        Config().replace(**{key: value})


def test_model_options_are_set_from_the_command_line():
    from crowdgp.arguments import load_config as _load_config
    from crowdgp.cli import build_parser

    args = build_parser().parse_args(["reproduce", "--set", "motion_gp_gp_gain=0.5",
                                      "--set", "recalibration_chain=true"])
    c = _load_config(args)
    assert c.motion_gp_gp_gain == 0.5 and c.recalibration_chain is True
