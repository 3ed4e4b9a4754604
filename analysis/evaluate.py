"""One evaluation loop for every method (Vemula et al. 2017, Sec. V): predictions vs. the truth.

Every method is a :class:`~crowdgp.inference.predictors.Predictor`; the loop gives it the output
of :func:`~crowdgp.inference.crowd.observe_crowd` (the observed past) and nothing else, and
scores its point prediction ``Prediction.mean_px`` (the sample mean for sampling methods).

Protocols:

``paper``
    In each scenario (:mod:`crowdgp.analysis.scenarios`) each pedestrian is the robot in turn.
    The crowd at a prediction frame ``t0`` is the scenario's pedestrians only; the robot knows
    its true goal. ``t0`` ranges over the scenario's frames; a pair (robot, ``t0``) is scored when
    the robot is observed at ``t0`` and the step before and has at least one true position after
    ``t0``. Only the robot is scored.
``full``
    Every frame of the test part: all agents observed at ``t0`` and the step before are predicted
    jointly (no robot, every goal unknown); every one with a true position after ``t0`` is scored.

Horizons: each ``H`` in ``config.horizons`` is its own call ``predict(crowd, H, key)``, unless
``predictor.horizon_independent`` (then one rollout of the longest ``H`` is cut to each ``H``, and
:attr:`Evaluation.reused_rollout` says so). A method with ``predict_horizons(crowd, horizons,
key) -> {H: Prediction}`` (IGP) is asked once for all horizons; it must return what one
``predict`` call per ``H`` returns. Where a track ends fewer than ``H`` steps after ``t0``
the prediction is scored until the end of the track (the paper: "we will predict only until the
end of his path"); the method is still asked for ``H`` steps.

PRNG: the key of a prediction is ``fold_in`` of ``PRNGKey(config.predict_seed)`` with the method,
the protocol, the scenario, the robot and ``t0`` (:func:`prediction_key`), so results do not
depend on the order of the loop. All horizons of one (method, scenario, robot, ``t0``) share the
key (common random numbers across ``H``).

Output: columnar rows (a dict of NumPy arrays, :data:`COLUMNS`), one row per scored point in
``px`` and again in ``m`` (predictions through the homography point by point,
:func:`crowdgp.geometry.pixel_to_world`; the truth is the data's own metres). ``scenario`` and
``robot_id`` are ``-1`` in memory and empty in the file where they do not apply (``full``).
"""

from __future__ import annotations

import contextlib
import csv
import gzip
import io
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from crowdgp.analysis.scenarios import Scenario, select_scenarios
from crowdgp.inference.crowd import observe_crowd
from crowdgp.inference.predictors import Predictor
from crowdgp.models.features import train_split, true_goals
from numpy.typing import NDArray
from tqdm.auto import tqdm

from crowdgp.atomic import atomic_path
from crowdgp.config import Config
from crowdgp.errors import DataError
from crowdgp.geometry import pixel_to_world
from crowdgp.scene import Scene

PROTOCOLS = ("paper", "full")
COLUMNS = (
    "protocol",
    "method",
    "horizon",
    "scenario",
    "robot_id",
    "agent_id",
    "t0_frame",
    "step",
    "pred_x",
    "pred_y",
    "true_x",
    "true_y",
    "units",
)
STR_COLUMNS = ("protocol", "method", "units")
INT_COLUMNS = ("horizon", "scenario", "robot_id", "agent_id", "t0_frame", "step")
FLOAT_COLUMNS = ("pred_x", "pred_y", "true_x", "true_y")
#: in-memory value of ``scenario`` / ``robot_id`` where they do not apply (empty in the file)
MISSING = -1

Rows = dict[str, NDArray]


class Evaluation(NamedTuple):
    """Result of :func:`evaluate`.

    Attributes:
        rows: the prediction rows, columns :data:`COLUMNS` (see the module docstring).
        reused_rollout: method -> ``True`` if one rollout of the longest horizon was cut to every
            horizon (``predictor.horizon_independent``), ``False`` if each horizon was predicted.
        num_pairs: ``(protocol, method)`` -> number of scored (agent, ``t0``) pairs.
        scenarios: the scenarios of the ``paper`` protocol (empty without it).
    """

    rows: Rows
    reused_rollout: dict[str, bool]
    num_pairs: dict[tuple[str, str], int]
    scenarios: tuple[Scenario, ...]


