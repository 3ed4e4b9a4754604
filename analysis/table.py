"""``table.csv`` and ``table.md``: Table I of the paper, computed only from the prediction rows.

Anyone can recompute the table from ``predictions.csv(.gz)`` (:func:`table_from_file`).

Per prediction (one agent, one ``t0``, one ``H``, one unit): ADE is the mean Euclidean error over
its scored steps, FDE the error at its last scored step (:mod:`crowdgp.analysis.metrics`).

Aggregation:

``paper`` (Sec. V-C): the mean over a robot's prediction times, then over the robots of a
    scenario, then over the scenarios. 95% CI: a stratified bootstrap of robots — the scenarios
    are kept (they are the design), and within each scenario its robots are drawn with
    replacement (each robot with its mean over its prediction times).
``full``: the pooled mean over every (pedestrian, ``t0``) prediction. 95% CI: a cluster
    bootstrap of pedestrians (all predictions of a drawn pedestrian come along).
``collision_rate`` (``full``, units ``fraction``): the fraction of scored (pedestrian, ``t0``)
    predictions whose predicted path comes closer than ``config.collision_radius_m`` (metres, the
    ``m`` rows) to another scored agent's predicted path at the same step of the same ``t0``
    (:func:`crowdgp.analysis.metrics.collision_flags`); pedestrian-cluster bootstrap. The method
    ``ground_truth`` holds the same rate of the true paths (same agents and steps), for reference.

Bootstrap seeds: ``(config.bootstrap_seed, crc32 of the row's name)``, so a row's interval does
not depend on which other rows are computed.
"""

from __future__ import annotations

import csv
import io
import math
import zlib
from pathlib import Path
from typing import NamedTuple

import numpy as np
from crowdgp.analysis.evaluate import Rows, read_predictions
from crowdgp.analysis.metrics import bootstrap_ci, hierarchical_mean
from numpy.typing import NDArray

from crowdgp.atomic import write_text
from crowdgp.config import Config
from crowdgp.errors import DataError
from crowdgp.inference.predictors import in_table_i, published

TABLE_COLUMNS = (
    "protocol",
    "method",
    "metric",
    "horizon",
    "units",
    "value",
    "ci_low",
    "ci_high",
    "paper_value",
)
#: name of the reference rows of the true paths' collision rate
GROUND_TRUTH = "ground_truth"



class TableRow(NamedTuple):
    """One row of ``table.csv`` (:data:`TABLE_COLUMNS`); NaN where a value does not apply."""

    protocol: str
    method: str
    metric: str
    horizon: int
    units: str
    value: float
    ci_low: float
    ci_high: float
    paper_value: float


def paper_value(protocol: str, method: str, metric: str, horizon: int, units: str) -> float:
    """The paper's Table I entry for this row (the method's registered ``published`` values), NaN
    if the paper has none."""
    value = published(method, metric, horizon) if protocol == "paper" and units == "px" else None
    return math.nan if value is None else value


class PerPrediction(NamedTuple):
    """One entry per prediction (protocol, method, units, horizon, scenario, robot, agent, t0).

    Attributes: the key columns as arrays, ``ade``/``fde`` ``(n,)`` in the row's units.
    """

    protocol: NDArray
    method: NDArray
    units: NDArray
    horizon: NDArray[np.int64]
    scenario: NDArray[np.int64]
    robot_id: NDArray[np.int64]
    agent_id: NDArray[np.int64]
    t0_frame: NDArray[np.int64]
    ade: NDArray[np.float64]
    fde: NDArray[np.float64]


_KEY = ("protocol", "method", "units", "horizon", "scenario", "robot_id", "agent_id", "t0_frame")


def _codes(values: NDArray) -> NDArray[np.int64]:
    """Integer codes of a column that sort like its values (strings via a dict: fast)."""
    if values.dtype == object:
        levels = {v: i for i, v in enumerate(sorted(set(values.tolist())))}
        return np.fromiter((levels[v] for v in values.tolist()), np.int64, len(values))
    return np.asarray(values, np.int64)


def _group_starts(sorted_cols: list[NDArray]) -> NDArray[np.int64]:
    """First index of each run of equal keys in lexicographically sorted columns."""
    n = len(sorted_cols[0])
    new = np.zeros(n, bool)
    if n:
        new[0] = True
        for c in sorted_cols:
            new[1:] |= c[1:] != c[:-1]
    return np.flatnonzero(new)


