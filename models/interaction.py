"""The local interaction model as a NumPyro model (Vemula et al. 2017, Sec. IV-C, eqs. 3-4).

For every goal ``g`` and axis ``a`` in {x, y} a GP maps an agent's occupancy grid (``M^2`` counts)
to its velocity (px/step) with the SE-ARD kernel plus independent noise (eq. 3): ``2G`` GPs, all in
one model under ``goal`` x ``axis`` plates. The observed site ``velocity`` takes the raw training
velocities of the pedestrians whose true goal is ``g`` as its value; its density is eq. 4, the GP
marginal likelihood, computed exactly on the collapsed repeated inputs of that value
(:mod:`crowdgp.models.gp`), so ``Predictive`` draws replicated velocities.

Sites (batch shape ``(G, 2)``): ``sigma_f``, ``sigma_n`` (px/step), ``lengthscale`` (event ``M^2``,
neighbour counts), ``mean`` (px/step; only with the constant mean), observed ``velocity``
(event ``n``, the raw pairs).

Priors (``prior="weak"``; units px/step and counts; an ETH walker moves ~12 px/step):

- ``sigma_f ~ LogNormal(log 5, 1)``: velocity variations of a few px/step explained by the grid;
- ``sigma_n ~ LogNormal(log 2, 1)``: per-step noise around 2 px/step (annotation + gait);
- ``lengthscale ~ LogNormal(log 2, 1.5)``: a difference of ~2 neighbours in a cell matters, with
  mass up to ~40 (irrelevant cell) and down to ~0.1;
- ``mean ~ Normal(0, 10)``: walking speeds up to ~20 px/step either way.

``prior="flat"``: improper flat priors (``ImproperUniform``) on the same sites, so the MAP is the
paper's type-II maximum likelihood. Flat priors are for optimisation only (no NUTS).
"""

from __future__ import annotations

import jax
import numpy as np
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from jax import Array
from jax.typing import ArrayLike
from numpyro import handlers
from numpyro.distributions import constraints

from crowdgp.models.gp import (
    Collapsed,
    Hyper,
    PairLayout,
    collapse_values,
    data_mean,
    log_marginal_collapsed,
    sample_pairs,
)

PRIOR_LOC = {"sigma_f": 5.0, "sigma_n": 2.0, "lengthscale": 2.0}
PRIOR_SCALE = {"sigma_f": 1.0, "sigma_n": 1.0, "lengthscale": 1.5}
MEAN_PRIOR_SCALE = 10.0


class GPMarginal(dist.Distribution):
    """Eq. 4 as a distribution over the raw training velocities ``(n,)`` of one axis.

    ``log_prob(v)`` is ``log N(v | m, K + (sigma_n^2 + jitter) I)`` over the real pairs of
    ``layout``, computed exactly on the collapsed form of ``v`` (:func:`crowdgp.models.gp.collapse_values`,
    then :func:`crowdgp.models.gp.log_marginal_collapsed`): one ``U x U`` Cholesky for ``U``
    distinct grids instead of ``n x n``. ``sample`` draws replicated velocities
    (:func:`crowdgp.models.gp.sample_pairs`; 0 on padding). Batch shape ``(G, 2)`` from the
    hyperparameters; event ``(n,)``. Only the inputs, counts and mask of ``data`` are used: the
    targets are the value.
    """

    arg_constraints = {}
    support = constraints.real_vector

    def __init__(self, hyper: Hyper, data: Collapsed, layout: PairLayout, jitter: float, validate_args=None):
        self.hyper = hyper
        self.data = data
        self.layout = layout
        self.jitter = jitter
        batch_shape = jnp.shape(hyper.sigma_f)
        event_shape = jnp.shape(layout.mask)[-1:]
        super().__init__(batch_shape=batch_shape, event_shape=event_shape, validate_args=validate_args)

    def _batched(self, fn):
        for _ in self.batch_shape:
            fn = jax.vmap(fn)
        return fn

    def log_prob(self, value):
        jitter = self.jitter
        fn = self._batched(lambda h, d, lay, v: log_marginal_collapsed(h, collapse_values(d, lay, v), jitter))
        value = jnp.asarray(value)
        lead = value.shape[: max(0, value.ndim - len(self.batch_shape) - 1)]
        value = jnp.broadcast_to(value, lead + self.batch_shape + self.event_shape)
        if not lead:
            return fn(self.hyper, self.data, self.layout, value)
        flat = value.reshape((-1,) + self.batch_shape + self.event_shape)  # the same GPs for each
        out = jax.vmap(lambda v: fn(self.hyper, self.data, self.layout, v))(flat)
        return out.reshape(lead + self.batch_shape)

    def sample(self, key, sample_shape=()):
        """Replicated velocities ``(*sample_shape, G, 2, n)``, px/step."""
        jitter = self.jitter
        fn = self._batched(lambda k, h, d, lay: sample_pairs(k, h, d, lay, jitter))
        shape = tuple(sample_shape) + self.batch_shape
        keys = jax.random.split(key, max(1, int(np.prod(shape))))
        flat_keys = keys.reshape((-1,) + self.batch_shape + keys.shape[1:])  # typed or raw keys
        draws = jax.vmap(lambda k: fn(k, self.hyper, self.data, self.layout))(flat_keys)
        return draws.reshape(shape + self.event_shape)


def _positive_prior(name: str, prior: str):
    if prior == "flat":
        return dist.ImproperUniform(constraints.positive, (), ())
    return dist.LogNormal(jnp.log(PRIOR_LOC[name]), PRIOR_SCALE[name])


