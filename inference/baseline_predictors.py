"""The classical baselines as :class:`~crowdgp.inference.predictors.Predictor` s.

- ``constant_velocity``: :func:`crowdgp.models.constant_velocity.constant_velocity` on the last
  observed step, in pixels.
- ``social_force``: :func:`crowdgp.models.social_force.simulate` in metres (pixels converted with
  the crowd's homography), every pedestrian heading to a goal along its average heading of the
  last ``config.igp_heading_steps`` steps (the paper's IGP variant), the robot to its known
  destination.

Both are deterministic (``samples_px=None``) and horizon independent: the first ``H`` steps of a
longer rollout are the rollout of ``H`` steps.

Social Force choices, measured on the ETH training pedestrians (the first 50; each of the 311
frames before the test part with an agent observed twice, ``observe_crowd(scene, frame,
universe=train_ids)``, 3.6 agents per crowd on average, at most 11; 1059 agent-predictions at
H = 20; errors in pixels over each agent's available future steps, the FDE at its last one).
Constant velocity on the same predictions: ADE 16.48, FDE 32.92.

===========================================================  ======  ======
Social Force variant                                            ADE     FDE
===========================================================  ======  ======
library defaults: speed x1.3, tau 0.5 s (goal 100 m)           24.46   45.93
**speed x1.0, tau 0.5 s, goal 100 m (chosen)**                 14.29   26.85
speed x1.0, tau 1.0 s, goal 100 m                              14.61   27.15
speed x1.0, tau 2.0 s, goal 100 m                              15.23   27.82
chosen, social factor 2.0 (library 5.1)                        13.84   26.49
chosen, heading of 1 step (not igp_heading_steps = 5)          14.86   27.63
chosen, goal 5 m                                               18.83   47.35
chosen, goal 7.5 m                                             14.41   30.40
chosen, goal 10 m                                              13.90   25.58
chosen, goal 15 m                                              14.21   26.57
library defaults (x1.3), goal 10 m                             21.57   33.37
===========================================================  ======  ======

So: desired speed = observed speed (``max_speed_multiplier = 1.0``; the library's 1.3 costs
10.2 px ADE), the library's relaxation time 0.5 s (longer ones lose), and heading goals 100 m
away, i.e. a direction only. Nearer goals matter through one library rule: it halts an agent
within 0.5 m of its goal. At 5 or 7.5 m that stops walkers early and loses; at 10 m it stops
only the walkers faster than 1.19 m/s, at about step 20, and gains 0.4 px ADE / 1.3 px FDE over
100 m. We do not take that gain: it is a stop tied to H = 20 (a longer horizon would see fast
walkers halt for no reason), not a model of the crowd. The pedestrian-pedestrian force keeps
the library's published parameters (a weaker social factor, 2.0, gains 0.4 px: too little to
leave the published model). The initial velocity is the last observed step
``(z_t - z_{t-1}) / seconds_per_step``, as for constant velocity.

Time per ``predict`` on real ETH crowds, H = 20, after the one-off numba compilation (5-15 s,
paid in the factory): about 4 ms for 2 agents, 6 ms for 9, 14-19 ms for 24-26 (the library's
O(N^2) pair forces in NumPy), measured on a shared 2-core machine (load ~5). Constant velocity:
0.01-0.05 ms.
"""

from __future__ import annotations

import numpy as np
from crowdgp.inference.crowd import Crowd
from crowdgp.inference.predictors import Prediction, register
from crowdgp.models.constant_velocity import constant_velocity
from crowdgp.models.features import Split
from crowdgp.models.social_force import (
    DEFAULT_PARAMS,
    SocialForceParams,
    heading_goals,
    simulate,
    warm_up,
)

from crowdgp.config import Config
from crowdgp.geometry import pixel_to_world, world_to_pixel
from crowdgp.scene import Scene


class ConstantVelocityPredictor:
    """Every agent keeps its last observed step ``z_t - z_{t-1}`` (pixels per step)."""

    name = "constant_velocity"
    horizon_independent = True

    def predict(self, crowd: Crowd, horizon: int, key=None) -> Prediction:
        """``Prediction(mean_px=(H, N, 2))``; ``key`` is unused (deterministic)."""
        return Prediction(
            mean_px=constant_velocity(crowd.current_px, crowd.last_velocity_px, horizon)
        )


class SocialForcePredictor:
    """Social Force in metres, goals from the heading (pedestrians) or known (robot).

    Attributes:
        heading_steps: steps of the average heading that places a pedestrian's goal.
        params: the Social Force parameters (metres, seconds).
    """

    name = "social_force"
    horizon_independent = True

    def __init__(self, heading_steps: int, params: SocialForceParams = DEFAULT_PARAMS):
        self.heading_steps = int(heading_steps)
        self.params = params

    def goals_world(self, crowd: Crowd, history_m: np.ndarray) -> np.ndarray:
        """``(N, 2)`` goals in metres: heading goals, the robot's destination for the robot."""
        goals = heading_goals(
            history_m, crowd.observed, self.heading_steps, self.params.goal_distance
        )
        if crowd.robot is not None:
            dest = crowd.destinations_px[crowd.robot_goal]
            goals[crowd.robot] = pixel_to_world(dest, crowd.homography)
        return goals

    def predict(self, crowd: Crowd, horizon: int, key=None) -> Prediction:
        """``Prediction(mean_px=(H, N, 2))``; ``key`` is unused (deterministic)."""
        history_m = pixel_to_world(crowd.history_px, crowd.homography)  # NaN stays NaN
        current = history_m[:, -1]
        velocity = (history_m[:, -1] - history_m[:, -2]) / crowd.seconds_per_step
        goals = self.goals_world(crowd, history_m)
        world = simulate(
            current,
            velocity,
            goals,
            seconds_per_step=crowd.seconds_per_step,
            horizon=horizon,
            params=self.params,
        )
        return Prediction(mean_px=world_to_pixel(world, crowd.homography))


@register("constant_velocity", baseline=True)
def build_constant_velocity(
    scene: Scene, split: Split, config: Config
) -> ConstantVelocityPredictor:
    """Nothing to learn."""
    return ConstantVelocityPredictor()


@register("social_force", cost=1)
def build_social_force(scene: Scene, split: Split, config: Config) -> SocialForcePredictor:
    """Nothing is fitted (the parameters were chosen once, see the module docstring).

    Compiles the library's numba kernels now, so that no ``predict`` call pays for it.
    """
    warm_up()
    return SocialForcePredictor(config.igp_heading_steps, DEFAULT_PARAMS)
