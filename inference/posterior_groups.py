"""The ArviZ groups of one interaction GP's posterior beyond its draws (Vemula et al. 2017, eq. 4).

For one GP (one goal, one axis), from its posterior draws and its data, the groups a
statistician's workflow reads (ArviZ's ``loo``, ``compare``, ``loo_pit``, ``psense``,
``plot_ppc_*``, ``plot_prior_posterior``):

- ``log_likelihood``: ``velocity`` ``(chain, draw, pedestrian)``, the leave-one-pedestrian-out
  predictive ``log p(y_i | y_-i, theta)`` with all of a pedestrian's pairs held out together
  (:func:`crowdgp.models.gp_pointwise.collapsed_group_terms`). The GP does not factorise over
  pairs, so these are the pointwise terms of the non-factorised model (Burkner, Gabry & Vehtari
  2021): PSIS-LOO on them estimates leave-one-pedestrian-out predictive accuracy.
  ``velocity_pair`` ``(chain, draw, pair)`` gives the same per pair, for pair-level checks.
- ``log_prior``: each hyperparameter's weak-prior log density ``(chain, draw)`` (lengthscales
  summed over cells), what ``psense`` power-scales.
- ``prior`` and ``prior_predictive``: draws of the hyperparameters from the weak prior (one
  chain) and replicated velocities from them.
- ``posterior_predictive``: replicated velocities ``(chain, draw, pair)``, one per posterior draw
  (``numpyro.infer.Predictive`` on the model; float32, px/step).
- ``observed_data``: the GP's raw training velocities ``(pair,)``, px/step.

The per-draw work runs as ``lax.map`` in batches, so memory stays at a batch of ``U x U``
matrices whatever the number of draws.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr
from numpy.typing import NDArray

from crowdgp.inference.map_fit import AXES
from crowdgp.models.gp import Collapsed, Hyper, PairLayout, data_mean, masked_cov
from crowdgp.models.gp_pointwise import (
    collapsed_group_standardised, collapsed_group_terms, group_rows, group_sequential_log_density,
)
from crowdgp.models.interaction import interaction_model, prior_log_density

#: the hyperparameter sites and their per-GP dims (after the sample dims)
SITE_DIMS = {"sigma_f": (), "sigma_n": (), "mean": (), "lengthscale": ("cell",)}
_BATCH = 64


class GPData(NamedTuple):
    """One GP's data with batch ``(1, 1)`` (the model's shapes), trimmed to its own size.

    Attributes:
        data: collapsed grids. layout: the raw pairs. velocity: ``(1, 1, n)`` px/step.
        pedestrians: ``(P,)`` ids of the pedestrians, in the order of ``layout.group``.
    """

    data: Collapsed
    layout: PairLayout
    velocity: jax.Array
    pedestrians: NDArray[np.int64]


def trim_one(data: Collapsed, g: int, a: int, trim: bool = True) -> Collapsed:
    """GP ``(g, a)``'s collapsed data with batch ``(1, 1)``, cut to its real distinct grids.

    :func:`crowdgp.models.gp.collapse` pads at the end, so the real entries are a prefix. With
    ``trim=False`` the padding is kept (masked entries change nothing).
    """
    n = int(np.asarray(data.mask)[g, a].sum()) if trim else data.mask.shape[-1]
    return jax.tree.map(lambda x: x[g : g + 1, a : a + 1, :n], data)


def gp_data(data: Collapsed, layout: PairLayout, velocity, pedestrians, g: int, a: int,
            trim: bool = True) -> GPData:
    """GP ``(g, a)``'s data with batch ``(1, 1)``: :func:`trim_one` and its raw pairs (a prefix
    too), cut to its own pairs with ``trim``."""
    n = int(np.asarray(layout.mask)[g, a].sum()) if trim else layout.mask.shape[-1]
    cut = lambda x: x[g : g + 1, a : a + 1, :n]  # noqa: E731
    return GPData(trim_one(data, g, a, trim), jax.tree.map(cut, layout), cut(velocity), np.asarray(pedestrians))


def _hyper_of(draw: dict, gp: GPData, mean_function: str) -> Hyper:
    """One draw's hyperparameters as a scalar :class:`Hyper` (batch ``()``)."""
    if mean_function == "constant":
        mean = draw["mean"][0, 0]
    elif mean_function == "fixed":
        mean = data_mean(gp.data)[0, 0]
    else:
        mean = jnp.zeros(())
    return Hyper(draw["sigma_f"][0, 0], draw["lengthscale"][0, 0], draw["sigma_n"][0, 0], mean)


