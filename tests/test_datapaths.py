"""``crowdgp.datapaths.locate_scene``: explicit, ``$CROWDGP_DATA``, fetch cache, repository."""

from __future__ import annotations

from pathlib import Path

import pytest

from crowdgp import datapaths
from crowdgp.datapaths import (
    ENV_VAR,
    cache_root,
    candidate_dirs,
    fetched_scene_dir,
    locate_scene,
    repository_scene_dir,
)
from crowdgp.errors import CrowdGPError, DataNotFoundError


def make_scene(folder: Path) -> Path:
    """A folder that looks like a scene to ``locate_scene`` (it only checks ``obsmat.txt``)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "obsmat.txt").write_text("780 1 0 0 0 0 0 0\n")
    return folder


@pytest.fixture
def places(tmp_path, monkeypatch) -> dict[str, Path]:
    """Isolated places: no env var, the cache under tmp_path, a fake repository fallback."""
    monkeypatch.delenv(ENV_VAR, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    repo = tmp_path / "shared" / "data" / "ewap" / "seq_eth"
    monkeypatch.setattr(datapaths, "repository_scene_dir", lambda scene="seq_eth": [repo])
    monkeypatch.chdir(tmp_path)
    return {
        "explicit": tmp_path / "explicit",
        "env": tmp_path / "env",
        "cache": tmp_path / "xdg" / "crowdgp" / "ewap" / "seq_eth",
        "repo": repo,
    }


def test_order_explicit_env_cache_repository(places, monkeypatch):
    """Each place wins over every later one; removing it falls through to the next."""
    for name in ("explicit", "env", "cache", "repo"):
        make_scene(places[name])
    monkeypatch.setenv(ENV_VAR, str(places["env"]))
    assert locate_scene(places["explicit"]) == places["explicit"]
    assert locate_scene() == places["env"]
    monkeypatch.delenv(ENV_VAR)
    assert locate_scene() == places["cache"]
    (places["cache"] / "obsmat.txt").unlink()
    assert locate_scene() == places["repo"]


def test_explicit_without_obsmat_is_an_error_not_a_fallback(places):
    make_scene(places["cache"])
    places["explicit"].mkdir()
    with pytest.raises(DataNotFoundError) as err:
        locate_scene(places["explicit"])
    msg = str(err.value)
    assert str(places["explicit"]) in msg and "no obsmat.txt" in msg and "--data" in msg


def test_env_var_accepts_str_path(places, monkeypatch):
    make_scene(places["env"])
    monkeypatch.setenv(ENV_VAR, str(places["env"]))
    assert locate_scene() == places["env"]
    assert locate_scene(str(places["env"])) == places["env"]


def test_empty_env_var_is_ignored(places, monkeypatch):
    make_scene(places["cache"])
    monkeypatch.setenv(ENV_VAR, "")
    assert locate_scene() == places["cache"]
    assert all(why != f"${ENV_VAR}" for why, _ in candidate_dirs())


def test_cache_location(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "xdg" / "crowdgp"
    assert fetched_scene_dir() == tmp_path / "xdg" / "crowdgp" / "ewap" / "seq_eth"
    assert fetched_scene_dir("seq_hotel").name == "seq_hotel"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_root() == tmp_path / "home" / ".cache" / "crowdgp"


def test_repository_fallback_is_shared_data_beside_the_checkout():
    repo_root = Path(__file__).resolve().parent.parent
    assert repository_scene_dir()[0] == repo_root.parent / "shared" / "data" / "ewap" / "seq_eth"


def test_not_found_says_how_to_get_data(places, monkeypatch):
    monkeypatch.setenv(ENV_VAR, str(places["env"]))  # set, but no scene there
    with pytest.raises(DataNotFoundError) as err:
        locate_scene()
    msg = str(err.value)
    assert "crowdgp data fetch" in msg
    assert "--data" in msg and ENV_VAR in msg
    for name in ("env", "cache", "repo"):
        assert str(places[name]) in msg
    assert isinstance(err.value, CrowdGPError) and isinstance(err.value, FileNotFoundError)


def test_candidate_order(places, monkeypatch):
    monkeypatch.setenv(ENV_VAR, str(places["env"]))
    got = [path for _, path in candidate_dirs(places["explicit"])]
    assert got == [places["explicit"], places["env"], places["cache"], places["repo"]]
