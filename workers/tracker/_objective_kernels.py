"""Numba kernel of the tracking objective (see :mod:`workers.tracker.objective`)."""

from __future__ import annotations

import numpy as np
from numba import njit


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