def pointwise_log_likelihood(draws: dict, gp: GPData, *, mean_function: str, jitter: float) -> tuple[NDArray, NDArray]:
    """Leave-one-out terms at every draw: ``(S, P)`` per pedestrian and ``(S, n)`` per pair.

    ``draws``: site arrays with one leading sample axis ``S`` then the model's ``(1, 1, ...)``.
    """
    rows = jnp.asarray(group_rows(np.asarray(gp.layout.group[0, 0]), len(gp.pedestrians)))
    sites = {k: jnp.asarray(v) for k, v in draws.items() if k in SITE_DIMS}
    groups, pairs = _pointwise(sites, gp.data, gp.layout, gp.velocity, rows, mean_function, jitter)
    return np.asarray(groups), np.asarray(pairs)


@functools.partial(jax.jit, static_argnames=("mean_function", "jitter"))
def _pointwise(sites, data, layout, velocity, rows, mean_function, jitter):
    gp = GPData(data, layout, velocity, None)
    one_data = jax.tree.map(lambda a: a[0, 0], data)
    one_layout = jax.tree.map(lambda a: a[0, 0], layout)

    def one(draw):
        return collapsed_group_terms(_hyper_of(draw, gp, mean_function), one_data, one_layout, velocity[0, 0],
                                     rows, jitter)

    return jax.lax.map(one, sites, batch_size=_BATCH)


def standardised_residuals(draws: dict, gp: GPData, *, mean_function: str, jitter: float) -> NDArray:
    """Each pair's residual standardised by its pedestrian's leave-one-out predictive at every
    draw, ``(S, n)`` (:func:`crowdgp.models.gp_pointwise.collapsed_group_standardised`; ``Phi`` of
    it is the LOO-PIT at that draw). ``draws`` as in :func:`pointwise_log_likelihood`."""
    rows = jnp.asarray(group_rows(np.asarray(gp.layout.group[0, 0]), len(gp.pedestrians)))
    sites = {k: jnp.asarray(v) for k, v in draws.items() if k in SITE_DIMS}
    n = int(np.asarray(gp.layout.mask).sum())
    return np.asarray(_standardised(sites, gp.data, gp.layout, gp.velocity, rows, mean_function, jitter))[:, :n]


@functools.partial(jax.jit, static_argnames=("mean_function", "jitter"))
def _standardised(sites, data, layout, velocity, rows, mean_function, jitter):
    gp = GPData(data, layout, velocity, None)
    one_data = jax.tree.map(lambda a: a[0, 0], data)
    one_layout = jax.tree.map(lambda a: a[0, 0], layout)
    return jax.lax.map(lambda d: collapsed_group_standardised(_hyper_of(d, gp, mean_function), one_data, one_layout,
                                                             velocity[0, 0], rows, jitter), sites, batch_size=_BATCH)


def sequential_log_likelihood(draws: dict, gp: GPData, rank: NDArray, *, mean_function: str,
                              jitter: float) -> NDArray:
    """Chain-rule terms ``log p(y_i | y_<i, theta)`` at every draw, ``(S, P)`` (pedestrians in the
    order of ``gp.pedestrians``; "earlier" is by ``rank``, ``(P,)`` the position of each pedestrian
    in time, 0 first). Their sum over pedestrians is eq. 4's log marginal likelihood; they are the
    pointwise terms of leave-future-out (Burkner, Gabry & Vehtari 2020). Dense ``n x n`` on the raw
    pairs, ``draws`` as in :func:`pointwise_log_likelihood`."""
    sites = {k: jnp.asarray(v) for k, v in draws.items() if k in SITE_DIMS}
    rank = jnp.asarray(rank)
    terms = _sequential(sites, gp.data, gp.layout, gp.velocity, rank, mean_function, jitter)
    return np.asarray(terms)[:, np.asarray(rank)]


