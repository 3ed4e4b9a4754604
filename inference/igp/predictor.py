"""The IGP baseline as a :class:`~crowdgp.inference.predictors.Predictor` (table name ``"igp"``).

Built from the training pedestrians (:mod:`crowdgp.inference.igp.fit`: type-II ML
hyperparameters, goal rule chosen on the training set); predicts with
:func:`crowdgp.models.igp.model.igp_predict` from each agent's observed prefix in the
:class:`~crowdgp.inference.crowd.Crowd` only.

Shapes are padded to buckets so the jitted core compiles once per bucket, not once per call:
agents to the next power of two (at least 4), history columns to the next power of two (at least
64: masked history columns are exact no-ops, and a 65 x 65 factorisation costs less than another
compilation, 2-10 s on the 2-core machine), the horizon to the next power of two (at least 8; the
steps beyond ``H`` are sampled but left out of psi and of the output, which is exact: the first
``H`` steps of a GP sample over more steps are a sample over ``H`` steps). The weights depend on
``H`` (psi sums over ``t+1..t+H``), so ``horizon_independent`` is ``False``;
:meth:`IGPPredictor.predict_horizons` predicts every horizon of an evaluation in one compiled
call (:func:`~crowdgp.models.igp.model.igp_predict_horizons`: the same numbers as one call per ``H``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import numpy as np
from crowdgp.inference.crowd import Crowd
from crowdgp.inference.igp.fit import FitResult, GoalChoice, fit_hyperparams, goal_study
from crowdgp.inference.predictors import Prediction, register
from crowdgp.models.features import Split
from crowdgp.models.igp.model import GoalSpec, IGPHyperparams, igp_predict_horizons
from numpy.typing import NDArray

from crowdgp.config import Config
from crowdgp.scene import Scene

MIN_AGENTS_PAD = 4
MIN_HISTORY_PAD = 64
MIN_HORIZON_PAD = 8


def bucket(n: int, minimum: int) -> int:
    """The smallest power of two ``>= max(n, minimum)``."""
    n = max(int(n), minimum)
    return 1 << (n - 1).bit_length()


class IGPPrediction(NamedTuple):
    """An IGP prediction with its diagnostics (unpadded).

    Attributes:
        prediction: what :meth:`IGPPredictor.predict` returns (``mean_px`` the configured point,
            ``samples_px`` ``(K, H, N, 2)`` resampled by weight).
        map_px, weighted_mean_px, gp_mean_px: ``(H, N, 2)`` the three point predictions (highest
            weight sample, weighted mean, independent GP means), px.
        log_weights: ``(K,)`` normalised log importance weights of the joint samples.
        ess: their effective sample size ``1 / sum w^2`` (1..K; small means degenerate weights).
        goals_px: ``(N, 2)`` goal observation of each agent; arrival_steps ``(N,)`` steps after t;
            goal_valid ``(N,)`` (False: standing agent, no goal observation).
    """

    prediction: Prediction
    map_px: NDArray[np.float64]
    weighted_mean_px: NDArray[np.float64]
    gp_mean_px: NDArray[np.float64]
    log_weights: NDArray[np.float64]
    ess: float
    goals_px: NDArray[np.float64]
    arrival_steps: NDArray[np.float64]
    goal_valid: NDArray[np.bool_]


@dataclasses.dataclass(frozen=True, eq=False)
class IGPPredictor:
    """IGP with fitted hyperparameters and goal rule.

    Attributes:
        hyper: the GP hyperparameters. goal: the goal rule. config: alpha, h, K, heading steps,
        the point (``config.igp_*``). fit / goal_choice: how they were obtained (``None`` when
        given by hand).
    """

    hyper: IGPHyperparams
    goal: GoalSpec
    config: Config
    fit: FitResult | None = None
    goal_choice: GoalChoice | None = None
    name: str = "igp"
    horizon_independent: bool = False

    def predict(self, crowd: Crowd, horizon: int, key) -> Prediction:
        """Forecast ``horizon`` steps of every agent of ``crowd`` (px); see :meth:`predict_detailed`."""
        return self.predict_detailed(crowd, horizon, key).prediction

    def predict_detailed(self, crowd: Crowd, horizon: int, key) -> IGPPrediction:
        """The prediction and its diagnostics (weights, ESS, goals).

        Args:
            crowd: the observed crowd at frame t (histories right-aligned, NaN where unobserved).
            horizon: ``H >= 1`` steps.
            key: a JAX PRNG key (or an int seed); the same key gives the same output.
        """
        return self.predict_horizons_detailed(crowd, (horizon,), key)[0]

    def predict_horizons(self, crowd: Crowd, horizons, key) -> dict[int, Prediction]:
        """``{H: predict(crowd, H, key)}`` for every ``H`` of ``horizons``, in one compiled call."""
        out = self.predict_horizons_detailed(crowd, tuple(horizons), key)
        return {int(hz): o.prediction for hz, o in zip(horizons, out)}

    def predict_horizons_detailed(self, crowd: Crowd, horizons, key) -> list[IGPPrediction]:
        """:meth:`predict_detailed` for each of ``horizons`` (the same key), one compiled call."""
        horizons = tuple(horizons)
        for horizon in horizons:
            if int(horizon) != horizon or horizon < 1:
                raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        horizons = tuple(int(hz) for hz in horizons)
        if isinstance(key, (int, np.integer)):
            key = jax.random.PRNGKey(int(key))
        n, t_len = crowd.observed.shape
        n_pad = bucket(n, MIN_AGENTS_PAD)
        t_pad = bucket(t_len, MIN_HISTORY_PAD)
        observed = np.asarray(crowd.observed, dtype=bool) & np.isfinite(crowd.history_px).all(-1)
        if not observed[:, -1].all():
            raise ValueError("every agent of a crowd must be observed at the prediction frame")
        history = np.zeros((n_pad, t_pad, 2))
        obs = np.zeros((n_pad, t_pad), dtype=bool)
        history[:n, t_pad - t_len :] = np.where(observed[..., None], crowd.history_px, 0.0)
        obs[:n, t_pad - t_len :] = observed
        agent_mask = np.arange(n_pad) < n
        known_goal = np.zeros((n_pad, 2))
        has_known = np.zeros(n_pad, dtype=bool)
        if crowd.robot is not None:
            known_goal[crowd.robot] = crowd.destinations_px[crowd.robot_goal]
            has_known[crowd.robot] = True
        cfg = self.config
        results = igp_predict_horizons(
            history, obs, agent_mask, known_goal, has_known,
            self.hyper,
            self.goal,
            np.float64(cfg.igp_alpha),
            np.float64(cfg.igp_h_px),
            key,
            num_samples=cfg.igp_samples,
            horizons=horizons,
            heading_steps=cfg.igp_heading_steps,
            min_horizon_pad=MIN_HORIZON_PAD,
        )
        results = jax.device_get(results)  # one transfer for every horizon
        preds = []
        for horizon, out in zip(horizons, results):
            cut = (slice(None, horizon), slice(None, n))
            map_px = np.asarray(out.map_px[cut])
            wmean = np.asarray(out.weighted_mean_px[cut])
            point = map_px if cfg.igp_point == "map" else wmean
            samples = np.asarray(out.resampled_px[:, :horizon, :n])
            preds.append(IGPPrediction(
                prediction=Prediction(mean_px=point, samples_px=samples),
                map_px=map_px,
                weighted_mean_px=wmean,
                gp_mean_px=np.asarray(out.gp_mean_px[cut]),
                log_weights=np.asarray(out.log_weights),
                ess=float(out.ess),
                goals_px=np.asarray(out.goals.position[:n]),
                arrival_steps=np.asarray(out.goals.arrival[:n]),
                goal_valid=np.asarray(out.goals.valid[:n]),
            ))
        return preds


#: Table I of Vemula et al. 2017 (pixels, the ``paper`` protocol, H = 1, 2, 5, 10, 20)
TABLE_I_IGP = {"ade": (3.42, 5.66, 15.75, 21.59, 41.51), "fde": (3.42, 7.12, 23.18, 38.75, 67.41)}


@register("igp", cost=4, published=TABLE_I_IGP)
def build_igp(scene: Scene, split: Split, config: Config) -> IGPPredictor:
    """IGP fitted on the training pedestrians ``split.train_ids`` (hyperparameters by type-II ML,
    the goal rule by training-set error; see :mod:`crowdgp.inference.igp.fit`)."""
    fit = fit_hyperparams(scene, split.train_ids)
    choice = goal_study(scene, split.train_ids, fit.hyper, config)
    return IGPPredictor(fit.hyper, choice.spec, config, fit=fit, goal_choice=choice)
