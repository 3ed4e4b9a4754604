"""Goal inference (eq. 5) measured: accuracy against the number of observed steps.

For each pedestrian of a set (the test pedestrians, or a held-out fold of the training ones) and
``k = 1..K`` observed steps (``k`` pairs ``(O_s, v_s)``, positions ``z_0..z_k``), the goal
posterior under each goal's hyperparameters is compared with the pedestrian's true goal (the
training rule applied to its whole track, used only for scoring). Grids count every agent
observed at each frame, exactly as :func:`crowdgp.inference.crowd.observe_crowd` does.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import NDArray

from crowdgp.atomic import atomic_path
from crowdgp.config import Config
from crowdgp.inference.features import CrowdFeatures
from crowdgp.inference.map_fit import InteractionFit
from crowdgp.inference.rollout import goal_posterior
from crowdgp.models.features import all_grids, true_goals
from crowdgp.scene import Scene


class GoalAccuracy(NamedTuple):
    """Goal inference per pedestrian and number of observed steps.

    Attributes:
        ped_ids: ``(n,)``. true_goal: ``(n,)``. steps: ``(K,)`` = 1..K.
        posterior: ``(n, K, G)``. valid: ``(n, K)`` the pedestrian has k observed pairs.
        accuracy: ``(K,)`` fraction with argmax = true goal (valid only).
        log_score: ``(K,)`` mean log P(true goal).
    """

    ped_ids: NDArray[np.int64]
    true_goal: NDArray[np.int64]
    steps: NDArray[np.int64]
    posterior: NDArray[np.float64]
    valid: NDArray[np.bool_]
    accuracy: NDArray[np.float64]
    log_score: NDArray[np.float64]


def goal_accuracy(fit: InteractionFit, scene: Scene, ped_ids: NDArray, config: Config,
                  max_steps: int = 10, grids: NDArray | None = None) -> GoalAccuracy:
    grids = all_grids(scene, config) if grids is None else grids
    goals = true_goals(scene, ped_ids, config.goal_heading_steps, config.goal_stop_rule)
    keep = goals >= 0
    ped_ids, goals = np.asarray(ped_ids)[keep], goals[keep]
    n, d, g = len(ped_ids), config.num_cells, scene.num_goals
    x = np.zeros((n, max_steps, d))
    v = np.zeros((n, max_steps, 2))
    have = np.zeros(n, dtype=np.int64)
    for i, pid in enumerate(ped_ids):
        p = scene.ped_index(int(pid))
        rows = np.flatnonzero(scene.present[:, p])[: max_steps + 1]
        k = len(rows) - 1
        x[i, :k] = grids[rows[:-1], p]
        v[i, :k] = np.diff(scene.px[rows, p], axis=0)
        have[i] = k
    hyper = fit.hyper
    steps = np.arange(1, max_steps + 1)

    def posterior_at(k):
        mask = (np.arange(max_steps)[None, :] < k) & (np.arange(max_steps)[None, :] < have[:, None])
        feats = CrowdFeatures(x, v, mask, np.zeros((n, 2)), np.zeros((n, d)), np.ones(n, bool),
                              np.full(n, -1), np.full((n, g), 1.0 / g), n)
        post, _ = goal_posterior(hyper, jax.tree.map(jnp.asarray, feats), config.jitter, 1)
        return np.asarray(post)

    post = np.stack([posterior_at(k) for k in steps], axis=1)  # (n, K, G)
    valid = have[:, None] >= steps[None, :]
    correct = np.argmax(post, axis=-1) == goals[:, None]
    p_true = np.take_along_axis(post, goals[:, None, None], axis=-1)[..., 0]
    acc = np.array([correct[valid[:, k], k].mean() if valid[:, k].any() else np.nan for k in range(max_steps)])
    score = np.array([np.log(np.maximum(p_true[valid[:, k], k], 1e-300)).mean() if valid[:, k].any() else np.nan
                      for k in range(max_steps)])
    return GoalAccuracy(ped_ids, goals, steps, post, valid, acc, score)


def accuracy_csv(results: dict[str, GoalAccuracy]) -> str:
    lines = ["mean_function,observed_steps,num_peds,accuracy,mean_log_p_true"]
    for name, r in results.items():
        for k, step in enumerate(r.steps):
            lines.append(f"{name},{step},{int(r.valid[:, k].sum())},{float(r.accuracy[k])!r},{float(r.log_score[k])!r}")
    return "\n".join(lines) + "\n"


def plot_accuracy(results: dict[str, GoalAccuracy], path, num_goals: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    for name, r in results.items():
        ax.plot(r.steps, r.accuracy, "o-", label=f"{name} mean")
    ax.axhline(1.0 / num_goals, color="gray", ls=":", label="uniform guess")
    ax.set_xlabel("observed steps (pairs)")
    ax.set_ylabel("goal-inference accuracy")
    ax.set_ylim(0, 1.02)
    ax.legend()
    ax.set_title("P(goal | observed path), eq. 5: argmax = true goal")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
