"""Bodies of the heavier CLI subcommands (imported lazily by :mod:`crowdgp.cli`)."""

from __future__ import annotations

import time
from pathlib import Path

import jax

from crowdgp.arguments import jobs as _jobs
from crowdgp.arguments import load_config as _load_config
from crowdgp.arguments import scene as _scene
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
    from crowdgp.inference.ours_predictor import ours_config

    print("no --model given: fitting the interaction model first ...", flush=True)
    t0 = time.perf_counter()
    fit = train(scene, ours_config(config)).fit
    print(f"fitted in {time.perf_counter() - t0:.1f} s", flush=True)
    return fit, config


def cmd_predict(args) -> int:
    from crowdgp.inference.predict import predict

    if args.method == "crowdgp":
        return predict_motion_gp(args)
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
                 robot_goal=args.robot_goal, num_samples=samples, config=config,
                 grid_mode=args.grid_mode or "mean")
    _write_forecast(args, scene, fc, config, samples)
    return 0


def _write_forecast(args, scene, fc, config, samples: int) -> None:
    """The forecast file, its figure, and the summary lines of ``crowdgp predict``."""
    from crowdgp.analysis.figures import plot_forecast
    from crowdgp.inference.predict import save_forecast

    out = save_forecast(Path(args.out), fc, stamp(config, scene.data_hash))
    fig = plot_forecast(scene, fc, args.figure or Path(args.out).with_suffix(".png"))
    print(f"frame {fc.frame}: {len(fc.agent_ids)} agents, H = {args.horizon}, S = {samples}")
    print("goal posterior (agent: P(goal 0..G-1)):")
    for i, pid in enumerate(fc.agent_ids):
        tag = " robot" if fc.robot == i else (" prior (too few observations)" if fc.used_prior[i] else "")
        print(f"  {pid:>4}: " + " ".join(f"{p:.3f}" for p in fc.goal_posterior[i]) + tag)
    print(f"samples written to {out}; figure {fig}")


# --- crowdgp's model (--method crowdgp) ----------------------------------------------------------


def fit_crowdgp(scene, config):
    """crowdgp's model fitted on the paper's training split as the ``crowdgp`` method of
    ``crowdgp reproduce`` fits it (:func:`crowdgp.inference.motion_gp.predictor.build`, options
    from the config's ``motion_gp_*`` keys)."""
    from crowdgp.inference.motion_gp.predictor import build
    from crowdgp.models.features import train_split
    from crowdgp.numerics import require_x64

    require_x64()
    return build(scene, train_split(scene, config.num_train), config)


def motion_gp_table(predictor) -> str:
    """The fitted motion prior and GP correction of a ``MotionGPPredictor``, as text."""
    import numpy as np

    lines = []
    axes = ("along", "lateral")
    if predictor.motion is not None:
        m, p = predictor.motion, predictor.motion.params
        lines += [f"motion prior (MAP over {m.num_windows} training windows, "
                  f"{'converged' if m.converged else 'NOT converged'}):",
                  f"{'axis':<8} {'phi':>8} {'sd_d':>8} {'sd_u':>8} {'sd_r':>8} {'kappa':>8} {'kappa_r':>8}",
                  "-" * 62]
        for a, name in enumerate(axes):
            lines.append(f"{name:<8} {float(p.phi[a]):8.4f} {np.sqrt(float(p.q_d[a])):8.4f} "
                         f"{np.sqrt(float(p.q_u[a])):8.4f} {np.sqrt(float(p.r[a])):8.4f} "
                         f"{float(p.kappa[a]):8.4f} {float(p.kappa_r[a]):8.4f}")
        lines.append(f"per-agent pooling: {float(p.pool):.4g} (sd_d, sd_u px/step; sd_r px)")
    fit = predictor.fit
    if fit is not None:
        h = fit.predictor.hyper
        use = ("rollout x" + f"{predictor.opts.gp_gain:g}") if predictor.opts.motion else "the dynamics"
        lines += [f"GP correction ({use}; MAP over {fit.num_pairs} pairs, {fit.predictor.z.shape[0]} inducing "
                  f"inputs of D = {fit.predictor.z.shape[1]}, {'converged' if fit.converged else 'NOT converged'}):",
                  f"{'axis':<8} {'sigma_f':>8} {'sigma_n':>8} {'mean':>8} {'min_ls':>8} {'max_ls':>8}", "-" * 53]
        for a, name in enumerate(axes):
            ls = np.asarray(h.lengthscale[a])
            lines.append(f"{name:<8} {float(h.sigma_f[a]):8.4f} {float(h.sigma_n[a]):8.4f} "
                         f"{float(h.mean[a]):8.4f} {ls.min():8.3g} {ls.max():8.3g}")
    elif predictor.motion is not None:
        lines.append("no GP correction (motion_gp_gp_gain = 0)")
    return "\n".join(lines)


