"""The model file (``crowdgp.inference.model_file``): bitwise round trip, clear errors for damaged or foreign
files, atomic writes."""

from __future__ import annotations

import re
from pathlib import Path

import h5py
import numpy as np
import pytest
import xarray as xr
from crowdgp.inference.map_fit import fit_map
from crowdgp.models.features import GoalData, Pairs

from crowdgp.config import Config
from crowdgp.errors import ModelFileError
from crowdgp.fileformat import content_hash
from crowdgp.inference.model_file import FORMAT_VERSION, KIND, load_model, save_model

DATA_HASH = "ab" * 32
DEST = np.array([[12.5, 300.25], [600.0, 1.0 / 3.0]])
CONFIG = Config(grid_size=2, window_px=40.0, map_restarts=0, mean_function="constant")


def _goal_data(seed: int = 0) -> GoalData:
    """Two goals of repeated integer-count grids (M = 2) with velocities that depend on them."""
    rng = np.random.default_rng(seed)
    goals = []
    for n in (30, 18):
        x = rng.integers(0, 3, size=(n, 4)).astype(np.float64)
        v = np.stack([2.0 + x[:, 0] - 0.5 * x[:, 3], -1.0 + 0.7 * x[:, 1]], 1)
        v += 0.3 * rng.normal(size=(n, 2))
        goals.append(Pairs(x, v, np.arange(n) % 3, np.arange(n)))
    return GoalData(tuple(goals), np.array([3, 2]))


@pytest.fixture(scope="module")
def fit():
    """A real (quick) MAP fit, so the stored hyperparameters are optimiser output."""
    return fit_map(_goal_data(), CONFIG)


@pytest.fixture
def model_path(tmp_path, fit):
    return save_model(tmp_path / "model.nc", fit, CONFIG, DATA_HASH, DEST)


def _bits(a) -> np.ndarray:
    a = np.ascontiguousarray(np.asarray(a))
    return a.view(np.uint8)


