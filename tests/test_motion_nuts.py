"""Full Bayes for crowdgp's motion prior: the composite-likelihood adjustment, NUTS, the files and
the per-draw rollout (:mod:`crowdgp.inference.motion_gp.prior_nuts`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scenes
from crowdgp.inference.motion_gp import prior_nuts as rmn
from crowdgp.inference.motion_gp.prior_fit import MotionWindows, _sites, fit_motion, motion_windows
from crowdgp.models.motion_gp import prior as rm
from numpyro.infer.util import log_density, log_likelihood

from crowdgp.config import Config
from crowdgp.errors import ModelFileError
from crowdgp.scene import read_scene


def _wobbly_tracks(num=8, length=24, seed=0):
    """Pedestrians with a persistent velocity, a decaying deviation and annotation noise (m)."""
    rng = np.random.default_rng(seed)
    tracks, starts = {}, {}
    for pid in range(1, num + 1):
        v = rng.normal(0, 0.4, 2)
        d = np.zeros(2)
        z = [rng.uniform(5, 15, 2)]
        for _ in range(length - 1):
            d = 0.7 * d + rng.normal(0, 0.05, 2)
            z.append(z[-1] + v + d)
        tracks[pid] = np.asarray(z) + rng.normal(0, 0.02, (length, 2))
        starts[pid] = 6 * (pid - 1)
    return tracks, starts


@pytest.fixture(scope="module")
def windows(tmp_path_factory) -> MotionWindows:
    tracks, starts = _wobbly_tracks()
    scene = read_scene(scenes.write_scene(tmp_path_factory.mktemp("wobbly"), tracks, starts))
    return motion_windows(scene, scene.ped_ids, history_steps=6, velocity_window=3, horizon=5,
                          stride=2)


@pytest.fixture(scope="module")
def map_fit(windows):
    return fit_motion(windows)


def _args(w):
    return tuple(jnp.asarray(a) for a in w[:5])


def test_window_log_likelihood_is_the_models_observed_site(windows, map_fit):
    sites = rmn.params_sites(map_fit.params, rmn.MotionFlags())
    want = log_likelihood(rm.motion_model, {k: v[None] for k, v in sites.items()}, *_args(windows))["y"]
    got = jax.vmap(lambda *a: rm.window_log_likelihood(map_fit.params, *a))(*_args(windows))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want)[0].sum((1, 2)), rtol=1e-10)


@pytest.mark.parametrize("scale", [1.0, 0.25])
def test_likelihood_scale_is_the_power_of_the_likelihood_only(windows, map_fit, scale):
    sites = rmn.params_sites(map_fit.params, rmn.MotionFlags())
    scaled, _ = log_density(rm.motion_model, _args(windows), {"likelihood_scale": scale}, sites)
    plain, _ = log_density(rm.motion_model, _args(windows), {}, sites)
    loglik = float(jnp.sum(_logliks(rmn.unconstrained(map_fit.params, rmn.MotionFlags()),
                                    _args(windows))))
    np.testing.assert_allclose(float(scaled), float(plain) - (1 - scale) * loglik, rtol=1e-10)


@pytest.mark.parametrize("flags", [rmn.MotionFlags(), rmn.MotionFlags(False, False, False),
                                   rmn.MotionFlags(True, True, True), rmn.MotionFlags(False, True, True)])
def test_unconstrained_inverts_the_fits_sites(flags):
    rng = np.random.default_rng(1)
    n = len(rmn.coordinate_names(flags))
    u = rng.normal(size=n)
    params = rm.params_from_sites(_sites(jnp.asarray(u), *flags))
    np.testing.assert_allclose(np.asarray(rmn.unconstrained(params, flags)), u, rtol=1e-12, atol=1e-12)


@jax.jit
def _logliks(u, args):
    return rmn._window_logliks(u, args, rmn.MotionFlags())


def _total(u, w, flags):
    assert flags == rmn.MotionFlags()
    return float(jnp.sum(_logliks(jnp.asarray(u), _args(w))))


def test_adjustment_against_finite_differences(windows, map_fit):
    """H by central differences of the summed window log-likelihoods, J from finite-difference
    scores summed per pedestrian, w from NumPy's generalized eigenvalues."""
    flags = rmn.MotionFlags()
    adj = rmn.composite_adjustment(windows, map_fit, flags)
    # steps of 3e-3: the log-likelihood carries ~1e-9 of relative rounding (the filter's diffuse
    # prior), which swamps second differences below ~1e-3
    u, p, eps = adj.u, len(adj.u), 3e-3
    h = np.zeros((p, p))
    for i in range(p):
        for j in range(p):
            e_i, e_j = np.eye(p)[i] * eps, np.eye(p)[j] * eps
            h[i, j] = -(_total(u + e_i + e_j, windows, flags) - _total(u + e_i - e_j, windows, flags)
                        - _total(u - e_i + e_j, windows, flags)
                        + _total(u - e_i - e_j, windows, flags)) / (4 * eps**2)
    np.testing.assert_allclose(adj.hessian, h, rtol=1e-3, atol=1e-4 * np.abs(h).max())
    per_window = np.zeros((len(windows.hist), p))
    for i in range(p):
        e = np.eye(p)[i] * eps
        hi = np.asarray(_logliks(jnp.asarray(u + e), _args(windows)))
        lo = np.asarray(_logliks(jnp.asarray(u - e), _args(windows)))
        per_window[:, i] = (hi - lo) / (2 * eps)
    s = np.stack([per_window[windows.ped_ids == c].sum(0) for c in np.unique(windows.ped_ids)])
    np.testing.assert_allclose(adj.score_outer, s.T @ s, rtol=1e-3, atol=1e-5 * np.abs(s.T @ s).max())
    lam, vec = np.linalg.eigh(adj.hessian)
    keep = lam > rmn.PRIOR_PRECISION
    np.testing.assert_array_equal(adj.informed, keep)
    hk, jk = vec[:, keep].T @ adj.hessian @ vec[:, keep], vec[:, keep].T @ adj.score_outer @ vec[:, keep]
    import scipy.linalg

    gen = scipy.linalg.eigh(jk, hk, eigvals_only=True)
    np.testing.assert_allclose(adj.eigenvalues, gen, rtol=1e-8, atol=1e-10)
    assert adj.weight == pytest.approx(keep.sum() / gen.sum(), rel=1e-10)
    assert adj.num_clusters == len(np.unique(windows.ped_ids)) and 0 < adj.weight


