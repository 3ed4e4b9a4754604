"""Where stages run (:mod:`crowdgp.executors`): local worker setup (:mod:`crowdgp.workers`), and a Dask cluster on
127.0.0.1 whose workers are set up as local ones and give the same results."""

from __future__ import annotations

import os

import numpy as np
import pytest
from crowdgp import executors, workers
from crowdgp.errors import CrowdGPError


def test_single_thread_worker_adds_the_xla_flags_once(monkeypatch):
    """A worker sharing the cores gets one XLA compute thread; the environment's own flags stay."""
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/dev/null")
    workers.init_worker(None, single_thread=True)
    workers.init_worker(None, single_thread=True)
    flags = os.environ["XLA_FLAGS"].split()
    assert flags[0] == "--xla_dump_to=/dev/null"
    assert sorted(flags[1:]) == sorted(workers.SINGLE_THREAD_XLA_FLAGS)
    monkeypatch.setenv("XLA_FLAGS", "")
    workers.init_worker(None)
    assert os.environ["XLA_FLAGS"] == ""
    assert workers.workers_fill_cores(os.cpu_count() or 1)
    assert workers.workers_fill_cores(4, cores=4) and not workers.workers_fill_cores(3, cores=4)


def test_run_json_names_the_executor():
    assert executors.describe(3, None) == {"executor": "process", "workers": 3}
    assert executors.describe(3, "tcp://127.0.0.1:8786") == {"executor": "dask", "scheduler": "tcp://127.0.0.1:8786"}


def _worker_state(x):
    """What a worker computes with: float64 JAX on the CPU, and a GP-sized Cholesky."""
    import jax
    import jax.numpy as jnp

    a = jnp.asarray(x)
    k = a @ a.T + 3.0 * jnp.eye(a.shape[0])
    return {"x64": bool(jax.config.jax_enable_x64), "platform": jax.default_backend(),
            "dtype": str(jnp.linalg.cholesky(k).dtype), "chol": np.asarray(jnp.linalg.cholesky(k)),
            "pid": os.getpid()}


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=":0", protocol="tcp") as c:
        yield c


def test_dask_workers_are_set_up_as_local_ones(cluster):
    """Through the executor a Dask worker computes in float64 on the CPU, the same bytes as this
    process, in another process."""
    x = np.random.default_rng(0).normal(size=(6, 3))
    with executors.open_executor(1, cluster.scheduler_address) as ex:
        from crowdgp.dask_executor import DaskExecutor

        assert isinstance(ex, DaskExecutor)
        futures = [ex.submit(_worker_state, x) for _ in range(4)]
        states = [f.result(timeout=120) for f in futures]
    here = _worker_state(x)
    for s in states:
        assert s["x64"] and s["platform"] == "cpu" and s["dtype"] == "float64"
        assert s["pid"] != os.getpid()
        assert s["chol"].tobytes() == here["chol"].tobytes()


@pytest.mark.slow
def test_nuts_draws_on_dask_workers_are_the_local_draws(cluster):
    """``fit_nuts(scheduler=...)``: each GP sampled on a Dask worker, the same draws bit for bit
    as in this process, and the posterior records the executor."""
    import jax
    from crowdgp.config import Config
    from crowdgp.inference.nuts_fit import fit_nuts

    from test_nuts import synthetic_goal_data

    gd = synthetic_goal_data(seed=3, n=80)
    kw = dict(key=jax.random.key(5), num_chains=1, num_warmup=30, num_samples=20)
    here = fit_nuts(gd, Config(), workers=1, **kw).posterior
    there = fit_nuts(gd, Config(), scheduler=cluster.scheduler_address, **kw).posterior
    for name in here["posterior"].data_vars:
        assert np.array_equal(here["posterior"][name].values, there["posterior"][name].values), name
    assert there.attrs["executor"] == "dask" and here.attrs["executor"] == "process"


def test_dask_workers_with_several_threads_are_refused():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, host="127.0.0.1",
                                  dashboard_address=":0", protocol="tcp") as c:
        with pytest.raises(CrowdGPError, match="--nthreads 1"):
            with executors.open_executor(1, c.scheduler_address):
                pass


def test_an_unreachable_scheduler_is_a_clear_error(monkeypatch):
    pytest.importorskip("distributed")
    from crowdgp import dask_executor

    monkeypatch.setattr(dask_executor, "CONNECT_TIMEOUT", "2s")
    with pytest.raises(CrowdGPError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:9"):
        with executors.open_executor(1, "tcp://127.0.0.1:9"):
            pass


def _start(argv, **kw):
    import subprocess

    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, **kw)


@pytest.mark.slow
def test_a_worker_killed_mid_stage_is_retried_with_the_same_bytes(eth_dir, tmp_path):
    """A scheduler and two workers started as their own processes (``dask scheduler``, ``dask
    worker --nthreads 1 --no-nanny``); one worker is killed while it evaluates a method. Dask
    reschedules that stage on the other worker and ``reproduce`` ends with the same bytes as a run
    in one process."""
    import json
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    distributed = pytest.importorskip("distributed")
    bindir = Path(sys.executable).parent
    tiny = ["--quick", "--set", "full_frame_stride=200", "--data", str(eth_dir), "--methods", "ours",
            "constant_velocity", "--no-progress"]
    cli = [sys.executable, "-m", "crowdgp.cli", "reproduce", *tiny]
    ref = subprocess.run([*cli, "--out", str(tmp_path / "ref"), "--jobs", "1"], capture_output=True, text=True,
                         timeout=900)
    assert ref.returncode == 0, ref.stderr[-2000:]

    file = tmp_path / "scheduler.json"
    procs = [_start([str(bindir / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                     "--no-dashboard", "--scheduler-file", str(file)])]
    try:
        deadline = time.monotonic() + 120
        while not file.is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        procs += [_start([str(bindir / "dask"), "worker", "--scheduler-file", str(file), "--nthreads", "1",
                          "--no-nanny", "--no-dashboard", "--name", f"w{i}"]) for i in range(2)]
        address = json.loads(file.read_text())["address"]
        with distributed.Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=120)
            run = subprocess.Popen([*cli, "--out", str(tmp_path / "dask"), "--scheduler", address],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            victim, deadline = None, time.monotonic() + 600
            while victim is None and run.poll() is None and time.monotonic() < deadline:
                busy = [w for w, tasks in client.processing().items() if any("run_method" in t for t in tasks)]
                if busy:
                    time.sleep(3.0)  # well inside the stage
                    victim = busy[0]
                time.sleep(0.2)
            assert victim is not None, "no stage started"
            pid = client.run(os.getpid, workers=[victim])[victim]
            os.kill(pid, signal.SIGKILL)
            _, err = run.communicate(timeout=900)
            assert run.returncode == 0, err[-2000:]
            assert len(client.scheduler_info(n_workers=-1)["workers"]) == 1  # the victim is gone
        for name in ("table.csv", "predictions.csv.gz", "samples.nc", "scenarios.csv"):
            assert (tmp_path / "dask" / name).read_bytes() == (tmp_path / "ref" / name).read_bytes(), name
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=30)
