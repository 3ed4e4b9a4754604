"""Simulation-based calibration (Talts et al. 2018; Modrak et al. 2023): does a sampler recover
the posterior of the model it is given?

For ``n = 1..N``: draw ``theta_n`` from the prior, simulate data ``y_n`` from the model at
``theta_n``, draw ``L`` posterior samples given ``y_n``, and record the rank of ``theta_n`` among
them (the number of draws below it). A sampler that targets the model's posterior makes the ranks
uniform on ``0..L`` whatever the model; too narrow posteriors pile ranks at the ends, biased ones
on one side.

The check per parameter (:func:`uniformity`): the randomised PIT ``u_n = (rank_n + U(0, 1)) /
(L + 1)`` is exactly uniform on ``(0, 1)`` under calibration, so

- a Kolmogorov-Smirnov test of uniformity (``scipy.stats.kstest``; its p-value);
- the ECDF of ``u`` against the ``prob`` simultaneous band of a uniform sample of size ``N``
  (``arviz_stats.ecdf_utils.ecdf_pit``, the simulation method of Sailynoja et al. 2022): inside
  the band at every point, or not; and the largest ECDF difference.

Draws are thinned to near-independent ones by the caller (ranks of autocorrelated draws are not
uniform even for a correct sampler); :func:`ranks` takes whatever draws it is given.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray


class Uniformity(NamedTuple):
    """The uniformity checks of one parameter's ranks.

    Attributes:
        ks_pvalue: Kolmogorov-Smirnov p-value of the randomised PIT against U(0, 1).
        inside_band: the PIT's ECDF inside the ``prob`` simultaneous band everywhere.
        max_difference: ``max |ECDF(u) - u|``. prob: the band's level. num_datasets: ``N``.
    """

    ks_pvalue: float
    inside_band: bool
    max_difference: float
    prob: float
    num_datasets: int


class SBCResult(NamedTuple):
    """Ranks of :func:`run_sbc`: ``ranks[name]`` ``(N,)`` ints in ``0..num_draws``, the truths
    ``(N,)`` and the seconds it took."""

    ranks: dict[str, NDArray[np.int64]]
    truths: dict[str, NDArray[np.float64]]
    num_draws: int
    seconds: float


def ranks(truth: ArrayLike, draws: ArrayLike) -> NDArray[np.int64]:
    """Rank of each truth among its draws: ``truth (N,)``, ``draws (N, L)`` -> ``(N,)`` in ``0..L``."""
    truth = np.asarray(truth, dtype=np.float64)
    draws = np.asarray(draws, dtype=np.float64)
    if draws.ndim != 2 or truth.shape != draws.shape[:1]:
        raise ValueError(f"expected truth (N,) and draws (N, L), got {truth.shape} and {draws.shape}")
    return np.sum(draws < truth[:, None], axis=1).astype(np.int64)


def pit(rank: ArrayLike, num_draws: int, rng: np.random.Generator) -> NDArray[np.float64]:
    """Randomised PIT ``(rank + U(0, 1)) / (L + 1)``: exactly U(0, 1) when the ranks are uniform."""
    rank = np.asarray(rank, dtype=np.float64)
    if np.any(rank < 0) or np.any(rank > num_draws):
        raise ValueError(f"ranks must be in 0..{num_draws}")
    return (rank + rng.uniform(size=rank.shape)) / (num_draws + 1)


def uniformity(rank: ArrayLike, num_draws: int, *, prob: float = 0.99, seed: int = 0,
               num_simulations: int = 1000) -> Uniformity:
    """The checks of the module docstring on one parameter's ranks."""
    import scipy.stats
    from arviz_stats.ecdf_utils import ecdf_pit

    rng = np.random.default_rng(seed)
    u = pit(rank, num_draws, rng)
    ks = float(scipy.stats.kstest(u, "uniform").pvalue)
    points, ecdf, lower, upper = ecdf_pit(u, prob, num_simulations, rng=rng)
    inside = bool(np.all((ecdf >= lower - 1e-12) & (ecdf <= upper + 1e-12)))
    return Uniformity(ks, inside, float(np.max(np.abs(ecdf - points))), prob, len(u))


