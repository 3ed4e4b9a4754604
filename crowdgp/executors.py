"""Where crowdgp's independent stages run: worker processes on this machine, or a Dask cluster.

The stages that fan out (one method's evaluation in ``crowdgp reproduce``, one GP's NUTS sampler
in ``crowdgp fit --inference nuts``) are plain functions of plain data (paths, JSON, arrays)
whose results do not depend on where or in which order they run. They are submitted to one
:class:`concurrent.futures.Executor` (:func:`open_executor`):

- ``scheduler=None``: the standard library's ``ProcessPoolExecutor`` of ``workers`` spawned
  processes (JAX is not fork-safe), each set up by :func:`init_worker`;
- ``scheduler="tcp://host:8786"``: the workers of a running Dask distributed cluster, through
  ``distributed.Client(...).get_executor()`` (the ``dask`` extra: ``pip install 'crowdgp[dask]'``).
  Each worker is set up by :class:`WorkerSetup` (a worker plugin, so workers that join later are
  too) as a local worker is. A worker that dies mid-stage has its stages rescheduled on another
  by Dask; the stages being pure, the outputs are the same bytes (tested with a worker killed
  mid-stage).

Dask workers must run one task at a time (``dask worker ADDRESS --nthreads 1``): NumPyro's
effect-handler stack is global and JAX tracing is not thread-safe. They must see the data and the
output folder at the same paths as the client (a shared file system) and run the same crowdgp.
"""

from __future__ import annotations

import contextlib
import os
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future
from typing import Any

from crowdgp.errors import CrowdGPError

#: ``run.json``'s executor kinds
PROCESS, DASK = "process", "dask"

#: how long a client waits for the scheduler to answer
CONNECT_TIMEOUT = "30s"

#: XLA flags of a worker that shares the machine's cores with as many other workers: one compute
#: thread. Without them XLA's CPU client gives every worker a thread pool as wide as the machine
#: and the workers oversubscribe the cores: ``crowdgp reproduce`` (2 workers, 2 cores, cache
#: filled) took 161 s without and 134 s with them, its outputs byte-identical.
SINGLE_THREAD_XLA_FLAGS = ("--xla_cpu_multi_thread_eigen=false", "intra_op_parallelism_threads=1")


def describe(workers: int, scheduler: str | None) -> dict:
    """``run.json``'s executor fields: ``{"executor": "process", "workers": N}`` or
    ``{"executor": "dask", "scheduler": address}``."""
    if scheduler:
        return {"executor": DASK, "scheduler": scheduler}
    return {"executor": PROCESS, "workers": int(workers)}


def workers_fill_cores(processes: int, cores: int | None = None) -> bool:
    """``True`` when ``processes`` workers at once use every core (then each gets one thread)."""
    return processes >= (cores or os.cpu_count() or 1)


def blas_one_thread():
    """Limit BLAS to one thread (a ``threadpoolctl`` limit, also a context manager); loads
    LAPACK first so that the limit covers it. Our matrices are at most a few hundred rows: BLAS
    threads only add contention (a 132 x 132 Cholesky took 200-500 ms instead of 0.2 ms with two
    threads on a shared 2-core machine)."""
    import jax.numpy as jnp
    from threadpoolctl import threadpool_limits

    jnp.linalg.cholesky(jnp.eye(2)).block_until_ready()  # jaxlib loads scipy's OpenBLAS lazily
    return threadpool_limits(limits=1, user_api="blas")


