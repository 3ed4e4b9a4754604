"""``crowdgp reproduce``: fit, both evaluation protocols, every method, Table I side by side.

Stages (each timed in ``run.json``): data -> fit -> goal inference -> evaluate -> table ->
figures. Everything a number in ``table.csv`` needs is written beside it:
``predictions.csv.gz`` (every scored point, px and m), ``scenarios.csv``, ``model.nc``, ``run.json``
(config, data SHA-256, code version, package versions, stage times, peak memory).
"""

from __future__ import annotations

import json
import resource
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from crowdgp.atomic import write_text
from crowdgp.config import Config
from crowdgp.provenance import stamp
from crowdgp.scene import Scene

DEFAULT_METHODS = ("ours", "ours_frozen", "igp", "constant_velocity", "social_force")


class Stages:
    """Prints a line per stage and records its wall time."""

    def __init__(self, quiet: bool = False):
        self.times: dict[str, float] = {}
        self.quiet = quiet

    def run(self, name: str, fn, *args, **kwargs):
        if not self.quiet:
            print(f"[{len(self.times) + 1}] {name} ...", flush=True)
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        self.times[name] = time.perf_counter() - t0
        if not self.quiet:
            print(f"    {name}: {self.times[name]:.1f} s", flush=True)
        return out


def build_predictors(scene: Scene, split, config: Config, fit, methods: Sequence[str]):
    import crowdgp.inference.baseline_predictors  # noqa: F401  (registers the baselines)
    import crowdgp.inference.igp_predictor  # noqa: F401
    import crowdgp.inference.ours_predictor  # noqa: F401
    from crowdgp.inference.predictors import REGISTRY

    out = []
    for name in methods:
        if name not in REGISTRY:
            raise ValueError(f"unknown method {name!r}; known: {sorted(REGISTRY)}")
        factory = REGISTRY[name]
        out.append(factory(scene, split, config, fit=fit) if name.startswith("ours") else factory(scene, split, config))
    return out


def goal_inference_report(scene, config, fit, out_dir: Path) -> dict:
    """Goal-inference accuracy on the test pedestrians vs observed steps, per mean function."""
    from crowdgp.analysis.goal_accuracy import accuracy_csv, goal_accuracy, plot_accuracy
    from crowdgp.inference.training import train
    from crowdgp.models.features import all_grids

    grids = all_grids(scene, config)
    test_ids = scene.ped_ids[config.num_train:]
    results = {}
    for mf in ("zero", "constant"):
        f = fit if mf == config.mean_function else train(scene, config.replace(mean_function=mf)).fit
        results[mf] = goal_accuracy(f, scene, test_ids, config, grids=grids)
    write_text(out_dir / "goal_inference.csv", accuracy_csv(results))
    plot_accuracy(results, out_dir / "goal_inference.png", scene.num_goals)
    return {mf: r.accuracy.tolist() for mf, r in results.items()}


def example_figures(scene, config, fit, scenarios, out_dir: Path) -> list[str]:
    import jax

    from crowdgp.analysis.figures import plot_forecast, plot_learned_behaviour
    from crowdgp.inference.predict import predict

    paths = []
    if scenarios:
        sc = scenarios[0]
        frames = sc.frames(scene)
        frame = int(frames[len(frames) // 2])
        fc = predict(fit, scene, frame, min(10, config.max_horizon), key=jax.random.key(config.predict_seed),
                     num_samples=config.num_samples, config=config)
        paths.append(str(plot_forecast(scene, fc, out_dir / "example_prediction.png")))
    centre = np.nanmean(scene.px[scene.present], axis=0)
    goal = int(np.argmin(scene.destinations_px[:, 1]))  # the goal "right above", as in Fig. 4
    paths.append(str(plot_learned_behaviour(fit, goal, scene.destinations_px, centre, config.grid_size,
                                            out_dir / "learned_behaviour.png", config.jitter)))
    return paths


def reproduce(scene: Scene, config: Config, out_dir: str | Path, *, methods: Sequence[str] = DEFAULT_METHODS,
              protocols: Sequence[str] = ("paper", "full"), progress: bool = True) -> dict:
    """Run the whole study; returns the ``run.json`` content."""
    from crowdgp.analysis.evaluate import evaluate, write_predictions
    from crowdgp.analysis.findings import findings
    from crowdgp.analysis.hyperparams import hyperparameter_table, plot_lengthscales
    from crowdgp.analysis.scenarios import select_scenarios, write_scenarios
    from crowdgp.analysis.table import compute_table, rollout_notes, write_table_csv, write_table_md
    from crowdgp.inference.training import train
    from crowdgp.modelfile import save_model

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(quiet=not progress)
    t_start = time.perf_counter()

    scenarios = stages.run("scenarios", select_scenarios, scene, config) if "paper" in protocols else []
    if scenarios:
        write_scenarios(out / "scenarios.csv", scenarios, scene)
    trained = stages.run("fit", train, scene, config)
    save_model(out / "model.nc", trained.fit, config, scene.data_hash, scene.destinations_px)
    write_text(out / "hyperparameters.txt", hyperparameter_table(trained.fit, scene.destinations_px) + "\n")
    plot_lengthscales(trained.fit, out / "lengthscales.png", scene.destinations_px)
    goal_acc = stages.run("goal inference", goal_inference_report, scene, config, trained.fit, out)
    predictors = stages.run("build methods", build_predictors, scene, trained.split, config, trained.fit, methods)
    ev = stages.run("evaluate", evaluate, scene, predictors, config, protocols=protocols,
                    scenarios=scenarios or None, progress=progress)
    stages.run("write predictions", write_predictions, out / "predictions.csv.gz", ev.rows)
    table = stages.run("table", compute_table, ev.rows, config)
    write_table_csv(out / "table.csv", table)
    notes = rollout_notes(ev.reused_rollout)
    words = findings(table)
    write_table_md(out / "table.md", table, notes)
    write_text(out / "findings.md", "# What the data shows\n\n" + "".join(f"- {w}\n" for w in words))
    figures = stages.run("figures", example_figures, scene, config, trained.fit, scenarios, out)

    run = stamp(config, scene.data_hash)
    run.update(
        scene=str(scene.source),
        methods=list(methods),
        protocols=list(protocols),
        stage_seconds={k: round(v, 3) for k, v in stages.times.items()},
        total_seconds=round(time.perf_counter() - t_start, 3),
        peak_memory_mib=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        scored_pairs={f"{p}/{m}": n for (p, m), n in ev.num_pairs.items()},
        rollout=notes,
        goal_inference_accuracy=goal_acc,
        figures=figures,
        train_peds_per_goal=trained.fit.num_peds.tolist(),
        train_pairs_per_goal=trained.fit.num_pairs.tolist(),
    )
    write_text(out / "run.json", json.dumps(run, indent=2, sort_keys=True) + "\n")
    if progress:
        print("\n".join(words))
    return run
