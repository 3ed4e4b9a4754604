"""Occupancy grids (Vemula et al. 2017, Sec. IV-A, eq. 2).

Around an agent at pixel position ``p`` (x=col, y=row) an ``M x M`` grid covers the square window
``[p - W/2, p + W/2)`` on both image axes, each cell ``W/M`` pixels wide. Cell ``(a, b)`` holds
neighbours with ``a = floor((dx + W/2) / c)`` (column offset, ``a = 0`` is the left, smaller x) and
``b = floor((dy + W/2) / c)`` (row offset, ``b = 0`` is the top of the image, smaller y).

Boundary rule: half-open cells, ``[low, high)``: a neighbour exactly at ``+W/2`` is outside, one at
``-W/2`` is inside the first cell. The grid is flattened row-major over the image:
``index = a + M * b`` (eq. 2's ``a + M(b-1)`` with 0-based ``b``), so the first ``M`` entries
are the top row of the window. The frame is the image's: "up" (towards smaller rows) is
``b = 0`` whatever the agent's heading.

Every function is written for one agent and vmapped; it works on NumPy and JAX arrays.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from crowdgp.models.neighbours import NeighbourTable, neighbour_table


def cell_of(offset: ArrayLike, grid_size: int, window_px: float) -> tuple[Array, Array]:
    """Cell ``(a, b)`` of a relative offset ``(..., 2)`` (dx, dy) in pixels, and whether inside.

    Returns:
        ``(index, inside)``: flat index ``a + M b`` (``(...,)`` int) and ``(...,)`` bool.
    """
    offset = jnp.asarray(offset)
    cell = window_px / grid_size
    ab = jnp.floor((offset + window_px / 2.0) / cell).astype(jnp.int32)
    inside = jnp.all((ab >= 0) & (ab < grid_size), axis=-1)
    index = ab[..., 0] + grid_size * ab[..., 1]
    return jnp.where(inside, index, 0), inside


def occupancy_grid(
    ego: ArrayLike, others: ArrayLike, others_valid: ArrayLike, grid_size: int, window_px: float
) -> Array:
    """Occupancy grid of one agent (eq. 2).

    Args:
        ego: ``(2,)`` the agent's position, pixels (x, y).
        others: ``(K, 2)`` positions of the other agents, pixels. NaN rows are ignored.
        others_valid: ``(K,)`` bool, which rows are agents present in this frame (the caller
            excludes the agent itself here: an agent never counts itself).
        grid_size: M. window_px: W.

    Returns:
        ``(M*M,)`` float counts of neighbours per cell.
    """
    others = jnp.asarray(others)
    offset = others - jnp.asarray(ego)
    index, inside = cell_of(offset, grid_size, window_px)
    valid = jnp.asarray(others_valid) & inside & jnp.all(jnp.isfinite(others), axis=-1)
    return jnp.zeros(grid_size * grid_size, dtype=others.dtype).at[index].add(
        valid.astype(others.dtype)
    )


def offset_onehots(offset: Array, valid: Array, grid_size: int, window_px: float,
                   dtype=None) -> tuple[Array, Array]:
    """One-hot first- and second-axis cells ``(..., M)`` of offsets ``(..., 2)`` (pixels) in an
    ego-centred window; ``valid (...)`` False rows are all zero in the first. Half-open cells, as
    :func:`cell_of`; an offset outside the window (or NaN) matches no cell. Counts are
    ``einsum("...jb,...ja->...ba", ob, oa)`` over neighbours ``j`` (index ``a + M b``). ``dtype``:
    of the one-hots (default the offsets')."""
    dtype = offset.dtype if dtype is None else dtype
    ab = jnp.floor((offset + window_px / 2.0) / (window_px / grid_size))
    cells = jnp.arange(grid_size, dtype=offset.dtype)
    oa = ((ab[..., 0, None] == cells) & valid[..., None]).astype(dtype)
    ob = (ab[..., 1, None] == cells).astype(dtype)
    return oa, ob


def frame_grids(
    positions: ArrayLike, present: ArrayLike, grid_size: int, window_px: float
) -> Array:
    """Grids of every agent of one frame, each counting every other present agent.

    Args:
        positions: ``(K, 2)`` pixels (NaN where absent). present: ``(K,)`` bool.

    Returns:
        ``(K, M*M)``; rows of absent agents are all zero. The one-sample case of
        :func:`mean_frame_grids` (cell counts packed in words instead of a scatter-add, tested
        equal to :func:`occupancy_grid`).
    """
    return mean_frame_grids(jnp.asarray(positions)[None], present, grid_size, window_px)  # one sample


def mean_frame_grids(
    positions: ArrayLike, present: ArrayLike, grid_size: int, window_px: float
) -> Array:
    """Mean over samples of :func:`frame_grids`: ``(S, K, 2)``, ``(K,)`` -> ``(K, M*M)``.

    Line 8 of Algorithm 1 (the mean grid the next step reads). The counts are integers, summed
    exactly, so the result is the mean of the per-sample grids to the last bit of the division by
    S (compiled, XLA makes that division a product with the rounded ``1 / S``, as it would for
    the per-sample grids). Two exact ways to count, picked by shape: :func:`_packed_counts` where
    one machine word holds a field per cell (``M * M * bit_length(K - 1) <= 64``: K <= 16 agents
    at M = 4), else :func:`_onehot_counts`. Same integers either way (tested); timings in each.
    """
    positions = jnp.asarray(positions)
    num_samples, k = positions.shape[:2]
    present = jnp.broadcast_to(jnp.asarray(present, dtype=bool), positions.shape[:-1]).T  # (K, S)
    by_agent = jnp.swapaxes(positions, 0, 1)  # (K, S, 2)
    offset = by_agent[:, None] - by_agent[None, :]  # (K_other, K_ego, S, 2): other minus ego
    valid = present[:, None, :] & present[None, :, :] & ~jnp.eye(k, dtype=bool)[:, :, None]
    # no finiteness mask: a NaN or infinite offset fails every cell comparison, so it matches no
    # cell (tested)
    count = _packed_counts if _fields_fit_a_word(k - 1, grid_size) else _onehot_counts
    counts = count(offset, valid, grid_size, window_px)  # (K_ego, M*M) int32, exact to 2^31 pairs
    return counts.astype(positions.dtype) / num_samples


def _word():
    """The widest unsigned integer type JAX gives: uint64 with x64, else uint32."""
    return jax.dtypes.canonicalize_dtype(jnp.uint64)


def _field_bits(max_count: int) -> int:
    """Bits of a field that holds a cell's count, up to ``max_count``."""
    return max(1, max_count.bit_length())


def _fields_fit_a_word(max_count: int, grid_size: int) -> bool:
    """Whether one word holds a field per cell for counts up to ``max_count``."""
    return grid_size * grid_size * _field_bits(max_count) <= jnp.iinfo(_word()).bits


def _packed_counts(offset: Array, valid: Array, grid_size: int, window_px: float) -> Array:
    """Cell counts summed over neighbours and samples in packed words.

    Args: ``offset (K_other, K_ego, S, 2)`` pixels, ``valid (K_other, K_ego, S)``. Returns
    ``(K_ego, M*M)`` int32. Each pair writes ``1 << (b * cell)`` into one unsigned word of
    ``M * M`` fields of ``b = bit_length(K - 1)`` bits, and the neighbours are summed in the words:
    no field can carry into the next. The fields of each (ego, sample) word are then spread into
    ``g`` words whose slots are wide enough for ``S (K - 1)`` (:func:`_spread`: at K = 16, S = 100
    four words of four 16-bit slots), summed over samples and unpacked. A step works on
    ``K * K * S`` numbers, where one-hot cells made ``2 M`` per pair. At S = 100, K = 16 (the
    11-agent benchmark), in one run of a 20-step scan: 36-38 us per step, 41-43 us when each
    sample's fields were unpacked and summed in int32, 140-148 us for :func:`_onehot_counts`.
    At S = 1000 the unpacked form took 445 us against 1306 us. Several words a pair (K >= 17 at
    M = 4) were slower than the one-hots (585 vs 552 us at K = 32, 14.2 vs 8.4 ms at K = 128),
    so those shapes take :func:`_onehot_counts`.
    """
    word, bits = _word(), _field_bits(offset.shape[0] - 1)  # one sample: <= K - 1 neighbours
    num_cells = grid_size * grid_size
    packed = _packed_words(offset, valid, grid_size, window_px, bits, axis=0)  # (K_ego, S)
    # the samples are summed in the words too, after spreading the fields apart: part r holds
    # fields r, r + g, r + 2g, ... in slots of g * b bits, wide enough for S (K - 1)
    g, slots, need = _spread(num_cells, bits, packed.shape[1] * (offset.shape[0] - 1),
                             jnp.iinfo(word).bits)
    slot = g * bits
    spaced = sum(((1 << bits) - 1) << (slot * t) for t in range(slots))
    parts = (packed[..., None] >> (bits * jnp.arange(g)).astype(word)) & jnp.asarray(spaced, word)
    sums = jnp.sum(parts, axis=1, dtype=word)  # (K_ego, g): slot t of part r counts cell r + g t
    values = (sums[..., None] >> (slot * jnp.arange(slots)).astype(word)) & jnp.asarray(
        (1 << need) - 1, word)  # (K_ego, g, slots)
    by_cell = jnp.swapaxes(values, 1, 2).reshape(values.shape[0], g * slots)  # cell r + g t
    return by_cell[:, :num_cells].astype(jnp.int32)


def _packed_words(offset: Array, valid: Array, grid_size: int, window_px: float, bits: int,
                  axis: int) -> Array:
    """Neighbours along ``axis`` summed in packed words: each valid one inside the window adds
    ``1 << (bits * cell)``; ``offset (..., 2)`` pixels, ``valid (...)``. The caller picks ``bits``
    so that no count can carry into the next field."""
    word = _word()
    ab = jnp.floor((offset + window_px / 2.0) / (window_px / grid_size))
    a, b = ab[..., 0], ab[..., 1]
    inside = valid & (a >= 0) & (a < grid_size) & (b >= 0) & (b < grid_size)
    cell = jnp.where(inside, a + grid_size * b, 0.0).astype(word)
    ones = jnp.where(inside, jnp.ones((), word) << (bits * cell), jnp.zeros((), word))
    return jnp.sum(ones, axis=axis, dtype=word)


def neighbour_counts(offset: ArrayLike, valid: ArrayLike, grid_size: int, window_px: float) -> Array:
    """Counts of neighbours per cell (eq. 2 for any batch of egos): offsets ``(..., K, 2)`` pixels
    of K neighbours, ``valid (..., K)`` -> ``(..., M*M)`` in the offsets' dtype, index ``a + M b``,
    half-open cells. A NaN or infinite offset matches no cell.

    Where one word holds a field per cell for counts up to K (``M * M * bit_length(K) <= 64``:
    K <= 15 at M = 4), the neighbours are summed in packed words (:func:`_packed_words`) and
    unpacked; else one-hots are contracted over K (exact in floating point): the same integers
    (tested). Used by the residual model's per-sample heading-frame grids; with these words (and
    its rotations written out) a ``crowdgp`` prediction took 20.6-21.6 instead of 27.0-28.8 ms
    (50 ETH crowds, S = 100, H = 20, side by side)."""
    offset, valid = jnp.asarray(offset), jnp.asarray(valid)
    k, num_cells = offset.shape[-2], grid_size * grid_size
    if not _fields_fit_a_word(k, grid_size):  # a field holds up to all K neighbours
        oa, ob = offset_onehots(offset, valid, grid_size, window_px)  # (..., K, M)
        grid = jnp.einsum("...jb,...ja->...ba", ob, oa)  # index a + M b
        return grid.reshape(grid.shape[:-2] + (num_cells,))
    word, bits = _word(), _field_bits(k)
    packed = _packed_words(offset, valid, grid_size, window_px, bits, axis=-1)  # (...,)
    shifts = (bits * jnp.arange(num_cells)).astype(word)
    fields = (packed[..., None] >> shifts) & jnp.asarray((1 << bits) - 1, word)
    return fields.astype(offset.dtype)


def _spread(num_cells: int, bits: int, max_total: int, word_bits: int) -> tuple[int, int, int]:
    """How to sum ``num_cells`` fields of ``bits`` bits over samples without carry: the fewest
    parts ``g`` whose slots (``g * bits`` apart; the last one up to the word's top) hold
    ``max_total``. Returns ``(g, slots per part, bits of a total)``."""
    need = max(1, max_total.bit_length())
    for g in range(min(num_cells, -(-need // bits)), num_cells + 1):
        slots = -(-num_cells // g)
        if (slots == 1 or g * bits >= need) and (slots - 1) * g * bits + need <= word_bits:
            return g, slots, need
    raise ValueError(f"a count of {max_total} does not fit a {word_bits}-bit word")


def _onehot_counts(offset: Array, valid: Array, grid_size: int, window_px: float) -> Array:
    """Cell counts as a contraction of int8 one-hot cells over neighbours and samples.

    Same arguments and result as :func:`_packed_counts`. Laid out ego-major, ``(K_ego, K_other *
    S)``, so the contraction is one batched product over a contiguous axis (1.5x faster on XLA CPU
    than over ``(S, K_other)`` at S = 100, K = 16); int8 one-hots contracted into int32 counts.
    """
    k, num_samples = offset.shape[1], offset.shape[2]
    oa, ob = offset_onehots(jnp.swapaxes(offset, 0, 1), jnp.swapaxes(valid, 0, 1), grid_size,
                            window_px, dtype=jnp.int8)
    pairs = (k, offset.shape[0] * num_samples, grid_size)
    counts = jax.lax.dot_general(ob.reshape(pairs), oa.reshape(pairs), (((1,), (1,)), ((0,), (0,))),
                                 preferred_element_type=jnp.int32)
    return counts.reshape(k, grid_size * grid_size)


def local_counts(positions: ArrayLike, table: NeighbourTable, grid_size: int,
                 window_px: float) -> Array:
    """Per-sample cell counts of every agent over its candidates only: ``(S, K, 2)`` pixels and a
    :class:`~crowdgp.models.neighbours.NeighbourTable` of ``C`` slots -> ``(K, S, M*M)`` int32.

    The same integers as counting over all pairs (eq. 2, half-open cells; the offsets and the
    cell test are the same floating-point operations), whenever the table is complete. The
    candidates are visited one slot at a time (a scan over ``C``): each visit gathers one whole
    row ``(S, 2)`` per agent and adds ``1 << (bits * a)`` into the word of the cell's row ``b``,
    ``bits = bit_length(C)`` (no field can carry: a sample has at most ``C`` candidates). Where a
    row's ``M`` fields do not fit a word (``M * bits > 64``) the cells are counted one-hot in
    int32. At S = 100, 512 agents at 1 per m^2, 64 slots: 28.7 ms per step (one word per cell
    row), 32.8 ms with ``64 // bits`` cells a word, 40.6 ms one-hot in int32; all pairs 264 ms.
    """
    positions = jnp.asarray(positions)
    by_agent = jnp.swapaxes(positions, 0, 1)  # (K, S, 2): a candidate's samples are one row
    k, num_samples = by_agent.shape[:2]
    capacity = table.index.shape[1]
    word = _word()
    bits = _field_bits(capacity)
    packed = grid_size * bits <= jnp.iinfo(word).bits
    cell_px = window_px / grid_size
    cells = jnp.arange(grid_size * grid_size, dtype=jnp.int32)

    def visit(acc, slot):
        other = by_agent[table.index[:, slot]]  # (K, S, 2)
        ab = jnp.floor((other - by_agent + window_px / 2.0) / cell_px)
        a, b = ab[..., 0], ab[..., 1]
        inside = table.ok[:, slot, None] & (a >= 0) & (a < grid_size) & (b >= 0) & (b < grid_size)
        if not packed:
            cell = jnp.where(inside, a + grid_size * b, -1.0).astype(jnp.int32)
            return acc + (cell[..., None] == cells).astype(jnp.int32), None
        shift = (bits * jnp.where(inside, a, 0.0)).astype(word)
        one = jnp.where(inside, jnp.ones((), word), jnp.zeros((), word)) << shift
        return tuple(w + jnp.where(b == row, one, jnp.zeros((), word)) for row, w in enumerate(acc)), None

    if not packed:
        acc, _ = jax.lax.scan(visit, jnp.zeros((k, num_samples, cells.size), jnp.int32), jnp.arange(capacity))
        return acc
    rows = tuple(jnp.zeros((k, num_samples), word) for _ in range(grid_size))
    rows, _ = jax.lax.scan(visit, rows, jnp.arange(capacity))
    words = jnp.stack(rows, axis=-1)  # (K, S, M): row b's word, field a
    shifts = (bits * jnp.arange(grid_size)).astype(word)
    fields = (words[..., None] >> shifts) & jnp.asarray((1 << bits) - 1, word)  # (K, S, b, a)
    return fields.reshape(k, num_samples, grid_size * grid_size).astype(jnp.int32)  # a + M b


def mean_frame_grids_local(positions: ArrayLike, present: ArrayLike, grid_size: int,
                           window_px: float, capacity: int) -> tuple[Array, Array]:
    """:func:`mean_frame_grids` over a neighbour table of ``capacity`` slots: ``(S, K, 2)``,
    ``(K,)`` -> ``(K, M*M)`` and the table's ``found`` (the result is exact, and equal to
    :func:`mean_frame_grids` bit for bit, only when ``found <= capacity``; see
    :mod:`crowdgp.models.neighbours`)."""
    positions = jnp.asarray(positions)
    table = neighbour_table(positions, present, window_px / 2.0, capacity)
    counts = jnp.sum(local_counts(positions, table, grid_size, window_px), axis=1)  # (K, M*M)
    return counts.astype(positions.dtype) / positions.shape[0], table.found


def frame_grids_local(positions: ArrayLike, present: ArrayLike, grid_size: int, window_px: float,
                      capacity: int) -> tuple[Array, Array]:
    """Each sample's own grids over a neighbour table: ``(S, K, 2)``, ``(K,)`` -> ``(S, K, M*M)``
    (as :func:`frame_grids` per sample) and the table's ``found``."""
    positions = jnp.asarray(positions)
    table = neighbour_table(positions, present, window_px / 2.0, capacity)
    counts = local_counts(positions, table, grid_size, window_px)
    return jnp.swapaxes(counts, 0, 1).astype(positions.dtype), table.found


@functools.partial(jax.jit, static_argnames=("grid_size", "window_px"))
def scene_grids(positions: ArrayLike, present: ArrayLike, grid_size: int, window_px: float) -> Array:
    """Grids of every agent at every frame: ``(F, P, 2)``, ``(F, P)`` -> ``(F, P, M*M)``."""
    return jax.vmap(lambda x, m: frame_grids(x, m, grid_size, window_px))(positions, present)


#: frames of at least this many agents are counted over neighbours in the NumPy twin
NUMPY_LOCAL_FROM = 64


def frame_grids_numpy(positions, present, grid_size: int, window_px: float):
    """NumPy twin of :func:`frame_grids` for many frames at once, without compilation.

    Used for observed (variable-shape) data, where a jitted function would recompile for every
    crowd size. Args: positions ``(..., K, 2)`` pixels; present ``(..., K)`` bool. Returns
    ``(..., K, M*M)`` float counts; identical to the JAX version (tested). Frames of at least
    :data:`NUMPY_LOCAL_FROM` agents count each agent's neighbours only
    (:func:`_numpy_counts_local`, the same counts), smaller ones every pair.
    """
    import numpy as np

    positions = np.asarray(positions, dtype=np.float64)
    present = np.broadcast_to(np.asarray(present, dtype=bool), positions.shape[:-1])
    if positions.shape[-2] >= NUMPY_LOCAL_FROM:
        return _numpy_counts_local(positions, present, grid_size, window_px)
    cell = window_px / grid_size
    with np.errstate(invalid="ignore"):  # NaN and inf - inf offsets
        offset = positions[..., None, :, :] - positions[..., :, None, :]  # (..., K_ego, K_other, 2)
        ab = np.floor((offset + window_px / 2.0) / cell)
    # non-finite offsets fail these comparisons: no separate finiteness mask is needed
    a, b = ab[..., 0], ab[..., 1]
    inside = (a >= 0) & (a < grid_size) & (b >= 0) & (b < grid_size)
    k = positions.shape[-2]
    valid = inside & present[..., None, :] & present[..., :, None] & ~np.eye(k, dtype=bool)
    cells = grid_size * grid_size
    # count by bincount over (ego row, cell): 2x faster than summing a (..., K, K, M^2) one-hot
    rows = int(np.prod(valid.shape[:-1]))  # every (..., ego) grid
    ego_row = np.arange(rows).reshape(valid.shape[:-1])[..., None]  # (..., K_ego, 1)
    index = (ego_row * cells + a + grid_size * b)[valid].astype(np.int64)
    counts = np.bincount(index, minlength=rows * cells)
    return counts.reshape(valid.shape[:-1] + (cells,)).astype(np.float64)


def _numpy_counts_local(positions, present, grid_size: int, window_px: float):
    """:func:`frame_grids_numpy` over each agent's neighbours: per frame, the agents sorted by
    x, each ego's candidates are the run whose x is within ``W / 2`` (widened by a relative
    ``1e-6``: a superset), found by binary search; the cell test is then the all-pairs one on
    the same offsets. Work grows with the candidates, not with ``K^2``."""
    import numpy as np

    lead = positions.shape[:-2]
    k = positions.shape[-2]
    frames = int(np.prod(lead)) if lead else 1
    pos = positions.reshape(frames * k, 2)
    ok = present.reshape(frames * k) & np.all(np.isfinite(pos), axis=-1)
    cells = grid_size * grid_size
    counts = np.zeros(frames * k * cells, dtype=np.int64)
    real = np.flatnonzero(ok)  # flat (frame, agent) rows of present, finite agents
    if real.size:
        frame = real // k
        x = pos[real, 0]
        # one key for all frames: frame-major, x within; frames far enough apart that no run spills
        span = float(np.max(x) - np.min(x)) + 4.0 * window_px + 1.0
        key = frame * span + (x - np.min(x))
        order = np.argsort(key, kind="stable")
        sorted_key, sorted_row = key[order], real[order]
        reach = window_px / 2.0 * (1.0 + 1e-6) + 1e-12 * (np.abs(key) + span)
        lo = np.searchsorted(sorted_key, key - reach, side="left")
        hi = np.searchsorted(sorted_key, key + reach, side="right")
        size = hi - lo
        ego = np.repeat(real, size)
        at = np.arange(size.sum()) - np.repeat(np.cumsum(size) - size, size) + np.repeat(lo, size)
        other = sorted_row[at]
        keep = other != ego
        ego, other = ego[keep], other[keep]
        offset = pos[other] - pos[ego]
        ab = np.floor((offset + window_px / 2.0) / (window_px / grid_size))
        a, b = ab[:, 0], ab[:, 1]
        inside = (a >= 0) & (a < grid_size) & (b >= 0) & (b < grid_size)
        index = (ego[inside] * cells + a[inside] + grid_size * b[inside]).astype(np.int64)
        counts = np.bincount(index, minlength=frames * k * cells)
    return counts.reshape(lead + (k, cells)).astype(np.float64)
