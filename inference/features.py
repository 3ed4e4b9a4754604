"""What the interaction model reads from a :class:`~crowdgp.inference.crowd.Crowd` (no future).

For each agent of the crowd: its observed pairs ``(O_s, v_s)`` for steps ``s <= t-1``
(``v_s = z_{s+1} - z_s``, so they use positions up to ``t`` only), its position ``z_t`` and grid
``O_t``. Past grids count every agent the crowd's universe observed at that frame (predicted
agents and the others). ``O_t`` counts every agent observed at ``t``.

Arrays are padded (agents to the next power of two, at least 4; pairs to 16 or ``max_pairs``) so
that the jitted simulator compiles for a few shapes only; padded agents have ``agent_mask = False`` and sit far
away, padded pairs have ``pair_mask = False``.

``own`` holds the same pairs with repeated grids collapsed exactly (:class:`CollapsedPairs`; see
:mod:`crowdgp.models.gp`, "Exact collapse"): on ETH an agent's up to 64 pairs have 1-38 distinct
grids (mostly <= 16), so the simulator factorises ``U x U`` instead of ``P x P`` matrices.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from crowdgp.inference.crowd import Crowd
from crowdgp.models.grids import frame_grids_numpy

FAR_AWAY = 1e7  # px: padded agents sit here, outside every window


class CollapsedPairs(NamedTuple):
    """Each agent's observed pairs with identical grids grouped (padded to ``U`` groups).

    Attributes:
        inputs: ``(N, U, M^2)`` distinct grids. mean: ``(N, U, 2)`` mean velocity per grid, px/step.
        counts: ``(N, U)`` pairs per grid (0 on padding). within_ss: ``(N, U, 2)`` sum of squared
            deviations from that mean. mask: ``(N, U)`` bool, real groups.
    """

    inputs: NDArray[np.float64]
    mean: NDArray[np.float64]
    counts: NDArray[np.float64]
    within_ss: NDArray[np.float64]
    mask: NDArray[np.bool_]


class CrowdFeatures(NamedTuple):
    """Padded model inputs of one crowd.

    Attributes:
        pair_grids: ``(N, P, M^2)`` observed grids O_s. pair_velocities: ``(N, P, 2)`` px/step.
        pair_mask: ``(N, P)`` bool.
        current: ``(N, 2)`` z_t, pixels. grid_now: ``(N, M^2)`` O_t.
        agent_mask: ``(N,)`` bool, real agents.
        known_goal: ``(N,)`` int, the goal index of an agent whose goal is known (the robot), -1
            otherwise.
        goal_prior: ``(N, G)`` prior over goals (uniform by default; one-hot for the robot).
        num_agents: real agents (the first ``num_agents`` rows).
        own: the same pairs collapsed by grid (:class:`CollapsedPairs`), or ``None`` (then the
            simulator works on the raw pairs).
    """

    pair_grids: NDArray[np.float64]
    pair_velocities: NDArray[np.float64]
    pair_mask: NDArray[np.bool_]
    current: NDArray[np.float64]
    grid_now: NDArray[np.float64]
    agent_mask: NDArray[np.bool_]
    known_goal: NDArray[np.int64]
    goal_prior: NDArray[np.float64]
    num_agents: int
    own: CollapsedPairs | None = None


def collapse_pairs(pair_grids: NDArray, pair_velocities: NDArray, pair_mask: NDArray,
                   max_pairs: int) -> CollapsedPairs:
    """Group each agent's identical pair grids: ``(N, P, D)``, ``(N, P, 2)``, ``(N, P)`` ->
    :class:`CollapsedPairs` padded to ``U = group_bucket(max distinct grids, max_pairs)``."""
    n, _, d = pair_grids.shape
    agent, col = np.nonzero(pair_mask)
    # one sort for all agents: rows (agent, grid) are unique groups
    keys = np.concatenate([agent[:, None].astype(np.float64), pair_grids[agent, col]], axis=1)
    order = np.lexsort(keys.T[::-1])  # rows sorted by agent, then grid (like np.unique(axis=0))
    sk = keys[order]
    first = np.ones(len(sk), bool)
    first[1:] = np.any(sk[1:] != sk[:-1], axis=1)
    uniq = sk[first]
    inverse = np.empty(len(sk), np.int64)
    inverse[order] = np.cumsum(first) - 1
    counts = np.bincount(inverse, minlength=len(uniq)).astype(np.float64)
    v = pair_velocities[agent, col]
    mean = np.stack([np.bincount(inverse, weights=v[:, a], minlength=len(uniq)) for a in range(2)], 1)
    mean /= counts[:, None]
    dev = (v - mean[inverse]) ** 2
    ss = np.stack([np.bincount(inverse, weights=dev[:, a], minlength=len(uniq)) for a in range(2)], 1)
    group_agent = uniq[:, 0].astype(np.int64)
    per_agent = np.bincount(group_agent, minlength=n)
    u_real = int(per_agent.max()) if len(uniq) else 0
    u_pad = group_bucket(u_real, max(max_pairs, u_real))
    slot = np.arange(len(uniq)) - np.concatenate([[0], np.cumsum(per_agent)])[group_agent]
    inputs = np.zeros((n, u_pad, d))
    mean_out = np.zeros((n, u_pad, 2))
    counts_out = np.zeros((n, u_pad))
    ss_out = np.zeros((n, u_pad, 2))
    mask = np.zeros((n, u_pad), bool)
    inputs[group_agent, slot] = uniq[:, 1:]
    mean_out[group_agent, slot] = mean
    counts_out[group_agent, slot] = counts
    ss_out[group_agent, slot] = ss
    mask[group_agent, slot] = True
    mean, counts, ss = mean_out, counts_out, ss_out
    return CollapsedPairs(inputs, mean, counts, ss, mask)


def pair_bucket(n: int, max_pairs: int) -> int:
    """Padded pair count: 16 or ``max_pairs`` (two shapes to compile for)."""
    return min(16, max_pairs) if n <= 16 else max_pairs


def group_bucket(n: int, max_pairs: int) -> int:
    """Padded number of distinct grids per agent: the next power of two, at least 8, at most
    ``max_pairs``. Conditioning the 128 GPs of an 11-agent crowd (padded to 16, G = 4) costs 5.8
    / 1.8 / 0.7 ms at U = 32 / 16 / 8 (measured side by side), and ETH's evaluation crowds need
    U <= 8 in 60 % and U <= 16 in 93 % of the 1953 predictions of both protocols; each padded
    size is one more compiled simulator (seconds, once per compilation cache)."""
    return min(max(8, 1 << max(0, int(n) - 1).bit_length()), max_pairs)


def bucket(n: int, minimum: int) -> int:
    """The padded size of ``n``: the next power of two, at least ``minimum``."""
    return max(minimum, 1 << max(0, int(n) - 1).bit_length())


def crowd_features(
    crowd: Crowd,
    grid_size: int,
    window_px: float,
    *,
    goal_prior: NDArray | None = None,
    max_pairs: int = 64,
    min_agents: int = 4,
) -> CrowdFeatures:
    """Observed pairs and current state of every agent of ``crowd`` (see module docstring)."""
    n, t_len, _ = crowd.history_px.shape
    g = len(crowd.destinations_px)
    # all agents of the universe at each history step: predicted first, then the others
    pos = np.concatenate([crowd.history_px, crowd.others_px], axis=0)  # (N+K, T, 2)
    obs = np.concatenate([crowd.observed, crowd.others_observed], axis=0)
    pos_t = np.transpose(np.where(obs[..., None], pos, 0.0), (1, 0, 2))  # (T, N+K, 2)
    grids = frame_grids_numpy(pos_t, obs.T, grid_size, window_px)
    grids = np.transpose(grids[:, :n], (1, 0, 2))  # (N, T, D)

    pair_ok = crowd.observed[:, :-1] & crowd.observed[:, 1:]  # (N, T-1)
    vel = np.diff(np.where(crowd.observed[..., None], crowd.history_px, 0.0), axis=1)
    # each agent's latest (at most max_pairs) pairs, packed to the front of its row: those with at
    # most max_pairs of its pairs at or after them
    keep = pair_ok & (np.cumsum(pair_ok[:, ::-1], axis=1)[:, ::-1] <= max_pairs)
    p_real = int(keep.sum(axis=1).max()) if n else 0
    p_pad = pair_bucket(p_real, max_pairs)
    n_pad = bucket(n, min_agents)
    d = grid_size * grid_size
    pair_grids = np.zeros((n_pad, p_pad, d))
    pair_vel = np.zeros((n_pad, p_pad, 2))
    pair_mask = np.zeros((n_pad, p_pad), bool)
    rows, cols = np.nonzero(keep)
    slots = (np.cumsum(keep, axis=1) - 1)[rows, cols]  # order among the agent's kept pairs
    pair_grids[rows, slots] = grids[rows, cols]
    pair_vel[rows, slots] = vel[rows, cols]
    pair_mask[rows, slots] = True

    current = np.full((n_pad, 2), FAR_AWAY)
    current[:n] = crowd.history_px[:, -1]
    current[n:, 0] += np.arange(n_pad - n) * 1e3  # padded agents far from each other too
    grid_now = np.zeros((n_pad, d))
    grid_now[:n] = grids[:, -1]
    agent_mask = np.zeros(n_pad, bool)
    agent_mask[:n] = True

    prior = np.full((n_pad, g), 1.0 / g) if goal_prior is None else np.broadcast_to(goal_prior, (n_pad, g)).copy()
    if np.any(prior < 0) or not np.allclose(prior.sum(1), 1.0):
        raise ValueError("goal_prior must be non-negative and sum to 1 over goals")
    known = np.full(n_pad, -1, dtype=np.int64)
    if crowd.robot is not None:
        known[crowd.robot] = crowd.robot_goal
        prior[crowd.robot] = np.eye(g)[crowd.robot_goal]
    own = collapse_pairs(pair_grids, pair_vel, pair_mask, max_pairs)
    return CrowdFeatures(pair_grids, pair_vel, pair_mask, current, grid_now, agent_mask, known, prior, n, own)
