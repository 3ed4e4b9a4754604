"""MAP fit time and prediction errors against the number of training pedestrians.

Two studies, both part of ``crowdgp benchmark --training-scaling`` (not targets: no pass/fail).

:func:`fit_time_vs_training`
    All ``2G`` GPs fitted by MAP (:func:`~crowdgp.inference.map_fit.fit_map`, the run's config)
    on the first ``n`` pedestrians of the scene (first-appearance order, the paper's rule,
    :func:`~crowdgp.models.features.pairs_by_goal`), for each ``n`` of ``sizes`` (``None``: every
    pedestrian). The pairs are built once per size (``pairs_s``), then ``fit_map`` is timed: the
    first call (it compiles the size's padded shape) apart, then the median/min/max of up to
    ``repeats`` further calls.
:func:`error_vs_training`
    The video's frames are cut into ``k`` contiguous time folds of equal frame counts
    (:func:`time_folds`). With fold ``i`` as the test part, the training pool is every pedestrian
    whose whole track (first to last observation) lies outside fold ``i``'s frame range;
    pedestrians whose track straddles a boundary of fold ``i`` are dropped from training (and
    counted). ``ours`` (MAP) is trained on the first ``n`` pedestrians of the pool in time order
    and evaluated with constant velocity on fold ``i``'s frames like the ``full`` protocol (every
    agent observed at ``t0`` and ``t0 - 1`` with a future is predicted jointly and scored), at
    every ``frame_stride``-th frame whose whole ``max(horizons)``-step future lies inside the fold
    (:func:`fold_frames`). So no scored position is ever a training position or a cell of a
    training grid: training grids are built at frames outside the fold. ADE/FDE come from the
    project's own row pipeline (:func:`crowdgp.analysis.table.per_prediction`,
    :func:`~crowdgp.analysis.table.error_rows`: the pooled mean over (pedestrian, ``t0``) with a
    pedestrian-cluster bootstrap CI), per (fold, size) and pooled over the folds.

PRNG: the key of a prediction is :func:`~crowdgp.analysis.evaluate.prediction_key` of
``config.predict_seed``, the method, the ``full`` protocol and ``t0``: every training size of a
fold sees the same random numbers at a given ``t0`` (common random numbers across sizes).

Sizes that cannot be fitted are skipped and listed with the reason: larger than the pool, or a
goal without any training pedestrian among the first ``n`` (on ETH the first pedestrian heading
to destination 2 is the 24th, so ``n = 10`` has no goal-2 GP; see ``skipped`` in the results).
"""

from __future__ import annotations

import csv
import io
import math
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from crowdgp.atomic import atomic_path, write_text
from crowdgp.config import Config
from crowdgp.errors import CrowdGPWarning, DataError
from crowdgp.inference.predictors import baseline, paper_model
from crowdgp.scene import Scene

#: training sizes of the study (``None``: every pedestrian of the scene / of the fold's pool)
SIZES = (10, 50, 100, 200, None)
#: ``--quick``: the smallest sizes that give every ETH goal a training pedestrian in every fold of
#: k = 2 (the 24th pedestrian is the first heading to destination 2; the 35th in fold 0's pool)
SIZES_QUICK = (40, 80)
K_QUICK = 2
FRAME_STRIDE = 10
FRAME_STRIDE_QUICK = 80
#: the paper's horizons (Table I)
HORIZONS = (1, 2, 5, 10, 20)
#: further timed fit calls of one size stop once they have used this many seconds in all
MAX_SECONDS = 60.0


def size_label(size: int | None) -> str:
    """``"all"`` for ``None``, else the number."""
    return "all" if size is None else str(size)


def check_sizes(sizes: Sequence[int | None]) -> tuple[int | None, ...]:
    """The sizes as a tuple; each an integer >= 2 or ``None`` (every pedestrian).

    Raises:
        ValueError: no sizes, or a size that is not an integer >= 2 (a GP needs two pairs and the
            study a pedestrian more than one).
    """
    sizes = tuple(sizes)
    if not sizes:
        raise ValueError("sizes must name at least one training size")
    for n in sizes:
        if n is None:
            continue
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
            raise ValueError(f"training sizes must be integers >= 2 or None (all), got {n!r}")
    return tuple(None if n is None else int(n) for n in sizes)


