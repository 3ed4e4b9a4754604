"""MCMC diagnostics report of the NUTS posterior (ArviZ 1.x: arviz-stats + arviz-plots).

Everything is computed by ArviZ (never hand-rolled R-hat or ESS):

- the summary table per parameter: mean, sd, HDI, R-hat (rank-normalised split R-hat), ESS bulk
  and tail, MCSE of mean and sd (``arviz_stats.summary``);
- rank plots of the scalar sites (``arviz_plots.plot_rank``), a trace plot
  (``arviz_plots.plot_trace``), a pair plot of the log of the three lengthscales with the shortest
  posterior median of one GP (``arviz_plots.plot_pair``, divergences marked), and the energy plot with BFMI
  (``arviz_plots.plot_energy``) of the same GP;
- divergences, tree-depth saturation and E-BFMI per GP (each GP has its own sampler).

Warnings, in the words a statistician expects, when any R-hat > 1.01, any bulk or tail ESS < 400,
any divergent transition, any saturated tree depth, or any E-BFMI < 0.3 (Vehtari et al. 2021;
Betancourt 2016).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import xarray as xr

from crowdgp.atomic import atomic_path, write_text

RHAT_MAX = 1.01
ESS_MIN = 400
BFMI_MIN = 0.3
SCALARS = ("sigma_f", "sigma_n", "mean")


class DiagnosticsReport(NamedTuple):
    """What :func:`diagnostics_report` wrote.

    Attributes:
        markdown: path of ``diagnostics.md``. figures: paths of the PNG figures.
        warnings: the warning sentences (empty when every check passed).
        summary: the ArviZ summary as an ``xarray.Dataset`` (unrounded).
    """

    markdown: Path
    figures: list[Path]
    warnings: list[str]
    summary: xr.Dataset


def _label(name: str, index: dict) -> str:
    parts = [f"{k}={v}" for k, v in index.items()]
    return f"{name}[{', '.join(parts)}]" if parts else name


def summary_rows(summary: xr.Dataset) -> list[tuple[str, dict[str, float]]]:
    """Flatten an ``arviz_stats.summary(..., fmt="xarray")`` Dataset to (label, stats) rows."""
    rows = []
    for name in summary.data_vars:
        da = summary[name]
        other = [d for d in da.dims if d != "summary"]
        stacked = da.stack(_row=other) if other else da.expand_dims(_row=[0])
        for i in range(stacked.sizes["_row"]):
            one = stacked.isel(_row=i)
            index = {d: one[d].item() for d in other}
            rows.append((_label(name, index), {str(k): float(v) for k, v in zip(one["summary"].values, one.values)}))
    return rows


def _markdown_table(rows: list[tuple[str, dict[str, float]]]) -> str:
    cols = list(rows[0][1]) if rows else []
    head = "| parameter | " + " | ".join(cols) + " |"
    sep = "|---|" + "---:|" * len(cols)

    def fmt(col: str, v: float) -> str:
        if not np.isfinite(v):
            return str(v)
        if col.startswith("ess"):
            return f"{int(v)}"
        if col == "r_hat":
            return f"{v:.3f}"
        return f"{v:.3g}"

    body = ["| " + label + " | " + " | ".join(fmt(c, stats[c]) for c in cols) + " |" for label, stats in rows]
    return "\n".join([head, sep, *body])


def sampler_checks(tree: xr.DataTree) -> xr.Dataset:
    """Per-GP sampler statistics: divergences, saturated tree depth, max tree depth, E-BFMI.

    Returns a Dataset with dims ``goal``, ``axis`` (``bfmi_min``: the lowest chain's E-BFMI).
    """
    import arviz_stats

    stats = tree["sample_stats"].to_dataset()
    out = xr.Dataset()
    out["divergences"] = stats["diverging"].sum(("chain", "draw"))
    if "reached_max_tree_depth" in stats:
        out["max_depth_hits"] = stats["reached_max_tree_depth"].sum(("chain", "draw"))
    out["tree_depth_max"] = stats["tree_depth"].max(("chain", "draw"))
    if "step_size" in stats:
        out["step_size"] = stats["step_size"].mean(("chain", "draw"))
    bfmi = arviz_stats.bfmi(stats[["energy"]])  # one value per chain and GP
    out["bfmi_min"] = bfmi["energy"].min("chain")
    return out


def convergence_warnings(summary: xr.Dataset, checks: xr.Dataset, num_draws_total: int) -> list[str]:
    """The warning sentences for the thresholds of the module docstring."""
    rows = summary_rows(summary)
    warnings = []
    bad_rhat = [(lbl, s["r_hat"]) for lbl, s in rows if not s["r_hat"] <= RHAT_MAX]
    if bad_rhat:
        worst = max(bad_rhat, key=lambda t: t[1] if np.isfinite(t[1]) else np.inf)
        warnings.append(
            f"R-hat exceeds {RHAT_MAX} for {len(bad_rhat)} of {len(rows)} parameters (worst {worst[0]}: "
            f"{worst[1]:.3f}): the chains have not mixed, and the between-chain variance is still large "
            "relative to the within-chain variance. Do not use these draws for inference; run longer "
            "chains (more warmup) and check for multimodality."
        )
    for kind in ("ess_bulk", "ess_tail"):
        bad = [(lbl, s[kind]) for lbl, s in rows if not s[kind] >= ESS_MIN]
        if bad:
            worst = min(bad, key=lambda t: t[1] if np.isfinite(t[1]) else -np.inf)
            what = "posterior means and medians" if kind == "ess_bulk" else "tail quantiles and intervals"
            warnings.append(
                f"{kind.replace('_', ' ')} is below {ESS_MIN} for {len(bad)} of {len(rows)} parameters "
                f"(lowest {worst[0]}: {worst[1]:.0f} of {num_draws_total} draws): Monte Carlo error of "
                f"{what} is not negligible; draw more samples."
            )
    div = int(checks["divergences"].sum())
    if div:
        if "goal" in checks["divergences"].dims:
            where = [f"goal {g} axis {a}: {int(checks['divergences'].sel(goal=g, axis=a))}"
                     for g in checks["goal"].values for a in checks["axis"].values
                     if int(checks["divergences"].sel(goal=g, axis=a))]
            where = f" ({'; '.join(where)})"
        else:
            where = ""
        warnings.append(
            f"{div} divergent transitions after warmup{where}: the sampler met curvature it "
            "could not integrate, and the draws may be biased away from those regions. Raise "
            "target_accept (e.g. 0.95) or reparameterise; do not ignore them."
        )
    if "max_depth_hits" in checks and int(checks["max_depth_hits"].sum()):
        warnings.append(
            f"{int(checks['max_depth_hits'].sum())} transitions hit the maximum tree depth: an efficiency "
            "problem (trajectories were cut short), not a bias by itself; expect low ESS."
        )
    low = checks["bfmi_min"] < BFMI_MIN
    if bool(low.any()):
        warnings.append(
            f"E-BFMI below {BFMI_MIN} for {int(low.sum())} sampler(s) (lowest {float(checks['bfmi_min'].min()):.2f}): "
            "the momentum resampling explores the energy distribution poorly (heavy tails / funnel); "
            "the sampler may not explore the posterior fully."
        )
    return warnings


def posterior_warnings(tree: xr.DataTree) -> list[str]:
    """The warnings of :func:`convergence_warnings` for any NUTS tree (one sampler or the GPs'
    concatenation): ArviZ's summary of every posterior variable and the sampler checks."""
    import arviz_stats

    post = tree["posterior"].to_dataset()
    summary = arviz_stats.summary(post, fmt="xarray", round_to="none")
    num_total = post.sizes["chain"] * post.sizes["draw"]
    warnings = convergence_warnings(summary, sampler_checks(tree), num_total)
    if post.sizes["chain"] < 2:
        warnings.append("only one chain: R-hat cannot compare chains (split R-hat only).")
    return warnings


def warnings_markdown(warnings: list[str]) -> list[str]:
    """The "Sampler warnings" section of a report (markdown lines)."""
    return ["## Sampler warnings", ""] + ([f"- **WARNING**: {w}" for w in warnings] or [
        f"- none: R-hat <= {RHAT_MAX}, ESS >= {ESS_MIN}, no divergences, E-BFMI >= {BFMI_MIN}."])


def shortest_lengthscales(tree: xr.DataTree, goal: int, axis: str, k: int = 3) -> list[int]:
    """The ``k`` cells of GP ``(goal, axis)`` with the shortest posterior median lengthscale."""
    med = tree["posterior"]["lengthscale"].sel(goal=goal, axis=axis).median(("chain", "draw"))
    return [int(c) for c in med["cell"].values[np.argsort(med.values)[:k]]]


def _save(pc, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig = pc.viz["figure"].item() if hasattr(pc, "viz") else pc
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return path


def diagnostics_report(tree: xr.DataTree, out_dir: str | Path, *, goal: int | None = None,
                       axis: str = "x", ci_prob: float = 0.94) -> DiagnosticsReport:
    """Write ``diagnostics.md`` and its figures into ``out_dir``.

    Args:
        tree: the NUTS posterior (:class:`~crowdgp.inference.nuts_fit.NutsFit.posterior` or a file
            read back with :func:`crowdgp.inference.posterior_file.load_posterior`).
        goal, axis: the GP of the pair and energy plots; default the goal with the most training
            pedestrians (``constant_data.num_peds``), else goal 0.
        ci_prob: HDI probability of the summary.
    """
    import matplotlib

    matplotlib.use("Agg")
    import arviz_plots
    import arviz_stats

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    post = tree["posterior"].to_dataset()
    names = [n for n in ("sigma_f", "sigma_n", "mean", "lengthscale") if n in post]
    summary = arviz_stats.summary(post[names], fmt="xarray", ci_kind="hdi", ci_prob=ci_prob, round_to="none")
    checks = sampler_checks(tree)
    num_total = post.sizes["chain"] * post.sizes["draw"]
    warnings = convergence_warnings(summary, checks, num_total)

    if goal is None:
        cd = tree["constant_data"] if "constant_data" in tree.children else None
        goal = int(np.argmax(cd["num_peds"].values)) if cd is not None and "num_peds" in cd else 0
    figures = []
    scalars = [n for n in SCALARS if n in post]
    if post.sizes["chain"] >= 2:
        pc = arviz_plots.plot_rank(tree, var_names=scalars, backend="matplotlib")
        figures.append(_save(pc, out / "rank_scalars.png"))
    else:  # rank plots compare chains: with one chain show its trace instead
        pc = arviz_plots.plot_trace(tree, var_names=scalars, backend="matplotlib")
        figures.append(_save(pc, out / "trace_scalars.png"))
    pc = arviz_plots.plot_trace(tree, var_names=["sigma_n"], backend="matplotlib")
    figures.append(_save(pc, out / "trace_sigma_n.png"))
    cells = shortest_lengthscales(tree, goal, axis)
    one = tree.sel(goal=goal, axis=axis)
    # log scale: lengthscale posteriors are heavy-tailed (an irrelevant cell has no upper bound)
    log_ls = np.log(one["posterior"]["lengthscale"].sel(cell=cells)).rename("log_lengthscale")
    pair_tree = xr.DataTree.from_dict({"posterior": log_ls.to_dataset(),
                                       "sample_stats": one["sample_stats"].to_dataset()})
    pc = arviz_plots.plot_pair(pair_tree, var_names=["log_lengthscale"], backend="matplotlib")
    figures.append(_save(pc, out / f"pair_lengthscale_goal{goal}_{axis}.png"))
    pc = arviz_plots.plot_energy(one, backend="matplotlib")
    figures.append(_save(pc, out / f"energy_goal{goal}_{axis}.png"))

    lines = ["# NUTS diagnostics", ""]
    attrs = tree.attrs
    lines.append(
        f"{post.sizes['chain']} chains x {post.sizes['draw']} draws per GP "
        f"(warmup {attrs.get('num_warmup', '?')}, target acceptance {attrs.get('target_accept', '?')}), "
        f"{post.sizes['goal'] * post.sizes['axis']} GPs, one sampler per GP."
    )
    if post.sizes["chain"] < 2:
        warnings.append("only one chain: R-hat cannot compare chains (split R-hat only) and convergence "
                        "to the same distribution from different starts is not checked; run at least 4 chains.")
    lines += ["", "## Warnings", ""]
    lines += [f"- **WARNING**: {w}" for w in warnings] or ["- none: R-hat <= 1.01, ESS >= 400, no divergences."]
    lines += ["", "## Sampler per GP", "",
              "| goal | axis | divergences | max-depth hits | max tree depth | step size | min E-BFMI |",
              "|---:|---|---:|---:|---:|---:|---:|"]
    for g in checks["goal"].values:
        for a in checks["axis"].values:
            c = checks.sel(goal=g, axis=a)
            hits = int(c["max_depth_hits"]) if "max_depth_hits" in c else 0
            lines.append(f"| {g} | {a} | {int(c['divergences'])} | {hits} | {int(c['tree_depth_max'])} | "
                         f"{float(c['step_size']):.3g} | {float(c['bfmi_min']):.2f} |")
    lines += ["", f"## Summary (HDI {ci_prob:.0%}; R-hat: rank-normalised split; ESS bulk/tail)", "",
              _markdown_table(summary_rows(summary)), "", "## Figures", ""]
    captions = {
        "rank_scalars.png": "Rank plots (ECDF difference) of sigma_f, sigma_n, mean: uniform ranks across chains mean good mixing.",
        "trace_sigma_n.png": "Trace of sigma_n per GP.",
        "trace_scalars.png": "Traces of sigma_f, sigma_n, mean (one chain: rank plots need several chains).",
        f"pair_lengthscale_goal{goal}_{axis}.png": f"Pair plot of log lengthscale of the 3 shortest-median cells of goal {goal}, axis {axis} (cells {cells}); divergences marked.",
        f"energy_goal{goal}_{axis}.png": f"Energy and energy-transition distributions (BFMI) of goal {goal}, axis {axis}.",
    }
    for f in figures:
        lines += [f"![{f.name}]({f.name})", "", captions[f.name], ""]
    md = out / "diagnostics.md"
    write_text(md, "\n".join(lines) + "\n")
    return DiagnosticsReport(md, figures, warnings, summary)
