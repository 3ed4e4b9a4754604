"""Test setup: JAX on the CPU in float64; the scene folder beside the repository."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")
# small matrices: BLAS threads only add contention (see crowdgp.cli.main)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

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
def _no_persistent_cache_in_this_process():
    """The CLI turns JAX's persistent compilation cache on (``crowdgp.compile_cache.enable``);
    called in this long-lived process it made XLA's CPU client write and load executables next to
    hundreds of others, and full runs of the suite failed there twice (an abort inside
    ``executable.serialize()``, then "Failed to materialize symbols"). In-process CLI calls here
    compile as a library user's would; CLI subprocesses keep the cache (``$CROWDGP_JAX_CACHE``)."""
    from crowdgp import compile_cache

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(compile_cache, "enable", lambda path=None: None)
        yield
