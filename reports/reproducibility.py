# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # crowdgp: reproducing Vemula, Muelling & Oh (ICRA 2017) with MAP and full Bayes
#
# This notebook walks the whole study: **data -> MAP and NUTS fits -> diagnostics -> prediction
# -> the table**. Every number it shows is computed here, from the ETH scene, by the same
# functions as `crowdgp reproduce`.
#
# - Render: `.venv/bin/jupytext --to ipynb reports/reproducibility.py` writes
#   `reports/reproducibility.ipynb`.
# - Run in full (the paper's configuration; NUTS 4 x (1000 + 1000) per GP takes tens of minutes on 2 cores):
#   `.venv/bin/jupytext --to ipynb --execute reports/reproducibility.py`.
# - Tiny run (what CI executes through nbclient, `tests/test_notebook.py`):
#   `CROWDGP_NOTEBOOK_QUICK=1 .venv/bin/jupytext --to ipynb --execute reports/reproducibility.py`.
#
# Outputs go to `$CROWDGP_NOTEBOOK_OUT` (default `reports/notebook/`).

# %%
import json
import os
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small matrices: BLAS threads only hurt
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax

import crowdgp
from crowdgp.config import Config, quick_config
from crowdgp.datapaths import locate_scene
from crowdgp.scene import read_scene

crowdgp.enable_x64()
QUICK = os.environ.get("CROWDGP_NOTEBOOK_QUICK") == "1"
OUT = Path(os.environ.get("CROWDGP_NOTEBOOK_OUT", "reports/notebook"))
OUT.mkdir(parents=True, exist_ok=True)
if QUICK:
    config = quick_config().replace(full_frame_stride=200, num_scenarios=1, nuts_chains=2, nuts_warmup=20,
                                    nuts_draws=20)
else:
    config = Config()
print("quick run" if QUICK else "full run", "->", OUT)
print(json.dumps(config.to_dict(), indent=None)[:400], "...")

# %% [markdown]
# ## 1. Data
# The ETH sequence of the BIWI Walking Pedestrians dataset, read from `$CROWDGP_DATA`, the user
# cache of `crowdgp data fetch`, or `../shared/data` (never copied into the repository).

# %%
scene = read_scene(locate_scene())
print(f"{scene.source}: {len(scene.ped_ids)} pedestrians, {len(scene.frames)} frames, "
      f"{scene.num_goals} destinations; data sha256 {scene.data_hash[:16]}...")

# %% [markdown]
# ## 2. MAP fit (the paper): 2G GPs from occupancy grids to velocities (eqs. 3-4)
# `ours` is fitted with the lengthscale bounds and the goal rule for pedestrians who stop that
# the training folds chose (`ours_config`, `crowdgp sensitivity`); `ours_untuned` with the
# shared ones, which the NUTS posterior below also uses.

# %%
from crowdgp.analysis.hyperparams import hyperparameter_table
from crowdgp.inference.ours_predictor import ours_config
from crowdgp.inference.training import train

trained = train(scene, ours_config(config))
fit = trained.fit
untuned = train(scene, config).fit
print(hyperparameter_table(fit, scene.destinations_px))

# %% [markdown]
# ## 3. Full Bayes: NUTS over every GP's hyperparameters (weak priors), saved as netCDF

# %%
from crowdgp.inference.nuts_fit import run_nuts_fit
from crowdgp.inference.posterior_file import load_posterior, save_posterior

nuts = run_nuts_fit(scene, config, progress=False)
posterior_path = save_posterior(OUT / "posterior.nc", nuts.posterior, config, scene.data_hash,
                                scene.destinations_px)
posterior = load_posterior(posterior_path)
print(f"NUTS: {nuts.wall_seconds:.1f} s; posterior written to {posterior_path} and read back")

# %% [markdown]
# ## 4. Diagnostics (ArviZ): R-hat, ESS, divergences, E-BFMI, rank/trace/pair/energy plots

# %%
from crowdgp.analysis.diagnostics import diagnostics_report

report = diagnostics_report(posterior.tree, OUT / "diagnostics")
print("\n".join(report.warnings) or "every R-hat <= 1.01, every ESS >= 400, no divergences")
print(f"report: {report.markdown}")

# %% [markdown]
# ### The rest of the Bayesian workflow on the same tree (ArviZ)
# One child tree per GP (`gp_<goal>_<axis>`, one sampler each) and, at the root, the
# leave-one-pedestrian-out log-likelihood of every training pedestrian: PSIS-LOO, power-scaling
# prior sensitivity and posterior predictive checks run on it as on any model
# (`docs/workflow.md`).

# %%
import arviz_stats

from crowdgp.analysis.loo_report import loo_report, ppc_report

