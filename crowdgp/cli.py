"""The ``crowdgp`` command: ``data``, ``fit``, ``predict``, ``reproduce``, ``benchmark``, ``ablation``.

Argument parsing lives here only; every subcommand calls library functions. A command writes
only its outputs: the files and folders its ``--out`` (and ``--figure``, ``--reports``) name, and
what it documents beside them.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from crowdgp.arguments import jobs as _jobs
from crowdgp.arguments import load_config as _load_config
from crowdgp.arguments import scene as _scene
from crowdgp.errors import CrowdGPError

REPORTS = Path("reports")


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
    goals = true_goals(scene, split.train_ids, config.goal_heading_steps, config.goal_stop_rule)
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
#: ``--out`` of ``crowdgp fit`` when none is given
FIT_OUT = {"ours": "model.nc", "crowdgp": "crowdgp_model.nc"}


def figure_paths(out: str | Path, reports: str | Path | None) -> dict[str, Path]:
    """Where ``crowdgp fit`` writes its figures: beside the ``--out`` file, named after it
    (``<stem>_lengthscales.png``, ``<stem>_training_tracks.png``, ``<stem>_mean_profile.{png,csv}``,
    ``<stem>_fit_report.txt`` (the tables printed, the mean check and its profile), the folder
    ``<stem>_diagnostics/`` of ``--inference nuts`` with its ``prior_check.png``), or, with
    ``--reports DIR``, ``DIR/lengthscales.png``, ``DIR/training_tracks.png``, ``DIR/diagnostics/``."""
    out = Path(out)
    if reports is None:
        folder, prefix = out.parent, f"{out.stem}_"
    else:
        folder, prefix = Path(reports), ""
    diagnostics = folder / f"{prefix}diagnostics"
    return {"lengthscales": folder / f"{prefix}lengthscales.png",
            "training_tracks": folder / f"{prefix}training_tracks.png",
            "mean_profile": folder / f"{prefix}mean_profile.png",
            "report": folder / f"{prefix}fit_report.txt",
            "diagnostics": diagnostics, "prior_check": diagnostics / "prior_check.png"}


def cmd_fit(args) -> int:
    from crowdgp.analysis.hyperparams import hyperparameter_table, plot_lengthscales, plot_training_tracks
    from crowdgp.atomic import write_text
    from crowdgp import api
    from crowdgp.inference.model_file import save_model
    from crowdgp.inference.training import Trained
    from crowdgp.models.features import train_split, true_goals

    config = _load_config(args)
    if args.method == "crowdgp":
        for flag, name in (("mean_function", "--mean-function"), ("prior", "--prior")):
            if getattr(args, flag):
                raise CrowdGPError(f"{name} is an option of --method ours (crowdgp's model options are "
                                   "the config's motion_gp_* keys: --set motion_gp_KEY=VALUE)")
        if args.inference != "map":
            raise CrowdGPError("--inference nuts is for --method ours; crowdgp's motion-prior posterior is "
                               "sampled by `crowdgp reproduce --inference nuts` (motion_posterior.nc)")
        if args.reports is not None:
            raise CrowdGPError("--reports is for --method ours: `crowdgp fit --method crowdgp` writes its "
                               "model file only")
    if args.mean_function:
        config = config.replace(mean_function=args.mean_function)
    if args.prior:
        config = config.replace(prior=args.prior)
    for flag, key in (("chains", "nuts_chains"), ("warmup", "nuts_warmup"), ("draws", "nuts_draws"),
                      ("target_accept", "nuts_target_accept"), ("seed", "nuts_seed")):
        if getattr(args, flag, None) is not None:
            config = config.replace(**{key: getattr(args, flag)})
    scene = _scene(args, config)
    if args.method == "crowdgp":
        from crowdgp.commands import fit_motion_gp

        return fit_motion_gp(args.out or FIT_OUT["crowdgp"], scene, config)
    if args.inference == "nuts":
        return _fit_nuts(args, scene, config)
    from crowdgp.inference.ours_predictor import ours_config

    config = ours_config(config)  # the fit of `ours` (its lengthscale bounds and goal rule)
    model = (f"{2 * scene.num_goals} GPs ({config.mean_function} mean, {config.prior} prior, lengthscales in "
             f"{list(config.lengthscale_bounds)}, stop rule {config.goal_stop_rule})")
    print(f"fitting {model} on the first {config.num_train} pedestrians of {scene.source} ...", flush=True)
    fitted = api.fit(scene, inference="ml" if config.prior == "flat" else "map", config=config)
    elapsed = fitted.seconds
    trained = Trained(fitted.model, train_split(scene, config.num_train), fitted.goal_data)
    report = [f"{model}, the first {config.num_train} pedestrians of {scene.source.name} (data sha256 "
              f"{scene.data_hash[:12]})", "", hyperparameter_table(trained.fit, scene.destinations_px)]
    print(report[-1])
    if config.mean_function != "zero":
        from crowdgp.inference.mean_check import check_means, mean_check_table, mean_warnings

        check = check_means(trained.fit, trained.goal_data)
        lines = ["", "fitted constant means against the training data's (px/step; standard errors "
                 "clustered by pedestrian):", mean_check_table(check)]
        lines += [f"WARNING: {w}" for w in mean_warnings(check)]
        print("\n".join(lines))
        report += lines
    print(f"fit time: {elapsed:.2f} s (including JAX compilation)")
    out = save_model(args.out or FIT_OUT["ours"], trained.fit, config, scene.data_hash, scene.destinations_px)
    print(f"model written to {out}")
    paths = figure_paths(out, args.reports)
    fig = plot_lengthscales(trained.fit, paths["lengthscales"], scene.destinations_px)
    goals = true_goals(scene, trained.split.train_ids, config.goal_heading_steps, config.goal_stop_rule)
    tracks = plot_training_tracks(scene, trained.split.train_ids, goals, paths["training_tracks"])
    print(f"figures: {fig}, {tracks}")
    if config.mean_function == "constant" and not args.no_profile:
        from crowdgp.analysis.hyperparams import plot_mean_profile
        from crowdgp.inference.mean_check import profile_csv, profile_means, profile_summary

        t0 = time.perf_counter()
        profile = profile_means(trained.fit, trained.goal_data, config)
        lines = ["", "profile log marginal likelihood along each mean (other hyperparameters re-maximised):"]
        lines += [f"  {line}" for line in profile_summary(profile)]
        print("\n".join(lines) + f"\n({time.perf_counter() - t0:.1f} s)")
        report += lines
        png = plot_mean_profile(profile, paths["mean_profile"])
        write_text(png.with_suffix(".csv"), profile_csv(profile))
        print(f"mean profile: {png}, {png.with_suffix('.csv')}")
    write_text(paths["report"], "\n".join(report) + "\n")
    print(f"fit report: {paths['report']}")
    return 0


def _fit_nuts(args, scene, config) -> int:
    """``crowdgp fit --inference nuts``: posterior file, diagnostics report, prior predictive check."""
    from crowdgp.analysis.diagnostics import diagnostics_report
    from crowdgp import api
    from crowdgp.analysis.loo_report import loo_report, posterior_record, ppc_report
    from crowdgp.analysis.prior_check import run_prior_check
    from crowdgp.inference.posterior_file import save_posterior

    print(f"NUTS for {2 * scene.num_goals} GPs ({config.mean_function} mean, weak priors): {config.nuts_chains} "
          f"chains x ({config.nuts_warmup} warmup + {config.nuts_draws} draws) each, seed {config.nuts_seed}, "
          f"target acceptance {config.nuts_target_accept}", flush=True)
    nf = api.fit(scene, inference="nuts", config=config, progress=not args.no_progress, workers=_jobs(args),
                 scheduler=args.scheduler)
    out = Path(args.out if args.out not in (None, "model.nc") else "posterior.nc")
    save_posterior(out, nf.tree, config, scene.data_hash, scene.destinations_px)
    print(f"sampling time: {nf.seconds:.1f} s (compilation included); posterior written to {out}")
    paths = figure_paths(out, args.reports)
    report = diagnostics_report(nf.tree, paths["diagnostics"])
    loo = loo_report(nf.tree, paths["diagnostics"])
    ppc_report(nf.tree, paths["diagnostics"])
    posterior_record(out, nf.tree, config, scene.data_hash, paths["diagnostics"])
    prior, _ = run_prior_check(scene, config, paths["prior_check"])
    for w in report.warnings:
        print(f"WARNING: {w}")
    if not report.warnings:
        print("diagnostics: every R-hat <= 1.01, every ESS >= 400, no divergences")
    print(f"diagnostics report: {report.markdown}; PSIS-LOO, prior sensitivity, predictive checks: {loo}, "
          f"{loo.with_name('psense.md')}, {loo.with_name('ppc.md')}; prior predictive check: {prior}")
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

    fit = sub.add_parser("fit", help="fit the per-goal GP interaction model (MAP / type-II ML), or "
                                     "crowdgp's model (--method crowdgp)")
    _add_common(fit)
    fit.add_argument("--method", choices=("ours", "crowdgp"), default="ours",
                     help="ours: the paper's per-goal GP interaction model (default); crowdgp: crowdgp's "
                          "model (motion prior MAP + GP correction when motion_gp_gp_gain > 0), fitted as "
                          "the crowdgp method of `crowdgp reproduce` fits it")
    fit.add_argument("--out", metavar="FILE", default=None,
                     help="model file to write (netCDF; default model.nc, crowdgp_model.nc with --method "
                          "crowdgp, posterior.nc with --inference nuts)")
    fit.add_argument("--mean-function", choices=("zero", "constant", "fixed"),
                     help="fixed: the constant mean of each GP held at its training data's mean")
    fit.add_argument("--prior", choices=("flat", "weak"), help="flat = type-II ML (the paper); weak = MAP")
    fit.add_argument("--no-profile", action="store_true",
                     help="skip the profile log marginal likelihood along each constant mean "
                          "(<stem>_mean_profile.{png,csv}; about a minute on ETH)")
    fit.add_argument("--reports", metavar="DIR", default=None,
                     help="folder for the figures of --method ours (default: beside --out, named after it: "
                          "<stem>_lengthscales.png, <stem>_training_tracks.png, and with --inference nuts "
                          "the folder <stem>_diagnostics/ with prior_check.png; with --reports DIR: "
                          "DIR/lengthscales.png, DIR/training_tracks.png, DIR/diagnostics/)")
    fit.add_argument("--inference", choices=("map", "nuts"), default="map",
                     help="map: point estimate (the paper); nuts: full posteriors (writes posterior.nc "
                          "and its diagnostics folder, see --reports)")
    fit.add_argument("--chains", type=int, help="NUTS chains per GP (config nuts_chains, 4)")
    fit.add_argument("--warmup", type=int, help="NUTS warmup iterations per chain (config nuts_warmup, 1000)")
    fit.add_argument("--draws", type=int, help="NUTS kept draws per chain (config nuts_draws, 1000)")
    fit.add_argument("--target-accept", type=float, help="NUTS target acceptance (config nuts_target_accept, 0.8)")
    fit.add_argument("--seed", type=int, help="NUTS seed (config nuts_seed, 0)")
    fit.add_argument("--jobs", type=int, default=None, metavar="N",
                     help="NUTS: GPs sampled at once in worker processes (default: the CPU count, at most 4; "
                          "1: one after the other). The draws do not depend on it")
    _scheduler_arg(fit, "NUTS: the GPs are sampled")
    fit.add_argument("--no-progress", action="store_true", help="no NUTS progress bar")
    fit.set_defaults(func=cmd_fit)

    for name, fn_name, help_text in _LATER:
        p = sub.add_parser(name, help=help_text)
        _LATER_ARGS[name](p)
        p.set_defaults(func=_lazy(fn_name))
    return parser


def _scheduler_arg(p, what: str) -> None:
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help=f"a Dask distributed scheduler (tcp://host:8786) on whose workers {what} instead of "
                        "--jobs local processes; workers run `dask worker ADDRESS --nthreads 1` and see the "
                        "data and --out at the same paths (docs/distributed.md). Outputs do not depend on it")


def _lazy(dotted: str):
    def run(args):
        module, _, attr = dotted.rpartition(".")
        import importlib

        return getattr(importlib.import_module(module), attr)(args)

    return run


def _predict_args(p):
    _add_common(p)
    p.add_argument("--method", choices=("ours", "crowdgp"), default="ours",
                   help="ours: the paper's interaction model (default); crowdgp: crowdgp's model (motion "
                        "prior + GP correction)")
    p.add_argument("--model", metavar="FILE", help="model file from `crowdgp fit` of the same --method "
                                                  "(default: fit first)")
    p.add_argument("--frame", type=int, required=True, help="prediction frame t")
    p.add_argument("--horizon", type=int, default=20, help="steps to predict (default 20)")
    p.add_argument("--robot", type=int, help="id of the pedestrian who is the robot")
    p.add_argument("--robot-goal", type=int, help="the robot's destination index (0-based row of destinations.txt)")
    p.add_argument("--samples", type=int, help="Monte Carlo samples S (default: config, 100)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed")
    p.add_argument("--grid-mode", choices=("mean", "per_sample", "frozen"), default=None,
                   help="--method ours: occupancy grids of the rollout (default mean, the paper); crowdgp's "
                        "model keeps its own (the config's motion_gp_grid_mode)")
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
    _scheduler_arg(p, "the methods are evaluated (and, with --inference nuts, the GPs sampled)")


def _benchmark_args(p):
    _add_common(p)
    p.add_argument("--out", metavar="DIR", default=str(REPORTS / "benchmarks"), help="output folder")
    p.add_argument("--nuts-posterior", metavar="FILE", help="full NUTS run of `crowdgp fit --inference nuts` "
                                                          "whose sampling time and diagnostics the nuts target reads "
                                                          "(default: sample it now, tens of minutes)")
    p.add_argument("--only", nargs="+", choices=("map_fit", "nuts", "predict", "crowds", "reproduce"),
                   help="run only these targets (default: all)")
    p.add_argument("--no-scaling", action="store_true", help="skip the prediction scaling study")
    p.add_argument("--training-scaling", action="store_true",
                   help="also time the MAP fit against the number of training pedestrians and measure the "
                        "errors against it by time folds (minutes; with --quick: 40 and 80 pedestrians, k = 2)")
    p.add_argument("--repeats", type=int, default=5)


def _ablation_args(p):
    _add_common(p)
    p.add_argument("scene", nargs="?", metavar="SCENE", help="scene folder (the same as --data)")
    p.add_argument("--final", action="store_true",
                   help="the one test run of crowdgp's default on the test part (final_test.{md,csv}) "
                        "instead of the fold ablation")
    p.add_argument("--paired-from", metavar="DIR",
                   help="no new predictions: paired differences to constant velocity of --methods, "
                        "recomputed from a reproduce folder's predictions.csv.gz (STEM.{md,csv})")
    p.add_argument("--methods", default="crowdgp,crowdgp_nuts",
                   help="comma-separated methods of --paired-from (default crowdgp,crowdgp_nuts)")
    p.add_argument("--samples", type=int, help="Monte Carlo samples (default 32; --quick: the config's)")
    p.add_argument("--stride", type=int,
                   help="every STRIDE-th prediction frame of a fold (default 3; --quick: 100)")
    p.add_argument("--bootstrap", type=int, help="bootstrap samples of the intervals (default 300; --quick: "
                                                 "the config's)")
    p.add_argument("--variants", default="",
                   help="comma-separated names of the fold variants (default: every variant of "
                        "crowdgp.analysis.ablation.DEFAULT_VARIANTS; --quick: smoothed constant velocity and "
                        "the motion prior alone, QUICK_VARIANTS)")
    p.add_argument("--out", metavar="DIR", default=str(REPORTS / "beyond"),
                   help="output folder (default reports/beyond)")
    p.add_argument("--stem", default="fold_ablation", help="file name of the fold tables")
    p.add_argument("--nuts-warmup", type=int,
                   help="NUTS warm-up of the full-Bayes variants (default 500; --quick: the config's)")
    p.add_argument("--nuts-draws", type=int, help="NUTS draws per chain (default 500; --quick: the config's)")
    p.add_argument("--no-progress", action="store_true", help="no line per variant")


_LATER: list[tuple[str, str, str]] = [
    ("benchmark", "crowdgp.commands.cmd_benchmark", "time crowdgp against scikit-learn and a NumPy loop"),
    ("reproduce", "crowdgp.commands.cmd_reproduce", "fit, evaluate every method on both protocols, write Table I"),
    ("predict", "crowdgp.commands.cmd_predict", "goal posteriors and joint trajectory samples at one frame"),
    ("ablation", "crowdgp.commands.cmd_ablation",
     "crowdgp's model choices on time folds of the training pedestrians (or --final: the one test run)"),
    ("sensitivity", "crowdgp.commands.cmd_sensitivity",
     "the paper's model under the choices the paper leaves open, on time folds of the training part"),
    ("check", "crowdgp.commands.cmd_check",
     "simulation-based calibration of the NUTS sampler of the paper's GPs"),
    ("compare", "crowdgp.commands.cmd_compare",
     "MAP vs full Bayes: PSIS-LOO, leave-future-out, LOO-PIT and paired held-out scores of four fits"),
]
def _sensitivity_args(p):
    from crowdgp.analysis.sensitivity import VARIANTS

    _add_common(p)
    p.add_argument("--out", metavar="DIR", default=str(REPORTS / "sensitivity"), help="output folder")
    p.add_argument("--folds", type=int, default=3, help="time folds of the training part (default 3)")
    p.add_argument("--stride", type=int, default=None,
                   help="rollouts every STRIDE frames of a fold (default 5; with --quick 40)")
    p.add_argument("--variants", nargs="+", metavar="NAME", choices=list(VARIANTS),
                   help="variants to run (default: all; with --quick the default and the fixed mean)")
    p.add_argument("--test", action="store_true",
                   help="score the variants once on the test part (test.{csv,md}); nothing is chosen from it")
    p.add_argument("--protocols", nargs="+", choices=["paper", "full"], default=["paper", "full"],
                   help="protocols of --test (default both)")
    p.add_argument("--no-progress", action="store_true")


def _check_args(p):
    _add_common(p)
    p.add_argument("--model", choices=("ours",), default="ours",
                   help="ours: the paper's GPs (the scene's smallest GP, on its real training grids)")
    p.add_argument("--out", metavar="DIR", default=str(REPORTS / "workflow" / "check"),
                   help="output folder (default reports/workflow/check)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")


def _compare_args(p):
    _add_common(p)
    p.add_argument("--run", metavar="DIR",
                   help="a `reproduce --inference nuts` folder: its config, posterior.nc and samples.nc are read "
                        "(fits it lacks are made here)")
    p.add_argument("--out", metavar="DIR", default=str(REPORTS / "workflow" / "compare"),
                   help="output folder (default reports/workflow/compare)")
    p.add_argument("--laplace-draws", type=int, help="draws of the Laplace fit (default chains x draws of NUTS)")
    p.add_argument("--lfo-draws", type=int, default=400, help="draws used by leave-future-out (default 400)")
    p.add_argument("--min-pedestrians", type=int, default=10,
                   help="leave-future-out scores pedestrians after the first N in time (default 10)")
    p.add_argument("--kfold", type=int, default=0, metavar="K",
                   help="also exact K-fold over pedestrians: every fit made again without each fold (slow: "
                        "NUTS refits; default 0, off)")
    p.add_argument("--no-progress", action="store_true")


_LATER_ARGS: dict = {"predict": _predict_args, "reproduce": _reproduce_args, "benchmark": _benchmark_args,
                     "ablation": _ablation_args, "sensitivity": _sensitivity_args, "check": _check_args,
                     "compare": _compare_args}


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
