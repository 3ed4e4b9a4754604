"""Training data for the interaction model (Vemula et al. 2017, Sec. IV-B).

A training pair of pedestrian ``i`` at step ``s`` is ``(O_s, v_s)``: the occupancy grid at step
``s`` and the step the agent then takes, ``v_s = z_{s+1} - z_s`` in pixels per step. Algorithm 1
predicts the velocity of ``t+1`` from ``O_t``, so this is what prediction needs; at prediction
time ``t`` only the pairs with ``s <= t-1`` exist and they use positions up to ``t`` only.

The true goal of a training pedestrian (used only for training) is the destination best aligned
with its final heading: the smallest angle between the displacement of its last
``goal_heading_steps`` steps and the direction from its last position to the destination,
measured in pixels; a pedestrian standing still over those steps gets its latest heading
(:func:`heading_goal`). (Measured on ETH with this code: all four destinations get training data,
20/13/5/12 pedestrians among the first 50, 1109 pairs, 191 distinct grids. Without the
standing-still rule argmax of zero cosines gave goal 0 to two standing pedestrians: 22/12/5/11. "Nearest destination to the last
position" gives goal 0 none.)
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from crowdgp.models.grids import frame_grids_numpy
from numpy.typing import NDArray

from crowdgp.config import GOAL_STOP_RULES, Config
from crowdgp.errors import DataError
from crowdgp.scene import Scene


class Split(NamedTuple):
    """The paper's split: the first ``num_train`` pedestrians train, the rest of the video tests.

    Attributes:
        train_ids: ``(n,)`` ids of the training pedestrians (first appearance order, ties by id).
        test_start_frame: first frame of the test part (every frame after the last frame of a
            training pedestrian).
    """

    train_ids: NDArray[np.int64]
    test_start_frame: int


class Pairs(NamedTuple):
    """(occupancy grid, velocity) pairs.

    Attributes:
        grids: ``(n, M*M)`` float counts.
        velocities: ``(n, 2)`` pixels per step (x, y).
        ped_ids: ``(n,)`` pedestrian of each pair. frames: ``(n,)`` frame of step ``s``.
    """

    grids: NDArray[np.float64]
    velocities: NDArray[np.float64]
    ped_ids: NDArray[np.int64]
    frames: NDArray[np.int64]


def train_split(scene: Scene, num_train: int) -> Split:
    """The first ``num_train`` pedestrians (first-appearance order) and the frame the test starts.

    Raises:
        DataError: ``num_train`` below 1, or leaving no test pedestrians or no test frames.
    """
    if int(num_train) != num_train or num_train < 1:
        raise DataError(
            scene.source / "obsmat.txt", f"num_train must be a positive integer, got {num_train!r}"
        )
    num_train = int(num_train)
    if num_train >= scene.num_peds:
        raise DataError(
            scene.source / "obsmat.txt",
            f"num_train={num_train} leaves no test pedestrians ({scene.num_peds} in the scene)",
        )
    train_ids = scene.ped_ids[:num_train]
    cols = np.arange(num_train)
    last = np.max(np.flatnonzero(scene.present[:, cols].any(axis=1)))
    if last + 1 >= len(scene.frames):
        raise DataError(scene.source / "obsmat.txt", "no frames after the training pedestrians")
    return Split(train_ids=train_ids, test_start_frame=int(scene.frames[last + 1]))


def all_grids(scene: Scene, config: Config) -> NDArray[np.float64]:
    """``(F, P, M*M)`` grid of every pedestrian at every frame, counting all present agents.

    Computed frame by frame over the agents present (at most a few dozen), so memory stays
    ``O(F * P * M^2)`` and nothing is compiled.
    """
    out = np.zeros((len(scene.frames), scene.num_peds, config.num_cells))
    for f in range(len(scene.frames)):
        cols = np.flatnonzero(scene.present[f])
        if cols.size:
            out[f, cols] = frame_grids_numpy(
                scene.px[f, cols], np.ones(cols.size, bool), config.grid_size, config.window_px
            )
    return out


def training_pairs(
    scene: Scene, ped_ids: NDArray[np.int64], config: Config, grids: NDArray | None = None
) -> Pairs:
    """Pairs ``(O_s, z_{s+1} - z_s)`` of the given pedestrians, every step with a successor."""
    grids = all_grids(scene, config) if grids is None else grids
    out_g, out_v, out_p, out_f = [], [], [], []
    for pid in ped_ids:
        p = scene.ped_index(int(pid))
        rows = np.flatnonzero(scene.present[:, p])
        if len(rows) < 2:
            continue
        out_g.append(grids[rows[:-1], p])
        out_v.append(np.diff(scene.px[rows, p], axis=0))
        out_p.append(np.full(len(rows) - 1, pid))
        out_f.append(scene.frames[rows[:-1]])
    m2 = config.num_cells
    if not out_g:
        return Pairs(np.zeros((0, m2)), np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.int64))
    return Pairs(
        np.concatenate(out_g), np.concatenate(out_v), np.concatenate(out_p), np.concatenate(out_f)
    )


def heading_goal(
    positions: NDArray[np.float64], destinations: NDArray[np.float64], heading_steps: int,
    stop_rule: str = "latest_heading",
) -> int:
    """Destination best aligned with the final heading of a track (pixels).

    Args:
        positions: ``(T, 2)``, T >= 2. destinations: ``(G, 2)``.

    Returns:
        index of the destination with the smallest angle between ``z_T - z_{T-k}``
        (``k = min(heading_steps, T-1)``) and ``destination - z_T``. A pedestrian who stands
        still over those ``k`` steps has no heading there; ``stop_rule`` says what counts then
        (:data:`crowdgp.config.GOAL_STOP_RULES`): ``"latest_heading"``, ``k`` grows until
        ``z_T - z_{T-k}`` is not zero (the latest heading it had); ``"displacement"``, the whole
        track's ``z_T - z_1``; ``"exclude"``, no goal (``-1``). A track that never moves gives
        ``-1``. (Without a rule, ``argmax`` of all-zero cosines picked goal 0 for 12 of ETH's 360
        pedestrians, 2 of them in training.)
    """
    if len(positions) < 2:
        raise ValueError("a heading needs at least two positions")
    k = min(heading_steps, len(positions) - 1)
    heading = positions[-1] - positions[-1 - k]
    if not np.any(heading):
        if stop_rule == "exclude":
            return -1
        if stop_rule == "displacement":
            heading = positions[-1] - positions[0]
        elif stop_rule != "latest_heading":
            raise ValueError(f"stop_rule must be one of {GOAL_STOP_RULES}, got {stop_rule!r}")
    while not np.any(heading) and k < len(positions) - 1:
        k += 1
        heading = positions[-1] - positions[-1 - k]
    if not np.any(heading):
        return -1
    to_goal = destinations - positions[-1]
    cos = (to_goal @ heading) / (
        np.linalg.norm(to_goal, axis=1) * np.linalg.norm(heading) + 1e-12
    )
    return int(np.argmax(cos))


def true_goals(scene: Scene, ped_ids: NDArray[np.int64], heading_steps: int,
               stop_rule: str = "latest_heading") -> NDArray[np.int64]:
    """True goal of each pedestrian from its whole track (training and evaluation only;
    :func:`heading_goal` with ``stop_rule`` for those who stand still at the end).

    Pedestrians with a single observation, or who never move, get -1 (no heading).
    """
    out = np.full(len(ped_ids), -1, dtype=np.int64)
    for k, pid in enumerate(ped_ids):
        track = scene.track(int(pid))
        if len(track) >= 2:
            out[k] = heading_goal(track.px, scene.destinations_px, heading_steps, stop_rule)
    return out


class GoalData(NamedTuple):
    """Training pairs grouped by true goal: ``pairs[g]`` for goal ``g`` and the counts."""

    pairs: tuple[Pairs, ...]
    num_peds: NDArray[np.int64]


def pairs_by_goal(scene: Scene, config: Config, train_ids: NDArray[np.int64]) -> GoalData:
    """Split the training pairs by the true goal of their pedestrian.

    Raises:
        DataError: a goal with no training pairs (the GP of that goal would be empty).
    """
    goals = true_goals(scene, train_ids, config.goal_heading_steps, config.goal_stop_rule)
    grids = all_grids(scene, config)
    pairs, counts = [], []
    for g in range(scene.num_goals):
        ids = train_ids[goals == g]
        pg = training_pairs(scene, ids, config, grids)
        if len(pg.velocities) == 0:
            raise DataError(
                scene.source / "destinations.txt",
                f"goal {g} (row {g + 1}) has no training pairs among the first "
                f"{len(train_ids)} pedestrians: raise num_train or remove the destination",
            )
        pairs.append(pg)
        counts.append(len(ids))
    return GoalData(tuple(pairs), np.asarray(counts))
