"""Numba kernels of the hull proposals (private: call them through
:func:`workers.tracker.tracker.unexplained_voxels` and
:func:`workers.tracker.tracker.voxel_clusters`, which validate shapes, dtypes and units).

Unexplained voxels: the posed surface points are sorted into a dense grid of
cubic cells whose edge is at least the query radius (the closest-voxel search's
counting sort, ``_nearest_kernels.build_grid``), so every point within the
radius of a voxel lies in the voxel's cell or one of its 26 neighbours; a
voxel's scan stops at the first point within the radius (the question is
"any?", not "which is closest?").

Clusters: the voxels' integer grid coordinates are written into a dense
occupancy grid of their bounding box (holding each voxel's index), and the
26-connected components are labelled by an explicit-stack flood fill.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from workers.tracker._nearest_kernels import bounds, build_grid


@njit(cache=True)
def _any_within(start: np.ndarray, sorted_points: np.ndarray, c: int, qx: float, qy: float,
                qz: float, r2: float) -> bool:
    """Whether a point of cell ``c`` lies within squared distance ``r2`` of (qx, qy, qz)."""
    for j in range(start[c], start[c + 1]):
        dx = sorted_points[j, 0] - qx
        dy = sorted_points[j, 1] - qy
        dz = sorted_points[j, 2] - qz
        if dx * dx + dy * dy + dz * dz <= r2:
            return True
    return False


@njit(cache=True)
def unexplained_mask(points: np.ndarray, voxels: np.ndarray, radius: float,
                     max_cells: int, out: np.ndarray) -> None:
    """``out[i]`` = no point of ``points`` (N, 3) within ``radius`` of ``voxels[i]`` (M, 3).

    ``points`` must be non-empty and finite; ``out`` is a (M,) bool array.
    """
    n = points.shape[0]
    lo = np.empty(3)
    hi = np.empty(3)
    bounds(points, lo, hi)
    # A larger cell than the radius keeps the 27-cell scan exact; it bounds the grid's memory.
    cell = radius
    while True:
        total = 1
        for a in range(3):
            total *= int((hi[a] - lo[a]) / cell) + 1
        if total <= max_cells:
            break
        cell *= 1.5
    dims = np.empty(3, dtype=np.int64)
    for a in range(3):
        dims[a] = int((hi[a] - lo[a]) / cell) + 1
    nx, ny, nz = dims[0], dims[1], dims[2]
    start = np.zeros(nx * ny * nz + 1, dtype=np.int64)
    sorted_points = np.empty((n, 3))
    build_grid(points, lo, cell, dims, start, np.empty(n, dtype=np.int64), sorted_points)
    r2 = radius * radius
    for q in range(voxels.shape[0]):
        qx, qy, qz = float(voxels[q, 0]), float(voxels[q, 1]), float(voxels[q, 2])
        # Floor, not truncation: a voxel just below the grid's corner has cell -1.
        fx = np.floor((qx - lo[0]) / cell)
        fy = np.floor((qy - lo[1]) / cell)
        fz = np.floor((qz - lo[2]) / cell)
        if fx < -1.0 or fy < -1.0 or fz < -1.0 or fx > nx or fy > ny or fz > nz:
            out[q] = True       # no cell of the grid within reach (and no int overflow)
            continue
        cx, cy, cz = int(fx), int(fy), int(fz)
        # The voxel's own cell first: most voxels lie on the surface and end there.
        found = False
        if 0 <= cx < nx and 0 <= cy < ny and 0 <= cz < nz:
            found = _any_within(start, sorted_points, (cx * ny + cy) * nz + cz, qx, qy, qz, r2)
        for ix in range(max(cx - 1, 0), min(cx + 1, nx - 1) + 1):
            if found:
                break
            for iy in range(max(cy - 1, 0), min(cy + 1, ny - 1) + 1):
                if found:
                    break
                for iz in range(max(cz - 1, 0), min(cz + 1, nz - 1) + 1):
                    if ix == cx and iy == cy and iz == cz:
                        continue
                    if _any_within(start, sorted_points, (ix * ny + iy) * nz + iz,
                                   qx, qy, qz, r2):
                        found = True
                        break
        out[q] = not found


@njit(cache=True)
def label_cells(cells: np.ndarray, labels: np.ndarray) -> int:
    """26-connected components of non-negative grid cells (K, 3) int64.

    Writes each cell's component into ``labels`` (K,) int64 and returns the
    number of components. Components are numbered 0.. in the order of their
    first cell; repeated cells share the first occurrence's component.
    """
    k = cells.shape[0]
    hi = np.zeros(3, dtype=np.int64)
    for i in range(k):
        for a in range(3):
            if cells[i, a] > hi[a]:
                hi[a] = cells[i, a]
    nx, ny, nz = hi[0] + 1, hi[1] + 1, hi[2] + 1
    index = np.full(nx * ny * nz, -1, dtype=np.int64)
    first = np.empty(k, dtype=np.int64)
    for i in range(k):
        c = (cells[i, 0] * ny + cells[i, 1]) * nz + cells[i, 2]
        if index[c] < 0:
            index[c] = i
        first[i] = index[c]
        labels[i] = -1
    stack = np.empty(k, dtype=np.int64)
    count = 0
    for seed in range(k):
        if first[seed] != seed or labels[seed] >= 0:
            continue
        labels[seed] = count
        top = 0
        stack[top] = seed
        top += 1
        while top > 0:
            top -= 1
            i = stack[top]
            x, y, z = cells[i, 0], cells[i, 1], cells[i, 2]
            for ix in range(max(x - 1, 0), min(x + 1, nx - 1) + 1):
                for iy in range(max(y - 1, 0), min(y + 1, ny - 1) + 1):
                    for iz in range(max(z - 1, 0), min(z + 1, nz - 1) + 1):
                        j = index[(ix * ny + iy) * nz + iz]
                        if j >= 0 and labels[j] < 0:
                            labels[j] = count
                            stack[top] = j
                            top += 1
        count += 1
    for i in range(k):
        labels[i] = labels[first[i]]
    return count


@njit(cache=True)
def _clamp01(x: float) -> float:
    return 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)


@njit(cache=True)
def segment_pair_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray,
                          q1: np.ndarray) -> float:
    """Closest distance between the segments ``p0``-``p1`` and ``q0``-``q1`` (3,) each.

    Minimises ``|p0 + s d1 - q0 - t d2|`` over ``s, t`` in [0, 1]: ``s`` from the
    unconstrained solution clamped, ``t`` from ``s``, and when ``t`` leaves
    [0, 1] it is clamped and ``s`` solved again for it (the distance is convex
    in (s, t), so the clamped coordinate's optimum lies on that edge).
    """
    eps = 1e-18
    d1x, d1y, d1z = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
    d2x, d2y, d2z = q1[0] - q0[0], q1[1] - q0[1], q1[2] - q0[2]
    rx, ry, rz = p0[0] - q0[0], p0[1] - q0[1], p0[2] - q0[2]
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    f = d2x * rx + d2y * ry + d2z * rz
    s = 0.0
    t = 0.0
    if a <= eps and e <= eps:
        pass
    elif a <= eps:
        t = _clamp01(f / e)
    else:
        c = d1x * rx + d1y * ry + d1z * rz
        if e <= eps:
            s = _clamp01(-c / a)
        else:
            b = d1x * d2x + d1y * d2y + d1z * d2z
            denom = a * e - b * b
            s = _clamp01((b * f - c * e) / denom) if denom > eps * a * e else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = _clamp01(-c / a)
            elif t > 1.0:
                t = 1.0
                s = _clamp01((b - c) / a)
    dx = rx + d1x * s - d2x * t
    dy = ry + d1y * s - d2y * t
    dz = rz + d1z * s - d2z * t
    return float(np.sqrt(dx * dx + dy * dy + dz * dz))


@njit(cache=True)
def min_segment_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between any segment of ``a`` (K, 2, 3) and any of ``b`` (L, 2, 3)."""
    best = np.inf
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            d = segment_pair_distance(a[i, 0], a[i, 1], b[j, 0], b[j, 1])
            if d < best:
                best = d
    return best