def test_counting_every_window_twice_halves_the_weight(windows, map_fit):
    """The adjustment's purpose: a likelihood that counts the data twice gets half the power."""
    flags = rmn.MotionFlags()
    twice = MotionWindows(*(np.concatenate([a, a]) for a in windows))
    once = rmn.composite_adjustment(windows, map_fit, flags)
    double = rmn.composite_adjustment(twice, map_fit, flags)
    np.testing.assert_allclose(double.hessian, 2 * once.hessian, rtol=1e-10)
    if np.array_equal(double.informed, once.informed):
        assert double.weight == pytest.approx(once.weight / 2, rel=1e-8)
    else:  # doubling lifted a direction above the prior's curvature
        assert double.informed.sum() > once.informed.sum()


def test_adjustment_refuses_one_pedestrian(windows, map_fit):
    one = MotionWindows(*(a[windows.ped_ids == windows.ped_ids[0]] for a in windows))
    with pytest.raises(ValueError, match=">= 2 pedestrians"):
        rmn.composite_adjustment(one, map_fit, rmn.MotionFlags())


@pytest.fixture(scope="module")
def posterior(windows, map_fit):
    return rmn.fit_motion_nuts(windows, map_fit, key=jax.random.key(0), num_chains=2,
                               num_warmup=40, num_samples=30, max_tree_depth=5)


def test_nuts_posterior_tree(posterior):
    tree = posterior.tree
    post = tree["posterior"].to_dataset()
    assert set(post.data_vars) == {"phi", "sigma_d", "sigma_u", "sigma_r", "kappa", "pool"}
    assert post["phi"].dims == ("chain", "draw", "axis") and post["pool"].dims == ("chain", "draw")
    assert post.sizes["chain"] == 2 and post.sizes["draw"] == 30
    assert list(post["axis"].values) == ["along", "lateral"]
    for name in post.data_vars:
        assert np.all(np.isfinite(post[name].values)) and np.all(post[name].values > 0)
    assert np.all(post["phi"].values < 1)
    assert "diverging" in tree["sample_stats"].to_dataset()
    const = tree["constant_data"].to_dataset()
    assert const.attrs["weight"] == pytest.approx(posterior.adjustment.weight)
    assert tree.attrs["likelihood_scale"] == pytest.approx(posterior.adjustment.weight)
    # the chains moved: draws differ from each other and from the MAP start
    assert np.unique(post["sigma_r"].values[..., 0]).size > 10


