"""Silhouette test of limb hypotheses: the posed mesh drawn into each camera against the hull's
projection.

Why (issue 4, ``turn`` and the CMU clips with 4 cameras): the objective and the hull proposals
compare the model with the hull in 3-D, and with 4 cameras the hull holds ghost volume, so a
forearm turned into the wrong plane lies in voxels as well as the true one does, and either
pose leaves some hull voxels unexplained (the true pose the ghost's, the wrong pose the true
forearm's). Ghost volume is no evidence in any single image, though: every pixel of every
silhouette is seen by the true body, so the true pose covers each silhouette, while the wrong
forearm, drawn over the torso in some camera, leaves the true forearm's pixels there
uncovered. The count of pixels where the drawn model and the silhouette disagree (summed over
the cameras) tells the two apart where the 3-D counts tie.

The silhouettes are the hull's projection (its surface voxels drawn as squares of a voxel's
face-on size), not the segmentation masks: the tracker receives hulls, the projection holds
no clutter outside the volume (the synthetic room's wall posters), and it is what ``track``
and the service both have. Images are drawn at a reduced scale (``max_width`` pixels wide).

Frames: world metres, Z up; pixel coordinates OpenCV's (pixel ``(x, y)`` centred on
``(x, y)``), at the view's scale.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.calibration import Camera
from workers.tracker import _silhouette_kernels
from workers.tracker.model import BodyModel

F64 = NDArray[np.float64]
BoolImage = NDArray[np.bool_]


def _image(out: Any, name: str) -> BoolImage:
    if not isinstance(out, np.ndarray) or out.dtype != np.bool_ or out.ndim != 2:
        raise ValueError(f"{name} must be a 2-D bool array, got "
                         f"{getattr(out, 'dtype', type(out))} of shape {np.shape(out)}")
    if not out.flags.c_contiguous or not out.flags.writeable:
        raise ValueError(f"{name} must be a writeable C-contiguous array")
    return out


def _pixels(pixels: Any, name: str = "pixels") -> F64:
    p = np.ascontiguousarray(pixels, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {p.shape}")
    return p


def _faces(faces: Any, n_pixels: int) -> NDArray[np.int64]:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integers of shape (F, 3), got {f.dtype} {f.shape}")
    f = np.ascontiguousarray(f, dtype=np.int64)
    if f.size and (f.min() < 0 or f.max() >= n_pixels):
        raise ValueError(f"faces index outside the {n_pixels} pixels")
    return f


def fill_triangles(pixels: Any, faces: Any, out: BoolImage,
                   one_sided: bool = False) -> BoolImage:
    """Draw triangles into ``out`` (in place): a pixel whose centre lies in one is set.

    Parameters
    ----------
    pixels : array_like, shape (V, 2)
        Image coordinates of the vertices (NaN: behind the camera; its triangles are
        skipped).
    faces : array_like of int, shape (F, 3)
        Vertex indices.
    out : ndarray of bool, shape (H, W)
        The image, C-contiguous; pixels already set stay set.
    one_sided : bool
        Draw only the triangles wound one way in the image (positive signed area): for
        a closed, consistently wound mesh the same silhouette, for half the work.

    Returns
    -------
    ndarray of bool, shape (H, W)
        ``out``.
    """
    p = _pixels(pixels)
    image = _image(out, "out")
    _silhouette_kernels.fill_triangles(p, _faces(faces, len(p)), image, bool(one_sided),
                                       whole_image(image.shape))
    return out


def whole_image(shape: tuple[int, ...]) -> NDArray[np.int64]:
    """The kernels' window (x_lo, x_hi, y_lo, y_hi, inclusive) of a whole (H, W) image."""
    return np.array([0, shape[1] - 1, 0, shape[0] - 1], dtype=np.int64)


