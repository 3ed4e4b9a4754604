"""Reader for a scene in the ewap layout (BIWI Walking Pedestrians, also used for UCY exports).

A scene folder holds:

- ``obsmat.txt``: one row per observation, ``frame ped_id pos_x pos_z pos_y v_x v_z v_y`` in
  metres. ``pos_z``/``v_z`` are unused. The velocity columns are central differences (they read
  the *next* position) and are never used by crowdgp: velocities are recomputed from positions
  with backward information only (:mod:`crowdgp.models.features`).
- ``H.txt``: 3x3 homography image (row, col, 1) -> world (x, y, 1).
- ``destinations.txt``: the scene's goals, one ``x y`` per row, metres.
- optional ``groups.txt`` (ids walking together, one group per row) and ``reference.png``.

Rows of ``obsmat.txt`` may come in any order: each row names its frame and pedestrian, so a
shuffled file is the same scene as the sorted one (tested). Every malformed input raises
:class:`crowdgp.errors.DataError` naming the file, line and problem (see :func:`read_scene`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from crowdgp.errors import DataError
from crowdgp.geometry import pixel_to_world, world_to_pixel

#: files whose bytes define the data a model is trained on (their SHA-256 goes into every output)
HASHED_FILES = ("obsmat.txt", "H.txt", "destinations.txt")
OBSMAT_COLUMNS = 8
#: largest |coordinate| accepted, metres and pixels (ETH spans ~30 m and 640 px): beyond it a value
#: is taken as corrupt; squares of such values stay far from float64 overflow
MAX_ABS_COORDINATE = 1e7
#: frames and ids are integers stored as floats: exact below 2**53
MAX_INTEGER = 2.0**53
#: largest condition number of ``H`` accepted (pixels <-> metres both ways stay accurate)
MAX_CONDITION = 1e12


@dataclasses.dataclass(frozen=True)
class Track:
    """One pedestrian's observations, sorted by frame.

    Attributes:
        ped_id: the id in ``obsmat.txt``.
        frames: ``(T,)`` video frame numbers, strictly increasing by ``frames_per_step``.
        px: ``(T, 2)`` positions in pixels, (x=col, y=row).
        world: ``(T, 2)`` positions in metres.
    """

    ped_id: int
    frames: NDArray[np.int64]
    px: NDArray[np.float64]
    world: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.frames)


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A whole scene: tracks, homography, destinations, and dense per-frame tables.

    Dense tables (``F`` frames x ``P`` pedestrians) make per-frame neighbour queries a slice:

    Attributes:
        source: the folder read.
        frames: ``(F,)`` sorted unique annotated frames.
        ped_ids: ``(P,)`` pedestrian ids in order of first appearance (ties by id).
        present: ``(F, P)`` bool, pedestrian p is annotated at frame f.
        px: ``(F, P, 2)`` pixels (x=col, y=row), NaN where absent.
        world: ``(F, P, 2)`` metres, NaN where absent.
        homography: ``(3, 3)`` image (row, col, 1) -> world.
        destinations_world: ``(G, 2)`` metres. destinations_px: ``(G, 2)`` pixels.
        groups: pedestrian ids walking together.
        reference_image: path of ``reference.png`` if present.
        frames_per_step: video frames between consecutive annotations of a track.
        seconds_per_step: seconds per step (from the config).
        sha256: hash of each file in :data:`HASHED_FILES`.
    """

    source: Path
    frames: NDArray[np.int64]
    ped_ids: NDArray[np.int64]
    present: NDArray[np.bool_]
    px: NDArray[np.float64]
    world: NDArray[np.float64]
    homography: NDArray[np.float64]
    destinations_world: NDArray[np.float64]
    destinations_px: NDArray[np.float64]
    groups: tuple[tuple[int, ...], ...]
    reference_image: Path | None
    frames_per_step: int
    seconds_per_step: float
    sha256: dict[str, str]

    @property
    def num_goals(self) -> int:
        return len(self.destinations_px)

    @property
    def num_peds(self) -> int:
        return len(self.ped_ids)

    @property
    def data_hash(self) -> str:
        """One SHA-256 over the hashes of the files the project reads."""
        return combined_hash(self.sha256)

    def ped_index(self, ped_id: int) -> int:
        """Column of ``ped_id`` in the dense tables; a clear error for an unknown id."""
        idx = np.flatnonzero(self.ped_ids == ped_id)
        if idx.size == 0:
            raise DataError(self.source / "obsmat.txt", f"no pedestrian with id {ped_id}")
        return int(idx[0])

    def frame_index(self, frame: int) -> int:
        idx = np.searchsorted(self.frames, frame)
        if idx >= len(self.frames) or self.frames[idx] != frame:
            raise DataError(
                self.source / "obsmat.txt",
                f"frame {frame} is not annotated (frames {self.frames[0]}..{self.frames[-1]})",
            )
        return int(idx)

    def track(self, ped_id: int) -> Track:
        p = self.ped_index(ped_id)
        rows = np.flatnonzero(self.present[:, p])
        return Track(ped_id, self.frames[rows], self.px[rows, p], self.world[rows, p])

    def tracks(self) -> list[Track]:
        return [self.track(int(pid)) for pid in self.ped_ids]

    def to_world(self, px: NDArray) -> NDArray[np.float64]:
        return pixel_to_world(px, self.homography)

    def to_pixels(self, world: NDArray) -> NDArray[np.float64]:
        return world_to_pixel(world, self.homography)


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def combined_hash(hashes: dict[str, str]) -> str:
    text = "".join(f"{name}:{hashes[name]}\n" for name in sorted(hashes))
    return hashlib.sha256(text.encode()).hexdigest()


