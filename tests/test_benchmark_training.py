"""Fit time and errors against the number of training pedestrians (the study's form and
its leakage guarantee; never its timing values beyond finite and positive)."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
from crowdgp.analysis import benchmark
from crowdgp.analysis import benchmark_training as bt
from crowdgp.inference.baseline_predictors import ConstantVelocityPredictor

from crowdgp.config import quick_config

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIT_KEYS = {"size", "pedestrians", "training_pairs", "distinct_grids", "peds_per_goal", "pairs_s",
            "first_call_s", "timed_calls", "median_s", "min_s", "max_s", "log_marginal", "converged"}
ERROR_KEYS = {"fold", "size", "train_peds", "method", "metric", "horizon", "units", "value", "ci_low",
              "ci_high", "predictions"}
CONFIG = quick_config().replace(num_samples=8, bootstrap_samples=50)
STRIDE = 120


@pytest.fixture(scope="module")
def fit_study(eth_scene):
    # 10: no goal-2 pedestrian among ETH's first 10 (skipped, with the reason)
    return bt.fit_time_vs_training(eth_scene, CONFIG, (10, 30, 45), repeats=1, threads=1)


@pytest.fixture(scope="module")
def errors(eth_scene):
    return bt.error_vs_training(eth_scene, CONFIG, k=2, sizes=(40, 10_000), frame_stride=STRIDE, threads=1)


@pytest.mark.parametrize("k", [2, 3, 5])
def test_folds_never_train_a_pedestrian_seen_in_the_test_fold(eth_scene, k):
    """Property over every fold: the pool never touches the fold's frames (whole track outside),
    pool / straddlers / wholly-inside partition the pedestrians, and every truth scored in the fold
    is a position inside it of a pedestrian outside the pool."""
    scene = eth_scene
    folds = bt.time_folds(scene, k)
    assert folds[0].lo == 0 and folds[-1].hi == len(scene.frames) - 1
    assert all(b.lo == a.hi + 1 for a, b in itertools.pairwise(folds))
    for fold in folds:
        pool = [scene.ped_index(int(p)) for p in fold.train_pool]
        rows = np.flatnonzero(scene.present[:, pool].any(axis=1))
        assert not np.any((rows >= fold.lo) & (rows <= fold.hi))
        for col in pool:  # the whole track, first to last observation, lies outside the fold
            seen = np.flatnonzero(scene.present[:, col])
            assert seen[-1] < fold.lo or seen[0] > fold.hi
        assert set(fold.train_pool.tolist()).isdisjoint(fold.test_ids.tolist())
        assert set(fold.straddlers.tolist()) <= set(fold.test_ids.tolist())
        assert len(fold.train_pool) + len(fold.test_ids) == scene.num_peds
        assert list(fold.train_pool) == [p for p in scene.ped_ids if p in set(fold.train_pool.tolist())]
    fold = folds[-1]
    frames = bt.fold_frames(scene, fold, max(CONFIG.horizons), STRIDE)
    rows, _ = bt.evaluate_frames(scene, ConstantVelocityPredictor(), CONFIG, frames)
    assert len(rows["agent_id"]) and set(rows["agent_id"].tolist()).isdisjoint(fold.train_pool.tolist())
    last = rows["t0_frame"] + rows["step"] * scene.frames_per_step  # frame of each scored truth
    assert rows["t0_frame"].min() >= fold.first_frame and last.max() <= fold.last_frame


def test_fit_time_rows(fit_study):
    rows = fit_study.rows
    assert [r["size"] for r in rows] == ["30", "45"]
    assert [s["size"] for s in fit_study.skipped] == ["10"] and "goal 2" in fit_study.skipped[0]["reason"]
    for r in rows:
        assert FIT_KEYS <= set(r)
        for key in ("pairs_s", "first_call_s", "median_s", "min_s", "max_s"):
            assert math.isfinite(r[key]) and r[key] > 0, key
        assert r["timed_calls"] == 1 and r["min_s"] <= r["median_s"] <= r["max_s"]
        assert math.isfinite(r["log_marginal"]) and sum(r["peds_per_goal"]) <= r["pedestrians"]
    assert rows[0]["pedestrians"] < rows[1]["pedestrians"]
    assert rows[0]["training_pairs"] < rows[1]["training_pairs"]
    assert rows[0]["distinct_grids"] <= rows[1]["distinct_grids"]


@pytest.mark.slow
def test_error_rows(errors, eth_scene):
    assert errors.k == 2 and errors.horizons == bt.HORIZONS and len(errors.folds) == 2
    for r in errors.rows:
        assert ERROR_KEYS <= set(r) and math.isfinite(r["value"]) and r["predictions"] > 0
        assert r["ci_low"] <= r["value"] <= r["ci_high"]
    # constant velocity once per fold and pooled; ours per fitted (fold, size) and pooled
    cv = {(r["fold"], r["size"]) for r in errors.rows if r["method"] == "constant_velocity"}
    ours = {(r["fold"], r["size"]) for r in errors.rows if r["method"] == "ours"}
    assert cv == {(0, "-"), (1, "-"), ("pooled", "-")} and ours == {(0, "40"), (1, "40"), ("pooled", "40")}
    assert len(errors.rows) == 6 * 2 * len(bt.HORIZONS) * 2
    reasons = {(s["fold"], s["size"]): s["reason"] for s in errors.skipped}
    assert set(reasons) == {(0, "10000"), (1, "10000"), ("pooled", "10000")}
    assert [f["train_peds"] for f in errors.fits] == [40, 40]
    folds = bt.time_folds(eth_scene, 2)
    assert [f["straddlers"] for f in errors.folds] == [len(f.straddlers) for f in folds]
    assert [f["pool"] for f in errors.folds] == [len(f.train_pool) for f in folds]
    # pooled = the same statistic over the union of the folds' predictions
    for method, size in (("constant_velocity", "-"), ("ours", "40")):
        per = [r for r in errors.rows if r["method"] == method and r["size"] == size and r["metric"] == "ade"
               and r["horizon"] == 20 and r["units"] == "m"]
        pooled = next(r for r in per if r["fold"] == "pooled")
        folds_ = [r for r in per if r["fold"] != "pooled"]
        assert pooled["predictions"] == sum(r["predictions"] for r in folds_)
        assert pooled["value"] == pytest.approx(sum(r["value"] * r["predictions"] for r in folds_)
                                                / pooled["predictions"], rel=1e-12)


@pytest.mark.slow
def test_constant_velocity_matches_brute_force(errors, eth_scene):
    """The study's ADE of constant velocity in fold 1 at H = 5 (px) recomputed from the scene."""
    scene, h, hmax = eth_scene, 5, max(bt.HORIZONS)
    fold = bt.time_folds(scene, 2)[1]
    ades = []
    for fi in range(max(fold.lo, 1), fold.hi - hmax + 1, STRIDE):
        for col in range(scene.num_peds):
            if not (scene.present[fi, col] and scene.present[fi - 1, col]):
                continue
            z, v = scene.px[fi, col], scene.px[fi, col] - scene.px[fi - 1, col]
            errs = []
            for j in range(1, h + 1):
                f = fi + j
                if f >= len(scene.frames) or not scene.present[f, col] or \
                        scene.frames[f] != scene.frames[fi] + j * scene.frames_per_step:
                    break
                errs.append(float(np.linalg.norm(z + j * v - scene.px[f, col])))
            if errs:
                ades.append(np.mean(errs))
    row = next(r for r in errors.rows if r["fold"] == 1 and r["method"] == "constant_velocity"
               and r["metric"] == "ade" and r["horizon"] == h and r["units"] == "px")
    assert row["predictions"] == len(ades) and row["value"] == pytest.approx(np.mean(ades), rel=1e-12)


