"""GP algebra of the interaction model (eqs. 3-4) against scikit-learn, the exact collapse of
repeated inputs, conditioning/prediction, the NumPyro model's log density and the type-II ML fit.

scikit-learn is the independent reference: ``ConstantKernel * RBF(ARD) + WhiteKernel`` is eq. 3
(``ConstantKernel = sigma_f^2``, ``WhiteKernel = sigma_n^2``) and its ``alpha`` (added to the
training diagonal) is set to our ``jitter``, which we also add to every observation's noise.
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from crowdgp.inference.map_fit import (
    COORDINATES,
    _neg_log_joint,
    _optimise,
    _starts,
    collapse_goal_data,
    goal_pairs,
    fit_map,
    fit_one,
    log_marginal,
    own_data,
)
from crowdgp.models.features import GoalData, Pairs, pairs_by_goal, train_split
from crowdgp.models.gp import (
    Hyper,
    collapse,
    collapsed_noise,
    condition,
    log_marginal_collapsed,
    log_marginal_dense,
    predict,
)
from crowdgp.models.interaction import MEAN_PRIOR_SCALE, PRIOR_LOC, PRIOR_SCALE, interaction_model
from crowdgp.models.kernels import se_ard_matrix
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpyro.infer.util import log_density

from crowdgp.config import Config

gp_module = pytest.importorskip("sklearn.gaussian_process")
kernels = pytest.importorskip("sklearn.gaussian_process.kernels")

JITTER = Config().jitter
RTOL = 1e-8  # float64 reference tolerance


# --------------------------------------------------------------------------- helpers


def hyper(sigma_f, lengthscale, sigma_n, mean=0.0) -> Hyper:
    return Hyper(jnp.asarray(float(sigma_f)), jnp.asarray(lengthscale, dtype=jnp.float64),
                 jnp.asarray(float(sigma_n)), jnp.asarray(float(mean)))


def sk_kernel(h: Hyper, config: Config | None = None):
    """Eq. 3 in scikit-learn; fixed hyperparameters, or ``config``'s bounds for optimising."""
    ls = np.asarray(h.lengthscale, dtype=np.float64)
    if config is None:
        cb = lb = nb = "fixed"
    else:
        cb = tuple(b**2 for b in config.sigma_f_bounds)  # ConstantKernel is sigma_f^2
        lb = config.lengthscale_bounds
        nb = tuple(b**2 for b in config.sigma_n_bounds)  # WhiteKernel is sigma_n^2
    return (kernels.ConstantKernel(float(h.sigma_f) ** 2, cb) * kernels.RBF(ls, lb)
            + kernels.WhiteKernel(float(h.sigma_n) ** 2, nb))


def sk_gpr(h: Hyper, x, y, jitter=JITTER):
    """scikit-learn GP at fixed hyperparameters on ``y - mean`` (sklearn's prior mean is zero)."""
    gpr = gp_module.GaussianProcessRegressor(sk_kernel(h), alpha=jitter, optimizer=None,
                                             normalize_y=False)
    return gpr.fit(np.asarray(x, np.float64), np.asarray(y, np.float64) - float(h.mean))


def sk_lml(h: Hyper, x, y, jitter=JITTER) -> float:
    return float(sk_gpr(h, x, y, jitter).log_marginal_likelihood_value_)


_dense_jit = jax.jit(log_marginal_dense, static_argnames="jitter")
_collapsed_jit = jax.jit(log_marginal_collapsed, static_argnames="jitter")


_condition_jit = jax.jit(condition)
_predict_jit = jax.jit(predict)


def posterior_predict(h: Hyper, x, y, noise, mask, x_star, jitter=JITTER):
    """Mean and variance of the latent f at ``x_star`` after conditioning (jitted)."""
    post = _condition_jit(h, x, y, noise, mask, jitter)
    return tuple(np.asarray(a) for a in _predict_jit(post, x_star))


