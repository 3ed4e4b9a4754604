"""Metrics: ADE/FDE against trajnetplusplustools, hand-made collision cases, bootstrap intervals."""

from __future__ import annotations

import numpy as np
import pytest
from crowdgp.analysis.metrics import (
    ade,
    bootstrap_ci,
    collision_flags,
    collision_rate,
    displacement_errors,
    fde,
    hierarchical_mean,
    paired_bootstrap_ci,
)


def _rows(path):
    from trajnetplusplustools.data import TrackRow

    return [
        TrackRow(frame=k, pedestrian=0, x=float(x), y=float(y)) for k, (x, y) in enumerate(path)
    ]


@pytest.mark.parametrize("horizon", [1, 2, 5, 12])
def test_ade_fde_agree_with_trajnetplusplus(horizon):
    metrics = pytest.importorskip("trajnetplusplustools.metrics")
    rng = np.random.default_rng(horizon)
    for _ in range(5):
        truth = np.cumsum(rng.normal(0, 3, (horizon, 2)), axis=0)
        pred = truth + rng.normal(0, 2, (horizon, 2))
        ref_ade = metrics.average_l2(_rows(truth), _rows(pred), n_predictions=horizon)
        ref_fde = metrics.final_l2(_rows(truth), _rows(pred))
        assert ade(pred, truth) == pytest.approx(ref_ade, rel=1e-12)
        assert fde(pred, truth) == pytest.approx(ref_fde, rel=1e-12)


def test_batched_shapes_and_hand_values():
    truth = np.zeros((3, 4, 2))
    pred = np.zeros((3, 4, 2))
    pred[1, :, 0] = [3.0, 0.0, 0.0, 4.0]  # errors 3, 0, 0, 4
    pred[2, -1] = [3.0, 4.0]  # only the last step is off, by 5
    assert displacement_errors(pred, truth).shape == (3, 4)
    np.testing.assert_allclose(ade(pred, truth), [0.0, 7.0 / 4, 5.0 / 4])
    np.testing.assert_allclose(fde(pred, truth), [0.0, 4.0, 5.0])
    with pytest.raises(ValueError, match="pred and truth"):
        ade(pred[:, :3], truth)


def test_collision_hand_cases():
    r = 0.2
    # two agents meet at step 1 (0.1 m apart); a third stays far away
    paths = np.array(
        [
            [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]],
            [[0.0, 1.0], [1.0, 0.1], [2.0, 1.0]],
            [[5.0, 5.0], [5.0, 5.0], [5.0, 5.0]],
        ]
    )
    np.testing.assert_array_equal(collision_flags(paths, None, r), [True, True, False])
    assert collision_rate(paths, None, r) == pytest.approx(2 / 3)
    # the close step is not scored for agent 1: nobody collides
    valid = np.ones((3, 3), bool)
    valid[1, 1] = False
    np.testing.assert_array_equal(collision_flags(paths, valid, r), [False, False, False])
    # exactly at the radius is not a collision (strictly closer)
    touching = np.array([[[0.0, 0.0]], [[0.2, 0.0]]])
    np.testing.assert_array_equal(collision_flags(touching, None, 0.2), [False, False])
    np.testing.assert_array_equal(collision_flags(touching, None, 0.2000001), [True, True])
    # the same place at *different* steps is no collision
    crossing = np.array([[[0.0, 0.0], [1.0, 0.0]], [[1.0, 0.0], [0.0, 0.0]]])
    assert not collision_flags(crossing, None, r).any()
    # NaN positions never collide; one agent alone never collides
    nan = np.array([[[np.nan, np.nan]], [[np.nan, np.nan]]])
    assert not collision_flags(nan, None, r).any()
    assert not collision_flags(paths[:1], None, r).any()


def test_hierarchical_mean():
    values = np.array([1.0, 3.0, 10.0])
    assert hierarchical_mean(values) == pytest.approx(14 / 3)
    assert hierarchical_mean(values, strata=[0, 0, 1]) == pytest.approx((2.0 + 10.0) / 2)


def _clustered(num_groups, per_group, seed):
    rng = np.random.default_rng(seed)
    centres = rng.normal(5.0, 2.0, num_groups)
    values = np.repeat(centres, per_group) + rng.normal(0, 0.5, num_groups * per_group)
    groups = np.repeat(np.arange(num_groups), per_group)
    return values, groups


def test_bootstrap_ci_contains_mean_and_narrows():
    small_v, small_g = _clustered(10, 5, seed=1)
    big_v, big_g = _clustered(200, 5, seed=2)
    lo_s, hi_s = bootstrap_ci(small_v, small_g, 0, 2000)
    lo_b, hi_b = bootstrap_ci(big_v, big_g, 0, 2000)
    assert lo_s < small_v.mean() < hi_s
    assert lo_b < big_v.mean() < hi_b
    assert (hi_b - lo_b) < 0.5 * (hi_s - lo_s)
    # same seed, same interval; a Generator works too
    assert bootstrap_ci(small_v, small_g, 0, 2000) == (lo_s, hi_s)
    assert bootstrap_ci(small_v, small_g, np.random.default_rng(0), 2000) == (lo_s, hi_s)


def test_bootstrap_resamples_groups_not_points():
    """Equal-size groups: the width matches the standard error of the mean of group means."""
    values, groups = _clustered(60, 8, seed=3)
    lo, hi = bootstrap_ci(values, groups, 1, 4000)
    group_means = values.reshape(60, 8).mean(axis=1)
    se = group_means.std(ddof=0) / np.sqrt(60)
    assert (hi - lo) == pytest.approx(2 * 1.96 * se, rel=0.12)
    # resampling points would pretend 480 independent values: much narrower
    lo_p, hi_p = bootstrap_ci(values, np.arange(len(values)), 1, 4000)
    assert (hi_p - lo_p) < 0.6 * (hi - lo)


def test_bootstrap_strata_and_paired():
    rng = np.random.default_rng(4)
    a = rng.normal(10, 1, 40)
    strata = np.repeat([0, 1], 20)
    groups = np.arange(40)
    lo, hi = bootstrap_ci(a, groups, 0, 1000, strata=strata)
    assert lo < hierarchical_mean(a, strata) < hi
    # a constant stratum adds no width
    const = np.where(strata == 0, 3.0, a)
    lo_c, hi_c = bootstrap_ci(const, groups, 0, 1000, strata=strata)
    lo_1, hi_1 = bootstrap_ci(a[20:], groups[20:], 0, 1000)
    assert (hi_c - lo_c) == pytest.approx(0.5 * (hi_1 - lo_1), rel=0.15)
    # paired differences: a shifted copy has a zero-width interval at the shift
    assert paired_bootstrap_ci(a + 2.5, a, groups, 0, 500) == pytest.approx((2.5, 2.5))
    lo_d, hi_d = paired_bootstrap_ci(a + rng.normal(1.0, 0.1, 40), a, groups, 0, 1000)
    assert lo_d < 1.0 < hi_d and hi_d - lo_d < 0.2
    with pytest.raises(ValueError, match="one shape"):
        paired_bootstrap_ci(a, a[:3], groups, 0, 10)
