"""crowdgp's own method behind the predictor interface: ``crowdgp``.

Fit on the split's training pedestrians (neighbours counted among them too, frames before the
test part): the motion prior (:mod:`crowdgp.inference.motion_gp.prior_fit`) and, when the GP
correction is on (``opts.gp_gain > 0``) or the GP-only dynamics are asked for
(``opts.motion=False``), the heading-frame residual GP (:mod:`crowdgp.inference.motion_gp.correction_fit`).
Then goal inference and the joint rollout of :mod:`crowdgp.inference.motion_gp.rollout`. The
point prediction is the sample mean over ``config.num_samples`` samples.
"""

from __future__ import annotations

import numpy as np

from crowdgp.config import Config
from crowdgp.inference.crowd import Crowd
from crowdgp.inference.predictors import Prediction, register
from crowdgp.inference.motion_gp.correction_fit import ResidualFit, fit_on
from crowdgp.inference.motion_gp.prior_fit import MotionFit, fit_motion, motion_windows
from crowdgp.inference.motion_gp.rollout import (
    initial_capacity,
    motion_features,
    residual_features,
    simulate_motion,
    simulate_motion_draws,
    simulate_residual,
)
from crowdgp.models.features import Split
from crowdgp.models.motion_gp.options import MotionGPOptions
from crowdgp.models.motion_gp.prior import MotionParams
from crowdgp.models.neighbours import run_complete
from crowdgp.scene import Scene

#: stride of the motion prior's training windows (every 2nd step: overlapping windows carry
#: little new information and the fit's cost is linear in their number)
MOTION_WINDOW_STRIDE = 2


#: the table names of the MAP fit and of the motion prior's full-Bayes twin
MAP_METHOD, NUTS_METHOD = "crowdgp", "crowdgp_nuts"


class MotionGPPredictor:
    """crowdgp with joint Monte Carlo rollouts (MAP, or full Bayes with ``motion_draws``).

    Args:
        fit: the residual GP (``None`` allowed when ``opts.motion`` and ``opts.gp_gain == 0``).
        config: grid size, window, samples. motion: the motion prior (needed when
        ``opts.motion``). opts: model options (default: ``fit.opts``). name: the method's name.
        motion_draws: posterior draws of the motion prior (leading axis ``(K,)``,
            :func:`crowdgp.inference.motion_gp.prior_nuts.posterior_draws`); the rollout then
            gives each block of samples its own draw (:func:`simulate_motion_draws`), ``motion``
            stays the MAP the adjustment was computed at.
    """

    horizon_independent = True  # the first H steps of a rollout do not depend on H

    def __init__(self, fit: ResidualFit | None, config: Config, *, motion: MotionFit | None = None,
                 opts: MotionGPOptions | None = None, name: str = MAP_METHOD,
                 motion_draws: MotionParams | None = None):
        self.opts = opts if opts is not None else fit.opts
        if motion_draws is not None and not self.opts.motion:
            raise ValueError("MotionGPPredictor: motion_draws need opts.motion")
        if self.opts.motion and motion is None:
            raise ValueError("MotionGPPredictor: opts.motion needs a motion fit")
        if fit is None and (not self.opts.motion or self.opts.gp_gain > 0):
            raise ValueError("MotionGPPredictor: the GP fit is needed (motion off or gp_gain > 0)")
        self.fit = fit
        self.motion = motion
        self.config = config
        self.name = name
        self.motion_draws = motion_draws
        self._slots: dict[int, int] = {}  # padded size -> the neighbour table the last rollout needed

    def rollout(self, crowd: Crowd, horizon: int, key):
        feats = residual_features(crowd, self.opts)
        kw = dict(horizon=horizon, num_samples=self.config.num_samples, opts=self.opts,
                  grid_size=self.config.grid_size, window_px=self.config.window_px)
        if self.opts.motion:
            mfeats = motion_features(crowd, self.opts, feats.current.shape[0])
            gp = self.fit.predictor if (self.fit is not None and self.opts.gp_gain > 0) else None
            start = initial_capacity(feats, self.config.window_px) if gp is not None else 0
            if self.motion_draws is None:
                run = lambda c: simulate_motion(self.motion.params, gp, feats, mfeats, key, neighbours=c, **kw)  # noqa: E731
            else:
                run = lambda c: simulate_motion_draws(self.motion_draws, gp, feats, mfeats, key,  # noqa: E731
                                                      neighbours=c, **kw)
            out = run_complete(run, start, feats.current.shape[0], self._slots)
        else:
            out = simulate_residual(self.fit.predictor, feats, key, **kw)
        return feats, out

    def predict(self, crowd: Crowd, horizon: int, key) -> Prediction:
        feats, out = self.rollout(crowd, horizon, key)
        n = feats.num_agents
        samples = np.asarray(out.samples)[:, :, :n]
        return Prediction(samples.mean(axis=0), samples, np.asarray(out.goal_posterior)[:n])


def fit_motion_on(scene: Scene, ped_ids, opts: MotionGPOptions, config: Config,
                  frame_stop: int | None = None) -> MotionFit:
    """The motion prior's windows of ``ped_ids`` (horizon ``config.max_horizon``) and its MAP."""
    w = motion_windows_on(scene, ped_ids, opts, config, frame_stop)
    return fit_motion(w, use_speed=opts.motion_speed, use_pool=opts.motion_pool,
                      use_speed_noise=opts.motion_speed_noise)


