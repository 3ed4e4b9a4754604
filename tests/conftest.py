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

# JAX's persistent compilation cache, where the CLI keeps it (``$CROWDGP_JAX_CACHE``, else the user
# cache; ``off`` disables it): the many small fits of the suite retrace the same programs (a new
# NUTS sampler per fit compiles the same step), and from an empty cache the second compile of a
# program is a cache hit. A cached program is the same program: no result depends on it.
from crowdgp import compile_cache  # noqa: E402

compile_cache.enable()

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