def interaction_model(data: Collapsed, layout: PairLayout, velocity: ArrayLike | None = None, *,
                      mean_function: str = "constant", prior: str = "weak", jitter: float = 1e-8) -> None:
    """NumPyro model of all ``2G`` GPs: the hyperparameter sites, then the observed ``velocity``.

    Args:
        data: collapsed training grids with leading ``(G, 2)`` batch: inputs ``(G, 2, U, M^2)``,
            counts/mask ``(G, 2, U)`` (its targets are used only by ``mean_function="fixed"``).
        layout: the raw pairs of each GP, :class:`~crowdgp.models.gp.PairLayout` with fields
            ``(G, 2, n)``.
        velocity: ``(G, 2, n)`` observed velocities, px/step (0 on padding); ``None`` samples them
            (prior or posterior predictive).
        mean_function: ``"zero"`` (paper-literal), ``"constant"`` (one mean per goal and axis, a
            parameter) or ``"fixed"`` (the same mean fixed at the count-weighted mean of the
            goal's training velocities, :func:`crowdgp.models.gp.data_mean`; not a parameter).
        prior: ``"weak"`` (documented above) or ``"flat"`` (type-II ML; optimisation only).
        jitter: added to each observation's noise variance, px^2/step^2.
    """
    hyper = _hyper_sites(data, mean_function, prior)
    with numpyro.plate("goal", hyper.sigma_f.shape[-2], dim=-2), numpyro.plate("axis", hyper.sigma_f.shape[-1], dim=-1):
        numpyro.sample("velocity", GPMarginal(hyper, data, layout, jitter), obs=velocity)


def _hyper_sites(data: Collapsed, mean_function: str, prior: str) -> Hyper:
    num_goals, num_axes, _, num_cells = jnp.shape(data.inputs)
    fixed = data_mean(data) if mean_function == "fixed" else None
    return sample_hyper(num_goals, num_cells, mean_function=mean_function, prior=prior, num_axes=num_axes,
                        fixed_mean=fixed)


def collapsed_log_joint(params: dict, data: Collapsed, *, mean_function: str = "constant",
                        prior: str = "weak", jitter: float = 1e-8) -> Array:
    """``log p(theta) + log p(y | theta)`` of :func:`interaction_model` from the collapsed data
    alone (its means and within-input sums of squares are sufficient statistics of the raw
    velocities): the same density, without the raw pairs. The MAP fit optimises it.

    ``params``: the hyperparameter sites (batch ``(G, 2)``) in the constrained space.
    """
    with handlers.trace() as tr, handlers.substitute(data=params):
        hyper = _hyper_sites(data, mean_function, prior)
    log_prior = sum(jnp.sum(site["fn"].log_prob(site["value"])) for site in tr.values()
                    if site["type"] == "sample")
    fn = jax.vmap(jax.vmap(lambda h, d: log_marginal_collapsed(h, d, jitter)))
    return log_prior + jnp.sum(fn(hyper, data))


def prior_log_density(params: dict, data: Collapsed, *, mean_function: str = "constant") -> dict[str, Array]:
    """Each hyperparameter's weak-prior log density at ``params`` (batch ``(G, 2)``; lengthscales
    summed over cells): the ``log_prior`` group of a posterior, what prior-sensitivity checks scale."""
    with handlers.trace() as tr, handlers.substitute(data=params):
        _hyper_sites(data, mean_function, "weak")
    return {name: site["fn"].log_prob(site["value"]) for name, site in tr.items() if site["type"] == "sample"}


def sample_hyper(num_goals: int, num_cells: int, *, mean_function: str = "constant", prior: str = "weak",
                 num_axes: int = 2, fixed_mean=None) -> Hyper:
    """The hyperparameter sites of the model (batch ``(G, 2)``), shared with the predictive model.
    ``fixed_mean`` (batch ``(G, 2)``): the means of ``mean_function="fixed"``, recorded as the
    deterministic site ``mean``."""
    with numpyro.plate("goal", num_goals, dim=-2), numpyro.plate("axis", num_axes, dim=-1):
        sigma_f = numpyro.sample("sigma_f", _positive_prior("sigma_f", prior))
        sigma_n = numpyro.sample("sigma_n", _positive_prior("sigma_n", prior))
        if prior == "flat":
            ls_prior = dist.ImproperUniform(constraints.positive, (), (num_cells,))
        else:
            ls_prior = dist.LogNormal(
                jnp.log(PRIOR_LOC["lengthscale"]), PRIOR_SCALE["lengthscale"]
            ).expand([num_cells]).to_event(1)
        lengthscale = numpyro.sample("lengthscale", ls_prior)
        if mean_function == "constant":
            mean_prior = (
                dist.ImproperUniform(constraints.real, (), ())
                if prior == "flat"
                else dist.Normal(0.0, MEAN_PRIOR_SCALE)
            )
            mean = numpyro.sample("mean", mean_prior)
        elif mean_function == "zero":
            mean = jnp.zeros(jnp.shape(sigma_f))
        elif mean_function == "fixed":
            if fixed_mean is None:
                raise ValueError("mean_function 'fixed' needs the fixed means (fixed_mean)")
            mean = numpyro.deterministic("mean", jnp.broadcast_to(fixed_mean, jnp.shape(sigma_f)))
        else:
            raise ValueError(f"mean_function must be 'zero', 'constant' or 'fixed', got {mean_function!r}")
    return Hyper(sigma_f, lengthscale, sigma_n, mean)
