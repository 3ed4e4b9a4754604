"""Full Bayes for crowdgp's motion prior: NUTS on a magnitude-adjusted composite likelihood.

The motion prior (:func:`crowdgp.models.motion_gp.prior.motion_model`) is fitted to a *composite*
likelihood: every training window contributes the marginal predictive density of each of its next
``H`` positions, and windows of one pedestrian overlap. Its MAP is a consistent M-estimate, but the
composite likelihood counts each observation many times (up to ``H`` horizons of up to ``H / stride``
windows), so the plain posterior ``prior x L_c`` is far too narrow (Ribatet, Cooley & Davison 2012,
"Bayesian inference from composite likelihoods, with an application to spatial extremes",
Statistica Sinica 22).

Magnitude adjustment (:func:`composite_adjustment`), at the MAP ``u*`` in the unconstrained
coordinates of the fit (logit phi, log sigma_d, log sigma_u, log sigma_r, log kappa, log pool):

- ``H = -d^2 l_c / du^2`` (the composite log-likelihood's curvature, prior excluded);
- ``J = sum_c s_c s_c^T``, ``s_c = sum_{w in c} d l_w / du`` the score of pedestrian ``c``'s windows
  (pedestrians are the independent clusters, as in the evaluation's bootstrap);
- ``w = p / tr(H^-1 J)`` (``p`` parameters); NUTS samples ``prior x L_c^w``.

Then the adjusted posterior's curvature ``w H`` has the trace of the sandwich information
``H J^-1 H`` relative to ``H`` (both ``tr(H^-1 (.))`` equal ``p``): a single power cannot match
every direction, and :class:`CompositeAdjustment` keeps the eigenvalues of ``H^-1 J``, which say
how unequal the directions are (all equal: the adjustment is exact). On ETH's 50 training
pedestrians they range from 0.09 to 387 (``w = 0.0159``): the composite likelihood overcounts the
information ~60x on average, very unequally.

Curvature adjustment (``adjustment="curvature"``; Ribatet et al. 2012, Sec. 3.2, after Chandler &
Bate 2007): the likelihood is evaluated at ``theta* + C (theta - theta*)`` (:func:`curvature_map`),
``C^T H C = H J^-1 H``, so the adjusted posterior has the sandwich curvature in every informed
direction, not only on average. ``C`` is built in ``H``'s eigenbasis (informed block
``diag(lam)^-1/2 A^1/2``, ``A = H_k J_k^-1 H_k``, symmetric root; identity on the other
directions).

Directions where ``l_c`` curves less than the prior (eigenvalue of ``H`` at most
:data:`PRIOR_PRECISION`; on ETH two: ``sigma_u`` along, whose MAP is ~0.01 px/step, and ``phi``
along, ~1) carry no information to adjust and are left out of both adjustments.

Sampling (:func:`fit_motion_nuts`): NumPyro ``NUTS`` with a dense mass matrix, chains started at
the MAP plus a draw from twice the Laplace covariance of the adjusted posterior (overdispersed
starts, so that R-hat can see a chain that stays elsewhere), ``chain_method="sequential"``. The
result is an ArviZ ``DataTree`` (``posterior`` with dim ``axis`` = along, lateral; ``sample_stats``;
``log_likelihood``, per training pedestrian, untempered, :func:`pedestrian_log_likelihood`; the
adjustment in ``constant_data``), saved to netCDF by :func:`save_motion_posterior`.

The lateral axis of the MAP fit has a second mode (white velocity jitter with no observation noise,
:data:`crowdgp.inference.motion_gp.prior_fit.STARTS`); the chains start in the best mode, and
:func:`fit_motion_nuts` records the adjusted log-joint gap to the other start's optimum.
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr
from crowdgp.inference.motion_gp.prior_fit import MotionFit, MotionWindows, _sites
from crowdgp.models.motion_gp.prior import (
    MotionParams,
    motion_model,
    params_from_sites,
    window_log_likelihood,
)
from jax import Array
from numpy.typing import NDArray

from crowdgp.fileformat import write_netcdf
from crowdgp.config import Config
from crowdgp.errors import ModelFileError
from crowdgp.provenance import netcdf_attrs

KIND = "crowdgp.motion_posterior"
FORMAT_VERSION = 1
AXES = ("along", "lateral")
ADJUSTMENTS = ("magnitude", "curvature", "none")
EXTRA_FIELDS = ("num_steps", "diverging", "energy", "potential_energy", "accept_prob")


class MotionFlags(NamedTuple):
    """Which optional sites the motion model has (:func:`motion_model`'s keyword flags)."""

    use_speed: bool = True
    use_pool: bool = True
    use_speed_noise: bool = False


def coordinate_names(flags: MotionFlags) -> tuple[str, ...]:
    """Names of the unconstrained coordinates, in the order of the fit's vector ``u``."""
    names = [f"{t}({s}[{a}])" for t, s in (("logit", "phi"), ("log", "sigma_d"), ("log", "sigma_u"),
                                             ("log", "sigma_r")) for a in AXES]
    names += [f"log(kappa[{a}])" for a in AXES] * flags.use_speed
    names += [f"log(kappa_r[{a}])" for a in AXES] * flags.use_speed_noise
    names += ["log(pool)"] * flags.use_pool
    return tuple(names)


def unconstrained(params: MotionParams, flags: MotionFlags) -> Array:
    """``MotionParams`` -> the fit's unconstrained vector ``u`` (the inverse of its ``_sites``);
    traceable (a ``jnp`` array)."""
    phi = jnp.asarray(params.phi)
    parts = [jnp.log(phi) - jnp.log1p(-phi), 0.5 * jnp.log(params.q_d), 0.5 * jnp.log(params.q_u),
             0.5 * jnp.log(params.r)]
    if flags.use_speed:
        parts.append(jnp.log(params.kappa))
    if flags.use_speed_noise:
        parts.append(jnp.log(params.kappa_r))
    if flags.use_pool:
        parts.append(jnp.log(jnp.atleast_1d(params.pool)))
    return jnp.concatenate([jnp.ravel(jnp.asarray(p)) for p in parts])


def curvature_map(adj: CompositeAdjustment, flags: MotionFlags):
    """The curvature adjustment's map ``theta -> theta* + C (theta - theta*)`` on ``MotionParams``
    (in the unconstrained coordinates), for :func:`motion_model`'s ``likelihood_at``."""
    c, u_star = jnp.asarray(adj.transform), jnp.asarray(adj.u)

    def at(params: MotionParams) -> MotionParams:
        u = unconstrained(params, flags)
        return params_from_sites(_sites(u_star + c @ (u - u_star), *flags))

    return at


def _window_logliks(u, windows: tuple, flags: MotionFlags):
    """``(W,)`` composite log-likelihood of each window at unconstrained ``u``."""
    params = params_from_sites(_sites(u, *flags))
    return jax.vmap(lambda *w: window_log_likelihood(params, *w))(*windows)


@functools.partial(jax.jit, static_argnames=("flags",))
def _scores_and_hessian(u, windows: tuple, flags: MotionFlags):
    scores = jax.jacrev(_window_logliks)(u, windows, flags)  # (W, p)
    hess = jax.hessian(lambda v: jnp.sum(_window_logliks(v, windows, flags)))(u)
    return scores, hess


#: curvature of the weakest prior in the unconstrained coordinates (``LogNormal(., 1.5)`` sites:
#: ``1 / 1.5^2``): directions where ``l_c`` curves less are informed by the prior, not the data
PRIOR_PRECISION = 1.0 / 1.5**2


class CompositeAdjustment(NamedTuple):
    """The magnitude adjustment of the composite likelihood (module docstring).

    Attributes:
        weight: ``w = k / tr(H_k^-1 J_k)``, the power of the composite likelihood, over the ``k``
            informed directions (``informed``).
        hessian: ``H (p, p)``, the negative Hessian of ``l_c`` at ``u``. score_outer: ``J (p, p)``.
        curvatures: ``(p,)`` eigenvalues of ``H`` (ascending); ``informed (p,)``: above
            :data:`PRIOR_PRECISION`.
        eigenvalues: ``(k,)`` eigenvalues of ``H_k^-1 J_k`` on the informed directions (ascending);
            ``1 / weight`` is their mean; all equal would make the magnitude adjustment exact.
        transform: ``C (p, p)`` of the curvature adjustment: ``C^T H C`` is ``H J^-1 H`` on the
            informed directions and ``H`` on the others (module docstring).
        u: ``(p,)`` the point (the MAP). names: the coordinates. num_clusters: pedestrians.
    """

    weight: float
    hessian: NDArray[np.float64]
    score_outer: NDArray[np.float64]
    curvatures: NDArray[np.float64]
    informed: NDArray[np.bool_]
    eigenvalues: NDArray[np.float64]
    transform: NDArray[np.float64]
    u: NDArray[np.float64]
    names: tuple[str, ...]
    num_clusters: int


def composite_adjustment(windows: MotionWindows, fit: MotionFit, flags: MotionFlags) -> CompositeAdjustment:
    """``w = k / tr(H_k^-1 J_k)`` at the MAP, pedestrians as clusters (module docstring).

    ``H`` need not be definite: where the likelihood is flat (measured on ETH: ``sigma_u`` along,
    whose MAP is ~0.01 px/step, and ``phi`` along, ~1) its curvature is at or below the prior's,
    the adjustment has nothing to correct and those eigen-directions of ``H`` are left out
    (``H_k``, ``J_k``: ``H`` and ``J`` projected on the eigenvectors with eigenvalue above
    :data:`PRIOR_PRECISION`).

    Raises:
        ValueError: fewer than 2 pedestrians, or no direction is informed.
    """
    peds, cluster = np.unique(windows.ped_ids, return_inverse=True)
    if len(peds) < 2:
        raise ValueError(f"composite_adjustment: need windows of >= 2 pedestrians, got {len(peds)}")
    u = np.asarray(unconstrained(fit.params, flags))
    data = tuple(jnp.asarray(a) for a in windows[:5])
    scores, hess = _scores_and_hessian(jnp.asarray(u), data, flags)
    scores, h = np.asarray(scores), -np.asarray(hess)
    h = 0.5 * (h + h.T)
    per_ped = np.zeros((len(peds), len(u)))
    np.add.at(per_ped, cluster, scores)
    j = per_ped.T @ per_ped
    lam, vec = np.linalg.eigh(h)
    informed = lam > PRIOR_PRECISION
    if not informed.any():
        raise ValueError("composite_adjustment: the likelihood curves less than the prior in every "
                         f"direction (eigenvalues of -H: {lam})")
    lk, v = lam[informed], vec[:, informed]  # H_k = diag(lk) on the informed eigenvectors V_k
    # H_k^-1 J_k is similar to the symmetric L^-1/2 V_k^T J V_k L^-1/2: real, non-negative eigenvalues
    vk = v / np.sqrt(lk)
    eig = np.linalg.eigvalsh(vk.T @ j @ vk)
    weight = float(informed.sum()) / float(np.sum(eig))
    # curvature: C_k = lk^-1/2 A^1/2 with A = H_k J_k^-1 H_k (symmetric root), so C_k^T H_k C_k =
    # A; identity on the other directions
    jk = v.T @ j @ v
    target = (lk[:, None] * np.linalg.solve(jk, np.diag(lk)))
    ev, evec = np.linalg.eigh(0.5 * (target + target.T))
    root = (evec * np.sqrt(np.maximum(ev, 0.0))) @ evec.T
    vu = vec[:, ~informed]
    transform = v @ (root / np.sqrt(lk)[:, None]) @ v.T + vu @ vu.T
    return CompositeAdjustment(weight, h, j, lam, informed, eig, transform, u,
                               coordinate_names(flags), len(peds))


class MotionPosterior(NamedTuple):
    """Result of :func:`fit_motion_nuts`.

    Attributes:
        tree: ArviZ ``DataTree``: ``posterior`` (sites ``phi``, ``sigma_d``, ``sigma_u``,
            ``sigma_r``[, ``kappa``, ``kappa_r``] with dims chain, draw, axis; ``pool`` chain,
            draw), ``sample_stats``, ``constant_data`` (the adjustment), attrs (settings, times).
        adjustment: the :class:`CompositeAdjustment` used. seconds: wall time, s.
    """

    tree: xr.DataTree
    adjustment: CompositeAdjustment
    seconds: float


def _site_values(u: NDArray, flags: MotionFlags) -> dict:
    """Unconstrained ``u`` -> NumPyro's unconstrained site values (logit / log, as in the fit)."""
    sites = _sites(jnp.asarray(u), *flags)
    out = {"phi": jnp.log(sites["phi"]) - jnp.log1p(-sites["phi"])}
    out.update({k: jnp.log(v) for k, v in sites.items() if k != "phi"})
    return out


def fit_motion_nuts(windows: MotionWindows, fit: MotionFit, *, key, flags: MotionFlags | None = None,
                    num_chains: int = 4, num_warmup: int = 500, num_samples: int = 500,
                    target_accept: float = 0.8, max_tree_depth: int = 8, weight: float | None = None,
                    chain_method: str = "sequential", adjustment: str = "magnitude",
                    progress: bool = False) -> MotionPosterior:
    """NUTS on ``prior x L_c^w`` from the MAP ``fit`` of the same ``windows`` (module docstring).

    Args:
        windows: training windows (:func:`~crowdgp.inference.motion_gp.prior_fit.motion_windows`).
        fit: their MAP (:func:`~crowdgp.inference.motion_gp.prior_fit.fit_motion` with ``flags``).
        key: a ``jax.random.key`` (chain starts and sampling). flags: the model's optional sites
            (default :class:`MotionFlags`: speed scaling and pooling, as the default fit).
        adjustment: ``"magnitude"`` (the likelihood to the power ``w``), ``"curvature"`` (the
            likelihood at ``theta* + C (theta - theta*)``, :func:`curvature_map`) or ``"none"``
            (the unadjusted, too narrow posterior).
        weight: with ``"magnitude"``, the likelihood's power; ``None``: :func:`composite_adjustment`'s ``w``.
        num_chains, num_warmup, num_samples, target_accept, max_tree_depth: NUTS settings.
    """
    from numpyro.infer import MCMC, NUTS, init_to_value

    for name, value in (("num_chains", num_chains), ("num_samples", num_samples)):
        if int(value) != value or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value}")
    if int(num_warmup) != num_warmup or num_warmup < 0:
        raise ValueError(f"num_warmup must be a non-negative integer, got {num_warmup}")
    flags = MotionFlags() if flags is None else flags
    t0 = time.perf_counter()
    if adjustment not in ADJUSTMENTS:
        raise ValueError(f"adjustment must be one of {ADJUSTMENTS}, got {adjustment!r}")
    adj = composite_adjustment(windows, fit, flags)
    w = (adj.weight if weight is None else float(weight)) if adjustment == "magnitude" else 1.0
    if not w > 0:
        raise ValueError(f"weight must be positive, got {w}")
    data = tuple(jnp.asarray(a) for a in windows[:5])
    at = curvature_map(adj, flags) if adjustment == "curvature" else None
    model = functools.partial(motion_model, likelihood_scale=w, likelihood_at=at, **flags._asdict())
    # overdispersed starts: MAP + N(0, 2 (H_adj + I / 1.5^2)^-1), the prior's log-scale as a floor
    key_init, key_run = jax.random.split(key)
    curv = {"magnitude": w * adj.hessian, "none": adj.hessian,
            "curvature": adj.transform.T @ adj.hessian @ adj.transform}[adjustment]
    lam, vec = np.linalg.eigh(0.5 * (curv + curv.T))
    prec = (vec * np.maximum(lam, 0.0)) @ vec.T + np.eye(len(adj.u)) / 1.5**2
    chol = np.linalg.cholesky(2.0 * np.linalg.inv(prec))
    eps = np.asarray(jax.random.normal(key_init, (num_chains, len(adj.u))))
    starts = adj.u[None] + eps @ chol.T
    init = [_site_values(s, flags) for s in starts]
    init_params = {k: jnp.stack([d[k] for d in init]) for k in init[0]}
    kernel = NUTS(model, dense_mass=True, target_accept_prob=target_accept,
                  max_tree_depth=max_tree_depth,
                  init_strategy=init_to_value(values=params_sites(fit.params, flags)))
    mcmc = MCMC(kernel, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains,
                chain_method=chain_method, progress_bar=progress)
    mcmc.run(key_run, *data, extra_fields=EXTRA_FIELDS,
             init_params=init_params if num_chains > 1 else {k: v[0] for k, v in init_params.items()})
    tree = _to_tree(mcmc, adj, w)
    tree["log_likelihood"] = xr.DataTree(pedestrian_log_likelihood(tree, windows, adjustment=adjustment,
                                                                   likelihood_scale=w))
    seconds = time.perf_counter() - t0
    tree.attrs.update(
        inference=f"NUTS (numpyro), {adjustment}-adjusted composite likelihood (Ribatet et al. 2012)",
        adjustment=adjustment,
        likelihood_scale=w, adjustment_weight=adj.weight, num_windows=len(windows.hist),
        num_chains=num_chains, num_warmup=num_warmup, num_samples=num_samples,
        target_accept=target_accept, max_tree_depth=max_tree_depth, wall_seconds=seconds,
        chain_method=chain_method,
        flags=json.dumps(flags._asdict()), map_objective=fit.objective)
    return MotionPosterior(tree, adj, seconds)


