"""PSIS-LOO and prior sensitivity of a NUTS posterior of the paper's GPs (ArviZ 1.x, arviz-stats).

Everything is computed by ArviZ on the tree of :mod:`crowdgp.inference.nuts_fit`:

- ``loo.csv`` / ``loo.md``: ``arviz_stats.loo`` on the whole model (the root's stacked
  ``log_likelihood``, one term per training pedestrian) and on every GP's own tree: ELPD, its
  standard error, ``p_loo``, the number of pedestrians, the largest Pareto k and how many exceed
  ArviZ's threshold (``good_k``, which depends on the number of draws); the pedestrians with the
  largest k;
- ``psense.csv`` / ``psense.md``: ``arviz_stats.psense_summary`` on the whole model (power-scaling
  sensitivity of each parameter to the weak prior and to the likelihood; Kallioinen et al. 2023);
- ``ppc.csv`` / ``ppc.md``: posterior predictive checks per goal of the quantities a walker is
  made of: the mean and the standard deviation of the speed over the goal's training pairs, and
  the mean heading (circular). A replicated pair is the x and y GPs' replicated velocities at the
  same draw (the two GPs are independent given their hyperparameters). Reported: the observed
  value, the replicated median and 90% interval, and the posterior predictive p-value
  ``P(T(y_rep) >= T(y))`` (near 0 or 1: the model does not reproduce that feature).

The pointwise unit and what PSIS-LOO estimates with it are in ``docs/workflow.md``.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import xarray as xr
from numpy.typing import NDArray

from crowdgp.atomic import write_text

COLUMNS = ("tree", "elpd", "se", "p_loo", "pedestrians", "max_k", "k_above_good", "good_k")


def _row(name: str, loo) -> dict:
    k = np.asarray(loo.pareto_k.values if hasattr(loo.pareto_k, "values") else loo.pareto_k).reshape(-1)
    good = float(getattr(loo, "good_k", 0.7))
    return {"tree": name, "elpd": float(loo.elpd), "se": float(loo.se), "p_loo": float(loo.p),
            "pedestrians": int(loo.n_data_points), "max_k": float(np.max(k)),
            "k_above_good": int(np.sum(k > good)), "good_k": good}


def loo_rows(tree: xr.DataTree) -> tuple[list[dict], object]:
    """One row for the whole model and one per GP child tree (``gp_*``); and the whole model's
    ``ELPDData`` (pointwise values included)."""
    import warnings

    import arviz_stats

    def one(name, data):
        try:
            with warnings.catch_warnings():  # the Pareto k are reported in the table
                warnings.simplefilter("ignore", UserWarning)
                loo = arviz_stats.loo(data, pointwise=True)
        except ValueError:  # too few draws for Pareto smoothing
            return {c: (name if c == "tree" else np.nan) for c in COLUMNS}, None
        return _row(name, loo), loo

    rows, whole = [], None
    for name, data in [("all GPs", tree)] + [(n, tree[n]) for n in sorted(tree.children) if n.startswith("gp_")]:
        row, loo = one(name, data)
        rows.append(row)
        whole = loo if name == "all GPs" else whole
    return rows, whole


def _csv(rows: list[dict], columns) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    return buf.getvalue()


def loo_report(tree: xr.DataTree, out_dir: str | Path, *, worst: int = 5) -> Path:
    """Write ``loo.csv``, ``loo.md``, ``psense.csv`` and ``psense.md`` into ``out_dir``; returns
    the path of ``loo.md``."""


    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, whole = loo_rows(tree)
    write_text(out / "loo.csv", _csv(rows, COLUMNS))
    post = tree["posterior"]
    draws = post.sizes["chain"] * post.sizes["draw"]
    md = ["# PSIS-LOO of the NUTS posterior", "",
          f"Leave-one-pedestrian-out (all of a training pedestrian's pairs held out together), "
          f"{draws} draws; `all GPs` adds each pedestrian's x and y terms of their goal's GPs. "
          f"Pareto k above `good_k` means the importance sampling of that pedestrian is unreliable.", "",
          "| tree | ELPD | SE | p_loo | pedestrians | max Pareto k | k > good_k | good_k |",
          "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if not np.isfinite(r["elpd"]):
            md.append(f"| {r['tree']} | not computed: too few draws for Pareto smoothing | | | | | | |")
            continue
        md.append(f"| {r['tree']} | {r['elpd']:.1f} | {r['se']:.1f} | {r['p_loo']:.1f} | {r['pedestrians']} | "
                  f"{r['max_k']:.2f} | {r['k_above_good']} | {r['good_k']:.2f} |")
    if whole is None:
        write_text(out / "loo.md", "\n".join(md) + "\n")
        _psense(tree, out, draws)
        return out / "loo.md"
    k = np.asarray(whole.pareto_k.values).reshape(-1)
    ped = np.asarray(tree["log_likelihood"]["pedestrian"].values)
    order = np.argsort(-k)[:worst]
    md += ["", f"The {len(order)} pedestrians with the largest Pareto k (whole model):", "",
           "| pedestrian | Pareto k | elpd_loo |", "|---|---|---|"]
    elpd_i = np.asarray(whole.elpd_i.values).reshape(-1)
    md += [f"| {int(ped[i])} | {k[i]:.2f} | {elpd_i[i]:.1f} |" for i in order]
    write_text(out / "loo.md", "\n".join(md) + "\n")
    _psense(tree, out, draws)
    return out / "loo.md"


PPC_STATS = ("mean speed", "sd of speed", "mean heading")


def _stats(vx: NDArray, vy: NDArray) -> dict[str, NDArray]:
    """The PPC statistics over the last axis (pairs): px/step and degrees."""
    speed = np.hypot(vx, vy)
    heading = np.degrees(np.arctan2(np.mean(vy / np.maximum(speed, 1e-12), -1),
                                    np.mean(vx / np.maximum(speed, 1e-12), -1)))
    return {"mean speed": speed.mean(-1), "sd of speed": speed.std(-1), "mean heading": heading}


def ppc_rows(tree: xr.DataTree) -> list[dict]:
    """One row per goal and statistic (:data:`PPC_STATS`); needs the child trees' predictive groups."""
    goals = sorted({int(n.split("_")[1]) for n in tree.children if n.startswith("gp_")})
    rows = []
    for g in goals:
        x, y = tree[f"gp_{g}_x"], tree[f"gp_{g}_y"]
        obs = _stats(x["observed_data"]["velocity"].values, y["observed_data"]["velocity"].values)
        rx = np.asarray(x["posterior_predictive"]["velocity"].values, dtype=np.float64)
        ry = np.asarray(y["posterior_predictive"]["velocity"].values, dtype=np.float64)
        rep = _stats(rx.reshape(-1, rx.shape[-1]), ry.reshape(-1, ry.shape[-1]))
        for name in PPC_STATS:
            r, o = rep[name], float(obs[name])
            if name == "mean heading":  # circular: the replicated headings around the observed one
                r = o + (r - o + 180.0) % 360.0 - 180.0
            lo, med, hi = np.quantile(r, [0.05, 0.5, 0.95])
            rows.append({"goal": g, "statistic": name, "observed": o, "replicated_median": float(med),
                         "replicated_5": float(lo), "replicated_95": float(hi),
                         "p_value": float(np.mean(r >= o)), "pairs": int(rx.shape[-1])})
    return rows


