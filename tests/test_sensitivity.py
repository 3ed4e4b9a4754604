"""The sensitivity study of the paper's open choices (analysis/sensitivity.py): folds of the
training part only, and a smoke run of ``crowdgp sensitivity``."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from crowdgp.analysis.sensitivity import VARIANTS, training_folds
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
    assert list(VARIANTS)[0].startswith("default") and VARIANTS[list(VARIANTS)[0]] == {}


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
    run = json.loads((out / "run.json").read_text())
    assert run["variants"] == {variant: VARIANTS[variant]} and len(run["folds"]) == 2
    assert variant in (out / "sensitivity.md").read_text()
    with pytest.raises(SystemExit):
        main(["sensitivity", "--variants", "no such variant", "--out", str(out)])
