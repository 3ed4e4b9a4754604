"""``crowdgp benchmark``: the report's form (never its numbers: timing decides no test)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from crowdgp.analysis import benchmark
from crowdgp.inference.features import crowd_features

from crowdgp.config import quick_config

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
KEYS = {"name", "crowdgp_median_s", "crowdgp_min_s", "crowdgp_max_s", "reference", "reference_median_s",
        "ratio", "target", "met"}


@pytest.mark.slow
def test_predict_bench_and_scaling_report(eth_scene, tmp_path):
    """The predict target on a real 11-agent crowd, a tiny scaling grid, and the files written."""
    cfg = quick_config().replace(full_frame_stride=50)
    report = benchmark.run_benchmarks(eth_scene, cfg, tmp_path, repeats=1, quick=True,
                                      benches=[benchmark._bench_predict],
                                      scaling_grid={"N": (2, 5), "H": (1, 3)})
    (r,) = report["results"]
    assert KEYS <= set(r) and r["name"] == "predict" and r["num_agents"] == 11
    assert 0 < r["crowdgp_min_s"] <= r["crowdgp_median_s"] <= r["crowdgp_max_s"]
    assert r["ratio"] == pytest.approx(r["reference_median_s"] / r["crowdgp_median_s"])
    assert r["compile_s"] > 0 and isinstance(r["met"], bool)
    assert 0 <= r["oracle_max_abs_px"] < 1e-8  # the timed program computes Algorithm 1
    rows = report["prediction_scaling"]
    assert [(x["factor"], x["value"]) for x in rows] == [("N", 2), ("N", 5), ("H", 1), ("H", 3)]
    assert [x["padded_agents"] for x in rows] == [4, 8, 16, 16]
    on_disk = json.loads((tmp_path / "benchmarks.json").read_text())
    assert on_disk["results"][0]["name"] == "predict" and len(on_disk["prediction_scaling"]) == 4
    md = (tmp_path / "benchmarks.md").read_text()
    assert "| predict |" in md and "Prediction time against N, S, H" in md
    assert (tmp_path / "prediction_scaling.png").read_bytes()[:8] == PNG_MAGIC
    assert (tmp_path / "prediction_scaling.csv").read_text().splitlines()[0].startswith("factor,value,N,S,H")
    # a later run that measures nothing (--only of other targets, --no-scaling) keeps both
    figure, table = (tmp_path / "prediction_scaling.png").read_bytes(), (tmp_path / "prediction_scaling.csv").read_text()
    again = benchmark.run_benchmarks(eth_scene, cfg, tmp_path, repeats=1, quick=True, benches=[], scaling=False)
    assert [dict(x, carried_over=True) for x in rows] == again["prediction_scaling"]
    assert again["results"] == [dict(r, carried_over=True)]
    assert (tmp_path / "prediction_scaling.png").read_bytes() == figure
    assert (tmp_path / "prediction_scaling.csv").read_text() == table
    md = (tmp_path / "benchmarks.md").read_text()
    assert "Not measured in this run (--no-scaling): carried over" in md and "| N | 5 |" in md


def test_synthetic_crowd_has_neighbours(eth_scene):
    crowd = benchmark.synthetic_crowd(eth_scene, 25)
    assert crowd.num_agents == 25 and crowd.history_px.shape == (25, 8, 2) and crowd.observed.all()
    feats = crowd_features(crowd, 4, 80.0)
    assert feats.current.shape[0] == 32
    assert np.count_nonzero(feats.grid_now[:25].sum(1)) >= 20  # most agents see someone


@pytest.mark.slow
def test_benchmark_quick_cli(eth_dir, tmp_path):
    """``crowdgp benchmark --quick`` end to end (MAP fit vs scikit-learn, predict, a quick reproduce
    in a fresh process, the scaling grid)."""
    from crowdgp.cli import main

    assert main(["benchmark", "--quick", "--data", str(eth_dir), "--out", str(tmp_path), "--repeats", "1",
                 "--set", "full_frame_stride=200"]) == 0
    report = json.loads((tmp_path / "benchmarks.json").read_text())
    names = [r["name"] for r in report["results"]]
    # quick: the crowd study stops at N = 50, so it judges no target
    assert names == ["map_fit", "nuts", "predict", "reproduce", "reproduce_cold"]
    assert [r["N"] for r in report["crowd_scaling"]] == [11, 50]
    assert all(r["same_samples_as_all_pairs"] for r in report["crowd_scaling"])
    nuts = report["results"][1]
    assert nuts["ratio"] > 0 and nuts["full_run"]["num_chains"] == 2 and nuts["met"] is False
    ess = nuts["ess_per_second"]  # judged on the full run's own GP against the dense short run
    assert ess["judged_on"].startswith("crowdgp's full run") and nuts["ratio"] == ess["full_run_ratio"]
    per_gp = (tmp_path / "nuts_per_gp.md").read_text()  # one row per GP of the full run
    assert per_gp.count("\n| ") == 1 + len(nuts["full_run"]["per_gp"]) == 1 + 2 * 4
    rep = report["results"][3]
    assert rep["reference"] is None and rep["peak_memory_mib"] > 0 and rep["met"] is False
    # quick: one run with an empty compilation cache, one rerun judged
    assert [r["compile_cache"] for r in rep["runs"]] == ["cold", "warm"]
    assert rep["crowdgp_median_s"] == rep["runs"][1]["wall_s"] and rep["cold_cache_s"] == rep["runs"][0]["wall_s"]


@pytest.mark.parametrize("walls, picked", [([5.0], 0), ([3.0, 1.0, 2.0], 2), ([4.0, 1.0, 3.0, 2.0], 3)])
def test_median_run_is_the_run_of_median_wall_time(walls, picked):
    from crowdgp.analysis.benchmark import median_run

    runs = [{"wall_s": w, "i": i} for i, w in enumerate(walls)]
    assert median_run(runs)["i"] == picked
    with pytest.raises(ValueError):
        median_run([])


@pytest.mark.parametrize("per_gp_axis, judged", [("x", 20.0), ("y", 4.0)])
def test_nuts_judged_ratio_uses_the_full_runs_gp(per_gp_axis, judged):
    """The judged ESS/s ratio: the short run's GP in the full run when it has per-GP times, else
    the two short runs' ratio (an old posterior file without ``gp_seconds``)."""
    from crowdgp.analysis.benchmark_nuts import judged_ess_ratio

    short = {"goal": 0, "axis": "x", "dense_ess_per_s": 0.5, "ess_per_s_ratio": 4.0}
    full = {"per_gp": [{"goal": 0, "axis": per_gp_axis, "ess_per_s": 10.0}]}
    out = judged_ess_ratio(full, short)
    assert out["judged_ratio"] == pytest.approx(judged)
    assert (out["full_run_ratio"] is None) == (per_gp_axis != "x")
    assert judged_ess_ratio({"per_gp": []}, short)["judged_ratio"] == 4.0


