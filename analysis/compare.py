"""MAP vs full Bayes for the paper's model, compared as a statistician compares fits (``crowdgp compare``).

Four fits of the same model (Vemula et al. 2017, eqs. 3-4) on the same training pedestrians, goals
and options (:mod:`crowdgp.inference.ours_predictor`):

==================  =========================================================================
``ours_untuned``    type-II ML under flat priors (the paper's fit)
``ours_map``        the mode under the weak priors: the prior's own effect
``ours_laplace``    a Gaussian around the unconstrained weak-prior mode (:mod:`~crowdgp.inference.laplace_fit`)
``ours_nuts``       the weak-prior posterior itself (NUTS): the effect of integrating over it
==================  =========================================================================

What is computed, per fit, all on the training pedestrians ``i`` (each with every one of its pairs):

- **PSIS-LOO** (:func:`loo_terms`): ``elpd_i = log p(y_i | y_-i)``, the pointwise terms of the
  non-factorised GP (:func:`crowdgp.inference.posterior_groups.pointwise_log_likelihood`;
  Burkner, Gabry & Vehtari 2021) summed over the pedestrian's x and y GPs. NUTS: ``arviz_stats.loo``;
  Laplace: ``arviz_stats.loo_approximate_posterior`` (importance weights ``p / q`` corrected). A
  point fit has no draws: its terms are the plug-in ``log p(y_i | y_-i, theta_hat)``, optimistic
  because ``theta_hat`` saw ``y_i`` (no Pareto k, no ``p_loo``).
- **Leave-future-out** (:func:`lfo_terms`), the forecasting question: pedestrians in the order
  they first appear, ``elpd_i = log p(y_i | y_<i)`` from the ``min_pedestrians``-th on. The chain
  rule terms ``log p(y_i | y_<i, theta)`` of the GP are closed form
  (:func:`~crowdgp.inference.posterior_groups.sequential_log_likelihood`), and the posterior given
  ``y_<i`` is the full posterior reweighted by ``1 / p(y_>=i | y_<i, theta)``, Pareto-smoothed
  (PSIS-LFO, Burkner, Gabry & Vehtari 2020, one step ahead, no refits: an origin whose Pareto k
  exceeds the threshold is counted, not refitted). Point fits: the plug-in terms.
- **Exact K-fold over pedestrians** (:func:`kfold_terms`, ``--kfold K``): the one criterion here
  without importance sampling. Each fold's pedestrians (interleaved in time) are held out, every
  fit is made again on the others (NUTS at reduced settings, :data:`KFOLD_NUTS`) and each held-out
  pedestrian is scored by ``log p(y_i | y_train)``; point fits and posteriors alike.
- **Differences** (:func:`compare_rows`): ``elpd_diff = elpd - elpd_best`` and its standard error
  ``sqrt(P) sd(elpd_i - elpd_best_i)`` over the same pedestrians (``arviz_stats.compare``'s
  ``dse``; for the draw-based fits this table equals ``compare``'s, tested).
- **LOO-PIT** (:func:`loo_pit`): per pair, ``Phi`` of its residual under its pedestrian's
  leave-one-out predictive, averaged over the (PSIS-weighted) draws. Uniform under a calibrated
  model; the ECDF difference is drawn with a simultaneous band (pairs of one pedestrian are not
  independent, so the band is a guide, not a test).
- **Held-out forecasts** (:func:`paired_heldout`): the test part's Monte Carlo forecasts of the
  four methods (``samples.nc`` of a ``reproduce --inference nuts`` run, or evaluated here with
  ``--quick``), NLL, energy score and 50/90% coverage per prediction, differences to
  ``ours_untuned`` on the same predictions with pedestrian-cluster bootstrap intervals; and the
  HDR-level ECDF of each (calibration) with a simultaneous band.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import xarray as xr
from numpy.typing import NDArray

from crowdgp.config import Config
from crowdgp.inference.ours_predictor import LAPLACE_METHOD, MAP_METHOD, NUTS_METHOD, UNTUNED_METHOD
#: the fits compared, with the inference that makes each
FITS = {UNTUNED_METHOD: "ml", MAP_METHOD: "map", LAPLACE_METHOD: "laplace", NUTS_METHOD: "nuts"}
#: the held-out scores compared (``samples.nc`` metrics) and the horizons they are read at
HELDOUT_METRICS = ("nll", "energy", "coverage_50", "coverage_90")
#: the held-out contrasts beside "each fit minus ours_untuned": what integrating over the weak-prior
#: posterior does at the weak prior (NUTS and Laplace minus its MAP)
CONTRASTS = ((NUTS_METHOD, MAP_METHOD), (LAPLACE_METHOD, MAP_METHOD), (NUTS_METHOD, LAPLACE_METHOD))
#: the columns of ``compare.csv``
COLUMNS = ("fit", "inference", "criterion", "elpd", "se", "elpd_diff", "dse", "p", "max_pareto_k",
           "k_above", "good_k", "pedestrians", "draws")


class Fitted(NamedTuple):
    """One fit: ``inference`` (``"ml" | "map" | "laplace" | "nuts"``), ``model`` (the point the
    predictors use), ``draws`` (``{(g, a): sites (K, 1, 1, ...)}``, one draw for a point fit) and
    ``weights`` (``{(g, a): (K,)}`` log ``p / q`` of a Laplace fit's draws, else ``None``)."""

    name: str
    inference: str
    model: object
    draws: dict
    weights: dict | None
    seconds: float


class Terms(NamedTuple):
    """Pointwise ELPD terms of one fit under one criterion (``"loo"`` or ``"lfo"``).

    Attributes:
        elpd_i: ``(P,)`` nats per pedestrian (``pedestrians`` order). pareto_k: ``(P,)`` (NaN: none).
        p: ``p_loo`` (NaN: not defined). good_k: the Pareto k threshold. draws: draws used.
    """

    name: str
    inference: str
    criterion: str
    pedestrians: NDArray[np.int64]
    elpd_i: NDArray[np.float64]
    pareto_k: NDArray[np.float64]
    p: float
    good_k: float
    draws: int


# --- the fits ------------------------------------------------------------------------------------

def point_draws(model) -> dict:
    """A point fit's hyperparameters as one draw per GP, ``{(g, a): {site: (1, 1, 1[, cell])}}``."""
    h = model.hyper
    sites = {"sigma_f": h.sigma_f, "sigma_n": h.sigma_n, "mean": h.mean, "lengthscale": h.lengthscale}
    g_n = np.shape(h.sigma_f)[0]
    return {(g, a): {k: np.asarray(v)[g : g + 1, a : a + 1][None] for k, v in sites.items()}
            for g in range(g_n) for a in range(2)}


def tree_draws(tree: xr.DataTree, num_draws: int | None = None) -> dict:
    """A posterior tree's draws per GP, ``{(g, a): {site: (K, 1, 1[, cell])}}`` (chain-major,
    ``num_draws`` evenly spaced if given, as :func:`crowdgp.inference.nuts_fit.hyper_draws`)."""
    from crowdgp.inference.nuts_fit import SITES, hyper_draws

    h = hyper_draws(tree, num_draws)
    g_n = np.shape(h.sigma_f)[1]
    return {(g, a): {name: np.asarray(getattr(h, name))[:, g : g + 1, a : a + 1] for name in SITES}
            for g in range(g_n) for a in range(2)}


def laplace_log_ratios(tree: xr.DataTree) -> dict:
    """``{(g, a): (K,)}`` ``log p - log q`` of a Laplace tree's draws, from each GP's child
    ``sample_stats`` (:mod:`crowdgp.inference.laplace_fit`)."""
    from crowdgp.inference.posterior_groups import gp_name

    g_n = tree["posterior"].sizes["goal"]
    out = {}
    for g in range(g_n):
        for a in range(2):
            st = tree[gp_name(g, a)]["sample_stats"]
            out[(g, a)] = np.ravel((st["lp"] - st["log_q"]).values)
    return out


def fit_all(scene, config: Config, *, posterior: xr.DataTree | None = None, laplace_draws: int = 1000,
            nuts: dict | None = None) -> tuple[dict[str, Fitted], object]:
    """The four fits (module docstring) on the paper's training split and their training pairs.

    ``posterior``: a NUTS posterior of the same data and options (``posterior.nc``); ``None``
    samples one with ``nuts`` (keyword arguments of :func:`~crowdgp.inference.nuts_fit.run_nuts_fit`).
    """
    import jax

    from crowdgp.inference.laplace_fit import fit_laplace
    from crowdgp.inference.nuts_fit import median_fit, run_nuts_fit
    from crowdgp.inference.training import train

    if config.prior != "flat":
        raise ValueError(f"the comparison's type-II ML fit needs config.prior='flat', got {config.prior!r}")
    fits = {}
    t0 = time.perf_counter()
    ml = train(scene, config)
    fits[UNTUNED_METHOD] = Fitted(UNTUNED_METHOD, "ml", ml.fit, point_draws(ml.fit), None, time.perf_counter() - t0)
    weak = config.replace(prior="weak")
    t0 = time.perf_counter()
    mp = train(scene, weak)
    fits[MAP_METHOD] = Fitted(MAP_METHOD, "map", mp.fit, point_draws(mp.fit), None, time.perf_counter() - t0)
    t1 = time.perf_counter()
    lf = fit_laplace(mp.goal_data, weak, mp.fit, key=jax.random.key(config.nuts_seed), num_draws=laplace_draws,
                     groups=False)
    fits[LAPLACE_METHOD] = Fitted(LAPLACE_METHOD, "laplace", mp.fit, tree_draws(lf.posterior), lf.log_ratios,
                                  time.perf_counter() - t1 + fits[MAP_METHOD].seconds)
    t0 = time.perf_counter()
    if posterior is None:
        posterior = run_nuts_fit(scene, config, progress=False, **(nuts or {})).posterior
    fits[NUTS_METHOD] = Fitted(NUTS_METHOD, "nuts", median_fit(posterior, jitter=config.jitter), tree_draws(posterior),
                               None, time.perf_counter() - t0)
    return fits, ml.goal_data


# --- pointwise terms ------------------------------------------------------------------------------

def _per_pedestrian(fitted: Fitted, gps, fn) -> tuple[NDArray, NDArray]:
    """``fn(draws, gp) -> (K, P_g)`` summed over each goal's two GPs and stacked over goals:
    ``(K, P)`` and the pedestrians ``(P,)`` in goal order."""
    blocks, peds = [], []
    for g, pair in enumerate(gps):
        blocks.append(sum(fn(fitted.draws[(g, a)], gp) for a, gp in enumerate(pair)))
        peds.append(pair[0].pedestrians)
    return np.concatenate(blocks, axis=1), np.concatenate(peds)


def _log_ratios(fitted: Fitted, num_gps: int) -> NDArray | None:
    """The joint ``log p - log q`` of a Laplace fit's draws (the GPs are independent), else ``None``."""
    if fitted.weights is None:
        return None
    return sum(np.asarray(fitted.weights[key]) for key in sorted(fitted.weights))


def loo_terms(fitted: Fitted, gps, config: Config) -> Terms:
    """PSIS-LOO per training pedestrian (module docstring)."""
    import arviz_stats

    from crowdgp.inference.posterior_groups import pointwise_log_likelihood

    ll, peds = _per_pedestrian(fitted, gps, lambda d, gp: pointwise_log_likelihood(
        d, gp, mean_function="constant", jitter=config.jitter)[0])
    k = ll.shape[0]
    if k == 1:
        return Terms(fitted.name, fitted.inference, "loo", peds, ll[0], np.full(len(peds), np.nan), np.nan, np.nan, 1)
    tree = xr.DataTree.from_dict({
        "posterior": xr.Dataset({"theta": (("chain", "draw"), np.zeros((1, k)))}),
        "log_likelihood": xr.Dataset({"velocity": (("chain", "draw", "pedestrian"), ll[None])},
                                     coords={"pedestrian": peds}),
    })
    ratios = _log_ratios(fitted, 2 * len(gps))
    if ratios is None:
        res = arviz_stats.loo(tree, pointwise=True)
    else:
        log_p = xr.DataArray(ratios[None], dims=("chain", "draw"))
        res = arviz_stats.loo_approximate_posterior(tree, log_p, xr.zeros_like(log_p), pointwise=True)
    return Terms(fitted.name, fitted.inference, "loo", peds, np.asarray(res.elpd_i).reshape(-1),
                 np.asarray(res.pareto_k).reshape(-1), float(res.p), float(res.good_k), k)


def psis_log_weights(log_ratios: NDArray) -> tuple[NDArray, NDArray]:
    """Pareto-smoothed, normalised log weights ``(K, J)`` and their Pareto k ``(J,)`` of log
    ratios ``(K, J)`` (``arviz_stats``' ``psislw``)."""
    import arviz_stats  # noqa: F401  (registers the accessor)

    da = xr.DataArray(np.asarray(log_ratios)[None], dims=("chain", "draw", "origin"))
    lw, k = da.azstats.psislw()
    return np.asarray(lw.transpose("chain", "draw", "origin").values)[0], np.asarray(k.values)


def lfo_terms(fitted: Fitted, gps, goal_data, config: Config, *, min_pedestrians: int,
              num_draws: int | None = None, k_threshold: float = 0.7) -> Terms:
    """One-step-ahead PSIS-LFO per training pedestrian from the ``min_pedestrians``-th in time
    (module docstring): ``elpd_i = log sum_s w_s^(i) p(y_i | y_<i, theta_s)`` with
    ``log w^(i) = log r - sum_{t(j) >= t(i)} log p(y_j | y_<j, theta)`` smoothed. ``num_draws``:
    draws used (evenly thinned; the dense chain rule costs an ``n x n`` Cholesky per draw)."""
    from scipy.special import logsumexp

    from crowdgp.inference.posterior_groups import first_frames, sequential_log_likelihood

    first = first_frames(goal_data)
    k_all = len(next(iter(fitted.draws.values()))["sigma_f"])
    pick = np.arange(k_all) if num_draws is None or num_draws >= k_all else \
        np.round(np.linspace(0, k_all - 1, num_draws)).astype(int)
    thinned = Fitted(fitted.name, fitted.inference, fitted.model,
                     {key: {n: v[pick] for n, v in d.items()} for key, d in fitted.draws.items()},
                     None if fitted.weights is None else {key: w[pick] for key, w in fitted.weights.items()},
                     fitted.seconds)

    def chain(d, gp):
        times = np.array([first[int(p)] for p in gp.pedestrians])
        rank = np.argsort(np.argsort(times, kind="stable"), kind="stable")
        return sequential_log_likelihood(d, gp, rank, mean_function="constant", jitter=config.jitter)

    ll, peds = _per_pedestrian(thinned, gps, chain)  # (K, P)
    order = np.argsort([first[int(p)] for p in peds], kind="stable")
    if not 1 <= min_pedestrians < len(order):
        raise ValueError(f"min_pedestrians must be in 1..{len(order) - 1}, got {min_pedestrians}")
    scored = order[min_pedestrians:]
    if ll.shape[0] == 1:
        return Terms(fitted.name, fitted.inference, "lfo", peds[scored], ll[0, scored],
                     np.full(len(scored), np.nan), np.nan, k_threshold, 1)
    base = _log_ratios(thinned, 2 * len(gps))
    base = np.zeros(ll.shape[0]) if base is None else base
    # the future of origin i: every pedestrian from i on (in time)
    future = np.cumsum(ll[:, order[::-1]], axis=1)[:, ::-1]  # future[:, r] = sum over order[r:]
    ratios = base[:, None] - future[:, min_pedestrians:]
    lw, kh = psis_log_weights(ratios)
    elpd = logsumexp(lw + ll[:, scored], axis=0)
    return Terms(fitted.name, fitted.inference, "lfo", peds[scored], elpd, kh, np.nan, k_threshold, ll.shape[0])


#: the NUTS settings of each K-fold refit (per GP; fewer than the full fit's, stated in the report)
KFOLD_NUTS = dict(num_chains=2, num_warmup=300, num_samples=300)
KFOLD_NUTS_QUICK = dict(num_chains=1, num_warmup=40, num_samples=40)


def fold_of(goal_data, folds: int) -> dict[int, int]:
    """Each training pedestrian's fold: its rank in time (first frame) modulo ``folds``, so that
    every fold spans the video."""
    from crowdgp.inference.posterior_groups import first_frames

    first = first_frames(goal_data)
    order = sorted(first, key=lambda p: (first[p], p))
    return {p: r % folds for r, p in enumerate(order)}


def without(goal_data, pedestrians) -> object:
    """``goal_data`` without the pairs of ``pedestrians``."""
    from crowdgp.models.features import GoalData, Pairs

    drop = np.asarray(sorted(pedestrians))
    pairs = []
    for p in goal_data.pairs:
        keep = ~np.isin(p.ped_ids, drop)
        pairs.append(Pairs(p.grids[keep], p.velocities[keep], p.ped_ids[keep], p.frames[keep]))
    return GoalData(tuple(pairs), np.asarray([len(np.unique(p.ped_ids)) for p in pairs]))


def _held_out_gp(goal_data, g: int, a: int, train: set, pid: int):
    """GP ``(g, a)`` on the pairs of the pedestrians ``train | {pid}``, padded to that goal's whole
    size (one compiled shape per goal), and the group index of ``pid``."""
    import jax
    import jax.numpy as jnp

    from crowdgp.inference.posterior_groups import GPData
    from crowdgp.models.gp import collapse_pairs

    p = goal_data.pairs[g]
    keep = np.isin(p.ped_ids, sorted(train | {pid}))
    size = len(np.unique(p.grids, axis=0))
    data, layout, values = collapse_pairs(p.grids[keep], p.velocities[keep, a], p.ped_ids[keep], size, len(p.ped_ids))
    one = lambda x: jnp.asarray(x)[None, None]  # noqa: E731
    peds = np.unique(p.ped_ids[keep])
    gp = GPData(jax.tree.map(one, data), jax.tree.map(one, layout), one(values), peds)
    return gp, int(np.flatnonzero(peds == pid)[0])


def kfold_terms(name: str, inference: str, goal_data, config: Config, *, folds: int, nuts: dict | None = None,
                laplace_draws: int = 400, progress: bool = False) -> Terms:
    """Exact K-fold over training pedestrians (module docstring): each fold's pedestrians held
    out, the fit of ``inference`` made again on the others, each held-out pedestrian scored by
    ``log p(y_i | y_train)`` under that refit (its goal's x and y GPs; the draws averaged for
    ``laplace`` (the Gaussian's own draws, as the method predicts with them) and ``nuts``).
    ``nuts``: the refits' sampler settings (default :data:`KFOLD_NUTS`)."""
    import jax
    from scipy.special import logsumexp

    from crowdgp.inference.laplace_fit import fit_laplace
    from crowdgp.inference.map_fit import fit_map
    from crowdgp.inference.nuts_fit import fit_nuts
    from crowdgp.inference.posterior_groups import pointwise_log_likelihood

    assign = fold_of(goal_data, folds)
    goal_of = {int(p): g for g, pairs in enumerate(goal_data.pairs) for p in np.unique(pairs.ped_ids)}
    weak = config.replace(prior="weak")
    terms, peds, draws_used = [], [], 1
    for k in range(folds):
        held = sorted(p for p, f in assign.items() if f == k)
        train_data = without(goal_data, held)
        if inference == "ml":
            draws = point_draws(fit_map(train_data, config.replace(prior="flat")))
        elif inference == "map":
            draws = point_draws(fit_map(train_data, weak))
        elif inference == "laplace":
            start = fit_map(train_data, weak)
            lf = fit_laplace(train_data, weak, start, key=jax.random.fold_in(jax.random.key(config.nuts_seed), k),
                             num_draws=laplace_draws, groups=False)
            draws = tree_draws(lf.posterior)
        elif inference == "nuts":
            nf = fit_nuts(train_data, weak, key=jax.random.fold_in(jax.random.key(config.nuts_seed), k),
                          trim=False, groups=False, **(nuts or KFOLD_NUTS))
            draws = tree_draws(nf.posterior)
        else:
            raise ValueError(f"unknown inference {inference!r}")
        draws_used = len(draws[(0, 0)]["sigma_f"])
        for pid in held:
            g = goal_of[pid]
            train = set(np.unique(train_data.pairs[g].ped_ids).tolist())
            ll = 0.0
            for a in range(2):
                gp, col = _held_out_gp(goal_data, g, a, train, pid)
                ll = ll + pointwise_log_likelihood(draws[(g, a)], gp, mean_function="constant",
                                                   jitter=config.jitter)[0][:, col]
            terms.append(float(logsumexp(ll) - np.log(len(ll))))
            peds.append(pid)
        if progress:
            print(f"{name}: fold {k + 1}/{folds} ({len(held)} pedestrians)", flush=True)
        # every fold compiles programs of its own shapes: free them, or one process runs out of
        # memory mappings (XLA keeps three per compiled program)
        jax.clear_caches()
    peds = np.asarray(peds)
    return Terms(name, inference, "kfold", peds, np.asarray(terms), np.full(len(peds), np.nan), np.nan, np.nan,
                 draws_used)


def paired_elpd(a: Terms, b: Terms) -> tuple[float, float]:
    """``elpd(a) - elpd(b)`` over the same pedestrians and its standard error (``dse``)."""
    ea, eb = a.elpd_i[np.argsort(a.pedestrians)], b.elpd_i[np.argsort(b.pedestrians)]
    if not np.array_equal(np.sort(a.pedestrians), np.sort(b.pedestrians)):
        raise ValueError(f"{a.name} and {b.name} are scored on other pedestrians")
    diff = ea - eb
    return float(diff.sum()), float(np.sqrt(len(diff)) * diff.std())


def compare_rows(terms: Sequence[Terms]) -> list[dict]:
    """``compare.csv`` rows of fits scored by one criterion on the same pedestrians, best first:
    ``elpd``, its ``se`` (``sqrt(P) sd(elpd_i)``, sample sd), ``elpd_diff = elpd - elpd_best`` (zero or
    negative, ``arviz_stats.compare``'s sign) and its ``dse`` (``sqrt(P)`` times the population sd of
    the pointwise differences); the same numbers as ``arviz_stats.loo`` and ``compare`` give."""
    if len({t.criterion for t in terms}) != 1:
        raise ValueError("compare fits under one criterion at a time")
    peds = terms[0].pedestrians
    for t in terms:
        if not np.array_equal(np.sort(t.pedestrians), np.sort(peds)):
            raise ValueError(f"{t.name}: scored on other pedestrians than {terms[0].name}")
    aligned = {t.name: t.elpd_i[np.argsort(t.pedestrians)] for t in terms}
    n = len(peds)
    ranked = sorted(terms, key=lambda t: -float(np.sum(t.elpd_i)))
    best = aligned[ranked[0].name]
    rows = []
    for t in ranked:
        e = aligned[t.name]
        diff = e - best
        k = t.pareto_k[np.isfinite(t.pareto_k)]
        rows.append({
            "fit": t.name, "inference": t.inference, "criterion": t.criterion,
            "elpd": float(e.sum()), "se": float(np.sqrt(n) * e.std(ddof=1)),
            "elpd_diff": float(diff.sum()), "dse": float(np.sqrt(n) * diff.std()) if t is not ranked[0] else 0.0,
            "p": t.p, "max_pareto_k": float(k.max()) if len(k) else np.nan,
            "k_above": int(np.sum(k > t.good_k)) if len(k) else 0, "good_k": t.good_k,
            "pedestrians": n, "draws": t.draws,
        })
    return rows


def loo_pit(fitted: Fitted, gps, config: Config) -> dict[str, NDArray]:
    """LOO-PIT of every training pair per GP, ``{gp_name: (n,)}`` (module docstring): the draws'
    ``Phi(z)`` averaged with each pedestrian's PSIS weights (its leave-one-out terms in that GP;
    a Laplace fit's ``p / q`` ratios added)."""
    from scipy.special import ndtr

    from crowdgp.inference.posterior_groups import gp_name, pointwise_log_likelihood, standardised_residuals

    out = {}
    for g, pair in enumerate(gps):
        for a, gp in enumerate(pair):
            d = fitted.draws[(g, a)]
            z = standardised_residuals(d, gp, mean_function="constant", jitter=config.jitter)  # (K, n)
            n = z.shape[1]
            group = np.asarray(gp.layout.group)[0, 0, :n]
            if z.shape[0] == 1:
                out[gp_name(g, a)] = ndtr(z[0])
                continue
            ll = pointwise_log_likelihood(d, gp, mean_function="constant", jitter=config.jitter)[0]  # (K, P)
            base = 0.0 if fitted.weights is None else np.asarray(fitted.weights[(g, a)])[:, None]
            lw, _ = psis_log_weights(base - ll)
            out[gp_name(g, a)] = np.sum(np.exp(lw[:, group]) * ndtr(z), axis=0)
    return out


# --- held-out forecasts ---------------------------------------------------------------------------

def predictor(fitted: Fitted, config: Config):
    """The method's predictor from a fit: the point (``ml``, ``map``) or its draws (one per Monte
    Carlo sample, evenly thinned: ``laplace``, ``nuts``), as the registered factories build it."""
    import jax.numpy as jnp

    from crowdgp.inference.ours_predictor import OursPredictor
    from crowdgp.models.gp import Hyper

    if fitted.inference in ("ml", "map"):
        return OursPredictor(fitted.model, config, grid_mode="mean", name=fitted.name)
    g_n = 1 + max(g for g, _ in fitted.draws)
    total = len(fitted.draws[(0, 0)]["sigma_f"])
    k = min(config.nuts_predict_draws or config.num_samples, total)
    pick = np.round(np.linspace(0, total - 1, k)).astype(int)

    def stack(name):
        return jnp.asarray(np.stack([np.concatenate([fitted.draws[(g, a)][name][pick] for a in range(2)], axis=2)
                                     for g in range(g_n)], axis=1)[:, :, 0])

    hyper = Hyper(*(stack(n) for n in ("sigma_f", "lengthscale", "sigma_n", "mean")))
    return OursPredictor(fitted.model, config, grid_mode="mean", name=fitted.name, hyper_draws=hyper)


def heldout_samples(scene, config: Config, fits: dict[str, Fitted], samples: xr.Dataset | None = None,
                    *, progress: bool = False) -> tuple[xr.Dataset, list[str]]:
    """Every fit's Monte Carlo forecasts of the test part (``full`` protocol), as ``samples.nc``
    holds them: those in ``samples`` (a run's file) are kept, the others evaluated here with the
    same prediction keys (:func:`crowdgp.analysis.evaluate.prediction_key`). Returns the samples
    of the fits and the names evaluated here."""
    from crowdgp.analysis.evaluate import evaluate
    from crowdgp.analysis.samples import SampleCollector, merge_samples

    have = set()
    parts = []
    if samples is not None:
        meth = samples["method"].values.astype(str)
        proto = samples["protocol"].values.astype(str)
        have = {m for m in fits if np.any((meth == m) & (proto == "full"))}
        if have:
            keep = np.isin(meth, sorted(have)) & (proto == "full")
            gkeep = np.isin(samples["goal_method"].values.astype(str), sorted(have)) & \
                (samples["goal_protocol"].values.astype(str) == "full")
            parts.append(samples.isel(prediction=np.flatnonzero(keep), goal_record=np.flatnonzero(gkeep)))
    missing = [m for m in fits if m not in have]
    if missing:
        collector = SampleCollector(scene, config, missing)
        evaluate(scene, [predictor(fits[m], config) for m in missing], config, protocols=("full",),
                 progress=progress, sink=collector)
        parts.append(collector.dataset(scene.data_hash))
    return (merge_samples(parts) if len(parts) > 1 else parts[0]), missing


def paired_heldout(ds: xr.Dataset, config: Config, names: Sequence[str], reference: str = UNTUNED_METHOD,
                   metrics: Sequence[str] = HELDOUT_METRICS, contrasts: Sequence[tuple[str, str]] = ()) -> list[dict]:
    """Per horizon and metric, each fit's mean and its difference to ``reference`` on the same
    predictions, with the pedestrian-cluster bootstrap interval (:func:`crowdgp.analysis.metrics.paired_bootstrap_ci`);
    then one row per ``(fit, other)`` of ``contrasts``: ``fit - other`` (``reference`` column:
    ``other``)."""
    from crowdgp.analysis.metrics import paired_bootstrap_ci
    from crowdgp.analysis.samples import METRIC_UNITS, score_samples

    scores = score_samples(ds, config.horizons)
    meth = ds["method"].values.astype(str)
    keys = np.stack([ds[k].values for k in ("scenario", "robot_id", "agent_id", "t0_frame")], axis=1)
    index = {}
    for m in names:
        sel = np.flatnonzero(meth == m)
        index[m] = {tuple(row): i for row, i in zip(keys[sel].tolist(), sel.tolist())}
    common = sorted(set.intersection(*(set(v) for v in index.values())))
    if not common:
        raise ValueError(f"no prediction is scored for every fit of {list(names)}")
    agent = np.array([c[2] for c in common])
    rows = []
    for h in config.horizons:
        for metric in metrics:
            vals = {m: scores.per_horizon[h][metric][[index[m][c] for c in common]] for m in names}
            pairs = [(m, reference) for m in names] + [(a, b) for a, b in contrasts if a in vals and b in vals]
            for m, ref in pairs:
                row = {"fit": m, "metric": metric, "horizon": h, "units": METRIC_UNITS[metric],
                       "mean": float(np.mean(vals[m])), "diff": 0.0, "low": 0.0, "high": 0.0,
                       "reference": ref, "predictions": len(common)}
                if m != ref:
                    ci = paired_bootstrap_ci(vals[m], vals[ref], agent, [config.bootstrap_seed, h],
                                             config.bootstrap_samples)
                    row.update(diff=float(np.mean(vals[m] - vals[ref])), low=ci.low, high=ci.high)
                rows.append(row)
    return rows


# --- figures --------------------------------------------------------------------------------------

def _ecdf_panel(ax, u: NDArray, prob: float, rng, label: str, color) -> bool:
    """``ECDF(u) - u`` with the ``prob`` simultaneous band (Sailynoja et al. 2022); inside everywhere?"""
    from arviz_stats.ecdf_utils import ecdf_pit

    points, ecdf, lower, upper = ecdf_pit(np.asarray(u), prob, 1000, rng=rng)
    ax.fill_between(points, lower - points, upper - points, color=color, alpha=0.12, step="post")
    ax.step(points, ecdf - points, where="post", color=color, label=label)
    return bool(np.all((ecdf >= lower - 1e-12) & (ecdf <= upper + 1e-12)))


def plot_loo_pit(pits: dict[str, dict[str, NDArray]], path, *, prob: float = 0.99, seed: int = 0):
    """One panel per GP: each fit's LOO-PIT ECDF difference with its simultaneous band."""
    from crowdgp.analysis.figures import pyplot, save_figure

    plt = pyplot()
    gps = list(next(iter(pits.values())))
    cols = min(4, len(gps))
    rows = -(-len(gps) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False, sharey=True,
                             constrained_layout=True)
    for ax, gp in zip(axes.ravel(), gps):
        for i, (fit, per_gp) in enumerate(pits.items()):
            _ecdf_panel(ax, per_gp[gp], prob, np.random.default_rng(seed), fit, f"C{i}")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title(gp, fontsize=9)
        ax.set_xlabel("LOO-PIT", fontsize=8)
    for ax in axes.ravel()[len(gps):]:
        ax.set_visible(False)
    axes[0][0].set_ylabel("ECDF difference")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"LOO-PIT of the training pairs (pedestrian held out), {prob:.0%} simultaneous bands", fontsize=10)
    return save_figure(fig, path)


