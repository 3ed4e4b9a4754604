"""Property-based campaign (hypothesis) on the ewap reader and the preprocessing.

Every generated scene folder is read by :func:`crowdgp.scene.read_scene` and, when it reads, fed
through the preprocessing (:mod:`crowdgp.models.features`: grids, training pairs, true goals,
split; :func:`crowdgp.inference.crowd.observe_crowd`). The rule checked everywhere: either the
correct result, or a :class:`crowdgp.errors.DataError` that names the file, the line (where a line
is at fault) and the problem. Any other exception (an ``IndexError`` from NumPy, a
``LinAlgError``, ...) fails the test; so does a wrong result where the right one is known.

Decisions the campaign pins down:

- rows of ``obsmat.txt`` in any order (shuffled, reversed, by pedestrian) give the same scene as
  the sorted file; blank lines and ``\\n``/``\\r\\n``/``\\r`` line endings change nothing;
- a duplicated row (same frame and pedestrian) is an error at the later copy's line;
- a truncated file either fails at its last (partial) line or, when the cut falls inside the
  unused last column (``v_y``) or at a line end, gives the scene of the rows that are whole;
- destinations may lie outside the image (far away is a direction); a repeated destination,
  one beyond 1e7 m or one at infinity through ``H`` is an error naming its line.

CI runs the ``crowdgp-ci`` profile: a fixed number of examples per property, derandomised
(the same cases on every run), no example database. ``test_zz_case_count`` (last in the file)
checks and prints the number of generated cases that ran.
"""

from __future__ import annotations

import functools
import math
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from crowdgp.inference.crowd import observe_crowd
from crowdgp.models.features import all_grids, train_split, training_pairs, true_goals
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scenes import SIMPLE_H

from crowdgp.config import Config
from crowdgp.errors import DataError
from crowdgp.geometry import world_to_pixel
from crowdgp.scene import MAX_ABS_COORDINATE, read_scene

settings.register_profile(
    "crowdgp-ci",
    max_examples=120,
    derandomize=True,
    database=None,
    deadline=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
CI = settings.get_profile("crowdgp-ci")

#: generated cases run, per property (checked and printed by ``test_zz_case_count``)
CASES: Counter[str] = Counter()
#: what each property must at least have run in the CI profile
MIN_CASES: dict[str, int] = {}


def campaign(max_examples: int):
    """Decorator (under ``@given``): the CI profile with ``max_examples``, and a case counter."""

    def wrap(fn):
        MIN_CASES[fn.__name__] = max_examples // 2  # hypothesis may stop early on small spaces

        @functools.wraps(fn)
        def counted(*args, **kwargs):
            CASES[fn.__name__] += 1
            return fn(*args, **kwargs)

        return settings(CI, max_examples=max_examples)(counted)

    return wrap


# --------------------------------------------------------------------------- scenes as text

DEST = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]])
OBSMAT = "obsmat.txt"


def _fmt(v: float) -> str:
    return repr(float(v))


def obsmat_line(frame: int, ped: int, x: float, y: float) -> str:
    """A row ``frame ped x z y vx vz vy`` (exact: floats by repr)."""
    return " ".join([str(frame), str(ped), _fmt(x), "0.0", _fmt(y), "0.0", "0.0", "0.0"])


@st.composite
def tracks(draw, max_peds: int = 6, max_len: int = 8, min_len: int = 1):
    """``{id: (start_frame, (T, 2) world metres)}`` plus the frames per step.

    Coordinates up to 1e5 m (huge but accepted), standing pedestrians, one-point tracks and a
    single pedestrian all occur.
    """
    fps = draw(st.sampled_from([1, 6, 10]))
    n = draw(st.integers(1, max_peds))
    ids = draw(st.lists(st.integers(0, 10**6), min_size=n, max_size=n, unique=True))
    scale = draw(st.sampled_from([1.0, 20.0, 1e3, 1e5]))
    coord = st.floats(-scale, scale, allow_nan=False, allow_infinity=False)
    out = {}
    for pid in ids:
        length = draw(st.integers(min_len, max_len))
        start = fps * draw(st.integers(0, 12))
        x0, y0 = draw(coord), draw(coord)
        speed = draw(st.sampled_from([0.0, 0.3, 1.0]))
        vx, vy = draw(st.floats(-1, 1)), draw(st.floats(-1, 1))
        steps = np.arange(length)[:, None]
        out[pid] = (start, np.array([x0, y0]) + speed * np.array([vx, vy]) * steps)
    return out, fps


