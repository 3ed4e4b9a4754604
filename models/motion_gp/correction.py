"""crowdgp's own interaction model: a GP on the *velocity change* in the agent's heading frame.

In the default rollout this GP is a correction: its mean, times
``MotionGPOptions.gp_gain``, bends the velocity of the damped-velocity motion prior
(:mod:`crowdgp.models.motion_gp.prior`); its own noise is not used there. The GP-only rollout
(``MotionGPOptions(motion=False)``) uses it alone, as described below.

Beyond the paper. The paper's GP maps an occupancy grid to a velocity with
time-independent noise, so a pedestrian's persistent speed and direction count as noise; constant
velocity keeps exactly that and wins. Here the agent's own recent velocity is the mean function and
the GP learns how neighbours, the goal and the speed bend the path away from it.

For one agent at step ``s`` (pixels, px/step; every input uses positions up to ``z_s`` only):

- ``u_s``: mean of the agent's last ``K = velocity_window`` observed steps ``v_{s-1} .. v_{s-K}``
  (fewer where the track is shorter), ``v_j = z_{j+1} - z_j``;
- heading ``h_s = u_s / |u_s|`` (image x axis when ``|u_s| < 1e-3`` px/step) and its normal
  ``n_s = (-h_y, h_x)``; ``R_s = [h_s, n_s]`` maps heading-frame vectors to the image;
- input ``x_s = [grid, goal, speed]``: the ``M x M`` occupancy grid in the heading frame (cell
  rows along ``h_s``: behind -> ahead; columns along ``n_s``), the unit direction to the goal in
  the heading frame ``(cos, sin)``, and the speed ``|u_s| / SPEED_UNIT``;
- target ``y_s = R_s^T (v_s - u_s)`` (``target="residual"``) or ``R_s^T v_s`` (``"velocity"``,
  the ablation closest to the paper); ``heading_frame=False`` uses ``R_s = I`` and image-axis grids.

Per target axis ``a`` (along, lateral): ``y_a = m_a + f_a(x) + eps``, ``f_a ~ GP(0, k_SE-ARD)``
(eq. 3's kernel), ``eps ~ N(0, sigma_n,a^2)``. For speed the GP is the DTC (deterministic training
conditional) approximation on ``num_inducing`` fixed inducing inputs ``Z``:
``y_a ~ N(m_a 1, Q_a + sigma_n,a^2 I)``, ``Q_a = K_xZ K_ZZ^-1 K_Zx`` — a low-rank Gaussian, exactly
``numpyro.distributions.LowRankMultivariateNormal`` (tested against a dense computation).

Priors (weak; units px/step, counts): ``sigma_f ~ LogNormal(log 2, 1)``, ``sigma_n ~ LogNormal(log
1.5, 1)``, ``lengthscale ~ LogNormal(log 2, 1.5)`` per input, ``m_a ~ Normal(0, 5)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from jax import Array
from jax.typing import ArrayLike

from crowdgp.models.grids import neighbour_counts
from crowdgp.models.motion_gp.options import MotionGPOptions


#: speed is divided by this (px/step) before it enters the kernel, so its lengthscale is ~1
SPEED_UNIT = 10.0
MIN_SPEED = 1e-3
PRIOR_LOC = {"sigma_f": 2.0, "sigma_n": 1.5, "lengthscale": 2.0}
PRIOR_SCALE = {"sigma_f": 1.0, "sigma_n": 1.0, "lengthscale": 1.5}
MEAN_PRIOR_SCALE = 5.0


# --- features of one agent (pure, vmapped by callers) ------------------------------------------


def heading(u: ArrayLike, heading_frame: bool = True) -> tuple[Array, Array]:
    """Unit heading ``h`` and normal ``n = (-h_y, h_x)`` of a mean velocity ``u (..., 2)``.

    With ``heading_frame=False`` the image axes ``(1, 0)``, ``(0, 1)``. Leading axes are batch
    axes (one agent: ``(2,)``).
    """
    u = jnp.asarray(u)
    speed = jnp.sqrt(jnp.sum(u * u, axis=-1, keepdims=True))
    east = jnp.broadcast_to(jnp.array([1.0, 0.0], dtype=u.dtype), u.shape)
    h = jnp.where(speed > MIN_SPEED, u / jnp.maximum(speed, MIN_SPEED), east)
    if not heading_frame:
        h = east
    return h, jnp.stack([-h[..., 1], h[..., 0]], axis=-1)


def to_frame(vec: ArrayLike, h: Array, n: Array) -> Array:
    """Image vector(s) ``(..., 2)`` -> heading-frame components ``(..., 2)`` (along, lateral);
    ``h``, ``n`` ``(2,)`` or broadcastable to ``vec``."""
    vec = jnp.asarray(vec)
    return jnp.stack([jnp.sum(vec * h, axis=-1), jnp.sum(vec * n, axis=-1)], axis=-1)


def from_frame(y: ArrayLike, h: Array, n: Array) -> Array:
    """Heading-frame components ``(..., 2)`` -> image vector(s) ``(..., 2)``."""
    y = jnp.asarray(y)
    return y[..., :1] * h + y[..., 1:] * n


def heading_grid(ego, h, n, others, valid, grid_size: int, window_px: float) -> Array:
    """``(M^2,)`` neighbour counts in the heading frame (eq. 2 with rotated offsets).

    ``ego``, ``h``, ``n`` ``(2,)``; ``others (K, 2)`` pixels, ``valid (K,)`` (the caller excludes
    the agent itself). Leading axes are batch axes: ``ego``, ``h``, ``n`` ``(..., 2)`` with
    ``others (..., K, 2)``, ``valid (..., K)`` give ``(..., M^2)``. The cell index is ``a + M b``
    with ``a`` along the normal ``n`` and ``b`` along the heading (``b = M-1`` ahead); half-open
    cells as in :mod:`crowdgp.models.grids`.
    """
    h, n = jnp.asarray(h)[..., None, :], jnp.asarray(n)[..., None, :]
    offset = jnp.asarray(others) - jnp.asarray(ego)[..., None, :]
    # the two-term dot products written out: as jnp.sum over the last axis XLA CPU made them
    # reductions of their own (~230 us per rollout step at S = 100, N = 16); the same sums
    along_n = offset[..., 0] * n[..., 0] + offset[..., 1] * n[..., 1]
    along_h = offset[..., 0] * h[..., 0] + offset[..., 1] * h[..., 1]
    rel = jnp.stack([along_n, along_h], axis=-1)
    ok = jnp.asarray(valid) & jnp.all(jnp.isfinite(offset), axis=-1)
    return neighbour_counts(rel, ok, grid_size, window_px)


def agent_input(ego, u, others, valid, goal_px, opts: MotionGPOptions, grid_size: int,
                window_px: float) -> tuple[Array, Array, Array, Array]:
    """GP input of one agent at one step and its frame.

    Args:
        ego: ``(2,)`` z_s, px. u: ``(2,)`` mean recent velocity, px/step. others: ``(K, 2)`` px.
        valid: ``(K,)`` bool. goal_px: ``(2,)`` the agent's goal, px.

    Returns:
        ``(x (D,), grid (M^2,), h (2,), n (2,))``; ``grid`` is returned separately so that the
        ``"mean"`` grid mode can average it over samples.
    """
    h, n = heading(u, opts.heading_frame)
    grid = heading_grid(ego, h, n, others, valid, grid_size, window_px)
    return assemble_input(grid, ego, u, goal_px, h, n, opts), grid, h, n


def assemble_input(grid, ego, u, goal_px, h, n, opts: MotionGPOptions) -> Array:
    """Concatenate the enabled input blocks ``[grid, goal (cos, sin), speed]`` -> ``(D,)``
    (leading axes are batch axes: ``(..., D)``)."""
    parts = []
    if opts.use_grid:
        parts.append(grid)
    if opts.use_goal:
        d = to_frame(jnp.asarray(goal_px) - jnp.asarray(ego), h, n)
        parts.append(d / jnp.maximum(jnp.sqrt(jnp.sum(d * d, axis=-1, keepdims=True)), 1e-6))
    if opts.speed_on:
        u = jnp.asarray(u)
        parts.append(jnp.sqrt(jnp.sum(u * u, axis=-1, keepdims=True)) / SPEED_UNIT)
    return jnp.concatenate(parts, axis=-1)


def target_of(v, u, h, n, opts: MotionGPOptions) -> Array:
    """``y = R^T (v - u)`` (residual) or ``R^T v`` (velocity): ``(2,)``."""
    base = jnp.asarray(v) - jnp.asarray(u) if opts.target == "residual" else jnp.asarray(v)
    return to_frame(base, h, n)


def velocity_of(y, u, h, n, opts: MotionGPOptions) -> Array:
    """Inverse of :func:`target_of`: the image velocity ``(2,)`` of a target ``y (2,)``."""
    v = from_frame(y, h, n)
    return v + jnp.asarray(u) if opts.target == "residual" else v


# --- the GP and the NumPyro model ----------------------------------------------------------------


def se_ard_matrix(x1: ArrayLike, x2: ArrayLike, sigma_f: ArrayLike, lengthscale: ArrayLike) -> Array:
    """SE-ARD kernel matrix ``(n1, n2)`` (eq. 3's kernel) via scaled squared distances.

    Same values as :func:`crowdgp.models.kernels.se_ard_matrix` (tested), written with matrix
    products because its gradient is ~10x cheaper inside the fit.
    """
    a = jnp.asarray(x1) / lengthscale
    b = jnp.asarray(x2) / lengthscale
    d2 = jnp.sum(a * a, 1)[:, None] + jnp.sum(b * b, 1)[None, :] - 2.0 * a @ b.T
    return sigma_f**2 * jnp.exp(-0.5 * jnp.maximum(d2, 0.0))



class GPHyper(NamedTuple):
    """Hyperparameters of the two GPs (batch ``(2,)``: along, lateral).

    Attributes: sigma_f, sigma_n, mean ``(2,)`` px/step; lengthscale ``(2, D)`` input units.
    """

    sigma_f: Array
    lengthscale: Array
    sigma_n: Array
    mean: Array


def dtc_factor(x: Array, z: Array, sigma_f: Array, lengthscale: Array, jitter: float) -> Array:
    """``W (n, m)`` with ``W W^T = K_xZ K_ZZ^-1 K_Zx`` (one axis)."""
    kzz = se_ard_matrix(z, z, sigma_f, lengthscale) + jitter * jnp.eye(z.shape[0])
    kzx = se_ard_matrix(z, x, sigma_f, lengthscale)
    chol = jnp.linalg.cholesky(kzz)
    return jax.scipy.linalg.solve_triangular(chol, kzx, lower=True).T


def _positive(name: str):
    return dist.LogNormal(jnp.log(PRIOR_LOC[name]), PRIOR_SCALE[name])


def residual_model(x: ArrayLike, y: ArrayLike | None, z: ArrayLike, *, jitter: float = 1e-6) -> None:
    """NumPyro model of the two heading-frame GPs (module docstring).

    Args:
        x: ``(n, D)`` inputs. y: ``(n, 2)`` targets px/step (``None``: prior predictive).
        z: ``(m, D)`` inducing inputs (fixed). jitter: K_ZZ diagonal, px^2/step^2.

    Sites (batch ``(2,)``): ``sigma_f``, ``sigma_n``, ``lengthscale`` (event ``D``), ``mean``, and
    the observed ``y`` (event ``n``, value ``y.T``).
    """
    x, z = jnp.asarray(x), jnp.asarray(z)
    n, d = x.shape
    with numpyro.plate("axis", 2, dim=-1):
        sigma_f = numpyro.sample("sigma_f", _positive("sigma_f"))
        sigma_n = numpyro.sample("sigma_n", _positive("sigma_n"))
        lengthscale = numpyro.sample(
            "lengthscale",
            dist.LogNormal(jnp.log(PRIOR_LOC["lengthscale"]), PRIOR_SCALE["lengthscale"])
            .expand([d]).to_event(1),
        )
        mean = numpyro.sample("mean", dist.Normal(0.0, MEAN_PRIOR_SCALE))
        w = jax.vmap(lambda sf, ls: dtc_factor(x, z, sf, ls, jitter))(sigma_f, lengthscale)
        loc = jnp.broadcast_to(mean[:, None], (2, n))
        cov_diag = jnp.broadcast_to((sigma_n**2)[:, None], (2, n))
        obs = None if y is None else jnp.asarray(y).T
        numpyro.sample("y", dist.LowRankMultivariateNormal(loc, w, cov_diag), obs=obs)


class DTCPredictor(NamedTuple):
    """Precomputed DTC predictive of the two GPs (batch ``(2,)``).

    ``mean(x*) = m + k_*Z a``; ``var_f(x*) = sigma_f^2 + k_*Z B k_Z*`` with
    ``a = sigma_n^-2 Sigma K_Zx (y - m)``, ``B = Sigma - K_ZZ^-1``,
    ``Sigma = (K_ZZ + sigma_n^-2 K_Zx K_xZ)^-1`` (Quinonero-Candela & Rasmussen 2005, DTC).

    Attributes: hyper, z ``(m, D)``, a ``(2, m)``, b ``(2, m, m)``.
    """

    hyper: GPHyper
    z: Array
    a: Array
    b: Array


def dtc_precompute(hyper: GPHyper, x: ArrayLike, y: ArrayLike, z: ArrayLike, jitter: float) -> DTCPredictor:
    """Condition both GPs on ``x (n, D)``, ``y (n, 2)`` with inducing ``z (m, D)``."""
    x, y, z = jnp.asarray(x), jnp.asarray(y), jnp.asarray(z)
    m = z.shape[0]

    def one(sf, ls, sn, mu, ya):
        kzz = se_ard_matrix(z, z, sf, ls) + jitter * jnp.eye(m)
        kzx = se_ard_matrix(z, x, sf, ls)
        prec = kzz + kzx @ kzx.T / sn**2
        sigma = jnp.linalg.inv(prec)
        sigma = 0.5 * (sigma + sigma.T)
        a = sigma @ (kzx @ (ya - mu)) / sn**2
        kinv = jnp.linalg.inv(kzz)
        return a, sigma - 0.5 * (kinv + kinv.T)

    a, b = jax.vmap(one)(hyper.sigma_f, hyper.lengthscale, hyper.sigma_n, hyper.mean, y.T)
    return DTCPredictor(hyper, z, a, b)


def dtc_predict_one(pred: DTCPredictor, x_star: ArrayLike) -> tuple[Array, Array]:
    """Latent mean and variance ``(2,)``, ``(2,)`` at one input ``(D,)`` (no noise)."""
    x_star = jnp.asarray(x_star)[None]

    def one(sf, ls, mu, a, b):
        k = se_ard_matrix(pred.z, x_star, sf, ls)[:, 0]
        return mu + k @ a, jnp.maximum(sf**2 + k @ b @ k, 0.0)

    h = pred.hyper
    return jax.vmap(one)(h.sigma_f, h.lengthscale, h.mean, pred.a, pred.b)


def dtc_predict(pred: DTCPredictor, x_star: ArrayLike) -> tuple[Array, Array]:
    """Latent means and variances ``(B, 2)``, ``(B, 2)`` at ``B`` inputs ``(B, D)``:
    :func:`dtc_predict_one` as one kernel matrix per GP."""
    x_star = jnp.asarray(x_star)

    def one(sf, ls, mu, a, b):
        k = se_ard_matrix(x_star, pred.z, sf, ls)  # (B, m)
        return mu + k @ a, jnp.maximum(sf**2 + jnp.sum((k @ b) * k, axis=-1), 0.0)

    h = pred.hyper
    return jax.vmap(one, out_axes=-1)(h.sigma_f, h.lengthscale, h.mean, pred.a, pred.b)