def plot_calibration(ds: xr.Dataset, config: Config, names: Sequence[str], path, *, prob: float = 0.99,
                     seed: int = 0):
    """One panel per horizon: the ECDF difference of the truth's HDR level (uniform for a calibrated
    forecast) of each fit's held-out forecasts, with simultaneous bands."""
    from crowdgp.analysis.figures import pyplot, save_figure
    from crowdgp.analysis.samples import score_samples

    plt = pyplot()
    scores = score_samples(ds, config.horizons)
    meth = ds["method"].values.astype(str)
    hs = list(config.horizons)
    fig, axes = plt.subplots(1, len(hs), figsize=(3.2 * len(hs), 2.8), squeeze=False, sharey=True,
                             constrained_layout=True)
    for ax, h in zip(axes[0], hs):
        for i, m in enumerate(names):
            level = scores.hdr_level[h][meth == m]
            _ecdf_panel(ax, level[np.isfinite(level)], prob, np.random.default_rng(seed), m, f"C{i}")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title(f"H = {h}", fontsize=9)
        ax.set_xlabel("HDR level of the truth", fontsize=8)
    axes[0][0].set_ylabel("ECDF difference")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"Held-out calibration (test part, full protocol), {prob:.0%} simultaneous bands", fontsize=10)
    return save_figure(fig, path)