def test_benchmark_cli_smoke_one_target(eth_dir, tmp_path):
    """``crowdgp benchmark --quick --only predict --no-scaling``: the command, its files and keys."""
    from crowdgp.cli import main

    assert main(["benchmark", "--quick", "--data", str(eth_dir), "--out", str(tmp_path), "--repeats", "1",
                 "--only", "predict", "--no-scaling"]) == 0
    report = json.loads((tmp_path / "benchmarks.json").read_text())
    (r,) = report["results"]
    assert r["name"] == "predict" and r["reference_median_s"] > r["crowdgp_median_s"] > 0
    for key in ("crowdgp_median_s", "crowdgp_min_s", "crowdgp_max_s", "reference", "reference_median_s",
                "ratio", "target", "met"):
        assert key in r, key
    assert "| predict |" in (tmp_path / "benchmarks.md").read_text()


def test_only_carries_the_other_targets_of_the_file_it_updates():
    from crowdgp.analysis.benchmark import carried_results

    every = ("map_fit", "nuts", "predict", "predict_n100", "predict_n400", "reproduce", "reproduce_cold")
    old = {"quick": False, "results": [{"name": n, "met": False} for n in every[::-1]]}
    new = [{"name": "predict", "met": True}]
    out = carried_results(old, new, quick=False)
    assert [r["name"] for r in out] == list(every)
    assert out[2] == new[0] and "carried_over" not in out[2]
    assert all(r["carried_over"] for i, r in enumerate(out) if i != 2)
    assert carried_results(old, new, quick=True) == new  # a quick run never mixes with a full one
    assert carried_results(None, new, quick=False) == new


