"""JAX's persistent compilation cache for the ``crowdgp`` command.

Compilation dominates a fresh ``crowdgp reproduce``: every padded crowd shape is a new XLA
program (IGP alone compiles 11 shapes on the ``full`` protocol, about 5 s each on the 2-core
machine). JAX can keep compiled programs on disk and reuse them in a later process; its key
covers the program, the JAX/jaxlib version, the backend and the compile options, so a stale entry
is never used (a new version simply compiles again).

Where: ``$CROWDGP_JAX_CACHE`` if set (``off``, ``0`` or empty disables the cache), else
``$XDG_CACHE_HOME/crowdgp/jax`` (default ``~/.cache/crowdgp/jax``). Only the CLI turns it on
(:func:`enable`); importing the library changes no JAX setting. Results do not depend on it: a
cached program is the same program.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV = "CROWDGP_JAX_CACHE"
_OFF = ("", "0", "off", "false", "no")


def cache_dir() -> Path | None:
    """The cache folder the environment asks for, or ``None`` when it is switched off."""
    value = os.environ.get(ENV)
    if value is not None:
        return None if value.strip().lower() in _OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "crowdgp" / "jax"


def enable(path: str | Path | None = None) -> Path | None:
    """Point JAX's persistent compilation cache at ``path`` (default :func:`cache_dir`).

    Every program is cached (no minimum compile time): crowdgp's programs take 1-6 s each to
    compile and tens of kilobytes on disk. Returns the folder in use, or ``None`` when the cache
    is off or the folder cannot be created (the run then compiles as usual).
    """
    import jax

    folder = Path(path) if path is not None else cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


def active() -> str | None:
    """The folder JAX's persistent cache writes to in this process, or ``None``."""
    import jax

    return jax.config.jax_compilation_cache_dir or None