def ppc_report(tree: xr.DataTree, out_dir: str | Path) -> Path:
    """Write ``ppc.csv`` and ``ppc.md`` (module docstring); returns the path of ``ppc.md``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = ppc_rows(tree)
    write_text(out / "ppc.csv", _csv(rows, list(rows[0])))
    md = ["# Posterior predictive checks of the training velocities", "",
          "Per goal, over its training pairs: the observed statistic, its replicated median and 90% "
          "interval over the posterior draws, and P(T(y_rep) >= T(y)). Speeds in px/step, headings in "
          "degrees (image axes).", "",
          "| goal | statistic | observed | replicated median | replicated 90% | p-value | pairs |",
          "|---|---|---|---|---|---|---|"]
    md += [f"| {r['goal']} | {r['statistic']} | {r['observed']:.2f} | {r['replicated_median']:.2f} | "
           f"[{r['replicated_5']:.2f}, {r['replicated_95']:.2f}] | {r['p_value']:.3f} | {r['pairs']} |" for r in rows]
    write_text(out / "ppc.md", "\n".join(md) + "\n")
    return out / "ppc.md"


def posterior_record(posterior_path: str | Path, tree: xr.DataTree, config, data_hash: str, out_dir: str | Path) -> Path:
    """``run.json`` beside a posterior's reports: the file's SHA-256 and size (it is regenerated,
    not committed), the sampler's settings and times, and the provenance block."""
    import json

    from crowdgp.provenance import stamp
    from crowdgp.scene import sha256_file

    path = Path(posterior_path)
    keep = ("inference", "num_chains", "num_warmup", "num_samples", "target_accept", "max_tree_depth",
            "chain_method", "workers", "wall_seconds")
    sampler = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in tree.attrs.items() if k in keep}
    for k in ("gp_seconds", "groups_seconds"):
        if k in tree.attrs:
            sampler[k] = [float(x) for x in np.ravel(tree.attrs[k])]
    record = {"posterior": path.name, "posterior_sha256": sha256_file(path), "posterior_bytes": path.stat().st_size,
              "groups": sorted(tree.children), "sampler": sampler, **stamp(config, data_hash)}
    out = Path(out_dir) / "run.json"
    write_text(out, json.dumps(record, indent=2) + "\n")
    return out


def _psense(tree: xr.DataTree, out: Path, draws: int) -> None:
    import warnings

    import arviz_stats

    ps = ["# Prior sensitivity of the NUTS posterior (power scaling)", "",
          "`arviz_stats.psense_summary` on the whole model: the sensitivity of each parameter's "
          "posterior to power-scaling the weak prior and the likelihood, and ArviZ's diagnosis "
          "(threshold 0.05).", ""]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            summary = arviz_stats.psense_summary(tree)
    except ValueError as exc:  # too few draws for the Pareto-smoothed weights
        ps.append(f"Not computed with {draws} draws: {exc}.")
        write_text(out / "psense.csv", "parameter,prior,likelihood,diagnosis\n")
    else:
        write_text(out / "psense.csv", summary.to_csv())
        ps += ["| parameter | prior | likelihood | diagnosis |", "|---|---|---|---|"]
        for name, row in summary.iterrows():
            ps.append(f"| {name} | {float(row['prior']):.3f} | {float(row['likelihood']):.3f} | {row['diagnosis']} |")
    write_text(out / "psense.md", "\n".join(ps) + "\n")
