"""Goal inference (eq. 5) and joint Monte Carlo prediction (eqs. 6-8, Algorithm 1).

One simulator serves MAP and full Bayes: :func:`simulate` is a jitted function of
(hyperparameters, observations, key). Hyperparameters carry a leading *draw* axis ``K``: ``K = 1``
for a MAP fit; ``K = S`` for posterior draws, Monte Carlo sample ``s`` then uses draw ``s mod K``
for its goal posterior, its conditioning and its velocities.

Goal inference (Sec. IV-D.1, eq. 5): ``log P(g | z_1:t) = log prior(g) + sum_axes log N(v_1:t-1 |
m_g, K_g(O_1:t-1) + sigma_n,g^2 I) - logZ``: the GP marginal likelihood of the agent's own observed
pairs under goal ``g``'s hyperparameters, normalised with logsumexp. Agents with fewer than
``min_pairs`` observed pairs keep the prior (``Rollout.used_prior``). The robot's goal is known.

Prediction (Sec. IV-D.2/3, Algorithm 1): each agent's GP pair (one per goal) is conditioned on its
own observed pairs (``conditioning="own"``, the paper) or also on its goal's training pairs
(``"own+train"``, beyond the paper). Step ``t+1`` is predicted from the observed grid ``O_t``.
Velocities are sampled from the predictive of the *noisy* velocity, ``N(mu*, var* + sigma_n^2)``,
since an observed step includes the noise the GP was fitted with (eq. 3). Positions
``z_{t'+1} = z_{t'} + v``; grids are recomputed per sample from the sampled positions of the
simulated agents; ``grid_mode`` chooses what the next step reads:

- ``"mean"``: the mean over samples of the per-sample grids (line 8 of Algorithm 1, the paper);
- ``"per_sample"``: each sample its own grid (beyond the paper);
- ``"frozen"``: ``O_t`` for the whole rollout (the ablation ``ours_frozen``: no coupling).

Goal marginalisation (eq. 6): each Monte Carlo sample draws each pedestrian's goal once from its
posterior, and keeps it for the whole horizon; the robot keeps its known goal. The paper leaves
open whether a goal is drawn per sample or the velocity distributions are mixed per step; a draw
per sample and trajectory is the choice that makes each sample one coherent hypothesis (eq. 6 is a
mixture over joint goal assignments, eq. 7 makes them independent across agents).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.scipy.special import logsumexp

from jax.scipy.linalg import solve_triangular

from crowdgp.inference.features import CollapsedPairs, CrowdFeatures
from crowdgp.models.gp import (
    LOG_2PI,
    Collapsed,
    Hyper,
    Posterior,
    collapsed_noise,
    condition,
    masked_noisy,
    mvn_log_density,
    predict_one,
    within_group_log_density,
)
from crowdgp.models.grids import frame_grids, frame_grids_local, mean_frame_grids, mean_frame_grids_local
from crowdgp.models.neighbours import LOCAL_FROM, run_complete, starting_capacity
from crowdgp.models.kernels import se_ard_from_squared_differences, se_ard_matrix, squared_differences

GRID_MODES = ("mean", "per_sample", "frozen")


class Rollout(NamedTuple):
    """Result of :func:`simulate` (padded agent axis ``N``; slice with ``features.num_agents``).

    Attributes:
        samples: ``(S, H, N, 2)`` sampled positions, pixels, steps ``t+1 .. t+H``.
        goals: ``(S, N)`` the goal each sample drew for each agent.
        goal_posterior: ``(K, N, G)`` P(g | observed path) under each hyperparameter draw.
        used_prior: ``(N,)`` bool, too few observed pairs: the goal posterior is the prior.
        neighbours_found: ``()`` int, the most candidates any agent had in a step's neighbour
            table (0 when the grids count all pairs): with ``neighbours = C``, the samples are
            exact only when this is at most ``C`` (:func:`simulate_exact` checks it).
    """

    samples: Array
    goals: Array
    goal_posterior: Array
    used_prior: Array
    neighbours_found: Array


def _axes_hyper(hyper: Hyper) -> Hyper:
    return hyper


def goal_log_likelihood(hyper: Hyper, feats: CrowdFeatures, jitter: float) -> Array:
    """``(N, G)`` log marginal likelihood of each agent's observed pairs under each goal.

    ``hyper`` has batch ``(G, 2)`` (one draw).
    """

    def one(h, x, y, mask):
        return mvn_log_density(h, x, y, jnp.full(y.shape, h.sigma_n**2), mask, jitter)

    per_axis = jax.vmap(one, in_axes=(0, None, 1, None))  # hyper (2,), y (P, 2)
    per_goal = jax.vmap(per_axis, in_axes=(0, None, None, None))  # hyper (G, 2)
    per_agent = jax.vmap(per_goal, in_axes=(None, 0, 0, 0))
    ll = per_agent(hyper, feats.pair_grids, feats.pair_velocities, feats.pair_mask)
    return jnp.sum(ll, axis=-1)


def goal_posterior(hyper: Hyper, feats: CrowdFeatures, jitter: float, min_pairs: int) -> tuple[Array, Array]:
    """Eq. 5: ``(N, G)`` posterior over goals and ``(N,)`` "too few pairs: prior used"."""
    ll = goal_log_likelihood(hyper, feats, jitter)
    return _posterior_from_ll(ll, feats, jnp.sum(feats.pair_mask, axis=1), min_pairs)


def _posterior_from_ll(ll: Array, feats: CrowdFeatures, n_pairs: Array, min_pairs: int) -> tuple[Array, Array]:
    log_prior = jnp.log(feats.goal_prior)
    used_prior = (n_pairs < min_pairs) | (feats.known_goal >= 0)
    logp = jnp.where(used_prior[:, None], log_prior, log_prior + ll)
    logp = logp - logsumexp(logp, axis=1, keepdims=True)
    return jnp.exp(logp), used_prior & (feats.known_goal < 0)


def condition_agents(
    hyper: Hyper, feats: CrowdFeatures, train: Collapsed | None, jitter: float
) -> Posterior:
    """Condition every agent's GP for every goal and axis: a Posterior of batch ``(N, G, 2)``.

    ``train`` (batch ``(G, 2)``) adds the goal's collapsed training pairs (``"own+train"``).
    """

    def own(h, x, y, mask):
        return condition(h, x, y, jnp.full(y.shape, h.sigma_n**2), mask, jitter)

    def own_train(h, tr, x, y, mask):
        xx = jnp.concatenate([tr.inputs, x])
        yy = jnp.concatenate([tr.mean, y])
        noise = jnp.concatenate([collapsed_noise(h, tr), jnp.full(y.shape, h.sigma_n**2)])
        mm = jnp.concatenate([tr.mask, mask])
        return condition(h, xx, yy, noise, mm, jitter)

    if train is None:
        per_axis = jax.vmap(own, in_axes=(0, None, 1, None))
        per_goal = jax.vmap(per_axis, in_axes=(0, None, None, None))
        per_agent = jax.vmap(per_goal, in_axes=(None, 0, 0, 0))
        return per_agent(hyper, feats.pair_grids, feats.pair_velocities, feats.pair_mask)
    per_axis = jax.vmap(own_train, in_axes=(0, 0, None, 1, None))
    per_goal = jax.vmap(per_axis, in_axes=(0, 0, None, None, None))
    per_agent = jax.vmap(per_goal, in_axes=(None, None, 0, 0, 0))
    return per_agent(hyper, train, feats.pair_grids, feats.pair_velocities, feats.pair_mask)


def _condition_collapsed(h: Hyper, x: Array, ybar: Array, counts: Array, ss: Array, mask: Array,
                         jitter: float, train: Collapsed | None, sq_diff: Array) -> tuple[Posterior, Array]:
    """One GP conditioned on an agent's collapsed own pairs (and ``train``'s), and eq. 4 of the
    own pairs alone (the goal likelihood of eq. 5), from one Cholesky factorisation when ``train``
    is ``None``. ``sq_diff (U, U, D)``: :func:`squared_differences` of ``x`` with itself, shared
    by the agent's GPs.

    The raw pairs carry noise ``sigma_n^2 + jitter`` each, so a group of ``n_k`` carries
    ``(sigma_n^2 + jitter) / n_k`` (``masked_noisy`` adds ``jitter`` itself): exactly the raw
    computation of :func:`condition` / :func:`mvn_log_density`, with ``U`` instead of ``P`` rows.
    """
    n = jnp.where(mask, counts, 1.0)
    noise = (h.sigma_n**2 + jitter) / n - jitter
    own = Collapsed(x, ybar, counts, ss, mask)

    def factor(xx, k, yy, nn, mm):
        # one triangular solve L^-1, then (K + noise)^-1 = L^-T L^-1 and alpha by products: 30 %
        # faster on XLA CPU than two cho_solve calls (2.1 vs 2.8 ms for 128 GPs of U = 32)
        cov = masked_noisy(k, nn, mm, jitter)
        chol = jnp.linalg.cholesky(cov)
        r = jnp.where(mm, yy - h.mean, 0.0)
        chol_inv = solve_triangular(chol, jnp.eye(xx.shape[0], dtype=cov.dtype), lower=True)
        both = mm[:, None] & mm[None, :]
        inverse = jnp.where(both, chol_inv.T @ chol_inv, 0.0)
        alpha = jnp.where(mm, inverse @ r, 0.0)
        return Posterior(h, xx, mm, chol, alpha, inverse), r

    post, r = factor(x, se_ard_from_squared_differences(sq_diff, h.sigma_f, h.lengthscale), ybar, noise, mask)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(post.chol)))
    ll = -0.5 * jnp.dot(r, post.alpha) - 0.5 * logdet - 0.5 * jnp.sum(mask) * LOG_2PI
    ll = jnp.where(jnp.isfinite(ll), ll, -jnp.inf) + within_group_log_density(h, own, jitter)
    if train is not None:
        xx = jnp.concatenate([train.inputs, x])
        yy = jnp.concatenate([train.mean, ybar])
        nn = jnp.concatenate([collapsed_noise(h, train), noise])
        post, _ = factor(xx, se_ard_matrix(xx, xx, h.sigma_f, h.lengthscale), yy, nn,
                         jnp.concatenate([train.mask, mask]))
    return post, ll


def condition_collapsed(hyper: Hyper, own: CollapsedPairs, train: Collapsed | None,
                        jitter: float) -> tuple[Posterior, Array]:
    """:func:`condition_agents` and :func:`goal_log_likelihood` on collapsed pairs: a Posterior of
    batch ``(N, G, 2)`` and the ``(N, G)`` log likelihood (``hyper``: batch ``(G, 2)``). The
    squared differences of each agent's own grids are computed once, for all its GPs."""
    sq = jax.vmap(lambda x: squared_differences(x, x))(own.inputs)  # (N, U, U, D)
    if train is None:
        fn = lambda h, x, y, c, s, m, q: _condition_collapsed(h, x, y, c, s, m, jitter, None, q)  # noqa: E731
        fn = jax.vmap(fn, in_axes=(0, None, 1, None, 1, None, None))  # axes
        fn = jax.vmap(fn, in_axes=(0, None, None, None, None, None, None))  # goals
        fn = jax.vmap(fn, in_axes=(None, 0, 0, 0, 0, 0, 0))  # agents
        post, ll = fn(hyper, own.inputs, own.mean, own.counts, own.within_ss, own.mask, sq)
    else:
        fn = lambda h, tr, x, y, c, s, m, q: _condition_collapsed(h, x, y, c, s, m, jitter, tr, q)  # noqa: E731
        fn = jax.vmap(fn, in_axes=(0, 0, None, 1, None, 1, None, None))
        fn = jax.vmap(fn, in_axes=(0, 0, None, None, None, None, None, None))
        fn = jax.vmap(fn, in_axes=(None, None, 0, 0, 0, 0, 0, 0))
        post, ll = fn(hyper, train, own.inputs, own.mean, own.counts, own.within_ss, own.mask, sq)
    return post, jnp.sum(ll, axis=-1)