@jax.jit
def _fold_in_all(seed: jax.Array, data: jax.Array) -> jax.Array:
    key = jax.random.PRNGKey(seed)
    for i in range(data.shape[0]):
        key = jax.random.fold_in(key, data[i])
    return key


def prediction_key(
    seed: int, method: str, protocol: str, scenario: int, robot_id: int, t0_frame: int
) -> jax.Array:
    """The PRNG key of one prediction: ``PRNGKey(seed)`` folded in with each coordinate.

    ``fold_in`` in turn with: crc32 of the method name (31 bits), the protocol's index in
    :data:`PROTOCOLS`, ``scenario + 1``, ``robot_id + 1`` (``scenario`` and ``robot_id`` are
    :data:`MISSING` = -1 where they do not apply) and ``t0_frame``. One jitted call.
    """
    data = np.asarray(
        [
            zlib.crc32(method.encode()) & 0x7FFFFFFF,
            PROTOCOLS.index(protocol),
            scenario + 1,
            robot_id + 1,
            t0_frame,
        ],
        dtype=np.uint32,
    )
    return _fold_in_all(np.uint32(seed), data)


def future_px(scene: Scene, col: int, fi: int, max_steps: int) -> NDArray[np.float64]:
    """``(m, 2)`` true pixel positions of pedestrian column ``col`` in the ``m <= max_steps``
    steps after frame index ``fi`` (stops at the end of its track)."""
    t0 = scene.frames[fi]
    stop = min(fi + 1 + max_steps, len(scene.frames))
    idx = np.arange(fi + 1, stop)
    ok = scene.present[idx, col] & (scene.frames[idx] == t0 + scene.frames_per_step * (idx - fi))
    m = int(np.argmin(ok)) if not ok.all() else len(ok)
    return scene.px[idx[:m], col]


class _Collector:
    """Accumulates scored points of one (protocol, method) as lists of small arrays."""

    def __init__(self) -> None:
        self.parts: dict[str, list[NDArray]] = {k: [] for k in INT_COLUMNS}
        self.pred: list[NDArray] = []
        self.true_col: list[NDArray] = []
        self.true_fi: list[NDArray] = []
        self.pairs = 0

    def add(self, horizon, scenario, robot_id, agent_id, t0_frame, pred, fi, col, m):
        """``pred``: ``(H', 2)`` point prediction of one agent; scores its first ``m`` steps."""
        steps = np.arange(1, m + 1)
        for name, value in (
            ("horizon", horizon),
            ("scenario", scenario),
            ("robot_id", robot_id),
            ("agent_id", agent_id),
            ("t0_frame", t0_frame),
        ):
            self.parts[name].append(np.full(m, value, np.int64))
        self.parts["step"].append(steps)
        self.pred.append(np.asarray(pred[:m], np.float64))
        self.true_fi.append(fi + steps)
        self.true_col.append(np.full(m, col))

    def rows(self, protocol: str, method: str, scene: Scene) -> Rows:
        n = sum(len(s) for s in self.parts["step"])
        ints = {
            k: (np.concatenate(v) if v else np.zeros(0, np.int64)) for k, v in self.parts.items()
        }
        pred_px = np.concatenate(self.pred) if self.pred else np.zeros((0, 2))
        fi = np.concatenate(self.true_fi) if self.true_fi else np.zeros(0, np.int64)
        col = np.concatenate(self.true_col) if self.true_col else np.zeros(0, np.int64)
        true_px, true_m = scene.px[fi, col], scene.world[fi, col]
        pred_m = pixel_to_world(pred_px, scene.homography)
        out: Rows = {}
        for name in COLUMNS:
            if name in INT_COLUMNS:
                out[name] = np.concatenate([ints[name], ints[name]])
        out["protocol"] = np.full(2 * n, protocol, dtype=object)
        out["method"] = np.full(2 * n, method, dtype=object)
        out["units"] = np.asarray(["px"] * n + ["m"] * n, dtype=object)
        pred = np.concatenate([pred_px, pred_m])
        true = np.concatenate([true_px, true_m])
        out["pred_x"], out["pred_y"] = pred[:, 0], pred[:, 1]
        out["true_x"], out["true_y"] = true[:, 0], true[:, 1]
        return {k: out[k] for k in COLUMNS}