def params_sites(params: MotionParams, flags: MotionFlags) -> dict:
    """Constrained site values of ``params`` (``phi``, ``sigma_*``, optional ``kappa``, ...)."""
    out = {"phi": jnp.asarray(params.phi), "sigma_d": jnp.sqrt(params.q_d),
           "sigma_u": jnp.sqrt(params.q_u), "sigma_r": jnp.sqrt(params.r)}
    if flags.use_speed:
        out["kappa"] = jnp.asarray(params.kappa)
    if flags.use_speed_noise:
        out["kappa_r"] = jnp.asarray(params.kappa_r)
    if flags.use_pool:
        out["pool"] = jnp.asarray(params.pool)
    return out


def _to_tree(mcmc, adj: CompositeAdjustment, weight: float) -> xr.DataTree:
    import arviz_base

    samples = mcmc.get_samples(group_by_chain=True)
    dims = {k: ["axis"] for k in samples if k != "pool"}
    tree = arviz_base.from_numpyro(mcmc, coords={"axis": list(AXES)}, dims=dims, log_likelihood=False)
    const = xr.Dataset(
        {"hessian": (("coord", "coord_2"), adj.hessian), "score_outer": (("coord", "coord_2"), adj.score_outer),
         "curvatures": ("direction", adj.curvatures), "informed": ("direction", adj.informed),
         "eigenvalues": ("informed_direction", adj.eigenvalues), "map_u": ("coord", adj.u),
         "transform": (("coord", "coord_2"), adj.transform)},
        coords={"coord": list(adj.names), "coord_2": list(adj.names)},
        attrs={"weight": adj.weight, "likelihood_scale": weight, "num_clusters": adj.num_clusters})
    out = {"posterior": tree["posterior"].to_dataset(), "sample_stats": tree["sample_stats"].to_dataset(),
           "constant_data": const}
    return xr.DataTree.from_dict(out)


