"""MAP / type-II maximum-likelihood fit of the 2G interaction GPs (Vemula et al. 2017, Sec. IV-C).

The objective is the NumPyro model's own log joint density (:mod:`crowdgp.models.interaction`),
computed from the collapsed sufficient statistics (:func:`~crowdgp.models.interaction.collapsed_log_joint`,
tested equal to ``numpyro.infer.util.log_density`` of the model on the raw velocities): log marginal
likelihood (eq. 4) plus log prior (zero with ``prior="flat"``, the paper's type-II ML). Each GP is optimised on its own (the joint
objective is a sum of independent terms) over log-hyperparameters with scipy's L-BFGS-B on the
jitted JAX value and gradient, within the config's bounds; ``map_restarts`` extra starts (the
first from unit scales, the others from jittered points), the best optimum kept. (``jax.scipy.optimize.minimize`` BFGS was seen to stop
early on this problem; L-BFGS-B with bounds does not.)

Every start is run twice, in the two coordinate systems of :data:`COORDINATES`: log standard
deviations of ``sigma_f`` and ``sigma_n`` (ours), and log variances (scikit-learn's ``theta``).
The two end in different basins from the same start (the objective is multimodal in the 16
lengthscales). On the paper's training set, log standard deviations alone stayed 0.04 nats below
scikit-learn's optimum on goal 3 x (the zero-mean model of ``crowdgp benchmark``) and 0.03 below
the best of both on goal 0 (the default model); log variances alone stayed 0.07 below it on goal
1 y (default model). Each GP is optimised on its own
distinct grids only (:func:`own_data`): the padding of :func:`collapse_goal_data` to the largest
goal is masked out exactly, but costs the small goals up to (128/15)^3 in every Cholesky.

The MAP is the mode of the density over the natural parameters (sigma_f, lengthscales, sigma_n,
mean); the log transform is only the optimiser's coordinates (no Jacobian is added).
"""

from __future__ import annotations

import functools
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
from numpy.typing import NDArray

from crowdgp.config import Config
from crowdgp.models.features import GoalData
from crowdgp.models.gp import Collapsed, Hyper, PairLayout, collapse_pairs, data_mean
from crowdgp.models.interaction import collapsed_log_joint
from crowdgp.numerics import require_x64

AXES = ("x", "y")
#: the optimiser's coordinates of ``sigma_f`` and ``sigma_n`` (the lengthscales are always log)
COORDINATES = ("log_sd", "log_variance")


class InteractionFit(NamedTuple):
    """The fitted local interaction model.

    Attributes:
        hyper: :class:`Hyper` with arrays of batch shape ``(G, 2)`` (lengthscale ``(G, 2, M^2)``).
        data: the collapsed training pairs, batch ``(G, 2)`` (kept for conditioning on training
            pairs and for the learned-behaviour figure).
        log_marginal: ``(G, 2)`` eq. 4 at the optimum. objective: ``(G, 2)`` log joint optimum.
        converged: ``(G, 2)`` bool, L-BFGS-B reported success.
        num_peds: ``(G,)`` training pedestrians per goal. num_pairs: ``(G,)``.
        num_distinct: ``(G,)`` distinct occupancy grids per goal.
        mean_function, prior: the model options fitted.
    """

    hyper: Hyper
    data: Collapsed
    log_marginal: NDArray[np.float64]
    objective: NDArray[np.float64]
    converged: NDArray[np.bool_]
    num_peds: NDArray[np.int64]
    num_pairs: NDArray[np.int64]
    num_distinct: NDArray[np.int64]
    mean_function: str
    prior: str

    @property
    def num_goals(self) -> int:
        return int(self.log_marginal.shape[0])


def collapse_goal_data(goal_data: GoalData) -> Collapsed:
    """Collapse every goal's pairs per axis and stack to batch ``(G, 2)``, padded to one size."""
    return goal_pairs(goal_data)[0]