tree = posterior.tree
print(sorted(tree.children))
loo_md = loo_report(tree, OUT / "diagnostics")
print(loo_md.read_text())
print(ppc_report(tree, OUT / "diagnostics").read_text())
print("R-hat of one GP's own sampler:", float(arviz_stats.rhat(tree["gp_0_x"])["sigma_n"]))

# %% [markdown]
# ## 5. MAP point vs posterior median and 94% interval
# The MAP of the posterior's own training goals: `ours_untuned`'s fit.

# %%
from crowdgp.analysis.hyperparams import map_vs_posterior, map_vs_posterior_markdown

side_by_side = map_vs_posterior(untuned, posterior.tree)
print(map_vs_posterior_markdown(side_by_side))

# %% [markdown]
# ## 6. Joint prediction (Algorithm 1) at one frame: MAP and full Bayes
# Full Bayes: Monte Carlo sample `s` uses its own posterior draw for its goal posterior, its
# conditioning and its velocities (the same simulator as MAP, with a draw axis).

# %%
from crowdgp.analysis.figures import plot_forecast
from crowdgp.inference.predict import predict

frame = int(scene.frames[len(scene.frames) * 2 // 3])
forecast = predict(fit, scene, frame, min(10, config.max_horizon), key=jax.random.key(0),
                   num_samples=config.num_samples, config=config)
figure = plot_forecast(scene, forecast, OUT / "forecast.png")
print(f"frame {frame}: {len(forecast.agent_ids)} agents; samples {forecast.samples_px.shape}; figure {figure}")

# %% [markdown]
# ## 7. The table: both protocols (quick run: the paper's protocol on one scenario), MAP vs NUTS
# `reproduce` with `inference="nuts"` and the posterior above evaluates `ours` and `ours_untuned`
# (type-II ML) with its weak-prior twins `ours_map`, `ours_laplace` and `ours_nuts` beside constant
# velocity, and exports `predictions.csv.gz` and `samples.nc`. The full
# run also evaluates `crowdgp` and its full-Bayes twin `crowdgp_nuts`, whose motion-prior posterior
# (magnitude-adjusted composite likelihood, ~10 min of NUTS) it samples into `motion_posterior.nc`,
# and `crowdgp_cal` / `crowdgp_nuts_cal`, the same two recalibrated online from the scene's recent
# errors (only the spread moves; their ADE is that of the method they wrap).

# %%
from crowdgp.analysis.reproduce import DEFAULT_METHODS, reproduce
from crowdgp.analysis.samples import table_from_outputs
from crowdgp.analysis.table import read_table_csv, table_csv

# ours_map / ours_laplace / ours_nuts are the weak-prior twins of ours_untuned (the same training
# goals): all four in the quick run
methods = ["ours", "ours_untuned", "constant_velocity"] if QUICK else list(DEFAULT_METHODS)
protocols = ["paper"] if QUICK else ["paper", "full"]
run = reproduce(scene, config, OUT / "reproduction", methods=methods, protocols=protocols, progress=False,
                inference="nuts", posterior=posterior_path)
table = read_table_csv(OUT / "reproduction" / "table.csv")
for r in table:
    if r.protocol == "paper" and r.units in ("px", "nats") and r.horizon == max(config.horizons):
        print(f"{r.method:>18} {r.metric:>12} H={r.horizon}: {r.value:.3f} [{r.ci_low:.3f}, {r.ci_high:.3f}] {r.units}")

# %%
motion_summary = OUT / "reproduction" / "motion_posterior_summary.md"
if motion_summary.exists():  # full run only: crowdgp's motion prior, posterior summary (ArviZ)
    print(motion_summary.read_text())

# %% [markdown]
# ## 8. Every number recomputes from the exported files

# %%
recomputed = table_from_outputs(OUT / "reproduction", config)
assert table_csv(recomputed) == (OUT / "reproduction" / "table.csv").read_text()
print(f"table.csv ({len(table)} rows) recomputed from predictions.csv.gz and samples.nc: identical")
print(f"run: {run['total_seconds']:.1f} s, methods {run['methods']}")

# %% [markdown]
# ## 9. MAP vs full Bayes: the four fits compared
# `ours_untuned` (type-II ML), `ours_map` (the weak prior's mode), `ours_laplace` and `ours_nuts`:
# PSIS-LOO and leave-future-out per training pedestrian, LOO-PIT, and the test part's forecasts
# paired against `ours_untuned`, read from the run above (`crowdgp compare --run`,
# `docs/workflow.md`).

# %%
from crowdgp.analysis.compare import run_compare

compare_md = run_compare(scene, config, OUT / "compare", run_dir=OUT / "reproduction", quick=QUICK,
                         lfo_draws=40 if QUICK else 400)
print(compare_md.read_text())