def pedestrian_log_likelihood(tree: xr.DataTree, windows: MotionWindows, *, adjustment: str,
                              likelihood_scale: float) -> xr.Dataset:
    """The ``log_likelihood`` group: ``y (chain, draw, pedestrian)``, each training pedestrian's
    composite log-likelihood (the sum of its windows' :func:`window_log_likelihood`) at every
    draw, **untempered** and at the draw's own parameters.

    The sampled target is ``prior x L_c^w`` (or the curvature-adjusted ``L_c``); the attributes
    ``likelihood_scale`` (``w``) and ``adjustment`` say which. PSIS-LOO on these terms treats the
    adjusted composite posterior as an approximate posterior and each pedestrian's composite
    term as its likelihood: it ranks fits by leave-one-pedestrian-out composite predictive
    density, which is not the log predictive density of the pedestrian's track (the windows
    overlap), and Pareto k reads as usual (how far the adjusted posterior moves without them).
    """
    draws = posterior_draws(tree)
    data = tuple(jnp.asarray(a) for a in windows[:5])
    peds, inverse = np.unique(np.asarray(windows.ped_ids), return_inverse=True)
    inverse = jnp.asarray(inverse.reshape(-1))

    def one(params):
        ll = jax.vmap(lambda *w: window_log_likelihood(params, *w))(*data)
        return jax.ops.segment_sum(ll, inverse, num_segments=len(peds))

    terms = np.asarray(jax.lax.map(one, draws, batch_size=16))
    post = tree["posterior"]
    terms = terms.reshape(post.sizes["chain"], post.sizes["draw"], len(peds))
    return xr.Dataset({"y": (("chain", "draw", "pedestrian"), terms)}, coords={"pedestrian": peds},
                      attrs={"likelihood_scale": float(likelihood_scale), "adjustment": adjustment,
                             "tempered": "no: multiply by likelihood_scale for the sampled target's terms"})


