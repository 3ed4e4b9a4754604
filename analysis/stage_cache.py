"""Resumable stages of ``crowdgp reproduce``: a finished stage is reused while its inputs stand.

A stage writes its outputs (atomically) and then a manifest ``<out>/.stages/<stage>.json`` with
its *key* and the SHA-256 of every output. A later run reuses the stage when the manifest exists,
its key equals the new key and every output still has its recorded hash; otherwise the stage is
recomputed. The key is the SHA-256 of the config (JSON), the data SHA-256, the *source hash*
(every ``.py`` file of the installed ``crowdgp`` package, so an edited checkout invalidates
everything even where ``git describe`` still reads ``-dirty``) and the stage's own inputs (method
name, protocols, the posterior file's hash, ...).

The manifest is written last, so a run killed inside a stage leaves no manifest for it (that
stage runs again); outputs are whole files thanks to :mod:`crowdgp.atomic`. Stale temporary
files of a killed run (``.<name>.*.tmp*``) are removed when a new run opens the folder.
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path
from typing import Any

from crowdgp.atomic import write_text
from crowdgp.scene import sha256_file

MANIFEST_DIR = ".stages"


_ROOT = __name__.split(".")[0]  # the installed package


def package_sources(package: str = _ROOT) -> list[tuple[str, Path]]:
    """``(module name, file)`` of every module of ``package`` and its subpackages, recursively,
    wherever each subpackage's folder is (the source tree maps ``crowdgp.models`` to ``models/``,
    so the folders are found through each package's import spec)."""
    import importlib.util
    import pkgutil

    spec = importlib.util.find_spec(package)  # imports the parents only, never runs the module
    out = [(package, Path(spec.origin))]
    subpackages = {f"{package}.{name}" for name in _LAYERS} if package == _ROOT else set()
    for info in pkgutil.iter_modules(spec.submodule_search_locations, package + "."):
        if info.ispkg:
            subpackages.add(info.name)
        else:
            out.append((info.name, Path(importlib.util.find_spec(info.name).origin)))
    for name in sorted(subpackages):
        out += package_sources(name)
    return sorted(out)


#: the layers under ``crowdgp`` whose folders sit beside it in a source tree (an editable install
#: does not list them among ``crowdgp``'s modules)
_LAYERS = ("models", "inference", "analysis")


def _hash_sources(sources: list[tuple[str, Path]]) -> str:
    digest = hashlib.sha256()
    for name, path in sources:
        digest.update(name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """SHA-256 over the module name and bytes of every ``.py`` file of the ``crowdgp`` package,
    recursively (:func:`package_sources`): an edit anywhere in the code invalidates every stage."""
    return _hash_sources(package_sources())


class StageCache:
    """Manifests of the finished stages of one output folder.

    Args:
        out: the output folder. base: inputs shared by every stage (config JSON, data hash).
        enabled: ``False`` ignores every manifest (``--no-resume``), but still writes them.
        clean: remove stale temporary files of a killed run (the run's own process does; a
            worker process of the same run must not, it would remove a sibling's files).
    """

    def __init__(self, out: Path, base: dict[str, Any], *, enabled: bool = True, clean: bool = True):
        self.out = Path(out)
        self.base = dict(base, source=source_hash())
        self.enabled = enabled
        self.reused: list[str] = []
        if not clean:
            return
        for stale in self.out.glob(".*.tmp*"):
            stale.unlink(missing_ok=True)
        for stale in (self.out / MANIFEST_DIR).glob(".*.tmp*"):
            stale.unlink(missing_ok=True)

    def key(self, stage: str, **inputs: Any) -> str:
        text = json.dumps({"stage": stage, "base": self.base, "inputs": inputs}, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()

    def _manifest(self, stage: str) -> Path:
        return self.out / MANIFEST_DIR / f"{stage}.json"

    def lookup(self, stage: str, key: str) -> dict | None:
        """The stage's stored payload if it can be reused, else ``None``."""
        path = self._manifest(stage)
        if not self.enabled or not path.is_file():
            return None
        try:
            manifest = json.loads(path.read_text())
        except (OSError, ValueError):
            return None
        if manifest.get("key") != key:
            return None
        for rel, digest in manifest.get("outputs", {}).items():
            f = self.out / rel
            if not f.is_file() or sha256_file(f) != digest:
                return None
        self.reused.append(stage)
        return manifest.get("payload", {})

    def store(self, stage: str, key: str, outputs: list[Path], payload: dict | None = None) -> None:
        """Record a finished stage (after its outputs are written)."""
        rels = {str(Path(o).resolve().relative_to(self.out.resolve())): sha256_file(Path(o)) for o in outputs}
        manifest = {"stage": stage, "key": key, "outputs": rels, "payload": payload or {}}
        write_text(self._manifest(stage), json.dumps(manifest, indent=1, sort_keys=True) + "\n")
