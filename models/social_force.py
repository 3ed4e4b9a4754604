"""Social Force baseline (Helbing & Molnar 1995) through the ``pysocialforce`` library (1.1.2).

Everything here is in metres and seconds (the units the force parameters are made for); the
predictor in :mod:`crowdgp.inference.baseline_predictors` converts pixels with the scene's
homography. Goals are placed as in the paper's IGP variant (Sec. V-A): along the average heading
of the last few observed steps (:func:`heading_goals`), the robot's at its known destination.

``pysocialforce`` has quirks that silently change a simulation; each is handled here, on purpose:

1. **Step length.** Its ``[scene] step_width`` is 1.0 s in the default TOML, but ``PedState``
   reads ``step_width`` (and ``max_speed_multiplier``, ``agent_radius``, ``tau``) from the *top
   level* of the configuration, where the default file has none, so its code default 0.4 s is
   what actually runs. Neither is the data's step in general: :func:`sf_config` writes the
   data's ``seconds_per_step`` at the top level *and* under ``[scene]``.
2. **Runaway speed.** The desired force drives every agent to ``max_speed_multiplier`` (default
   1.3) times its initial speed, so a lone walker accelerates by 30 %. We use 1.0: the desired
   speed is the observed speed (measured on the training pedestrians, see
   :data:`DEFAULT_PARAMS`).
3. **Standing agents never move.** The speed cap is ``multiplier * initial speed``, so an agent
   with zero initial speed stays put forever. We give an agent whose observed speed is below
   ``params.min_speed`` a velocity of ``min_speed`` towards its goal (zero if it has no goal
   direction): it then creeps at ``min_speed`` (1 mm/s: under 1 cm in 20 steps), i.e. a
   standing pedestrian is predicted to keep standing, as constant velocity predicts, while it
   still repels the others.
4. **A zero is the default.** ``Config.__call__`` returns ``value or default``, so a configured
   0 (or ``False`` where the default is truthy) silently becomes the library's default.
   :func:`sf_config` refuses non-positive numbers; use a tiny positive value where 0 is meant.
5. **Sections are replaced, not merged.** A user TOML replaces whole sections of the defaults
   (``dict.update``), so :func:`sf_config` writes every parameter of every section it uses.
6. **Import side effects.** ``import pysocialforce`` sets the root logger to DEBUG, adds a
   stream handler and a ``FileHandler("file.log")`` in the current folder. :func:`_library`
   imports it lazily inside a temporary folder, with logging disabled, and restores the root
   logger's level and handlers (and closes the added ones) afterwards.
7. **Numba compiles on first use** (5-15 s, once per process): :func:`warm_up` runs one tiny
   simulation; the predictor's factory calls it so that no timed ``predict`` pays it.
8. **Every construction parses TOML** (its defaults and ours, 2-4 ms, as long as the rollout
   itself): :func:`_simulator` builds one ``Simulator`` per configuration and gives each
   prediction a fresh copy with new pedestrians (same result as the constructor, tested).

Obstacles: none. The scene's ``map.png`` is not used: the library takes line segments (a
raster would need converting) and its obstacle force is a per-agent Python loop.
Groups: off (``enable_group = false``: no group ids are known at prediction time).
"""

from __future__ import annotations

import copy
import functools
import io
import logging
import os
import tempfile
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray


class SocialForceParams(NamedTuple):
    """The knobs of the Social Force baseline (metres, seconds).

    Attributes:
        goal_distance: distance from the current position to a pedestrian's heading goal, m.
            The library halts an agent within 0.5 m of its goal, so this is also how far a
            pedestrian can walk: 100 m, the goal is a direction only (nobody arrives).
        relaxation_time: ``tau`` of the desired force ``(v0 e - v) / tau``, s.
        max_speed_multiplier: desired speed and speed cap as a multiple of the initial speed.
        social_factor, lambda_importance, gamma, n, n_prime: the pedestrian-pedestrian force
            (Moussaid et al. 2009), the library's defaults.
        goal_threshold: within this distance of its goal an agent brakes, m.
        min_speed: initial speed given to agents observed at a lower speed, m/s (quirk 3).
    """

    goal_distance: float = 100.0
    relaxation_time: float = 0.5
    max_speed_multiplier: float = 1.0
    social_factor: float = 5.1
    lambda_importance: float = 2.0
    gamma: float = 0.35
    n: float = 2.0
    n_prime: float = 3.0
    goal_threshold: float = 0.2
    min_speed: float = 1e-3


#: The values used by the ``social_force`` predictor. Chosen on the ETH training pedestrians
#: (first 50, frames before the test part, H = 20): the table is in
#: :mod:`crowdgp.inference.baseline_predictors`.
DEFAULT_PARAMS = SocialForceParams()


