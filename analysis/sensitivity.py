"""How much the paper's model depends on the choices the paper leaves open, on the training part.

The paper specifies neither how the GPs' constant means are set, nor the true goal of a training
pedestrian who stops, nor priors or bounds on the hyperparameters. Each :data:`VARIANTS` entry
changes one of these choices (or the mean x stop-rule pair) from the default and is scored on
time folds of the training part only:

- **Folds**: the frames before the test part (``Split.test_start_frame``) are cut into ``k``
  contiguous folds. Fold ``i``'s model is fitted on the training pedestrians whose whole track
  lies outside it (those straddling a boundary are dropped), with the variant's config.
- **Rollouts**: the paper's joint rollout (``ours``, mean grids) and the same fit with frozen grids
  (``ours_frozen``) at every ``stride``-th frame of the fold whose ``max(horizons)`` future lies
  inside it, every agent present predicted jointly as in the ``full`` protocol, the training
  pedestrians observed in the fold scored: ADE / FDE (px) at every horizon, pooled over the folds
  with a pedestrian-cluster bootstrap, and the coupling penalty ``ours_frozen - ours`` with its
  paired interval.
- **One-step criteria** (:mod:`crowdgp.analysis.model_selection`): goal-inference accuracy after
  1..10 observed steps and the held-out pairs' log predictive density, under each variant's own
  true-goal rule.

Nothing here reads a frame of the test part. The ``paper`` protocol's scenarios lie in the test
part, so the folds score the ``full`` protocol's form only.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from crowdgp.analysis.ablation import paired_differences
from crowdgp.analysis.evaluate import concat_rows
from crowdgp.analysis.goal_accuracy import goal_accuracy
from crowdgp.analysis.model_selection import heldout_pair_log_density
from crowdgp.analysis.table import error_rows, per_prediction
from crowdgp.atomic import write_text
from crowdgp.config import Config
from crowdgp.errors import CrowdGPError
from crowdgp.inference.ours_predictor import FROZEN_METHOD, PAPER_METHOD, OursPredictor
from crowdgp.inference.training import fit_pedestrians
from crowdgp.models.features import all_grids, train_split
from crowdgp.provenance import stamp
from crowdgp.scene import Scene

#: one choice at a time from the default, and the mean x stop-rule pairs (config overrides)
VARIANTS: dict[str, dict] = {
    "default (mean by type-II ML, latest heading)": {},
    "mean fixed at the training mean": {"mean_function": "fixed"},
    "mean zero": {"mean_function": "zero"},
    "weak prior (MAP of every hyperparameter)": {"prior": "weak"},
    "stop rule: whole-track displacement": {"goal_stop_rule": "displacement"},
    "stop rule: standing pedestrians excluded": {"goal_stop_rule": "exclude"},
    "fixed mean + displacement": {"mean_function": "fixed", "goal_stop_rule": "displacement"},
    "fixed mean + standing excluded": {"mean_function": "fixed", "goal_stop_rule": "exclude"},
    "lengthscales >= 0.3 (lower bound raised from 0.01)": {"lengthscale_bounds": (0.3, 1e3)},
}
#: the two rollouts of each fit: the paper's (mean grids) and the coupling ablation
ROLLOUTS = {PAPER_METHOD: "mean", FROZEN_METHOD: "frozen"}
#: the coupling penalty's row label
PENALTY = f"{FROZEN_METHOD} - {PAPER_METHOD}"


class Fold(NamedTuple):
    """One time fold of the training part.

    Attributes:
        index: ``0..k-1``. lo, hi: first and last frame index (inclusive).
        pool: ids of the training pedestrians wholly outside the fold (the fit's data).
        held: ids of the training pedestrians observed inside the fold (the scored ones).
    """

    index: int
    lo: int
    hi: int
    pool: NDArray[np.int64]
    held: NDArray[np.int64]


def training_folds(scene: Scene, config: Config, k: int) -> list[Fold]:
    """``k`` contiguous time folds of the frames before the test part (module docstring)."""
    split = train_split(scene, config.num_train)
    stop = int(np.searchsorted(scene.frames, split.test_start_frame))
    if k < 2 or k > stop:
        raise CrowdGPError(f"folds must be in 2..{stop} (frames before the test part), got {k}")
    column = {int(p): i for i, p in enumerate(scene.ped_ids)}
    cols = np.asarray([column[int(p)] for p in split.train_ids])
    present = scene.present[:stop][:, cols]
    first = np.argmax(present, axis=0)
    last = stop - 1 - np.argmax(present[::-1], axis=0)
    folds = []
    for i, part in enumerate(np.array_split(np.arange(stop), k)):
        lo, hi = int(part[0]), int(part[-1])
        inside = present[lo:hi + 1].any(axis=0)
        outside = (last < lo) | (first > hi)
        folds.append(Fold(i, lo, hi, split.train_ids[outside], split.train_ids[inside]))
    return folds


def _scored(rows, held: NDArray) -> dict:
    keep = np.isin(rows["agent_id"], held)
    return {k: v[keep] for k, v in rows.items()}


class VariantResult(NamedTuple):
    """One variant's fold scores.

    Attributes:
        name, overrides: the variant. rows: its rollouts' prediction rows over all folds.
        goal_accuracy: pooled accuracy after 1..10 observed steps (held-out pedestrians).
        pair_log_density: held-out log predictive density, nats per pair (mean over the folds).
        peds_per_goal: ``(k, G)`` training pedestrians per goal in each fold's fit.
        seconds: wall time.
    """

    name: str
    overrides: dict
    rows: dict
    goal_accuracy: list[float]
    pair_log_density: float
    peds_per_goal: list[list[int]]
    seconds: float


def run_variant(scene: Scene, config: Config, name: str, overrides: dict, folds: Sequence[Fold],
                stride: int) -> VariantResult:
    """Fit and score one variant on every fold (module docstring)."""
    from crowdgp.analysis.benchmark_training import evaluate_frames, fold_frames

    t0 = time.perf_counter()
    cfg = config.replace(**overrides)
    grids = all_grids(scene, cfg)
    parts, correct, counted, density, peds = [], np.zeros(10), np.zeros(10), [], []
    for fold in folds:
        fit, goal_data = fit_pedestrians(scene, cfg, fold.pool)
        peds.append(np.asarray(goal_data.num_peds).tolist())
        frames = fold_frames(scene, fold, cfg.max_horizon, stride)
        for method, mode in ROLLOUTS.items():
            rows, _ = evaluate_frames(scene, OursPredictor(fit, cfg, grid_mode=mode, name=method), cfg, frames)
            parts.append(_scored(rows, fold.held))
        acc = goal_accuracy(fit, scene, fold.held, cfg, grids=grids)
        w = acc.valid.sum(axis=0)
        correct += np.nan_to_num(acc.accuracy) * w
        counted += w
        density.append(heldout_pair_log_density(fit, scene, fold.held, cfg, grids))
    accuracy = (correct / np.maximum(counted, 1)).tolist()
    return VariantResult(name, overrides, concat_rows(parts), accuracy, float(np.mean(density)), peds,
                         time.perf_counter() - t0)


def variant_rows(result: VariantResult, config: Config) -> list[dict]:
    """CSV rows of one variant: ADE / FDE of both rollouts and the coupling penalty (px)."""
    pp = per_prediction(result.rows)
    out = [{"variant": result.name, "quantity": r.method, "metric": r.metric, "horizon": int(r.horizon),
            "value": float(r.value), "ci_low": float(r.ci_low), "ci_high": float(r.ci_high)}
           for r in error_rows(pp, config) if r.units == "px"]
    for (protocol, metric, h, units), (d, lo, hi) in sorted(
            paired_differences(pp, FROZEN_METHOD, PAPER_METHOD, config).items()):
        if units == "px":
            out.append({"variant": result.name, "quantity": PENALTY, "metric": metric,
                        "horizon": int(h), "value": float(d), "ci_low": float(lo), "ci_high": float(hi)})
    for k, acc in enumerate(result.goal_accuracy):
        out.append({"variant": result.name, "quantity": "goal accuracy", "metric": f"after {k + 1} steps",
                    "horizon": 0, "value": float(acc), "ci_low": float("nan"), "ci_high": float("nan")})
    out.append({"variant": result.name, "quantity": "held-out log density", "metric": "nats per pair",
                "horizon": 0, "value": float(result.pair_log_density), "ci_low": float("nan"),
                "ci_high": float("nan")})
    return out


COLUMNS = ("variant", "quantity", "metric", "horizon", "value", "ci_low", "ci_high")


def rows_csv(rows: list[dict]) -> str:
    lines = [",".join(COLUMNS)]
    for r in rows:
        lines.append(",".join(f'"{r[c]}"' if c in ("variant", "quantity", "metric") else
                              (repr(float(r[c])) if c != "horizon" else str(r[c])) for c in COLUMNS))
    return "\n".join(lines) + "\n"


def markdown(rows: list[dict], results: Sequence[VariantResult], config: Config, folds: Sequence[Fold],
             stride: int) -> str:
    """The report: per variant, ``ours``'s ADE at every horizon, FDE at the longest, the coupling
    penalty there, goal accuracy after 5 steps and the held-out density."""
    idx = {(r["variant"], r["quantity"], r["metric"], r["horizon"]): r for r in rows}
    hs, hmax = config.horizons, config.max_horizon

    def cell(key, digits=2):
        r = idx.get(key)
        if r is None:
            return "-"
        if np.isnan(r["ci_low"]):
            return f"{r['value']:.{digits}f}"
        return f"{r['value']:.{digits}f} [{r['ci_low']:.{digits}f}, {r['ci_high']:.{digits}f}]"

    lines = ["# The paper's open choices on the training folds", "",
             f"{len(folds)} time folds of the frames before the test part, rollouts every {stride} frames "
             f"(S = {config.num_samples}); ADE / FDE in px, mean [95% pedestrian-bootstrap interval], pooled "
             "over the folds; coupling penalty = `ours_frozen - ours` (paired interval). "
             "Goal accuracy after 5 observed steps; held-out log density in nats per pair. "
             "`crowdgp sensitivity` (analysis/sensitivity.py).", ""]
    head = ["variant"] + [f"ours ADE H={h}" for h in hs] + [f"ours FDE H={hmax}",
                                                            f"ours_frozen - ours ADE H={hmax}",
                                                            "goal acc. (5 steps)", "log density"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for res in results:
        v = res.name
        cells = [v] + [cell((v, PAPER_METHOD, "ade", h)) for h in hs]
        cells += [cell((v, PAPER_METHOD, "fde", hmax)), cell((v, PENALTY, "ade", hmax)),
                  cell((v, "goal accuracy", "after 5 steps", 0), 3),
                  cell((v, "held-out log density", "nats per pair", 0), 3)]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Training pedestrians per goal in each fold's fit:", ""]
    lines += [f"- {res.name}: " + "; ".join("/".join(map(str, p)) for p in res.peds_per_goal)
              for res in results]
    return "\n".join(lines) + "\n"


def sensitivity(scene: Scene, config: Config, out_dir: str | Path, *, variants: Sequence[str] | None = None,
                k: int = 3, stride: int = 5, progress: bool = True) -> dict:
    """Run the fold study, write ``sensitivity.{csv,md}`` and ``run.json`` into ``out_dir``."""
    names = list(VARIANTS) if variants is None else list(variants)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise CrowdGPError(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    t0 = time.perf_counter()
    folds = training_folds(scene, config, k)
    results = []
    for name in names:
        res = run_variant(scene, config, name, VARIANTS[name], folds, stride)
        results.append(res)
        if progress:
            print(f"[{len(results)}/{len(names)}] {name}: {res.seconds:.1f} s", flush=True)
    rows = [r for res in results for r in variant_rows(res, config)]
    out = Path(out_dir)
    write_text(out / "sensitivity.csv", rows_csv(rows))
    write_text(out / "sensitivity.md", markdown(rows, results, config, folds, stride))
    run = stamp(config, scene.data_hash)
    run.update(scene=scene.source.name, folds=[{"index": f.index, "first_frame": int(scene.frames[f.lo]),
                                                "last_frame": int(scene.frames[f.hi]), "pool": len(f.pool),
                                                "held": len(f.held)} for f in folds],
               frame_stride=stride, variants={res.name: res.overrides for res in results},
               variant_seconds={res.name: round(res.seconds, 1) for res in results},
               total_seconds=round(time.perf_counter() - t0, 1))
    write_text(out / "run.json", json.dumps(run, indent=2, sort_keys=True, default=list) + "\n")
    return run
