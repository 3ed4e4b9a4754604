"""Paired comparisons of a method with constant velocity (:mod:`crowdgp.analysis.ablation`)."""

from __future__ import annotations

import numpy as np
import pytest

from crowdgp.analysis.ablation import paired_csv, paired_differences
from crowdgp.analysis.metrics import paired_bootstrap_ci
from crowdgp.analysis.table import PerPrediction
from crowdgp.config import Config

CFG = Config(horizons=(1, 5), bootstrap_samples=200)


def _pp(rng, shift=0.7, n=40):
    """Two methods scored on the same (protocol, H, agent, t0) predictions; ``b = a + shift + noise``."""
    cols = {k: [] for k in PerPrediction._fields}
    for protocol in ("paper", "full"):
        for h in CFG.horizons:
            agents = rng.integers(0, 8, n)
            a = rng.gamma(2.0, 2.0, n)
            b = a + shift + rng.normal(0, 0.3, n)
            for method, err in (("m", a), ("constant_velocity", b)):
                for i in range(n):
                    for k, v in zip(PerPrediction._fields,
                                    (protocol, method, "px", h, i % 3 if protocol == "paper" else -1,
                                     -1, agents[i], 100 + i, err[i], 2 * err[i])):
                        cols[k].append(v)
    return PerPrediction(*(np.asarray(cols[k]) for k in PerPrediction._fields))


def test_paired_differences_are_the_bootstrap_of_the_same_predictions():
    pp = _pp(np.random.default_rng(0))
    out = paired_differences(pp, "m", "constant_velocity", CFG)
    assert set(out) == {(p, m, h, "px") for p in ("paper", "full") for m in ("ade", "fde") for h in (1, 5)}
    sel = (pp.protocol == "full") & (pp.horizon == 5)
    a, b = pp.ade[sel & (pp.method == "m")], pp.ade[sel & (pp.method == "constant_velocity")]
    ci = paired_bootstrap_ci(a, b, pp.agent_id[sel & (pp.method == "m")], [CFG.bootstrap_seed, 5],
                             CFG.bootstrap_samples)
    assert out[("full", "ade", 5, "px")] == pytest.approx(((a - b).mean(), ci.low, ci.high))
    for d, lo, hi in out.values():
        assert lo <= d <= hi < 0  # the method is better by ~0.7 (ade) / ~1.4 (fde) everywhere
    # paper: the mean of the scenario means
    sel = (pp.protocol == "paper") & (pp.horizon == 1)
    diff = pp.fde[sel & (pp.method == "m")] - pp.fde[sel & (pp.method == "constant_velocity")]
    strata = pp.scenario[sel & (pp.method == "m")]
    want = np.mean([diff[strata == s].mean() for s in np.unique(strata)])
    assert out[("paper", "fde", 1, "px")][0] == pytest.approx(want)
    text = paired_csv({"m": out})
    assert text.splitlines()[0] == "method,protocol,metric,horizon,units,diff,ci_low,ci_high"
    assert len(text.splitlines()) == 1 + len(out)


def test_a_method_against_itself_differs_by_nothing_and_mismatched_predictions_raise():
    pp = _pp(np.random.default_rng(1))
    same = paired_differences(pp, "m", "m", CFG)
    assert all(v == (0.0, 0.0, 0.0) for v in same.values())
    moved = pp._replace(t0_frame=np.where(pp.method == "m", pp.t0_frame + 1, pp.t0_frame))
    with pytest.raises(ValueError, match="scored on different predictions"):
        paired_differences(moved, "m", "constant_velocity", CFG)
