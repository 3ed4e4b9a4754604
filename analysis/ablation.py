"""Training-only selection folds, calibration, the ablation table and the one final test run.

Folds (:func:`training_folds`): the training pedestrians (the first ``num_train``, in order of
first appearance) are cut into ``num_folds`` contiguous blocks, i.e. by time. Fold ``k`` fits on
the other blocks and predicts, at every ``stride``-th frame before the test part where a held-out
pedestrian is observed now and one step before, the crowd ``observe_crowd(scene, t0,
universe=train_ids)``; only the held-out pedestrians are scored, against their true future (a
training track ends before the test part, so no test-part frame is read). Constant velocity is
scored on the same (pedestrian, ``t0``, ``H``) predictions; differences carry a paired
pedestrian-cluster bootstrap interval (:func:`crowdgp.analysis.metrics.paired_bootstrap_ci`).

Calibration (:func:`gaussian_hdr_inside`): at each step the samples' mean and covariance define a
Gaussian; the truth lies in its ``p`` highest-density region when its squared Mahalanobis distance
is at most ``-2 log(1 - p)`` (the chi-square(2) quantile). Coverage at ``H`` is the fraction of
predictions whose truth at step ``H`` (or at the track's last scored step) is inside.

Final test (:func:`final_test`): :func:`crowdgp.analysis.evaluate.evaluate` with ``crowdgp`` and
``constant_velocity`` on both protocols, once; the crowdgp predictor is wrapped to keep its
samples for the coverage.

Measured (ETH, 2 folds of 25 training pedestrians, every 3rd fold frame, S = 32, 300 bootstrap
resamples; pooled ADE px, (variant - constant velocity) with its paired 95% interval; cov50/cov90
the Gaussian-HDR coverage at step H; ``python -m crowdgp.analysis.ablation`` reproduces it):

===============================  =====================  =====================  =====================
variant                          H=2                    H=5                    H=20
===============================  =====================  =====================  =====================
constant velocity (reference)    3.73                   6.56                   15.92
smoothed CV, K=3 (no model)      3.11 -0.62 [-.81,-.41] 5.70 -0.86 [-1.23,-.51] 15.00 -0.92 [-1.71,-.06]
crowdgp default                  3.41 -0.31 [-.56,-.05] 6.10 -0.45 [-.96,+.05]  15.53 -0.39 [-2.44,+1.86]
  cov50 / cov90                  0.60 / 0.87            0.59 / 0.89            0.60 / 0.91
- grid input                     3.35 [-.73,-.04]       6.27 [-.94,+.56]       18.93 [-1.11,+7.37]
- goal input                     3.45 [-.59,+.03]       6.14 [-1.07,+.16]      15.43 [-2.80,+1.80]
===============================  =====================  =====================  =====================

Choices made from it: the residual target around the mean of the last K = 3 steps (the window
alone beats constant velocity at every H, and K = 3 beat K = 1, 2, 4, 6 as a plain smoothed
velocity on all training pedestrians: H=20 ADE 16.48 / 15.08 / 14.92 / 15.18 / 15.68); the grid
kept (without it H >= 10 degrades by 1-3.4 px); the goal input kept (H <= 10 better with it).
Not measured for lack of time: the mean-grid, velocity-target, image-axes and K=1 variants of the
GP (in :data:`DEFAULT_VARIANTS`, run them with ``run_ablation``). Every GP variant is worse than
the plain smoothed velocity on the folds: the GP adds more variance than the neighbours explain.

The one test run (defaults, S = 32, full_frame_stride = 1; ADE px crowdgp / CV, paired 95%):
``paper`` H=2 3.53/4.00 [-0.67,-0.11], H=20 16.16/19.59 [-4.97,-0.78] (below CV at every H; the
ADE interval at H=10 and FDE at H=5, 10 reach above 0); ``full`` H=2 4.01/3.91 [-0.00,+0.20],
H=20 23.54/19.55 [+2.78,+5.18] (worse than CV from H=5). Coverage (50/90) at H=20: 0.32/0.65
(paper), 0.30/0.63 (full): too narrow at long horizons. Collision rate at H=20: 0.071 vs 0.056.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import numpy as np
from numpy.typing import NDArray

from crowdgp.analysis.evaluate import PROTOCOLS, evaluate, future_px, prediction_key
from crowdgp.analysis.metrics import paired_bootstrap_ci
from crowdgp.analysis.table import compute_table, per_prediction
from crowdgp.config import Config
from crowdgp.inference.baseline_predictors import ConstantVelocityPredictor
from crowdgp.inference.crowd import observe_crowd
from crowdgp.inference.predictors import Prediction
from crowdgp.inference.residual_fit import fit_on
from crowdgp.inference.residual_predictor import ResidualPredictor, build
from crowdgp.models.features import train_split
from crowdgp.models.residual_model import ResidualOptions
from crowdgp.scene import Scene

LEVELS = (0.5, 0.9)
#: ResidualOptions fields that change the fit (the others only change the rollout)
FIT_FIELDS = ("velocity_window", "target", "heading_frame", "use_grid", "use_goal", "use_speed",
              "num_inducing", "jitter")


class Fold(NamedTuple):
    """One selection fold: ``heldout_ids``, ``fit_ids``, prediction frame indices ``frames``."""

    heldout_ids: NDArray[np.int64]
    fit_ids: NDArray[np.int64]
    frames: NDArray[np.int64]


def training_folds(scene: Scene, config: Config, num_folds: int = 2, stride: int = 1) -> list[Fold]:
    """Time-ordered folds of the training pedestrians (module docstring)."""
    split = train_split(scene, config.num_train)
    stop = scene.frame_index(split.test_start_frame)
    out = []
    for held in np.array_split(split.train_ids, num_folds):
        cols = np.asarray([scene.ped_index(int(p)) for p in held])
        ok = scene.present[1:stop, cols] & scene.present[: stop - 1, cols]
        frames = np.flatnonzero(ok.any(axis=1)) + 1
        out.append(Fold(held, np.setdiff1d(split.train_ids, held), frames[::stride]))
    return out


def gaussian_hdr_inside(samples: NDArray, truth: NDArray, levels=LEVELS) -> NDArray[np.bool_]:
    """``samples (S, K, 2)``, ``truth (K, 2)`` -> ``(K, L)``: truth inside each level's Gaussian HDR."""
    mu = samples.mean(0)
    d = samples - mu
    cov = np.einsum("ski,skj->kij", d, d) / max(len(samples) - 1, 1) + 1e-9 * np.eye(2)
    r = truth - mu
    m2 = np.einsum("ki,kij,kj->k", r, np.linalg.inv(cov), r)
    return m2[:, None] <= -2.0 * np.log1p(-np.asarray(levels))[None, :]


