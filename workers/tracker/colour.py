"""Colour models of the body (paper section 4.4): Gaussian in YUV per vertex cluster.

At initialisation every candidate model vertex takes the colour (YUV) of its
closest textured surface voxel; the vertex colours are clustered by k-means
in YUV (k-means++ seeding from a seeded generator), and each cluster gets a
Gaussian: the mean and covariance of its members' colours, the covariance
floored so that a uniformly coloured garment still tolerates shading
(``min_sigma`` per channel, a larger floor on Y because brightness varies
most with the lighting and the surface normal). Vertices that matched no
voxel take the commonest cluster of their body part.

During tracking a voxel is a candidate for a vertex when its colour's squared
Mahalanobis distance under the vertex's cluster is below ``threshold``
(default: the chi-square 99.9 % quantile for 3 degrees of freedom, 16.3);
the selection is the ``compatible`` (M, C) table of
:meth:`workers.tracker.nearest.VoxelGrid.nearest`. After each frame the
means are updated (eq. 7) as ``mu <- (1 - alpha) mu + alpha c`` with ``c``
the mean colour of the voxels matched by the cluster's samples at the last
iteration (one update per cluster and frame: the clusters, not the vertices,
carry the models, as the paper does), optionally from the inliers only
(``update_threshold``), and each mean stays within ``max_drift`` (squared
Mahalanobis distance) of its initial value. The covariances are not updated.

Colours: BGR uint8 in (as OpenCV and the texturer give them); YUV in grey
levels (BT.601: Y in 0..255, U and V centred on 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from workers.tracker import _colour_kernels
from workers.tracker.mesh import PARTS
from workers.tracker.model import BodyModel
from workers.tracker.nearest import VoxelGrid
from workers.tracker.objective import ColourSelection

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: BT.601 luma weights of (B, G, R).
_LUMA = np.array([0.114, 0.587, 0.299])
#: BT.601 YUV from (B, G, R): Y, U = 0.492 (B - Y), V = 0.877 (R - Y).
_BGR_TO_YUV = np.array([
    _LUMA,
    0.492 * (np.array([1.0, 0.0, 0.0]) - _LUMA),
    0.877 * (np.array([0.0, 0.0, 1.0]) - _LUMA),
])


def _colour_rows(colours: Any, dtype: Any = None) -> NDArray[Any]:
    """``colours`` as an (N, 3) array (of ``dtype`` if given); ValueError otherwise."""
    c = np.asarray(colours, dtype=dtype)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"colours must have shape (N, 3), got {c.shape}")
    return c


def bgr_to_yuv(colours: Any) -> F64:
    """YUV (N, 3) grey levels of BGR colours (N, 3) (0..255)."""
    return np.asarray(_colour_rows(colours, np.float64) @ _BGR_TO_YUV.T)


def kmeans(points: F64, k: int, rng: np.random.Generator,
           iterations: int = 30) -> tuple[F64, I64]:
    """Lloyd's k-means with k-means++ seeding: centres (k, D) and labels (N,)."""
    n = len(points)
    if n == 0:
        raise ValueError("kmeans needs at least one point")
    k = min(k, n)
    centres = np.empty((k, points.shape[1]))
    centres[0] = points[rng.integers(n)]
    d2 = ((points - centres[0]) ** 2).sum(axis=1)
    for i in range(1, k):
        total = d2.sum()
        j = int(rng.choice(n, p=d2 / total)) if total > 0 else int(rng.integers(n))
        centres[i] = points[j]
        d2 = np.minimum(d2, ((points - centres[i]) ** 2).sum(axis=1))
    labels = np.zeros(n, dtype=np.int64)
    for _ in range(iterations):
        dist = ((points[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)
        new = dist.argmin(axis=1)
        for c in range(k):
            members = points[new == c]
            if len(members):
                centres[c] = members.mean(axis=0)
        if np.array_equal(new, labels):
            break
        labels = new
    return centres, labels


@dataclass(frozen=True)
class ColourSettings:
    """Colour-model settings.

    Attributes
    ----------
    clusters : int
        k of the k-means.
    alpha : float
        Learning rate of the mean (eq. 7), 0..1.
    threshold : float
        Squared Mahalanobis distance below which a voxel is compatible.
    min_sigma : tuple of 3 floats
        Floors of the per-channel standard deviations (Y, U, V), grey levels.
    update_threshold : float
        Only matched colours whose squared Mahalanobis distance to their cluster is
        below this enter the mean's update (the inliers); ``inf`` = every match
        (each is already below ``threshold``).
    max_drift : float
        Bound on the squared Mahalanobis distance (under the cluster's covariance)
        of an updated mean from its initial mean; an update that would go further
        is pulled back along the line to the bound. ``inf`` = unbounded (the
        paper's eq. 7). Default 0.25 (half a standard deviation): unbounded, the
        means drifted on ``turn`` (4 cameras, seeds 0-7: 33.5 mm mean limb-joint
        error unbounded, 30.4 with 0.25; docs/tracker.md).
    """

    clusters: int = 6
    alpha: float = 0.1
    threshold: float = 16.27
    min_sigma: tuple[float, float, float] = (30.0, 8.0, 8.0)
    update_threshold: float = float("inf")
    max_drift: float = 0.25

    def __post_init__(self) -> None:
        if self.clusters < 1:
            raise ValueError("clusters must be at least 1")
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must lie in [0, 1], got {self.alpha}")
        if not self.threshold > 0.0:
            raise ValueError("threshold must be positive")
        if not self.update_threshold > 0.0:
            raise ValueError("update_threshold must be positive")
        if not self.max_drift >= 0.0:
            raise ValueError("max_drift must be non-negative")


class ColourModel:
    """Per-cluster Gaussian colour models of the body's vertices.

    Parameters
    ----------
    vertex_class : ndarray of int64, shape (V,)
        Cluster of every model vertex.
    means : ndarray, shape (C, 3)
        YUV means.
    covariances : ndarray, shape (C, 3, 3)
    settings : ColourSettings
    """

    def __init__(self, vertex_class: I64, means: F64, covariances: F64,
                 settings: ColourSettings) -> None:
        self.vertex_class = np.ascontiguousarray(vertex_class, dtype=np.int64)
        self.means = np.array(means, dtype=np.float64)
        self.covariances = np.array(covariances, dtype=np.float64)
        self.settings = settings
        self._inverse = np.linalg.inv(self.covariances)
        self.initial_means = self.means.copy()

    @property
    def n_clusters(self) -> int:
        """Number of colour clusters."""
        return len(self.means)

    @classmethod
    def from_initialisation(cls, model: BodyModel, params: Any, voxels: Any, voxel_colours: Any,
                            rng: np.random.Generator, settings: ColourSettings | None = None,
                            max_distance: float = 0.05) -> ColourModel:
        """Clusters and Gaussians from the colours seen at the initial pose.

        Parameters
        ----------
        model : BodyModel
        params : ndarray, shape (24,)
            The fitted initial pose.
        voxels : ndarray, shape (M, 3)
            Surface voxels of that frame, world metres.
        voxel_colours : ndarray of uint8, shape (M, 3)
            Their BGR colours.
        rng : numpy.random.Generator
            Seeds the k-means.
        """
        s = settings or ColourSettings()
        colours = np.asarray(voxel_colours)
        vox = np.asarray(voxels)
        if colours.shape != (len(vox), 3):
            raise ValueError(f"voxel_colours must have shape ({len(vox)}, 3), "
                             f"got {colours.shape}")
        ids = np.flatnonzero(model.surface_mask).astype(np.int64)
        points = model.skin(params, ids)
        index, _ = VoxelGrid(vox, 0.04).nearest(points, max_distance=max_distance)
        ok = index >= 0
        if np.count_nonzero(ok) < s.clusters:
            raise ValueError("too few model vertices near the hull to learn colours")
        yuv = bgr_to_yuv(colours[index[ok]])
        centres, labels = kmeans(yuv, s.clusters, rng)
        k = len(centres)
        vertex_class = np.full(model.n_vertices, -1, dtype=np.int64)
        vertex_class[ids[ok]] = labels
        part = model.part_of_vertex
        for i in range(len(PARTS)):
            in_part = part == i
            known = vertex_class[in_part]
            known = known[known >= 0]
            fill = int(np.bincount(known, minlength=k).argmax()) if known.size else 0
            vertex_class[in_part & (vertex_class < 0)] = fill
        floor = np.diag(np.square(np.asarray(s.min_sigma, dtype=np.float64)))
        covs = np.empty((k, 3, 3))
        for c in range(k):
            members = yuv[labels == c]
            cov = np.cov(members.T) if len(members) > 3 else np.zeros((3, 3))
            covs[c] = cov + floor
        return cls(vertex_class, centres, covs, s)

    def mahalanobis2(self, voxel_colours: Any) -> F64:
        """Squared Mahalanobis distances (M, C) of BGR colours (M, 3) to every cluster."""
        yuv = bgr_to_yuv(voxel_colours)
        out = np.empty((yuv.shape[0], self.means.shape[0]))
        # One (M, 3) @ (3, 3) product per cluster: ~5x faster than a three-operand einsum,
        # which numpy evaluates with a naive loop (0.6 vs 3.3 ms for 6000 voxels, 6 clusters).
        for c in range(self.means.shape[0]):
            diff = yuv - self.means[c]
            out[:, c] = np.einsum("mi,mi->m", diff @ self._inverse[c], diff)
        return out

    def selection(self, voxel_colours: Any) -> ColourSelection:
        """Which voxels (M, 3 BGR, 0..255) each cluster may match: squared Mahalanobis
        distance (:meth:`mahalanobis2`) below ``threshold``, in one kernel pass."""
        bgr = _colour_rows(voxel_colours)
        if bgr.dtype != np.uint8:
            bgr = bgr.astype(np.float64)
        compatible = np.empty((len(bgr), self.means.shape[0]), dtype=np.bool_)
        _colour_kernels.compatible(np.ascontiguousarray(bgr), _BGR_TO_YUV, self.means,
                                   self._inverse, float(self.settings.threshold), compatible)
        return ColourSelection(self.vertex_class, compatible)

    def update(self, vertex_ids: Any, matched_colours: Any) -> None:
        """Eq. (7) for each cluster with the mean BGR colour its samples matched.

        Parameters
        ----------
        vertex_ids : ndarray of int, shape (N,)
            Model vertices of the matched samples.
        matched_colours : ndarray of uint8, shape (N, 3)
            BGR colours of the voxels they matched.

        Notes
        -----
        Only inliers (squared Mahalanobis distance to the cluster's current model
        below ``update_threshold``) are averaged, and the new mean is kept within
        ``max_drift`` (squared Mahalanobis) of the initial mean: the matched colours
        are the compatible ones closest in space, so their mean is biased towards
        whatever the neighbouring garments look like, and without a bound the means
        random-walk over the frames.
        """
        ids = np.asarray(vertex_ids, dtype=np.int64)
        if ids.size == 0:
            return
        yuv = bgr_to_yuv(matched_colours)
        if len(yuv) != len(ids):
            raise ValueError(f"matched_colours must have shape ({len(ids)}, 3), "
                             f"got {np.shape(matched_colours)}")
        classes = self.vertex_class[ids]
        s = self.settings
        for c in np.unique(classes):
            members = yuv[classes == c]
            if np.isfinite(s.update_threshold):
                diff = members - self.means[c]
                # Not a three-operand einsum: numpy runs that as a naive loop.
                d2 = np.einsum("mi,mi->m", diff @ self._inverse[c], diff)
                members = members[d2 < s.update_threshold]
                if not len(members):
                    continue
            mu = (1.0 - s.alpha) * self.means[c] + s.alpha * members.mean(axis=0)
            if np.isfinite(s.max_drift):
                step = mu - self.initial_means[c]
                d2 = float(step @ self._inverse[c] @ step)
                if d2 > s.max_drift:
                    mu = self.initial_means[c] + step * np.sqrt(s.max_drift / d2)
            self.means[c] = mu


__all__ = ["ColourModel", "ColourSettings", "bgr_to_yuv", "kmeans"]
