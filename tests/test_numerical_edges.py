"""Numerical edge cases: degenerate training data, bounds, tiny noise, float32.

The rule: the fit and the prediction stay finite, or fail with a clear message; no NaN reaches a
table. What happens now, measured here:

- a goal with no training pairs: ``DataError`` from ``pairs_by_goal`` naming destinations.txt;
- a goal with one pedestrian (down to a single pair): fitted, finite, hyperparameters at their
  bounds, and a ``CrowdGPWarning`` from ``train``;
- identical pairs, all-zero grids (nobody ever near), constant or 1e-9 px velocities: the MAP fit
  is finite and within bounds (sigma_f, sigma_n at 1e-3 or lengthscales at 1e3, as expected),
  conditioning and prediction finite with non-negative variance;
- a step larger than the bounds can model: ``DataError`` before fitting; a non-finite fit:
  ``CrowdGPError`` (``train`` checks).
"""

from __future__ import annotations

import csv
import gzip
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from crowdgp.analysis.evaluate import COLUMNS, read_predictions
from crowdgp.analysis.table import compute_table, table_from_file
from crowdgp.inference.crowd import observe_crowd
from crowdgp.inference.map_fit import fit_map
from crowdgp.inference.ours_predictor import OursPredictor
from crowdgp.inference.training import check_fit, check_goal_data, train
from crowdgp.models.features import GoalData, Pairs, pairs_by_goal, train_split
from crowdgp.models.gp import (
    Hyper,
    collapse,
    collapsed_noise,
    condition,
    log_marginal_collapsed,
    predict,
)
from scenes import write_scene

import crowdgp
from crowdgp.config import Config
from crowdgp.errors import CrowdGPError, CrowdGPWarning, DataError
from crowdgp.numerics import require_x64

M = 2  # 2 x 2 grids keep every fit small
CONFIG = Config(grid_size=M, window_px=40.0, map_restarts=0)

rng = np.random.default_rng(0)
#: one goal per degenerate case, fitted together (one compilation per prior)
CASES = {
    "one pair": (np.zeros((1, M * M)), np.array([[1.0, 2.0]])),
    "two identical pairs": (np.zeros((2, M * M)), np.array([[1.0, 2.0], [1.0, 2.0]])),
    "all-zero grids": (np.zeros((20, M * M)), rng.normal(size=(20, 2))),
    "constant velocity": (np.eye(M * M), np.ones((M * M, 2))),
    "standing still": (rng.integers(0, 3, size=(12, M * M)).astype(float), np.zeros((12, 2))),
    "tiny steps": (np.eye(M * M), 1e-9 * rng.normal(size=(M * M, 2))),
    "near-duplicate grids": (1e-9 * rng.normal(size=(6, M * M)), rng.normal(size=(6, 2))),
}


def goal_data(cases=CASES) -> GoalData:
    pairs = tuple(
        Pairs(x, v, np.zeros(len(x), np.int64), np.arange(len(x), dtype=np.int64))
        for x, v in cases.values()
    )
    return GoalData(pairs, np.ones(len(cases), np.int64))


@pytest.fixture(scope="module", params=["flat", "weak"])
def degenerate_fit(request):
    config = CONFIG.replace(prior=request.param)
    return fit_map(goal_data(), config), config


def test_degenerate_training_data_fits_finite_within_bounds(degenerate_fit):
    fit, config = degenerate_fit
    check_fit(fit)  # finite, positive scales
    h = fit.hyper
    for name, bounds in (("sigma_f", config.sigma_f_bounds), ("sigma_n", config.sigma_n_bounds),
                         ("lengthscale", config.lengthscale_bounds)):
        values = np.asarray(getattr(h, name))
        assert np.all(values >= bounds[0] * (1 - 1e-9)) and np.all(values <= bounds[1] * (1 + 1e-9)), name
    assert np.all(np.isfinite(fit.log_marginal)) and np.all(np.isfinite(fit.objective))


def test_type2_ml_runs_to_the_bounds_where_the_data_has_no_signal(degenerate_fit):
    """Flat prior: one pair or a constant velocity has no variance to explain, so the ML scales
    go to their lower bounds, or (constant velocity) the lengthscales to the upper bound."""
    fit, config = degenerate_fit
    if config.prior != "flat":
        pytest.skip("the weak prior keeps the scales off the bounds")
    names = list(CASES)
    lo_f, lo_n = config.sigma_f_bounds[0], config.sigma_n_bounds[0]
    for case in ("one pair", "two identical pairs"):
        g = names.index(case)
        np.testing.assert_allclose(np.asarray(fit.hyper.sigma_f[g]), lo_f, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(fit.hyper.sigma_n[g]), lo_n, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(fit.hyper.mean[g]), CASES[case][1][0], rtol=1e-6)
    g = names.index("constant velocity")
    np.testing.assert_allclose(np.asarray(fit.hyper.lengthscale[g]), config.lengthscale_bounds[1], rtol=1e-6)


