"""The sensitivity study of the paper's open choices (analysis/sensitivity.py): folds of the
training part only, and a smoke run of ``crowdgp sensitivity``."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from crowdgp.analysis.sensitivity import DEFAULT, VARIANTS, fold_choice, training_folds
from crowdgp.config import Config, quick_config
from crowdgp.models.features import train_split


def test_folds_cover_the_training_part_and_never_the_test_part(eth_scene):
    config = Config()
    split = train_split(eth_scene, config.num_train)
    stop = int(np.searchsorted(eth_scene.frames, split.test_start_frame))
    folds = training_folds(eth_scene, config, 3)
    assert folds[0].lo == 0 and folds[-1].hi == stop - 1
    assert all(a.hi + 1 == b.lo for a, b in zip(folds, folds[1:]))
    column = {int(p): i for i, p in enumerate(eth_scene.ped_ids)}
    for fold in folds:
        assert set(fold.pool) <= set(split.train_ids) and set(fold.held) <= set(split.train_ids)
        assert not set(fold.pool) & set(fold.held)
        for pid in fold.pool:  # a pool pedestrian is never observed inside the fold
            assert not eth_scene.present[fold.lo:fold.hi + 1, column[int(pid)]].any()
        for pid in fold.held:
            assert eth_scene.present[fold.lo:fold.hi + 1, column[int(pid)]].any()


def test_every_variant_is_a_valid_config():
    for overrides in VARIANTS.values():
        Config().replace(**overrides)
    assert list(VARIANTS)[0] == DEFAULT and VARIANTS[DEFAULT] == {}


@pytest.mark.filterwarnings("ignore:goal 2 has 1 training pedestrian")  # two folds: small pools
def test_cli_smoke(eth_dir, tmp_path):
    from crowdgp.cli import main

    out = tmp_path / "sens"
    variant = list(VARIANTS)[1]
    rc = main(["sensitivity", "--data", str(eth_dir), "--quick", "--folds", "2", "--stride", "150",
               "--variants", variant, "--no-progress", "--out", str(out)])
    assert rc == 0
    rows = list(csv.DictReader((out / "sensitivity.csv").open()))
    quantities = {r["quantity"] for r in rows}
    assert {"ours", "ours_frozen", "ours_frozen - ours", "goal accuracy", "held-out log density"} <= quantities
    assert {int(r["horizon"]) for r in rows if r["quantity"] == "ours"} == set(quick_config().horizons)
    for r in rows:
        if r["quantity"] in ("ours", "ours_frozen"):
            assert float(r["ci_low"]) <= float(r["value"]) <= float(r["ci_high"])
    paired = [r for r in rows if r["quantity"] == "ours - default"]
    assert paired and {r["variant"] for r in paired} == {variant}  # the default is never paired with itself
    for r in paired:
        assert float(r["ci_low"]) <= float(r["value"]) <= float(r["ci_high"])
    run = json.loads((out / "run.json").read_text())
    assert run["variants"] == {DEFAULT: {}, variant: VARIANTS[variant]} and len(run["folds"]) == 2
    assert run["choice"]["variant"] in (DEFAULT, variant)
    assert variant in (out / "sensitivity.md").read_text()
    with pytest.raises(SystemExit):
        main(["sensitivity", "--variants", "no such variant", "--out", str(out)])


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:goal 2 has 1 training pedestrian")
def test_cli_smoke_of_the_test_part(eth_dir, tmp_path):
    """``--test`` after the training folds: both protocols, the folds' choice named, nothing
    chosen on the test part."""
    from crowdgp.cli import main

    out = tmp_path / "sens"
    variant = list(VARIANTS)[1]
    assert main(["sensitivity", "--data", str(eth_dir), "--quick", "--folds", "2", "--stride", "150",
                 "--variants", variant, "--no-progress", "--out", str(out)]) == 0
    run = json.loads((out / "run.json").read_text())
    rc = main(["sensitivity", "--data", str(eth_dir), "--quick", "--set", "full_frame_stride=400", "--test",
               "--variants", variant, "--no-progress", "--out", str(out)])
    assert rc == 0
    test_rows = list(csv.DictReader((out / "test.csv").open()))
    assert {r["protocol"] for r in test_rows if r["quantity"] == "ours"} == {"paper", "full"}
    assert {r["quantity"] for r in test_rows} >= {"ours", "ours_frozen", "ours_frozen - ours", "ours - default"}
    text = (out / "test.md").read_text()
    assert "## `paper`, ADE" in text and "## `full`, FDE" in text and run["choice"]["variant"] in text
    assert json.loads((out / "test_run.json").read_text())["part"] == "test"


def _row(variant, h, value):
    return {"variant": variant, "protocol": "full", "quantity": "ours", "metric": "ade", "horizon": h,
            "value": value, "ci_low": value, "ci_high": value}


def test_the_fold_choice_is_the_lowest_mean_ade_over_the_horizons():
    config = Config(horizons=(1, 20))
    rows = [_row("a", 1, 1.0), _row("a", 20, 30.0), _row("b", 1, 2.0), _row("b", 20, 20.0),
            _row("c", 1, 0.5)]  # c lacks a horizon: not a candidate
    chosen, means = fold_choice(rows, config)
    assert chosen == "b" and means == {"a": 15.5, "b": 11.0}


def test_the_committed_choice_is_what_ours_fits_with():
    """``ours``'s config keys are the overrides the committed fold study chose."""
    from pathlib import Path

    run = json.loads((Path(__file__).parents[1] / "reports" / "sensitivity" / "run.json").read_text())
    chosen = run["choice"]["overrides"]
    config = Config()
    assert tuple(chosen.get("lengthscale_bounds", config.lengthscale_bounds)) == config.ours_lengthscale_bounds
    assert chosen.get("goal_stop_rule", config.goal_stop_rule) == config.ours_goal_stop_rule
    assert set(chosen) <= {"lengthscale_bounds", "goal_stop_rule"}
    assert run["choice"]["variant"] in VARIANTS
