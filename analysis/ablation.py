"""Training-only selection folds, calibration, the ablation table and the final test run.

Folds (:func:`training_folds`): the first ``num_train`` pedestrians cut by time into contiguous
blocks; fold ``k`` fits on the other blocks and predicts its held-out pedestrians at every
``stride``-th frame before the test part, against constant velocity on the same predictions
(paired pedestrian-cluster bootstrap, :func:`crowdgp.analysis.metrics.paired_bootstrap_ci`).
Calibration (:func:`gaussian_hdr_inside`): Gaussian-HDR coverage of the samples at step ``H``;
``kde50`` / ``kde90`` are ``table.csv``'s KDE coverage. Final test (:func:`final_test`):
``crowdgp`` and ``constant_velocity`` on both protocols, once. Command: ``crowdgp ablation``.

The choices these measurements made, with their numbers: ``docs/choices.md``; every table and
CSV, with the commands that wrote them: ``reports/beyond/``.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from crowdgp.analysis.evaluate import PROTOCOLS, evaluate, future_px, prediction_key
from crowdgp.analysis.metrics import collision_flags, paired_bootstrap_ci
from crowdgp.geometry import pixel_to_world
from crowdgp.analysis.table import GROUND_TRUTH, compute_table, per_prediction
from crowdgp.config import Config
from crowdgp.inference.baseline_predictors import ConstantVelocityPredictor
from crowdgp.inference.crowd import observe_crowd
from crowdgp.inference.predictors import Prediction
from crowdgp.inference.motion_gp.recalibrated_predictor import RecalibratedPredictor
from crowdgp.models.motion_gp.options import RecalibrationOptions
from crowdgp.inference.motion_gp.correction_fit import fit_on
from crowdgp.inference.motion_gp.predictor import MAP_METHOD, NUTS_METHOD, MotionGPPredictor, build, fit_motion_on
from crowdgp.models.features import train_split
from crowdgp.models.motion_gp.options import MotionGPOptions
from crowdgp.scene import Scene

#: the reference of the paired differences
BASELINE = ConstantVelocityPredictor.name

LEVELS = (0.5, 0.9)
#: MotionGPOptions fields that change the fit (the others only change the rollout)
FIT_FIELDS = ("velocity_window", "target", "heading_frame", "use_grid", "use_goal", "use_speed",
              "num_inducing", "jitter")
#: MotionGPOptions fields that change the motion prior's fit
MOTION_FIELDS = ("velocity_window", "heading_frame", "history_steps", "motion_speed", "motion_pool",
                 "motion_speed_noise")


class FullBayes(NamedTuple):
    """A fold variant whose motion prior is the NUTS posterior of its fold's windows
    (:func:`crowdgp.inference.motion_gp.predictor.fit_motion_nuts_on`, the config's ``nuts_*``
    settings) instead of their MAP; the GP correction stays at its MAP."""

    opts: MotionGPOptions
    adjustment: str = "magnitude"


class Recalibrated(NamedTuple):
    """A fold variant whose samples are recalibrated online
    (:class:`crowdgp.inference.motion_gp.recalibrated_predictor.RecalibratedPredictor`) around the predictions
    of ``base``; variants with the same ``base`` share its rollouts (same PRNG keys)."""

    base: MotionGPOptions | FullBayes
    options: RecalibrationOptions


class _Memo:
    """A predictor whose predictions are kept by (frame, robot, horizon), for the recalibrated
    variants of one base (their keys are those of one method name, so the rollouts coincide)."""

    horizon_independent = True

    def __init__(self, inner):
        self.inner, self.name, self.calls = inner, inner.name, {}
        self.motion, self.opts = inner.motion, inner.opts

    def predict(self, crowd, horizon, key):
        at = (crowd.frame, crowd.robot, horizon)
        if at not in self.calls:
            self.calls[at] = self.inner.predict(crowd, horizon, key)
        return self.calls[at]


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


def kde_hdr_inside(samples: NDArray, truth: NDArray, levels=LEVELS) -> NDArray[np.bool_]:
    """``samples (S, K, 2)``, ``truth (K, 2)`` -> ``(K, L)``: truth inside each level's HDR of the
    samples' Gaussian KDE (:class:`crowdgp.analysis.sample_metrics.StepScores`, as ``table.csv``)."""
    from crowdgp.analysis.sample_metrics import StepScores

    k = truth.shape[0]
    q = StepScores(np.swapaxes(samples, 0, 1)[:, :, None], truth[:, None], np.ones(k, np.int64)).hdr_level[:, 0]
    return q[:, None] <= np.asarray(levels)[None, :]