def fit_motion_gp(out, scene, config) -> int:
    """``crowdgp fit --method crowdgp``: fit, print the parameters, write the model file."""
    from crowdgp.inference.motion_gp.model_file import save_motion_gp
    from crowdgp.models.motion_gp.options import MotionGPOptions

    opts = MotionGPOptions.from_config(config)
    parts = ("motion prior MAP" + (f" + GP correction x{opts.gp_gain:g}" if opts.gp_gain > 0 else "")
             if opts.motion else "GP dynamics (motion prior off)")
    print(f"fitting crowdgp's model ({parts}) on the first {config.num_train} pedestrians of "
          f"{scene.source} ...", flush=True)
    t0 = time.perf_counter()
    predictor = fit_crowdgp(scene, config)
    elapsed = time.perf_counter() - t0
    print(motion_gp_table(predictor))
    print(f"fit time: {elapsed:.2f} s (including JAX compilation)")
    path = save_motion_gp(out, predictor, config, scene.data_hash)
    print(f"model written to {path}")
    return 0


def motion_gp_model(args, scene, config):
    """``(fit, motion, opts, model config)`` of ``--model`` (checked against the scene), or of a
    fresh fit (and say so)."""
    from crowdgp.inference.motion_gp.model_file import load_motion_gp

    if args.model:
        loaded = load_motion_gp(args.model)
        if loaded.data_hash != scene.data_hash:
            raise ModelFileError(
                f"{args.model}: fitted on data {loaded.data_hash[:12]}, this scene is {scene.data_hash[:12]}"
            )
        if loaded.fit is not None and len(loaded.fit.goal_counts) != scene.num_goals:
            raise ModelFileError(f"{args.model}: {len(loaded.fit.goal_counts)} goals, the scene has "
                                 f"{scene.num_goals}")
        return loaded.fit, loaded.motion, loaded.opts, loaded.config
    print("no --model given: fitting crowdgp's model first ...", flush=True)
    t0 = time.perf_counter()
    predictor = fit_crowdgp(scene, config)
    print(f"fitted in {time.perf_counter() - t0:.1f} s", flush=True)
    return predictor.fit, predictor.motion, predictor.opts, config


def motion_gp_forecast(predictor, scene, frame: int, horizon: int, *, key, robot=None, robot_goal=None):
    """A :class:`~crowdgp.inference.predict.CrowdForecast` of crowdgp's model at ``frame``: the
    crowd of :func:`~crowdgp.inference.crowd.observe_crowd`, goal posterior and samples of
    ``predictor.predict(crowd, horizon, key)``. ``used_prior``: the goal posterior is the uniform
    prior (an agent without a velocity pair to weigh goals by, or a model without the GP's goal
    inference)."""
    import numpy as np

    from crowdgp.inference.crowd import observe_crowd
    from crowdgp.inference.motion_gp.rollout import residual_features
    from crowdgp.inference.predict import crowd_forecast

    crowd = observe_crowd(scene, frame, robot=robot, robot_goal=robot_goal)
    pred = predictor.predict(crowd, horizon, key)
    n = len(crowd.agent_ids)
    opts = predictor.opts
    infers_goals = predictor.fit is not None and opts.use_goal and (not opts.motion or opts.gp_gain > 0)
    has_pairs = residual_features(crowd, opts).pair_mask[:n].any(axis=1)
    used_prior = ~has_pairs if infers_goals else np.ones(n, bool)
    if crowd.robot is not None:
        used_prior[crowd.robot] = False
    return crowd_forecast(scene, crowd, frame, pred.samples_px, pred.mean_px, pred.goal_posterior, used_prior,
                          method=predictor.name)


