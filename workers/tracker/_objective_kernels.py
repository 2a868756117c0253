"""Numba kernel of the tracking objective (see :mod:`workers.tracker.objective`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from workers.tracker._kernels import forward_kinematics, skin_jacobian
from workers.tracker._nearest_kernels import query_voxels


@njit(cache=True)
def distance_rows(points: np.ndarray, jac: np.ndarray, voxels: np.ndarray, index: np.ndarray,
                  distance: np.ndarray, max_distance: float, tiny: float, weights: np.ndarray,
                  rows: np.ndarray, gradient: np.ndarray) -> float:
    """Per-sample rows ``J_n^T u_n`` (N, 24), their weighted sum (24,), and the mean cost.

    Unmatched samples (index < 0) get zero rows and cost ``max_distance``;
    samples closer than ``tiny`` get zero rows (no direction). The gradient is
    ``sum_n weights[n] * rows[n]``; the cost is the unweighted mean distance.
    """
    n = points.shape[0]
    n_params = jac.shape[2]
    for j in range(n_params):
        gradient[j] = 0.0
    total = 0.0
    for i in range(n):
        k = index[i]
        if k < 0:
            total += max_distance
            for j in range(n_params):
                rows[i, j] = 0.0
            continue
        d = distance[i]
        total += d
        if d <= tiny:
            for j in range(n_params):
                rows[i, j] = 0.0
            continue
        ux = (points[i, 0] - voxels[k, 0]) / d
        uy = (points[i, 1] - voxels[k, 1]) / d
        uz = (points[i, 2] - voxels[k, 2]) / d
        for j in range(n_params):
            r = ux * jac[i, 0, j] + uy * jac[i, 1, j] + uz * jac[i, 2, j]
            rows[i, j] = r
            gradient[j] += weights[i] * r
    return total / n if n > 0 else 0.0


@njit(cache=True)
def evaluate_sample(params: np.ndarray, vertex_ids: np.ndarray, skeleton: np.ndarray,
                    segment_params: np.ndarray, segment_param_count: np.ndarray,
                    skin_segments: np.ndarray, skin_weights: np.ndarray,
                    skin_local: np.ndarray, origin: np.ndarray, cell: float, dims: np.ndarray,
                    cell_start: np.ndarray, order: np.ndarray, sorted_points: np.ndarray,
                    voxels: np.ndarray, geometry: np.ndarray, lattice_dims: np.ndarray,
                    lattice_index: np.ndarray, deltas: np.ndarray, offset_norms: np.ndarray,
                    mode: int, vertex_class: np.ndarray,
                    compatible: np.ndarray, max_distance: float, tiny: float,
                    weights: np.ndarray, points: np.ndarray, jac: np.ndarray,
                    index: np.ndarray, distance: np.ndarray, rows: np.ndarray,
                    gradient: np.ndarray) -> tuple[int, float]:
    """One evaluation of the objective in one call: skinning, closest voxels, rows.

    The composition of :func:`~workers.tracker._kernels.forward_kinematics`,
    :func:`~workers.tracker._kernels.skin_jacobian`,
    :func:`~workers.tracker._nearest_kernels.query_voxels` (``mode`` 0: every
    voxel; 2: colour classes ``vertex_class[vertex_ids]`` against
    ``compatible``) and :func:`distance_rows`, without the Python calls and
    checks between them (the optimisers run it tens of times per frame).

    Returns ``(status, cost)``: status 1 when ``params`` is not finite, 2 when
    a vertex id lies outside ``skin_segments``, 3 when a sampled vertex has no
    colour class (outputs undefined then), else 0.
    """
    for j in range(params.shape[0]):
        if not math.isfinite(params[j]):
            return 1, 0.0
    n_vertices = skin_segments.shape[0]
    n = vertex_ids.shape[0]
    for i in range(n):
        if vertex_ids[i] < 0 or vertex_ids[i] >= n_vertices:
            return 2, 0.0
    n_params = params.shape[0]
    transforms = np.empty((segment_params.shape[0], 3, 4))
    axes = np.empty((n_params, 3))
    pivots = np.empty((n_params, 3))
    forward_kinematics(params, skeleton, transforms, axes, pivots)
    skin_jacobian(transforms, axes, pivots, segment_params, segment_param_count, vertex_ids,
                  skin_segments, skin_weights, skin_local, points, jac)
    classes = np.zeros(n if mode == 2 else 1, dtype=np.int64)
    if mode == 2:
        for i in range(n):
            c = vertex_class[vertex_ids[i]]
            if c < 0 or c >= compatible.shape[1]:
                return 3, 0.0
            classes[i] = c
    for i in range(n):
        index[i] = -1
        distance[i] = math.inf
    if voxels.shape[0] > 0:
        query_voxels(points, origin, cell, dims, cell_start, order, sorted_points, voxels,
                     geometry, lattice_dims, lattice_index, deltas, offset_norms, mode,
                     np.zeros(1, dtype=np.bool_), classes, compatible,
                     max_distance * max_distance, index, distance)
    cost = distance_rows(points, jac, voxels, index, distance, max_distance, tiny, weights,
                         rows, gradient)
    return 0, cost
