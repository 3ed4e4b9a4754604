"""Choices made on the training pedestrians only: cross-validation folds split by time.

The training pedestrians (in order of first appearance) are cut into ``k`` contiguous folds, so a
held-out fold is a stretch of the video its model never saw. For each option (here the GP mean
function) a model is fitted on the other folds and scored on the held-out one by:

- goal inference (eq. 5): accuracy and mean log P(true goal) after 1..10 observed steps;
- the held-out pairs' log predictive density under their true goal's GP conditioned on the
  fitted training pairs (nats per pair, both axes).

The test part of the scene is never touched here.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from crowdgp.config import Config
from crowdgp.inference.map_fit import fit_map
from crowdgp.models.features import all_grids, pairs_by_goal, train_split, training_pairs, true_goals
from crowdgp.models.gp import Hyper, collapsed_noise, condition, predict
from crowdgp.scene import Scene
from crowdgp.analysis.goal_accuracy import goal_accuracy


class FoldScore(NamedTuple):
    option: str
    fold: int
    num_heldout: int
    goal_accuracy: float
    goal_log_score: float
    pair_log_density: float


def heldout_pair_log_density(fit, scene, ped_ids, config, grids) -> float:
    """Mean log N(v | GP_g conditioned on training pairs) per held-out pair, g = true goal."""
    goals = true_goals(scene, ped_ids, config.goal_heading_steps, config.goal_stop_rule)
    total, count = 0.0, 0
    for g in range(scene.num_goals):
        ids = np.asarray(ped_ids)[goals == g]
        if len(ids) == 0:
            continue
        pairs = training_pairs(scene, ids, config, grids)
        if len(pairs.velocities) == 0:
            continue
        for a in range(2):
            h = Hyper(*jax.tree.map(lambda x: jnp.asarray(x)[g, a], tuple(fit.hyper)))
            tr = jax.tree.map(lambda x: x[g, a], fit.data)
            post = condition(h, tr.inputs, tr.mean, collapsed_noise(h, tr), tr.mask, config.jitter)
            mean, var = predict(post, jnp.asarray(pairs.grids))
            var = np.asarray(var) + float(h.sigma_n) ** 2
            r = pairs.velocities[:, a] - np.asarray(mean)
            total += float(np.sum(-0.5 * (np.log(2 * np.pi * var) + r**2 / var)))
        count += len(pairs.velocities)
    return total / max(count, 1)


def cross_validate(scene: Scene, config: Config, options: dict[str, Config], num_folds: int = 5) -> list[FoldScore]:
    """Score each option (a config) on ``num_folds`` time-ordered folds of the training pedestrians."""
    split = train_split(scene, config.num_train)
    grids = all_grids(scene, config)
    folds = np.array_split(split.train_ids, num_folds)
    scores = []
    for name, cfg in options.items():
        for k, held in enumerate(folds):
            fit_ids = np.concatenate([f for j, f in enumerate(folds) if j != k])
            fit = fit_map(pairs_by_goal(scene, cfg, fit_ids), cfg)
            acc = goal_accuracy(fit, scene, held, cfg, grids=grids)
            w = acc.valid.sum(0)
            scores.append(FoldScore(
                name, k, len(held),
                float(np.nansum(acc.accuracy * w) / w.sum()),
                float(np.nansum(acc.log_score * w) / w.sum()),
                heldout_pair_log_density(fit, scene, held, cfg, grids),
            ))
    return scores


def summarise(scores: list[FoldScore]) -> dict[str, dict[str, float]]:
    out = {}
    for name in dict.fromkeys(s.option for s in scores):
        mine = [s for s in scores if s.option == name]
        w = np.array([s.num_heldout for s in mine], float)
        out[name] = {
            metric: float(np.average([getattr(s, metric) for s in mine], weights=w))
            for metric in ("goal_accuracy", "goal_log_score", "pair_log_density")
        }
    return out
