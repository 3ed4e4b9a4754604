"""``crowdgp fit/predict --method crowdgp``, crowdgp's model file, ``crowdgp ablation``, and that
a command writes nothing outside its output, in-process through ``crowdgp.cli.main``.

crowdgp's model is fitted for real once in this module (``--quick``; the fit is memoised per
(data, config), so ``predict --method crowdgp`` without ``--model`` reuses it), the paper's model
once (``fit --out DIR/model.nc`` in an empty working directory).
"""

from __future__ import annotations

import contextlib
import csv
import io
from pathlib import Path

import jax
import numpy as np
import pytest
import xarray as xr

from crowdgp import commands
from crowdgp.cli import figure_paths, main
from crowdgp.config import Config, quick_config
from crowdgp.inference.motion_gp.model_file import KIND, load_motion_gp, save_motion_gp
from crowdgp.models.motion_gp.options import MotionGPOptions
from crowdgp.models.motion_gp.prior import MotionParams

FRAME, ROBOT, ROBOT_GOAL = 4325, 75, 1
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
QUICK = quick_config()


def run_cli(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def files_under(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module", autouse=True)
def crowdgp_fits():
    """Memoise :func:`crowdgp.commands.fit_crowdgp` by (data hash, config); the predictors fitted."""
    real = commands.fit_crowdgp
    cache: dict = {}

    def memo(scene, config):
        key = (scene.data_hash, config)
        if key not in cache:
            cache[key] = real(scene, config)
        return cache[key]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(commands, "fit_crowdgp", memo)
        yield cache


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cli_motion_gp")


@pytest.fixture(scope="module")
def cg_model(eth_dir, eth_scene, work, crowdgp_fits):
    """``crowdgp fit --method crowdgp --quick`` run in an empty working directory:
    (stdout, model path, the fitted predictor, files in the working directory)."""
    cwd = work / "cwd_crowdgp"
    cwd.mkdir()
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        rc, out, err = run_cli(["fit", "--method", "crowdgp", "--quick", "--data", eth_dir,
                                "--out", "models/cg.nc"])
    assert rc == 0, err
    return out, cwd / "models" / "cg.nc", crowdgp_fits[(eth_scene.data_hash, QUICK)], files_under(cwd)


@pytest.fixture(scope="module")
def ours_model(eth_dir, work):
    """``crowdgp fit --out DIR/model.nc --quick`` (the paper's model) in an empty working directory."""
    cwd = work / "cwd_ours"
    cwd.mkdir()
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        rc, out, err = run_cli(["fit", "--quick", "--data", eth_dir, "--out", "DIR/model.nc"])
    assert rc == 0, err
    return out, cwd, files_under(cwd)


# --- help and argument wiring (fast) -------------------------------------------------------------


@pytest.mark.parametrize(("words", "expected"), [(["fit"], "--method"), (["predict"], "--method"),
                                                 (["ablation"], "--variants")], ids=["fit", "predict", "ablation"])
def test_help(words, expected, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*words, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: crowdgp {' '.join(words)}") and expected in out


def test_figure_paths_are_beside_the_output_unless_a_folder_is_named():
    beside = figure_paths("runs/a/model.nc", None)
    assert beside["lengthscales"] == Path("runs/a/model_lengthscales.png")
    assert beside["training_tracks"] == Path("runs/a/model_training_tracks.png")
    nuts = figure_paths("runs/a/posterior.nc", None)
    assert nuts["diagnostics"] == Path("runs/a/posterior_diagnostics")
    assert nuts["prior_check"] == Path("runs/a/posterior_diagnostics/prior_check.png")
    named = figure_paths("model.nc", "figs")
    assert named["lengthscales"] == Path("figs/lengthscales.png")
    assert named["prior_check"] == Path("figs/diagnostics/prior_check.png")


@pytest.mark.parametrize(("extra", "message"), [
    (["--inference", "nuts"], "--inference nuts is for --method ours"),
    (["--mean-function", "zero"], "--mean-function is an option of --method ours"),
    (["--prior", "weak"], "--prior is an option of --method ours"),
    (["--reports", "figs"], "--reports is for --method ours"),
], ids=["nuts", "mean-function", "prior", "reports"])
def test_fit_crowdgp_refuses_options_of_ours(eth_dir, work, extra, message):
    out = work / "refused.nc"
    rc, _, err = run_cli(["fit", "--method", "crowdgp", "--quick", "--data", eth_dir, "--out", out, *extra])
    assert rc == 2 and message in err and "Traceback" not in err
    assert not out.exists()


@pytest.fixture
def ablation_calls(monkeypatch):
    """Replace the ablation's writers by recorders: ``[(what, scene, config, kwargs)]``."""
    from crowdgp.analysis import ablation as ab

    calls = []

    def fold(scene, config, out_dir, **kw):
        calls.append(("fold", scene, config, dict(kw, out=Path(out_dir))))
        return [Path(out_dir) / "x.csv"]

    def final(scene, config, out_dir):
        calls.append(("final", scene, config, {"out": Path(out_dir)}))
        return [Path(out_dir) / "final_test.csv"]

    def paired(run_dir, methods, out_dir, stem):
        calls.append(("paired", None, None, {"run": Path(run_dir), "methods": methods, "stem": stem}))
        return [Path(out_dir) / f"{stem}.csv"]

    monkeypatch.setattr(ab, "write_fold_ablation", fold)
    monkeypatch.setattr(ab, "write_final_test", final)
    monkeypatch.setattr(ab, "write_paired_from", paired)
    return calls


def test_ablation_arguments_reach_the_library(eth_dir, eth_scene, work, ablation_calls):
    from crowdgp.analysis import ablation as ab

    # defaults: what `python -m crowdgp.analysis.ablation SCENE` used (S = 32, 300 bootstrap, ...)
    assert run_cli(["ablation", eth_dir, "--out", work / "a"])[0] == 0
    what, scene, config, kw = ablation_calls[-1]
    assert what == "fold" and scene.data_hash == eth_scene.data_hash
    assert config == Config(num_samples=32, bootstrap_samples=300, nuts_warmup=500, nuts_draws=500)
    assert kw == {"variants": list(ab.DEFAULT_VARIANTS), "stride": 3, "stem": "fold_ablation",
                  "log": kw["log"], "out": work / "a"}
    # --quick: the quick config, few variants and frames; explicit flags win; --data = SCENE
    v = "history L=4,+ GP correction x0.5"
    rc, _, err = run_cli(["ablation", "--quick", "--data", eth_dir, "--samples", 7, "--stride", 5, "--variants", v,
                          "--bootstrap", 11, "--nuts-draws", 9, "--stem", "s", "--set", "num_train=40",
                          "--out", work / "a"])
    assert rc == 0, err
    _, _, config, kw = ablation_calls[-1]
    assert config == QUICK.replace(num_samples=7, bootstrap_samples=11, nuts_draws=9, num_train=40)
    assert kw["variants"] == v.split(",") and kw["stride"] == 5 and kw["stem"] == "s"
    assert run_cli(["ablation", "--quick", "--data", eth_dir, "--out", work / "a"])[0] == 0
    _, _, config, kw = ablation_calls[-1]
    assert config == QUICK and kw["variants"] == list(ab.QUICK_VARIANTS) and kw["stride"] == ab.QUICK_STRIDE
    # --final: the one test run's config
    assert run_cli(["ablation", eth_dir, "--final", "--out", work / "a"])[0] == 0
    what, _, config, _ = ablation_calls[-1]
    assert what == "final" and config == Config(num_samples=32, full_frame_stride=1)
    # --paired-from: a reproduce folder (no scene read)
    rep = work / "rep"
    rep.mkdir(exist_ok=True)
    (rep / "run.json").write_text("{}")
    assert run_cli(["ablation", "--paired-from", rep, "--methods", "crowdgp,crowdgp_cal",
                    "--out", work / "a"])[0] == 0
    assert ablation_calls[-1][3] == {"run": rep, "methods": ["crowdgp", "crowdgp_cal"], "stem": "fold_ablation"}


@pytest.mark.parametrize(("argv", "message"), [
    (["--variants", "no such variant"], "unknown fold variant(s) ['no such variant']"),
    (["--stride", "0"], "--stride must be >= 1"),
    (["--paired-from", "nowhere"], "nowhere: no run.json"),
], ids=["variant", "stride", "paired-from"])
def test_ablation_user_errors_exit_2(eth_dir, work, argv, message):
    out = work / "abl_bad"
    rc, _, err = run_cli(["ablation", "--quick", "--data", eth_dir, "--out", out, *argv])
    assert rc == 2 and message in err and "Traceback" not in err, err
    assert not out.exists()


# --- fit: what it writes, and only there ---------------------------------------------------------


def test_fit_ours_writes_nothing_outside_the_folder_of_its_output(ours_model):
    out, cwd, files = ours_model
    assert files == {"DIR/model.nc", "DIR/model_lengthscales.png", "DIR/model_training_tracks.png",
                     "DIR/model_mean_profile.png", "DIR/model_mean_profile.csv", "DIR/model_fit_report.txt"}
    for name in ("model_lengthscales.png", "model_training_tracks.png", "model_mean_profile.png"):
        assert (cwd / "DIR" / name).read_bytes()[:8] == PNG_MAGIC
    assert "figures: DIR/model_lengthscales.png, DIR/model_training_tracks.png" in out
    # the profile of the log marginal likelihood along every GP's mean, in the fit report
    report = (cwd / "DIR" / "model_fit_report.txt").read_text()
    gps = [line for line in report.splitlines() if line.startswith("  goal ")]
    assert len(gps) == 8 and all("at the fitted mean" in line and "at the data mean" in line for line in gps)
    rows = list(csv.DictReader((cwd / "DIR" / "model_mean_profile.csv").open()))
    assert {(r["goal"], r["axis"]) for r in rows} == {(str(g), a) for g in range(4) for a in "xy"}
    for g, a in {(r["goal"], r["axis"]) for r in rows}:
        own = [r for r in rows if (r["goal"], r["axis"]) == (g, a)]
        assert {own[0]["fitted"], own[0]["data_mean"]} <= {r["mean_px_per_step"] for r in own}


def test_fit_crowdgp_writes_only_its_model_file(cg_model, eth_scene):
    out, path, fresh, files = cg_model
    assert files == {"models/cg.nc"}
    assert "motion prior (MAP over" in out and "GP correction (rollout x0.25" in out
    assert "model written to models/cg.nc" in out
    loaded = load_motion_gp(path)
    assert loaded.data_hash == eth_scene.data_hash and loaded.config == QUICK
    assert loaded.opts == MotionGPOptions.from_config(QUICK) == fresh.opts
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        assert ds.attrs["kind"] == KIND and ds.attrs["format_version"] == 1
        assert ds.attrs["motion_gp_gp_gain"] == 0.25 and ds.attrs["motion_gp_heading_frame"] == 1
        assert ds["gp_b"].dims == ("axis", "inducing", "inducing_col")
        assert ds.sizes["input"] == fresh.fit.predictor.z.shape[1] and ds.sizes["goal"] == eth_scene.num_goals
        assert list(ds["axis"].values) == ["along", "lateral"]


# --- the model file ----------------------------------------------------------------------------


def _same_fits(a, b) -> None:
    for name in MotionParams._fields:
        x, y = getattr(a.motion.params, name), getattr(b.motion.params, name)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
    assert (a.motion.objective, a.motion.converged, a.motion.num_windows) == \
        (b.motion.objective, b.motion.converged, b.motion.num_windows)
    for x, y in zip(jax.tree.leaves(a.fit.predictor), jax.tree.leaves(b.fit.predictor)):
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
    assert (a.fit.objective, a.fit.converged, a.fit.num_pairs) == (b.fit.objective, b.fit.converged, b.fit.num_pairs)
    assert np.array_equal(a.fit.goal_counts, b.fit.goal_counts) and a.fit.opts == b.fit.opts


def test_a_predictor_rebuilt_from_the_file_predicts_bit_identically(cg_model, eth_scene):
    from crowdgp.inference.crowd import observe_crowd

    _, path, fresh, _ = cg_model
    loaded = load_motion_gp(path)
    _same_fits(loaded, fresh)
    rebuilt = loaded.predictor(fresh.config)
    for robot in (None, ROBOT):
        crowd = observe_crowd(eth_scene, FRAME, robot=robot, robot_goal=None if robot is None else ROBOT_GOAL)
        for seed in (0, 3):
            a = fresh.predict(crowd, 5, jax.random.key(seed))
            b = rebuilt.predict(crowd, 5, jax.random.key(seed))
            assert np.array_equal(a.samples_px, b.samples_px)
            assert np.array_equal(a.mean_px, b.mean_px) and np.array_equal(a.goal_posterior, b.goal_posterior)


def test_a_model_without_the_gp_correction_round_trips(cg_model, eth_scene, work):
    from crowdgp.inference.crowd import observe_crowd
    from crowdgp.inference.motion_gp.predictor import MotionGPPredictor

    _, _, fresh, _ = cg_model
    opts = fresh.opts.replace(gp_gain=0.0)
    path = save_motion_gp(work / "motion_only.nc", (None, fresh.motion), QUICK, eth_scene.data_hash, opts=opts)
    loaded = load_motion_gp(path)
    assert loaded.fit is None and loaded.opts == opts
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        assert ds.attrs["has_correction"] == 0 and "gp_b" not in ds
    crowd = observe_crowd(eth_scene, FRAME)
    a = MotionGPPredictor(None, QUICK, motion=fresh.motion, opts=opts).predict(crowd, 5, jax.random.key(1))
    b = loaded.predictor().predict(crowd, 5, jax.random.key(1))
    assert np.array_equal(a.samples_px, b.samples_px)
    with pytest.raises(ValueError, match="need the GP correction"):
        save_motion_gp(work / "x.nc", (None, fresh.motion), QUICK, eth_scene.data_hash, opts=fresh.opts)


def _rewrite(src: Path, dst: Path, edit, *, checksum: bool = True) -> Path:
    """``src`` with ``edit(ds)`` applied, written to ``dst`` (checksum recomputed unless not)."""
    from crowdgp.fileformat import content_hash

    with xr.open_dataset(src, engine="h5netcdf") as handle:
        ds = handle.load()
    ds = edit(ds) or ds
    if checksum:
        ds.attrs["content_sha256"] = content_hash(ds)
    ds.to_netcdf(dst, engine="h5netcdf")
    return dst


def test_damaged_missing_and_wrong_kind_files_are_clear_errors(cg_model, ours_model, work):
    from crowdgp.errors import ModelFileError

    _, path, _, _ = cg_model
    bad = work / "bad"
    bad.mkdir()
    (bad / "garbage.nc").write_bytes(b"not a netCDF file")

    def tamper(ds):
        ds["gp_a"].values[0, 0] += 1e-9

    def version(ds):
        ds.attrs["format_version"] = 2

    def drop(ds):
        return ds.drop_vars("gp_b")

    def negative(ds):
        ds["motion_r"].values[0] = -1.0

    def option(ds):
        ds.attrs["motion_gp_target"] = "speed"

    cases = {
        bad / "absent.nc": "crowdgp model file does not exist",
        bad / "garbage.nc": "not a readable netCDF crowdgp model file",
        ours_model[1] / "DIR" / "model.nc": "the interaction model of `crowdgp fit --method ours`",
        _rewrite(path, bad / "other.nc", lambda ds: ds.attrs.update(kind="something.else")):
            "not a crowdgp motion-prior + GP-correction model (kind='something.else')",
        _rewrite(path, bad / "tampered.nc", tamper, checksum=False): "content checksum mismatch",
        _rewrite(path, bad / "v2.nc", version): "crowdgp model format version 2, this crowdgp reads version 1",
        _rewrite(path, bad / "dropped.nc", drop): "missing variables ['gp_b']",
        _rewrite(path, bad / "negative.nc", negative): "'motion_r' must be positive",
        _rewrite(path, bad / "option.nc", option): "invalid model options (",
    }
    for file, message in cases.items():
        with pytest.raises(ModelFileError) as exc:
            load_motion_gp(file)
        assert str(exc.value).startswith(str(file)) and message in str(exc.value), (file, str(exc.value))


# --- predict --method crowdgp --------------------------------------------------------------------


def predict_args(eth_dir, out, *extra):
    return ["predict", "--method", "crowdgp", "--data", eth_dir, "--frame", FRAME, "--horizon", 5,
            "--robot", ROBOT, "--robot-goal", ROBOT_GOAL, "--samples", 8, "--out", out, *extra]


def test_predict_crowdgp_with_model_writes_the_forecast_format(cg_model, eth_dir, eth_scene, work):
    from crowdgp.inference.predict import load_forecast

    _, path, fresh, _ = cg_model
    out_nc = work / "pred" / "cg.nc"
    rc, out, err = run_cli(predict_args(eth_dir, out_nc, "--model", path))
    assert rc == 0, err
    assert out_nc.with_suffix(".png").read_bytes()[:8] == PNG_MAGIC
    ds = load_forecast(out_nc)
    assert ds["samples_px"].dims == ("sample", "step", "agent", "xy")
    assert ds.sizes["sample"] == 8 and ds.sizes["step"] == 5 and ds.sizes["goal"] == eth_scene.num_goals
    assert ds.attrs["robot_id"] == ROBOT and ds.attrs["prediction_frame"] == FRAME
    assert ds.attrs["method"] == "crowdgp"
    assert Config.from_json(ds.attrs["config"]).motion_gp_gp_gain == fresh.opts.gp_gain
    post = ds["goal_posterior"].values
    np.testing.assert_allclose(post.sum(axis=1), 1.0)
    assert np.all(np.isfinite(ds["samples_m"].values))
    assert f"frame {FRAME}: {ds.sizes['agent']} agents, H = 5, S = 8" in out
    assert f"  {ROBOT:>4}: 0.000 1.000 0.000 0.000 robot" in out
    assert "no --model given" not in out


def test_predict_crowdgp_without_model_fits_first_and_predicts_the_same(cg_model, eth_dir, work):
    out_a, out_b = work / "pred" / "cg.nc", work / "pred" / "cg_nomodel.nc"
    if not out_a.exists():
        assert run_cli(predict_args(eth_dir, out_a, "--model", cg_model[1]))[0] == 0
    rc, out, err = run_cli(predict_args(eth_dir, out_b, "--quick"))
    assert rc == 0, err
    assert out.splitlines()[0] == "no --model given: fitting crowdgp's model first ..."
    with xr.open_dataset(out_a, engine="h5netcdf") as a, xr.open_dataset(out_b, engine="h5netcdf") as b:
        for name in ("samples_px", "goal_posterior", "used_prior"):
            assert np.array_equal(a[name].values, b[name].values), name


@pytest.mark.parametrize(("change", "message"), [
    (["--grid-mode", "mean"], "--grid-mode is an option of --method ours"),
    (["--horizon", "0"], "--horizon must be >= 1"),
    (["--robot", "9999"], "robot 9999 is not observed at frame 4325"),
], ids=["grid-mode", "horizon", "robot"])
def test_predict_crowdgp_user_errors_exit_2(cg_model, eth_dir, work, change, message):
    out_nc = work / "pred" / "bad.nc"
    args = predict_args(eth_dir, out_nc, "--model", cg_model[1])
    if change[0] in args:
        args[args.index(change[0]) + 1] = change[1]
    else:
        args += change
    rc, _, err = run_cli(args)
    assert rc == 2 and message in err and "Traceback" not in err, err
    assert not out_nc.exists()


def test_predict_crowdgp_with_the_paper_model_file_exit_2(ours_model, eth_dir, work):
    model = ours_model[1] / "DIR" / "model.nc"
    rc, _, err = run_cli(predict_args(eth_dir, work / "pred" / "bad.nc", "--model", model))
    assert rc == 2 and f"{model}: the interaction model of `crowdgp fit --method ours`" in err


# --- ablation ------------------------------------------------------------------------------------


def test_ablation_quick_smoke(eth_dir, work):
    """``crowdgp ablation --quick``: the quick variants on both folds (about 15 s, 5 s with the
    compiled programs cached), the fold tables in ``--out`` and nothing in the working directory."""
    from crowdgp.analysis.ablation import FOLD_COLUMNS, QUICK_VARIANTS

    cwd, out_dir = work / "cwd_ablation", work / "ablation"
    cwd.mkdir()
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        rc, out, err = run_cli(["ablation", "--quick", "--data", eth_dir, "--out", out_dir, "--no-progress"])
    assert rc == 0, err
    assert files_under(cwd) == set() and files_under(out_dir) == {"fold_ablation.csv", "fold_ablation.md"}
    with open(out_dir / "fold_ablation.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == FOLD_COLUMNS
    assert [(r["variant"], int(r["H"])) for r in rows] == [(v, h) for v in QUICK_VARIANTS for h in QUICK.horizons]
    assert all(int(r["n"]) > 0 and float(r["ade"]) > 0 for r in rows)
    assert "| variant | H | ADE |" in (out_dir / "fold_ablation.md").read_text()
    assert "written to" in out