def dense_lml(h: Hyper, x, y, jitter=JITTER) -> float:
    return float(_dense_jit(h, x, y, np.ones(len(y), bool), jitter=jitter))


def collapsed_lml(h: Hyper, data, jitter=JITTER) -> float:
    return float(_collapsed_jit(h, data, jitter=jitter))


def repeated_counts(rng, n_distinct, dim, max_count, max_value=3):
    """Distinct small-integer inputs, each repeated 1..max_count times, shuffled."""
    rows = set()
    while len(rows) < n_distinct:
        rows.add(tuple(rng.integers(0, max_value + 1, size=dim)))
    uniq = np.asarray(sorted(rows), dtype=np.float64)
    reps = rng.integers(1, max_count + 1, size=n_distinct)
    x = np.repeat(uniq, reps, axis=0)
    return x[rng.permutation(len(x))]


@pytest.fixture(scope="module")
def eth_goal_data(eth_scene) -> GoalData:
    """ETH training pairs by goal (first 50 pedestrians), computed on the frames up to the end of
    the training part only (12x less grid work; the pairs are identical: test_grids.py checks it)."""
    config = Config()
    split = train_split(eth_scene, config.num_train)
    frames = np.flatnonzero(eth_scene.frames < split.test_start_frame)
    cols = np.flatnonzero(eth_scene.present[frames].any(axis=0))
    head = dataclasses.replace(
        eth_scene, frames=eth_scene.frames[frames], ped_ids=eth_scene.ped_ids[cols],
        present=eth_scene.present[np.ix_(frames, cols)], px=eth_scene.px[np.ix_(frames, cols)],
        world=eth_scene.world[np.ix_(frames, cols)])
    return pairs_by_goal(head, config, split.train_ids)


# --------------------------------------------------------------------------- kernel


def test_kernel_matrix_matches_sklearn():
    rng = np.random.default_rng(0)
    x1, x2 = rng.normal(size=(7, 3)), rng.normal(size=(5, 3))
    h = hyper(1.7, [0.5, 2.0, 9.0], 1.0)
    ref = (kernels.ConstantKernel(1.7**2, "fixed") * kernels.RBF([0.5, 2.0, 9.0], "fixed"))(x1, x2)
    np.testing.assert_allclose(se_ard_matrix(x1, x2, h.sigma_f, h.lengthscale), ref, rtol=1e-13)
    with pytest.raises(ValueError, match="expected inputs"):
        se_ard_matrix(x1, x2[:, :2], h.sigma_f, h.lengthscale)


# --------------------------------------------------------------------------- eq. 4 vs sklearn


@pytest.mark.parametrize("mean", [0.0, 1.3])
def test_dense_log_marginal_matches_sklearn(mean):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(40, 3)) * 2.0
    y = np.sin(x[:, 0]) + 0.3 * rng.normal(size=40) + mean
    h = hyper(1.4, [0.7, 1.9, 5.0], 0.35, mean)
    ours = dense_lml(h, x, y)
    assert ours == pytest.approx(sk_lml(h, x, y), rel=RTOL)


def test_collapsed_log_marginal_matches_sklearn_synthetic():
    """Many repeated integer-count inputs (the regime of occupancy grids)."""
    rng = np.random.default_rng(2)
    x = repeated_counts(rng, n_distinct=25, dim=4, max_count=8)
    y = 0.5 * x[:, 0] - 0.3 * x[:, 2] + rng.normal(size=len(x))
    h = hyper(2.0, [1.0, 3.0, 0.6, 10.0], 0.8, 0.4)
    ref = sk_lml(h, x, y)
    assert dense_lml(h, x, y) == pytest.approx(
        ref, rel=RTOL)
    data = collapse(x, y)
    assert len(data.mean) == 25 and float(data.counts.sum()) == len(x)
    assert collapsed_lml(h, data) == pytest.approx(ref, rel=RTOL)


@pytest.mark.parametrize(("goal", "axis", "mean_function"),
                         [(0, 0, "zero"), (2, 1, "constant"), (3, 0, "constant")])