def predict_shared_grid(posts: Posterior, grid: Array, own_inputs: Array | None = None) -> tuple[Array, Array]:
    """:func:`~crowdgp.models.gp.predict_one` of every GP of batch ``(K, N, G, 2)`` at its agent's
    grid ``grid`` ``(N, D)``: ``(K, N, G, 2)`` latent means and variances, as whole-array
    expressions (half the time of the nested ``vmap`` on XLA CPU: 0.20 vs 0.36-0.49 ms per step
    at N = 11 padded to 16, G = 4, U = 32, measured side by side).

    ``own_inputs (N, U, D)``: the inputs every GP of an agent was conditioned on, when they are
    the same for all (own pairs only): the squared differences to the grid are then computed once
    per agent, and each GP only contracts them with its ``1 / l^2``
    (:func:`~crowdgp.models.kernels.se_ard_from_squared_differences`)."""
    h = posts.hyper
    if own_inputs is not None:
        sq = (own_inputs - grid[:, None, :]) ** 2  # (N, U, D)
        sq = sq[None, :, None, None]  # (1, N, 1, 1, U, D)
    else:
        sq = (posts.inputs - grid[None, :, None, None, None, :]) ** 2  # (K, N, G, 2, U, D)
    # the formula of kernels.se_ard_from_squared_differences, written out on the whole batch: that
    # function vmapped over it lowers to another contraction for some padded shapes (3e-13 px apart)
    inv_sq = 1.0 / jnp.square(h.lengthscale)  # (K, N, G, 2, D)
    ks = h.sigma_f[..., None] ** 2 * jnp.exp(-0.5 * jnp.einsum("...ud,...d->...u", sq, inv_sq))
    ks = jnp.where(posts.mask, ks, 0.0)  # (K, N, G, 2, U)
    mean = h.mean + jnp.sum(ks * posts.alpha, axis=-1)
    var = h.sigma_f**2 - jnp.einsum("...u,...uv,...v->...", ks, posts.inverse, ks)
    return mean, jnp.maximum(var, 0.0)