def _assert_bitwise(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape
    np.testing.assert_array_equal(_bits(a), _bits(b))


def _load_error(path) -> str:
    with pytest.raises(ModelFileError) as err:
        load_model(path)
    return str(err.value)


# --------------------------------------------------------------------------- round trip


def test_round_trip_is_bitwise(model_path, fit):
    loaded = load_model(model_path)
    for a, b in zip(fit.hyper, loaded.fit.hyper, strict=True):
        _assert_bitwise(a, b)
    for a, b in zip(fit.data, loaded.fit.data, strict=True):
        _assert_bitwise(a, b)
    for name in ("log_marginal", "objective", "converged", "num_peds", "num_pairs", "num_distinct"):
        np.testing.assert_array_equal(getattr(loaded.fit, name), getattr(fit, name))
    assert loaded.fit.converged.dtype == bool
    assert (loaded.fit.mean_function, loaded.fit.prior) == ("constant", "flat")
    assert loaded.config == CONFIG
    assert loaded.data_hash == DATA_HASH
    assert loaded.code_version.startswith("0.1.0")
    _assert_bitwise(loaded.destinations_px, DEST)
    assert loaded.fit.num_goals == 2
    assert loaded.fit.hyper.lengthscale.shape == (2, 2, 4)


def test_the_fit_stored_is_a_type2_ml_fit(fit):
    """fit_map with prior="flat": objective (log joint) == eq. 4; counts of the data it saw."""
    np.testing.assert_allclose(fit.objective, fit.log_marginal, rtol=1e-10)
    np.testing.assert_array_equal(fit.num_pairs, [30, 18])
    data = _goal_data()
    np.testing.assert_array_equal(
        fit.num_distinct, [len(np.unique(p.grids, axis=0)) for p in data.pairs])
    assert fit.hyper.sigma_f.shape == (2, 2) and fit.converged.shape == (2, 2)
    assert np.all(np.asarray(fit.hyper.sigma_n) > 0)


def test_file_is_self_describing(model_path):
    with xr.open_dataset(model_path, engine="h5netcdf") as ds:
        assert ds.attrs["kind"] == KIND and int(ds.attrs["format_version"]) == FORMAT_VERSION
        assert list(ds["axis"].values) == ["x", "y"]
        assert ds["sigma_f"].dims == ("goal", "axis") and ds["sigma_f"].attrs["units"] == "px/step"
        assert ds["lengthscale"].dims == ("goal", "axis", "cell")
        assert len(ds.attrs["content_sha256"]) == 64


def test_save_overwrites_and_returns_path(tmp_path, fit):
    path = tmp_path / "sub" / "m.nc"
    assert save_model(path, fit, CONFIG, DATA_HASH, DEST) == path
    other = CONFIG.replace(num_samples=7)
    save_model(path, fit, other, "cd" * 32, DEST)
    loaded = load_model(path)
    assert loaded.config == other and loaded.data_hash == "cd" * 32


# --------------------------------------------------------------------------- damaged or foreign


def test_missing_file(tmp_path):
    msg = _load_error(tmp_path / "nope.nc")
    assert "nope.nc" in msg and "does not exist" in msg


def test_truncated_file(model_path):
    data = model_path.read_bytes()
    model_path.write_bytes(data[: len(data) // 2])
    msg = _load_error(model_path)
    assert str(model_path) in msg and "not a readable netCDF" in msg


def test_not_netcdf_at_all(tmp_path):
    path = tmp_path / "model.nc"
    path.write_text("sigma_f = 1.0\n")
    assert "not a readable netCDF" in _load_error(path)


def test_one_value_tampered_with_h5py(model_path):
    with h5py.File(model_path, "r+") as fh:
        value = fh["lengthscale"][1, 0, 2]
        fh["lengthscale"][1, 0, 2] = np.nextafter(value, np.inf)  # the smallest possible change
    msg = _load_error(model_path)
    assert "checksum mismatch" in msg and str(model_path) in msg


def test_variable_rewritten_with_xarray(model_path, tmp_path):
    with xr.open_dataset(model_path, engine="h5netcdf") as handle:
        ds = handle.load()
    ds["train_counts"] = ds["train_counts"] * 2.0  # attrs (and the stale checksum) are kept
    out = tmp_path / "rewritten.nc"
    ds.to_netcdf(out, engine="h5netcdf")
    assert "checksum mismatch" in _load_error(out)


@pytest.mark.parametrize("version", [0, FORMAT_VERSION + 1])
def test_wrong_format_version(model_path, version):
    with h5py.File(model_path, "r+") as fh:
        fh.attrs["format_version"] = np.int64(version)
    msg = _load_error(model_path)
    assert f"format version {version}" in msg and "refit" in msg


def test_foreign_netcdf(tmp_path):
    path = tmp_path / "other.nc"
    xr.Dataset({"sigma_f": ("goal", [1.0, 2.0])}).to_netcdf(path, engine="h5netcdf")
    msg = _load_error(path)
    assert "not a crowdgp interaction model" in msg


def test_destinations_tampered(model_path):
    """Coordinates are stored arrays too: the destinations are covered by the checksum."""
    with h5py.File(model_path, "r+") as fh:
        fh["goal_x_px"][0] = 999.0
    assert "checksum mismatch" in _load_error(model_path)


def test_config_attribute_tampered(model_path):
    """A valid but different config (grid_size 6 for a 4-cell fit) is caught by the checksum."""
    with h5py.File(model_path, "r+") as fh:
        fh.attrs["config"] = CONFIG.replace(grid_size=6, window_px=120.0).to_json()
    assert "checksum mismatch" in _load_error(model_path)


def test_invalid_config_attribute(model_path, tmp_path):
    """An invalid config with a consistent checksum (a hand-made file) is named as such."""
    with xr.open_dataset(model_path, engine="h5netcdf") as handle:
        ds = handle.load()
    ds.attrs["config"] = '{"grid_size": 0}'
    ds.attrs["content_sha256"] = content_hash(ds)
    out = tmp_path / "bad_config.nc"
    ds.to_netcdf(out, engine="h5netcdf")
    msg = _load_error(out)
    assert "invalid config" in msg and "grid_size" in msg


# --------------------------------------------------------------------------- atomic write


def test_failed_write_keeps_the_old_file_and_leaves_no_temp(model_path, fit, monkeypatch):
    before = model_path.read_bytes()
    old_sigma_f = np.asarray(load_model(model_path).fit.hyper.sigma_f)
    real_to_netcdf = xr.Dataset.to_netcdf

    def half_then_crash(self, path, *args, **kwargs):
        real_to_netcdf(self, path, *args, **kwargs)  # a complete temp file ...
        with open(path, "r+b") as fh:  # ... then damaged, as a crash mid-write would leave it
            fh.truncate(100)
        raise RuntimeError("disk full")

    monkeypatch.setattr(xr.Dataset, "to_netcdf", half_then_crash)
    changed = fit._replace(hyper=fit.hyper._replace(sigma_f=fit.hyper.sigma_f * 2.0))
    with pytest.raises(RuntimeError, match="disk full"):
        save_model(model_path, changed, CONFIG, DATA_HASH, DEST)
    assert model_path.read_bytes() == before
    assert sorted(p.name for p in model_path.parent.iterdir()) == ["model.nc"]
    monkeypatch.undo()
    np.testing.assert_array_equal(load_model(model_path).fit.hyper.sigma_f, old_sigma_f)


def test_failed_first_write_leaves_nothing(tmp_path, fit, monkeypatch):
    def crash(self, path, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(xr.Dataset, "to_netcdf", crash)
    with pytest.raises(KeyboardInterrupt):
        save_model(tmp_path / "new.nc", fit, CONFIG, DATA_HASH, DEST)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- hostile files ----------


def _rewrite(model_path, tmp_path, edit) -> str:
    """Edit the dataset, recompute its checksum (a hand-made or foreign-tool file), load it."""
    with xr.open_dataset(model_path, engine="h5netcdf") as handle:
        ds = handle.load()
    ds = edit(ds)
    ds.attrs["content_sha256"] = content_hash(ds)
    out = tmp_path / "edited.nc"
    ds.to_netcdf(out, engine="h5netcdf")
    return _load_error(out)


def _set(name, value):
    def edit(ds):
        arr = ds[name].values.copy()
        arr.flat[0] = value
        ds[name] = (ds[name].dims, arr)
        return ds

    return edit


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (lambda ds: ds.drop_vars("sigma_n"), "missing variables ['sigma_n']"),
        (lambda ds: ds.drop_vars(["train_mask", "num_peds"]), "missing variables"),
        (lambda ds: ds.assign(sigma_f=(("axis", "goal"), ds["sigma_f"].values.T)), "dims"),
        (lambda ds: ds.assign(lengthscale=ds["lengthscale"].isel(cell=0)), "dims"),
        (_set("sigma_f", np.nan), "'sigma_f' holds non-finite"),
        (_set("lengthscale", np.inf), "'lengthscale' holds non-finite"),
        (_set("sigma_n", -0.5), "'sigma_n' must be positive"),
        (_set("lengthscale", 0.0), "'lengthscale' must be positive"),
        (_set("train_mask", 2), "invalid training data"),
        (_set("train_counts", -1.0), "invalid training data"),
        (lambda ds: ds.assign_attrs(mean_function="quadratic"), "unknown model options"),
        (lambda ds: ds.drop_attrs(deep=False).assign_attrs(
            {k: v for k, v in ds.attrs.items() if k != "prior"}), "missing attributes ['prior']"),
    ],
    ids=["no-sigma_n", "two-missing", "transposed", "lengthscale-2d", "nan", "inf", "negative-noise",
         "zero-lengthscale", "mask-2", "negative-count", "mean-function", "no-prior"],
)
def test_wrong_variables_with_a_consistent_checksum(model_path, tmp_path, edit, words):
    msg = _rewrite(model_path, tmp_path, edit)
    assert str(tmp_path / "edited.nc") in msg and words in msg, msg


@pytest.mark.parametrize("version", ["1", 1.0, "one"])
def test_format_version_of_another_type(model_path, version):
    """A version attribute that is not an integer (a string, a float) is named, never int()-ed."""
    with h5py.File(model_path, "r+") as fh:
        fh.attrs["format_version"] = version
    msg = _load_error(model_path)
    assert "format version" in msg and "not an integer" in msg and repr(version) in msg


def test_missing_format_version(model_path):
    with h5py.File(model_path, "r+") as fh:
        del fh.attrs["format_version"]
    assert "format version None is not an integer" in _load_error(model_path)


def test_truncated_at_every_tenth(model_path, tmp_path):
    """Cut anywhere (header, metadata, data): always the clear error, never an h5py exception."""
    data = model_path.read_bytes()
    for k in range(1, 10):
        cut = tmp_path / f"cut{k}.nc"
        cut.write_bytes(data[: len(data) * k // 10])
        msg = _load_error(cut)
        assert str(cut) in msg and ("not a readable netCDF" in msg or "checksum" in msg), msg


def test_posterior_file_errors(tmp_path):
    """The posterior file: variables it needs and the version attribute are checked too."""
    from crowdgp.inference.posterior_file import load_posterior, save_posterior

    dims = ("chain", "draw", "goal", "axis")
    shape = (1, 3, 2, 2)
    post = xr.Dataset({"sigma_f": (dims, np.ones(shape)), "mean": (dims, np.zeros(shape)),
                       "lengthscale": (dims + ("cell",), np.ones(shape + (4,)))})
    tree = xr.DataTree.from_dict({
        "/posterior": post,
        "/sample_stats": xr.Dataset({"diverging": (dims, np.zeros(shape, bool))}),
        "/constant_data": xr.Dataset({"num_peds": ("goal", [1, 2])}),
    })
    path = save_posterior(tmp_path / "post.nc", tree, CONFIG, DATA_HASH)
    with pytest.raises(ModelFileError, match=r"posterior.*lacks variables \['sigma_n'\]"):
        load_posterior(path)
    with h5py.File(path, "r+") as fh:
        fh.attrs["format_version"] = "1"
    with pytest.raises(ModelFileError, match="posterior format version '1' is not an integer"):
        load_posterior(path)


# --------------------------------------------------------------------------- no pickle, no code


PACKAGE_DIRS = ("crowdgp", "models", "inference", "analysis")
#: what could run code or unpickle objects from a data file
UNSAFE = re.compile(
    r"\bpickle\b|cPickle|\bdill\b|joblib|cloudpickle|allow_pickle\s*=\s*True|\bshelve\b|\bmarshal\b"
    r"|torch\.load|yaml\.(?:unsafe_)?load\(|\beval\(|\bexec\(|__import__|import_module\("
    r"|engine\s*=\s*[\"'](?:pydap|zarr|pseudonetcdf)"
)


def _code_lines():
    root = Path(__file__).resolve().parent.parent
    for folder in PACKAGE_DIRS:
        for path in sorted((root / folder).rglob("*.py")):
            for lineno, line in enumerate(path.read_text().splitlines(), start=1):
                code = line.split("#", 1)[0]
                yield path.relative_to(root).as_posix(), lineno, code


def test_no_pickle_and_no_code_from_data_files():
    """Nothing in the package unpickles or evaluates: files are netCDF, JSON, CSV and text.

    Dynamic imports are allowed only of crowdgp's own modules: the CLI's table of subcommands
    (module names are literals there), the method registry's discovery (the modules found in
    ``crowdgp.inference``'s own folders) and ``__import__("crowdgp....")``.
    ``np.load`` is only allowed with ``allow_pickle=False`` spelled out.
    """
    hits = [
        (p, n, c.strip()) for p, n, c in _code_lines()
        if UNSAFE.search(c) and not c.strip().startswith(('"""', "'")) and "no pickle" not in c
    ]

    def allowed(path: str, code: str) -> bool:  # imports of crowdgp's own modules by literal name
        dynamic_import = "import_module(" in code or "__import__(" in code
        own = path in ("crowdgp/cli.py", "inference/predictors.py") or re.search(
            r"""__import__\(f?["']crowdgp\.""", code)
        return dynamic_import and bool(own) and not re.search(r"pickle|eval\(|exec\(", code)

    assert [h for h in hits if not allowed(h[0], h[2])] == []
    loads = [(p, n, c.strip()) for p, n, c in _code_lines() if re.search(r"\bnp\.load\(|numpy\.load\(", c)]
    assert all("allow_pickle=False" in c for _, _, c in loads), loads


def test_netcdf_is_opened_only_with_h5netcdf():
    """Every xarray open names the engine (no guessing a backend from the file's bytes)."""
    opens = [(p, n, c.strip()) for p, n, c in _code_lines()
             if re.search(r"\b(?:open_dataset|open_datatree|open_dataarray|load_dataset|open_mfdataset)\(", c)]
    assert opens, "expected the model and posterior loaders here"
    assert all('engine="h5netcdf"' in c for _, _, c in opens), opens


def test_a_posterior_of_other_data_is_refused_naming_file_and_hashes():
    from crowdgp.fileformat import check_data_hash

    check_data_hash("p.nc", "ab" * 32, "ab" * 32)
    with pytest.raises(ModelFileError, match=r"p.nc: sampled on data 000000000000, this scene is abababababab"):
        check_data_hash("p.nc", "0" * 64, "ab" * 32)
    with pytest.raises(ModelFileError, match="sampled on data None"):
        check_data_hash("p.nc", None, "ab" * 32)  # a file without the attribute