def rows_of(trk: dict, fps: int) -> list[tuple[int, int, float, float]]:
    """Rows sorted by (frame, id), as the ewap files are."""
    rows = [
        (start + fps * k, pid, float(x), float(y))
        for pid, (start, pos) in trk.items()
        for k, (x, y) in enumerate(pos)
    ]
    return sorted(rows, key=lambda r: (r[0], r[1]))


def write_folder(folder: Path, lines: list[str], *, h=SIMPLE_H, dest=DEST, newline="\n",
                 h_text: str | None = None, dest_text: str | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / OBSMAT).write_bytes((newline.join(lines) + newline).encode())
    (folder / "H.txt").write_text(
        h_text if h_text is not None else "\n".join(" ".join(map(_fmt, r)) for r in np.atleast_2d(h)) + "\n"
    )
    (folder / "destinations.txt").write_text(
        dest_text if dest_text is not None else "\n".join(f"{_fmt(x)} {_fmt(y)}" for x, y in dest) + "\n"
    )
    return folder


def outcome(folder: Path):
    """The scene, or the DataError (anything else propagates and fails the test)."""
    try:
        return read_scene(folder)
    except DataError as err:
        check_error(err, folder)
        return err


def check_error(err: DataError, folder: Path, *, file: str | None = None, line: int | None = None,
                words: tuple[str, ...] = ()) -> None:
    """A clear error: it names a file of the folder (``file`` if given), its line, the problem."""
    msg = str(err)
    assert err.path is not None and str(err.path) in msg
    assert err.path == folder or err.path.parent == folder, msg
    if file is not None:
        assert err.path.name == file, msg
    if err.line is not None:
        assert f", line {err.line}: " in msg
    if line is not None:
        assert err.line == line, msg
    assert err.problem and err.problem in msg
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"


def expected_tables(trk: dict, fps: int):
    """frames, ped_ids, present, world of a set of tracks, computed independently of the reader."""
    frames = np.unique([start + fps * k for start, pos in trk.values() for k in range(len(pos))])
    firsts = sorted((start, pid) for pid, (start, _) in trk.items())
    ped_ids = np.array([pid for _, pid in firsts], dtype=np.int64)
    present = np.zeros((len(frames), len(ped_ids)), bool)
    world = np.full((len(frames), len(ped_ids), 2), np.nan)
    for p, pid in enumerate(ped_ids):
        start, pos = trk[int(pid)]
        fi = np.searchsorted(frames, start + fps * np.arange(len(pos)))
        present[fi, p] = True
        world[fi, p] = pos
    return frames, ped_ids, present, world


