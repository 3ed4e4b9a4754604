"""MAP vs full Bayes (inference/laplace_fit.py, analysis/compare.py): the Laplace approximation
against closed forms and NumPyro's own densities, the chain-rule and leave-future-out terms
against brute force, the comparison table against ArviZ's, and the command's smoke runs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from crowdgp.config import Config
from scenes import two_goal_data



CONFIG = Config(map_restarts=0)


@pytest.fixture(scope="module")
def fits():
    """ML, weak-prior MAP and its Laplace approximation of the synthetic data (no scene needed)."""
    from crowdgp.inference.laplace_fit import fit_laplace
    from crowdgp.inference.map_fit import fit_map

    gd = two_goal_data()
    ml = fit_map(gd, CONFIG)
    mp = fit_map(gd, CONFIG.replace(prior="weak"))
    lf = fit_laplace(gd, CONFIG.replace(prior="weak"), mp, key=jax.random.key(3), num_draws=300, num_prior_draws=20)
    return gd, ml, mp, lf


# --- the Laplace approximation --------------------------------------------------------------------

def test_laplace_of_a_gaussian_is_exact():
    from crowdgp.inference.laplace_fit import gaussian_draws, laplace

    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 4))
    precision = a @ a.T + 4 * np.eye(4)
    b = rng.normal(size=4)

    def potential(z, p, v):
        return 0.5 * z @ p @ z - v @ z

    q = laplace(potential, np.zeros(4), jnp.asarray(precision), jnp.asarray(b))
    np.testing.assert_allclose(q.mode, np.linalg.solve(precision, b), rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(q.cov, np.linalg.inv(precision), rtol=1e-9, atol=1e-12)
    assert q.clipped == 0 and q.grad_norm < 1e-6
    z, log_q = gaussian_draws(jax.random.key(1), q, 50)
    np.testing.assert_allclose(log_q, stats.multivariate_normal(q.mode, q.cov).logpdf(z), rtol=1e-10)


def test_laplace_of_the_gp_model_sits_at_a_mode_with_numpyros_density(fits):
    """The centre is a stationary point of NumPyro's potential energy (the unconstrained log
    density with its Jacobian), H^-1 is the inverse of a finite-difference Hessian, and each draw's
    ``lp`` is the negated potential."""
    from numpyro.infer.util import potential_energy

    from crowdgp.inference.laplace_fit import _gp_potential, _model, _unravel
    from crowdgp.inference.posterior_groups import goal_gps

    gd, _, _, lf = fits
    gp = goal_gps(gd)[1][0]
    args = (gp.data, gp.layout, gp.velocity)
    q = lf.gaussians[(1, 0)]
    assert q.grad_norm < 1e-3 and q.clipped == 0
    grad = jax.grad(_gp_potential("constant", CONFIG.jitter))
    eps = 1e-5
    fd = np.stack([(np.asarray(grad(jnp.asarray(q.mode + eps * e), *args))
                    - np.asarray(grad(jnp.asarray(q.mode - eps * e), *args))) / (2 * eps) for e in np.eye(len(q.mode))])
    np.testing.assert_allclose(np.linalg.inv(0.5 * (fd + fd.T)), q.cov, rtol=1e-4, atol=1e-7)
    child = lf.posterior["gp_1_x"]
    post = child["posterior"]
    from jax.flatten_util import ravel_pytree

    for d in (0, 7):
        params = {"sigma_f": jnp.log(post["sigma_f"].values[0, d]).reshape(1, 1),
                  "sigma_n": jnp.log(post["sigma_n"].values[0, d]).reshape(1, 1),
                  "lengthscale": jnp.log(post["lengthscale"].values[0, d]).reshape(1, 1, -1),
                  "mean": jnp.asarray(post["mean"].values[0, d]).reshape(1, 1)}
        z = ravel_pytree(params)[0]
        u = _unravel(z, 2, "constant")
        expected = -float(potential_energy(_model("constant", CONFIG.jitter), args, {}, u))
        assert child["sample_stats"]["lp"].values[0, d] == pytest.approx(expected, rel=1e-9)


def test_laplace_tree_has_every_group_and_arviz_reads_it(fits):
    import arviz_stats

    _, _, _, lf = fits
    tree = lf.posterior
    for group in ("posterior", "sample_stats", "log_likelihood", "log_prior", "prior", "observed_data"):
        assert group in tree.children, group
    for child in ("gp_0_x", "gp_1_y"):
        for group in ("posterior", "sample_stats", "log_likelihood", "posterior_predictive", "prior_predictive"):
            assert group in tree[child].children, (child, group)
    assert tree["posterior"]["lengthscale"].dims == ("chain", "draw", "goal", "axis", "cell")
    res = arviz_stats.loo_approximate_posterior(tree["gp_0_x"], tree["gp_0_x"]["sample_stats"]["lp"],
                                                tree["gp_0_x"]["sample_stats"]["log_q"], pointwise=True)
    assert np.isfinite(res.elpd) and res.elpd_i.shape == (6,)


def test_laplace_refuses_a_flat_prior_start(fits):
    from crowdgp.inference.laplace_fit import fit_laplace

    gd, ml, _, _ = fits
    with pytest.raises(ValueError, match="weak-prior"):
        fit_laplace(gd, CONFIG, ml, key=jax.random.key(0), num_draws=5)


# --- pointwise terms ------------------------------------------------------------------------------

def _fitted(fits):
    from crowdgp.analysis.compare import Fitted, point_draws, tree_draws

    gd, ml, mp, lf = fits
    return {"ml": Fitted("ml", "ml", ml, point_draws(ml), None, 0.0),
            "map": Fitted("map", "map", mp, point_draws(mp), None, 0.0),
            "laplace": Fitted("laplace", "laplace", mp, tree_draws(lf.posterior), lf.log_ratios, 0.0)}


def test_sequential_terms_sum_to_the_marginal_in_any_time_order(fits):
    from crowdgp.inference.map_fit import log_marginal
    from crowdgp.inference.posterior_groups import goal_gps, sequential_log_likelihood

    gd, ml, _, _ = fits
    gp = goal_gps(gd)[0][1]
    from crowdgp.analysis.compare import point_draws

    draw = point_draws(ml)[(0, 1)]
    total = float(np.asarray(log_marginal(ml.hyper, ml.data, CONFIG.jitter))[0, 1])
    for rank in (np.arange(6), np.array([3, 0, 5, 1, 4, 2])):
        terms = sequential_log_likelihood(draw, gp, rank, mean_function="constant", jitter=CONFIG.jitter)[0]
        assert terms.sum() == pytest.approx(total, rel=1e-9)
    # the pedestrian first in time is scored by its own marginal
    rank = np.array([3, 0, 5, 1, 4, 2])
    first = int(np.argmin(rank))
    terms = sequential_log_likelihood(draw, gp, rank, mean_function="constant", jitter=CONFIG.jitter)[0]
    from crowdgp.models.gp import Hyper, masked_cov

    h = Hyper(*(jnp.asarray(np.asarray(v)[0, 1]) for v in ml.hyper))
    p = gd.pairs[0]
    sel = p.ped_ids == gp.pedestrians[first]
    x = jnp.asarray(p.grids[sel])
    cov = masked_cov(h, x, jnp.full(int(sel.sum()), float(h.sigma_n) ** 2), jnp.ones(int(sel.sum()), bool),
                     CONFIG.jitter)
    expected = stats.multivariate_normal(np.full(int(sel.sum()), float(h.mean)), np.asarray(cov)).logpdf(p.velocities[sel, 1])
    assert terms[first] == pytest.approx(expected, rel=1e-9)


def _dense_log_density(draw, gd, g, a, keep):
    """``log N(y_S)`` of GP ``(g, a)``'s pairs of the pedestrians ``keep`` at one draw (dense)."""
    from crowdgp.models.gp import Hyper, masked_cov

    p = gd.pairs[g]
    sel = np.isin(p.ped_ids, list(keep))
    if not sel.any():
        return 0.0
    h = Hyper(*(jnp.asarray(np.asarray(draw[n]).reshape(np.shape(draw[n])[3:]))
                for n in ("sigma_f", "lengthscale", "sigma_n", "mean")))
    n = int(sel.sum())
    cov = np.asarray(masked_cov(h, jnp.asarray(p.grids[sel]), jnp.full(n, float(h.sigma_n) ** 2),
                                jnp.ones(n, bool), CONFIG.jitter))
    return stats.multivariate_normal(np.full(n, float(h.mean)), cov).logpdf(p.velocities[sel, a])