def test_no_scaling_carries_the_study_of_the_file_it_updates():
    from crowdgp.analysis.benchmark import carried_scaling

    old = {"quick": False, "prediction_scaling": [{"factor": "N", "value": 2}, {"factor": "H", "value": 1}]}
    assert carried_scaling(old, quick=False) == [dict(r, carried_over=True) for r in old["prediction_scaling"]]
    assert carried_scaling(old, quick=True) == [] and carried_scaling(None, quick=False) == []


# --- the dense-crowd study ------------------------------------------------------------------


@pytest.mark.parametrize("density", [1.0, 3.0])
def test_dense_crowds_move_like_two_opposing_flows_at_their_density(eth_scene, density):
    from crowdgp.analysis.benchmark_crowds import dense_crowd
    from crowdgp.geometry import pixel_to_world

    crowd = dense_crowd(eth_scene, 200, density)
    assert crowd.history_px.shape == (200, 8, 2) and crowd.observed.all()
    world = pixel_to_world(crowd.history_px, eth_scene.homography)
    vel = np.diff(world, axis=1).mean(axis=1) / eth_scene.seconds_per_step  # m/s
    speed = np.linalg.norm(vel, axis=1)
    assert 1.2 < np.median(speed) < 1.4
    east = vel[:, 0] > 0
    assert 0.35 < east.mean() < 0.65 and np.all(np.abs(vel[:, 1]) < 0.5 * speed)  # two flows along x
    now = world[:, -1]
    # people per m^2 inside the crowd's convex extent: the lattice's, within 20 %
    span = np.ptp(now, axis=0)
    assert abs(200 / np.prod(span + 1 / np.sqrt(density)) - density) < 0.2 * density
    with pytest.raises(ValueError, match="density"):
        dense_crowd(eth_scene, 10, 0.0)


def test_loglog_slope_and_the_targets_judged_on_the_slower_density():
    from crowdgp.analysis import benchmark_crowds as bc

    n = np.array([11, 25, 50, 100, 200, 400])
    assert bc.loglog_slope(n, 3e-5 * n**1.5) == pytest.approx(1.5)
    assert bc.loglog_slope(n, 1e-4 * n) == pytest.approx(1.0)
    assert bc.loglog_slope([11, 25, 50], [1, 2, 3]) is None  # one size from N = 50 on
    rows = [{"density_per_m2": d, "N": k, "median_s": t, "min_s": t, "max_s": t, "all_pairs_median_s": 2 * t,
             "same_samples_as_all_pairs": True, "peak_resident_mib": 100.0}
            for d, scale in ((1.0, 1e-4), (3.0, 2e-4)) for k in n for t in [scale * k]]
    results = bc.target_results(rows, benchmark._result)
    assert [r["name"] for r in results] == ["predict_n100", "predict_n400"]
    r100 = results[0]
    assert r100["density_per_m2"] == 3.0 and r100["crowdgp_median_s"] == pytest.approx(0.02)
    assert r100["met"] is False and r100["ratio"] == pytest.approx(2.0)
    assert bc.target_results([r for r in rows if r["N"] != 400], benchmark._result)[-1]["name"] == "predict_n100"
    assert set(bc.slopes(rows)) == {"1.0", "3.0"}


def test_peak_resident_sees_an_allocation():
    from crowdgp.analysis.benchmark_crowds import peak_resident

    with peak_resident() as before:
        pass
    with peak_resident(interval_s=0.001) as during:
        block = np.ones(64 * 2**20 // 8)  # 64 MiB, touched
        block[::512] += 1.0
        import time

        time.sleep(0.05)
        del block
    if before["peak_mib"] is None:
        pytest.skip("no /proc/self/statm here")
    assert during["peak_mib"] >= before["peak_mib"] + 32
