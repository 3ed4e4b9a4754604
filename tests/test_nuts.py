"""Full Bayes: NUTS recovery, ArviZ conversion, posterior file, full-Bayes prediction, reports."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr

from crowdgp.config import Config
from crowdgp.errors import ModelFileError
from crowdgp.inference.map_fit import InteractionFit, collapse_goal_data
from crowdgp.inference.nuts_fit import SITES, fit_nuts, hyper_draws, median_fit
from crowdgp.models.features import GoalData, Pairs
from crowdgp.models.gp import Hyper
from crowdgp.models.kernels import se_ard_matrix

TRUE = {"sigma_f": 3.0, "lengthscale": np.array([1.0, 3.0]), "sigma_n": 1.5, "mean": np.array([5.0, -2.0])}


def synthetic_goal_data(seed: int = 1, n: int = 300) -> GoalData:
    """One goal, 2 grid cells with counts 0..4 (25 distinct grids), velocities drawn from the model."""
    rng = np.random.default_rng(seed)
    grid = np.array([[i, j] for i in range(5) for j in range(5)], float)
    idx = rng.integers(0, len(grid), n)
    k = np.asarray(se_ard_matrix(grid, grid, TRUE["sigma_f"], TRUE["lengthscale"])) + 1e-9 * np.eye(len(grid))
    f = np.linalg.cholesky(k) @ rng.normal(size=(len(grid), 2)) + TRUE["mean"]
    v = f[idx] + TRUE["sigma_n"] * rng.normal(size=(n, 2))
    return GoalData((Pairs(grid[idx], v, np.zeros(n, np.int64), np.arange(n)),), np.array([3]))


@pytest.fixture(scope="module")
def synthetic():
    gd = synthetic_goal_data()
    nf = fit_nuts(gd, Config(), key=jax.random.key(0), num_chains=1, num_warmup=300, num_samples=300)
    return gd, nf


def test_nuts_recovers_known_hyperparameters(synthetic):
    import arviz_stats

    _, nf = synthetic
    post = nf.posterior["posterior"].to_dataset()
    lo = post.quantile(0.005, dim=("chain", "draw"))
    hi = post.quantile(0.995, dim=("chain", "draw"))
    for a, axis in enumerate(("x", "y")):
        truths = {"sigma_f": TRUE["sigma_f"], "sigma_n": TRUE["sigma_n"], "mean": TRUE["mean"][a]}
        for name, value in truths.items():
            assert float(lo[name].sel(goal=0, axis=axis)) < value < float(hi[name].sel(goal=0, axis=axis)), (name, axis)
        for c in range(2):
            ls_lo = float(lo["lengthscale"].sel(goal=0, axis=axis, cell=c))
            ls_hi = float(hi["lengthscale"].sel(goal=0, axis=axis, cell=c))
            assert ls_lo < TRUE["lengthscale"][c] < ls_hi, ("lengthscale", axis, c)
    # sigma_n is pinned by 300 pairs on 25 grids: the 99% interval is narrow around the truth
    width = hi["sigma_n"] - lo["sigma_n"]
    assert float(width.max()) < 0.6
    # the summary of arviz-stats runs on the result and sees finite diagnostics
    summ = arviz_stats.summary(post, fmt="xarray", round_to="none")
    assert np.all(np.isfinite(summ["sigma_n"].sel(summary="ess_bulk").values))


@pytest.mark.slow
def test_draws_do_not_depend_on_worker_processes():
    """Each GP's sampler runs on its own key (fold_in of the GP's index): in this process or in
    two workers, the same draws bit for bit (two GPs here, one per axis)."""
    gd = synthetic_goal_data(seed=3, n=80)
    kw = dict(key=jax.random.key(5), num_chains=1, num_warmup=30, num_samples=20)
    one = fit_nuts(gd, Config(), workers=1, **kw).posterior["posterior"].to_dataset()
    two = fit_nuts(gd, Config(), workers=2, **kw).posterior["posterior"].to_dataset()
    for name in one.data_vars:
        assert np.array_equal(one[name].values, two[name].values), name


def test_arviz_conversion_has_named_dims_and_coords(synthetic):
    gd, nf = synthetic
    tree = nf.posterior
    post = tree["posterior"]
    assert set(SITES) <= set(post.data_vars)
    for name in ("sigma_f", "sigma_n", "mean"):
        assert post[name].dims == ("chain", "draw", "goal", "axis")
    assert post["lengthscale"].dims == ("chain", "draw", "goal", "axis", "cell")
    assert list(post["axis"].values) == ["x", "y"]
    assert list(post["goal"].values) == [0]
    assert list(post["cell"].values) == [0, 1]
    assert post.sizes["chain"] == 1 and post.sizes["draw"] == 300
    stats = tree["sample_stats"]
    for name in ("diverging", "energy", "tree_depth", "step_size", "acceptance_rate", "lp"):
        assert stats[name].dims == ("chain", "draw", "goal", "axis"), name
    cd = tree["constant_data"]
    assert cd["train_inputs"].dims == ("goal", "axis", "distinct", "cell")
    assert int(cd["train_mask"].sum()) == 2 * 25
    # hyper_draws flattens chain-major; K = chains x draws, and thinning keeps the first and last
    h = hyper_draws(tree)
    assert h.sigma_f.shape == (300, 1, 2) and h.lengthscale.shape == (300, 1, 2, 2)
    np.testing.assert_array_equal(np.asarray(h.sigma_n[17]), post["sigma_n"].values[0, 17])
    thin = hyper_draws(tree, 7)
    assert thin.mean.shape == (7, 1, 2)
    np.testing.assert_array_equal(np.asarray(thin.mean[-1]), post["mean"].values[0, -1])
    with pytest.raises(ValueError, match="num_draws"):
        hyper_draws(tree, 301)
    # the median fit carries the training data exactly
    np.testing.assert_array_equal(np.asarray(nf.fit.data.mean), np.asarray(collapse_goal_data(gd).mean))


def test_posterior_file_round_trip(synthetic, tmp_path):
    import arviz

    from crowdgp.inference.posterior_file import load_posterior, save_posterior

    _, nf = synthetic
    config = Config(prior="weak")
    path = save_posterior(tmp_path / "posterior.nc", nf.posterior, config, "ab" * 32, np.array([[10.0, 20.0]]))
    loaded = load_posterior(path)
    assert loaded.config == config and loaded.data_hash == "ab" * 32
    np.testing.assert_array_equal(loaded.destinations_px, [[10.0, 20.0]])
    for name in SITES:
        np.testing.assert_array_equal(loaded.tree["posterior"][name].values, nf.posterior["posterior"][name].values)
    for a, b in zip(loaded.hyper_draws(), hyper_draws(nf.posterior)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(loaded.fit.data, nf.fit.data):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_allclose(np.asarray(loaded.fit.hyper.sigma_n), np.asarray(nf.fit.hyper.sigma_n))
    # plain ArviZ opens it too
    dt = arviz.from_netcdf(path)
    assert set(dt.children) >= {"posterior", "sample_stats", "constant_data"}
    dt.close()
    # a damaged file is a clear error, never a silent wrong posterior
    bad = tmp_path / "bad.nc"
    bad.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ModelFileError):
        load_posterior(bad)
    with pytest.raises(ModelFileError, match="does not exist"):
        load_posterior(tmp_path / "missing.nc")


def test_prior_check_shapes_and_figure(synthetic, tmp_path):
    from crowdgp.analysis.prior_check import plot_prior_check, prior_predictive

    from crowdgp.inference.map_fit import goal_pairs

    gd, _ = synthetic
    data, layout, velocity = goal_pairs(gd)
    check = prior_predictive(data, layout, velocity, jax.random.key(3), num_samples=50)
    assert check.simulated.shape == (50, 1, 2, 300)
    assert np.all(np.isfinite(check.simulated))
    assert np.all((check.beyond >= 0) & (check.beyond <= 1))
    # the weak priors are wider than these data: their predictive spread exceeds the observed one
    assert check.simulated.std() > np.asarray(velocity).std()
    assert plot_prior_check(check, tmp_path / "prior.png").stat().st_size > 0


def _one_draw_tree(hyper: Hyper, fit: InteractionFit) -> xr.DataTree:
    """A posterior with one chain and one draw at ``hyper`` (batch ``(G, 2)``)."""
    from crowdgp.inference.posterior_groups import train_dataset

    g_n, _, m2 = hyper.lengthscale.shape
    coords = {"chain": [0], "draw": [0], "goal": np.arange(g_n), "axis": ["x", "y"], "cell": np.arange(m2)}
    d4 = ("chain", "draw", "goal", "axis")
    post = xr.Dataset(
        {
            "sigma_f": (d4, np.asarray(hyper.sigma_f)[None, None]),
            "sigma_n": (d4, np.asarray(hyper.sigma_n)[None, None]),
            "mean": (d4, np.asarray(hyper.mean)[None, None]),
            "lengthscale": (d4 + ("cell",), np.asarray(hyper.lengthscale)[None, None]),
        },
        coords=coords,
    )
    stats = xr.Dataset({"diverging": (d4, np.zeros((1, 1, g_n, 2), bool))}, coords={k: coords[k] for k in d4})
    return xr.DataTree.from_dict({"posterior": post, "sample_stats": stats, "constant_data": train_dataset(fit.data)})


@pytest.fixture(scope="module")
def eth_point_fit(eth_scene):
    """An InteractionFit on ETH's collapsed training data at a hand-set point (no optimiser needed)."""
    from crowdgp.models.features import pairs_by_goal, train_split

    config = Config()
    split = train_split(eth_scene, config.num_train)
    gd = pairs_by_goal(eth_scene, config, split.train_ids)
    data = collapse_goal_data(gd)
    g_n, m2 = eth_scene.num_goals, config.num_cells
    rng = np.random.default_rng(0)
    hyper = Hyper(
        sigma_f=jnp.asarray(rng.uniform(2, 5, (g_n, 2))),
        lengthscale=jnp.asarray(rng.uniform(0.5, 10, (g_n, 2, m2))),
        sigma_n=jnp.asarray(rng.uniform(1, 3, (g_n, 2))),
        mean=jnp.asarray(rng.uniform(-5, 5, (g_n, 2))),
    )
    z = np.zeros((g_n, 2))
    fit = InteractionFit(hyper, data, z, z, z.astype(bool), np.asarray(gd.num_peds), np.zeros(g_n, np.int64),
                         np.zeros(g_n, np.int64), "constant", "flat")
    return split, fit