def init_worker(cache_dir: str | None, single_thread: bool = False) -> None:
    """Set up a crowdgp worker process as the CLI sets itself up: JAX on the CPU in float64, one
    BLAS thread for the worker's life, and the compilation cache folder ``cache_dir`` (the
    parent's; ``None``: no cache). ``single_thread``: XLA computes on one thread
    (:data:`SINGLE_THREAD_XLA_FLAGS`, added to any ``XLA_FLAGS`` of the environment; read when
    the worker's first computation starts JAX's CPU backend, so this must run before it)."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if single_thread:
        flags = os.environ.get("XLA_FLAGS", "").split()
        os.environ["XLA_FLAGS"] = " ".join(flags + [f for f in SINGLE_THREAD_XLA_FLAGS if f not in flags])
    import crowdgp
    from crowdgp import compile_cache

    crowdgp.enable_x64()
    if cache_dir:
        compile_cache.enable(cache_dir)
    blas_one_thread()


@contextlib.contextmanager
def open_executor(workers: int, scheduler: str | None = None) -> Iterator[Executor]:
    """An executor of ``workers`` spawned local processes, or of the Dask cluster at
    ``scheduler`` (then ``workers`` is ignored: the cluster has its own). Leaving on an error
    cancels the stages not started."""
    if scheduler:
        with _dask_executor(scheduler) as ex:
            yield ex
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from crowdgp import compile_cache

    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=init_worker,
                               initargs=(compile_cache.active(), workers_fill_cores(workers)))
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)  # queued stages never start
        raise
    pool.shutdown(wait=True)


class DaskExecutor(Executor):
    """A :class:`concurrent.futures.Executor` over a ``distributed.Client``: every submission is a
    new task (``pure=False``: never merged with an equal one), its future a standard one."""

    def __init__(self, client) -> None:
        self._client = client
        self._inner = client.get_executor(pure=False)

    def submit(self, fn: Callable, /, *args: Any, **kwargs: Any) -> Future:
        return self._inner.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if cancel_futures:
            self._client.cancel(list(self._inner._futures))
        self._inner.shutdown(wait=wait and not cancel_futures)


@contextlib.contextmanager
def _dask_executor(scheduler: str) -> Iterator[DaskExecutor]:
    try:
        from distributed import Client
    except ImportError as exc:
        raise CrowdGPError("--scheduler needs Dask distributed: pip install 'crowdgp[dask]'") from exc
    try:
        client = Client(scheduler, timeout=CONNECT_TIMEOUT, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise CrowdGPError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from exc
    try:
        client.wait_for_workers(1, timeout=60)
        workers = client.scheduler_info(n_workers=-1)["workers"]
        threaded = sorted(a for a, w in workers.items() if w.get("nthreads", 1) != 1)
        if threaded:
            raise CrowdGPError(f"the Dask workers {', '.join(threaded)} run several threads each; crowdgp's "
                               "stages need one task at a time per worker (dask worker ... --nthreads 1)")
        cores = client.run(os.cpu_count)  # {worker address: its host's cores}
        per_host = Counter(w.get("host") for w in workers.values())
        fills = {a: workers_fill_cores(per_host[w.get("host")], cores.get(a)) for a, w in workers.items()}
        client.register_plugin(WorkerSetup(fills), name="crowdgp-worker-setup")
        ex = DaskExecutor(client)
        try:
            yield ex
        except BaseException:
            ex.shutdown(wait=False, cancel_futures=True)
            raise
        ex.shutdown(wait=True)
    finally:
        client.close()


try:  # the plugin's base class, where Dask is installed
    from distributed.diagnostics.plugin import WorkerPlugin as _WorkerPlugin
except ImportError:  # pragma: no cover - without the dask extra
    _WorkerPlugin = object


class WorkerSetup(_WorkerPlugin):
    """Set up each Dask worker once, as :func:`init_worker` sets up a local one, with the worker's
    own compilation cache (``$CROWDGP_JAX_CACHE`` where it runs).

    Args:
        fills: ``{worker address: whether the workers of its host fill its cores}`` when the run
            started (then it computes on one XLA thread); a worker that joins later gets the
            machine's threads.
    """

    def __init__(self, fills: dict[str, bool] | None = None) -> None:
        self.fills = dict(fills or {})

    def setup(self, worker) -> None:
        from crowdgp import compile_cache

        folder = compile_cache.cache_dir()
        init_worker(str(folder) if folder else None, self.fills.get(worker.address, False))
