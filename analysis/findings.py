"""What the reproduced table says, in words computed from the numbers (never hard-coded)."""

from __future__ import annotations

import math

from crowdgp.analysis.table import TableRow
from crowdgp.inference.predictors import baseline, in_table_i, paper_model


def _index(table: list[TableRow]):
    return {(r.protocol, r.method, r.metric, r.horizon, r.units): r for r in table}


def _fmt(r: TableRow) -> str:
    return f"{r.value:.2f} [{r.ci_low:.2f}, {r.ci_high:.2f}]"


def findings(table: list[TableRow]) -> list[str]:
    """Sentences on the paper's claim (its model below each other method of its Table I for
    H >= 5, above for H <= 2) and on the baseline (the registry's ``paper_model``, ``published``
    and ``baseline`` entries)."""
    idx = _index(table)
    ours, cv_name = paper_model(), baseline()
    out = []
    for protocol in ("paper", "full"):
        horizons = sorted({r.horizon for r in table if r.protocol == protocol and r.metric == "ade"})
        methods = sorted({r.method for r in table if r.protocol == protocol and r.metric == "ade"})
        if not horizons:
            continue
        rivals = [m for m in methods if m != ours and in_table_i(m)]
        for metric in ("ade", "fde"):
            for rival in rivals:
                claims = []
                for h in horizons:
                    a = idx.get((protocol, ours, metric, h, "px"))
                    b = idx.get((protocol, rival, metric, h, "px"))
                    if a is None or b is None or math.isnan(a.value) or math.isnan(b.value):
                        continue
                    lower, higher = f"{ours} < {rival}", f"{ours} > {rival}"
                    expected = lower if h >= 5 else (higher if h <= 2 else "either")
                    observed = lower if a.value < b.value else higher
                    overlap = not (a.ci_high < b.ci_low or b.ci_high < a.ci_low)
                    verdict = "holds" if expected in (observed, "either") else "does not hold"
                    claims.append(
                        f"H={h}: {ours} {_fmt(a)} vs {rival} {_fmt(b)} px -> {observed}; paper's claim "
                        f"({expected}) {verdict}{' (intervals overlap)' if overlap else ''}"
                    )
                if claims:
                    out.append(f"`{protocol}` {metric.upper()}: " + "; ".join(claims) + ".")
            best = []
            for h in horizons:
                rows = [idx.get((protocol, m, metric, h, "px")) for m in methods]
                rows = [r for r in rows if r is not None and not math.isnan(r.value)]
                if rows:
                    winner = min(rows, key=lambda r: r.value)
                    best.append(f"H={h}: {winner.method} ({winner.value:.2f} px)")
            if best:
                out.append(f"`{protocol}` {metric.upper()} lowest: " + "; ".join(best) + ".")
        for h in horizons:
            cv = idx.get((protocol, cv_name, "ade", h, "px"))
            if cv is None:
                continue
            beaten = [m for m in (ours, *rivals) if (r := idx.get((protocol, m, "ade", h, "px"))) is not None
                      and r.value > cv.value]
            if beaten:
                out.append(
                    f"`{protocol}` H={h}: {cv_name.replace('_', ' ')} (ADE {cv.value:.2f} px) beats "
                    + " and ".join(beaten) + "."
                )
    return out