@register(MAP_METHOD, sampled=True, cost=6)
def build(scene: Scene, split: Split, config: Config, *, opts: MotionGPOptions | None = None,
          fit: ResidualFit | None = None, motion: MotionFit | None = None) -> MotionGPPredictor:
    """Fit on ``split.train_ids`` (frames before ``split.test_start_frame``) unless fits are given."""
    opts = MotionGPOptions.from_config(config) if opts is None else opts
    needs_gp = not opts.motion or opts.gp_gain > 0
    if fit is None and needs_gp:
        fit = fit_on(scene, split.train_ids, split.train_ids, opts, config, split.test_start_frame)
    if motion is None and opts.motion:
        motion = fit_motion_on(scene, split.train_ids, opts, config, split.test_start_frame)
    return MotionGPPredictor(fit, config, motion=motion, opts=opts)


def motion_windows_on(scene: Scene, ped_ids, opts: MotionGPOptions, config: Config,
                      frame_stop: int | None = None):
    """The motion prior's training windows of ``ped_ids`` (what :func:`fit_motion_on` fits)."""
    return motion_windows(scene, ped_ids, history_steps=opts.history_steps,
                          velocity_window=opts.velocity_window, horizon=config.max_horizon,
                          stride=MOTION_WINDOW_STRIDE, frame_stop=frame_stop,
                          heading_frame=opts.heading_frame)


def motion_flags(opts: MotionGPOptions):
    """The motion model's site flags of ``opts``."""
    from crowdgp.inference.motion_gp.prior_nuts import MotionFlags

    return MotionFlags(opts.motion_speed, opts.motion_pool, opts.motion_speed_noise)


#: the composite-likelihood adjustment of ``crowdgp_nuts`` (:mod:`~crowdgp.inference.motion_gp.prior_nuts`)
MOTION_ADJUSTMENT = "magnitude"


def fit_motion_nuts_on(scene: Scene, ped_ids, opts: MotionGPOptions, config: Config,
                       frame_stop: int | None = None, *, motion: MotionFit | None = None,
                       adjustment: str = MOTION_ADJUSTMENT, progress: bool = False):
    """NUTS of the motion prior on ``ped_ids``' windows (:mod:`~crowdgp.inference.motion_gp.prior_nuts`),
    from their MAP ``motion`` (fitted here when ``None``); sampler settings from the config's
    ``nuts_chains``, ``nuts_warmup``, ``nuts_draws``, ``nuts_target_accept``, ``nuts_max_tree_depth``,
    ``nuts_seed``.

    Returns ``(motion, posterior)``: the MAP and the :class:`MotionPosterior`.
    """
    import jax

    from crowdgp.inference.motion_gp.prior_nuts import fit_motion_nuts

    w = motion_windows_on(scene, ped_ids, opts, config, frame_stop)
    flags = motion_flags(opts)
    if motion is None:
        motion = fit_motion(w, *flags)
    post = fit_motion_nuts(w, motion, key=jax.random.key(config.nuts_seed), flags=flags,
                           num_chains=config.nuts_chains, num_warmup=config.nuts_warmup,
                           num_samples=config.nuts_draws, target_accept=config.nuts_target_accept,
                           max_tree_depth=config.nuts_max_tree_depth, adjustment=adjustment,
                           progress=progress)
    return motion, post


@register(NUTS_METHOD, reads="motion_posterior", sampled=True, cost=8, bayes_twin_of=MAP_METHOD)
def build_nuts(scene: Scene, split: Split, config: Config, *, opts: MotionGPOptions | None = None,
               fit: ResidualFit | None = None, motion: MotionFit | None = None,
               motion_posterior=None) -> MotionGPPredictor:
    """crowdgp with the motion prior's NUTS posterior (GP correction at its MAP).

    Args:
        motion_posterior: a :class:`~crowdgp.inference.motion_gp.prior_nuts.MotionPosterior`, its
            ``DataTree`` or a file of :func:`~crowdgp.inference.motion_gp.prior_nuts.save_motion_posterior`;
            ``None`` samples one now with the config's ``nuts_*`` settings (minutes).
        The posterior predictive uses the draws of
        :func:`~crowdgp.inference.motion_gp.prior_nuts.prediction_draws`.
    """
    from crowdgp.inference.motion_gp.prior_nuts import (
        MotionPosterior,
        load_motion_posterior,
        prediction_draws,
    )

    base = build(scene, split, config, opts=opts, fit=fit, motion=motion)
    if motion_posterior is None:
        _, motion_posterior = fit_motion_nuts_on(scene, split.train_ids, base.opts, config,
                                                 split.test_start_frame, motion=base.motion)
    tree = motion_posterior.tree if isinstance(motion_posterior, MotionPosterior) else motion_posterior
    if not hasattr(tree, "children"):
        from crowdgp.fileformat import check_data_hash

        tree = load_motion_posterior(tree)
        check_data_hash(motion_posterior, tree.attrs.get("data_sha256"), scene.data_hash)
    return MotionGPPredictor(base.fit, config, motion=base.motion, opts=base.opts,
                             name=NUTS_METHOD, motion_draws=prediction_draws(tree, config))