class FoldScores(NamedTuple):
    """Per (pedestrian, t0, H): ``ped``, ``t0``, ``horizon``, ``ade``/``fde`` px of the method and
    of constant velocity (``cv_ade``/``cv_fde``), ``inside (n, L)`` HDR flags at the last step,
    ``kde_inside (n, L)`` the same from the samples' KDE (``table.csv``'s coverage),
    ``collide``/``cv_collide``: the predicted path meets another held-out agent's predicted path
    of the same ``t0`` within ``config.collision_radius_m`` in its first ``H`` scored steps
    (:func:`crowdgp.analysis.metrics.collision_flags`, metres, as ``table.csv``'s rate)."""

    ped: NDArray
    t0: NDArray
    horizon: NDArray
    ade: NDArray
    fde: NDArray
    cv_ade: NDArray
    cv_fde: NDArray
    inside: NDArray
    kde_inside: NDArray
    collide: NDArray
    cv_collide: NDArray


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
        scored = [(i, future_px(scene, scene.ped_index(int(aid)), fi, hmax))
                  for i, aid in enumerate(crowd.agent_ids) if int(aid) in held]
        scored = [(i, tr) for i, tr in scored if len(tr)]
        coll = _fold_collisions(scene, pred.mean_px, base, scored, config)
        for j, (i, truth) in enumerate(scored):
            aid = crowd.agent_ids[i]
            e = np.linalg.norm(pred.mean_px[: len(truth), i] - truth, axis=1)
            eb = np.linalg.norm(base[: len(truth), i] - truth, axis=1)
            if pred.samples_px is not None:
                flags = gaussian_hdr_inside(pred.samples_px[:, : len(truth), i], truth)
                kde = kde_hdr_inside(pred.samples_px[:, : len(truth), i], truth)
            else:
                flags = kde = np.zeros((len(truth), len(LEVELS)), bool)
            for h in config.horizons:
                m = min(h, len(truth))
                rec["ped"].append(int(aid)), rec["t0"].append(t0), rec["horizon"].append(h)
                rec["ade"].append(e[:m].mean()), rec["fde"].append(e[m - 1])
                rec["cv_ade"].append(eb[:m].mean()), rec["cv_fde"].append(eb[m - 1])
                rec["inside"].append(flags[m - 1]), rec["kde_inside"].append(kde[m - 1])
                rec["collide"].append(coll[h][0][j]), rec["cv_collide"].append(coll[h][1][j])
    return FoldScores(*(np.asarray(rec[k]) for k in FoldScores._fields))


def _fold_collisions(scene, mean_px, base_px, scored, config) -> dict:
    """``{H: (method flags (n,), CV flags (n,))}`` among the ``scored`` agents of one ``t0``."""
    hmax = config.max_horizon
    idx = [i for i, _ in scored]
    valid = np.zeros((len(idx), hmax), bool)
    for j, (_, tr) in enumerate(scored):
        valid[j, : len(tr)] = True
    out = {}
    paths = [pixel_to_world(np.swapaxes(p[:, idx], 0, 1), scene.homography) for p in (mean_px, base_px)]
    for h in config.horizons:
        out[h] = tuple(collision_flags(q[:, :h], valid[:, :h], config.collision_radius_m)
                       for q in paths)
    return out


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
        row["kde50"], row["kde90"] = scores.kde_inside[s].mean(0)
        row["collide"], row["cv_collide"] = scores.collide[s].mean(), scores.cv_collide[s].mean()
        rows.append(row)
    return rows


