"""Test setup: JAX on the CPU in float64; the scene folder beside the repository."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")
# small matrices: BLAS threads only add contention (see crowdgp.cli.main)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

if os.environ.get("PYTEST_XDIST_WORKER"):  # workers share the cores: one XLA thread each
    from crowdgp.workers import add_single_thread_xla_flags

    add_single_thread_xla_flags()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

REPO = Path(__file__).resolve().parent.parent
SHARED_SCENE = REPO.parent / "shared" / "data" / "ewap" / "seq_eth"


@pytest.fixture(scope="session")
def eth_dir() -> Path:
    """The real ETH scene (read-only); tests that need it skip loudly when it is absent."""
    path = Path(os.environ.get("CROWDGP_DATA", SHARED_SCENE))
    if not (path / "obsmat.txt").is_file():
        pytest.skip(f"ETH scene not found at {path}")
    return path


@pytest.fixture(scope="session")
def eth_scene(eth_dir):
    from crowdgp.scene import read_scene

    return read_scene(eth_dir)


@pytest.fixture(scope="session", autouse=True)
def _one_persistent_cache():
    """The test processes (one per pytest-xdist worker) and the CLI subprocesses share one
    persistent compilation cache (``$CROWDGP_JAX_CACHE``, else the CLI's default folder), so a
    program compiled by one module is loaded by the others. The CLI's own ``enable`` is a no-op
    here: in-process CLI calls use the cache this fixture set up."""
    from crowdgp import compile_cache

    compile_cache.enable()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(compile_cache, "enable", lambda path=None: None)
        yield


def _mapped_regions() -> int:
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:  # not Linux
        return 0


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_code(request):
    """Drop JAX's compiled executables after each test module. XLA's CPU client maps three memory
    regions per executable and never unmaps them while they are cached; the whole suite compiles
    tens of thousands in one process, past Linux's default ``vm.max_map_count`` (65530), where
    XLA fails with "Failed to materialize symbols". ``$CROWDGP_TEST_MAPS_LOG``: a file to which
    each module appends its name and the mapped regions before and after."""
    yield
    log = os.environ.get("CROWDGP_TEST_MAPS_LOG")
    before = _mapped_regions() if log else None
    jax.clear_caches()
    if log:
        with open(log, "a") as f:
            f.write(f"{request.module.__name__} {before} {_mapped_regions()}\n")
