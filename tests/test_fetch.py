"""``crowdgp.fetch``: download, safe extraction, verification and atomic replacement.

Archives are built in ``tmp_path`` from the real ETH files and served from a local HTTP server on
127.0.0.1 (the real address cannot be reached from the tests).
"""

from __future__ import annotations

import hashlib
import http.server
import io
import socket
import tarfile
import threading
from pathlib import Path

import pytest

from crowdgp import fetch
from crowdgp.errors import CrowdGPError
from crowdgp.fetch import FetchError, expected_hashes, fetch_scene, verify_scene
from crowdgp.scene import HASHED_FILES, read_scene

#: files of the scene put into test archives (reference.png is left out to keep them small)
SCENE_FILES = ("obsmat.txt", "H.txt", "destinations.txt", "groups.txt", "info.txt", "map.png")
PREFIX = "ewap_dataset/seq_eth"


# --------------------------------------------------------------------------- helpers / fixtures


def _add_bytes(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mode = 0o644
    tar.addfile(info, io.BytesIO(data))


def make_archive(
    eth_dir: Path,
    *,
    mode: str = "w:gz",
    replace: dict[str, bytes] | None = None,
    extra: list[tarfile.TarInfo | tuple[str, bytes]] = (),
    prefix: str = PREFIX,
) -> bytes:
    """A tar archive laid out like ``ewap_dataset_full.tgz`` from the real files of ``eth_dir``.

    ``replace`` swaps a file's bytes; ``extra`` adds members (a ``TarInfo`` without data, or a
    ``(name, bytes)`` regular file). A decoy ``seq_hotel`` folder sits beside the scene.
    """
    replace = replace or {}
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tar:
        for name in SCENE_FILES:
            data = replace.get(name, (eth_dir / name).read_bytes())
            _add_bytes(tar, f"{prefix}/{name}", data)
        _add_bytes(tar, "ewap_dataset/seq_hotel/obsmat.txt", b"1 1 0 0 0 0 0 0\n")
        for item in extra:
            if isinstance(item, tarfile.TarInfo):
                tar.addfile(item)
            else:
                _add_bytes(tar, *item)
    return buf.getvalue()


@pytest.fixture(scope="module")
def good_archive(eth_dir) -> bytes:
    return make_archive(eth_dir)


class _Server:
    """Routes ``path -> bytes`` (or ``path -> ("short", bytes)``: promise more than is sent)."""

    def __init__(self) -> None:
        self.routes: dict[str, object] = {}
        routes = self.routes

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                body = routes.get(self.path)
                if body is None:
                    self.send_error(404, "Not Found")
                    return
                short = isinstance(body, tuple)
                data = body[1] if short else body
                self.send_response(200)
                self.send_header("Content-Type", "application/x-gzip")
                self.send_header("Content-Length", str(len(data) + (4096 if short else 0)))
                self.end_headers()
                self.wfile.write(data)
                self.close_connection = True

            def log_message(self, *args):  # keep the test output clean
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.02,), daemon=True)
        self.thread.start()
        host, port = self.httpd.server_address[:2]
        self.base = f"http://{host}:{port}"

    def serve(self, path: str, body) -> str:
        self.routes[path] = body
        return self.base + path

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(timeout=5)