def run_sbc(key_seed: int, num_datasets: int, prior: Callable, simulate: Callable, posterior: Callable) -> SBCResult:
    """The SBC loop with user functions (NumPy generators, one per dataset from ``key_seed``):

    - ``prior(rng) -> dict[str, float]``: one draw of every scalar parameter;
    - ``simulate(rng, theta) -> data``: data from the model at ``theta``;
    - ``posterior(rng, data) -> dict[str, (L,) array]``: posterior draws given ``data``.
    """
    import time

    t0 = time.perf_counter()
    seeds = np.random.SeedSequence(key_seed).spawn(num_datasets)
    truths: dict[str, list] = {}
    draws: dict[str, list] = {}
    for seq in seeds:
        rng = np.random.default_rng(seq)
        theta = prior(rng)
        post = posterior(rng, simulate(rng, theta))
        for name, value in theta.items():
            truths.setdefault(name, []).append(float(value))
            draws.setdefault(name, []).append(np.asarray(post[name], dtype=np.float64).reshape(-1))
    num_draws = {len(d) for ds in draws.values() for d in ds}
    if len(num_draws) != 1:
        raise ValueError(f"every posterior must return the same number of draws, got {sorted(num_draws)}")
    out = {name: ranks(np.asarray(truths[name]), np.stack(draws[name])) for name in truths}
    return SBCResult(out, {k: np.asarray(v) for k, v in truths.items()}, num_draws.pop(), time.perf_counter() - t0)


def plot_ecdf_difference(result: SBCResult, path: str | Path, *, prob: float = 0.99, seed: int = 0) -> Path:
    """One panel per parameter: ``ECDF(u) - u`` of the randomised PIT with the ``prob``
    simultaneous band (a calibrated sampler stays inside it)."""
    from arviz_stats.ecdf_utils import ecdf_pit

    from crowdgp.analysis.figures import pyplot, save_figure

    plt = pyplot()
    names = list(result.ranks)
    cols = min(5, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 2.6 * rows), squeeze=False, sharey=True,
                             constrained_layout=True)
    for ax in axes.ravel()[len(names):]:
        ax.set_visible(False)
    for ax, name in zip(axes.ravel(), names):
        rng = np.random.default_rng(seed)
        u = pit(result.ranks[name], result.num_draws, rng)
        check = uniformity(result.ranks[name], result.num_draws, prob=prob, seed=seed)
        points, ecdf, lower, upper = ecdf_pit(u, prob, 1000, rng=rng)
        ax.fill_between(points, lower - points, upper - points, color="0.85", step="post",
                        label=f"{prob:.0%} simultaneous band")
        ax.step(points, ecdf - points, where="post", color="tab:blue")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title(f"{name}: KS p = {check.ks_pvalue:.3f}", fontsize=9)
        ax.set_xlabel("fractional rank", fontsize=8)
    for row in axes:
        row[0].set_ylabel("ECDF difference")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"SBC: {len(next(iter(result.ranks.values())))} datasets, {result.num_draws} draws each", fontsize=10)
    return save_figure(fig, path)