class ScoredItem(NamedTuple):
    """What a :data:`PredictionSink` is told about one prediction (one (method, ``t0``[, robot])).

    Attributes:
        protocol, method: as in the rows.
        scenario, robot_id: :data:`MISSING` where they do not apply (``full``).
        t0_frame: the prediction frame. frame_index: its index in ``scene.frames``.
        crowd: what the method saw (:func:`~crowdgp.inference.crowd.observe_crowd`).
        scored: ``(N,)`` bool, agents whose truth is scored (the robot only in ``paper``).
        truth_steps: ``(N,)`` number of true future positions (<= the longest horizon).
        prediction: the method's :class:`Prediction` of the longest horizon (``None`` for a
            method that predicts each horizon separately).
    """

    protocol: str
    method: str
    scenario: int
    robot_id: int
    t0_frame: int
    frame_index: int
    crowd: object
    scored: NDArray[np.bool_]
    truth_steps: NDArray[np.int64]
    prediction: object


#: called once per prediction with a :class:`ScoredItem` (e.g. to keep Monte Carlo samples)
PredictionSink = Callable[[ScoredItem], None]


def _predict_horizons(predictor: Predictor, crowd, horizons: Sequence[int], key):
    """``({H: (H, N, 2) mean_px}, Prediction of the longest H or None)``, reusing one rollout
    when the method allows it."""
    if predictor.horizon_independent:
        hmax = max(horizons)
        pred = predictor.predict(crowd, hmax, key)
        mean = _checked(predictor, pred.mean_px, hmax, crowd)
        return {h: mean[:h] for h in horizons}, pred
    many = getattr(predictor, "predict_horizons", None)  # every horizon in one call (IGP)
    preds = many(crowd, tuple(horizons), key) if many is not None else {h: predictor.predict(crowd, h, key) for h in horizons}
    means = {h: _checked(predictor, preds[h].mean_px, h, crowd) for h in horizons}
    return means, None


def _checked(predictor: Predictor, mean, horizon: int, crowd) -> NDArray[np.float64]:
    mean = np.asarray(mean, dtype=np.float64)
    if mean.ndim != 3 or mean.shape[0] < horizon or mean.shape[1:] != (crowd.num_agents, 2):
        raise ValueError(
            f"method {predictor.name!r}: mean_px must be ({horizon}, {crowd.num_agents}, 2) at "
            f"frame {crowd.frame}, got {mean.shape}"
        )
    return mean[:horizon]


def paper_items(scene: Scene, scenarios: Iterable[Scenario], config: Config):
    """Scored (scenario, robot id, robot column, frame index) of the ``paper`` protocol, in order."""
    out = []
    for sc in scenarios:
        lo = scene.frame_index(sc.first_frame)
        hi = scene.frame_index(sc.last_frame)
        for robot in sc.ped_ids:
            col = scene.ped_index(int(robot))
            for fi in range(max(lo, 1), hi + 1):
                if not (scene.present[fi, col] and scene.present[fi - 1, col]):
                    continue
                if len(future_px(scene, col, fi, 1)) == 0:
                    continue
                out.append((sc, int(robot), col, fi))
    return out


