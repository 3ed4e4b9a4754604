"""One interface for every prediction method, so the evaluation loop exists once.

A method is a :class:`Predictor`: given a :class:`~crowdgp.inference.crowd.Crowd` (the observed
past only), a horizon and a PRNG key, it returns a :class:`Prediction`. Methods are built from the
training part of a scene by a factory registered in :data:`REGISTRY` under their table name:

    @register("constant_velocity")
    def build(scene, split, config) -> Predictor: ...

Adding a method (a Kalman filter, a variant of ours) is one small module with one factory.
"""

from __future__ import annotations

from collections.abc import Callable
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
REGISTRY: dict[str, Factory] = {}


def register(name: str) -> Callable[[Factory], Factory]:
    def deco(factory: Factory) -> Factory:
        if name in REGISTRY:
            raise ValueError(f"method {name!r} registered twice")
        REGISTRY[name] = factory
        return factory

    return deco
