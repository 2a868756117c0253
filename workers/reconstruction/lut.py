"""Per-camera look-up tables from pixels to the voxels whose projected footprint covers them.

Paper section 2.1: instead of projecting every voxel into every view at every
frame, each camera keeps a fixed table that lists, for each pixel, the voxels
that project onto it. A voxel's projection is approximated by a patch of
constant shape around the pixel its centre projects to -- the *footprint*:

``centre``
    the centre pixel only;
``cross``
    the centre pixel and its 4-neighbour cross (the paper's choice, default);
``square[:r]``
    the ``(2r + 1) x (2r + 1)`` square around the centre pixel (``r = 1``: 3 x 3);
``scaled[:s]``
    a square sized to the voxel's projected extent: the pixels whose centres lie
    within ``h = max(0.5, s * f * voxel_size / (2 z))`` of the projected centre on
    both axes (``f`` the mean focal length in pixels, ``z`` the voxel's depth,
    lens distortion's local scale ignored), ``h`` capped at 7 pixels.

The centre is projected with :meth:`service.calibration.Camera.project` (lens
distortion included) and the centre pixel is ``floor(u + 0.5), floor(v + 0.5)``.
A voxel is *in view* of a camera when ``Camera.in_image`` holds for its centre;
voxels out of view are in none of that camera's lists (footprint pixels that
fall off the image are dropped). How the reconstructor treats a camera that
does not see a voxel is its business (:mod:`workers.reconstruction.hull`).

Storage is CSR per camera: ``indptr`` (H*W + 1,) int64 and ``indices`` int32, the
voxels of pixel ``p = y * W + x`` being ``indices[indptr[p]:indptr[p + 1]]``, in
ascending flat order. Tables are built once per rig, grid and footprint and
cached on disk (``$HULLTRACK_CACHE/lut`` or ``~/.cache/hulltrack/lut``), keyed by a
hash of all three; a cache file that cannot be read is rebuilt with a warning.
The folder is bounded: after each write the least recently used files are
removed until it holds at most ``$HULLTRACK_CACHE_MAX_MB`` megabytes (default
:data:`DEFAULT_CACHE_LIMIT_MB`), the file just written always kept -- a bench
or a lab that tries many rigs would otherwise fill the disk at 10-100 MB a rig.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from service.calibration import Camera, Rig
from workers.reconstruction import _kernels
from workers.reconstruction.grid import VoxelGrid

log = logging.getLogger(__name__)

#: Bumped whenever the table layout or its semantics change, so old cache files are ignored.
LUT_VERSION = 1

#: Default bound on the cache folder (megabytes); ``$HULLTRACK_CACHE_MAX_MB`` overrides it.
DEFAULT_CACHE_LIMIT_MB = 2048

#: Largest half-width (pixels) of a ``scaled`` footprint; keeps per-camera counts in uint8.
MAX_HALF_WIDTH = 7.0

FOOTPRINT_KINDS = ("centre", "cross", "square", "scaled")

#: Voxels projected per chunk while building: bounds the temporary memory (~100 MB).
BUILD_CHUNK = 1 << 19


@dataclass(frozen=True)
class Footprint:
    """The patch of pixels a voxel is taken to cover in an image.

    Parameters
    ----------
    kind : {"centre", "cross", "square", "scaled"}
        See the module docstring.
    radius : int
        Half-width in pixels of the ``square`` footprint (1 gives 3 x 3).
    scale : float
        Factor on the projected voxel size for the ``scaled`` footprint.
    """

    kind: str = "cross"
    radius: int = 1
    scale: float = 1.0

    def __post_init__(self) -> None:
        kind = "centre" if self.kind == "center" else self.kind
        object.__setattr__(self, "kind", kind)
        if kind not in FOOTPRINT_KINDS:
            raise ValueError(f"footprint kind must be one of {', '.join(FOOTPRINT_KINDS)}, "
                             f"got {self.kind!r}")
        if kind == "square" and not 1 <= int(self.radius) <= 7:
            raise ValueError(f"square footprint radius must be 1..7, got {self.radius}")
        if kind == "scaled" and not 0.0 < float(self.scale) <= 8.0:
            raise ValueError(f"scaled footprint scale must be in (0, 8], got {self.scale}")

    @classmethod
    def parse(cls, spec: str | Footprint) -> Footprint:
        """A footprint from ``"centre"``, ``"cross"``, ``"square"``, ``"square:2"``,
        ``"scaled"`` or ``"scaled:1.5"``."""
        if isinstance(spec, Footprint):
            return spec
        name, _, arg = str(spec).strip().lower().partition(":")
        try:
            if name == "square":
                return cls("square", radius=int(arg) if arg else 1)
            if name == "scaled":
                return cls("scaled", scale=float(arg) if arg else 1.0)
        except ValueError as exc:
            if "footprint" in str(exc):
                raise
            raise ValueError(f"footprint {spec!r}: bad parameter {arg!r}") from None
        if arg:
            raise ValueError(f"footprint {spec!r}: {name} takes no parameter")
        return cls(name)

    @property
    def spec(self) -> str:
        """The canonical string form (what :meth:`parse` reads back)."""
        if self.kind == "square":
            return f"square:{int(self.radius)}"
        if self.kind == "scaled":
            return f"scaled:{float(self.scale):g}"
        return self.kind

    def offsets(self) -> NDArray[np.int32]:
        """Pixel offsets ``(dx, dy)`` (M, 2) of a fixed footprint, centre first.

        Raises ValueError for ``scaled``, whose pixels vary per voxel.
        """
        if self.kind == "scaled":
            raise ValueError("a scaled footprint has no fixed offsets")
        if self.kind == "centre":
            pts = [(0, 0)]
        elif self.kind == "cross":
            pts = [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)]
        else:
            r = int(self.radius)
            pts = [(0, 0)] + [(dx, dy) for dy in range(-r, r + 1) for dx in range(-r, r + 1)
                              if (dx, dy) != (0, 0)]
        return np.asarray(pts, dtype=np.int32)

    def spans(self) -> NDArray[np.int64]:
        """A fixed footprint as rows ``(dy, dx0, dx1)`` (M, 3): pixels ``dx0 <= dx <= dx1``."""
        off = self.offsets()
        rows = []
        for dy in np.unique(off[:, 1]):
            dx = np.sort(off[off[:, 1] == dy, 0])
            if np.any(np.diff(dx) != 1):
                raise AssertionError("footprint rows must be contiguous")
            rows.append((int(dy), int(dx[0]), int(dx[-1])))
        return np.asarray(rows, dtype=np.int64)

    @property
    def max_pixels(self) -> int:
        """Most pixels one voxel can cover in one camera."""
        if self.kind == "scaled":
            side = 2 * int(MAX_HALF_WIDTH) + 1
            return side * side
        return int(self.offsets().shape[0])


@dataclass
class CameraLUT:
    """One camera's pixel -> voxels table.

    Attributes
    ----------
    name : str
        Camera name.
    width, height : int
        Image size in pixels.
    indptr : ndarray of int64, shape (H * W + 1,)
        CSR row pointers, one row per pixel ``p = y * W + x``.
    indices : ndarray of int32, shape (indptr[-1],)
        Flat voxel indices, ascending within each row.
    in_view_bits : ndarray of uint8, shape (ceil(n_voxels / 8),)
        ``np.packbits`` of whether each voxel's centre projects into the image
        (``Camera.in_image``); :attr:`in_view` unpacks it.
    n_voxels : int
    """

    name: str
    width: int
    height: int
    indptr: NDArray[np.int64]
    indices: NDArray[np.int32]
    in_view_bits: NDArray[np.uint8]
    n_voxels: int

    @property
    def in_view(self) -> NDArray[np.bool_]:
        """Whether each voxel's centre is in the image (n_voxels,) bool (unpacked copy)."""
        return np.unpackbits(self.in_view_bits, count=self.n_voxels).astype(bool)

    @property
    def n_entries(self) -> int:
        """Number of (pixel, voxel) entries."""
        return int(self.indices.size)

    @property
    def nbytes(self) -> int:
        """Memory held by the table's arrays, bytes."""
        return int(self.indptr.nbytes + self.indices.nbytes + self.in_view_bits.nbytes)

    def voxels_of(self, x: int, y: int) -> NDArray[np.int32]:
        """Flat indices of the voxels whose footprint covers pixel ``(x, y)``."""
        if not (0 <= x < self.width and 0 <= y < self.height):
            raise ValueError(f"pixel ({x}, {y}) outside the {self.width}x{self.height} image")
        p = y * self.width + x
        return self.indices[self.indptr[p]:self.indptr[p + 1]]

    def footprint_sizes(self, n_voxels: int) -> NDArray[np.int64]:
        """Number of pixels (N,) in each voxel's footprint in this image (0 out of view)."""
        return np.bincount(self.indices, minlength=n_voxels).astype(np.int64)