def goal_pairs(goal_data: GoalData) -> tuple[Collapsed, PairLayout, jax.Array]:
    """The data of :func:`crowdgp.models.interaction.interaction_model`, batch ``(G, 2)``: the
    collapsed grids (:func:`collapse_goal_data`), the layout of the raw pairs (pedestrians as
    groups) and the raw velocities ``(G, 2, n)`` px/step, padded to the largest goal."""
    size = max(len(np.unique(p.grids, axis=0)) for p in goal_data.pairs)
    num_pairs = max(len(p.velocities) for p in goal_data.pairs)
    per_goal = [
        [collapse_pairs(p.grids, p.velocities[:, a], p.ped_ids, size, num_pairs) for a in range(2)]
        for p in goal_data.pairs
    ]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *[jax.tree.map(lambda *ys: jnp.stack(ys), *g) for g in per_goal])


def _unpack(u, num_cells: int, mean_function: str):
    sites = {
        "sigma_f": jnp.exp(u[0]).reshape(1, 1),
        "lengthscale": jnp.exp(u[1 : 1 + num_cells]).reshape(1, 1, num_cells),
        "sigma_n": jnp.exp(u[1 + num_cells]).reshape(1, 1),
    }
    if mean_function == "constant":
        sites["mean"] = u[2 + num_cells].reshape(1, 1)
    return sites


@functools.partial(jax.jit, static_argnames=("mean_function", "prior", "jitter"))
def _neg_log_joint(u, data_one: Collapsed, mean_function: str, prior: str, jitter: float):
    num_cells = data_one.inputs.shape[-1]
    params = _unpack(u, num_cells, mean_function)
    return -collapsed_log_joint(params, data_one, mean_function=mean_function, prior=prior, jitter=jitter)


_value_and_grad = jax.jit(
    jax.value_and_grad(_neg_log_joint), static_argnames=("mean_function", "prior", "jitter")
)


def _fitted_mean(optimised, data: Collapsed, mean_function: str):
    """The ``(G, 2)`` means of a fit: optimised (``"constant"``), the data's count-weighted mean
    (``"fixed"``, untouched by the optimiser) or zero."""
    if mean_function == "constant":
        return jnp.asarray(optimised)
    if mean_function == "fixed":
        return data_mean(data)
    return jnp.zeros(np.shape(optimised))


def log_marginal(hyper: Hyper, data: Collapsed, jitter: float) -> NDArray[np.float64]:
    """Eq. 4 of every GP: batch ``(G, 2)``."""
    from crowdgp.models.gp import log_marginal_collapsed

    fn = jax.vmap(jax.vmap(lambda h, d: log_marginal_collapsed(h, d, jitter)))
    return np.asarray(fn(hyper, data))


def _initial_point(data_one: Collapsed, num_cells: int, mean_function: str) -> NDArray:
    counts = np.asarray(data_one.counts).ravel()
    means = np.asarray(data_one.mean).ravel()
    mask = np.asarray(data_one.mask).ravel()
    w = counts[mask]
    mu = float(np.sum(w * means[mask]) / np.sum(w))
    ss = float(np.sum(np.asarray(data_one.within_ss)) + np.sum(w * (means[mask] - mu) ** 2))
    std = max(np.sqrt(ss / np.sum(w)), 1e-2)
    u = [np.log(std), *np.full(num_cells, np.log(2.0)), np.log(std / 2.0)]
    if mean_function == "constant":
        u.append(mu)
    return np.asarray(u, dtype=np.float64)


def _bounds(config: Config, num_cells: int, mean_function: str) -> list[tuple[float, float]]:
    lb = [tuple(np.log(config.sigma_f_bounds))]
    lb += [tuple(np.log(config.lengthscale_bounds))] * num_cells
    lb += [tuple(np.log(config.sigma_n_bounds))]
    if mean_function == "constant":
        lb += [(-1e3, 1e3)]
    return lb