def test_lfo_weights_the_draws_by_the_whole_future(fits, monkeypatch):
    """With plain (unsmoothed) importance weights, leave-future-out equals a brute-force
    computation from dense joint densities: origin ``i``'s weights are
    ``p / q  /  p(y_>=i | y_<i, theta)`` with ``log p(y_>=i | y_<i) = log N(y_all) - log N(y_<i)``,
    and its score ``log p(y_i | y_<i) = log N(y_<=i) - log N(y_<i)`` averaged under them."""
    from scipy.special import logsumexp

    from crowdgp.analysis import compare
    from crowdgp.inference.posterior_groups import first_frames, goal_gps

    gd = fits[0]
    f = _fitted(fits)["laplace"]
    k = 30
    few = compare.Fitted("few", "laplace", f.model, {key: {n: v[:k] for n, v in d.items()} for key, d in f.draws.items()},
                         {key: w[:k] for key, w in f.weights.items()}, 0.0)
    monkeypatch.setattr(compare, "psis_log_weights",
                        lambda r: (r - logsumexp(r, axis=0, keepdims=True), np.full(r.shape[1], np.nan)))
    got = compare.lfo_terms(few, goal_gps(gd), gd, CONFIG, min_pedestrians=3)
    first = first_frames(gd)
    order = sorted(first, key=first.get)
    goal_of = {int(p): g for g, pairs in enumerate(gd.pairs) for p in np.unique(pairs.ped_ids)}
    base = sum(few.weights[key] for key in few.weights)
    for pid, value in zip(got.pedestrians, got.elpd_i):
        t = order.index(int(pid))
        past, upto = set(order[:t]), set(order[: t + 1])
        log_future = np.zeros(k)
        score = np.zeros(k)
        for s in range(k):
            for g in range(2):
                for a in range(2):
                    d = {n: v[s : s + 1] for n, v in few.draws[(g, a)].items()}
                    lp_past = _dense_log_density(d, gd, g, a, past)
                    log_future[s] += _dense_log_density(d, gd, g, a, set(first)) - lp_past
                    if g == goal_of[int(pid)]:
                        score[s] += _dense_log_density(d, gd, g, a, upto) - lp_past
        lw = base - log_future
        expected = logsumexp(lw + score) - logsumexp(lw)
        assert value == pytest.approx(expected, rel=1e-7), pid
    assert sorted(got.pedestrians, key=first.get) == order[3:]


