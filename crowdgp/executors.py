"""Where crowdgp's independent stages run: worker processes on this machine, or a Dask cluster.

The stages that fan out (one method's evaluation in ``crowdgp reproduce``, one GP's NUTS sampler
in ``crowdgp fit --inference nuts``) are plain functions of plain data (paths, JSON, arrays)
whose results do not depend on where or in which order they run. They are submitted to one
:class:`concurrent.futures.Executor` (:func:`open_executor`):

- ``scheduler=None``: the standard library's ``ProcessPoolExecutor`` of ``workers`` spawned
  processes (JAX is not fork-safe), each set up by :func:`crowdgp.workers.init_worker`;
- ``scheduler="tcp://host:8786"``: the workers of a running Dask distributed cluster, through
  ``distributed.Client(...).get_executor()`` (the ``dask`` extra: ``pip install 'crowdgp[dask]'``).
  Each worker is set up by a worker plugin (:mod:`crowdgp.dask_executor`, so that workers that
  join later are too) as a local worker is. A worker that dies mid-stage has its stages
  rescheduled on another by Dask; the stages being pure, the outputs are the same bytes (tested
  with a worker killed mid-stage).

Dask workers must run one task at a time (``dask worker ADDRESS --nthreads 1``): NumPyro's
effect-handler stack is global and JAX tracing is not thread-safe. They must see the data and the
output folder at the same paths as the client (a shared file system) and run the same crowdgp.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from concurrent.futures import Executor

from crowdgp.workers import init_worker, workers_fill_cores

#: ``run.json``'s executor kinds
PROCESS, DASK = "process", "dask"


def describe(workers: int, scheduler: str | None) -> dict:
    """``run.json``'s executor fields: ``{"executor": "process", "workers": N}`` or
    ``{"executor": "dask", "scheduler": address}``."""
    if scheduler:
        return {"executor": DASK, "scheduler": scheduler}
    return {"executor": PROCESS, "workers": int(workers)}


@contextlib.contextmanager
def open_executor(workers: int, scheduler: str | None = None) -> Iterator[Executor]:
    """An executor of ``workers`` spawned local processes, or of the Dask cluster at
    ``scheduler`` (then ``workers`` is ignored: the cluster has its own;
    :mod:`crowdgp.dask_executor`). Leaving on an error cancels the stages not started."""
    with contextlib.ExitStack() as stack:
        if scheduler:
            from crowdgp.dask_executor import connect

            ex = connect(scheduler, stack)
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            from crowdgp import compile_cache

            ex = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=init_worker,
                                     initargs=(compile_cache.active(), workers_fill_cores(workers)))
        try:
            yield ex
        except BaseException:
            ex.shutdown(wait=False, cancel_futures=True)  # queued stages never start
            raise
        ex.shutdown(wait=True)
