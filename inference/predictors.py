"""One interface for every prediction method, and the registry the harness reads.

A method is a :class:`Predictor`: given a :class:`~crowdgp.inference.crowd.Crowd` (the observed
past only), a horizon and a PRNG key, it returns a :class:`Prediction`. Methods are built from the
training part of a scene by a factory registered under their table name, with what the
evaluation harness needs to know about them (:class:`Method`):

    @register("constant_velocity", baseline=True)
    def build(scene, split, config) -> Predictor: ...

Adding a method is one module whose name ends in ``predictor`` or ``predictors`` anywhere under
``crowdgp.inference`` (:func:`load_methods` imports them all) with one registered factory; the
harness (``crowdgp.analysis``) never tests a method's name, it reads the entry.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import pkgutil
from collections.abc import Callable, Iterable, Sequence
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from crowdgp.inference.crowd import Crowd


class Prediction(NamedTuple):
    """A method's forecast of every agent of a crowd.

    Attributes:
        mean_px: ``(H, N, 2)`` the point prediction, pixels (for a sampling method the sample
            mean over samples; for IGP its configured point, MAP sample by default).
        samples_px: ``(S, H, N, 2)`` Monte Carlo samples, pixels, or ``None`` for a deterministic
            method.
        goal_posterior: ``(N, G)`` the method's goal distribution per agent, or ``None``.
    """

    mean_px: NDArray[np.float64]
    samples_px: NDArray[np.float64] | None = None
    goal_posterior: NDArray[np.float64] | None = None


class Predictor(Protocol):
    """What every method implements.

    Attributes:
        name: the method's name in ``table.csv``.
        horizon_independent: ``True`` if the first ``H`` steps of a prediction do not depend on
            the horizon asked for (then the evaluation reuses one rollout of the longest horizon
            and says so); ``False`` otherwise (IGP: its goal observation and weights depend on H).
    """

    name: str
    horizon_independent: bool

    def predict(self, crowd: Crowd, horizon: int, key) -> Prediction:
        """Forecast ``horizon`` steps of every agent of ``crowd`` (pixels)."""
        ...


Factory = Callable[..., Predictor]

#: what a method's factory may read besides (scene, split, config), by keyword: the run's MAP fit
#: of the paper's model (``model.nc``), its NUTS posterior (``posterior.nc``), or crowdgp's
#: motion-prior posterior (``motion_posterior.nc``)
RESOURCES = ("fit", "posterior", "motion_posterior")
#: the file of each posterior resource in a run's folder
RESOURCE_FILES = {"posterior": "posterior.nc", "motion_posterior": "motion_posterior.nc"}
#: the methods ``crowdgp reproduce`` evaluates by default, in the order of its outputs
DEFAULT_METHODS = ("ours", "ours_frozen", "ours_untuned", "igp", "constant_velocity", "social_force", "crowdgp", "crowdgp_cal")
#: the horizons of the paper's Table I
PAPER_HORIZONS = (1, 2, 5, 10, 20)


@dataclasses.dataclass(frozen=True)
class Method:
    """A registered method: its factory and what the harness needs to know about it.

    Calling the entry calls the factory: ``REGISTRY[name](scene, split, config, **resources)``.

    Attributes:
        name: the method's name in ``table.csv``.
        factory: ``(scene, split, config, **kw) -> Predictor``.
        reads: the resource (:data:`RESOURCES`) the factory takes as a keyword, or ``None``.
        sampled: its Monte Carlo samples are kept and scored (``samples.nc``).
        cost: relative evaluation cost; a worker pool starts the costliest first.
        bayes_twin_of: the method whose Bayesian twin this is (the same model under the weak
            prior: its MAP, a Laplace approximation or NUTS, which separate the prior's effect from
            that of integrating over it): ``reproduce --inference nuts`` adds it beside that one.
        published: the paper's Table I values of this method (``paper`` protocol, pixels),
            ``{"ade": (...), "fde": (...)}`` at :data:`PAPER_HORIZONS`, or ``None``.
        paper_model: the paper's own model (whose claims against the other published methods
            the findings check).
        baseline: the reference of paired differences and of "beats" in the findings.
    """

    name: str
    factory: Factory
    reads: str | None = None
    sampled: bool = False
    cost: float = 0.0
    bayes_twin_of: str | None = None
    published: dict[str, tuple[float, ...]] | None = None
    paper_model: bool = False
    baseline: bool = False

    def __post_init__(self) -> None:
        if self.reads is not None and self.reads not in RESOURCES:
            raise ValueError(f"method {self.name!r}: reads must be one of {RESOURCES}, got {self.reads!r}")
        for metric, values in (self.published or {}).items():
            if len(values) != len(PAPER_HORIZONS):
                raise ValueError(f"method {self.name!r}: published {metric} needs {len(PAPER_HORIZONS)} values")

    def __call__(self, *args, **kwargs) -> Predictor:
        return self.factory(*args, **kwargs)


REGISTRY: dict[str, Method] = {}


def register(name: str, **info) -> Callable[[Factory], Factory]:
    """Register ``factory`` as method ``name``; ``info``: the other :class:`Method` fields."""

    def deco(factory: Factory) -> Factory:
        if name in REGISTRY:
            raise ValueError(f"method {name!r} registered twice")
        REGISTRY[name] = Method(name, factory, **info)
        return factory

    return deco


def load_methods() -> dict[str, Method]:
    """Import every method module of ``crowdgp.inference`` (module docstring), once per process,
    and return the registry."""
    _discover()
    return REGISTRY


@functools.cache
def _discover() -> None:
    import crowdgp.inference as package

    for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
        if info.name.rsplit(".", 1)[-1].endswith(("predictor", "predictors")):
            importlib.import_module(info.name)


def method(name: str) -> Method:
    """The registry entry of ``name``; a ``ValueError`` naming the known methods otherwise."""
    registry = load_methods()
    if name not in registry:
        raise ValueError(f"unknown method {name!r}; known: {sorted(registry)}")
    return registry[name]


def with_bayes_twins(names: Sequence[str]) -> list[str]:
    """``names`` followed by the Bayesian twins of each (:attr:`Method.bayes_twin_of`, in the order
    they are registered) that are not listed yet."""
    registry = load_methods()
    out = list(names)
    for name in names:
        out += [m.name for m in registry.values() if m.bayes_twin_of == name and m.name not in out]
    return out


def reading(resource: str, names: Iterable[str]) -> list[str]:
    """The methods of ``names`` whose factory reads ``resource``."""
    return [n for n in names if method(n).reads == resource]


def baseline() -> str:
    """The baseline method's name (:attr:`Method.baseline`)."""
    (name,) = [m.name for m in load_methods().values() if m.baseline]
    return name