def _check_int(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


# --- fit time -------------------------------------------------------------------------------------


class FitTimeStudy(NamedTuple):
    """Result of :func:`fit_time_vs_training` (JSON-ready).

    Attributes:
        rows: one dict per fitted size: ``size`` (label), ``pedestrians``, ``training_pairs`` and
            ``distinct_grids`` (sums over goals; distinct after collapsing each goal's grids),
            ``peds_per_goal`` (list), ``pairs_s`` (building the pairs, s), ``first_call_s``
            (``fit_map``'s first call, compiles), ``median_s``/``min_s``/``max_s`` over the
            ``timed_calls`` further calls (``None`` when there were none), ``log_marginal``
            (summed eq. 4 over the 2G GPs at the optimum), ``converged`` (L-BFGS-B reported success
            for the kept optimum of every GP).
        skipped: ``{"size", "reason"}`` of sizes that could not be fitted.
        repeats, max_seconds: the timing budget asked for. threads: ``fit_map``'s threads.
    """

    rows: list[dict]
    skipped: list[dict]
    repeats: int
    max_seconds: float | None
    threads: int


def fit_time_vs_training(
    scene: Scene,
    config: Config,
    sizes: Sequence[int | None] = SIZES,
    repeats: int = 3,
    *,
    max_seconds: float | None = None,
    threads: int | None = None,
    progress: bool = False,
) -> FitTimeStudy:
    """Time the MAP fit of all 2G GPs on the first ``n`` pedestrians, for each ``n`` of ``sizes``.

    Args:
        scene: the scene. config: the model options (restarts, bounds, mean function) timed.
        sizes: training sizes, integers >= 2 or ``None`` (every pedestrian).
        repeats: further calls after the first one (>= 1).
        max_seconds: stop the further calls of a size once they have used this many seconds in
            all; none at all when the first call alone took longer (then the median/min/max are
            ``None`` and the first call, compilation included, is the only time). ``None``: always
            ``repeats`` calls.
        threads: L-BFGS-B runs at once in ``fit_map`` (default: the CPU count).
        progress: print one line per size.

    Raises:
        ValueError: bad ``sizes`` or ``repeats``.
    """
    from crowdgp.inference.map_fit import fit_map, fit_threads
    from crowdgp.inference.training import check_fit, check_goal_data
    from crowdgp.models.features import pairs_by_goal

    sizes = check_sizes(sizes)
    repeats = _check_int("repeats", repeats, 1)
    rows, skipped = [], []
    for n in sizes:
        if n is not None and n > scene.num_peds:
            skipped.append({"size": size_label(n), "reason": f"the scene has only {scene.num_peds} pedestrians"})
            continue
        ids = scene.ped_ids if n is None else scene.ped_ids[:n]
        t0 = time.perf_counter()
        try:
            goal_data = pairs_by_goal(scene, config, ids)
        except DataError as exc:
            skipped.append({"size": size_label(n), "reason": exc.problem})
            continue
        pairs_s = time.perf_counter() - t0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CrowdGPWarning)  # a one-pedestrian goal: in peds_per_goal
            check_goal_data(goal_data, config, scene.source / "obsmat.txt")
        t0 = time.perf_counter()
        fit = fit_map(goal_data, config, threads=threads)
        first = time.perf_counter() - t0
        check_fit(fit)
        times: list[float] = []
        used = first  # before the first further call the budget test is on the first call
        while len(times) < repeats and (max_seconds is None or used <= max_seconds):
            t0 = time.perf_counter()
            fit = fit_map(goal_data, config, threads=threads)
            times.append(time.perf_counter() - t0)
            used = sum(times)
        rows.append({
            "size": size_label(n), "pedestrians": len(ids), "training_pairs": int(fit.num_pairs.sum()),
            "distinct_grids": int(fit.num_distinct.sum()), "peds_per_goal": fit.num_peds.tolist(),
            "pairs_s": pairs_s, "first_call_s": first, "timed_calls": len(times),
            "median_s": float(np.median(times)) if times else None,
            "min_s": float(np.min(times)) if times else None,
            "max_s": float(np.max(times)) if times else None,
            "log_marginal": float(np.sum(fit.log_marginal)), "converged": bool(np.all(fit.converged)),
        })
        if progress:
            r = rows[-1]
            print(f"fit time n={r['size']}: {r['pedestrians']} peds, {r['training_pairs']} pairs, "
                  f"{r['distinct_grids']} grids, first {first:.2f} s, {len(times)} more: {times}", flush=True)
    return FitTimeStudy(rows, skipped, repeats, max_seconds, fit_threads(threads))