def predict_motion_gp(args) -> int:
    """``crowdgp predict --method crowdgp``: the forecast of crowdgp's model (its file, or a fit)."""
    import dataclasses

    from crowdgp.inference.motion_gp.predictor import MotionGPPredictor

    if args.grid_mode is not None:
        raise CrowdGPError("--grid-mode is an option of --method ours; crowdgp's model rolls out with its "
                           "own (motion_gp_grid_mode)")
    if args.horizon < 1:
        raise CrowdGPError(f"--horizon must be >= 1, got {args.horizon}")
    if args.robot_goal is not None and args.robot is None:
        raise CrowdGPError("--robot-goal needs --robot")
    config = _load_config(args)
    scene = _scene(args, config)
    fit, motion, opts, model_config = motion_gp_model(args, scene, config)
    samples = args.samples or config.num_samples
    # the model's grid geometry and options; the forecast's config records what was used
    config = config.replace(grid_size=model_config.grid_size, window_px=model_config.window_px,
                            num_samples=samples,
                            **{opts.prefix + f.name: getattr(opts, f.name) for f in dataclasses.fields(opts)})
    predictor = MotionGPPredictor(fit, config, motion=motion, opts=opts)
    fc = motion_gp_forecast(predictor, scene, args.frame, args.horizon, key=jax.random.key(args.seed),
                            robot=args.robot, robot_goal=args.robot_goal)
    _write_forecast(args, scene, fc, config, samples)
    return 0


# --- ablation ------------------------------------------------------------------------------------


def cmd_sensitivity(args) -> int:
    """``crowdgp sensitivity``: the paper's model under its open choices, on training folds
    (or, with ``--test``, once on the test part)."""
    from crowdgp.analysis import sensitivity as sens

    config = _load_config(args)
    scene = _scene(args, config)
    quick_variants = list(sens.VARIANTS)[:2]
    variants = args.variants or (quick_variants if args.quick else None)
    if args.test:
        run = sens.test_part(scene, config, args.out, variants=variants, protocols=args.protocols,
                             progress=not args.no_progress)
        print(f"{len(run['variants'])} variants on the test part in {run['total_seconds']:.0f} s: "
              f"{Path(args.out) / 'test.md'}")
        return 0
    stride = args.stride if args.stride is not None else (40 if args.quick else 5)
    run = sens.sensitivity(scene, config, args.out, variants=variants, k=args.folds, stride=stride,
                           progress=not args.no_progress)
    print(f"{len(run['variants'])} variants on {len(run['folds'])} folds in {run['total_seconds']:.0f} s: "
          f"{Path(args.out) / 'sensitivity.md'}")
    return 0


def cmd_check(args) -> int:
    """``crowdgp check``: simulation-based calibration (:mod:`crowdgp.analysis.check`)."""
    from crowdgp.analysis.check import run_check

    config = _load_config(args)
    scene = _scene(args, config)
    md = run_check(scene, config, args.out, model=args.model, quick=args.quick, seed=args.seed,
                   progress=not args.no_progress)
    print(md.read_text())
    print(f"written: {md}, {md.with_name('sbc.csv')}, {md.with_name('sbc_ranks.csv')}, {md.with_name('sbc_ecdf.png')}")
    return 0


