"""The true goal of a pedestrian who stands still at the end of its track
(``Config.goal_stop_rule``, :func:`crowdgp.models.features.heading_goal`)."""

from __future__ import annotations

import numpy as np
import pytest

from crowdgp.config import GOAL_STOP_RULES, Config
from crowdgp.errors import ConfigError
from crowdgp.models.features import heading_goal, pairs_by_goal, train_split, true_goals

#: east, west and north goals around the origin (pixels, y down)
GOALS = np.array([[100.0, 0.0], [-100.0, 0.0], [0.0, -100.0]])


def _stops(walk) -> np.ndarray:
    """``walk`` (T, 2) followed by six steps standing where it ended."""
    return np.vstack([walk, np.repeat(walk[-1:], 6, axis=0)])


def test_the_rules_differ_only_for_a_pedestrian_who_stops():
    # walks west, then turns north for the last steps before it stops
    walk = np.array([[40.0, 0.0], [30.0, 0.0], [20.0, 0.0], [10.0, 0.0], [10.0, -2.0], [10.0, -4.0]])
    stopped = _stops(walk)
    assert heading_goal(stopped, GOALS, 5, "latest_heading") == 2  # its last heading: north
    assert heading_goal(stopped, GOALS, 5, "displacement") == 1  # first to last: west
    assert heading_goal(stopped, GOALS, 5, "exclude") == -1
    for rule in GOAL_STOP_RULES:  # still walking at the end: every rule agrees
        assert heading_goal(walk, GOALS, 2, rule) == 2
    with pytest.raises(ValueError, match="stop_rule"):
        heading_goal(stopped, GOALS, 5, "nearest")
    with pytest.raises(ConfigError, match="goal_stop_rule"):
        Config(goal_stop_rule="nearest")


@pytest.mark.parametrize("rule, counts", [
    ("latest_heading", [20, 13, 5, 12]),  # the default
    ("displacement", [20, 13, 6, 11]),
    ("exclude", [20, 12, 5, 11]),  # pedestrians 51 and 52 stand still at the end
])
def test_eth_training_goal_counts_per_rule(eth_scene, rule, counts):
    config = Config(goal_stop_rule=rule)
    ids = train_split(eth_scene, config.num_train).train_ids
    goals = true_goals(eth_scene, ids, config.goal_heading_steps, config.goal_stop_rule)
    assert np.bincount(goals[goals >= 0], minlength=eth_scene.num_goals).tolist() == counts
    assert pairs_by_goal(eth_scene, config, ids).num_peds.tolist() == counts
    if rule == "exclude":
        assert sorted(ids[goals < 0].tolist()) == [51, 52]
