"""Closest-voxel search: the grid hash against brute force and scipy's cKDTree."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from workers.tracker.nearest import VoxelGrid, nearest_voxels


def _brute_force(voxels: np.ndarray, queries: np.ndarray,
                 allowed: np.ndarray | None = None,
                 max_distance: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """Every distance, then the first (smallest-index) minimum among the allowed voxels."""
    v = voxels.astype(np.float64)
    diff = queries[:, None, :] - v[None, :, :]
    d2 = (diff[..., 0] ** 2 + diff[..., 1] ** 2) + diff[..., 2] ** 2
    if allowed is not None:
        d2 = np.where(allowed, d2, np.inf)
    d2 = np.where(d2 <= max_distance ** 2, d2, np.inf)
    index = np.argmin(d2, axis=1) if len(v) else np.zeros(len(queries), dtype=np.int64)
    best = d2[np.arange(len(queries)), index] if len(v) else np.full(len(queries), np.inf)
    index = np.where(np.isfinite(best), index, -1)
    return index, np.sqrt(best)


def _surface_like(rng: np.random.Generator, count: int, edge: float) -> np.ndarray:
    """Voxel centres on the shells of a few ellipsoids (like a hull's surface)."""
    pts = []
    for centre, radii in (((0.0, 0.0, 1.0), (0.18, 0.12, 0.35)),
                          ((0.4, 0.05, 1.3), (0.05, 0.05, 0.3)),
                          ((-0.1, 0.0, 0.45), (0.07, 0.07, 0.45))):
        d = rng.normal(size=(count, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pts.append(np.asarray(centre) + d * radii)
    keys = np.unique(np.floor(np.concatenate(pts) / edge).astype(np.int64), axis=0)
    return ((keys + 0.5) * edge).astype(np.float32)


@pytest.mark.parametrize("cell", [0.01, 0.02, 0.04, 0.15, 10.0])
def test_matches_brute_force_and_kdtree(cell: float) -> None:
    rng = np.random.default_rng(11)
    voxels = (rng.random((3000, 3)) * [1.0, 0.6, 1.8]).astype(np.float32)
    # Queries inside, just outside and far outside the voxels' box.
    queries = np.concatenate([rng.random((150, 3)) * [1.0, 0.6, 1.8],
                              rng.random((50, 3)) * 4.0 - 1.5,
                              np.array([[100.0, -50.0, 3.0], [-1e6, 0.0, 0.0]])])
    index, distance = VoxelGrid(voxels, cell).nearest(queries)
    ref_index, ref_distance = _brute_force(voxels, queries)
    np.testing.assert_array_equal(index, ref_index)
    np.testing.assert_array_equal(distance, ref_distance)
    kd_distance, kd_index = cKDTree(voxels).query(queries)
    np.testing.assert_array_equal(distance, kd_distance)
    np.testing.assert_array_equal(index, kd_index)


def test_surface_voxels_with_queries_near_the_surface() -> None:
    rng = np.random.default_rng(12)
    voxels = _surface_like(rng, 20000, 0.015)
    assert 3000 < len(voxels) < 12000
    queries = voxels[rng.integers(0, len(voxels), 200)] + rng.normal(0.0, 0.03, (200, 3))
    grid = VoxelGrid(voxels, 0.03)
    index, distance = grid.nearest(queries)
    kd_distance, kd_index = cKDTree(voxels).query(queries)
    np.testing.assert_array_equal(distance, kd_distance)
    np.testing.assert_array_equal(index, kd_index)
    np.testing.assert_array_equal(grid.voxels[index], voxels[index].astype(np.float64))


def test_global_mask() -> None:
    rng = np.random.default_rng(13)
    voxels = _surface_like(rng, 8000, 0.02)
    queries = rng.random((200, 3)) * [0.8, 0.5, 1.5] + [-0.3, -0.25, 0.2]
    grid = VoxelGrid(voxels, 0.04)
    for fraction in (0.5, 0.02):
        mask = rng.random(len(voxels)) < fraction
        index, distance = grid.nearest(queries, mask=mask)
        subset = np.flatnonzero(mask)
        kd_distance, kd_index = cKDTree(voxels[subset]).query(queries)
        np.testing.assert_array_equal(distance, kd_distance)
        np.testing.assert_array_equal(index, subset[kd_index])
        assert np.all(mask[index])
    index, distance = grid.nearest(queries, mask=np.zeros(len(voxels), dtype=bool))
    assert np.all(index == -1) and np.all(np.isinf(distance))


def test_per_query_colour_classes() -> None:
    rng = np.random.default_rng(14)
    voxels = _surface_like(rng, 8000, 0.02)
    n_classes = 5
    compatible = rng.random((len(voxels), n_classes)) < [0.6, 0.3, 0.05, 0.001, 0.0]
    queries = voxels[rng.integers(0, len(voxels), 300)] + rng.normal(0.0, 0.05, (300, 3))
    classes = rng.integers(0, n_classes, len(queries))
    index, distance = VoxelGrid(voxels, 0.04).nearest(queries, classes=classes,
                                                      compatible=compatible)
    ref_index, ref_distance = _brute_force(voxels, queries, compatible[:, classes].T)
    np.testing.assert_array_equal(index, ref_index)
    np.testing.assert_array_equal(distance, ref_distance)
    assert np.all(index[classes == 4] == -1)
    for c in range(4):
        subset = np.flatnonzero(compatible[:, c])
        kd_distance, kd_index = cKDTree(voxels[subset]).query(queries[classes == c])
        np.testing.assert_array_equal(distance[classes == c], kd_distance)
        np.testing.assert_array_equal(index[classes == c], subset[kd_index])


def test_max_distance_limits_the_search() -> None:
    rng = np.random.default_rng(15)
    voxels = (rng.random((500, 3))).astype(np.float32)
    queries = rng.random((100, 3)) * 3.0 - 1.0
    grid = VoxelGrid(voxels, 0.05)
    for cap in (0.0, 0.01, 0.1, 0.5):
        index, distance = grid.nearest(queries, max_distance=cap)
        ref_index, ref_distance = _brute_force(voxels, queries, max_distance=cap)
        np.testing.assert_array_equal(index, ref_index)
        np.testing.assert_array_equal(distance, ref_distance)
        assert np.all(distance[index >= 0] <= cap)
    # A query exactly on a voxel is at distance 0, which is within a 0 cap.
    index, distance = grid.nearest(voxels[:5].astype(np.float64), max_distance=0.0)
    np.testing.assert_array_equal(index, np.arange(5))
    np.testing.assert_array_equal(distance, np.zeros(5))


def test_ties_go_to_the_smallest_index_and_degenerate_sets() -> None:
    voxels = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]],
                      dtype=np.float32)
    for cell in (0.1, 0.5, 3.0):
        index, distance = VoxelGrid(voxels, cell).nearest(np.array([[0.0, 0.0, 0.0],
                                                                    [0.0, 5.0, 0.0]]))
        np.testing.assert_array_equal(index, [0, 0])
        np.testing.assert_array_equal(distance, [0.0, 5.0])
    single = VoxelGrid(np.array([[0.5, 0.5, 0.5]], dtype=np.float32))
    assert single.shape == (1, 1, 1)
    index, distance = single.nearest(np.array([[0.5, 0.5, 1.5]]))
    assert index[0] == 0 and distance[0] == pytest.approx(1.0)
    empty = VoxelGrid(np.zeros((0, 3), dtype=np.float32))
    index, distance = empty.nearest(np.zeros((3, 3)))
    assert np.all(index == -1) and np.all(np.isinf(distance))
    index, distance = VoxelGrid(voxels).nearest(np.zeros((0, 3)))
    assert index.shape == (0,) and distance.shape == (0,)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 60), st.floats(0.05, 3.0))
