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
