"""``mean_function="fixed"``: each GP's constant mean held at the count-weighted mean of its
training velocities, never moved by the optimiser."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from crowdgp.config import Config
from crowdgp.inference.map_fit import fit_map
from crowdgp.inference.mean_check import check_means
from crowdgp.models.features import GoalData, Pairs
from crowdgp.models.gp import Hyper, collapsed_noise, condition, data_mean, predict


def _goal_data(seed: int) -> GoalData:
    rng = np.random.default_rng(seed)
    pairs = []
    for mean in ((3.0, -8.0), (-6.0, 2.0)):
        ids = np.repeat(np.arange(6), 10)
        grids = rng.poisson(0.8, size=(len(ids), 16)).astype(np.float64)
        vel = np.asarray(mean) + grids[:, :2] @ np.array([[0.8, 0.0], [0.0, -0.5]]) \
            + rng.normal(scale=0.4, size=(len(ids), 2))
        pairs.append(Pairs(grids, vel, ids, np.arange(len(ids))))
    return GoalData(tuple(pairs), np.asarray([6, 6]))


@pytest.fixture(scope="module")
def fits():
    gd = _goal_data(3)
    return gd, fit_map(gd, Config(mean_function="fixed", map_restarts=0), threads=1), \
        fit_map(gd, Config(mean_function="constant", map_restarts=0), threads=1)


def test_the_optimiser_leaves_the_fixed_mean_untouched(fits):
    gd, fixed, fitted = fits
    expected = np.array([[p.velocities[:, a].mean() for a in range(2)] for p in gd.pairs])
    np.testing.assert_allclose(np.asarray(fixed.hyper.mean), expected, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(data_mean(fixed.data)), expected, rtol=1e-12)
    assert fixed.mean_function == "fixed"
    np.testing.assert_allclose(check_means(fixed, gd).z, 0.0, atol=1e-10)  # round-off only
    # the kernel is refitted around it: not the constant-mean fit's hyperparameters
    assert not np.allclose(fixed.hyper.sigma_f, fitted.hyper.sigma_f)


def test_a_prediction_far_from_every_training_grid_is_the_fixed_mean(fits):
    gd, fixed, _ = fits
    far = jnp.full((1, 16), 1e4)  # no training grid is near: the kernel vanishes
    for g in range(2):
        for a in range(2):
            hyper = Hyper(*(x[g, a] for x in fixed.hyper))
            data = type(fixed.data)(*(x[g, a] for x in fixed.data))
            post = condition(hyper, data.inputs, data.mean, collapsed_noise(hyper, data), data.mask, 1e-8)
            mu, _ = predict(post, far)
            assert float(mu[0]) == pytest.approx(gd.pairs[g].velocities[:, a].mean(), rel=1e-12)
