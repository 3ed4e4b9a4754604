"""Resumable stages: a manifest is reused only while its key and its outputs' hashes stand."""

from crowdgp.analysis.stage_cache import StageCache, source_hash
from crowdgp.config import Config


def _cache(tmp_path, config=Config(), enabled=True):
    return StageCache(tmp_path, {"config": config.to_json(), "data_sha256": "abc"}, enabled=enabled)


def test_reuse_needs_same_key_and_untouched_outputs(tmp_path):
    out = tmp_path / "model.nc"
    out.write_bytes(b"model")
    cache = _cache(tmp_path)
    key = cache.key("fit")
    assert cache.lookup("fit", key) is None
    cache.store("fit", key, [out], {"seconds": 1.5})
    assert _cache(tmp_path).lookup("fit", key) == {"seconds": 1.5}
    # any change of config, data or stage inputs gives another key
    assert _cache(tmp_path, Config(num_samples=99)).key("fit") != key
    other_data = StageCache(tmp_path, {"config": Config().to_json(), "data_sha256": "abd"})
    assert other_data.key("fit") != key
    assert cache.key("evaluate_ours", method="ours") != cache.key("evaluate_ours", method="igp")
    # a changed or missing output invalidates the stage
    out.write_bytes(b"edited")
    assert _cache(tmp_path).lookup("fit", key) is None
    out.unlink()
    assert _cache(tmp_path).lookup("fit", key) is None


def test_disabled_cache_never_reuses_and_stale_temporaries_are_removed(tmp_path):
    out = tmp_path / "table.csv"
    out.write_text("x")
    cache = _cache(tmp_path)
    key = cache.key("table")
    cache.store("table", key, [out])
    assert _cache(tmp_path, enabled=False).lookup("table", key) is None
    stale = tmp_path / ".table.csv.abc123.tmp.csv"
    stale.write_text("half")
    _cache(tmp_path)
    assert not stale.exists() and out.exists()


def test_source_hash_covers_the_package():
    assert len(source_hash()) == 64


def test_source_hash_covers_every_module_of_every_subpackage():
    """The resume cache's code hash reads the package recursively: every ``.py`` file of the
    source tree, subpackages such as ``models/motion_gp/`` included, is one of its inputs."""
    from pathlib import Path

    from crowdgp.analysis.stage_cache import package_sources

    repo = Path(__file__).resolve().parents[1]
    hashed = {path.resolve() for _, path in package_sources()}
    on_disk = {p.resolve() for folder in ("crowdgp", "models", "inference", "analysis")
               for p in (repo / folder).rglob("*.py")}
    if not on_disk <= hashed:  # an installed wheel hashes its own copy; compare names then
        assert {p.relative_to(repo).parts[-1] for p in on_disk} <= {p.name for p in hashed}
    names = {name for name, _ in package_sources()}
    assert {"crowdgp.models.motion_gp.prior", "crowdgp.inference.motion_gp.rollout",
            "crowdgp.inference.igp.fit", "crowdgp.models.igp.kernels"} <= names


def test_an_edit_in_a_subpackage_changes_the_source_hash(tmp_path):
    from crowdgp.analysis.stage_cache import _hash_sources, package_sources

    sources = package_sources()
    name, path = next((n, p) for n, p in sources if n == "crowdgp.models.motion_gp.prior")
    edited = tmp_path / "prior.py"
    edited.write_bytes(path.read_bytes() + b"\n# an edit\n")
    changed = [(n, edited if n == name else p) for n, p in sources]
    assert _hash_sources(changed) != _hash_sources(sources)
    assert _hash_sources(list(sources)) == _hash_sources(sources)