def run_ablation(scene: Scene, config: Config,
                 variants: dict[str, MotionGPOptions | FullBayes | int], *,
                 num_folds: int = 2, stride: int = 1, log=print) -> list[dict]:
    """Every variant on every fold; an ``int`` variant is :class:`SmoothedCV` of that window, a
    :class:`FullBayes` one samples its motion prior with NUTS (posterior predictive with the
    draws of :func:`~crowdgp.inference.motion_gp.prior_nuts.prediction_draws`).

    Fits are shared between variants that differ only in rollout options (:data:`FIT_FIELDS`).
    """
    from crowdgp.inference.motion_gp.prior_nuts import prediction_draws
    from crowdgp.inference.motion_gp.predictor import fit_motion_nuts_on

    folds = training_folds(scene, config, num_folds, stride)
    split = train_split(scene, config.num_train)
    train_ids = split.train_ids
    cache: dict = {}
    rows = []
    for name, opts in variants.items():
        t = time.time()
        recal = opts.options if isinstance(opts, Recalibrated) else None
        opts = opts.base if isinstance(opts, Recalibrated) else opts
        full_bayes = isinstance(opts, FullBayes)
        adjustment = opts.adjustment if full_bayes else None
        opts = opts.opts if full_bayes else opts
        parts = []
        for k, fold in enumerate(folds):
            if isinstance(opts, int):
                pred = SmoothedCV(opts)
            else:
                gp = motion = None
                if not opts.motion or opts.gp_gain > 0:
                    gkey = ("gp", k) + tuple(getattr(opts, f) for f in FIT_FIELDS)
                    if gkey not in cache:
                        cache[gkey] = fit_on(scene, fold.fit_ids, train_ids, opts, config,
                                             split.test_start_frame)
                    gp = cache[gkey]._replace(opts=opts)
                if opts.motion:
                    mkey = ("motion", k) + tuple(getattr(opts, f) for f in MOTION_FIELDS)
                    if mkey not in cache:
                        cache[mkey] = fit_motion_on(scene, fold.fit_ids, opts, config,
                                                    split.test_start_frame)
                        log(f"  motion fit fold {k}: {cache[mkey].params}")
                    motion = cache[mkey]
                draws = None
                if full_bayes:
                    nkey = ("nuts", k, adjustment) + mkey[2:]
                    if nkey not in cache:
                        _, cache[nkey] = fit_motion_nuts_on(scene, fold.fit_ids, opts, config,
                                                            split.test_start_frame, motion=motion,
                                                            adjustment=adjustment)
                        log(f"  motion NUTS fold {k}: {nuts_line(cache[nkey])}")
                    draws = prediction_draws(cache[nkey].tree, config)
                method = NUTS_METHOD if full_bayes else MAP_METHOD
                if recal is not None:
                    method += "_cal"
                pred = MotionGPPredictor(gp, config, motion=motion, opts=opts, motion_draws=draws,
                                         name=method)
                if recal is not None:
                    pkey = ("rollouts", k, method, adjustment, opts)
                    if pkey not in cache:
                        cache[pkey] = _Memo(pred)
                    pred = RecalibratedPredictor(cache[pkey], recal, name=method)
            parts.append(score_fold(scene, fold, pred, config))
        out = summarise(concat_scores(parts), config, name)
        rows += out
        log(f"{name}: {time.time() - t:.0f}s " + " ".join(
            f"H{r['H']}:{r['ade']:.2f}/{r['cv_ade']:.2f}[{r['ci_ade'][0]:+.2f},{r['ci_ade'][1]:+.2f}]"
            f"F[{r['ci_fde'][0]:+.2f},{r['ci_fde'][1]:+.2f}]c{r['cover50']:.2f},{r['cover90']:.2f}"
            f"k{r['kde50']:.2f},{r['kde90']:.2f}"
            f"x{r['collide']:.3f}/{r['cv_collide']:.3f}" for r in out))
    return rows


def nuts_line(post) -> str:
    """One line of a :class:`~crowdgp.inference.motion_gp.prior_nuts.MotionPosterior`'s
    diagnostics: the likelihood's power, the largest R-hat, the smallest bulk ESS, divergences, time."""
    import arviz as az

    summ = az.summary(post.tree, kind="diagnostics")
    div = int(post.tree["sample_stats"]["diverging"].values.sum())
    return (f"{post.tree.attrs.get('adjustment', 'magnitude')} adjustment, "
            f"w = {post.adjustment.weight:.4f} ({int(post.adjustment.informed.sum())} informed "
            f"directions), max R-hat {float(summ['r_hat'].max()):.3f}, min bulk ESS "
            f"{float(summ['ess_bulk'].min()):.0f}, {div} divergences, {post.seconds:.0f} s")


