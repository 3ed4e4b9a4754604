"""The Python API of prediction: a scene, a frame, a horizon -> goal posteriors and samples.

    forecast = predict(fit, scene, frame=5000, horizon=20, robot=171, robot_goal=0,
                       num_samples=100, key=jax.random.key(0))

Shapes: ``S`` samples, ``H`` steps, ``N`` agents (every agent observed at ``frame`` and the step
before; the robot is one of them), ``G`` goals. Pixels are (x=col, y=row); metres through the
scene's homography per point.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import xarray as xr
from numpy.typing import NDArray

from crowdgp.config import Config
from crowdgp.inference.crowd import observe_crowd
from crowdgp.inference.map_fit import InteractionFit
from crowdgp.inference.ours_predictor import OursPredictor
from crowdgp.scene import Scene


class CrowdForecast(NamedTuple):
    """What :func:`predict` returns.

    Attributes:
        agent_ids: ``(N,)``. frame: the prediction frame ``t``. frames: ``(H,)`` future frames.
        samples_px: ``(S, H, N, 2)``; samples_m: the same in metres.
        mean_px: ``(H, N, 2)`` the sample mean per step; mean_m: in metres.
        goal_posterior: ``(N, G)`` P(goal | observed path) (one-hot for the robot).
        used_prior: ``(N,)`` bool, too few observations: the goal posterior is the prior.
        robot: index of the robot in ``agent_ids`` or ``None``; robot_goal: its goal or ``None``.
        history_px: ``(N, T, 2)`` the observed paths (NaN where unobserved).
        method: the method that made it (``ours``, ``crowdgp``).
    """

    agent_ids: NDArray[np.int64]
    frame: int
    frames: NDArray[np.int64]
    samples_px: NDArray[np.float64]
    samples_m: NDArray[np.float64]
    mean_px: NDArray[np.float64]
    mean_m: NDArray[np.float64]
    goal_posterior: NDArray[np.float64]
    used_prior: NDArray[np.bool_]
    robot: int | None
    robot_goal: int | None
    history_px: NDArray[np.float64]
    method: str = "ours"


def predict(
    fit: InteractionFit,
    scene: Scene,
    frame: int,
    horizon: int,
    *,
    key,
    robot: int | None = None,
    robot_goal: int | None = None,
    num_samples: int = 100,
    config: Config | None = None,
    grid_mode: str = "mean",
) -> CrowdForecast:
    """Joint prediction of every agent at ``frame`` for ``horizon`` steps (Algorithm 1).

    Args:
        fit: a fitted interaction model (``crowdgp fit`` / :func:`crowdgp.inference.training.train`).
        scene: the scene; only what is observed up to ``frame`` is used.
        frame: the prediction frame. horizon: H steps (0.4 s each on ETH).
        key: a JAX PRNG key (same key, same samples).
        robot: the id of the pedestrian who is the robot; ``robot_goal``: its destination index.
        num_samples: S Monte Carlo samples. config: options (default ``Config()``).
        grid_mode: ``"mean"`` (the paper), ``"per_sample"`` or ``"frozen"``.
    """
    config = (config or Config()).replace(num_samples=num_samples)
    crowd = observe_crowd(scene, frame, robot=robot, robot_goal=robot_goal)
    predictor = OursPredictor(fit, config, grid_mode=grid_mode)
    feats, out = predictor.rollout(crowd, horizon, key)
    n = feats.num_agents
    samples = np.asarray(out.samples)[:, :, :n]
    return crowd_forecast(scene, crowd, frame, samples, samples.mean(axis=0),
                          np.asarray(out.goal_posterior).mean(axis=0)[:n], np.asarray(out.used_prior)[:n],
                          method=predictor.name)


def crowd_forecast(scene: Scene, crowd, frame: int, samples_px, mean_px, goal_posterior, used_prior, *,
                   method: str) -> CrowdForecast:
    """The :class:`CrowdForecast` of a method's prediction for ``crowd`` observed at ``frame``:
    ``samples_px (S, H, N, 2)``, ``mean_px (H, N, 2)``, ``goal_posterior (N, G)``,
    ``used_prior (N,)``; metres through the scene's homography."""
    horizon = np.asarray(mean_px).shape[0]
    return CrowdForecast(
        agent_ids=crowd.agent_ids,
        frame=int(frame),
        frames=frame + scene.frames_per_step * np.arange(1, horizon + 1),
        samples_px=samples_px,
        samples_m=scene.to_world(samples_px),
        mean_px=mean_px,
        mean_m=scene.to_world(mean_px),
        goal_posterior=goal_posterior,
        used_prior=used_prior,
        robot=crowd.robot,
        robot_goal=crowd.robot_goal,
        history_px=crowd.history_px,
        method=method,
    )