def test_prediction_from_degenerate_fits_is_finite(degenerate_fit):
    """Condition every GP on its own training data and predict at new and at training grids."""
    fit, config = degenerate_fit
    x_star = np.vstack([np.zeros(M * M), np.eye(M * M), np.full(M * M, 7.0)])
    for g in range(fit.num_goals):
        for a in range(2):
            hyper = jax.tree.map(lambda t, g=g, a=a: t[g, a], fit.hyper)
            data = jax.tree.map(lambda t, g=g, a=a: t[g, a], fit.data)
            mean, var = _condition_predict(hyper, data, x_star, config.jitter)
            assert np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var >= 0)


@jax.jit
def _condition_predict(hyper, data, x_star, jitter):
    """Condition one GP on its collapsed data, predict the latent mean and variance at x_star."""
    post = condition(hyper, data.inputs, data.mean, collapsed_noise(hyper, data), data.mask, jitter)
    return predict(post, x_star)


@pytest.mark.parametrize("ell", [1e-2, 1e3])
@pytest.mark.parametrize("sigma_n", [1e-3, 1e3])
def test_hyperparameters_at_their_bounds_stay_finite(ell, sigma_n):
    """Every corner of the lengthscale x noise bounds, sigma_f at its top, 40 near-duplicate
    grids: the collapsed marginal likelihood is finite (or -inf, never NaN); prediction finite."""
    x = np.repeat(np.eye(M * M), 10, axis=0) + 1e-6 * rng.normal(size=(40, M * M))
    y = rng.normal(size=40)
    data = collapse(x, y)
    hyper = Hyper(jnp.asarray(1e3), jnp.full(M * M, ell), jnp.asarray(sigma_n), jnp.asarray(0.0))
    lm = float(log_marginal_collapsed(hyper, data, CONFIG.jitter))
    assert not np.isnan(lm) and lm < np.inf
    mean, var = _condition_predict(hyper, data, np.vstack([np.zeros(M * M), x[:3]]), CONFIG.jitter)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var >= 0)


def test_training_step_beyond_the_bounds_is_refused_before_fitting():
    cases = {"fine": CASES["all-zero grids"], "huge": (np.zeros((3, M * M)), np.array([[0.0, 0.0], [5e3, 0.0], [1.0, 1.0]]))}
    with pytest.warns(CrowdGPWarning), pytest.raises(DataError, match=r"goal 1: pedestrian 0 steps \[5000.0, 0.0\] px at frame 1, beyond the 1000 px/step"):
        check_goal_data(goal_data(cases), CONFIG)


def test_non_finite_fit_is_refused(degenerate_fit):
    fit, _ = degenerate_fit
    broken = fit._replace(hyper=fit.hyper._replace(sigma_n=fit.hyper.sigma_n.at[2, 1].set(jnp.nan)))
    with pytest.raises(CrowdGPError, match="goal 2, axis y gave sigma_n = nan"):
        check_fit(broken)


# --------------------------------------------------------------------------- scenes end to end


def _line(start, velocity, n=10):
    return np.asarray(start, float) + np.asarray(velocity, float) * np.arange(n)[:, None]


def test_goal_without_training_pedestrians_is_a_clear_error(tmp_path):
    """Everyone walks right (destination 0); nobody to destination 1: named, with the fix."""
    tracks = {p: _line([2.0, 2.0 + 3 * p], [0.4, 0.0]) for p in range(1, 5)}
    starts = {1: 0, 2: 0, 3: 0, 4: 60}
    scene = crowdgp.scene.read_scene(
        write_scene(tmp_path, tracks, starts, destinations=np.array([[40.0, 8.0], [-40.0, 8.0]]))
    )
    config = CONFIG.replace(num_train=3)
    with pytest.raises(DataError) as err:
        pairs_by_goal(scene, config, train_split(scene, 3).train_ids)
    msg = str(err.value)
    assert "destinations.txt" in msg and "goal 1 (row 2) has no training pairs" in msg and "num_train" in msg


