"""The paper's method behind the predictor interface: ``ours``, its ablation ``ours_frozen``, the
form before the fold choice ``ours_untuned``, and its three weak-prior twins: the MAP ``ours_map``,
the Laplace approximation ``ours_laplace`` and full Bayes ``ours_nuts``.

``ours``: goal inference (eq. 5) and the joint Monte Carlo rollout with mean grids (Algorithm 1),
fitted with the options :func:`ours_config` sets for what the paper leaves open (lengthscale
bounds, the true goal of a training pedestrian who stops), chosen on the training folds
(``crowdgp sensitivity``). ``ours_frozen``: the same fit with every agent's grid frozen at
``O_t`` (no coupling between agents). ``ours_untuned``: the same model fitted with the config's
shared ``lengthscale_bounds`` and ``goal_stop_rule`` (the form before the choice, on the same
data and goal rule as ``ours_nuts``, whose full-Bayes counterpart it is). The point prediction is
the sample mean over the ``S`` Monte Carlo samples.

MAP vs full Bayes, unconfounded: ``ours_untuned`` is type-II ML (flat priors, the paper);
``ours_map`` is the mode under the weak priors of :mod:`crowdgp.models.interaction` (the prior's
own effect); ``ours_laplace`` the Gaussian around the unconstrained mode reached from it
(:mod:`crowdgp.inference.laplace_fit`) and ``ours_nuts`` the posterior itself (the effect of
integrating over it). All four are fitted on the same pedestrians, goals and options.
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
from crowdgp.inference.rollout import simulate_exact
from crowdgp.inference.training import train
from crowdgp.models.features import Split
from crowdgp.numerics import require_x64
from crowdgp.scene import Scene


#: the table names of the paper's model and of its frozen-grid ablation (the same fit)
PAPER_METHOD, FROZEN_METHOD = "ours", "ours_frozen"
#: the paper's model with the shared options (before the fold choice)
UNTUNED_METHOD = "ours_untuned"
#: its weak-prior twins: MAP, Laplace, NUTS
MAP_METHOD, LAPLACE_METHOD, NUTS_METHOD = "ours_map", "ours_laplace", "ours_nuts"


def ours_config(config: Config) -> Config:
    """The config of ``ours``'s fit: ``config`` with ``ours_lengthscale_bounds`` and
    ``ours_goal_stop_rule`` as its ``lengthscale_bounds`` and ``goal_stop_rule``."""
    return config.replace(lengthscale_bounds=config.ours_lengthscale_bounds,
                          goal_stop_rule=config.ours_goal_stop_rule)


class OursPredictor:
    """Vemula et al. (2017) with MAP hyperparameters (or any ``(K, G, 2)`` hyperparameter draws).

    Args:
        fit: the fitted interaction model.
        config: grid, sampling and conditioning options.
        grid_mode: ``"mean"`` (Algorithm 1), ``"per_sample"`` or ``"frozen"``.
        name: the method's name in tables.
        hyper_draws: optional hyperparameters with a leading draw axis (full Bayes); default the
            MAP point of ``fit`` (one draw).
        neighbours: the rollout's first neighbour-table capacity (``None``: sized from the
            crowd, :func:`~crowdgp.inference.rollout.initial_capacity`, and at least what the
            last rollout of the same padded size needed; ``0``: grids over all pairs). The
            samples do not depend on it.
    """

    horizon_independent = True  # the first H steps of a rollout do not depend on the horizon

    def __init__(self, fit: InteractionFit, config: Config, *, grid_mode: str = "mean",
                 name: str = PAPER_METHOD, hyper_draws=None, neighbours: int | None = None):
        require_x64()
        self.neighbours = neighbours
        self._slots: dict[int, int] = {}  # padded size -> the table the last rollout needed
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
        out = simulate_exact(
            self.hyper, slim, key, self.train,
            horizon=horizon, num_samples=c.num_samples, grid_mode=self.grid_mode,
            grid_size=c.grid_size, window_px=c.window_px, jitter=c.jitter, min_pairs=c.min_pairs_for_goal,
            neighbours=self.neighbours, memory=self._slots,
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
    return fit if fit is not None else train(scene, ours_config(config)).fit


#: Table I of Vemula et al. 2017 (pixels, the ``paper`` protocol, H = 1, 2, 5, 10, 20)
TABLE_I_OURS = {"ade": (4.42, 6.14, 12.09, 21.52, 34.63), "fde": (4.42, 7.78, 19.77, 36.25, 54.2)}


@register(PAPER_METHOD, reads="fit", sampled=True, cost=3, published=TABLE_I_OURS, paper_model=True)
def build_ours(scene: Scene, split: Split, config: Config, *, fit: InteractionFit | None = None) -> OursPredictor:
    """The paper's method; fits the model (:func:`ours_config`) on the config's first pedestrians
    if ``fit`` is not given."""
    return OursPredictor(_fit_for(scene, config, fit), config, grid_mode="mean", name=PAPER_METHOD)


@register(FROZEN_METHOD, reads="fit", cost=2)
def build_ours_frozen(scene: Scene, split: Split, config: Config, *, fit: InteractionFit | None = None) -> OursPredictor:
    """Ablation: every agent's grid frozen at O_t (no interaction during the rollout)."""
    return OursPredictor(_fit_for(scene, config, fit), config, grid_mode="frozen", name=FROZEN_METHOD)


