"""The ``crowdgp`` command: ``data``, ``fit``, ``predict``, ``reproduce``, ``benchmark``.

Argument parsing lives here only; every subcommand calls library functions.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from crowdgp.config import Config, quick_config
from crowdgp.errors import CrowdGPError

REPORTS = Path("reports")


def _load_config(args: argparse.Namespace) -> Config:
    config = quick_config() if getattr(args, "quick", False) else Config()
    if getattr(args, "config", None):
        config = config.replace(**json.loads(Path(args.config).read_text()))
    overrides = {}
    for item in getattr(args, "set", None) or []:
        if "=" not in item:
            raise CrowdGPError(f"--set expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    if overrides:
        overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
        config = config.replace(**overrides)
    return config


def _jobs(args) -> int:
    """``--jobs`` (worker processes), default the CPU count capped at 4 (memory: a worker holds
    its own compiled programs, 0.5-3 GB)."""
    jobs = args.jobs if getattr(args, "jobs", None) is not None else min(os.cpu_count() or 1, 4)
    if jobs < 1:
        raise CrowdGPError(f"--jobs must be at least 1, got {jobs}")
    return jobs


def _scene(args, config):
    from crowdgp.datapaths import locate_scene
    from crowdgp.scene import read_scene

    return read_scene(locate_scene(args.data), seconds_per_step=config.seconds_per_step)


def _add_common(p: argparse.ArgumentParser, data: bool = True) -> None:
    if data:
        p.add_argument("--data", metavar="DIR", help="scene folder in the ewap layout (default: see README)")
    p.add_argument("--config", metavar="JSON", help="JSON file of config overrides")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", help="override one config value (JSON value)")
    p.add_argument("--quick", action="store_true", help="tiny configuration (smoke tests)")


# --- data ----------------------------------------------------------------------------------------
def cmd_data_fetch(args) -> int:
    from crowdgp.fetch import fetch_scene

    dest = fetch_scene(args.url, Path(args.dest) if args.dest else None, progress=not args.quiet)
    print(f"ETH scene ready at {dest}")
    return 0


def cmd_data_info(args) -> int:
    import numpy as np

    from crowdgp.datapaths import locate_scene
    from crowdgp.models.features import train_split, true_goals
    from crowdgp.scene import read_scene

    config = _load_config(args)
    folder = locate_scene(args.data)
    scene = read_scene(folder, seconds_per_step=config.seconds_per_step)
    lengths = scene.present.sum(axis=0)
    split = train_split(scene, config.num_train)
    goals = true_goals(scene, split.train_ids, config.goal_heading_steps)
    print(f"scene: {folder}")
    print(f"observations: {int(scene.present.sum())}, pedestrians: {scene.num_peds}, frames: {len(scene.frames)} "
          f"({scene.frames[0]}..{scene.frames[-1]})")
    print(f"frames per step: {scene.frames_per_step}, seconds per step: {scene.seconds_per_step}")
    print(f"mean track length: {lengths.mean():.1f} steps; max agents in one frame: {scene.present.sum(1).max()}")
    print(f"destinations (px, x=col y=row): {np.round(scene.destinations_px, 1).tolist()}")
    print(f"training: first {config.num_train} pedestrians, true goals per destination: "
          f"{np.bincount(goals[goals >= 0], minlength=scene.num_goals).tolist()}; test part from frame {split.test_start_frame}")
    print(f"data sha256: {scene.data_hash}")
    return 0


# --- fit -----------------------------------------------------------------------------------------
def cmd_fit(args) -> int:
    from crowdgp.analysis.hyperparams import hyperparameter_table, plot_lengthscales, plot_training_tracks
    from crowdgp.inference.training import train
    from crowdgp.inference.model_file import save_model
    from crowdgp.models.features import true_goals

    config = _load_config(args)
    if args.mean_function:
        config = config.replace(mean_function=args.mean_function)
    if args.prior:
        config = config.replace(prior=args.prior)
    for flag, key in (("chains", "nuts_chains"), ("warmup", "nuts_warmup"), ("draws", "nuts_draws"),
                      ("target_accept", "nuts_target_accept"), ("seed", "nuts_seed")):
        if getattr(args, flag, None) is not None:
            config = config.replace(**{key: getattr(args, flag)})
    scene = _scene(args, config)
    if args.inference == "nuts":
        return _fit_nuts(args, scene, config)
    print(f"fitting {2 * scene.num_goals} GPs ({config.mean_function} mean, {config.prior} prior) on the first "
          f"{config.num_train} pedestrians of {scene.source} ...", flush=True)
    t0 = time.perf_counter()
    trained = train(scene, config)
    elapsed = time.perf_counter() - t0
    print(hyperparameter_table(trained.fit, scene.destinations_px))
    print(f"fit time: {elapsed:.2f} s (including JAX compilation)")
    out = save_model(args.out, trained.fit, config, scene.data_hash, scene.destinations_px)
    print(f"model written to {out}")
    reports = Path(args.reports)
    fig = plot_lengthscales(trained.fit, reports / "lengthscales.png", scene.destinations_px)
    goals = true_goals(scene, trained.split.train_ids, config.goal_heading_steps)
    tracks = plot_training_tracks(scene, trained.split.train_ids, goals, reports / "training_tracks.png")
    print(f"figures: {fig}, {tracks}")
    return 0


def _fit_nuts(args, scene, config) -> int:
    """``crowdgp fit --inference nuts``: posterior file, diagnostics report, prior predictive check."""
    from crowdgp.analysis.diagnostics import diagnostics_report
    from crowdgp.analysis.prior_check import run_prior_check
    from crowdgp.inference.nuts_fit import run_nuts_fit
    from crowdgp.inference.posterior_file import save_posterior

    print(f"NUTS for {2 * scene.num_goals} GPs ({config.mean_function} mean, weak priors): {config.nuts_chains} "
          f"chains x ({config.nuts_warmup} warmup + {config.nuts_draws} draws) each, seed {config.nuts_seed}, "
          f"target acceptance {config.nuts_target_accept}", flush=True)
    nf = run_nuts_fit(scene, config, progress=not args.no_progress, workers=_jobs(args))
    out = Path(args.out if args.out != "model.nc" else "posterior.nc")
    save_posterior(out, nf.posterior, config, scene.data_hash, scene.destinations_px)
    print(f"sampling time: {nf.wall_seconds:.1f} s (compilation included); posterior written to {out}")
    report = diagnostics_report(nf.posterior, Path(args.reports) / "diagnostics")
    prior, _ = run_prior_check(scene, config, Path(args.reports) / "diagnostics" / "prior_check.png")
    for w in report.warnings:
        print(f"WARNING: {w}")
    if not report.warnings:
        print("diagnostics: every R-hat <= 1.01, every ESS >= 400, no divergences")
    print(f"diagnostics report: {report.markdown}; prior predictive check: {prior}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="crowdgp",
        description="Cooperative navigation in dense crowds: per-goal GP interaction models "
        "(Vemula et al., ICRA 2017) as a Bayesian study.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    data = sub.add_parser("data", help="get and inspect scenes")
    dsub = data.add_subparsers(dest="data_command", required=True)
    fetch = dsub.add_parser("fetch", help="download the ETH scene (BIWI Walking Pedestrians) into the user cache")
    fetch.add_argument("--url", help="archive URL (default: the config's fetch_url)")
    fetch.add_argument("--dest", metavar="DIR", help="destination folder (default: the user cache)")
    fetch.add_argument("--quiet", action="store_true")
    fetch.set_defaults(func=cmd_data_fetch)
    info = dsub.add_parser("info", help="summarise a scene")
    _add_common(info)
    info.set_defaults(func=cmd_data_info)

    fit = sub.add_parser("fit", help="fit the per-goal GP interaction model (MAP / type-II ML)")
    _add_common(fit)
    fit.add_argument("--out", metavar="FILE", default="model.nc", help="model file to write (netCDF)")
    fit.add_argument("--mean-function", choices=("zero", "constant"))
    fit.add_argument("--prior", choices=("flat", "weak"), help="flat = type-II ML (the paper); weak = MAP")
    fit.add_argument("--reports", metavar="DIR", default=str(REPORTS), help="folder for the figures")
    fit.add_argument("--inference", choices=("map", "nuts"), default="map",
                     help="map: point estimate (the paper); nuts: full posteriors (writes posterior.nc "
                          "and <reports>/diagnostics/)")
    fit.add_argument("--chains", type=int, help="NUTS chains per GP (config nuts_chains, 4)")
    fit.add_argument("--warmup", type=int, help="NUTS warmup iterations per chain (config nuts_warmup, 1000)")
    fit.add_argument("--draws", type=int, help="NUTS kept draws per chain (config nuts_draws, 1000)")
    fit.add_argument("--target-accept", type=float, help="NUTS target acceptance (config nuts_target_accept, 0.8)")
    fit.add_argument("--seed", type=int, help="NUTS seed (config nuts_seed, 0)")
    fit.add_argument("--jobs", type=int, default=None, metavar="N",
                     help="NUTS: GPs sampled at once in worker processes (default: the CPU count, at most 4; "
                          "1: one after the other). The draws do not depend on it")
    fit.add_argument("--no-progress", action="store_true", help="no NUTS progress bar")
    fit.set_defaults(func=cmd_fit)

    for name, fn_name, help_text in _LATER:
        p = sub.add_parser(name, help=help_text)
        _LATER_ARGS[name](p)
        p.set_defaults(func=_lazy(fn_name))
    return parser


def _lazy(dotted: str):
    def run(args):
        module, _, attr = dotted.rpartition(".")
        import importlib

        return getattr(importlib.import_module(module), attr)(args)

    return run


def _predict_args(p):
    _add_common(p)
    p.add_argument("--model", metavar="FILE", help="model file from `crowdgp fit` (default: fit first)")
    p.add_argument("--frame", type=int, required=True, help="prediction frame t")
    p.add_argument("--horizon", type=int, default=20, help="steps to predict (default 20)")
    p.add_argument("--robot", type=int, help="id of the pedestrian who is the robot")
    p.add_argument("--robot-goal", type=int, help="the robot's destination index (0-based row of destinations.txt)")
    p.add_argument("--samples", type=int, help="Monte Carlo samples S (default: config, 100)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed")
    p.add_argument("--grid-mode", choices=("mean", "per_sample", "frozen"), default="mean")
    p.add_argument("--out", metavar="FILE", default="prediction.nc", help="netCDF output")
    p.add_argument("--figure", metavar="FILE", help="figure path (default: beside --out, .png)")


def _reproduce_args(p):
    _add_common(p)
    p.add_argument("--out", metavar="DIR", default=str(REPORTS / "reproduction"), help="output folder")
    p.add_argument("--methods", nargs="+", help="methods to evaluate (default: all)")
    p.add_argument("--protocols", nargs="+", choices=("paper", "full"), default=["paper", "full"])
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--inference", choices=("map", "nuts"), default="map",
                   help="nuts: also sample the hyperparameter posterior and evaluate ours_nuts beside ours, "
                        "crowdgp_nuts (the motion prior's posterior) beside crowdgp and crowdgp_nuts_cal "
                        "beside crowdgp_cal")
    p.add_argument("--posterior", metavar="FILE", help="posterior file from `crowdgp fit --inference nuts` "
                                                      "(with --inference nuts: use it instead of sampling)")
    p.add_argument("--motion-posterior", metavar="FILE",
                   help="with --inference nuts: crowdgp's motion-prior posterior (motion_posterior.nc of "
                        "an earlier run) to use instead of sampling it")
    p.add_argument("--no-resume", action="store_true", help="recompute every stage (default: reuse finished "
                                                           "stages whose config, data and code are unchanged)")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="methods evaluated at once in worker processes (default: the CPU count, at most 4; "
                        "1: all in this process). Outputs do not depend on it")


def _benchmark_args(p):
    _add_common(p)
    p.add_argument("--out", metavar="DIR", default=str(REPORTS / "benchmarks"), help="output folder")
    p.add_argument("--nuts-posterior", metavar="FILE", help="full NUTS run of `crowdgp fit --inference nuts` "
                                                          "whose sampling time and diagnostics the nuts target reads "
                                                          "(default: sample it now, tens of minutes)")
    p.add_argument("--only", nargs="+", choices=("map_fit", "nuts", "predict", "reproduce"),
                   help="run only these targets (default: all)")
    p.add_argument("--no-scaling", action="store_true", help="skip the prediction scaling study")
    p.add_argument("--training-scaling", action="store_true",
                   help="also time the MAP fit against the number of training pedestrians and measure the "
                        "errors against it by time folds (minutes; with --quick: 40 and 80 pedestrians, k = 2)")
    p.add_argument("--repeats", type=int, default=5)


_LATER: list[tuple[str, str, str]] = [
    ("benchmark", "crowdgp.commands.cmd_benchmark", "time crowdgp against scikit-learn and a NumPy loop"),
    ("reproduce", "crowdgp.commands.cmd_reproduce", "fit, evaluate every method on both protocols, write Table I"),
    ("predict", "crowdgp.commands.cmd_predict", "goal posteriors and joint trajectory samples at one frame"),
]
_LATER_ARGS: dict = {"predict": _predict_args, "reproduce": _reproduce_args, "benchmark": _benchmark_args}


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    # Our matrices are small (at most a few hundred rows): BLAS threads only add contention, and
    # on a shared 2-core machine they made a 132 x 132 Cholesky 1000x slower (measured).
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import crowdgp
    from crowdgp import compile_cache

    crowdgp.enable_x64()
    compile_cache.enable()  # compiled XLA programs reused across runs (CROWDGP_JAX_CACHE=off: not)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CrowdGPError as exc:
        print(f"crowdgp: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
