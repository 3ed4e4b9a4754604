"""crowdgp's own method behind the predictor interface: ``crowdgp``.

Fit on the split's training pedestrians (neighbours counted among them too, frames before the
test part), then goal inference and the joint rollout of :mod:`crowdgp.inference.residual_rollout`.
The point prediction is the sample mean over ``config.num_samples`` samples.
"""

from __future__ import annotations

import numpy as np

from crowdgp.config import Config
from crowdgp.inference.crowd import Crowd
from crowdgp.inference.predictors import Prediction, register
from crowdgp.inference.residual_fit import ResidualFit, fit_on
from crowdgp.inference.residual_rollout import residual_features, simulate_residual
from crowdgp.models.features import Split
from crowdgp.models.residual_model import ResidualOptions
from crowdgp.scene import Scene


class ResidualPredictor:
    """The heading-frame residual GP (MAP) with joint Monte Carlo rollouts.

    Args:
        fit: the fitted model (its options inside). config: grid size, window, samples.
        name: the method's name in tables.
    """

    horizon_independent = True  # the first H steps of a rollout do not depend on H

    def __init__(self, fit: ResidualFit, config: Config, *, name: str = "crowdgp"):
        self.fit = fit
        self.config = config
        self.name = name

    def rollout(self, crowd: Crowd, horizon: int, key):
        feats = residual_features(crowd, self.fit.opts)
        out = simulate_residual(
            self.fit.predictor, feats, key, horizon=horizon, num_samples=self.config.num_samples,
            opts=self.fit.opts, grid_size=self.config.grid_size, window_px=self.config.window_px,
        )
        return feats, out

    def predict(self, crowd: Crowd, horizon: int, key) -> Prediction:
        feats, out = self.rollout(crowd, horizon, key)
        n = feats.num_agents
        samples = np.asarray(out.samples)[:, :, :n]
        return Prediction(samples.mean(axis=0), samples, np.asarray(out.goal_posterior)[:n])


@register("crowdgp")
def build(scene: Scene, split: Split, config: Config, *, opts: ResidualOptions | None = None,
          fit: ResidualFit | None = None) -> ResidualPredictor:
    """Fit on ``split.train_ids`` (frames before ``split.test_start_frame``) unless ``fit`` given."""
    opts = ResidualOptions() if opts is None else opts
    if fit is None:
        fit = fit_on(scene, split.train_ids, split.train_ids, opts, config, split.test_start_frame)
    return ResidualPredictor(fit, config)
