"""The one configuration of a crowdgp run: frozen, validated, defaults are the paper's values.

Every output file carries the config it was made with (``Config.to_dict``), the data's SHA-256 and
the code version (:mod:`crowdgp.provenance`). Override explicitly:
``Config().replace(grid_size=6)`` or ``Config.from_dict(d)``; unknown keys are errors.

Paper values (Vemula et al. 2017, Sec. V-B): M = 4, an 80 x 80 pixel window, the first 50
pedestrians train, S = 100 samples, H in {1, 2, 5, 10, 20}, 11-pedestrian scenarios, 5 of them.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

from crowdgp.errors import ConfigError

MEAN_FUNCTIONS = ("zero", "constant", "fixed")
PRIOR_MODES = ("flat", "weak")
CONDITIONING = ("own", "own+train")
IGP_POINT = ("map", "weighted_mean")
#: the true goal of a pedestrian who stands still at the end of its track
#: (:func:`crowdgp.models.features.heading_goal`)
GOAL_STOP_RULES = ("latest_heading", "displacement", "exclude")
#: crowdgp's GP target and rollout grid (:mod:`crowdgp.models.motion_gp.options`)
MOTION_GP_TARGETS = ("residual", "velocity")
MOTION_GP_GRID_MODES = ("per_sample", "mean")

#: Original archive of the BIWI Walking Pedestrians dataset (ETH Computer Vision Lab).
DEFAULT_FETCH_URL = "http://www.vision.ee.ethz.ch/datasets_extra/ewap_dataset_full.tgz"


@dataclasses.dataclass(frozen=True)
class Config:
    """All knobs of a run. Units: pixels (px) for the model, seconds, steps.

    Attributes are grouped by concern; each is validated in ``__post_init__``.
    """

    # --- data -------------------------------------------------------------------------------
    #: seconds between consecutive annotations (0.4 s in ETH/UCY: 2.5 fps annotation)
    seconds_per_step: float = 0.4
    #: number of pedestrians (in order of first appearance, ties by id) that train the models
    num_train: int = 50
    #: steps of the final heading used to assign a training pedestrian's true goal
    goal_heading_steps: int = 5
    #: ... of a pedestrian standing still over those steps: its latest heading, its whole
    #: track's displacement, or no goal (ETH's training goal counts 20/13/5/12, 20/13/6/11,
    #: 20/12/5/11)
    goal_stop_rule: str = "latest_heading"
    fetch_url: str = DEFAULT_FETCH_URL

    # --- occupancy grid (eq. 2) ---------------------------------------------------------------
    #: M: cells per side of the grid
    grid_size: int = 4
    #: side of the square window centred on the agent, pixels
    window_px: float = 80.0

    # --- interaction model (eqs. 3-4) ---------------------------------------------------------
    #: GP mean function per goal and axis: "zero" (paper-literal), "constant" (fitted) or
    #: "fixed" (held at the goal's count-weighted mean training velocity)
    mean_function: str = "constant"
    #: "flat": type-II maximum likelihood (the paper); "weak": MAP under weakly informative priors
    prior: str = "flat"
    #: jitter added to the kernel diagonal (px^2/step^2); raise it if Cholesky gives NaNs
    jitter: float = 1e-8
    #: bounds of log-hyperparameters in the optimiser (lengthscale in grid counts, sigma in px/step)
    lengthscale_bounds: tuple[float, float] = (1e-2, 1e3)
    sigma_f_bounds: tuple[float, float] = (1e-3, 1e3)
    sigma_n_bounds: tuple[float, float] = (1e-3, 1e3)
    #: L-BFGS restarts from jittered initial points (best optimum kept)
    map_restarts: int = 2
    map_seed: int = 0
    #: the paper's model as ``ours`` (the fit ``crowdgp fit`` and ``reproduce`` write, model.nc):
    #: these replace ``lengthscale_bounds`` and ``goal_stop_rule`` in its MAP fit. Chosen on the
    #: training folds (``crowdgp sensitivity``: the lowest fold ADE over H = 1..20, 8.09 px
    #: against 9.53 for the bounds and rule above, which ``ours_untuned``, the full-Bayes fit
    #: and every other method keep)
    ours_lengthscale_bounds: tuple[float, float] = (0.3, 1e3)
    ours_goal_stop_rule: str = "displacement"

    # --- prediction (eqs. 5-8, Algorithm 1) ---------------------------------------------------
    num_samples: int = 100
    horizons: tuple[int, ...] = (1, 2, 5, 10, 20)
    #: "own": each agent's GP conditioned on its own observed pairs (the paper);
    #: "own+train": on its goal's training pairs as well (beyond the paper)
    conditioning: str = "own"
    #: fewer observed pairs than this: the goal posterior is the prior (said so in the result)
    min_pairs_for_goal: int = 1
    #: each agent's GP is conditioned on (and its goal inferred from) at most its latest this many
    #: observed pairs (64 steps = 25.6 s; on ETH 3 of 360 tracks are longer). Bounds the shapes
    #: the jitted simulator compiles for.
    max_pairs: int = 64
    predict_seed: int = 0

    # --- full Bayes (NUTS over the hyperparameters of every GP; ``--inference nuts``) ----------
    #: chains per GP, warmup and kept draws per chain (4 x (1000 + 1000), the NUTS benchmark's target)
    nuts_chains: int = 4
    nuts_warmup: int = 1000
    nuts_draws: int = 1000
    #: NUTS' target acceptance probability (raise towards 0.95 if there are divergences)
    nuts_target_accept: float = 0.8
    nuts_max_tree_depth: int = 10
    nuts_seed: int = 0
    #: posterior draws K used by a full-Bayes prediction; 0: one per Monte Carlo sample
    #: (``min(num_samples, chains x draws)``), so every trajectory sample has its own draw
    nuts_predict_draws: int = 0
    #: sample-based metrics (``samples.nc``) of the ``full`` protocol keep prediction frames with
    #: ``frame_index % sample_frame_stride == 0`` (every frame would be ~200 MB of samples)
    sample_frame_stride: int = 10

    # --- IGP baseline (Trautman & Krause 2010, the paper's variant) ----------------------------
    igp_alpha: float = 0.99
    igp_h_px: float = 20.0
    igp_samples: int = 100
    igp_heading_steps: int = 5
    igp_point: str = "map"

    # --- crowdgp's model (beyond the paper; read by models/motion_gp/options.py) -------------
    #: K, steps averaged into the mean velocity (fold ADE: K = 3 best)
    motion_gp_velocity_window: int = 3
    #: the GP's target: "residual" (v_s - u_s) or "velocity" (v_s)
    motion_gp_target: str = "residual"
    #: grids and targets in the agent's heading frame (else image axes)
    motion_gp_heading_frame: bool = True
    #: which blocks enter the GP input (speed stays on when the other two are off)
    motion_gp_use_grid: bool = True
    motion_gp_use_goal: bool = True
    motion_gp_use_speed: bool = True
    #: "per_sample" (each Monte Carlo sample its own grid) or "mean" (the paper's line 8)
    motion_gp_grid_mode: str = "per_sample"
    #: DTC inducing inputs (k-means centres of the training inputs)
    motion_gp_num_inducing: int = 64
    #: multiplies the GP's predictive standard deviation in the rollout
    motion_gp_noise_scale: float = 1.0
    #: latest own observed pairs used for goal inference
    motion_gp_goal_pairs: int = 16
    #: added to K_ZZ's diagonal (px^2/step^2)
    motion_gp_jitter: float = 1e-6
    #: the rollout's dynamics are the damped-velocity motion prior (else recent mean + GP draw)
    motion_gp_motion: bool = True
    #: L, observed positions the motion prior's Kalman filter reads
    motion_gp_history_steps: int = 8
    #: the prior's innovations scale with the speed (kappa); per-agent pooled variance
    #: multipliers; observation noise scaling with the speed (kappa_r)
    motion_gp_motion_speed: bool = True
    motion_gp_motion_pool: bool = True
    motion_gp_motion_speed_noise: bool = False
    #: beta, the multiplier of the GP correction (0: the motion prior alone; 0.25 chosen on the
    #: training folds)
    motion_gp_gp_gain: float = 0.25
    #: crowdgp_cal: n0, pseudo-windows of the Dirichlet-process prior map (10 on the folds)
    recalibration_prior_count: float = 10.0
    #: steps back from t within which a past window's truth must have been observed
    recalibration_lookback: int = 200
    #: each step's prior map is the previous step's (off on the folds: it over-corrects)
    recalibration_chain: bool = False
    #: a past window counts when its history holds at least this many positions
    recalibration_min_history: int = 2
    # --- evaluation protocol (Sec. V) ---------------------------------------------------------
    scenario_size: int = 11
    num_scenarios: int = 5
    #: a scenario lasts at least this many frames (without it the densest "scenarios" are single
    #: frames and each robot gets one prediction time)
    scenario_min_frames: int = 10
    #: ``full`` protocol: predict at every k-th test frame (1 = every frame)
    full_frame_stride: int = 1
    collision_radius_m: float = 0.2
    bootstrap_samples: int = 1000
    bootstrap_seed: int = 0

    def __post_init__(self) -> None:
        _positive("seconds_per_step", self.seconds_per_step)
        _positive_int("num_train", self.num_train)
        _positive_int("goal_heading_steps", self.goal_heading_steps)
        _choice("goal_stop_rule", self.goal_stop_rule, GOAL_STOP_RULES)
        _positive_int("grid_size", self.grid_size)
        _positive("window_px", self.window_px)
        _choice("mean_function", self.mean_function, MEAN_FUNCTIONS)
        _choice("prior", self.prior, PRIOR_MODES)
        _choice("conditioning", self.conditioning, CONDITIONING)
        _choice("igp_point", self.igp_point, IGP_POINT)
        _positive("jitter", self.jitter)
        _choice("ours_goal_stop_rule", self.ours_goal_stop_rule, GOAL_STOP_RULES)
        for name in ("lengthscale_bounds", "sigma_f_bounds", "sigma_n_bounds", "ours_lengthscale_bounds"):
            lo, hi = getattr(self, name)
            if not (0 < lo < hi and math.isfinite(hi)):
                raise ConfigError(f"{name} must be 0 < low < high < inf, got {(lo, hi)}")
        _nonneg_int("map_restarts", self.map_restarts)
        _positive_int("num_samples", self.num_samples)
        if not self.horizons or any(int(h) != h or h < 1 for h in self.horizons):
            raise ConfigError(f"horizons must be positive integers, got {self.horizons}")
        if list(self.horizons) != sorted(set(self.horizons)):
            raise ConfigError(f"horizons must be strictly increasing, got {self.horizons}")
        _nonneg_int("min_pairs_for_goal", self.min_pairs_for_goal)
        _positive_int("max_pairs", self.max_pairs)
        _positive_int("nuts_chains", self.nuts_chains)
        _nonneg_int("nuts_warmup", self.nuts_warmup)
        _positive_int("nuts_draws", self.nuts_draws)
        if not 0.0 < self.nuts_target_accept < 1.0:
            raise ConfigError(f"nuts_target_accept must be in (0, 1), got {self.nuts_target_accept}")
        _positive_int("nuts_max_tree_depth", self.nuts_max_tree_depth)
        _nonneg_int("nuts_seed", self.nuts_seed)
        _nonneg_int("nuts_predict_draws", self.nuts_predict_draws)
        _positive_int("sample_frame_stride", self.sample_frame_stride)
        if not 0.0 <= self.igp_alpha < 1.0:
            raise ConfigError(f"igp_alpha must be in [0, 1), got {self.igp_alpha}")
        _positive("igp_h_px", self.igp_h_px)
        _positive_int("igp_samples", self.igp_samples)
        _positive_int("igp_heading_steps", self.igp_heading_steps)
        if self.scenario_size < 2:
            raise ConfigError(f"scenario_size must be >= 2, got {self.scenario_size}")
        _positive_int("num_scenarios", self.num_scenarios)
        _positive_int("scenario_min_frames", self.scenario_min_frames)
        _positive_int("full_frame_stride", self.full_frame_stride)
        _positive("collision_radius_m", self.collision_radius_m)
        _positive_int("bootstrap_samples", self.bootstrap_samples)
        for f in dataclasses.fields(self):
            if f.name.startswith(("motion_gp_", "recalibration_")):
                _typed(f.name, getattr(self, f.name), f.type)
        _positive_int("motion_gp_velocity_window", self.motion_gp_velocity_window)
        _choice("motion_gp_target", self.motion_gp_target, MOTION_GP_TARGETS)
        _choice("motion_gp_grid_mode", self.motion_gp_grid_mode, MOTION_GP_GRID_MODES)
        _positive_int("motion_gp_num_inducing", self.motion_gp_num_inducing)
        _positive("motion_gp_noise_scale", self.motion_gp_noise_scale)
        _positive_int("motion_gp_goal_pairs", self.motion_gp_goal_pairs)
        _positive("motion_gp_jitter", self.motion_gp_jitter)
        if self.motion_gp_history_steps < 2:
            raise ConfigError(f"motion_gp_history_steps must be >= 2, got {self.motion_gp_history_steps}")
        if not self.motion_gp_gp_gain >= 0:
            raise ConfigError(f"motion_gp_gp_gain must be >= 0, got {self.motion_gp_gp_gain}")
        _positive("recalibration_prior_count", self.recalibration_prior_count)
        _positive_int("recalibration_lookback", self.recalibration_lookback)
        if self.recalibration_min_history < 2:
            raise ConfigError(f"recalibration_min_history must be >= 2, got {self.recalibration_min_history}")

    @property
    def cell_px(self) -> float:
        """Side of one grid cell, pixels."""
        return self.window_px / self.grid_size

    @property
    def num_cells(self) -> int:
        """M^2, the dimension of an occupancy grid vector."""
        return self.grid_size**2

    @property
    def max_horizon(self) -> int:
        return max(self.horizons)

    def replace(self, **changes: Any) -> Config:
        """A validated copy with ``changes`` applied (unknown keys are errors)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ConfigError(f"unknown config keys: {sorted(unknown)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Config:
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(values) - set(names)
        if unknown:
            raise ConfigError(f"unknown config keys: {sorted(unknown)}")
        kwargs = {}
        for key, value in values.items():
            default = names[key].default
            kwargs[key] = tuple(value) if isinstance(default, tuple) else value
        return cls(**kwargs)

    @classmethod
    def from_json(cls, text: str) -> Config:
        return cls.from_dict(json.loads(text))


def quick_config() -> Config:
    """A tiny configuration for smoke tests and ``--quick`` runs (minutes -> seconds)."""
    return Config(
        num_samples=16,
        horizons=(1, 2, 5),
        map_restarts=0,
        igp_samples=16,
        num_scenarios=2,
        full_frame_stride=40,
        bootstrap_samples=50,
        nuts_chains=2,
        nuts_warmup=50,
        nuts_draws=50,
        nuts_max_tree_depth=5,
        sample_frame_stride=1,
    )


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _typed(name: str, value: Any, kind: str) -> None:
    """``value`` is of the annotated ``kind`` (``"bool"``, ``"int"``, ``"float"`` or ``"str"``;
    a bool is not an int, an int is a float)."""
    ok = {"bool": isinstance(value, bool),
          "int": isinstance(value, int) and not isinstance(value, bool),
          "float": isinstance(value, (int, float)) and not isinstance(value, bool),
          "str": isinstance(value, str)}[kind]
    if not ok:
        raise ConfigError(f"{name} must be a {kind}, got {value!r}")


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a positive finite number, got {value!r}")


def _positive_int(name: str, value: int) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and value > 0):
        raise ConfigError(f"{name} must be a positive integer, got {value!r}")


def _nonneg_int(name: str, value: int) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
        raise ConfigError(f"{name} must be a non-negative integer, got {value!r}")


def _choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{name} must be one of {choices}, got {value!r}")
