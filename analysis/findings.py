"""What the reproduced table says, in words computed from the numbers (never hard-coded)."""

from __future__ import annotations

import math

from crowdgp.analysis.table import TableRow


def _index(table: list[TableRow]):
    return {(r.protocol, r.method, r.metric, r.horizon, r.units): r for r in table}


def _fmt(r: TableRow) -> str:
    return f"{r.value:.2f} [{r.ci_low:.2f}, {r.ci_high:.2f}]"


def findings(table: list[TableRow]) -> list[str]:
    """Sentences on the paper's claim (ours < IGP for H >= 5, > for H <= 2) and the baselines."""
    idx = _index(table)
    out = []
    for protocol in ("paper", "full"):
        horizons = sorted({r.horizon for r in table if r.protocol == protocol and r.metric == "ade"})
        methods = sorted({r.method for r in table if r.protocol == protocol and r.metric == "ade"})
        if not horizons:
            continue
        for metric in ("ade", "fde"):
            claims = []
            for h in horizons:
                ours = idx.get((protocol, "ours", metric, h, "px"))
                igp = idx.get((protocol, "igp", metric, h, "px"))
                if ours is None or igp is None or math.isnan(ours.value) or math.isnan(igp.value):
                    continue
                expected = "ours < igp" if h >= 5 else ("ours > igp" if h <= 2 else "either")
                observed = "ours < igp" if ours.value < igp.value else "ours > igp"
                overlap = not (ours.ci_high < igp.ci_low or igp.ci_high < ours.ci_low)
                verdict = "holds" if expected in (observed, "either") else "does not hold"
                claims.append(
                    f"H={h}: ours {_fmt(ours)} vs igp {_fmt(igp)} px -> {observed}; paper's claim "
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
            cv = idx.get((protocol, "constant_velocity", "ade", h, "px"))
            if cv is None:
                continue
            beaten = [m for m in ("ours", "igp") if (r := idx.get((protocol, m, "ade", h, "px"))) is not None
                      and r.value > cv.value]
            if beaten:
                out.append(
                    f"`{protocol}` H={h}: constant velocity (ADE {cv.value:.2f} px) beats "
                    + " and ".join(beaten) + "."
                )
    return out
