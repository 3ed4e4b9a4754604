"""Bodies of the heavier CLI subcommands (imported lazily by :mod:`crowdgp.cli`)."""

from __future__ import annotations

import time
from pathlib import Path

import jax

from crowdgp.cli import _jobs, _load_config, _scene
from crowdgp.errors import CrowdGPError, ModelFileError
from crowdgp.provenance import stamp


def fitted_model(args, scene, config):
    """The model of ``--model``, checked against the scene, or a fresh fit (and say so)."""
    from crowdgp.inference.training import train
    from crowdgp.inference.model_file import load_model

    if args.model:
        loaded = load_model(args.model)
        if loaded.data_hash != scene.data_hash:
            raise ModelFileError(
                f"{args.model}: trained on data {loaded.data_hash[:12]}, this scene is {scene.data_hash[:12]}"
            )
        if loaded.fit.num_goals != scene.num_goals:
            raise ModelFileError(f"{args.model}: {loaded.fit.num_goals} goals, the scene has {scene.num_goals}")
        return loaded.fit, loaded.config
    print("no --model given: fitting the interaction model first ...", flush=True)
    t0 = time.perf_counter()
    fit = train(scene, config).fit
    print(f"fitted in {time.perf_counter() - t0:.1f} s", flush=True)
    return fit, config


def cmd_predict(args) -> int:
    from crowdgp.analysis.figures import plot_forecast
    from crowdgp.inference.predict import predict, save_forecast

    config = _load_config(args)
    scene = _scene(args, config)
    fit, model_config = fitted_model(args, scene, config)
    # the grid geometry must be the one the model was trained with
    config = config.replace(grid_size=model_config.grid_size, window_px=model_config.window_px,
                            mean_function=model_config.mean_function)
    if args.horizon < 1:
        raise CrowdGPError(f"--horizon must be >= 1, got {args.horizon}")
    if args.robot_goal is not None and args.robot is None:
        raise CrowdGPError("--robot-goal needs --robot")
    samples = args.samples or config.num_samples
    fc = predict(fit, scene, args.frame, args.horizon, key=jax.random.key(args.seed), robot=args.robot,
                 robot_goal=args.robot_goal, num_samples=samples, config=config, grid_mode=args.grid_mode)
    out = save_forecast(Path(args.out), fc, stamp(config, scene.data_hash))
    fig = plot_forecast(scene, fc, args.figure or Path(args.out).with_suffix(".png"))
    print(f"frame {fc.frame}: {len(fc.agent_ids)} agents, H = {args.horizon}, S = {samples}")
    print("goal posterior (agent: P(goal 0..G-1)):")
    for i, pid in enumerate(fc.agent_ids):
        tag = " robot" if fc.robot == i else (" prior (too few observations)" if fc.used_prior[i] else "")
        print(f"  {pid:>4}: " + " ".join(f"{p:.3f}" for p in fc.goal_posterior[i]) + tag)
    print(f"samples written to {out}; figure {fig}")
    return 0


def cmd_reproduce(args) -> int:
    from crowdgp.analysis.reproduce import DEFAULT_METHODS, reproduce

    config = _load_config(args)
    scene = _scene(args, config)
    jobs = _jobs(args)
    run = reproduce(scene, config, args.out, methods=args.methods or DEFAULT_METHODS,
                    protocols=args.protocols, progress=not args.no_progress, inference=args.inference,
                    posterior=args.posterior, resume=not args.no_resume, jobs=jobs,
                    motion_posterior=args.motion_posterior)
    print(f"done in {run['total_seconds']:.1f} s; table: {Path(args.out) / 'table.md'}")
    return 0


def cmd_benchmark(args) -> int:
    from crowdgp.analysis.benchmark import run_benchmarks

    config = _load_config(args)
    scene = _scene(args, config)
    repeats = 2 if args.quick else args.repeats
    from crowdgp.analysis.benchmark import BENCHES, bench_name

    benches = None if not args.only else [b for b in BENCHES if bench_name(b) in args.only]
    report = run_benchmarks(scene, config, args.out, repeats=repeats, quick=args.quick,
                            nuts_posterior=args.nuts_posterior, benches=benches, scaling=not args.no_scaling,
                            training=args.training_scaling)
    for r in report["results"]:
        ratio = "" if r["ratio"] is None else f", {r['ratio']:.1f}x vs reference"
        print(f"{r['name']}: {r['crowdgp_median_s']:.4g} s median{ratio}; target {r['target']}: "
              f"{'met' if r['met'] else 'not met'}")
    if "fit_time_scaling" in report:
        from crowdgp.analysis.benchmark_training import (
            FitTimeStudy,
            TrainingErrors,
            error_sentence,
            fit_time_sentence,
        )

        print(fit_time_sentence(FitTimeStudy(**report["fit_time_scaling"])))
        print(error_sentence(TrainingErrors(**report["training_size_errors"])))
    print(f"written to {args.out}")
    return 0