@functools.partial(
    jax.jit,
    static_argnames=("horizon", "num_samples", "grid_mode", "grid_size", "window_px", "jitter", "min_pairs",
                     "neighbours"),
)
def simulate(
    hyper: Hyper,
    feats: CrowdFeatures,
    key: Array,
    train: Collapsed | None = None,
    *,
    horizon: int,
    num_samples: int,
    grid_mode: str = "mean",
    grid_size: int = 4,
    window_px: float = 80.0,
    jitter: float = 1e-8,
    min_pairs: int = 1,
    neighbours: int = 0,
) -> Rollout:
    """Goal inference and the joint rollout of every agent (Algorithm 1).

    Args:
        hyper: hyperparameters with batch ``(K, G, 2)`` (``K`` draws; 1 for MAP).
        feats: :class:`CrowdFeatures` (arrays; ``num_agents`` is ignored inside).
        key: PRNG key; the same key gives identical samples.
        train: collapsed training pairs, batch ``(G, 2)``, for ``"own+train"`` conditioning.
        horizon: H steps. num_samples: S. grid_mode: ``"mean" | "per_sample" | "frozen"``.
        neighbours: ``0``: the grids of each step count all pairs of agents; ``C > 0``: only
            each agent's candidates in a neighbour table of ``C`` slots, rebuilt every step
            (:mod:`crowdgp.models.neighbours`): the same samples bit for bit when
            ``Rollout.neighbours_found <= C``, else to be discarded (:func:`simulate_exact`).

    Returns:
        :class:`Rollout`.
    """
    if grid_mode not in GRID_MODES:
        raise ValueError(f"grid_mode must be one of {GRID_MODES}, got {grid_mode!r}")
    num_draws = jnp.shape(hyper.sigma_f)[0]
    n = feats.current.shape[0]
    key_goal, key_eps = jax.random.split(key)

    if feats.own is not None:  # collapsed own pairs: one factorisation per GP, U x U
        posts, ll = jax.vmap(lambda h: condition_collapsed(h, feats.own, train, jitter))(hyper)
        n_pairs = jnp.sum(feats.own.counts, axis=1)
        post_goal, used_prior = jax.vmap(lambda x: _posterior_from_ll(x, feats, n_pairs, min_pairs))(ll)
    else:
        post_goal, used_prior = jax.vmap(lambda h: goal_posterior(h, feats, jitter, min_pairs))(hyper)
        posts = jax.vmap(lambda h: condition_agents(h, feats, train, jitter))(hyper)  # (K, N, G, 2)

    draw_of_sample = jnp.arange(num_samples) % num_draws  # (S,)
    logits = jnp.log(post_goal[draw_of_sample])  # (S, N, G)
    goals = jax.random.categorical(key_goal, logits, axis=-1)  # (S, N)
    goals = jnp.where(feats.known_goal[None, :] >= 0, feats.known_goal[None, :], goals)

    agent_idx = jnp.arange(n)[None, :]
    if grid_mode == "per_sample":
        # one GP pair per (sample, agent): the draw and goal of that sample, read at its own grid
        sample_posts = jax.tree.map(lambda a: a[draw_of_sample[:, None], agent_idx, goals], posts)  # (S, N, 2)

        def predictive(grids):  # grids (S, N, D) -> mean, var (S, N, 2)
            fn = jax.vmap(predict_one, in_axes=(0, None))  # axes
            fn = jax.vmap(fn, in_axes=(0, 0))  # agents
            fn = jax.vmap(fn, in_axes=(0, 0))  # samples
            return fn(sample_posts, grids)
    else:
        # every sample reads the same grid: predict once per (draw, agent, goal, axis), then pick each
        # sample's (draw, goal) by a one-hot product (exact; the gather took ~1 ms of a 10 ms rollout of
        # the N = 11 benchmark crowd on XLA CPU)

        num_goals = jnp.shape(hyper.sigma_f)[1]
        # conditioned on its own pairs only, every GP of an agent reads the same inputs
        own_inputs = feats.own.inputs if feats.own is not None and train is None else None
        choice = (jax.nn.one_hot(draw_of_sample, num_draws, dtype=feats.current.dtype)[:, None, :, None]
                  * jax.nn.one_hot(goals, num_goals, dtype=feats.current.dtype)[:, :, None, :])  # (S,N,K,G)

        def predictive(grid):  # grid (N, D), the one every sample reads -> mean, var (S, N, 2)
            mean, var = predict_shared_grid(posts, grid, own_inputs)  # (K, N, G, 2)
            pick = lambda t: jnp.einsum("snkg,knga->sna", choice, t)  # noqa: E731
            return pick(mean), pick(var)

    noise_var = posts.hyper.sigma_n[draw_of_sample[:, None], agent_idx, goals] ** 2  # (S, N, 2)

    none_found = jnp.zeros((), jnp.int32)

    def grids_of(positions):  # (S, N, 2) -> (S, N, D) and the table's candidates
        if neighbours:
            return frame_grids_local(positions, feats.agent_mask, grid_size, window_px, neighbours)
        grids = jax.vmap(lambda p: frame_grids(p, feats.agent_mask, grid_size, window_px))(positions)
        return grids, none_found

    def mean_grid_of(positions):  # (S, N, 2) -> (N, D) and the table's candidates
        if neighbours:
            return mean_frame_grids_local(positions, feats.agent_mask, grid_size, window_px, neighbours)
        return mean_frame_grids(positions, feats.agent_mask, grid_size, window_px), none_found

    eps = jax.random.normal(key_eps, (horizon, num_samples, n, 2), dtype=feats.current.dtype)
    pos0 = jnp.broadcast_to(feats.current, (num_samples, n, 2))
    if grid_mode == "per_sample":
        grid0 = jnp.broadcast_to(feats.grid_now, (num_samples,) + feats.grid_now.shape)
    else:  # one grid for all samples: carried once, not S times
        grid0 = jnp.asarray(feats.grid_now)

    if grid_mode == "frozen":  # every step reads O_t: the predictive is computed once
        mean0, var0 = predictive(grid0)
        scale0 = jnp.sqrt(var0 + noise_var)

        def step(carry, eps_h):
            pos, grid, found = carry
            new_pos = pos + (mean0 + scale0 * eps_h)
            return (new_pos, grid, found), new_pos
    else:

        def step(carry, eps_h):
            pos, grid, found = carry
            mean, var = predictive(grid)
            new_pos = pos + (mean + jnp.sqrt(var + noise_var) * eps_h)
            if grid_mode == "mean":
                new_grid, now = mean_grid_of(new_pos)
            else:
                new_grid, now = grids_of(new_pos)
            return (new_pos, new_grid, jnp.maximum(found, now)), new_pos

    (_, _, found), path = jax.lax.scan(step, (pos0, grid0, none_found), eps)  # (H, S, N, 2)
    return Rollout(jnp.swapaxes(path, 0, 1), goals, post_goal, used_prior[0], found)




