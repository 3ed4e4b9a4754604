"""Occupancy grids (eq. 2) and the training features built on them (Sec. IV-A/B).

Grids: hand-made counts, the half-open boundary rule and exact cell edges, the flat index
``a + M b`` (x = column offset ``a``, y = row offset ``b``, ``b = 0`` the top), no self-counting,
invariance to permuting agents and translating the scene, JAX == NumPy == a plain-Python reference
(hypothesis). Features: no peeking at the future, the true-goal rule, the ETH counts.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from crowdgp.models import grids
from crowdgp.models.features import (
    all_grids,
    heading_goal,
    pairs_by_goal,
    train_split,
    training_pairs,
    true_goals,
)
from crowdgp.models.grids import (
    cell_of,
    frame_grids,
    frame_grids_numpy,
    mean_frame_grids,
    occupancy_grid,
    scene_grids,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from scenes import straight_tracks, write_scene

from crowdgp.config import Config
from crowdgp.errors import DataError
from crowdgp.scene import read_scene

M, W = 4, 80.0  # the paper's grid: cells of 20 px
_frame_grids_jit = jax.jit(frame_grids, static_argnames=("grid_size", "window_px"))
_mean_grids_jit = jax.jit(mean_frame_grids, static_argnames=("grid_size", "window_px"))
CONFIG = Config()


def reference_grid(positions, present, i, grid_size=M, window_px=W):
    """Plain-Python eq. 2: the neighbours of agent ``i`` counted cell by cell."""
    cell = window_px / grid_size
    out = [0.0] * grid_size**2
    ex, ey = positions[i]
    for j, (x, y) in enumerate(positions):
        if j == i or not present[j] or not present[i]:
            continue
        a = math.floor(((x - ex) + window_px / 2.0) / cell)
        b = math.floor(((y - ey) + window_px / 2.0) / cell)
        if 0 <= a < grid_size and 0 <= b < grid_size:
            out[a + grid_size * b] += 1.0
    return out


def both(positions, present, grid_size=M, window_px=W):
    """JAX and NumPy grids of one frame; asserts they agree and returns the NumPy one."""
    positions = np.asarray(positions, np.float64)
    present = np.asarray(present, bool)
    j = np.asarray(_frame_grids_jit(positions, present, grid_size=grid_size, window_px=window_px))
    n = frame_grids_numpy(positions, present, grid_size, window_px)
    np.testing.assert_array_equal(j, n)
    return n


def grid_of_ego(offsets, grid_size=M, window_px=W, size=12):
    """Grid of an ego at (200, 300) px with neighbours at the given offsets (dx, dy); padded with
    absent agents to ``size`` rows (one compilation for every case)."""
    ego = np.array([200.0, 300.0])
    positions = np.full((size, 2), np.nan)
    present = np.arange(size) <= len(offsets)
    positions[present] = np.vstack([ego, ego + np.asarray(offsets, np.float64).reshape(-1, 2)])
    return both(positions, present, grid_size, window_px)[0]


def one_hot(*indices, size=M * M):
    out = np.zeros(size)
    for i in indices:
        out[i] += 1.0
    return out


# --------------------------------------------------------------------------- hand-made counts


def test_hand_made_counts():
    offsets = [
        (-40.0, -40.0),  # top-left corner of the window: a=0, b=0 -> 0
        (-35.0, -25.0),  # same cell -> 0
        (39.0, -40.0),  # top-right cell: a=3, b=0 -> 3
        (-40.0, 39.0),  # bottom-left: a=0, b=3 -> 12
        (39.9, 39.9),  # bottom-right: -> 15
        (5.0, -5.0),  # a=2, b=1 -> 6
        (0.0, 0.0),  # on top of the ego: a=2, b=2 -> 10
        (41.0, 0.0),  # outside (right)
        (0.0, -45.0),  # outside (above)
        (300.0, 300.0),  # far away
    ]
    np.testing.assert_array_equal(grid_of_ego(offsets), one_hot(0, 0, 3, 12, 15, 6, 10))


def test_index_convention_x_is_column_y_is_row_top_first():
    """``index = a + M b``: a step right (+x, +column) adds 1, a step down (+y, +row) adds M."""
    for a in range(M):
        for b in range(M):
            offset = (-W / 2 + 20.0 * a + 10.0, -W / 2 + 20.0 * b + 10.0)  # cell centre
            np.testing.assert_array_equal(grid_of_ego([offset]), one_hot(a + M * b))
    # the first M entries are the top row of the window (smaller image rows, y < ego's)
    g = grid_of_ego([(-30.0, -30.0), (-10.0, -30.0), (10.0, -30.0), (30.0, -30.0)])
    np.testing.assert_array_equal(g[:M], 1.0)
    assert g[M:].sum() == 0
    index, inside = cell_of(jnp.array([[30.0, -30.0], [-30.0, 30.0]]), M, W)
    np.testing.assert_array_equal(index, [3, 12])
    np.testing.assert_array_equal(inside, [True, True])


def test_index_convention_through_a_scene(tmp_path):
    """End to end from world metres: pixels are (x=col, y=row) and b = 0 is the top of the image."""
    # SIMPLE_H: px (col, row) = world / 0.05
    tracks = {1: np.array([[10.0, 10.0], [10.0, 10.0]]),  # ego at px (200, 200)
              2: np.array([[8.5, 10.0], [8.5, 10.0]]),  # px (170, 200): left, same row -> a=0, b=2
              3: np.array([[10.0, 8.5], [10.0, 8.5]])}  # px (200, 170): above -> a=2, b=0
    scene = read_scene(write_scene(tmp_path / "s", tracks))
    grids = all_grids(scene, CONFIG)
    ego = scene.ped_index(1)
    np.testing.assert_array_equal(grids[0, ego], one_hot(0 + M * 2, 2 + M * 0))
    # ped 2 sees ped 1 at (+30, 0) -> a=3, b=2, and ped 3 at (+30, -30) -> a=3, b=0
    np.testing.assert_array_equal(grids[0, scene.ped_index(2)], one_hot(3 + M * 2, 3 + M * 0))


@pytest.mark.parametrize(
    ("offset", "expected"),
    [
        ((-40.0, 0.0), 0 + M * 2),  # -W/2 is inside (first cell)
        ((-40.0 - 1e-9, 0.0), None),  # just beyond -W/2: outside
        ((40.0, 0.0), None),  # +W/2 is outside
        ((40.0 - 1e-9, 0.0), 3 + M * 2),  # just inside +W/2
        ((-20.0, 0.0), 1 + M * 2),  # exact inner cell edge belongs to the cell on its right
        ((-20.0 - 1e-9, 0.0), 0 + M * 2),
        ((0.0, 0.0), 2 + M * 2),
        ((-1e-9, 0.0), 1 + M * 2),
        ((20.0, 0.0), 3 + M * 2),
        ((20.0 - 1e-9, 0.0), 2 + M * 2),
        ((0.0, -40.0), 2 + M * 0),  # the same on the row axis
        ((0.0, 40.0), None),
        ((0.0, -20.0), 2 + M * 1),
        ((0.0, 20.0), 2 + M * 3),
        ((-40.0, -40.0), 0),
        ((40.0, -40.0), None),
        ((-40.0, 40.0), None),
    ],
)
def test_boundary_rule_half_open(offset, expected):
    g = grid_of_ego([offset])
    np.testing.assert_array_equal(g, np.zeros(M * M) if expected is None else one_hot(expected))


def test_other_grid_sizes():
    """M = 2 over a 40 px window (cells of 20 px) and M = 5 over 100 px."""
    np.testing.assert_array_equal(grid_of_ego([(-20.0, -1.0), (0.0, 0.0)], 2, 40.0), [1, 0, 0, 1])
    g = grid_of_ego([(-50.0, 49.0), (10.0, -10.0)], 5, 100.0)  # (a,b) = (0,4) and (3,2)
    np.testing.assert_array_equal(g, one_hot(0 + 5 * 4, 3 + 5 * 2, size=25))


# --------------------------------------------------------------------------- self, absence


def test_agent_never_counts_itself():
    alone = both([[100.0, 100.0], [np.nan, np.nan]], [True, False])
    np.testing.assert_array_equal(alone, 0.0)
    # two agents at the same spot: each counts the other once (cell of offset 0)
    twins = both([[100.0, 100.0], [100.0, 100.0]], [True, True])
    np.testing.assert_array_equal(twins, [one_hot(10), one_hot(10)])
    # occupancy_grid with the ego's own row marked invalid does not count it
    pos = jnp.array([[100.0, 100.0], [110.0, 90.0]])
    np.testing.assert_array_equal(
        occupancy_grid(pos[0], pos, jnp.array([False, True]), M, W), one_hot(2 + M * 1))


def test_absent_agents_neither_count_nor_get_a_grid():
    pos = np.array([[100.0, 100.0], [105.0, 100.0], [95.0, 100.0], [np.nan, np.nan]])
    g = both(pos, [True, False, True, False])
    np.testing.assert_array_equal(g[1], 0.0)  # absent: all-zero row
    np.testing.assert_array_equal(g[3], 0.0)
    np.testing.assert_array_equal(g[0], one_hot(1 + M * 2))  # sees only agent 2 (dx = -5)
    np.testing.assert_array_equal(g[2], one_hot(2 + M * 2))  # sees only agent 0 (dx = +5)
    # an absent agent's stale (finite) position is ignored too
    g0 = both(np.where(np.isnan(pos), 0.0, pos), [True, False, True, False])
    np.testing.assert_array_equal(g0, g)


@pytest.mark.parametrize("bad", [[np.nan, 100.0], [100.0, np.nan], [np.inf, 100.0], [100.0, -np.inf],
                                 [np.inf, np.inf]], ids=["nan x", "nan y", "inf x", "-inf y", "inf inf"])
def test_a_present_agent_at_a_non_finite_position_matches_no_cell(bad):
    """Present but at NaN or infinity: it counts in no grid and its own grid is empty, in the
    one-hot contraction (no finiteness mask: non-finite offsets compare false with every cell),
    the mean over samples, the NumPy twin and the scatter-add."""
    pos = np.array([[100.0, 100.0], [105.0, 100.0], bad])
    present = np.ones(3, bool)
    want = np.stack([one_hot(2 + M * 2), one_hot(1 + M * 2), np.zeros(M * M)])
    np.testing.assert_array_equal(both(pos, present), want)
    np.testing.assert_array_equal(np.asarray(mean_frame_grids(np.stack([pos, pos]), present, M, W)), want)
    for i in range(2):
        others = present & (np.arange(3) != i)
        np.testing.assert_array_equal(np.asarray(occupancy_grid(pos[i], pos, others, M, W)), want[i])


# --------------------------------------------------------------------------- invariances


def dyadic_frame(rng, k, span=200.0):
    """Positions on a 1/8 px lattice (exact float arithmetic), many exactly on cell edges."""
    pos = rng.integers(0, int(span * 8), size=(k, 2)) / 8.0
    pos[: k // 3] = rng.integers(0, int(span / 20), size=(k // 3, 2)) * 20.0  # on cell edges
    present = rng.random(k) < 0.8
    return pos, present


@pytest.mark.parametrize("seed", range(5))
def test_permuting_agents_permutes_rows(seed):
    rng = np.random.default_rng(seed)
    pos, present = dyadic_frame(rng, 9)
    pos = pos * 0.4  # crowded: most agents see several others
    g = both(pos, present)
    assert g.sum() > 0
    perm = rng.permutation(9)
    np.testing.assert_array_equal(both(pos[perm], present[perm]), g[perm])


@pytest.mark.parametrize("seed", range(5))
def test_translating_the_scene_changes_nothing(seed):
    rng = np.random.default_rng(100 + seed)
    pos, present = dyadic_frame(rng, 9)
    pos = pos * 0.4
    g = both(pos, present)
    assert g.sum() > 0
    for shift in ([20.0, -40.0], [0.125, 3.5], [-1000.25, 517.0]):
        np.testing.assert_array_equal(both(pos + np.asarray(shift), present), g)


K_HYP = 6
#: a coordinate: any float, a cell edge of a lattice-aligned scene, or a 1/8 px lattice value
COORD = st.one_of(st.floats(0.0, 150.0), st.integers(0, 7).map(lambda k: 20.0 * k),
                  st.integers(0, 1200).map(lambda k: k / 8.0))
FRAME = st.tuples(
    st.lists(st.tuples(COORD, COORD), min_size=K_HYP, max_size=K_HYP),
    st.lists(st.booleans(), min_size=K_HYP, max_size=K_HYP),
    st.booleans(),
)


@settings(max_examples=150, deadline=None)
@given(FRAME)
def test_jax_numpy_and_reference_agree(frame):
    pos, present, nan_absent = frame
    pos = np.asarray(pos, np.float64)
    present = np.asarray(present, bool)
    if nan_absent:
        pos[~present] = np.nan
    j = np.asarray(scene_grids(pos[None], present[None], grid_size=M, window_px=W))[0]
    n = frame_grids_numpy(pos, present, M, W)
    np.testing.assert_array_equal(j, n)
    ref = np.array([reference_grid(pos, present, i) if present[i] else [0.0] * (M * M)
                    for i in range(K_HYP)])
    np.testing.assert_array_equal(n, ref)


@settings(max_examples=60, deadline=None)
@given(FRAME)
def test_one_hot_contraction_equals_the_per_agent_scatter(frame):
    """frame_grids (one-hot contraction) = occupancy_grid (scatter-add) for every agent."""
    pos, present, nan_absent = frame
    pos = np.asarray(pos, np.float64)
    present = np.asarray(present, bool)
    if nan_absent:
        pos[~present] = np.nan
    grids = np.asarray(frame_grids(pos, present, M, W))
    for i in range(K_HYP):
        others = present & (np.arange(K_HYP) != i)
        want = np.asarray(occupancy_grid(pos[i], pos, others, M, W)) if present[i] else np.zeros(M * M)
        np.testing.assert_array_equal(grids[i], want)


def test_mean_grid_over_samples_is_the_mean_of_the_per_sample_grids():
    rng = np.random.default_rng(3)
    pos = rng.uniform(0, 120, size=(37, 9, 2))
    pos[:, 4:6] = np.round(pos[:, 4:6] / (W / M)) * (W / M)  # some on cell boundaries
    present = np.arange(9) != 7
    per_sample = np.stack([np.asarray(frame_grids(p, present, M, W)) for p in pos])
    mean = np.asarray(mean_frame_grids(pos, present, M, W))
    assert mean.shape == (9, M * M) and per_sample.sum() > 0
    np.testing.assert_array_equal(mean, per_sample.mean(axis=0))


def crowded_samples(rng, num_samples, k, grid_size, window_px=W):
    """``(S, K, 2)`` positions on a 1/4 px lattice (exact in float32 too): the first half of the
    crowd at one point per sample (each of them counts all the others of that half in one cell:
    the fullest fields), a quarter on cell edges, the rest spread over the window."""
    cell = window_px / grid_size
    pos = rng.integers(0, int(window_px * 6), size=(num_samples, k, 2)) / 4.0
    pos[:, : max(2, k // 2)] = 100.0 + rng.integers(0, int(cell * 4), size=(num_samples, 1, 2)) / 4.0
    pos[:, k - k // 4:] = 100.0 + rng.integers(-grid_size, grid_size, size=(num_samples, k // 4, 2)) * cell
    return pos


def pair_offsets(pos, present):
    """``(S, K, 2)``, ``(K,)`` -> offsets ``(K_other, K_ego, S, 2)`` and their validity, the
    layout the cell counters of :mod:`crowdgp.models.grids` take."""
    by_agent = np.swapaxes(pos, 0, 1)
    k, s = by_agent.shape[:2]
    valid = present[:, None] & present[None, :] & ~np.eye(k, dtype=bool)
    return by_agent[:, None] - by_agent[None, :], np.broadcast_to(valid[..., None], (k, k, s))


@pytest.mark.parametrize(("k", "grid_size", "num_samples"), [
    (1, 4, 9), (2, 4, 1), (3, 3, 9), (15, 4, 300), (16, 4, 300), (17, 4, 300), (16, 1, 9),
    (16, 8, 9), (17, 3, 1), (33, 4, 9), (65, 3, 300), (65, 2, 9), (65, 8, 9)])
def test_mean_grid_counts_every_crowd_size_exactly(k, grid_size, num_samples):
    """Both cell counters (packed words where a word holds the fields: 16 fields of 4 bits at
    K = 16, 9 of 7 bits at K = 65, M = 3; int8 one-hots always) and the mean grid equal the NumPy
    twin's per-sample grids: crowd sizes at the field-width steps (16 -> 17, 32 -> 33, 64 -> 65),
    1 to 64 cells, and half of the crowd at one point, so that fields are full."""
    rng = np.random.default_rng(100 * k + 10 * grid_size + num_samples)
    pos = crowded_samples(rng, num_samples, k, grid_size)
    present = rng.random(k) < 0.9
    present[: max(2, k // 2)] = True
    counts = np.stack([frame_grids_numpy(p, present, grid_size, W) for p in pos]).sum(axis=0)
    assert counts.max() >= num_samples * (min(k, max(2, k // 2)) - 1)  # the half at one point
    offset, valid = pair_offsets(pos, present)
    counters = [grids._onehot_counts]
    if grids._fields_fit_a_word(k - 1, grid_size):  # a sample's count: <= K - 1 neighbours
        counters.append(grids._packed_counts)
    for counter in counters:
        got = jax.jit(counter, static_argnums=(2, 3))(offset, valid, grid_size, W)
        assert got.dtype == jnp.int32
        np.testing.assert_array_equal(np.asarray(got), counts, err_msg=counter.__name__)
    mean = np.asarray(_mean_grids_jit(pos, present, grid_size=grid_size, window_px=W))
    # compiled, XLA divides by S as a product with the rounded 1 / S (1 ulp)
    np.testing.assert_allclose(mean, counts / num_samples, rtol=3e-16, atol=0)


@pytest.mark.parametrize(("cells", "bits", "total", "word_bits", "want"), [
    (16, 4, 1500, 64, (4, 4, 11)),  # the benchmark crowd: K = 16, S = 100
    (16, 4, 15, 64, (1, 16, 4)),  # one sample: the fields themselves
    (1, 4, 135, 64, (1, 1, 8)),  # one cell: one slot up to the word's top
    (16, 2, 150, 32, (4, 4, 8)),  # 32-bit words, K = 4, S = 50: the last slot ends at bit 32
])
def test_spread_leaves_room_for_every_total(cells, bits, total, word_bits, want):
    g, slots, need = grids._spread(cells, bits, total, word_bits)
    assert (g, slots, need) == want
    assert g * slots >= cells and (slots == 1 or g * bits >= need)
    assert (slots - 1) * g * bits + need <= word_bits


def test_spread_refuses_a_total_no_word_holds():
    with pytest.raises(ValueError, match="does not fit"):
        grids._spread(16, 4, 2**40, 32)


@pytest.mark.parametrize(("k", "grid_size"),
                         [(0, 4), (1, 4), (3, 3), (15, 4), (16, 4), (15, 1), (33, 3), (70, 2)])
def test_neighbour_counts_equal_the_scatter_for_any_batch(k, grid_size):
    """Packed words up to K = 15 at M = 4 (a field holds all K), one-hots from K = 16: both equal
    occupancy_grid row by row, with neighbours on cell edges, at NaN and all in one cell."""
    rng = np.random.default_rng(k + 100 * grid_size)
    offset = rng.integers(-int(W * 4), int(W * 4), size=(7, 5, k, 2)) / 8.0
    offset[:, :, : k // 4] = rng.integers(-grid_size, grid_size, size=(7, 5, k // 4, 2)) * (W / grid_size)
    offset[0, 0] = 3.0  # every neighbour of one ego in one cell
    if k > 2:
        offset[1, :, 2] = np.nan
    valid = rng.random((7, 5, k)) < 0.8
    valid[0, 0] = True
    got = np.asarray(jax.jit(grids.neighbour_counts, static_argnums=(2, 3))(offset, valid, grid_size, W))
    assert got.shape == (7, 5, grid_size**2) and got.dtype == np.float64
    want = np.zeros(got.shape)
    for e in np.ndindex(*got.shape[:2]):
        if k:
            want[e] = np.asarray(occupancy_grid(np.zeros(2), offset[e], valid[e], grid_size, W))
    np.testing.assert_array_equal(got, want)
    assert k == 0 or got[0, 0].max() == k


def test_the_packed_counter_takes_the_shapes_a_word_holds():
    """Counts up to 15 (16 agents) in 16 cells fill a 64-bit word; 16 (17 agents) do not."""
    assert grids._fields_fit_a_word(15, 4) and not grids._fields_fit_a_word(16, 4)
    assert grids._fields_fit_a_word(64, 3) and not grids._fields_fit_a_word(15, 5)
    with jax.enable_x64(False):
        assert grids._fields_fit_a_word(3, 4) and not grids._fields_fit_a_word(4, 4)


@pytest.mark.parametrize("k", [3, 4, 5, 16])
def test_mean_grid_in_float32_packs_32_bit_words(k):
    """Without x64 the words are uint32 (8 fields of 4 bits, so 16 cells packed up to K = 4,
    one-hots above): the same counts."""
    rng = np.random.default_rng(k)
    pos = crowded_samples(rng, 50, k, M)
    present = np.ones(k, bool)
    counts = np.stack([frame_grids_numpy(p, present, M, W) for p in pos]).sum(axis=0)
    with jax.enable_x64(False):
        got = jax.jit(mean_frame_grids, static_argnums=(2, 3))(jnp.asarray(pos, jnp.float32), present, M, W)
        assert got.dtype == jnp.float32
    assert counts.max() >= k // 2 * 50 - 50
    np.testing.assert_array_equal(np.round(np.asarray(got, np.float64) * 50), counts)


@pytest.mark.parametrize("shape", [(0,), (3, 0), (2, 1)], ids=["no agent", "frames without agents", "one agent"])
def test_numpy_grids_of_empty_and_lone_crowds(shape):
    """No agent, or one agent alone: every grid exists and is empty (no division by a zero count)."""
    pos = np.zeros(shape + (2,))
    out = frame_grids_numpy(pos, np.ones(shape, bool), M, W)
    assert out.shape == shape + (M * M,) and not out.any()


def test_numpy_batches_frames_like_scene_grids():
    rng = np.random.default_rng(7)
    frames = [dyadic_frame(rng, 7) for _ in range(4)]
    pos = np.stack([f[0] for f in frames]) * 0.5
    present = np.stack([f[1] for f in frames])
    j = np.asarray(scene_grids(pos, present, grid_size=M, window_px=W))
    np.testing.assert_array_equal(frame_grids_numpy(pos, present, M, W), j)
    assert j.shape == (4, 7, M * M) and j.sum() > 0


# --------------------------------------------------------------------------- no peeking


def test_no_peek_pairs_and_grids_ignore_the_future(tmp_path):
    """Changing any position after step t leaves every pair at steps <= t-1 and every grid at
    steps <= t unchanged (pairs (O_s, z_{s+1} - z_s) use positions up to s+1 only)."""
    tracks, starts = straight_tracks(num=8, length=12, seed=3)
    tracks = {pid: 10.0 + 0.15 * (pos - 10.0) for pid, pos in tracks.items()}  # a dense crowd
    scene = read_scene(write_scene(tmp_path / "base", tracks, starts))
    ids = scene.ped_ids
    grids = all_grids(scene, CONFIG)
    base = training_pairs(scene, ids, CONFIG, grids)
    assert grids.sum() > 50 and len(base.velocities) == 8 * 11
    rng = np.random.default_rng(0)
    changed_somewhere = False
    for t in range(len(scene.frames) - 1):
        cut = scene.frames[t]
        moved = {pid: pos + np.where((starts[pid] + 6 * np.arange(len(pos)) > cut)[:, None],
                                     rng.normal(0.0, 1.0, size=pos.shape), 0.0)
                 for pid, pos in tracks.items()}
        other = read_scene(write_scene(tmp_path / f"t{t}", moved, starts))
        np.testing.assert_array_equal(other.frames, scene.frames)
        other_grids = all_grids(other, CONFIG)
        np.testing.assert_array_equal(other_grids[: t + 1], grids[: t + 1])
        pairs = training_pairs(other, ids, CONFIG, other_grids)
        np.testing.assert_array_equal(pairs.frames, base.frames)
        np.testing.assert_array_equal(pairs.ped_ids, base.ped_ids)
        past = base.frames < cut  # steps s <= t-1
        for field in ("grids", "velocities"):
            np.testing.assert_array_equal(getattr(pairs, field)[past], getattr(base, field)[past])
        changed_somewhere |= not np.array_equal(pairs.velocities[~past], base.velocities[~past])
    assert changed_somewhere  # the perturbation did reach the future pairs


def test_training_pairs_are_steps_with_a_successor(tmp_path):
    tracks, starts = straight_tracks(num=3, length=5, seed=1)
    tracks[4] = np.array([[10.0, 10.0]])  # a single observation: no pair
    starts[4] = 0
    scene = read_scene(write_scene(tmp_path / "s", tracks, starts))
    pairs = training_pairs(scene, np.array([1, 2, 3, 4]), CONFIG)
    assert len(pairs.velocities) == 3 * 4
    np.testing.assert_array_equal(np.unique(pairs.ped_ids), [1, 2, 3])
    track = scene.track(2)
    sel = pairs.ped_ids == 2
    np.testing.assert_allclose(pairs.velocities[sel], np.diff(track.px, axis=0))
    np.testing.assert_array_equal(pairs.frames[sel], track.frames[:-1])
    empty = training_pairs(scene, np.array([4]), CONFIG)
    assert empty.grids.shape == (0, CONFIG.num_cells) and empty.velocities.shape == (0, 2)


# --------------------------------------------------------------------------- true goals


def test_heading_goal_follows_the_final_heading_not_the_nearest():
    positions = np.array([[0.0, 0.0], [5.0, 40.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])
    destinations = np.array([[-100.0, 0.0], [32.0, 30.0], [300.0, 10.0]])
    # nearest to the last position is goal 1; the heading (+x) points at goal 2
    assert heading_goal(positions, destinations, heading_steps=2) == 2
    # more steps than the track has: the whole track, (30, 0) - (0, 0)
    assert heading_goal(positions, destinations, heading_steps=10) == 2
    # walking east, turning up (-y, towards smaller rows) on the last step: the window decides
    turning = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0], [30.0, -10.0]])
    north_east = np.array([[30.0, -200.0], [300.0, 0.0]])
    assert heading_goal(turning, north_east, heading_steps=1) == 0  # heading (0, -10)
    assert heading_goal(turning, north_east, heading_steps=4) == 1  # heading (30, -10)
    with pytest.raises(ValueError, match="two positions"):
        heading_goal(positions[:1], destinations, 2)


DEST = np.array([[30.0, 10.0], [-10.0, 10.0], [10.0, 30.0], [10.0, -10.0]])  # E, W, S, N (metres)


def _goal_scene(tmp_path, destinations=DEST):
    t = np.arange(6)[:, None] * 0.5
    tracks = {
        1: np.array([9.0, 9.0]) + t * [1.0, 0.0],  # walks east
        2: np.array([11.0, 11.0]) + t * [-1.0, 0.0],  # west
        3: np.array([9.0, 11.0]) + t * [0.0, 1.0],  # south (+y, +row)
        4: np.array([11.0, 9.0]) + t * [0.0, -1.0],  # north
        5: np.array([10.0, 10.0]) + t * [1.0, 0.05],  # east, slightly drifting
        6: np.array([[12.0, 12.0]]),  # a single observation
    }
    return read_scene(write_scene(tmp_path / "goals", tracks, destinations=destinations))


def test_true_goals_of_hand_made_tracks(tmp_path):
    scene = _goal_scene(tmp_path)
    goals = true_goals(scene, np.array([1, 2, 3, 4, 5, 6]), heading_steps=5)
    np.testing.assert_array_equal(goals, [0, 1, 2, 3, 0, -1])
    data = pairs_by_goal(scene, CONFIG, np.array([1, 2, 3, 4, 5]))
    np.testing.assert_array_equal(data.num_peds, [2, 1, 1, 1])
    assert [len(p.velocities) for p in data.pairs] == [10, 5, 5, 5]
    np.testing.assert_array_equal(np.unique(data.pairs[0].ped_ids), [1, 5])


def test_goal_without_training_pairs_names_destinations_txt(tmp_path):
    dest = np.vstack([DEST, [[-10.0, -10.0]]])  # nobody walks north-west
    scene = _goal_scene(tmp_path, dest)
    with pytest.raises(DataError, match="destinations.txt") as err:
        pairs_by_goal(scene, CONFIG, np.array([1, 2, 3, 4, 5]))
    assert err.value.path == scene.source / "destinations.txt"
    assert "goal 4" in str(err.value) and "no training pairs" in str(err.value)


def test_train_split_leaves_test_pedestrians(tmp_path):
    scene = _goal_scene(tmp_path)
    with pytest.raises(DataError, match="obsmat.txt"):
        train_split(scene, scene.num_peds)


# --------------------------------------------------------------------------- ETH facts


@pytest.fixture(scope="module")
def eth_split(eth_scene):
    return train_split(eth_scene, CONFIG.num_train)


def test_eth_true_goal_counts(eth_scene, eth_split):
    # Measured with this code: [20, 13, 5, 12]. Before the
    # standing-still rule of heading_goal, argmax of all-zero cosines gave [22, 12, 5, 11].
    np.testing.assert_array_equal(eth_split.train_ids, eth_scene.ped_ids[:50])
    goals = true_goals(eth_scene, eth_split.train_ids, CONFIG.goal_heading_steps)
    np.testing.assert_array_equal(np.bincount(goals, minlength=4), [20, 13, 5, 12])


def test_eth_training_pairs_and_distinct_grids(eth_scene, eth_split):
    data = pairs_by_goal(eth_scene, CONFIG, eth_split.train_ids)
    np.testing.assert_array_equal(data.num_peds, [20, 13, 5, 12])
    grids = np.concatenate([p.grids for p in data.pairs])
    assert len(grids) == 1109
    assert len(np.unique(grids, axis=0)) == 191
    assert grids.shape[1] == 16 and np.all(grids == np.round(grids)) and grids.min() >= 0
    # grids of a frame depend on that frame only: the same pairs from the training frames alone
    rows = np.flatnonzero(eth_scene.frames < eth_split.test_start_frame)
    cols = np.flatnonzero(eth_scene.present[rows].any(axis=0))
    head = dataclasses.replace(
        eth_scene, frames=eth_scene.frames[rows], ped_ids=eth_scene.ped_ids[cols],
        present=eth_scene.present[np.ix_(rows, cols)], px=eth_scene.px[np.ix_(rows, cols)],
        world=eth_scene.world[np.ix_(rows, cols)])
    again = pairs_by_goal(head, CONFIG, eth_split.train_ids)
    for a, b in zip(again.pairs, data.pairs, strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
