"""The evaluation protocol (Sec. V): scenario rule, the one evaluation loop, predictions and table."""

from __future__ import annotations

import csv
import dataclasses
import gzip
import io
import itertools
import math

import numpy as np
import pytest
from crowdgp.analysis.evaluate import (
    COLUMNS,
    MISSING,
    concat_predictions,
    concat_rows,
    evaluate,
    full_frames,
    paper_items,
    read_predictions,
    write_predictions,
)
from crowdgp.analysis.scenarios import (
    maximal_windows,
    scenarios_csv,
    select_scenarios,
    write_scenarios,
)
from crowdgp.inference.ours_predictor import TABLE_I_OURS
from crowdgp.analysis.table import (
    TABLE_COLUMNS,
    compute_table,
    per_prediction,
    read_table_csv,
    table_from_file,
    table_markdown,
    write_table_csv,
)
from crowdgp.inference.predictors import Prediction
from crowdgp.models.features import train_split
from scenes import write_scene

from crowdgp.config import Config
from crowdgp.errors import DataError
from crowdgp.geometry import pixel_to_world
from crowdgp.scene import read_scene

FPS = 6
#: a projective homography (not a constant scale): (row, col, 1) -> (x, y, 1)
PROJECTIVE_H = np.array([[0.0, 0.05, 0.0], [0.05, 0.0, 0.0], [2e-5, 4e-5, 1.0]])
DEST = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]])

# (first frame index, last frame index, goal) of each pedestrian; frame index k is frame 6k.
# ped 1 trains (num_train=1): the test part starts at index 3; 15 and 16 are there too but only
# in the training part. K = 3 pedestrians per scenario:
#   X   idx 3..6    peds 2 3 4     goals 0 3 0   density 3.0
#   Y   idx 7..10   peds 5 6 7     goals 3 3 3   density 3.0 (one goal: not a candidate)
#   Z   idx 11..16  peds 8 9 10    goals 0 3 3   density 2.0
#   W1  idx 17..22  peds 11 12 13  goals 0 3 3   density 14/6
#   W2  idx 21..24  peds 11 13 14  goals 0 3 3   density 2.0 (overlaps W1; ties Z, later)
SPANS = {
    1: (0, 2, 0),
    15: (0, 2, 0),
    16: (0, 2, 3),
    2: (3, 6, 0),
    3: (3, 6, 3),
    4: (3, 6, 0),
    5: (7, 10, 3),
    6: (7, 10, 3),
    7: (7, 10, 3),
    8: (11, 16, 0),
    9: (11, 13, 3),
    10: (14, 16, 3),
    11: (17, 24, 0),
    12: (17, 20, 3),
    13: (19, 22, 3),
    14: (23, 24, 3),
}


def _tracks():
    tracks, starts = {}, {}
    for pid, (lo, hi, goal) in SPANS.items():
        rng = np.random.default_rng(pid)
        start = np.array([10.0, 10.0]) + rng.uniform(-1.5, 1.5, 2)
        direction = DEST[goal] - start
        direction /= np.linalg.norm(direction)
        speed = 0.3 + 0.02 * pid
        tracks[pid] = start + speed * direction * np.arange(hi - lo + 1)[:, None]
        starts[pid] = FPS * lo
    return tracks, starts


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    tracks, starts = _tracks()
    folder = write_scene(
        tmp_path_factory.mktemp("toy"), tracks, starts, destinations=DEST, homography=PROJECTIVE_H
    )
    return read_scene(folder), tracks, starts


CONFIG = Config(
    num_train=1, scenario_size=3, num_scenarios=3, horizons=(1, 2, 5), bootstrap_samples=50
)


class ConstantVelocity:
    """Stand-in method: the last observed step, repeated; records every call."""

    def __init__(self, name="cv", horizon_independent=True):
        self.name = name
        self.horizon_independent = horizon_independent
        self.calls = []

    def predict(self, crowd, horizon, key):
        self.calls.append((crowd, horizon, np.asarray(key)))
        k = np.arange(1, horizon + 1)[:, None, None]
        return Prediction(mean_px=crowd.current_px[None] + k * crowd.last_velocity_px[None])


