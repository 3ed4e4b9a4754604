"""The options of crowdgp's model family, one frozen dataclass per part.

:class:`MotionGPOptions` (the motion prior, the GP correction and the rollout) and
:class:`RecalibrationOptions` (``crowdgp_cal``) are what the jitted code takes as static
arguments. A run sets them through :class:`~crowdgp.config.Config`, whose flat keys are the fields
with a prefix (``motion_gp_gp_gain``, ``recalibration_prior_count``; settable by ``--set`` and
saved in ``run.json``); :meth:`MotionGPOptions.from_config` reads them back. Each class validates
its own fields, and ``Config`` calls that validation, so there is one rule per option.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

TARGETS = ("residual", "velocity")
GRID_MODES = ("per_sample", "mean")


class _ConfigKeys:
    """Reads an options class's fields from a :class:`~crowdgp.config.Config`'s prefixed keys."""

    prefix: ClassVar[str]

    @classmethod
    def from_config(cls, config):
        """The options ``config`` holds under ``<prefix><field>``."""
        return cls(**{f.name: getattr(config, cls.prefix + f.name) for f in dataclasses.fields(cls)})

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class MotionGPOptions(_ConfigKeys):
    """Options of the crowdgp model (``Config``'s ``motion_gp_*`` keys, :meth:`from_config`).

    Defaults are the choices made on the training folds (:mod:`crowdgp.analysis.ablation`).

    Attributes:
        velocity_window: K, steps averaged into the mean function ``u_s`` (fold ADE: K=3 best).
        target: ``"residual"`` (``v_s - u_s``) or ``"velocity"`` (``v_s``).
        heading_frame: grids and targets in the heading frame (else image axes).
        use_grid, use_goal, use_speed: which blocks enter the GP input (speed is always on when
            the other two are off, so the input is never empty).
        grid_mode: ``"per_sample"`` (each Monte Carlo sample its own grid) or ``"mean"``.
        num_inducing: DTC inducing inputs (k-means of the training inputs).
        noise_scale: multiplies the predictive standard deviation in the rollout (calibration;
            chosen on the training folds).
        goal_pairs: latest own pairs used for goal inference.
        jitter: added to K_ZZ's diagonal, px^2/step^2.
        motion: the rollout's dynamics are the damped-velocity motion prior of
            :mod:`crowdgp.models.motion_gp.prior` with the GP's mean as a correction (``False``:
            the first attempt, velocity = recent mean + GP draw).
        history_steps: L, observed positions the motion prior's filter reads.
        motion_speed: the motion prior's innovations scale with the speed (``kappa``).
        motion_pool: each agent's variances carry its own partially pooled multiplier.
        motion_speed_noise: the observation noise scales with the speed too (``kappa_r``).
        gp_gain: beta, the multiplier of the GP correction in the motion rollout (0: no GP;
            0.25 chosen on the training folds: H=20 ADE 12.85 px against 14.51 without the GP,
            14.13 with 0.5, constant velocity 15.92).
    """

    prefix: ClassVar[str] = "motion_gp_"

    velocity_window: int = 3
    target: str = "residual"
    heading_frame: bool = True
    use_grid: bool = True
    use_goal: bool = True
    use_speed: bool = True
    grid_mode: str = "per_sample"
    num_inducing: int = 64
    noise_scale: float = 1.0
    goal_pairs: int = 16
    jitter: float = 1e-6
    motion: bool = True
    history_steps: int = 8
    motion_speed: bool = True
    motion_pool: bool = True
    motion_speed_noise: bool = False
    gp_gain: float = 0.25

    def __post_init__(self) -> None:
        if self.history_steps < 2 or self.gp_gain < 0:
            raise ValueError(f"history_steps must be >= 2 and gp_gain >= 0, got "
                             f"{self.history_steps}, {self.gp_gain}")
        if self.velocity_window < 1:
            raise ValueError(f"velocity_window must be >= 1, got {self.velocity_window}")
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {self.target!r}")
        if self.grid_mode not in GRID_MODES:
            raise ValueError(f"grid_mode must be one of {GRID_MODES}, got {self.grid_mode!r}")
        if self.num_inducing < 1 or self.goal_pairs < 1 or not self.noise_scale > 0:
            raise ValueError("num_inducing, goal_pairs must be >= 1 and noise_scale > 0")

    @property
    def speed_on(self) -> bool:
        return self.use_speed or not (self.use_grid or self.use_goal)

    def input_dim(self, num_cells: int) -> int:
        return num_cells * self.use_grid + 2 * self.use_goal + int(self.speed_on)


@dataclasses.dataclass(frozen=True)
class RecalibrationOptions(_ConfigKeys):
    """Settings of the online recalibration (``Config``'s ``recalibration_*`` keys;
    defaults chosen on the training folds, :mod:`crowdgp.analysis.ablation`).

    Attributes:
        prior_count: ``n0``, pseudo-windows of the prior map (the Dirichlet process's
            concentration, :func:`crowdgp.models.motion_gp.recalibration.calibration_cdf`).
        lookback: steps back from ``t`` within which a window's truth must have been observed.
        chain: each step's prior is the previous step's map (else "calibrated" at every step,
            :func:`crowdgp.models.motion_gp.recalibration.calibration_cdfs`).
        min_history: a window counts only when its history holds at least this many observed
            positions (the filter reads at most ``MotionGPOptions.history_steps``): the early
            windows of a track have a wide velocity prior, unlike the predictions made later.
    """

    prefix: ClassVar[str] = "recalibration_"

    prior_count: float = 10.0
    lookback: int = 200
    chain: bool = False
    min_history: int = 2

    def __post_init__(self) -> None:
        if not self.prior_count > 0:
            raise ValueError(f"prior_count must be > 0, got {self.prior_count!r}")
        if int(self.lookback) != self.lookback or self.lookback < 1:
            raise ValueError(f"lookback must be an integer >= 1, got {self.lookback!r}")
        if int(self.min_history) != self.min_history or self.min_history < 2:
            raise ValueError(f"min_history must be an integer >= 2, got {self.min_history!r}")



def config_fields() -> dict[str, tuple[type, dataclasses.Field]]:
    """``{config key: (options class, field)}`` of every option (the keys ``Config`` declares)."""
    return {cls.prefix + f.name: (cls, f) for cls in (MotionGPOptions, RecalibrationOptions)
            for f in dataclasses.fields(cls)}
