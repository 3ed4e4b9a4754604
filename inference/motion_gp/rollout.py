"""Goal inference and the joint Monte Carlo rollout of crowdgp's residual model.

What is read from a :class:`~crowdgp.inference.crowd.Crowd` (:func:`residual_features`, observed
past only): each agent's position ``z_t``, its last ``K`` observed steps (the mean function's
window), and its latest ``opts.goal_pairs`` observed pairs ``(x_s, y_s)``, ``s <= t-1`` (so they
use positions up to ``z_t``; neighbours at step ``s`` are every agent of the crowd's universe
observed then, predicted or not).

Goal inference (eq. 5's role): ``log P(g | past) = log prior(g) + sum_s sum_a log N(y_s,a |
mu_a(x_s(g)), var_a(x_s(g)) + sigma_n,a^2) - logZ`` — the model's predictive density of the
agent's own observed pairs with the goal direction of ``g`` in the input (pairs treated as
independent given the training data). Uniform prior; agents without a pair keep it; the robot's
goal is known (one-hot). Without the goal input the posterior is the prior.

Rollout (Algorithm 1 with this model): every Monte Carlo sample draws each agent's goal once,
then for ``k = 1..H``: ``u`` = mean of the last ``K`` steps (observed, then simulated), heading
frame, grid of each agent from the *simulated positions of the same sample* (``"per_sample"``) or
their mean over samples (``"mean"``, the paper's line 8), ``y ~ N(mu, noise_scale^2 (var +
sigma_n^2))``, ``v = u + R y``, ``z <- z + v``. All agents and samples in one ``vmap``; steps in a
``lax.scan``; jitted, padded shapes (agents to a power of two, pairs to ``goal_pairs``).
That is the GP-only rollout (``MotionGPOptions(motion=False)``).

The default rollout (:func:`simulate_motion`, ``opts.motion``): each agent's state of the motion
prior (:mod:`crowdgp.models.motion_gp.prior`) is drawn from the Kalman-filtered posterior of its
last ``L`` observed positions (:func:`motion_features`) and propagated by the prior's dynamics,
with the GP's mean at the same sample's heading-frame grid added to the velocity deviation,
times ``opts.gp_gain``; antithetic normals.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.scipy.special import logsumexp
from numpy.typing import NDArray

from crowdgp.inference.crowd import Crowd
from crowdgp.inference.features import FAR_AWAY, bucket
from crowdgp.models.motion_gp.inputs import frame_of_history, mean_velocity
from crowdgp.models.motion_gp.correction import (
    DTCPredictor,
    assemble_input,
    dtc_predict,
    dtc_predict_one,
    heading,
    heading_grid,
    target_of,
    velocity_of,
)
from crowdgp.models.motion_gp.options import MotionGPOptions
from crowdgp.models.motion_gp.prior import MotionParams, filter_history
from crowdgp.models.neighbours import LOCAL_FROM, neighbour_table, starting_capacity


class ResidualFeatures(NamedTuple):
    """Padded inputs of one crowd (``N`` agents padded, ``P = goal_pairs``, ``A`` all agents).

    Attributes:
        current: ``(N, 2)`` z_t px. steps: ``(N, K, 2)`` last K observed steps (oldest first).
        steps_mask: ``(N, K)``. agent_mask: ``(N,)``.
        pair_ego, pair_u, pair_v: ``(N, P, 2)`` z_s, u_s, v_s of the own pairs. pair_mask ``(N, P)``.
        pair_others: ``(N, P, A, 2)`` every universe agent at step s; pair_valid ``(N, P, A)``.
        known_goal: ``(N,)`` robot's goal index, -1 otherwise. destinations: ``(G, 2)`` px.
        num_agents: real agents.
    """

    current: NDArray
    steps: NDArray
    steps_mask: NDArray
    agent_mask: NDArray
    pair_ego: NDArray
    pair_u: NDArray
    pair_v: NDArray
    pair_mask: NDArray
    pair_others: NDArray
    pair_valid: NDArray
    known_goal: NDArray
    destinations: NDArray
    num_agents: int


def residual_features(crowd: Crowd, opts: MotionGPOptions, min_agents: int = 4) -> ResidualFeatures:
    """Everything the rollout reads from ``crowd`` (module docstring)."""
    n, t_len, _ = crowd.history_px.shape
    k, p = opts.velocity_window, opts.goal_pairs
    n_pad = bucket(n, min_agents)
    pos = np.concatenate([crowd.history_px, crowd.others_px])  # (A, T, 2)
    obs = np.concatenate([crowd.observed, crowd.others_observed])
    a_real = len(pos)
    a_pad = bucket(a_real, min_agents)
    current = np.full((n_pad, 2), FAR_AWAY)
    current[n:, 0] += np.arange(n_pad - n) * 1e3
    current[:n] = crowd.history_px[:, -1]
    steps = np.zeros((n_pad, k, 2))
    steps_mask = np.zeros((n_pad, k), bool)
    steps_mask[:, -1] = True  # padded agents: one zero step (no division by zero)
    shape = (n_pad, p)
    pe, pu, pv = np.zeros(shape + (2,)), np.zeros(shape + (2,)), np.zeros(shape + (2,))
    pm = np.zeros(shape, bool)
    po = np.zeros(shape + (a_pad, 2))
    pval = np.zeros(shape + (a_pad,), bool)
    for i in range(n):
        ob = crowd.observed[i]
        # the run of consecutive observations ending at t
        start = t_len - 1 - int(np.argmin(ob[::-1])) + 1 if not ob.all() else 0
        z = crowd.history_px[i, start:]
        vel = np.diff(z, axis=0)  # (L-1, 2), L >= 2
        last = vel[-k:]
        steps[i, k - len(last):] = last
        steps_mask[i] = False
        steps_mask[i, k - len(last):] = True
        if len(z) >= 3:
            ubar = mean_velocity(vel, k)
            s = np.arange(1, len(z) - 1)[-p:]  # pair steps within the run, latest p
            m = len(s)
            pe[i, :m], pu[i, :m], pv[i, :m] = z[s], ubar[s - 1], vel[s]
            pm[i, :m] = True
            cols = start + s
            po[i, :m, :a_real] = np.where(obs[:, cols, None], pos[:, cols], 0.0).transpose(1, 0, 2)
            pval[i, :m, :a_real] = obs[:, cols].T
            pval[i, :m, i] = False
    known = np.full(n_pad, -1, np.int64)
    if crowd.robot is not None:
        known[crowd.robot] = crowd.robot_goal
    mask = np.zeros(n_pad, bool)
    mask[:n] = True
    return ResidualFeatures(current, steps, steps_mask, mask, pe, pu, pv, pm, po, pval, known,
                            np.asarray(crowd.destinations_px, np.float64), n)


class ResidualRollout(NamedTuple):
    """``samples (S, H, N, 2)`` px; ``goals (S, N)``; ``goal_posterior (N, G)`` (padded ``N``);
    ``neighbours_found ()``: the most candidates of a step's neighbour table (0: all pairs; see
    :func:`simulate_motion`)."""

    samples: Array
    goals: Array
    goal_posterior: Array
    neighbours_found: Array | None = None


def _log_normal(y, mu, var):
    return -0.5 * (jnp.log(2 * jnp.pi * var) + (y - mu) ** 2 / var)


def goal_posterior(pred: DTCPredictor, feats: ResidualFeatures, opts: MotionGPOptions,
                   grid_size: int, window_px: float) -> Array:
    """``(N, G)`` posterior over goals (module docstring)."""
    num_goals = feats.destinations.shape[0]
    uniform = jnp.full((feats.current.shape[0], num_goals), -jnp.log(num_goals))
    if opts.use_goal:
        # whole arrays over (agents N, pairs P, goals G): the grid and frame do not depend on g
        h, nn = heading(feats.pair_u, opts.heading_frame)  # (N, P, 2)
        grid = heading_grid(feats.pair_ego, h, nn, feats.pair_others, feats.pair_valid,
                            grid_size, window_px)  # (N, P, M^2)
        shape = grid.shape[:2] + (num_goals,)
        per_goal = lambda a: jnp.broadcast_to(a[:, :, None], shape + a.shape[2:])  # noqa: E731
        goal_px = jnp.broadcast_to(feats.destinations, shape + (2,))
        x = assemble_input(per_goal(grid), per_goal(feats.pair_ego), per_goal(feats.pair_u),
                           goal_px, per_goal(h), per_goal(nn), opts)  # (N, P, G, D)
        mu, var = dtc_predict(pred, x.reshape(-1, x.shape[-1]))
        mu, var = mu.reshape(shape + (2,)), var.reshape(shape + (2,))
        y = target_of(feats.pair_v, feats.pair_u, h, nn, opts)[:, :, None]  # (N, P, 1, 2)
        ll = jnp.sum(_log_normal(y, mu, var + pred.hyper.sigma_n**2), axis=-1)  # (N, P, G)
        ll = jnp.sum(jnp.where(feats.pair_mask[..., None], ll, 0.0), axis=1)
        logp = uniform + ll
    else:
        logp = uniform
    known = jax.nn.one_hot(jnp.maximum(feats.known_goal, 0), num_goals)
    logp = jnp.where(feats.known_goal[:, None] >= 0, jnp.log(known + 1e-300), logp)
    return jnp.exp(logp - logsumexp(logp, axis=1, keepdims=True))


@functools.partial(jax.jit, static_argnames=("horizon", "num_samples", "opts", "grid_size", "window_px"))
def simulate_residual(pred: DTCPredictor, feats: ResidualFeatures, key: Array, *, horizon: int,
                      num_samples: int, opts: MotionGPOptions, grid_size: int = 4,
                      window_px: float = 80.0) -> ResidualRollout:
    """Goal inference and the joint rollout (module docstring); same key, same samples."""
    n = feats.current.shape[0]
    key_goal, key_eps = jax.random.split(key)
    post = goal_posterior(pred, feats, opts, grid_size, window_px)
    goals = jax.random.categorical(key_goal, jnp.log(post + 1e-300)[None], axis=-1,
                                   shape=(num_samples, n))
    goals = jnp.where(feats.known_goal[None] >= 0, feats.known_goal[None], goals)
    goal_px = feats.destinations[goals]  # (S, N, 2)
    not_self = ~jnp.eye(n, dtype=bool)
    sn2 = pred.hyper.sigma_n**2

    def frame_of(pos_s, u_s):  # one sample: (N, 2) -> h, n, grid (N, ...)
        def one(i):
            h, nn = heading(u_s[i], opts.heading_frame)
            g = heading_grid(pos_s[i], h, nn, pos_s, feats.agent_mask & not_self[i], grid_size, window_px)
            return h, nn, g

        return jax.vmap(one)(jnp.arange(n))

    def move(pos, u, h, nn, grid, gp, eps):  # one agent of one sample
        x = assemble_input(grid, pos, u, gp, h, nn, opts)
        mu, var = dtc_predict_one(pred, x)
        y = mu + opts.noise_scale * jnp.sqrt(var + sn2) * eps
        return velocity_of(y, u, h, nn, opts)

    move_all = jax.vmap(jax.vmap(move))  # samples, agents

    def step(carry, eps):
        pos, steps, smask = carry  # (S, N, 2), (S, N, K, 2), (N, K)
        w = smask.astype(pos.dtype)[None, :, :, None]
        u = jnp.sum(steps * w, axis=2) / jnp.sum(w, axis=2)
        h, nn, grid = jax.vmap(frame_of)(pos, u)
        if opts.grid_mode == "mean":
            grid = jnp.broadcast_to(jnp.mean(grid, axis=0), grid.shape)
        v = move_all(pos, u, h, nn, grid, goal_px, eps)
        new_steps = jnp.concatenate([steps[:, :, 1:], v[:, :, None]], axis=2)
        new_mask = jnp.concatenate([smask[:, 1:], jnp.ones((n, 1), bool)], axis=1)
        return (pos + v, new_steps, new_mask), pos + v

    eps = jax.random.normal(key_eps, (horizon, num_samples, n, 2), dtype=feats.current.dtype)
    pos0 = jnp.broadcast_to(feats.current, (num_samples, n, 2))
    steps0 = jnp.broadcast_to(feats.steps, (num_samples,) + feats.steps.shape)
    _, path = jax.lax.scan(step, (pos0, steps0, jnp.asarray(feats.steps_mask)), eps)
    return ResidualRollout(jnp.swapaxes(path, 0, 1), goals, post)


# --- the motion-prior rollout (MotionGPOptions.motion) -------------------------------------------

def initial_capacity(feats: ResidualFeatures, window_px: float) -> int:
    """Neighbour-table slots to start :func:`simulate_motion` with (``0``: all pairs below
    :data:`~crowdgp.models.neighbours.LOCAL_FROM` padded agents), for the rotated window's reach
    ``W / sqrt(2)``."""
    if feats.current.shape[0] < LOCAL_FROM:
        return 0
    return starting_capacity(feats.current, feats.agent_mask, window_px / np.sqrt(2.0))



class MotionFeatures(NamedTuple):
    """Per padded agent: t-frame ``h0``, ``n0`` ``(N, 2)``; filter input ``hist (N, L, 2)``,
    ``hist_mask (N, L)``; ``speed (N,)`` px/step (:func:`frame_of_history`)."""

    h0: NDArray
    n0: NDArray
    hist: NDArray
    hist_mask: NDArray
    speed: NDArray


def motion_features(crowd: Crowd, opts: MotionGPOptions, n_pad: int) -> MotionFeatures:
    """The motion prior's inputs of every agent (observed run ending at ``t`` only)."""
    L = opts.history_steps
    h0 = np.tile([1.0, 0.0], (n_pad, 1))
    n0 = np.tile([0.0, 1.0], (n_pad, 1))
    hist = np.zeros((n_pad, L, 2))
    mask = np.zeros((n_pad, L), bool)
    mask[:, -2:] = True  # padded agents: two observations at rest (a proper filtered state)
    speed = np.zeros(n_pad)
    t_len = crowd.history_px.shape[1]
    for i in range(crowd.num_agents):
        ob = crowd.observed[i]
        start = t_len - int(np.argmin(ob[::-1])) if not ob.all() else 0
        h0[i], n0[i], hist[i], mask[i], speed[i] = frame_of_history(
            crowd.history_px[i, start:], L, opts.velocity_window, opts.heading_frame)
    return MotionFeatures(h0, n0, hist, mask, speed)