def test_lfo_of_a_point_fit_is_its_chain_rule_terms(fits):
    from crowdgp.analysis.compare import lfo_terms, loo_terms
    from crowdgp.inference.posterior_groups import goal_gps

    gd = fits[0]
    f = _fitted(fits)["map"]
    gps = goal_gps(gd)
    lfo = lfo_terms(f, gps, gd, CONFIG, min_pedestrians=3)
    assert len(lfo.elpd_i) == 7 and lfo.draws == 1 and np.all(np.isnan(lfo.pareto_k))
    loo = loo_terms(f, gps, CONFIG)
    # the last pedestrian of each goal in time (5 and 9) has every other one of its goal before it:
    # leaving its future out is leaving it out
    for pid in (5, 9):
        got = lfo.elpd_i[list(lfo.pedestrians).index(pid)]
        assert got == pytest.approx(loo.elpd_i[list(loo.pedestrians).index(pid)], rel=1e-9)
    # and the others condition on fewer pedestrians than leave-one-out
    other = lfo.elpd_i[list(lfo.pedestrians).index(3)]
    assert other != pytest.approx(loo.elpd_i[list(loo.pedestrians).index(3)], rel=1e-6)
    with pytest.raises(ValueError, match="min_pedestrians"):
        lfo_terms(f, gps, gd, CONFIG, min_pedestrians=10)