def fit_seconds(row: dict) -> tuple[float, str]:
    """The fit time to compare sizes by: the median of the further calls, or the first call
    (compilation included) where there were none; and which one it is."""
    if row["median_s"] is not None:
        return row["median_s"], "median"
    return row["first_call_s"], "first call"


# --- time folds -----------------------------------------------------------------------------------


class TimeFold(NamedTuple):
    """One contiguous time fold of the video.

    Attributes:
        index: fold number ``0..k-1``.
        lo, hi: first and last frame index (inclusive) of the fold in ``scene.frames``.
        first_frame, last_frame: the same as video frame numbers.
        train_pool: ``(p,)`` ids whose whole track lies outside the fold, first-appearance order.
        test_ids: ``(t,)`` ids observed inside the fold (the only ones its frames can score).
        straddlers: ``(s,)`` ids observed inside the fold and outside it: in neither the pool nor
            wholly inside the fold (dropped from training).
    """

    index: int
    lo: int
    hi: int
    first_frame: int
    last_frame: int
    train_pool: NDArray[np.int64]
    test_ids: NDArray[np.int64]
    straddlers: NDArray[np.int64]


def time_folds(scene: Scene, k: int) -> list[TimeFold]:
    """Cut the frame indices ``0..F-1`` into ``k`` contiguous folds of (nearly) equal length.

    A pedestrian's track spans its first to its last observation (a gap in a track does not
    split it). Pool of fold ``i``: span entirely before or after the fold; test: observed inside;
    straddler: both.

    Raises:
        ValueError: ``k`` not an integer >= 2, or more folds than frames.
    """
    k = _check_int("k", k, 2)
    if k > len(scene.frames):
        raise ValueError(f"k={k} folds but the scene has only {len(scene.frames)} frames")
    obs = scene.present.any(axis=0)
    first = np.where(obs, np.argmax(scene.present, axis=0), len(scene.frames))
    last = np.where(obs, len(scene.frames) - 1 - np.argmax(scene.present[::-1], axis=0), -1)
    out = []
    for i, part in enumerate(np.array_split(np.arange(len(scene.frames)), k)):
        lo, hi = int(part[0]), int(part[-1])
        outside = (last < lo) | (first > hi)
        inside = scene.present[lo : hi + 1].any(axis=0)
        straddle = inside & ((first < lo) | (last > hi))
        out.append(TimeFold(i, lo, hi, int(scene.frames[lo]), int(scene.frames[hi]),
                            scene.ped_ids[outside & obs], scene.ped_ids[inside], scene.ped_ids[straddle]))
    return out


def fold_frames(scene: Scene, fold: TimeFold, max_horizon: int, stride: int) -> NDArray[np.int64]:
    """Prediction frame indices of a fold: every ``stride``-th index from the fold's start
    (at least 1) up to ``fold.hi - max_horizon`` (the whole future inside the fold), kept where
    someone is observed there and the step before and has a future (as ``full_frames``)."""
    from crowdgp.analysis.evaluate import predictable_frames

    return predictable_frames(scene, range(max(fold.lo, 1), fold.hi - max_horizon + 1, stride))


def evaluate_frames(scene: Scene, predictor, config: Config, frame_indices: Sequence[int]):
    """``(rows, scored pairs)`` of the ``full`` protocol at the given frame indices
    (:func:`crowdgp.analysis.evaluate.evaluate_full` on other frames: the same crowd, keys,
    horizons, truth and rows)."""
    from crowdgp.analysis.evaluate import evaluate_full

    return evaluate_full(scene, predictor, config, progress=False, frame_indices=frame_indices)


# --- errors against training size ---------------------------------------------------------------