def cmd_compare(args) -> int:
    """``crowdgp compare``: MAP vs full Bayes (:mod:`crowdgp.analysis.compare`)."""
    import json

    from crowdgp.analysis.compare import run_compare
    from crowdgp.config import Config

    if args.run:
        run_json = Path(args.run) / "run.json"
        if not run_json.exists():
            raise CrowdGPError(f"{args.run}: no run.json (give the folder of a `crowdgp reproduce` run)")
        try:
            config = Config.from_dict(json.loads(run_json.read_text())["config"])
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise CrowdGPError(f"{run_json}: not a crowdgp run record ({exc})") from exc
    else:
        config = _load_config(args)
    scene = _scene(args, config)
    md = run_compare(scene, config, args.out, run_dir=args.run, quick=args.quick, laplace_draws=args.laplace_draws,
                     lfo_draws=args.lfo_draws, min_pedestrians=args.min_pedestrians, kfold=args.kfold,
                     progress=not args.no_progress)
    print(md.read_text())
    names = ("compare.csv", "heldout.csv", "loo_pit.png", "calibration.png", "run.json")
    print("written: " + ", ".join(str(md.with_name(n)) for n in (md.name, *names)))
    return 0


def cmd_ablation(args) -> int:
    """``crowdgp ablation``: the fold ablation, the one test run (``--final``) or paired
    differences of a reproduce folder (``--paired-from``)."""
    from crowdgp.analysis import ablation as ab

    out = Path(args.out)
    if args.paired_from:
        if not (Path(args.paired_from) / "run.json").is_file():
            raise CrowdGPError(f"{args.paired_from}: no run.json: not an output folder of `crowdgp reproduce`")
        methods = [m for m in args.methods.split(",") if m]
        paths = ab.write_paired_from(args.paired_from, methods, out, args.stem)
        print(f"paired differences to constant velocity of {', '.join(methods)} written to "
              f"{', '.join(map(str, paths))}")
        return 0
    if args.scene and args.data and Path(args.scene) != Path(args.data):
        raise CrowdGPError(f"two scenes given: {args.scene} and --data {args.data}")
    args.data = args.scene or args.data
    defaults = None if args.quick else (ab.FINAL_DEFAULTS if args.final else ab.FOLD_DEFAULTS)
    config = _load_config(args, defaults)
    explicit = {"num_samples": args.samples, "bootstrap_samples": args.bootstrap,
                "nuts_warmup": args.nuts_warmup, "nuts_draws": args.nuts_draws}
    config = config.replace(**{k: v for k, v in explicit.items() if v is not None})
    scene = _scene(args, config)
    t0 = time.perf_counter()
    if args.final:
        print(f"the one test run of crowdgp's default on {scene.source} (S = {config.num_samples}) ...", flush=True)
        paths = ab.write_final_test(scene, config, out)
    else:
        variants = [v for v in args.variants.split(",") if v] or (list(ab.QUICK_VARIANTS) if args.quick else None)
        selected = ab.select_variants(variants)
        stride = args.stride if args.stride is not None else (ab.QUICK_STRIDE if args.quick else ab.DEFAULT_STRIDE)
        if stride < 1:
            raise CrowdGPError(f"--stride must be >= 1, got {stride}")
        print(f"fold ablation of {len(selected)} variants on {scene.source} (S = {config.num_samples}, "
              f"every {stride}. fold frame) ...", flush=True)
        log = (lambda m: None) if args.no_progress else (lambda m: print(m, flush=True))
        paths = ab.write_fold_ablation(scene, config, out, variants=list(selected), stride=stride,
                                       stem=args.stem, log=log)
    print(f"done in {time.perf_counter() - t0:.1f} s; written to {', '.join(map(str, paths))}")
    return 0


def cmd_reproduce(args) -> int:
    from crowdgp.analysis.reproduce import DEFAULT_METHODS, reproduce

    config = _load_config(args)
    scene = _scene(args, config)
    jobs = _jobs(args)
    run = reproduce(scene, config, args.out, methods=args.methods or DEFAULT_METHODS,
                    protocols=args.protocols, progress=not args.no_progress, inference=args.inference,
                    posterior=args.posterior, resume=not args.no_resume, jobs=jobs,
                    scheduler=args.scheduler, motion_posterior=args.motion_posterior)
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