def test_loo_terms_and_table_agree_with_arviz(fits):
    """For draw-based fits the PSIS-LOO terms are ``arviz_stats``' and the table's ``elpd_diff``
    and ``dse`` are ``arviz_stats.compare``'s."""
    import arviz_stats
    import xarray as xr

    from crowdgp.analysis.compare import Fitted, compare_rows, loo_terms
    from crowdgp.inference.posterior_groups import goal_gps

    gd, _, _, lf = fits
    gps = goal_gps(gd)
    lap = _fitted(fits)["laplace"]
    plain = Fitted("plain", "nuts", lap.model, lap.draws, None, 0.0)  # the same draws, unweighted
    t_plain, t_lap = loo_terms(plain, gps, CONFIG), loo_terms(lap, gps, CONFIG)
    ll = lf.posterior["log_likelihood"]
    tree = xr.DataTree.from_dict({"posterior": lf.posterior["posterior"].to_dataset(), "log_likelihood": ll.to_dataset()})
    ref = arviz_stats.loo(tree, pointwise=True)
    np.testing.assert_allclose(t_plain.elpd_i, np.asarray(ref.elpd_i), rtol=1e-8)
    ref_lap = arviz_stats.loo_approximate_posterior(tree, lf.posterior["sample_stats"]["lp"],
                                                    lf.posterior["sample_stats"]["log_q"], pointwise=True)
    np.testing.assert_allclose(t_lap.elpd_i, np.asarray(ref_lap.elpd_i), rtol=1e-8)
    shifted = tree.copy()
    shifted["log_likelihood"] = xr.DataTree(ll.to_dataset().assign(velocity=ll["velocity"] - 0.3 * np.arange(10)))
    t_shift = t_plain._replace(name="shifted", elpd_i=t_plain.elpd_i - 0.3 * np.arange(10))
    rows = compare_rows([t_plain, t_shift])
    cmp = arviz_stats.compare({"plain": tree, "shifted": shifted}, round_to="none")
    assert [r["fit"] for r in rows] == list(cmp.index)
    assert rows[1]["elpd_diff"] == pytest.approx(float(cmp["elpd_diff"].iloc[1]), rel=1e-6)
    assert rows[1]["dse"] == pytest.approx(float(cmp["dse"].iloc[1]), rel=1e-6)
    assert rows[1]["elpd"] == pytest.approx(float(cmp["elpd"].iloc[1]), rel=1e-9)
    assert rows[1]["se"] == pytest.approx(float(cmp["se"].iloc[1]), rel=1e-6)
    with pytest.raises(ValueError, match="one criterion"):
        compare_rows([t_plain, t_plain._replace(criterion="lfo")])


def test_loo_pit_of_a_point_is_phi_of_the_standardised_residual(fits):
    from scipy.special import ndtr

    from crowdgp.analysis.compare import loo_pit
    from crowdgp.inference.posterior_groups import goal_gps, standardised_residuals

    gd = fits[0]
    gps = goal_gps(gd)
    f = _fitted(fits)
    pits = loo_pit(f["map"], gps, CONFIG)
    z = standardised_residuals(f["map"].draws[(1, 1)], gps[1][1], mean_function="constant", jitter=CONFIG.jitter)
    np.testing.assert_allclose(pits["gp_1_y"], ndtr(z[0]), rtol=1e-12)
    sizes = {f"gp_{g}_{ax}": len(gd.pairs[g].velocities) for g in range(2) for ax in "xy"}
    for per_fit in (pits, loo_pit(f["laplace"], gps, CONFIG)):
        assert set(per_fit) == set(sizes)
        for name, u in per_fit.items():
            assert len(u) == sizes[name] and np.all((u >= 0) & (u <= 1))


