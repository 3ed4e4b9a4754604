"""Where a stage's time goes before its programs run: tracing, lowering, compiling, cache loads.

JAX reports, per program, the seconds spent tracing the Python function to a jaxpr, lowering it
to an MLIR module, and compiling it or loading it from the persistent compilation cache
(``jax.monitoring`` duration events; a load is also reported on its own). :func:`measured`
sums them over a block of code in this process::

    with measured() as seconds:
        run_the_stage()
    seconds  # {"trace_s": ..., "lower_s": ..., "compile_s": ..., "cache_load_s": ..., ...}

``compile_s`` includes the loads from the cache (``cache_load_s``, with ``cache_hits`` programs);
``programs`` counts every program compiled or loaded. The sums are per process: stages that run
at the same time in one process would mix (crowdgp runs one stage at a time per process).
"""

from __future__ import annotations

import threading
from contextlib import contextmanager

#: jax.monitoring event -> the key it adds to
_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "compile_s",
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache_load_s",
}
_COUNTED = {"compile_s": "programs", "cache_load_s": "cache_hits"}
KEYS = ("trace_s", "lower_s", "compile_s", "cache_load_s", "programs", "cache_hits")

_totals = dict.fromkeys(KEYS, 0.0)
_lock = threading.Lock()
_listening = False


def _on_duration(event: str, duration: float, **_) -> None:
    key = _EVENTS.get(event)
    if key is None:
        return
    with _lock:
        _totals[key] += float(duration)
        if key in _COUNTED:
            _totals[_COUNTED[key]] += 1


def listen() -> None:
    """Start summing JAX's compile events in this process (once; later calls do nothing)."""
    global _listening
    with _lock:
        if _listening:
            return
        _listening = True
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_on_duration)


def totals() -> dict:
    """The sums so far in this process (seconds, and counts as ints)."""
    with _lock:
        return {k: (int(v) if k in _COUNTED.values() else v) for k, v in _totals.items()}


def difference(after: dict, before: dict) -> dict:
    """``after - before`` per key, seconds rounded to the millisecond."""
    out = {}
    for k in KEYS:
        d = after[k] - before[k]
        out[k] = int(d) if k in _COUNTED.values() else round(d, 3)
    return out


@contextmanager
def measured():
    """Yield a dict that holds, once the block ends, what it spent tracing, lowering, compiling
    and loading programs (:data:`KEYS`)."""
    listen()
    out: dict = {}
    before = totals()
    try:
        yield out
    finally:
        out.update(difference(totals(), before))