class TrainingErrors(NamedTuple):
    """Result of :func:`error_vs_training` (JSON-ready).

    Attributes:
        folds: per fold ``index``, frame indices ``lo``/``hi``, ``first_frame``/``last_frame``,
            ``pool`` (training pool size), ``test_peds``, ``straddlers`` (count) and
            ``straddler_ids``, ``prediction_frames``, ``scored`` ((agent, t0) pairs).
        fits: per (fold, size) fitted: ``fold``, ``size``, ``train_peds``, ``training_pairs``,
            ``distinct_grids``, ``peds_per_goal``, ``fit_s`` (one call, may compile),
            ``log_marginal``, ``warnings``.
        rows: error rows: ``fold`` (an index or ``"pooled"``), ``size`` (``"-"`` for constant
            velocity), ``train_peds`` (pooled: the mean over folds), ``method``, ``metric``
            (``ade``/``fde``), ``horizon``, ``units`` (``px``/``m``), ``value``, ``ci_low``,
            ``ci_high`` (95%, pedestrians resampled), ``predictions``.
        skipped: ``{"fold", "size", "reason"}``, and ``{"fold": "pooled", ...}`` for sizes not
            fitted in every fold (never pooled: their test set would differ).
        k, frame_stride, horizons, threads: the settings.
    """

    folds: list[dict]
    fits: list[dict]
    rows: list[dict]
    skipped: list[dict]
    k: int
    frame_stride: int
    horizons: tuple[int, ...]
    threads: int


def _error_rows(rows, config: Config, fold, size: str, train_peds) -> list[dict]:
    from crowdgp.analysis.table import error_rows, per_prediction

    pp = per_prediction(rows)
    out = []
    for r in error_rows(pp, config):
        n = int(np.sum((pp.method == r.method) & (pp.units == r.units) & (pp.horizon == r.horizon)))
        out.append({"fold": fold, "size": size, "train_peds": train_peds, "method": r.method,
                    "metric": r.metric, "horizon": int(r.horizon), "units": r.units, "value": float(r.value),
                    "ci_low": float(r.ci_low), "ci_high": float(r.ci_high), "predictions": n})
    return out


def error_vs_training(
    scene: Scene,
    config: Config,
    k: int = 3,
    sizes: Sequence[int | None] = SIZES,
    frame_stride: int = FRAME_STRIDE,
    *,
    horizons: Sequence[int] = HORIZONS,
    threads: int | None = None,
    progress: bool = False,
) -> TrainingErrors:
    """ADE/FDE of ``ours`` (MAP) against the number of training pedestrians, by time folds.

    Args:
        scene: the scene. config: model and prediction options (``horizons`` replaced).
        k: number of time folds (>= 2). sizes: training sizes (integers >= 2, ``None``: the whole
            pool). frame_stride: every ``frame_stride``-th frame of a fold is a prediction frame.
        horizons: the horizons scored. threads: ``fit_map``'s threads (default: the CPU count).
        progress: print one line per fit.

    Raises:
        ValueError: bad ``k``, ``sizes`` or ``frame_stride``, or folds too short for the longest
            horizon.
    """
    from crowdgp.analysis.evaluate import concat_rows
    from crowdgp.inference.baseline_predictors import ConstantVelocityPredictor
    from crowdgp.inference.map_fit import fit_threads
    from crowdgp.inference.ours_predictor import OursPredictor
    from crowdgp.inference.training import fit_pedestrians

    sizes = check_sizes(sizes)
    frame_stride = _check_int("frame_stride", frame_stride, 1)
    config = config.replace(horizons=tuple(int(h) for h in horizons))
    folds = time_folds(scene, k)
    short = [f.index for f in folds if f.hi - f.lo < config.max_horizon + 1]
    if short:
        raise ValueError(f"k={k}: folds {short} have fewer than {config.max_horizon + 2} frames, too short "
                         f"for H = {config.max_horizon}; use fewer folds")
    fold_info, fits, rows, skipped = [], [], [], []
    by_size: dict[str, list] = {size_label(n): [] for n in sizes}
    cv_rows = []
    for fold in folds:
        frames = fold_frames(scene, fold, config.max_horizon, frame_stride)
        cv, scored = evaluate_frames(scene, ConstantVelocityPredictor(), config, frames)
        cv_rows.append(cv)
        rows += _error_rows(cv, config, fold.index, "-", None)
        fold_info.append({"index": fold.index, "lo": fold.lo, "hi": fold.hi, "first_frame": fold.first_frame,
                          "last_frame": fold.last_frame, "pool": len(fold.train_pool),
                          "test_peds": len(fold.test_ids), "straddlers": len(fold.straddlers),
                          "straddler_ids": fold.straddlers.tolist(), "prediction_frames": len(frames),
                          "scored": scored})
        for n in sizes:
            label = size_label(n)
            if n is not None and n > len(fold.train_pool):
                skipped.append({"fold": fold.index, "size": label,
                                "reason": f"the training pool of fold {fold.index} has only {len(fold.train_pool)} pedestrians"})
                continue
            ids = fold.train_pool if n is None else fold.train_pool[:n]
            t0 = time.perf_counter()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", CrowdGPWarning)
                try:
                    fit, _ = fit_pedestrians(scene, config, ids, threads=threads)
                except DataError as exc:
                    skipped.append({"fold": fold.index, "size": label, "reason": exc.problem})
                    continue
            fit_s = time.perf_counter() - t0
            fits.append({"fold": fold.index, "size": label, "train_peds": len(ids),
                         "training_pairs": int(fit.num_pairs.sum()), "distinct_grids": int(fit.num_distinct.sum()),
                         "peds_per_goal": fit.num_peds.tolist(), "fit_s": fit_s,
                         "log_marginal": float(np.sum(fit.log_marginal)),
                         "warnings": [str(w.message) for w in caught if issubclass(w.category, CrowdGPWarning)]})
            ours, _ = evaluate_frames(scene, OursPredictor(fit, config), config, frames)
            by_size[label].append((fold.index, len(ids), ours))
            rows += _error_rows(ours, config, fold.index, label, len(ids))
            if progress:
                print(f"fold {fold.index} n={label}: {len(ids)} peds, fit {fit_s:.1f} s, "
                      f"{len(frames)} frames, {scored} scored", flush=True)
    rows += _error_rows(concat_rows(cv_rows), config, "pooled", "-", None)
    for label, parts in by_size.items():
        if len(parts) < len(folds):
            missing = sorted(set(range(len(folds))) - {p[0] for p in parts})
            skipped.append({"fold": "pooled", "size": label,
                            "reason": f"not fitted in fold(s) {missing}: not pooled (another test set)"})
            continue
        mean_peds = float(np.mean([p[1] for p in parts]))
        rows += _error_rows(concat_rows([p[2] for p in parts]), config, "pooled", label, mean_peds)
    return TrainingErrors(fold_info, fits, rows, skipped, len(folds), frame_stride, config.horizons,
                          fit_threads(threads))