def test_api_compare_ranks_point_and_posterior_fits(fits):
    from crowdgp import api
    from crowdgp.inference.posterior_groups import point_tree

    gd, ml, mp, lf = fits
    fit_ml = api.Fit(ml, point_tree(ml, gd, CONFIG), CONFIG, "ml", "ab" * 32, gd, 0.0)
    fit_lap = api.Fit(mp, lf.posterior, CONFIG.replace(prior="weak"), "laplace", "ab" * 32, gd, 0.0)
    rows = api.compare({"ml": fit_ml, "laplace": fit_lap})
    assert {r["fit"] for r in rows} == {"ml", "laplace"} and rows[0]["elpd_diff"] == 0.0
    by = {r["fit"]: r for r in rows}
    assert np.isnan(by["ml"]["max_pareto_k"]) and np.isfinite(by["laplace"]["max_pareto_k"])
    assert by["ml"]["elpd"] == pytest.approx(float(fit_ml.tree["log_likelihood"]["velocity"].sum()), rel=1e-9)
    lfo = api.compare({"ml": fit_ml, "laplace": fit_lap}, criterion="lfo", min_pedestrians=3)
    assert all(r["pedestrians"] == 7 for r in lfo)
    elpd, se = api.elpd_plugin(fit_ml)
    assert elpd == pytest.approx(by["ml"]["elpd"]) and se > 0
    with pytest.raises(ValueError, match="different scenes"):
        api.compare({"ml": fit_ml, "other": fit_lap._replace(data_hash="cd" * 32)})


# --- the command ----------------------------------------------------------------------------------

def test_cli_compare_refuses_a_folder_without_a_run(tmp_path, eth_dir, capsys):
    from crowdgp.cli import main

    rc = main(["compare", "--run", str(tmp_path), "--data", str(eth_dir), "--out", str(tmp_path / "o")])
    assert rc == 2 and "no run.json" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_cli_compare_quick_writes_every_output(tmp_path, eth_dir):
    import csv

    from crowdgp.cli import main

    out = tmp_path / "cmp"
    rc = main(["compare", "--quick", "--data", str(eth_dir), "--out", str(out), "--no-progress",
               "--set", "full_frame_stride=200", "--laplace-draws", "100", "--lfo-draws", "40", "--kfold", "2"])
    assert rc == 0
    for name in ("compare.md", "compare.csv", "heldout.csv", "loo_pit.png", "calibration.png", "run.json"):
        assert (out / name).stat().st_size > 0, name
    rows = list(csv.DictReader((out / "compare.csv").open()))
    assert {r["criterion"] for r in rows} == {"loo", "lfo", "kfold"}
    assert {r["fit"] for r in rows} == {"ours_untuned", "ours_map", "ours_laplace", "ours_nuts"}
    held = list(csv.DictReader((out / "heldout.csv").open()))
    assert {r["metric"] for r in held} == {"nll", "energy", "coverage_50", "coverage_90"}


def _samples(seed=0, preds=12, s=20, h=5):
    """A samples.nc-shaped dataset: two methods on the same predictions, the second's samples
    shifted away from the truth."""
    import xarray as xr

    rng = np.random.default_rng(seed)
    truth = np.cumsum(rng.normal(size=(preds, h, 2)), axis=1)
    a = truth[:, None] + rng.normal(scale=0.5, size=(preds, s, h, 2))
    b = a + 0.4
    agents = np.arange(preds) % 4
    ds = xr.Dataset({
        "samples_m": (("prediction", "sample", "step", "xy"), np.concatenate([a, b])),
        "truth_m": (("prediction", "step", "xy"), np.concatenate([truth, truth])),
        "truth_steps": ("prediction", np.full(2 * preds, h)),
        "protocol": ("prediction", np.array(["full"] * (2 * preds))),
        "method": ("prediction", np.array(["a"] * preds + ["b"] * preds)),
        "scenario": ("prediction", np.full(2 * preds, -1)),
        "robot_id": ("prediction", np.full(2 * preds, -1)),
        "agent_id": ("prediction", np.concatenate([agents, agents])),
        "t0_frame": ("prediction", np.concatenate([np.arange(preds), np.arange(preds)]) * 10),
    })
    return ds