def evaluate_paper(
    scene: Scene,
    predictor: Predictor,
    scenarios: Sequence[Scenario],
    config: Config,
    *,
    progress: bool = True,
    sink: PredictionSink | None = None,
) -> tuple[Rows, int]:
    """Rows of the ``paper`` protocol for one method and the number of scored pairs."""
    goals = true_goals(scene, scene.ped_ids, config.goal_heading_steps, config.goal_stop_rule)
    hmax = config.max_horizon
    acc = _Collector()
    items = paper_items(scene, scenarios, config)
    for sc, robot, col, fi in tqdm(items, desc=f"paper:{predictor.name}", disable=not progress):
        t0 = int(scene.frames[fi])
        goal = int(goals[col])
        if goal < 0:
            raise DataError(scene.source / "obsmat.txt", f"robot {robot} has no true goal")
        crowd = observe_crowd(scene, t0, universe=sc.ped_ids, robot=robot, robot_goal=goal)
        key = prediction_key(config.predict_seed, predictor.name, "paper", sc.index, robot, t0)
        truth_len = len(future_px(scene, col, fi, hmax))
        means, pred = _predict_horizons(predictor, crowd, config.horizons, key)
        for h, mean in means.items():
            acc.add(h, sc.index, robot, robot, t0, mean[:, crowd.robot], fi, col, min(h, truth_len))
        acc.pairs += 1
        if sink is not None:
            scored = np.zeros(crowd.num_agents, bool)
            scored[crowd.robot] = True
            steps = np.zeros(crowd.num_agents, np.int64)
            steps[crowd.robot] = truth_len
            sink(ScoredItem("paper", predictor.name, sc.index, robot, t0, int(fi), crowd, scored, steps, pred))
    return acc.rows("paper", predictor.name, scene), acc.pairs


def full_frames(scene: Scene, config: Config) -> NDArray[np.int64]:
    """Frame indices of the ``full`` protocol: the test part, where someone is predicted and
    has a future."""
    start = scene.frame_index(train_split(scene, config.num_train).test_start_frame)
    return predictable_frames(scene, range(max(start, 1), len(scene.frames), config.full_frame_stride))


def predictable_frames(scene: Scene, frame_indices: Iterable[int]) -> NDArray[np.int64]:
    """The frame indices (each >= 1) of ``frame_indices`` where someone observed there and the
    step before has a true position after it."""
    out = []
    for fi in frame_indices:
        cols = np.flatnonzero(scene.present[fi] & scene.present[fi - 1])
        if any(len(future_px(scene, c, fi, 1)) for c in cols):
            out.append(fi)
    return np.asarray(out, np.int64)


def evaluate_full(
    scene: Scene, predictor: Predictor, config: Config, *, progress: bool = True,
    sink: PredictionSink | None = None, frame_indices: Sequence[int] | None = None,
) -> tuple[Rows, int]:
    """Rows of the ``full`` protocol for one method and the number of scored pairs.

    ``frame_indices``: the prediction frames (indices into ``scene.frames``); default
    :func:`full_frames`, the test part (other frames: the time folds of
    :mod:`crowdgp.analysis.benchmark_training`).
    """
    hmax = config.max_horizon
    acc = _Collector()
    frames = full_frames(scene, config) if frame_indices is None else frame_indices
    for fi in tqdm(frames, desc=f"full:{predictor.name}", disable=not progress):
        fi = int(fi)
        t0 = int(scene.frames[fi])
        crowd = observe_crowd(scene, t0)
        key = prediction_key(config.predict_seed, predictor.name, "full", MISSING, MISSING, t0)
        cols = [scene.ped_index(int(a)) for a in crowd.agent_ids]
        truth_len = [len(future_px(scene, c, fi, hmax)) for c in cols]
        means, pred = _predict_horizons(predictor, crowd, config.horizons, key)
        for h, mean in means.items():
            for i, (aid, col, m) in enumerate(zip(crowd.agent_ids, cols, truth_len)):
                if m:
                    acc.add(h, MISSING, MISSING, int(aid), t0, mean[:, i], fi, col, min(h, m))
        acc.pairs += sum(1 for m in truth_len if m)
        if sink is not None:
            steps = np.asarray(truth_len, np.int64)
            sink(ScoredItem("full", predictor.name, MISSING, MISSING, t0, int(fi), crowd, steps > 0, steps, pred))
    return acc.rows("full", predictor.name, scene), acc.pairs