@functools.partial(jax.jit, static_argnames=("mean_function", "jitter"))
def _sequential(sites, data, layout, velocity, rank, mean_function, jitter):
    gp = GPData(data, layout, velocity, None)
    lay = jax.tree.map(lambda a: a[0, 0], layout)
    x = data.inputs[0, 0][lay.index]
    groups = jnp.where(lay.mask, rank[jnp.maximum(lay.group, 0)], -1)
    y = jnp.where(lay.mask, velocity[0, 0], 0.0)

    def one(draw):
        h = _hyper_of(draw, gp, mean_function)
        cov = masked_cov(h, x, jnp.full(y.shape, h.sigma_n**2), lay.mask, jitter)
        return group_sequential_log_density(y, jnp.where(lay.mask, h.mean, 0.0), cov, groups, rank.shape[0])

    return jax.lax.map(one, sites, batch_size=8)


def log_prior(draws: dict, gp: GPData, *, mean_function: str) -> dict[str, NDArray]:
    """Each site's weak-prior log density at every draw ``(S,)`` (lengthscales summed)."""
    sites = {k: jnp.asarray(v) for k, v in draws.items() if k in _sampled(mean_function)}
    out = _log_prior(sites, gp.data, mean_function)
    return {k: np.asarray(v).reshape(len(v), -1).sum(-1) for k, v in out.items()}


@functools.partial(jax.jit, static_argnames=("mean_function",))
def _log_prior(sites, data, mean_function):
    return jax.vmap(lambda p: prior_log_density(p, data, mean_function=mean_function))(sites)


def _model(mean_function: str, jitter: float):
    return functools.partial(interaction_model, mean_function=mean_function, prior="weak", jitter=jitter)


def posterior_predictive(key, draws: dict, gp: GPData, *, mean_function: str, jitter: float) -> NDArray:
    """Replicated velocities ``(S, n)`` from :func:`interaction_model` at every draw
    (``numpyro.infer.Predictive``, compiled once per data shape)."""
    sites = {k: jnp.asarray(v) for k, v in draws.items() if k in _sampled(mean_function)}
    return np.asarray(_replicate(key, sites, gp.data, gp.layout, mean_function, jitter))[:, 0, 0]


@functools.partial(jax.jit, static_argnames=("mean_function", "jitter"))
def _replicate(key, sites, data, layout, mean_function, jitter):
    from numpyro.infer import Predictive

    return Predictive(_model(mean_function, jitter), posterior_samples=sites, return_sites=["velocity"])(
        key, data, layout)["velocity"]


def prior_draws(key, num_draws: int, gp: GPData, *, mean_function: str, jitter: float) -> dict[str, NDArray]:
    """``num_draws`` hyperparameters from the weak prior and replicated velocities from each:
    site arrays ``(num_draws, 1, 1, ...)``, ``velocity (num_draws, 1, 1, n)``."""
    return {k: np.asarray(v) for k, v in _prior(key, gp.data, gp.layout, mean_function, jitter, num_draws).items()}


@functools.partial(jax.jit, static_argnames=("mean_function", "jitter", "num_draws"))
def _prior(key, data, layout, mean_function, jitter, num_draws):
    from numpyro.infer import Predictive

    sites = list(_sampled(mean_function)) + ["velocity"]
    return Predictive(_model(mean_function, jitter), num_samples=num_draws, return_sites=sites)(key, data, layout)


def _sampled(mean_function: str) -> tuple[str, ...]:
    return ("sigma_f", "lengthscale", "sigma_n") + (("mean",) if mean_function == "constant" else ())


def _site_dataset(draws: dict, chains: int, names) -> xr.Dataset:
    """Site arrays ``(chains * draws, 1, 1, ...)`` -> a Dataset ``(chain, draw[, cell])``."""
    out = {}
    for name in names:
        arr = np.asarray(draws[name])
        arr = arr.reshape((chains, -1) + arr.shape[3:])
        out[name] = (("chain", "draw") + SITE_DIMS[name], arr)
    return xr.Dataset(out)