def markdown(rows: list[dict], title: str) -> str:
    """A markdown table of :func:`summarise` rows."""
    lines = [f"### {title}", "", "| variant | H | ADE | CV ADE | diff [95% CI] | FDE | CV FDE | "
             "diff [95% CI] | cov50 | cov90 | KDE cov50 | KDE cov90 | collide | CV collide |",
             "|" + "---|" * 14]
    for r in rows:
        lines.append(
            f"| {r['variant']} | {r['H']} | {r['ade']:.2f} | {r['cv_ade']:.2f} | {r['d_ade']:+.2f} "
            f"[{r['ci_ade'][0]:+.2f}, {r['ci_ade'][1]:+.2f}] | {r['fde']:.2f} | {r['cv_fde']:.2f} | "
            f"{r['d_fde']:+.2f} [{r['ci_fde'][0]:+.2f}, {r['ci_fde'][1]:+.2f}] | "
            f"{r['cover50']:.2f} | {r['cover90']:.2f} | {r['kde50']:.2f} | {r['kde90']:.2f} | "
            f"{r['collide']:.3f} | {r['cv_collide']:.3f} |")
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


def final_test(scene: Scene, config: Config, opts: MotionGPOptions | None = None):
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
        paired.update(paired_differences(per_prediction(ev.rows), MAP_METHOD, BASELINE,
                                         config))
        coverage.update(_coverage(scene, rec.calls, protocol, config))
    return table, paired, coverage, evals


def paired_differences(pp, method: str, baseline: str, config: Config) -> dict:
    """``{(protocol, metric, H, units): (diff, low, high)}`` of ``method - baseline`` ADE/FDE over
    the same predictions (:class:`~crowdgp.analysis.table.PerPrediction` ``pp``), with the paired
    bootstrap interval of :func:`crowdgp.analysis.metrics.paired_bootstrap_ci`: pedestrians
    resampled, within scenarios on ``paper`` (whose mean is the mean of scenario means).

    Raises:
        ValueError: the two methods were not scored on the same predictions.
    """
    paired = {}
    for protocol in sorted(set(pp.protocol)):
        for units in ("px", "m"):
            for h in config.horizons:
                base = (pp.protocol == protocol) & (pp.units == units) & (pp.horizon == h)
                sel = {m: base & (pp.method == m) for m in (method, baseline)}
                if not sel[method].any():
                    continue
                if not np.array_equal(_keys(pp, sel[method]), _keys(pp, sel[baseline])):
                    raise ValueError(f"{method} and {baseline} were scored on different "
                                     f"predictions ({protocol}, H = {h})")
                groups = pp.agent_id[sel[method]]
                strata = pp.scenario[sel[method]] if protocol == "paper" else None
                for metric in ("ade", "fde"):
                    a = getattr(pp, metric)[sel[method]]
                    b = getattr(pp, metric)[sel[baseline]]
                    ci = paired_bootstrap_ci(a, b, groups, [config.bootstrap_seed, h],
                                             config.bootstrap_samples, strata=strata)
                    d = (a - b).mean() if strata is None else _strata_mean(a - b, strata)
                    paired[(protocol, metric, h, units)] = (d, ci.low, ci.high)
    return paired


def paired_from_outputs(out_dir, methods, config: Config, baseline: str = BASELINE):
    """Paired differences against ``baseline`` recomputed from a ``reproduce`` folder's
    ``predictions.csv.gz``, plus its ``table.csv`` rows: ``(paired {method: dict}, table)``."""
    from pathlib import Path

    from crowdgp.analysis.evaluate import read_predictions
    from crowdgp.analysis.table import read_table_csv

    out_dir = Path(out_dir)
    pp = per_prediction(read_predictions(out_dir / "predictions.csv.gz"))
    paired = {m: paired_differences(pp, m, baseline, config) for m in methods}
    return paired, read_table_csv(out_dir / "table.csv")


