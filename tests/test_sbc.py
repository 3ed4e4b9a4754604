"""Simulation-based calibration (analysis/sbc.py): a conjugate normal model with its exact
posterior passes; samplers that are too narrow or biased fail; the rank and PIT algebra."""

from __future__ import annotations

import numpy as np
import pytest

from crowdgp.analysis.sbc import pit, ranks, run_sbc, uniformity

N_OBS, L = 10, 99


def _prior(rng):
    return {"mu": rng.normal(0.0, 1.0), "log_tau": rng.normal(0.0, 0.5)}


def _simulate(rng, theta):
    return rng.normal(theta["mu"], np.exp(theta["log_tau"]), size=N_OBS), theta["log_tau"]


def _posterior(scale: float = 1.0, shift: float = 0.0):
    """The exact conjugate posterior of mu (known noise), scaled or shifted to break it; log_tau
    is given (its posterior is its own value plus a tiny jitter)."""
    def draw(rng, data):
        y, log_tau = data
        var = 1.0 / (1.0 + N_OBS / np.exp(2 * log_tau))
        mean = var * y.sum() / np.exp(2 * log_tau)
        return {"mu": mean + shift * np.sqrt(var) + scale * np.sqrt(var) * rng.normal(size=L),
                "log_tau": log_tau + 1e-9 * rng.normal(size=L)}
    return draw


def test_the_exact_posterior_is_calibrated():
    result = run_sbc(0, 300, _prior, _simulate, _posterior())
    assert result.num_draws == L and result.ranks["mu"].shape == (300,)
    check = uniformity(result.ranks["mu"], L)
    assert check.ks_pvalue > 0.01 and check.inside_band, check


@pytest.mark.parametrize("scale,shift", [(0.5, 0.0), (2.0, 0.0), (1.0, 0.7)])
def test_a_wrong_sampler_fails(scale, shift):
    """Too narrow (ranks at the ends), too wide (ranks in the middle), or biased."""
    result = run_sbc(0, 300, _prior, _simulate, _posterior(scale, shift))
    check = uniformity(result.ranks["mu"], L)
    assert check.ks_pvalue < 0.01 and not check.inside_band, check


def test_ranks_and_pit():
    truth = np.array([0.5, -3.0, 10.0])
    draws = np.array([[0.0, 1.0, 2.0], [0.0, 1.0, 2.0], [0.0, 1.0, 2.0]])
    np.testing.assert_array_equal(ranks(truth, draws), [1, 0, 3])
    u = pit(np.array([0, 3]), 3, np.random.default_rng(0))
    assert 0.0 < u[0] < 0.25 and 0.75 < u[1] < 1.0
    with pytest.raises(ValueError):
        pit(np.array([4]), 3, np.random.default_rng(0))
    with pytest.raises(ValueError):
        ranks(truth, draws[:2])


def test_uniform_ranks_pass_and_piled_ranks_fail():
    rng = np.random.default_rng(3)
    assert uniformity(rng.integers(0, L + 1, 400), L).inside_band
    ends = np.where(rng.uniform(size=400) < 0.5, 0, L)
    check = uniformity(ends, L)
    assert not check.inside_band and check.ks_pvalue < 1e-6 and check.max_difference > 0.3


def test_check_cli_smoke(eth_dir, tmp_path, capsys):
    """``crowdgp check --quick``: the SBC of a tiny GP (ETH's smallest, 15 grids) at smoke
    settings, every file written, ranks in range (uniformity needs the full run)."""
    import csv

    from crowdgp.cli import main

    out = tmp_path / "check"
    assert main(["check", "--model", "ours", "--data", str(eth_dir), "--out", str(out), "--quick",
                 "--no-progress"]) == 0
    assert "Simulation-based calibration" in capsys.readouterr().out
    rows = list(csv.DictReader((out / "sbc.csv").open()))
    assert [r["parameter"] for r in rows][:3] == ["sigma_f", "sigma_n", "mean"] and len(rows) == 3 + 16
    ranks = list(csv.DictReader((out / "sbc_ranks.csv").open()))
    assert len(ranks) == 20 and all(0 <= int(r["sigma_n"]) <= 30 for r in ranks)
    assert (out / "sbc_ecdf.png").stat().st_size > 0 and "Smoke settings" in (out / "sbc.md").read_text()