def test_far_apart_walkers_one_per_goal_all_zero_grids(tmp_path):
    """Two goals with one pedestrian each, never within a grid of anyone: all-zero grids. The fit
    warns (one pedestrian per goal), is finite, and Algorithm 1 predicts finite samples."""
    tracks = {
        1: _line([2.0, 2.0], [0.4, 0.0], 12),      # right, to goal 0
        2: _line([30.0, 30.0], [-0.4, 0.0], 12),   # left, to goal 1, 28 m away
        3: _line([2.0, 60.0], [0.4, 0.0], 14),      # the test pedestrians
        4: _line([30.0, 90.0], [-0.4, 0.0], 14),
    }
    starts = {1: 0, 2: 0, 3: 72, 4: 72}
    scene = crowdgp.scene.read_scene(
        write_scene(tmp_path, tracks, starts, destinations=np.array([[60.0, 30.0], [-30.0, 30.0]]))
    )
    config = CONFIG.replace(num_train=2, num_samples=4)
    with pytest.warns(CrowdGPWarning, match="has 1 training pedestrian") as record:
        trained = train(scene, config)
    lone = sorted(str(w.message).split(" has ")[0] for w in record if issubclass(w.category, CrowdGPWarning))
    assert lone == ["goal 0", "goal 1"]  # one warning per goal resting on one track
    assert np.all(trained.goal_data.pairs[0].grids == 0) and np.all(trained.goal_data.pairs[1].grids == 0)
    check_fit(trained.fit)
    frame = int(scene.frames[np.flatnonzero(scene.present[:, 2])[5]])
    crowd = observe_crowd(scene, frame)
    predictor = OursPredictor(trained.fit, config)
    pred = predictor.predict(crowd, 3, jax.random.key(0))
    assert pred.samples_px.shape == (4, 3, crowd.num_agents, 2)
    assert np.all(np.isfinite(pred.samples_px)) and np.all(np.isfinite(pred.goal_posterior))
    np.testing.assert_allclose(pred.goal_posterior.sum(-1), 1.0, atol=1e-12)


# --------------------------------------------------------------------------- float64


def test_float32_is_refused_everywhere_it_matters():
    """With JAX in float32 the fit, training and the predictor refuse with the remedy named."""
    assert jax.config.jax_enable_x64  # the suite's setting (conftest)
    require_x64()
    jax.config.update("jax_enable_x64", False)
    try:
        for call in (require_x64, lambda: fit_map(goal_data(), CONFIG),
                     lambda: OursPredictor(None, CONFIG)):
            with pytest.raises(CrowdGPError, match=r"needs float64.*crowdgp.enable_x64\(\)"):
                call()
        with pytest.raises(CrowdGPError, match="needs float64"):
            train(None, CONFIG)  # refused before the scene is touched
    finally:
        crowdgp.enable_x64()
    assert jax.config.jax_enable_x64 and jnp.asarray(1.0).dtype == jnp.float64
    require_x64()


# --------------------------------------------------------------------------- no NaN in a table


def _rows(n=6, bad=None):
    rows = {
        "protocol": np.array(["full"] * n, dtype=object), "method": np.array(["cv"] * n, dtype=object),
        "units": np.array(["px"] * n, dtype=object), "horizon": np.full(n, 2, np.int64),
        "scenario": np.full(n, -1, np.int64), "robot_id": np.full(n, -1, np.int64),
        "agent_id": np.repeat(np.arange(n // 2), 2), "t0_frame": np.zeros(n, np.int64),
        "step": np.tile([1, 2], n // 2), "pred_x": np.arange(n, dtype=float), "pred_y": np.zeros(n),
        "true_x": np.arange(n, dtype=float) + 1.0, "true_y": np.zeros(n),
    }
    if bad is not None:
        rows[bad[0]][bad[1]] = bad[2]
    return rows


@pytest.mark.parametrize("bad", [("pred_x", 3, np.nan), ("true_y", 0, np.inf), ("pred_y", 5, -np.inf)])
def test_compute_table_refuses_non_finite_rows(bad):
    config = Config(bootstrap_samples=50)
    table = compute_table(_rows(), config)
    assert table and all(np.isfinite(r.value) for r in table)
    with pytest.raises(DataError, match=rf"non-finite prediction or truth.*{bad[0]}=.*\[1 such rows\]"):
        compute_table(_rows(bad=bad), config)


def test_table_from_file_names_the_line_of_a_nan(tmp_path):
    rows = _rows()
    path = tmp_path / "predictions.csv.gz"
    with gzip.open(path, "wt", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(COLUMNS)
        for i in range(len(rows["pred_x"])):
            values = [rows[c][i] for c in COLUMNS]
            if i == 4:
                values[COLUMNS.index("pred_x")] = "nan"
            writer.writerow(["" if c in ("scenario", "robot_id") else v for c, v in zip(COLUMNS, values)])
    assert np.isnan(read_predictions(path)["pred_x"][4])  # the reader passes it on ...
    with pytest.raises(DataError) as err:  # ... the table does not
        table_from_file(path, Config(bootstrap_samples=50))
    assert err.value.line == 6 and str(path) in str(err.value) and "agent_id=2" in str(err.value)


def test_warning_category_is_a_user_warning():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_goal_data(goal_data({"one": CASES["one pair"]}), CONFIG)
    assert [w.category for w in caught] == [CrowdGPWarning] and issubclass(CrowdGPWarning, UserWarning)