# --- the command ----------------------------------------------------------------------------------

#: the NUTS settings of ``--quick`` when no posterior file is given
QUICK_NUTS = dict(num_chains=2, num_warmup=60, num_samples=60, trim=False)


def _csv(rows: list[dict]) -> str:
    import csv
    import io

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows([{k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()} for r in rows])
    return buf.getvalue()


def _fmt(v, digits=1) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}f}"


def run_compare(scene, config: Config, out: str | Path, *, run_dir: str | Path | None = None,
                posterior: xr.DataTree | None = None, quick: bool = False, laplace_draws: int | None = None,
                lfo_draws: int = 400, min_pedestrians: int = 10, kfold: int = 0, progress: bool = False) -> Path:
    """``crowdgp compare``: fit the four, score them (module docstring), write into ``out``:
    ``compare.csv`` (PSIS-LOO and LFO rows), ``heldout.csv`` (paired held-out scores),
    ``loo_pit.png``, ``calibration.png``, ``compare.md`` and ``run.json``. ``kfold``: also exact
    K-fold over pedestrians with that many folds (:func:`kfold_terms`; refits). ``run_dir``: a
    ``reproduce --inference nuts`` folder whose ``posterior.nc`` and ``samples.nc`` are read
    (methods it lacks are evaluated here); returns the path of ``compare.md``."""
    import json

    from crowdgp.atomic import write_text
    from crowdgp.fileformat import check_data_hash
    from crowdgp.scene import sha256_file
    from crowdgp.inference.posterior_groups import goal_gps
    from crowdgp.provenance import stamp

    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    samples = None
    inputs = {}
    if run_dir is not None:
        from crowdgp.analysis.samples import read_samples
        from crowdgp.inference.posterior_file import load_posterior

        run_dir = Path(run_dir)
        if posterior is None and (run_dir / "posterior.nc").exists():
            loaded = load_posterior(run_dir / "posterior.nc")
            check_data_hash(run_dir / "posterior.nc", loaded.data_hash, scene.data_hash)
            posterior = loaded.tree
            inputs["posterior.nc"] = sha256_file(run_dir / "posterior.nc")
        if (run_dir / "samples.nc").exists():
            samples = read_samples(run_dir / "samples.nc")
            inputs["samples.nc"] = sha256_file(run_dir / "samples.nc")
    if laplace_draws is None:
        laplace_draws = 200 if quick else config.nuts_chains * config.nuts_draws
    fits, goal_data = fit_all(scene, config, posterior=posterior, laplace_draws=laplace_draws,
                              nuts=QUICK_NUTS if quick else None)
    gps = goal_gps(goal_data)
    loo = [loo_terms(f, gps, config) for f in fits.values()]
    lfo = [lfo_terms(f, gps, goal_data, config, min_pedestrians=min_pedestrians, num_draws=lfo_draws)
           for f in fits.values()]
    rows = compare_rows(loo) + compare_rows(lfo)
    kfold_nuts = KFOLD_NUTS_QUICK if quick else KFOLD_NUTS
    pairwise = []
    if kfold:
        kf = {f.name: kfold_terms(f.name, f.inference, goal_data, config, folds=kfold, nuts=kfold_nuts,
                                  laplace_draws=min(laplace_draws, 400), progress=progress) for f in fits.values()}
        rows += compare_rows(list(kf.values()))
        pairwise = [(a, b, *paired_elpd(kf[a], kf[b])) for a, b in
                    ((MAP_METHOD, UNTUNED_METHOD), (NUTS_METHOD, MAP_METHOD), (LAPLACE_METHOD, MAP_METHOD),
                     (NUTS_METHOD, UNTUNED_METHOD))]
    write_text(out / "compare.csv", _csv(rows))
    pits = {name: loo_pit(f, gps, config) for name, f in fits.items()}
    plot_loo_pit(pits, out / "loo_pit.png")
    ds, evaluated = heldout_samples(scene, config, fits, samples, progress=progress)
    held = paired_heldout(ds, config, list(fits), contrasts=CONTRASTS)
    write_text(out / "heldout.csv", _csv(held))
    plot_calibration(ds, config, list(fits), out / "calibration.png")
    seconds = time.perf_counter() - t_start
    md = compare_markdown(rows, held, fits, pits, evaluated=evaluated, run_dir=run_dir, quick=quick,
                          min_pedestrians=min_pedestrians, seconds=seconds, kfold=kfold, kfold_nuts=kfold_nuts,
                          pairwise=pairwise)
    write_text(out / "compare.md", md)
    run = {"command": "compare", "quick": quick, "run": None if run_dir is None else Path(run_dir).name,
           "inputs_sha256": inputs, "laplace_draws": laplace_draws, "lfo_draws": lfo_draws,
           "min_pedestrians": min_pedestrians, "kfold": kfold, "kfold_nuts": kfold_nuts if kfold else None,
           "evaluated_here": evaluated,
           "fit_seconds": {n: f.seconds for n, f in fits.items()}, "seconds": seconds,
           **stamp(config, scene.data_hash)}
    write_text(out / "run.json", json.dumps(run, indent=2) + "\n")
    return out / "compare.md"