def test_pedestrian_log_likelihood_is_untempered_and_loo_runs(posterior, windows):
    """Per pedestrian, the sum of its windows' composite terms at the draw, without the power."""
    import arviz_stats

    from crowdgp.models.motion_gp.prior import window_log_likelihood

    ll = posterior.tree["log_likelihood"]
    peds = np.unique(windows.ped_ids)
    assert ll["y"].dims == ("chain", "draw", "pedestrian") and list(ll["pedestrian"].values) == list(peds)
    assert ll.attrs["likelihood_scale"] == pytest.approx(posterior.adjustment.weight)
    params = jax.tree.map(lambda a: a[33], rmn.posterior_draws(posterior.tree))  # chain 1, draw 3
    data = tuple(jnp.asarray(a) for a in windows[:5])
    each = np.asarray(jax.vmap(lambda *w: window_log_likelihood(params, *w))(*data))
    first = windows.ped_ids == peds[0]
    assert float(ll["y"].isel(chain=1, draw=3, pedestrian=0)) == pytest.approx(float(each[first].sum()), rel=1e-10)
    loo = arviz_stats.loo(posterior.tree)
    assert loo.n_data_points == len(peds) and np.isfinite(loo.elpd)


def test_posterior_draws_are_evenly_spaced(posterior):
    draws = rmn.posterior_draws(posterior.tree, 7)
    assert draws.phi.shape == (7, 2) and draws.pool.shape == (7,) and draws.kappa_r.shape == (7, 2)
    flat = posterior.tree["posterior"]["sigma_r"].values.reshape(-1, 2)
    np.testing.assert_allclose(np.sqrt(np.asarray(draws.r)), flat[np.linspace(0, 59, 7).round().astype(int)])
    assert rmn.posterior_draws(posterior.tree).phi.shape == (60, 2)
    with pytest.raises(ValueError, match="num_draws"):
        rmn.posterior_draws(posterior.tree, 61)


@pytest.mark.parametrize(("samples", "draws", "want"), [(8, 0, 8), (8, 5, 5), (8, 50, 8), (100, 0, 60)])
def test_prediction_draws_are_bounded_by_samples_and_draws(posterior, samples, draws, want):
    cfg = Config(num_samples=samples, nuts_predict_draws=draws)
    assert rmn.prediction_draws(posterior.tree, cfg).phi.shape == (want, 2)


def test_motion_posterior_file_round_trip_and_bad_files(posterior, tmp_path):
    path = rmn.save_motion_posterior(tmp_path / "motion_posterior.nc", posterior.tree, Config(), "abc")
    back = rmn.load_motion_posterior(path)
    for name in ("phi", "sigma_d", "pool"):
        np.testing.assert_array_equal(back["posterior"][name].values, posterior.tree["posterior"][name].values)
    assert back.attrs["data_sha256"] == "abc" and back.attrs["kind"] == rmn.KIND
    broken = tmp_path / "broken.nc"
    broken.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ModelFileError, match="broken.nc"):
        rmn.load_motion_posterior(broken)
    with pytest.raises(ModelFileError, match="does not exist"):
        rmn.load_motion_posterior(tmp_path / "absent.nc")
    other = posterior.tree.copy()
    other.attrs["kind"] = "something else"
    other.to_netcdf(tmp_path / "other.nc", engine="h5netcdf")
    with pytest.raises(ModelFileError, match="not a crowdgp motion posterior"):
        rmn.load_motion_posterior(tmp_path / "other.nc")


def test_simulate_motion_draws_gives_each_block_its_draw():
    from crowdgp.inference.motion_gp.rollout import (
        motion_features,
        residual_features,
        simulate_motion,
        simulate_motion_draws,
    )
    from crowdgp.models.motion_gp.options import MotionGPOptions
    from test_residual import _crowd, _hist, _mp

    opts = MotionGPOptions(history_steps=6, velocity_window=2, gp_gain=0.0)
    crowd = _crowd(_hist())
    feats = residual_features(crowd, opts)
    mf = motion_features(crowd, opts, feats.current.shape[0])
    params = [_mp(phi=0.5 + 0.1 * k, q_d=0.3 + 0.2 * k, kappa=0.1 * k, pool=2.0 + k) for k in range(3)]
    draws = jax.tree.map(lambda *a: jnp.stack(a), *params)
    key = jax.random.PRNGKey(4)
    kw = {"horizon": 5, "opts": opts, "grid_size": 2, "window_px": 40.0}
    out = simulate_motion_draws(draws, None, feats, mf, key, num_samples=7, **kw)
    assert out.samples.shape == (7, 5, feats.current.shape[0], 2) and out.goals.shape[0] == 7
    for k in range(3):
        block = simulate_motion(params[k], None, feats, mf, jax.random.fold_in(key, k), num_samples=3, **kw)
        np.testing.assert_allclose(np.asarray(out.samples[3 * k : 3 * k + 3]),
                                   np.asarray(block.samples)[: 7 - 3 * k], rtol=1e-12, atol=1e-9)