@pytest.mark.parametrize("sizes", [(1,), (0, 50), (50, 2.5), (True,), (), (50, -3)])
def test_bad_sizes_raise(eth_scene, sizes):
    with pytest.raises(ValueError, match="size"):
        bt.fit_time_vs_training(eth_scene, CONFIG, sizes, repeats=1)
    with pytest.raises(ValueError, match="size"):
        bt.error_vs_training(eth_scene, CONFIG, k=2, sizes=sizes)


@pytest.mark.parametrize("k", [1, 0, -2, 2.0, True])
def test_bad_k_raises(eth_scene, k):
    with pytest.raises(ValueError, match="k must be an integer >= 2"):
        bt.error_vs_training(eth_scene, CONFIG, k=k, sizes=(50,))
    with pytest.raises(ValueError, match="k must be"):
        bt.time_folds(eth_scene, k)


def test_bad_stride_repeats_and_too_many_folds(eth_scene):
    with pytest.raises(ValueError, match="frame_stride"):
        bt.error_vs_training(eth_scene, CONFIG, k=2, sizes=(50,), frame_stride=0)
    with pytest.raises(ValueError, match="repeats"):
        bt.fit_time_vs_training(eth_scene, CONFIG, (50,), repeats=0)
    with pytest.raises(ValueError, match="too short"):
        bt.error_vs_training(eth_scene, CONFIG, k=100, sizes=(50,))


@pytest.mark.slow
def test_outputs_and_benchmark_wiring(fit_study, errors, eth_scene, tmp_path, monkeypatch):
    """``run_benchmarks(training=True)``: the JSON keys, the CSVs, the figure and the two sections
    (the study itself replaced by the fixtures' results: it is tested above)."""
    calls = []

    def fake(scene, config, *, repeats, quick=False, threads=None, progress=False):
        calls.append((repeats, quick))
        return fit_study, errors

    monkeypatch.setattr(bt, "training_study", fake)
    report = benchmark.run_benchmarks(eth_scene, CONFIG, tmp_path, repeats=1, quick=True, benches=[],
                                      scaling=False, training=True)
    assert calls == [(1, True)] and report["results"] == []
    on_disk = json.loads((tmp_path / "benchmarks.json").read_text())
    assert on_disk["fit_time_scaling"]["rows"][0]["size"] == "30"
    assert on_disk["training_size_errors"]["k"] == 2 and len(on_disk["training_size_errors"]["rows"]) == 120
    md = (tmp_path / "benchmarks.md").read_text()
    assert "## MAP fit time against training pedestrians" in md and "(time folds)" in md
    assert bt.fit_time_sentence(fit_study) in md and bt.error_sentence(errors) in md
    assert "![training scaling](training_scaling.png)" in md
    assert (tmp_path / "training_scaling.png").read_bytes()[:8] == PNG_MAGIC
    head = (tmp_path / "fit_time_scaling.csv").read_text().splitlines()
    assert head[0].split(",")[:3] == ["size", "pedestrians", "training_pairs"] and len(head) == 3
    err = (tmp_path / "training_size_errors.csv").read_text().splitlines()
    assert err[0].startswith("fold,size,train_peds,method,metric,horizon,units,value") and len(err) == 121
    # the CLI flag reaches run_benchmarks
    from crowdgp.cli import build_parser

    assert build_parser().parse_args(["benchmark", "--training-scaling"]).training_scaling is True
    assert build_parser().parse_args(["benchmark"]).training_scaling is False
