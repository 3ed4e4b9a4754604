"""From parsed command-line arguments to the objects the commands use: the config, the number of
worker processes, the scene. Shared by :mod:`crowdgp.cli` and :mod:`crowdgp.commands`."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from crowdgp.config import Config, quick_config
from crowdgp.errors import CrowdGPError


def load_config(args: argparse.Namespace, defaults: dict | None = None) -> Config:
    """``Config()`` (``quick_config()`` with ``--quick``), then ``defaults`` (a command's own
    defaults), then ``--config`` and ``--set``."""
    config = quick_config() if getattr(args, "quick", False) else Config()
    if defaults:
        config = config.replace(**defaults)
    if getattr(args, "config", None):
        config = config.replace(**json.loads(Path(args.config).read_text()))
    overrides = {}
    for item in getattr(args, "set", None) or []:
        if "=" not in item:
            raise CrowdGPError(f"--set expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    if overrides:
        overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
        config = config.replace(**overrides)
    return config


def jobs(args) -> int:
    """``--jobs`` (worker processes), default the CPU count capped at 4 (memory: a worker holds
    its own compiled programs, 0.5-3 GB)."""
    jobs = args.jobs if getattr(args, "jobs", None) is not None else min(os.cpu_count() or 1, 4)
    if jobs < 1:
        raise CrowdGPError(f"--jobs must be at least 1, got {jobs}")
    return jobs


def scene(args, config):
    """The scene of ``--data`` (or the default lookup, :func:`crowdgp.datapaths.locate_scene`)."""
    from crowdgp.datapaths import locate_scene
    from crowdgp.scene import read_scene

    return read_scene(locate_scene(args.data), seconds_per_step=config.seconds_per_step)