def heading_goals(
    history: ArrayLike, observed: ArrayLike, heading_steps: int, distance: float
) -> NDArray[np.float64]:
    """Goals along the average heading of the last observed steps (the paper's IGP variant).

    The average heading of agent ``i`` is the mean of its observed steps ``z_s - z_{s-1}`` among
    the last ``heading_steps`` steps ending at the last column (a step counts where both ends
    are observed). The goal is ``z_t + distance * heading / |heading|``; an agent whose average
    heading is zero gets ``z_t`` (no direction). Works in any unit (pixels or metres), the
    ``distance`` is in the same unit.

    Args:
        history: ``(N, T, 2)`` right-aligned positions, column ``T-1`` is ``t`` (observed), NaN
            where not observed. observed: ``(N, T)`` bool.
        heading_steps: ``k >= 1``. distance: ``> 0``.

    Returns:
        ``(N, 2)`` goals.
    """
    history = np.asarray(history, dtype=np.float64)
    observed = np.asarray(observed, dtype=bool)
    if history.ndim != 3 or history.shape[-1] != 2 or observed.shape != history.shape[:2]:
        raise ValueError(
            f"expected history (N, T, 2) and observed (N, T), got {history.shape} and "
            f"{observed.shape}"
        )
    if history.shape[1] < 2:
        raise ValueError("a heading needs at least two history columns")
    if int(heading_steps) != heading_steps or heading_steps < 1:
        raise ValueError(f"heading_steps must be a positive integer, got {heading_steps!r}")
    if not distance > 0:
        raise ValueError(f"distance must be positive, got {distance!r}")
    k = min(int(heading_steps), history.shape[1] - 1)
    steps = np.diff(history[:, -(k + 1) :], axis=1)  # (N, k, 2)
    valid = observed[:, -(k + 1) :][:, 1:] & observed[:, -(k + 1) :][:, :-1]
    count = valid.sum(axis=1)
    total = np.where(valid[..., None], steps, 0.0).sum(axis=1)
    mean = total / np.maximum(count, 1)[:, None]
    norm = np.linalg.norm(mean, axis=1, keepdims=True)
    direction = np.where(norm > 0, mean / np.where(norm > 0, norm, 1.0), 0.0)
    return history[:, -1] + distance * direction


def sf_config(params: SocialForceParams, seconds_per_step: float) -> dict:
    """The complete ``pysocialforce`` configuration, every value explicit (quirks 1, 4, 5).

    Raises:
        ValueError: a non-positive or non-finite number (the library would replace it with its
            default without a word).
    """
    values = dict(params._asdict(), seconds_per_step=seconds_per_step)
    for name, value in values.items():
        if not (np.isfinite(value) and value > 0):
            raise ValueError(
                f"social force parameter {name} must be a positive finite number, got {value!r} "
                "(pysocialforce silently replaces a 0 with its default; use a tiny positive "
                "value where 0 is meant)"
            )
    scene = {
        # quirk 1: PedState reads these from the top level, [scene] only holds enable_group
        "step_width": float(seconds_per_step),
        "max_speed_multiplier": float(params.max_speed_multiplier),
        "agent_radius": 0.35,
        "tau": float(params.relaxation_time),
        "resolution": 10.0,
    }
    return {
        **scene,
        "scene": {**scene, "enable_group": False},
        "desired_force": {
            "factor": 1.0,
            "relaxation_time": float(params.relaxation_time),
            "goal_threshold": float(params.goal_threshold),
        },
        "social_force": {
            "factor": float(params.social_factor),
            "lambda_importance": float(params.lambda_importance),
            "gamma": float(params.gamma),
            "n": float(params.n),
            "n_prime": float(params.n_prime),
        },
        "obstacle_force": {"factor": 10.0, "sigma": 0.2, "threshold": 3.0},
    }


@functools.lru_cache(maxsize=1)
def _library():
    """``pysocialforce``, imported once without its side effects on logging and the cwd (quirk 6).

    The library's logging module creates ``file.log`` in the current folder at import: the
    import runs inside a temporary folder (``os.chdir`` is process-wide; this happens once per
    process). ``logging.disable`` silences what its DEBUG stream handler would print meanwhile
    (matplotlib's and numba's debug records); level, handlers and the disable level are restored.
    """
    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    disabled = logging.root.manager.disable
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="crowdgp-pysocialforce-") as tmp:
        logging.disable(logging.CRITICAL)
        try:
            os.chdir(tmp)
            import pysocialforce
            import toml
        finally:
            os.chdir(cwd)
            for handler in list(root.handlers):
                if handler not in handlers:
                    root.removeHandler(handler)
                    handler.close()
            root.setLevel(level)
            logging.disable(disabled)
    return pysocialforce, toml


