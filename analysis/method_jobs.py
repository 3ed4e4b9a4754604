"""The per-method stages of ``crowdgp reproduce``, in this process or in worker processes.

One method's stage is: evaluate it on every protocol (:func:`crowdgp.analysis.evaluate.evaluate`)
-> ``.cache/predictions_<name>.csv.gz`` (+ ``.cache/samples_<name>.nc`` for sampling methods) ->
score its Monte Carlo samples as the file holds them (:func:`crowdgp.analysis.samples.score_samples`).
Methods never read each other's results and every prediction's PRNG key is a function of the
method, protocol, scenario, robot and frame only (:func:`~crowdgp.analysis.evaluate.prediction_key`),
so the stages of different methods can run in parallel processes and give the same bytes as one
after the other (tested).

A worker gets a :class:`MethodJob` (plain data: paths, the config's JSON, names) and rebuilds
what it needs from the files the run has already written: the scene from its folder, the MAP fit
from ``model.nc``, the posterior from ``posterior.nc``. Processes are started with ``spawn`` (JAX
is not fork-safe) and set up by :func:`crowdgp.workers.init_worker` (a Dask cluster's workers
alike); each compiles its own programs, and JAX's persistent compilation cache, when the parent
has one, lets them and later runs share the compiled ones.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from crowdgp.compile_time import measured
from crowdgp.inference.predictors import build, method


class MethodJob(NamedTuple):
    """Everything one method's stage needs, as plain data a worker process can receive.

    Attributes:
        name: the method. out_dir: the run's output folder (``model.nc`` already written there).
        scene_dir: the scene folder. seconds_per_step: the scene's step.
        config_json: :meth:`Config.to_json`. protocols: the protocols to evaluate.
        scenarios: the ``paper`` scenarios (empty without that protocol).
        extra: stage-key inputs beyond the run's (the SHA-256 of the posterior file the method
            reads, if it reads one).
        posterior: the posterior file the method reads (``Method.reads``: ``posterior.nc`` or
            ``motion_posterior.nc``), else ``None``.
        resume: reuse a finished stage whose key is unchanged. progress: tqdm bars.
    """

    name: str
    out_dir: str
    scene_dir: str
    seconds_per_step: float
    config_json: str
    protocols: tuple[str, ...]
    scenarios: tuple
    extra: dict
    posterior: str | None
    resume: bool
    progress: bool


class MethodResult(NamedTuple):
    """What one method's stage returns.

    Attributes:
        name: the method. rows: its prediction rows (:data:`~crowdgp.analysis.evaluate.COLUMNS`).
        rows_path: ``.cache/predictions_<name>.csv.gz``. payload: the stage's manifest payload
        (``num_pairs``, ``reused_rollout``, ``sampled``). samples_path: ``.cache/samples_<name>.nc``
        or ``None``. scores: :class:`~crowdgp.analysis.samples.SampleScores` of that file or
        ``None``. seconds: ``{"evaluate <name>": s, "sample metrics <name>": s}`` (what ran).
        reused: ``True`` when the evaluation was read from a finished stage. compile: per stage
        of ``seconds``, what it spent tracing, lowering, compiling and loading programs
        (:func:`crowdgp.compile_time.measured`).
    """

    name: str
    rows: dict
    rows_path: Path
    payload: dict
    samples_path: Path | None
    scores: object
    seconds: dict[str, float]
    reused: bool
    compile: dict | None = None


def run_method(job: MethodJob, *, scene=None, fit=None, tree=None, cache=None) -> MethodResult:
    """One method's stage (module docstring). ``scene``, ``fit`` (MAP), ``tree`` (posterior) and
    ``cache`` (:class:`~crowdgp.analysis.stage_cache.StageCache`) are read from ``job``'s files
    when not given (in a worker)."""
    from crowdgp.analysis.evaluate import evaluate, read_predictions, write_predictions
    from crowdgp.analysis.samples import SampleCollector, read_samples, score_samples, write_samples
    from crowdgp.analysis.stage_cache import StageCache
    from crowdgp.config import Config
    from crowdgp.models.features import train_split

    config = Config.from_json(job.config_json)
    out = Path(job.out_dir)
    if scene is None:
        from crowdgp.scene import read_scene

        scene = read_scene(job.scene_dir, seconds_per_step=job.seconds_per_step)
    if cache is None:
        cache = StageCache(out, {"config": config.to_json(), "data_sha256": scene.data_hash},
                           enabled=job.resume, clean=False)
    name = job.name
    rows_path = out / ".cache" / f"predictions_{name}.csv.gz"
    samples_path = out / ".cache" / f"samples_{name}.nc"
    stage = f"evaluate_{name}"
    key = cache.key(stage, method=name, protocols=list(job.protocols), **job.extra)
    payload = cache.lookup(stage, key)
    seconds: dict[str, float] = {}
    compiled: dict[str, dict] = {}
    reused = payload is not None
    if reused:
        rows = read_predictions(rows_path)
    else:
        entry = method(name)
        given = {"fit": fit, "posterior": tree}
        resources = {}
        if entry.reads is not None:
            resources[entry.reads] = given.get(entry.reads)
            if resources[entry.reads] is None:
                resources[entry.reads] = load_resource(entry.reads, out, job.posterior)
        split = train_split(scene, config.num_train)
        t0 = time.perf_counter()
        with measured() as compiled[f"evaluate {name}"]:
            predictor = build(name, scene, split, config, **resources)
            collector = SampleCollector(scene, config, [name]) if entry.sampled else None
            ev = evaluate(scene, [predictor], config, protocols=job.protocols,
                          scenarios=list(job.scenarios) or None, progress=job.progress, sink=collector)
        seconds[f"evaluate {name}"] = time.perf_counter() - t0
        rows = ev.rows
        write_predictions(rows_path, rows)
        outputs = [rows_path]
        if collector is not None:
            write_samples(samples_path, collector.dataset(scene.data_hash))
            outputs.append(samples_path)
        payload = {"num_pairs": {f"{p}/{m}": n for (p, m), n in ev.num_pairs.items()},
                   "reused_rollout": bool(ev.reused_rollout[name]), "sampled": collector is not None}
        cache.store(stage, key, outputs, payload)
    scores = None
    if payload["sampled"]:
        t0 = time.perf_counter()
        scores = score_samples(read_samples(samples_path), config.horizons)  # what the file holds
        seconds[f"sample metrics {name}"] = time.perf_counter() - t0
    return MethodResult(name, rows, rows_path, payload, samples_path if payload["sampled"] else None,
                        scores, seconds, reused, compiled)


def load_resource(resource: str, out: Path, posterior: str | None):
    """What a method reads (:data:`~crowdgp.inference.predictors.RESOURCES`), from the run's files:
    the MAP fit from ``out/model.nc``, a posterior's ``DataTree`` from the file ``posterior``."""
    if resource == "fit":
        from crowdgp.inference.model_file import load_model

        return load_model(out / "model.nc").fit
    if resource == "posterior":
        from crowdgp.inference.posterior_file import load_posterior

        return load_posterior(posterior).tree
    from crowdgp.inference.motion_gp.prior_nuts import load_motion_posterior

    return load_motion_posterior(posterior)


