"""crowdgp's Python API: load a scene, fit the interaction model, read its DataTree, predict, score,
compare. The CLI's ``fit`` and ``predict`` call these functions; nothing in the core imports them.

The model is the paper's (Vemula et al. 2017): per goal and axis a GP from the occupancy grid to the
velocity (eqs. 3-4), goals inferred from the GPs (eq. 5), the crowd predicted jointly (Algorithm 1).

>>> from crowdgp import api                                     # doctest: +SKIP
>>> scene = api.load_scene()          # --data, $CROWDGP_DATA or the fetched ETH scene
>>> fit = api.fit(scene, inference="ml")    # the paper's type-II ML; "map": weak prior; "nuts"
>>> forecast = api.predict(fit, scene, frame=9000, horizon=12, seed=0)
>>> api.score(forecast, scene)["ade_m"]      # per agent, metres

Inference (``fit``):

- ``"ml"``: type-II maximum likelihood under flat priors (the paper; ``Config.prior = "flat"``);
- ``"map"``: the mode under the weak priors of :mod:`crowdgp.models.interaction`;
- ``"laplace"``: a Gaussian around the weak-prior mode in NumPyro's unconstrained space
  (:mod:`crowdgp.inference.laplace_fit`); its tree has a NUTS tree's layout, one chain of draws,
  and ``sample_stats`` ``lp`` / ``log_q`` for ``arviz_stats.loo_approximate_posterior``;
- ``"nuts"``: the posterior under the same weak priors (NumPyro NUTS, one sampler per GP); its
  :attr:`Fit.tree` is the complete ArviZ ``DataTree`` (:mod:`crowdgp.inference.nuts_fit`), so
  ``arviz_stats.loo(fit.tree)``, :func:`compare` and every ArviZ plot work on it.

A point fit's :attr:`Fit.tree` holds its hyperparameters as a one-draw ``posterior`` and its
per-pedestrian leave-one-out terms at that point (``log_likelihood``, plug-in: the point was fitted
on these data, so the sum is optimistic; :func:`elpd_plugin`). :func:`compare` ranks any of these
fits by ELPD (PSIS-LOO or leave-future-out) with paired standard errors.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import xarray as xr

from crowdgp.config import Config
from crowdgp.inference.posterior_groups import point_tree

INFERENCE = ("ml", "map", "laplace", "nuts")


class Fit(NamedTuple):
    """A fitted interaction model.

    Attributes:
        model: the point fit the predictors use (:class:`~crowdgp.inference.map_fit.InteractionFit`;
            for NUTS, at the posterior median).
        tree: an ArviZ ``DataTree`` (module docstring). config: the options it was fitted with.
        inference: ``"ml"``, ``"map"`` or ``"nuts"``. data_hash: the scene's SHA-256.
        goal_data: the training pairs by goal (:func:`crowdgp.models.features.pairs_by_goal`).
        seconds: wall time of the fit, s (compilation included).
    """

    model: object
    tree: xr.DataTree
    config: Config
    inference: str
    data_hash: str
    goal_data: object
    seconds: float


def load_scene(path: str | Path | None = None, *, config: Config | None = None):
    """The scene at ``path`` (an ewap folder), else ``$CROWDGP_DATA``, else what ``crowdgp data
    fetch`` downloaded (:func:`crowdgp.datapaths.locate_scene`)."""
    from crowdgp.datapaths import locate_scene
    from crowdgp.scene import read_scene

    config = config or Config()
    return read_scene(locate_scene(None if path is None else str(path)), seconds_per_step=config.seconds_per_step)


def fit(scene, *, inference: str = "ml", config: Config | None = None, seed: int | None = None,
        num_chains: int | None = None, num_warmup: int | None = None, num_samples: int | None = None,
        workers: int = 1, scheduler: str | None = None, progress: bool = False) -> Fit:
    """Fit the ``2G`` GPs on the first ``config.num_train`` pedestrians of ``scene``.

    Args:
        inference: ``"ml"``, ``"map"`` or ``"nuts"`` (module docstring); it sets ``config.prior``.
        config: every option (default ``Config()``); the method ``ours`` of the study fits with
            :func:`crowdgp.inference.ours_predictor.ours_config` applied to it.
        seed, num_chains, num_warmup, num_samples: NUTS settings (default: the config's ``nuts_*``).
        workers: GPs sampled at once in worker processes (NUTS). scheduler: a Dask cluster's
            address whose workers sample them instead (:mod:`crowdgp.executors`).
    """
    import time

    import crowdgp

    crowdgp.enable_x64()
    if inference not in INFERENCE:
        raise ValueError(f"inference must be one of {INFERENCE}, got {inference!r}")
    config = config or Config()
    t0 = time.perf_counter()
    if inference == "nuts":
        from crowdgp.inference.nuts_fit import run_nuts_fit

        config = config.replace(prior="weak")
        nf = run_nuts_fit(scene, config, num_chains=num_chains, num_warmup=num_warmup, num_samples=num_samples,
                          seed=seed, progress=progress, workers=workers, scheduler=scheduler)
        return Fit(nf.fit, nf.posterior, config, inference, scene.data_hash, nf.goal_data, time.perf_counter() - t0)
    if inference == "laplace":
        from crowdgp.inference.laplace_fit import run_laplace_fit

        config = config.replace(prior="weak")
        lf = run_laplace_fit(scene, config, num_draws=None if num_samples is None else num_samples * (num_chains or 1),
                             seed=seed)
        return Fit(lf.fit, lf.posterior, config, inference, scene.data_hash, lf.goal_data, time.perf_counter() - t0)
    from crowdgp.inference.training import train

    config = config.replace(prior="flat" if inference == "ml" else "weak")
    trained = train(scene, config)
    tree = point_tree(trained.fit, trained.goal_data, config)
    return Fit(trained.fit, tree, config, inference, scene.data_hash, trained.goal_data, time.perf_counter() - t0)


def elpd_plugin(fit_: Fit) -> tuple[float, float]:
    """A point fit's plug-in ELPD: the sum of its leave-one-pedestrian-out terms at the fitted point
    and the standard error over pedestrians, nats (optimistic: the point saw these data)."""
    if fit_.inference == "nuts":
        raise ValueError("a NUTS fit has posterior draws: use arviz_stats.loo(fit.tree) (PSIS-LOO)")
    terms = np.asarray(fit_.tree["log_likelihood"]["velocity"].values).reshape(-1)
    return float(terms.sum()), float(np.sqrt(len(terms)) * terms.std(ddof=1))


def compare(fits: dict[str, Fit], *, criterion: str = "loo", min_pedestrians: int = 10) -> list[dict]:
    """Fits of one scene and training split compared by ELPD, best first
    (:func:`crowdgp.analysis.compare.compare_rows`): ``criterion="loo"`` leave one pedestrian out
    (PSIS-LOO for NUTS, PSIS-LOO corrected by ``p / q`` for Laplace, plug-in terms for point
    fits), ``"lfo"`` leave future out; each row has ``elpd``, ``se``, ``elpd_diff``, ``dse``,
    ``p``, ``max_pareto_k`` and ``k_above``."""
    from crowdgp.analysis import compare as cmp
    from crowdgp.inference.posterior_groups import goal_gps

    if criterion not in ("loo", "lfo"):
        raise ValueError(f"criterion must be 'loo' or 'lfo', got {criterion!r}")
    if len({f.data_hash for f in fits.values()}) != 1:
        raise ValueError("the fits are of different scenes (data hashes differ)")
    first = next(iter(fits.values()))
    gps = goal_gps(first.goal_data)
    fitted = []
    for name, f in fits.items():
        if f.inference in ("ml", "map"):
            draws, weights = cmp.point_draws(f.model), None
        else:
            draws = cmp.tree_draws(f.tree)
            weights = cmp.laplace_log_ratios(f.tree) if f.inference == "laplace" else None
        fitted.append(cmp.Fitted(name, f.inference, f.model, draws, weights, f.seconds))
    if criterion == "loo":
        terms = [cmp.loo_terms(f, gps, first.config) for f in fitted]
    else:
        terms = [cmp.lfo_terms(f, gps, first.goal_data, first.config, min_pedestrians=min_pedestrians)
                 for f in fitted]
    return cmp.compare_rows(terms)


def predict(fit_: Fit, scene, frame: int, horizon: int = 12, *, seed: int = 0, num_samples: int | None = None,
            robot: int | None = None, robot_goal: int | None = None, grid_mode: str = "mean"):
    """Joint Monte Carlo prediction of the crowd at ``frame`` (Algorithm 1; only what is observed
    up to ``frame`` is used): a :class:`~crowdgp.inference.predict.CrowdForecast` with ``samples_px``
    ``(S, H, N, 2)``, metres beside them, the goal posteriors and the observed paths."""
    import jax

    from crowdgp.inference.predict import predict as _predict

    config = fit_.config
    return _predict(fit_.model, scene, frame, horizon, key=jax.random.key(seed), robot=robot, robot_goal=robot_goal,
                    num_samples=num_samples or config.num_samples, config=config, grid_mode=grid_mode)


def score(forecast, scene) -> dict[str, np.ndarray]:
    """Per agent of ``forecast``, against the recorded future of ``scene``: ``ade_m`` / ``fde_m`` of
    the sample mean (metres, over the steps the agent is recorded), ``energy_m`` (the energy score
    of the samples, metres) and ``steps`` (recorded future steps, 0: not scored, NaN scores)."""
    from crowdgp.analysis.sample_metrics import energy_score

    samples = np.asarray(forecast.samples_m)  # (S, H, N, 2)
    s, h, n, _ = samples.shape
    truth = np.full((n, h, 2), np.nan)
    for i, pid in enumerate(np.asarray(forecast.agent_ids)):
        track = scene.track(int(pid))
        where = {int(f): k for k, f in enumerate(track.frames)}
        for k, f in enumerate(np.asarray(forecast.frames)):
            if int(f) in where:
                truth[i, k] = track.world[where[int(f)]]
    recorded = np.isfinite(truth[..., 0])
    steps = np.where(recorded.all(1), h, np.argmin(recorded, axis=1)).astype(np.int64)
    mean = np.asarray(forecast.mean_m).transpose(1, 0, 2)  # (N, H, 2)
    err = np.linalg.norm(mean - truth, axis=-1)
    ade = np.array([err[i, : steps[i]].mean() if steps[i] else np.nan for i in range(n)])
    fde = np.array([err[i, steps[i] - 1] if steps[i] else np.nan for i in range(n)])
    energy = np.full(n, np.nan)
    ok = steps > 0
    if ok.any():
        energy[ok] = energy_score(samples.transpose(2, 0, 1, 3)[ok], truth[ok], steps[ok], h)
    return {"ade_m": ade, "fde_m": fde, "energy_m": energy, "steps": steps}
