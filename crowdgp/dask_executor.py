"""The Dask side of :mod:`crowdgp.executors`: a ``concurrent.futures`` executor over the workers
of a running Dask distributed cluster (the ``dask`` extra), each set up as a local worker.

Imported only when a scheduler address is given, so that runs on local processes never import
Dask.
"""

from __future__ import annotations

import contextlib
import os
from collections import Counter
from collections.abc import Callable
from concurrent.futures import Executor, Future
from typing import Any

from crowdgp.errors import CrowdGPError
from crowdgp.workers import init_worker, workers_fill_cores

try:
    from distributed import Client
    from distributed.diagnostics.plugin import WorkerPlugin
except ImportError as exc:  # pragma: no cover - without the dask extra
    raise CrowdGPError("--scheduler needs Dask distributed: pip install 'crowdgp[dask]'") from exc

#: how long a client waits for the scheduler to answer
CONNECT_TIMEOUT = "30s"


class DaskExecutor(Executor):
    """A :class:`concurrent.futures.Executor` over a ``distributed.Client``: every submission is a
    new task (``pure=False``: never merged with an equal one), its future a standard one."""

    def __init__(self, client: Client) -> None:
        self._client = client
        self._inner = client.get_executor(pure=False)
        self._submitted: list[Future] = []

    def submit(self, fn: Callable, /, *args: Any, **kwargs: Any) -> Future:
        fut = self._inner.submit(fn, *args, **kwargs)
        self._submitted.append(fut)
        return fut

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if cancel_futures:
            for fut in self._submitted:
                fut.cancel()  # the wrapped Dask future is cancelled on the cluster
        self._inner.shutdown(wait=wait and not cancel_futures)


def connect(scheduler: str, stack: contextlib.ExitStack) -> DaskExecutor:
    """A :class:`DaskExecutor` on the cluster at ``scheduler``, its client closed by ``stack``.

    Waits for a worker; refuses workers of several threads (NumPyro's effect-handler stack is
    global and JAX tracing is not thread-safe); registers :class:`WorkerSetup` with, for each
    worker, whether the workers of its host fill its cores."""
    try:
        client = Client(scheduler, timeout=CONNECT_TIMEOUT, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise CrowdGPError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from exc
    stack.callback(client.close)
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
    return DaskExecutor(client)


class WorkerSetup(WorkerPlugin):
    """Set up each Dask worker once, as :func:`~crowdgp.workers.init_worker` sets up a local
    one, with the worker's own compilation cache (``$CROWDGP_JAX_CACHE`` where it runs).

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
