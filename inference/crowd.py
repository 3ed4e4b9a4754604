"""What a predictor sees at prediction frame t: the crowd and its observed past, nothing later.

``observe_crowd`` is the single place where the future is cut off; every method (ours, IGP, the
baselines) takes a :class:`Crowd` and nothing else from the scene, so no method can peek.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from crowdgp.errors import DataError
from crowdgp.scene import Scene


class Crowd(NamedTuple):
    """The agents observed at frame ``t`` (the prediction frame) and their observed past.

    Histories are right-aligned: column ``T-1`` is frame ``t``; column ``T-1-k`` is ``k`` steps
    earlier. All positions in pixels (x=col, y=row).

    Attributes:
        agent_ids: ``(N,)`` ids of the agents to predict (observed at ``t`` and at ``t-1``).
        history_px: ``(N, T, 2)`` their positions, NaN where not observed.
        observed: ``(N, T)`` bool.
        others_px: ``(K, T, 2)`` other agents of the crowd's universe observed in the history
            window but not predicted (gone before ``t``, or seen only at ``t``): they shape past
            occupancy grids only. NaN where not observed.
        others_observed: ``(K, T)`` bool.
        frames: ``(T,)`` scene frames of the history columns.
        robot: index into ``agent_ids`` of the robot, or ``None``.
        robot_goal: index of the robot's destination (known to it), or ``None``.
        destinations_px: ``(G, 2)`` the scene's goals, pixels.
        homography: ``(3, 3)`` image (row, col, 1) -> world, for methods that work in metres.
        seconds_per_step: seconds between steps.
    """

    agent_ids: NDArray[np.int64]
    history_px: NDArray[np.float64]
    observed: NDArray[np.bool_]
    others_px: NDArray[np.float64]
    others_observed: NDArray[np.bool_]
    frames: NDArray[np.int64]
    robot: int | None
    robot_goal: int | None
    destinations_px: NDArray[np.float64]
    homography: NDArray[np.float64]
    seconds_per_step: float

    @property
    def frame(self) -> int:
        return int(self.frames[-1])

    @property
    def num_agents(self) -> int:
        return len(self.agent_ids)

    @property
    def current_px(self) -> NDArray[np.float64]:
        """``(N, 2)`` positions at frame ``t``."""
        return self.history_px[:, -1]

    @property
    def last_velocity_px(self) -> NDArray[np.float64]:
        """``(N, 2)`` last observed step ``z_t - z_{t-1}``, pixels per step."""
        return self.history_px[:, -1] - self.history_px[:, -2]


def observe_crowd(
    scene: Scene,
    frame: int,
    *,
    universe: NDArray[np.int64] | None = None,
    robot: int | None = None,
    robot_goal: int | None = None,
    max_history: int | None = None,
) -> Crowd:
    """The crowd at ``frame``: every agent of ``universe`` observed at ``frame`` and the step before.

    Args:
        scene: the scene.
        frame: the prediction frame ``t``.
        universe: ids that exist for this prediction (a scenario's pedestrians); ``None``: all.
        robot: id of the agent that is the robot (must be in the crowd), or ``None``.
        robot_goal: the robot's destination index (required with ``robot``).
        max_history: keep at most this many steps of history (``None``: all since the first
            observation of any crowd member).

    Raises:
        DataError: an unknown frame, robot, goal or universe id, an empty universe or one that
            repeats an id, or no agent with two observations.
        ValueError: ``max_history`` below 2, or ``robot_goal`` without ``robot``.
    """
    if max_history is not None and (int(max_history) != max_history or max_history < 2):
        raise ValueError(
            f"max_history must be an integer >= 2 (a velocity needs two steps), got {max_history!r}"
        )
    fi = scene.frame_index(frame)
    if fi == 0:
        raise DataError(scene.source / "obsmat.txt", f"frame {frame} is the first: no history")
    if universe is None:
        cols = np.arange(scene.num_peds)
    else:
        ids = np.asarray(universe).ravel()
        if ids.size == 0:
            raise DataError(scene.source / "obsmat.txt", "empty universe: no pedestrian to predict")
        if len(np.unique(ids)) != ids.size:
            raise DataError(
                scene.source / "obsmat.txt", f"universe lists a pedestrian twice: {ids.tolist()}"
            )
        cols = np.asarray([scene.ped_index(int(p)) for p in ids], dtype=np.int64)
    # predicted agents: observed at t and t-1 (at least one earlier observation for a velocity)
    sel = cols[scene.present[fi, cols] & scene.present[fi - 1, cols]]
    if sel.size == 0:
        raise DataError(
            scene.source / "obsmat.txt", f"frame {frame}: no agent observed here and one step before"
        )
    # history window: back to the first frame where any selected agent was observed
    start = int(np.min(np.argmax(scene.present[: fi + 1, sel], axis=0)))
    if max_history is not None:
        start = max(start, fi + 1 - max_history)
    window = slice(start, fi + 1)
    others = np.setdiff1d(cols, sel)
    others = others[scene.present[window, others].any(axis=0)] if others.size else others
    agent_ids = scene.ped_ids[sel]
    robot_index = None
    if robot is not None:
        hits = np.flatnonzero(agent_ids == robot)
        if hits.size == 0:
            raise DataError(
                scene.source / "obsmat.txt",
                f"robot {robot} is not observed at frame {frame} and the step before",
            )
        if (
            robot_goal is None
            or isinstance(robot_goal, bool)
            or int(robot_goal) != robot_goal
            or not 0 <= robot_goal < scene.num_goals
        ):
            raise DataError(
                scene.source / "destinations.txt",
                f"robot goal {robot_goal!r} is not one of the {scene.num_goals} destinations "
                f"(0..{scene.num_goals - 1})",
            )
        robot_index = int(hits[0])
    elif robot_goal is not None:
        raise ValueError("robot_goal given without a robot")

    def hist(c):
        pos = np.transpose(scene.px[window][:, c], (1, 0, 2))
        obs = scene.present[window][:, c].T
        return pos, obs

    hp, ho = hist(sel)
    op, oo = hist(others) if others.size else (np.zeros((0, hp.shape[1], 2)), np.zeros((0, hp.shape[1]), bool))
    return Crowd(
        agent_ids=agent_ids,
        history_px=hp,
        observed=ho,
        others_px=op,
        others_observed=oo,
        frames=scene.frames[window],
        robot=robot_index,
        robot_goal=None if robot is None else int(robot_goal),
        destinations_px=scene.destinations_px,
        homography=scene.homography,
        seconds_per_step=scene.seconds_per_step,
    )
