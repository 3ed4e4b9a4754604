"""Reader for a scene in the ewap layout (BIWI Walking Pedestrians, also used for UCY exports).

A scene folder holds:

- ``obsmat.txt``: one row per observation, ``frame ped_id pos_x pos_z pos_y v_x v_z v_y`` in
  metres. ``pos_z``/``v_z`` are unused. The velocity columns are central differences (they read
  the *next* position) and are never used by crowdgp: velocities are recomputed from positions
  with backward information only (:mod:`crowdgp.models.features`).
- ``H.txt``: 3x3 homography image (row, col, 1) -> world (x, y, 1).
- ``destinations.txt``: the scene's goals, one ``x y`` per row, metres.
- optional ``groups.txt`` (ids walking together, one group per row) and ``reference.png``.

Every malformed input raises :class:`crowdgp.errors.DataError` naming the file, line and problem.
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


def _numeric_rows(path: Path, ncols: int | None, *, allow_empty: bool = False) -> list[list[float]]:
    """Parse a whitespace-separated numeric file; errors name the line and the problem."""
    if not path.is_file():
        raise DataError(path, "file is missing")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(path, f"not a text file ({exc.reason} at byte {exc.start})") from None
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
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
    if not rows and not allow_empty:
        raise DataError(path, "file is empty (no data rows)")
    return rows


def read_homography(path: Path) -> NDArray[np.float64]:
    rows = _numeric_rows(path, None)
    if len(rows) != 3 or any(len(r) != 3 for r in rows):
        shape = f"{len(rows)} rows of {sorted({len(r) for r in rows})} columns"
        raise DataError(path, f"homography must be 3x3, found {shape}")
    h = np.asarray(rows, dtype=np.float64)
    cond = np.linalg.cond(h)
    if not np.isfinite(cond) or cond > 1e12:
        raise DataError(path, f"homography is singular (condition number {cond:.3g})")
    return h


def read_destinations(path: Path) -> NDArray[np.float64]:
    if not path.is_file():
        raise DataError(path, "file is missing: the scene needs its goals, one 'x y' per row")
    rows = _numeric_rows(path, 2, allow_empty=True)
    if not rows:
        raise DataError(path, "no destinations: the scene needs at least one goal 'x y' row")
    return np.asarray(rows, dtype=np.float64)


def read_groups(path: Path) -> tuple[tuple[int, ...], ...]:
    if not path.is_file():
        return ()
    groups = []
    for lineno, row in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        fields = row.split()
        if not fields:
            continue
        try:
            groups.append(tuple(int(float(f)) for f in fields))
        except ValueError:
            raise DataError(path, f"non-numeric pedestrian id in {row!r}", lineno) from None
    return tuple(groups)


def read_scene(folder: str | Path, *, seconds_per_step: float = 0.4) -> Scene:
    """Read a scene folder in the ewap layout; see the module docstring for the files.

    Args:
        folder: the scene folder (e.g. ``.../ewap/seq_eth``).
        seconds_per_step: time between consecutive annotations (config ``seconds_per_step``).

    Raises:
        DataError: naming file, line and problem for any malformed input.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(folder, "scene folder does not exist")
    obsmat = folder / "obsmat.txt"
    rows = _numeric_rows(obsmat, OBSMAT_COLUMNS, allow_empty=True)
    if not rows:
        raise DataError(obsmat, "empty scene: no observations")
    homography = read_homography(folder / "H.txt")
    destinations_world = read_destinations(folder / "destinations.txt")

    table = np.asarray(rows, dtype=np.float64)
    lines = _data_line_numbers(obsmat)
    frame_f, ped_f = table[:, 0], table[:, 1]
    for name, col in (("frame", frame_f), ("pedestrian id", ped_f)):
        bad = np.flatnonzero((col != np.round(col)) | (col < 0))
        if bad.size:
            raise DataError(
                obsmat, f"{name} must be a non-negative integer, got {col[bad[0]]!r}", lines[bad[0]]
            )
    frames_all = frame_f.astype(np.int64)
    peds_all = ped_f.astype(np.int64)
    world_all = table[:, [2, 4]]

    frames_per_step = _check_tracks(obsmat, frames_all, peds_all, lines)

    frames = np.unique(frames_all)
    first_frame = {}
    for f, p in zip(frames_all, peds_all):
        first_frame[p] = min(first_frame.get(p, f), f)
    ped_ids = np.asarray(sorted(first_frame, key=lambda p: (first_frame[p], p)), dtype=np.int64)
    col_of = {int(p): i for i, p in enumerate(ped_ids)}

    fi = np.searchsorted(frames, frames_all)
    pi = np.asarray([col_of[int(p)] for p in peds_all])
    present = np.zeros((len(frames), len(ped_ids)), dtype=bool)
    world = np.full((len(frames), len(ped_ids), 2), np.nan)
    present[fi, pi] = True
    world[fi, pi] = world_all

    px = np.full_like(world, np.nan)
    px[present] = world_to_pixel(world[present], homography)
    if not np.all(np.isfinite(px[present])):
        bad = int(np.flatnonzero(~np.isfinite(world_to_pixel(world_all, homography)).any(-1))[0])
        raise DataError(obsmat, "position maps to a point at infinity through H", lines[bad])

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


def _data_line_numbers(path: Path) -> NDArray[np.int64]:
    """1-based line number of each non-blank line (the rows that were parsed)."""
    text = path.read_text(encoding="utf-8")
    return np.asarray(
        [i for i, line in enumerate(text.splitlines(), start=1) if line.split()], dtype=np.int64
    )


def _check_tracks(path: Path, frames: NDArray, peds: NDArray, lines: NDArray) -> int:
    """Check each track (in file order) and infer the frames per step from its gaps.

    A track must have strictly increasing frames in file order, and every gap inside a track must
    equal the scene's frames per step (the most common gap).
    """
    last: dict[int, tuple[int, int]] = {}
    gaps: list[tuple[int, int]] = []  # (gap, row)
    for row, (f, p) in enumerate(zip(frames.tolist(), peds.tolist())):
        if p in last:
            prev_f, prev_row = last[p]
            if f == prev_f:
                raise DataError(
                    path,
                    f"pedestrian {p}: frame {f} repeats (first on line {lines[prev_row]})",
                    int(lines[row]),
                )
            if f < prev_f:
                raise DataError(
                    path,
                    f"pedestrian {p}: frames go backwards ({f} after {prev_f} on line "
                    f"{lines[prev_row]})",
                    int(lines[row]),
                )
            gaps.append((f - prev_f, row))
        last[p] = (f, row)
    if not gaps:
        raise DataError(
            path, "cannot infer frames per step: no pedestrian has two observations"
        )
    values, counts = np.unique([g for g, _ in gaps], return_counts=True)
    step = int(values[np.argmax(counts)])
    for gap, row in gaps:
        if gap != step:
            raise DataError(
                path,
                f"pedestrian {int(peds[row])}: gap of {gap} frames inside the track, expected "
                f"{step} (the scene's frames per step)",
                int(lines[row]),
            )
    return step
