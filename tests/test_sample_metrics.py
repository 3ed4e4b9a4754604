"""Sample-based scores: reference values against scipy and brute-force loops, invariants."""

import numpy as np
import pytest
import xarray as xr
from scipy.stats import gaussian_kde

from crowdgp.analysis import sample_metrics as sm
from crowdgp.analysis.samples import read_samples, sample_table_rows, score_samples, write_samples
from crowdgp.analysis.table import table_csv
from crowdgp.config import quick_config
from crowdgp.errors import ModelFileError


def _batch(rng, p=5, s=40, t=6):
    centre = rng.normal(size=(p, 1, t, 2)) * 3
    x = centre + rng.normal(size=(p, s, t, 2)) * np.array([0.3, 0.1])
    y = centre[:, 0] + rng.normal(size=(p, t, 2)) * 0.4
    m = rng.integers(1, t + 1, size=p)
    y[np.arange(t)[None, :] >= m[:, None]] = np.nan
    return x, y, m


def test_kde_log_density_matches_scipy():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 2)) * np.array([0.5, 0.2]) + 0.3 * rng.normal(size=(1, 2))
    q = rng.normal(size=(7, 2))
    ours = sm.kde_log_density(x, q)
    ref = gaussian_kde(x.T).logpdf(q.T)
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-6)


def test_step_scores_do_not_depend_on_the_chunk():
    """Cells are scored in chunks of ``chunk * T`` within-track (prediction, step) cells: a chunk
    of one prediction's worth gives the same scores as one chunk for all."""
    rng = np.random.default_rng(3)
    x, y, m = _batch(rng)
    one, many = sm.StepScores(x, y, m, chunk=1), sm.StepScores(x, y, m, chunk=len(m))
    np.testing.assert_allclose(one.log_density, many.log_density, rtol=1e-12)
    np.testing.assert_array_equal(one.hdr_level, many.hdr_level)


def test_step_scores_match_loop_over_scipy():
    rng = np.random.default_rng(1)
    x, y, m = _batch(rng)
    scores = sm.StepScores(x, y, m)
    for p in range(len(m)):
        for k in range(x.shape[2]):
            if k >= m[p]:
                assert np.isnan(scores.log_density[p, k]) and np.isnan(scores.hdr_level[p, k])
                continue
            kde = gaussian_kde(x[p, :, k].T)
            at_truth = kde.logpdf(y[p, k][:, None])[0]
            n = x.shape[1]
            own = -np.log(2 * np.pi) - 0.5 * np.log(np.linalg.det(kde.covariance))
            at_samples = np.log((n * kde.pdf(x[p, :, k].T) - np.exp(own)) / (n - 1))  # leave one out
            assert scores.log_density[p, k] == pytest.approx(at_truth, rel=1e-4, abs=1e-5)
            assert scores.hdr_level[p, k] == pytest.approx(np.mean(at_samples > at_truth))
    h = 4
    nll_ref = [-np.mean(np.maximum(scores.log_density[p, : min(h, m[p])], -20)) for p in range(len(m))]
    np.testing.assert_allclose(sm.nll(scores, h), nll_ref)


def test_nll_is_clipped_at_minus_20():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(1, 30, 3, 2)) * 0.01
    y = np.full((1, 3, 2), 50.0)
    scores = sm.StepScores(x, y, np.array([3]))
    assert sm.nll(scores, 3)[0] == pytest.approx(20.0)
    assert sm.hdr_level_at(scores, 3)[0] == 1.0  # far outside: every sample is denser


def test_min_displacement_and_energy_match_loops():
    rng = np.random.default_rng(3)
    x, y, m = _batch(rng, s=25)
    h = 5
    mad, mfd = sm.min_displacement(x, y, m, h, k=20)
    es = sm.energy_score(x, y, m, h)
    for p in range(len(m)):
        n = min(h, m[p])
        err = np.linalg.norm(x[p, :20, :n] - y[p, :n], axis=-1)
        assert mad[p] == pytest.approx(err.mean(axis=1).min())
        assert mfd[p] == pytest.approx(err[:, -1].min())
        flat = x[p, :, :n].reshape(x.shape[1], -1)
        truth = y[p, :n].reshape(-1)
        term1 = np.mean([np.linalg.norm(f - truth) for f in flat])
        term2 = np.mean([[np.linalg.norm(a - b) for b in flat] for a in flat])
        assert es[p] == pytest.approx(term1 - 0.5 * term2, abs=1e-9)


