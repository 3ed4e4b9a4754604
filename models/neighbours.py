"""A neighbour table for grids over Monte Carlo samples: who can be in whose window, in any sample.

A grid (eq. 2) counts only the agents inside its window, so an agent's grid needs only the agents
near it, not the whole crowd. In a joint rollout (Algorithm 1) the grids of one step are counted
in every sample ``s`` of ``S``. This module gives every agent ``i`` one list of candidates shared
by all samples: the agents ``j`` whose *sample box* (the smallest axis-aligned box holding all of
``j``'s sampled positions at this step) comes within ``r`` of ``i``'s on both axes. If ``j`` is
inside ``i``'s window in some sample, their offset there is at most ``r`` on each axis, so the
boxes are that close: the list is a superset of every sample's neighbours (``r = W / 2`` for the
image-aligned window of side ``W``, ``W / sqrt(2)`` for one rotated to a heading). The callers'
own cell test, unchanged, decides who counts in which sample, so counts over the candidates are
the same integers as counts over all pairs.

The box test is one comparison per pair of agents, with no factor ``S``; counting, the work that
grows with ``S``, then visits ``S x C`` offsets per agent instead of ``S x N``.

Never truncating: the table has a static ``capacity`` of slots; ``found`` is the most candidates
any agent has. A result with ``found > capacity`` missed someone: the caller discards it and runs
again with :func:`capacity_for` ``(found)`` slots (a power of two, so a growing table compiles few
shapes). Absent agents are never candidates; positions that are NaN in some samples are left out
of the box (they match no cell there anyway).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

#: relative widening of the box test against rounding (false candidates are harmless)
WIDEN = 1e-6
#: padded crowds of fewer agents count all pairs (packed words win up to 16 agents,
#: :mod:`crowdgp.models.grids`); larger ones a neighbour table. Measured side by side (ETH fit,
#: S = 100, H = 20, synthetic crowds at 1 and 3 per m^2): padded to 32, 26.5 / 21.4 ms with the table
#: against 36.0 / 35.6 ms over all pairs; padded to 64, 107 / 63 ms against 131 / 122 ms. From 64
#: on, so that ETH's crowds (at most 27 people in a frame) keep the programs they compiled before
LOCAL_FROM = 64


class NeighbourTable(NamedTuple):
    """Candidates of every agent, shared by all samples.

    Attributes:
        index: ``(K, C)`` int32, candidate agents (padding slots repeat a valid index).
        ok: ``(K, C)`` bool, real candidates (never the agent itself, never an absent agent).
        found: ``()`` int32, the most candidates of any agent: the table is complete only when
            ``found <= C``.
    """

    index: Array
    ok: Array
    found: Array


def sample_boxes(positions: ArrayLike, present: ArrayLike) -> tuple[Array, Array]:
    """Per agent the box of its finite sampled positions: ``(S, K, 2)``, ``(K,)`` -> ``lo``,
    ``hi`` ``(K, 2)``. An absent agent's box is empty (``lo = +inf``, ``hi = -inf``)."""
    positions = jnp.asarray(positions)
    present = jnp.asarray(present, bool)[:, None]
    lo = jnp.nanmin(positions, axis=0)
    hi = jnp.nanmax(positions, axis=0)
    inf = jnp.asarray(jnp.inf, positions.dtype)
    # an agent NaN in every sample: no box (NaN compares False, as absent)
    return jnp.where(present, lo, inf), jnp.where(present, hi, -inf)


def neighbour_table(positions: ArrayLike, present: ArrayLike, half_width: float,
                    capacity: int) -> NeighbourTable:
    """Candidates of every agent: those whose sample box is within ``half_width`` of its own.

    Args:
        positions: ``(S, K, 2)`` sampled positions (any unit, as ``half_width``); ``(K, 2)`` is
            one sample.
        present: ``(K,)`` bool, agents in the scene.
        half_width: ``r``: the largest offset on either axis that a window can hold.
        capacity: ``C``, slots per agent (at most ``K``).

    Returns:
        :class:`NeighbourTable`; candidates in ascending agent order.
    """
    positions = jnp.asarray(positions)
    if positions.ndim == 2:
        positions = positions[None]
    k = positions.shape[1]
    if not 0 < capacity <= k:
        raise ValueError(f"capacity must be in 1..{k} (the agents), got {capacity}")
    lo, hi = sample_boxes(positions, present)
    reach = half_width * (1.0 + WIDEN)
    near = jnp.all((lo[None, :] <= hi[:, None] + reach) & (hi[None, :] >= lo[:, None] - reach), axis=-1)
    near = near & ~jnp.eye(k, dtype=bool)  # (K_ego, K_other)
    found = jnp.max(jnp.sum(near, axis=1)).astype(jnp.int32)
    # the first C candidates of each agent: scores k - j for candidates, 0 for the rest
    score = jnp.where(near, k - jnp.arange(k, dtype=jnp.int32), 0)
    top, index = jax.lax.top_k(score, capacity)
    return NeighbourTable(index.astype(jnp.int32), top > 0, found)


def capacity_for(found: int, num_agents: int, minimum: int = 8) -> int:
    """Slots for ``found`` candidates: the next power of two (at least ``minimum``), at most
    ``num_agents``."""
    want = max(int(minimum), 1 << max(0, int(found) - 1).bit_length())
    return min(want, int(num_agents))


#: the first table holds this many times the candidates at the observed positions: the samples'
#: boxes grow over a horizon (on dense synthetic crowds, S = 100: 4x from step 1 to step 20)
GROWTH = 4


def starting_capacity(positions, present, half_width: float) -> int:
    """Slots to start a rollout with: :data:`GROWTH` times the most present agents within
    ``half_width`` of one agent on both axes at the observed positions ``(K, 2)`` (NumPy), as
    :func:`capacity_for` rounds it. A table that turns out too small is grown (one more
    compilation and rollout), one too large costs time in every step."""
    positions = np.asarray(positions, dtype=np.float64)
    real = np.asarray(present, bool) & np.all(np.isfinite(positions), axis=-1)
    pos = positions[real]
    most = 0
    if pos.shape[0] >= 2:
        near = np.all(np.abs(pos[:, None] - pos[None, :]) <= half_width, axis=-1)
        most = int(near.sum(axis=1).max()) - 1
    return capacity_for(max(1, GROWTH * most), positions.shape[0])


def run_complete(run, capacity: int, num_agents: int, memory: dict[int, int] | None = None):
    """``run(capacity)`` (a rollout whose output has ``neighbours_found``) until its neighbour
    table missed no one: a result with ``neighbours_found > capacity`` is discarded and ``run``
    called again with :func:`capacity_for` slots. ``capacity = 0`` (all pairs) runs once.

    ``memory`` (a predictor's ``{padded size: slots}``): a table starts with at least the slots
    the last rollout of the same padded size needed, and this one's are kept for the next, so a
    small estimate costs one discarded rollout once, not every call. The samples do not depend
    on it."""
    if capacity and memory is not None:
        capacity = max(capacity, memory.get(num_agents, 0))
    while True:
        out = run(capacity)
        if capacity == 0:
            return out
        found = int(np.max(np.asarray(out.neighbours_found)))
        if found <= capacity:
            break
        capacity = capacity_for(found, num_agents)
    if memory is not None:
        memory[num_agents] = max(memory.get(num_agents, 0), capacity_for(found, num_agents))
    return out
