"""Where a scene is found.

In order: an explicit ``--data DIR``; the environment variable ``CROWDGP_DATA``; the user cache
where ``crowdgp data fetch`` put the ETH scene; ``../shared/data/ewap/seq_eth`` beside this
repository (when run from a checkout). The data is never copied into the repository.
"""

from __future__ import annotations

import os
from pathlib import Path

from crowdgp.errors import DataNotFoundError

ENV_VAR = "CROWDGP_DATA"
DEFAULT_SCENE = "seq_eth"


def cache_root() -> Path:
    """The user cache folder of crowdgp (``$XDG_CACHE_HOME/crowdgp`` or ``~/.cache/crowdgp``)."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "crowdgp"


def fetched_scene_dir(scene: str = DEFAULT_SCENE) -> Path:
    """Where ``crowdgp data fetch`` puts a scene."""
    return cache_root() / "ewap" / scene


def repository_scene_dir(scene: str = DEFAULT_SCENE) -> list[Path]:
    """``../shared/data/ewap/<scene>`` relative to the source checkout and to the working folder."""
    here = Path(__file__).resolve().parent.parent
    return [
        here.parent / "shared" / "data" / "ewap" / scene,
        Path.cwd().resolve().parent / "shared" / "data" / "ewap" / scene,
    ]


def candidate_dirs(explicit: str | Path | None = None) -> list[tuple[str, Path]]:
    """Every place looked at, in order, with the reason it is looked at."""
    found: list[tuple[str, Path]] = []
    if explicit is not None:
        found.append(("--data", Path(explicit)))
    if os.environ.get(ENV_VAR):
        found.append((f"${ENV_VAR}", Path(os.environ[ENV_VAR])))
    found.append(("crowdgp data fetch cache", fetched_scene_dir()))
    found.extend(("repository ../shared/data", p) for p in repository_scene_dir())
    return found


def locate_scene(explicit: str | Path | None = None) -> Path:
    """The scene folder to read; a :class:`DataNotFoundError` that says how to get one.

    An explicit folder that does not hold ``obsmat.txt`` is an error by itself (no silent fallback).
    """
    if explicit is not None:
        path = Path(explicit)
        if not (path / "obsmat.txt").is_file():
            raise DataNotFoundError(
                f"--data {path}: no obsmat.txt there (expected a scene folder in the ewap layout: "
                "obsmat.txt, H.txt, destinations.txt)"
            )
        return path
    looked = candidate_dirs()
    for _, path in looked:
        if (path / "obsmat.txt").is_file():
            return path
    tried = "\n".join(f"  - {why}: {path}" for why, path in looked)
    raise DataNotFoundError(
        "no scene found. Looked at:\n"
        f"{tried}\n"
        "Get the ETH scene with `crowdgp data fetch`, or pass `--data DIR` / set "
        f"{ENV_VAR}=DIR to a folder in the ewap layout (obsmat.txt, H.txt, destinations.txt)."
    )