def fill_squares(centres: Any, half_sizes: Any, out: BoolImage) -> BoolImage:
    """Draw axis-aligned squares into ``out`` (in place).

    Parameters
    ----------
    centres : array_like, shape (N, 2)
        Image coordinates (non-finite: skipped).
    half_sizes : array_like, shape (N,)
        Half edges, pixels, >= 0.
    out : ndarray of bool, shape (H, W)

    Returns
    -------
    ndarray of bool, shape (H, W)
        ``out``.
    """
    c = _pixels(centres, "centres")
    r = np.ascontiguousarray(half_sizes, dtype=np.float64)
    if r.shape != (len(c),):
        raise ValueError(f"half_sizes must have shape ({len(c)},), got {r.shape}")
    if np.any(r < 0):
        raise ValueError("half_sizes must be >= 0 pixels")
    _silhouette_kernels.fill_squares(c, r, _image(out, "out"))
    return out


@dataclass(frozen=True)
class SilhouetteView:
    """One camera's silhouette at a reduced scale.

    Attributes
    ----------
    camera : Camera
    scale : float
        Silhouette pixels per image pixel (<= 1).
    mask : ndarray of bool, shape (H, W)
        At the scale.
    """

    camera: Camera
    scale: float
    mask: BoolImage
    _arrays: tuple[F64, F64, F64, F64] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        c = self.camera
        object.__setattr__(self, "_arrays", tuple(
            np.ascontiguousarray(a, dtype=np.float64)
            for a in (c.R, c.translation, c.matrix, c.dist8)))

    def project(self, points_world: Any) -> tuple[F64, F64]:
        """Image coordinates (N, 2) at the view's scale, and camera depths (N,), metres.

        ``Camera.project`` (distortion included) in a numba kernel; NaN coordinates
        behind the camera. Pixel centres stay centres: image pixel 0 spans [-0.5, 0.5),
        and so does silhouette pixel 0.
        """
        points = np.ascontiguousarray(points_world, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points_world must have shape (N, 3), got {points.shape}")
        pixels = np.empty((len(points), 2))
        depth = np.empty(len(points))
        _silhouette_kernels.project_points(points, *self._arrays, float(self.scale), pixels,
                                           depth)
        return pixels, depth

    def pixels(self, points_world: Any) -> F64:
        """Image coordinates (N, 2) at the view's scale of world points (N, 3), metres."""
        return self.project(points_world)[0]

    def window(self, centre: Any, radius: float) -> NDArray[np.int64]:
        """The pixel box (x_lo, x_hi, y_lo, y_hi, inclusive) holding a sphere's image.

        Conservative: the sphere's centre projected with the radius seen at its nearest
        depth (times 1.5 for the distortion and the obliquity off the optical axis); the
        whole image when the sphere reaches the camera.
        """
        (pixel,), (depth,) = self.project(np.reshape(centre, (1, 3)))
        full = whole_image(self.mask.shape)
        near = depth - radius
        if not near > 0.05 or not np.all(np.isfinite(pixel)):
            return full
        r = 1.5 * radius * float(self.camera.matrix[0, 0]) * self.scale / near + 1.0
        box = np.array([math.floor(pixel[0] - r), math.ceil(pixel[0] + r),
                        math.floor(pixel[1] - r), math.ceil(pixel[1] + r)], dtype=np.int64)
        box[0::2] = np.maximum(box[0::2], full[0::2])
        box[1::2] = np.minimum(box[1::2], full[1::2])
        return box


def view_shape(camera: Camera, max_width: int) -> tuple[float, tuple[int, int]]:
    """The scale (<= 1) and (height, width) of a camera's silhouette at most ``max_width`` wide."""
    if max_width < 1:
        raise ValueError(f"max_width must be a positive number of pixels, got {max_width}")
    width, height = camera.size
    scale = min(1.0, max_width / width)
    return scale, (max(1, round(height * scale)), max(1, round(width * scale)))


def spread_cameras(cameras: Sequence[Camera], count: int) -> list[Camera]:
    """At most ``count`` of the cameras, looking from directions as different as possible.

    Greedy farthest-point selection on the optical axes (the third row of ``R``): the
    first camera, then each time the one whose smallest angle to those chosen is largest.
    Deterministic; keeps the cameras' order.

    Parameters
    ----------
    cameras : sequence of Camera
    count : int
        >= 1.

    Returns
    -------
    list of Camera
    """
    if count < 1:
        raise ValueError(f"count must be a positive number of cameras, got {count}")
    if len(cameras) <= count:
        return list(cameras)
    axes = np.array([c.R[2] for c in cameras])
    chosen = [0]
    closest = axes @ axes[0]            # cosine to the nearest chosen axis
    while len(chosen) < count:
        k = int(np.argmin(np.where(np.isin(np.arange(len(cameras)), chosen), np.inf, closest)))
        chosen.append(k)
        closest = np.maximum(closest, axes @ axes[k])
    return [cameras[k] for k in sorted(chosen)]


def hull_silhouettes(cameras: Sequence[Camera], voxels: Any, voxel_size: float,
                     max_width: int = 160) -> tuple[SilhouetteView, ...]:
    """The hull's projection into each camera: its surface voxels as squares.

    A voxel is drawn as a square as wide as its cube seen face-on at its depth (half edge
    ``0.5 * voxel_size * f / z`` image pixels, times the scale), so a closed shell of surface
    voxels projects without holes and covers what the solid hull covers.

    Parameters
    ----------
    cameras : sequence of Camera
        The cameras that made the hull (a camera that did not carve it has no silhouette
        of it).
    voxels : array_like, shape (M, 3)
        Surface voxel centres, world metres.
    voxel_size : float
        Voxel edge, metres.
    max_width : int
        Width in pixels of the largest silhouette image.

    Returns
    -------
    tuple of SilhouetteView
        In the order of ``cameras``.
    """
    if not np.isfinite(voxel_size) or voxel_size <= 0:
        raise ValueError(f"voxel_size must be a positive number of metres, got {voxel_size}")
    v = np.asarray(voxels, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
        raise ValueError(f"voxels must be finite points of shape (M, 3), got {v.shape}")
    views = []
    for camera in cameras:
        scale, shape = view_shape(camera, max_width)
        mask = np.zeros(shape, dtype=bool)
        view = SilhouetteView(camera, scale, mask)
        if len(v):
            pixels, depth = view.project(v)
            with np.errstate(divide="ignore", invalid="ignore"):
                half = np.where(depth > 0, 0.5 * voxel_size * camera.matrix[0, 0] / depth,
                                np.nan) * scale
            _silhouette_kernels.fill_squares(pixels, half, mask)
        views.append(view)
    return tuple(views)


def vertices_moved_by(model: BodyModel, params: Any, free: Any,
                      step: float = 0.25) -> NDArray[np.bool_]:
    """Which mesh vertices move when the parameters ``free`` change.

    Each free parameter is turned by ``step`` (radians or metres) on its own; a vertex that
    moves by more than a micrometre under any of them depends on them.

    Parameters
    ----------
    model : BodyModel
    params : array_like, shape (24,)
    free : array_like of bool, shape (24,)

    Returns
    -------
    ndarray of bool, shape (V,)
    """
    p = np.array(params, dtype=np.float64)
    mask = np.asarray(free, dtype=bool)
    if p.shape != (24,) or mask.shape != (24,):
        raise ValueError(f"params and free must have shape (24,), got {p.shape}, {mask.shape}")
    rest = model.skin(p)
    moved = np.zeros(len(rest), dtype=bool)
    for k in np.flatnonzero(mask):
        q = p.copy()
        q[k] += step
        moved |= np.linalg.norm(model.skin(q) - rest, axis=1) > 1e-6
    return moved


@dataclass(frozen=True)
class FaceSplit:
    """A mesh's faces split by whether they touch a set of moving vertices.

    Attributes
    ----------
    vertex_ids : ndarray of int64, shape (K,)
        The vertices of the moving faces (sorted).
    moving_faces : ndarray of int64, shape (F1, 3)
        The faces touching a moving vertex, as indices into ``vertex_ids``.
    fixed_faces : ndarray of int64, shape (F2, 3)
        The others, as mesh vertex indices.
    """

    vertex_ids: NDArray[np.int64]
    moving_faces: NDArray[np.int64]
    fixed_faces: NDArray[np.int64]

    @classmethod
    def of(cls, model: BodyModel, moving: Any) -> FaceSplit:
        """The split of ``model``'s faces by ``moving`` (V,) bool (:func:`vertices_moved_by`)."""
        flags = np.asarray(moving, dtype=bool)
        if flags.shape != (len(model.rest_vertices),):
            raise ValueError(f"moving must have one flag per vertex "
                             f"({len(model.rest_vertices)}), got {flags.shape}")
        faces = np.asarray(model.faces, dtype=np.int64)
        touched = flags[faces].any(axis=1)
        vertex_ids = np.unique(faces[touched])
        return cls(vertex_ids,
                   np.ascontiguousarray(np.searchsorted(vertex_ids, faces[touched])),
                   np.ascontiguousarray(faces[~touched]))


class PartSilhouette:
    """Scores poses that differ only in some vertices (one limb's) against the silhouettes.

    The faces that touch none of the moving vertices are drawn once, at ``params``; each
    scored pose draws the others over them. Every face is drawn one-sided: the mesh is
    closed and consistently wound, so the faces of one winding, fixed and moving alike,
    cover its silhouette. With ``reach`` only the pixels of the sphere the moving vertices
    stay in are drawn and counted (the rest is the same for every scored pose).

    Parameters
    ----------
    views : sequence of SilhouetteView
    model : BodyModel
        The surface drawn (the tracker's fitted surface).
    params : array_like, shape (24,)
        The pose the fixed faces are drawn at.
    split : FaceSplit
        The model's faces split by the vertices the scored poses move
        (``FaceSplit.of(model, vertices_moved_by(model, params, free))``).
    reach : tuple of (array_like, float), optional
        A sphere (centre (3,) world metres, radius metres) every moving vertex stays in
        for every scored pose (a limb's root joint and its length): the counts are then
        over the pixels it covers.
    """

    def __init__(self, views: Sequence[SilhouetteView], model: BodyModel, params: Any,
                 split: FaceSplit, reach: tuple[Any, float] | None = None) -> None:
        self.views = tuple(views)
        self.model = model
        self.split = split
        posed = model.skin(np.asarray(params, dtype=np.float64))
        self._windows = [whole_image(view.mask.shape) if reach is None
                         else view.window(reach[0], float(reach[1])) for view in self.views]
        self._base = []
        self._base_mismatch = 0
        for view, window in zip(self.views, self._windows, strict=True):
            image = np.zeros_like(view.mask)
            _silhouette_kernels.fill_triangles(view.pixels(posed), split.fixed_faces, image,
                                               True, window)
            self._base.append(image)
            self._base_mismatch += int(_silhouette_kernels.count_mismatch(image, view.mask,
                                                                          window))
        self._visited = [np.zeros_like(view.mask) for view in self.views]
        self._stack = np.empty(max(view.mask.size for view in self.views), dtype=np.int64)
        self._scores: dict[bytes, int] = {}

    def mismatch(self, params: Any) -> int:
        """Pixels, summed over the views (and windows), where the drawn model and the
        silhouette differ.

        Only the moving faces are drawn: the fixed faces' mismatch was counted once, and
        the moving ones change it pixel by pixel where they cover what those leave open.
        A pose scored before is answered from memory.
        """
        p = np.asarray(params, dtype=np.float64)
        key = p.tobytes()
        score = self._scores.get(key)
        if score is None:
            score = self._scores[key] = self._mismatch(p)
        return score

    def _mismatch(self, params: F64) -> int:
        points = self.model.skin(params, self.split.vertex_ids)
        return self._base_mismatch + sum(
            int(_silhouette_kernels.mismatch_change(base, view.pixels(points),
                                                    self.split.moving_faces, view.mask,
                                                    visited, self._stack, True, window))
            for view, base, visited, window in zip(self.views, self._base, self._visited,
                                                   self._windows, strict=True))


__all__ = ["FaceSplit", "PartSilhouette", "SilhouetteView", "fill_squares", "fill_triangles",
           "hull_silhouettes", "spread_cameras", "vertices_moved_by", "view_shape",
           "whole_image"]
