"""JAX's persistent compilation cache as the CLI sets it up (:mod:`crowdgp.compile_cache`)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from crowdgp.compile_cache import ENV, cache_dir


def test_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(ENV, str(tmp_path / "mine"))
    assert cache_dir() == tmp_path / "mine"
    for off in ("off", "OFF", "0", "", "false", "no"):
        monkeypatch.setenv(ENV, off)
        assert cache_dir() is None, off
    monkeypatch.delenv(ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "crowdgp" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cache_dir() == Path.home() / ".cache" / "crowdgp" / "jax"


SCRIPT = """
import jax, jax.numpy as jnp
from crowdgp import compile_cache
folder = compile_cache.enable()
print(folder, compile_cache.active())
print(float(jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)(jnp.arange(7.0)).sum()))
"""


@pytest.mark.parametrize("setting", ["folder", "off"])
def test_a_process_writes_its_compiled_programs_there_or_nowhere(tmp_path, setting):
    """In a fresh process (JAX sets its cache up once per process): ``enable`` points JAX at the
    folder and a compiled program lands in it; with the cache off nothing is written and the
    result is the same."""
    folder = tmp_path / "jaxcache"
    env = dict(os.environ, JAX_PLATFORMS="cpu", **{ENV: str(folder) if setting == "folder" else "off"})
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    first, value = proc.stdout.splitlines()[-2:]
    assert float(value) == pytest.approx(3.0 * float(np.sin(np.arange(7.0)).sum()) + 7.0, rel=1e-6)
    if setting == "folder":
        assert first == f"{folder} {folder}"
        assert any(p.is_file() for p in folder.rglob("*"))
    else:
        assert first == "None None"
        assert not folder.exists()