@pytest.fixture
def server(monkeypatch):
    for var in ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY", "all_proxy", "ALL_PROXY"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("no_proxy", "*")
    srv = _Server()
    yield srv
    srv.close()


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its bytes (None for folders, link target for links)."""
    out: dict[str, bytes | None] = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink():
            out[rel] = str(path.readlink()).encode()
        elif path.is_file():
            out[rel] = path.read_bytes()
        else:
            out[rel] = None
    return out


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# --------------------------------------------------------------------------- checksums


def test_checksums_are_the_published_ones():
    """The package's hashes are the three lines of the data's SHA256SUMS (hashes only, no data)."""
    sums = Path(__file__).resolve().parents[2] / "shared" / "data" / "ewap" / "SHA256SUMS"
    if not sums.is_file():
        pytest.skip(f"{sums} not present")
    published = {}
    for line in sums.read_text().splitlines():
        digest, name = line.split()
        published[name] = digest
    hashes = expected_hashes("seq_eth")
    assert list(hashes) == list(HASHED_FILES)
    for name, digest in hashes.items():
        assert published[f"seq_eth/{name}"] == digest


def test_real_scene_verifies(eth_dir):
    verify_scene(eth_dir)


def test_unknown_scene_has_no_checksums():
    with pytest.raises(FetchError, match="no checksums are kept for scene 'seq_nowhere'"):
        expected_hashes("seq_nowhere")


@pytest.mark.parametrize("name", HASHED_FILES)
def test_verify_scene_names_file_and_both_hashes(eth_dir, tmp_path, name):
    for f in HASHED_FILES:
        (tmp_path / f).write_bytes((eth_dir / f).read_bytes())
    data = (tmp_path / name).read_bytes() + b"\n"
    (tmp_path / name).write_bytes(data)
    with pytest.raises(FetchError) as err:
        verify_scene(tmp_path)
    msg = str(err.value)
    assert name in msg
    assert expected_hashes()[name] in msg and sha(data) in msg
    others = set(HASHED_FILES) - {name}
    assert not any(f"{o}: SHA-256" in msg for o in others)


def test_verify_scene_missing_file(eth_dir, tmp_path):
    for f in ("obsmat.txt", "H.txt"):
        (tmp_path / f).write_bytes((eth_dir / f).read_bytes())
    with pytest.raises(FetchError, match="destinations.txt is missing"):
        verify_scene(tmp_path)


# --------------------------------------------------------------------------- good archive


def test_good_archive(server, good_archive, eth_dir, tmp_path):
    url = server.serve("/ewap_dataset_full.tgz", good_archive)
    dest = tmp_path / "cache" / "ewap" / "seq_eth"
    assert fetch_scene(url, dest) == dest
    for name in SCENE_FILES:
        assert (dest / name).read_bytes() == (eth_dir / name).read_bytes()
    assert not (dest / "seq_hotel").exists() and not (dest / "ewap_dataset").exists()
    verify_scene(dest)
    scene = read_scene(dest)
    assert scene.num_peds == 360 and len(scene.frames) == 1448
    assert scene.sha256 == expected_hashes()
    # the work folder beside the destination is gone
    assert sorted(p.name for p in dest.parent.iterdir()) == ["seq_eth"]


def test_default_destination_is_the_cache(server, good_archive, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    url = server.serve("/a.tgz", good_archive)
    dest = fetch_scene(url)
    assert dest == tmp_path / "xdg" / "crowdgp" / "ewap" / "seq_eth"
    verify_scene(dest)


def test_file_url_and_plain_tar(eth_dir, tmp_path):
    """Offline use: a local copy of the archive through ``file://``; an uncompressed tar works."""
    archive = tmp_path / "ewap.tar"
    archive.write_bytes(make_archive(eth_dir, mode="w"))
    dest = fetch_scene(archive.as_uri(), tmp_path / "seq_eth")
    verify_scene(dest)


def test_scene_folder_found_at_any_depth(server, eth_dir, tmp_path):
    url = server.serve("/deep.tgz", make_archive(eth_dir, prefix="./a/b/c/seq_eth"))
    dest = fetch_scene(url, tmp_path / "out")
    verify_scene(dest)


def test_archive_without_scene(server, tmp_path):
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        _add_bytes(tar, "ewap_dataset/seq_hotel/obsmat.txt", b"1 1 0 0 0 0 0 0\n")
    url = server.serve("/hotel.tgz", buf.getvalue())
    with pytest.raises(FetchError, match=r"no seq_eth/obsmat.txt"):
        fetch_scene(url, tmp_path / "seq_eth")
    assert list(tmp_path.iterdir()) == []


def test_refetch_replaces_a_previous_copy(server, good_archive, tmp_path):
    url = server.serve("/a.tgz", good_archive)
    dest = tmp_path / "seq_eth"
    fetch_scene(url, dest)
    (dest / "stale.txt").write_text("left from before")
    fetch_scene(url, dest)
    assert not (dest / "stale.txt").exists()
    verify_scene(dest)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq_eth"]


# --------------------------------------------------------------------------- refused archives


@pytest.fixture
def good_copy(server, good_archive, tmp_path) -> tuple[Path, dict]:
    """An existing, verified copy at ``tmp_path/seq_eth`` and a snapshot of ``tmp_path``."""
    dest = fetch_scene(server.serve("/good.tgz", good_archive), tmp_path / "seq_eth")
    return dest, snapshot(tmp_path)


