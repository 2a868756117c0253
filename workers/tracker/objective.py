"""The tracking objective (paper section 4.2, eq. 1) and its gradient.

For sampled tracking vertices ``t_n(p)`` of the body model at parameters
``p`` and their closest (colour-compatible) surface voxels ``v_n``, ::

    F(p) = sum_n ||t_n(p) - v_n||

and its gradient are what the optimisers use (the paper's sum: the per-part
quotas keep the number of samples that move each parameter about constant,
so the step sizes of one kind carry over between stages). The *cost*
reported per frame is the mean distance ``F / N`` in metres, comparable
between sample sizes.

With ``u_n = (t_n - v_n) / ||t_n - v_n||`` and the model's Jacobian ``J_n``
(3, 24), the gradient is ``g = sum_n u_n^T J_n``: the closest voxel is
held fixed while differentiating (it changes only on a set of measure zero).
The per-sample rows ``j_n = J_n^T u_n`` are kept for the Gauss-Newton
curvature (SMD with lambda > 0, see :mod:`workers.tracker.smd`) and for
Levenberg-Marquardt (:mod:`workers.tracker.lm`).

Samples whose closest candidate voxel is farther than ``max_distance`` (the
data is missing there, e.g. a limb carved away in one camera) are *unmatched*:
they add ``max_distance`` to the cost and nothing to the gradient, so missing
data neither drags the model nor hides in the cost; the fraction matched is
the sample's *coverage*, one of the lost-track tests.

Offset surface
--------------
A surface voxel's centre lies about half a voxel outside the body it was
carved around (the visual hull contains the body, and a voxel is occupied when
its footprint touches every silhouette). Fitting the model's own surface to
those centres therefore pulls thin parts outwards and lets the whole body slide
along its poorly constrained directions. :func:`offset_model` returns the model
whose every vertex is pushed ``distance`` outwards along its build-pose normal
*before* the skinning (the normal is carried by each influencing segment like
the vertex itself), so the offset surface is the one compared with the voxel
centres while the skeleton, the vertex ids and the joints stay those of the
model. Its Jacobian is the skinning Jacobian of the displaced vertices, exact.

Inside weight
-------------
The visual hull contains the body, so a model vertex outside the hull's
surface is surely misplaced, while one inside it may just lie under ghost
volume (the hull's overestimated top, arms bridged to the torso with few
cameras). With ``inside_weight`` < 1 the gradient weighs the samples whose
closest voxel lies outward of them (``(v_n - t_n) . n_n > 0``, ``n_n`` the
vertex's posed normal) by that factor (the sign held fixed like the match);
the reported cost stays the plain mean distance.

Frames and units: world metres (Z up); parameters in metres and radians.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.skeleton import N_PARAMS
from workers.tracker import _objective_kernels
from workers.tracker.mesh import vertex_normals
from workers.tracker.model import BodyModel
from workers.tracker.nearest import VoxelGrid

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: Distances below this (metres) give no direction; such samples add no gradient.
_TINY_DISTANCE = 1e-9

_NO_CLASSES = np.zeros(1, dtype=np.int64)
_NO_COMPATIBLE = np.zeros((1, 1), dtype=np.bool_)


@dataclass(frozen=True)
class Evaluation:
    """The objective at one parameter vector for one sample of tracking vertices.

    Attributes
    ----------
    cost : float
        Mean distance (metres) over the samples, unmatched ones counted as
        ``max_distance``.
    gradient : ndarray, shape (24,)
        dF/dp of the sum F (metres of distance per metre or radian).
    rows : ndarray, shape (N, 24)
        Per-sample derivative ``j_n = J_n^T u_n`` of ``||t_n - v_n||``; zero
        rows for unmatched samples.
    distances : ndarray, shape (N,)
        ``||t_n - v_n||`` in metres, ``inf`` where unmatched.
    voxel_index : ndarray of int64, shape (N,)
        Index of the matched voxel, -1 where unmatched.
    vertex_ids : ndarray of int64, shape (N,)
        The sampled model vertices.
    points : ndarray, shape (N, 3)
        The posed tracking vertices, world metres.
    """

    cost: float
    gradient: F64
    rows: F64
    distances: F64
    voxel_index: I64
    vertex_ids: I64
    points: F64

    @property
    def coverage(self) -> float:
        """Fraction of the samples that found a voxel within ``max_distance``."""
        n = len(self.voxel_index)
        return float(np.count_nonzero(self.voxel_index >= 0)) / n if n else 0.0

    @property
    def matched(self) -> NDArray[np.bool_]:
        """(N,) whether each sample found a voxel."""
        return self.voxel_index >= 0


@dataclass(frozen=True)
class ColourSelection:
    """Which voxels each colour class may match (section 4.4).

    Attributes
    ----------
    vertex_class : ndarray of int64, shape (V,)
        Colour cluster of every model vertex.
    compatible : ndarray of bool, shape (M, C)
        Whether voxel m's colour is probable under cluster c.
    """

    vertex_class: I64
    compatible: NDArray[np.bool_]


class Objective:
    """Eq. (1) for one frame: the body model against the frame's surface voxels.

    Parameters
    ----------
    model : BodyModel
    voxels : ndarray, shape (M, 3)
        Surface voxel centres of the frame, world metres.
    voxel_size : float
        Voxel edge in metres (sets the hash cell to two voxels).
    max_distance : float
        Samples farther than this (metres) from every candidate voxel are unmatched.
    colour : ColourSelection, optional
        Restrict each vertex's candidates to voxels of a compatible colour.
    grid : VoxelGrid, optional
        A prebuilt hash over ``voxels`` (to share it between objectives).
    inside_weight : float
        Gradient weight of samples lying inside the hull surface (module docstring).
    normals : ndarray, shape (V, 2, 3), optional
        The vertices' build-pose normals in their segments' frames
        (:func:`local_normals`); computed when ``inside_weight`` < 1 and not given.
    """

    def __init__(self, model: BodyModel, voxels: Any, voxel_size: float,
                 max_distance: float = 0.15, colour: ColourSelection | None = None,
                 grid: VoxelGrid | None = None, inside_weight: float = 1.0,
                 normals: F64 | None = None) -> None:
        if not (math.isfinite(voxel_size) and voxel_size > 0.0):
            raise ValueError(f"voxel_size must be a positive number of metres, got {voxel_size}")
        if not (max_distance > 0.0):
            raise ValueError(f"max_distance must be positive, got {max_distance}")
        self.model = model
        # A reconstruction's voxel centres sit on the lattice of its edge: the grid's lattice
        # table answers the queries (the shells when they do not, same answers).
        self.grid = grid if grid is not None else VoxelGrid(
            voxels, cell_size=2.0 * voxel_size, lattice=voxel_size)
        self.voxel_size = float(voxel_size)
        self.max_distance = float(max_distance)
        if colour is not None:
            if colour.compatible.shape[0] != self.grid.n_voxels:
                raise ValueError(f"colour.compatible has {colour.compatible.shape[0]} rows, "
                                 f"the frame has {self.grid.n_voxels} voxels")
            if colour.vertex_class.shape != (model.n_vertices,):
                raise ValueError(f"colour.vertex_class must have shape ({model.n_vertices},)")
        self.colour = colour
        if colour is not None:
            self._vertex_class = np.ascontiguousarray(colour.vertex_class, dtype=np.int64)
            self._compatible = np.ascontiguousarray(colour.compatible, dtype=np.bool_)
        if not 0.0 <= inside_weight <= 1.0:
            raise ValueError(f"inside_weight must lie in [0, 1], got {inside_weight}")
        self.inside_weight = float(inside_weight)
        self._normals = None
        if inside_weight < 1.0:
            self._normals = local_normals(model) if normals is None else normals
            if self._normals.shape != (model.n_vertices, *model.skin_segments.shape[1:], 3):
                raise ValueError(f"normals must have shape ({model.n_vertices}, "
                                 f"{model.skin_segments.shape[1]}, 3), got {self._normals.shape}")

    @property
    def voxels(self) -> F64:
        """The frame's surface voxels (M, 3), world metres."""
        return self.grid.voxels

    def match(self, points: F64, vertex_ids: I64) -> tuple[I64, F64]:
        """Closest candidate voxel (index, distance) of each posed vertex."""
        if self.colour is None:
            return self.grid.nearest(points, max_distance=self.max_distance)
        return self.grid.nearest(points, classes=self.colour.vertex_class[vertex_ids],
                                 compatible=self.colour.compatible,
                                 max_distance=self.max_distance)

    def cost(self, params: Any, vertex_ids: Any) -> float:
        """Mean distance (metres) of the tracking vertices to their closest voxels (the cost)."""
        ids = np.asarray(vertex_ids, dtype=np.int64)
        points = self.model.skin(params, ids)
        index, dist = self.match(points, ids)
        return _mean_cost(dist, index, self.max_distance)

    def evaluate(self, params: Any, vertex_ids: Any) -> Evaluation:
        """Cost, gradient and per-sample rows at ``params`` (24,) for ``vertex_ids`` (N,)."""
        raw = np.asarray(vertex_ids)
        if raw.ndim != 1 or (raw.size and raw.dtype.kind not in "iu"):
            raise ValueError(f"vertex_ids must be a 1-D array of integers, got "
                             f"{raw.dtype} {raw.shape}")
        ids = np.ascontiguousarray(raw, dtype=np.int64)
        if ids.size == 0:
            raise ValueError("vertex_ids must not be empty")
        if self._normals is None:
            return self._evaluate_fused(params, ids)
        points, jac = self.model.skin_with_jacobian(params, ids)
        index, dist = self.match(points, ids)
        rows = np.empty((len(ids), jac.shape[2]))
        gradient = np.empty(jac.shape[2])
        weights = self._weights(params, ids, points, index)
        cost = _objective_kernels.distance_rows(points, jac, self.grid.voxels, index, dist,
                                                self.max_distance, _TINY_DISTANCE, weights,
                                                rows, gradient)
        return Evaluation(float(cost), gradient, rows, dist, index, ids, points)

    def _evaluate_fused(self, params: Any, ids: I64) -> Evaluation:
        # The optimisers' hot path: one kernel call instead of four, the same numbers
        # as skin_with_jacobian + match + distance_rows (tests/test_tracker.py).
        p = np.ascontiguousarray(params, dtype=np.float64)
        if p.shape != (N_PARAMS,):
            raise ValueError(f"params must have shape ({N_PARAMS},), got {p.shape}")
        n = len(ids)
        points = np.empty((n, 3))
        jac = np.empty((n, 3, N_PARAMS))
        index = np.empty(n, dtype=np.int64)
        dist = np.empty(n)
        rows = np.empty((n, N_PARAMS))
        gradient = np.empty(N_PARAMS)
        args: tuple[Any, ...] = (p, ids, *self.kernel_arguments(), np.ones(n), points, jac,
                                 index, dist, rows, gradient)
        status, cost = _objective_kernels.evaluate_sample(*args)
        self.raise_for_status(status, ids)
        return Evaluation(float(cost), gradient, rows, dist, index, ids, points)

    @property
    def fused(self) -> bool:
        """Whether :meth:`evaluate` runs as one kernel (``inside_weight`` 1), so that
        :meth:`kernel_arguments` describe it."""
        return self._normals is None

    def kernel_arguments(self) -> tuple[Any, ...]:
        """The model's and the grid's arrays in the order of
        :func:`workers.tracker._objective_kernels.evaluate_sample` (after the
        parameters and vertex ids), for kernels that evaluate this objective."""
        mode, vertex_class, compatible = 0, _NO_CLASSES, _NO_COMPATIBLE
        if self.colour is not None:
            mode, vertex_class, compatible = 2, self._vertex_class, self._compatible
        return (*self.model.skinning_arrays(), *self.grid.search_arrays(), mode, vertex_class,
                compatible, self.max_distance, _TINY_DISTANCE)

    def raise_for_status(self, status: int, ids: I64) -> None:
        """The ValueError for a non-zero status of an evaluation kernel."""
        if status == 1:
            raise ValueError("params must be finite (metres and radians)")
        if status == 2:
            raise ValueError(f"vertex_ids must lie in [0, {self.model.n_vertices}), got "
                             f"{int(ids.min())}..{int(ids.max())}")
        if status == 3:
            raise ValueError("every sampled vertex needs a colour class in [0, "
                             f"{self._compatible.shape[1]})")

    def _weights(self, params: Any, ids: I64, points: F64, index: I64) -> F64:
        weights = np.ones(len(ids))
        if self._normals is not None:
            weights[self._inside(params, ids, points, index, self._normals)] = self.inside_weight
        return weights

    def _inside(self, params: Any, ids: I64, points: F64, index: I64,
                normals: F64) -> NDArray[np.bool_]:
        rotations = self.model.segment_transforms(params)[:, :, :3]
        segs = self.model.skin_segments[ids]                                # (N, K)
        posed = np.einsum("nk,nkij,nkj->ni", self.model.skin_weights[ids], rotations[segs],
                          normals[ids])
        matched = index >= 0
        outward = self.grid.voxels[np.where(matched, index, 0)] - points
        return matched & (np.einsum("ni,ni->n", outward, posed) > 0.0)

    def inside(self, params: Any, vertex_ids: Any) -> NDArray[np.bool_]:
        """(N,) whether each tracking vertex's closest voxel lies outward of it (matched only)."""
        ids = np.ascontiguousarray(vertex_ids, dtype=np.int64)
        points = self.model.skin(params, ids)
        index, _ = self.match(points, ids)
        normals = self._normals if self._normals is not None else local_normals(self.model)
        return self._inside(params, ids, points, index, normals)


