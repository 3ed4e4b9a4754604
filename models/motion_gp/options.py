"""The options of crowdgp's model family, one frozen dataclass per part.

:class:`MotionGPOptions` (the motion prior, the GP correction and the rollout) and
:class:`RecalibrationOptions` (``crowdgp_cal``) are what the jitted code takes as static
arguments. Their fields are :class:`~crowdgp.config.Config`'s keys without the prefix
(``motion_gp_gp_gain`` -> ``MotionGPOptions.gp_gain``): ``Config`` holds the defaults and the
validation, settable by ``--set`` and saved in ``run.json``; :meth:`~_ConfigKeys.from_config`
reads them, and an options object built directly (the ablation's variants) is validated by the
same rules.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from crowdgp.config import Config

_DEFAULTS = Config()


def _default(key: str):
    """The default of ``Config``'s ``key``."""
    return getattr(_DEFAULTS, key)


class _ConfigKeys:
    """Reads an options class's fields from a :class:`~crowdgp.config.Config`'s prefixed keys."""

    prefix: ClassVar[str]

    @classmethod
    def from_config(cls, config):
        """The options ``config`` holds under ``<prefix><field>``."""
        return cls(**{f.name: getattr(config, cls.prefix + f.name) for f in dataclasses.fields(cls)})

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    def __post_init__(self) -> None:
        """The same rules as ``Config``'s (a ``ConfigError`` naming the key)."""
        _DEFAULTS.replace(**{self.prefix + f.name: getattr(self, f.name)
                             for f in dataclasses.fields(self)})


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
            the GP-only rollout, velocity = recent mean + GP draw).
        history_steps: L, observed positions the motion prior's filter reads.
        motion_speed: the motion prior's innovations scale with the speed (``kappa``).
        motion_pool: each agent's variances carry its own partially pooled multiplier.
        motion_speed_noise: the observation noise scales with the speed too (``kappa_r``).
        gp_gain: beta, the multiplier of the GP correction in the motion rollout (0: no GP;
            0.25 chosen on the training folds: H=20 ADE 12.85 px against 14.51 without the GP,
            14.13 with 0.5, constant velocity 15.92).
    """

    prefix: ClassVar[str] = "motion_gp_"

    velocity_window: int = _default("motion_gp_velocity_window")
    target: str = _default("motion_gp_target")
    heading_frame: bool = _default("motion_gp_heading_frame")
    use_grid: bool = _default("motion_gp_use_grid")
    use_goal: bool = _default("motion_gp_use_goal")
    use_speed: bool = _default("motion_gp_use_speed")
    grid_mode: str = _default("motion_gp_grid_mode")
    num_inducing: int = _default("motion_gp_num_inducing")
    noise_scale: float = _default("motion_gp_noise_scale")
    goal_pairs: int = _default("motion_gp_goal_pairs")
    jitter: float = _default("motion_gp_jitter")
    motion: bool = _default("motion_gp_motion")
    history_steps: int = _default("motion_gp_history_steps")
    motion_speed: bool = _default("motion_gp_motion_speed")
    motion_pool: bool = _default("motion_gp_motion_pool")
    motion_speed_noise: bool = _default("motion_gp_motion_speed_noise")
    gp_gain: float = _default("motion_gp_gp_gain")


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

    prior_count: float = _default("recalibration_prior_count")
    lookback: int = _default("recalibration_lookback")
    chain: bool = _default("recalibration_chain")
    min_history: int = _default("recalibration_min_history")




def config_fields() -> dict[str, tuple[type, dataclasses.Field]]:
    """``{config key: (options class, field)}`` of every option (the keys ``Config`` declares)."""
    return {cls.prefix + f.name: (cls, f) for cls in (MotionGPOptions, RecalibrationOptions)
            for f in dataclasses.fields(cls)}