def paired_markdown(paired: dict, table, config: Config, baseline: str = BASELINE) -> str:
    """Per protocol and method: ADE/FDE (px), the paired difference to ``baseline``, coverage of
    the 50% / 90% regions and the predicted-collision rate (both from ``table.csv``)."""
    idx = {(r.protocol, r.method, r.metric, r.horizon, r.units): r for r in table}
    lines = []
    for protocol in PROTOCOLS:
        lines += [f"### {protocol} protocol (px; diff = method - {baseline} [paired 95%])", "",
                  "| method | H | ADE | diff [95% CI] | FDE | diff [95% CI] | cov50 | cov90 | "
                  "collide | CV collide |", "|" + "---|" * 10]
        for method, pair in paired.items():
            for h in config.horizons:
                if (protocol, "ade", h, "px") not in pair:
                    continue
                cells = [method, str(h)]
                for metric in ("ade", "fde"):
                    a = idx[(protocol, method, metric, h, "px")]
                    d, lo, hi = pair[(protocol, metric, h, "px")]
                    cells += [f"{a.value:.2f}", f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}]"]
                for metric in ("coverage_50", "coverage_90"):
                    r = idx.get((protocol, method, metric, h, "fraction"))
                    cells.append(f"{r.value:.3f}" if r else "")
                for m in (method, baseline):
                    r = idx.get((protocol, m, "collision_rate", h, "fraction"))
                    cells.append(f"{r.value:.3f}" if r else "")
                lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def paired_csv(paired: dict, baseline: str = BASELINE) -> str:
    """``method,protocol,metric,horizon,units,diff,ci_low,ci_high`` of :func:`paired_from_outputs`."""
    out = ["method,protocol,metric,horizon,units,diff,ci_low,ci_high"]
    for method, pair in paired.items():
        for (protocol, metric, h, units), (d, lo, hi) in sorted(pair.items()):
            out.append(f"{method}-{baseline},{protocol},{metric},{h},{units},{d:.6g},{lo:.6g},{hi:.6g}")
    return "\n".join(out) + "\n"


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


FOLD_COLUMNS = ("variant", "H", "n", "ade", "cv_ade", "d_ade", "ci_ade_low", "ci_ade_high", "fde",
                "cv_fde", "d_fde", "ci_fde_low", "ci_fde_high", "cover50", "cover90", "kde50", "kde90",
                "collide", "cv_collide")


def fold_csv(rows: list[dict]) -> str:
    """:func:`summarise` rows as CSV text (:data:`FOLD_COLUMNS`)."""
    out = [",".join(FOLD_COLUMNS)]
    for r in rows:
        flat = dict(r, ci_ade_low=r["ci_ade"][0], ci_ade_high=r["ci_ade"][1],
                    ci_fde_low=r["ci_fde"][0], ci_fde_high=r["ci_fde"][1])
        out.append(",".join(f'"{flat[c]}"' if c == "variant" else
                            (str(flat[c]) if isinstance(flat[c], (int, np.integer)) else
                             f"{float(flat[c]):.6g}") for c in FOLD_COLUMNS))
    return "\n".join(out) + "\n"


def final_csv(table, paired: dict, coverage: dict) -> str:
    """The final test's numbers as CSV text: ``kind`` ``table`` (rows of ``table.csv``),
    ``paired`` (crowdgp - constant velocity), ``coverage`` (50/90)."""
    out = ["kind,protocol,method,metric,horizon,units,value,ci_low,ci_high"]
    for r in table:
        if r.method in (MAP_METHOD, BASELINE, GROUND_TRUTH):
            out.append(f"table,{r.protocol},{r.method},{r.metric},{r.horizon},{r.units},"
                       f"{r.value:.6g},{r.ci_low:.6g},{r.ci_high:.6g}")
    for (protocol, metric, h, units), (d, lo, hi) in sorted(paired.items()):
        out.append(f"paired,{protocol},crowdgp-constant_velocity,{metric},{h},{units},"
                   f"{d:.6g},{lo:.6g},{hi:.6g}")
    for (protocol, h), (c50, c90) in sorted(coverage.items()):
        out.append(f"coverage,{protocol},crowdgp,cover50,{h},fraction,{c50:.6g},nan,nan")
        out.append(f"coverage,{protocol},crowdgp,cover90,{h},fraction,{c90:.6g},nan,nan")
    return "\n".join(out) + "\n"