class StayStill(ConstantVelocity):
    def predict(self, crowd, horizon, key):
        self.calls.append((crowd, horizon, np.asarray(key)))
        return Prediction(mean_px=np.repeat(crowd.current_px[None], horizon, axis=0))


# --- scenarios -------------------------------------------------------------------------------


def _brute_maximal(present, size):
    def distinct(lo, hi):
        return int(present[lo : hi + 1].any(axis=0).sum())

    t = len(present)
    out = []
    for lo in range(t):
        for hi in range(lo, t):
            if distinct(lo, hi) != size:
                continue
            left = lo > 0 and distinct(lo - 1, hi) == size
            right = hi < t - 1 and distinct(lo, hi + 1) == size
            if not (left or right):
                out.append((lo, hi))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_two_pointer_finds_exactly_the_maximal_windows(seed):
    rng = np.random.default_rng(seed)
    frames, peds = 30, 12
    present = np.zeros((frames, peds), bool)
    for p in range(peds):  # each pedestrian one contiguous stretch, like a track
        lo = rng.integers(0, frames)
        present[lo : lo + rng.integers(1, 10), p] = True
    for size in (2, 3, 4):
        assert maximal_windows(present, size) == _brute_maximal(present, size)


def test_scenario_rule_on_hand_made_scene(toy):
    scene, _, _ = toy
    assert train_split(scene, 1).test_start_frame == 3 * FPS
    got = select_scenarios(scene, CONFIG, min_frames=2)
    # X (3.0), W1 (2.33), Z (2.0, ties W2 but earlier); Y has one goal; W2 overlaps W1
    assert [(s.first_frame // FPS, s.last_frame // FPS) for s in got] == [
        (3, 6),
        (11, 16),
        (17, 22),
    ]
    assert [s.index for s in got] == [0, 1, 2]
    assert [s.ped_ids.tolist() for s in got] == [[2, 3, 4], [8, 9, 10], [11, 12, 13]]
    assert [s.goals.tolist() for s in got] == [[0, 3, 0], [0, 3, 3], [0, 3, 3]]
    np.testing.assert_allclose([s.density for s in got], [3.0, 2.0, 14 / 6])
    # ranking: the two best are X and W1
    two = select_scenarios(scene, CONFIG.replace(num_scenarios=2), min_frames=2)
    assert [s.first_frame // FPS for s in two] == [3, 17]
    # only three non-overlapping candidates exist
    with pytest.raises(DataError, match="only 3 non-overlapping"):
        select_scenarios(scene, CONFIG.replace(num_scenarios=4), min_frames=2)
    # the length rule: only Z and W1 have 6 frames
    six = select_scenarios(scene, CONFIG.replace(num_scenarios=2), min_frames=6)
    assert [s.first_frame // FPS for s in six] == [11, 17]


def test_scenarios_csv(toy, tmp_path):
    scene, _, _ = toy
    got = select_scenarios(scene, CONFIG, min_frames=2)
    write_scenarios(tmp_path / "scenarios.csv", got, scene)
    rows = list(csv.DictReader(io.StringIO((tmp_path / "scenarios.csv").read_text())))
    assert rows[1] == {
        "scenario": "1",
        "first_frame": "66",
        "last_frame": "96",
        "num_frames": "6",
        "density": "2",
        "ped_ids": "8 9 10",
        "goals": "0 3 3",
    }
    assert scenarios_csv(got, scene) == (tmp_path / "scenarios.csv").read_text()


def test_eth_scenarios(eth_scene):
    config = Config()
    got = select_scenarios(eth_scene, config)
    start = train_split(eth_scene, config.num_train).test_start_frame
    print()
    print(scenarios_csv(got, eth_scene))
    assert len(got) == config.num_scenarios
    spans = sorted((s.first_frame, s.last_frame) for s in got)
    assert all(a[1] < b[0] for a, b in itertools.pairwise(spans))  # no shared frame
    for s in got:
        assert s.first_frame >= start
        assert len(s.ped_ids) == config.scenario_size == len(set(s.ped_ids.tolist()))
        lo, hi = eth_scene.frame_index(s.first_frame), eth_scene.frame_index(s.last_frame)
        present = eth_scene.present[lo : hi + 1]
        cols = np.flatnonzero(present.any(axis=0))
        assert sorted(eth_scene.ped_ids[cols].tolist()) == s.ped_ids.tolist()
        assert len(set(s.goals.tolist())) >= 2
        assert s.density == pytest.approx(present.sum() / (hi - lo + 1))
    paper_pairs = len(paper_items(eth_scene, got, config))
    full_pairs = sum(
        int(
            np.count_nonzero(
                eth_scene.present[fi] & eth_scene.present[fi - 1] & eth_scene.present[fi + 1]
            )
        )
        for fi in full_frames(eth_scene, config)
    )
    print(f"scored (agent, t0) pairs: paper {paper_pairs}, full {full_pairs}")
    assert paper_pairs > 0 and full_pairs > paper_pairs


# --- the evaluation loop ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def scenarios(toy):
    return select_scenarios(toy[0], CONFIG, min_frames=2)


@pytest.fixture(scope="module")
def run(toy, scenarios):
    cv, still = ConstantVelocity(), StayStill("still", horizon_independent=False)
    result = evaluate(toy[0], [cv, still], CONFIG, scenarios=scenarios, progress=False)
    return result, cv, still


def _expected_paper_pairs(scenarios):
    """(scenario, robot, t0 index) from the spans: observed at t0 and t0-1, a step after t0."""
    out = set()
    for s in scenarios:
        for pid in s.ped_ids.tolist():
            lo, hi, _ = SPANS[pid]
            for t in range(s.first_frame // FPS, s.last_frame // FPS + 1):
                if lo <= t - 1 and t + 1 <= hi:
                    out.add((s.index, pid, t))
    return out


def _sel(rows, **eq):
    mask = np.ones(len(rows["step"]), bool)
    for k, v in eq.items():
        mask &= rows[k] == v
    return {k: c[mask] for k, c in rows.items()}


def test_columns_and_scored_pairs(run, scenarios):
    result = run[0]
    rows = result.rows
    assert tuple(rows) == COLUMNS
    paper = _sel(rows, protocol="paper", method="cv", units="px", horizon=1)
    got = set(
        zip(
            paper["scenario"].tolist(),
            paper["robot_id"].tolist(),
            (paper["t0_frame"] // FPS).tolist(),
        )
    )
    assert got == _expected_paper_pairs(scenarios)
    assert result.num_pairs[("paper", "cv")] == len(got)
    # only the robot is scored
    assert np.array_equal(paper["agent_id"], paper["robot_id"])
    # ped 9 (idx 11..13) is scored at idx 12 only
    assert sorted((paper["t0_frame"][paper["robot_id"] == 9] // FPS).tolist()) == [12]
    # full: every test frame, every agent observed at t0 and t0-1 with a step after t0
    full = _sel(rows, protocol="full", method="cv", units="px", horizon=1)
    expected = {(pid, t) for pid, (lo, hi, _) in SPANS.items() for t in range(max(lo + 1, 3), hi)}
    assert set(zip(full["agent_id"].tolist(), (full["t0_frame"] // FPS).tolist())) == expected
    assert result.num_pairs[("full", "cv")] == len(expected)
    assert np.all(full["scenario"] == MISSING) and np.all(full["robot_id"] == MISSING)


def test_truncation_at_track_end(run):
    rows = run[0].rows
    h5 = _sel(rows, protocol="full", method="cv", units="px", horizon=5)
    for pid, (lo, hi, _) in SPANS.items():
        for t in range(max(lo + 1, 3), hi):
            steps = h5["step"][(h5["agent_id"] == pid) & (h5["t0_frame"] == FPS * t)]
            assert steps.tolist() == list(range(1, min(5, hi - t) + 1)), (pid, t)


def test_horizon_reuse_and_crowds(run, toy, scenarios):
    result, cv, still = run
    assert result.reused_rollout == {"cv": True, "still": False}
    n_paper = result.num_pairs[("paper", "cv")]
    n_full_frames = len(full_frames(toy[0], CONFIG))
    # one call of the longest horizon per prediction for cv; one per horizon for still
    assert len(cv.calls) == n_paper + n_full_frames
    assert {h for _, h, _ in cv.calls} == {5}
    assert len(still.calls) == 3 * (n_paper + n_full_frames)
    # paper crowds: the scenario's pedestrians only, the robot knows its true goal
    for crowd, _, _ in cv.calls[:n_paper]:
        assert crowd.robot is not None
        robot = int(crowd.agent_ids[crowd.robot])
        assert crowd.robot_goal == SPANS[robot][2]
        s = next(s for s in scenarios if s.first_frame <= crowd.frame <= s.last_frame)
        assert set(crowd.agent_ids.tolist()) <= set(s.ped_ids.tolist())
    for crowd, _, _ in cv.calls[n_paper:]:
        assert crowd.robot is None and crowd.robot_goal is None
    # reusing a rollout equals predicting each horizon (cv does not depend on H)
    again = evaluate(
        toy[0],
        [ConstantVelocity(horizon_independent=False)],
        CONFIG,
        scenarios=scenarios,
        progress=False,
    )
    cv_rows = _sel(result.rows, method="cv")
    for k in COLUMNS:
        assert np.array_equal(again.rows[k], cv_rows[k]), k


def test_px_and_m_rows(run, toy):
    scene, tracks, starts = toy
    rows = run[0].rows
    px = _sel(rows, units="px")
    m = _sel(rows, units="m")
    assert len(px["step"]) == len(m["step"]) > 0
    for k in (
        "protocol",
        "method",
        "horizon",
        "scenario",
        "robot_id",
        "agent_id",
        "t0_frame",
        "step",
    ):
        assert np.array_equal(px[k], m[k])
    pred_px = np.stack([px["pred_x"], px["pred_y"]], axis=1)
    np.testing.assert_allclose(
        np.stack([m["pred_x"], m["pred_y"]], axis=1),
        pixel_to_world(pred_px, scene.homography),
        rtol=0,
        atol=1e-12,
    )
    # the homography is projective: metres are not a constant multiple of pixels
    ratio = m["pred_x"] / px["pred_x"]
    assert (ratio.max() - ratio.min()) / ratio.mean() > 1e-3
    # the truth in metres is the data's own track position
    frame = m["t0_frame"] + FPS * m["step"]
    expected = np.array([tracks[a][(f - starts[a]) // FPS] for a, f in zip(m["agent_id"], frame)])
    np.testing.assert_allclose(np.stack([m["true_x"], m["true_y"]], axis=1), expected, atol=1e-9)
    # pixel truth goes through the homography to the same metres
    true_px = np.stack([px["true_x"], px["true_y"]], axis=1)
    np.testing.assert_allclose(pixel_to_world(true_px, scene.homography), expected, atol=1e-9)


def test_no_peek(toy, scenarios):
    """Perturbing the future of the scene (after frame index 14) changes no earlier prediction."""
    scene = toy[0]
    cut = 14
    rng = np.random.default_rng(0)
    px = scene.px.copy()
    px[cut + 1 :] += rng.normal(0, 5.0, px[cut + 1 :].shape)
    world = np.where(scene.present[..., None], pixel_to_world(px, scene.homography), np.nan)
    perturbed = dataclasses.replace(scene, px=px, world=world)
    a, b = ConstantVelocity(), ConstantVelocity()
    ra = evaluate(scene, [a], CONFIG, scenarios=scenarios, progress=False).rows
    rb = evaluate(perturbed, [b], CONFIG, scenarios=scenarios, progress=False).rows
    early = ra["t0_frame"] <= FPS * cut
    assert early.sum() > 0 and np.array_equal(early, rb["t0_frame"] <= FPS * cut)
    for k in ("pred_x", "pred_y", "agent_id", "t0_frame", "step", "horizon"):
        assert np.array_equal(ra[k][early], rb[k][early]), k
    assert not np.allclose(ra["true_x"][early], rb["true_x"][early])  # the truth did change
    calls_a = [c for c in a.calls if c[0].frame <= FPS * cut]
    calls_b = [c for c in b.calls if c[0].frame <= FPS * cut]
    assert len(calls_a) == len(calls_b) > 0
    for (ca, ha, ka), (cb, hb, kb) in zip(calls_a, calls_b):
        assert ha == hb and np.array_equal(ka, kb)
        for field in (
            "agent_ids",
            "history_px",
            "observed",
            "others_px",
            "others_observed",
            "frames",
        ):
            np.testing.assert_array_equal(getattr(ca, field), getattr(cb, field))


def test_keys_do_not_depend_on_order(toy, scenarios):
    a, b = ConstantVelocity(), ConstantVelocity()
    evaluate(toy[0], [a], CONFIG, scenarios=scenarios, protocols=("paper",), progress=False)
    evaluate(toy[0], [b], CONFIG, scenarios=scenarios[::-1], protocols=("paper",), progress=False)

    def keyed(calls):
        return {(c.frame, int(c.agent_ids[c.robot])): k.tolist() for c, _, k in calls}

    ka, kb = keyed(a.calls), keyed(b.calls)
    assert ka == kb
    assert len({tuple(v) for v in ka.values()}) == len(ka)  # distinct per (robot, t0)


# --- predictions file and table --------------------------------------------------------------


def _same_table(t1, t2):
    assert len(t1) == len(t2)
    for r1, r2 in zip(t1, t2):
        for v1, v2 in zip(r1, r2):
            if isinstance(v1, float) and math.isnan(v1):
                assert isinstance(v2, float) and math.isnan(v2)
            else:
                assert v1 == v2


def test_predictions_file_roundtrip_and_table(run, tmp_path):
    rows = run[0].rows
    path = tmp_path / "predictions.csv.gz"
    write_predictions(path, rows)
    first = path.read_bytes()
    write_predictions(path, rows)
    assert path.read_bytes() == first  # byte-identical reruns (gzip mtime=0)
    with gzip.open(path, "rt") as fh:
        header = fh.readline().strip().split(",")
        fh.readline()
        line = fh.readline()
    assert tuple(header) == COLUMNS
    back = read_predictions(path)
    for k in COLUMNS:
        assert np.array_equal(back[k], rows[k]), k
    plain = tmp_path / "predictions.csv"
    write_predictions(plain, rows)
    assert plain.read_text().splitlines()[2] == line.rstrip("\n")
    table = compute_table(rows, CONFIG)
    _same_table(table_from_file(path, CONFIG), table)
    write_table_csv(tmp_path / "table.csv", table)
    with open(tmp_path / "table.csv") as fh:
        assert tuple(next(csv.reader(fh))) == TABLE_COLUMNS
    _same_table(read_table_csv(tmp_path / "table.csv"), table)
    md = table_markdown(table)
    assert "## Protocol `paper`, px" in md and "## Protocol `full`, m" in md
    metrics = {(r.protocol, r.metric) for r in table}
    assert metrics == {
        ("paper", "ade"),
        ("paper", "fde"),
        ("full", "ade"),
        ("full", "fde"),
        ("full", "collision_rate"),
    }


def test_concatenated_prediction_files_read_as_the_rows_written_at_once(run, tmp_path):
    """``concat_predictions`` joins per-method files without recompressing: the result reads (and
    decompresses) exactly like one file of all the rows; a file of another writer is refused."""
    rows = run[0].rows
    n = len(rows["step"])
    parts = [{k: v[:n // 3] for k, v in rows.items()}, {k: v[n // 3:n // 3] for k, v in rows.items()},
             {k: v[n // 3:] for k, v in rows.items()}]  # the middle part is empty
    paths = []
    for i, part in enumerate(parts):
        paths.append(tmp_path / f"part{i}.csv.gz")
        write_predictions(paths[-1], part)
    joined, whole = tmp_path / "joined.csv.gz", tmp_path / "whole.csv.gz"
    concat_predictions(joined, paths)
    write_predictions(whole, concat_rows(parts))
    assert gzip.decompress(joined.read_bytes()) == gzip.decompress(whole.read_bytes())
    back = read_predictions(joined)
    for k in COLUMNS:
        assert np.array_equal(back[k], rows[k]), k
    foreign = tmp_path / "foreign.csv.gz"
    foreign.write_bytes(gzip.compress(gzip.decompress(whole.read_bytes())))  # one member, other header
    with pytest.raises(DataError, match="foreign.csv.gz.*header member"):
        concat_predictions(tmp_path / "bad.csv.gz", [paths[0], foreign])
    assert not (tmp_path / "bad.csv.gz").exists()


def _hand_rows(entries):
    """Rows from (protocol, method, h, scenario, robot, agent, t0, step, err) with error along x."""
    cols = {k: [] for k in COLUMNS}
    for protocol, method, h, sc, robot, agent, t0, step, err in entries:
        for k, v in zip(
            COLUMNS,
            (protocol, method, h, sc, robot, agent, t0, step, 10.0 + err, 5.0, 10.0, 5.0, "px"),
        ):
            cols[k].append(v)
    return {
        k: np.asarray(v, dtype=object if k in ("protocol", "method", "units") else None)
        for k, v in cols.items()
    }


def test_table_aggregation_by_hand():
    rows = _hand_rows(
        [
            # paper, H=2: scenario 0 robot 1 at two t0 (ADE 1 and 3), robot 2 one t0 (ADE 4);
            # scenario 1 robot 5 (ADE 10). Per robot, then robots, then scenarios: 6.5
            ("paper", "ours", 2, 0, 1, 1, 60, 1, 0.0),
            ("paper", "ours", 2, 0, 1, 1, 60, 2, 2.0),
            ("paper", "ours", 2, 0, 1, 1, 66, 1, 3.0),
            ("paper", "ours", 2, 0, 1, 1, 66, 2, 3.0),
            ("paper", "ours", 2, 0, 2, 2, 60, 1, 4.0),
            ("paper", "ours", 2, 0, 2, 2, 60, 2, 4.0),
            ("paper", "ours", 2, 1, 5, 5, 90, 1, 10.0),
            ("paper", "ours", 2, 1, 5, 5, 90, 2, 10.0),
            # full, H=2: pooled over predictions; agent 7 truncated to one step
            ("full", "ours", 2, -1, -1, 7, 60, 1, 1.0),
            ("full", "ours", 2, -1, -1, 8, 60, 1, 2.0),
            ("full", "ours", 2, -1, -1, 8, 60, 2, 6.0),
        ]
    )
    pp = per_prediction(rows)
    assert len(pp.ade) == 6
    table = {(r.protocol, r.metric): r for r in compute_table(rows, CONFIG)}
    assert table[("paper", "ade")].value == pytest.approx(((2.0 + 4.0) / 2 + 10.0) / 2)
    assert table[("paper", "fde")].value == pytest.approx(((2.5 + 4.0) / 2 + 10.0) / 2)
    assert table[("full", "ade")].value == pytest.approx((1.0 + 4.0) / 2)
    assert table[("full", "fde")].value == pytest.approx((1.0 + 6.0) / 2)
    assert table[("paper", "ade")].paper_value == TABLE_I_OURS["ade"][1] == 6.14
    assert math.isnan(table[("full", "ade")].paper_value)
    for r in table.values():
        assert r.ci_low <= r.value <= r.ci_high


def test_collision_rows_match_metric(run, toy):
    """The vectorised collision rate of the table equals collision_flags frame by frame."""
    from crowdgp.analysis.metrics import collision_flags

    rows = run[0].rows
    radius = 1.0  # metres: large enough for some hits in the toy scene
    config = CONFIG.replace(collision_radius_m=radius)
    table = {
        (r.method, r.horizon): r
        for r in compute_table(rows, config)
        if r.metric == "collision_rate"
    }
    for method, h in [("cv", 5), ("ground_truth", 5), ("still", 2)]:
        src = _sel(
            rows,
            protocol="full",
            units="m",
            method="cv" if method == "ground_truth" else method,
            horizon=h,
        )
        flags = []
        for t0 in np.unique(src["t0_frame"]):
            f = _sel(src, t0_frame=t0)
            ids = np.unique(f["agent_id"])
            paths = np.full((len(ids), h, 2), np.nan)
            a = np.searchsorted(ids, f["agent_id"])
            xs, ys = ("true_x", "true_y") if method == "ground_truth" else ("pred_x", "pred_y")
            paths[a, f["step"] - 1] = np.stack([f[xs], f[ys]], axis=1)
            flags.append(collision_flags(paths, None, radius))
        flags = np.concatenate(flags)
        assert table[(method, h)].value == pytest.approx(flags.mean())
    assert any(r.value > 0 for r in table.values())
