"""The full run: MAP fit time and errors against the number of training pedestrians.

Writes ``fit_time_scaling.csv``, ``training_size_errors.csv``, ``training_scaling.png`` and
``training_scaling.md`` (tables, conditions, what the data shows) into ``reports/benchmarks/``
(or ``--out``); ``benchmarks.md``/``benchmarks.json`` are left alone. The paper's configuration
(:class:`crowdgp.config.Config` defaults), one thread for every fit.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python reports/training_scaling.py [--data DIR] [--out DIR]
        [--k 3] [--stride 5] [--repeats 3] [--max-seconds 60] [--threads 1] [--sizes 10 50 ... all]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=None, help="scene folder (default: as crowdgp finds it)")
    p.add_argument("--out", default=str(Path(__file__).parent / "benchmarks"))
    p.add_argument("--k", type=int, default=3)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--max-seconds", type=float, default=60.0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--sizes", nargs="+", default=None, help="training sizes ('all': every pedestrian; "
                                                            "default 10 50 100 200 all)")
    args = p.parse_args(argv)

    from crowdgp.analysis import benchmark_training as bt
    from crowdgp.analysis.benchmark import machine

    import crowdgp
    from crowdgp.config import Config
    from crowdgp.datapaths import locate_scene
    from crowdgp.provenance import package_versions
    from crowdgp.scene import read_scene

    crowdgp.enable_x64()
    sizes = bt.SIZES if args.sizes is None else tuple(None if v == "all" else int(v) for v in args.sizes)
    config = Config()
    scene = read_scene(locate_scene(args.data), seconds_per_step=config.seconds_per_step)
    started = datetime.datetime.now(datetime.UTC)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    fit_study = bt.fit_time_vs_training(scene, config, sizes, args.repeats, max_seconds=args.max_seconds,
                                        threads=args.threads, progress=True)
    fit_wall = time.perf_counter() - t0
    load1 = os.getloadavg()
    t0 = time.perf_counter()
    errors = bt.error_vs_training(scene, config, args.k, sizes, args.stride, threads=args.threads,
                                  progress=True)
    err_wall = time.perf_counter() - t0
    load2 = os.getloadavg()

    out = Path(args.out)
    paths = bt.write_training_outputs(out, fit_study, errors)
    m = machine()
    given = list(argv if argv is not None else sys.argv[1:])
    given = [Path(a).name if i and given[i - 1] == "--data" else a for i, a in enumerate(given)]
    command = "OPENBLAS_NUM_THREADS=1 .venv/bin/python reports/training_scaling.py " + " ".join(given)
    straddlers = "; ".join(f"fold {f['index']}: {f['straddlers']} ({', '.join(map(str, f['straddler_ids']))})"
                           for f in errors.folds)
    dirty = " + uncommitted changes" if _git("status", "--porcelain") else ""
    folds = "; ".join(f"{f['index']}: {f['first_frame']}..{f['last_frame']}, {f['pool']}, {f['test_peds']}"
                      for f in errors.folds)
    conditions = [
        f"command: `{command.strip()}`",
        f"date: {started.strftime('%Y-%m-%d %H:%M UTC')}; code {_git('rev-parse', '--short', 'HEAD')}{dirty}",
        (f"machine: {m['cores']} cores, {m['cpu']}; shared with another job (load average 1 min: "
         f"{load0[0]:.1f} at the start, {load1[0]:.1f} after the fit-time study, {load2[0]:.1f} at the end); "
         f"`fit_map` with {args.threads} thread(s), `OPENBLAS_NUM_THREADS=1`"),
        "versions: " + ", ".join(f"{k} {v}" for k, v in package_versions().items()),
        (f"scene: {scene.source.name} ({scene.num_peds} pedestrians, {len(scene.frames)} frames "
         f"{scene.frames[0]}..{scene.frames[-1]}), data sha256 {scene.data_hash[:12]}"),
        ("config: the paper's defaults (`Config()`: M = 4, 80 px window, constant mean, flat prior, "
         f"{config.map_restarts} L-BFGS-B restarts, S = {config.num_samples}, "
         f"{config.bootstrap_samples} bootstrap resamples, predict seed {config.predict_seed})"),
        (f"fit time: sizes {', '.join(bt.size_label(n) for n in sizes)}; up to {args.repeats} further calls, "
         f"stopped after {args.max_seconds:g} s of further calls (none when the first call alone took "
         f"longer); wall {fit_wall:.0f} s"),
        (f"errors: k = {errors.k} time folds, frame stride {errors.frame_stride}, H = "
         f"{', '.join(map(str, errors.horizons))}; folds (frames, pool, test pedestrians): {folds}; "
         f"dropped straddlers (ids): {straddlers}; wall {err_wall:.0f} s"),
    ]
    lines = ["# Fit time and errors against the number of training pedestrians", "",
             "## Conditions", ""] + [f"- {c}" for c in conditions] + [""]
    lines += bt.training_markdown(fit_study, errors, figure=paths["figure"].name)
    from crowdgp.atomic import write_text

    write_text(out / "training_scaling.md", "\n".join(lines) + "\n")
    print(json.dumps({"fit_wall_s": fit_wall, "errors_wall_s": err_wall, "out": str(out)}))
    print(bt.fit_time_sentence(fit_study))
    print(bt.error_sentence(errors))
    return 0


if __name__ == "__main__":
    sys.exit(main())
