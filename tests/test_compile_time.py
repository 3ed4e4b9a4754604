"""Compile time per stage: JAX's trace / lower / compile events summed over a block."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from crowdgp import compile_time


def _program(scale: float):
    @jax.jit
    def f(x):
        return jnp.sin(x) * scale + jnp.cumsum(x)

    return f


def test_a_new_program_is_traced_lowered_and_compiled_once():
    f = _program(1.25)
    x = jnp.arange(7.0)
    with compile_time.measured() as first:
        f(x).block_until_ready()
    assert set(first) == set(compile_time.KEYS)
    assert first["programs"] >= 1 and first["compile_s"] > 0 and first["trace_s"] > 0
    assert first["lower_s"] > 0
    with compile_time.measured() as again:  # the same shapes: nothing new
        f(x).block_until_ready()
    assert again["programs"] == 0 and again["trace_s"] == 0 and again["compile_s"] == 0
    with compile_time.measured() as outer:
        with compile_time.measured() as inner:
            f(jnp.arange(9.0)).block_until_ready()  # a new shape compiles again
    assert inner["programs"] >= 1 and outer["programs"] >= inner["programs"]


def test_programs_dropped_from_memory_come_back_from_the_persistent_cache():
    # the suite runs with the persistent cache on (conftest): a dropped program is loaded
    f = _program(2.5)
    x = jnp.arange(5.0)
    want = np.asarray(f(x))
    jax.clear_caches()
    with compile_time.measured() as seconds:
        got = np.asarray(f(x))
    np.testing.assert_array_equal(got, want)
    assert seconds["cache_hits"] >= 1 and seconds["cache_load_s"] > 0
    assert seconds["compile_s"] >= seconds["cache_load_s"]


def test_difference_rounds_seconds_and_keeps_counts_whole():
    before = dict.fromkeys(compile_time.KEYS, 0.0)
    after = dict(before, trace_s=1.23456, programs=3, cache_hits=1)
    d = compile_time.difference(after, before)
    assert d["trace_s"] == 1.235 and d["programs"] == 3 and isinstance(d["programs"], int)
