"""Hand-made scenes in the ewap layout, for tests (importable from tests as ``scenes``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: a simple homography: world metres = 0.05 * (row, col) ... as (x, y) = (0.05 col, 0.05 row).
#: H takes (row, col, 1) -> (x, y, 1), so x = 0.05 * col, y = 0.05 * row.
SIMPLE_H = np.array([[0.0, 0.05, 0.0], [0.05, 0.0, 0.0], [0.0, 0.0, 1.0]])


def obsmat_rows(tracks: dict[int, np.ndarray], start_frames: dict[int, int], fps: int = 6):
    """Rows ``frame ped x 0 y vx 0 vy`` (world metres) for tracks given as ``(T, 2)`` world arrays."""
    rows = []
    for pid, pos in tracks.items():
        for k, (x, y) in enumerate(np.asarray(pos, dtype=float)):
            rows.append((start_frames[pid] + fps * k, pid, x, 0.0, y, 0.0, 0.0, 0.0))
    rows.sort(key=lambda r: (r[0], r[1]))
    return rows


def write_scene(
    folder: Path,
    tracks: dict[int, np.ndarray],
    start_frames: dict[int, int] | None = None,
    *,
    destinations: np.ndarray | None = None,
    homography: np.ndarray = SIMPLE_H,
    fps: int = 6,
) -> Path:
    """Write an ewap scene folder from world-metre tracks; returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    start_frames = start_frames or {pid: 0 for pid in tracks}
    rows = obsmat_rows(tracks, start_frames, fps)
    (folder / "obsmat.txt").write_text(
        "".join(" ".join(f"{v: .7e}" for v in r) + "\n" for r in rows)
    )
    np.savetxt(folder / "H.txt", homography, fmt="% .7e")
    if destinations is None:
        destinations = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]])
    np.savetxt(folder / "destinations.txt", destinations, fmt="% .7e")
    return folder


def straight_tracks(num: int = 8, length: int = 12, seed: int = 0) -> tuple[dict, dict]:
    """``num`` pedestrians walking straight lines through a 20 x 20 m square, staggered starts."""
    rng = np.random.default_rng(seed)
    tracks, starts = {}, {}
    for pid in range(1, num + 1):
        start = rng.uniform(5, 15, size=2)
        velocity = rng.normal(0, 0.5, size=2)
        tracks[pid] = start + velocity * np.arange(length)[:, None]
        starts[pid] = 6 * (pid - 1)
    return tracks, starts


def two_goal_data(seed: int = 0):
    """Synthetic training pairs of two goals: 2 grid cells with counts 0..2, pedestrians 0-5
    (goal 0) and 6-9 (goal 1) of 4-8 pairs each, first seen in an interleaved time order
    (goal 0 at frames 0, 10, ..., 50; goal 1 at 1, 21, 41, 61)."""
    from crowdgp.models.features import GoalData, Pairs

    rng = np.random.default_rng(seed)
    pairs = []
    ped = 0
    for g, (peds, speed) in enumerate(((6, 4.0), (4, -3.0))):
        sizes = rng.integers(4, 9, peds)
        ids = np.repeat(np.arange(ped, ped + peds), sizes)
        frames = np.concatenate([10 * (p if g == 0 else 2 * (p - 6) + 1) + np.arange(n) for p, n in
                                 zip(range(ped, ped + peds), sizes)])
        ped += peds
        grids = rng.integers(0, 3, size=(len(ids), 2)).astype(float)
        vel = np.stack([speed - 0.8 * grids[:, 0], 0.5 * grids[:, 1]], 1) + rng.normal(scale=0.7, size=(len(ids), 2))
        pairs.append(Pairs(grids, vel, ids, frames))
    return GoalData(tuple(pairs), np.array([6, 4]))
