"""Closest-surface-voxel search for the tracker's objective (paper section 4.2).

For every tracking vertex ``t_i`` the objective needs the closest surface
voxel ``v_i`` of the frame's reconstruction, optionally among the voxels whose
colour is compatible with the vertex's colour model (section 4.4). The voxel
set changes every frame (a few thousand surface voxels) and is queried by a
few hundred vertices per SMD iteration, so the structure must be cheap to
build: a uniform grid hash (a dense array of cubic cells of a few voxels,
filled by a counting sort) searched in shells of cells outward from the
query's cell until the best distance is certain. Given the voxels' edge
(``lattice``), the grid also keeps a dense table of the lattice nodes the
voxel centres sit on, and a query near the surface visits the nodes around
its own in order of distance instead: the same exact answers, 3-4 times
faster (docs/tracker_model.md, "Closest-voxel search").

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

#: Upper bound on the lattice table's nodes (int32 each); a larger extent goes without it.
MAX_LATTICE_NODES = 1 << 23

#: A voxel farther than this fraction of the edge from its lattice node: no lattice (the
#: scan's bound loosens by that distance; a real hull's centres sit on the nodes).
MAX_LATTICE_DEVIATION = 0.05

#: Offsets (node units) the lattice scan visits: it answers a query whose closest voxel lies
#: within about (LATTICE_RADIUS - 1) edges (most of the tracker's, near the surface); the
#: shells answer the others (a longer scan costs more than their cells of two voxels do).
LATTICE_RADIUS = 3

_NO_LATTICE = (np.zeros(6), np.zeros(3, dtype=np.int64), np.zeros(0, dtype=np.int32),
               np.zeros(0, dtype=np.int64), np.zeros(0))
_OFFSETS: dict[int, tuple[I64, F64]] = {}


def lattice_offsets(radius: int) -> tuple[I64, F64]:
    """Integer offsets (K, 3) of length at most ``radius`` and their lengths (K,), shortest
    first (ties in C order of the offset), cached per radius."""
    if radius not in _OFFSETS:
        axis = np.arange(-radius, radius + 1)
        grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
        norms = np.sqrt((grid.astype(np.float64) ** 2).sum(axis=1))
        keep = norms <= radius
        order = np.argsort(norms[keep], kind="stable")
        _OFFSETS[radius] = (np.ascontiguousarray(grid[keep][order], dtype=np.int64),
                            np.ascontiguousarray(norms[keep][order]))
    return _OFFSETS[radius]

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
    lattice : float, optional
        The voxels' edge, metres, when their centres sit on a lattice of that spacing (a
        reconstruction's do): the lattice table is built, unless two voxels share a node,
        one lies more than ``MAX_LATTICE_DEVIATION`` edges off its node or the extent
        needs more than ``MAX_LATTICE_NODES`` nodes (then the shells serve every query).

    Attributes
    ----------
    voxels : ndarray, shape (M, 3), float64
        The voxel centres (float32 input converted exactly).
    cell_size : float
    shape : tuple of int
        Cells per axis.
    has_lattice : bool
        Whether the lattice table was built.
    """

    def __init__(self, voxels: Any, cell_size: float = DEFAULT_CELL_SIZE,
                 lattice: float | None = None) -> None:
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
        self._lattice = _NO_LATTICE
        if lattice is not None:
            if not (isinstance(lattice, int | float) and math.isfinite(lattice)
                    and lattice > 0.0):
                raise ValueError(f"lattice must be a positive number of metres, got "
                                 f"{lattice!r}")
            if m:
                self._lattice = self._build_lattice(points, lo, hi, float(lattice))

    @staticmethod
    def _build_lattice(points: F64, lo: F64, hi: F64,
                       size: float) -> tuple[F64, I64, NDArray[np.int32], I64, F64]:
        # The lowest corner is a node (every coordinate is one of the voxels' own), and the
        # table is padded by the scan's radius, so a scan never leaves it.
        pad = LATTICE_RADIUS
        dims = np.rint((hi - lo) / size).astype(np.int64) + 1 + 2 * pad
        if int(np.prod(dims)) > MAX_LATTICE_NODES:
            return _NO_LATTICE
        geometry = np.array([lo[0] - pad * size, lo[1] - pad * size, lo[2] - pad * size, size,
                             0.0, float(pad)])
        index = np.full(int(np.prod(dims)), -1, dtype=np.int32)
        deviation = _nearest_kernels.build_lattice(points, geometry, dims, index)
        if not 0.0 <= deviation <= MAX_LATTICE_DEVIATION * size:
            return _NO_LATTICE
        geometry[4] = deviation
        offsets, norms = lattice_offsets(LATTICE_RADIUS)
        deltas = (offsets[:, 0] * dims[1] + offsets[:, 1]) * dims[2] + offsets[:, 2]
        return geometry, dims, index, np.ascontiguousarray(deltas, dtype=np.int64), norms

    @property
    def has_lattice(self) -> bool:
        """Whether queries go through the lattice table (see the class docstring)."""
        return len(self._lattice[2]) > 0

    def search_arrays(self) -> tuple[Any, ...]:
        """The grid as :func:`~workers.tracker._nearest_kernels.query_voxels` takes it:
        origin, cell size, cells per axis, cell starts, order, sorted points, the voxels,
        then the lattice table's geometry, node counts, table, offsets (as flat steps) and
        their lengths (empty table: none); read-only use."""
        return (self._origin, self.cell_size, self._dims, self._cell_start, self._order,
                self._sorted, self.voxels, *self._lattice)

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
        args: tuple[Any, ...] = (q, *self.search_arrays(), mode, mask_arr, classes_arr,
                                 compat_arr, max_d2, index, distance)
        _nearest_kernels.query_voxels(*args)
        return index, distance


def nearest_voxels(voxels: Any, queries: Any, cell_size: float = DEFAULT_CELL_SIZE,
                   **kwargs: Any) -> tuple[I64, F64]:
    """One-shot :class:`VoxelGrid` build and :meth:`VoxelGrid.nearest` query."""
    return VoxelGrid(voxels, cell_size).nearest(queries, **kwargs)


__all__ = ["DEFAULT_CELL_SIZE", "LATTICE_RADIUS", "MAX_LATTICE_DEVIATION", "MAX_LATTICE_NODES",
           "VoxelGrid", "lattice_offsets", "nearest_voxels"]