def final_markdown(table, paired: dict, coverage: dict, config: Config) -> str:
    """ADE/FDE per H of crowdgp and constant velocity, paired differences, coverage, collisions."""
    idx = {(r.protocol, r.method, r.metric, r.horizon, r.units): r for r in table}
    lines = []
    for protocol in PROTOCOLS:
        lines += [f"### {protocol} protocol (px)", "",
                  "| H | ADE crowdgp | ADE CV | diff [95% CI] | FDE crowdgp | FDE CV | diff [95% CI] "
                  "| cov50 | cov90 |", "|" + "---|" * 9]
        for h in config.horizons:
            cells = [str(h)]
            for metric in ("ade", "fde"):
                a = idx.get((protocol, MAP_METHOD, metric, h, "px"))
                b = idx.get((protocol, BASELINE, metric, h, "px"))
                d, lo, hi = paired[(protocol, metric, h, "px")]
                cells += [f"{a.value:.2f}" if a else "", f"{b.value:.2f}" if b else "",
                          f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}]"]
            c50, c90 = coverage[(protocol, h)]
            lines.append("| " + " | ".join(cells + [f"{c50:.2f}", f"{c90:.2f}"]) + " |")
        lines.append("")
    lines += ["### collision rate (full protocol, fraction of predictions)", "",
              "| H | crowdgp | constant velocity | true paths |", "|---|---|---|---|"]
    for h in config.horizons:
        vals = [idx.get(("full", m, "collision_rate", h, "fraction"))
                for m in (MAP_METHOD, BASELINE, GROUND_TRUTH)]
        lines.append(f"| {h} | " + " | ".join(f"{v.value:.3f}" if v else "" for v in vals) + " |")
    return "\n".join(lines) + "\n"


DEFAULT_VARIANTS = {
    "smoothed_cv_3 (no model)": 3,
    "motion prior only (gp_gain 0; pooled; speed-scaled; L=8)": MotionGPOptions(gp_gain=0.0),
    "- per-agent pooling": MotionGPOptions(motion_pool=False, gp_gain=0.0),
    "- pooling - speed scaling": MotionGPOptions(motion_pool=False, motion_speed=False, gp_gain=0.0),
    "+ speed-scaled observation noise": MotionGPOptions(motion_speed_noise=True, gp_gain=0.0),
    "history L=4": MotionGPOptions(history_steps=4, gp_gain=0.0),
    "history L=16": MotionGPOptions(history_steps=16, gp_gain=0.0),
    "crowdgp default: motion prior + GP correction x0.25": MotionGPOptions(),
    "+ GP correction x0.125": MotionGPOptions(gp_gain=0.125),
    "+ GP correction x0.375": MotionGPOptions(gp_gain=0.375),
    "+ GP correction x0.5": MotionGPOptions(gp_gain=0.5),
    "+ GP correction x1": MotionGPOptions(gp_gain=1.0),
    "GP only (recent mean + GP draw)": MotionGPOptions(motion=False),
    "crowdgp default + full Bayes (NUTS motion prior)": FullBayes(MotionGPOptions()),
    "crowdgp default + full Bayes (curvature-adjusted)": FullBayes(MotionGPOptions(), "curvature"),
    **{f"crowdgp default + recalibration n0={n0:g}{'' if chain else ' unchained'}":
       Recalibrated(MotionGPOptions(), RecalibrationOptions(n0, chain=chain))
       for n0 in (3, 10, 30, 100) for chain in (True, False)},
    "crowdgp default + recalibration n0=10 lookback=20 (chained)":
        Recalibrated(MotionGPOptions(), RecalibrationOptions(10, 20, chain=True)),
    **{f"crowdgp default + recalibration n0={n0:g} full history{'' if chain else ' unchained'}":
       Recalibrated(MotionGPOptions(), RecalibrationOptions(n0, chain=chain, min_history=8))
       for n0 in (3, 10, 30) for chain in (True, False)},
    "motion prior only + recalibration (default: n0=10 unchained)":
        Recalibrated(MotionGPOptions(gp_gain=0.0), RecalibrationOptions()),
    "full Bayes + recalibration (default: n0=10 unchained)":
        Recalibrated(FullBayes(MotionGPOptions()), RecalibrationOptions()),
}