def local_normals(model: BodyModel) -> F64:
    """Build-pose unit vertex normals in each influencing segment's frame (V, K, 3).

    Posed like the vertices: ``n_i(p) = sum_k w_k R_k(p) m_ik`` (unit up to the blend).
    """
    mesh = model.mesh
    normals = vertex_normals(mesh.vertices, mesh.faces)                    # (V, 3), build pose
    rotations = mesh.build_transforms[model.skin_segments, :, :3]           # (V, K, 3, 3)
    return np.ascontiguousarray(np.einsum("vkji,vj->vki", rotations, normals))


def offset_model(model: BodyModel, distance: float) -> BodyModel:
    """``model`` with its surface pushed ``distance`` metres outwards along the normals.

    Every vertex moves along its area-weighted build-pose normal before the
    linear blend skinning, so the offset travels with the segments that carry
    the vertex (see the module docstring). Skeleton, joints, vertex ids, parts
    and faces are those of ``model``; only :meth:`BodyModel.skin` and
    :meth:`BodyModel.skin_with_jacobian` see the offset surface.

    Parameters
    ----------
    model : BodyModel
    distance : float
        Outward offset, metres (0 returns ``model`` itself; negative shrinks).

    Returns
    -------
    BodyModel
        A shallow copy sharing the mesh and labels with ``model``.
    """
    if not math.isfinite(distance):
        raise ValueError(f"distance must be a finite number of metres, got {distance!r}")
    if distance == 0.0:
        return model
    out = copy.copy(model)
    # The normal in each influencing segment's frame, as the vertex is stored there.
    out._local = np.ascontiguousarray(model._local + distance * local_normals(model))
    out._rest_vertices = out.skin(np.zeros(len(model.build_params)))
    out._rest_vertices.setflags(write=False)
    return out


def _mean_cost(dist: F64, index: I64, max_distance: float) -> float:
    d = np.where(index >= 0, dist, max_distance)
    return float(d.mean()) if d.size else 0.0


__all__ = ["ColourSelection", "Evaluation", "Objective", "local_normals", "offset_model"]
