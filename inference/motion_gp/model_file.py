"""crowdgp's fitted model (the ``crowdgp`` method) as an open, self-describing netCDF file.

What :func:`save_motion_gp` writes is everything :class:`~crowdgp.inference.motion_gp.predictor.MotionGPPredictor`
reads to predict, so that a predictor rebuilt by :func:`load_motion_gp` draws bit-identical samples
with the same PRNG key (no training data is stored: the GP's DTC predictive is kept precomputed).

Dims: ``axis`` (``along``, ``lateral``: the heading frame's two axes, one GP and one motion
axis each), ``input`` (D, the GP's input: ``M^2`` grid cells, goal direction, speed, as the
options enable them), ``inducing`` and ``inducing_col`` (m, the DTC inducing inputs), ``goal``
(the scene's destinations).

Variables, with ``has_motion = 1`` (the damped-velocity motion prior's MAP,
:class:`~crowdgp.models.motion_gp.prior.MotionParams`; :class:`~crowdgp.inference.motion_gp.prior_fit.MotionFit`):
``motion_phi``, ``motion_q_d``, ``motion_q_u``, ``motion_r``, ``motion_kappa``, ``motion_kappa_r``
``(axis,)``, ``motion_pool`` ``()``, ``motion_objective``, ``motion_converged``, ``motion_num_windows``
``()``. With ``has_correction = 1`` (the heading-frame residual GP's MAP and its DTC predictive,
:class:`~crowdgp.inference.motion_gp.correction_fit.ResidualFit`,
:class:`~crowdgp.models.motion_gp.correction.DTCPredictor`): ``gp_sigma_f``, ``gp_sigma_n``,
``gp_mean`` ``(axis,)``, ``gp_lengthscale`` ``(axis, input)``, ``gp_inducing`` ``(inducing, input)``,
``gp_a`` ``(axis, inducing)``, ``gp_b`` ``(axis, inducing, inducing_col)``, ``gp_objective``,
``gp_converged``, ``gp_num_pairs`` ``()``, ``gp_goal_counts`` ``(goal,)``.

Attributes: ``kind`` (:data:`KIND`), ``format_version``, ``method`` (``crowdgp``), ``has_motion``,
``has_correction`` (0/1), every :class:`~crowdgp.models.motion_gp.options.MotionGPOptions` field as
``motion_gp_<field>`` (the config's key; booleans as 0/1), the provenance of
:func:`crowdgp.provenance.netcdf_attrs` (``config`` JSON, ``data_sha256``, ``code_version``,
``packages``) and ``content_sha256`` over all of it, so that a missing, truncated, tampered or
wrong-kind file gets a clear :class:`~crowdgp.errors.ModelFileError` naming it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import xarray as xr

from crowdgp.config import Config
from crowdgp.errors import ModelFileError
from crowdgp.fileformat import (
    check_checksum,
    check_header,
    check_present,
    content_hash,
    read_config,
    read_netcdf,
    write_netcdf,
)
from crowdgp.inference.motion_gp.correction_fit import ResidualFit
from crowdgp.inference.motion_gp.predictor import MotionGPPredictor
from crowdgp.inference.motion_gp.prior_fit import MotionFit
from crowdgp.models.motion_gp.correction import DTCPredictor, GPHyper
from crowdgp.models.motion_gp.options import MotionGPOptions
from crowdgp.models.motion_gp.prior import MotionParams
from crowdgp.provenance import netcdf_attrs

KIND = "crowdgp.motion_gp_model"
FORMAT_VERSION = 1
METHOD = "crowdgp"
AXES = ("along", "lateral")
#: the kind of the paper's model file (:mod:`crowdgp.inference.model_file`), named in errors
OURS_KIND = "crowdgp.interaction_model"

_MOTION_DIMS = {
    "motion_phi": ("axis",),
    "motion_q_d": ("axis",),
    "motion_q_u": ("axis",),
    "motion_r": ("axis",),
    "motion_kappa": ("axis",),
    "motion_pool": (),
    "motion_kappa_r": ("axis",),
    "motion_objective": (),
    "motion_converged": (),
    "motion_num_windows": (),
}
_GP_DIMS = {
    "gp_sigma_f": ("axis",),
    "gp_lengthscale": ("axis", "input"),
    "gp_sigma_n": ("axis",),
    "gp_mean": ("axis",),
    "gp_inducing": ("inducing", "input"),
    "gp_a": ("axis", "inducing"),
    "gp_b": ("axis", "inducing", "inducing_col"),
    "gp_objective": (),
    "gp_converged": (),
    "gp_num_pairs": (),
    "gp_goal_counts": ("goal",),
}
#: MotionParams fields in the order of the NamedTuple
_PARAMS = MotionParams._fields
_UNITS = {"q_d": "px^2/step^2", "q_u": "px^2/step^2", "r": "px^2", "phi": "1", "kappa": "1",
          "kappa_r": "1", "pool": "1"}
_OPTION_PREFIX = MotionGPOptions.prefix
#: attributes every file has (the options' are added by name)
_ATTRS = ("method", "has_motion", "has_correction", "config", "data_sha256", "code_version")


# --- writing -------------------------------------------------------------------------------------


def _parts(model, opts: MotionGPOptions | None):
    """``(fit, motion, opts)`` of a predictor or a ``(fit, motion)`` pair."""
    if isinstance(model, MotionGPPredictor):
        if model.motion_draws is not None:
            raise ValueError(
                "save_motion_gp: this predictor rolls out posterior draws of the motion prior "
                "(crowdgp_nuts); the file holds the MAP model only (the draws are in its "
                "motion_posterior.nc)"
            )
        return model.fit, model.motion, model.opts if opts is None else opts
    if isinstance(model, (tuple, list)) and len(model) == 2:
        fit, motion = model
        if opts is None:
            opts = fit.opts if fit is not None else None
        if opts is None:
            raise ValueError("save_motion_gp: give opts with a (None, motion) pair")
        return fit, motion, opts
    raise TypeError(f"save_motion_gp: expected a MotionGPPredictor or a (fit, motion) pair, got {type(model)!r}")


def _option_attrs(opts: MotionGPOptions) -> dict:
    out = {}
    for f in dataclasses.fields(opts):
        value = getattr(opts, f.name)
        out[_OPTION_PREFIX + f.name] = int(value) if isinstance(value, bool) else value
    return out


def to_dataset(fit: ResidualFit | None, motion: MotionFit | None, opts: MotionGPOptions) -> xr.Dataset:
    """The arrays and structural attributes of a model (no provenance, no checksum)."""
    if opts.motion and motion is None:
        raise ValueError("save_motion_gp: the options use the motion prior (motion=True) but there is no motion fit")
    if fit is None and (not opts.motion or opts.gp_gain > 0):
        raise ValueError("save_motion_gp: the options need the GP correction (motion off or gp_gain > 0) "
                         "but there is no GP fit")
    data_vars: dict = {}
    if motion is not None:
        p = motion.params
        for name in _PARAMS:
            value = np.asarray(getattr(p, name), np.float64)
            dims = _MOTION_DIMS[f"motion_{name}"]
            if value.shape != tuple(2 for _ in dims):
                raise ValueError(f"save_motion_gp: motion parameter {name} has shape {value.shape}")
            data_vars[f"motion_{name}"] = (dims, value, {"units": _UNITS[name]})
        data_vars["motion_objective"] = ((), np.float64(motion.objective), {"long_name": "log joint at the MAP"})
        data_vars["motion_converged"] = ((), np.int8(bool(motion.converged)))
        data_vars["motion_num_windows"] = ((), np.int64(motion.num_windows))
    if fit is not None:
        pred, h = fit.predictor, fit.predictor.hyper
        data_vars.update({
            "gp_sigma_f": (("axis",), np.asarray(h.sigma_f, np.float64), {"units": "px/step"}),
            "gp_lengthscale": (("axis", "input"), np.asarray(h.lengthscale, np.float64)),
            "gp_sigma_n": (("axis",), np.asarray(h.sigma_n, np.float64), {"units": "px/step"}),
            "gp_mean": (("axis",), np.asarray(h.mean, np.float64), {"units": "px/step"}),
            "gp_inducing": (("inducing", "input"), np.asarray(pred.z, np.float64),
                            {"long_name": "DTC inducing inputs (k-means of the training inputs)"}),
            "gp_a": (("axis", "inducing"), np.asarray(pred.a, np.float64),
                     {"long_name": "DTC predictive mean weights"}),
            "gp_b": (("axis", "inducing", "inducing_col"), np.asarray(pred.b, np.float64),
                     {"long_name": "DTC predictive variance matrix (Sigma - K_ZZ^-1)"}),
            "gp_objective": ((), np.float64(fit.objective), {"long_name": "log joint at the MAP"}),
            "gp_converged": ((), np.int8(bool(fit.converged))),
            "gp_num_pairs": ((), np.int64(fit.num_pairs)),
            "gp_goal_counts": (("goal",), np.asarray(fit.goal_counts, np.int64),
                               {"long_name": "training pedestrians per true goal"}),
        })
    ds = xr.Dataset(data_vars, coords={"axis": list(AXES)})
    ds.attrs.update(method=METHOD, has_motion=int(motion is not None), has_correction=int(fit is not None),
                    **_option_attrs(opts))
    return ds


def save_motion_gp(path: str | Path, model, config: Config, data_hash: str, *,
                   opts: MotionGPOptions | None = None) -> Path:
    """Write crowdgp's model atomically to ``path`` (netCDF4 via h5netcdf; module docstring).

    Args:
        model: a :class:`~crowdgp.inference.motion_gp.predictor.MotionGPPredictor` (the MAP one,
            not ``crowdgp_nuts``'s) or a ``(ResidualFit | None, MotionFit | None)`` pair.
        config: the run's config (grid geometry, and provenance). data_hash: the scene's SHA-256.
        opts: the model options (default: the predictor's, else the fit's).
    """
    fit, motion, opts = _parts(model, opts)
    if isinstance(model, MotionGPPredictor):
        for key in ("grid_size", "window_px"):
            if getattr(model.config, key) != getattr(config, key):
                raise ValueError(f"save_motion_gp: the predictor's {key} {getattr(model.config, key)!r} "
                                 f"is not the config's {getattr(config, key)!r}")
    ds = to_dataset(fit, motion, opts)
    return write_netcdf(path, ds, tag=("kind", KIND), version=FORMAT_VERSION,
                        attrs=netcdf_attrs(config, data_hash), checksum=content_hash)


# --- reading -------------------------------------------------------------------------------------


class LoadedMotionGP:
    """A crowdgp model file read back.

    Attributes:
        fit: the GP correction (``None`` when the file has none). motion: the motion prior's MAP
        (``None`` when the options do not use it). opts: the model options. config: the config
        it was fitted with. data_hash: SHA-256 of the data it was fitted on. code_version.
    """

    def __init__(self, fit: ResidualFit | None, motion: MotionFit | None, opts: MotionGPOptions,
                 config: Config, data_hash: str, code_version: str):
        self.fit = fit
        self.motion = motion
        self.opts = opts
        self.config = config
        self.data_hash = data_hash
        self.code_version = code_version

    def predictor(self, config: Config | None = None, *, name: str = METHOD) -> MotionGPPredictor:
        """The predictor of these fits; ``config`` (default: the file's) sets the samples, and
        must have the file's grid geometry (``grid_size``, ``window_px``)."""
        config = self.config if config is None else config
        for key in ("grid_size", "window_px"):
            if getattr(config, key) != getattr(self.config, key):
                raise ModelFileError(f"the model was fitted with {key} {getattr(self.config, key)!r}, "
                                     f"not {getattr(config, key)!r}")
        return MotionGPPredictor(self.fit, config, motion=self.motion, opts=self.opts, name=name)


def _scalar(value):
    return value.item() if isinstance(value, np.generic) else value


def _flag(ds: xr.Dataset, name: str, path: Path) -> bool:
    value = _scalar(ds.attrs[name])
    if isinstance(value, bool) or value not in (0, 1):
        raise ModelFileError(f"{path}: attribute {name!r} must be 0 or 1, got {value!r}")
    return bool(value)


def _options(ds: xr.Dataset, path: Path) -> MotionGPOptions:
    names = [_OPTION_PREFIX + f.name for f in dataclasses.fields(MotionGPOptions)]
    check_present(path, ds.attrs, names, kind="option attributes")
    values = {}
    for f in dataclasses.fields(MotionGPOptions):
        key = _OPTION_PREFIX + f.name
        raw = _scalar(ds.attrs[key])
        kind = f.type if isinstance(f.type, str) else f.type.__name__
        ok = {"bool": isinstance(raw, int) and not isinstance(raw, bool) and raw in (0, 1),
              "int": isinstance(raw, int) and not isinstance(raw, bool),
              "float": isinstance(raw, (int, float)) and not isinstance(raw, bool),
              "str": isinstance(raw, str)}.get(kind, False)
        if not ok:
            raise ModelFileError(f"{path}: option attribute {key!r} = {raw!r} is not a {kind}")
        values[f.name] = {"bool": bool, "int": int, "float": float, "str": str}[kind](raw)
    try:
        return MotionGPOptions(**values)
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"{path}: invalid model options ({exc})") from None


def _check_variables(ds: xr.Dataset, path: Path, dims: dict) -> None:
    check_present(path, ds.variables, dims)
    for name, want in dims.items():
        if ds[name].dims != want:
            raise ModelFileError(f"{path}: variable {name!r} has dims {ds[name].dims}, expected {want}")
        values = ds[name].values
        if not np.issubdtype(values.dtype, np.number):
            raise ModelFileError(f"{path}: variable {name!r} is not numeric ({values.dtype})")
        if not np.all(np.isfinite(values)):
            raise ModelFileError(f"{path}: variable {name!r} holds non-finite values")


def _positive(ds: xr.Dataset, path: Path, names, what: str, strict: bool = True) -> None:
    for name in names:
        v = ds[name].values
        if not (np.all(v > 0) if strict else np.all(v >= 0)):
            raise ModelFileError(f"{path}: variable {name!r} must be {'positive' if strict else 'non-negative'} "
                                 f"({what})")


def _validate(ds: xr.Dataset, path: Path, opts: MotionGPOptions, config: Config,
              has_motion: bool, has_correction: bool) -> None:
    if "axis" not in ds.sizes or ds.sizes["axis"] != 2:
        raise ModelFileError(f"{path}: dims {dict(ds.sizes)}: expected axis=2")
    if has_motion != opts.motion:
        raise ModelFileError(f"{path}: has_motion={int(has_motion)} but the options say motion={opts.motion}")
    if not has_correction and (not opts.motion or opts.gp_gain > 0):
        raise ModelFileError(f"{path}: the options need the GP correction (motion={opts.motion}, "
                             f"gp_gain={opts.gp_gain}) but the file has none")
    if has_motion:
        _check_variables(ds, path, _MOTION_DIMS)
        _positive(ds, path, ("motion_q_d", "motion_q_u", "motion_r", "motion_pool"), "a variance or scale")
        _positive(ds, path, ("motion_kappa", "motion_kappa_r"), "a speed scaling", strict=False)
        phi = ds["motion_phi"].values
        if not np.all((phi > 0) & (phi <= 1)):
            raise ModelFileError(f"{path}: variable 'motion_phi' must lie in (0, 1] (a damping factor)")
    if has_correction:
        _check_variables(ds, path, _GP_DIMS)
        _positive(ds, path, ("gp_sigma_f", "gp_lengthscale", "gp_sigma_n"), "a GP hyperparameter")
        if ds.sizes["inducing"] != ds.sizes["inducing_col"] or ds.sizes["inducing"] < 1:
            raise ModelFileError(f"{path}: gp_b must be square over at least one inducing input, "
                                 f"got {ds.sizes['inducing']} x {ds.sizes['inducing_col']}")
        want = opts.input_dim(config.grid_size**2)
        if ds.sizes["input"] != want:
            raise ModelFileError(f"{path}: the GP's input has {ds.sizes['input']} dims, but its options and "
                                 f"grid ({config.grid_size} x {config.grid_size}) make {want}")
        if np.any(ds["gp_goal_counts"].values < 0) or int(ds["gp_num_pairs"].values) < 1:
            raise ModelFileError(f"{path}: gp_goal_counts must be non-negative and gp_num_pairs >= 1")


def _motion_fit(ds: xr.Dataset) -> MotionFit:
    params = MotionParams(*(jnp.asarray(ds[f"motion_{name}"].values) for name in _PARAMS))
    return MotionFit(params, float(ds["motion_objective"].values), bool(ds["motion_converged"].values),
                     int(ds["motion_num_windows"].values))


def _residual_fit(ds: xr.Dataset, opts: MotionGPOptions) -> ResidualFit:
    j = jnp.asarray
    hyper = GPHyper(sigma_f=j(ds["gp_sigma_f"].values), lengthscale=j(ds["gp_lengthscale"].values),
                    sigma_n=j(ds["gp_sigma_n"].values), mean=j(ds["gp_mean"].values))
    pred = DTCPredictor(hyper, j(ds["gp_inducing"].values), j(ds["gp_a"].values), j(ds["gp_b"].values))
    return ResidualFit(opts, pred, float(ds["gp_objective"].values), bool(ds["gp_converged"].values),
                       int(ds["gp_num_pairs"].values), np.asarray(ds["gp_goal_counts"].values, np.int64))


def load_motion_gp(path: str | Path) -> LoadedMotionGP:
    """Read a file of :func:`save_motion_gp`; a clear :class:`~crowdgp.errors.ModelFileError`
    naming the file if it is missing, not netCDF, another kind of file (e.g. the paper's model of
    ``crowdgp fit --method ours``), of another format version, modified, or incomplete."""
    path = Path(path)
    ds = read_netcdf(path, "crowdgp model")
    if ds.attrs.get("kind") == OURS_KIND:
        raise ModelFileError(f"{path}: the interaction model of `crowdgp fit --method ours` (kind={OURS_KIND!r}), "
                             f"not crowdgp's model (kind={KIND!r}): use it with --method ours, or fit this "
                             "one with `crowdgp fit --method crowdgp`")
    check_header(ds.attrs, path, what="crowdgp model", tag=("kind", KIND),
                 description="motion-prior + GP-correction model", version=FORMAT_VERSION,
                 advice="refit it with `crowdgp fit --method crowdgp`")
    check_checksum(ds.attrs, path, lambda: content_hash(ds))
    check_present(path, ds.attrs, _ATTRS, kind="attributes")
    if ds.attrs["method"] != METHOD:
        raise ModelFileError(f"{path}: method {ds.attrs['method']!r}, this reader reads {METHOD!r}")
    config = read_config(ds.attrs, path)
    opts = _options(ds, path)
    has_motion, has_correction = _flag(ds, "has_motion", path), _flag(ds, "has_correction", path)
    _validate(ds, path, opts, config, has_motion, has_correction)
    motion = _motion_fit(ds) if has_motion else None
    fit = _residual_fit(ds, opts) if has_correction else None
    return LoadedMotionGP(fit, motion, opts, config, str(ds.attrs["data_sha256"]), str(ds.attrs["code_version"]))