class FoldScores(NamedTuple):
    """Per (pedestrian, t0, H): ``ped``, ``t0``, ``horizon``, ``ade``/``fde`` px of the method and
    of constant velocity (``cv_ade``/``cv_fde``), ``inside (n, L)`` HDR flags at the last step."""

    ped: NDArray
    t0: NDArray
    horizon: NDArray
    ade: NDArray
    fde: NDArray
    cv_ade: NDArray
    cv_fde: NDArray
    inside: NDArray


def score_fold(scene: Scene, fold: Fold, predictor, config: Config) -> FoldScores:
    """Predict every fold frame with ``predictor`` and constant velocity; score the held-out."""
    split = train_split(scene, config.num_train)
    cv = ConstantVelocityPredictor()
    held = set(int(p) for p in fold.heldout_ids)
    hmax = config.max_horizon
    rec = {k: [] for k in FoldScores._fields}
    for fi in fold.frames:
        t0 = int(scene.frames[fi])
        crowd = observe_crowd(scene, t0, universe=split.train_ids)
        key = prediction_key(config.predict_seed, predictor.name, "full", -1, -1, t0)
        pred = predictor.predict(crowd, hmax, key)
        base = cv.predict(crowd, hmax).mean_px
        for i, aid in enumerate(crowd.agent_ids):
            if int(aid) not in held:
                continue
            truth = future_px(scene, scene.ped_index(int(aid)), fi, hmax)
            if len(truth) == 0:
                continue
            e = np.linalg.norm(pred.mean_px[: len(truth), i] - truth, axis=1)
            eb = np.linalg.norm(base[: len(truth), i] - truth, axis=1)
            flags = (gaussian_hdr_inside(pred.samples_px[:, : len(truth), i], truth)
                     if pred.samples_px is not None else np.zeros((len(truth), len(LEVELS)), bool))
            for h in config.horizons:
                m = min(h, len(truth))
                rec["ped"].append(int(aid)), rec["t0"].append(t0), rec["horizon"].append(h)
                rec["ade"].append(e[:m].mean()), rec["fde"].append(e[m - 1])
                rec["cv_ade"].append(eb[:m].mean()), rec["cv_fde"].append(eb[m - 1])
                rec["inside"].append(flags[m - 1])
    return FoldScores(*(np.asarray(rec[k]) for k in FoldScores._fields))


