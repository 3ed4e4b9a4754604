"""Smoke tests of every ``crowdgp`` command, in-process through ``crowdgp.cli.main`` (one real
subprocess for the console script), with tiny configurations.

The interaction model is fitted for real (``--quick``: no restarts); fits are memoised per
(data, config) for this module, so ``fit``, ``predict`` without ``--model`` and ``reproduce``
(same ``--quick`` config) share one fit; ``reproduce``'s zero-mean fit (its goal-inference
report) is the second and last real fit.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import xarray as xr
from crowdgp.analysis.evaluate import read_predictions
from crowdgp.analysis.samples import table_from_outputs
from crowdgp.analysis.table import TABLE_COLUMNS, read_table_csv, table_csv, table_from_file
from crowdgp.inference import training

from crowdgp.cli import main
from crowdgp.config import Config, quick_config
from crowdgp.inference.model_file import load_model
from crowdgp.inference.ours_predictor import ours_config

FRAME, ROBOT, ROBOT_GOAL = 4325, 75, 1
SUBCOMMANDS = [["data"], ["data", "fetch"], ["data", "info"], ["fit"], ["predict"], ["reproduce"]]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: the one tiny configuration of every command here (so that they share one memoised fit)
TINY = ["--quick", "--set", "full_frame_stride=200"]
TINY_CONFIG = quick_config().replace(full_frame_stride=200)


@pytest.fixture(scope="module", autouse=True)
def fit_calls():
    """Memoise ``training.train`` by (data hash, config); returns the list of real fits made."""
    real_train = training.train
    cache, calls = {}, []

    def memo_train(scene, config):
        key = (scene.data_hash, config)
        if key not in cache:
            calls.append(config)
            cache[key] = real_train(scene, config)
        return cache[key]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(training, "train", memo_train)
        yield calls


def run_cli(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cli")


@pytest.fixture(scope="module")
def fitted(eth_dir, work):
    """``crowdgp fit --quick``: (return code, stdout, model path, reports folder)."""
    model, reports = work / "tmp" / "model.nc", work / "tmp" / "rep"
    rc, out, err = run_cli(["fit", "--data", eth_dir, "--out", model, "--reports", reports, "--no-profile", *TINY])
    assert rc == 0, err
    return rc, out, model, reports


# --- help -----------------------------------------------------------------------------------------


def test_console_script_help():
    exe = shutil.which("crowdgp", path=str(Path(sys.executable).parent)) or shutil.which("crowdgp")
    if exe is None:
        pytest.skip("the crowdgp console script is not installed")
    res = subprocess.run([exe, "--help"], check=False, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("usage: crowdgp")
    for name in ("data", "fit", "predict", "reproduce"):
        assert name in res.stdout


@pytest.mark.parametrize("words", SUBCOMMANDS, ids=" ".join)
def test_subcommand_help(words, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*words, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: crowdgp {' '.join(words)}")
    expected = {"fetch": "--url", "info": "--data", "fit": "--reports", "predict": "--robot-goal",
                "reproduce": "--methods", "data": "fetch"}[words[-1]]
    assert expected in out


def test_no_subcommand_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main([])
    assert exc.value.code == 2
    assert "usage: crowdgp" in capsys.readouterr().err


# --- data ---------------------------------------------------------------------------------------


def test_data_info(eth_dir, eth_scene):
    rc, out, err = run_cli(["data", "info", "--data", eth_dir])
    assert rc == 0, err
    assert f"pedestrians: {eth_scene.num_peds}" in out
    assert f"data sha256: {eth_scene.data_hash}" in out
    assert "training: first 50 pedestrians" in out


def test_data_fetch_from_a_closed_port_fails_cleanly(work):
    with socket.socket() as s:  # a port nothing listens on: bound, then released
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dest = work / "tmp" / "d"
    rc, _out, err = run_cli(["data", "fetch", "--url", f"http://127.0.0.1:{port}/x.tgz", "--dest", dest, "--quiet"])
    assert rc == 2
    assert err.startswith("crowdgp: error:") and f"127.0.0.1:{port}" in err and "Traceback" not in err
    assert not dest.exists()
    assert not [p for p in dest.parent.iterdir() if p.name.startswith(".d.fetch")]


# --- fit ------------------------------------------------------------------------------------------


def test_fit_prints_the_table_and_writes_model_and_figures(fitted, eth_scene):
    _rc, out, model, reports = fitted
    lines = out.splitlines()
    header = next(i for i, line in enumerate(lines) if line.split()[:3] == ["goal", "axis", "peds"])
    assert lines[header].split() == ["goal", "axis", "peds", "pairs", "grids", "sigma_f", "sigma_n", "mean",
                                     "logML", "ok"]
    rows = [line.split() for line in lines[header + 2: header + 2 + 2 * eth_scene.num_goals]]
    assert [(r[0], r[1]) for r in rows] == [(str(g), a) for g in range(eth_scene.num_goals) for a in ("x", "y")]
    # the fitted constant means against the data's, every GP a row (inference/mean_check.py)
    check = next(i for i, line in enumerate(lines) if line.startswith("fitted constant means"))
    assert lines[check + 1].split() == ["goal", "axis", "peds", "fitted", "data", "mean", "se", "z"]
    check_rows = [line.split() for line in lines[check + 3: check + 3 + 2 * eth_scene.num_goals]]
    assert [(r[0], r[1]) for r in check_rows] == [(r[0], r[1]) for r in rows]
    assert f"model written to {model}" in out
    loaded = load_model(model)
    assert loaded.data_hash == eth_scene.data_hash
    assert loaded.config == ours_config(TINY_CONFIG)  # `ours`'s fit: its own bounds and goal rule
    assert loaded.config.lengthscale_bounds == TINY_CONFIG.ours_lengthscale_bounds
    assert loaded.fit.hyper.sigma_f.shape == (eth_scene.num_goals, 2)
    assert loaded.fit.hyper.lengthscale.shape == (eth_scene.num_goals, 2, 16)
    for name in ("lengthscales.png", "training_tracks.png"):
        assert (reports / name).read_bytes()[:8] == PNG_MAGIC
    report = (reports / "fit_report.txt").read_text()
    assert "fitted constant means" in report and lines[header] in report
    assert not (reports / "mean_profile.png").exists()  # --no-profile


# --- predict ------------------------------------------------------------------------------------


def predict_args(eth_dir, out, *extra):
    return ["predict", "--data", eth_dir, "--frame", FRAME, "--horizon", 5, "--robot", ROBOT,
            "--robot-goal", ROBOT_GOAL, "--samples", 8, "--out", out, *extra]


def test_predict_with_model(fitted, eth_dir, eth_scene, work):
    model = fitted[2]
    out_nc = work / "tmp" / "p.nc"
    rc, out, err = run_cli(predict_args(eth_dir, out_nc, "--model", model))
    assert rc == 0, err
    assert out_nc.is_file() and out_nc.with_suffix(".png").read_bytes()[:8] == PNG_MAGIC
    with xr.open_dataset(out_nc, engine="h5netcdf") as ds:
        assert ds["samples_px"].dims == ("sample", "step", "agent", "xy")
        assert ds.sizes["sample"] == 8 and ds.sizes["step"] == 5 and ds.sizes["xy"] == 2
        assert ds["goal_posterior"].dims == ("agent", "goal") and ds.sizes["goal"] == eth_scene.num_goals
        assert ds.attrs["robot_id"] == ROBOT and ds.attrs["prediction_frame"] == FRAME
        n = ds.sizes["agent"]
    assert f"frame {FRAME}: {n} agents, H = 5, S = 8" in out
    assert f"  {ROBOT:>4}: 0.000 1.000 0.000 0.000 robot" in out
    assert "no --model given" not in out


def test_predict_without_model_fits_first(fitted, fit_calls, eth_dir, work):
    before = len(fit_calls)
    out_nc = work / "tmp" / "p_nomodel.nc"
    rc, out, err = run_cli(predict_args(eth_dir, out_nc, *TINY))
    assert rc == 0, err
    assert out.splitlines()[0] == "no --model given: fitting the interaction model first ..."
    assert "fitted in" in out and out_nc.is_file()
    assert len(fit_calls) == before  # the same config as `fit --quick`: the memoised fit


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (["--frame", 4326], "frame 4326 is not annotated"),
        (["--robot", 9999], "robot 9999 is not observed at frame 4325"),
        (["--robot-goal", 9], "robot goal 9 is not one of the 4 destinations"),
        (["--horizon", 0], "--horizon must be >= 1"),
    ],
    ids=["bad-frame", "unknown-robot", "bad-robot-goal", "bad-horizon"],
)
def test_predict_user_errors_exit_2(fitted, eth_dir, work, change, message):
    args = predict_args(eth_dir, work / "tmp" / "bad.nc", "--model", fitted[2])
    i = args.index(change[0])
    args[i + 1] = change[1]
    rc, _out, err = run_cli(args)
    assert rc == 2
    assert err.startswith("crowdgp: error:") and message in err, err
    assert "Traceback" not in err
    assert not (work / "tmp" / "bad.nc").exists()


def test_predict_robot_goal_without_robot_exit_2(fitted, eth_dir, work):
    args = ["predict", "--data", eth_dir, "--model", fitted[2], "--frame", FRAME, "--robot-goal", 1,
            "--out", work / "tmp" / "bad.nc"]
    rc, _, err = run_cli(args)
    assert rc == 2 and "--robot-goal needs --robot" in err


def test_predict_with_a_damaged_model_file_exit_2(eth_dir, work):
    bad = work / "tmp" / "broken.nc"
    bad.parent.mkdir(parents=True, exist_ok=True)
    bad.write_bytes(b"not a netCDF file")
    rc, _, err = run_cli(["predict", "--data", eth_dir, "--model", bad, "--frame", FRAME,
                          "--out", work / "tmp" / "bad.nc"])
    assert rc == 2 and "not a readable netCDF model file" in err and "Traceback" not in err


# --- reproduce ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def reproduced(fitted, eth_dir, work):
    out_dir = work / "tmp" / "r"
    # two worker processes here, one process in the kill/resume test: their outputs must be identical
    rc, out, err = run_cli(["reproduce", *TINY, "--data", eth_dir, "--out", out_dir,
                            "--methods", "ours", "constant_velocity", "--no-progress", "--jobs", "2"])
    assert rc == 0, err
    return out_dir, out


def test_reproduce_writes_every_file(reproduced, fit_calls, eth_scene):
    out_dir, out = reproduced
    for name in ("table.csv", "table.md", "predictions.csv.gz", "scenarios.csv", "run.json", "model.nc",
                 "samples.nc", "reliability.png"):
        assert (out_dir / name).is_file(), name
    header = (out_dir / "table.csv").read_text().splitlines()[0]
    assert header.split(",") == ["protocol", "method", "metric", "horizon", "units", "value", "ci_low",
                                 "ci_high", "paper_value"]
    assert tuple(header.split(",")) == TABLE_COLUMNS
    table = read_table_csv(out_dir / "table.csv")
    # the methods asked for, plus the true paths' collision rate for reference
    assert {r.method for r in table} == {"ours", "constant_velocity", "ground_truth"}
    assert {r.metric for r in table if r.method == "ground_truth"} == {"collision_rate"}
    assert {r.metric for r in table if r.method == "ours"} >= {"ade", "fde", "collision_rate"}
    assert {r.protocol for r in table} == {"paper", "full"}
    assert {r.horizon for r in table} >= {1, 2, 5}
    run = json.loads((out_dir / "run.json").read_text())
    for key in ("config", "data_sha256", "code_version", "stage_seconds"):
        assert key in run, key
    assert run["data_sha256"] == eth_scene.data_hash
    assert Config.from_dict(run["config"]) == TINY_CONFIG
    assert {"fit", "evaluate ours", "evaluate constant_velocity", "table", "sample metrics ours",
            "evaluate (all methods, wall)"} <= set(run["stage_seconds"])
    assert run["jobs"] == 2
    # compile time per stage, the method stages' from their worker processes
    assert {"fit", "evaluate ours", "evaluate constant_velocity"} <= set(run["stage_compile"])
    ours = run["stage_compile"]["evaluate ours"]
    assert ours["programs"] >= 1 and ours["compile_s"] >= ours["cache_load_s"] >= 0
    assert run["stage_compile"]["evaluate constant_velocity"]["programs"] < ours["programs"]
    for key in ("seeds", "packages", "reused_stages", "sample_predictions"):
        assert key in run, key
    # figures named relative to the folder, so run.json stays true when it is moved or committed
    assert run["figures"] and all((out_dir / f).is_file() and "/" not in f for f in run["figures"])
    # the sample-based rows (NLL, minADE, coverage, ...) for the sampling method only
    sample_metrics = {"nll", "min_ade_20", "min_fde_20", "coverage_50", "coverage_90", "energy", "goal_accuracy"}
    assert {r.metric for r in table if r.method == "ours"} >= sample_metrics
    assert not {r.metric for r in table if r.method == "constant_velocity"} & sample_metrics
    assert "ours" in (out_dir / "table.md").read_text()
    # two real fits in this module: the --quick constant-mean model (shared) and the zero-mean one
    assert [c.mean_function for c in fit_calls] == ["constant", "zero"]
    assert f"table: {out_dir / 'table.md'}" in out


def test_reproduced_table_recomputes_from_predictions(reproduced):
    out_dir, _ = reproduced
    config = Config.from_dict(json.loads((out_dir / "run.json").read_text())["config"])
    recomputed = table_from_outputs(out_dir, config)
    assert table_csv(recomputed) == (out_dir / "table.csv").read_text()
    point_rows = [r for r in recomputed if r.metric in ("ade", "fde", "collision_rate")]
    assert table_csv(table_from_file(out_dir / "predictions.csv.gz", config)) == table_csv(point_rows)


def _reproduce_on_dask(eth_dir, out_dir, methods):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=":0", protocol="tcp") as cluster:
        rc, _, err = run_cli(["reproduce", *TINY, "--data", eth_dir, "--out", out_dir, "--methods", *methods,
                              "--no-progress", "--scheduler", cluster.scheduler_address])
    assert rc == 0, err
    run = json.loads((out_dir / "run.json").read_text())
    assert run["executor"] == "dask" and run["scheduler"].startswith("tcp://127.0.0.1:")


@pytest.mark.slow
def test_reproduce_on_a_dask_cluster_gives_the_same_bytes(eth_dir, work):
    """``--scheduler``: the methods are evaluated on a Dask cluster's workers (here two processes
    on 127.0.0.1); the outputs are byte-identical to this process's, and ``run.json`` names the
    executor."""
    methods = ["constant_velocity", "social_force"]
    _reproduce_on_dask(eth_dir, work / "tmp" / "dask-small", methods)
    rc, _, err = run_cli(["reproduce", *TINY, "--data", eth_dir, "--out", work / "tmp" / "local-small",
                          "--methods", *methods, "--no-progress", "--jobs", "1"])
    assert rc == 0, err
    for name in ("table.csv", "predictions.csv.gz", "scenarios.csv"):
        assert (work / "tmp" / "dask-small" / name).read_bytes() == (work / "tmp" / "local-small" / name).read_bytes()
    assert json.loads((work / "tmp" / "local-small" / "run.json").read_text())["executor"] == "process"


@pytest.mark.slow
def test_reproduce_of_a_fitted_method_on_a_dask_cluster_gives_the_same_bytes(reproduced, eth_dir, work):
    """The same with ``ours``, whose workers read ``model.nc`` from the shared folder, against the
    local pool's run."""
    first_dir, _ = reproduced
    out_dir = work / "tmp" / "dask"
    _reproduce_on_dask(eth_dir, out_dir, ["ours", "constant_velocity"])
    for name in ("table.csv", "predictions.csv.gz", "samples.nc", "scenarios.csv"):
        assert (out_dir / name).read_bytes() == (first_dir / name).read_bytes(), name