def per_prediction(rows: Rows) -> PerPrediction:
    """ADE and FDE of every prediction in ``rows`` (sorted by the key columns)."""
    keys = [_codes(rows[n]) for n in _KEY]
    order = np.lexsort([rows["step"]] + keys[::-1])
    starts = _group_starts([k[order] for k in keys])
    ends = np.append(starts[1:], len(order)) - 1
    err = np.hypot(
        rows["pred_x"][order] - rows["true_x"][order], rows["pred_y"][order] - rows["true_y"][order]
    )
    counts = ends - starts + 1
    ade = np.add.reduceat(err, starts) / counts if len(starts) else np.zeros(0)
    first = order[starts]
    return PerPrediction(
        *(rows[n][first] for n in _KEY), ade=ade, fde=err[ends] if len(ends) else np.zeros(0)
    )


def _rng_seed(config: Config, *names) -> list[int]:
    return [config.bootstrap_seed, zlib.crc32("/".join(map(str, names)).encode())]


def _summary(values, groups, strata, config: Config, name) -> tuple[float, float, float]:
    value = hierarchical_mean(values, strata)
    low, high = bootstrap_ci(
        values, groups, _rng_seed(config, *name), config.bootstrap_samples, strata=strata
    )
    return value, low, high


def error_rows(pp: PerPrediction, config: Config) -> list[TableRow]:
    """ADE/FDE rows of every (protocol, method, units, horizon) in ``pp``, in that order."""
    out = []
    combo = [_codes(pp.protocol), _codes(pp.method), _codes(pp.units), pp.horizon]
    order = np.lexsort(combo[::-1])
    starts = _group_starts([c[order] for c in combo])
    for sel in np.split(order, starts[1:]) if len(order) else []:
        protocol, method, units = pp.protocol[sel[0]], pp.method[sel[0]], pp.units[sel[0]]
        h = int(pp.horizon[sel[0]])
        for metric in ("ade", "fde"):
            vals = getattr(pp, metric)[sel]
            name = (protocol, method, metric, h, units)
            if protocol == "paper":
                # a robot is (scenario, robot_id): its mean over its prediction times
                robot = np.stack([pp.scenario[sel], pp.robot_id[sel]], axis=1)
                keys, inv = np.unique(robot, axis=0, return_inverse=True)
                inv = inv.ravel()
                robot_mean = np.bincount(inv, weights=vals) / np.bincount(inv)
                value, low, high = _summary(
                    robot_mean, np.arange(len(keys)), keys[:, 0], config, name
                )
            else:
                value, low, high = _summary(vals, pp.agent_id[sel], None, config, name)
            out.append(
                TableRow(
                    protocol,
                    method,
                    metric,
                    h,
                    units,
                    value,
                    low,
                    high,
                    paper_value(protocol, method, metric, h, units),
                )
            )
    return out


def collision_table_rows(rows: Rows, config: Config) -> list[TableRow]:
    """``collision_rate`` rows of the ``full`` protocol (metre rows), per method and horizon,
    plus :data:`GROUND_TRUTH` rows from the true paths of the first method's rows."""
    sel = (rows["protocol"] == "full") & (rows["units"] == "m")
    if not sel.any():
        return []
    r = {k: v[sel] for k, v in rows.items()}
    methods = sorted(set(r["method"].tolist()))
    out = []
    for method in methods:
        for h in sorted(set(r["horizon"][r["method"] == method].tolist())):
            m = (r["method"] == method) & (r["horizon"] == h)
            pred_flags, true_flags, agents = _frame_flags(
                {k: v[m] for k, v in r.items()}, config.collision_radius_m
            )
            for name, flags in ((method, pred_flags), (GROUND_TRUTH, true_flags)):
                if name == GROUND_TRUTH and method != methods[0]:
                    continue
                value, low, high = _summary(
                    flags.astype(np.float64),
                    agents,
                    None,
                    config,
                    ("full", name, "collision_rate", h, "fraction"),
                )
                out.append(
                    TableRow(
                        "full",
                        name,
                        "collision_rate",
                        int(h),
                        "fraction",
                        value,
                        low,
                        high,
                        math.nan,
                    )
                )
    return out


