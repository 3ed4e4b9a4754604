"""The paper's method behind the predictor interface: ``ours`` and the ablation ``ours_frozen``.

``ours``: goal inference (eq. 5) and the joint Monte Carlo rollout with mean grids (Algorithm 1).
``ours_frozen``: the same with every agent's grid frozen at ``O_t`` (no coupling between agents).
The point prediction is the sample mean over the ``S`` Monte Carlo samples.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from crowdgp.config import Config
from crowdgp.inference.crowd import Crowd
from crowdgp.inference.features import crowd_features
from crowdgp.inference.map_fit import InteractionFit
from crowdgp.inference.predictors import Prediction, register
from crowdgp.inference.rollout import simulate
from crowdgp.inference.training import train
from crowdgp.models.features import Split
from crowdgp.numerics import require_x64
from crowdgp.scene import Scene


class OursPredictor:
    """Vemula et al. (2017) with MAP hyperparameters (or any ``(K, G, 2)`` hyperparameter draws).

    Args:
        fit: the fitted interaction model.
        config: grid, sampling and conditioning options.
        grid_mode: ``"mean"`` (Algorithm 1), ``"per_sample"`` or ``"frozen"``.
        name: the method's name in tables.
        hyper_draws: optional hyperparameters with a leading draw axis (full Bayes); default the
            MAP point of ``fit`` (one draw).
    """

    horizon_independent = True  # the first H steps of a rollout do not depend on the horizon

    def __init__(self, fit: InteractionFit, config: Config, *, grid_mode: str = "mean",
                 name: str = "ours", hyper_draws=None):
        require_x64()
        self.fit = fit
        self.config = config
        self.grid_mode = grid_mode
        self.name = name
        self.hyper = hyper_draws if hyper_draws is not None else jax.tree.map(lambda a: jnp.asarray(a)[None], fit.hyper)
        self.train = fit.data if config.conditioning == "own+train" else None

    def rollout(self, crowd: Crowd, horizon: int, key):
        c = self.config
        feats = crowd_features(crowd, c.grid_size, c.window_px, max_pairs=c.max_pairs)
        # the simulator reads the collapsed pairs only: the raw ones stay out of its signature
        slim = feats._replace(pair_grids=None, pair_velocities=None, pair_mask=None)
        out = simulate(
            self.hyper, slim, key, self.train,
            horizon=horizon, num_samples=c.num_samples, grid_mode=self.grid_mode,
            grid_size=c.grid_size, window_px=c.window_px, jitter=c.jitter, min_pairs=c.min_pairs_for_goal,
        )
        return feats, out

    def predict(self, crowd: Crowd, horizon: int, key) -> Prediction:
        feats, out = self.rollout(crowd, horizon, key)
        n = feats.num_agents
        samples = np.asarray(out.samples)[:, :, :n]
        return Prediction(
            mean_px=samples.mean(axis=0),
            samples_px=samples,
            goal_posterior=np.asarray(out.goal_posterior).mean(axis=0)[:n],
        )


def _fit_for(scene: Scene, config: Config, fit: InteractionFit | None) -> InteractionFit:
    return fit if fit is not None else train(scene, config).fit


@register("ours")
def build_ours(scene: Scene, split: Split, config: Config, *, fit: InteractionFit | None = None) -> OursPredictor:
    """The paper's method; fits the model on ``split`` (the config's first pedestrians) if not given."""
    return OursPredictor(_fit_for(scene, config, fit), config, grid_mode="mean", name="ours")


@register("ours_frozen")
def build_ours_frozen(scene: Scene, split: Split, config: Config, *, fit: InteractionFit | None = None) -> OursPredictor:
    """Ablation: every agent's grid frozen at O_t (no interaction during the rollout)."""
    return OursPredictor(_fit_for(scene, config, fit), config, grid_mode="frozen", name="ours_frozen")
