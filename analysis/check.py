"""``crowdgp check --model ours``: simulation-based calibration of the NUTS sampler of the paper's GPs.

The GP checked is the scene's smallest (the fewest distinct training grids: on ETH goal 2, 15
grids, 96 pairs, 19 hyperparameters), so that hundreds of replicated datasets fit in minutes;
its grids and pairs are the real ones, its velocities simulated from the weak prior through the
model (:func:`crowdgp.analysis.sbc.gp_sbc`). Writes into ``--out``:

- ``sbc_ranks.csv``: the rank of every true parameter among its ``L`` posterior draws, per dataset;
- ``sbc.md`` / ``sbc.csv``: per parameter, the Kolmogorov-Smirnov p-value of the randomised PIT,
  whether its ECDF stays in the 99% simultaneous band, the largest ECDF difference, and the verdict
  at the 1% level with a Bonferroni correction over the parameters; the settings and wall time;
- ``sbc_ecdf.png``: ECDF-difference plots with the bands;
- ``run.json``: config, data hash, code version, settings, wall time.

``--quick``: 20 datasets at smoke settings (the machinery, not a calibration verdict).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from crowdgp.atomic import write_text

FULL = dict(num_datasets=200, num_warmup=300, num_samples=400, thin=4)
QUICK = dict(num_datasets=20, num_warmup=60, num_samples=60, thin=2)
LEVEL = 0.01


def smallest_gp(scene, config):
    """The GP (goal, x axis) with the fewest distinct training grids, as
    :class:`~crowdgp.inference.posterior_groups.GPData`, and its goal."""
    from crowdgp.inference.map_fit import goal_pairs
    from crowdgp.inference.posterior_groups import gp_data
    from crowdgp.models.features import pairs_by_goal, train_split

    goal_data = pairs_by_goal(scene, config, train_split(scene, config.num_train).train_ids)
    data, layout, velocity = goal_pairs(goal_data)
    g = int(np.argmin(np.asarray(data.mask)[:, 0].sum(-1)))
    return gp_data(data, layout, velocity, np.unique(goal_data.pairs[g].ped_ids), g, 0), g


def run_check(scene, config, out: str | Path, *, model: str, quick: bool = False, seed: int = 0,
              progress: bool = True) -> Path:
    """SBC of the paper's GPs (module docstring; ``model`` is the name the command was given,
    recorded in ``run.json``); returns the path of ``sbc.md``."""
    from crowdgp.analysis.sbc import gp_sbc, plot_ecdf_difference, uniformity
    from crowdgp.provenance import stamp

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = QUICK if quick else FULL
    gp, goal = smallest_gp(scene, config)
    result = gp_sbc(gp, mean_function=config.mean_function, jitter=config.jitter, seed=seed,
                    target_accept=config.nuts_target_accept, max_tree_depth=config.nuts_max_tree_depth,
                    progress=progress, **settings)
    names = list(result.ranks)
    level = LEVEL / len(names)  # Bonferroni over the parameters
    rows = []
    for name in names:
        u = uniformity(result.ranks[name], result.num_draws, prob=0.99, seed=seed)
        rows.append({"parameter": name, "ks_pvalue": u.ks_pvalue, "inside_99_band": u.inside_band,
                     "max_ecdf_difference": u.max_difference,
                     "verdict": "calibrated" if u.ks_pvalue >= level else "fails"})
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows([{k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()} for r in rows])
    write_text(out / "sbc.csv", buf.getvalue())
    ranks = io.StringIO()
    ranks.write("dataset," + ",".join(names) + "\n")
    for i in range(len(result.ranks[names[0]])):
        ranks.write(f"{i}," + ",".join(str(int(result.ranks[n][i])) for n in names) + "\n")
    write_text(out / "sbc_ranks.csv", ranks.getvalue())
    plot_ecdf_difference(result, out / "sbc_ecdf.png")
    n = len(result.ranks[names[0]])
    failed = [r["parameter"] for r in rows if r["verdict"] == "fails"]
    md = ["# Simulation-based calibration of the paper's GPs (NUTS)", "",
          f"GP: goal {goal}, axis x of `{scene.source.name}` ({int(np.asarray(gp.data.mask).sum())} distinct grids, "
          f"{int(np.asarray(gp.layout.mask).sum())} pairs, {len(names)} hyperparameters); {n} datasets simulated "
          f"from the weak prior through the model; NUTS, one chain of {settings['num_warmup']} warmup + "
          f"{settings['num_samples']} draws, one in {settings['thin']} kept (L = {result.num_draws}); "
          f"{result.seconds:.0f} s.", "",
          f"Verdict per parameter: Kolmogorov-Smirnov test of the randomised PIT at the 1% level, "
          f"Bonferroni-corrected over the {len(names)} parameters (p >= {level:.2g}).", "",
          "| parameter | KS p-value | inside the 99% band | max ECDF difference | verdict |", "|---|---|---|---|---|"]
    md += [f"| {r['parameter']} | {r['ks_pvalue']:.3f} | {'yes' if r['inside_99_band'] else 'no'} | "
           f"{r['max_ecdf_difference']:.3f} | {r['verdict']} |" for r in rows]
    md += ["", ("Every parameter passes." if not failed else f"Failing: {', '.join(failed)}.")
           + (" (Smoke settings: not a calibration verdict.)" if quick else "")]
    write_text(out / "sbc.md", "\n".join(md) + "\n")
    run = {"command": "check", "model": model, "quick": quick, "seed": seed, "goal": goal,
           "settings": settings, "seconds": result.seconds, **stamp(config, scene.data_hash)}
    write_text(out / "run.json", json.dumps(run, indent=2) + "\n")
    return out / "sbc.md"
