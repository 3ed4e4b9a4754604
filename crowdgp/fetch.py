"""Download the ETH scene: ``crowdgp data fetch``.

Fetches the original archive of the BIWI Walking Pedestrians dataset (``ewap_dataset_full.tgz``,
:data:`crowdgp.config.DEFAULT_FETCH_URL`), takes the ``<scene>/`` folder out of it (at any depth,
e.g. ``ewap_dataset/seq_eth/``), checks the SHA-256 of the files the project reads
(:data:`crowdgp.scene.HASHED_FILES`) against the hashes kept in the package
(``crowdgp/checksums/<scene>.sha256``, ``sha256sum`` format) and puts the folder at the
destination (default :func:`crowdgp.datapaths.fetched_scene_dir`).

Safety and atomicity:

- every member of the archive is checked before anything is written: absolute names, ``..``
  components, symbolic and hard links, devices and FIFOs are refused (the whole archive is);
- files are written by this module (never ``tarfile.extract``), only regular files and folders,
  with plain permissions;
- everything happens in one hidden work folder beside the destination (download, extraction,
  verification), which is removed whatever happens; the verified folder is renamed into place.
  An interrupted or refused fetch leaves the destination as it was; an existing copy is only
  replaced by a verified one, and a destination that is not a scene folder is never replaced.

Standard library only (urllib, tarfile, hashlib, tempfile).
"""

from __future__ import annotations

import contextlib
import gzip
import http.client
import importlib.resources
import lzma
import os
import shutil
import sys
import tarfile
import tempfile
import urllib.error
import urllib.request
import zlib
from pathlib import Path, PurePosixPath, PureWindowsPath

from crowdgp.config import DEFAULT_FETCH_URL
from crowdgp.datapaths import DEFAULT_SCENE, fetched_scene_dir
from crowdgp.errors import CrowdGPError
from crowdgp.scene import HASHED_FILES, sha256_file

__all__ = ["FetchError", "expected_hashes", "fetch_scene", "verify_scene"]

_CHUNK = 1 << 20


class FetchError(CrowdGPError):
    """A download that failed or was refused: HTTP error, truncated or unsafe archive, bad hash."""


def expected_hashes(scene: str = DEFAULT_SCENE) -> dict[str, str]:
    """The SHA-256 kept in the package for each file of :data:`HASHED_FILES` of ``scene``.

    Read from ``crowdgp/checksums/<scene>.sha256`` (lines ``<hex>  <scene>/<file>``).

    Raises:
        FetchError: no checksums are kept for ``scene``, or the file lacks one of the hashes.
    """
    resource = importlib.resources.files("crowdgp").joinpath("checksums", f"{scene}.sha256")
    try:
        text = resource.read_text(encoding="utf-8")
    except (FileNotFoundError, NotADirectoryError):
        raise FetchError(
            f"no checksums are kept for scene {scene!r} (expected crowdgp/checksums/"
            f"{scene}.sha256); only verified scenes can be fetched"
        ) from None
    hashes: dict[str, str] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != 2 or len(fields[0]) != 64:
            raise FetchError(f"crowdgp/checksums/{scene}.sha256, line {lineno}: malformed {line!r}")
        name = PurePosixPath(fields[1].lstrip("*")).name
        hashes[name] = fields[0].lower()
    missing = [name for name in HASHED_FILES if name not in hashes]
    if missing:
        raise FetchError(f"crowdgp/checksums/{scene}.sha256 has no hash for {missing}")
    return {name: hashes[name] for name in HASHED_FILES}


def _mismatches(folder: Path, expected: dict[str, str]) -> list[str]:
    problems = []
    for name, want in expected.items():
        path = folder / name
        if not path.is_file():
            problems.append(f"{name} is missing")
            continue
        got = sha256_file(path)
        if got != want:
            problems.append(f"{name}: SHA-256 mismatch: expected {want}, got {got}")
    return problems


def verify_scene(folder: str | Path, scene: str = DEFAULT_SCENE) -> None:
    """Check the SHA-256 of the files the project reads in an existing scene folder.

    Raises:
        FetchError: naming each file that is missing or differs, with the expected and actual hash.
    """
    folder = Path(folder)
    problems = _mismatches(folder, expected_hashes(scene))
    if problems:
        raise FetchError(f"{folder} is not the published {scene} data:\n  " + "\n  ".join(problems))