def _frame_flags(r: Rows, radius: float) -> tuple[NDArray, NDArray, NDArray]:
    """Collision flag of each (agent, t0) of one method and horizon: predicted, true; agents.

    Vectorised form of :func:`~crowdgp.analysis.metrics.collision_flags` applied frame by frame:
    every pair of rows with the same ``(t0, step)`` is compared (tests check the two agree).
    """
    order = np.lexsort([r["agent_id"], r["step"], r["t0_frame"]])
    t0, step, agent = r["t0_frame"][order], r["step"][order], r["agent_id"][order]
    starts = _group_starts([t0, step])
    sizes = np.diff(np.append(starts, len(order)))
    row_group = np.repeat(np.arange(len(starts)), sizes)
    n_pairs = sizes[row_group]  # each row meets every row of its (t0, step) group
    i = np.repeat(np.arange(len(order)), n_pairs)
    offset = np.arange(len(i)) - np.repeat(np.cumsum(n_pairs) - n_pairs, n_pairs)
    j = starts[row_group][i] + offset
    keep = i != j
    i, j = i[keep], j[keep]
    flags = []
    for xs, ys in (("pred_x", "pred_y"), ("true_x", "true_y")):
        x, y = r[xs][order], r[ys][order]
        close = np.hypot(x[i] - x[j], y[i] - y[j]) < radius
        hit = np.zeros(len(order), bool)
        hit[i[close]] = True
        flags.append(hit)
    # one flag per (t0, agent): any step
    pair_order = np.lexsort([agent, t0])
    pstarts = _group_starts([t0[pair_order], agent[pair_order]])
    pred = np.logical_or.reduceat(flags[0][pair_order], pstarts) if len(pstarts) else flags[0]
    true = np.logical_or.reduceat(flags[1][pair_order], pstarts) if len(pstarts) else flags[1]
    return pred, true, agent[pair_order][pstarts]


def validate_rows(rows: Rows, path: str | Path | None = None) -> None:
    """Refuse prediction rows that would put NaN or inf into the table.

    Args:
        rows: columnar prediction rows. path: the file they were read from (row ``i`` is then line
            ``i + 2``, after the header), named in the error.

    Raises:
        DataError: a non-finite ``pred_*``/``true_*`` value or a horizon/step below 1, naming the
            row (method, protocol, agent, t0, step) and, with ``path``, the file and line.
    """
    n = len(rows["pred_x"])
    bad = np.zeros(n, bool)
    for name in ("pred_x", "pred_y", "true_x", "true_y"):
        bad |= ~np.isfinite(np.asarray(rows[name], dtype=np.float64))
    low = (np.asarray(rows["horizon"]) < 1) | (np.asarray(rows["step"]) < 1)
    if not (bad.any() or low.any()):
        return
    i = int(np.flatnonzero(bad | low)[0])
    what = (
        "non-finite prediction or truth (pred_x={pred_x!r}, pred_y={pred_y!r}, true_x={true_x!r}, "
        "true_y={true_y!r}): a method diverged or the file is damaged; no table is computed from it"
        if bad[i]
        else "horizon and step must be >= 1 (horizon={horizon!r}, step={step!r})"
    ).format(**{k: rows[k][i].item() for k in ("pred_x", "pred_y", "true_x", "true_y", "horizon", "step")})
    row = ", ".join(
        f"{k}={rows[k][i]}" for k in ("protocol", "method", "units", "agent_id", "t0_frame", "step")
    )
    count = int((bad | low).sum())
    raise DataError(path, f"prediction row ({row}): {what} [{count} such rows]",
                    None if path is None else i + 2)


def compute_table(rows: Rows, config: Config) -> list[TableRow]:
    """Every row of ``table.csv`` from the prediction rows alone, in a fixed order.

    Raises:
        DataError: rows with NaN/inf predictions or truths (:func:`validate_rows`): no NaN
            reaches a table.
    """
    validate_rows(rows)
    return error_rows(per_prediction(rows), config) + collision_table_rows(rows, config)


def table_from_file(path: str | Path, config: Config) -> list[TableRow]:
    """Recompute the table from a ``predictions.csv`` or ``predictions.csv.gz`` file.

    Raises:
        DataError: a malformed file (:func:`~crowdgp.analysis.evaluate.read_predictions`) or a
            row with NaN/inf values, naming the file and line.
    """
    rows = read_predictions(path)
    validate_rows(rows, path)
    return compute_table(rows, config)


def _fmt(value) -> str:
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return str(value)


