"""The NUTS posterior of the interaction model as an ArviZ netCDF file (no pickle).

The file is the ArviZ 1.x ``DataTree`` of :func:`crowdgp.inference.nuts_fit.fit_nuts` written with
``DataTree.to_netcdf`` (h5netcdf), one netCDF group per ArviZ group:

- ``posterior``: ``sigma_f``, ``sigma_n``, ``mean`` (chain, draw, goal, axis) and ``lengthscale``
  (chain, draw, goal, axis, cell), px/step and neighbour counts;
- ``sample_stats``: NUTS statistics per GP (chain, draw, goal, axis);
- ``constant_data``: the collapsed training data (goal, axis, distinct[, cell]) and the goal
  positions, so that "own+train" conditioning needs no refit and no scene (we store rather than
  refit: 0.2 MB, and a reloaded posterior is then usable on its own);
- ``log_likelihood`` (per training pedestrian), ``log_prior``, ``prior``, ``observed_data`` and a
  complete child tree per GP (:mod:`crowdgp.inference.nuts_fit`), for ArviZ's workflow
  (``loo``, ``compare``, ``psense``, ``plot_energy`` on a child). With the predictive groups the
  file grows with draws x pairs (ETH, 4 x 1000 draws: 67 MB), so report folders record its
  SHA-256 and do not commit it.

Root attributes carry the config (JSON), the data SHA-256, the code version, package versions,
the file format version and a SHA-256 over the posterior and constant-data arrays, so a truncated,
tampered or incompatible file raises :class:`~crowdgp.errors.ModelFileError`. It also opens with
``arviz.from_netcdf(path)`` (= ``xarray.open_datatree``) for any ArviZ analysis.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import NamedTuple

import numpy as np
import xarray as xr

from crowdgp.config import Config
from crowdgp.fileformat import (
    check_checksum,
    check_header,
    check_present,
    read_config,
    read_netcdf,
    write_netcdf,
)
from crowdgp.errors import ModelFileError
from crowdgp.inference.map_fit import InteractionFit
from crowdgp.models.gp import Hyper
from crowdgp.provenance import netcdf_attrs

KIND = "crowdgp.interaction_posterior"
FORMAT_VERSION = 1
_HASHED_GROUPS = ("posterior", "constant_data")


def content_hash(tree: xr.DataTree) -> str:
    """SHA-256 over every array of the hashed groups (names, dtypes, shapes, bytes)."""
    digest = hashlib.sha256()
    for group in _HASHED_GROUPS:
        ds = tree[group].to_dataset()
        for name in sorted(ds.data_vars):
            arr = np.ascontiguousarray(ds[name].values)
            digest.update(f"{group}/{name}".encode())
            digest.update(str(arr.dtype).encode())
            digest.update(str(arr.shape).encode())
            digest.update(arr.tobytes())
    return digest.hexdigest()


def save_posterior(path: str | Path, tree: xr.DataTree, config: Config, data_hash: str,
                   destinations_px=None) -> Path:
    """Write the posterior ``tree`` atomically to ``path`` with provenance attributes."""
    path = Path(path)
    tree = tree.copy()
    if destinations_px is not None:
        dest = np.asarray(destinations_px, dtype=np.float64)
        cd = tree["constant_data"].to_dataset()
        cd["goal_x_px"] = ("goal", dest[:, 0])
        cd["goal_y_px"] = ("goal", dest[:, 1])
        tree["constant_data"] = xr.DataTree(cd)
    return write_netcdf(path, tree, tag=("kind", KIND), version=FORMAT_VERSION,
                        attrs=netcdf_attrs(config, data_hash), checksum=content_hash)


class LoadedPosterior(NamedTuple):
    """A posterior file read back.

    Attributes:
        tree: the ArviZ ``DataTree`` (loaded into memory; the file is closed).
        fit: :class:`InteractionFit` at the posterior median with the stored training data.
        config: the config it was sampled with. data_hash, code_version: provenance.
        destinations_px: ``(G, 2)`` goal positions (NaN if they were not stored).
    """

    tree: xr.DataTree
    fit: InteractionFit
    config: Config
    data_hash: str
    code_version: str
    destinations_px: np.ndarray

    def hyper_draws(self, num_draws: int | None = None) -> Hyper:
        """Hyperparameters with a leading draw axis (see :func:`~crowdgp.inference.nuts_fit.hyper_draws`)."""
        from crowdgp.inference.nuts_fit import hyper_draws

        return hyper_draws(self.tree, num_draws)


#: what :func:`load_posterior` needs in each group (name -> leading dims)
_NEEDED = {
    "posterior": {"sigma_f": ("chain", "draw", "goal", "axis"), "sigma_n": ("chain", "draw", "goal", "axis"),
                  "mean": ("chain", "draw", "goal", "axis"),
                  "lengthscale": ("chain", "draw", "goal", "axis", "cell")},
    "sample_stats": {"diverging": ("chain", "draw", "goal", "axis")},
}


def _validate(tree: xr.DataTree, path: Path) -> None:
    """The posterior sites (finite, positive scales) and the NUTS statistics the loader reads."""
    for group, needed in _NEEDED.items():
        ds = tree[group].to_dataset()
        missing = [name for name in needed if name not in ds.data_vars]
        if missing:
            raise ModelFileError(f"{path}: group {group!r} lacks variables {missing}")
        for name, dims in needed.items():
            if set(ds[name].dims) != set(dims):
                raise ModelFileError(
                    f"{path}: {group}/{name} has dims {ds[name].dims}, expected {dims}"
                )
    post = tree["posterior"].to_dataset()
    for name in _NEEDED["posterior"]:
        values = post[name].values
        if not np.issubdtype(values.dtype, np.number) or not np.all(np.isfinite(values)):
            raise ModelFileError(f"{path}: posterior/{name} holds non-finite or non-numeric values")
        if name != "mean" and not np.all(values > 0):
            raise ModelFileError(f"{path}: posterior/{name} must be positive (a GP hyperparameter)")


def load_posterior(path: str | Path) -> LoadedPosterior:
    """Read a posterior file; a clear :class:`ModelFileError` if it is not a whole crowdgp posterior."""
    from crowdgp.inference.nuts_fit import median_fit

    path = Path(path)
    tree = read_netcdf(path, "posterior", tree=True)
    check_header(tree.attrs, path, what="posterior", tag=("kind", KIND), description="interaction posterior",
                 version=FORMAT_VERSION, advice="sample it again")
    check_present(path, tree.children, ("posterior", "sample_stats", "constant_data"), "groups")
    check_checksum(tree.attrs, path, lambda: content_hash(tree))
    config = read_config(tree.attrs, path)
    _validate(tree, path)
    cd = tree["constant_data"]
    if "goal_x_px" in cd:
        dest = np.stack([cd["goal_x_px"].values, cd["goal_y_px"].values], axis=1)
    else:
        dest = np.full((cd.sizes["goal"], 2), np.nan)
    fit = median_fit(tree, jitter=config.jitter)
    return LoadedPosterior(tree, fit, config, str(tree.attrs["data_sha256"]), str(tree.attrs["code_version"]), dest)