def antithetic_normal(key: Array, shape: tuple, dtype) -> Array:
    """Standard normals of ``shape`` whose first axis is ``(eps, -eps)`` pairs (odd: one extra)."""
    half = (shape[0] + 1) // 2
    eps = jax.random.normal(key, (half,) + tuple(shape[1:]), dtype=dtype)
    return jnp.concatenate([eps, -eps])[: shape[0]]


@functools.partial(jax.jit, static_argnames=("horizon", "num_samples", "opts", "grid_size", "window_px",
                                             "neighbours"))
def simulate_motion(motion: MotionParams, pred: DTCPredictor | None, feats: ResidualFeatures,
                    mfeats: MotionFeatures, key: Array, *, horizon: int, num_samples: int,
                    opts: MotionGPOptions, grid_size: int = 4,
                    window_px: float = 80.0, neighbours: int = 0) -> ResidualRollout:
    """Joint rollout with the motion prior and the GP correction (Algorithm 1 with this model).

    Each agent's state ``(p, u, d)`` per axis of its ``t``-frame is drawn from the filtered
    posterior of its history (:func:`crowdgp.models.motion_gp.prior.filter_history`); for ``k =
    1..H``: ``u <- u + w_u``, ``d <- phi d + w_d + beta c``, ``p <- p + u + d`` where ``c`` is the
    GP's mean correction (``opts.gp_gain = beta``) at the agent's heading-frame grid of the same
    sample's positions, goal and speed, rotated into the ``t``-frame; the reported position is
    ``p + e`` (observation noise). Normals are antithetic over samples, so with ``beta = 0`` the
    sample mean is the closed-form predictive mean. Goals are drawn once per sample from the
    GP's goal posterior (uniform without the GP or the goal input).

    ``neighbours``: ``0``, each heading-frame grid counts every other agent; ``C > 0``, only the
    candidates of a neighbour table of ``C`` slots rebuilt every step, for a window that may be
    rotated (half-width ``W / sqrt(2)``, :mod:`crowdgp.models.neighbours`): the same samples bit
    for bit when ``neighbours_found <= C`` (:func:`~crowdgp.models.neighbours.run_complete`).
    """
    n = feats.current.shape[0]
    key_goal, key_init, key_step = jax.random.split(key, 3)
    use_gp = pred is not None and opts.gp_gain > 0
    num_goals = feats.destinations.shape[0]
    if use_gp:
        post = goal_posterior(pred, feats, opts, grid_size, window_px)
    else:
        post = jnp.full((n, num_goals), 1.0 / num_goals)
        known = jax.nn.one_hot(jnp.maximum(feats.known_goal, 0), num_goals)
        post = jnp.where(feats.known_goal[:, None] >= 0, known, post)
    goals = jax.random.categorical(key_goal, jnp.log(post + 1e-300)[None], axis=-1,
                                   shape=(num_samples, n))
    goals = jnp.where(feats.known_goal[None] >= 0, feats.known_goal[None], goals)
    goal_px = feats.destinations[goals]  # (S, N, 2)

    params, mean, cov = jax.vmap(lambda h, m, s: filter_history(motion, h, m, s))(
        mfeats.hist, mfeats.hist_mask, mfeats.speed)  # (N, 2), (N, 2, 3), (N, 2, 3, 3)
    chol = jnp.linalg.cholesky(cov + 1e-9 * jnp.eye(3))
    dt = feats.current.dtype
    e0 = antithetic_normal(key_init, (num_samples, n, 2, 3), dt)
    state0 = mean[None] + jnp.einsum("naij,snaj->snai", chol, e0)  # (S, N, 2, 3)
    phi = params.phi  # (N, 2)
    sd_u, sd_d, sd_r = jnp.sqrt(params.q_u), jnp.sqrt(params.q_d), jnp.sqrt(params.r)
    h0, n0 = jnp.asarray(mfeats.h0), jnp.asarray(mfeats.n0)
    origin = jnp.asarray(feats.current)

    def to_image(a):  # (S, N, 2) t-frame -> image
        return a[..., :1] * h0 + a[..., 1:] * n0

    # agent i's others without i itself (N, N - 1): a count then fits bit_length(N - 1) bits, so
    # the 15 others of 16 padded agents are counted in packed words (grids.neighbour_counts)
    others_of = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int32)
    others_of = others_of.reshape(n, n - 1)
    everyone = feats.agent_mask[others_of]  # (N, N - 1): whom agent i counts

    def candidates(pos):  # (S, N, 2) -> whom each agent counts, (N, C) index and mask
        if not neighbours:
            return others_of, everyone, jnp.zeros((), jnp.int32)
        table = neighbour_table(pos, feats.agent_mask, window_px / np.sqrt(2.0), neighbours)
        return table.index, table.ok, table.found

    def correction(pos, vel, gp):  # (S, N, 2) image -> (S, N, 2) t-frame, whole arrays
        # (a vmap over samples and agents of the one-agent functions is 40x slower on XLA CPU:
        # 280 vs 7 ms per rollout of N = 10 padded to 16, S = 100, H = 20)
        h, nn = heading(vel, opts.heading_frame)
        index, counted, found = candidates(pos)
        others = pos[:, index]  # (S, N, C, 2)
        grid = heading_grid(pos, h, nn, others, counted, grid_size, window_px)
        x = assemble_input(grid, pos, vel, gp, h, nn, opts)  # (S, N, D)
        mu = dtc_predict(pred, x.reshape(-1, x.shape[-1]))[0].reshape(pos.shape)  # jit drops the variance
        c = mu[..., :1] * h + mu[..., 1:] * nn
        return jnp.stack([jnp.sum(c * h0, axis=-1), jnp.sum(c * n0, axis=-1)], axis=-1), found

    def step(carry, eps):  # state (S, N, 2, 3); eps (3, S, N, 2)
        state, most = carry
        p, u, d = state[..., 0], state[..., 1], state[..., 2]
        if use_gp:
            c, found = correction(origin + to_image(p), to_image(u + d), goal_px)
            most = jnp.maximum(most, found)
        else:
            c = jnp.zeros_like(p)
        u = u + sd_u * eps[0]
        d = phi * d + sd_d * eps[1] + opts.gp_gain * c
        p = p + u + d
        y = origin + to_image(p + sd_r * eps[2])
        return (jnp.stack([p, u, d], axis=-1), most), y

    eps = antithetic_normal(key_step, (num_samples, horizon, 3, n, 2), dt)
    eps = jnp.moveaxis(eps, 0, 2)  # (H, 3, S, N, 2)
    (_, most), path = jax.lax.scan(step, (state0, jnp.zeros((), jnp.int32)), eps)
    return ResidualRollout(jnp.swapaxes(path, 0, 1), goals, post, most)