def gp_groups(key, samples: dict, gp: GPData, *, mean_function: str, jitter: float,
              num_prior_draws: int) -> dict[str, xr.Dataset]:
    """Every group of one GP's tree beyond ``posterior`` and ``sample_stats`` (module docstring).

    Args:
        key: a JAX key (prior and predictive draws). samples: the sampler's draws grouped by
            chain, each ``(chain, draw, 1, 1, ...)``. gp: the GP's data.
        num_prior_draws: draws of the ``prior`` and ``prior_predictive`` groups (one chain).
    """
    k_prior, k_post = jax.random.split(key)
    chains, draws_per_chain = np.shape(samples["sigma_f"])[:2]
    flat = {k: np.asarray(v).reshape((-1,) + np.shape(v)[2:]) for k, v in samples.items()}
    peds, _ = pointwise_log_likelihood(flat, gp, mean_function=mean_function, jitter=jitter)
    n = int(np.asarray(gp.layout.mask).sum())
    shape = (chains, draws_per_chain)
    pair_coord = {"pair": np.arange(n)}
    ped_coord = {"pedestrian": np.asarray(gp.pedestrians)}
    log_lik = xr.Dataset(
        {"velocity": (("chain", "draw", "pedestrian"), peds.reshape(shape + peds.shape[1:]))},
        coords=ped_coord,
    )
    lp = log_prior(flat, gp, mean_function=mean_function)
    log_prior_ds = xr.Dataset({k: (("chain", "draw"), v.reshape(shape)) for k, v in lp.items()})
    ppc = posterior_predictive(k_post, flat, gp, mean_function=mean_function, jitter=jitter)
    post_pred = xr.Dataset({"velocity": (("chain", "draw", "pair"),
                                         ppc[:, :n].reshape(shape + (n,)).astype(np.float32), {"units": "px/step"})},
                           coords=pair_coord)
    prior = prior_draws(k_prior, num_prior_draws, gp, mean_function=mean_function, jitter=jitter)
    prior_ds = _site_dataset(prior, 1, _sampled(mean_function))
    prior_pred = xr.Dataset({"velocity": (("chain", "draw", "pair"),
                                          prior["velocity"][:, 0, 0, :n][None].astype(np.float32),
                                          {"units": "px/step"})}, coords=pair_coord)
    observed = xr.Dataset({"velocity": (("pair",), np.asarray(gp.velocity)[0, 0, :n], {"units": "px/step"})},
                          coords=pair_coord)
    return {"log_likelihood": log_lik, "log_prior": log_prior_ds, "posterior_predictive": post_pred,
            "prior": prior_ds, "prior_predictive": prior_pred, "observed_data": observed}



def gp_name(g: int, a: int) -> str:
    """The child tree of GP ``(g, a)`` in a posterior file: ``gp_<goal>_<axis>``."""
    return f"gp_{g}_{AXES[a]}"


def gp_tree(result, mean_function: str) -> dict[str, xr.Dataset]:
    """One GP's complete tree (groups by name) from its sampler's result: ``posterior`` and
    ``sample_stats`` without the goal/axis dims (one sampler: ``plot_energy``, ``rhat``, ``ess``
    work on it as on any model), then :func:`gp_groups`."""
    squeeze = lambda ds: ds.squeeze(("goal", "axis"), drop=True)  # noqa: E731
    post = squeeze(result.posterior)
    if mean_function == "zero" and "mean" in post:
        post = post.drop_vars("mean")
    out = {"posterior": post, "sample_stats": squeeze(result.stats), **result.groups}
    for ds in out.values():
        ds.attrs.update(goal=int(result.g), axis=AXES[result.a])
    return out


