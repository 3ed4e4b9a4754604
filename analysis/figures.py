"""Figures of predictions (the paper's Fig. 3) and of the learned behaviour (Fig. 4)."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from crowdgp.atomic import atomic_path
from crowdgp.inference.map_fit import InteractionFit
from crowdgp.models.gp import Hyper, collapsed_noise, condition, predict_one


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    """Write ``fig`` atomically to ``path`` (format from its suffix, PNG without one), close it."""
    plt = pyplot()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path


def _scene_axes(ax, scene):
    plt = pyplot()
    if scene.reference_image is not None:
        img = plt.imread(scene.reference_image)
        img = img.astype(np.float64) / (255.0 if img.dtype.kind in "ui" else 1.0)
        if img.ndim == 3:  # luminance
            img = img[..., :3] @ np.array([0.299, 0.587, 0.114])
        # a light photograph in 8 grey levels: the paths stand out, and the PNG stays small
        ax.imshow(0.55 + 0.45 * np.round(img * 7) / 7, cmap="gray", vmin=0, vmax=1)
        ax.set_xlim(0, img.shape[1])
        ax.set_ylim(img.shape[0], 0)
    else:
        ax.invert_yaxis()
    ax.set_xlabel("x = column (px)")
    ax.set_ylabel("y = row (px)")


def plot_forecast(scene, forecast, path: str | Path, *, max_clouds: int = 100) -> Path:
    """Observed paths, sample clouds, the predicted mean and the true future (Fig. 3)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 7), constrained_layout=True)
    _scene_axes(ax, scene)
    colors = plt.get_cmap("tab20")
    h = len(forecast.frames)
    for i, pid in enumerate(forecast.agent_ids):
        c = colors(i % 20)
        hist = forecast.history_px[i]
        ax.plot(hist[:, 0], hist[:, 1], "-", color=c, lw=2)
        cloud = forecast.samples_px[:max_clouds, :, i].reshape(-1, 2)
        ax.scatter(cloud[:, 0], cloud[:, 1], s=1, color=c, alpha=0.15)
        ax.plot(forecast.mean_px[:, i, 0], forecast.mean_px[:, i, 1], "--", color=c, lw=1.5)
        track = scene.track(int(pid))
        future = track.px[(track.frames > forecast.frame) & (track.frames <= forecast.frames[-1])]
        if len(future):
            ax.plot(future[:, 0], future[:, 1], ":", color="k", lw=1.2)
        label = f"{pid}" + (" (robot)" if forecast.robot == i else "")
        ax.annotate(label, hist[-1], fontsize=7, color="w", xytext=(3, 3), textcoords="offset points")
    ax.plot([], [], "-", color="gray", label="observed")
    ax.plot([], [], "--", color="gray", label="predicted mean")
    ax.plot([], [], ":", color="k", label="true future")
    ax.scatter([], [], s=4, color="gray", label="samples")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"frame {forecast.frame}: {len(forecast.agent_ids)} agents, H = {h}, "
                 f"S = {forecast.samples_px.shape[0]}")
    return save_figure(fig, path, dpi=90)


def goal_direction_cells(goal_px, agent_px, grid_size: int) -> np.ndarray:
    """``(M*M,)`` bool: the cells whose centre lies towards the goal from the agent (cosine > 0.5)."""
    m = grid_size
    centres = (np.stack(np.meshgrid(np.arange(m), np.arange(m)), -1).reshape(-1, 2) + 0.5) - m / 2
    d = np.asarray(goal_px, float) - np.asarray(agent_px, float)
    d = d / (np.linalg.norm(d) + 1e-12)
    cos = centres @ d / np.linalg.norm(centres, axis=1)
    return cos > 0.5


def learned_behaviour_grids(towards: np.ndarray, grid_size: int, count: float = 1.0) -> dict[str, np.ndarray]:
    """Hand-made occupancy grids: empty; blocked towards the goal; blocked behind; crowded."""
    behind = np.zeros_like(towards)
    flat = np.arange(grid_size * grid_size)
    a, b = flat % grid_size, flat // grid_size
    mirror = (grid_size - 1 - a) + grid_size * (grid_size - 1 - b)
    behind[mirror[towards]] = True
    return {
        "empty": np.zeros(grid_size * grid_size),
        "blocked towards goal": count * towards.astype(float),
        "blocked behind": count * behind.astype(float),
        "crowded all round": np.full(grid_size * grid_size, count),
    }


def learned_velocities(fit: InteractionFit, goal: int, grids: np.ndarray, jitter: float = 1e-8):
    """Predicted mean velocity ``(n, 2)`` of goal ``goal``'s GPs conditioned on its training pairs."""
    out = []
    for a in range(2):
        h = jax.tree.map(lambda x: jnp.asarray(x)[goal, a], fit.hyper)
        h = Hyper(*h)
        tr = jax.tree.map(lambda x: x[goal, a], fit.data)
        post = condition(h, tr.inputs, tr.mean, collapsed_noise(h, tr), tr.mask, jitter)
        mean = jax.vmap(predict_one, in_axes=(None, 0))(post, jnp.asarray(grids))[0]
        out.append(np.asarray(mean))
    return np.stack(out, -1)


def plot_learned_behaviour(fit: InteractionFit, goal: int, destinations_px, agent_px, grid_size: int,
                           path: str | Path, jitter: float = 1e-8) -> Path:
    """The learned behaviour figure (Fig. 4): mean velocity for hand-made grids of one goal."""
    plt = pyplot()
    towards = goal_direction_cells(destinations_px[goal], agent_px, grid_size)
    cases = learned_behaviour_grids(towards, grid_size)
    vel = learned_velocities(fit, goal, np.stack(list(cases.values())), jitter)
    fig, axes = plt.subplots(1, len(cases), figsize=(3.2 * len(cases), 3.6), constrained_layout=True)
    scale = max(np.max(np.linalg.norm(vel, axis=1)), 1e-6)
    for ax, (name, grid), v in zip(axes, cases.items(), vel):
        ax.imshow(grid.reshape(grid_size, grid_size), cmap="Greys", vmin=0, vmax=2,
                  extent=(-0.5, grid_size - 0.5, grid_size - 0.5, -0.5))
        for k in np.flatnonzero(towards):
            ax.add_patch(plt.Rectangle((k % grid_size - 0.5, k // grid_size - 0.5), 1, 1, fill=False,
                                       ec="tab:green", lw=2))
        c = (grid_size - 1) / 2
        arrow = v / scale * (grid_size / 2.2)
        ax.arrow(c, c, arrow[0], 0, color="tab:red", width=0.05, length_includes_head=True)
        ax.arrow(c, c, 0, arrow[1], color="tab:blue", width=0.05, length_includes_head=True)
        ax.set_title(f"{name}\nv = ({v[0]:.1f}, {v[1]:.1f}) px/step", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"goal {goal}: predicted mean velocity (red x, blue y); green = cells towards the goal")
    return save_figure(fig, path)