def posterior_draws(tree: xr.DataTree, num_draws: int | None = None) -> MotionParams:
    """``MotionParams`` with a leading draw axis ``(K,)`` (``(K, 2)`` per axis site).

    Draws are taken evenly over the flattened (chain, draw) sequence; ``None``: all of them.
    """
    post = tree["posterior"].to_dataset()
    flat = {k: np.asarray(post[k].values).reshape((-1,) + post[k].shape[2:]) for k in post.data_vars}
    total = len(flat["phi"])
    k = total if num_draws is None else int(num_draws)
    if not 1 <= k <= total:
        raise ValueError(f"num_draws must be in [1, {total}], got {num_draws}")
    idx = np.linspace(0, total - 1, k).round().astype(int)
    sites = {name: jnp.asarray(v[idx]) for name, v in flat.items()}
    params = params_from_sites(sites)
    if "kappa" not in sites:
        params = params._replace(kappa=jnp.zeros_like(params.phi))
    if "kappa_r" not in sites:
        params = params._replace(kappa_r=jnp.zeros_like(params.phi))
    if "pool" not in sites:
        params = params._replace(pool=jnp.full((k,), params.pool))
    return params


def prediction_draws(tree: xr.DataTree, config: Config) -> MotionParams:
    """The draws a posterior-predictive rollout uses: ``K = config.nuts_predict_draws`` (0: one per
    Monte Carlo sample), at most the posterior's draws and ``config.num_samples`` (more draws than
    samples would only be cut off, :func:`~crowdgp.inference.motion_gp.rollout.simulate_motion_draws`)."""
    total = tree["posterior"].sizes["chain"] * tree["posterior"].sizes["draw"]
    k = config.nuts_predict_draws or config.num_samples
    return posterior_draws(tree, min(k, total, config.num_samples))


