"""The paper's test scenarios (Vemula et al. 2017, Sec. V-C).

The paper: "scenarios with 11 pedestrians in the crowd where crowd density is high and some
pedestrians head into and through the crowd ... 5 such scenarios", chosen by hand from the part
of the video not used in training. crowdgp makes the choice a deterministic rule:

1. The test part is every frame from ``train_split(scene, num_train).test_start_frame`` on.
2. A *run* is a stretch of consecutive annotated frames of the test part, each
   ``frames_per_step`` after the previous one (a gap in the frame grid — nobody annotated for a
   while — ends a run).
3. *Candidates* are the maximal windows of a run with exactly ``scenario_size`` distinct
   pedestrians: ``[l, r]`` has exactly ``K`` distinct pedestrians and neither ``[l-1, r]`` nor
   ``[l, r+1]`` (inside the run) does. Found by a two-pointer sweep: for each ``l``, ``r(l)`` is
   the last frame with at most ``K`` distinct; ``[l, r(l)]`` is a candidate iff it has exactly
   ``K`` and ``r(l) > r(l-1)`` (or ``l`` is the first frame of the run). O(observations).
4. A candidate needs at least two different true goals among its pedestrians
   (:func:`crowdgp.models.features.true_goals`, ``goal_heading_steps``): someone heads into or
   through the others rather than all walking one way; and at least ``min_frames`` frames
   (default :data:`MIN_SCENARIO_FRAMES`). Measured on ETH: without the length rule the two
   densest candidates are single frames (11 pedestrians at once, density 11.0), which give each
   robot one prediction time, where the paper averages "over all time-steps".
5. Candidates are ranked by density (mean number of pedestrians present per frame of the window;
   ties: earlier first frame first) and the ``num_scenarios`` best that do not share a frame are
   taken greedily. They are numbered ``0..`` in time order.
"""

from __future__ import annotations

import csv
import io
from typing import NamedTuple

import numpy as np
from crowdgp.models.features import train_split, true_goals
from numpy.typing import NDArray

from crowdgp.atomic import write_text
from crowdgp.config import Config
from crowdgp.errors import DataError
from crowdgp.scene import Scene

#: shortest scenario, frames (4 s at 0.4 s per step): each robot gets several prediction times
MIN_SCENARIO_FRAMES = 10


class Scenario(NamedTuple):
    """One test scenario.

    Attributes:
        index: ``0..num_scenarios-1`` in time order.
        first_frame, last_frame: the window's first and last scene frame (inclusive).
        ped_ids: ``(K,)`` sorted ids of its pedestrians.
        density: mean number of pedestrians present per frame of the window.
        goals: ``(K,)`` the true goal of each pedestrian (aligned with ``ped_ids``).
    """

    index: int
    first_frame: int
    last_frame: int
    ped_ids: NDArray[np.int64]
    density: float
    goals: NDArray[np.int64]

    def frames(self, scene: Scene) -> NDArray[np.int64]:
        """``(T,)`` the scene frames of the window."""
        lo, hi = scene.frame_index(self.first_frame), scene.frame_index(self.last_frame)
        return scene.frames[lo : hi + 1]


class Window(NamedTuple):
    """A candidate: frame indices ``[lo, hi]`` (inclusive) into ``scene.frames``."""

    lo: int
    hi: int
    density: float


def runs(scene: Scene, start_index: int) -> list[tuple[int, int]]:
    """Runs ``(lo, hi)`` (inclusive frame indices) of consecutive frames from ``start_index``."""
    frames = scene.frames[start_index:]
    breaks = np.flatnonzero(np.diff(frames) != scene.frames_per_step)
    starts = np.concatenate([[0], breaks + 1]) + start_index
    ends = np.concatenate([breaks, [len(frames) - 1]]) + start_index
    return list(zip(starts.tolist(), ends.tolist()))


