"""The tracker's skinned 24-DOF body model: kinematics, skinning and Jacobian.

The conventions (parameter layout, joint positions, segment frames) are those
of :mod:`service.skeleton`, whose numpy :func:`~service.skeleton.forward_kinematics`
is the reference; the kernels here are numba.

Skinning
--------
Each vertex ``i`` has up to K = 2 influencing segments ``s_k`` with weights
``w_k`` (summing to 1). Its coordinates in each influencing segment's frame at
the build pose, ``l_ik = R_b[s_k]^T (v_i - o_b[s_k])``, are stored, so the
posed vertex is ::

    x_i(p) = sum_k w_k (R[s_k](p) l_ik + o[s_k](p))

(linear blend skinning, ``[R | o]`` the segment's world transform).

Jacobian
--------
Every rotational parameter ``p_j`` turns the segments below its joint about a
world axis ``a_j`` through the joint centre ``c_j``, so a point ``x`` carried
by such a segment moves as ``dx/dp_j = a_j x (x - c_j)``. For the torso,
shoulders and hips (axis-angle ``r``) ``a_j`` is column j of the left
Jacobian of SO(3) at ``r``, mapped to world by the parent's rotation; for the
elbows, knees and neck it is the parent's x (or y) axis. The torso translation
columns are the identity. The blend is linear, so ::

    dx_i/dp_j = sum_k w_k [j above s_k] a_j x (R[s_k] l_ik + o[s_k] - c_j)

Frames: world metres, Z up (see :mod:`service.skeleton`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service import skeleton as sk
from workers.tracker import _kernels
from workers.tracker.mesh import (
    PARTS,
    SEGMENTS,
    TUBES,
    BodyMesh,
    BodyShape,
    MeshResolution,
    build_mesh,
    vertex_normals,
)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

_SKELETON_FIELDS: tuple[str, ...] = (
    "hip_half_width", "thigh", "shank", "ankle_height", "foot_forward", "spine",
    "shoulder_half_width", "shoulder_drop", "upper_arm", "forearm", "hand",
    "neck_to_head", "head_radius",
)


def _segment_parameter_table() -> tuple[I64, I64]:
    """Rotational parameters above each segment: (10, 7) padded with -1, and counts (10,)."""
    torso = [3, 4, 5]
    rows = {
        "torso": torso,
        "head": [*torso, 18, 19],
        "l_upper_arm": [*torso, 6, 7, 8],
        "l_forearm": [*torso, 6, 7, 8, 20],
        "r_upper_arm": [*torso, 9, 10, 11],
        "r_forearm": [*torso, 9, 10, 11, 21],
        "l_thigh": [*torso, 12, 13, 14],
        "l_shank": [*torso, 12, 13, 14, 22],
        "r_thigh": [*torso, 15, 16, 17],
        "r_shank": [*torso, 15, 16, 17, 23],
    }
    table = np.full((len(SEGMENTS), 7), -1, dtype=np.int64)
    counts = np.zeros(len(SEGMENTS), dtype=np.int64)
    for i, name in enumerate(SEGMENTS):
        table[i, :len(rows[name])] = rows[name]
        counts[i] = len(rows[name])
    return table, counts


def skeleton_array(dims: sk.BodyDimensions) -> F64:
    """The segment lengths of ``dims`` packed (13,) in the kernels' order (metres)."""
    values = np.array([getattr(dims, name) for name in _SKELETON_FIELDS], dtype=np.float64)
    if not np.all(np.isfinite(values)) or np.any(values <= 0.0):
        raise ValueError("BodyDimensions must be positive and finite")
    return values


def check_params(params: Any) -> F64:
    """``params`` as a contiguous float64 (24,) array; ValueError if malformed or not finite."""
    p = np.ascontiguousarray(params, dtype=np.float64)
    if p.shape != (sk.N_PARAMS,):
        raise ValueError(f"params must have shape (24,), got {p.shape}")
    if not _kernels.all_finite(p):
        raise ValueError("params must be finite (metres and radians)")
    return p


