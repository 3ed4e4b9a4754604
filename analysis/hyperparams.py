"""Reporting the learned hyperparameters: a table for the terminal and the lengthscale maps.

The lengthscale maps show, per goal and axis, the ``M x M`` ARD lengthscales on the image-axis
grid (top row = cells above the agent, towards smaller image rows): short lengthscales mark the
cells whose occupancy changes the velocity (the paper's analysis, Sec. V-C).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from crowdgp.analysis.figures import pyplot, save_figure
from crowdgp.atomic import atomic_path
from crowdgp.inference.map_fit import AXES, InteractionFit


def hyperparameter_table(fit: InteractionFit, destinations_px: np.ndarray | None = None) -> str:
    """A plain-text table: per goal and axis, sigma_f, sigma_n, mean, log ML and lengthscales."""
    m2 = fit.hyper.lengthscale.shape[-1]
    m = int(round(np.sqrt(m2)))
    lines = []
    head = f"{'goal':>4} {'axis':>4} {'peds':>5} {'pairs':>6} {'grids':>6} {'sigma_f':>8} {'sigma_n':>8} {'mean':>7} {'logML':>10} ok"
    lines.append(head)
    lines.append("-" * len(head))
    for g in range(fit.num_goals):
        for a, name in enumerate(AXES):
            lines.append(
                f"{g:>4} {name:>4} {int(fit.num_peds[g]):>5} {int(fit.num_pairs[g]):>6} "
                f"{int(fit.num_distinct[g]):>6} {float(fit.hyper.sigma_f[g, a]):>8.3f} "
                f"{float(fit.hyper.sigma_n[g, a]):>8.3f} {float(fit.hyper.mean[g, a]):>7.2f} "
                f"{float(fit.log_marginal[g, a]):>10.2f} {'yes' if fit.converged[g, a] else 'NO'}"
            )
    lines.append("")
    lines.append(f"lengthscales (neighbour counts), {m}x{m} grid, top row = above the agent in the image:")
    for g in range(fit.num_goals):
        where = "" if destinations_px is None else f" at px ({destinations_px[g, 0]:.0f}, {destinations_px[g, 1]:.0f})"
        for a, name in enumerate(AXES):
            ls = np.asarray(fit.hyper.lengthscale[g, a]).reshape(m, m)
            lines.append(f"goal {g}{where}, {name}:")
            lines.extend("   " + " ".join(f"{v:9.3g}" for v in row) for row in ls)
    return "\n".join(lines)


def plot_lengthscales(fit: InteractionFit, path: str | Path, destinations_px: np.ndarray | None = None) -> Path:
    """Figure of the ``M x M`` lengthscale maps (log10 colour) per goal (columns) and axis (rows)."""
    plt = pyplot()

    m2 = fit.hyper.lengthscale.shape[-1]
    m = int(round(np.sqrt(m2)))
    g_n = fit.num_goals
    fig, axes = plt.subplots(2, g_n, figsize=(2.6 * g_n + 1, 5.4), squeeze=False, constrained_layout=True)
    logs = np.log10(np.asarray(fit.hyper.lengthscale))
    vmin, vmax = float(np.min(logs)), float(np.max(logs))
    im = None
    for g in range(g_n):
        for a, name in enumerate(AXES):
            ax = axes[a, g]
            grid = logs[g, a].reshape(m, m)
            im = ax.imshow(grid, cmap="viridis_r", vmin=vmin, vmax=vmax, extent=(-0.5, m - 0.5, m - 0.5, -0.5))
            for b in range(m):
                for c in range(m):
                    ax.text(c, b, f"{10 ** grid[b, c]:.2g}", ha="center", va="center", fontsize=7,
                            color="white" if grid[b, c] < (vmin + vmax) / 2 else "black")
            ax.plot([(m - 1) / 2], [(m - 1) / 2], marker="+", color="red", ms=10)
            title = f"goal {g}, v_{name}"
            if destinations_px is not None:
                title += f"\n-> ({destinations_px[g, 0]:.0f}, {destinations_px[g, 1]:.0f}) px"
            ax.set_title(title, fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.colorbar(im, ax=axes, shrink=0.8, label="log10 lengthscale (short = relevant cell)")
    fig.suptitle("ARD lengthscales per grid cell (image axes; + = agent)")
    return save_figure(fig, path, dpi=120)


def plot_mean_profile(profile, path: str | Path) -> Path:
    """The profile log marginal likelihood along each GP's mean
    (:class:`~crowdgp.inference.mean_check.MeanProfile`), relative to its maximum over the grid;
    the fitted mean (solid) and the data mean +- 2 clustered standard errors (dashed, band)."""
    plt = pyplot()

    c = profile.check
    g_n = profile.values.shape[0]
    fig, axes = plt.subplots(2, g_n, figsize=(2.6 * g_n + 1, 5.0), squeeze=False, constrained_layout=True)
    for g in range(g_n):
        for a, name in enumerate(AXES):
            ax = axes[a, g]
            v, l = profile.values[g, a], profile.log_marginal[g, a]
            keep = np.isfinite(v)
            ax.plot(v[keep], l[keep] - np.max(l[keep]), "o-", ms=3, color="k")
            ax.axvline(c.fitted[g, a], color="C3", lw=1.2, label="fitted")
            ax.axvline(c.data_mean[g, a], color="C0", ls="--", lw=1.2, label="data mean")
            if np.isfinite(c.se[g, a]):
                ax.axvspan(c.data_mean[g, a] - 2 * c.se[g, a], c.data_mean[g, a] + 2 * c.se[g, a],
                           color="C0", alpha=0.15)
            ax.set_title(f"goal {g}, v_{name}", fontsize=9)
            ax.tick_params(labelsize=7)
            if a == 1:
                ax.set_xlabel("mean (px/step)", fontsize=8)
            if g == 0:
                ax.set_ylabel("profile log ML - max (nats)", fontsize=8)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Profile log marginal likelihood along the constant mean (other hyperparameters re-maximised)")
    return save_figure(fig, path, dpi=110)


def plot_training_tracks(scene, train_ids, goals, path: str | Path) -> Path:
    """The training tracks over the reference image, coloured by their true goal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 6), constrained_layout=True)
    if scene.reference_image is not None:
        ax.imshow(plt.imread(scene.reference_image))
    colors = plt.get_cmap("tab10")
    for pid, g in zip(train_ids, goals):
        tr = scene.track(int(pid))
        ax.plot(tr.px[:, 0], tr.px[:, 1], color=colors(int(g) % 10), lw=1.2)
        ax.plot(tr.px[-1, 0], tr.px[-1, 1], "o", color=colors(int(g) % 10), ms=3)
    for g, (x, y) in enumerate(scene.destinations_px):
        ax.plot(x, y, "*", color=colors(g % 10), ms=14, mec="k", clip_on=False)
        ax.annotate(f"goal {g}", (x, y), textcoords="offset points", xytext=(5, 5), annotation_clip=False)
    ax.set_xlim(0, 640)
    ax.set_ylim(520, -180)
    ax.set_xlabel("x = column (px)")
    ax.set_ylabel("y = row (px)")
    ax.set_title(f"{len(train_ids)} training pedestrians coloured by true goal")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def map_vs_posterior(fit: InteractionFit, tree, ci_prob: float = 0.94) -> list[dict]:
    """MAP point vs posterior median and central ``ci_prob`` interval of every hyperparameter.

    Returns one dict per (goal, axis, parameter[, cell]) with keys ``goal``, ``axis``,
    ``parameter`` (``sigma_f``, ``sigma_n``, ``mean``, ``lengthscale[c]``), ``map``, ``median``,
    ``low``, ``high`` and ``map_inside`` (the MAP point lies in the interval). Units: px/step for
    the sigmas and the mean, neighbour counts for lengthscales.
    """
    post = tree["posterior"]
    tail = (1 - ci_prob) / 2
    out = []
    for name in ("sigma_f", "sigma_n", "mean", "lengthscale"):
        da = post[name]
        q = da.quantile([tail, 0.5, 1 - tail], dim=("chain", "draw"))
        point = np.asarray(getattr(fit.hyper, name))
        for g in range(fit.num_goals):
            for a, axis in enumerate(AXES):
                cells = range(da.sizes["cell"]) if "cell" in da.dims else [None]
                for c in cells:
                    sel = {"goal": g, "axis": axis} | ({} if c is None else {"cell": c})
                    lo, med, hi = (float(v) for v in q.sel(sel).values)
                    mp = float(point[g, a] if c is None else point[g, a, c])
                    out.append({"goal": g, "axis": axis, "parameter": name if c is None else f"lengthscale[{c}]",
                                "map": mp, "median": med, "low": lo, "high": hi,
                                "map_inside": bool(lo <= mp <= hi)})
    return out


