"""Dense crowds: time and memory of one joint prediction against the crowd's size.

Part of ``crowdgp benchmark`` (the ``crowds`` target). Algorithm 1 with the ETH fit (goals
marginalised, mean grids, S = 100, H = 20) on synthetic crowds that move like real ones
(:func:`dense_crowd`): N = 11, 25, 50, 100, 200, 400 at 1 and 3 people per m^2. At each size,
side by side in one run: the default rollout (a neighbour table rebuilt every step once the
padded crowd has :data:`~crowdgp.models.neighbours.LOCAL_FROM` agents) and the same rollout
counting all pairs, with whether their samples are the same bytes; the peak resident memory of
the process during the calls (sampled every 2 ms); the log-log slope of time against N fitted
from N = 50 on. Two targets come from it: ``predict_n100`` (at most 15 ms) and ``predict_n400``
(at most 60 ms), judged on the denser crowd, the slower of the two.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from crowdgp.config import Config

#: the study's grid
SIZES = (11, 25, 50, 100, 200, 400)
SIZES_QUICK = (11, 50)
DENSITIES = (1.0, 3.0)  # people per m^2
DENSITIES_QUICK = (1.0,)
#: the slope is fitted from this size on
SLOPE_FROM = 50
#: target name -> (N, seconds)
TARGETS = {"predict_n100": (100, 0.015), "predict_n400": (400, 0.060)}
#: walking speed (m/s): mean and spread
SPEED_M_S = (1.3, 0.15)


def dense_crowd(scene, num_agents: int, density: float, *, history: int = 8, seed: int = 0):
    """A crowd of ``num_agents`` walkers at ``density`` people per m^2 in the scene's image.

    Two opposing flows along the world x axis, agents assigned to them at random half and half,
    on a jittered square lattice of spacing ``1 / sqrt(density)`` m centred on the scene's centre;
    speeds ``N(1.3, 0.15)`` m/s (clipped to 0.6-2.0), headings within ``N(0, 0.1)`` rad of the
    flow; ``history`` observed steps at the scene's step length, with 2 cm of position noise.
    Converted to pixels through the scene's homography, as the ETH fit reads them.
    """
    from crowdgp.geometry import pixel_to_world, world_to_pixel
    from crowdgp.inference.crowd import Crowd

    if num_agents < 1 or density <= 0:
        raise ValueError(f"need num_agents >= 1 and density > 0, got {num_agents}, {density}")
    rng = np.random.default_rng(seed)
    spacing = 1.0 / np.sqrt(density)
    side = int(np.ceil(np.sqrt(num_agents)))
    lattice = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:num_agents]
    centre = pixel_to_world(np.nanmean(scene.px[scene.present], axis=0), scene.homography)
    start = centre + spacing * (lattice - (side - 1) / 2.0 + rng.uniform(-0.25, 0.25, (num_agents, 2)))
    flow = np.where(rng.random(num_agents) < 0.5, 0.0, np.pi)
    angle = flow + rng.normal(0.0, 0.1, num_agents)
    speed = np.clip(rng.normal(*SPEED_M_S, num_agents), 0.6, 2.0)
    vel = speed[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1) * scene.seconds_per_step
    steps = np.arange(history) - (history - 1)
    world = start[:, None, :] + steps[None, :, None] * vel[:, None, :]
    world = world + rng.normal(0.0, 0.02, world.shape)
    px = world_to_pixel(world, scene.homography)
    return Crowd(
        agent_ids=np.arange(num_agents), history_px=px, observed=np.ones((num_agents, history), bool),
        others_px=np.zeros((0, history, 2)), others_observed=np.zeros((0, history), bool),
        frames=np.arange(history), robot=None, robot_goal=None, destinations_px=scene.destinations_px,
        homography=scene.homography, seconds_per_step=scene.seconds_per_step,
    )


def _resident_bytes() -> int | None:
    try:
        import os

        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


@contextmanager
def peak_resident(interval_s: float = 0.002):
    """Sample the process's resident memory while the block runs: yields a dict whose
    ``peak_mib`` holds the largest sample (``None`` where ``/proc`` is not there)."""
    out = {"peak_mib": None}
    first = _resident_bytes()
    if first is None:
        yield out
        return
    peak = [first]
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            now = _resident_bytes()
            if now is not None and now > peak[0]:
                peak[0] = now
            stop.wait(interval_s)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    try:
        yield out
    finally:
        stop.set()
        thread.join()
        out["peak_mib"] = peak[0] / 2**20


def loglog_slope(sizes, seconds, from_n: int = SLOPE_FROM) -> float | None:
    """Least-squares slope of ``log(seconds)`` against ``log(N)`` over ``N >= from_n`` (``None``
    with fewer than two such sizes)."""
    sizes, seconds = np.asarray(sizes, float), np.asarray(seconds, float)
    keep = sizes >= from_n
    if keep.sum() < 2:
        return None
    return float(np.polyfit(np.log(sizes[keep]), np.log(seconds[keep]), 1)[0])


def _time(call, repeats: int):
    """First call's seconds, the next ``repeats`` calls' seconds, the last output."""
    t0 = time.perf_counter()
    out = call(0)
    first = time.perf_counter() - t0
    times = []
    for k in range(1, 1 + repeats):
        t0 = time.perf_counter()
        out = call(k)
        times.append(time.perf_counter() - t0)
    return first, times, out


def crowd_scaling(scene, config: Config, fit, *, repeats: int = 5, quick: bool = False,
                  sizes=None, densities=None) -> list[dict]:
    """The study's rows, one per (density, N): median / min / max seconds per prediction (the
    default rollout), the first call apart (compilation), the all-pairs rollout's median beside
    it, whether their samples are the same bytes, the neighbour table's slots and most
    candidates, and the peak resident memory during the default rollout's calls."""
    import jax

    from crowdgp.inference.features import crowd_features
    from crowdgp.inference.ours_predictor import OursPredictor
    from crowdgp.inference.rollout import initial_capacity

    cfg = config.replace(num_samples=100)
    sizes = SIZES_QUICK if quick and sizes is None else (sizes or SIZES)
    densities = DENSITIES_QUICK if quick and densities is None else (densities or DENSITIES)
    horizon = 20
    rows = []
    for density in densities:
        for n in sizes:
            crowd = dense_crowd(scene, n, density)
            local = OursPredictor(fit, cfg)
            pairs = OursPredictor(fit, cfg, neighbours=0)

            def call(pred, k):
                _, out = pred.rollout(crowd, horizon, jax.random.key(k))
                jax.block_until_ready(out.samples)
                return out

            with peak_resident() as mem:
                first, times, out = _time(lambda k: call(local, k), max(3, repeats))
            pair_first, pair_times, _ = _time(lambda k: call(pairs, k), max(2, repeats // 2))
            pair_out = call(pairs, max(3, repeats))  # the key of the default rollout's last call
            same = bool(np.array_equal(np.asarray(out.samples).view(np.uint64),
                                       np.asarray(pair_out.samples).view(np.uint64)))
            feats = crowd_features(crowd, cfg.grid_size, cfg.window_px, max_pairs=cfg.max_pairs)
            rows.append({
                "density_per_m2": density, "N": n, "S": cfg.num_samples, "H": horizon,
                "padded_agents": int(feats.current.shape[0]),
                "neighbour_slots_start": initial_capacity(feats, cfg.window_px),
                "most_candidates": int(out.neighbours_found),
                "median_s": float(np.median(times)), "min_s": float(np.min(times)),
                "max_s": float(np.max(times)), "first_call_s": first,
                "all_pairs_median_s": float(np.median(pair_times)), "all_pairs_first_call_s": pair_first,
                "same_samples_as_all_pairs": same, "peak_resident_mib": mem["peak_mib"],
                "measured_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            })
    return rows


def slopes(rows: list[dict]) -> dict:
    """Per density: the log-log slope of the default and of the all-pairs rollout from
    :data:`SLOPE_FROM` on."""
    out = {}
    for d in sorted({r["density_per_m2"] for r in rows}):
        sel = [r for r in rows if r["density_per_m2"] == d]
        out[str(d)] = {"slope": loglog_slope([r["N"] for r in sel], [r["median_s"] for r in sel]),
                       "all_pairs_slope": loglog_slope([r["N"] for r in sel],
                                                       [r["all_pairs_median_s"] for r in sel])}
    return out


def target_results(rows: list[dict], result) -> list[dict]:
    """``predict_n100`` and ``predict_n400`` from the study's rows (``result``: the benchmark's
    result constructor), judged on the slowest density; nothing for a size the rows lack."""
    out = []
    for name, (n, limit) in TARGETS.items():
        sel = [r for r in rows if r["N"] == n]
        if not sel:
            continue
        worst = max(sel, key=lambda r: r["median_s"])
        times = [worst["min_s"], worst["median_s"], worst["max_s"]]
        out.append(result(
            name, times, "the same rollout counting all pairs", [worst["all_pairs_median_s"]],
            f"<= {1e3 * limit:.0f} ms per call (N={n}, S=100, H=20, the denser crowd)",
            bool(worst["median_s"] <= limit), density_per_m2=worst["density_per_m2"],
            by_density={str(r["density_per_m2"]): r["median_s"] for r in sel},
            same_samples_as_all_pairs=all(r["same_samples_as_all_pairs"] for r in sel),
            peak_memory_mib=worst["peak_resident_mib"]))
    return out


def plot_crowd_scaling(rows: list[dict], path: Path) -> Path:
    from crowdgp.analysis.figures import pyplot, save_figure

    plt = pyplot()
    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(9, 3.4))
    for d in sorted({r["density_per_m2"] for r in rows}):
        sel = sorted((r for r in rows if r["density_per_m2"] == d), key=lambda r: r["N"])
        n = [r["N"] for r in sel]
        ax_t.plot(n, [1e3 * r["median_s"] for r in sel], marker="o", label=f"{d:g}/m$^2$, neighbour table")
        ax_t.plot(n, [1e3 * r["all_pairs_median_s"] for r in sel], marker="x", ls="--",
                  label=f"{d:g}/m$^2$, all pairs")
        if all(r["peak_resident_mib"] is not None for r in sel):
            ax_m.plot(n, [r["peak_resident_mib"] for r in sel], marker="o", label=f"{d:g}/m$^2$")
    for ax, label in ((ax_t, "ms per prediction"), (ax_m, "peak resident MiB")):
        ax.set_xscale("log")
        ax.set_xlabel("agents N")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    ax_t.set_yscale("log")
    fig.suptitle("Algorithm 1 on dense synthetic crowds (S = 100, H = 20)")
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def crowd_markdown(rows: list[dict], figure: str = "crowd_scaling.png") -> list[str]:
    """The section of ``benchmarks.md``."""
    lines = ["## Dense crowds: prediction time and memory against N", "",
             "Algorithm 1 with the ETH fit, S = 100, H = 20, on synthetic crowds of two opposing flows "
             "at about 1.3 m/s (`analysis/benchmark_crowds.py`). Default: each step's grids count each "
             "agent's candidates in a neighbour table; beside it, the same rollout counting all pairs.", "",
             "| density /m^2 | N | padded | median ms [min, max] | all pairs ms | same samples | "
             "slots at start / most candidates | first call s | peak resident MiB |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        mem = "–" if r["peak_resident_mib"] is None else f"{r['peak_resident_mib']:.0f}"
        lines.append(f"| {r['density_per_m2']:g} | {r['N']} | {r['padded_agents']} | "
                     f"{1e3 * r['median_s']:.3g} [{1e3 * r['min_s']:.3g}, {1e3 * r['max_s']:.3g}] | "
                     f"{1e3 * r['all_pairs_median_s']:.3g} | {'yes' if r['same_samples_as_all_pairs'] else 'NO'} | "
                     f"{r['neighbour_slots_start'] or 'all pairs'} / {r['most_candidates']} | "
                     f"{r['first_call_s']:.2f} | {mem} |")
    s = slopes(rows)
    lines += ["", "Log-log slope of time against N from N = 50 on: " + "; ".join(
        f"{d}/m^2: {v['slope']:.2f} (all pairs {v['all_pairs_slope']:.2f})" for d, v in s.items()
        if v["slope"] is not None and v["all_pairs_slope"] is not None) + ".", "",
        f"![crowd scaling]({figure})"]
    return lines