def initial_capacity(feats: CrowdFeatures, window_px: float, grid_mode: str = "mean") -> int:
    """Neighbour-table slots to start a rollout with (``0``: all pairs):
    :func:`~crowdgp.models.neighbours.starting_capacity` at ``t`` for the window's half side.
    Crowds of fewer than :data:`~crowdgp.models.neighbours.LOCAL_FROM` padded agents, and the
    frozen mode, which computes no grid, count all pairs."""
    if feats.current.shape[0] < LOCAL_FROM or grid_mode == "frozen":
        return 0
    return starting_capacity(feats.current, feats.agent_mask, window_px / 2.0)


def simulate_exact(hyper: Hyper, feats: CrowdFeatures, key: Array, train: Collapsed | None = None,
                   *, neighbours: int | None = None, memory: dict[int, int] | None = None,
                   **options) -> Rollout:
    """:func:`simulate` with a neighbour table that grows until it misses no one.

    ``neighbours``: the table's first capacity (default :func:`initial_capacity`; ``0``: all
    pairs). A rollout whose table overflowed (``neighbours_found > neighbours``) is discarded and
    run again with the same key and :func:`~crowdgp.models.neighbours.capacity_for` slots, so
    the samples are those of the all-pairs rollout, bit for bit (tested). ``memory``: the
    slots earlier rollouts needed (:func:`~crowdgp.models.neighbours.run_complete`).
    ``options``: the keyword arguments of :func:`simulate`.
    """
    if neighbours is None:
        neighbours = initial_capacity(feats, options.get("window_px", 80.0), options.get("grid_mode", "mean"))
    return run_complete(lambda c: simulate(hyper, feats, key, train, neighbours=c, **options),
                        neighbours, feats.current.shape[0], memory)