# --- faults mid-run, resume, byte-identical reruns -----------------------------------------------


def test_killed_reproduce_leaves_whole_files_and_resumes_byte_identical(reproduced, eth_dir, work):
    """Kill a ``reproduce`` subprocess once its fit is done; the files on disk are whole; re-running
    reuses the fit, completes, and gives byte-identical ``table.csv``, ``predictions.csv.gz`` and
    ``samples.nc`` to the uninterrupted run (same command and seed; that run used two worker
    processes, this one evaluates in its own process)."""
    import os
    import signal
    import time

    first_dir, _ = reproduced
    out_dir = work / "tmp" / "killed"
    argv = ["reproduce", *TINY, "--data", eth_dir, "--out", out_dir, "--methods", "ours", "constant_velocity",
            "--no-progress", "--jobs", "1"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "crowdgp.cli", *map(str, argv)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    manifest = out_dir / ".stages" / "fit.json"
    deadline = time.monotonic() + 600
    while not manifest.is_file() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert proc.poll() is None, f"reproduce ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    proc.stderr.close()
    # whole files only: the model loads, nothing after the fit exists, no half-written table
    load_model(out_dir / "model.nc")
    assert not (out_dir / "table.csv").exists() and not (out_dir / "run.json").exists()

    rc, _, err = run_cli(argv)
    assert rc == 0, err
    run = json.loads((out_dir / "run.json").read_text())
    assert "fit" in run["reused_stages"] and "fit" not in run["stage_seconds"]
    for name in ("table.csv", "predictions.csv.gz", "samples.nc", "scenarios.csv"):
        assert (out_dir / name).read_bytes() == (first_dir / name).read_bytes(), name
    assert not list(out_dir.glob(".*.tmp*"))

    # unchanged inputs: every stage is reused and the outputs stay byte-identical
    rc, _, err = run_cli(argv)
    assert rc == 0, err
    run = json.loads((out_dir / "run.json").read_text())
    assert set(run["reused_stages"]) == {"fit", "evaluate_ours", "evaluate_constant_velocity"}
    for name in ("table.csv", "predictions.csv.gz", "samples.nc"):
        assert (out_dir / name).read_bytes() == (first_dir / name).read_bytes(), name


# --- reproduce --inference nuts: crowdgp's full-Bayes twin ----------------------------------------


def _reproduce_nuts(eth_dir, out_dir, methods, *settings):
    base = ["reproduce", *TINY, *settings, "--data", eth_dir, "--methods", *methods,
            "--inference", "nuts", "--no-progress", "--jobs", "1", "--protocols", "full"]
    rc, _, err = run_cli([*base, "--out", out_dir])
    assert rc == 0, err
    return base


@pytest.mark.slow
def test_reproduce_nuts_evaluates_crowdgp_nuts(eth_dir, work):
    """``--inference nuts`` with ``crowdgp`` (and not ``ours``) samples only the motion prior's
    posterior (one chain of 15 + 15 here) and evaluates ``crowdgp_nuts`` beside ``crowdgp`` with
    sample-based rows."""
    from crowdgp.inference.motion_gp.prior_nuts import load_motion_posterior

    out_dir = work / "tmp" / "rn-small"
    _reproduce_nuts(eth_dir, out_dir, ["crowdgp", "constant_velocity"], "--set", "full_frame_stride=400",
                    "--set", "nuts_chains=1", "--set", "nuts_warmup=15", "--set", "nuts_draws=15")
    tree = load_motion_posterior(out_dir / "motion_posterior.nc")
    assert tree["posterior"].sizes["chain"] == 1 and tree["posterior"].sizes["draw"] == 15
    assert 0 < tree.attrs["likelihood_scale"] < 1  # the composite likelihood counts windows many times
    assert not (out_dir / "posterior.nc").exists()  # ours was not asked for: no ours_nuts
    assert "Likelihood power w" in (out_dir / "motion_posterior_summary.md").read_text()
    run = json.loads((out_dir / "run.json").read_text())
    assert run["methods"] == ["crowdgp", "constant_velocity", "crowdgp_nuts"]
    rows = {(r.method, r.metric) for r in read_table_csv(out_dir / "table.csv")}
    assert {("crowdgp_nuts", "ade"), ("crowdgp_nuts", "coverage_90"), ("crowdgp_nuts", "nll")} <= rows


@pytest.mark.slow
def test_reproduce_nuts_evaluates_the_recalibrated_twins_and_reads_its_posterior_back(eth_dir, work):
    """With ``crowdgp_cal`` too, ``crowdgp_nuts_cal`` joins; a second run that is given the
    motion posterior file predicts the same, and files of another scene or inference are refused."""
    from crowdgp.inference.motion_gp.prior_nuts import load_motion_posterior

    out_dir = work / "tmp" / "rn"
    base = _reproduce_nuts(eth_dir, out_dir, ["crowdgp", "crowdgp_cal", "constant_velocity"])
    tree = load_motion_posterior(out_dir / "motion_posterior.nc")
    assert tree["posterior"].sizes["chain"] == TINY_CONFIG.nuts_chains
    assert tree["posterior"].sizes["draw"] == TINY_CONFIG.nuts_draws
    assert 0 < tree.attrs["likelihood_scale"] < 1  # the composite likelihood counts windows many times
    assert not (out_dir / "posterior.nc").exists()  # ours was not asked for: no ours_nuts
    summary = (out_dir / "motion_posterior_summary.csv").read_text().splitlines()
    assert summary[0].split(",")[:3] == ["", "mean", "sd"] and any(r.startswith("pool,") for r in summary)
    assert "Likelihood power w" in (out_dir / "motion_posterior_summary.md").read_text()
    run = json.loads((out_dir / "run.json").read_text())
    assert run["methods"] == ["crowdgp", "crowdgp_cal", "constant_velocity", "crowdgp_nuts", "crowdgp_nuts_cal"]
    assert run["motion_nuts"]["divergences"] >= 0 and "nuts" not in run
    table = read_table_csv(out_dir / "table.csv")
    rows = {(r.method, r.metric) for r in table}
    assert {("crowdgp_nuts", "ade"), ("crowdgp_nuts", "coverage_90"), ("crowdgp_nuts", "nll")} <= rows
    assert {("crowdgp_nuts_cal", "coverage_90"), ("crowdgp_cal", "coverage_50")} <= rows
    pred = read_predictions(out_dir / "predictions.csv.gz")
    for m in ("crowdgp_cal", "crowdgp_nuts_cal"):
        assert (pred["method"] == m).any()
    assert "motion nuts" in run["stage_seconds"]

    # given the file, a run of the recalibrated methods alone predicts what the first run did
    again = work / "tmp" / "rn2"
    fewer = [a for a in base if a != "crowdgp"]
    rc, _, err = run_cli([*fewer, "--out", again, "--motion-posterior", out_dir / "motion_posterior.nc"])
    assert rc == 0, err
    assert (again / "motion_posterior.nc").read_bytes() == (out_dir / "motion_posterior.nc").read_bytes()
    first = {r for r in (out_dir / "table.csv").read_text().splitlines() if ",crowdgp_" in r and "_cal," in r}
    second = {r for r in (again / "table.csv").read_text().splitlines() if ",crowdgp_" in r and "_cal," in r}
    assert first and first == second
    rc, _, err = run_cli([*base[:-2], "--inference", "map", "--out", again,
                          "--motion-posterior", out_dir / "motion_posterior.nc"])
    assert rc == 2 and "needs inference='nuts'" in err
    other = tree.copy()
    other.attrs["data_sha256"] = "0" * 64
    other.to_netcdf(work / "tmp" / "other_scene.nc", engine="h5netcdf")
    rc, _, err = run_cli([*base, "--out", work / "tmp" / "rn3", "--motion-posterior",
                          work / "tmp" / "other_scene.nc"])
    assert rc == 2 and "other_scene.nc: sampled on data 000000000000" in err