def evaluate(
    scene: Scene,
    predictors: Sequence[Predictor],
    config: Config,
    *,
    protocols: Sequence[str] = PROTOCOLS,
    scenarios: Sequence[Scenario] | None = None,
    progress: bool = True,
    sink: PredictionSink | None = None,
) -> Evaluation:
    """Run every method through every protocol; rows in the order (protocol, method, loop).

    Args:
        scene: the scene (its test part is evaluated).
        predictors: the methods (distinct ``name``\\ s).
        config: horizons, seeds, scenario rule.
        protocols: a subset of :data:`PROTOCOLS`.
        scenarios: the ``paper`` scenarios (default :func:`select_scenarios`).
        progress: show a tqdm bar per method and protocol.
        sink: called with a :class:`ScoredItem` after every prediction (the Monte Carlo samples
            behind the sample-based metrics are kept this way, :mod:`crowdgp.analysis.samples`).
    """
    unknown = set(protocols) - set(PROTOCOLS)
    if unknown:
        raise ValueError(f"unknown protocols {sorted(unknown)}; choose from {PROTOCOLS}")
    names = [p.name for p in predictors]
    if len(set(names)) != len(names):
        raise ValueError(f"method names must be distinct, got {names}")
    if "paper" in protocols and scenarios is None:
        scenarios = select_scenarios(scene, config)
    parts, pairs = [], {}
    for protocol in PROTOCOLS:
        if protocol not in protocols:
            continue
        for predictor in predictors:
            if protocol == "paper":
                rows, n = evaluate_paper(scene, predictor, scenarios, config, progress=progress, sink=sink)
            else:
                rows, n = evaluate_full(scene, predictor, config, progress=progress, sink=sink)
            parts.append(rows)
            pairs[(protocol, predictor.name)] = n
    return Evaluation(
        rows=concat_rows(parts),
        reused_rollout={p.name: bool(p.horizon_independent) for p in predictors},
        num_pairs=pairs,
        scenarios=tuple(scenarios or ()),
    )


def empty_rows() -> Rows:
    out: Rows = {}
    for name in COLUMNS:
        if name in STR_COLUMNS:
            out[name] = np.zeros(0, dtype=object)
        elif name in INT_COLUMNS:
            out[name] = np.zeros(0, np.int64)
        else:
            out[name] = np.zeros(0, np.float64)
    return out


def concat_rows(parts: Sequence[Rows]) -> Rows:
    if not parts:
        return empty_rows()
    return {k: np.concatenate([p[k] for p in parts]) for k in COLUMNS}


# --- predictions.csv(.gz) ---------------------------------------------------------------------


#: gzip level of predictions.csv.gz: level 1 writes 9x faster than 6 (measured on 43 MB of rows:
#: 1.8 s vs 16.1 s on the loaded 2-core machine) for a 10 % larger file
COMPRESS_LEVEL = 1


@contextlib.contextmanager
def _open_text(path: Path, mode: str, compresslevel: int = COMPRESS_LEVEL) -> Iterator[io.TextIOBase]:
    """Text handle on ``path``; gzip (header ``mtime=0``, no file name) when it ends in .gz."""
    if path.suffix == ".gz":
        with (
            open(path, mode + "b") as raw,
            gzip.GzipFile(
                filename="", mode=mode + "b", fileobj=raw, mtime=0, compresslevel=compresslevel
            ) as gz,
            io.TextIOWrapper(gz, encoding="utf-8", newline="") as fh,
        ):
            yield fh
    else:
        with open(path, mode, encoding="utf-8", newline="") as fh:
            yield fh


def _column_text(name: str, values: NDArray) -> list[str]:
    """The text of every value of one column, each distinct value formatted once.

    Floats with ``repr`` (shortest text that reads back to the same double); ``scenario`` and
    ``robot_id`` empty where :data:`MISSING`. Values repeat a lot (the truth of a point appears
    once per method and horizon, a cut rollout once per horizon), so formatting the distinct values
    and indexing is several times faster than formatting every row.
    """
    values = np.asarray(values)
    if len(values) == 0:
        return []
    uniq, inverse = np.unique(values, return_inverse=True)
    if name in STR_COLUMNS:
        text = [str(v) for v in uniq.tolist()]
    elif name in ("scenario", "robot_id"):
        text = ["" if v == MISSING else str(v) for v in uniq.tolist()]
    else:  # ints: str; floats: repr (NaN sorts last and formats as 'nan', as csv.writer does)
        text = [repr(v) if isinstance(v, float) else str(v) for v in uniq.tolist()]
    out = np.asarray(text, dtype=object)[inverse.reshape(-1)]
    if values.dtype.kind == "f":  # 0.0 and -0.0 are one "distinct" value but two texts
        zero = np.flatnonzero(values == 0.0)
        out[zero] = [repr(v) for v in values[zero].tolist()]
    return out.tolist()