def test_collapsed_log_marginal_matches_sklearn_eth(eth_goal_data, goal, axis, mean_function):
    """Real ETH training pairs of one goal and axis (goal 0 x: 523 pairs on 132 distinct grids)."""
    pairs = eth_goal_data.pairs[goal]
    x, y = pairs.grids, pairs.velocities[:, axis]
    assert len(np.unique(x, axis=0)) < len(x) / 3  # many repeats: the collapse matters
    rng = np.random.default_rng(goal)
    mean = float(np.mean(y)) if mean_function == "constant" else 0.0
    h = hyper(4.0, rng.uniform(0.5, 6.0, size=x.shape[1]), 1.5, mean)
    ref = sk_lml(h, x, y)
    dense = dense_lml(h, x, y)
    collapsed = collapsed_lml(h, collapse(x, y))
    assert dense == pytest.approx(ref, rel=RTOL)
    assert collapsed == pytest.approx(ref, rel=RTOL)


# --------------------------------------------------------------------------- collapse == dense

N_MAX, U_MAX, DIM = 40, 12, 3


@st.composite
def repeated_data(draw):
    n_distinct = draw(st.integers(1, U_MAX - 2))
    rows = draw(st.lists(st.tuples(*[st.integers(0, 3)] * DIM), min_size=n_distinct,
                         max_size=n_distinct, unique=True))
    counts = draw(st.lists(st.integers(1, 3), min_size=n_distinct, max_size=n_distinct))
    x = np.repeat(np.asarray(rows, np.float64), counts, axis=0)
    y = np.asarray(draw(st.lists(st.floats(-20, 20, allow_nan=False), min_size=len(x),
                                 max_size=len(x))))
    order = np.asarray(draw(st.permutations(range(len(x)))), dtype=int)
    h = hyper(draw(st.floats(0.1, 10.0)), draw(st.lists(st.floats(0.3, 20.0), min_size=DIM,
                                                         max_size=DIM)),
              draw(st.floats(0.1, 5.0)), draw(st.floats(-5.0, 5.0)))
    return x[order], y[order], h


def padded(x, y, size, fill=7.0):
    """Raw pairs padded to ``size`` rows with garbage (masked out)."""
    n = len(y)
    xp = np.full((size, x.shape[1]), fill)
    yp = np.full(size, -fill)
    xp[:n], yp[:n] = x, y
    return xp, yp, np.arange(size) < n


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(repeated_data())
def test_collapsed_equals_dense_property(case):
    x, y, h = case
    xp, yp, mask = padded(x, y, N_MAX)
    dense = float(_dense_jit(h, xp, yp, mask, jitter=JITTER))
    collapsed = float(_collapsed_jit(h, collapse(x, y, size=U_MAX), jitter=JITTER))
    assert np.isfinite(dense)
    assert collapsed == pytest.approx(dense, rel=1e-9, abs=1e-9)


def test_padding_changes_nothing():
    rng = np.random.default_rng(3)
    x = repeated_counts(rng, n_distinct=9, dim=DIM, max_count=4)
    y = rng.normal(size=len(x)) * 3.0
    h = hyper(1.5, [0.8, 2.0, 4.0], 0.6, -0.7)
    base_dense = dense_lml(h, x, y)
    base_collapsed = collapsed_lml(h, collapse(x, y))
    for size in (len(y) + 1, N_MAX):
        for fill in (0.0, 1e3):
            xp, yp, mask = padded(x, y, size, fill)
            got = float(_dense_jit(h, xp, yp, mask, jitter=JITTER))
            assert got == pytest.approx(base_dense, rel=1e-12)
    for size in (10, U_MAX):
        got = collapsed_lml(h, collapse(x, y, size=size))
        assert got == pytest.approx(base_collapsed, rel=1e-12)
    with pytest.raises(ValueError, match="pad size"):
        collapse(x, y, size=8)


# --------------------------------------------------------------------------- condition / predict