@pytest.mark.parametrize("conditioning", ["own", "own+train"])
def test_one_draw_posterior_predicts_like_map(eth_scene, eth_point_fit, conditioning):
    from crowdgp.inference.crowd import observe_crowd
    from crowdgp.inference.ours_predictor import OursPredictor, build_ours_nuts
    from crowdgp.inference.predictors import REGISTRY

    split, fit = eth_point_fit
    config = Config(num_samples=8, conditioning=conditioning)
    assert REGISTRY["ours_nuts"].factory is build_ours_nuts
    nuts = build_ours_nuts(eth_scene, split, config, posterior=_one_draw_tree(fit.hyper, fit))
    assert nuts.name == "ours_nuts" and nuts.hyper.sigma_f.shape == (1,) + fit.hyper.sigma_f.shape
    map_pred = OursPredictor(fit, config)
    crowd = observe_crowd(eth_scene, int(eth_scene.frames[len(eth_scene.frames) // 2]))
    key = jax.random.key(5)
    a = nuts.predict(crowd, 3, key)
    b = map_pred.predict(crowd, 3, key)
    np.testing.assert_array_equal(a.samples_px, b.samples_px)
    np.testing.assert_array_equal(a.goal_posterior, b.goal_posterior)


def test_each_sample_uses_its_own_draw(eth_scene, eth_point_fit):
    """K = 2 draws that differ only in sigma_n: odd samples (draw 1, 20x noise) spread far wider."""
    from crowdgp.inference.crowd import observe_crowd
    from crowdgp.inference.ours_predictor import OursPredictor

    _, fit = eth_point_fit
    config = Config(num_samples=40)
    draws = jax.tree.map(lambda x: jnp.stack([x, x]), fit.hyper)
    draws = draws._replace(sigma_n=draws.sigma_n.at[1].multiply(20.0))
    crowd = observe_crowd(eth_scene, int(eth_scene.frames[len(eth_scene.frames) // 2]))
    pred = OursPredictor(fit, config, hyper_draws=draws, name="ours_nuts").predict(crowd, 1, jax.random.key(0))
    step = pred.samples_px[:, 0] - crowd.current_px[None]  # (S, N, 2)
    spread_even = np.std(step[0::2], axis=0).mean()
    spread_odd = np.std(step[1::2], axis=0).mean()
    assert spread_odd > 5 * spread_even


def test_fit_inference_nuts_cli_smoke_and_report(eth_dir, tmp_path, capsys):
    """``crowdgp fit --inference nuts`` with tiny counts: the posterior file loads back, the
    diagnostics report renders and says, in words, what 30 draws of one chain cannot show."""
    from crowdgp.cli import main
    from crowdgp.inference.posterior_file import load_posterior

    out = tmp_path / "posterior.nc"
    rc = main(["fit", "--inference", "nuts", "--data", str(eth_dir), "--out", str(out), "--reports",
               str(tmp_path), "--quick", "--chains", "1", "--warmup", "20", "--draws", "30", "--no-progress",
               "--jobs", "1"])  # worker processes: test_draws_do_not_depend_on_worker_processes
    printed = capsys.readouterr().out
    assert rc == 0 and "posterior written to" in printed and "WARNING" in printed
    loaded = load_posterior(out)
    post = loaded.tree["posterior"]
    assert post.sizes["goal"] == 4 and post.sizes["cell"] == 16 and post.sizes["chain"] == 1
    assert post.sizes["draw"] == 30 and loaded.config.nuts_draws == 30
    assert np.all(np.isfinite(post["sigma_n"].values)) and np.all(post["sigma_n"].values > 0)
    assert float(loaded.tree.attrs["wall_seconds"]) > 0
    text = (tmp_path / "diagnostics" / "diagnostics.md").read_text()
    assert "| parameter |" in text and "r_hat" in text and "WARNING" in text
    assert "ess bulk is below 400" in text and "only one chain" in text
    for name in ("trace_scalars.png", "trace_sigma_n.png", "prior_check.png", "loo.md", "psense.md", "ppc.md",
                 "run.json"):
        f = tmp_path / "diagnostics" / name
        assert f.is_file() and f.stat().st_size > 0, name
    # PSIS-LOO over the 50 training pedestrians, every GP's tree too (8 + 1 rows)
    rows = (tmp_path / "diagnostics" / "loo.csv").read_text().splitlines()
    assert len(rows) == 1 + 9 and rows[1].startswith("all GPs,") and rows[1].split(",")[4] == "50"
    assert set(loaded.tree.children) >= {"log_likelihood", "log_prior", "prior", "observed_data", "gp_3_y"}
    # the median fit is usable as a MAP-shaped model
    assert median_fit(loaded.tree).hyper.lengthscale.shape == (4, 2, 16)


def test_posterior_keeps_each_gps_sampling_time_and_the_benchmark_reads_it(synthetic, tmp_path):
    """``gp_seconds`` (goal, axis) survives the posterior file; the benchmark's full-run summary
    turns it into effective samples per second per GP."""
    from crowdgp.analysis.benchmark_nuts import full_run_summary
    from crowdgp.inference.posterior_file import load_posterior, save_posterior

    _, nf = synthetic
    path = save_posterior(tmp_path / "p.nc", nf.posterior, Config(), "ab" * 32)
    tree = load_posterior(path).tree
    np.testing.assert_allclose(np.asarray(tree.attrs["gp_seconds"]), np.ravel(nf.seconds))
    summary = full_run_summary(tree)
    assert [(r["goal"], r["axis"]) for r in summary["per_gp"]] == [(0, "x"), (0, "y")]
    for r, seconds in zip(summary["per_gp"], np.ravel(nf.seconds)):
        assert r["seconds"] == seconds > 0 and r["min_ess_bulk"] > 0
        assert r["ess_per_s"] == pytest.approx(r["min_ess_bulk"] / seconds)
    assert summary["min_ess_bulk"] == pytest.approx(min(r["min_ess_bulk"] for r in summary["per_gp"]))


def test_per_gp_markdown_lists_every_gp(synthetic, tmp_path):
    from crowdgp.analysis.benchmark_nuts import full_run_summary, per_gp_markdown
    from crowdgp.inference.posterior_file import load_posterior, save_posterior

    _, nf = synthetic
    tree = load_posterior(save_posterior(tmp_path / "p.nc", nf.posterior, Config(), "ab" * 32)).tree
    summary = full_run_summary(tree)
    md = per_gp_markdown(summary, source="test")
    rows = [line for line in md.splitlines() if line.startswith("| 0 |")]
    assert [r.split("|")[2].strip() for r in rows] == ["x", "y"]
    for row, r in zip(rows, summary["per_gp"]):
        assert f"| {r['ess_per_s']:.1f} |" in row
