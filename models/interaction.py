"""The local interaction model as a NumPyro model (Vemula et al. 2017, Sec. IV-C, eqs. 3-4).

For every goal ``g`` and axis ``a`` in {x, y} a GP maps an agent's occupancy grid (``M^2`` counts)
to its velocity (px/step) with the SE-ARD kernel plus independent noise (eq. 3): ``2G`` GPs, all in
one model under ``goal`` x ``axis`` plates. The observed site ``velocity`` is eq. 4, the GP
marginal likelihood of the pairs of the pedestrians whose true goal is ``g``, computed exactly on
collapsed repeated inputs (:mod:`crowdgp.models.gp`).

Sites (batch shape ``(G, 2)``): ``sigma_f``, ``sigma_n`` (px/step), ``lengthscale`` (event ``M^2``,
neighbour counts), ``mean`` (px/step; only with the constant mean), observed ``velocity``.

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
from numpyro.distributions import constraints

from crowdgp.models.gp import Collapsed, Hyper, collapsed_noise, data_mean, log_marginal_collapsed, masked_cov

PRIOR_LOC = {"sigma_f": 5.0, "sigma_n": 2.0, "lengthscale": 2.0}
PRIOR_SCALE = {"sigma_f": 1.0, "sigma_n": 1.0, "lengthscale": 1.5}
MEAN_PRIOR_SCALE = 10.0


class CollapsedGPMarginal(dist.Distribution):
    """Eq. 4 as a distribution over the per-distinct-input mean velocities ``(U,)``.

    ``log_prob(ybar)`` is the full marginal likelihood of the raw pairs (between-group MVN plus
    the kernel-free within-group term), so it is exactly ``log N(v | m, K + sigma_n^2 I)``.
    Batch shape ``(G, 2)`` from the hyperparameters; event ``(U,)``.
    """

    arg_constraints = {}
    support = constraints.real_vector

    def __init__(self, hyper: Hyper, data: Collapsed, jitter: float, validate_args=None):
        self.hyper = hyper
        self.data = data
        self.jitter = jitter
        batch_shape = jnp.shape(hyper.sigma_f)
        event_shape = jnp.shape(data.mean)[-1:]
        super().__init__(batch_shape=batch_shape, event_shape=event_shape, validate_args=validate_args)

    def _batched(self, fn):
        for _ in self.batch_shape:
            fn = jax.vmap(fn)
        return fn

    def log_prob(self, value):
        del value  # the observed means are part of the collapsed data
        fn = self._batched(lambda h, d: log_marginal_collapsed(h, d, self.jitter))
        return fn(self.hyper, self.data)

    def sample(self, key, sample_shape=()):
        """Per-input mean velocities from the prior predictive ``(*sample_shape, G, 2, U)``."""

        def one(k, h, d):
            cov = masked_cov(h, d.inputs, collapsed_noise(h, d), d.mask, self.jitter)
            z = jax.random.normal(k, jnp.shape(d.mean))
            return jnp.where(d.mask, h.mean + jnp.linalg.cholesky(cov) @ z, 0.0)

        fn = self._batched(one)
        shape = tuple(sample_shape) + self.batch_shape
        keys = jax.random.split(key, max(1, int(np.prod(shape))))
        flat_keys = keys.reshape((-1,) + self.batch_shape + keys.shape[1:])  # typed or raw keys
        draws = jax.vmap(lambda k: fn(k, self.hyper, self.data))(flat_keys)
        return draws.reshape(shape + self.event_shape)


def _positive_prior(name: str, prior: str):
    if prior == "flat":
        return dist.ImproperUniform(constraints.positive, (), ())
    return dist.LogNormal(jnp.log(PRIOR_LOC[name]), PRIOR_SCALE[name])


def interaction_model(data: Collapsed, *, mean_function: str = "constant", prior: str = "weak",
                      jitter: float = 1e-8) -> None:
    """NumPyro model of all ``2G`` GPs.

    Args:
        data: collapsed training pairs with leading ``(G, 2)`` batch: inputs ``(G, 2, U, M^2)``,
            mean/counts/within_ss/mask ``(G, 2, U)``.
        mean_function: ``"zero"`` (paper-literal), ``"constant"`` (one mean per goal and axis, a
            parameter) or ``"fixed"`` (the same mean fixed at the count-weighted mean of the
            goal's training velocities, :func:`crowdgp.models.gp.data_mean`; not a parameter).
        prior: ``"weak"`` (documented above) or ``"flat"`` (type-II ML; optimisation only).
        jitter: added to each observation's noise variance, px^2/step^2.
    """
    num_goals, num_axes, _, num_cells = jnp.shape(data.inputs)
    fixed = data_mean(data) if mean_function == "fixed" else None
    hyper = sample_hyper(num_goals, num_cells, mean_function=mean_function, prior=prior, num_axes=num_axes,
                         fixed_mean=fixed)
    with numpyro.plate("goal", num_goals, dim=-2), numpyro.plate("axis", num_axes, dim=-1):
        numpyro.sample("velocity", CollapsedGPMarginal(hyper, data, jitter), obs=data.mean)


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
