"""``crowdgp.scene.read_scene``: malformed inputs (file, line, problem) and facts of the ETH scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scenes import SIMPLE_H, straight_tracks, write_scene

from crowdgp.errors import DataError
from crowdgp.scene import HASHED_FILES, read_scene, sha256_file

# --------------------------------------------------------------------------- helpers


@pytest.fixture
def folder(tmp_path) -> Path:
    """A valid small scene: 8 straight walkers, 12 steps each, staggered starts, 6 frames/step."""
    tracks, starts = straight_tracks(num=8, length=12)
    return write_scene(tmp_path / "scene", tracks, starts)


def obsmat_lines(folder: Path) -> list[str]:
    return (folder / "obsmat.txt").read_text().splitlines()


def write_lines(folder: Path, lines: list[str]) -> None:
    (folder / "obsmat.txt").write_text("\n".join(lines) + "\n")


def find_line(lines: list[str], frame: int, ped: int) -> int:
    """0-based index of the row of ``ped`` at ``frame``."""
    for i, line in enumerate(lines):
        fields = line.split()
        if fields and int(float(fields[0])) == frame and int(float(fields[1])) == ped:
            return i
    raise AssertionError(f"no row for ped {ped} at frame {frame}")


def set_field(line: str, col: int, token: str) -> str:
    fields = line.split()
    fields[col] = token
    return " ".join(fields)


def read_error(folder: Path) -> DataError:
    with pytest.raises(DataError) as err:
        read_scene(folder)
    return err.value


def assert_names(err: DataError, path: Path, line: int | None, *words: str) -> None:
    """The error names the file, the 1-based line (or none) and the problem."""
    msg = str(err)
    assert err.path == path and str(path) in msg
    assert err.line == line
    if line is not None:
        assert f"line {line}:" in msg
    else:
        assert ", line " not in msg
    for word in words:
        assert word in msg, f"{word!r} not in {msg!r}"


# --------------------------------------------------------------------------- a valid small scene


def test_small_scene_reads(folder):
    tracks, starts = straight_tracks(num=8, length=12)
    scene = read_scene(folder)
    assert scene.frames_per_step == 6 and scene.num_peds == 8
    assert scene.present.sum() == 8 * 12
    for pid, pos in tracks.items():
        track = scene.track(pid)
        np.testing.assert_array_equal(track.frames, starts[pid] + 6 * np.arange(12))
        np.testing.assert_allclose(track.world, pos, atol=1e-6)
        # SIMPLE_H: x = 0.05 col, y = 0.05 row  ->  px (col, row) = world / 0.05
        np.testing.assert_allclose(track.px, pos / 0.05, atol=1e-4)
    assert scene.sha256 == {name: sha256_file(folder / name) for name in HASHED_FILES}
    assert scene.groups == () and scene.reference_image is None


def test_ped_order_is_first_appearance_ties_by_id(tmp_path):
    walk = np.array([[1.0, 1.0], [1.1, 1.0], [1.2, 1.0]])
    tracks = {7: walk, 5: walk + 1, 2: walk + 2, 9: walk + 3}
    starts = {7: 0, 5: 6, 2: 6, 9: 12}
    scene = read_scene(write_scene(tmp_path, tracks, starts))
    assert scene.ped_ids.tolist() == [7, 2, 5, 9]


def test_frames_per_step_is_inferred(tmp_path):
    tracks, _ = straight_tracks(num=3, length=5)
    scene = read_scene(write_scene(tmp_path, tracks, {p: 0 for p in tracks}, fps=10))
    assert scene.frames_per_step == 10
    np.testing.assert_array_equal(scene.frames, 10 * np.arange(5))


def test_blank_lines_are_skipped_and_counted(folder):
    lines = obsmat_lines(folder)
    write_lines(folder, ["", "   ", *lines[:3], "", *lines[3:]])
    assert read_scene(folder).present.sum() == len(lines)
    # a problem after the blank lines is reported on its line in the file
    edited = ["", "   ", *lines[:3], "", *lines[3:]]
    edited[7] = set_field(edited[7], 2, "x1")
    write_lines(folder, edited)
    assert_names(read_error(folder), folder / "obsmat.txt", 8, "non-numeric", "'x1'")


# --------------------------------------------------------------------------- obsmat.txt


def test_wrong_column_count(folder):
    lines = obsmat_lines(folder)
    lines[4] = " ".join(lines[4].split()[:7])
    write_lines(folder, lines)
    assert_names(read_error(folder), folder / "obsmat.txt", 5, "expected 8 columns, found 7")


def test_too_many_columns(folder):
    lines = obsmat_lines(folder)
    lines[0] += " 1.0"
    write_lines(folder, lines)
    assert_names(read_error(folder), folder / "obsmat.txt", 1, "expected 8 columns, found 9")


def test_non_numeric_field(folder):
    lines = obsmat_lines(folder)
    lines[9] = set_field(lines[9], 4, "abc")
    write_lines(folder, lines)
    assert_names(read_error(folder), folder / "obsmat.txt", 10, "column 5", "non-numeric", "'abc'")


@pytest.mark.parametrize("token", ["nan", "NaN", "inf", "-inf", "Infinity"])
def test_nan_and_inf(folder, token):
    lines = obsmat_lines(folder)
    lines[2] = set_field(lines[2], 2, token)
    write_lines(folder, lines)
    assert_names(read_error(folder), folder / "obsmat.txt", 3, "column 3", "not finite", token)


@pytest.mark.parametrize(
    ("col", "token", "what"), [(0, "6.5", "frame"), (1, "-3", "pedestrian id")]
)
def test_frame_and_id_must_be_non_negative_integers(folder, col, token, what):
    lines = obsmat_lines(folder)
    lines[6] = set_field(lines[6], col, token)
    write_lines(folder, lines)
    assert_names(read_error(folder), folder / "obsmat.txt", 7, what, "non-negative integer")


def test_rows_in_any_order_give_the_same_scene(folder):
    """Each row names its frame and pedestrian: reversed rows are the same scene."""
    sorted_scene = read_scene(folder)
    lines = obsmat_lines(folder)
    write_lines(folder, lines[::-1])
    reversed_scene = read_scene(folder)
    for name in ("frames", "ped_ids", "present", "px", "world"):
        np.testing.assert_array_equal(getattr(reversed_scene, name), getattr(sorted_scene, name))
    assert reversed_scene.frames_per_step == sorted_scene.frames_per_step


def test_mistyped_frame_is_a_gap_at_its_line(folder):
    """A frame typed out of sequence (ped 1: 0, 6, 3, 18, ...) is named at its own line."""
    lines = obsmat_lines(folder)
    first = find_line(lines, 0, 1)
    i = find_line(lines, 12, 1)
    lines[i] = set_field(lines[i], 0, "3")
    write_lines(folder, lines)
    assert_names(
        read_error(folder),
        folder / "obsmat.txt",
        i + 1,
        "pedestrian 1",
        "gap of 3 frames",
        f"from frame 0 (line {first + 1}) to frame 3 (line {i + 1})",
        "expected 6",
    )


def test_repeated_frame_in_track(folder):
    lines = obsmat_lines(folder)
    first = find_line(lines, 6, 1)
    i = find_line(lines, 12, 1)
    lines[i] = set_field(lines[i], 0, "6")
    write_lines(folder, lines)
    assert_names(
        read_error(folder),
        folder / "obsmat.txt",
        i + 1,
        "pedestrian 1",
        "frame 6 repeats",
        f"first on line {first + 1}",
    )


def test_gap_inside_track_differs_from_frames_per_step(folder):
    lines = obsmat_lines(folder)
    del lines[find_line(lines, 12, 1)]  # ped 1 now jumps 6 -> 18
    after = find_line(lines, 18, 1)
    write_lines(folder, lines)
    assert_names(
        read_error(folder),
        folder / "obsmat.txt",
        after + 1,
        "pedestrian 1",
        "gap of 12 frames",
        "expected 6",
    )


def test_empty_obsmat_is_an_empty_scene(folder):
    (folder / "obsmat.txt").write_text("\n  \n")
    assert_names(read_error(folder), folder / "obsmat.txt", None, "empty scene")


def test_missing_obsmat(folder):
    (folder / "obsmat.txt").unlink()
    assert_names(read_error(folder), folder / "obsmat.txt", None, "missing")


def test_obsmat_not_text(folder):
    (folder / "obsmat.txt").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    assert_names(read_error(folder), folder / "obsmat.txt", None, "not a text file")


def test_no_pedestrian_with_two_observations(tmp_path):
    tracks = {pid: np.array([[float(pid), 1.0]]) for pid in range(1, 5)}
    folder = write_scene(tmp_path, tracks, {pid: 6 * pid for pid in tracks})
    assert_names(
        read_error(folder), folder / "obsmat.txt", None, "no pedestrian has two observations"
    )


def test_missing_scene_folder(tmp_path):
    assert_names(read_error(tmp_path / "nope"), tmp_path / "nope", None, "does not exist")


# --------------------------------------------------------------------------- H.txt


def test_singular_homography(folder):
    np.savetxt(folder / "H.txt", [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]])
    assert_names(read_error(folder), folder / "H.txt", None, "singular")


@pytest.mark.parametrize("h", [np.eye(3)[:2], np.eye(4), np.ones((3, 2)), np.eye(3).ravel()[None]])
def test_homography_not_3x3(folder, h):
    np.savetxt(folder / "H.txt", h)
    assert_names(read_error(folder), folder / "H.txt", None, "must be 3x3")


def test_homography_ragged_rows(folder):
    (folder / "H.txt").write_text("1 0 0\n0 1\n0 0 1\n")
    assert_names(read_error(folder), folder / "H.txt", None, "must be 3x3")


def test_homography_non_numeric(folder):
    (folder / "H.txt").write_text("1 0 0\n0 one 0\n0 0 1\n")
    assert_names(read_error(folder), folder / "H.txt", 2, "non-numeric", "'one'")


def test_missing_homography(folder):
    (folder / "H.txt").unlink()
    assert_names(read_error(folder), folder / "H.txt", None, "missing")


# --------------------------------------------------------------------------- destinations.txt


def test_missing_destinations(folder):
    (folder / "destinations.txt").unlink()
    assert_names(read_error(folder), folder / "destinations.txt", None, "missing", "goals")


def test_empty_destinations(folder):
    (folder / "destinations.txt").write_text("\n")
    assert_names(read_error(folder), folder / "destinations.txt", None, "no destinations")


def test_destinations_wrong_columns(folder):
    (folder / "destinations.txt").write_text("1 2\n3 4 5\n")
    assert_names(read_error(folder), folder / "destinations.txt", 2, "expected 2 columns, found 3")


def test_groups_non_numeric(folder):
    (folder / "groups.txt").write_text("1 2\n\n3 four\n")
    assert_names(read_error(folder), folder / "groups.txt", 3, "non-numeric")


def test_groups_read(folder):
    (folder / "groups.txt").write_text("1 2\n\n3 4 5\n")
    assert read_scene(folder).groups == ((1, 2), (3, 4, 5))


# --------------------------------------------------------------------------- the real ETH scene


@pytest.fixture(scope="module")
def raw_obsmat(eth_dir) -> np.ndarray:
    """The ETH obsmat read independently of crowdgp."""
    return np.loadtxt(eth_dir / "obsmat.txt")


def test_eth_counts(eth_scene, raw_obsmat):
    assert raw_obsmat.shape == (8908, 8)
    assert eth_scene.present.sum() == 8908
    assert eth_scene.num_peds == 360
    assert len(eth_scene.frames) == 1448
    assert (eth_scene.frames[0], eth_scene.frames[-1]) == (780, 12381)
    assert eth_scene.frames_per_step == 6
    assert eth_scene.seconds_per_step == 0.4
    assert eth_scene.num_goals == 4
    assert eth_scene.reference_image is not None and eth_scene.reference_image.is_file()


def test_eth_frame_grid_shifts_phase(eth_scene):
    """The scene's frame grid: steps of 6, plus two jumps (395 after 3768, 112 after 7979)."""
    gaps = np.diff(eth_scene.frames)
    jumps = {int(eth_scene.frames[i]): int(gaps[i]) for i in np.flatnonzero(gaps % 6 != 0)}
    assert jumps == {3768: 395, 7979: 112}


