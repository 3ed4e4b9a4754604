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


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """SHA-256 over the path and bytes of every ``.py`` file of the ``crowdgp`` package."""
    import crowdgp

    roots = [Path(p) for p in crowdgp.__path__]
    for sub in ("models", "inference", "analysis"):
        mod = __import__(f"crowdgp.{sub}", fromlist=["__path__"])
        roots += [Path(p) for p in mod.__path__]
    digest = hashlib.sha256()
    for root in sorted(set(roots)):
        for f in sorted(root.glob("*.py")):
            digest.update(f.name.encode())
            digest.update(f.read_bytes())
    return digest.hexdigest()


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
