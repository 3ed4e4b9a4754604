"""What every output carries: config, data SHA-256, code version, package versions."""

from __future__ import annotations

import json

import platform
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import crowdgp

PACKAGES = ("jax", "jaxlib", "numpyro", "arviz", "numpy", "scipy", "xarray", "matplotlib")


def code_version() -> str:
    """Package version plus the git commit (with ``-dirty``) when run from a checkout."""
    root = Path(__file__).resolve().parent.parent
    commit = ""
    if (root / ".git").exists():
        try:
            commit = subprocess.run(
                ["git", "-C", str(root), "describe", "--always", "--dirty", "--abbrev=12"],
                capture_output=True, text=True, timeout=5, check=True,
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            commit = ""
    return f"{crowdgp.__version__}+{commit}" if commit else crowdgp.__version__


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def stamp(config: Any, data_hash: str) -> dict[str, Any]:
    """The provenance block saved beside every output."""
    return {
        "config": config.to_dict(),
        "data_sha256": data_hash,
        "code_version": code_version(),
        "crowdgp_version": crowdgp.__version__,
        "packages": package_versions(),
    }


def netcdf_attrs(config: Any, data_hash: str) -> dict[str, str]:
    """:func:`stamp` as netCDF attributes (strings: ``config`` and ``packages`` as JSON)."""
    prov = stamp(config, data_hash)
    return {
        "config": json.dumps(prov["config"], sort_keys=True),
        "data_sha256": data_hash,
        "code_version": prov["code_version"],
        "packages": json.dumps(prov["packages"], sort_keys=True),
    }
