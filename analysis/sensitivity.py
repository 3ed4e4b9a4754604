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

- **Against the default**: each variant's ``ours`` minus the default's, paired over the same
  predictions (the same Monte Carlo keys: every variant's rollout is named ``ours``).
- **The choice** (:func:`fold_choice`): the variant with the lowest fold ADE of ``ours`` averaged
  over the configured horizons. ``crowdgp reproduce``'s ``ours`` uses it.

Nothing in the fold study reads a frame of the test part. The ``paper`` protocol's scenarios lie
in the test part, so the folds score the ``full`` protocol's form only. ``--test``
(:func:`test_part`) then scores every variant once on the test part, both protocols, fitted on the
paper's training pedestrians, for the report's table; nothing is chosen from it.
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
from crowdgp.analysis.evaluate import PROTOCOLS, concat_rows, evaluate
from crowdgp.analysis.goal_accuracy import goal_accuracy
from crowdgp.analysis.model_selection import heldout_pair_log_density
from crowdgp.analysis.table import error_rows, per_prediction
from crowdgp.atomic import write_text
from crowdgp.config import Config
from crowdgp.errors import CrowdGPError
from crowdgp.inference.ours_predictor import FROZEN_METHOD, PAPER_METHOD, OursPredictor
from crowdgp.inference.training import fit_pedestrians, train
from crowdgp.models.features import all_grids, train_split
from crowdgp.provenance import stamp
from crowdgp.scene import Scene

#: one choice at a time from the default, and the mean x stop-rule pairs (config overrides)
VARIANTS: dict[str, dict] = {
    "untuned (type-II ML mean, lengthscales >= 0.01, latest heading)": {},
    "mean fixed at the training mean": {"mean_function": "fixed"},
    "mean zero": {"mean_function": "zero"},
    "weak prior (MAP of every hyperparameter)": {"prior": "weak"},
    "stop rule: whole-track displacement": {"goal_stop_rule": "displacement"},
    "stop rule: standing pedestrians excluded": {"goal_stop_rule": "exclude"},
    "fixed mean + displacement": {"mean_function": "fixed", "goal_stop_rule": "displacement"},
    "fixed mean + standing excluded": {"mean_function": "fixed", "goal_stop_rule": "exclude"},
    "lengthscales >= 0.1": {"lengthscale_bounds": (0.1, 1e3)},
    "lengthscales >= 0.3": {"lengthscale_bounds": (0.3, 1e3)},
    "lengthscales >= 1": {"lengthscale_bounds": (1.0, 1e3)},
    "lengthscales >= 0.3 + fixed mean": {"lengthscale_bounds": (0.3, 1e3), "mean_function": "fixed"},
    "lengthscales >= 0.3 + displacement": {"lengthscale_bounds": (0.3, 1e3), "goal_stop_rule": "displacement"},
}
#: the default variant (every comparison's reference)
DEFAULT = next(iter(VARIANTS))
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
        pair_log_density: held-out log predictive density, nats per pair (mean over the folds;
            ``None`` on the test part).
        peds_per_goal: ``(k, G)`` training pedestrians per goal in each fold's fit.
        seconds: wall time.
    """

    name: str
    overrides: dict
    rows: dict
    goal_accuracy: list[float]
    pair_log_density: float | None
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
            rows, _ = evaluate_frames(scene, OursPredictor(fit, config, grid_mode=mode, name=method), config, frames)
            parts.append(_scored(rows, fold.held))
        acc = goal_accuracy(fit, scene, fold.held, cfg, grids=grids)
        w = acc.valid.sum(axis=0)
        correct += np.nan_to_num(acc.accuracy) * w
        counted += w
        density.append(heldout_pair_log_density(fit, scene, fold.held, cfg, grids))
    accuracy = (correct / np.maximum(counted, 1)).tolist()
    return VariantResult(name, overrides, concat_rows(parts), accuracy, float(np.mean(density)), peds,
                         time.perf_counter() - t0)


def _row(variant, protocol, quantity, metric, horizon, value, low=float("nan"), high=float("nan")) -> dict:
    return {"variant": variant, "protocol": protocol, "quantity": quantity, "metric": metric,
            "horizon": int(horizon), "value": float(value), "ci_low": float(low), "ci_high": float(high)}


#: the label of a variant's ``ours`` minus the default's
VERSUS = f"{PAPER_METHOD} - default"


def variant_rows(result: VariantResult, config: Config, default: VariantResult | None = None) -> list[dict]:
    """CSV rows of one variant: ADE / FDE of both rollouts, the coupling penalty and (given the
    default's result) ``ours`` minus the default's ``ours``, with paired intervals (px)."""
    pp = per_prediction(result.rows)
    out = [_row(result.name, r.protocol, r.method, r.metric, r.horizon, r.value, r.ci_low, r.ci_high)
           for r in error_rows(pp, config) if r.units == "px"]
    out += [_row(result.name, protocol, PENALTY, metric, h, d, lo, hi) for (protocol, metric, h, units), (d, lo, hi)
            in sorted(paired_differences(pp, FROZEN_METHOD, PAPER_METHOD, config).items()) if units == "px"]
    if default is not None and default.name != result.name:
        out += [_row(result.name, protocol, VERSUS, metric, h, d, lo, hi)
                for (protocol, metric, h, units), (d, lo, hi) in sorted(_versus(result, default, config).items())
                if units == "px"]
    for k, acc in enumerate(result.goal_accuracy):
        out.append(_row(result.name, "", "goal accuracy", f"after {k + 1} steps", 0, acc))
    if result.pair_log_density is not None:
        out.append(_row(result.name, "", "held-out log density", "nats per pair", 0, result.pair_log_density))
    return out


def _versus(result: VariantResult, default: VariantResult, config: Config) -> dict:
    """Paired ``ours`` of ``result`` minus ``ours`` of ``default`` over the same predictions."""
    label = "variant"

    def ours(rows, name):
        keep = rows["method"] == PAPER_METHOD
        part = {k: v[keep] for k, v in rows.items()}
        part["method"] = np.full(int(keep.sum()), name, dtype=object)
        return part

    pp = per_prediction(concat_rows([ours(result.rows, label), ours(default.rows, DEFAULT)]))
    return paired_differences(pp, label, DEFAULT, config)


def fold_choice(rows: Sequence[dict], config: Config) -> tuple[str, dict[str, float]]:
    """The variant whose ``ours`` has the lowest fold ADE averaged over ``config.horizons``, and
    that average (px) of every variant."""
    score: dict[str, list[float]] = {}
    for r in rows:
        if r["quantity"] == PAPER_METHOD and r["metric"] == "ade" and r["horizon"] in config.horizons:
            score.setdefault(r["variant"], []).append(r["value"])
    means = {v: float(np.mean(x)) for v, x in score.items() if len(x) == len(config.horizons)}
    if not means:
        raise CrowdGPError("no variant has the ADE of every horizon")
    return min(means, key=means.get), means


COLUMNS = ("variant", "protocol", "quantity", "metric", "horizon", "value", "ci_low", "ci_high")
_TEXT = ("variant", "protocol", "quantity", "metric")


def rows_csv(rows: list[dict]) -> str:
    lines = [",".join(COLUMNS)]
    for r in rows:
        lines.append(",".join(f'"{r[c]}"' if c in _TEXT else
                              (repr(float(r[c])) if c != "horizon" else str(r[c])) for c in COLUMNS))
    return "\n".join(lines) + "\n"


def _index(rows: Sequence[dict]) -> dict:
    """``{(variant, protocol, quantity, metric, horizon): row}``."""
    return {(r["variant"], r["protocol"], r["quantity"], r["metric"], r["horizon"]): r for r in rows}


def _cells(rows: Sequence[dict]):
    idx = _index(rows)

    def cell(key, digits=2):
        r = idx.get(key)
        if r is None:
            return "-"
        if np.isnan(r["ci_low"]):
            return f"{r['value']:.{digits}f}"
        return f"{r['value']:.{digits}f} [{r['ci_low']:.{digits}f}, {r['ci_high']:.{digits}f}]"

    return cell


def _variant_table(rows, names, protocol: str, config: Config, extra=(), metric: str = "ade",
                   every_fde: bool = False) -> list[str]:
    """One line per variant: ``ours``'s ``metric`` at every H (and, with ``every_fde`` false for
    ADE, its FDE at the longest), ``ours`` minus the default's there, the coupling penalty at
    H = 2 and the longest, then ``extra`` columns."""
    cell, hs, hmax = _cells(rows), config.horizons, config.max_horizon
    short = min(hs, key=lambda h: abs(h - 2))
    name = metric.upper()
    fde = [] if metric == "fde" or every_fde else [f"FDE H={hmax}"]
    head = (["variant"] + [f"{name} H={h}" for h in hs] + fde
            + [f"{name} H={hmax} - default", f"penalty {name} H={short}", f"penalty {name} H={hmax}"]
            + [label for label, _ in extra])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for v in names:
        cells = [v] + [cell((v, protocol, PAPER_METHOD, metric, h)) for h in hs]
        cells += [cell((v, protocol, PAPER_METHOD, "fde", hmax))] if fde else []
        cells += [cell((v, protocol, VERSUS, metric, hmax)), cell((v, protocol, PENALTY, metric, short)),
                  cell((v, protocol, PENALTY, metric, hmax))]
        cells += [cell((v,) + key, 3) for _, key in extra]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


_LEGEND = ("ADE / FDE of `ours` (the paper's joint rollout, mean grids) in px, mean [95% pedestrian-bootstrap "
           "interval]; `- default`: the variant's `ours` minus the default's over the same predictions (paired "
           "interval); penalty: the coupling penalty `ours_frozen - ours` of the same fit (paired interval; "
           "negative: coupling hurts).")


def markdown(rows: list[dict], results: Sequence[VariantResult], config: Config, folds: Sequence[Fold],
             stride: int, choice: tuple[str, dict[str, float]]) -> str:
    """The fold report: the variant table, the choice it makes (:func:`fold_choice` of ``rows``),
    the pedestrians per goal."""
    chosen, means = choice
    extra = (("goal acc. (5 steps)", ("", "goal accuracy", "after 5 steps", 0)),
             ("log density", ("", "held-out log density", "nats per pair", 0)))
    lines = ["# The paper's open choices on the training folds", "",
             f"{len(folds)} time folds of the frames before the test part, rollouts every {stride} frames "
             f"(S = {config.num_samples}), every agent present predicted jointly (the `full` protocol's form), "
             "the held-out training pedestrians scored, pooled over the folds. " + _LEGEND +
             " Goal accuracy after 5 observed steps and the held-out log density (nats per pair) are the "
             "one-step criteria of the existing model selection. `crowdgp sensitivity`.", ""]
    lines += _variant_table(rows, [r.name for r in results], "full", config, extra)
    ranked = sorted(means, key=means.get)
    lines += ["", f"**Choice**: the lowest fold ADE of `ours` averaged over H = "
              f"{', '.join(map(str, config.horizons))}: **{chosen}** ({means[chosen]:.2f} px; "
              + "; ".join(f"{v} {means[v]:.2f}" for v in ranked[1:4]) + f"; default {means.get(DEFAULT, float('nan')):.2f}).",
              "", "Training pedestrians per goal in each fold's fit:", ""]
    lines += [f"- {res.name}: " + "; ".join("/".join(map(str, p)) for p in res.peds_per_goal)
              for res in results]
    return "\n".join(lines) + "\n"


def test_markdown(rows: list[dict], names: Sequence[str], config: Config, chosen: str | None) -> str:
    """The test-part report: one table per protocol; nothing is chosen from it."""
    lines = ["# The paper's open choices on the test part", "",
             f"Every variant fitted on the first {config.num_train} pedestrians and scored once on the test "
             f"part (S = {config.num_samples}), as `crowdgp reproduce` scores `ours`. " + _LEGEND +
             " `paper`: the means are means of scenario means, pedestrians resampled within scenarios. "
             "Goal accuracy: the test pedestrians' true goals under the variant's own stop rule, after 5 "
             "observed steps. Nothing is chosen here"
             + (f"; the training folds chose **{chosen}**." if chosen else "."), ""]
    extra = (("goal acc. (5 steps)", ("", "goal accuracy", "after 5 steps", 0)),)
    for protocol in PROTOCOLS:
        if not any(r["protocol"] == protocol for r in rows):
            continue
        lines += [f"## `{protocol}`, ADE", ""]
        lines += _variant_table(rows, names, protocol, config, extra, every_fde=True) + [""]
        lines += [f"## `{protocol}`, FDE", ""] + _variant_table(rows, names, protocol, config, metric="fde") + [""]
    lines += ["## What it shows", ""] + [f"- {w}" for w in findings_of_test_part(rows, names, config, chosen)] + [""]
    return "\n".join(lines)


def _sign(r: dict) -> str:
    if r["ci_high"] < 0:
        return "below"
    return "above" if r["ci_low"] > 0 else "across"


def findings_of_test_part(rows: Sequence[dict], names: Sequence[str], config: Config, chosen: str | None) -> list[str]:
    """Sentences computed from the test-part rows: how far ``ours``'s longest-horizon ADE moves
    with the choices, and how much of the coupling penalty survives each of them."""
    h = config.max_horizon
    idx = _index(rows)
    out = []
    for protocol in PROTOCOLS:
        ade = {v: idx[(v, protocol, PAPER_METHOD, "ade", h)] for v in names if (v, protocol, PAPER_METHOD, "ade", h) in idx}
        pen = {v: idx[(v, protocol, PENALTY, "ade", h)] for v in names if (v, protocol, PENALTY, "ade", h) in idx}
        if not ade:
            continue
        lo, hi = min(ade, key=lambda v: ade[v]["value"]), max(ade, key=lambda v: ade[v]["value"])
        text = (f"`{protocol}`, H = {h}: `ours`'s ADE ranges from {ade[lo]['value']:.2f} px ({lo}) to "
                f"{ade[hi]['value']:.2f} px ({hi}) over the {len(ade)} variants")
        if chosen in ade and DEFAULT in ade:
            vs = idx.get((chosen, protocol, VERSUS, "ade", h))
            text += (f"; the untuned form {ade[DEFAULT]['value']:.2f}, the folds' choice {ade[chosen]['value']:.2f}"
                     + (f" (paired {vs['value']:.2f} [{vs['ci_low']:.2f}, {vs['ci_high']:.2f}])" if vs else ""))
        out.append(text + ".")
        if pen:
            signs = [_sign(r) for r in pen.values()]
            text = (f"`{protocol}`, H = {h}: the coupling penalty `{PENALTY}`'s interval lies below zero (coupling "
                    f"hurts) in {signs.count('below')} of {len(pen)} variants, above zero (coupling helps) in "
                    f"{signs.count('above')}, across zero in {signs.count('across')}")
            for v, label in ((DEFAULT, "untuned"), (chosen, "the folds' choice")):
                if v in pen:
                    r = pen[v]
                    text += f"; {label} {r['value']:.2f} [{r['ci_low']:.2f}, {r['ci_high']:.2f}]"
            out.append(text + ".")
    return out


def _run_json(scene: Scene, config: Config, results, t0: float, **extra) -> str:
    run = stamp(config, scene.data_hash)
    run.update(scene=scene.source.name, variants={res.name: res.overrides for res in results},
               variant_seconds={res.name: round(res.seconds, 1) for res in results},
               total_seconds=round(time.perf_counter() - t0, 1), **extra)
    return json.dumps(run, indent=2, sort_keys=True, default=list) + "\n"


def _names(variants: Sequence[str] | None) -> list[str]:
    names = list(VARIANTS) if variants is None else list(variants)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise CrowdGPError(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    if DEFAULT not in names:  # every comparison is against the default
        names.insert(0, DEFAULT)
    return names


def _scored_all(results, config: Config) -> list[dict]:
    default = next(res for res in results if res.name == DEFAULT)
    return [r for res in results for r in variant_rows(res, config, default)]


def sensitivity(scene: Scene, config: Config, out_dir: str | Path, *, variants: Sequence[str] | None = None,
                k: int = 3, stride: int = 5, progress: bool = True) -> dict:
    """Run the fold study, write ``sensitivity.{csv,md}`` and ``run.json`` into ``out_dir``.
    The default variant always runs (every comparison is against it)."""
    names = _names(variants)
    t0 = time.perf_counter()
    folds = training_folds(scene, config, k)
    results = []
    for name in names:
        res = run_variant(scene, config, name, VARIANTS[name], folds, stride)
        results.append(res)
        if progress:
            print(f"[{len(results)}/{len(names)}] {name}: {res.seconds:.1f} s", flush=True)
    rows = _scored_all(results, config)
    chosen, means = fold_choice(rows, config)
    out = Path(out_dir)
    write_text(out / "sensitivity.csv", rows_csv(rows))
    write_text(out / "sensitivity.md", markdown(rows, results, config, folds, stride, (chosen, means)))
    text = _run_json(scene, config, results, t0, folds=[
        {"index": f.index, "first_frame": int(scene.frames[f.lo]), "last_frame": int(scene.frames[f.hi]),
         "pool": len(f.pool), "held": len(f.held)} for f in folds], frame_stride=stride,
        choice={"variant": chosen, "overrides": VARIANTS[chosen], "criterion": "lowest fold ADE of ours "
                "averaged over the horizons", "mean_ade_px": means})
    write_text(out / "run.json", text)
    return json.loads(text)


def run_test_variant(scene: Scene, config: Config, name: str, overrides: dict,
                     protocols: Sequence[str] = PROTOCOLS) -> VariantResult:
    """Fit one variant on the paper's training pedestrians and score ``ours`` and ``ours_frozen``
    on the test part (the predictions and keys of ``crowdgp reproduce``). Only the fit and the
    goal accuracy's true goals see the variant: the protocols (the scenarios, the robot's goal)
    and the predictor's options are ``config``'s, the same for every variant."""
    t0 = time.perf_counter()
    cfg = config.replace(**overrides)
    trained = train(scene, cfg)
    predictors = [OursPredictor(trained.fit, config, grid_mode=mode, name=m) for m, mode in ROLLOUTS.items()]
    ev = evaluate(scene, predictors, config, protocols=protocols, progress=False)
    acc = goal_accuracy(trained.fit, scene, scene.ped_ids[cfg.num_train:], cfg)
    return VariantResult(name, overrides, ev.rows, np.nan_to_num(acc.accuracy).tolist(), None,
                         [np.asarray(trained.goal_data.num_peds).tolist()], time.perf_counter() - t0)


def test_part(scene: Scene, config: Config, out_dir: str | Path, *, variants: Sequence[str] | None = None,
              protocols: Sequence[str] = PROTOCOLS, progress: bool = True) -> dict:
    """Score every variant once on the test part; write ``test.{csv,md}`` and ``test_run.json``
    into ``out_dir`` (the fold study's choice, if its ``run.json`` is there, is named)."""
    names = _names(variants)
    t0 = time.perf_counter()
    results = []
    for name in names:
        res = run_test_variant(scene, config, name, VARIANTS[name], protocols)
        results.append(res)
        if progress:
            print(f"[{len(results)}/{len(names)}] {name}: {res.seconds:.1f} s", flush=True)
    rows = _scored_all(results, config)
    out = Path(out_dir)
    folds_run = out / "run.json"
    chosen = json.loads(folds_run.read_text()).get("choice", {}).get("variant") if folds_run.exists() else None
    write_text(out / "test.csv", rows_csv(rows))
    write_text(out / "test.md", test_markdown(rows, names, config, chosen))
    text = _run_json(scene, config, results, t0, part="test", protocols=list(protocols),
                     peds_per_goal={res.name: res.peds_per_goal[0] for res in results})
    write_text(out / "test_run.json", text)
    return json.loads(text)