@pytest.mark.parametrize("level", [0.5, 0.9])
def test_hdr_coverage_is_calibrated_when_truth_is_a_sample(level):
    rng = np.random.default_rng(4)
    p, s = 1500, 100
    scale = rng.uniform(0.1, 2.0, size=(p, 1, 1, 1))
    draws = rng.normal(size=(p, s + 1, 1, 2)) * scale
    scores = sm.StepScores(draws[:, 1:], draws[:, 0], np.ones(p, int))
    cov = sm.coverage(sm.hdr_level_at(scores, 1), level).mean()
    assert abs(cov - level) < 0.04


def test_energy_score_prefers_the_true_distribution():
    rng = np.random.default_rng(5)
    y = rng.normal(size=(400, 3, 2))
    good = rng.normal(size=(400, 50, 3, 2))
    wide = 3 * rng.normal(size=(400, 50, 3, 2))
    m = np.full(400, 3)
    assert sm.energy_score(good, y, m, 3).mean() < sm.energy_score(wide, y, m, 3).mean()


def _dataset(rng, n=12, s=30, hmax=5):
    x, y, m = _batch(rng, p=n, s=s, t=hmax)
    g = 3
    proto = np.array(["paper"] * (n // 2) + ["full"] * (n - n // 2))
    ds = xr.Dataset(
        {
            "samples_m": (("prediction", "sample", "step", "xy"), x),
            "truth_m": (("prediction", "step", "xy"), y),
            "truth_steps": ("prediction", m),
            "protocol": ("prediction", proto),
            "method": ("prediction", np.array(["ours"] * n)),
            "scenario": ("prediction", np.where(proto == "paper", np.arange(n) % 2, -1)),
            "robot_id": ("prediction", np.where(proto == "paper", np.arange(n) % 3, -1)),
            "agent_id": ("prediction", np.arange(n) % 4),
            "t0_frame": ("prediction", np.arange(n) * 6),
            "goal_posterior": (("goal_record", "goal"), rng.dirichlet(np.ones(g), size=8)),
            "goal_true": ("goal_record", rng.integers(0, g, size=8)),
            **{f"goal_{k}": ("goal_record", v) for k, v in {
                "protocol": np.array(["paper"] * 4 + ["full"] * 4), "method": np.array(["ours"] * 8),
                "scenario": np.array([0, 1, 0, 1, -1, -1, -1, -1]), "robot_id": np.array([0, 1, 2, 0, -1, -1, -1, -1]),
                "agent_id": np.arange(8) % 3, "t0_frame": np.arange(8)}.items()},
        },
        coords={"sample": np.arange(s), "step": np.arange(1, hmax + 1), "xy": ["x", "y"], "goal": np.arange(g)},
        attrs={"format": "crowdgp-samples", "format_version": 1, "provenance": "{}"},
    )
    return ds


def test_samples_file_round_trip_and_rows_recompute(tmp_path):
    rng = np.random.default_rng(6)
    ds = _dataset(rng)
    path = tmp_path / "samples.nc"
    write_samples(path, ds)
    back = read_samples(path)
    # millimetre packing: what is read back is within half a millimetre of what was written
    np.testing.assert_allclose(back["samples_m"].values, ds["samples_m"].values, atol=5e-4 + 1e-12)
    assert np.array_equal(np.isnan(back["truth_m"].values), np.isnan(ds["truth_m"].values))
    config = quick_config().replace(horizons=(1, 2, 5))
    rows = sample_table_rows(back, config)
    again = sample_table_rows(read_samples(path), config)
    assert table_csv(rows) == table_csv(again)
    metrics = {(r.protocol, r.metric) for r in rows}
    for protocol in ("paper", "full"):
        for metric in ("nll", "min_ade_20", "min_fde_20", "coverage_50", "coverage_90", "energy", "goal_accuracy"):
            assert (protocol, metric) in metrics
    for r in rows:
        assert np.isfinite(r.value) and r.ci_low <= r.value + 1e-12 and r.value <= r.ci_high + 1e-12
    full_nll = [r for r in rows if r.protocol == "full" and r.metric == "nll" and r.horizon == 2][0]
    scores = score_samples(back, (2,))
    sel = back["protocol"].values == "full"
    assert full_nll.value == pytest.approx(scores.per_horizon[2]["nll"][sel].mean())


def test_foreign_samples_file_is_refused(tmp_path):
    rng = np.random.default_rng(7)
    ds = _dataset(rng)
    ds.attrs["format_version"] = 99
    path = tmp_path / "samples.nc"
    ds.to_netcdf(path, engine="h5netcdf")  # another version's file (write_samples stamps ours)
    with pytest.raises(ModelFileError, match="format version 99"):
        read_samples(path)
    (tmp_path / "junk.nc").write_bytes(b"not netcdf")
    with pytest.raises(ModelFileError, match="junk.nc"):
        read_samples(tmp_path / "junk.nc")