def maximal_windows(present: NDArray[np.bool_], size: int) -> list[tuple[int, int]]:
    """Maximal windows ``(lo, hi)`` with exactly ``size`` distinct columns present (one run).

    Args:
        present: ``(T, P)`` bool, frames of one run x pedestrians.
        size: the number of distinct pedestrians ``K``.
    """
    cols_at = [np.flatnonzero(row) for row in present]
    count = np.zeros(present.shape[1], np.int64)
    distinct = 0
    out = []
    r = -1  # window is [l, r]; r(l-1) carried over
    prev_r = -2
    for l in range(len(cols_at)):
        # extend r while the next frame keeps the distinct count <= size
        while r + 1 < len(cols_at):
            new = cols_at[r + 1]
            added = int(np.count_nonzero(count[new] == 0))
            if distinct + added > size:
                break
            count[new] += 1
            distinct += added
            r += 1
        if r >= l and distinct == size and r > prev_r:
            out.append((l, r))
        prev_r = r
        if r >= l:
            gone = cols_at[l]
            count[gone] -= 1
            distinct -= int(np.count_nonzero(count[gone] == 0))
        else:  # frame l alone has more than `size` pedestrians: skip it
            r = l
    return out


def candidate_windows(
    scene: Scene, config: Config, *, min_frames: int | None = None
) -> list[Window]:
    """Every candidate window of the test part (rules 1-4 of the module docstring)."""
    min_frames = config.scenario_min_frames if min_frames is None else min_frames
    start = scene.frame_index(train_split(scene, config.num_train).test_start_frame)
    goals = true_goals(scene, scene.ped_ids, config.goal_heading_steps, config.goal_stop_rule)
    out = []
    for lo, hi in runs(scene, start):
        block = scene.present[lo : hi + 1]
        for a, b in maximal_windows(block, config.scenario_size):
            window = block[a : b + 1]
            cols = np.flatnonzero(window.any(axis=0))
            g = goals[cols]
            if len(window) < min_frames or len(np.unique(g[g >= 0])) < 2:
                continue
            out.append(Window(lo + a, lo + b, float(window.sum() / len(window))))
    return out


def select_scenarios(
    scene: Scene, config: Config, *, min_frames: int | None = None
) -> list[Scenario]:
    """The ``config.num_scenarios`` densest non-overlapping candidates, in time order.

    Raises:
        DataError: fewer non-overlapping candidates than ``num_scenarios``.
    """
    min_frames = config.scenario_min_frames if min_frames is None else min_frames
    cands = sorted(
        candidate_windows(scene, config, min_frames=min_frames), key=lambda w: (-w.density, w.lo)
    )
    taken: list[Window] = []
    for w in cands:
        if all(w.hi < t.lo or w.lo > t.hi for t in taken):
            taken.append(w)
            if len(taken) == config.num_scenarios:
                break
    if len(taken) < config.num_scenarios:
        raise DataError(
            scene.source / "obsmat.txt",
            f"only {len(taken)} non-overlapping windows with exactly {config.scenario_size} "
            f"pedestrians, two goals and {min_frames}+ frames in the test part; asked for {config.num_scenarios} "
            "(lower num_scenarios or scenario_size)",
        )
    goals = true_goals(scene, scene.ped_ids, config.goal_heading_steps, config.goal_stop_rule)
    out = []
    for index, w in enumerate(sorted(taken, key=lambda w: w.lo)):
        cols = np.flatnonzero(scene.present[w.lo : w.hi + 1].any(axis=0))
        order = np.argsort(scene.ped_ids[cols])
        cols = cols[order]
        out.append(
            Scenario(
                index=index,
                first_frame=int(scene.frames[w.lo]),
                last_frame=int(scene.frames[w.hi]),
                ped_ids=scene.ped_ids[cols].copy(),
                density=w.density,
                goals=goals[cols].copy(),
            )
        )
    return out


SCENARIO_COLUMNS = (
    "scenario",
    "first_frame",
    "last_frame",
    "num_frames",
    "density",
    "ped_ids",
    "goals",
)


def scenarios_csv(scenarios: list[Scenario], scene: Scene) -> str:
    """``scenarios.csv`` text: one row per scenario; ids and goals space-separated, aligned."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(SCENARIO_COLUMNS)
    for s in scenarios:
        writer.writerow(
            [
                s.index,
                s.first_frame,
                s.last_frame,
                len(s.frames(scene)),
                f"{s.density:.6g}",
                " ".join(str(int(p)) for p in s.ped_ids),
                " ".join(str(int(g)) for g in s.goals),
            ]
        )
    return buf.getvalue()


def write_scenarios(path, scenarios: list[Scenario], scene: Scene) -> None:
    """Write ``scenarios.csv`` atomically."""
    write_text(path, scenarios_csv(scenarios, scene))
