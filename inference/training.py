"""From a scene to a fitted interaction model: split, pairs by true goal, MAP fit.

Guards around the fit (numerical edge cases):

- no training pairs for a goal: :class:`~crowdgp.errors.DataError` from
  :func:`~crowdgp.models.features.pairs_by_goal` (raise ``num_train`` or drop the destination);
- a goal with a single training pedestrian: fitted (the GP is finite: measured down to one pair,
  the hyperparameters then sit at their bounds), with a :class:`~crowdgp.errors.CrowdGPWarning`;
- a training step beyond what the bounds can model (``|v| > sigma_f_bounds[1]`` px/step, or a mean
  beyond the optimiser's +-1e3): :class:`DataError` naming pedestrian and frame, before fitting;
- a fit with any non-finite hyperparameter or log marginal likelihood:
  :class:`~crowdgp.errors.CrowdGPError` naming the goal and axis (never a NaN model);
- float32 JAX: refused by :func:`crowdgp.numerics.require_x64` before anything is computed.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
from crowdgp.inference.map_fit import AXES, InteractionFit, fit_map
from crowdgp.models.features import GoalData, Split, pairs_by_goal, train_split

from crowdgp.config import Config
from crowdgp.errors import CrowdGPError, CrowdGPWarning, DataError
from crowdgp.numerics import require_x64
from crowdgp.scene import Scene

#: the optimiser's bound on the constant mean, px/step (see ``map_fit._bounds``)
MEAN_BOUND = 1e3


class Trained(NamedTuple):
    """A fitted model with the split and the training data it came from."""

    fit: InteractionFit
    split: Split
    goal_data: GoalData


def check_goal_data(goal_data: GoalData, config: Config, source=None) -> None:
    """Refuse training data the model cannot fit; warn where a goal rests on one pedestrian.

    Args:
        goal_data: pairs by goal. config: the bounds. source: the ``obsmat.txt`` named in errors.

    Raises:
        DataError: non-finite pairs, or a step larger than the bounds allow.
    """
    limit = min(config.sigma_f_bounds[1], MEAN_BOUND)
    for g, pairs in enumerate(goal_data.pairs):
        v, x = np.asarray(pairs.velocities), np.asarray(pairs.grids)
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(x))):
            raise DataError(source, f"goal {g}: non-finite training pairs")
        big = np.flatnonzero(np.max(np.abs(v), axis=1) > limit) if len(v) else []
        if len(big):
            k = int(big[0])
            raise DataError(
                source,
                f"goal {g}: pedestrian {int(pairs.ped_ids[k])} steps {v[k].tolist()} px at frame "
                f"{int(pairs.frames[k])}, beyond the {limit:g} px/step the fit can model "
                "(sigma_f_bounds and the mean's bound): check the coordinates and H.txt",
            )
        if goal_data.num_peds[g] < 2:
            warnings.warn(
                f"goal {g} has {int(goal_data.num_peds[g])} training pedestrian(s) "
                f"({len(v)} pairs): its GP rests on one track; raise num_train for more",
                CrowdGPWarning,
                stacklevel=3,
            )


def check_fit(fit: InteractionFit) -> None:
    """Every hyperparameter and log marginal likelihood finite, the scales positive.

    Raises:
        CrowdGPError: naming the first goal and axis that is not.
    """
    h = fit.hyper
    parts = {
        "sigma_f": np.asarray(h.sigma_f), "sigma_n": np.asarray(h.sigma_n),
        "mean": np.asarray(h.mean), "log_marginal": np.asarray(fit.log_marginal),
        "lengthscale": np.asarray(h.lengthscale).min(axis=-1),
    }
    for name, values in parts.items():
        ok = np.isfinite(values) & ((values > 0) if name in ("sigma_f", "sigma_n", "lengthscale") else True)
        if not np.all(ok):
            g, a = map(int, np.argwhere(~ok)[0])
            raise CrowdGPError(
                f"the fit of goal {g}, axis {AXES[a]} gave {name} = {float(values[g, a])!r}: not a usable "
                "model (raise config.jitter, or check the training data of that goal)"
            )


def fit_pedestrians(
    scene: Scene, config: Config, train_ids: np.ndarray, *, threads: int | None = None
) -> tuple[InteractionFit, GoalData]:
    """MAP fit of the 2G GPs on the pairs of the given pedestrians, checked before and after.

    Args:
        scene: the scene. config: model options. train_ids: ``(n,)`` ids of the training
            pedestrians (any subset of the scene: the paper's first ``num_train``, or a time fold's
            training pool, :mod:`crowdgp.analysis.benchmark_training`).
        threads: L-BFGS-B runs at once (:func:`~crowdgp.inference.map_fit.fit_map`; default the
            CPU count; the fit does not depend on it).

    Returns:
        the fit and the pairs by true goal it was fitted on.

    Raises:
        CrowdGPError: JAX in float32 mode, or a non-finite fit (:func:`check_fit`).
        DataError: a goal without training pairs, or unusable pairs (:func:`check_goal_data`).
    """
    require_x64()
    goal_data = pairs_by_goal(scene, config, np.asarray(train_ids))
    check_goal_data(goal_data, config, scene.source / "obsmat.txt")
    fit = fit_map(goal_data, config, threads=threads)
    check_fit(fit)
    return fit, goal_data


def train(scene: Scene, config: Config) -> Trained:
    """Train on the first ``config.num_train`` pedestrians (the paper's protocol).

    Raises:
        CrowdGPError: JAX in float32 mode, or a non-finite fit (:func:`check_fit`).
        DataError: an unusable split or training data (:func:`check_goal_data`).
    """
    require_x64()
    split = train_split(scene, config.num_train)
    fit, goal_data = fit_pedestrians(scene, config, split.train_ids)
    return Trained(fit, split, goal_data)