#: the fold variants of ``crowdgp ablation --quick``: no GP, no NUTS, one motion fit per fold
#: (with ``QUICK_STRIDE``: about 15 s without compiled programs cached, 5 s with them, on two
#: cores; the GP correction's fits and rollouts would add about 30 s)
QUICK_VARIANTS = (
    "smoothed_cv_3 (no model)",
    "motion prior only (gp_gain 0; pooled; speed-scaled; L=8)",
)
#: the config of the fold ablation on top of ``Config()`` (``crowdgp ablation``; not with ``--quick``)
FOLD_DEFAULTS = {"num_samples": 32, "bootstrap_samples": 300, "nuts_warmup": 500, "nuts_draws": 500}
#: the config of the one test run on top of ``Config()`` (``crowdgp ablation --final``)
FINAL_DEFAULTS = {"num_samples": 32, "full_frame_stride": 1}
#: every ``stride``-th fold frame (``crowdgp ablation``; ``--quick``: ``QUICK_STRIDE``)
DEFAULT_STRIDE = 3
QUICK_STRIDE = 100


def select_variants(names=None) -> dict:
    """``{name: variant}`` of :data:`DEFAULT_VARIANTS` for ``names`` (all when empty).

    Raises:
        ConfigError: a name that is not a variant (the message lists them).
    """
    from crowdgp.errors import ConfigError

    names = list(names or DEFAULT_VARIANTS)
    unknown = [n for n in names if n not in DEFAULT_VARIANTS]
    if unknown:
        raise ConfigError(f"unknown fold variant(s) {unknown}; the variants are {list(DEFAULT_VARIANTS)}")
    return {n: DEFAULT_VARIANTS[n] for n in names}


def write_fold_ablation(scene: Scene, config: Config, out_dir, *, variants=None,
                        stride: int = DEFAULT_STRIDE, stem: str = "fold_ablation", log=print) -> list:
    """The fold ablation of ``variants`` (names, default every variant) into
    ``out_dir/STEM.{csv,md}``; returns the two paths."""
    from pathlib import Path

    from crowdgp.atomic import write_text

    out = Path(out_dir)
    rows = run_ablation(scene, config, select_variants(variants), stride=stride, log=log)
    paths = [out / f"{stem}.csv", out / f"{stem}.md"]
    write_text(paths[0], fold_csv(rows))
    write_text(paths[1], markdown(rows, "training folds") + "\n")
    return paths


def write_final_test(scene: Scene, config: Config, out_dir) -> list:
    """The one test run (:func:`final_test`) into ``out_dir/final_test.{csv,md}``; returns the paths."""
    from pathlib import Path

    from crowdgp.atomic import write_text

    out = Path(out_dir)
    table, paired, coverage, _ = final_test(scene, config)
    paths = [out / "final_test.csv", out / "final_test.md"]
    write_text(paths[0], final_csv(table, paired, coverage))
    write_text(paths[1], final_markdown(table, paired, coverage, config))
    return paths


def write_paired_from(run_dir, methods, out_dir, stem: str = "fold_ablation") -> list:
    """Paired differences to constant velocity of ``methods``, recomputed from the reproduce
    folder ``run_dir`` (its ``run.json`` config and ``predictions.csv.gz``), into
    ``out_dir/STEM.{csv,md}``; returns the paths."""
    import json
    from pathlib import Path

    from crowdgp.atomic import write_text

    run = json.loads((Path(run_dir) / "run.json").read_text())
    cfg = Config.from_dict(run["config"])
    paired, table = paired_from_outputs(run_dir, list(methods), cfg)
    out = Path(out_dir)
    paths = [out / f"{stem}.csv", out / f"{stem}.md"]
    write_text(paths[0], paired_csv(paired))
    write_text(paths[1], paired_markdown(paired, table, cfg))
    return paths