@functools.partial(jax.jit, static_argnames=("horizon", "num_samples", "opts", "grid_size", "window_px",
                                             "neighbours"))
def simulate_motion_draws(draws: MotionParams, pred: DTCPredictor | None, feats: ResidualFeatures,
                          mfeats: MotionFeatures, key: Array, *, horizon: int, num_samples: int,
                          opts: MotionGPOptions, grid_size: int = 4,
                          window_px: float = 80.0, neighbours: int = 0) -> ResidualRollout:
    """Full-Bayes rollout: :func:`simulate_motion` under each of ``K`` posterior draws.

    ``draws`` has a leading axis ``(K,)`` on every field (``(K, 2)`` per-axis parameters,
    :func:`crowdgp.inference.motion_gp.prior_nuts.posterior_draws`). The ``S = num_samples``
    samples are split into ``K`` blocks of ``ceil(S / K)`` (the last block cut): block ``k`` is
    :func:`simulate_motion` with draw ``k`` and key ``fold_in(key, k)``, so each sample's whole
    path (filtered state, dynamics, noise) uses one draw — the posterior predictive, parameter
    uncertainty included. With ``K = S`` every sample has its own draw (and no antithetic
    partner). The goal posterior does not depend on the motion prior and is the same for all.
    """
    k = draws.phi.shape[0]
    per = -(-num_samples // k)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(k))
    out = jax.vmap(lambda d, kk: simulate_motion(d, pred, feats, mfeats, kk, horizon=horizon,
                                                  num_samples=per, opts=opts, grid_size=grid_size,
                                                  window_px=window_px, neighbours=neighbours))(draws, keys)

    def flat(a):  # (K, per, ...) -> (S, ...)
        return a.reshape((k * per,) + a.shape[2:])[:num_samples]

    return ResidualRollout(flat(out.samples), flat(out.goals), out.goal_posterior[0],
                           jnp.max(out.neighbours_found))
