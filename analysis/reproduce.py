"""``crowdgp reproduce``: fit, both evaluation protocols, every method, Table I side by side.

Stages (each timed in ``run.json``): data -> fit [-> NUTS -> diagnostics] -> goal inference ->
evaluate (one stage per method) -> table [-> sample metrics] -> figures. Finished stages are reused
on a rerun while their inputs are unchanged (:mod:`crowdgp.analysis.stage_cache`; ``--no-resume``). Everything a number in ``table.csv`` needs is written beside it:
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

from crowdgp.atomic import atomic_path, write_text
from crowdgp.config import Config
from crowdgp.provenance import stamp
from crowdgp.scene import Scene

from crowdgp.inference.predictors import DEFAULT_METHODS, RESOURCE_FILES, method, reading, with_full_bayes


class Stages:
    """Prints a line per stage and records its wall time (and notes such as "reused")."""

    def __init__(self, quiet: bool = False):
        self.times: dict[str, float] = {}
        self.notes: dict[str, str] = {}
        self.quiet = quiet

    def note(self, name: str, text: str) -> None:
        self.notes[name] = text
        if not self.quiet:
            print(f"[-] {name}: {text}", flush=True)

    def run(self, name: str, fn, *args, **kwargs):
        if not self.quiet:
            print(f"[{len(self.times) + 1}] {name} ...", flush=True)
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        self.times[name] = time.perf_counter() - t0
        if not self.quiet:
            print(f"    {name}: {self.times[name]:.1f} s", flush=True)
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
    """The example forecast and the learned behaviour (Fig. 4), written to ``out_dir``; their
    file names relative to it (``run.json`` stays true when the folder is moved or committed)."""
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
        paths.append(plot_forecast(scene, fc, out_dir / "example_prediction.png").name)
    centre = np.nanmean(scene.px[scene.present], axis=0)
    goal = int(np.argmin(scene.destinations_px[:, 1]))  # the goal "right above", as in Fig. 4
    paths.append(plot_learned_behaviour(fit, goal, scene.destinations_px, centre, config.grid_size,
                                        out_dir / "learned_behaviour.png", config.jitter).name)
    return paths




def _fit_stage(scene, config, out: Path, cache, stages):
    """MAP fit -> ``model.nc``, ``hyperparameters.txt``, ``lengthscales.png`` (reused if cached)."""
    from crowdgp.analysis.hyperparams import hyperparameter_table, plot_lengthscales
    from crowdgp.inference.training import train
    from crowdgp.inference.model_file import load_model, save_model

    key = cache.key("fit")
    if cache.lookup("fit", key) is not None:
        stages.note("fit", "reused (inputs unchanged)")
        return load_model(out / "model.nc").fit
    fit = stages.run("fit", train, scene, config).fit
    save_model(out / "model.nc", fit, config, scene.data_hash, scene.destinations_px)
    write_text(out / "hyperparameters.txt", hyperparameter_table(fit, scene.destinations_px) + "\n")
    plot_lengthscales(fit, out / "lengthscales.png", scene.destinations_px)
    cache.store("fit", key, [out / "model.nc", out / "hyperparameters.txt", out / "lengthscales.png"])
    return fit


def _posterior_file(stages, cache, stage: str, label: str, what: str, target: Path, src,
                    data_hash_of, data_hash: str, sample) -> None:
    """Make ``target``: copy it from ``src`` (an earlier run's file, whose ``data_hash_of(src)``
    must be this scene's ``data_hash``), else reuse it while the stage cache holds it, else
    ``sample()`` it (which writes ``target`` and returns the stage payload)."""
    import shutil

    from crowdgp.fileformat import check_data_hash

    if src is not None:
        src = Path(src)
        check_data_hash(src, data_hash_of(src), data_hash)
        if src.resolve() != target.resolve():
            with atomic_path(target) as tmp:
                shutil.copyfile(src, tmp)
        stages.note(label, f"{what} read from {src}")
        return
    key = cache.key(stage)
    if cache.lookup(stage, key) is not None:
        stages.note(label, "reused (inputs unchanged)")
        return
    cache.store(stage, key, [target], sample())


def _nuts_stage(scene, config, out: Path, cache, stages, fit, posterior, progress: bool, jobs: int = 1) -> tuple:
    """NUTS posterior -> ``posterior.nc`` (sampled, reused, or copied from ``posterior``), its
    diagnostics report, the prior predictive check and MAP vs posterior side by side."""
    from crowdgp.analysis.diagnostics import diagnostics_report
    from crowdgp.analysis.hyperparams import map_vs_posterior, map_vs_posterior_csv, map_vs_posterior_markdown
    from crowdgp.analysis.prior_check import run_prior_check
    from crowdgp.inference.nuts_fit import run_nuts_fit
    from crowdgp.inference.posterior_file import load_posterior, save_posterior
    from crowdgp.scene import sha256_file

    target = out / "posterior.nc"

    def sample() -> dict:
        nf = stages.run("nuts", run_nuts_fit, scene, config, progress=progress, workers=jobs)
        save_posterior(target, nf.posterior, config, scene.data_hash, scene.destinations_px)
        return {"wall_seconds": nf.wall_seconds, "gp_seconds": np.asarray(nf.seconds).tolist()}

    _posterior_file(stages, cache, "nuts", "nuts", "posterior", target, posterior,
                    lambda src: load_posterior(src).data_hash, scene.data_hash, sample)
    loaded = load_posterior(target)
    report = stages.run("diagnostics", diagnostics_report, loaded.tree, out / "diagnostics")
    run_prior_check(scene, config, out / "diagnostics" / "prior_check.png")
    rows = map_vs_posterior(fit, loaded.tree)
    write_text(out / "hyperparameters_map_vs_nuts.csv", map_vs_posterior_csv(rows))
    write_text(out / "hyperparameters_map_vs_nuts.md", "# Hyperparameters: MAP vs NUTS posterior\n\n"
               + map_vs_posterior_markdown(rows) + "\n")
    info = {"posterior_sha256": sha256_file(target), "sampler": dict(loaded.tree.attrs.items()),
            "diagnostic_warnings": report.warnings, "config_of_posterior": loaded.config.to_dict()}
    info["sampler"] = {k: (v if isinstance(v, (int, float, str)) else str(v)) for k, v in info["sampler"].items()
                       if k in ("num_chains", "num_warmup", "num_samples", "target_accept", "max_tree_depth",
                                "chain_method", "inference", "code_version")}
    return loaded.tree, info


def _motion_nuts_stage(scene: Scene, config: Config, out: Path, cache, stages, motion_posterior,
                       progress: bool) -> dict:
    """``motion_posterior.nc``: the NUTS posterior of crowdgp's motion prior (sampled now, with the
    config's ``nuts_*`` settings, or copied from ``motion_posterior``), its ArviZ summary
    (``motion_posterior_summary.csv`` / ``.md``, beside the MAP and the adjustment). Returns the
    ``run.json`` block."""
    import arviz as az

    from crowdgp.inference.motion_gp.prior_nuts import load_motion_posterior, save_motion_posterior
    from crowdgp.inference.motion_gp.predictor import fit_motion_nuts_on
    from crowdgp.models.features import train_split
    from crowdgp.models.motion_gp.options import MotionGPOptions
    from crowdgp.scene import sha256_file

    target = out / "motion_posterior.nc"

    def sample() -> dict:
        split = train_split(scene, config.num_train)
        _, post = stages.run("motion nuts", fit_motion_nuts_on, scene, split.train_ids,
                             MotionGPOptions.from_config(config), config, split.test_start_frame,
                             progress=progress)
        save_motion_posterior(target, post.tree, config, scene.data_hash)
        return {"wall_seconds": post.seconds}

    _posterior_file(stages, cache, "motion_nuts", "motion nuts", "motion posterior", target,
                    motion_posterior, lambda src: load_motion_posterior(src).attrs.get("data_sha256"),
                    scene.data_hash, sample)
    tree = load_motion_posterior(target)
    summary = az.summary(tree, kind="all", round_to="none")
    write_text(out / "motion_posterior_summary.csv", summary.to_csv())
    const = tree["constant_data"].to_dataset()
    div = int(tree["sample_stats"]["diverging"].values.sum())
    kind = tree.attrs.get("adjustment", "magnitude")
    md = [f"# crowdgp's motion prior: NUTS posterior ({kind}-adjusted composite likelihood)", "",
          f"Likelihood power w = {float(const.attrs['likelihood_scale']):.5f} (adjustment "
          f"{float(const.attrs['weight']):.5f} over {int(const['informed'].values.sum())} informed "
          f"directions of {const.sizes['direction']}; eigenvalues of H^-1 J: "
          + ", ".join(f"{v:.3g}" for v in const["eigenvalues"].values) + f"); {div} divergences; "
          f"{tree.attrs.get('num_chains')} chains x ({tree.attrs.get('num_warmup')} + "
          f"{tree.attrs.get('num_samples')}).", "",
          "| site | mean | sd | 5.5% | 94.5% | R-hat | bulk ESS | tail ESS |", "|---|---|---|---|---|---|---|---|"]
    for name, row in summary.iterrows():
        md.append(f"| {name} | {row['mean']:.4g} | {row['sd']:.3g} | {row['eti89_lb']:.4g} | "
                  f"{row['eti89_ub']:.4g} | {row['r_hat']:.3f} | {row['ess_bulk']:.0f} | {row['ess_tail']:.0f} |")
    write_text(out / "motion_posterior_summary.md", "\n".join(md) + "\n")
    attrs = {k: tree.attrs[k] for k in ("num_chains", "num_warmup", "num_samples", "target_accept",
                                        "max_tree_depth", "chain_method", "inference", "wall_seconds",
                                        "likelihood_scale", "adjustment_weight", "code_version")
             if k in tree.attrs}
    attrs = {k: (v.item() if hasattr(v, "item") else v) for k, v in attrs.items()}
    return {"motion_posterior_sha256": sha256_file(target), "sampler": attrs,
            "max_r_hat": float(summary["r_hat"].max()), "min_ess_bulk": float(summary["ess_bulk"].min()),
            "divergences": div}


def reproduce(scene: Scene, config: Config, out_dir: str | Path, *, methods: Sequence[str] = DEFAULT_METHODS,
              protocols: Sequence[str] = ("paper", "full"), progress: bool = True, inference: str = "map",
              posterior: str | Path | None = None, resume: bool = True, jobs: int = 1,
              motion_posterior: str | Path | None = None) -> dict:
    """Run the whole study; returns the ``run.json`` content.

    Args:
        inference: ``"map"`` (the paper) or ``"nuts"``: also sample the hyperparameter posterior
            (or read ``posterior``), write its diagnostics and evaluate ``ours_nuts`` beside ``ours``
            (when ``ours`` is among ``methods``), ``crowdgp_nuts`` beside ``crowdgp`` and
            ``crowdgp_nuts_cal`` beside ``crowdgp_cal``.
        posterior: a posterior file from ``crowdgp fit --inference nuts`` to use instead of sampling.
        motion_posterior: with ``inference="nuts"``, ``crowdgp_nuts`` is evaluated beside
            ``crowdgp``; its motion-prior posterior is sampled (:func:`_motion_nuts_stage`) unless
            this file (a ``motion_posterior.nc`` of an earlier run) is given.
        resume: reuse finished stages whose inputs are unchanged (:mod:`crowdgp.analysis.stage_cache`).
        jobs: evaluate this many methods at once in worker processes
            (:mod:`crowdgp.analysis.method_jobs`; the same outputs, byte for byte, as ``jobs=1``).
    """
    from crowdgp import compile_cache
    from crowdgp.analysis.evaluate import concat_predictions, concat_rows
    from crowdgp.analysis.method_jobs import MethodJob, concat_scores, run_methods
    from crowdgp.analysis.findings import findings
    from crowdgp.analysis.samples import (
        merge_samples, plot_reliability, read_samples, sample_metrics_markdown, sample_table_rows, write_samples,
    )
    from crowdgp.analysis.scenarios import select_scenarios, write_scenarios
    from crowdgp.analysis.stage_cache import StageCache
    from crowdgp.analysis.table import compute_table, rollout_notes, table_markdown, write_table_csv
    from crowdgp.models.features import train_split

    if inference not in ("map", "nuts"):
        raise ValueError(f"inference must be 'map' or 'nuts', got {inference!r}")
    if (posterior is not None or motion_posterior is not None) and inference != "nuts":
        from crowdgp.errors import ConfigError

        raise ConfigError("a posterior file (--posterior, --motion-posterior) needs inference='nuts'")
    methods = with_full_bayes(methods) if inference == "nuts" else list(methods)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(quiet=not progress)
    t_start = time.perf_counter()
    cache = StageCache(out, {"config": config.to_json(), "data_sha256": scene.data_hash}, enabled=resume)

    scenarios = stages.run("scenarios", select_scenarios, scene, config) if "paper" in protocols else []
    if scenarios:
        write_scenarios(out / "scenarios.csv", scenarios, scene)
    train_split(scene, config.num_train)  # a bad split fails here, before any work
    fitted: dict = {}

    def prepare() -> dict:
        """The MAP fit (``model.nc``) and the goal-inference report; with a worker pool this runs
        while the methods that do not read the fit are evaluated (:func:`run_methods`)."""
        fitted["fit"] = _fit_stage(scene, config, out, cache, stages)
        fitted["goal_acc"] = stages.run("goal inference", goal_inference_report, scene, config, fitted["fit"], out)
        return {"fit": fitted["fit"]}

    tree, nuts_info = (None, None)
    if reading("posterior", methods):  # its stage reads the fit, and the methods' jobs its hash
        prepare()
        prepare = None
        tree, nuts_info = _nuts_stage(scene, config, out, cache, stages, fitted["fit"], posterior, progress, jobs)
    motion_info = None
    if reading("motion_posterior", methods):
        motion_info = _motion_nuts_stage(scene, config, out, cache, stages, motion_posterior, progress)
    hashes = {"posterior": nuts_info and nuts_info["posterior_sha256"],
              "motion_posterior": motion_info and motion_info["motion_posterior_sha256"]}

    def job(name: str) -> MethodJob:
        reads = method(name).reads  # a posterior file's hash enters the stage key
        file = RESOURCE_FILES.get(reads)
        return MethodJob(name, str(out), str(scene.source), scene.seconds_per_step, config.to_json(),
                         tuple(protocols), tuple(scenarios), {reads: hashes[reads]} if file else {},
                         str(out / file) if file else None, resume, progress and jobs <= 1)

    method_jobs = [job(name) for name in methods]

    def done(res):
        for stage, seconds in res.seconds.items():
            stages.times[stage] = seconds
            if progress:
                print(f"    {stage}: {seconds:.1f} s", flush=True)
        if res.reused:
            stages.note(f"evaluate {res.name}", "reused (inputs unchanged)")
            if f"evaluate_{res.name}" not in cache.reused:  # a worker's cache told us
                cache.reused.append(f"evaluate_{res.name}")

    t_eval = time.perf_counter()
    results = run_methods(method_jobs, jobs, on_done=done, prepare=prepare, scene=scene, fit=fitted.get("fit"),
                          tree=tree, cache=cache)
    fit, goal_acc = fitted["fit"], fitted["goal_acc"]
    stages.times["evaluate (all methods, wall)"] = time.perf_counter() - t_eval
    payloads = {r.name: r.payload for r in results}
    rows = concat_rows([r.rows for r in results])
    stages.run("write predictions", concat_predictions, out / "predictions.csv.gz", [r.rows_path for r in results])
    table = stages.run("table", compute_table, rows, config)
    sample_md, sample_counts = "", {}
    sampled = [r for r in results if r.samples_path is not None]
    if sampled:
        samples = merge_samples([read_samples(r.samples_path) for r in sampled])
        write_samples(out / "samples.nc", samples)
        samples = read_samples(out / "samples.nc")  # the tables read what the file holds
        scores = concat_scores([r.scores for r in sampled])  # each scored from its own file: the same values
        sample_rows = sample_table_rows(samples, config, scores)
        plot_reliability(samples, scores, [h for h in config.horizons if h in (1, 5, config.max_horizon)],
                         out / "reliability.png")
        sample_md = sample_metrics_markdown(sample_rows)
        proto, meth = samples["protocol"].values.astype(str), samples["method"].values.astype(str)
        sample_counts = {f"{p}/{m}": int(((proto == p) & (meth == m)).sum()) for p, m in sorted(set(zip(proto, meth)))}
        table = table + sample_rows
    write_table_csv(out / "table.csv", table)
    reused = {m: p["reused_rollout"] for m, p in payloads.items()}
    notes = rollout_notes(reused)
    point_rows = [r for r in table if r.metric in ("ade", "fde", "collision_rate")]
    words = findings(point_rows)
    md = table_markdown(point_rows, notes)
    if sample_md:
        md += "\n" + sample_md
    write_text(out / "table.md", md)
    write_text(out / "findings.md", "# What the data shows\n\n" + "".join(f"- {w}\n" for w in words))
    figures = stages.run("figures", example_figures, scene, config, fit, scenarios, out)

    run = stamp(config, scene.data_hash)
    run.update(
        scene=str(scene.source),
        methods=methods,
        protocols=list(protocols),
        inference=inference,
        seeds={"map_seed": config.map_seed, "predict_seed": config.predict_seed, "nuts_seed": config.nuts_seed,
               "bootstrap_seed": config.bootstrap_seed},
        stage_seconds={k: round(v, 3) for k, v in stages.times.items()},
        stage_notes=stages.notes,
        reused_stages=cache.reused,
        total_seconds=round(time.perf_counter() - t_start, 3),
        peak_memory_mib=round(max(resource.getrusage(who).ru_maxrss for who in
                                  (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)) / 1024, 1),
        jobs=jobs,
        compile_cache=compile_cache.active(),
        scored_pairs={k: n for p in payloads.values() for k, n in p["num_pairs"].items()},
        sample_predictions=sample_counts,
        sample_frame_stride=config.sample_frame_stride,
        rollout=notes,
        goal_inference_accuracy=goal_acc,
        figures=figures,
        train_peds_per_goal=np.asarray(fit.num_peds).tolist(),
        train_pairs_per_goal=np.asarray(fit.num_pairs).tolist(),
    )
    if nuts_info is not None:
        run["nuts"] = nuts_info
    if motion_info is not None:
        run["motion_nuts"] = motion_info
    write_text(out / "run.json", json.dumps(run, indent=2, sort_keys=True) + "\n")
    if progress:
        print("\n".join(words))
    return run