def table_csv(table: list[TableRow]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(TABLE_COLUMNS)
    for row in table:
        writer.writerow([_fmt(v) for v in row])
    return buf.getvalue()


def write_table_csv(path: str | Path, table: list[TableRow]) -> None:
    write_text(path, table_csv(table))


def read_table_csv(path: str | Path) -> list[TableRow]:
    path = Path(path)
    with open(path, encoding="utf-8", newline="") as fh:
        reader = csv.reader(fh)
        header = tuple(next(reader, ()))
        if header != TABLE_COLUMNS:
            raise DataError(
                path, f"expected columns {list(TABLE_COLUMNS)}, found {list(header)}", 1
            )
        out = []
        for r in reader:
            f = [math.nan if v == "" else float(v) for v in r[5:]]
            out.append(TableRow(r[0], r[1], r[2], int(r[3]), r[4], *f))
    return out


def _cell(row: TableRow | None, digits: int) -> str:
    if row is None or math.isnan(row.value):
        return "–"
    return f"{row.value:.{digits}f} [{row.ci_low:.{digits}f}, {row.ci_high:.{digits}f}]"


def table_markdown(table: list[TableRow], notes: dict[str, str] | None = None) -> str:
    """``table.md``: one section per protocol and units; Table I side by side (paper, ours)."""
    lines = ["# Prediction errors (Table I of Vemula et al. 2017, reproduced)", ""]
    lines.append(
        "Values: mean [95% bootstrap CI]. `paper`: per robot over its prediction times, then "
        "over robots, then scenarios (CI: robots resampled within scenarios). `full`: pooled "
        "over (pedestrian, t0) predictions (CI: pedestrians resampled)."
    )
    lines.append("")
    index = {(r.protocol, r.method, r.metric, r.horizon, r.units): r for r in table}
    for protocol in ("paper", "full"):
        for units in ("px", "m"):
            sub = [r for r in table if r.protocol == protocol and r.units == units]
            if not sub:
                continue
            methods = sorted({r.method for r in sub}, key=lambda m: (not in_table_i(m), m))
            horizons = sorted({r.horizon for r in sub})
            digits = 2 if units == "px" else 3
            lines += [f"## Protocol `{protocol}`, {units}", ""]
            header = ["metric", "H"]
            for m in methods:
                if protocol == "paper" and units == "px" and in_table_i(m):
                    header.append(f"{m} (paper)")
                header.append(m)
            lines.append("| " + " | ".join(header) + " |")
            lines.append("|" + "---|" * len(header))
            for metric in ("ade", "fde"):
                for h in horizons:
                    cells = [metric.upper(), str(h)]
                    for m in methods:
                        row = index.get((protocol, m, metric, h, units))
                        if protocol == "paper" and units == "px" and in_table_i(m):
                            pv = paper_value(protocol, m, metric, h, units)
                            cells.append("–" if math.isnan(pv) else f"{pv:.2f}")
                        cells.append(_cell(row, digits))
                    lines.append("| " + " | ".join(cells) + " |")
            lines.append("")
    coll = [r for r in table if r.metric == "collision_rate"]
    if coll:
        methods = sorted({r.method for r in coll}, key=lambda m: (m == GROUND_TRUTH, m))
        horizons = sorted({r.horizon for r in coll})
        lines += ["## Collision rate, protocol `full` (fraction of predictions)", ""]
        lines.append("| method | " + " | ".join(f"H={h}" for h in horizons) + " |")
        lines.append("|" + "---|" * (len(horizons) + 1))
        for m in methods:
            cells = [
                _cell(index.get(("full", m, "collision_rate", h, "fraction")), 3) for h in horizons
            ]
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        lines.append("")
    if notes:
        lines += ["## Notes", ""] + [f"- `{k}`: {v}" for k, v in sorted(notes.items())] + [""]
    return "\n".join(lines)


def write_table_md(
    path: str | Path, table: list[TableRow], notes: dict[str, str] | None = None
) -> None:
    write_text(path, table_markdown(table, notes))


def rollout_notes(reused_rollout: dict[str, bool]) -> dict[str, str]:
    """Notes for :func:`table_markdown` from :attr:`Evaluation.reused_rollout`."""
    return {
        m: (
            "one rollout of the longest horizon, cut to each H"
            if r
            else "each H predicted separately"
        )
        for m, r in reused_rollout.items()
    }