# --- outputs --------------------------------------------------------------------------------------


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, (list, tuple)):
        return ";".join(str(v) for v in value)
    if isinstance(value, float):
        return repr(value)
    return str(value)


def rows_csv(rows: list[dict]) -> str:
    """CSV text of dict rows (columns of the first row; lists joined by ``;``, ``None`` empty)."""
    if not rows:
        return ""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    keys = list(rows[0])
    writer.writerow(keys)
    for r in rows:
        writer.writerow([_cell(r.get(k)) for k in keys])
    return buf.getvalue()


def _lookup(errors: TrainingErrors, fold, size: str, method: str, metric: str, horizon: int,
            units: str) -> dict | None:
    for r in errors.rows:
        if (r["fold"], r["size"], r["method"], r["metric"], r["horizon"], r["units"]) == (
                fold, size, method, metric, horizon, units):
            return r
    return None


def _pooled_sizes(errors: TrainingErrors) -> list[str]:
    return list(dict.fromkeys(r["size"] for r in errors.rows if r["fold"] == "pooled" and r["method"] == paper_model()))


def _log_axes(ax, ticks, *, log_y: bool) -> None:
    import matplotlib.ticker

    ax.set_xscale("log")
    if log_y:
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    if ticks:
        ax.set_xticks(list(ticks))
        ax.set_xticklabels([f"{t:.0f}" for t in ticks])
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())