@functools.lru_cache(maxsize=32)
def _template(params: SocialForceParams, seconds_per_step: float):
    """A ``Simulator`` built once per configuration through the library's own constructor.

    The library parses its default TOML and ours at every construction (about 2-4 ms, as long
    as a 20-step rollout of 10 agents); :func:`_simulator` reuses this one's parsed config.
    """
    psf, toml = _library()
    text = toml.dumps(sf_config(params, seconds_per_step))
    dummy = np.array([[0.0, 0.0, 1.0, 0.0, 10.0, 0.0]])
    return psf.Simulator(dummy, config_file=io.StringIO(text))


def _simulator(state: NDArray[np.float64], params: SocialForceParams, seconds_per_step: float):
    """A fresh simulator of ``state``: what ``Simulator(state, config_file=...)`` does, minus the
    TOML parsing (a shallow copy of the template with new pedestrians and forces bound to them,
    exactly the two steps of ``Simulator.__init__`` that depend on the state; checked against
    the constructor in the tests)."""
    psf, _ = _library()
    template = _template(params, seconds_per_step)
    sim = copy.copy(template)
    sim.peds = psf.scene.PedState(state, None, template.config)
    sim.forces = sim.make_forces(template.config)
    return sim


def _separate_coincident(positions: NDArray[np.float64], eps: float = 1e-6) -> NDArray[np.float64]:
    """Move agents that share a position apart by 1 mm (the social force is 0/0 between them)."""
    out = positions.copy()
    n = len(out)
    for i in range(1, n):
        d = np.linalg.norm(out[:i] - out[i], axis=1)
        if np.any(d < eps):
            out[i] += np.array([1e-3 * i, 0.0])
    return out


def initial_velocities(
    positions: ArrayLike, velocities: ArrayLike, goals: ArrayLike, min_speed: float
) -> NDArray[np.float64]:
    """Velocities with every speed below ``min_speed`` replaced by ``min_speed`` towards the goal.

    Quirk 3: the library caps each agent at a multiple of its initial speed, so an agent that
    starts at rest never moves. An agent at its goal (no direction) keeps a zero velocity.

    Args: positions, velocities, goals: ``(N, 2)`` metres, m/s, metres. Returns ``(N, 2)`` m/s.
    """
    positions = np.asarray(positions, dtype=np.float64)
    velocities = np.asarray(velocities, dtype=np.float64)
    to_goal = np.asarray(goals, dtype=np.float64) - positions
    dist = np.linalg.norm(to_goal, axis=1, keepdims=True)
    towards = np.where(dist > 0, to_goal / np.where(dist > 0, dist, 1.0), 0.0)
    slow = np.linalg.norm(velocities, axis=1) < min_speed
    return np.where(slow[:, None], min_speed * towards, velocities)


def simulate(
    positions: ArrayLike,
    velocities: ArrayLike,
    goals: ArrayLike,
    *,
    seconds_per_step: float,
    horizon: int,
    params: SocialForceParams = DEFAULT_PARAMS,
) -> NDArray[np.float64]:
    """Roll the Social Force model ``horizon`` steps of ``seconds_per_step`` forward.

    Args:
        positions: ``(N, 2)`` metres at the prediction step. velocities: ``(N, 2)`` m/s (the
            initial speed is also the desired speed, times ``params.max_speed_multiplier``).
        goals: ``(N, 2)`` metres.
        seconds_per_step: the data's step (0.4 s in ETH). horizon: ``H >= 1``.

    Returns:
        ``(H, N, 2)`` predicted positions, metres.
    """
    positions = np.asarray(positions, dtype=np.float64)
    velocities = np.asarray(velocities, dtype=np.float64)
    goals = np.asarray(goals, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2 or len(positions) == 0:
        raise ValueError(f"expected positions of shape (N, 2) with N >= 1, got {positions.shape}")
    if velocities.shape != positions.shape or goals.shape != positions.shape:
        raise ValueError(
            f"positions, velocities and goals must share a shape, got {positions.shape}, "
            f"{velocities.shape}, {goals.shape}"
        )
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    positions = _separate_coincident(positions)
    velocities = initial_velocities(positions, velocities, goals, params.min_speed)
    state = np.ascontiguousarray(np.concatenate([positions, velocities, goals], axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        sim = _simulator(state, params, float(seconds_per_step))
        sim.step(int(horizon))
    states, _ = sim.get_states()
    return np.array(states[1:, :, 0:2])


def warm_up() -> None:
    """Import the library and compile its numba kernels now (once per process, quirk 7)."""
    simulate(
        np.array([[0.0, 0.0], [5.0, 0.1]]),
        np.array([[1.0, 0.0], [-1.0, 0.0]]),
        np.array([[10.0, 0.0], [-5.0, 0.0]]),
        seconds_per_step=0.4,
        horizon=2,
    )