def _tampered_obsmat(eth_dir: Path) -> bytes:
    data = bytearray((eth_dir / "obsmat.txt").read_bytes())
    i = data.index(b"e+00", 200) - 1  # last mantissa digit of some number
    data[i] = ord("1") if data[i] != ord("1") else ord("2")
    return bytes(data)


def test_tampered_obsmat_is_refused(server, eth_dir, tmp_path):
    bad = _tampered_obsmat(eth_dir)
    url = server.serve("/tampered.tgz", make_archive(eth_dir, replace={"obsmat.txt": bad}))
    dest = tmp_path / "seq_eth"
    with pytest.raises(FetchError) as err:
        fetch_scene(url, dest)
    msg = str(err.value)
    assert "obsmat.txt" in msg and url in msg
    assert expected_hashes()["obsmat.txt"] in msg and sha(bad) in msg
    assert "H.txt" not in msg and "destinations.txt" not in msg
    assert not dest.exists()
    assert list(tmp_path.iterdir()) == []


def test_tampered_obsmat_leaves_existing_copy_untouched(server, eth_dir, good_copy, tmp_path):
    dest, before = good_copy
    url = server.serve("/tampered.tgz", make_archive(eth_dir, replace={"obsmat.txt": b"1 2 3\n"}))
    with pytest.raises(FetchError, match="obsmat.txt: SHA-256 mismatch"):
        fetch_scene(url, dest)
    assert snapshot(tmp_path) == before
    verify_scene(dest)


@pytest.mark.parametrize("mode", ["w:gz", "w"])
@pytest.mark.parametrize("fraction", [0.02, 0.5, 0.9])
def test_truncated_archive(server, eth_dir, good_copy, tmp_path, mode, fraction):
    dest, before = good_copy
    data = make_archive(eth_dir, mode=mode)
    url = server.serve("/truncated", data[: int(len(data) * fraction)])
    with pytest.raises(FetchError) as err:
        fetch_scene(url, dest)
    msg = str(err.value)
    assert url in msg
    assert "truncated or corrupt" in msg
    assert snapshot(tmp_path) == before


def test_truncated_download(server, good_archive, tmp_path):
    """The server promises more bytes than it sends (a dropped connection)."""
    url = server.serve("/short.tgz", ("short", good_archive))
    with pytest.raises(FetchError, match=r"(truncated|interrupted).*" + str(len(good_archive))):
        fetch_scene(url, tmp_path / "seq_eth")
    assert list(tmp_path.iterdir()) == []


def _link(name: str, target: str, kind: bytes = tarfile.SYMTYPE) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type = kind
    info.linkname = target
    return info


def _device(name: str, kind: bytes) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type = kind
    info.devmajor, info.devminor = 1, 3
    return info


UNSAFE = {
    "dotdot": lambda root: (("../evil.txt", b"pwned"), "../evil.txt"),
    "dotdot-inside": lambda root: ((f"{PREFIX}/../../../evil.txt", b"pwned"), "../../../evil.txt"),
    "absolute": lambda root: ((str(root / "abs_evil.txt"), b"pwned"), "abs_evil.txt"),
    "dotdot-backslash": lambda root: ((f"{PREFIX}\\..\\..\\evil.txt", b"pwned"), "'..' in path"),
    "windows-drive": lambda root: (("C:/evil.txt", b"pwned"), "absolute path"),
    "backslash-root": lambda root: (("\\evil.txt", b"pwned"), "absolute path"),
    "symlink": lambda root: (_link(f"{PREFIX}/passwd", "/etc/passwd"), "symbolic link"),
    "symlink-in-scene": lambda root: (_link(f"{PREFIX}/obsmat.txt", "obsmat.txt"), "symbolic link"),
    "symlink-relative": lambda root: (_link(f"{PREFIX}/up", "../../.."), "symbolic link"),
    "hardlink": lambda root: (_link(f"{PREFIX}/hard", "/etc/passwd", tarfile.LNKTYPE), "hard link"),
    "char-device": lambda root: (_device(f"{PREFIX}/null", tarfile.CHRTYPE), "device"),
    "block-device": lambda root: (_device(f"{PREFIX}/sda", tarfile.BLKTYPE), "device"),
    "fifo": lambda root: (_device(f"{PREFIX}/pipe", tarfile.FIFOTYPE), "FIFO"),
}


