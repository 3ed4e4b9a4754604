"""The NUTS posterior as complete ArviZ DataTrees: a child tree per GP (one sampler each), the
stacked per-pedestrian log-likelihood at the root, and ArviZ's workflow calls running on them."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from crowdgp.config import Config
from crowdgp.inference.nuts_fit import fit_nuts
from scenes import two_goal_data

GROUPS = ("posterior", "sample_stats", "log_likelihood", "log_prior", "prior", "prior_predictive",
          "posterior_predictive", "observed_data")



@pytest.fixture(scope="module")
def tree():
    fit = fit_nuts(two_goal_data(), Config(), key=jax.random.key(2), num_chains=2, num_warmup=80, num_samples=50,
                   trim=False, num_prior_draws=30)
    return fit.posterior


def test_every_gp_is_a_complete_child_tree(tree):
    for g in range(2):
        for axis in ("x", "y"):
            child = tree[f"gp_{g}_{axis}"]
            assert set(GROUPS) <= set(child.children), (g, axis)
            assert child["posterior"]["sigma_f"].dims == ("chain", "draw")
            assert child["posterior"]["lengthscale"].dims == ("chain", "draw", "cell")
            assert child["sample_stats"]["energy"].dims == ("chain", "draw")
            n = len(child["observed_data"]["velocity"])
            assert child["posterior_predictive"]["velocity"].shape == (2, 50, n)
            assert child["prior_predictive"]["velocity"].shape == (1, 30, n)
            assert child["prior"]["sigma_n"].shape == (1, 30)
            assert child["log_likelihood"]["velocity"].dims == ("chain", "draw", "pedestrian")
    assert list(tree["gp_1_y"]["log_likelihood"]["pedestrian"].values) == [6, 7, 8, 9]
    assert set(tree["gp_0_x"]["log_prior"].data_vars) == {"sigma_f", "sigma_n", "lengthscale", "mean"}


def test_root_log_likelihood_stacks_the_pedestrians(tree):
    from crowdgp.inference.map_fit import goal_pairs
    from crowdgp.models.gp import Hyper
    from crowdgp.models.gp_pointwise import collapsed_group_terms, group_rows

    ll = tree["log_likelihood"]["velocity"]
    assert ll.dims == ("chain", "draw", "pedestrian") and list(ll["pedestrian"].values) == list(range(10))
    for g, peds in ((0, range(6)), (1, range(6, 10))):
        both = sum(tree[f"gp_{g}_{a}"]["log_likelihood"]["velocity"] for a in ("x", "y"))
        np.testing.assert_array_equal(ll.sel(pedestrian=list(peds)).values, both.values)
    # one draw recomputed from the posterior and the data (goal 1, axis x, chain 1, draw 7)
    data, layout, velocity = goal_pairs(two_goal_data())
    post = tree["gp_1_x"]["posterior"].isel(chain=1, draw=7)
    hyper = Hyper(*(jnp.asarray(post[k].values) for k in ("sigma_f", "lengthscale", "sigma_n", "mean")))
    one = lambda a: a[1, 0]  # noqa: E731
    terms, _ = collapsed_group_terms(hyper, jax.tree.map(one, data), jax.tree.map(one, layout), velocity[1, 0],
                                     group_rows(np.asarray(layout.group[1, 0]), 4), Config().jitter)
    np.testing.assert_allclose(tree["gp_1_x"]["log_likelihood"]["velocity"].isel(chain=1, draw=7).values,
                               np.asarray(terms), rtol=1e-12)
    # the replicated velocities are draws, not the data
    obs = tree["gp_0_y"]["observed_data"]["velocity"].values
    rep = tree["gp_0_y"]["posterior_predictive"]["velocity"].values
    assert not np.any(np.isclose(rep, obs[None, None], rtol=0, atol=1e-6))
    np.testing.assert_array_equal(tree["observed_data"]["velocity"].sel(axis="y").values[: len(obs)], obs)


def _shifted(tree, shift: float):
    """The same posterior draws scored by a worse model (every GP's mean moved by ``shift``)."""
    import xarray as xr

    from crowdgp.inference.map_fit import goal_pairs
    from crowdgp.inference.posterior_groups import gp_data
    from crowdgp.inference.posterior_groups import pointwise_log_likelihood

    gd = two_goal_data()
    data, layout, velocity = goal_pairs(gd)
    lls = []
    for g in range(2):
        total = 0.0
        for a, axis in enumerate(("x", "y")):
            post = tree[f"gp_{g}_{axis}"]["posterior"]
            draws = {k: post[k].values.reshape((-1, 1, 1) + post[k].shape[2:]) for k in post.data_vars}
            draws["mean"] = draws["mean"] + shift
            gp = gp_data(data, layout, velocity, np.unique(gd.pairs[g].ped_ids), g, a, trim=False)
            total = total + pointwise_log_likelihood(draws, gp, mean_function="constant", jitter=Config().jitter)[0]
        lls.append(total.reshape(2, 50, -1))
    out = tree.copy()
    out["log_likelihood"] = xr.DataTree(xr.Dataset(
        {"velocity": (("chain", "draw", "pedestrian"), np.concatenate(lls, axis=-1))},
        coords={"pedestrian": np.arange(10)}))
    return out


def test_arviz_workflow_calls_run_without_workarounds(tree):
    import arviz as az
    import arviz_stats as azs

    loo = azs.loo(tree)
    assert loo.n_data_points == 10 and np.isfinite(loo.elpd) and np.isfinite(loo.se)
    child = tree["gp_0_x"]
    assert azs.loo(child).n_data_points == 6
    cmp = azs.compare({"fitted": tree, "mean off by 3 px/step": _shifted(tree, 3.0)})
    assert list(cmp.index) == ["fitted", "mean off by 3 px/step"] and np.all(np.isfinite(cmp["elpd"]))
    assert -float(cmp["elpd_diff"].iloc[1]) > float(cmp["dse"].iloc[1]) > 0
    assert np.all(np.isfinite(azs.rhat(child)["sigma_f"].values))
    assert np.all(np.isfinite(azs.ess(child)["lengthscale"].values))
    summary = azs.psense_summary(tree)
    assert len(summary) > 0
    az.plot_energy(child)
    az.plot_prior_posterior(child, var_names=["sigma_n"])


def test_posterior_file_keeps_every_group(tree, tmp_path):
    from crowdgp.inference.posterior_file import load_posterior, save_posterior

    path = save_posterior(tmp_path / "posterior.nc", tree, Config(), "cd" * 32)
    back = load_posterior(path).tree
    for name in ("log_likelihood", "log_prior", "prior", "observed_data", "constant_data"):
        assert name in back.children, name
        for var in tree[name].data_vars:
            np.testing.assert_array_equal(back[name][var].values, tree[name][var].values)
    for g in range(2):
        for axis in ("x", "y"):
            child, orig = back[f"gp_{g}_{axis}"], tree[f"gp_{g}_{axis}"]
            assert set(child.children) == set(orig.children)
            for group in GROUPS:
                for var in orig[group].data_vars:
                    np.testing.assert_array_equal(child[group][var].values, orig[group][var].values)


def test_posterior_predictive_checks_read_the_trees(tree):
    from crowdgp.analysis.loo_report import PPC_STATS, ppc_rows

    rows = ppc_rows(tree)
    assert [(r["goal"], r["statistic"]) for r in rows] == [(g, s) for g in (0, 1) for s in PPC_STATS]
    vx = tree["gp_1_x"]["observed_data"]["velocity"].values
    vy = tree["gp_1_y"]["observed_data"]["velocity"].values
    first = next(r for r in rows if r["goal"] == 1 and r["statistic"] == "mean speed")
    assert first["observed"] == np.hypot(vx, vy).mean() and first["pairs"] == len(vx)
    for r in rows:
        assert 0.0 <= r["p_value"] <= 1.0 and r["replicated_5"] <= r["replicated_median"] <= r["replicated_95"]


def test_api_compare_ranks_posterior_and_point_fits(tree):
    from crowdgp import api
    from crowdgp.inference.map_fit import fit_map

    nuts = api.Fit(None, tree, Config(), "nuts", "ab" * 32, two_goal_data(), 0.0)
    point = fit_map(two_goal_data(), Config(map_restarts=0))
    ml = api.Fit(point, api.point_tree(point, two_goal_data(), Config()), Config(), "ml", "ab" * 32, two_goal_data(), 0.0)
    assert ml.tree["log_likelihood"]["velocity"].shape == (1, 1, 10)
    elpd, se = api.elpd_plugin(ml)
    assert np.isfinite(elpd) and se > 0
    rows = {r["fit"]: r for r in api.compare({"ml": ml, "nuts": nuts})}
    import arviz_stats

    assert rows["nuts"]["elpd"] == pytest.approx(float(arviz_stats.loo(tree).elpd), rel=1e-9)
    assert rows["ml"]["elpd"] == pytest.approx(elpd, rel=1e-12) and np.isnan(rows["ml"]["p"])
    with pytest.raises(ValueError, match="PSIS-LOO"):
        api.elpd_plugin(nuts)
