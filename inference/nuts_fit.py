"""Full Bayes for the 2G interaction GPs: NUTS over their hyperparameters (Vemula et al. 2017, eq. 4).

The target is the posterior of :func:`crowdgp.models.interaction.interaction_model` with the weak
priors (``prior="weak"``; flat priors are improper and never sampled). Its observed site is the exact
collapsed marginal likelihood (eq. 4 on distinct grids, :mod:`crowdgp.models.gp`), which is what
makes each gradient cheap: one ``U x U`` Cholesky per GP with ``U`` distinct grids instead of the raw
pairs (ETH, 50 training pedestrians: 1109 pairs, at most 132 distinct grids per goal).

One sampler per GP
------------------
The priors and the likelihood of the ``2G`` GPs share no parameter, so the joint posterior is the
product of ``2G`` independent posteriors. We run NumPyro's ``NUTS`` + ``MCMC`` on the *same* model,
once per GP, with that GP's data sliced to batch ``(1, 1)`` and trimmed to its own distinct grids.
This is the same target as one joint run, but (measured on ETH, 2-core CPU, BLAS on one thread):

- no padding: goal 0 has 132 distinct grids, goals 1-3 have 63, 15, 28; the joint model pads
  every goal to 132, so a joint gradient costs ~2x the sum of the per-GP ones;
- every GP gets its own step size, mass matrix and tree depth: a joint 152-dimensional run adapted
  one step size (0.27) to the hardest GP, 15 leapfrog steps per iteration for all eight.

The tree
--------
Each GP is one model's inference, so it gets its own complete child tree ``gp_<goal>_<axis>``
(:mod:`crowdgp.inference.posterior_groups`): ``posterior``, ``sample_stats`` (one sampler:
``plot_energy``, ``rhat``, ``ess`` work on it as on any model), ``log_likelihood`` (per training
pedestrian, leave-one-pedestrian-out), ``log_prior``, ``prior``, ``prior_predictive``,
``posterior_predictive`` and ``observed_data``. The root holds the joint view: ``posterior`` and
``sample_stats`` concatenated along ``goal`` and ``axis`` (what the predictors read), the stacked
``log_likelihood`` over every training pedestrian (``loo`` / ``compare`` on the whole model),
``log_prior`` and ``prior`` with goal/axis dims, ``observed_data`` and ``constant_data``.

BLAS threads
------------
On this 2-core machine OpenBLAS' own threads made a 132 x 132 Cholesky take 200-500 ms instead of
0.2 ms whenever the CPU was shared (measured with numpy and jax alike). Sampling therefore runs
under ``threadpoolctl.threadpool_limits(1, "blas")``. The same holds for every LAPACK-heavy part of
crowdgp: setting ``OPENBLAS_NUM_THREADS=1`` in the environment is the robust global fix.

Keys are explicit: GP ``(g, a)`` samples with ``jax.random.fold_in(key, 2 g + a)``.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr
from numpy.typing import NDArray

from crowdgp.config import Config
from crowdgp.executors import describe, open_executor
from crowdgp.workers import blas_one_thread
from crowdgp.inference.map_fit import AXES, InteractionFit, goal_pairs, log_marginal
from crowdgp.inference.posterior_groups import GPData, gp_data, gp_groups, joint_tree
from crowdgp.models.features import GoalData
from crowdgp.models.gp import Collapsed, Hyper
from crowdgp.models.interaction import interaction_model
from crowdgp.scene import Scene

SITES = ("sigma_f", "lengthscale", "sigma_n", "mean")
CHAIN_METHODS = ("sequential", "vectorized")
EXTRA_FIELDS = ("num_steps", "diverging", "energy", "potential_energy", "accept_prob", "adapt_state.step_size")


class NutsFit(NamedTuple):
    """Result of :func:`fit_nuts`.

    Attributes:
        posterior: ArviZ ``DataTree`` (module docstring): at the root ``posterior`` (sites with
            dims chain, draw, goal, axis[, cell]), ``sample_stats`` (chain, draw, goal, axis),
            ``log_likelihood`` (chain, draw, pedestrian), ``log_prior``, ``prior``,
            ``observed_data`` (pair, axis) and ``constant_data`` (the collapsed training data,
            dims goal, axis, distinct[, cell], and each pair's goal, pedestrian and frame); one
            complete child tree per GP.
        fit: an :class:`InteractionFit` at the posterior median (for "own+train" conditioning, the
            learned-behaviour figure and MAP-shaped consumers); ``converged`` is "R-hat <= 1.01 and
            no divergence" per GP, ``objective`` is NaN (no optimum).
        seconds: ``(G, 2)`` wall time of each GP's sampler (compilation included; the groups
            computed after it are in the tree's ``groups_seconds`` attribute), s.
        wall_seconds: total wall time, s. goal_data: the training pairs it was fitted on.
    """

    posterior: xr.DataTree
    fit: InteractionFit
    seconds: NDArray[np.float64]
    wall_seconds: float
    goal_data: GoalData


def make_mcmc(*, mean_function: str, jitter: float, num_chains: int, num_warmup: int, num_samples: int,
              target_accept: float, max_tree_depth: int, chain_method: str, progress: bool):
    """A NumPyro ``MCMC`` over :func:`interaction_model` with ``jit_model_args=True``.

    The data are traced arguments, so one ``MCMC`` runs every GP whose trimmed data have the same
    shape (both axes of a goal) with one compilation (compilation is ~10-60 s of a GP's time here).
    """
    from numpyro.infer import MCMC, NUTS, init_to_median

    model = functools.partial(interaction_model, mean_function=mean_function, prior="weak", jitter=jitter)
    kernel = NUTS(model, target_accept_prob=target_accept, max_tree_depth=max_tree_depth,
                  init_strategy=init_to_median(num_samples=15))
    return MCMC(kernel, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains,
                chain_method=chain_method, progress_bar=progress, jit_model_args=True)


def run_one(mcmc, gp: GPData, key):
    """Sample one GP (data batch ``(1, 1)``) with ``mcmc``; returns ``mcmc``."""
    mcmc.run(key, gp.data, gp.layout, gp.velocity, extra_fields=EXTRA_FIELDS)
    return mcmc


def _to_tree(mcmc, g: int, a: int, num_cells: int) -> tuple[xr.Dataset, xr.Dataset]:
    """One GP's MCMC -> (posterior, sample_stats) Datasets with goal/axis dims of length 1."""
    import arviz_base

    dims = {"sigma_f": ["goal", "axis"], "sigma_n": ["goal", "axis"], "mean": ["goal", "axis"],
            "lengthscale": ["goal", "axis", "cell"], "velocity": ["goal", "axis", "pair"]}
    coords = {"goal": [g], "axis": [AXES[a]], "cell": np.arange(num_cells)}
    tree = arviz_base.from_numpyro(mcmc, coords=coords, dims=dims, log_likelihood=False)
    post = tree["posterior"].to_dataset()
    stats = tree["sample_stats"].to_dataset()
    stats = stats.expand_dims({"goal": [g], "axis": [AXES[a]]}).transpose("chain", "draw", "goal", "axis", ...)
    return post, stats


def collapsed_from_tree(tree: xr.DataTree) -> Collapsed:
    """The collapsed training data stored in ``constant_data`` (batch ``(G, 2)``)."""
    cd = tree["constant_data"]
    j = jnp.asarray
    return Collapsed(
        inputs=j(cd["train_inputs"].values), mean=j(cd["train_mean"].values),
        counts=j(cd["train_counts"].values), within_ss=j(cd["train_within_ss"].values),
        mask=j(cd["train_mask"].values.astype(bool)),
    )


def hyper_draws(tree: xr.DataTree, num_draws: int | None = None) -> Hyper:
    """Posterior hyperparameters with a leading draw axis ``K`` (batch ``(K, G, 2)``).

    ``K = chains x draws`` (chain-major), or ``num_draws`` draws evenly spaced over that flattened
    axis (deterministic thinning: every chain contributes, no key needed). ``num_draws`` larger
    than the posterior is an error.
    """
    post = tree["posterior"]
    stacked = {}
    for name in SITES:
        da = post[name]
        order = ["chain", "draw", "goal", "axis"] + (["cell"] if "cell" in da.dims else [])
        arr = np.asarray(da.transpose(*order).values)
        stacked[name] = arr.reshape((-1,) + arr.shape[2:])
    total = stacked["sigma_f"].shape[0]
    if num_draws is not None:
        if not 1 <= num_draws <= total:
            raise ValueError(f"num_draws must be in 1..{total} (chains x draws), got {num_draws}")
        idx = np.round(np.linspace(0, total - 1, num_draws)).astype(int)
        stacked = {k: v[idx] for k, v in stacked.items()}
    return Hyper(*(jnp.asarray(stacked[name]) for name in SITES))


def median_fit(tree: xr.DataTree, jitter: float = 1e-8) -> InteractionFit:
    """An :class:`InteractionFit` at the per-parameter posterior median (see :class:`NutsFit`)."""
    import arviz_stats

    post = tree["posterior"]
    med = {name: post[name].median(("chain", "draw")) for name in SITES}
    hyper = Hyper(
        sigma_f=jnp.asarray(med["sigma_f"].transpose("goal", "axis").values),
        lengthscale=jnp.asarray(med["lengthscale"].transpose("goal", "axis", "cell").values),
        sigma_n=jnp.asarray(med["sigma_n"].transpose("goal", "axis").values),
        mean=jnp.asarray(med["mean"].transpose("goal", "axis").values),
    )
    data = collapsed_from_tree(tree)
    rhat = arviz_stats.rhat(post.to_dataset()[list(SITES)])
    worst = np.max(np.stack([rhat[n].transpose("goal", "axis", ...).values.reshape(*hyper.sigma_f.shape, -1).max(-1)
                             for n in SITES]), axis=0)
    div = tree["sample_stats"]["diverging"].sum(("chain", "draw")).transpose("goal", "axis").values
    ok = (worst <= 1.01) & (div == 0)
    cd = tree["constant_data"]
    g_n = hyper.sigma_f.shape[0]
    return InteractionFit(
        hyper=hyper,
        data=data,
        log_marginal=log_marginal(hyper, data, jitter),
        objective=np.full((g_n, 2), np.nan),
        converged=np.asarray(ok),
        num_peds=np.asarray(cd["num_peds"].values) if "num_peds" in cd else np.zeros(g_n, np.int64),
        num_pairs=np.asarray(cd["num_pairs"].values) if "num_pairs" in cd else np.zeros(g_n, np.int64),
        num_distinct=np.asarray(data.mask).sum(-1)[:, 0].astype(np.int64),
        mean_function=str(tree.attrs.get("mean_function", "constant")),
        prior="weak",
    )


class _GPJob(NamedTuple):
    """One GP's sampling, as plain data for a worker process: goal ``g``, axis ``a``, its trimmed
    data (NumPy), its key (:func:`_key_parts`), the MCMC settings and the prior draws to make."""

    g: int
    a: int
    data: GPData
    key: tuple
    num_cells: int
    settings: dict
    num_prior_draws: int
    progress: bool
    groups: bool = True


class _GPResult(NamedTuple):
    g: int
    a: int
    posterior: xr.Dataset
    stats: xr.Dataset
    groups: dict
    seconds: float
    groups_seconds: float


def _key_parts(key) -> tuple:
    """A JAX key as (raw uint32 data, typed?) so that it crosses a process boundary unchanged."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(key)), True
    return np.asarray(key), False


#: a worker process's samplers, one MCMC (one compilation) per trimmed data shape and settings,
#: reused across the GPs it is given (in this, the parent process, fit_nuts passes its own dict)
_WORKER_SAMPLERS: dict = {}


def _sample_gp(job: _GPJob, samplers: dict | None = None) -> _GPResult:
    """Sample one GP with a sampler from ``samplers`` (default: this worker's), then compute the
    rest of its groups (:func:`crowdgp.inference.posterior_groups.gp_groups`)."""
    t0 = time.perf_counter()
    samplers = _WORKER_SAMPLERS if samplers is None else samplers
    raw, typed = job.key
    key = jax.random.wrap_key_data(jnp.asarray(raw)) if typed else jnp.asarray(raw)
    one = job.data._replace(data=jax.tree.map(jnp.asarray, job.data.data),
                            layout=jax.tree.map(jnp.asarray, job.data.layout),
                            velocity=jnp.asarray(job.data.velocity))
    cache_key = (one.data.inputs.shape, one.velocity.shape, tuple(sorted(job.settings.items())), job.progress)
    if cache_key not in samplers:
        samplers[cache_key] = make_mcmc(**job.settings, progress=job.progress)
    mcmc = run_one(samplers[cache_key], one, key)
    p, s = _to_tree(mcmc, job.g, job.a, job.num_cells)
    t1 = time.perf_counter()
    groups = gp_groups(jax.random.fold_in(key, 1), mcmc.get_samples(group_by_chain=True), one,
                       mean_function=job.settings["mean_function"], jitter=job.settings["jitter"],
                       num_prior_draws=job.num_prior_draws) if job.groups else {}
    return _GPResult(job.g, job.a, p, s, groups, t1 - t0, time.perf_counter() - t1)


def fit_nuts(goal_data: GoalData, config: Config, *, key, num_chains: int = 4, num_warmup: int = 1000,
             num_samples: int = 1000, target_accept: float = 0.8, max_tree_depth: int = 10,
             chain_method: str = "sequential", progress: bool = False, trim: bool = True,
             workers: int = 1, scheduler: str | None = None, num_prior_draws: int | None = None,
             groups: bool = True) -> NutsFit:
    """Sample the hyperparameter posterior of every GP with NUTS (weak priors).

    Args:
        goal_data: training pairs by true goal (:func:`crowdgp.models.features.pairs_by_goal`).
        config: model options (``mean_function``, ``jitter``); ``config.prior`` is ignored: NUTS
            always uses the weak priors.
        key: a ``jax.random.key``; GP ``(g, a)`` uses ``fold_in(key, 2 g + a)``.
        num_chains, num_warmup, num_samples: per GP. target_accept: NUTS' target acceptance
            probability (raise towards 0.95 if there are divergences).
        chain_method: ``"sequential"`` (default; faster on a CPU, see the report) or
            ``"vectorized"`` (chains ``vmap``-ed in one program).
        progress: NumPyro's progress bar and a line per GP.
        trim: cut each GP's data to its own distinct grids (default; one compilation per distinct
            size). ``False``: every GP keeps the padding to the largest goal, one compilation for
            all: cheaper for tiny runs (smoke tests), slower for long ones.
        workers: GPs sampled at once in worker processes (``spawn``; 1: one after the other in
            this process). Threads cannot do it: NumPyro's effect-handler stack is global and
            tracing is not thread-safe. Each worker compiles its own samplers (JAX's persistent
            compilation cache, when this process has one, is shared with them). A GP's draws
            depend on its own key only, not on ``workers`` or the order (tested).
        scheduler: the address of a Dask cluster whose workers sample the GPs instead
            (:mod:`crowdgp.executors`; ``workers`` is then ignored). The same draws.
        num_prior_draws: draws of the ``prior`` and ``prior_predictive`` groups (default
            ``num_samples``).
        groups: compute the groups beyond ``posterior``, ``sample_stats`` and ``constant_data``
            (pointwise log-likelihoods, priors, predictive draws); ``False``: the draws only (refits
            whose trees are scored elsewhere), no child trees.
    """
    if chain_method not in CHAIN_METHODS:
        raise ValueError(f"chain_method must be one of {CHAIN_METHODS}, got {chain_method!r}")
    for name, value in (("num_chains", num_chains), ("num_warmup", num_warmup), ("num_samples", num_samples)):
        if int(value) != value or value < (0 if name == "num_warmup" else 1):
            raise ValueError(f"{name} must be a {'non-negative' if name == 'num_warmup' else 'positive'} integer, got {value}")
    if not 0.0 < target_accept < 1.0:
        raise ValueError(f"target_accept must be in (0, 1), got {target_accept}")
    data, layout, velocity = goal_pairs(goal_data)
    pedestrians = [np.unique(p.ped_ids) for p in goal_data.pairs]
    g_n, _, _, num_cells = data.inputs.shape
    seconds = np.zeros((g_n, 2))
    t_all = time.perf_counter()
    tasks = [(g, a) for g in range(g_n) for a in range(2)]
    # the largest GPs first, so that the last to finish is a short one
    order = sorted(tasks, key=lambda ga: -int(np.asarray(data.mask)[ga].sum()))
    settings = dict(mean_function=config.mean_function, jitter=config.jitter, num_chains=num_chains,
                    num_warmup=num_warmup, num_samples=num_samples, target_accept=target_accept,
                    max_tree_depth=max_tree_depth, chain_method=chain_method)
    prior_n = num_samples if num_prior_draws is None else int(num_prior_draws)
    jobs = [_GPJob(g, a, jax.tree.map(np.asarray, gp_data(data, layout, velocity, pedestrians[g], g, a, trim)),
                   _key_parts(jax.random.fold_in(key, 2 * g + a)), num_cells, settings, prior_n,
                   progress and workers <= 1, groups) for g, a in order]
    done = {}

    def record(res):
        done[(res.g, res.a)] = res
        seconds[res.g, res.a] = res.seconds
        if progress:
            print(f"goal {res.g} axis {AXES[res.a]}: {int(res.stats['diverging'].sum())} divergences, "
                  f"{res.seconds:.1f} s", flush=True)

    if workers <= 1 and not scheduler:
        samplers: dict = {}  # freed with this call
        with blas_one_thread():
            for job in jobs:
                record(_sample_gp(job, samplers))
    else:
        from concurrent.futures import as_completed

        with open_executor(min(workers, len(jobs)), scheduler) as pool:
            for fut in as_completed([pool.submit(_sample_gp, job) for job in jobs]):
                record(fut.result())
    tree = joint_tree(done, goal_data, data, config.mean_function, groups=groups)
    wall = time.perf_counter() - t_all
    tree.attrs.update(
        inference="NUTS (numpyro), one sampler per GP", mean_function=config.mean_function, prior="weak",
        wall_seconds=wall, gp_seconds=np.ravel(seconds),  # (goal, axis) row-major, compilation included
        groups_seconds=np.ravel([[done[(g, a)].groups_seconds for a in range(2)] for g in range(g_n)]),
        num_chains=num_chains, num_warmup=num_warmup, num_samples=num_samples,
        target_accept=target_accept, max_tree_depth=max_tree_depth, chain_method=chain_method,
        **describe(workers, scheduler),
    )
    return NutsFit(tree, median_fit(tree, jitter=config.jitter), seconds, wall, goal_data)


def run_nuts_fit(scene: Scene, config: Config, *, num_chains: int | None = None, num_warmup: int | None = None,
                 num_samples: int | None = None, target_accept: float | None = None, seed: int | None = None,
                 chain_method: str = "sequential", progress: bool = True, trim: bool | None = None,
                 workers: int = 1, scheduler: str | None = None) -> NutsFit:
    """The body of ``crowdgp fit --inference nuts``: the paper's training split, then :func:`fit_nuts`.

    Sampler settings default to the config's ``nuts_*`` fields (4 chains x (1000 + 1000), target
    acceptance 0.8, seed 0); an explicit argument overrides its field. ``trim=None``: trim each
    GP to its own grids when a chain has at least 200 iterations (cheaper gradients pay for the
    extra compilations), else one compilation for all GPs (smoke runs). ``workers``: GPs sampled
    at once in worker processes, or ``scheduler``'s Dask workers (:func:`fit_nuts`).
    """
    from crowdgp.models.features import pairs_by_goal, train_split

    pick = lambda value, default: default if value is None else value  # noqa: E731
    if trim is None:
        trim = pick(num_warmup, config.nuts_warmup) + pick(num_samples, config.nuts_draws) >= 200
    split = train_split(scene, config.num_train)
    goal_data = pairs_by_goal(scene, config, split.train_ids)
    return fit_nuts(goal_data, config, key=jax.random.key(pick(seed, config.nuts_seed)),
                    num_chains=pick(num_chains, config.nuts_chains), num_warmup=pick(num_warmup, config.nuts_warmup),
                    num_samples=pick(num_samples, config.nuts_draws),
                    target_accept=pick(target_accept, config.nuts_target_accept),
                    max_tree_depth=config.nuts_max_tree_depth, chain_method=chain_method, progress=progress,
                    trim=trim, workers=workers, scheduler=scheduler)