def _text_lines(path: Path) -> list[str]:
    """The lines of a UTF-8 text file as an editor numbers them (``\n``, ``\r\n`` or ``\r``).

    (``str.splitlines`` would also break at form feeds, ``\x1c``.. and ``\u2028``, so its line
    numbers would not match what a user sees.)
    """
    if not path.is_file():
        raise DataError(path, "file is missing")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(path, f"not a text file ({exc.reason} at byte {exc.start})") from None
    if "\x00" in text:
        raise DataError(path, f"not a text file (NUL byte at character {text.index(chr(0))})")
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")


def _numeric_rows(
    path: Path, ncols: int | None, *, allow_empty: bool = False
) -> tuple[list[list[float]], list[int]]:
    """Parse a whitespace-separated numeric file; errors name the line and the problem.

    Returns:
        the rows (non-blank lines) and the 1-based line number of each.
    """
    rows: list[list[float]] = []
    linenos: list[int] = []
    for lineno, line in enumerate(_text_lines(path), start=1):
        fields = line.split()
        if not fields:
            continue
        if ncols is not None and len(fields) != ncols:
            raise DataError(path, f"expected {ncols} columns, found {len(fields)}", lineno)
        values = []
        for col, token in enumerate(fields, start=1):
            try:
                value = float(token)
            except ValueError:
                raise DataError(path, f"column {col}: non-numeric field {token!r}", lineno) from None
            if not math.isfinite(value):
                raise DataError(path, f"column {col}: value {token!r} is not finite", lineno)
            values.append(value)
        rows.append(values)
        linenos.append(lineno)
    if not rows and not allow_empty:
        raise DataError(path, "file is empty (no data rows)")
    return rows, linenos


def read_homography(path: Path) -> NDArray[np.float64]:
    """``H.txt``: a finite, well-conditioned 3x3 matrix (image (row, col, 1) -> world (x, y, 1))."""
    rows, _ = _numeric_rows(path, None)
    if len(rows) != 3 or any(len(r) != 3 for r in rows):
        shape = f"{len(rows)} rows of {sorted({len(r) for r in rows})} columns"
        raise DataError(path, f"homography must be 3x3, found {shape}")
    h = np.asarray(rows, dtype=np.float64)
    with np.errstate(all="ignore"):
        cond = float(np.linalg.cond(h)) if np.all(np.isfinite(h)) else math.inf
        inverse_ok = bool(np.all(np.isfinite(np.linalg.pinv(h)))) if np.isfinite(cond) else False
    if not np.isfinite(cond) or cond > MAX_CONDITION or not inverse_ok:
        raise DataError(
            path, f"homography is singular or ill-conditioned (condition number {cond:.3g}, "
            f"at most {MAX_CONDITION:.0e} is accepted)"
        )
    return h