def test_eth_pixels_are_the_annotation_grid(eth_scene):
    px = eth_scene.px[eth_scene.present]  # (N, 2) as (x=col, y=row)
    np.testing.assert_allclose(px, np.round(px), atol=1e-4)
    col, row = np.round(px).T
    assert (col.min(), col.max()) == (133, 479)
    assert (row.min(), row.max()) == (16, 465)
    assert np.isnan(eth_scene.px[~eth_scene.present]).all()


def test_eth_destinations_in_pixels(eth_scene):
    """(x=col, y=row); the first goal's world x is exactly -20 m, so it is off the pixel grid."""
    dpx = eth_scene.destinations_px
    np.testing.assert_allclose(dpx[1:], [(201, 36), (440, 16), (332, 500)], atol=0.01)
    np.testing.assert_allclose(dpx[0], (307, -165), atol=0.5)
    assert eth_scene.destinations_world[0, 0] == -20.0


def test_eth_ped_order_and_tables(eth_scene, raw_obsmat):
    frames, peds = raw_obsmat[:, 0].astype(int), raw_obsmat[:, 1].astype(int)
    first = {p: frames[peds == p].min() for p in np.unique(peds)}
    expected = sorted(first, key=lambda p: (first[p], p))
    assert eth_scene.ped_ids.tolist() == expected
    # each row of the raw file is in the dense world table at its (frame, ped)
    fi = np.searchsorted(eth_scene.frames, frames)
    pi = np.searchsorted(eth_scene.ped_ids, peds, sorter=np.argsort(eth_scene.ped_ids))
    pi = np.argsort(eth_scene.ped_ids)[pi]
    assert eth_scene.present[fi, pi].all()
    np.testing.assert_array_equal(eth_scene.world[fi, pi], raw_obsmat[:, [2, 4]])


def test_eth_tracks_sorted_by_frame(eth_scene):
    tracks = eth_scene.tracks()
    assert [t.ped_id for t in tracks] == eth_scene.ped_ids.tolist()
    assert sum(len(t) for t in tracks) == 8908
    for t in tracks:
        assert (np.diff(t.frames) == 6).all()
        assert t.px.shape == t.world.shape == (len(t), 2)
    assert np.mean([len(t) for t in tracks]) == pytest.approx(24.7, abs=0.05)


def test_eth_hashes(eth_scene, eth_dir):
    assert set(eth_scene.sha256) == set(HASHED_FILES)
    assert eth_scene.sha256["obsmat.txt"] == sha256_file(eth_dir / "obsmat.txt")
    assert len(eth_scene.data_hash) == 64


def test_simple_h_is_what_the_helpers_use():
    """Guard for the hand-computed pixels above: SIMPLE_H maps (row, col) to (0.05 col, 0.05 row)."""
    assert SIMPLE_H[0, 1] == SIMPLE_H[1, 0] == 0.05 and SIMPLE_H[0, 0] == SIMPLE_H[1, 1] == 0