def concat_scores(parts: list[FoldScores]) -> FoldScores:
    return FoldScores(*(np.concatenate([getattr(p, k) for p in parts]) for k in FoldScores._fields))


class SmoothedCV:
    """Deterministic reference: constant velocity on the mean of the last ``window`` steps."""

    horizon_independent = True

    def __init__(self, window: int):
        self.window = window
        self.name = f"smoothed_cv_{window}"

    def predict(self, crowd, horizon: int, key=None) -> Prediction:
        out = []
        for i in range(crowd.num_agents):
            ob = crowd.observed[i]
            run = len(ob) - (int(np.argmin(ob[::-1])) if not ob.all() else len(ob))
            z = crowd.history_px[i, run:]
            k = min(self.window, len(z) - 1)
            out.append((z[-1] - z[-1 - k]) / k)
        v = np.asarray(out)
        steps = np.arange(1, horizon + 1)[:, None, None]
        return Prediction(crowd.current_px[None] + steps * v[None])


def summarise(scores: FoldScores, config: Config, name: str) -> list[dict]:
    """Rows ``{variant, H, ade, cv_ade, d_ade, ci_ade, fde, ..., cover50, cover90}``."""
    rows = []
    for h in config.horizons:
        s = scores.horizon == h
        row = {"variant": name, "H": h, "n": int(s.sum())}
        for m in ("ade", "fde"):
            a, b = getattr(scores, m)[s], getattr(scores, "cv_" + m)[s]
            ci = paired_bootstrap_ci(a, b, scores.ped[s], [config.bootstrap_seed, h],
                                     config.bootstrap_samples)
            row.update({m: a.mean(), "cv_" + m: b.mean(), "d_" + m: a.mean() - b.mean(),
                        "ci_" + m: (ci.low, ci.high)})
        row["cover50"], row["cover90"] = scores.inside[s].mean(0)
        rows.append(row)
    return rows


def run_ablation(scene: Scene, config: Config, variants: dict[str, ResidualOptions | int], *,
                 num_folds: int = 2, stride: int = 1, log=print) -> list[dict]:
    """Every variant on every fold; an ``int`` variant is :class:`SmoothedCV` of that window.

    Fits are shared between variants that differ only in rollout options (:data:`FIT_FIELDS`).
    """
    folds = training_folds(scene, config, num_folds, stride)
    train_ids = train_split(scene, config.num_train).train_ids
    split = train_split(scene, config.num_train)
    cache: dict = {}
    rows = []
    for name, opts in variants.items():
        t = time.time()
        parts = []
        for k, fold in enumerate(folds):
            if isinstance(opts, int):
                pred = SmoothedCV(opts)
            else:
                fkey = (k,) + tuple(getattr(opts, f) for f in FIT_FIELDS)
                if fkey not in cache:
                    cache[fkey] = fit_on(scene, fold.fit_ids, train_ids, opts, config,
                                         split.test_start_frame)
                fit = cache[fkey]._replace(opts=opts)
                pred = ResidualPredictor(fit, config)
            parts.append(score_fold(scene, fold, pred, config))
        out = summarise(concat_scores(parts), config, name)
        rows += out
        log(f"{name}: {time.time() - t:.0f}s " + " ".join(
            f"H{r['H']}:{r['ade']:.2f}/{r['cv_ade']:.2f}[{r['ci_ade'][0]:+.2f},{r['ci_ade'][1]:+.2f}]"
            f"c{r['cover50']:.2f},{r['cover90']:.2f}" for r in out))
    return rows


def markdown(rows: list[dict], title: str) -> str:
    """A markdown table of :func:`summarise` rows."""
    lines = [f"### {title}", "", "| variant | H | ADE | CV ADE | diff [95% CI] | FDE | CV FDE | "
             "diff [95% CI] | cov50 | cov90 |", "|" + "---|" * 10]
    for r in rows:
        lines.append(
            f"| {r['variant']} | {r['H']} | {r['ade']:.2f} | {r['cv_ade']:.2f} | {r['d_ade']:+.2f} "
            f"[{r['ci_ade'][0]:+.2f}, {r['ci_ade'][1]:+.2f}] | {r['fde']:.2f} | {r['cv_fde']:.2f} | "
            f"{r['d_fde']:+.2f} [{r['ci_fde'][0]:+.2f}, {r['ci_fde'][1]:+.2f}] | "
            f"{r['cover50']:.2f} | {r['cover90']:.2f} |")
    return "\n".join(lines)