def test_lattice_points_with_many_ties(seed: int, count: int, cell: float) -> None:
    rng = np.random.default_rng(seed)
    # Points on an integer lattice make equal distances common.
    voxels = rng.integers(-3, 4, (count, 3)).astype(np.float32)
    queries = rng.integers(-5, 6, (40, 3)).astype(np.float64) * 0.5
    index, distance = nearest_voxels(voxels, queries, cell)
    ref_index, ref_distance = _brute_force(voxels, queries)
    np.testing.assert_array_equal(index, ref_index)
    np.testing.assert_array_equal(distance, ref_distance)


def test_bad_input_raises_clear_errors() -> None:
    voxels = np.zeros((10, 3), dtype=np.float32)
    grid = VoxelGrid(voxels)
    with pytest.raises(ValueError, match="voxels must have shape"):
        VoxelGrid(np.zeros((10, 2), dtype=np.float32))
    with pytest.raises(ValueError, match="floating point"):
        VoxelGrid(np.zeros((10, 3), dtype=np.int32))
    with pytest.raises(ValueError, match="finite"):
        VoxelGrid(np.full((2, 3), np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match="cell_size"):
        VoxelGrid(voxels, 0.0)
    with pytest.raises(ValueError, match="larger cell"):
        VoxelGrid(np.array([[0, 0, 0], [100, 100, 100]], dtype=np.float32), 0.001)
    with pytest.raises(ValueError, match="queries must have shape"):
        grid.nearest(np.zeros(3))
    with pytest.raises(ValueError, match="mask"):
        grid.nearest(np.zeros((1, 3)), mask=np.ones(9, dtype=bool))
    with pytest.raises(ValueError, match="mask"):
        grid.nearest(np.zeros((1, 3)), mask=np.ones(10, dtype=np.int8))
    with pytest.raises(ValueError, match="together"):
        grid.nearest(np.zeros((1, 3)), classes=[0])
    with pytest.raises(ValueError, match="lie in"):
        grid.nearest(np.zeros((1, 3)), classes=[2], compatible=np.ones((10, 2), dtype=bool))
    with pytest.raises(ValueError, match="classes must be integers"):
        grid.nearest(np.zeros((2, 3)), classes=[0], compatible=np.ones((10, 2), dtype=bool))
    with pytest.raises(ValueError, match="not both"):
        grid.nearest(np.zeros((1, 3)), mask=np.ones(10, dtype=bool), classes=[0],
                     compatible=np.ones((10, 1), dtype=bool))
    with pytest.raises(ValueError, match="max_distance"):
        grid.nearest(np.zeros((1, 3)), max_distance=-1.0)


def _lattice_case(seed: int, edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Surface-like voxels on a lattice of ``edge`` (shuffled), and queries near them (most
    within a voxel or two, as the tracker's), farther, far outside and exactly between
    nodes (ties)."""
    rng = np.random.default_rng(seed)
    voxels = _surface_like(rng, 4000, edge)
    voxels = voxels[rng.permutation(len(voxels))]
    near = voxels[rng.integers(0, len(voxels), 300)] + rng.normal(0.0, edge, (300, 3))
    mid = voxels[rng.integers(0, len(voxels), 60)].astype(np.float64) + 0.5 * edge * \
        rng.integers(-2, 3, (60, 3))
    queries = np.concatenate([near, mid, rng.random((60, 3)) * [1.0, 0.6, 1.8] - [0.4, 0.3, 0.0],
                              [[30.0, 0.0, 1.0], [0.0, -1e6, 0.0]]])
    return voxels, queries


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("max_distance", [0.05, math.inf])
def test_lattice_table_gives_the_same_answers_as_brute_force(seed: int,
                                                             max_distance: float) -> None:
    edge = 0.021
    voxels, queries = _lattice_case(seed, edge)
    grid = VoxelGrid(voxels, 2 * edge, lattice=edge)
    assert grid.has_lattice
    rng = np.random.default_rng(seed)
    mask = rng.random(len(voxels)) < 0.4
    classes = rng.integers(0, 3, len(queries))
    compatible = rng.random((len(voxels), 3)) < 0.5
    for kwargs, allowed in (({}, None), ({"mask": mask}, mask[None, :]),
                            ({"classes": classes, "compatible": compatible},
                             compatible[:, classes].T)):
        index, distance = grid.nearest(queries, max_distance=max_distance, **kwargs)
        ref_index, ref_distance = _brute_force(voxels, queries, allowed, max_distance)
        np.testing.assert_array_equal(index, ref_index)
        np.testing.assert_array_equal(distance, ref_distance)
        # And bit for bit the shells' answers (the tracker's poses do not change).
        shells = VoxelGrid(voxels, 2 * edge).nearest(queries, max_distance=max_distance,
                                                    **kwargs)
        np.testing.assert_array_equal(index, shells[0])
        np.testing.assert_array_equal(distance, shells[1])


def test_lattice_table_only_for_voxels_on_one_lattice() -> None:
    edge = 0.02
    voxels, queries = _lattice_case(3, edge)
    assert VoxelGrid(voxels, 2 * edge, lattice=edge).has_lattice
    # float32 centres sit within rounding of their nodes: within the deviation allowed.
    jittered = voxels + np.random.default_rng(0).normal(0.0, 1e-4 * edge, voxels.shape)
    assert VoxelGrid(jittered.astype(np.float32), 2 * edge, lattice=edge).has_lattice
    # Off the nodes, two voxels on one node, a spacing that is not theirs, a table too
    # large: no table, and the shells give the same answers.
    off = voxels + np.random.default_rng(1).normal(0.0, 0.2 * edge, voxels.shape)
    twice = np.concatenate([voxels, voxels[:1]])
    far = np.concatenate([voxels, voxels[:1] + 300 * edge]).astype(np.float32)
    assert VoxelGrid(np.concatenate([voxels, voxels[:1] + 30 * edge]).astype(np.float32),
                     2 * edge, lattice=edge).has_lattice  # on the lattice, a smaller table
    for points, size in ((off, edge), (twice, edge), (voxels, 0.7 * edge), (far, edge)):
        grid = VoxelGrid(points.astype(np.float32), 2 * edge, lattice=size)
        assert not grid.has_lattice
        np.testing.assert_array_equal(grid.nearest(queries)[0],
                                      _brute_force(points.astype(np.float32), queries)[0])
    assert not VoxelGrid(voxels, 2 * edge).has_lattice
    assert not VoxelGrid(np.zeros((0, 3), np.float32), lattice=edge).has_lattice
    with pytest.raises(ValueError, match="lattice must be a positive"):
        VoxelGrid(voxels, lattice=0.0)


def test_lattice_offsets_are_every_short_offset_shortest_first() -> None:
    from workers.tracker.nearest import lattice_offsets

    offsets, norms = lattice_offsets(3)
    brute = [(x, y, z) for x in range(-3, 4) for y in range(-3, 4) for z in range(-3, 4)
             if x * x + y * y + z * z <= 9]
    assert sorted(map(tuple, offsets.tolist())) == sorted(brute)
    np.testing.assert_allclose(norms, np.linalg.norm(offsets, axis=1))
    assert np.all(np.diff(norms) >= 0.0) and tuple(offsets[0]) == (0, 0, 0)