def test_predictor_with_draws(posterior):
    from crowdgp.inference.motion_gp.prior_fit import MotionFit
    from crowdgp.inference.motion_gp.predictor import MotionGPPredictor
    from crowdgp.models.motion_gp.options import MotionGPOptions
    from test_residual import CFG, _crowd, _hist

    opts = MotionGPOptions(history_steps=6, gp_gain=0.0)
    draws = rmn.posterior_draws(posterior.tree, 4)
    map_params = jax.tree.map(lambda a: a[0], draws)
    pred = MotionGPPredictor(None, CFG, motion=MotionFit(map_params, 0.0, True, 1), opts=opts,
                             name="crowdgp_nuts", motion_draws=draws)
    p = pred.predict(_crowd(_hist()), 5, jax.random.PRNGKey(0))
    assert p.samples_px.shape == (CFG.num_samples, 5, 3, 2) and np.all(np.isfinite(p.samples_px))
    with pytest.raises(ValueError, match="motion_draws need opts.motion"):
        MotionGPPredictor(None, CFG, motion=None, opts=MotionGPOptions(motion=False),
                          motion_draws=draws)


@pytest.mark.slow
def test_curvature_adjustment_gives_the_sandwich_curvature(windows, map_fit):
    """The adjusted log-likelihood ``l_c(theta* + C (theta - theta*))`` curves like ``H J^-1 H`` on
    the informed directions (by automatic differentiation through :func:`curvature_map`), and
    counting every window twice leaves it unchanged (``2H (4J)^-1 2H``)."""
    flags = rmn.MotionFlags()
    adj = rmn.composite_adjustment(windows, map_fit, flags)
    at = rmn.curvature_map(adj, flags)

    def adjusted(u):
        params = at(rm.params_from_sites(_sites(u, *flags)))
        return jnp.sum(jax.vmap(lambda *w: rm.window_log_likelihood(params, *w))(*_args(windows)))

    got = -np.asarray(jax.hessian(adjusted)(jnp.asarray(adj.u)))
    lam, vec = np.linalg.eigh(adj.hessian)
    v = vec[:, adj.informed]
    want = v.T @ adj.hessian @ v @ np.linalg.solve(v.T @ adj.score_outer @ v, v.T @ adj.hessian @ v)
    np.testing.assert_allclose(v.T @ got @ v, want, rtol=1e-6, atol=1e-8 * np.abs(want).max())
    # at the MAP itself the map is the identity: same parameters, same likelihood
    np.testing.assert_allclose(float(adjusted(jnp.asarray(adj.u))), _total(adj.u, windows, flags), rtol=1e-12)
    twice = MotionWindows(*(np.concatenate([a, a]) for a in windows))
    double = rmn.composite_adjustment(twice, map_fit, flags)
    if np.array_equal(double.informed, adj.informed):
        c1, c2 = adj.transform, double.transform
        np.testing.assert_allclose(c2.T @ double.hessian @ c2, c1.T @ adj.hessian @ c1, rtol=1e-6,
                                   atol=1e-8 * np.abs(adj.hessian).max())


@pytest.mark.slow
@pytest.mark.parametrize("adjustment", ["curvature"])  # "none" differs only by w = 1 (~25 s more)
def test_curvature_adjusted_nuts_runs(windows, map_fit, adjustment):
    post = rmn.fit_motion_nuts(windows, map_fit, key=jax.random.key(1), num_chains=1, num_warmup=20,
                               num_samples=10, max_tree_depth=4, adjustment=adjustment)
    assert post.tree.attrs["adjustment"] == adjustment and post.tree.attrs["likelihood_scale"] == 1.0
    assert np.all(np.isfinite(post.tree["posterior"]["phi"].values))
    with pytest.raises(ValueError, match="adjustment must be one of"):
        rmn.fit_motion_nuts(windows, map_fit, key=jax.random.key(1), adjustment="sandwich")