def _starts(data_one: Collapsed, config: Config, rng: np.random.Generator) -> list[NDArray]:
    """The L-BFGS-B starting points of one GP (log-parameters), drawing from ``rng``."""
    num_cells = data_one.inputs.shape[-1]
    bounds = _bounds(config, num_cells, config.mean_function)
    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])
    u0 = _initial_point(data_one, num_cells, config.mean_function)
    # restart 1 (if any) from unit scales, the default start of scikit-learn's kernels (sigma_f =
    # sigma_n = 1 px/step, lengthscales 2): the other basin that the data-scaled start can miss
    # (without it, on 2 of 8 ETH GPs scikit-learn's optimum was 0.05-0.08 nats higher);
    # the rest from the data-scaled start jittered by N(0, 1) in log space
    unit = u0.copy()
    unit[0], unit[num_cells + 1] = 0.0, 0.0
    jittered = [np.clip(u0 + rng.normal(0.0, 1.0, size=u0.shape), lo, hi) for _ in range(config.map_restarts)]
    return [u0] + ([np.clip(unit, lo, hi)] + jittered[1:] if config.map_restarts else [])


def own_data(data_one: Collapsed) -> Collapsed:
    """``data_one`` (batch ``(1, 1)``) cut to its real groups: the padding rows of
    :func:`collapse_goal_data` (masked, after the real ones) dropped. The objective is the same
    up to float round-off."""
    mask = np.asarray(data_one.mask).reshape(-1)
    n = int(mask.sum())
    if not mask[:n].all():
        raise ValueError("collapsed data: padding rows must follow the real groups")
    return jax.tree.map(lambda x: x[:, :, :n], data_one)


def _coordinate_scale(num_params: int, num_cells: int, coordinates: str) -> NDArray:
    """Optimiser coordinates ``t = scale * u`` of the log-parameters ``u``: 2 on ``sigma_f`` and
    ``sigma_n`` for log variances, else 1."""
    if coordinates not in COORDINATES:
        raise ValueError(f"coordinates must be one of {COORDINATES}, got {coordinates!r}")
    scale = np.ones(num_params)
    if coordinates == "log_variance":
        scale[0] = scale[num_cells + 1] = 2.0
    return scale


def _optimise(data_one: Collapsed, config: Config, start: NDArray,
              coordinates: str = "log_sd") -> scipy.optimize.OptimizeResult:
    """One L-BFGS-B run of one GP from ``start`` (log-parameters) within the config's bounds,
    in ``coordinates`` (:data:`COORDINATES`); ``x`` of the result is in log-parameters."""
    num_cells = data_one.inputs.shape[-1]
    mf, prior, jitter = config.mean_function, config.prior, config.jitter
    scale = _coordinate_scale(len(start), num_cells, coordinates)

    def fun(t):
        val, grad = _value_and_grad(jnp.asarray(t / scale), data_one, mf, prior, jitter)
        val = float(val)
        if not np.isfinite(val):
            return 1e30, np.zeros_like(t)
        return val, np.asarray(grad, dtype=np.float64) / scale

    bounds = [(lo * c, hi * c) for (lo, hi), c in zip(_bounds(config, num_cells, mf), scale)]
    res = scipy.optimize.minimize(
        fun, np.asarray(start) * scale, jac=True, method="L-BFGS-B", bounds=bounds,
        options={"maxiter": 2000, "maxfun": 4000, "ftol": 1e-12, "gtol": 1e-7},
    )
    res.x = res.x / scale  # exact: the scale is a power of two
    return res


def _best(results) -> tuple[NDArray, float, bool]:
    """The lowest objective of several runs (the first of equals, in start order)."""
    best = None
    for res in results:
        if best is None or res.fun < best.fun:
            best = res
    return best.x, float(best.fun), bool(best.success)


