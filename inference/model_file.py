"""The fitted interaction model as an open, self-describing netCDF file (no pickle).

Dims: ``goal``, ``axis`` (x, y), ``cell`` (M^2 grid cells, row-major over the image window),
``distinct`` (distinct training grids, padded). Attributes carry the config (JSON), the data's
SHA-256, the code version, the file format version and a SHA-256 over the stored arrays, so a
truncated, tampered or incompatible file gets a clear :class:`~crowdgp.errors.ModelFileError`.
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import xarray as xr

from crowdgp.config import Config
from crowdgp.fileformat import (
    check_checksum,
    check_header,
    content_hash,
    read_config,
    read_netcdf,
    write_netcdf,
)
from crowdgp.errors import ModelFileError
from crowdgp.inference.map_fit import AXES, InteractionFit
from crowdgp.models.gp import Collapsed, Hyper
from crowdgp.provenance import netcdf_attrs

KIND = "crowdgp.interaction_model"
FORMAT_VERSION = 1
_HYPER = ("sigma_f", "lengthscale", "sigma_n", "mean")
_DATA = ("inputs", "mean", "counts", "within_ss", "mask")


def to_dataset(fit: InteractionFit, config: Config, data_hash: str, destinations_px) -> xr.Dataset:
    gc = ("goal", "axis")
    data_vars = {
        "sigma_f": (gc, np.asarray(fit.hyper.sigma_f), {"units": "px/step", "long_name": "signal std (eq. 3)"}),
        "lengthscale": (gc + ("cell",), np.asarray(fit.hyper.lengthscale), {"units": "neighbour count"}),
        "sigma_n": (gc, np.asarray(fit.hyper.sigma_n), {"units": "px/step", "long_name": "noise std (eq. 3)"}),
        "mean": (gc, np.asarray(fit.hyper.mean), {"units": "px/step"}),
        "log_marginal": (gc, np.asarray(fit.log_marginal), {"long_name": "eq. 4 at the optimum"}),
        "objective": (gc, np.asarray(fit.objective)),
        "converged": (gc, np.asarray(fit.converged).astype(np.int8)),
        "num_peds": (("goal",), np.asarray(fit.num_peds)),
        "num_pairs": (("goal",), np.asarray(fit.num_pairs)),
        "num_distinct": (("goal",), np.asarray(fit.num_distinct)),
        "train_inputs": (gc + ("distinct", "cell"), np.asarray(fit.data.inputs)),
        "train_mean": (gc + ("distinct",), np.asarray(fit.data.mean)),
        "train_counts": (gc + ("distinct",), np.asarray(fit.data.counts)),
        "train_within_ss": (gc + ("distinct",), np.asarray(fit.data.within_ss)),
        "train_mask": (gc + ("distinct",), np.asarray(fit.data.mask).astype(np.int8)),
    }
    coords = {
        "goal": np.arange(fit.num_goals),
        "axis": list(AXES),
        "cell": np.arange(fit.hyper.lengthscale.shape[-1]),
        "goal_x_px": ("goal", np.asarray(destinations_px)[:, 0]),
        "goal_y_px": ("goal", np.asarray(destinations_px)[:, 1]),
    }
    ds = xr.Dataset(data_vars, coords=coords)
    ds.attrs.update(kind=KIND, format_version=FORMAT_VERSION, mean_function=fit.mean_function,
                    prior=fit.prior, **netcdf_attrs(config, data_hash))
    ds.attrs["content_sha256"] = content_hash(ds)
    return ds


def save_model(path: str | Path, fit: InteractionFit, config: Config, data_hash: str, destinations_px) -> Path:
    """Write the model atomically to ``path`` (netCDF4 via h5netcdf)."""
    ds = to_dataset(fit, config, data_hash, destinations_px)
    return write_netcdf(path, ds, tag=("kind", KIND), version=FORMAT_VERSION, checksum=content_hash)


class LoadedModel:
    """A model file read back: the fit, its config, and the data hash it was trained on."""

    def __init__(self, fit: InteractionFit, config: Config, data_hash: str, code_version: str,
                 destinations_px: np.ndarray):
        self.fit = fit
        self.config = config
        self.data_hash = data_hash
        self.code_version = code_version
        self.destinations_px = destinations_px


#: every variable of a model file and its dims
_DIMS = {
    "sigma_f": ("goal", "axis"),
    "lengthscale": ("goal", "axis", "cell"),
    "sigma_n": ("goal", "axis"),
    "mean": ("goal", "axis"),
    "log_marginal": ("goal", "axis"),
    "objective": ("goal", "axis"),
    "converged": ("goal", "axis"),
    "num_peds": ("goal",),
    "num_pairs": ("goal",),
    "num_distinct": ("goal",),
    "train_inputs": ("goal", "axis", "distinct", "cell"),
    "train_mean": ("goal", "axis", "distinct"),
    "train_counts": ("goal", "axis", "distinct"),
    "train_within_ss": ("goal", "axis", "distinct"),
    "train_mask": ("goal", "axis", "distinct"),
    "goal_x_px": ("goal",),
    "goal_y_px": ("goal",),
}
_ATTRS = ("mean_function", "prior", "data_sha256", "code_version")


def _validate(ds: xr.Dataset, path: Path) -> None:
    """Variables, dims, attributes and values a model needs (a file whose checksum was recomputed
    after an edit, or written by another tool, gets a clear error rather than a crash later)."""
    from crowdgp.config import MEAN_FUNCTIONS, PRIOR_MODES

    missing = [name for name in _DIMS if name not in ds.variables]
    if missing:
        raise ModelFileError(f"{path}: not a whole crowdgp model: missing variables {missing}")
    for name, dims in _DIMS.items():
        if ds[name].dims != dims:
            raise ModelFileError(f"{path}: variable {name!r} has dims {ds[name].dims}, expected {dims}")
    if ds.sizes["axis"] != 2 or ds.sizes["goal"] < 1 or ds.sizes["cell"] < 1:
        raise ModelFileError(f"{path}: dims {dict(ds.sizes)}: expected axis=2 and goal, cell >= 1")
    absent = [key for key in _ATTRS if key not in ds.attrs]
    if absent:
        raise ModelFileError(f"{path}: missing attributes {absent}")
    if ds.attrs["mean_function"] not in MEAN_FUNCTIONS or ds.attrs["prior"] not in PRIOR_MODES:
        raise ModelFileError(
            f"{path}: unknown model options mean_function={ds.attrs['mean_function']!r}, "
            f"prior={ds.attrs['prior']!r}"
        )
    for name in _DIMS:
        values = ds[name].values
        if not np.issubdtype(values.dtype, np.number):
            raise ModelFileError(f"{path}: variable {name!r} is not numeric ({values.dtype})")
        finite = np.isfinite(values)
        if name == "objective":  # NaN where a fit has no objective (posterior medians)
            finite |= np.isnan(values)
        if not np.all(finite):
            raise ModelFileError(f"{path}: variable {name!r} holds non-finite values")
    for name in ("sigma_f", "lengthscale", "sigma_n"):
        if not np.all(ds[name].values > 0):
            raise ModelFileError(f"{path}: variable {name!r} must be positive (a GP hyperparameter)")
    counts, mask = ds["train_counts"].values, ds["train_mask"].values
    if not (np.all(np.isin(mask, (0, 1))) and np.all(counts >= 0) and np.all(mask.sum(-1) >= 1)):
        raise ModelFileError(
            f"{path}: invalid training data (mask must be 0/1 with one entry per GP at least, "
            "counts non-negative)"
        )


def load_model(path: str | Path) -> LoadedModel:
    """Read a model file; a clear :class:`ModelFileError` if it is not a whole crowdgp model."""
    path = Path(path)
    ds = read_netcdf(path, "model")
    check_header(ds.attrs, path, what="model", tag=("kind", KIND), description="interaction model",
                 version=FORMAT_VERSION, advice="refit it")
    check_checksum(ds.attrs, path, lambda: content_hash(ds))
    config = read_config(ds.attrs, path)
    _validate(ds, path)
    j = jnp.asarray
    hyper = Hyper(*(j(ds[name].values) for name in _HYPER))
    data = Collapsed(
        inputs=j(ds["train_inputs"].values),
        mean=j(ds["train_mean"].values),
        counts=j(ds["train_counts"].values),
        within_ss=j(ds["train_within_ss"].values),
        mask=j(ds["train_mask"].values.astype(bool)),
    )
    fit = InteractionFit(
        hyper=hyper,
        data=data,
        log_marginal=ds["log_marginal"].values,
        objective=ds["objective"].values,
        converged=ds["converged"].values.astype(bool),
        num_peds=ds["num_peds"].values,
        num_pairs=ds["num_pairs"].values,
        num_distinct=ds["num_distinct"].values,
        mean_function=str(ds.attrs["mean_function"]),
        prior=str(ds.attrs["prior"]),
    )
    dest = np.stack([ds["goal_x_px"].values, ds["goal_y_px"].values], axis=1)
    return LoadedModel(fit, config, str(ds.attrs["data_sha256"]), str(ds.attrs["code_version"]), dest)
