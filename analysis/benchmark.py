"""``crowdgp benchmark``: crowdgp against what a user would pick instead, side by side in one run.

Targets: medians after compilation, ratios from the same run, several
repetitions with their spread. Timing never decides whether a test passes; each fast path is
tested against its slow reference in the test suite.

- ``map_fit``: all 2G GPs by type-II ML (zero mean, flat prior: the same model on both sides)
  against scikit-learn's ``GaussianProcessRegressor`` with ``ConstantKernel * RBF(ARD) +
  WhiteKernel`` on the same raw pairs, same bounds, same number of restarts; also the log
  marginal likelihood per GP on both sides (ours must be >= sklearn's - 1e-3).
- ``predict``: Algorithm 1 for an N = 11 crowd of ETH, S = 100, H = 20, goals marginalised,
  against the plain NumPy loop implementation kept as the tests' oracle
  (``inference/rollout_reference.py``); compile time reported separately.
- ``reproduce``: ``crowdgp reproduce`` (MAP, both protocols, every method) end to end in a fresh
  process (imports and compilations included, no stage reused); its peak memory from ``run.json``.
  No reference (``reference`` null).
- ``crowds``: dense crowds, N = 11-400 at 1 and 3 people per m^2
  (:mod:`crowdgp.analysis.benchmark_crowds`): targets ``predict_n100`` and ``predict_n400``, the
  ``crowd_scaling`` rows and slopes in ``benchmarks.json``, ``crowd_scaling.csv`` and ``.png``.
- ``reproduce_cold``: the first of the ``reproduce`` runs (empty compilation cache) on its own.
- Scaling (not a target): prediction time against N, S and H (:func:`prediction_scaling`), a table
  in ``benchmarks.md`` and ``prediction_scaling.png``.
- Training-set size (not a target, ``training=True``, off by default: minutes): MAP fit time
  against the number of training pedestrians and the errors of ``ours`` by time folds
  (:mod:`crowdgp.analysis.benchmark_training`); ``fit_time_scaling`` and ``training_size_errors``
  in ``benchmarks.json``, two sections in ``benchmarks.md``, ``fit_time_scaling.csv``,
  ``training_size_errors.csv`` and ``training_scaling.png``.

``run_benchmarks`` runs :data:`BENCHES` in order (each ``fn(ctx) -> result dict``) and then the
scaling study; another target is one more function in that list.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from crowdgp.atomic import atomic_path, write_text
from crowdgp.config import Config
from crowdgp.provenance import package_versions


def _timeit(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _result(name, ours, reference, ref_times, target, met, **extra):
    ours = np.asarray(ours)
    r = {
        "name": name,
        "crowdgp_median_s": float(np.median(ours)),
        "crowdgp_min_s": float(np.min(ours)),
        "crowdgp_max_s": float(np.max(ours)),
        "reference": reference,
        "reference_median_s": None if ref_times is None else float(np.median(ref_times)),
        "reference_min_s": None if ref_times is None else float(np.min(ref_times)),
        "reference_max_s": None if ref_times is None else float(np.max(ref_times)),
        "ratio": None if ref_times is None else float(np.median(ref_times) / np.median(ours)),
        "target": target,
        "met": met,
        "measured_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    r.update(extra)
    return r


def carried_results(previous: dict | None, results: list[dict], quick: bool) -> list[dict]:
    """``results`` plus every target of ``previous`` (an earlier ``benchmarks.json``) that this
    run did not measure (``--only``), each marked ``carried_over: True``, in :data:`BENCHES`
    order. Nothing is carried into or out of a ``--quick`` run."""
    if not previous or bool(previous.get("quick")) != bool(quick):
        return results
    done = {r["name"] for r in results}
    carried = [dict(r, carried_over=True) for r in previous.get("results", []) if r["name"] not in done]
    order = result_order()
    return sorted(results + carried, key=lambda r: order.get(r["name"], len(order)))


def carried_scaling(previous: dict | None, quick: bool) -> list[dict]:
    """The prediction scaling rows of ``previous`` (an earlier ``benchmarks.json``), each marked
    ``carried_over: True``, for a run that skips the study (``--no-scaling``): the file it updates
    keeps them. Nothing is carried into or out of a ``--quick`` run."""
    if not previous or bool(previous.get("quick")) != bool(quick):
        return []
    return [dict(r, carried_over=True) for r in previous.get("prediction_scaling", [])]


def bench_map_fit(scene, config: Config, repeats: int) -> dict:
    import warnings

    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    from crowdgp.inference.map_fit import fit_map
    from crowdgp.models.features import pairs_by_goal, train_split

    cfg = config.replace(mean_function="zero", prior="flat")
    split = train_split(scene, cfg.num_train)
    goal_data = pairs_by_goal(scene, cfg, split.train_ids)
    fit_map(goal_data, cfg)  # compile
    fits = []
    ours = _timeit(lambda: fits.append(fit_map(goal_data, cfg)), repeats)  # a thread per core
    single = _timeit(lambda: fit_map(goal_data, cfg, threads=1), repeats)  # the same fit, one thread
    ours_lml = fits[-1].log_marginal

    def sk_fit():
        lmls = np.zeros((len(goal_data.pairs), 2))
        for g, pairs in enumerate(goal_data.pairs):
            for a in range(2):
                kernel = ConstantKernel(1.0, tuple(np.square(cfg.sigma_f_bounds))) * RBF(
                    np.full(cfg.num_cells, 2.0), cfg.lengthscale_bounds
                ) + WhiteKernel(1.0, tuple(np.square(cfg.sigma_n_bounds)))
                gp = GaussianProcessRegressor(kernel, alpha=cfg.jitter, normalize_y=False,
                                              n_restarts_optimizer=cfg.map_restarts,
                                              random_state=cfg.map_seed)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", ConvergenceWarning)
                    gp.fit(pairs.grids, pairs.velocities[:, a])
                lmls[g, a] = gp.log_marginal_likelihood_value_
        return lmls

    sk_lmls = []
    ref = _timeit(lambda: sk_lmls.append(sk_fit()), max(1, repeats // 2))
    gap = ours_lml - sk_lmls[-1]
    ratio = float(np.median(ref) / np.median(ours))
    return _result(
        "map_fit", ours, "scikit-learn GaussianProcessRegressor (C*RBF(ARD)+White), same data, bounds, restarts",
        ref, ">= 20x faster, log ML >= sklearn - 1e-3 per GP",
        bool(ratio >= 20 and np.all(gap >= -1e-3)),
        log_marginal_crowdgp=ours_lml.tolist(), log_marginal_sklearn=sk_lmls[-1].tolist(),
        min_log_marginal_gap=float(gap.min()), threads=os.cpu_count(),
        single_thread_median_s=float(np.median(single)),
        single_thread_ratio=float(np.median(ref) / np.median(single)),
    )


def crowd_of_size(scene, config: Config, size: int):
    """A real ETH crowd of exactly ``size`` agents: a scenario frame if one has them all, else the
    first frame of the scene with ``size`` agents observed there and the step before."""
    from crowdgp.analysis.scenarios import select_scenarios
    from crowdgp.inference.crowd import observe_crowd

    both = scene.present[1:] & scene.present[:-1]  # observed at t and the step before (fi >= 1)
    for sc in select_scenarios(scene, config):
        cols = np.asarray([scene.ped_index(int(p)) for p in sc.ped_ids])
        for f in sc.frames(scene):
            fi = scene.frame_index(int(f))
            if fi >= 1 and both[fi - 1, cols].sum() == size:
                return observe_crowd(scene, int(f), universe=sc.ped_ids)
    hits = np.flatnonzero(both.sum(axis=1) == size) + 1
    if hits.size:
        return observe_crowd(scene, int(scene.frames[hits[0]]))
    raise ValueError(f"no frame of the scene has a crowd of {size} agents")


def bench_predict(scene, config: Config, repeats: int, fit, num_agents: int = 11) -> dict:
    import jax

    from crowdgp.inference.ours_predictor import OursPredictor

    cfg = config.replace(num_samples=100)
    crowd = crowd_of_size(scene, cfg, num_agents)
    pred = OursPredictor(fit, cfg)
    t0 = time.perf_counter()
    feats, out = pred.rollout(crowd, 20, jax.random.key(0))
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0

    def call(i=[0]):
        i[0] += 1
        _, o = pred.rollout(crowd, 20, jax.random.key(i[0]))
        jax.block_until_ready(o.samples)

    ours = _timeit(call, repeats * 10)
    from crowdgp.inference import rollout_reference as rr

    goals, eps = rr.draws_from_key(jax.random.key(1), out.goal_posterior, feats.known_goal, horizon=20,
                                   num_samples=100)

    reference_out = []

    def ref_call():
        reference_out[:] = [rr.simulate_reference(pred.hyper, feats, eps, goals, horizon=20, grid_mode="mean",
                                                  grid_size=cfg.grid_size, window_px=cfg.window_px,
                                                  jitter=cfg.jitter)]

    ref_times = _timeit(ref_call, max(1, repeats // 2))
    # the timed fast path against the oracle on the same draws (the last timed oracle call's), at this shape
    n = crowd.num_agents
    _, same_draws = pred.rollout(crowd, 20, jax.random.key(1))
    oracle_gap = float(np.max(np.abs(np.asarray(same_draws.samples)[:, :, :n] - reference_out[0].samples[:, :, :n])))
    reference = "plain NumPy loop implementation of Algorithm 1 (the tests' oracle)"
    return _result("predict", ours, reference, ref_times, "< 5 ms per call (N=11, S=100, H=20)",
                   bool(np.median(ours) < 5e-3), compile_s=compile_s, num_agents=int(n),
                   frame=int(crowd.frame), oracle_max_abs_px=oracle_gap)


def median_run(runs: list[dict]) -> dict:
    """The run of median ``wall_s`` (the lower middle one of an even number): whose stage times
    the report shows beside the median."""
    if not runs:
        raise ValueError("median_run needs at least one run")
    return runs[int(np.argsort([r["wall_s"] for r in runs], kind="stable")[(len(runs) - 1) // 2])]


def bench_reproduce(scene, config: Config, *, quick: bool = False, warm_runs: int = 3) -> dict:
    """``crowdgp reproduce`` end to end in fresh processes: first with an empty JAX compilation
    cache (a fresh machine: every program compiles), then ``warm_runs`` times with the cache that
    run filled (reruns; one with ``quick``); wall time, stage times and peak memory of each. The
    target is judged on the median of the reruns, as every target is (medians *after
    compilation*: the programs are read from the cache, while tracing and lowering still run),
    their min and max beside it (this machine's speed varies 1.5x within an hour, so one run says
    little); the first run is reported beside them."""
    import subprocess
    import sys
    import tempfile

    from crowdgp.compile_cache import ENV

    runs = []
    with tempfile.TemporaryDirectory(prefix="crowdgp-bench-reproduce-") as tmp:
        default = Config().to_dict()
        sets = [f"{k}={json.dumps(v)}" for k, v in config.to_dict().items() if v != default[k]]
        env = dict(os.environ, OPENBLAS_NUM_THREADS=os.environ.get("OPENBLAS_NUM_THREADS", "1"),
                   **{ENV: str(Path(tmp) / "jax-cache")})
        for i, label in enumerate(["cold"] + ["warm"] * (1 if quick else max(1, warm_runs))):
            out = Path(tmp) / f"{label}{i}"
            cmd = [sys.executable, "-c", "import sys; from crowdgp.cli import main; sys.exit(main())",
                   "reproduce", "--data", str(scene.source), "--out", str(out), "--no-progress", "--no-resume"]
            cmd += [a for kv in sets for a in ("--set", kv)]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                raise RuntimeError(f"crowdgp reproduce failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
            run = json.loads((out / "run.json").read_text())
            runs.append({"compile_cache": label, "wall_s": wall, "peak_memory_mib": run.get("peak_memory_mib"),
                         "jobs": run.get("jobs"), "stage_seconds": run.get("stage_seconds"),
                         "stage_compile": run.get("stage_compile")})
    cold, warm = runs[0], runs[1:]
    walls = [r["wall_s"] for r in warm]
    judged = median_run(warm)
    target = "<= 100 s end to end (MAP, both protocols, all methods; after compilation: compilation cache filled)"
    return _result("reproduce", walls, None, None, target, bool(np.median(walls) <= 100.0 and not quick),
                   peak_memory_mib=max(r["peak_memory_mib"] or 0 for r in runs), stage_seconds=judged["stage_seconds"],
                   stage_compile=judged.get("stage_compile"),
                   cold_cache_s=cold["wall_s"], cold_stage_seconds=cold["stage_seconds"], jobs=judged["jobs"],
                   runs=runs, quick=quick)


def synthetic_crowd(scene, num_agents: int, history: int = 8, seed: int = 0):
    """A crowd of ``num_agents`` walkers spread over the scene (scaling study only): each walks
    straight at 3-7 px/step for ``history`` steps, from points on a jittered lattice 30 px apart
    around the scene's centre (so that neighbours fall in each other's windows)."""
    from crowdgp.inference.crowd import Crowd

    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(num_agents)))
    centre = np.nanmean(scene.px[scene.present], axis=0)
    lattice = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:num_agents]
    start = centre + 30.0 * (lattice - side / 2) + rng.uniform(-5, 5, (num_agents, 2))
    angle = rng.uniform(0, 2 * np.pi, num_agents)
    vel = rng.uniform(3, 7, (num_agents, 1)) * np.stack([np.cos(angle), np.sin(angle)], 1)
    steps = np.arange(history) - (history - 1)
    hist = start[:, None, :] + steps[None, :, None] * vel[:, None, :]
    return Crowd(
        agent_ids=np.arange(num_agents), history_px=hist, observed=np.ones((num_agents, history), bool),
        others_px=np.zeros((0, history, 2)), others_observed=np.zeros((0, history), bool),
        frames=np.arange(history), robot=None, robot_goal=None, destinations_px=scene.destinations_px,
        homography=scene.homography, seconds_per_step=scene.seconds_per_step,
    )


#: the scaling grid (one factor varied at a time around N = 11, S = 100, H = 20)
SCALING = {"N": (2, 5, 11, 25, 50, 100), "S": (10, 30, 100, 300, 1000), "H": (1, 2, 5, 10, 20, 50)}
SCALING_QUICK = {"N": (2, 11), "S": (10, 100), "H": (1, 20)}


def prediction_scaling(scene, config: Config, fit, repeats: int, *, quick: bool = False,
                       grid: dict | None = None) -> list[dict]:
    """Median time of one joint prediction (Algorithm 1, goals marginalised, mean grids) varying
    N (agents), S (samples) and H (steps) one at a time around N = 11, S = 100, H = 20; the first
    call of each shape (compilation) reported apart. Synthetic crowds (:func:`synthetic_crowd`)."""
    import jax

    from crowdgp.inference.features import crowd_features
    from crowdgp.inference.ours_predictor import OursPredictor

    grid = grid if grid is not None else (SCALING_QUICK if quick else SCALING)
    base = {"N": 11, "S": 100, "H": 20}
    rows = []
    for factor, values in grid.items():
        for v in values:
            p = dict(base, **{factor: v})
            pred = OursPredictor(fit, config.replace(num_samples=p["S"]))
            crowd = synthetic_crowd(scene, p["N"])

            def call(k):
                _, o = pred.rollout(crowd, p["H"], jax.random.key(k))
                jax.block_until_ready(o.samples)

            t0 = time.perf_counter()
            call(0)
            first = time.perf_counter() - t0
            times = [_timeit(lambda k=k: call(k), 1)[0] for k in range(1, 1 + max(3, repeats * 2))]
            feats = crowd_features(crowd, config.grid_size, config.window_px, max_pairs=config.max_pairs)
            rows.append({"factor": factor, "value": v, "N": p["N"], "S": p["S"], "H": p["H"],
                         "padded_agents": int(feats.current.shape[0]), "median_s": float(np.median(times)),
                         "min_s": float(np.min(times)), "max_s": float(np.max(times)),
                         "first_call_s": first, "measured_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    return rows


def plot_scaling(rows: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    factors = list(dict.fromkeys(r["factor"] for r in rows))
    fig, axes = plt.subplots(1, len(factors), figsize=(4 * len(factors), 3.2), squeeze=False)
    names = {"N": "agents N", "S": "samples S", "H": "horizon H (steps)"}
    for ax, f in zip(axes[0], factors):
        sel = [r for r in rows if r["factor"] == f]
        x = [r["value"] for r in sel]
        ax.errorbar(x, [1e3 * r["median_s"] for r in sel],
                    yerr=[[1e3 * (r["median_s"] - r["min_s"]) for r in sel],
                          [1e3 * (r["max_s"] - r["median_s"]) for r in sel]], marker="o", capsize=3)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(x)
        ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(names.get(f, f))
        ax.set_ylabel("ms per prediction")
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle("Algorithm 1: time per joint prediction (others fixed at N=11, S=100, H=20)")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def machine() -> dict:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cores": os.cpu_count(), "cpu": cpu, "platform": platform.platform()}


def _bench_map_fit(ctx: dict) -> dict:
    return bench_map_fit(ctx["scene"], ctx["config"], ctx["repeats"])


def _bench_predict(ctx: dict) -> dict:
    return bench_predict(ctx["scene"], ctx["config"], ctx["repeats"], ctx["fit"])


def _bench_reproduce(ctx: dict) -> list[dict]:
    warm = bench_reproduce(ctx["scene"], ctx["config"], quick=ctx["quick"], warm_runs=min(3, ctx["repeats"]))
    return [warm, cold_reproduce_result(warm)]


def cold_reproduce_result(warm: dict) -> dict:
    """``reproduce_cold``: the first run of :func:`bench_reproduce` (a fresh clone's: empty
    compilation cache), judged on its own against 150 s."""
    cold = warm["runs"][0]
    return _result("reproduce_cold", [cold["wall_s"]], None, None,
                   "<= 150 s end to end from an empty compilation cache (the same methods)",
                   bool(cold["wall_s"] <= 150.0 and not warm["quick"]), peak_memory_mib=cold["peak_memory_mib"],
                   cold_stage_seconds=cold["stage_seconds"], stage_compile=cold.get("stage_compile"), jobs=cold["jobs"],
                   quick=warm["quick"])


def compile_summary(stage_seconds: dict, stage_compile: dict | None, *, at_least_s: float = 1.0) -> str:
    """``"evaluate igp 189 s: 120 s tracing, lowering and compiling 412 programs (30 loaded), ..."``
    for the stages that spent ``at_least_s`` on programs."""
    parts = []
    for name, c in (stage_compile or {}).items():
        spent = c["trace_s"] + c["lower_s"] + c["compile_s"]
        if spent >= at_least_s:
            parts.append(f"{name} {stage_seconds.get(name, float('nan')):.0f} s: {spent:.0f} s tracing, lowering "
                         f"and compiling {c['programs']} programs ({c['cache_hits']} loaded from the cache)")
    return "; ".join(parts)


def _bench_crowds(ctx: dict) -> list[dict]:
    from crowdgp.analysis.benchmark_crowds import crowd_scaling, target_results

    ctx["crowd_rows"] = crowd_scaling(ctx["scene"], ctx["config"], ctx["fit"], repeats=ctx["repeats"],
                                      quick=ctx["quick"])
    return target_results(ctx["crowd_rows"], _result)


def _bench_nuts(ctx: dict) -> dict:
    from crowdgp.analysis.benchmark_nuts import bench_nuts

    return bench_nuts(ctx["scene"], ctx["config"], quick=ctx["quick"], posterior=ctx.get("nuts_posterior"))


#: the targets, in order: each takes the context ``{"scene", "config", "repeats", "quick", "fit",
#: "nuts_posterior"}`` and returns a result or a list of them (:data:`RESULT_NAMES`)
BENCHES = [_bench_map_fit, _bench_nuts, _bench_predict, _bench_crowds, _bench_reproduce]
#: the results of a target that returns several, in order (the others return their own name)
RESULT_NAMES = {"crowds": ("predict_n100", "predict_n400"), "reproduce": ("reproduce", "reproduce_cold")}


def result_order() -> dict:
    """Result name -> its place in :data:`BENCHES` order."""
    names = [n for b in BENCHES for n in RESULT_NAMES.get(bench_name(b), (bench_name(b),))]
    return {n: i for i, n in enumerate(names)}


def bench_name(bench) -> str:
    """The target name of a function of :data:`BENCHES` (``_bench_map_fit`` -> ``map_fit``)."""
    return bench.__name__.removeprefix("_bench_")


def write_nuts_per_gp(results: list[dict], out_dir: Path) -> None:
    """``nuts_per_gp.md``: effective samples per second of each GP's sampler in the full NUTS run
    of ``results`` (nothing when the run has no per-GP times)."""
    from crowdgp.analysis.benchmark_nuts import per_gp_markdown

    for r in results:
        if r["name"] == "nuts" and r["full_run"].get("per_gp"):
            write_text(out_dir / "nuts_per_gp.md", per_gp_markdown(r["full_run"], source=r["full_run"]["source"]))


def run_benchmarks(scene, config: Config, out_dir: str | Path, *, repeats: int = 5, quick: bool = False,
                   benches=None, scaling: bool = True, scaling_grid: dict | None = None,
                   nuts_posterior: str | Path | None = None, training: bool = False) -> dict:
    from crowdgp.inference.training import train

    out_dir = Path(out_dir)
    ctx = {"scene": scene, "config": config, "repeats": repeats, "quick": quick,
           "fit": train(scene, config).fit, "nuts_posterior": nuts_posterior}
    results = []
    for bench in BENCHES if benches is None else benches:
        out = bench(ctx)
        results += out if isinstance(out, list) else [out]
    previous_file = out_dir / "benchmarks.json"
    previous = json.loads(previous_file.read_text()) if previous_file.exists() else None
    if benches is not None:  # --only: keep the other targets of the file this run updates
        results = carried_results(previous, results, quick)
    if scaling:
        scale_rows = prediction_scaling(scene, config, ctx["fit"], repeats, quick=quick, grid=scaling_grid)
    else:  # --no-scaling: keep the study of the file this run updates
        scale_rows = carried_scaling(previous, quick)
    crowd_rows = ctx.get("crowd_rows")
    if crowd_rows is None and previous and bool(previous.get("quick")) == bool(quick):
        crowd_rows = [dict(r, carried_over=True) for r in previous.get("crowd_scaling", [])]
    report = {"machine": machine(), "versions": package_versions(), "repeats": repeats,
              "quick": quick, "results": results, "prediction_scaling": scale_rows,
              "crowd_scaling": crowd_rows or []}
    if crowd_rows:
        from crowdgp.analysis.benchmark_crowds import slopes

        report["crowd_scaling_slopes"] = slopes(crowd_rows)
    if training:
        from crowdgp.analysis.benchmark_training import training_study

        fit_study, size_errors = training_study(scene, config, repeats=repeats, quick=quick)
        report["fit_time_scaling"] = fit_study._asdict()
        report["training_size_errors"] = size_errors._asdict()
    write_text(out_dir / "benchmarks.json", json.dumps(report, indent=2) + "\n")
    write_nuts_per_gp(results, out_dir)
    lines = ["# Benchmarks", "", f"Machine: {report['machine']['cores']} cores, {report['machine']['cpu']}.",
             f"Repetitions: {repeats} (reference: fewer where slow). Medians after compilation.", "",
             "| target | crowdgp median [min, max] s | reference | reference median s | ratio | target | met |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        ref_med = "–" if r["reference_median_s"] is None else f"{r['reference_median_s']:.4g}"
        ratio = "–" if r["ratio"] is None else f"{r['ratio']:.1f}x"
        lines.append(f"| {r['name']} | {r['crowdgp_median_s']:.4g} [{r['crowdgp_min_s']:.4g}, {r['crowdgp_max_s']:.4g}] "
                     f"| {r['reference'] or '–'} | {ref_med} | {ratio} | {r['target']} | {'yes' if r['met'] else 'no'} |")
    for r in results:
        extra = []
        if r["name"] == "nuts":
            e, f = r["ess_per_second"], r["full_run"]
            extra.append(f"full run ({f['source']}): {f['num_chains']} x ({f['num_warmup']} + {f['num_draws']}), "
                         f"{f['wall_seconds']:.0f} s, max R-hat {f['max_rhat']:.4f}, min ESS bulk {f['min_ess_bulk']:.0f}, "
                         f"{f['divergences']} divergences")
            if f.get("per_gp"):
                extra.append(f"{f['workers']} worker processes; per GP (goal/axis: s, min ESS bulk, ESS/s): "
                             + ", ".join(f"{r['goal']}/{r['axis']}: {r['seconds']:.0f} s, {r['min_ess_bulk']:.0f}, "
                                         f"{r['ess_per_s']:.1f}" for r in f["per_gp"]))
            extra.append(f"ESS/s on goal {e['goal']} x ({e['pairs']} pairs, {e['distinct']} distinct grids; "
                         f"{e['num_chains']} x ({e['num_warmup']} + {e['num_samples']}), compilation included): "
                         f"collapsed {e['collapsed_ess_per_s']:.2f}, dense {e['dense_ess_per_s']:.3f}, "
                         f"ratio {e['ess_per_s_ratio']:.1f}x")
            if e.get("full_run_ess_per_s") is not None:
                extra.append(f"the same GP in the full run: {e['full_run_ess_per_s']:.1f} ESS/s, "
                             f"{e['full_run_ratio']:.0f}x the dense short run")
            extra.append(f"judged ratio: {e['judged_on']}")
        if r["name"] == "map_fit":
            extra.append(f"{r['threads']} threads (one L-BFGS-B run per start and GP); one thread: "
                         f"{r['single_thread_median_s']:.3g} s, {r['single_thread_ratio']:.1f}x; log ML gap to "
                         f"scikit-learn, worst GP: {r['min_log_marginal_gap']:+.2g}")
        if "compile_s" in r:
            extra.append(f"compile (first call) {r['compile_s']:.2f} s")
        if "oracle_max_abs_px" in r:
            extra.append(f"samples of the timed program against the oracle on the same draws: largest "
                         f"difference {r['oracle_max_abs_px']:.1e} px")
        if r.get("peak_memory_mib") is not None:
            extra.append(f"peak memory {r['peak_memory_mib']:.0f} MiB")
        if r.get("cold_cache_s") is not None:
            warm = [x["wall_s"] for x in r.get("runs", [])[1:]]
            extra.append(f"{r['jobs']} worker processes; {len(warm) or 1} judged run(s) read the compilation cache "
                         f"that a first run (empty cache, every program compiled) filled: that first run took "
                         f"{r['cold_cache_s']:.1f} s" + (f"; the judged runs took " + ", ".join(f"{w:.1f}" for w in warm)
                                                         + " s" if warm else ""))
        if r.get("stage_seconds"):
            extra.append("stages (the median judged run): "
                         + ", ".join(f"{k} {v:.1f} s" for k, v in r["stage_seconds"].items()))
        if r.get("cold_stage_seconds"):
            extra.append("stages (first run, empty cache): "
                         + ", ".join(f"{k} {v:.1f} s" for k, v in r["cold_stage_seconds"].items()))
        if r.get("stage_compile"):
            summary = compile_summary(r.get("stage_seconds") or r.get("cold_stage_seconds") or {}, r["stage_compile"])
            if summary:
                extra.append("where programs took the time: " + summary)
        if r.get("carried_over"):
            extra.append(f"not measured in this run (--only): carried over from the earlier run of this file"
                         f"{', measured ' + r['measured_utc'] if r.get('measured_utc') else ''}")
        if extra:
            lines.append(f"\n- {r['name']}: " + "; ".join(extra))
    if scale_rows:
        carried = any(r.get("carried_over") for r in scale_rows)
        if not carried:  # a carried study's csv and figure are those already beside the file
            write_text(out_dir / "prediction_scaling.csv", _scaling_csv(scale_rows))
            plot_scaling(scale_rows, out_dir / "prediction_scaling.png")
        when = sorted({r["measured_utc"] for r in scale_rows if r.get("measured_utc")})
        note = ([f"Not measured in this run (--no-scaling): carried over from the earlier run of this file"
                 f"{', measured ' + when[0] if when else ''}.", ""] if carried else [])
        lines += ["", "## Prediction time against N, S, H", ""] + note + [
                  "Algorithm 1 (goals marginalised, mean grids), synthetic crowds, one factor varied around "
                  "N = 11, S = 100, H = 20. Agents are padded to the next power of two (at least 4).", "",
                  "| varied | N | S | H | padded N | median ms [min, max] | first call s (compiles a new shape) |",
                  "|---|---|---|---|---|---|---|"]
        for r in scale_rows:
            lines.append(f"| {r['factor']} | {r['N']} | {r['S']} | {r['H']} | {r['padded_agents']} | "
                         f"{1e3 * r['median_s']:.3g} [{1e3 * r['min_s']:.3g}, {1e3 * r['max_s']:.3g}] | "
                         f"{r['first_call_s']:.2f} |")
        lines += ["", "![prediction scaling](prediction_scaling.png)"]
    if crowd_rows:
        from crowdgp.analysis.benchmark_crowds import crowd_markdown, plot_crowd_scaling

        if not any(r.get("carried_over") for r in crowd_rows):
            write_text(out_dir / "crowd_scaling.csv", _scaling_csv(crowd_rows))
            plot_crowd_scaling(crowd_rows, out_dir / "crowd_scaling.png")
            lines += [""] + crowd_markdown(crowd_rows)
        else:
            lines += ["", "Dense crowds: not measured in this run (--only): carried over from the earlier run "
                      "of this file."] + crowd_markdown(crowd_rows)[1:]
    if training:
        from crowdgp.analysis.benchmark_training import training_markdown, write_training_outputs

        paths = write_training_outputs(out_dir, fit_study, size_errors)
        lines += [""] + training_markdown(fit_study, size_errors, figure=paths["figure"].name)
    write_text(out_dir / "benchmarks.md", "\n".join(lines) + "\n")
    return report


def _scaling_csv(rows: list[dict]) -> str:
    keys = list(rows[0])
    return "\n".join([",".join(keys)] + [",".join(str(r[k]) for k in keys) for r in rows]) + "\n"
