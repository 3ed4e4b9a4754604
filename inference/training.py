"""From a scene to a fitted interaction model: split, pairs by true goal, MAP fit."""

from __future__ import annotations

from typing import NamedTuple

from crowdgp.config import Config
from crowdgp.inference.map_fit import InteractionFit, fit_map
from crowdgp.models.features import GoalData, Split, pairs_by_goal, train_split
from crowdgp.scene import Scene


class Trained(NamedTuple):
    """A fitted model with the split and the training data it came from."""

    fit: InteractionFit
    split: Split
    goal_data: GoalData


def train(scene: Scene, config: Config) -> Trained:
    """Train on the first ``config.num_train`` pedestrians (the paper's protocol)."""
    split = train_split(scene, config.num_train)
    goal_data = pairs_by_goal(scene, config, split.train_ids)
    return Trained(fit_map(goal_data, config), split, goal_data)
