"""How a crowdgp worker process is set up, as the CLI sets itself up: JAX on the CPU in float64,
one BLAS thread, the compilation cache, and one XLA thread when the workers fill the cores. Used
by the local process pool and the Dask workers of :mod:`crowdgp.executors`, and by the
single-process paths that limit BLAS themselves."""

from __future__ import annotations

import os

#: XLA flags of a worker that shares the machine's cores with as many other workers: one compute
#: thread. Without them XLA's CPU client gives every worker a thread pool as wide as the machine
#: and the workers oversubscribe the cores: ``crowdgp reproduce`` (2 workers, 2 cores, cache
#: filled) took 161 s without and 134 s with them, its outputs byte-identical.
SINGLE_THREAD_XLA_FLAGS = ("--xla_cpu_multi_thread_eigen=false", "intra_op_parallelism_threads=1")


def add_single_thread_xla_flags() -> None:
    """Add :data:`SINGLE_THREAD_XLA_FLAGS` to ``$XLA_FLAGS`` (each once, the environment's own
    flags kept). XLA reads them when the process's first computation starts its CPU backend."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    os.environ["XLA_FLAGS"] = " ".join(flags + [f for f in SINGLE_THREAD_XLA_FLAGS if f not in flags])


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
        add_single_thread_xla_flags()
    import crowdgp
    from crowdgp import compile_cache

    crowdgp.enable_x64()
    if cache_dir:
        compile_cache.enable(cache_dir)
    blas_one_thread()
