"""``samples.nc``: the Monte Carlo samples behind every sample-based number, and their table rows.

:class:`SampleCollector` is an evaluation sink (:data:`crowdgp.analysis.evaluate.PredictionSink`):
for the sampling methods it is given (``ours``, ``ours_nuts``), it keeps, for each scored
(agent, ``t0``), the ``S`` sampled future positions of the longest horizon, converted to metres
through the homography point by point, and the true future; and, for every predicted agent whose
goal is unknown to the method, its goal posterior and its true goal (the heading rule on its whole
track, :func:`crowdgp.models.features.true_goals`: evaluation only). ``paper``: every scored
robot; the goal records are the other agents of the scenario's crowd (the robot knows its goal).
``full``: only prediction frames with ``frame_index % config.sample_frame_stride == 0`` (the
samples of every frame would be ~200 MB; the subset is said in ``run.json`` and the table rows
carry their own count in ``samples.nc``).

File (netCDF via h5netcdf; positions stored as integer millimetres, ``scale_factor = 0.001``,
so what is read back is what was scored; gzip): dims ``prediction, sample, step, xy`` and
``goal_record, goal``; variables ``samples_m``, ``truth_m`` (NaN past the track), ``truth_steps``,
``protocol``, ``method``, ``scenario``, ``robot_id`` (-1: none), ``agent_id``, ``t0_frame``;
``goal_posterior``, ``goal_true`` and the same keys prefixed ``goal_``. Attributes: config, data
SHA-256, code version (:mod:`crowdgp.provenance`).

Table rows (:func:`sample_table_rows`; :mod:`crowdgp.analysis.sample_metrics` defines each score):
``nll`` (nats), ``min_ade_20``, ``min_fde_20``, ``energy`` (m), ``coverage_50``, ``coverage_90``
(fraction), per horizon; ``goal_accuracy`` (fraction; ``horizon = 0``: it is read at ``t0``).
Aggregated like ADE (:mod:`crowdgp.analysis.table`): ``paper`` robot means, then scenario means,
stratified robot bootstrap; ``full`` pooled, pedestrian-cluster bootstrap.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np
import xarray as xr
from numpy.typing import NDArray

from crowdgp.fileformat import write_netcdf
from crowdgp.analysis.table import TableRow, _summary, table_from_file
from crowdgp.config import Config
from crowdgp.geometry import pixel_to_world
from crowdgp.provenance import stamp
from crowdgp.scene import Scene

FORMAT = "crowdgp-samples"
FORMAT_VERSION = 1
SAMPLE_METRICS = ("nll", "min_ade_20", "min_fde_20", "energy", "coverage_50", "coverage_90")
METRIC_UNITS = {"nll": "nats", "min_ade_20": "m", "min_fde_20": "m", "energy": "m",
                "coverage_50": "fraction", "coverage_90": "fraction", "goal_accuracy": "fraction"}
class _Key(NamedTuple):
    """Which prediction a record belongs to (the key columns of ``samples.nc``)."""

    protocol: str
    method: str
    scenario: int
    robot_id: int
    agent_id: int
    t0_frame: int


_KEYS = _Key._fields


class _Pred(NamedTuple):
    key: _Key
    truth_steps: int
    samples_m: NDArray[np.float64]  # (S, H, 2)
    truth_m: NDArray[np.float64]  # (H, 2)


class _Goal(NamedTuple):
    key: _Key
    true_goal: int
    posterior: NDArray[np.float64]  # (G,)


class SampleCollector:
    """An evaluation sink that keeps the samples and goal posteriors of ``methods``."""

    def __init__(self, scene: Scene, config: Config, methods):
        from crowdgp.models.features import true_goals

        self.scene = scene
        self.config = config
        self.methods = set(methods)
        self.preds: list[_Pred] = []
        self.goals: list[_Goal] = []
        self._true_goal = dict(zip(scene.ped_ids.tolist(),
                                   true_goals(scene, scene.ped_ids, config.goal_heading_steps, config.goal_stop_rule).tolist()))

    def __call__(self, item) -> None:
        pred = item.prediction
        if item.method not in self.methods or pred is None or pred.samples_px is None:
            return
        if item.protocol == "full" and item.frame_index % self.config.sample_frame_stride:
            return
        scene, crowd = self.scene, item.crowd
        samples = np.asarray(pred.samples_px, np.float64)  # (S, H, N, 2)
        hmax = samples.shape[1]
        world = pixel_to_world(samples, scene.homography)
        for i in np.flatnonzero(item.scored & (item.truth_steps > 0)):
            m = int(item.truth_steps[i])
            col = scene.ped_index(int(crowd.agent_ids[i]))
            truth = np.full((hmax, 2), np.nan)
            truth[:m] = scene.world[item.frame_index + 1 : item.frame_index + 1 + m, col]
            key = _Key(item.protocol, item.method, item.scenario, item.robot_id, int(crowd.agent_ids[i]),
                       item.t0_frame)
            self.preds.append(_Pred(key, m, world[:, :, i], truth))
        if pred.goal_posterior is None:
            return
        post = np.asarray(pred.goal_posterior, np.float64)
        for i, aid in enumerate(crowd.agent_ids.tolist()):
            if crowd.robot is not None and i == crowd.robot:
                continue
            if item.protocol == "full" and not item.scored[i]:
                continue
            goal = self._true_goal.get(int(aid), -1)
            if goal >= 0:
                key = _Key(item.protocol, item.method, item.scenario, item.robot_id, int(aid), item.t0_frame)
                self.goals.append(_Goal(key, goal, post[i]))

    def dataset(self, data_hash: str) -> xr.Dataset:
        """Everything kept, as the ``samples.nc`` Dataset (see the module docstring)."""
        if not self.preds:
            raise ValueError(f"no samples were kept for methods {sorted(self.methods)}")
        g = len(self.scene.destinations_px)
        s, h = self.preds[0].samples_m.shape[:2]
        ds = xr.Dataset(
            {
                "samples_m": (("prediction", "sample", "step", "xy"), np.stack([p.samples_m for p in self.preds]),
                              {"units": "m", "long_name": "sampled future position, world frame"}),
                "truth_m": (("prediction", "step", "xy"), np.stack([p.truth_m for p in self.preds]),
                            {"units": "m", "long_name": "true future position (NaN past the track)"}),
                "truth_steps": ("prediction", np.asarray([p.truth_steps for p in self.preds], np.int64)),
                **{k: ("prediction", _column([getattr(p.key, k) for p in self.preds])) for k in _KEYS},
                "goal_posterior": (("goal_record", "goal"),
                                   np.stack([r.posterior for r in self.goals]) if self.goals else np.zeros((0, g))),
                "goal_true": ("goal_record", np.asarray([r.true_goal for r in self.goals], np.int64)),
                **{f"goal_{k}": ("goal_record", _column([getattr(r.key, k) for r in self.goals])) for k in _KEYS},
            },
            coords={"sample": np.arange(s), "step": np.arange(1, h + 1), "xy": ["x", "y"], "goal": np.arange(g)},
        )
        ds.attrs.update(format=FORMAT, format_version=FORMAT_VERSION,
                        provenance=json.dumps(stamp(self.config, data_hash), sort_keys=True))
        return ds


def _column(values: list) -> NDArray:
    if values and isinstance(values[0], str):
        return np.asarray(values, dtype=object).astype(str)
    return np.asarray(values, np.int64)


def write_samples(path: str | Path, ds: xr.Dataset) -> None:
    """Write atomically; positions as int32 millimetres (CF ``scale_factor``), gzip."""
    packed = {"dtype": "int32", "scale_factor": 0.001, "_FillValue": np.iinfo(np.int32).min,
              "compression": "gzip", "compression_opts": 4, "shuffle": True}
    encoding = {"samples_m": dict(packed, chunksizes=(min(64, ds.sizes["prediction"]),) + ds["samples_m"].shape[1:]),
                "truth_m": packed}
    write_netcdf(path, ds, tag=("format", FORMAT), version=FORMAT_VERSION, encoding=encoding)


def read_samples(path: str | Path) -> xr.Dataset:
    """Load ``samples.nc`` fully (clear error for a foreign, damaged or newer file)."""
    from crowdgp.fileformat import check_header, check_present, read_netcdf

    path = Path(path)
    ds = read_netcdf(path, "samples")
    check_header(ds.attrs, path, what="samples", tag=("format", FORMAT), description="samples file",
                 version=FORMAT_VERSION, advice="rerun crowdgp reproduce")
    check_present(path, ds.data_vars, ("samples_m", "truth_m", "truth_steps", "goal_posterior", "goal_true", *_KEYS))
    return ds


class SampleScores(NamedTuple):
    """Per-prediction sample scores of one ``samples.nc`` (aligned with its ``prediction`` dim).

    Attributes:
        per_horizon: ``{H: {metric: (P,) values}}`` for :data:`SAMPLE_METRICS`
            (``coverage_*`` as 0/1).
        hdr_level: ``{H: (P,)}`` the truth's HDR level at step ``min(H, m)`` (the reliability plot).
    """

    per_horizon: dict[int, dict[str, NDArray[np.float64]]]
    hdr_level: dict[int, NDArray[np.float64]]


def score_samples(ds: xr.Dataset, horizons) -> SampleScores:
    """Every sample metric of every prediction in ``ds`` at every horizon."""
    from crowdgp.analysis import sample_metrics as sm

    x = ds["samples_m"].values
    y = ds["truth_m"].values
    m = ds["truth_steps"].values
    steps = sm.StepScores(x, y, m)
    per, levels = {}, {}
    for h in horizons:
        level = sm.hdr_level_at(steps, h)
        mad, mfd = sm.min_displacement(x, y, m, h)
        per[h] = {
            "nll": sm.nll(steps, h),
            "min_ade_20": mad,
            "min_fde_20": mfd,
            "energy": sm.energy_score(x, y, m, h),
            "coverage_50": sm.coverage(level, 0.5).astype(np.float64),
            "coverage_90": sm.coverage(level, 0.9).astype(np.float64),
        }
        levels[h] = level
    return SampleScores(per, levels)


def _aggregate(protocol: str, vals, scenario, robot, agent, config: Config, name):

    if protocol == "paper":
        keys, inv = np.unique(np.stack([scenario, robot], axis=1), axis=0, return_inverse=True)
        inv = inv.ravel()
        robot_mean = np.bincount(inv, weights=vals) / np.bincount(inv)
        return _summary(robot_mean, np.arange(len(keys)), keys[:, 0], config, name)
    return _summary(vals, agent, None, config, name)


def sample_table_rows(ds: xr.Dataset, config: Config, scores: SampleScores | None = None) -> list:
    """``table.csv`` rows of the sample metrics and the goal accuracy (see the module docstring)."""

    scores = scores or score_samples(ds, config.horizons)
    out = []
    proto, meth = ds["protocol"].values.astype(str), ds["method"].values.astype(str)
    for protocol in ("paper", "full"):
        for method in sorted(set(meth[proto == protocol].tolist())):
            sel = (proto == protocol) & (meth == method)
            keys = [ds[k].values[sel] for k in ("scenario", "robot_id", "agent_id")]
            for h in config.horizons:
                for metric in SAMPLE_METRICS:
                    name = (protocol, method, metric, h, METRIC_UNITS[metric])
                    v, lo, hi = _aggregate(protocol, scores.per_horizon[h][metric][sel], *keys, config, name)
                    out.append(TableRow(protocol, method, metric, h, METRIC_UNITS[metric], v, lo, hi, float("nan")))
            gp, gm = ds["goal_protocol"].values.astype(str), ds["goal_method"].values.astype(str)
            gsel = (gp == protocol) & (gm == method)
            if gsel.any():
                hit = (np.argmax(ds["goal_posterior"].values[gsel], axis=1) == ds["goal_true"].values[gsel])
                gkeys = [ds[f"goal_{k}"].values[gsel] for k in ("scenario", "robot_id", "agent_id")]
                name = (protocol, method, "goal_accuracy", 0, "fraction")
                v, lo, hi = _aggregate(protocol, hit.astype(np.float64), *gkeys, config, name)
                out.append(TableRow(protocol, method, "goal_accuracy", 0, "fraction", v, lo, hi, float("nan")))
    return out


def reliability_curve(scores: SampleScores, sel: NDArray[np.bool_], horizon: int,
                      levels=np.linspace(0.05, 0.95, 19)) -> tuple[NDArray, NDArray]:
    """``(nominal, observed)`` coverage of the ``p``-HDR for ``p`` in ``levels``."""
    q = scores.hdr_level[horizon][sel]
    return np.asarray(levels), np.asarray([np.mean(q <= p) for p in levels])


def plot_reliability(ds: xr.Dataset, scores: SampleScores, horizons, path: str | Path) -> Path:
    """Reliability plot: observed vs nominal HDR coverage, a panel per protocol, a line per
    (method, H)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from crowdgp.atomic import atomic_path as _ap

    proto, meth = ds["protocol"].values.astype(str), ds["method"].values.astype(str)
    protocols = [p for p in ("paper", "full") if (proto == p).any()]
    fig, axes = plt.subplots(1, len(protocols), figsize=(5 * len(protocols), 4.5), squeeze=False)
    styles = ["-", "--", ":", "-."]
    for ax, protocol in zip(axes[0], protocols):
        ax.plot([0, 1], [0, 1], color="0.6", lw=1, label="calibrated")
        for j, method in enumerate(sorted(set(meth[proto == protocol]))):
            sel = (proto == protocol) & (meth == method)
            for k, h in enumerate(horizons):
                nominal, observed = reliability_curve(scores, sel, h)
                ax.plot(nominal, observed, styles[j % len(styles)], color=f"C{k}",
                        label=f"{method} H={h}")
        ax.set_xlabel("nominal HDR mass p")
        ax.set_ylabel("fraction of truths inside the p-HDR")
        ax.set_title(f"{protocol}: {int(((proto == protocol)).sum())} predictions")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path = Path(path)
    with _ap(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


def merge_samples(parts: list[xr.Dataset]) -> xr.Dataset:
    """One ``samples.nc`` Dataset from several (e.g. one per method), records in the given order."""
    if not parts:
        raise ValueError("nothing to merge")
    pred_vars = [v for v in parts[0].data_vars if "prediction" in parts[0][v].dims]
    goal_vars = [v for v in parts[0].data_vars if "goal_record" in parts[0][v].dims]
    preds = xr.concat([p[pred_vars] for p in parts], dim="prediction")
    goals = xr.concat([p[goal_vars] for p in parts], dim="goal_record")
    merged = xr.merge([preds, goals], combine_attrs="override")
    merged.attrs = dict(parts[0].attrs)
    return merged


def sample_metrics_markdown(rows: list) -> str:
    """The MAP vs full-Bayes section of ``table.md``: a table per protocol, metric x horizon."""
    lines = [("## Predictive distributions (MAP `ours`, `crowdgp` vs full Bayes `ours_nuts`, `crowdgp_nuts` where "
              "run; `_cal`: recalibrated online from the scene's recent errors)"), "",
             "Scores of the S Monte Carlo samples (metres; `samples.nc` holds every sample scored): KDE NLL "
             "of the truth in nats (log-density clipped at -20, mean over steps <= H), best-of-20 ADE/FDE, "
             "coverage of the 50% / 90% highest-density regions at step H (nominal 0.50 / 0.90), energy score "
             "of the trajectory (lower is better), goal-inference accuracy (argmax posterior = true goal, "
             "agents whose goal is unknown to the method). `full`: every "
             "`sample_frame_stride`-th frame only.", ""]
    index = {(r.protocol, r.method, r.metric, r.horizon): r for r in rows}
    for protocol in ("paper", "full"):
        sub = [r for r in rows if r.protocol == protocol]
        if not sub:
            continue
        methods = sorted({r.method for r in sub})
        horizons = sorted({r.horizon for r in sub if r.horizon > 0})
        lines += [f"### Protocol `{protocol}`", "", "| metric | H | " + " | ".join(methods) + " |",
                  "|---|---|" + "---|" * len(methods)]
        for metric in SAMPLE_METRICS:
            for h in horizons:
                cells = []
                for m in methods:
                    r = index.get((protocol, m, metric, h))
                    cells.append("–" if r is None else f"{r.value:.3f} [{r.ci_low:.3f}, {r.ci_high:.3f}]")
                lines.append(f"| {metric} | {h} | " + " | ".join(cells) + " |")
        cells = []
        for m in methods:
            r = index.get((protocol, m, "goal_accuracy", 0))
            cells.append("–" if r is None else f"{r.value:.3f} [{r.ci_low:.3f}, {r.ci_high:.3f}]")
        lines += ["| goal_accuracy | t0 | " + " | ".join(cells) + " |", ""]
    return "\n".join(lines)


def table_from_outputs(folder: str | Path, config: Config) -> list[TableRow]:
    """``table.csv`` of a reproduction folder recomputed from its exported files only:
    ``predictions.csv.gz`` (ADE, FDE, collision rate) and, where present, ``samples.nc`` (the
    sample-based rows, :func:`sample_table_rows`), in that order."""
    folder = Path(folder)
    table = table_from_file(folder / "predictions.csv.gz", config)
    if (folder / "samples.nc").is_file():
        table = table + sample_table_rows(read_samples(folder / "samples.nc"), config)
    return table
