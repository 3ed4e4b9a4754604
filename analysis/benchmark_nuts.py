"""The ``nuts`` entry of ``crowdgp benchmark`` (the second target).

Two measurements:

1. **Effective samples per second, collapsed vs dense** (one GP, the same short run on both
   sides, timed in this process): crowdgp's model (the exact collapsed marginal likelihood on
   distinct grids, :class:`crowdgp.models.interaction.GPMarginal`) against the plain
   dense NumPyro GP a user would write: ``MultivariateNormal(mean, K(X, X) + sigma_n^2 I)`` over
   every raw pair, same priors (:func:`crowdgp.models.interaction.sample_hyper`), same NUTS
   settings and seed. The GP is the one with the most training pairs. ESS/s = the smallest
   bulk ESS over the GP's parameters / wall time of ``MCMC.run`` (compilation included on both
   sides, said so). Target: ratio >= 10. The benchmark times the dense reference on a short run
   because in full it takes about half an hour; crowdgp's side of the judged ratio is the same GP
   in the full run below (its own sampler's ESS bulk / its seconds, compilation or the cache
   load included), and the ratio of the two short runs is reported beside it. With 2 x 200 draws
   the short runs' ESS is noisy: on ETH, goal 0 x, the collapsed short run kept ESS 70 of 400
   draws where the full run keeps 2819 of 4000.
2. **The full run**: all ``2G`` GPs, ``config.nuts_chains x (nuts_warmup + nuts_draws)``; wall time
   under 2 minutes with every R-hat <= 1.01 and every bulk ESS >= 400. Either sampled here
   (``posterior=None``; tens of minutes) or read from a posterior file written by ``crowdgp fit
   --inference nuts`` (its ``wall_seconds`` attribute is the sampling time of that one run).
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def dense_gp_model(x, y, *, jitter: float = 1e-8) -> None:
    """One GP on raw pairs ``x (n, D)``, ``y (n,)`` as a user would write it in NumPyro."""
    import numpyro
    import numpyro.distributions as dist

    from crowdgp.models.interaction import sample_hyper
    from crowdgp.models.kernels import se_ard_matrix

    h = sample_hyper(1, x.shape[1], mean_function="constant", prior="weak", num_axes=1)
    sf, ls, sn, mean = h.sigma_f[0, 0], h.lengthscale[0, 0], h.sigma_n[0, 0], h.mean[0, 0]
    cov = se_ard_matrix(x, x, sf, ls) + (sn**2 + jitter) * jnp.eye(x.shape[0])
    numpyro.sample("velocity", dist.MultivariateNormal(jnp.full(x.shape[0], mean), covariance_matrix=cov), obs=y)


def _min_bulk_ess(samples: dict) -> float:
    import arviz_stats
    import xarray as xr

    ds = xr.Dataset({k: (("chain", "draw") + tuple(f"{k}_d{i}" for i in range(v.ndim - 2)), np.asarray(v))
                     for k, v in samples.items() if k in ("sigma_f", "sigma_n", "mean", "lengthscale")})
    ess = arviz_stats.ess(ds, method="bulk")
    return float(min(float(np.min(ess[k].values)) for k in ess.data_vars))


def ess_per_second(scene, config, *, num_chains: int = 2, num_warmup: int = 200, num_samples: int = 200,
                   seed: int = 0) -> dict:
    """Collapsed vs dense NUTS on the GP with the most pairs (see the module docstring)."""
    from numpyro.infer import MCMC, NUTS, init_to_median

    from crowdgp.inference.map_fit import goal_pairs
    from crowdgp.workers import blas_one_thread
    from crowdgp.inference.nuts_fit import make_mcmc, run_one
    from crowdgp.inference.posterior_groups import gp_data
    from crowdgp.models.features import pairs_by_goal, train_split

    split = train_split(scene, config.num_train)
    goal_data = pairs_by_goal(scene, config, split.train_ids)
    g = int(np.argmax([len(p.velocities) for p in goal_data.pairs]))
    a = 0
    pairs = goal_data.pairs[g]
    one = gp_data(*goal_pairs(goal_data), np.unique(pairs.ped_ids), g, a)
    key = jax.random.key(seed)
    out = {"goal": g, "axis": "x", "pairs": int(len(pairs.velocities)), "distinct": int(one.data.inputs.shape[2]),
           "num_chains": num_chains, "num_warmup": num_warmup, "num_samples": num_samples}
    with blas_one_thread():
        mcmc = make_mcmc(mean_function="constant", jitter=config.jitter, num_chains=num_chains,
                         num_warmup=num_warmup, num_samples=num_samples, target_accept=config.nuts_target_accept,
                         max_tree_depth=config.nuts_max_tree_depth, chain_method="sequential", progress=False)
        t0 = time.perf_counter()
        run_one(mcmc, one, key)
        out["collapsed_seconds"] = time.perf_counter() - t0
        samples = {k: np.asarray(v)[..., 0, 0, :] if v.ndim > 4 else np.asarray(v)[..., 0, 0]
                   for k, v in mcmc.get_samples(group_by_chain=True).items()}
        out["collapsed_min_ess_bulk"] = _min_bulk_ess(samples)

        model = functools.partial(dense_gp_model, jitter=config.jitter)
        kernel = NUTS(model, target_accept_prob=config.nuts_target_accept, max_tree_depth=config.nuts_max_tree_depth,
                      init_strategy=init_to_median(num_samples=15))
        dense = MCMC(kernel, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains,
                     chain_method="sequential", progress_bar=False, jit_model_args=True)
        x = jnp.asarray(pairs.grids, dtype=jnp.float64)
        y = jnp.asarray(pairs.velocities[:, a], dtype=jnp.float64)
        t0 = time.perf_counter()
        dense.run(key, x, y)
        out["dense_seconds"] = time.perf_counter() - t0
        samples = {k: np.asarray(v)[..., 0, 0, :] if v.ndim > 4 else np.asarray(v)[..., 0, 0]
                   for k, v in dense.get_samples(group_by_chain=True).items()}
        out["dense_min_ess_bulk"] = _min_bulk_ess(samples)
    out["collapsed_ess_per_s"] = out["collapsed_min_ess_bulk"] / out["collapsed_seconds"]
    out["dense_ess_per_s"] = out["dense_min_ess_bulk"] / out["dense_seconds"]
    out["ess_per_s_ratio"] = out["collapsed_ess_per_s"] / out["dense_ess_per_s"]
    return out


def _finite(ds, names) -> np.ndarray:
    """Every finite value of ``ds[n]`` for ``n`` in ``names`` (a constant site has NaN R-hat/ESS)."""
    vals = np.concatenate([np.ravel(ds[n].values) for n in names])
    return vals[np.isfinite(vals)] if np.isfinite(vals).any() else np.array([np.nan])


def full_run_summary(tree) -> dict:
    """Wall time, worst R-hat, smallest bulk ESS and divergences of a full NUTS posterior."""
    import arviz_stats

    post = tree["posterior"].to_dataset()
    names = [n for n in ("sigma_f", "sigma_n", "mean", "lengthscale") if n in post]
    rhat = arviz_stats.rhat(post[names])
    ess = arviz_stats.ess(post[names], method="bulk")
    per_gp = []
    gp_seconds = tree.attrs.get("gp_seconds")
    if gp_seconds is not None:  # effective samples per second of each GP's own sampler
        seconds = np.asarray(gp_seconds, dtype=np.float64).reshape(post.sizes["goal"], post.sizes["axis"])
        for g in range(seconds.shape[0]):
            for a, axis in enumerate(post["axis"].values.tolist()):
                worst = float(np.min(_finite(ess.isel(goal=g, axis=a), names)))
                per_gp.append({"goal": g, "axis": str(axis), "seconds": float(seconds[g, a]),
                               "min_ess_bulk": worst, "ess_per_s": worst / float(seconds[g, a]),
                               "divergences": int(tree["sample_stats"]["diverging"].isel(goal=g, axis=a).sum())})
    return {
        "per_gp": per_gp,
        "workers": int(tree.attrs.get("workers", 1)),
        "wall_seconds": float(tree.attrs.get("wall_seconds", float("nan"))),
        "num_chains": int(post.sizes["chain"]), "num_draws": int(post.sizes["draw"]),
        "num_warmup": int(tree.attrs.get("num_warmup", -1)),
        "max_rhat": float(np.max(_finite(rhat, names))),
        "min_ess_bulk": float(np.min(_finite(ess, names))),
        "divergences": int(tree["sample_stats"]["diverging"].sum()),
    }


def judged_ess_ratio(full: dict, short: dict) -> dict:
    """crowdgp's ESS/s on the short run's GP in the full run, and its ratio to the dense short run.

    ``full``: :func:`full_run_summary`; ``short``: :func:`ess_per_second`. Without per-GP times in
    the full run (a posterior written before ``gp_seconds`` existed) the judged ratio is the
    short runs' ratio, and ``judged_on`` says so.
    """
    row = next((r for r in full.get("per_gp", []) if r["goal"] == short["goal"] and r["axis"] == short["axis"]), None)
    if row is None:
        return {"full_run_ess_per_s": None, "full_run_ratio": None, "judged_ratio": short["ess_per_s_ratio"],
                "judged_on": "short runs (no per-GP times in the full run)"}
    full_ratio = row["ess_per_s"] / short["dense_ess_per_s"]
    return {"full_run_ess_per_s": row["ess_per_s"], "full_run_ratio": full_ratio, "judged_ratio": full_ratio,
            "judged_on": "crowdgp's full run vs the dense short run"}


def bench_nuts(scene, config, *, quick: bool = False, posterior: str | Path | None = None) -> dict:
    """The ``nuts`` result dict of ``benchmarks.json`` (the keys of its target)."""
    from crowdgp.inference.nuts_fit import run_nuts_fit

    short = dict(num_chains=2, num_warmup=20, num_samples=20) if quick else {}
    ratio = ess_per_second(scene, config, **short)
    if posterior is not None:
        from crowdgp.inference.posterior_file import load_posterior
        from crowdgp.scene import sha256_file

        tree = load_posterior(posterior).tree
        source = f"posterior file {Path(posterior).name} (sha256 {sha256_file(posterior)[:12]})"
    else:
        cfg = config.replace(nuts_chains=2, nuts_warmup=20, nuts_draws=20) if quick else config
        tree = run_nuts_fit(scene, cfg, progress=False).posterior
        source = "sampled in this run"
    full = full_run_summary(tree)
    ratio = dict(ratio, **judged_ess_ratio(full, ratio))
    met = (full["wall_seconds"] < 120 and full["max_rhat"] <= 1.01 and full["min_ess_bulk"] >= 400
           and ratio["judged_ratio"] >= 10)
    return {
        "name": "nuts",
        "crowdgp_median_s": full["wall_seconds"], "crowdgp_min_s": full["wall_seconds"],
        "crowdgp_max_s": full["wall_seconds"],
        "reference": "plain dense NumPyro GP (MultivariateNormal over every raw pair), one GP, short run: "
                     "effective samples per second compared",
        "reference_median_s": ratio["dense_seconds"],
        "ratio": ratio["judged_ratio"],
        "target": "all 2G GPs, 4 x (1000 + 1000): < 120 s, R-hat <= 1.01, ESS bulk >= 400; ESS/s >= 10x dense",
        "met": bool(met),
        "full_run": dict(full, source=source),
        "ess_per_second": ratio,
        "repetitions": 1,
    }


def per_gp_markdown(summary: dict, *, source: str) -> str:
    """A markdown table of :func:`full_run_summary`'s ``per_gp`` rows (effective samples per second
    of each GP's sampler), with the run's totals."""
    lines = ["# NUTS: effective samples per second per GP", "",
             f"Source: {source}. {summary['num_chains']} chains x ({summary['num_warmup']} + {summary['num_draws']}) "
             f"per GP, {summary['workers']} worker process(es), {summary['wall_seconds']:.1f} s wall in all; max R-hat "
             f"{summary['max_rhat']:.4f}, min ESS bulk {summary['min_ess_bulk']:.0f}, {summary['divergences']} divergences. "
             "Seconds per GP include its compilation (or its load from the compilation cache); min ESS bulk is over "
             "every site of that GP.", "",
             "| goal | axis | seconds | min ESS bulk | ESS/s | divergences |", "|---:|---|---:|---:|---:|---:|"]
    for r in summary["per_gp"]:
        lines.append(f"| {r['goal']} | {r['axis']} | {r['seconds']:.1f} | {r['min_ess_bulk']:.0f} | "
                     f"{r['ess_per_s']:.1f} | {r['divergences']} |")
    return "\n".join(lines) + "\n"