def fetch_scene(
    url: str | None = None,
    dest: str | Path | None = None,
    *,
    scene: str = DEFAULT_SCENE,
    timeout: float = 60.0,
    progress: bool = False,
) -> Path:
    """Download the ewap archive, extract ``scene`` safely, verify it, and move it into place.

    Args:
        url: the archive (``.tgz``/``.tar``; ``http(s)://`` or ``file://``). Default
            :data:`crowdgp.config.DEFAULT_FETCH_URL`.
        dest: the scene folder to create or replace. Default
            :func:`crowdgp.datapaths.fetched_scene_dir` of ``scene``.
        scene: the folder to take out of the archive (``seq_eth``); its hashes must be kept in
            ``crowdgp/checksums/<scene>.sha256``.
        timeout: seconds a connection or read may stall before the download fails.
        progress: write download progress to stderr.

    Returns:
        ``dest``, holding the verified scene.

    Raises:
        FetchError: HTTP or network error (names the URL), truncated or corrupt archive, unsafe
            member (names it), no ``<scene>/`` folder in the archive, checksum mismatch (names the
            file and both hashes), or a ``dest`` that exists and is not a scene folder.
    """
    url = DEFAULT_FETCH_URL if url is None else url
    dest = Path(fetched_scene_dir(scene) if dest is None else dest).expanduser().absolute()
    expected = expected_hashes(scene)
    _check_replaceable(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)

    work = Path(tempfile.mkdtemp(prefix=f".{dest.name}.fetch-", dir=dest.parent))
    try:
        archive = work / "archive"
        _download(url, archive, timeout=timeout, progress=progress)
        staged = work / scene
        _extract_scene(archive, url, scene, staged)
        problems = _mismatches(staged, expected)
        if problems:
            raise FetchError(
                f"{url}: the {scene} folder in the archive is not the published data "
                f"(nothing was written to {dest}):\n  " + "\n  ".join(problems)
            )
        _check_replaceable(dest)
        _swap_into_place(staged, dest, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return dest


def _check_replaceable(dest: Path) -> None:
    """Refuse to replace anything but a missing/empty folder or an earlier scene folder."""
    if dest.is_symlink() or (dest.exists() and not dest.is_dir()):
        raise FetchError(f"destination {dest} exists and is not a folder; refusing to replace it")
    if dest.is_dir() and any(dest.iterdir()) and not (dest / "obsmat.txt").is_file():
        raise FetchError(
            f"destination {dest} exists and is not a scene folder (no obsmat.txt); refusing to "
            "replace it — choose an empty or new folder"
        )


def _swap_into_place(staged: Path, dest: Path, work: Path) -> None:
    """Rename ``staged`` onto ``dest``; an existing ``dest`` is moved aside first, then removed."""
    old = None
    if dest.exists():
        old = work / "previous"
        os.replace(dest, old)
    try:
        os.replace(staged, dest)
    except BaseException:
        if old is not None:
            os.replace(old, dest)
        raise


def _download(url: str, target: Path, *, timeout: float, progress: bool) -> None:
    """Stream ``url`` into ``target``; a short body (vs. Content-Length) is an error."""
    from crowdgp import __version__

    request = urllib.request.Request(url, headers={"User-Agent": f"crowdgp/{__version__}"})
    opener = urllib.request.build_opener()  # fresh: proxies as in the environment now
    try:
        response = opener.open(request, timeout=timeout)
    except urllib.error.HTTPError as exc:
        raise FetchError(f"{url}: HTTP error {exc.code} {exc.reason}") from None
    except urllib.error.URLError as exc:
        raise FetchError(f"{url}: cannot download ({exc.reason})") from None
    except (OSError, ValueError, http.client.HTTPException) as exc:
        raise FetchError(f"{url}: cannot download ({exc})") from None
    received = 0
    with response, open(target, "wb") as out:
        length = response.headers.get("Content-Length") if response.headers else None
        total = int(length) if length and length.isdigit() else None
        try:
            while chunk := response.read(_CHUNK):
                out.write(chunk)
                received += len(chunk)
                if progress:
                    _report(received, total)
        except (OSError, http.client.HTTPException) as exc:
            raise FetchError(
                f"{url}: download interrupted after {received} bytes ({type(exc).__name__}: {exc})"
            ) from None
        finally:
            if progress:
                print(file=sys.stderr)
    if total is not None and received != total:
        raise FetchError(f"{url}: truncated download: received {received} of {total} bytes")


def _report(received: int, total: int | None) -> None:
    done = f"{received / 1e6:.1f} MB"
    if total:
        done += f" / {total / 1e6:.1f} MB ({100 * received / total:.0f}%)"
    print(f"\rdownloading {done}", end="", file=sys.stderr, flush=True)


def _member_parts(member: tarfile.TarInfo, url: str) -> tuple[str, ...]:
    """The path components of a safe member; :class:`FetchError` naming an unsafe one."""
    name = member.name
    unsafe = None
    if PurePosixPath(name).is_absolute() or PureWindowsPath(name).drive or name.startswith("\\"):
        unsafe = "absolute path"
    elif ".." in PurePosixPath(name.replace("\\", "/")).parts:
        unsafe = "'..' in path"
    elif member.issym():
        unsafe = f"symbolic link (to {member.linkname!r})"
    elif member.islnk():
        unsafe = f"hard link (to {member.linkname!r})"
    elif member.ischr() or member.isblk():
        unsafe = "device file"
    elif member.isfifo():
        unsafe = "FIFO"
    elif not (member.isreg() or member.isdir()):
        unsafe = f"unsupported member type {member.type!r}"
    elif "\x00" in name:
        unsafe = "NUL byte in name"
    if unsafe:
        raise FetchError(f"{url}: refusing the archive: unsafe member {name!r} ({unsafe})")
    return tuple(p for p in PurePosixPath(name).parts if p not in ("", "."))


def _scene_prefix(members: list[tuple[tarfile.TarInfo, tuple[str, ...]]], scene: str, url: str):
    """The components of the shallowest ``.../<scene>/`` folder that holds ``obsmat.txt``."""
    candidates = {
        parts[:-1]
        for member, parts in members
        if member.isreg() and len(parts) >= 2 and parts[-2] == scene and parts[-1] == "obsmat.txt"
    }
    if not candidates:
        raise FetchError(f"{url}: the archive has no {scene}/obsmat.txt (is it the ewap archive?)")
    depth = min(len(c) for c in candidates)
    shallowest = sorted(c for c in candidates if len(c) == depth)
    if len(shallowest) > 1:
        names = ", ".join("/".join(c) for c in shallowest)
        raise FetchError(f"{url}: the archive has several {scene}/ folders: {names}")
    return shallowest[0]


def _extract_scene(archive: Path, url: str, scene: str, staged: Path) -> None:
    """Check every member, then write the regular files under ``<scene>/`` into ``staged``."""
    corrupt = (tarfile.TarError, EOFError, zlib.error, gzip.BadGzipFile, lzma.LZMAError)
    try:
        with tarfile.open(archive, "r:*") as tar:
            members = [(m, _member_parts(m, url)) for m in tar]  # reads the whole archive
            prefix = _scene_prefix(members, scene, url)
            staged.mkdir(mode=0o755)
            for member, parts in members:
                if parts[: len(prefix)] != prefix or len(parts) == len(prefix):
                    continue
                target = staged.joinpath(*parts[len(prefix) :])
                if member.isdir():
                    target.mkdir(mode=0o755, parents=True, exist_ok=True)
                    continue
                target.parent.mkdir(mode=0o755, parents=True, exist_ok=True)
                source = tar.extractfile(member)
                if source is None:  # pragma: no cover - isreg() members always have data
                    raise FetchError(f"{url}: cannot read member {member.name!r}")
                try:
                    with source, open(target, "xb") as out:
                        shutil.copyfileobj(source, out, _CHUNK)
                except FileExistsError:
                    raise FetchError(
                        f"{url}: refusing the archive: member {member.name!r} appears twice"
                    ) from None
                with contextlib.suppress(OSError):
                    os.chmod(target, 0o644)
    except FetchError:
        raise
    except corrupt as exc:
        raise FetchError(
            f"{url}: the archive is truncated or corrupt ({type(exc).__name__}: {exc})"
        ) from None