def map_vs_posterior_csv(rows: list[dict]) -> str:
    head = "goal,axis,parameter,map,median,low,high,map_inside"
    return "\n".join([head] + [f"{r['goal']},{r['axis']},{r['parameter']},{r['map']!r},{r['median']!r},"
                               f"{r['low']!r},{r['high']!r},{int(r['map_inside'])}" for r in rows]) + "\n"


def map_vs_posterior_markdown(rows: list[dict], ci_prob: float = 0.94) -> str:
    """The scalar hyperparameters side by side, and a count of lengthscales whose MAP lies outside."""
    lines = [f"| goal | axis | parameter | MAP | posterior median [{ci_prob:.0%} interval] |", "|---:|---|---|---:|---|"]
    for r in rows:
        if r["parameter"].startswith("lengthscale"):
            continue
        lines.append(f"| {r['goal']} | {r['axis']} | {r['parameter']} | {r['map']:.3g} | "
                     f"{r['median']:.3g} [{r['low']:.3g}, {r['high']:.3g}]{'' if r['map_inside'] else ' (MAP outside)'} |")
    ls = [r for r in rows if r["parameter"].startswith("lengthscale")]
    outside = sum(not r["map_inside"] for r in ls)
    lines += ["", f"Lengthscales: the MAP point lies outside the posterior's {ci_prob:.0%} interval for "
                  f"{outside} of {len(ls)} (goal, axis, cell); all in `hyperparameters_map_vs_nuts.csv`."]
    return "\n".join(lines)