class _Recording:
    """Wraps a predictor and keeps ``(frame, agent_ids, samples)`` of every call (final test)."""

    horizon_independent = True

    def __init__(self, inner):
        self.inner = inner
        self.name = inner.name
        self.calls: dict = {}
        self.protocol = "paper"

    def predict(self, crowd, horizon, key):
        pred = self.inner.predict(crowd, horizon, key)
        robot = -1 if crowd.robot is None else int(crowd.agent_ids[crowd.robot])
        self.calls[(self.protocol, crowd.frame, robot)] = (crowd.agent_ids, pred.samples_px)
        return pred


def final_test(scene: Scene, config: Config, opts: ResidualOptions | None = None):
    """The one run on the test part: table rows, paired intervals, coverage (module docstring).

    Returns ``(table, paired, coverage, evaluations)``: ``paired[(protocol, metric, H, units)] =
    (diff, low, high)``; ``coverage[(protocol, H)] = (cov50, cov90)``.
    """
    split = train_split(scene, config.num_train)
    rec = _Recording(build(scene, split, config, opts=opts))
    cv = ConstantVelocityPredictor()
    evals = {}
    for protocol in PROTOCOLS:
        rec.protocol = protocol
        evals[protocol] = evaluate(scene, [rec, cv], config, protocols=(protocol,), progress=False)
    table = []
    paired, coverage = {}, {}
    for protocol, ev in evals.items():
        table += compute_table(ev.rows, config)
        pp = per_prediction(ev.rows)
        for units in ("px", "m"):
            for h in config.horizons:
                sel = {m: (pp.method == m) & (pp.units == units) & (pp.horizon == h)
                       for m in ("crowdgp", "constant_velocity")}
                ka = _keys(pp, sel["crowdgp"])
                kb = _keys(pp, sel["constant_velocity"])
                assert np.array_equal(ka, kb), "methods scored on different predictions"
                groups = pp.agent_id[sel["crowdgp"]]
                strata = pp.scenario[sel["crowdgp"]] if protocol == "paper" else None
                for metric in ("ade", "fde"):
                    a = getattr(pp, metric)[sel["crowdgp"]]
                    b = getattr(pp, metric)[sel["constant_velocity"]]
                    ci = paired_bootstrap_ci(a, b, groups, [config.bootstrap_seed, h],
                                             config.bootstrap_samples, strata=strata)
                    d = (a - b).mean() if strata is None else _strata_mean(a - b, strata)
                    paired[(protocol, metric, h, units)] = (d, ci.low, ci.high)
        coverage.update(_coverage(scene, rec.calls, protocol, config))
    return table, paired, coverage, evals


def _keys(pp, sel):
    return np.stack([pp.scenario[sel], pp.robot_id[sel], pp.agent_id[sel], pp.t0_frame[sel]], 1)


def _strata_mean(v, strata):
    return float(np.mean([v[strata == s].mean() for s in np.unique(strata)]))


def _coverage(scene: Scene, calls: dict, protocol: str, config: Config) -> dict:
    hmax = config.max_horizon
    inside = {h: [] for h in config.horizons}
    for (proto, frame, robot), (ids, samples) in calls.items():
        if proto != protocol:
            continue
        fi = scene.frame_index(frame)
        for i, aid in enumerate(ids):
            if protocol == "paper" and int(aid) != robot:
                continue
            truth = future_px(scene, scene.ped_index(int(aid)), fi, hmax)
            if len(truth) == 0:
                continue
            flags = gaussian_hdr_inside(samples[:, : len(truth), i], truth)
            for h in config.horizons:
                inside[h].append(flags[min(h, len(truth)) - 1])
    return {(protocol, h): tuple(np.mean(inside[h], axis=0)) for h in config.horizons}


DEFAULT_VARIANTS = {
    "smoothed_cv_3 (no model)": 3,
    "crowdgp (default)": ResidualOptions(),
    "- heading frame (image axes)": ResidualOptions(heading_frame=False),
    "- goal input": ResidualOptions(use_goal=False),
    "- grid input": ResidualOptions(use_grid=False),
    "mean grid (paper line 8)": ResidualOptions(grid_mode="mean"),
    "velocity target (not residual)": ResidualOptions(target="velocity"),
    "K=1": ResidualOptions(velocity_window=1),
}


if __name__ == "__main__":  # pragma: no cover - the measurement behind the docstrings
    import sys

    from crowdgp.scene import read_scene

    jax.config.update("jax_enable_x64", True)
    sc = read_scene(sys.argv[1])
    cfg = Config(num_samples=int(sys.argv[2]) if len(sys.argv) > 2 else 32)
    res = run_ablation(sc, cfg, DEFAULT_VARIANTS, stride=int(sys.argv[3]) if len(sys.argv) > 3 else 1)
    print(markdown(res, "training folds"))