@pytest.mark.parametrize("case", sorted(UNSAFE))
def test_unsafe_member_is_refused(server, eth_dir, good_copy, tmp_path, case):
    dest, before = good_copy
    member, words = UNSAFE[case](tmp_path)
    name = member.name if isinstance(member, tarfile.TarInfo) else member[0]
    url = server.serve(f"/{case}.tgz", make_archive(eth_dir, extra=[member]))
    with pytest.raises(FetchError) as err:
        fetch_scene(url, dest)
    msg = str(err.value)
    assert "unsafe member" in msg and repr(name) in msg and words in msg
    assert snapshot(tmp_path) == before  # nothing written anywhere under tmp_path
    assert not (tmp_path.parent / "evil.txt").exists()


def test_unsafe_member_with_no_existing_copy(server, eth_dir, tmp_path):
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    url = server.serve("/x.tgz", make_archive(eth_dir, extra=[("../../evil.txt", b"pwned")]))
    with pytest.raises(FetchError, match="unsafe member"):
        fetch_scene(url, work / "seq_eth")
    assert snapshot(tmp_path) == {"a": None, "a/b": None}


def test_duplicate_member_is_refused(server, eth_dir, tmp_path):
    extra = [(f"{PREFIX}/info.txt", b"second copy")]
    url = server.serve("/dup.tgz", make_archive(eth_dir, extra=extra))
    with pytest.raises(FetchError, match="appears twice"):
        fetch_scene(url, tmp_path / "seq_eth")
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- network errors


def test_404_names_the_url(server, tmp_path):
    url = server.base + "/no/such/ewap_dataset_full.tgz"
    with pytest.raises(FetchError) as err:
        fetch_scene(url, tmp_path / "seq_eth")
    assert url in str(err.value) and "404" in str(err.value)
    assert isinstance(err.value, CrowdGPError)
    assert list(tmp_path.iterdir()) == []


def test_connection_refused_names_the_url(tmp_path, monkeypatch):
    monkeypatch.setenv("no_proxy", "*")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}/ewap_dataset_full.tgz"
    with pytest.raises(FetchError, match="cannot download") as err:
        fetch_scene(url, tmp_path / "seq_eth", timeout=5)
    assert url in str(err.value)


# --------------------------------------------------------------------------- destinations


def test_destination_that_is_not_a_scene_is_never_replaced(server, good_archive, tmp_path):
    dest = tmp_path / "Documents"
    dest.mkdir()
    (dest / "thesis.tex").write_text("precious")
    before = snapshot(tmp_path)
    url = server.serve("/a.tgz", good_archive)
    with pytest.raises(FetchError, match="not a scene folder"):
        fetch_scene(url, dest)
    assert snapshot(tmp_path) == before


def test_empty_destination_folder_is_filled(server, good_archive, tmp_path):
    dest = tmp_path / "seq_eth"
    dest.mkdir()
    fetch_scene(server.serve("/a.tgz", good_archive), dest)
    verify_scene(dest)


def test_interrupted_fetch_leaves_existing_copy(server, good_copy, tmp_path, monkeypatch):
    """Ctrl-C in the middle of the download: the old copy stays, the work folder is removed."""
    dest, before = good_copy

    def interrupted(url, target, **kwargs):
        target.write_bytes(b"\x1f\x8b partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(fetch, "_download", interrupted)
    with pytest.raises(KeyboardInterrupt):
        fetch_scene(server.base + "/good.tgz", dest)
    assert snapshot(tmp_path) == before


def test_failed_rename_restores_existing_copy(server, good_copy, tmp_path, monkeypatch):
    """If moving the new folder into place fails, the previous copy is put back."""
    dest, before = good_copy
    real_replace = fetch.os.replace
    calls = []

    def flaky_replace(src, dst):
        calls.append((Path(src).name, Path(dst).name))
        if len(calls) == 2:  # the second rename: staged -> dest
            raise OSError("simulated failure")
        return real_replace(src, dst)

    monkeypatch.setattr(fetch.os, "replace", flaky_replace)
    with pytest.raises(OSError, match="simulated"):
        fetch_scene(server.base + "/good.tgz", dest)
    assert calls == [("seq_eth", "previous"), ("seq_eth", "seq_eth"), ("previous", "seq_eth")]
    assert snapshot(tmp_path) == before