@dataclass
class RigLUT:
    """The tables of every camera of a rig for one grid and footprint.

    Attributes
    ----------
    cameras : list of CameraLUT
        In rig order.
    grid : VoxelGrid
    footprint : Footprint
    key : str
        The cache key (hash of rig, grid and footprint).
    build_seconds : float
        Time spent building (0 when loaded from the cache).
    from_cache : bool
        Whether the tables were read from the cache.
    """

    cameras: list[CameraLUT]
    grid: VoxelGrid
    footprint: Footprint
    key: str
    build_seconds: float = 0.0
    from_cache: bool = False

    def __iter__(self) -> Iterator[CameraLUT]:
        return iter(self.cameras)

    def __len__(self) -> int:
        return len(self.cameras)

    @property
    def names(self) -> list[str]:
        """Camera names in rig order."""
        return [c.name for c in self.cameras]

    @property
    def nbytes(self) -> int:
        """Memory held by all tables, bytes."""
        return sum(c.nbytes for c in self.cameras)


# --------------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------------


def project_centres(camera: Camera, grid: VoxelGrid, start: int, stop: int,
                    ) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.float64]]:
    """Projections of the voxel centres ``start <= i < stop`` into one camera.

    Returns
    -------
    uv : ndarray, shape (n, 2)
        Pixel coordinates (distortion included), NaN behind the camera.
    in_view : ndarray of bool, shape (n,)
        ``Camera.in_image`` of the centres.
    depth : ndarray, shape (n,)
        Camera-frame z of the centres, metres.
    """
    X = grid.centres_chunk(start, stop)
    uv = camera.project(X)
    in_view = camera.in_image(X)
    depth = camera.world_to_camera(X)[:, 2]
    return uv, in_view, depth