def trajectory_model(feats: CrowdFeatures, train: Collapsed | None = None, *, num_goals: int, num_cells: int,
                     mean_function: str = "constant", horizon: int, num_samples: int, grid_mode: str = "mean",
                     grid_size: int = 4, window_px: float = 80.0, jitter: float = 1e-8,
                     min_pairs: int = 1) -> None:
    """Predictive simulation as a NumPyro model, so ``numpyro.infer.Predictive`` can wrap :func:`simulate`.

    The hyperparameter sites are those of :func:`crowdgp.models.interaction.interaction_model`
    (same names, shapes and weak priors); ``Predictive(trajectory_model, posterior_samples=draws)``
    substitutes one posterior draw per call (``K = 1``) and uses NumPyro's PRNG key, giving one
    joint rollout per draw; without ``posterior_samples`` it is the prior predictive. The hot path
    (evaluation, ``crowdgp predict``) calls :func:`simulate` directly. Deterministic sites:
    ``samples`` ``(S, H, N, 2)`` and ``goal_posterior`` ``(1, N, G)``.
    """
    import numpyro

    from crowdgp.models.interaction import sample_hyper

    hyper = sample_hyper(num_goals, num_cells, mean_function=mean_function, prior="weak")
    hyper = jax.tree.map(lambda a: a[None], hyper)
    out = simulate(hyper, feats, numpyro.prng_key(), train, horizon=horizon, num_samples=num_samples,
                   grid_mode=grid_mode, grid_size=grid_size, window_px=window_px, jitter=jitter,
                   min_pairs=min_pairs)
    numpyro.deterministic("samples", out.samples)
    numpyro.deterministic("goal_posterior", out.goal_posterior)
