"""Laplace approximation of the interaction GPs' weak-prior posterior (Vemula et al. 2017, eq. 4).

For each GP (one goal, one axis) the posterior of :func:`crowdgp.models.interaction.interaction_model`
under the weak priors is approximated by a Gaussian in NumPyro's unconstrained space (log
``sigma_f``, log lengthscales, log ``sigma_n``, the mean as it is):

    q(z) = N(z | z*, H^-1),    H = -d^2/dz^2 log p(z | y) at z*,

where ``log p(z | y)`` is the model's log joint *including* the log-Jacobian of the transform
(NumPyro's potential energy, negated). Its centre ``z*`` is the mode of that unconstrained
density, reached by L-BFGS from the weak-prior MAP (``ours_map``, :mod:`crowdgp.inference.map_fit`):
the MAP is the mode over the natural parameters, and the two differ by the Jacobian's pull
(``log sigma`` each), which the file records as ``start_distance`` (Euclidean, unconstrained).
Not at the type-II ML point: there many lengthscales sit at their bounds, where the flat-prior
density has no curvature to expand.

Draws ``z_s = z* + L eps_s`` (``L L' = H^-1``) are pushed to the constrained sites and get the
same groups as a NUTS posterior (:mod:`crowdgp.inference.posterior_groups`); ``sample_stats``
holds ``lp`` (``log p(z_s | y)`` up to its constant) and ``log_q`` (``log q(z_s)``), the two
densities ``arviz_stats.loo_approximate_posterior`` corrects PSIS-LOO with. A GP whose Hessian
has eigenvalues at or below zero (a flat direction) gets them raised to ``min_eigenvalue`` and
the count recorded (``clipped``): the approximation is then wider than any curvature there.

The tree has the layout of :mod:`crowdgp.inference.nuts_fit` (one chain; one child per GP, the
joint view at the root), so every reader of a posterior file reads it.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
import xarray as xr
from numpy.typing import NDArray

from crowdgp.config import Config
from crowdgp.inference.map_fit import AXES, InteractionFit, goal_pairs
from crowdgp.inference.posterior_groups import GPData, gp_data, gp_groups, joint_tree
from crowdgp.models.features import GoalData
from crowdgp.models.interaction import interaction_model
from crowdgp.workers import blas_one_thread

#: the smallest curvature a Laplace approximation keeps (eigenvalues of ``H`` below it are raised)
MIN_EIGENVALUE = 1e-6


class Gaussian(NamedTuple):
    """A Laplace approximation in the unconstrained space of a model.

    Attributes:
        mode: ``(D,)`` the centre ``z*``. cov: ``(D, D)`` ``H^-1``. chol: its lower Cholesky factor.
        log_density: ``log p(z* | y)`` (the negated potential energy, constant dropped).
        start_distance: ``|z* - z_start|``. grad_norm: the gradient's norm at ``z*``.
        clipped: eigenvalues of ``H`` raised to :data:`MIN_EIGENVALUE`.
    """

    mode: NDArray[np.float64]
    cov: NDArray[np.float64]
    chol: NDArray[np.float64]
    log_density: float
    start_distance: float
    grad_norm: float
    clipped: int


def laplace(potential, start: NDArray, *args, min_eigenvalue: float = MIN_EIGENVALUE,
            max_iter: int = 500) -> Gaussian:
    """The Laplace approximation of ``exp(-potential(z, *args))`` over ``z`` in ``R^D``, centred at
    the mode that L-BFGS reaches from ``start`` (module docstring).

    Args:
        potential: ``((D,), *args) -> ()`` a jittable JAX function (the negated log density);
            ``args`` are traced, so one compilation serves every data of the same shapes.
        start: ``(D,)`` the starting point.
    """
    value_and_grad, hessian = _derivatives(potential)

    def fun(z):
        v, g = value_and_grad(jnp.asarray(z), *args)
        return float(v), np.asarray(g, np.float64)

    start = np.asarray(start, np.float64)
    res = scipy.optimize.minimize(fun, start, jac=True, method="L-BFGS-B",
                                  options={"maxiter": max_iter, "gtol": 1e-9, "ftol": 1e-15})
    mode = np.asarray(res.x)
    value, grad = fun(mode)
    hess = np.asarray(hessian(jnp.asarray(mode), *args))
    hess = 0.5 * (hess + hess.T)
    vals, vecs = np.linalg.eigh(hess)
    clipped = int(np.sum(vals < min_eigenvalue))
    vals = np.maximum(vals, min_eigenvalue)
    cov = (vecs / vals) @ vecs.T
    cov = 0.5 * (cov + cov.T)
    return Gaussian(mode, cov, np.linalg.cholesky(cov), -value, float(np.linalg.norm(mode - start)),
                    float(np.linalg.norm(grad)), clipped)


@functools.cache
def _derivatives(potential):
    return jax.jit(jax.value_and_grad(potential)), jax.jit(jax.hessian(potential))


def gaussian_draws(key, q: Gaussian, num_draws: int) -> tuple[NDArray, NDArray]:
    """``num_draws`` points of ``q`` ``(K, D)`` and their ``log q`` ``(K,)``."""
    eps = np.asarray(jax.random.normal(key, (num_draws, len(q.mode)), dtype=jnp.float64))
    z = q.mode + eps @ q.chol.T
    logdet = 2.0 * np.sum(np.log(np.diagonal(q.chol)))
    log_q = -0.5 * np.sum(eps**2, axis=1) - 0.5 * logdet - 0.5 * len(q.mode) * np.log(2 * np.pi)
    return z, log_q


# --- one GP of the interaction model in NumPyro's unconstrained space (data as traced arguments)

def _model(mean_function: str, jitter: float):
    return functools.partial(interaction_model, mean_function=mean_function, prior="weak", jitter=jitter)


def _unravel(z, num_cells: int, mean_function: str) -> dict:
    from jax.flatten_util import ravel_pytree

    template = {"sigma_f": jnp.zeros((1, 1)), "sigma_n": jnp.zeros((1, 1)),
                "lengthscale": jnp.zeros((1, 1, num_cells))}
    if mean_function == "constant":
        template["mean"] = jnp.zeros((1, 1))
    return ravel_pytree(template)[1](z)


@functools.cache
def _gp_potential(mean_function: str, jitter: float):
    """``(z, data, layout, velocity) -> potential energy`` of one GP (batch ``(1, 1)``)."""
    from numpyro.infer.util import potential_energy

    def potential(z, data, layout, velocity):
        params = _unravel(z, data.inputs.shape[-1], mean_function)
        return potential_energy(_model(mean_function, jitter), (data, layout, velocity), {}, params)

    return potential


@functools.partial(jax.jit, static_argnames=("mean_function", "jitter"))
def _constrain_draws(z, data, layout, velocity, mean_function: str, jitter: float):
    """Draws ``(K, D)`` -> constrained sites ``(K, 1, 1[, cell])`` (deterministic ones too) and
    their ``log p(z | y)`` ``(K,)`` (constant dropped)."""
    from numpyro.infer.util import constrain_fn

    model, args = _model(mean_function, jitter), (data, layout, velocity)
    potential = _gp_potential(mean_function, jitter)

    def one(zi):
        sites = constrain_fn(model, args, {}, _unravel(zi, data.inputs.shape[-1], mean_function),
                             return_deterministic=True)
        return sites, -potential(zi, data, layout, velocity)

    return jax.vmap(one)(z)


def _unconstrain(point: dict, gp: GPData, mean_function: str, jitter: float) -> NDArray:
    from jax.flatten_util import ravel_pytree
    from numpyro.infer.util import unconstrain_fn

    names = ("sigma_f", "sigma_n", "lengthscale") + (("mean",) if mean_function == "constant" else ())
    z = unconstrain_fn(_model(mean_function, jitter), (gp.data, gp.layout, gp.velocity), {},
                       {k: point[k] for k in names})
    return np.asarray(ravel_pytree(z)[0])


class LaplaceFit(NamedTuple):
    """Result of :func:`fit_laplace`.

    Attributes:
        posterior: the ``DataTree`` (module docstring), :class:`~crowdgp.inference.nuts_fit.NutsFit`'s
            layout with one chain. fit: the MAP it started from (``ours_map``; for conditioning).
        gaussians: ``{(g, a): Gaussian}``. log_ratios: ``{(g, a): (K,)}`` ``log p - log q`` of each
        GP's draws (the importance ratios to its posterior, constant dropped).
        seconds: wall time, s. goal_data: the training pairs.
    """

    posterior: xr.DataTree
    fit: InteractionFit
    gaussians: dict
    log_ratios: dict
    seconds: float
    goal_data: GoalData


class _Done(NamedTuple):
    g: int
    a: int
    posterior: xr.Dataset
    stats: xr.Dataset
    groups: dict


def fit_laplace(goal_data: GoalData, config: Config, start: InteractionFit, *, key, num_draws: int = 1000,
                num_prior_draws: int | None = None, groups: bool = True) -> LaplaceFit:
    """The Laplace approximation of every GP's weak-prior posterior, from the MAP ``start``.

    Args:
        goal_data: the training pairs by true goal (:func:`crowdgp.models.features.pairs_by_goal`).
        config: model options (``mean_function``, ``jitter``).
        start: the weak-prior MAP fit of the same data (``config.prior == "weak"``).
        key: a ``jax.random.key``; GP ``(g, a)`` draws with ``fold_in(key, 2 g + a)``.
        num_draws: draws per GP (one chain). num_prior_draws: draws of the ``prior`` groups
            (default ``num_draws``).
        groups: compute the groups beyond ``posterior`` and ``sample_stats`` (pointwise
            log-likelihoods, priors, predictive draws; most of the time). ``False``: the draws
            only, what a predictor needs; the tree then has no child trees.
    """
    if start.prior != "weak":
        raise ValueError(f"the Laplace approximation expands the weak-prior posterior; start is a {start.prior!r} fit")
    t0 = time.perf_counter()
    data, layout, velocity = goal_pairs(goal_data)
    pedestrians = [np.unique(p.ped_ids) for p in goal_data.pairs]
    g_n, _, _, num_cells = data.inputs.shape
    mf = config.mean_function
    done, gaussians, ratios = {}, {}, {}
    with blas_one_thread():
        for g in range(g_n):
            for a in range(2):
                gp = gp_data(data, layout, velocity, pedestrians[g], g, a)
                h = start.hyper
                point = {"sigma_f": h.sigma_f[g, a][None, None], "sigma_n": h.sigma_n[g, a][None, None],
                         "lengthscale": h.lengthscale[g, a][None, None], "mean": h.mean[g, a][None, None]}
                args = (gp.data, gp.layout, gp.velocity)
                q = laplace(_gp_potential(mf, config.jitter), _unconstrain(point, gp, mf, config.jitter), *args)
                k = jax.random.fold_in(key, 2 * g + a)
                z, log_q = gaussian_draws(jax.random.fold_in(k, 0), q, num_draws)
                sites, lp = _constrain_draws(jnp.asarray(z), *args, mean_function=mf, jitter=config.jitter)
                lp = np.asarray(lp)
                samples = {name: np.asarray(v)[None] for name, v in sites.items() if name != "velocity"}
                extra = gp_groups(jax.random.fold_in(k, 1), samples, gp, mean_function=mf, jitter=config.jitter,
                                  num_prior_draws=num_draws if num_prior_draws is None else num_prior_draws
                                  ) if groups else {}
                post = _posterior_dataset(samples, g, a, num_cells)
                stats = xr.Dataset({"lp": (("chain", "draw"), lp[None]), "log_q": (("chain", "draw"), log_q[None])})
                stats = stats.expand_dims({"goal": [g], "axis": [AXES[a]]}).transpose("chain", "draw", "goal", "axis")
                done[(g, a)] = _Done(g, a, post, stats, extra)
                gaussians[(g, a)] = q
                ratios[(g, a)] = lp - log_q
    # the joint q and target are products over the independent GPs: draw d of every GP is joint draw d
    tree = joint_tree(done, goal_data, data, mf, groups=groups,
                      root_stats=lambda st: xr.Dataset({k: st[k].sum(("goal", "axis")) for k in ("lp", "log_q")}))
    seconds = time.perf_counter() - t0
    tree.attrs.update(
        inference="Laplace approximation in the unconstrained space, one per GP", mean_function=mf, prior="weak",
        num_chains=1, num_samples=num_draws, wall_seconds=seconds,
        start_distance=np.ravel([[gaussians[(g, a)].start_distance for a in range(2)] for g in range(g_n)]),
        grad_norm=np.ravel([[gaussians[(g, a)].grad_norm for a in range(2)] for g in range(g_n)]),
        clipped=np.ravel([[gaussians[(g, a)].clipped for a in range(2)] for g in range(g_n)]),
    )
    return LaplaceFit(tree, start, gaussians, ratios, seconds, goal_data)


def _posterior_dataset(samples: dict, g: int, a: int, num_cells: int) -> xr.Dataset:
    """One GP's draws ``(1, K, 1, 1, ...)`` as a Dataset ``(chain, draw, goal, axis[, cell])``."""
    out = {}
    for name, v in samples.items():
        arr = np.asarray(v)
        dims = ("chain", "draw", "goal", "axis") + (("cell",) if name == "lengthscale" else ())
        out[name] = (dims, arr.reshape(arr.shape[:2] + (1, 1) + arr.shape[4:]))
    return xr.Dataset(out, coords={"goal": [g], "axis": [AXES[a]], "cell": np.arange(num_cells)})


def run_laplace_fit(scene, config: Config, *, num_draws: int | None = None, seed: int | None = None,
                    groups: bool = True) -> LaplaceFit:
    """The weak-prior MAP of the paper's training split (``config.prior`` set to ``"weak"``), then
    :func:`fit_laplace` from it (draws: ``config.nuts_chains x config.nuts_draws`` unless given; key:
    ``config.nuts_seed``; ``groups``: as there)."""
    from crowdgp.inference.training import train

    config = config.replace(prior="weak")
    trained = train(scene, config)
    n = num_draws if num_draws is not None else config.nuts_chains * config.nuts_draws
    return fit_laplace(trained.goal_data, config, trained.fit,
                       key=jax.random.key(config.nuts_seed if seed is None else seed), num_draws=n, groups=groups)