def _runs(data_one: Collapsed, config: Config, rng: np.random.Generator) -> list[tuple[NDArray, str]]:
    """Every (start, coordinates) of one GP, in the order the best of equals is picked."""
    return [(u, c) for u in _starts(data_one, config, rng) for c in COORDINATES]


def fit_one(data_one: Collapsed, config: Config, rng: np.random.Generator) -> tuple[NDArray, float, bool]:
    """Optimise one GP; ``data_one`` has batch ``(1, 1)``. Returns (log-params, objective, ok)."""
    own = own_data(data_one)
    return _best(_optimise(own, config, u, c) for u, c in _runs(own, config, rng))


def fit_threads(threads: int | None) -> int:
    """The L-BFGS-B runs :func:`fit_map` makes at once for ``threads`` (default: the CPU count)."""
    return max(1, threads if threads is not None else (os.cpu_count() or 1))


def fit_map(goal_data: GoalData, config: Config, *, threads: int | None = None) -> InteractionFit:
    """Fit all 2G GPs by MAP (type-II ML with ``config.prior == "flat"``).

    Args:
        goal_data: training pairs by true goal (:func:`crowdgp.models.features.pairs_by_goal`).
        config: model options (mean function, prior, bounds, restarts, jitter, seed).
        threads: optimisations run at once (default: the CPU count). Every start of every GP is
            its own L-BFGS-B run; the starts are drawn first, in one fixed order, so the result
            does not depend on ``threads`` (JAX releases the GIL while it computes).
    """
    require_x64()
    data = collapse_goal_data(goal_data)
    num_goals = data.inputs.shape[0]
    num_cells = data.inputs.shape[-1]
    rng = np.random.default_rng(config.map_seed)
    us = np.zeros((num_goals, 2, num_cells + 3))
    obj = np.zeros((num_goals, 2))
    ok = np.zeros((num_goals, 2), bool)
    tasks = []  # (g, a, that GP's own data, its runs), the starts drawn in the order (g, a)
    for g in range(num_goals):
        for a in range(2):
            one = own_data(jax.tree.map(lambda x, g=g, a=a: x[g : g + 1, a : a + 1], data))
            tasks.append((g, a, one, _runs(one, config, rng)))
    runs = [(i, one, u, c) for i, (_, _, one, task_runs) in enumerate(tasks) for u, c in task_runs]
    threads = fit_threads(threads)
    # compile here, once per data shape (one per goal): tracing runs NumPyro's effect handlers,
    # whose stack is global, so no two threads may trace at once
    for _, one, u, _ in {r[1].inputs.shape: r for r in runs}.values():
        _value_and_grad(jnp.asarray(u), one, config.mean_function, config.prior, config.jitter)
    if threads == 1:
        results = [_optimise(one, config, u, c) for _, one, u, c in runs]
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=min(threads, len(runs))) as pool:
            results = list(pool.map(lambda r: _optimise(r[1], config, r[2], r[3]), runs))
    for i, (g, a, _, _) in enumerate(tasks):
        u, f, success = _best(res for (j, _, _, _), res in zip(runs, results) if j == i)
        us[g, a, : len(u)] = u
        obj[g, a], ok[g, a] = -f, success
    hyper = Hyper(
        sigma_f=jnp.exp(us[..., 0]),
        lengthscale=jnp.exp(us[..., 1 : 1 + num_cells]),
        sigma_n=jnp.exp(us[..., 1 + num_cells]),
        mean=_fitted_mean(us[..., 2 + num_cells], data, config.mean_function),
    )
    return InteractionFit(
        hyper=hyper,
        data=data,
        log_marginal=log_marginal(hyper, data, config.jitter),
        objective=obj,
        converged=ok,
        num_peds=np.asarray(goal_data.num_peds),
        num_pairs=np.asarray([len(p.velocities) for p in goal_data.pairs]),
        num_distinct=np.asarray([len(np.unique(p.grids, axis=0)) for p in goal_data.pairs]),
        mean_function=config.mean_function,
        prior=config.prior,
    )