def train_dataset(data: Collapsed) -> xr.Dataset:
    """The collapsed training data as the ``constant_data`` variables of a posterior tree
    (dims goal, axis, distinct[, cell])."""
    gc = ("goal", "axis", "distinct")
    return xr.Dataset(
        {
            "train_inputs": (gc + ("cell",), np.asarray(data.inputs), {"units": "neighbour count"}),
            "train_mean": (gc, np.asarray(data.mean), {"units": "px/step"}),
            "train_counts": (gc, np.asarray(data.counts)),
            "train_within_ss": (gc, np.asarray(data.within_ss), {"units": "px^2/step^2"}),
            "train_mask": (gc, np.asarray(data.mask).astype(np.int8)),
        },
        coords={"goal": np.arange(data.inputs.shape[0]), "axis": list(AXES),
                "cell": np.arange(data.inputs.shape[-1]), "distinct": np.arange(data.inputs.shape[2])},
    )


def joint_tree(done: dict, goal_data, data: Collapsed, mean_function: str, *, groups: bool = True,
               root_stats=None) -> xr.DataTree:
    """The whole posterior tree from the per-GP results ``done[(g, a)]`` (``posterior``, ``stats``
    and ``groups`` with goal/axis dims of length 1): at the root ``posterior`` and ``sample_stats``
    concatenated along goal and axis, ``constant_data`` (the collapsed training data ``data``,
    :func:`train_dataset`, and the counts) and with ``groups`` the stacked groups
    (:func:`assemble_groups`) and one child tree per GP (:func:`gp_tree`). ``root_stats``: maps the
    concatenated statistics to the root's (default: kept as they are)."""
    g_n = len(goal_data.pairs)
    cat = lambda field: xr.concat([xr.concat([getattr(done[(g, a)], field) for a in range(2)], dim="axis")  # noqa: E731
                                   for g in range(g_n)], dim="goal")
    posterior = cat("posterior")
    if mean_function == "zero":
        posterior["mean"] = xr.zeros_like(posterior["sigma_f"])
    stats = cat("stats").assign_coords(axis=np.asarray(AXES))
    const = train_dataset(data)
    const["num_peds"] = ("goal", np.asarray(goal_data.num_peds))
    const["num_pairs"] = ("goal", np.asarray([len(p.velocities) for p in goal_data.pairs]))
    stacked = assemble_groups(done, goal_data, g_n) if groups else {}
    if stacked:
        const = xr.merge([const, stacked.pop("constant_data")])
    tree = xr.DataTree.from_dict({"posterior": posterior, "sample_stats": stats if root_stats is None else root_stats(stats),
                                  "constant_data": const, **stacked})
    if groups:
        for g in range(g_n):
            for a in range(2):
                tree[gp_name(g, a)] = xr.DataTree.from_dict(gp_tree(done[(g, a)], mean_function))
    return tree


def assemble_groups(done: dict, goal_data, num_goals: int) -> dict[str, xr.Dataset]:
    """The root's stacked groups from the per-GP results ``done[(g, a)]``:

    - ``log_likelihood``: ``velocity (chain, draw, pedestrian)`` over every training pedestrian,
      the sum of the x and y GPs' leave-one-pedestrian-out terms of the pedestrian's goal (the
      GPs are independent given their hyperparameters, and the joint posterior is the product
      of the per-GP posteriors, so draw ``(c, d)`` of every GP is one joint draw);
    - ``log_prior``: each site ``(chain, draw, goal, axis)``; ``prior``: the prior draws with
      goal/axis dims; ``observed_data``: ``velocity (pair, axis)``, px/step, every goal's pairs in
      goal order; ``constant_data``: ``pair_goal``, ``pair_pedestrian``, ``pair_frame``.
    """
    lls, peds = [], []
    for g in range(num_goals):
        ll = sum(done[(g, a)].groups["log_likelihood"]["velocity"] for a in range(2))
        lls.append(ll)
        peds.append(ll["pedestrian"].values)
    log_lik = xr.Dataset({"velocity": xr.concat(lls, dim="pedestrian")})

    def stack(group):
        per_goal = [xr.concat([done[(g, a)].groups[group].expand_dims({"goal": [g], "axis": [AXES[a]]})
                               for a in range(2)], dim="axis") for g in range(num_goals)]
        return xr.concat(per_goal, dim="goal").transpose("chain", "draw", "goal", "axis", ...)

    velocity = np.concatenate([np.asarray(p.velocities) for p in goal_data.pairs])
    observed = xr.Dataset({"velocity": (("pair", "axis"), velocity, {"units": "px/step"})},
                          coords={"pair": np.arange(len(velocity)), "axis": list(AXES)})
    const = xr.Dataset({
        "pair_goal": ("pair", np.concatenate([np.full(len(p.velocities), g) for g, p in enumerate(goal_data.pairs)])),
        "pair_pedestrian": ("pair", np.concatenate([np.asarray(p.ped_ids) for p in goal_data.pairs])),
        "pair_frame": ("pair", np.concatenate([np.asarray(p.frames) for p in goal_data.pairs])),
    }, coords={"pair": np.arange(len(velocity))})
    return {"log_likelihood": log_lik, "log_prior": stack("log_prior"), "prior": stack("prior"),
            "observed_data": observed, "constant_data": const}