def run_methods(jobs: Sequence[MethodJob], workers: int, *, scheduler: str | None = None, on_done=None,
                prepare=None, **in_process) -> list[MethodResult]:
    """Every job's :class:`MethodResult`, in the order of ``jobs``.

    ``workers <= 1``: one after the other in this process (``in_process``: ``scene``, ``fit``,
    ``tree``, ``cache`` passed to :func:`run_method`). Otherwise a pool of ``workers`` spawned
    processes, the costliest methods first (``Method.cost``); ``scheduler``: the workers of that
    Dask cluster instead (:mod:`crowdgp.executors`). ``on_done(result)`` is called as each
    finishes (progress lines).

    ``prepare``: what the methods that read the MAP fit need first (written to ``model.nc``),
    called once in this process; it returns more ``in_process`` arguments (``{"fit": ...}``). With
    a pool, the other methods are already running while it works (the parent is otherwise idle),
    and the fitted methods are queued after it returns; without one it runs first.
    """
    if not scheduler and (workers <= 1 or len(jobs) <= 1):
        if prepare is not None:
            in_process = {**in_process, **prepare()}
        out = []
        for job in jobs:
            out.append(run_method(job, **in_process))
            if on_done is not None:
                on_done(out[-1])
        return out
    from concurrent.futures import as_completed

    from crowdgp.executors import open_executor

    order = sorted(range(len(jobs)), key=lambda i: (-method(jobs[i].name).cost, i))
    later = [i for i in order if method(jobs[i].name).reads == "fit"] if prepare is not None else []
    results: dict[int, MethodResult] = {}
    with open_executor(min(workers, len(jobs)), scheduler) as pool:  # an error cancels queued methods
        futures = {pool.submit(run_method, jobs[i]): i for i in order if i not in later}
        if prepare is not None:
            prepare()
            futures.update({pool.submit(run_method, jobs[i]): i for i in later})
        for fut in as_completed(futures):
            results[futures[fut]] = fut.result()
            if on_done is not None:
                on_done(results[futures[fut]])
    return [results[i] for i in range(len(jobs))]


def concat_scores(parts: Sequence) -> object:
    """One :class:`~crowdgp.analysis.samples.SampleScores` of several, predictions in order (as
    :func:`~crowdgp.analysis.samples.merge_samples` orders the files' records)."""
    from crowdgp.analysis.samples import SampleScores

    first = parts[0]
    per = {h: {k: np.concatenate([p.per_horizon[h][k] for p in parts]) for k in first.per_horizon[h]}
           for h in first.per_horizon}
    levels = {h: np.concatenate([p.hdr_level[h] for p in parts]) for h in first.hdr_level}
    return SampleScores(per, levels)