def test_paired_heldout_differences_are_those_of_the_same_predictions():
    from crowdgp.analysis.compare import paired_heldout
    from crowdgp.analysis.samples import score_samples

    ds = _samples()
    config = Config(horizons=(1, 5), bootstrap_samples=200)
    rows = paired_heldout(ds, config, ["a", "b"], reference="a", metrics=("energy", "nll"))
    scores = score_samples(ds, (1, 5))
    for r in rows:
        assert r["predictions"] == 12
        v = scores.per_horizon[r["horizon"]][r["metric"]]
        assert r["mean"] == pytest.approx(float(v[:12].mean() if r["fit"] == "a" else v[12:].mean()))
        if r["fit"] == "b":
            assert r["diff"] == pytest.approx(float((v[12:] - v[:12]).mean()))
            assert r["low"] <= r["diff"] <= r["high"]
    flipped = paired_heldout(ds, config, ["a", "b"], reference="a", metrics=("energy",), contrasts=[("a", "b")])
    back = [r for r in flipped if r["reference"] == "b"]
    ahead = [r for r in flipped if r["fit"] == "b" and r["reference"] == "a"]
    assert len(back) == 2 and [r["diff"] for r in back] == pytest.approx([-r["diff"] for r in ahead])
    energy_b = [r for r in rows if r["fit"] == "b" and r["metric"] == "energy"]
    assert all(r["diff"] > 0 for r in energy_b)  # shifted samples score worse
    with pytest.raises(ValueError, match="no prediction"):
        paired_heldout(ds.assign(t0_frame=ds["t0_frame"] + np.r_[np.zeros(12), np.ones(12)].astype(int)),
                       config, ["a", "b"], reference="a")


def test_kfold_terms_of_a_point_fit_equal_refitting_and_dense_conditioning(fits):
    """Each held-out pedestrian is scored by the dense Gaussian conditional of its pairs given the
    other folds' pairs of its goal, under the hyperparameters refitted without its fold."""
    from crowdgp.analysis.compare import fold_of, kfold_terms, without
    from crowdgp.inference.map_fit import fit_map
    from crowdgp.models.gp import Hyper, masked_cov

    gd = fits[0]
    got = kfold_terms("ml", "ml", gd, CONFIG, folds=3)
    assign = fold_of(gd, 3)
    assert sorted(got.pedestrians) == list(range(10)) and set(assign.values()) == {0, 1, 2}
    for pid, value in zip(got.pedestrians, got.elpd_i):
        held = [p for p, f in assign.items() if f == assign[pid]]
        refit = fit_map(without(gd, held), CONFIG)
        g = 0 if pid < 6 else 1
        p = gd.pairs[g]
        tr, te = ~np.isin(p.ped_ids, held), p.ped_ids == pid
        expected = 0.0
        for a in range(2):
            h = Hyper(*(jnp.asarray(np.asarray(v)[g, a]) for v in refit.hyper))
            x = jnp.asarray(np.concatenate([p.grids[tr], p.grids[te]]))
            n, m = int(tr.sum()), int(te.sum())
            cov = np.asarray(masked_cov(h, x, jnp.full(n + m, float(h.sigma_n) ** 2), jnp.ones(n + m, bool),
                                        CONFIG.jitter))
            ytr, yte = p.velocities[tr, a] - float(h.mean), p.velocities[te, a] - float(h.mean)
            solve = np.linalg.solve(cov[:n, :n], np.concatenate([ytr[:, None], cov[:n, n:]], axis=1))
            mu, c = cov[n:, :n] @ solve[:, 0], cov[n:, n:] - cov[n:, :n] @ solve[:, 1:]
            expected += stats.multivariate_normal(mu, c).logpdf(yte)
        assert value == pytest.approx(expected, rel=1e-7), pid
    # held out means held out: the refit of a fold never saw its pedestrians
    assert all(pid not in np.unique(without(gd, [pid]).pairs[0 if pid < 6 else 1].ped_ids) for pid in range(10))


@pytest.mark.slow
def test_kfold_refits_posteriors_too(fits):
    from crowdgp.analysis.compare import compare_rows, kfold_terms, paired_elpd

    gd = fits[0]
    nuts = kfold_terms("nuts", "nuts", gd, CONFIG, folds=2, nuts=dict(num_chains=1, num_warmup=20, num_samples=20))
    lap = kfold_terms("laplace", "laplace", gd, CONFIG, folds=2, laplace_draws=30)
    for t in (nuts, lap):
        assert sorted(t.pedestrians) == list(range(10)) and np.all(np.isfinite(t.elpd_i))
    assert nuts.draws == 20 and lap.draws == 30
    d, se = paired_elpd(nuts, lap)
    rows = {r["fit"]: r for r in compare_rows([nuts, lap])}
    assert d == pytest.approx(rows["nuts"]["elpd"] - rows["laplace"]["elpd"]) and se > 0