def _half_width(camera: Camera, grid: VoxelGrid, depth: NDArray[np.float64],
                scale: float) -> NDArray[np.float64]:
    focal = 0.5 * (camera.matrix[0, 0] + camera.matrix[1, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        h = scale * 0.5 * focal * grid.voxel_size / depth
    return np.clip(np.nan_to_num(h, nan=0.5, posinf=MAX_HALF_WIDTH), 0.5, MAX_HALF_WIDTH)


def build_camera_lut(camera: Camera, grid: VoxelGrid, footprint: Footprint | str = "cross",
                     chunk: int = BUILD_CHUNK) -> CameraLUT:
    """Build one camera's table (see the module docstring).

    Parameters
    ----------
    camera : Camera
    grid : VoxelGrid
    footprint : Footprint or str
    chunk : int
        Voxels projected at once; bounds the temporary memory.
    """
    fp = Footprint.parse(footprint)
    n = grid.n_voxels
    w, h = camera.size
    if w * h >= 2**31 or n >= 2**31:
        raise ValueError("image or grid too large for int32 indices")
    in_view = np.zeros(n, dtype=bool)
    if fp.kind == "scaled":
        u_all = np.zeros(n, dtype=np.float64)
        v_all = np.zeros(n, dtype=np.float64)
        half_all = np.zeros(n, dtype=np.float64)
    else:
        centre_pixel = np.full(n, -1, dtype=np.int32)
    for start in range(0, n, chunk):
        stop = min(n, start + chunk)
        uv, ok, depth = project_centres(camera, grid, start, stop)
        in_view[start:stop] = ok
        if fp.kind == "scaled":
            u_all[start:stop] = np.where(ok, uv[:, 0], 0.0)
            v_all[start:stop] = np.where(ok, uv[:, 1], 0.0)
            half_all[start:stop] = _half_width(camera, grid, depth, fp.scale)
        else:
            uvs = np.where(ok[:, None], uv, 0.0)
            px = np.floor(uvs[:, 0] + 0.5).astype(np.int64)
            py = np.floor(uvs[:, 1] + 0.5).astype(np.int64)
            centre_pixel[start:stop] = np.where(ok, py * w + px, -1).astype(np.int32)
    if fp.kind == "scaled":
        counts = _kernels.lut_count_scaled(u_all, v_all, half_all, in_view, w, h)
        indptr = np.cumsum(counts).astype(np.int64)
        indices = _kernels.lut_fill_scaled(u_all, v_all, half_all, in_view, w, h, indptr)
    else:
        offsets = fp.offsets()
        counts = _kernels.lut_count_fixed(centre_pixel, offsets, w, h)
        indptr = np.cumsum(counts).astype(np.int64)
        indices = _kernels.lut_fill_fixed(centre_pixel, offsets, w, h, indptr)
    return CameraLUT(camera.name, w, h, indptr, indices, np.packbits(in_view), n)


def lut_key(rig: Rig, grid: VoxelGrid, footprint: Footprint | str) -> str:
    """The cache key of a rig, grid and footprint (hex, 32 characters)."""
    fp = Footprint.parse(footprint)
    h = hashlib.sha256()
    h.update(f"hulltrack-lut-v{LUT_VERSION}".encode())
    h.update(rig.fingerprint().encode())
    h.update(grid.fingerprint().encode())
    h.update(fp.spec.encode())
    return h.hexdigest()[:32]


def default_cache_dir() -> Path:
    """``$HULLTRACK_CACHE/lut`` if set, else ``~/.cache/hulltrack/lut``."""
    root = os.environ.get("HULLTRACK_CACHE")
    base = Path(root) if root else Path.home() / ".cache" / "hulltrack"
    return base / "lut"


def cache_limit_bytes() -> int:
    """The cache folder's bound in bytes: ``$HULLTRACK_CACHE_MAX_MB`` or the default.

    A malformed value (not a number >= 0) is reported with a warning and the
    default used: a cache setting must never stop a capture.
    """
    raw = os.environ.get("HULLTRACK_CACHE_MAX_MB", "").strip()
    default = DEFAULT_CACHE_LIMIT_MB * 2**20
    if not raw:
        return default
    try:
        mb = float(raw)
    except ValueError:
        mb = -1.0
    if not (0.0 <= mb < float("inf")):
        log.warning("HULLTRACK_CACHE_MAX_MB=%r is not a number of megabytes >= 0; using %d",
                    raw, DEFAULT_CACHE_LIMIT_MB)
        return default
    return int(mb * 2**20)


def prune_cache(cache_dir: str | Path, max_bytes: int, keep: Path | None = None) -> list[Path]:
    """Remove the least recently used table files until ``cache_dir`` holds ``max_bytes``.

    Recency is a file's modification time, which a cache hit refreshes. ``keep``
    is never removed, even when it alone is over the bound. Files that vanish or
    cannot be removed meanwhile (another process pruning) are skipped.

    Returns
    -------
    list of Path
        The files removed, oldest first.
    """
    entries: list[tuple[float, int, Path]] = []
    for f in Path(cache_dir).glob("*.npz"):
        try:
            st = f.stat()
        except OSError:
            continue
        entries.append((st.st_mtime, st.st_size, f))
    total = sum(size for _, size, _ in entries)
    removed: list[Path] = []
    for _, size, f in sorted(entries, key=lambda e: (e[0], e[2].name)):
        if total <= max_bytes:
            break
        if keep is not None and f == keep:
            continue
        try:
            f.unlink()
        except OSError:
            continue
        total -= size
        removed.append(f)
    if removed:
        log.info("LUT cache %s: removed %d least recently used file(s) to stay under %.0f MB",
                 cache_dir, len(removed), max_bytes / 2**20)
    return removed


def build_rig_lut(rig: Rig, grid: VoxelGrid, footprint: Footprint | str = "cross",
                  cache_dir: str | Path | None = None, use_cache: bool = True) -> RigLUT:
    """The tables of every camera of ``rig``, from the disk cache when possible.

    Parameters
    ----------
    rig : Rig
    grid : VoxelGrid
    footprint : Footprint or str
    cache_dir : path, optional
        Where cache files live; :func:`default_cache_dir` when omitted.
    use_cache : bool
        False builds without reading or writing any cache file.
    """
    fp = Footprint.parse(footprint)
    key = lut_key(rig, grid, fp)
    path = Path(cache_dir if cache_dir is not None else default_cache_dir()) / f"{key}.npz"
    if use_cache and path.exists():
        try:
            cams = _load(path, rig, grid, fp)
            with contextlib.suppress(OSError):
                os.utime(path)  # a hit makes the file the most recently used
            return RigLUT(cams, grid, fp, key, 0.0, True)
        except Exception as exc:  # any unreadable cache file is rebuilt, never trusted
            log.warning("LUT cache %s unreadable (%s); rebuilding", path, exc)
    t0 = time.perf_counter()
    cams = [build_camera_lut(cam, grid, fp) for cam in rig.cameras]
    seconds = time.perf_counter() - t0
    if use_cache:
        try:
            _save(path, cams, rig, grid, fp)
        except OSError as exc:
            log.warning("LUT cache %s not written (%s)", path, exc)
        else:
            prune_cache(path.parent, cache_limit_bytes(), keep=path)
    return RigLUT(cams, grid, fp, key, seconds, False)


def save_rig_lut(lut: RigLUT, rig: Rig, cache_dir: str | Path | None = None) -> Path:
    """Write ``lut`` (built for ``rig``) to the cache folder; returns the file written."""
    path = Path(cache_dir if cache_dir is not None else default_cache_dir()) / f"{lut.key}.npz"
    _save(path, lut.cameras, rig, lut.grid, lut.footprint)
    prune_cache(path.parent, cache_limit_bytes(), keep=path)
    return path


def _meta(rig: Rig, grid: VoxelGrid, fp: Footprint) -> dict[str, object]:
    return {"version": LUT_VERSION, "cameras": rig.names,
            "sizes": [list(c.size) for c in rig.cameras], "grid": list(grid.shape),
            "n_voxels": grid.n_voxels, "footprint": fp.spec}


def _save(path: Path, cams: Sequence[CameraLUT], rig: Rig, grid: VoxelGrid,
          fp: Footprint) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, NDArray[np.generic]] = {
        "meta": np.frombuffer(json.dumps(_meta(rig, grid, fp)).encode(), dtype=np.uint8)}
    for i, c in enumerate(cams):
        arrays[f"indptr_{i}"] = c.indptr
        arrays[f"indices_{i}"] = c.indices
        arrays[f"in_view_{i}"] = c.in_view_bits
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)  # atomic: readers see the old file or the whole new one
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _load(path: Path, rig: Rig, grid: VoxelGrid, fp: Footprint) -> list[CameraLUT]:
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(bytes(data["meta"]).decode())
        if meta != json.loads(json.dumps(_meta(rig, grid, fp))):
            raise ValueError("metadata does not match the rig, grid and footprint")
        n = grid.n_voxels
        cams = []
        for i, cam in enumerate(rig.cameras):
            w, h = cam.size
            indptr = np.asarray(data[f"indptr_{i}"])
            indices = np.asarray(data[f"indices_{i}"])
            in_view_bits = np.asarray(data[f"in_view_{i}"])
            if (indptr.dtype != np.int64 or indptr.shape != (w * h + 1,) or indptr[0] != 0
                    or indptr[-1] != indices.size or indices.dtype != np.int32
                    or in_view_bits.dtype != np.uint8 or in_view_bits.shape != ((n + 7) // 8,)):
                raise ValueError(f"camera {cam.name}: table arrays malformed")
            if indices.size and (indices.min() < 0 or indices.max() >= n):
                raise ValueError(f"camera {cam.name}: voxel index out of range")
            if np.any(np.diff(indptr) < 0):
                raise ValueError(f"camera {cam.name}: row pointers not monotonic")
            cams.append(CameraLUT(cam.name, w, h, indptr, indices, in_view_bits, n))
    return cams