def assert_same_scene(a, b) -> None:
    for name in ("frames", "ped_ids", "present", "px", "world", "destinations_px"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.frames_per_step == b.frames_per_step


CONFIGS = st.builds(
    lambda m, w, k: Config(grid_size=m, window_px=w, goal_heading_steps=k),
    st.integers(1, 4), st.sampled_from([10.0, 80.0, 1e4]), st.integers(1, 6),
)


def check_preprocessing(scene, config: Config, trk: dict) -> None:
    """Grids, pairs, true goals, split and the observed crowd of every frame: right or DataError."""
    m2 = config.num_cells
    grids = all_grids(scene, config)
    assert grids.shape == (len(scene.frames), scene.num_peds, m2)
    assert np.all(grids >= 0) and np.all(grids == np.round(grids))
    count = scene.present.sum(axis=1)
    assert np.all(grids.sum(-1) <= np.maximum(count - 1, 0)[:, None])
    assert np.all(grids[~scene.present] == 0)

    pairs = training_pairs(scene, scene.ped_ids, config, grids)
    assert len(pairs.velocities) == sum(max(len(p) - 1, 0) for _, p in trk.values())
    assert np.all(np.isfinite(pairs.velocities)) and np.all(np.isfinite(pairs.grids))
    for pid in scene.ped_ids:
        sel = pairs.ped_ids == pid
        track = scene.track(int(pid))
        np.testing.assert_array_equal(pairs.velocities[sel], np.diff(track.px, axis=0))
        np.testing.assert_array_equal(pairs.frames[sel], track.frames[:-1])

    goals = true_goals(scene, scene.ped_ids, config.goal_heading_steps)
    lengths = np.array([len(trk[int(p)][1]) for p in scene.ped_ids])
    # no goal: a single observation, or a track that never moves (no heading at all)
    still = np.array([bool(np.all(scene.track(int(p)).px == scene.track(int(p)).px[0])) for p in scene.ped_ids])
    assert np.all((goals == -1) == ((lengths < 2) | still))
    assert np.all(goals < scene.num_goals)

    for num_train in (1, scene.num_peds - 1, scene.num_peds):
        try:
            split = train_split(scene, num_train)
        except DataError as err:
            check_error(err, scene.source, file=OBSMAT)
        else:
            assert split.test_start_frame in scene.frames
            last = max(scene.track(int(p)).frames[-1] for p in split.train_ids)
            assert split.test_start_frame > last

    for fi, frame in enumerate(scene.frames.tolist()):
        try:
            crowd = observe_crowd(scene, frame)
        except DataError as err:
            check_error(err, scene.source)
            assert fi == 0 or not np.any(scene.present[fi] & scene.present[fi - 1])
            continue
        want = scene.ped_ids[scene.present[fi] & scene.present[fi - 1]]
        np.testing.assert_array_equal(crowd.agent_ids, want)
        assert crowd.frames[-1] == frame and np.all(crowd.frames <= frame)  # nothing later
        np.testing.assert_array_equal(crowd.current_px, scene.px[fi, [scene.ped_index(int(p)) for p in want]])
        assert np.all(np.isfinite(crowd.last_velocity_px))
        assert np.all(np.isfinite(crowd.history_px[crowd.observed]))
        assert np.all(np.isnan(crowd.history_px[~crowd.observed]))


# --------------------------------------------------------------------------- valid scenes


@given(tracks(), CONFIGS, st.sampled_from(["\n", "\r\n", "\r"]))
@campaign(150)
def test_generated_scene_reads_exactly_and_preprocesses(data, config, newline):
    """Random scenes (1-6 pedestrians, one-point tracks, standing people, 1e5 m coordinates)."""
    trk, fps = data
    lines = [obsmat_line(*r) for r in rows_of(trk, fps)]
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_folder(Path(tmp), lines, newline=newline)
        result = outcome(folder)
        if all(len(p) < 2 for _, p in trk.values()):
            assert isinstance(result, DataError) and "frames per step" in str(result)
            return
        assert not isinstance(result, DataError), result
        frames, ped_ids, present, world = expected_tables(trk, fps)
        np.testing.assert_array_equal(result.frames, frames)
        np.testing.assert_array_equal(result.ped_ids, ped_ids)
        np.testing.assert_array_equal(result.present, present)
        np.testing.assert_array_equal(result.world, world)
        np.testing.assert_array_equal(result.px[present], world_to_pixel(world[present], SIMPLE_H))
        assert result.frames_per_step == fps
        check_preprocessing(result, config, trk)


def valid_base(draw_tracks):
    """Tracks that give a readable scene with at least two pedestrians of two points or more."""
    return draw_tracks.filter(
        lambda d: sum(len(p) >= 2 for _, p in d[0].values()) >= 2
    )


BASE = valid_base(tracks(max_peds=5, max_len=6, min_len=2))


@given(BASE, st.randoms(use_true_random=False), st.integers(0, 4), st.sampled_from(["\n", "\r\n"]))
@campaign(120)
def test_shuffled_rows_and_blank_lines_give_the_same_scene(data, rnd, blanks, newline):
    trk, fps = data
    lines = [obsmat_line(*r) for r in rows_of(trk, fps)]
    shuffled = lines[:]
    rnd.shuffle(shuffled)
    for _ in range(blanks):
        shuffled.insert(rnd.randrange(len(shuffled) + 1), rnd.choice(["", "   ", "\t"]))
    with tempfile.TemporaryDirectory() as tmp:
        a = read_scene(write_folder(Path(tmp) / "sorted", lines))
        b = read_scene(write_folder(Path(tmp) / "shuffled", shuffled, newline=newline))
        assert_same_scene(a, b)


@given(BASE, st.data())
@campaign(120)
def test_duplicated_row_is_an_error_at_the_later_copy(data, draw):
    trk, fps = data
    lines = [obsmat_line(*r) for r in rows_of(trk, fps)]
    i = draw.draw(st.integers(0, len(lines) - 1), "row")
    j = draw.draw(st.integers(0, len(lines)), "insert at")
    copy = lines[i]
    if draw.draw(st.booleans(), "same frame and id, other position"):
        fields = copy.split()
        fields[2] = _fmt(float(fields[2]) + 1.0)
        copy = " ".join(fields)
    edited = lines[:j] + [copy] + lines[j:]
    later = max(j, i + (1 if j <= i else 0)) + 1  # 1-based line of the later copy
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_folder(Path(tmp), edited)
        with pytest.raises(DataError) as err:
            read_scene(folder)
        check_error(err.value, folder, file=OBSMAT, line=later, words=("repeats",))


@given(BASE, st.data())
@campaign(120)
def test_extra_or_missing_columns(data, draw):
    trk, fps = data
    lines = [obsmat_line(*r) for r in rows_of(trk, fps)]
    i = draw.draw(st.integers(0, len(lines) - 1), "row")
    fields = lines[i].split()
    delta = draw.draw(st.sampled_from([-8, -7, -5, -1, 1, 2, 10]), "columns added")
    fields = fields[: 8 + delta] if delta < 0 else fields + ["1.0"] * delta
    lines[i] = " ".join(fields)
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_folder(Path(tmp), lines)
        if not fields:  # the row became blank: a shorter, valid or invalid, file
            outcome(folder)
            return
        with pytest.raises(DataError) as err:
            read_scene(folder)
        check_error(err.value, folder, file=OBSMAT, line=i + 1,
                    words=(f"expected 8 columns, found {len(fields)}",))


BAD_TOKENS = st.one_of(
    st.sampled_from(["nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e999", "-1e400", "abc",
                     "1,5", "--1", "1..2", "0x10", "1e", "+", "١e999", "nan(0)", "∞"]),
    st.text(alphabet="0123456789.eE+-xnaif,#", min_size=1, max_size=6).filter(
        lambda t: not _is_finite_number(t)
    ),
)


def _is_finite_number(token: str) -> bool:
    try:
        return math.isfinite(float(token))
    except ValueError:
        return False


@given(BASE, st.data(), BAD_TOKENS)
@campaign(150)
def test_non_numeric_and_non_finite_tokens(data, draw, token):
    trk, fps = data
    lines = [obsmat_line(*r) for r in rows_of(trk, fps)]
    i = draw.draw(st.integers(0, len(lines) - 1), "row")
    col = draw.draw(st.integers(0, 7), "column")
    fields = lines[i].split()
    fields[col] = token
    lines[i] = " ".join(fields)
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_folder(Path(tmp), lines)
        with pytest.raises(DataError) as err:
            read_scene(folder)
        check_error(err.value, folder, file=OBSMAT, line=i + 1, words=(f"column {col + 1}",))


@given(BASE, st.data())
@campaign(120)
def test_bad_frames_and_ids(data, draw):
    """Negative, fractional or beyond-2**53 frames and ids; huge positions."""
    trk, fps = data
    lines = [obsmat_line(*r) for r in rows_of(trk, fps)]
    i = draw.draw(st.integers(0, len(lines) - 1), "row")
    col = draw.draw(st.sampled_from([0, 1, 2, 4]), "column")
    if col in (0, 1):
        value = draw.draw(st.sampled_from(["-1", "-6", "-1e9", "0.5", "6.25", "1e16", "9007199254740992",
                                           "1e300"]), "value")
        words = ("frame" if col == 0 else "pedestrian id", "non-negative integer")
    else:
        value = draw.draw(st.sampled_from(["1e8", "-3e7", "1e300", "-1.7976931348623157e308"]), "value")
        words = ("implausibly far",)
    fields = lines[i].split()
    fields[col] = value
    lines[i] = " ".join(fields)
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_folder(Path(tmp), lines)
        with pytest.raises(DataError) as err:
            read_scene(folder)
        check_error(err.value, folder, file=OBSMAT, line=i + 1, words=words)


@given(BASE, st.data())
@campaign(150)
def test_truncated_obsmat(data, draw):
    trk, fps = data
    lines = [obsmat_line(*r) for r in rows_of(trk, fps)]
    text = "\n".join(lines) + "\n"
    cut = draw.draw(st.integers(0, len(text)), "cut at")
    head = text[:cut]
    whole = head.split("\n")[:-1]  # lines that still end in a newline
    partial = head.split("\n")[-1]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "cut"
        folder.mkdir()
        (folder / OBSMAT).write_text(head)
        (folder / "H.txt").write_text("\n".join(" ".join(map(_fmt, r)) for r in SIMPLE_H))
        (folder / "destinations.txt").write_text("\n".join(f"{x} {y}" for x, y in DEST))
        result = outcome(folder)
        n_fields = len(partial.split())
        if 0 < n_fields < 8 or (n_fields == 8 and not _is_finite_number(partial.split()[-1])):
            # the cut line is short (or its last token cut to nonsense): named, never dropped
            assert isinstance(result, DataError), "a truncated last line was accepted"
            check_error(result, folder, file=OBSMAT, line=len(whole) + 1)
            return
        # the cut fell at a line end or inside v_y (unused): the scene of the whole rows
        keep = whole + ([lines[len(whole)]] if n_fields == 8 else [])
        reference = outcome(write_folder(Path(tmp) / "whole", keep))
        if isinstance(reference, DataError):
            assert isinstance(result, DataError) and result.problem == reference.problem
        else:
            assert not isinstance(result, DataError), result
            assert_same_scene(result, reference)


@given(BASE, st.binary(min_size=1, max_size=8), st.data())
@campaign(100)
def test_garbage_bytes_anywhere(data, garbage, draw):
    """Random bytes (NUL, invalid UTF-8, control characters) spliced into obsmat.txt."""
    trk, fps = data
    raw = ("\n".join(obsmat_line(*r) for r in rows_of(trk, fps)) + "\n").encode()
    at = draw.draw(st.integers(0, len(raw)), "at")
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_folder(Path(tmp), [])
        (folder / OBSMAT).write_bytes(raw[:at] + garbage + raw[at:])
        result = outcome(folder)
        if not isinstance(result, DataError):
            assert np.all(np.isfinite(result.px[result.present]))


# --------------------------------------------------------------------------- H and destinations


FINITE = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
MATRICES = st.one_of(
    st.lists(FINITE, min_size=9, max_size=9).map(lambda v: np.array(v).reshape(3, 3)),
    st.tuples(st.lists(FINITE, min_size=3, max_size=3), st.lists(FINITE, min_size=3, max_size=3)).map(
        lambda uv: np.outer(uv[0], uv[1])  # rank 1
    ),
    st.just(np.zeros((3, 3))),
    st.just(np.diag([0.05, 0.05, 0.0])),  # every point at infinity
    st.just(np.array([[0.0, 0.05, 0.0], [0.05, 0.0, 0.0], [1.0, 1.0, 1.0]])),  # a line at infinity
    st.floats(1e-300, 1e300).map(lambda s: s * SIMPLE_H),
)
SHAPES = st.sampled_from([(3, 3), (2, 3), (3, 2), (4, 4), (1, 9), (9, 1), (3, 4)])


@given(BASE, MATRICES, SHAPES)
@campaign(150)
def test_homography_singular_or_not_3x3(data, h, shape):
    trk, fps = data
    lines = [obsmat_line(*r) for r in rows_of(trk, fps)]
    if shape != (3, 3):
        h = np.resize(h, shape)
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_folder(Path(tmp), lines, h=h)
        result = outcome(folder)
        if shape != (3, 3):
            assert isinstance(result, DataError)
            check_error(result, folder, file="H.txt", words=("3x3",))
            return
        if isinstance(result, DataError):
            return  # checked by outcome: a clear error naming H.txt, destinations or obsmat
        px = result.px[result.present]
        assert np.all(np.isfinite(px)) and np.all(np.abs(px) <= MAX_ABS_COORDINATE)
        assert np.all(np.isfinite(result.destinations_px))
        assert np.linalg.cond(result.homography) <= 1e12


DEST_POINTS = st.lists(
    st.tuples(st.floats(-1e8, 1e8, allow_nan=False), st.floats(-1e8, 1e8, allow_nan=False)),
    min_size=1, max_size=5,
)


@given(BASE, DEST_POINTS, st.data())
@campaign(120)
def test_destinations_outside_the_scene_repeated_or_far(data, dest, draw):
    trk, fps = data
    lines = [obsmat_line(*r) for r in rows_of(trk, fps)]
    dest = np.array(dest)
    if len(dest) > 1 and draw.draw(st.booleans(), "repeat one"):
        dest = np.vstack([dest, dest[draw.draw(st.integers(0, len(dest) - 1), "which")]])
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_folder(Path(tmp), lines, dest=dest)
        result = outcome(folder)
        far_m = np.max(np.abs(dest), axis=1) > MAX_ABS_COORDINATE
        repeated = np.array([any(np.array_equal(dest[k], dest[j]) for j in range(k))
                             for k in range(len(dest))])
        far_px = np.max(np.abs(world_to_pixel(dest, SIMPLE_H)), axis=1) > MAX_ABS_COORDINATE
        if (far_m | repeated).any() or far_px.any():
            # rows are checked in order (far in metres, repeat), then all mapped through H
            bad = far_m | repeated if (far_m | repeated).any() else far_px
            assert isinstance(result, DataError)
            check_error(result, folder, file="destinations.txt", line=int(np.argmax(bad)) + 1)
            return
        assert not isinstance(result, DataError), result
        np.testing.assert_array_equal(result.destinations_world, dest)
        goals = true_goals(result, result.ped_ids, 5)
        still = np.array([bool(np.all(result.track(int(p)).px == result.track(int(p)).px[0])) for p in result.ped_ids])
        assert np.all(((goals >= 0) | still) & (goals < len(dest)))


@given(st.integers(150, 200), st.floats(0.5, 30.0), st.integers(0, 2**31 - 1))
@campaign(60)
def test_a_frame_with_200_agents(n, spread, seed):
    """Up to 200 agents in every frame: grids count each other, the crowd holds them all."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(0, spread, size=(n, 2))
    trk = {pid: (0, start[pid] + 0.1 * np.arange(3)[:, None]) for pid in range(n)}
    lines = [obsmat_line(*r) for r in rows_of(trk, 6)]
    config = Config()
    with tempfile.TemporaryDirectory() as tmp:
        scene = read_scene(write_folder(Path(tmp), lines))
        grids = all_grids(scene, config)
        px = scene.px[0]
        half = config.window_px / 2
        off = px[None, :, :] - px[:, None, :]
        inside = np.all((off >= -half) & (off < half), axis=-1) & ~np.eye(n, dtype=bool)
        np.testing.assert_array_equal(grids[0].sum(-1), inside.sum(1))
        crowd = observe_crowd(scene, int(scene.frames[2]))
        assert crowd.num_agents == n and crowd.history_px.shape == (n, 3, 2)


@given(st.lists(st.text(alphabet="0123456789.-e x\tnaif", max_size=12), min_size=1, max_size=5))
@campaign(80)
def test_groups_file(rows):
    """``groups.txt``: integer ids or a clear error at the line."""
    trk = {1: (0, np.zeros((2, 2))), 2: (0, np.ones((2, 2)))}
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_folder(Path(tmp), [obsmat_line(*r) for r in rows_of(trk, 6)])
        (folder / "groups.txt").write_text("\n".join(rows) + "\n")
        result = outcome(folder)
        if isinstance(result, DataError):
            check_error(result, folder, file="groups.txt")
            assert result.line is not None
        else:
            want = [tuple(int(float(t)) for t in r.split()) for r in rows if r.split()]
            assert list(result.groups) == want


# --------------------------------------------------------------------------- crowd arguments


def test_observe_crowd_rejects_bad_arguments(tmp_path):
    """Empty or repeating universes, unknown ids, a history too short for a velocity, bad goals."""
    trk = {1: (0, np.arange(8.0)[:, None] * [1.0, 0.5]), 2: (0, 5 + np.arange(8.0)[:, None] * [0.5, 1.0])}
    scene = read_scene(write_folder(tmp_path, [obsmat_line(*r) for r in rows_of(trk, 6)]))
    frame = int(scene.frames[4])
    for universe, words in (([], "empty universe"), ([1, 1], "twice"), ([1, 99], "no pedestrian with id 99")):
        with pytest.raises(DataError) as err:
            observe_crowd(scene, frame, universe=np.asarray(universe))
        check_error(err.value, tmp_path, file=OBSMAT, words=(words,))
    for bad in (0, 1, 2.5):
        with pytest.raises(ValueError, match="max_history"):
            observe_crowd(scene, frame, max_history=bad)
    for goal in (None, -1, 4, 1.5, True):
        with pytest.raises(DataError) as err:
            observe_crowd(scene, frame, robot=1, robot_goal=goal)
        check_error(err.value, tmp_path, file="destinations.txt", words=("robot goal",))
    with pytest.raises(DataError, match="not annotated"):
        observe_crowd(scene, frame + 1)
    with pytest.raises(DataError, match="the first: no history"):
        observe_crowd(scene, int(scene.frames[0]))
    crowd = observe_crowd(scene, frame, max_history=2, robot=2, robot_goal=3)
    assert crowd.history_px.shape == (2, 2, 2) and crowd.robot == 1 and crowd.robot_goal == 3


def test_train_split_rejects_bad_sizes(tmp_path):
    trk = {p: (0, np.full((3, 2), float(p))) for p in (1, 2, 3)}
    scene = read_scene(write_folder(tmp_path, [obsmat_line(*r) for r in rows_of(trk, 6)]))
    for n, words in ((0, "positive integer"), (-1, "positive integer"), (3, "leaves no test"),
                     (2, "no frames after")):
        with pytest.raises(DataError) as err:
            train_split(scene, n)
        check_error(err.value, tmp_path, file=OBSMAT, words=(words,))


# --------------------------------------------------------------------------- the count


def test_zz_case_count():
    """Every property ran its generated cases (run last: pytest keeps the file's order)."""
    if not CASES:
        pytest.skip("no property of this file ran in this session")
    short = {name: CASES[name] for name in CASES if CASES[name] < MIN_CASES[name]}
    assert not short, f"properties ran too few cases: {short} (minimum {MIN_CASES})"
    total = sum(CASES.values())
    print(f"\nhypothesis campaign: {total} generated cases over {len(CASES)} properties: {dict(CASES)}")
