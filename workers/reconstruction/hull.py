"""The visual hull: per-voxel camera bitmask, incremental update, surface voxels.

Semantics (paper section 2.1, made exact)
-----------------------------------------
Each voxel covers several pixels of one camera (its footprint, see
:mod:`workers.reconstruction.lut`). The paper sets a voxel's camera bit to the
*new value of a changed pixel*; with several pixels per voxel that makes the bit
depend on the order in which pixels are visited, and an incremental update would
not equal a computation from scratch. Here instead:

* ``count[c, v]`` (uint8) is the number of foreground pixels of camera ``c``
  inside voxel ``v``'s footprint;
* bit ``c`` of ``bits[v]`` is set exactly when ``count[c, v] > 0`` -- the voxel's
  footprint touches camera ``c``'s silhouette;
* a voxel is occupied when at least ``n_cameras - k`` bits are set (``k = 0``:
  all cameras agree, the paper's rule).

Two update strategies give exactly this result:

``counts``
    The table lists each voxel under every pixel of its footprint. A changed
    pixel adds or removes one from the counts of the voxels of its list, and a
    bit flips only when a count passes between 0 and 1. Counts are sums over
    pixels, and sums do not depend on the order of the additions, so after any
    sequence of frames the counts -- hence bits, occupancy and surface -- equal
    those computed from scratch from the current masks alone. Works for every
    footprint, ``scaled`` included.
``dilate`` (default for fixed footprints)
    "Some footprint pixel of ``v`` is foreground" is the same statement as "the
    mask *dilated by the footprint* is foreground at ``v``'s centre pixel" (outside
    the image counts as background). So a table of centre pixels only is used --
    every voxel is in exactly one list per camera -- on the dilated masks, and
    setting the voxels' bit to a changed dilated pixel's new value, the paper's
    rule literally, is exact. The dilated masks are themselves kept up to date
    incrementally: a per-pixel count of foreground raw pixels under the footprint,
    changed by the changed raw pixels only; a dilated pixel changes when its count
    passes between 0 and 1. The table is a fifth (cross) or a ninth (3 x 3) of the
    footprint table, and so is the work per changed pixel.

Both are tested against each other, against :meth:`HullReconstructor.from_scratch`
and against a naive reference that projects every voxel into every camera.

Field of view
-------------
A voxel whose centre a camera does not see (``Camera.in_image`` false) is in
none of that camera's lists. ``fov="carve"`` (default) leaves that camera's bit
clear for ever: such a voxel is occupied only if the other cameras suffice (with
``k = 0``: never), the classical visual hull of the common field of view.
``fov="ignore"`` sets the bit for ever -- a camera cannot veto what it does not
see -- for voxels seen by at least ``min_views`` cameras; voxels seen by fewer
keep their unseen bits clear, so they can never be occupied (this needs
``k < min_views <= n_cameras - k``).

Surface
-------
Surface voxels are occupied voxels with at least one empty 6-neighbour; voxels on
the grid border count as surface when occupied (outside the grid is empty). The
update records every voxel whose occupancy toggled; afterwards only those voxels
and their 6 neighbours are re-tested, and a dense list of surface voxels is kept
up to date by appending and swap-removing, so no pass over the grid is needed.
The list's order depends on the history; sort it when order matters.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from service.calibration import Rig
from workers.reconstruction import _kernels
from workers.reconstruction.grid import VoxelGrid
from workers.reconstruction.lut import CameraLUT, Footprint, RigLUT, build_rig_lut

FOV_MODES = ("carve", "ignore")

#: The default footprint: the 3 x 3 square. With the paper's cross, 1.5 % of the true body
#: fell outside the hull at 16 views (docs/reconstruction.md); the square keeps >= 99 %.
DEFAULT_FOOTPRINT = "square"

#: Most voxels whose occupancy may toggle in one update before the surface is rebuilt
#: from the whole grid (a bounded list instead of one int32 per voxel).
TOUCHED_CAPACITY = 1 << 20

MaskLike = NDArray[np.bool_] | NDArray[np.uint8]


def bits_dtype(n_cameras: int) -> np.dtype[np.unsignedinteger]:
    """The smallest unsigned integer type with a bit per camera (1 to 64 cameras)."""
    if not 1 <= n_cameras <= 64:
        raise ValueError(f"1 to 64 cameras supported, got {n_cameras}")
    for dt in (np.uint8, np.uint16, np.uint32, np.uint64):
        if n_cameras <= np.dtype(dt).itemsize * 8:
            return np.dtype(dt)
    raise AssertionError("unreachable")


@dataclass(frozen=True)
class Surface:
    """Surface voxels of one hull.

    Attributes
    ----------
    indices : ndarray of int32, shape (N,)
        Flat voxel indices.
    ijk : ndarray of int64, shape (N, 3)
        Grid indices.
    positions : ndarray of float32, shape (N, 3)
        Voxel centres, world metres (Z up).
    faces : ndarray of uint8, shape (N,)
        Exposed faces: bit ``j`` set when the face towards -x, +x, -y, +y, -z, +z
        (``j`` = 0..5) borders empty space (texturing culls voxels facing away).
    """

    indices: NDArray[np.int32]
    ijk: NDArray[np.int64]
    positions: NDArray[np.float32]
    faces: NDArray[np.uint8]

    def __len__(self) -> int:
        return int(self.indices.size)


@dataclass(frozen=True)
class UpdateStats:
    """What one update did: changed pixels per camera and voxels whose occupancy toggled."""

    changed_pixels: dict[str, int]
    toggled_voxels: int
    occupied: int
    surface: int


STRATEGIES = ("auto", "dilate", "counts")


class HullReconstructor:
    """Incremental visual hull over a voxel grid from per-camera silhouettes.

    Parameters
    ----------
    lut : RigLUT
        The cameras' pixel -> voxels tables (:func:`~workers.reconstruction.lut.build_rig_lut`).
        For the ``dilate`` strategy, a ``centre`` table.
    k : int
        Occupied when all but ``k`` cameras agree (0: all cameras, the paper's rule).
    fov : {"carve", "ignore"}
        What a camera that does not see a voxel says about it (module docstring).
    min_views : int, optional
        For ``fov="ignore"``: fewest cameras that must see a voxel for it to be occupied
        (default ``max(2, k + 1)``, at most ``n_cameras - k``).
    mask_footprint : Footprint or str, optional
        Selects the ``dilate`` strategy: masks are dilated by this (fixed) footprint and
        ``lut`` must be a ``centre`` table. Omitted: the ``counts`` strategy on ``lut``'s
        own footprint.
    """

    def __init__(self, lut: RigLUT, k: int = 0, fov: str = "carve",
                 min_views: int | None = None,
                 mask_footprint: Footprint | str | None = None) -> None:
        import cv2

        n = len(lut)
        if n < 1:
            raise ValueError("no cameras")
        self.bits_dtype = bits_dtype(n)
        if not 0 <= int(k) < n:
            raise ValueError(f"k must be in 0..{n - 1} for {n} cameras, got {k}")
        if fov not in FOV_MODES:
            raise ValueError(f"fov must be one of {', '.join(FOV_MODES)}, got {fov!r}")
        self.k = int(k)
        self.fov = fov
        if fov == "ignore":
            mv = min(max(2, self.k + 1), n - self.k) if min_views is None else int(min_views)
            if not self.k < mv <= n - self.k:
                raise ValueError(f"min_views must satisfy k < min_views <= n_cameras - k "
                                 f"({self.k} < min_views <= {n - self.k}), got {mv}")
            self.min_views = mv
        else:
            self.min_views = 0
        self.lut = lut
        self.grid: VoxelGrid = lut.grid
        self.names: list[str] = lut.names
        self._index = {name: i for i, name in enumerate(self.names)}
        nv = self.grid.n_voxels
        self._kernel: NDArray[np.uint8] | None = None
        if mask_footprint is not None:
            fp = Footprint.parse(mask_footprint)
            if fp.kind == "scaled":
                raise ValueError("the dilate strategy needs a fixed footprint, not scaled")
            if fp.max_pixels > 255:
                raise ValueError("footprint covers more than 255 pixels; counts are uint8")
            if lut.footprint.kind != "centre":
                raise ValueError("the dilate strategy needs a centre table, got "
                                 f"{lut.footprint.spec}")
            self.strategy = "dilate"
            self.footprint = fp
            if fp.kind != "centre":
                off = fp.offsets()
                r = int(np.abs(off).max())
                kernel = np.zeros((2 * r + 1, 2 * r + 1), dtype=np.uint8)
                kernel[off[:, 1] + r, off[:, 0] + r] = 1
                self._kernel = kernel
            self._offsets = np.ascontiguousarray(fp.offsets(), dtype=np.int64)
            self._cv2_dilate = cv2.dilate
            self._border = cv2.BORDER_CONSTANT
            self._counts = np.zeros((n, 0), dtype=np.uint8)
            # Per camera and pixel: foreground raw pixels under the footprint (the dilated
            # mask is count > 0), kept up to date by the update.
            self._pixel_counts = [np.zeros(c.width * c.height, dtype=np.uint8)
                                  for c in lut.cameras]
        else:
            if lut.footprint.max_pixels > 255:
                raise ValueError("footprint covers more than 255 pixels; counts are uint8")
            self.strategy = "counts"
            self.footprint = lut.footprint
            self._counts = np.zeros((n, nv), dtype=np.uint8)
            self._pixel_counts = []
        self._permanent = self._permanent_bits()
        self._bits = self._permanent.copy()
        self._occupied = np.zeros(nv, dtype=np.uint8)
        # Voxels whose occupancy toggled in one update; more than this many (a scene cut)
        # and the surface is rebuilt from the grid instead.
        self._touched = np.zeros(min(nv, TOUCHED_CAPACITY), dtype=np.int32)
        self._surface_pos = np.full(nv, -1, dtype=np.int32)
        self._surface_list = np.zeros(nv, dtype=np.int32)
        self._neighbours = neighbour_flags(self.grid.shape)
        sx, sy, sz = self.grid.strides
        self._deltas = np.array([-sx, sx, -sy, sy, -sz, sz], dtype=np.int64)
        # [0] touched in this update, [1] occupied voxels, [2] surface voxels, [3] overflow
        self._state = np.zeros(4, dtype=np.int64)
        # Previous raw masks, padded to whole uint64 words (np.zeros is 8-byte aligned)
        # so the update compares 8 pixels at a time; scratch buffers of the same size.
        self._prev = [np.zeros(_padded(c.width * c.height), dtype=np.uint8)
                      for c in lut.cameras]
        self._scratch = [np.zeros_like(p) for p in self._prev]
        self._bit = [self.bits_dtype.type(1 << i) for i in range(n)]
        self._notbit = [self.bits_dtype.type(~b) for b in self._bit]
        self._full = self.bits_dtype.type((1 << n) - 1)
        self._need = -1 if self.k == 0 else n - self.k
        self._recount_occupancy_from_bits()

    # -- construction helpers ---------------------------------------------------------------
    @classmethod
    def for_rig(cls, rig: Rig, grid: VoxelGrid, footprint: Footprint | str = DEFAULT_FOOTPRINT,
                k: int = 0, fov: str = "carve", min_views: int | None = None,
                strategy: str = "auto", cache_dir: str | Path | None = None,
                use_cache: bool = True) -> HullReconstructor:
        """Build (or load from the cache) the tables of ``rig`` and a reconstructor on them.

        Parameters
        ----------
        strategy : {"auto", "dilate", "counts"}
            ``auto`` is ``dilate`` for fixed footprints and ``counts`` for ``scaled``.
        """
        fp = Footprint.parse(footprint)
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {', '.join(STRATEGIES)}, got {strategy!r}")
        if strategy == "auto":
            strategy = "counts" if fp.kind == "scaled" else "dilate"
        if strategy == "dilate":
            lut = build_rig_lut(rig, grid, "centre", cache_dir=cache_dir, use_cache=use_cache)
            return cls(lut, k=k, fov=fov, min_views=min_views, mask_footprint=fp)
        lut = build_rig_lut(rig, grid, fp, cache_dir=cache_dir, use_cache=use_cache)
        return cls(lut, k=k, fov=fov, min_views=min_views)

    def _permanent_bits(self) -> NDArray[np.unsignedinteger]:
        nv = self.grid.n_voxels
        perm = np.zeros(nv, dtype=self.bits_dtype)
        if self.fov == "carve":
            return perm
        seen = np.zeros(nv, dtype=np.int32)
        for c in self.lut.cameras:
            seen += c.in_view
        enough = seen >= self.min_views
        for i, c in enumerate(self.lut.cameras):
            unseen = enough & ~c.in_view
            perm[unseen] |= self.bits_dtype.type(1 << i)
        return perm

    def _recount_occupancy_from_bits(self) -> None:
        if self.k == 0:
            occ = self._bits == self._full
        else:
            occ = np.bitwise_count(self._bits) >= self._need
        self._occupied[:] = occ
        self._state[1] = int(np.count_nonzero(occ))
        self._rebuild_surface()

    def _rebuild_surface(self) -> None:
        surf = surface_mask(self._occupied.reshape(self.grid.shape).astype(bool)).reshape(-1)
        idx = np.flatnonzero(surf).astype(np.int32)
        self._surface_pos[:] = -1
        self._surface_pos[idx] = np.arange(idx.size, dtype=np.int32)
        self._surface_list[: idx.size] = idx
        self._state[2] = idx.size

    # -- properties -------------------------------------------------------------------------
    @property
    def n_cameras(self) -> int:
        """Number of cameras."""
        return len(self.names)

    @property
    def bits(self) -> NDArray[np.unsignedinteger]:
        """Per-voxel camera bitmask (n_voxels,), bit ``i`` for camera ``names[i]`` (read-only)."""
        v = self._bits.view()
        v.setflags(write=False)
        return v

    @property
    def counts(self) -> NDArray[np.uint8]:
        """Foreground footprint pixels (n_cameras, n_voxels) per camera and voxel (read-only).

        Only the ``counts`` strategy keeps them; ``dilate`` raises AttributeError.
        """
        if self.strategy != "counts":
            raise AttributeError("the dilate strategy keeps no per-camera counts")
        v = self._counts.view()
        v.setflags(write=False)
        return v

    @property
    def occupied(self) -> NDArray[np.bool_]:
        """Occupancy grid (nx, ny, nz) of bool (a copy)."""
        return self._occupied.reshape(self.grid.shape).astype(bool)

    @property
    def occupied_flat(self) -> NDArray[np.uint8]:
        """Occupancy (n_voxels,) uint8 0/1 in flat order (read-only view, no copy)."""
        v = self._occupied.view()
        v.setflags(write=False)
        return v

    @property
    def occupied_count(self) -> int:
        """Number of occupied voxels."""
        return int(self._state[1])

    def occupied_indices(self) -> NDArray[np.int64]:
        """Flat indices of the occupied voxels, ascending (a pass over the grid)."""
        return np.flatnonzero(self._occupied)

    @property
    def surface_count(self) -> int:
        """Number of surface voxels."""
        return int(self._state[2])

    def surface_indices(self, sort: bool = False) -> NDArray[np.int32]:
        """Flat indices (N,) int32 of the surface voxels (a copy; ascending if ``sort``)."""
        idx = self._surface_list[: self.surface_count].copy()
        if sort:
            idx.sort()
        return idx

    def surface(self, sort: bool = False) -> Surface:
        """The surface voxels: flat indices, grid indices and centres (float32 metres)."""
        idx = self.surface_indices(sort)
        ijk, centres = self.grid.fast_centres(idx)
        pos = centres.astype(np.float32)
        faces = _kernels.exposed_faces(idx, self._occupied, self._neighbours, self._deltas)
        return Surface(idx, ijk, pos, faces)

    # -- updates ----------------------------------------------------------------------------
    def _raw_mask(self, name: str, mask: MaskLike, lut: CameraLUT) -> NDArray[np.uint8]:
        """The mask as a contiguous (H, W) uint8 array (no copy when it already is one)."""
        m = np.asarray(mask)
        if m.shape != (lut.height, lut.width):
            raise ValueError(f"mask of camera {name}: shape {m.shape}, expected "
                             f"({lut.height}, {lut.width})")
        if m.dtype == np.bool_:
            m = m.view(np.uint8)
        elif m.dtype != np.uint8:
            raise ValueError(f"mask of camera {name}: dtype {m.dtype}, expected bool or uint8")
        return np.ascontiguousarray(m)

    def _cv2_dilated(self, m: NDArray[np.uint8]) -> NDArray[np.uint8]:
        if self._kernel is None:
            return m
        return np.asarray(self._cv2_dilate(m, self._kernel, borderType=self._border,
                                           borderValue=0))

    def _prepared(self, i: int, name: str, mask: MaskLike) -> NDArray[np.uint8]:
        """Camera ``i``'s mask as the update compares it: flat, padded to whole uint64 words
        and 8-byte aligned (no copy when it already is)."""
        lut = self.lut.cameras[i]
        flat = self._raw_mask(name, mask, lut).reshape(-1)
        n = flat.size
        if n == self._prev[i].size and flat.ctypes.data % 8 == 0:
            return flat
        out = self._scratch[i]
        out[:n] = flat
        return out

    def _check_names(self, masks_by_camera: Mapping[str, MaskLike]) -> None:
        unknown = [n for n in masks_by_camera if n not in self._index]
        if unknown:
            raise ValueError(f"masks for unknown camera(s) {', '.join(unknown)}; "
                             f"cameras are {', '.join(self.names)}")

    def update(self, masks_by_camera: Mapping[str, MaskLike]) -> UpdateStats:
        """Bring the hull up to date with new masks, visiting only changed pixels.

        Parameters
        ----------
        masks_by_camera : mapping of camera name to ndarray, shape (H, W)
            Silhouettes, bool or uint8 (nonzero is foreground). Cameras left out keep
            their previous mask.

        Returns
        -------
        UpdateStats
        """
        self._check_names(masks_by_camera)
        self._state[0] = 0
        self._state[3] = 0
        changed: dict[str, int] = {}
        counts_mode = self.strategy == "counts"
        for name, mask in masks_by_camera.items():
            i = self._index[name]
            lut = self.lut.cameras[i]
            cur = self._prepared(i, name, mask)
            prev = self._prev[i]
            cur_words = cur.view(np.uint64)
            prev_words = prev.view(np.uint64)
            if counts_mode:
                n_changed = _kernels.hull_update_counts(
                    cur_words, prev_words, cur, prev, lut.indptr, lut.indices,
                    self._counts[i], self._bits, self._bit[i], self._notbit[i], self._full,
                    self._need, self._occupied, self._touched, self._state)
            else:
                n_changed = _kernels.hull_update_dilated(
                    cur_words, prev_words, cur, prev, lut.width, lut.height, self._offsets,
                    self._pixel_counts[i], lut.indptr, lut.indices, self._bits, self._bit[i],
                    self._notbit[i], self._full, self._need, self._occupied, self._touched,
                    self._state)
            changed[name] = int(n_changed)
        n_touched = int(self._state[0])
        _kernels.surface_update(self._touched, n_touched, self._occupied, self._neighbours,
                                self._deltas, self._surface_pos, self._surface_list,
                                self._state)
        if self._state[3]:
            self._occupied &= 1
            self._rebuild_surface()
        return UpdateStats(changed, n_touched, self.occupied_count, self.surface_count)

    def from_scratch(self, masks_by_camera: Mapping[str, MaskLike]) -> None:
        """Recompute everything from these masks alone (every camera must be given).

        This is the reference the incremental :meth:`update` must equal; it also sets
        the previous masks, so updates can continue from here.
        """
        self._check_names(masks_by_camera)
        missing = [n for n in self.names if n not in masks_by_camera]
        if missing:
            raise ValueError(f"from_scratch needs every camera; missing {', '.join(missing)}")
        bits = self._permanent.copy()
        scratch = np.zeros(self.grid.n_voxels, dtype=np.uint8)
        for i, name in enumerate(self.names):
            lut = self.lut.cameras[i]
            raw = self._raw_mask(name, masks_by_camera[name], lut)
            # OpenCV's dilation here, independent of the update's incremental pixel counts.
            cur = self._cv2_dilated(raw).reshape(-1)
            counts = self._counts[i] if self.strategy == "counts" else scratch
            counts[:] = 0
            _kernels.scatter_counts(cur, lut.indptr, lut.indices, counts)
            bits[counts > 0] |= self._bit[i]
            self._prev[i][: raw.size] = raw.reshape(-1) != 0
            if self.strategy == "dilate":
                self._pixel_counts[i][:] = footprint_counts(raw != 0, self._offsets).reshape(-1)
        self._bits[:] = bits
        self._recount_occupancy_from_bits()

    def reset(self) -> None:
        """Forget every mask: the state of all-empty silhouettes."""
        self._counts[:] = 0
        self._bits[:] = self._permanent
        for p in self._prev:
            p[:] = 0
        for c in self._pixel_counts:
            c[:] = 0
        self._recount_occupancy_from_bits()


def hull_min_views(min_views: int, n_cameras: int) -> int:
    """``min_views`` for ``fov="ignore"``: the given count, or ``min(4, n_cameras)`` for 0.

    Four views bound a voxel from all sides in a ring rig; with four or fewer cameras the
    result is every camera, i.e. the same hull as ``fov="carve"``.
    """
    if min_views < 0:
        raise ValueError(f"min_views must be >= 0, got {min_views}")
    return min(4, n_cameras) if min_views == 0 else min_views


def _padded(n: int) -> int:
    return (n + 7) // 8 * 8


def neighbour_flags(shape: tuple[int, int, int]) -> NDArray[np.uint8]:
    """Per voxel (flat order): bit j set when neighbour j (-x, +x, -y, +y, -z, +z) exists."""
    nx, ny, nz = shape
    ix, iy, iz = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    flags = ((ix > 0).astype(np.uint8) | (ix < nx - 1) << 1 | (iy > 0) << 2
             | (iy < ny - 1) << 3 | (iz > 0) << 4 | (iz < nz - 1) << 5)
    return np.ascontiguousarray(flags.reshape(-1), dtype=np.uint8)


def footprint_counts(mask: NDArray[np.bool_], offsets: NDArray[np.integer]) -> NDArray[np.uint8]:
    """Per pixel (H, W), how many pixels ``q + o`` (o in ``offsets`` (M, 2) of ``(dx, dy)``)
    inside the image are foreground in ``mask``: the dilated mask is ``counts > 0``."""
    m = np.asarray(mask, dtype=bool)
    h, w = m.shape
    out = np.zeros((h, w), dtype=np.uint8)
    for dx, dy in np.asarray(offsets).tolist():
        # out[y, x] += m[y + dy, x + dx] where both are inside the image.
        ys, yd = slice(max(0, dy), h + min(0, dy)), slice(max(0, -dy), h - max(0, dy))
        xs, xd = slice(max(0, dx), w + min(0, dx)), slice(max(0, -dx), w - max(0, dx))
        out[yd, xd] += m[ys, xs]
    return out


def surface_mask(occupied: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Surface voxels (nx, ny, nz) of an occupancy grid: occupied with an empty 6-neighbour.

    Outside the grid counts as empty. Vectorised over the whole grid.
    """
    occ = np.asarray(occupied, dtype=bool)
    if occ.ndim != 3:
        raise ValueError(f"occupancy grid must be 3-D, got shape {occ.shape}")
    padded = np.pad(occ, 1, constant_values=False)
    interior = (padded[:-2, 1:-1, 1:-1] & padded[2:, 1:-1, 1:-1]
                & padded[1:-1, :-2, 1:-1] & padded[1:-1, 2:, 1:-1]
                & padded[1:-1, 1:-1, :-2] & padded[1:-1, 1:-1, 2:])
    return np.asarray(occ & ~interior)


def projection_occupancy(rig: Rig, grid: VoxelGrid, masks_by_camera: Mapping[str, MaskLike],
                         footprint: Footprint | str = "cross", k: int = 0, fov: str = "carve",
                         min_views: int | None = None, chunk: int = 1 << 19,
                         ) -> NDArray[np.bool_]:
    """The naive baseline: project every voxel into every view with numpy, every frame.

    Gives the same occupancy as :class:`HullReconstructor` with the same settings (it is
    the benchmark's "naive" column); ``scaled`` footprints are not supported here.

    Returns
    -------
    ndarray of bool, shape (n_voxels,)
    """
    fp = Footprint.parse(footprint)
    if fp.kind == "scaled":
        raise ValueError("projection_occupancy supports fixed footprints only")
    offsets = fp.offsets()
    names = rig.names
    n = len(names)
    need = n - k
    nv = grid.n_voxels
    votes = np.zeros(nv, dtype=np.int32)
    seen = np.zeros(nv, dtype=np.int32)
    for name in names:
        cam = rig[name]
        w, h = cam.size
        mask = np.asarray(masks_by_camera[name]) != 0
        for start in range(0, nv, chunk):
            stop = min(nv, start + chunk)
            X = grid.centres_chunk(start, stop)
            uv = cam.project(X)
            ok = cam.in_image(X)
            px = np.floor(np.where(ok, uv[:, 0], 0.0) + 0.5).astype(np.int64)
            py = np.floor(np.where(ok, uv[:, 1], 0.0) + 0.5).astype(np.int64)
            fg = np.zeros(stop - start, dtype=bool)
            for dx, dy in offsets:
                qx = px + dx
                qy = py + dy
                inside = ok & (qx >= 0) & (qx < w) & (qy >= 0) & (qy < h)
                fg[inside] |= mask[qy[inside], qx[inside]]
            votes[start:stop] += fg
            seen[start:stop] += ok
    if fov == "ignore":
        mv = min(max(2, k + 1), n - k) if min_views is None else int(min_views)
        votes = votes + np.where(seen >= mv, n - seen, 0)
    return np.asarray(votes >= need)


def rig_subset(rig: Rig, names: Sequence[str]) -> Rig:
    """A rig of some of ``rig``'s cameras, in the given order."""
    return Rig([rig[n] for n in names], rig.source)