def paper_model() -> str:
    """The paper's model's name (:attr:`Method.paper_model`)."""
    (name,) = [m.name for m in load_methods().values() if m.paper_model]
    return name


def in_table_i(name: str) -> bool:
    """The paper's Table I has a column for ``name`` (:attr:`Method.published`)."""
    entry = load_methods().get(name)
    return entry is not None and entry.published is not None


def published(name: str, metric: str, horizon: int) -> float | None:
    """The paper's Table I value of ``name`` (``paper`` protocol, px), or ``None``."""
    entry = load_methods().get(name)
    values = (entry.published or {}).get(metric) if entry is not None else None
    if values is None or horizon not in PAPER_HORIZONS:
        return None
    return values[PAPER_HORIZONS.index(horizon)]


def build(name: str, scene, split, config, **resources) -> Predictor:
    """Method ``name`` built on ``split``, given the resources it reads (:attr:`Method.reads`;
    the others in ``resources`` are not passed). A ``ValueError`` when its resource is missing."""
    entry = method(name)
    if entry.reads is None:
        return entry(scene, split, config)
    if resources.get(entry.reads) is None:
        raise ValueError(f"method {name!r} needs its {entry.reads.replace('_', ' ')} "
                         f"(crowdgp reproduce{'' if entry.reads == 'fit' else ' --inference nuts'})")
    return entry(scene, split, config, **{entry.reads: resources[entry.reads]})