HEADER = ",".join(COLUMNS) + "\n"


def _gzip_member(text: str) -> bytes:
    """``text`` as one gzip member (header ``mtime=0``, no file name): the same bytes every time."""
    buf = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buf, mtime=0, compresslevel=COMPRESS_LEVEL) as gz:
        gz.write(text.encode("utf-8"))
    return buf.getvalue()


def write_predictions(path: str | Path, rows: Rows, *, chunk: int = 200_000) -> None:
    """Write ``predictions.csv`` (or ``.csv.gz``, byte-identical on reruns) atomically.

    Floats are written with ``repr`` (shortest text that reads back to the same double), so a
    table recomputed from the file equals the one computed in memory. Rows are formatted in
    chunks of ``chunk`` (each distinct value once, :func:`_column_text`) and handed to the (gzip)
    stream as one block each. A ``.gz`` file holds the header line as its own gzip member, then
    the rows as a second one (any gzip reader reads the members as one stream), so that
    :func:`concat_predictions` can join files without recompressing them.
    """
    path = Path(path)
    n = len(rows[COLUMNS[0]])
    gz = path.suffix == ".gz"
    # the temporary file ends like path (.gz or not), so _open_text picks the same format
    with atomic_path(path) as tmp:
        if gz:
            tmp.write_bytes(_gzip_member(HEADER))
        with _open_text(tmp, "a" if gz else "w") as fh:
            if not gz:
                fh.write(HEADER)
            for lo in range(0, n, chunk):
                cols = [_column_text(name, rows[name][lo : lo + chunk]) for name in COLUMNS]
                buf = io.StringIO()
                csv.writer(buf, lineterminator="\n").writerows(zip(*cols))
                fh.write(buf.getvalue())


def concat_predictions(path: str | Path, parts: Sequence[str | Path]) -> None:
    """Write ``path`` (``.csv.gz``) as the rows of every file of ``parts`` in order, atomically.

    Each part must be a ``.csv.gz`` written by :func:`write_predictions`: its rows member is
    copied byte for byte after one header member, so the result reads exactly like
    ``write_predictions(path, concat_rows([read_predictions(p) for p in parts]))`` without
    parsing or recompressing anything (seconds instead of tens of seconds).

    Raises:
        DataError: a part that does not start with :func:`write_predictions`' header member.
    """
    path = Path(path)
    head = _gzip_member(HEADER)
    with atomic_path(path) as tmp, open(tmp, "wb") as out:
        out.write(head)
        for part in parts:
            data = Path(part).read_bytes()
            if not data.startswith(head):
                raise DataError(Path(part), "not a predictions file of this crowdgp version (header member)", 1)
            out.write(data[len(head):])


def read_predictions(path: str | Path) -> Rows:
    """Read a ``predictions.csv(.gz)`` back into columnar rows (empty ids become ``-1``).

    Raises:
        DataError: a header other than :data:`COLUMNS`, or a malformed value.
    """
    path = Path(path)
    with _open_text(path, "r") as fh:
        reader = csv.reader(fh)
        header = tuple(next(reader, ()))
        if header != COLUMNS:
            raise DataError(path, f"expected columns {list(COLUMNS)}, found {list(header)}", 1)
        data = list(reader)
    if not data:
        return empty_rows()
    bad = [i for i, r in enumerate(data) if len(r) != len(COLUMNS)]
    if bad:
        raise DataError(
            path, f"expected {len(COLUMNS)} fields, found {len(data[bad[0]])}", bad[0] + 2
        )
    table = list(zip(*data))
    out: Rows = {}
    try:
        for name, values in zip(COLUMNS, table):
            if name in STR_COLUMNS:
                out[name] = np.asarray(values, dtype=object)
            elif name in ("scenario", "robot_id"):
                out[name] = np.asarray([MISSING if v == "" else int(v) for v in values], np.int64)
            elif name in INT_COLUMNS:
                out[name] = np.asarray(values, dtype=np.int64)
            else:
                out[name] = np.asarray(values, dtype=np.float64)
    except ValueError as exc:
        raise DataError(path, f"column {name}: {exc}") from None
    return out