def gp_sbc(gp, *, mean_function: str = "constant", jitter: float = 1e-8, num_datasets: int = 200,
           num_warmup: int = 300, num_samples: int = 400, thin: int = 4, seed: int = 0,
           target_accept: float = 0.8, max_tree_depth: int = 8, batch: int = 50,
           progress: bool = False) -> SBCResult:
    """SBC of the NUTS sampler of one interaction GP (eq. 4 on the grids of ``gp``).

    Hyperparameters and replicated velocities are drawn from the weak prior through the model
    (``numpyro.infer.Predictive`` on :func:`crowdgp.models.interaction.interaction_model`, on the
    GP's own grids and pairs); each replicated dataset is sampled by the sampler of
    :mod:`crowdgp.inference.nuts_fit` (NumPyro's NUTS with its warmup adaptation, one chain of
    ``num_warmup + num_samples``; every ``thin``-th draw kept, so ``L = num_samples // thin``),
    ``batch`` datasets at a time in one compiled, ``vmap``-ed program. Ranks of ``sigma_f``, ``sigma_n``, ``mean`` (with
    the constant mean) and every ``lengthscale[c]``.

    Args:
        gp: :class:`crowdgp.inference.posterior_groups.GPData` (batch ``(1, 1)``); its observed
            velocities are replaced by each simulated dataset.
    """
    import time

    import jax
    import jax.numpy as jnp

    from crowdgp.workers import blas_one_thread
    from crowdgp.inference.posterior_groups import prior_draws

    t0 = time.perf_counter()
    key = jax.random.key(seed)
    k_prior, k_runs = jax.random.split(key)
    prior = prior_draws(k_prior, num_datasets, gp, mean_function=mean_function, jitter=jitter)
    names = ["sigma_f", "sigma_n"] + (["mean"] if mean_function == "constant" else [])
    num_cells = prior["lengthscale"].shape[-1]
    truths = {n: prior[n][:, 0, 0] for n in names}
    truths.update({f"lengthscale[{c}]": prior["lengthscale"][:, 0, 0, c] for c in range(num_cells)})
    sampler = functools.partial(_nuts_draws, gp=gp, mean_function=mean_function, jitter=jitter,
                                num_warmup=num_warmup, num_samples=num_samples, target_accept=target_accept,
                                max_tree_depth=max_tree_depth)
    keys = jax.random.split(k_runs, num_datasets)
    velocity = jnp.asarray(prior["velocity"])
    samples: dict[str, list] = {}
    batch = max(1, min(batch, num_datasets))
    run = jax.jit(jax.vmap(sampler))
    with blas_one_thread():
        for lo in range(0, num_datasets, batch):  # each batch: one vmapped, compiled sampler
            hi = min(lo + batch, num_datasets)
            idx = np.r_[lo:hi, np.full(batch - (hi - lo), lo)]  # a short last batch repeats (same shape)
            out = run(keys[idx], velocity[idx])
            for name, value in out.items():
                samples.setdefault(name, []).append(np.asarray(value)[: hi - lo, ::thin])
            if progress:
                print(f"SBC: {hi} of {num_datasets} datasets, {time.perf_counter() - t0:.0f} s", flush=True)
    samples = {k: np.concatenate(v) for k, v in samples.items()}
    draws = {n: samples[n][:, :, 0, 0] for n in names}
    draws.update({f"lengthscale[{c}]": samples["lengthscale"][:, :, 0, 0, c] for c in range(num_cells)})
    out = {n: ranks(truths[n], draws[n]) for n in truths}
    return SBCResult(out, {k: np.asarray(v, dtype=np.float64) for k, v in truths.items()},
                     draws[names[0]].shape[1], time.perf_counter() - t0)


def _nuts_draws(key, velocity, *, gp, mean_function, jitter, num_warmup, num_samples, target_accept,
                max_tree_depth) -> dict:
    """One dataset's NUTS draws of the interaction model (NumPyro's functional ``hmc`` kernels,
    the same NUTS with step-size and diagonal mass adaptation as ``MCMC``; written as one traced
    function so that a batch of datasets is one ``vmap``-ed, compiled program): constrained sites
    ``(num_samples, 1, 1, ...)``. Started at the prior median (data-independent)."""
    import jax
    from numpyro.infer import init_to_median
    from numpyro.infer.hmc import hmc
    from numpyro.infer.util import initialize_model

    from crowdgp.models.interaction import interaction_model

    model = functools.partial(interaction_model, mean_function=mean_function, prior="weak", jitter=jitter)
    args = (gp.data, gp.layout, velocity)
    k_init, k_run = jax.random.split(key)
    info, potential_gen, postprocess_gen, _ = initialize_model(
        k_init, model, model_args=args, dynamic_args=True, init_strategy=init_to_median(num_samples=15))
    init_kernel, sample_kernel = hmc(potential_fn_gen=potential_gen, algo="NUTS")
    state = init_kernel(info, num_warmup, target_accept_prob=target_accept, max_tree_depth=max_tree_depth,
                        model_args=args, rng_key=k_run)

    def step(state, _):
        state = sample_kernel(state, model_args=args)
        return state, state.z

    _, zs = jax.lax.scan(step, state, None, length=num_warmup + num_samples)
    zs = jax.tree.map(lambda z: z[num_warmup:], zs)
    return jax.vmap(postprocess_gen(*args))(zs)