@register(UNTUNED_METHOD, sampled=True, cost=3)
def build_ours_untuned(scene: Scene, split: Split, config: Config) -> OursPredictor:
    """The paper's method fitted with the config's shared ``lengthscale_bounds`` and
    ``goal_stop_rule`` (module docstring), on the config's first pedestrians."""
    return OursPredictor(train(scene, config).fit, config, grid_mode="mean", name=UNTUNED_METHOD)


@register(MAP_METHOD, sampled=True, cost=3, bayes_twin_of=UNTUNED_METHOD)
def build_ours_map(scene: Scene, split: Split, config: Config) -> OursPredictor:
    """``ours_untuned``'s model at the mode of the weak-prior posterior (``config.prior="weak"``)."""
    return OursPredictor(train(scene, config.replace(prior="weak")).fit, config, grid_mode="mean",
                         name=MAP_METHOD)


@register(LAPLACE_METHOD, sampled=True, cost=4, bayes_twin_of=UNTUNED_METHOD)
def build_ours_laplace(scene: Scene, split: Split, config: Config, *, num_draws: int | None = None) -> OursPredictor:
    """``ours_untuned``'s model with hyperparameters drawn from the Laplace approximation at the
    weak-prior mode (:func:`crowdgp.inference.laplace_fit.run_laplace_fit`): Monte Carlo sample
    ``s`` uses draw ``s`` (``K = S``, or ``num_draws`` / ``config.nuts_predict_draws``), as
    ``ours_nuts`` does with its posterior draws."""
    from crowdgp.inference.laplace_fit import run_laplace_fit
    from crowdgp.inference.nuts_fit import hyper_draws

    k = num_draws or config.nuts_predict_draws or config.num_samples
    lf = run_laplace_fit(scene, config, num_draws=k, groups=False)
    return OursPredictor(lf.fit, config, grid_mode="mean", name=LAPLACE_METHOD,
                         hyper_draws=hyper_draws(lf.posterior))


@register(NUTS_METHOD, reads="posterior", sampled=True, cost=5, bayes_twin_of=UNTUNED_METHOD)
def build_ours_nuts(scene: Scene, split: Split, config: Config, *, posterior=None,
                    fit: InteractionFit | None = None, num_draws: int | None = None):
    """Full-Bayes ``ours``: Monte Carlo sample ``s`` uses posterior draw ``s`` (``K = S`` draws).

    Args:
        posterior: a posterior file path (:mod:`crowdgp.inference.posterior_file`), its ``DataTree``, or a
            :class:`NutsFit`; ``None`` samples one now with the defaults (slow: minutes).
        fit: ignored; the training data for "own+train" conditioning comes from the posterior
            file.
        num_draws: ``K``; default ``min(config.num_samples, chains x draws)`` (one draw per
            trajectory sample; with fewer draws than samples, sample ``s`` uses draw ``s mod K``).
    """
    import xarray as xr

    from crowdgp.inference.nuts_fit import NutsFit, hyper_draws, median_fit, run_nuts_fit

    del fit
    if posterior is None:
        posterior = run_nuts_fit(scene, config, progress=False)
    if isinstance(posterior, NutsFit):
        tree, point = posterior.posterior, posterior.fit
    else:
        if not isinstance(posterior, xr.DataTree):
            from crowdgp.fileformat import check_data_hash
            from crowdgp.inference.posterior_file import load_posterior

            loaded = load_posterior(posterior)
            check_data_hash(posterior, loaded.data_hash, scene.data_hash)
            posterior = loaded.tree
        tree, point = posterior, median_fit(posterior, jitter=config.jitter)
    total = tree["posterior"].sizes["chain"] * tree["posterior"].sizes["draw"]
    draws = hyper_draws(tree, min(num_draws or config.nuts_predict_draws or config.num_samples, total))
    return OursPredictor(point, config, grid_mode="mean", name=NUTS_METHOD, hyper_draws=draws)
