"""``crowdgp benchmark``: crowdgp against what a user would pick instead, side by side in one run.

Targets (issue "performance"): medians after compilation, ratios from the same run, several
repetitions with their spread. Timing never decides whether a test passes; each fast path is
tested against its slow reference in the test suite.

- ``map_fit``: all 2G GPs by type-II ML (zero mean, flat prior: the same model on both sides)
  against scikit-learn's ``GaussianProcessRegressor`` with ``ConstantKernel * RBF(ARD) +
  WhiteKernel`` on the same raw pairs, same bounds, same number of restarts; also the log
  marginal likelihood per GP on both sides (ours must be >= sklearn's - 1e-3).
- ``predict``: Algorithm 1 for an N = 11 crowd, S = 100, H = 20, goals marginalised, against the
  plain NumPy loop implementation kept as the tests' oracle (``inference/rollout_reference.py``).
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from crowdgp.atomic import write_text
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
    }
    r.update(extra)
    return r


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
    ours = _timeit(lambda: fits.append(fit_map(goal_data, cfg)), repeats)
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
        min_log_marginal_gap=float(gap.min()),
    )


def bench_predict(scene, config: Config, repeats: int, fit) -> dict:
    import jax

    from crowdgp.analysis.scenarios import select_scenarios
    from crowdgp.inference.crowd import observe_crowd
    from crowdgp.inference.ours_predictor import OursPredictor

    cfg = config.replace(num_samples=100)
    sc = select_scenarios(scene, cfg)[0]
    frames = sc.frames(scene)
    crowd = None
    for f in frames:  # the first frame where all 11 pedestrians are present, else the fullest
        c = observe_crowd(scene, int(f), universe=sc.ped_ids)
        if crowd is None or c.num_agents > crowd.num_agents:
            crowd = c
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

    def ref_call():
        rr.simulate_reference(pred.hyper, feats, eps, goals, horizon=20, grid_mode="mean",
                              grid_size=cfg.grid_size, window_px=cfg.window_px, jitter=cfg.jitter)

    ref_times = _timeit(ref_call, max(1, repeats // 2))
    reference = "plain NumPy loop implementation of Algorithm 1 (the tests' oracle)"
    return _result("predict", ours, reference, ref_times, "< 5 ms per call (N=11, S=100, H=20)",
                   bool(np.median(ours) < 5e-3), compile_s=compile_s, num_agents=int(crowd.num_agents))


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


def run_benchmarks(scene, config: Config, out_dir: str | Path, *, repeats: int = 5, quick: bool = False) -> dict:
    from crowdgp.inference.training import train

    out_dir = Path(out_dir)
    results = [bench_map_fit(scene, config, repeats)]
    fit = train(scene, config).fit
    results.append(bench_predict(scene, config, repeats, fit))
    report = {"machine": machine(), "versions": package_versions(), "repeats": repeats,
              "quick": quick, "results": results}
    write_text(out_dir / "benchmarks.json", json.dumps(report, indent=2) + "\n")
    lines = ["# Benchmarks", "", f"Machine: {report['machine']['cores']} cores, {report['machine']['cpu']}.",
             f"Repetitions: {repeats} (reference: fewer where slow). Medians after compilation.", "",
             "| target | crowdgp median [min, max] s | reference | reference median s | ratio | target | met |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        ref_med = "–" if r["reference_median_s"] is None else f"{r['reference_median_s']:.4g}"
        ratio = "–" if r["ratio"] is None else f"{r['ratio']:.1f}x"
        lines.append(f"| {r['name']} | {r['crowdgp_median_s']:.4g} [{r['crowdgp_min_s']:.4g}, {r['crowdgp_max_s']:.4g}] "
                     f"| {r['reference'] or '–'} | {ref_med} | {ratio} | {r['target']} | {'yes' if r['met'] else 'no'} |")
    write_text(out_dir / "benchmarks.md", "\n".join(lines) + "\n")
    return report