def compare_markdown(rows, held, fits, pits, *, evaluated, run_dir, quick, min_pedestrians, seconds, kfold=0,
                     kfold_nuts=None, pairwise=()) -> str:
    """``compare.md``: the tables and what they show, computed from the rows."""
    md = ["# MAP vs full Bayes: the paper's model fitted four ways", "",
          "Same training pedestrians, goals and options; `ours_untuned` is type-II ML (flat priors, the paper), "
          "`ours_map` the weak-prior mode, `ours_laplace` a Gaussian in the unconstrained space around the "
          "weak-prior mode, `ours_nuts` the weak-prior posterior.", ""]
    if quick:
        md += ["Smoke settings (`--quick`): the machinery, not a verdict.", ""]
    sections = [
        ("loo", "Leave one pedestrian out (PSIS-LOO)",
         "Point fits: plug-in terms at the fitted point (optimistic: it saw the held-out pedestrian)."),
        ("lfo", f"Leave future out (one pedestrian ahead, from the {min_pedestrians + 1}th in time)",
         "PSIS-LFO without refits: origins with Pareto k above the threshold are counted in `k > good`.")]
    if kfold:
        sections.append(("kfold", f"Exact {kfold}-fold over pedestrians (refits)",
                         f"Every fit made again without each fold (pedestrians interleaved in time); NUTS refits "
                         f"{kfold_nuts['num_chains']} chains x ({kfold_nuts['num_warmup']} + "
                         f"{kfold_nuts['num_samples']}) per GP; Laplace scored with its own draws."))
    for crit, title, note in sections:
        md += [f"## {title}", "", note, "",
               "| fit | elpd | se | elpd_diff | dse | p | max Pareto k | k > good | draws |",
               "|---|---|---|---|---|---|---|---|---|"]
        for r in (r for r in rows if r["criterion"] == crit):
            md.append(f"| `{r['fit']}` | {_fmt(r['elpd'])} | {_fmt(r['se'])} | {_fmt(r['elpd_diff'])} | "
                      f"{_fmt(r['dse'])} | {_fmt(r['p'])} | {_fmt(r['max_pareto_k'], 2)} | {r['k_above']} | "
                      f"{r['draws']} |")
        md.append("")
    md += ["## What the prior does, and what integrating over it does", ""]
    for crit in [c for c, _, _ in sections]:
        by = {r["fit"]: r for r in rows if r["criterion"] == crit}
        pairs = ((MAP_METHOD, UNTUNED_METHOD, "the weak prior (MAP - ML)"),
                 (NUTS_METHOD, MAP_METHOD, "integrating (NUTS - MAP)"),
                 (LAPLACE_METHOD, MAP_METHOD, "the Laplace approximation (Laplace - MAP)"))
        for a, b, what in pairs:
            d = by[a]["elpd_diff"] - by[b]["elpd_diff"]
            md.append(f"- {crit.upper()}, {what}: {d:+.1f} nats")
    md += ["", "(Under LOO, differences of the point fits' plug-in terms against the posterior fits' favour "
           "the point fits: their terms are optimistic. K-fold refits every fit alike.)", "",
           "## Held-out forecasts (test part, `full` protocol)", "",
           f"Paired on {held[0]['predictions']} predictions scored for every fit; difference to "
           f"`{held[0]['reference']}` with a 95% pedestrian-cluster bootstrap interval."
           + (f" Evaluated here: {', '.join(f'`{e}`' for e in evaluated)}." if evaluated else ""), "",
           "| metric | H | " + " | ".join(f"`{f}`" for f in fits) + " |",
           "|---|---|" + "---|" * len(fits)]
    reference = held[0]["reference"]
    horizons = sorted({r["horizon"] for r in held})
    for metric in HELDOUT_METRICS:
        for h in horizons:
            cells = []
            for f in fits:
                r = next(x for x in held if x["fit"] == f and x["metric"] == metric and x["horizon"] == h
                         and x["reference"] == reference)
                cells.append(f"{r['mean']:.3f}" if f == r["reference"]
                             else f"{r['mean']:.3f} ({r['diff']:+.3f} [{r['low']:+.3f}, {r['high']:+.3f}])")
            md.append(f"| {metric} | {h} | " + " | ".join(cells) + " |")
    contrasts = list(dict.fromkeys((r["fit"], r["reference"]) for r in held if r["reference"] != reference))
    if contrasts:
        md += ["", "### What integrating does at the weak prior", "",
               "The same predictions, paired: each contrast with its 95% pedestrian-cluster bootstrap interval.", "",
               "| metric | H | " + " | ".join(f"`{a}` - `{b}`" for a, b in contrasts) + " |",
               "|---|---|" + "---|" * len(contrasts)]
        for metric in HELDOUT_METRICS:
            for h in horizons:
                cells = []
                for a, b in contrasts:
                    r = next(x for x in held if x["fit"] == a and x["reference"] == b and x["metric"] == metric
                             and x["horizon"] == h)
                    cells.append(f"{r['diff']:+.3f} [{r['low']:+.3f}, {r['high']:+.3f}]")
                md.append(f"| {metric} | {h} | " + " | ".join(cells) + " |")
    md += ["", "## What it shows", ""] + _findings(rows, held, reference, max(horizons))
    md += [f"- Exact {kfold}-fold ELPD, `{a}` - `{b}`: {d:+.1f} nats (se {se:.1f}) over the same pedestrians."
           for a, b, d, se in pairwise]
    md += ["", "## Calibration", "",
           "`loo_pit.png`: the LOO-PIT ECDF difference of the training pairs per GP; `calibration.png`: the "
           "ECDF difference of the truth's HDR level in the held-out forecasts. Both with 99% simultaneous "
           "bands.", ""]
    from scipy.stats import kstest

    md += ["| fit | LOO-PIT KS p (pooled pairs) |", "|---|---|"]
    for f, per_gp in pits.items():
        u = np.concatenate(list(per_gp.values()))
        md.append(f"| `{f}` | {kstest(u, 'uniform').pvalue:.3g} |")
    md += ["", f"Wall time {seconds:.0f} s" + (f"; reads `{Path(run_dir).name}`." if run_dir is not None else "."), ""]
    return "\n".join(md)


