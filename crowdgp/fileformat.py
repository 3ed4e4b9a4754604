"""crowdgp's netCDF files: the one writer and the checks every reader makes before it trusts a file.

Every format (model, posteriors, samples, forecasts, crowdgp's model) is written by
:func:`write_netcdf`: its tag and ``format_version``, optional provenance
(:func:`crowdgp.provenance.netcdf_attrs`) and content checksum, written atomically (an interrupted
write leaves the old file or none).

Model (``model.nc``), posterior (``posterior.nc``), samples (``samples.nc``) and forecast files
share one prologue: the file exists and is whole netCDF, it carries crowdgp's tag (``kind`` or
``format``) and an integer ``format_version`` equal to the one this code reads, the variables or
groups it needs are there and, where the format has one, the content checksum matches. Each
failure is a :class:`~crowdgp.errors.ModelFileError` naming the file and the problem, and says
what to do (refit, sample again, rerun).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import xarray as xr

from crowdgp.atomic import atomic_path
from crowdgp.errors import ModelFileError


def write_netcdf(path: str | Path, obj: xr.Dataset | xr.DataTree, *, tag: tuple[str, str], version: int,
                 attrs: dict | None = None, checksum: Callable | None = None,
                 encoding: dict | None = None) -> Path:
    """Write ``obj`` (a copy: the caller's object is not touched) to ``path`` atomically.

    Args:
        tag: ``(name, value)``, the attribute a reader checks (:func:`check_header`).
        version: the ``format_version`` attribute.
        attrs: more attributes (provenance, options), set after the tag.
        checksum: ``checksum(obj) -> str`` stored as ``content_sha256`` once the attributes are set.
        encoding: xarray's per-variable encoding (a ``Dataset`` only).
    """
    path = Path(path)
    obj = obj.copy()
    obj.attrs.update({tag[0]: tag[1], "format_version": version, **(attrs or {})})
    if checksum is not None:
        obj.attrs["content_sha256"] = checksum(obj)
    with atomic_path(path) as tmp:
        if encoding is None:
            obj.to_netcdf(tmp, engine="h5netcdf")
        else:
            obj.to_netcdf(tmp, engine="h5netcdf", encoding=encoding)
    return path


def content_hash(ds: xr.Dataset) -> str:
    """SHA-256 over every stored array of a ``Dataset`` (data variables and coordinates) and every
    attribute but the checksum itself (e.g. the config)."""
    digest = hashlib.sha256()
    for name in sorted(ds.variables):
        arr = np.ascontiguousarray(ds[name].values)
        digest.update(name.encode())
        digest.update(str(arr.dtype).encode())
        digest.update(str(arr.shape).encode())
        digest.update(arr.tobytes())
    for key in sorted(k for k in ds.attrs if k != "content_sha256"):
        value = ds.attrs[key]
        value = value.item() if isinstance(value, np.generic) else value
        digest.update(f"{key}={value!r}\n".encode())
    return digest.hexdigest()


def read_netcdf(path: str | Path, what: str, *, tree: bool = False) -> xr.Dataset | xr.DataTree:
    """The whole file loaded into memory (a ``DataTree`` with ``tree=True``).

    Raises:
        ModelFileError: the file does not exist or is not readable netCDF.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: {what} file does not exist")
    try:
        if tree:
            with xr.open_datatree(path, engine="h5netcdf") as handle:
                return handle.load()
        with xr.open_dataset(path, engine="h5netcdf") as handle:
            return handle.load()
    except Exception as exc:  # h5py/xarray raise many types for a broken file
        raise ModelFileError(f"{path}: not a readable netCDF {what} file ({type(exc).__name__}: {exc})") from None


def format_version(attrs, path: Path, what: str, advice: str, expected: int) -> int:
    """The ``format_version`` attribute as an int; a clear error if it is missing or not one."""
    value = attrs.get("format_version")
    value = value.item() if isinstance(value, np.generic) else value
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return int(value)
    raise ModelFileError(
        f"{path}: {what} format version {value!r} is not an integer, this crowdgp reads version "
        f"{expected}; {advice}"
    )


def check_header(attrs, path: str | Path, *, what: str, tag: tuple[str, str], description: str,
                 version: int, advice: str) -> None:
    """The tag attribute (``tag = (name, value)``) and the format version.

    Raises:
        ModelFileError: ``not a crowdgp <description> (<name>=...)``, or a version other than
            ``version`` (``<what> format version V, this crowdgp reads version W; <advice>``).
    """
    path = Path(path)
    name, value = tag
    if attrs.get(name) != value:
        raise ModelFileError(f"{path}: not a crowdgp {description} ({name}={attrs.get(name)!r})")
    found = format_version(attrs, path, what, advice, version)
    if found != version:
        raise ModelFileError(f"{path}: {what} format version {found}, this crowdgp reads version {version}; {advice}")


def check_present(path: str | Path, have: Iterable[str], need: Iterable[str], kind: str = "variables") -> None:
    """Every name of ``need`` is in ``have``; else ``missing <kind> [...]``."""
    have = set(have)
    missing = [n for n in need if n not in have]
    if missing:
        raise ModelFileError(f"{Path(path)}: missing {kind} {missing}")


def check_checksum(attrs, path: str | Path, digest: Callable[[], str]) -> None:
    """The stored ``content_sha256`` equals ``digest()`` (computed only when the file has one)."""
    if attrs.get("content_sha256") != digest():
        raise ModelFileError(f"{Path(path)}: content checksum mismatch: the file was modified or damaged")


def read_config(attrs, path: str | Path):
    """The :class:`~crowdgp.config.Config` a file was made with (its ``config`` attribute, JSON).

    Raises:
        ModelFileError: the attribute is missing, not JSON, or not a valid config.
    """
    from crowdgp.config import Config

    try:
        return Config.from_json(attrs["config"])
    except (KeyError, TypeError, ValueError) as exc:  # ConfigError and JSONDecodeError are ValueErrors
        raise ModelFileError(f"{Path(path)}: invalid config attribute ({exc})") from None


def check_data_hash(path: str | Path, found, expected: str) -> None:
    """A posterior read from ``path`` was sampled on this scene's data: its recorded SHA-256
    ``found`` equals ``expected``; else ``sampled on data <found>, this scene is <expected>``."""
    if found != expected:
        raise ModelFileError(f"{path}: sampled on data {str(found)[:12]}, this scene is {expected[:12]}")