def read_destinations(path: Path, homography: NDArray | None = None) -> NDArray[np.float64]:
    """``destinations.txt``: ``(G, 2)`` distinct goals in metres, one ``x y`` per row.

    A destination may lie outside the image (a goal is where people walk to, often beyond the
    camera's view); it must map to a finite pixel through ``H`` (when given) and not repeat an
    earlier row (two equal goals could never both get training pedestrians).
    """
    if not path.is_file():
        raise DataError(path, "file is missing: the scene needs its goals, one 'x y' per row")
    rows, linenos = _numeric_rows(path, 2, allow_empty=True)
    if not rows:
        raise DataError(path, "no destinations: the scene needs at least one goal 'x y' row")
    dest = np.asarray(rows, dtype=np.float64)
    for k, (point, lineno) in enumerate(zip(dest, linenos)):
        if np.max(np.abs(point)) > MAX_ABS_COORDINATE:
            raise DataError(
                path, f"destination {point.tolist()} m is implausibly far (|coordinate| > "
                f"{MAX_ABS_COORDINATE:.0e} m)", lineno
            )
        same = np.flatnonzero(np.all(dest[:k] == point, axis=1))
        if same.size:
            raise DataError(
                path, f"destination {point.tolist()} repeats line {linenos[same[0]]}", lineno
            )
    if homography is not None:
        with np.errstate(all="ignore"):
            px = world_to_pixel(dest, homography)
        bad = np.flatnonzero(~np.all(np.isfinite(px) & (np.abs(px) <= MAX_ABS_COORDINATE), axis=1))
        if bad.size:
            raise DataError(
                path, f"destination {dest[bad[0]].tolist()} m maps to pixel "
                f"{px[bad[0]].tolist()} through H (at infinity or implausibly far)",
                linenos[bad[0]],
            )
    return dest


def read_groups(path: Path) -> tuple[tuple[int, ...], ...]:
    """Optional ``groups.txt``: non-negative integer pedestrian ids, one group per row."""
    if not path.is_file():
        return ()
    groups = []
    for lineno, row in enumerate(_text_lines(path), start=1):
        fields = row.split()
        if not fields:
            continue
        ids = []
        for token in fields:
            try:
                value = float(token)
            except ValueError:
                raise DataError(path, f"non-numeric pedestrian id {token!r}", lineno) from None
            if not (math.isfinite(value) and value == round(value) and 0 <= value < MAX_INTEGER):
                raise DataError(
                    path, f"pedestrian id {token!r} is not a non-negative integer", lineno
                )
            ids.append(int(value))
        groups.append(tuple(ids))
    return tuple(groups)


