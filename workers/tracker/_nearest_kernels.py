"""Numba kernels of the closest-voxel search (private: call them through
:mod:`workers.tracker.nearest`, which validates shapes, dtypes and units).

The grid is a dense array of ``nx * ny * nz`` cubic cells of edge ``cell``
from ``origin``; the points of cell ``c`` (flat C-order index) are
``sorted_points[cell_start[c]:cell_start[c + 1]]``, and ``order`` maps them
back to the caller's indices. Distances are computed in float64 from the
float32 coordinates (converted exactly), as scipy's cKDTree does.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def bounds(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    """Per-axis minimum and maximum of a non-empty (M, 3) array, into ``lo``, ``hi`` (3,)."""
    for a in range(3):
        lo[a] = points[0, a]
        hi[a] = points[0, a]
    for i in range(1, points.shape[0]):
        for a in range(3):
            v = points[i, a]
            if v < lo[a]:
                lo[a] = v
            elif v > hi[a]:
                hi[a] = v


@njit(cache=True)
def build_grid(points: np.ndarray, origin: np.ndarray, cell: float, dims: np.ndarray,
               cell_start: np.ndarray, order: np.ndarray, sorted_points: np.ndarray) -> None:
    """Counting sort of ``points`` (M, 3) into the cells (``cell_start`` (C + 1,) zeroed)."""
    m = points.shape[0]
    nx, ny, nz = dims[0], dims[1], dims[2]
    flat = np.empty(m, dtype=np.int64)
    for i in range(m):
        ix = int((points[i, 0] - origin[0]) / cell)
        iy = int((points[i, 1] - origin[1]) / cell)
        iz = int((points[i, 2] - origin[2]) / cell)
        ix = min(max(ix, 0), nx - 1)
        iy = min(max(iy, 0), ny - 1)
        iz = min(max(iz, 0), nz - 1)
        f = (ix * ny + iy) * nz + iz
        flat[i] = f
        cell_start[f + 1] += 1
    for c in range(cell_start.shape[0] - 1):
        cell_start[c + 1] += cell_start[c]
    fill = cell_start[:-1].copy()
    for i in range(m):
        j = fill[flat[i]]
        fill[flat[i]] += 1
        order[j] = i
        sorted_points[j, 0] = points[i, 0]
        sorted_points[j, 1] = points[i, 1]
        sorted_points[j, 2] = points[i, 2]


@njit(cache=True)
def _axis_gap(q: float, lo: float, cell: float) -> float:
    """Distance along one axis from ``q`` to the cell interval [lo, lo + cell]."""
    if q < lo:
        return lo - q
    if q > lo + cell:
        return q - lo - cell
    return 0.0


@njit(cache=True)
def _scan_cell(c: int, qx: float, qy: float, qz: float, cell_start: np.ndarray,
               order: np.ndarray, sorted_points: np.ndarray, mode: int, mask: np.ndarray,
               compatible: np.ndarray, cls: int, best_d2: float, best_idx: int
               ) -> tuple[float, int]:
    for j in range(cell_start[c], cell_start[c + 1]):
        idx = order[j]
        if mode == 1:
            if not mask[idx]:
                continue
        elif mode == 2:
            if not compatible[idx, cls]:
                continue
        dx = sorted_points[j, 0] - qx
        dy = sorted_points[j, 1] - qy
        dz = sorted_points[j, 2] - qz
        d2 = dx * dx + dy * dy + dz * dz
        # Ties go to the smaller caller index, so results do not depend on the cell size.
        if d2 < best_d2 or (d2 == best_d2 and (best_idx < 0 or idx < best_idx)):
            best_d2 = d2
            best_idx = idx
    return best_d2, best_idx


@njit(cache=True)
def query_grid(queries: np.ndarray, origin: np.ndarray, cell: float, dims: np.ndarray,
               cell_start: np.ndarray, order: np.ndarray, sorted_points: np.ndarray,
               mode: int, mask: np.ndarray, classes: np.ndarray, compatible: np.ndarray,
               max_d2: float, index_out: np.ndarray, distance_out: np.ndarray) -> None:
    """Nearest allowed point to each query (Q, 3) float64, within sqrt(max_d2).

    ``mode`` 0: every point is a candidate; 1: those with ``mask[i]``; 2: those
    with ``compatible[i, classes[q]]``. Writes ``index_out`` (Q,) (-1 when
    there is none) and ``distance_out`` (Q,) (inf when there is none).

    The search visits shells of cells at Chebyshev distance k = 0, 1, ... from
    the query's cell (clamped into the grid) and stops once every unvisited
    cell lies farther than the best distance found: an unvisited cell is
    beyond one of the faces of the visited block that still has cells behind
    it, so the smallest distance from the query to those faces bounds it.
    Within a shell, a cell (or a whole row of cells) whose box lies farther
    from the query than the best match so far is skipped: most of the 26
    neighbours of the query's cell, once its own cell gave a close voxel.
    """
    nx, ny, nz = dims[0], dims[1], dims[2]
    n_max = max(nx, max(ny, nz))
    # Squared metres: absorbs the rounding of the cell boxes' corners (~1e-16 m).
    slack = 1e-12
    for q in range(queries.shape[0]):
        qx, qy, qz = queries[q, 0], queries[q, 1], queries[q, 2]
        cls = classes[q] if mode == 2 else 0
        # Clamp in floating point before the integer conversion (far queries).
        fx = min(max((qx - origin[0]) / cell, 0.0), nx - 1.0)
        fy = min(max((qy - origin[1]) / cell, 0.0), ny - 1.0)
        fz = min(max((qz - origin[2]) / cell, 0.0), nz - 1.0)
        cx, cy, cz = int(fx), int(fy), int(fz)
        best_d2 = max_d2
        best_idx = -1
        for k in range(n_max + 1):
            x0, x1 = max(cx - k, 0), min(cx + k, nx - 1)
            y0, y1 = max(cy - k, 0), min(cy + k, ny - 1)
            z0, z1 = max(cz - k, 0), min(cz + k, nz - 1)
            for ix in range(x0, x1 + 1):
                edge_x = ix == cx - k or ix == cx + k
                gx = _axis_gap(qx, origin[0] + ix * cell, cell)
                gx2 = gx * gx
                if gx2 > best_d2 + slack:
                    continue
                for iy in range(y0, y1 + 1):
                    gy = _axis_gap(qy, origin[1] + iy * cell, cell)
                    gxy2 = gx2 + gy * gy
                    # A cell whose box lies farther than the best match holds no closer
                    # (nor tied) point: skip it.
                    if gxy2 > best_d2 + slack:
                        continue
                    base = (ix * ny + iy) * nz
                    if edge_x or iy == cy - k or iy == cy + k:
                        for iz in range(z0, z1 + 1):
                            gz = _axis_gap(qz, origin[2] + iz * cell, cell)
                            if gxy2 + gz * gz > best_d2 + slack:
                                continue
                            best_d2, best_idx = _scan_cell(
                                base + iz, qx, qy, qz, cell_start, order, sorted_points, mode,
                                mask, compatible, cls, best_d2, best_idx)
                    else:
                        # Inside the shell's x-y extent only the two z faces are new
                        # (k >= 1 here: at k = 0 the one column is an x edge).
                        for iz in (cz - k, cz + k):
                            if iz < 0 or iz > nz - 1:
                                continue
                            gz = _axis_gap(qz, origin[2] + iz * cell, cell)
                            if gxy2 + gz * gz > best_d2 + slack:
                                continue
                            best_d2, best_idx = _scan_cell(
                                base + iz, qx, qy, qz, cell_start, order, sorted_points,
                                mode, mask, compatible, cls, best_d2, best_idx)
            bound = math.inf
            if cx - k - 1 >= 0:
                bound = min(bound, qx - (origin[0] + (cx - k) * cell))
            if cx + k + 1 <= nx - 1:
                bound = min(bound, origin[0] + (cx + k + 1) * cell - qx)
            if cy - k - 1 >= 0:
                bound = min(bound, qy - (origin[1] + (cy - k) * cell))
            if cy + k + 1 <= ny - 1:
                bound = min(bound, origin[1] + (cy + k + 1) * cell - qy)
            if cz - k - 1 >= 0:
                bound = min(bound, qz - (origin[2] + (cz - k) * cell))
            if cz + k + 1 <= nz - 1:
                bound = min(bound, origin[2] + (cz + k + 1) * cell - qz)
            if bound == math.inf:
                break  # the whole grid has been visited
            if bound > 0.0 and bound * bound > best_d2:
                break
        index_out[q] = best_idx
        distance_out[q] = math.sqrt(best_d2) if best_idx >= 0 else math.inf


# --------------------------------------------------------------------------- lattice search
#
# Surface voxels of a reconstruction are the centres of a regular lattice: with one voxel per
# node, a dense table ``lattice_index`` (flat C order over ``lattice_dims``, -1 where empty,
# padded by the scan's radius beyond the voxels' extent) finds the voxel at a node in one
# look-up. A query visits the nodes at integer offsets from its nearest node in increasing
# offset length (``deltas`` (K,): the offsets as flat index steps; ``offset_norms`` (K,)
# their lengths; ``radius`` the longest): a voxel at offset ``o`` lies at least
# ``(|o| - r) * size - deviation`` from the query (``r`` its distance to its own node, in
# node units; ``deviation`` the largest distance of a voxel from its node), so the scan stops
# once that bound exceeds the best distance -- the same exact answer as the shells of
# :func:`query_grid`, ties included, for a fraction of the work near the surface. A query
# whose node lies within ``radius`` of the table's edge, or whose answer the offsets do not
# reach, goes to the shells. ``geometry`` is (origin x, y, z, size, deviation, radius).


@njit(cache=True)
def build_lattice(points: np.ndarray, geometry: np.ndarray, dims: np.ndarray,
                  index_out: np.ndarray) -> float:
    """Fill ``index_out`` (prod(dims),) int32, -1 where empty, with the voxel at each node.

    Returns the largest distance (metres) of a point from its node, or -1.0 when two points
    share a node or one falls outside the table (then the table is unusable:
    :func:`query_grid` serves every query).
    """
    ox, oy, oz, size = geometry[0], geometry[1], geometry[2], geometry[3]
    ny, nz = dims[1], dims[2]
    deviation = 0.0
    for i in range(points.shape[0]):
        fx = (points[i, 0] - ox) / size
        fy = (points[i, 1] - oy) / size
        fz = (points[i, 2] - oz) / size
        ix, iy, iz = int(np.rint(fx)), int(np.rint(fy)), int(np.rint(fz))
        if ix < 0 or iy < 0 or iz < 0 or ix >= dims[0] or iy >= ny or iz >= nz:
            return -1.0
        dx, dy, dz = fx - ix, fy - iy, fz - iz
        deviation = max(deviation, math.sqrt(dx * dx + dy * dy + dz * dz) * size)
        c = (ix * ny + iy) * nz + iz
        if index_out[c] >= 0:
            return -1.0
        index_out[c] = i
    return deviation


@njit(cache=True)
def query_voxels(queries: np.ndarray, origin: np.ndarray, cell: float, dims: np.ndarray,
                 cell_start: np.ndarray, order: np.ndarray, sorted_points: np.ndarray,
                 points: np.ndarray, geometry: np.ndarray, lattice_dims: np.ndarray,
                 lattice_index: np.ndarray, deltas: np.ndarray, offset_norms: np.ndarray,
                 mode: int, mask: np.ndarray, classes: np.ndarray, compatible: np.ndarray,
                 max_d2: float, index_out: np.ndarray, distance_out: np.ndarray) -> None:
    """:func:`query_grid`'s answers, by the lattice scan where the table exists
    (``lattice_index`` not empty) and the shells of cells where it does not or the scan
    does not resolve the query."""
    if lattice_index.shape[0] == 0:
        query_grid(queries, origin, cell, dims, cell_start, order, sorted_points, mode, mask,
                   classes, compatible, max_d2, index_out, distance_out)
        return
    # The scan is written out here, not in a helper: as a function returning a tuple per
    # query it ran five times slower, and the candidate test shared with _scan_cell as an
    # inlined helper made both searches 1.5-2 times slower (measured).
    ox, oy, oz, size, deviation = (geometry[0], geometry[1], geometry[2], geometry[3],
                                   geometry[4])
    radius = geometry[5]
    ny, nz = lattice_dims[1], lattice_dims[2]
    hx, hy, hz = (lattice_dims[0] - 1 - radius, lattice_dims[1] - 1 - radius,
                  lattice_dims[2] - 1 - radius)
    for q in range(queries.shape[0]):
        qx, qy, qz = queries[q, 0], queries[q, 1], queries[q, 2]
        ux, uy, uz = (qx - ox) / size, (qy - oy) / size, (qz - oz) / size
        cx, cy, cz = np.rint(ux), np.rint(uy), np.rint(uz)
        resolved = False
        best_d2 = max_d2
        best = -1
        # Every visited node inside the table (no per-node checks); else the shells.
        if radius <= cx <= hx and radius <= cy <= hy and radius <= cz <= hz:
            cls = classes[q] if mode == 2 else 0
            r = math.sqrt((ux - cx) ** 2 + (uy - cy) ** 2 + (uz - cz) ** 2)
            centre = (int(cx) * ny + int(cy)) * nz + int(cz)
            for k in range(deltas.shape[0]):
                # Conservative by 1e-9 m for the rounding of the bound itself.
                bound = (offset_norms[k] - r) * size - deviation - 1e-9
                if bound > 0.0 and bound * bound > best_d2:
                    resolved = True
                    break
                hit = int(lattice_index[centre + deltas[k]])
                if hit < 0:
                    continue
                if mode == 1:
                    if not mask[hit]:
                        continue
                elif mode == 2:
                    if not compatible[hit, cls]:
                        continue
                dx = points[hit, 0] - qx
                dy = points[hit, 1] - qy
                dz = points[hit, 2] - qz
                d2 = dx * dx + dy * dy + dz * dz
                if d2 < best_d2 or (d2 == best_d2 and (best < 0 or hit < best)):
                    best_d2 = d2
                    best = hit
        if resolved:
            index_out[q] = best
            distance_out[q] = math.sqrt(best_d2) if best >= 0 else math.inf
        else:
            query_grid(queries[q:q + 1], origin, cell, dims, cell_start, order, sorted_points,
                       mode, mask, classes[q:q + 1] if mode == 2 else classes, compatible,
                       max_d2, index_out[q:q + 1], distance_out[q:q + 1])
