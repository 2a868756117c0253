"""Closest-surface-voxel search for the tracker's objective (paper section 4.2).

For every tracking vertex ``t_i`` the objective needs the closest surface
voxel ``v_i`` of the frame's reconstruction, optionally among the voxels whose
colour is compatible with the vertex's colour model (section 4.4). The voxel
set changes every frame (a few thousand surface voxels) and is queried by a
few hundred vertices per SMD iteration, so the structure must be cheap to
build: a uniform grid hash (a dense array of cubic cells of a few voxels,
filled by a counting sort) searched in shells of cells outward from the
query's cell until the best distance is certain.

Frames and units: world metres (Z up), as the voxel centres.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from workers.tracker import _kernels, _nearest_kernels

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: Default cell edge, metres: about two voxels of a 1.5-2 cm hull (see docs/tracker_model.md).
DEFAULT_CELL_SIZE = 0.04

#: Upper bound on the number of grid cells (memory guard against a tiny cell size).
MAX_CELLS = 1 << 24

_EMPTY_MASK = np.zeros(1, dtype=np.bool_)
_EMPTY_CLASSES = np.zeros(1, dtype=np.int64)
_EMPTY_COMPATIBLE = np.zeros((1, 1), dtype=np.bool_)


def _as_points(values: Any, name: str) -> F64:
    a = np.asarray(values)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    if a.dtype.kind != "f":
        raise ValueError(f"{name} must be floating point (metres), got dtype {a.dtype}")
    # float32 -> float64 is exact, so distances match a float64 search on the same data.
    p = np.ascontiguousarray(a, dtype=np.float64)
    if p.size and not _kernels.all_finite(p.reshape(-1)):
        raise ValueError(f"{name} must be finite")
    return p


class VoxelGrid:
    """A uniform grid hash over surface voxels, for nearest-voxel queries.

    Parameters
    ----------
    voxels : array_like, shape (M, 3), float32 or float64
        Surface voxel centres, world metres. May be empty.
    cell_size : float
        Edge of the hash cells, metres (a few voxel edges is best).

    Attributes
    ----------
    voxels : ndarray, shape (M, 3), float64
        The voxel centres (float32 input converted exactly).
    cell_size : float
    shape : tuple of int
        Cells per axis.
    """

    def __init__(self, voxels: Any, cell_size: float = DEFAULT_CELL_SIZE) -> None:
        if not (isinstance(cell_size, int | float) and math.isfinite(cell_size)
                and cell_size > 0.0):
            raise ValueError(f"cell_size must be a positive number of metres, got {cell_size!r}")
        points = _as_points(voxels, "voxels")
        self.voxels = points
        self.cell_size = float(cell_size)
        m = len(points)
        lo = np.zeros(3)
        hi = np.zeros(3)
        if m:
            # numpy's axis-0 reductions of an (M, 3) array cost ~0.3 ms here.
            _nearest_kernels.bounds(points, lo, hi)
        dims = (np.floor((hi - lo) / self.cell_size).astype(np.int64) + 1)
        n_cells = int(np.prod(dims))
        if n_cells > MAX_CELLS:
            raise ValueError(f"cell_size {cell_size} m gives {n_cells} cells over the voxels' "
                             f"extent {np.round(hi - lo, 3).tolist()} m; use a larger cell")
        self.shape = (int(dims[0]), int(dims[1]), int(dims[2]))
        self._origin = lo
        self._dims = dims
        self._cell_start = np.zeros(n_cells + 1, dtype=np.int64)
        self._order = np.empty(m, dtype=np.int64)
        self._sorted = np.empty((m, 3), dtype=np.float64)
        if m:
            _nearest_kernels.build_grid(points, lo, self.cell_size, dims, self._cell_start,
                                        self._order, self._sorted)

    def search_arrays(self) -> tuple[F64, float, I64, I64, I64, F64, F64]:
        """The grid as :func:`~workers.tracker._nearest_kernels.query_grid` takes it,
        then the voxels: origin, cell size, cells per axis, cell starts, order,
        sorted points, voxels (read-only use)."""
        return (self._origin, self.cell_size, self._dims, self._cell_start, self._order,
                self._sorted, self.voxels)

    @property
    def n_voxels(self) -> int:
        """Number of voxels in the grid."""
        return len(self.voxels)

    def nearest(self, queries: Any, *, mask: Any = None, classes: Any = None,
                compatible: Any = None, max_distance: float = math.inf) -> tuple[I64, F64]:
        """Index and distance of the closest (candidate) voxel to each query point.

        Parameters
        ----------
        queries : array_like, shape (Q, 3)
            Query points, world metres.
        mask : array_like of bool, shape (M,), optional
            Only voxels with ``mask`` true are candidates (for every query).
        classes : array_like of int, shape (Q,), optional
            Colour class of each query; with ``compatible``, only voxels with
            ``compatible[voxel, classes[q]]`` are candidates for query q.
        compatible : array_like of bool, shape (M, C), optional
            Which voxels are compatible with each colour class.
        max_distance : float
            Ignore voxels farther than this (metres); also bounds the search.

        Returns
        -------
        index : ndarray of int64, shape (Q,)
            Index into ``voxels`` of the closest candidate, -1 where there is
            none within ``max_distance``. Ties go to the smallest index.
        distance : ndarray of float64, shape (Q,)
            Its Euclidean distance in metres, inf where there is none.
        """
        q = _as_points(queries, "queries")
        m = self.n_voxels
        if not (isinstance(max_distance, int | float) and max_distance >= 0.0
                and not math.isnan(max_distance)):
            raise ValueError(f"max_distance must be a non-negative number, got {max_distance!r}")
        mode = 0
        mask_arr, classes_arr, compat_arr = _EMPTY_MASK, _EMPTY_CLASSES, _EMPTY_COMPATIBLE
        if mask is not None and (classes is not None or compatible is not None):
            raise ValueError("give either mask or classes with compatible, not both")
        if mask is not None:
            mask_arr = np.ascontiguousarray(mask)
            if mask_arr.dtype != np.bool_ or mask_arr.shape != (m,):
                raise ValueError(f"mask must be a bool array of shape ({m},), got "
                                 f"{mask_arr.dtype} {mask_arr.shape}")
            mode = 1
        elif classes is not None or compatible is not None:
            if classes is None or compatible is None:
                raise ValueError("classes and compatible must be given together")
            compat_arr = np.ascontiguousarray(compatible)
            if compat_arr.dtype != np.bool_ or compat_arr.ndim != 2 or compat_arr.shape[0] != m:
                raise ValueError(f"compatible must be a bool array of shape ({m}, C), got "
                                 f"{compat_arr.dtype} {compat_arr.shape}")
            classes_arr = np.asarray(classes)
            if classes_arr.shape != (len(q),) or (classes_arr.size
                                                  and classes_arr.dtype.kind not in "iu"):
                raise ValueError(f"classes must be integers of shape ({len(q)},), got "
                                 f"{classes_arr.dtype} {classes_arr.shape}")
            classes_arr = np.ascontiguousarray(classes_arr, dtype=np.int64)
            if classes_arr.size:
                lo, hi = _kernels.index_range(classes_arr)
                if lo < 0 or hi >= compat_arr.shape[1]:
                    raise ValueError(f"classes must lie in [0, {compat_arr.shape[1]}), got "
                                     f"{lo}..{hi}")
            mode = 2
        index = np.full(len(q), -1, dtype=np.int64)
        distance = np.full(len(q), math.inf)
        if m == 0 or len(q) == 0:
            return index, distance
        max_d2 = max_distance * max_distance if math.isfinite(max_distance) else math.inf
        _nearest_kernels.query_grid(q, self._origin, self.cell_size, self._dims,
                                    self._cell_start, self._order, self._sorted, mode,
                                    mask_arr, classes_arr, compat_arr, max_d2, index, distance)
        return index, distance


def nearest_voxels(voxels: Any, queries: Any, cell_size: float = DEFAULT_CELL_SIZE,
                   **kwargs: Any) -> tuple[I64, F64]:
    """One-shot :class:`VoxelGrid` build and :meth:`VoxelGrid.nearest` query."""
    return VoxelGrid(voxels, cell_size).nearest(queries, **kwargs)


__all__ = ["DEFAULT_CELL_SIZE", "VoxelGrid", "nearest_voxels"]