def read_scene(folder: str | Path, *, seconds_per_step: float = 0.4) -> Scene:
    """Read a scene folder in the ewap layout; see the module docstring for the files.

    Rows of ``obsmat.txt`` may come in any order (each row names its frame and pedestrian): a
    shuffled file gives the same scene as the sorted one. Blank lines are skipped; line numbers in
    errors count every line (``\n``, ``\r\n`` or ``\r`` endings) as an editor does.

    Args:
        folder: the scene folder (e.g. ``.../ewap/seq_eth``).
        seconds_per_step: time between consecutive annotations (config ``seconds_per_step``).

    Raises:
        DataError: naming file, line and problem for any malformed input: wrong column count,
            non-numeric or non-finite values, frames or ids that are not non-negative integers
            below 2**53, a (frame, pedestrian) row that repeats, a gap inside a track other than
            the scene's frames per step, positions beyond :data:`MAX_ABS_COORDINATE` (metres or
            pixels) or at infinity through ``H``, a singular or non-3x3 ``H``, missing, repeated
            or unmappable destinations.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(folder, "scene folder does not exist")
    if not math.isfinite(seconds_per_step) or seconds_per_step <= 0:
        raise DataError(folder, f"seconds_per_step must be positive, got {seconds_per_step!r}")
    obsmat = folder / "obsmat.txt"
    rows, linenos = _numeric_rows(obsmat, OBSMAT_COLUMNS, allow_empty=True)
    if not rows:
        raise DataError(obsmat, "empty scene: no observations")
    homography = read_homography(folder / "H.txt")
    destinations_world = read_destinations(folder / "destinations.txt", homography)

    table = np.asarray(rows, dtype=np.float64)
    lines = np.asarray(linenos, dtype=np.int64)
    frame_f, ped_f = table[:, 0], table[:, 1]
    for name, col in (("frame", frame_f), ("pedestrian id", ped_f)):
        bad = np.flatnonzero((col != np.round(col)) | (col < 0) | (col >= MAX_INTEGER))
        if bad.size:
            raise DataError(
                obsmat,
                f"{name} must be a non-negative integer below 2**53, got {col[bad[0]]!r}",
                int(lines[bad[0]]),
            )
    world_all = table[:, [2, 4]]
    far = np.flatnonzero(np.max(np.abs(world_all), axis=1) > MAX_ABS_COORDINATE)
    if far.size:
        raise DataError(
            obsmat, f"position {world_all[far[0]].tolist()} m is implausibly far (|coordinate| "
            f"> {MAX_ABS_COORDINATE:.0e} m; a corrupt value?)", int(lines[far[0]])
        )
    # any row order: sort by (pedestrian, frame), stably, so a repeat names its first line
    order = np.lexsort((frame_f, ped_f))
    table, lines, world_all = table[order], lines[order], world_all[order]
    frames_all = table[:, 0].astype(np.int64)
    peds_all = table[:, 1].astype(np.int64)

    frames_per_step = _check_tracks(obsmat, frames_all, peds_all, lines)

    with np.errstate(all="ignore"):
        px_all = world_to_pixel(world_all, homography)
    bad = np.flatnonzero(~np.all(np.isfinite(px_all) & (np.abs(px_all) <= MAX_ABS_COORDINATE), axis=1))
    if bad.size:
        b = int(bad[np.argmin(lines[bad])])
        raise DataError(
            obsmat, f"position {world_all[b].tolist()} m maps to pixel {px_all[b].tolist()} "
            "through H (at infinity or implausibly far)", int(lines[b])
        )

    frames = np.unique(frames_all)
    # first appearance of each pedestrian (rows are sorted by pedestrian, then frame)
    starts = np.flatnonzero(np.r_[True, peds_all[1:] != peds_all[:-1]])
    first_ids, first_frames = peds_all[starts], frames_all[starts]
    ped_ids = first_ids[np.lexsort((first_ids, first_frames))]
    col_of = {int(p): i for i, p in enumerate(ped_ids)}

    fi = np.searchsorted(frames, frames_all)
    pi = np.asarray([col_of[int(p)] for p in peds_all])
    present = np.zeros((len(frames), len(ped_ids)), dtype=bool)
    world = np.full((len(frames), len(ped_ids), 2), np.nan)
    px = np.full_like(world, np.nan)
    present[fi, pi] = True
    world[fi, pi] = world_all
    px[fi, pi] = px_all

    hashes = {name: sha256_file(folder / name) for name in HASHED_FILES}
    reference = folder / "reference.png"
    return Scene(
        source=folder,
        frames=frames,
        ped_ids=ped_ids,
        present=present,
        px=px,
        world=world,
        homography=homography,
        destinations_world=destinations_world,
        destinations_px=world_to_pixel(destinations_world, homography),
        groups=read_groups(folder / "groups.txt"),
        reference_image=reference if reference.is_file() else None,
        frames_per_step=frames_per_step,
        seconds_per_step=float(seconds_per_step),
        sha256=hashes,
    )


def _check_tracks(path: Path, frames: NDArray, peds: NDArray, lines: NDArray) -> int:
    """Check each track and infer the frames per step from its gaps.

    Rows are sorted by (pedestrian, frame), ties in file order. A (frame, pedestrian) pair must not
    repeat, and every gap inside a track must equal the scene's frames per step (the most common
    gap; ties: the smallest).
    """
    same_ped = peds[1:] == peds[:-1]
    gaps = frames[1:] - frames[:-1]
    repeat = np.flatnonzero(same_ped & (gaps == 0))
    if repeat.size:
        r = int(repeat[np.argmin(lines[repeat + 1])])
        raise DataError(
            path,
            f"pedestrian {int(peds[r])}: frame {int(frames[r])} repeats (first on line "
            f"{int(lines[r])})",
            int(lines[r + 1]),
        )
    inside = np.flatnonzero(same_ped)
    if inside.size == 0:
        raise DataError(path, "cannot infer frames per step: no pedestrian has two observations")
    values, counts = np.unique(gaps[inside], return_counts=True)
    step = int(values[np.argmax(counts)])
    wrong = inside[gaps[inside] != step]
    if wrong.size:
        # the wrong gap whose two rows are both read first (top-down), reported at the later one
        seen = np.maximum(lines[wrong], lines[wrong + 1])
        w = int(wrong[np.argmin(seen)])
        raise DataError(
            path,
            f"pedestrian {int(peds[w])}: gap of {int(gaps[w])} frames inside the track, from "
            f"frame {int(frames[w])} (line {int(lines[w])}) to frame {int(frames[w + 1])} (line "
            f"{int(lines[w + 1])}), expected {step} (the scene's frames per step)",
            int(max(lines[w], lines[w + 1])),
        )
    return step