def _findings(rows: list[dict], held: list[dict], reference: str, horizon: int) -> list[str]:
    """Sentences computed from the rows: how reliable each criterion is, and the held-out effects
    of the prior and of integrating over it at ``horizon``."""
    out = []
    for crit, label in (("loo", "PSIS-LOO"), ("lfo", "PSIS-LFO")):
        for r in rows:
            if r["criterion"] == crit and r["draws"] > 1 and r["k_above"]:
                out.append(f"- {label} of `{r['fit']}` is unreliable: Pareto k above {r['good_k']:.2f} for "
                           f"{r['k_above']} of its {'pedestrians' if crit == 'loo' else 'origins'} "
                           f"(largest {r['max_pareto_k']:.2f}); its ELPD is not evidence either way.")
    effects = ((MAP_METHOD, reference, "the weak prior"), (NUTS_METHOD, MAP_METHOD, "integrating (NUTS)"),
               (LAPLACE_METHOD, MAP_METHOD, "integrating (Laplace)"))
    for a, b, what in effects:
        parts = []
        for metric in HELDOUT_METRICS:
            r = next((x for x in held if x["fit"] == a and x["reference"] == b and x["metric"] == metric
                      and x["horizon"] == horizon), None)
            if r is None:
                continue
            sure = "excludes 0" if r["low"] > 0 or r["high"] < 0 else "includes 0"
            parts.append(f"{metric} {r['diff']:+.3f} [{r['low']:+.3f}, {r['high']:+.3f}] ({sure})")
        if parts:
            out.append(f"- Held out, H = {horizon}, {what} (`{a}` - `{b}`): " + "; ".join(parts) + ".")
    return out