class BodyModel:
    """The skinned body model the tracker fits to the reconstruction.

    Parameters
    ----------
    dims : BodyDimensions, optional
        Segment lengths, metres; the default adult when omitted.
    shape : BodyShape, optional
        Girths; the defaults scaled to the height of ``dims`` when omitted.
    resolution : MeshResolution, optional
        Mesh density (fixes the vertex count and the triangles).
    build_arm_angle, build_leg_angle : float
        Abduction (radians) of the build pose the mesh is generated in.

    Attributes
    ----------
    dims : BodyDimensions
    shape : BodyShape
    mesh : BodyMesh
        The generated mesh (build pose, labels, weights).
    n_vertices : int
    """

    def __init__(self, dims: sk.BodyDimensions | None = None, shape: BodyShape | None = None,
                 resolution: MeshResolution | None = None, *,
                 build_arm_angle: float = math.radians(30.0),
                 build_leg_angle: float = math.radians(5.0)) -> None:
        self.dims = dims or sk.BodyDimensions()
        self.shape = shape or BodyShape.for_dimensions(self.dims)
        self._resolution = resolution or MeshResolution()
        self._build_angles = (build_arm_angle, build_leg_angle)
        self._skeleton = skeleton_array(self.dims)
        self.mesh: BodyMesh = build_mesh(self.dims, self.shape, self._resolution,
                                         build_arm_angle, build_leg_angle)
        m = self.mesh
        self.n_vertices = len(m.vertices)
        self._segments = np.ascontiguousarray(m.skin_segments, dtype=np.int64)
        self._weights = np.ascontiguousarray(m.skin_weights, dtype=np.float64)
        R_b = m.build_transforms[self._segments, :, :3]          # (V, K, 3, 3)
        o_b = m.build_transforms[self._segments, :, 3]           # (V, K, 3)
        rel = m.vertices[:, None, :] - o_b
        self._local = np.ascontiguousarray(np.einsum("vkji,vkj->vki", R_b, rel))
        self._all_ids = np.arange(self.n_vertices, dtype=np.int64)
        self._seg_params, self._seg_param_count = _segment_parameter_table()
        self._rest_vertices = self.skin(np.zeros(sk.N_PARAMS))
        self._rest_vertices.setflags(write=False)

    # ------------------------------------------------------------------ mesh data

    @property
    def faces(self) -> NDArray[np.int32]:
        """Triangles (F, 3) into the vertices, counter-clockwise seen from outside."""
        return self.mesh.faces

    @property
    def part_of_vertex(self) -> NDArray[np.int8]:
        """Body-part label (V,) of each vertex, an index into :data:`PARTS`."""
        return self.mesh.part

    @property
    def part_names(self) -> tuple[str, ...]:
        """Names of the body parts, indexed by :attr:`part_of_vertex`."""
        return PARTS

    @property
    def tube_of_vertex(self) -> NDArray[np.int8]:
        """Closed surface (V,) of each vertex, an index into :data:`TUBES`."""
        return self.mesh.tube

    @property
    def tube_names(self) -> tuple[str, ...]:
        """Names of the closed surfaces, indexed by :attr:`tube_of_vertex`."""
        return TUBES

    @property
    def surface_mask(self) -> NDArray[np.bool_]:
        """(V,) False for vertices hidden inside another part (build pose)."""
        return self.mesh.surface

    @property
    def junction_distance(self) -> F64:
        """(V,) metres from each vertex to the nearest vertex of another tube (build pose)."""
        return self.mesh.junction_distance

    @property
    def part_fraction(self) -> F64:
        """(V,) position along the vertex's part, 0 proximal to 1 distal."""
        return self.mesh.part_fraction

    @property
    def skin_segments(self) -> I64:
        """(V, 2) influencing segments (indices into :data:`SEGMENTS`)."""
        return self._segments

    @property
    def skin_weights(self) -> F64:
        """(V, 2) linear-blend weights, summing to 1 per vertex."""
        return self._weights

    @property
    def build_params(self) -> F64:
        """The build pose (24,) the mesh was generated in."""
        return self.mesh.build_params.copy()

    @property
    def build_vertices(self) -> F64:
        """Vertices (V, 3) in the build pose, metres, pelvis at the origin."""
        return self.mesh.vertices

    @property
    def rest_vertices(self) -> F64:
        """Vertices (V, 3) at ``params = 0`` (upright, arms down, pelvis at the origin)."""
        return self._rest_vertices

    def vertices_of_part(self, name: str) -> I64:
        """Indices of the vertices labelled with the body part ``name``."""
        if name not in PARTS:
            raise ValueError(f"unknown body part {name!r}; expected one of {', '.join(PARTS)}")
        return np.flatnonzero(self.mesh.part == PARTS.index(name)).astype(np.int64)

    def with_shape(self, dims: sk.BodyDimensions | None = None,
                   shape: BodyShape | None = None) -> BodyModel:
        """A model with other lengths and/or girths and the same vertex indices and faces.

        Whatever is not given is kept; girths are not rescaled with new lengths
        (pass ``BodyShape.for_dimensions(dims)`` for that).
        """
        return self._rebuilt(dims or self.dims, shape or self.shape, self._resolution)

    def at_resolution(self, resolution: MeshResolution) -> BodyModel:
        """The same body (lengths, girths, build pose) meshed at another resolution."""
        return self._rebuilt(self.dims, self.shape, resolution)

    def _rebuilt(self, dims: sk.BodyDimensions, shape: BodyShape,
                 resolution: MeshResolution) -> BodyModel:
        """A model of these lengths, girths and mesh resolution in this one's build pose."""
        return BodyModel(dims, shape, resolution, build_arm_angle=self._build_angles[0],
                         build_leg_angle=self._build_angles[1])

    # ------------------------------------------------------------------ kinematics

    def _check_ids(self, vertex_ids: Any) -> I64:
        ids = np.asarray(vertex_ids)
        if ids.ndim != 1:
            raise ValueError(f"vertex_ids must be a 1-D array of indices, got shape {ids.shape}")
        if ids.size and ids.dtype.kind not in "iu":
            raise ValueError(f"vertex_ids must be integers, got dtype {ids.dtype}")
        ids = np.ascontiguousarray(ids, dtype=np.int64)
        if ids.size:
            lo, hi = _kernels.index_range(ids)
            if lo < 0 or hi >= self.n_vertices:
                raise ValueError(f"vertex_ids must lie in [0, {self.n_vertices}), got {lo}..{hi}")
        return ids

    def _fk(self, p: F64) -> tuple[F64, F64, F64]:
        transforms = np.empty((len(SEGMENTS), 3, 4))
        axes = np.empty((sk.N_PARAMS, 3))
        pivots = np.empty((sk.N_PARAMS, 3))
        _kernels.forward_kinematics(p, self._skeleton, transforms, axes, pivots)
        return transforms, axes, pivots

    def segment_transforms(self, params: Any) -> F64:
        """World transforms ``[R | o]`` (10, 3, 4) of :data:`SEGMENTS` for ``params`` (24,).

        Equal to the segments of :func:`service.skeleton.forward_kinematics`:
        R maps segment-local to world, o is the segment's proximal joint, metres.
        """
        return self._fk(check_params(params))[0]

    def joint_array(self, params: Any) -> F64:
        """World positions (20, 3), metres, of :data:`service.skeleton.ALL_JOINTS`."""
        transforms = self._fk(check_params(params))[0]
        out = np.empty((len(sk.ALL_JOINTS), 3))
        _kernels.joint_positions(transforms, self._skeleton, out)
        return out

    def joints(self, params: Any) -> dict[str, F64]:
        """World joint positions (metres) by name, equal to service.skeleton.forward_kinematics."""
        arr = self.joint_array(params)
        return {name: arr[i] for i, name in enumerate(sk.ALL_JOINTS)}

    def skin(self, params: Any, vertex_ids: Any = None) -> F64:
        """Posed vertex positions (N, 3), world metres.

        Parameters
        ----------
        params : array_like, shape (24,)
            The skeleton state (metres, radians).
        vertex_ids : array_like of int, shape (N,), optional
            Vertices to pose; all of them when omitted.
        """
        p = check_params(params)
        ids = self._all_ids if vertex_ids is None else self._check_ids(vertex_ids)
        transforms = self._fk(p)[0]
        out = np.empty((len(ids), 3))
        _kernels.skin(transforms, ids, self._segments, self._weights, self._local, out)
        return out

    def skinning_arrays(self) -> tuple[F64, I64, I64, I64, F64, F64]:
        """The arrays :func:`~workers.tracker._kernels.forward_kinematics` and
        :func:`~workers.tracker._kernels.skin_jacobian` take, in the order of
        :func:`~workers.tracker._objective_kernels.evaluate_sample`: the skeleton,
        the segments' parameter table and counts, the skin segments, weights and
        segment-local coordinates (read-only use)."""
        return (self._skeleton, self._seg_params, self._seg_param_count, self._segments,
                self._weights, self._local)

    def skin_with_jacobian(self, params: Any, vertex_ids: Any) -> tuple[F64, F64]:
        """Posed positions (N, 3) and their analytic Jacobian (N, 3, 24).

        ``jac[n, :, j]`` is the derivative of vertex ``vertex_ids[n]``'s world
        position (metres) with respect to ``params[j]`` (per metre or radian).
        """
        p = check_params(params)
        ids = self._check_ids(vertex_ids)
        transforms, axes, pivots = self._fk(p)
        points = np.empty((len(ids), 3))
        jac = np.empty((len(ids), 3, sk.N_PARAMS))
        _kernels.skin_jacobian(transforms, axes, pivots, self._seg_params,
                               self._seg_param_count, ids, self._segments, self._weights,
                               self._local, points, jac)
        return points, jac

    def jacobian(self, params: Any, vertex_ids: Any) -> F64:
        """Analytic Jacobian (N, 3, 24) of the posed vertices ``vertex_ids`` (N,)."""
        return self.skin_with_jacobian(params, vertex_ids)[1]

    @property
    def local_coordinates(self) -> F64:
        """(V, 2, 3) each vertex in the frame of each influencing segment at the build pose."""
        return self._local.copy()

    def skin_linearised(self, params: Any, dims: sk.BodyDimensions, local: Any,
                        jacobian: bool = False) -> tuple[F64, F64 | None]:
        """All vertices posed with other segment lengths and local coordinates.

        A shape change without rebuilding the mesh: ``dims`` replaces the
        skeleton's lengths and ``local`` (V, 2, 3) the vertices' segment-local
        coordinates (e.g. :attr:`local_coordinates` plus a linear shape
        correction, see :func:`workers.tracker.init.fit_shape`). The weights,
        segments and faces are this model's.

        Parameters
        ----------
        params : array_like, shape (24,)
        dims : BodyDimensions
            Segment lengths, metres.
        local : array_like, shape (V, 2, 3)
            Segment-local vertex coordinates, metres.
        jacobian : bool
            Also return the Jacobian (V, 3, 24) with respect to ``params``.

        Returns
        -------
        points : ndarray, shape (V, 3)
            World metres.
        jac : ndarray, shape (V, 3, 24), or None
        """
        p = check_params(params)
        skeleton = skeleton_array(dims)
        loc = np.ascontiguousarray(local, dtype=np.float64)
        if loc.shape != self._local.shape:
            raise ValueError(f"local must have shape {self._local.shape}, got {loc.shape}")
        if not _kernels.all_finite(loc.reshape(-1)):
            raise ValueError("local coordinates must be finite (metres)")
        transforms = np.empty((len(SEGMENTS), 3, 4))
        axes = np.empty((sk.N_PARAMS, 3))
        pivots = np.empty((sk.N_PARAMS, 3))
        _kernels.forward_kinematics(p, skeleton, transforms, axes, pivots)
        points = np.empty((self.n_vertices, 3))
        if not jacobian:
            _kernels.skin(transforms, self._all_ids, self._segments, self._weights, loc, points)
            return points, None
        jac = np.empty((self.n_vertices, 3, sk.N_PARAMS))
        _kernels.skin_jacobian(transforms, axes, pivots, self._seg_params,
                               self._seg_param_count, self._all_ids, self._segments,
                               self._weights, loc, points, jac)
        return points, jac

    def normals(self, params: Any) -> F64:
        """Unit outward vertex normals (V, 3) of the posed mesh."""
        return vertex_normals(self.skin(params), self.faces)


__all__ = ["PARTS", "SEGMENTS", "TUBES", "BodyModel", "BodyShape", "MeshResolution",
           "check_params", "skeleton_array"]