def point_tree(model, goal_data, config) -> xr.DataTree:
    """A point fit (:class:`~crowdgp.inference.map_fit.InteractionFit`) as a DataTree: ``posterior``
    (one chain, one draw; dims goal, axis[, cell]), ``log_likelihood`` (the plug-in
    leave-one-pedestrian-out terms at the point, summed over each pedestrian's x and y GPs) and
    ``observed_data`` (the training velocities, ``(pair, axis)``)."""
    h = model.hyper
    sites = {"sigma_f": h.sigma_f, "sigma_n": h.sigma_n, "mean": h.mean, "lengthscale": h.lengthscale}
    post = xr.Dataset({k: (("chain", "draw", "goal", "axis") + (("cell",) if k == "lengthscale" else ()),
                           np.asarray(v)[None, None]) for k, v in sites.items()},
                      coords={"goal": np.arange(h.sigma_f.shape[0]), "axis": list(AXES)})
    terms, peds = [], []
    for g, gps in enumerate(goal_gps(goal_data)):
        per_axis = 0.0
        for a, gp in enumerate(gps):
            draw = {k: np.asarray(v)[g : g + 1, a : a + 1][None] for k, v in sites.items()}
            per_axis = per_axis + pointwise_log_likelihood(draw, gp, mean_function="constant",
                                                           jitter=config.jitter)[0][0]
        terms.append(per_axis)
        peds.append(gps[0].pedestrians)
    log_lik = xr.Dataset({"velocity": (("chain", "draw", "pedestrian"), np.concatenate(terms)[None, None])},
                         coords={"pedestrian": np.concatenate(peds)},
                         attrs={"plug_in": "leave-one-pedestrian-out at the fitted point, not a posterior"})
    velocity_all = np.concatenate([np.asarray(p.velocities) for p in goal_data.pairs])
    observed = xr.Dataset({"velocity": (("pair", "axis"), velocity_all)}, coords={"axis": list(AXES)})
    return xr.DataTree.from_dict({"posterior": post, "log_likelihood": log_lik, "observed_data": observed})


def goal_gps(goal_data, trim: bool = True) -> list[tuple[GPData, GPData]]:
    """Every GP's data with batch ``(1, 1)``, ``[(x, y) per goal]`` (trimmed to its own pairs and
    distinct grids unless ``trim=False``)."""
    from crowdgp.inference.map_fit import goal_pairs

    data, layout, velocity = goal_pairs(goal_data)
    peds = [np.unique(p.ped_ids) for p in goal_data.pairs]
    return [tuple(gp_data(data, layout, velocity, peds[g], g, a, trim) for a in range(2))
            for g in range(len(goal_data.pairs))]


def first_frames(goal_data) -> dict[int, int]:
    """Each training pedestrian's first frame among its pairs (the time order of leave-future-out)."""
    out: dict[int, int] = {}
    for p in goal_data.pairs:
        for pid, frame in zip(np.asarray(p.ped_ids).tolist(), np.asarray(p.frames).tolist()):
            out[pid] = min(frame, out.get(pid, frame))
    return out