def plot_training_scaling(fit_study: FitTimeStudy, errors: TrainingErrors, path: str | Path) -> Path:
    """Two panels: fit seconds against pedestrians (median with min-max, first call apart); pooled
    ADE of ``ours`` at H = 5 and 20 against training pedestrians (mean over folds), constant
    velocity as a dashed horizontal line of the same colour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, (ax_t, ax_e) = plt.subplots(1, 2, figsize=(9.5, 3.6))
    rows = fit_study.rows
    x = [r["pedestrians"] for r in rows]
    timed = [r for r in rows if r["median_s"] is not None]
    if timed:
        ax_t.errorbar([r["pedestrians"] for r in timed], [r["median_s"] for r in timed],
                      yerr=[[r["median_s"] - r["min_s"] for r in timed], [r["max_s"] - r["median_s"] for r in timed]],
                      marker="o", capsize=3, label="median [min, max] after the first call")
    ax_t.plot(x, [r["first_call_s"] for r in rows], "s--", alpha=0.6, label="first call (compiles)")
    for r in rows:
        ax_t.annotate(f"{r['distinct_grids']} grids", (r["pedestrians"], fit_seconds(r)[0]), fontsize=7,
                      textcoords="offset points", xytext=(4, -10))
    _log_axes(ax_t, x, log_y=True)
    ax_t.set_xlabel("training pedestrians")
    ax_t.set_ylabel("MAP fit of all 2G GPs, s")
    ax_t.grid(True, which="both", alpha=0.3)
    ax_t.legend(fontsize=7)
    sizes = _pooled_sizes(errors)
    for h, colour in ((5, "C0"), (20, "C3")):
        pts = [(_lookup(errors, "pooled", s, paper_model(), "ade", h, "px")) for s in sizes]
        pts = [p for p in pts if p is not None]
        if pts:
            ax_e.errorbar([p["train_peds"] for p in pts], [p["value"] for p in pts],
                          yerr=[[p["value"] - p["ci_low"] for p in pts], [p["ci_high"] - p["value"] for p in pts]],
                          marker="o", capsize=3, color=colour, label=f"ours, H = {h}")
        cv = _lookup(errors, "pooled", "-", baseline(), "ade", h, "px")
        if cv is not None:
            ax_e.axhline(cv["value"], color=colour, ls="--", lw=1, label=f"constant velocity, H = {h}")
    pooled_x = {r["train_peds"] for r in errors.rows if r["fold"] == "pooled" and r["method"] == paper_model()}
    _log_axes(ax_e, sorted(pooled_x), log_y=False)
    ax_e.set_xlabel("training pedestrians (mean over folds)")
    ax_e.set_ylabel("ADE, px (pooled over folds, 95% CI)")
    ax_e.grid(True, which="both", alpha=0.3)
    ax_e.legend(fontsize=7)
    fig.suptitle(f"Training-set size: fit time (whole scene) and errors ({errors.k} time folds)")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def fit_time_sentence(fit_study: FitTimeStudy) -> str:
    """What the fit times show, from the numbers: growth between the smallest and largest size."""
    rows = sorted(fit_study.rows, key=lambda r: r["pedestrians"])
    if len(rows) < 2:
        return "Fewer than two sizes were fitted: no trend to state."
    (a, how_a), (b, how_b) = fit_seconds(rows[0]), fit_seconds(rows[-1])
    lo, hi = rows[0], rows[-1]
    slope = math.log(b / a) / math.log(hi["pedestrians"] / lo["pedestrians"])
    grid_slope = math.log(b / a) / math.log(hi["distinct_grids"] / lo["distinct_grids"])
    how = "" if how_a == how_b == "median" else f" ({how_a} at {lo['pedestrians']}, {how_b} at {hi['pedestrians']})"
    return (f"The MAP fit grew from {a:.3g} s with {lo['pedestrians']} training pedestrians to {b:.3g} s with "
            f"{hi['pedestrians']}{how}: {b / a:.3g}x for {hi['pedestrians'] / lo['pedestrians']:.1f}x the "
            f"pedestrians (about n^{slope:.1f}), or about (distinct grids)^{grid_slope:.1f} as the distinct grids "
            f"went from {lo['distinct_grids']} to {hi['distinct_grids']}.")


def error_sentence(errors: TrainingErrors, units: str = "px") -> str:
    """What the pooled errors show at the longest horizon: smallest vs largest size, the CIs,
    and constant velocity."""
    h = max(errors.horizons)
    sizes = _pooled_sizes(errors)
    pts = [r for r in (_lookup(errors, "pooled", s, paper_model(), "ade", h, units) for s in sizes) if r is not None]
    cv = _lookup(errors, "pooled", "-", baseline(), "ade", h, units)
    if not pts or cv is None:
        return "No training size was fitted in every fold: nothing pooled to compare."
    pts = sorted(pts, key=lambda r: r["train_peds"])
    lo, hi = pts[0], pts[-1]
    overlap = lo["ci_low"] <= hi["ci_high"] and hi["ci_low"] <= lo["ci_high"]
    best = min(pts, key=lambda r: r["value"])
    below = [r["size"] for r in pts if r["value"] < cv["value"]]
    if len(below) == len(pts):
        vs_cv = f"below constant velocity's {cv['value']:.2f} {units} at every size"
    elif not below:
        vs_cv = f"above constant velocity's {cv['value']:.2f} {units} at every size"
    else:
        vs_cv = f"below constant velocity's {cv['value']:.2f} {units} only at size(s) {', '.join(below)}"
    return (f"Pooled over the {errors.k} time folds, ours' ADE at H = {h} went from {lo['value']:.2f} {units} "
            f"with {lo['size']} training pedestrians to {hi['value']:.2f} {units} with {hi['size']} "
            f"(mean {hi['train_peds']:.0f} pedestrians; {hi['value'] - lo['value']:+.2f} {units}, 95% CIs "
            f"{'overlapping' if overlap else 'not overlapping'}), lowest at size {best['size']} "
            f"({best['value']:.2f} {units}), and was {vs_cv}.")


def _fmt(v, digits: int = 3) -> str:
    return "–" if v is None else f"{v:.{digits}g}"


def training_markdown(fit_study: FitTimeStudy, errors: TrainingErrors,
                      figure: str = "training_scaling.png") -> list[str]:
    """Markdown lines: the fit-time table, the folds, pooled and per-fold error tables, the
    figure and one computed sentence per study."""
    lines = ["## MAP fit time against training pedestrians", "",
             "All 2G GPs fitted by MAP on the first n pedestrians of the scene (the paper's rule); the pairs "
             f"built once per size, then `fit_map` timed: the first call (compiles the padded shape) apart, "
             f"then up to {fit_study.repeats} further calls, {fit_study.threads} thread(s)"
             + ("" if fit_study.max_seconds is None else f" (stopped after {fit_study.max_seconds:g} s of further calls; "
                "none where the first call alone took longer)") + ".", "",
             ("| n | pedestrians | pairs | distinct grids | peds per goal | first call s | median s [min, max] "
              "| timed calls | sum log ML |"), "|---|---|---|---|---|---|---|---|---|"]
    for r in fit_study.rows:
        med = "–" if r["median_s"] is None else f"{r['median_s']:.3g} [{r['min_s']:.3g}, {r['max_s']:.3g}]"
        lines.append(f"| {r['size']} | {r['pedestrians']} | {r['training_pairs']} | {r['distinct_grids']} | "
                     f"{'/'.join(map(str, r['peds_per_goal']))} | {r['first_call_s']:.3g} | {med} | {r['timed_calls']} | "
                     f"{r['log_marginal']:.1f} |")
    for s in fit_study.skipped:
        lines.append(f"\n- n = {s['size']} not fitted: {s['reason']}")
    lines += ["", fit_time_sentence(fit_study), "",
              "## Prediction error against training pedestrians (time folds)", "",
              (f"The frames cut into k = {errors.k} contiguous folds; with fold i as the test part, the training pool "
              "is every pedestrian whose whole track lies outside fold i (straddlers of its boundaries dropped). "
              "`ours` (MAP) trained on the first n of the pool in time order; both methods predict every agent "
              "observed at t0 and t0-1 (jointly), at every "
              f"{errors.frame_stride}-th frame of the fold whose whole H = {max(errors.horizons)} future lies in the fold. "
              "Pooled: the mean over every (pedestrian, t0) prediction of all folds, 95% CI with pedestrians "
              "resampled; a size is pooled only when it was fitted in every fold."), "",
              "| fold | frames | pool | test peds | straddlers (dropped) | prediction frames | scored (agent, t0) |",
              "|---|---|---|---|---|---|---|"]
    for f in errors.folds:
        lines.append(f"| {f['index']} | {f['first_frame']}..{f['last_frame']} | {f['pool']} | {f['test_peds']} | "
                     f"{f['straddlers']} | {f['prediction_frames']} | {f['scored']} |")
    lines += ["", "Fits per fold (one call each, compilation included where a shape is new):", "",
              "| fold | n | train peds | pairs | distinct grids | peds per goal | fit s | sum log ML |",
              "|---|---|---|---|---|---|---|---|"]
    for f in errors.fits:
        lines.append(f"| {f['fold']} | {f['size']} | {f['train_peds']} | {f['training_pairs']} | {f['distinct_grids']} | "
                     f"{'/'.join(map(str, f['peds_per_goal']))} | {f['fit_s']:.3g} | {f['log_marginal']:.1f} |")
    hs = errors.horizons
    for units, digits in (("px", 2), ("m", 3)):
        lines += ["", f"Pooled over folds, {units} (ADE | FDE per H):", "",
                  "| method | n | mean train peds | " + " | ".join(f"ADE {h}" for h in hs) + " | "
                  + " | ".join(f"FDE {h}" for h in hs) + " |", "|" + "---|" * (3 + 2 * len(hs))]
        for method, sizes in ((baseline(), ["-"]), (paper_model(), _pooled_sizes(errors))):
            for s in sizes:
                cells = []
                peds = "–"
                for metric in ("ade", "fde"):
                    for h in hs:
                        r = _lookup(errors, "pooled", s, method, metric, h, units)
                        cells.append("–" if r is None else f"{r['value']:.{digits}f}")
                        if r is not None and r["train_peds"] is not None:
                            peds = f"{r['train_peds']:.0f}"
                lines.append(f"| {method} | {s} | {peds} | " + " | ".join(cells) + " |")
    h_show = [h for h in (5, 20) if h in hs] or [max(hs)]
    lines += ["", "Per fold, px, with 95% CIs:", "",
              "| fold | method | n | train peds | " + " | ".join(f"ADE {h}" for h in h_show) + " | "
              + " | ".join(f"FDE {h}" for h in h_show) + " |", "|" + "---|" * (4 + 2 * len(h_show))]
    for f in errors.folds:
        sizes = ["-"] + list(dict.fromkeys(r["size"] for r in errors.rows if r["fold"] == f["index"] and r["method"] == paper_model()))
        for s in sizes:
            method = baseline() if s == "-" else paper_model()
            cells, peds = [], "–"
            for metric in ("ade", "fde"):
                for h in h_show:
                    r = _lookup(errors, f["index"], s, method, metric, h, "px")
                    cells.append("–" if r is None else f"{r['value']:.2f} [{r['ci_low']:.2f}, {r['ci_high']:.2f}]")
                    if r is not None and r["train_peds"] is not None:
                        peds = str(r["train_peds"])
            lines.append(f"| {f['index']} | {method} | {s} | {peds} | " + " | ".join(cells) + " |")
    for s in errors.skipped:
        lines.append(f"\n- fold {s['fold']}, n = {s['size']}: {s['reason']}")
    lines += ["", error_sentence(errors), "", f"![training scaling]({figure})"]
    return lines


def write_training_outputs(out_dir: str | Path, fit_study: FitTimeStudy, errors: TrainingErrors) -> dict[str, Path]:
    """``fit_time_scaling.csv``, ``training_size_errors.csv`` and ``training_scaling.png`` in
    ``out_dir`` (atomically); returns their paths by name."""
    out_dir = Path(out_dir)
    paths = {"fit_time": out_dir / "fit_time_scaling.csv", "errors": out_dir / "training_size_errors.csv",
             "figure": out_dir / "training_scaling.png"}
    write_text(paths["fit_time"], rows_csv(fit_study.rows))
    write_text(paths["errors"], rows_csv(errors.rows))
    plot_training_scaling(fit_study, errors, paths["figure"])
    return paths


def training_study(scene: Scene, config: Config, *, repeats: int, quick: bool = False,
                   threads: int | None = None, progress: bool = False) -> tuple[FitTimeStudy, TrainingErrors]:
    """Both studies with the benchmark's settings: :data:`SIZES`, k = 3, :data:`FRAME_STRIDE`,
    further fit calls capped at :data:`MAX_SECONDS`; ``quick``: :data:`SIZES_QUICK`,
    :data:`K_QUICK`, :data:`FRAME_STRIDE_QUICK`."""
    sizes = SIZES_QUICK if quick else SIZES
    fit_study = fit_time_vs_training(scene, config, sizes, repeats, max_seconds=MAX_SECONDS, threads=threads,
                                     progress=progress)
    errors = error_vs_training(scene, config, K_QUICK if quick else 3, sizes,
                               FRAME_STRIDE_QUICK if quick else FRAME_STRIDE, threads=threads, progress=progress)
    return fit_study, errors