@pytest.mark.parametrize("mean", [0.0, -2.5])
def test_predict_matches_sklearn(mean):
    rng = np.random.default_rng(4)
    x = rng.uniform(-3, 3, size=(30, 3))
    y = np.cos(x[:, 1]) + 0.2 * rng.normal(size=30) + mean
    x_star = np.concatenate([x[:4], rng.uniform(-4, 4, size=(8, 3))])
    h = hyper(1.2, [1.0, 0.8, 3.0], 0.25, mean)
    mu, var = posterior_predict(h, x, y, np.full(30, 0.25**2), np.ones(30, bool), x_star)
    sk_mu, sk_std = sk_gpr(h, x, y).predict(x_star, return_std=True)
    np.testing.assert_allclose(mu, sk_mu + mean, rtol=1e-8, atol=1e-10)
    # sklearn's std is of the noisy observation (WhiteKernel's diagonal): subtract sigma_n^2
    np.testing.assert_allclose(var, sk_std**2 - 0.25**2, rtol=1e-7, atol=1e-10)


def test_collapsed_conditioning_equals_raw_eth(eth_goal_data):
    """Conditioning on collapsed training pairs (as the rollout does) = on the raw pairs."""
    pairs = eth_goal_data.pairs[3]
    x, y = pairs.grids, pairs.velocities[:, 1]
    h = hyper(3.0, np.linspace(0.7, 5.0, x.shape[1]), 1.2, float(np.mean(y)))
    rng = np.random.default_rng(5)
    x_star = np.concatenate([np.unique(x, axis=0), rng.integers(0, 4, size=(10, x.shape[1]))])
    ones = np.ones(len(y), bool)
    mu_raw, var_raw = posterior_predict(h, x, y, np.full(len(y), 1.2**2), ones, x_star)
    # independent reference for the raw conditioning
    sk_mu, sk_std = sk_gpr(h, x, y).predict(x_star, return_std=True)
    np.testing.assert_allclose(mu_raw, sk_mu + h.mean, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(var_raw, sk_std**2 - 1.2**2, rtol=1e-6, atol=1e-9)
    data = collapse(x, y, size=len(np.unique(x, axis=0)) + 5)  # padded, as in the model
    noise = collapsed_noise(h, data)
    mu_c, var_c = posterior_predict(h, data.inputs, data.mean, noise, data.mask, x_star)
    # the only difference is jitter (1e-8) entering as jitter instead of jitter/n_k; raw pairs with
    # many duplicates are ill-conditioned, so that 1e-8 moves the mean by up to ~3e-7 (goal 3, 12 peds)
    np.testing.assert_allclose(mu_c, mu_raw, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(var_c, var_raw, rtol=1e-6, atol=1e-6)
    # without jitter the identity is exact
    raw0 = posterior_predict(h, x, y, np.full(len(y), 1.2**2), ones, x_star, 0.0)
    col0 = posterior_predict(h, data.inputs, data.mean, noise, data.mask, x_star, 0.0)
    np.testing.assert_allclose(col0[0], raw0[0], rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(col0[1], raw0[1], rtol=1e-8, atol=1e-10)


# --------------------------------------------------------------------------- NumPyro model


@pytest.fixture(scope="module")
def small_goal_data() -> GoalData:
    """Three goals of repeated integer-count grids (M = 2), different distinct counts (padding)."""
    rng = np.random.default_rng(6)
    goals = []
    for n_distinct in (7, 4, 10):
        x = repeated_counts(rng, n_distinct, dim=4, max_count=5)
        v = np.stack([0.8 * x[:, 0] - x[:, 3], 0.5 * x[:, 1]], axis=1) + rng.normal(size=(len(x), 2))
        goals.append(Pairs(x, v, np.zeros(len(x), np.int64), np.arange(len(x))))
    return GoalData(tuple(goals), np.array([3, 2, 4]))


def _random_sites(rng, num_goals, num_cells, mean_function):
    sites = {
        "sigma_f": rng.uniform(1.0, 6.0, size=(num_goals, 2)),
        "lengthscale": rng.uniform(0.5, 8.0, size=(num_goals, 2, num_cells)),
        "sigma_n": rng.uniform(0.5, 3.0, size=(num_goals, 2)),
    }
    if mean_function == "constant":
        sites["mean"] = rng.uniform(-5.0, 5.0, size=(num_goals, 2))
    return sites


def model_log_density(goal_data, sites, **kwargs) -> float:
    """The NumPyro model's log joint density with the raw training velocities observed."""
    params = {k: jnp.asarray(v) for k, v in sites.items()}
    logp, _ = log_density(interaction_model, goal_pairs(goal_data), kwargs, params)
    return float(logp)


@pytest.mark.parametrize("mean_function", ["zero", "constant", "fixed"])
@pytest.mark.parametrize("prior", ["flat", "weak"])
def test_collapsed_log_joint_is_the_model_density(small_goal_data, mean_function, prior):
    """The MAP objective (collapsed sufficient statistics) equals the model's density of the raw
    velocities, and that density reads its value: other velocities, another density."""
    from crowdgp.models.interaction import collapsed_log_joint

    data, layout, velocity = goal_pairs(small_goal_data)
    sites = _random_sites(np.random.default_rng(5), 3, data.inputs.shape[-1], mean_function)
    kw = {"mean_function": mean_function, "prior": prior, "jitter": JITTER}
    model = model_log_density(small_goal_data, sites, **kw)
    params = {k: jnp.asarray(v) for k, v in sites.items()}
    assert float(collapsed_log_joint(params, data, **kw)) == pytest.approx(model, rel=1e-12)
    moved, _ = log_density(interaction_model, (data, layout, velocity + 3.0), kw, params)
    zero, _ = log_density(interaction_model, (data, layout, jnp.zeros_like(velocity)), kw, params)
    assert float(moved) != pytest.approx(model, rel=1e-6)
    assert float(zero) != pytest.approx(model, rel=1e-6)


@pytest.mark.parametrize("mean_function", ["zero", "constant"])
def test_log_density_flat_is_sum_of_marginals(small_goal_data, mean_function):
    data = collapse_goal_data(small_goal_data)
    assert data.inputs.shape == (3, 2, 10, 4) and data.mean.shape == (3, 2, 10)
    num_goals, num_cells = data.inputs.shape[0], data.inputs.shape[-1]
    sites = _random_sites(np.random.default_rng(7), num_goals, num_cells, mean_function)
    mean = sites.get("mean", np.zeros((num_goals, 2)))
    logp = model_log_density(small_goal_data, sites, mean_function=mean_function, prior="flat", jitter=JITTER)
    h = Hyper(*(jnp.asarray(a) for a in (sites["sigma_f"], sites["lengthscale"], sites["sigma_n"],
                                          mean)))
    assert logp == pytest.approx(float(np.sum(log_marginal(h, data, JITTER))), rel=1e-12)
    # and against scikit-learn on the raw pairs of every goal and axis
    ref = 0.0
    for g, pairs in enumerate(small_goal_data.pairs):
        for a in range(2):
            hg = hyper(sites["sigma_f"][g, a], sites["lengthscale"][g, a], sites["sigma_n"][g, a],
                       mean[g, a])
            ref += sk_lml(hg, pairs.grids, pairs.velocities[:, a])
    assert logp == pytest.approx(ref, rel=1e-9)


@pytest.mark.parametrize("mean_function", ["zero", "constant"])
def test_log_density_weak_adds_documented_priors(small_goal_data, mean_function):
    data = collapse_goal_data(small_goal_data)
    num_goals, num_cells = data.inputs.shape[0], data.inputs.shape[-1]
    sites = _random_sites(np.random.default_rng(8), num_goals, num_cells, mean_function)
    kw = {"mean_function": mean_function, "jitter": JITTER}
    flat = model_log_density(small_goal_data, sites, prior="flat", **kw)
    weak = model_log_density(small_goal_data, sites, prior="weak", **kw)

    def lognormal(name, value):  # LogNormal(log loc, scale) is scipy's lognorm(s=scale, scale=loc)
        return scipy.stats.lognorm(s=PRIOR_SCALE[name], scale=PRIOR_LOC[name]).logpdf(value).sum()

    log_prior = sum(lognormal(n, sites[n]) for n in ("sigma_f", "sigma_n", "lengthscale"))
    if mean_function == "constant":
        log_prior += scipy.stats.norm(0.0, MEAN_PRIOR_SCALE).logpdf(sites["mean"]).sum()
    # the values documented in crowdgp.models.interaction's docstring
    assert PRIOR_LOC == {"sigma_f": 5.0, "sigma_n": 2.0, "lengthscale": 2.0}
    assert PRIOR_SCALE == {"sigma_f": 1.0, "sigma_n": 1.0, "lengthscale": 1.5}
    assert MEAN_PRIOR_SCALE == 10.0
    assert weak - flat == pytest.approx(log_prior, rel=1e-10)


def test_model_rejects_unknown_mean_function(small_goal_data):
    data = collapse_goal_data(small_goal_data)
    sites = _random_sites(np.random.default_rng(9), 3, 4, "zero")
    with pytest.raises(ValueError, match="mean_function"):
        model_log_density(small_goal_data, sites, mean_function="linear", prior="flat")


# --------------------------------------------------------------------------- type-II ML fit


def test_type2_ml_optimum_at_least_sklearns(eth_goal_data):
    """fit_one (prior="flat", zero mean) finds an optimum no worse than sklearn's, sklearn given the
    config's bounds (goal 2, x: the smallest ETH goal, 96 pairs on 15 distinct grids)."""
    config = Config(prior="flat", mean_function="zero", map_restarts=1)
    pairs = eth_goal_data.pairs[2]
    x, y = pairs.grids, pairs.velocities[:, 0]
    one = jax.tree.map(lambda leaf: leaf[None, None], collapse(x, y))  # batch (1, 1)
    u, objective, _ = fit_one(one, config, np.random.default_rng(config.map_seed))
    num_cells = config.num_cells
    assert u.shape == (num_cells + 2,)  # log sigma_f, log lengthscales, log sigma_n
    h = hyper(np.exp(u[0]), np.exp(u[1 : 1 + num_cells]), np.exp(u[1 + num_cells]))
    ours = -objective
    # flat prior: the objective is eq. 4, and sklearn evaluates our optimum to the same value
    assert collapsed_lml(h, collapse(x, y)) == pytest.approx(ours, rel=1e-10)
    assert sk_lml(h, x, y, config.jitter) == pytest.approx(ours, rel=1e-8)
    for name, value in (("sigma_f", h.sigma_f), ("sigma_n", h.sigma_n)):
        lo, hi = getattr(config, f"{name}_bounds")
        assert lo * (1 - 1e-12) <= float(value) <= hi * (1 + 1e-12)
    start = hyper(np.std(y), np.full(num_cells, 2.0), np.std(y) / 2)
    gpr = gp_module.GaussianProcessRegressor(
        sk_kernel(start, config), alpha=config.jitter, normalize_y=False,
        n_restarts_optimizer=2, random_state=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ConvergenceWarning at the bounds of irrelevant cells
        gpr.fit(x, y)
    assert ours >= gpr.log_marginal_likelihood_value_ - 1e-3


def test_type2_ml_reaches_sklearns_basin_on_goal_3_x(eth_goal_data):
    """Goal 3 x (the GP where log-sd coordinates alone stopped 0.04 nats below scikit-learn, in
    another basin): the fit, run in both coordinate systems, is no worse than scikit-learn's
    optimum from its own default start (unit scales, lengthscales 2: our restart 1 too)."""
    config = Config(prior="flat", mean_function="zero")
    pairs = eth_goal_data.pairs[3]
    x, y = pairs.grids, pairs.velocities[:, 0]
    one = jax.tree.map(lambda leaf: leaf[None, None], collapse(x, y))
    _, objective, ok = fit_one(one, config, np.random.default_rng(config.map_seed))
    gpr = gp_module.GaussianProcessRegressor(
        sk_kernel(hyper(1.0, np.full(config.num_cells, 2.0), 1.0), config), alpha=config.jitter,
        normalize_y=False, n_restarts_optimizer=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gpr.fit(x, y)
    assert ok
    assert -objective >= gpr.log_marginal_likelihood_value_ - 1e-3


@pytest.mark.parametrize("coordinates", COORDINATES)
def test_optimiser_coordinates_return_log_parameters(eth_goal_data, coordinates):
    """Each coordinate system's run reports ``x`` in log-parameters, at which the objective is the
    run's ``fun``, within the bounds."""
    config = Config(prior="flat", mean_function="zero")
    pairs = eth_goal_data.pairs[2]
    one = jax.tree.map(lambda leaf: leaf[None, None], collapse(pairs.grids, pairs.velocities[:, 1]))
    start = _starts(one, config, np.random.default_rng(0))[0]
    res = _optimise(one, config, start, coordinates)
    value = _neg_log_joint(jnp.asarray(res.x), one, config.mean_function, config.prior, config.jitter)
    assert float(value) == pytest.approx(res.fun, rel=1e-12)
    lo, hi = np.log(config.sigma_n_bounds)
    assert lo - 1e-12 <= res.x[1 + config.num_cells] <= hi + 1e-12
    with pytest.raises(ValueError, match="coordinates"):
        _optimise(one, config, start, "log_precision")


def test_own_data_drops_only_padding(small_goal_data):
    """Cutting a GP to its own groups keeps its objective (to round-off) and every real group."""
    config = Config(grid_size=2, prior="flat", mean_function="constant")
    data = collapse_goal_data(small_goal_data)  # padded to the largest goal's 10 groups
    rng = np.random.default_rng(3)
    for g, n_distinct in enumerate((7, 4, 10)):
        padded = jax.tree.map(lambda leaf, g=g: leaf[g : g + 1, :1], data)
        own = own_data(padded)
        assert own.inputs.shape[2] == n_distinct and bool(np.all(own.mask))
        u = rng.normal(size=config.num_cells + 3) * 0.3
        args = (config.mean_function, config.prior, config.jitter)
        assert float(_neg_log_joint(jnp.asarray(u), own, *args)) == pytest.approx(
            float(_neg_log_joint(jnp.asarray(u), padded, *args)), rel=1e-12)
    holed = padded._replace(mask=jnp.asarray(np.r_[False, np.ones(9, bool)])[None, None])
    with pytest.raises(ValueError, match="padding"):  # a masked row before a real one
        own_data(holed)


# --------------------------------------------------------------------------- analytic gradient


def test_gram_kernel_equals_exact_differences():
    from crowdgp.models.kernels import se_ard_gram, se_ard_matrix

    rng = np.random.default_rng(11)
    x = rng.integers(0, 5, size=(60, 16)).astype(float)
    x[7] = x[3]  # a repeated grid
    ls = rng.uniform(0.05, 50.0, size=16)
    fast, exact = se_ard_gram(x, 1.7, ls), se_ard_matrix(x, x, 1.7, ls)
    np.testing.assert_allclose(fast, exact, rtol=1e-12, atol=1e-300)
    assert np.array_equal(fast, fast.T) and np.all(np.diag(fast) == 1.7**2) and fast[7, 3] == 1.7**2


# a few sizes: every new shape compiles the eager operations again (24 s with n drawn from 1..24)
@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([1, 2, 7, 24]), st.sampled_from([1, 4, 16]))
def test_kernel_from_squared_differences_equals_exact_and_sklearn(seed, n, dim):
    """The shared-differences form (one contraction with 1 / l^2 per GP) = the exact differences of
    se_ard_matrix and scikit-learn's kernel, on count grids and on fractional (mean) grids, for
    every GP of a batch that shares the inputs."""
    from crowdgp.models.kernels import se_ard_from_squared_differences, squared_differences

    rng = np.random.default_rng(seed)
    x1 = rng.integers(0, 4, size=(n, dim)).astype(float)
    x2 = np.concatenate([x1[: n // 2], rng.integers(0, 400, size=(3, dim)) / 100.0])  # repeats + fractions
    sigma_f, ls = rng.uniform(0.5, 4.0, size=3), rng.uniform(0.05, 50.0, size=(3, dim))
    sq = squared_differences(x1, x2)
    fast = jax.vmap(se_ard_from_squared_differences, in_axes=(None, 0, 0))(sq, sigma_f, ls)  # (3, n, m)
    for b in range(3):
        # rounding of the exponent q is ~1e-16 q, so the relative error of exp(-q / 2) grows with q
        # (1e-13 at q ~ 700, where the kernel is ~1e-150)
        exact = se_ard_matrix(x1, x2, sigma_f[b], ls[b])
        np.testing.assert_allclose(fast[b], exact, rtol=1e-12, atol=1e-300)
        ref = (kernels.ConstantKernel(sigma_f[b] ** 2, "fixed") * kernels.RBF(ls[b], "fixed"))(x1, x2)
        np.testing.assert_allclose(fast[b], ref, rtol=1e-12, atol=1e-300)


@pytest.mark.parametrize("n_real", [25, 40])
def test_analytic_gradient_equals_reverse_mode(n_real):
    """GPML eq. 5.9 in the custom VJP of mvn_log_density = JAX's reverse mode through Cholesky,
    for every argument (hyperparameters, noise, inputs, targets), with padding."""
    from crowdgp.models.gp import mvn_log_density, mvn_log_density_autodiff

    rng = np.random.default_rng(n_real)
    n, d = 40, 16
    x = jnp.asarray(rng.integers(0, 3, size=(n, d)).astype(float))
    y = jnp.asarray(rng.normal(size=n) * 3)
    noise = jnp.asarray(rng.uniform(0.1, 2.0, size=n))
    mask = jnp.asarray(np.arange(n) < n_real)

    def f(fn):
        return lambda sf, ls, m, nv, xx, yy: fn(Hyper(sf, ls, jnp.asarray(0.0), m), xx, yy, nv, mask, 1e-8)

    args = (jnp.asarray(1.3), jnp.asarray(rng.uniform(0.3, 4.0, size=d)), jnp.asarray(0.4), noise, x, y)
    assert f(mvn_log_density)(*args) == pytest.approx(float(f(mvn_log_density_autodiff)(*args)), rel=1e-13)
    fast = jax.grad(f(mvn_log_density), argnums=tuple(range(6)))(*args)
    ref = jax.grad(f(mvn_log_density_autodiff), argnums=tuple(range(6)))(*args)
    for a, b in zip(fast, ref):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("mean_function", ["zero", "constant"])
def test_map_fit_does_not_depend_on_the_number_of_threads(small_goal_data, mean_function):
    """Every start of every GP is drawn before the optimisations run, so one thread and several
    give the same hyperparameters bit for bit, and each GP equals its own ``fit_one``."""
    config = Config(grid_size=2, mean_function=mean_function, prior="flat", map_restarts=2)
    one = fit_map(small_goal_data, config, threads=1)
    many = fit_map(small_goal_data, config, threads=3)
    for a, b in zip(jax.tree.leaves(one.hyper), jax.tree.leaves(many.hyper)):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    assert np.array_equal(one.objective, many.objective)
    # the starts come from one generator in the order (goal, axis), as fit_one draws them
    rng = np.random.default_rng(config.map_seed)
    for g in range(3):
        for a in range(2):
            data_one = jax.tree.map(lambda x, g=g, a=a: x[g : g + 1, a : a + 1], one.data)
            _, objective, _ = fit_one(data_one, config, rng)
            assert -objective == one.objective[g, a]