def forecast_dataset(fc: CrowdForecast, provenance: dict) -> xr.Dataset:
    """The forecast as a netCDF-ready dataset: dims sample, step, agent, xy, goal."""
    import json

    ds = xr.Dataset(
        {
            "samples_px": (("sample", "step", "agent", "xy"), fc.samples_px, {"units": "px"}),
            "samples_m": (("sample", "step", "agent", "xy"), fc.samples_m, {"units": "m"}),
            "mean_px": (("step", "agent", "xy"), fc.mean_px, {"units": "px"}),
            "mean_m": (("step", "agent", "xy"), fc.mean_m, {"units": "m"}),
            "goal_posterior": (("agent", "goal"), fc.goal_posterior),
            "used_prior": (("agent",), fc.used_prior.astype(np.int8)),
            "is_robot": (("agent",), (np.arange(len(fc.agent_ids)) == (-1 if fc.robot is None else fc.robot)).astype(np.int8)),
        },
        coords={
            "agent": fc.agent_ids,
            "step": np.arange(1, len(fc.frames) + 1),
            "frame": ("step", fc.frames),
            "xy": ["x", "y"],
            "goal": np.arange(fc.goal_posterior.shape[1]),
            "sample": np.arange(fc.samples_px.shape[0]),
        },
    )
    ds.attrs.update(
        prediction_frame=fc.frame,
        robot_id=-1 if fc.robot is None else int(fc.agent_ids[fc.robot]),
        robot_goal=-1 if fc.robot_goal is None else int(fc.robot_goal),
        method=fc.method,
        config=json.dumps(provenance["config"], sort_keys=True),
        data_sha256=provenance["data_sha256"],
        code_version=provenance["code_version"],
    )
    return ds


FORECAST_FORMAT = "crowdgp-forecast"
FORECAST_VERSION = 1
_FORECAST_VARS = ("samples_px", "samples_m", "mean_px", "mean_m", "goal_posterior", "used_prior", "is_robot")


def save_forecast(path, fc: CrowdForecast, provenance: dict):
    """Write the forecast atomically with its format, version and content checksum."""
    from crowdgp.fileformat import content_hash, write_netcdf

    return write_netcdf(path, forecast_dataset(fc, provenance), tag=("format", FORECAST_FORMAT),
                        version=FORECAST_VERSION, checksum=content_hash)


def load_forecast(path) -> xr.Dataset:
    """Read a forecast file back; a clear :class:`~crowdgp.errors.ModelFileError` if it is not a
    whole, unmodified crowdgp forecast of this format version."""
    from pathlib import Path

    from crowdgp.fileformat import check_checksum, check_header, check_present, content_hash, read_netcdf

    path = Path(path)
    ds = read_netcdf(path, "forecast")
    check_header(ds.attrs, path, what="forecast", tag=("format", FORECAST_FORMAT), description="forecast",
                 version=FORECAST_VERSION, advice="predict again")
    check_present(path, ds.data_vars, _FORECAST_VARS)
    check_checksum(ds.attrs, path, lambda: content_hash(ds))
    return ds