def save_motion_posterior(path: str | Path, tree: xr.DataTree, config: Config, data_hash: str) -> Path:
    """Write ``tree`` atomically to netCDF with provenance (config, data hash, code version)."""
    return write_netcdf(path, tree, tag=("kind", KIND), version=FORMAT_VERSION,
                        attrs=netcdf_attrs(config, data_hash))


def load_motion_posterior(path: str | Path) -> xr.DataTree:
    """Read a file of :func:`save_motion_posterior`; :class:`ModelFileError` if it is not one."""
    from crowdgp.fileformat import check_header, read_netcdf

    path = Path(path)
    tree = read_netcdf(path, "motion posterior", tree=True)
    check_header(tree.attrs, path, what="motion posterior", tag=("kind", KIND),
                 description="motion posterior", version=FORMAT_VERSION,
                 advice="sample it again (crowdgp reproduce --inference nuts)")
    if "posterior" not in tree.children:
        raise ModelFileError(f"{path}: motion posterior file has no 'posterior' group")
    post = tree["posterior"].to_dataset()
    for name in ("phi", "sigma_d", "sigma_u", "sigma_r"):
        if name not in post.data_vars:
            raise ModelFileError(f"{path}: posterior lacks {name!r}")
        v = np.asarray(post[name].values)
        if not np.all(np.isfinite(v)) or not np.all(v > 0):
            raise ModelFileError(f"{path}: posterior/{name} holds non-finite or non-positive values")
    return tree
