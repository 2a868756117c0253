"""Numba kernels of the tracker's rotation-group arithmetic on parameter vectors (private:
call them through :func:`workers.tracker.tracker.extrapolate_pose`,
:func:`workers.tracker.tracker.mean_pose` and :func:`workers.tracker.tracker.rotation_step`,
which validate shapes and dtypes).

The same formulas as :func:`service.skeleton.rotation_matrix` (Rodrigues),
:func:`service.skeleton.axis_angle` (the log map, angle in [0, pi], with the half-turn
branch) and :func:`workers.tracker.tracker.nearest_rotation_vector` (the 2 pi chart nearest
a reference), on 3-vectors and 3x3 matrices written out by hand. Why: the prediction and
the output's moving average take 5 rotations of every pose through them every frame; as
numpy calls on (3,) arrays they cost 4 ms per frame, most of it call overhead.

``starts`` holds the index of each axis-angle rotation's first parameter (three in a row).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def rodrigues(r: np.ndarray, out: np.ndarray) -> None:
    """The rotation matrix (3, 3) of the axis-angle vector ``r`` (3,), radians, into ``out``."""
    theta = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    if theta < 1e-12:
        # First-order term keeps the map smooth through zero.
        out[0, 0], out[0, 1], out[0, 2] = 1.0, -r[2], r[1]
        out[1, 0], out[1, 1], out[1, 2] = r[2], 1.0, -r[0]
        out[2, 0], out[2, 1], out[2, 2] = -r[1], r[0], 1.0
        return
    kx, ky, kz = r[0] / theta, r[1] / theta, r[2] / theta
    s = math.sin(theta)
    c = 1.0 - math.cos(theta)
    # I + s K + c K^2 with K the cross-product matrix of the unit axis.
    out[0, 0] = 1.0 + c * (-ky * ky - kz * kz)
    out[0, 1] = -s * kz + c * kx * ky
    out[0, 2] = s * ky + c * kx * kz
    out[1, 0] = s * kz + c * kx * ky
    out[1, 1] = 1.0 + c * (-kx * kx - kz * kz)
    out[1, 2] = -s * kx + c * ky * kz
    out[2, 0] = -s * ky + c * kx * kz
    out[2, 1] = s * kx + c * ky * kz
    out[2, 2] = 1.0 + c * (-kx * kx - ky * ky)


@njit(cache=True)
def log_map(rot: np.ndarray, out: np.ndarray) -> None:
    """The axis-angle vector (3,) of the rotation matrix ``rot`` (3, 3) into ``out``."""
    cos_theta = max(-1.0, min(1.0, (rot[0, 0] + rot[1, 1] + rot[2, 2] - 1.0) / 2.0))
    theta = math.acos(cos_theta)
    wx = rot[2, 1] - rot[1, 2]
    wy = rot[0, 2] - rot[2, 0]
    wz = rot[1, 0] - rot[0, 1]
    if theta < 1e-9:
        out[0], out[1], out[2] = wx / 2.0, wy / 2.0, wz / 2.0
        return
    if math.pi - theta < 1e-6:
        # Near a half turn the antisymmetric part vanishes; the axis from (R + I) / 2.
        i = 0
        for j in range(1, 3):
            if rot[j, j] > rot[i, i]:
                i = j
        d = math.sqrt(max((rot[i, i] + 1.0) / 2.0, 1e-15))
        ax = (rot[0, i] + (1.0 if i == 0 else 0.0)) / 2.0 / d
        ay = (rot[1, i] + (1.0 if i == 1 else 0.0)) / 2.0 / d
        az = (rot[2, i] + (1.0 if i == 2 else 0.0)) / 2.0 / d
        norm = math.sqrt(ax * ax + ay * ay + az * az)
        out[0], out[1], out[2] = ax / norm * theta, ay / norm * theta, az / norm * theta
        return
    k = theta / (2.0 * math.sin(theta))
    out[0], out[1], out[2] = wx * k, wy * k, wz * k


@njit(cache=True)
def nearest_chart(v: np.ndarray, ref: np.ndarray, out: np.ndarray) -> None:
    """The axis-angle vector of ``v``'s rotation nearest ``ref`` (both (3,)) into ``out``."""
    theta = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if theta > 1e-12:
        ax, ay, az = v[0] / theta, v[1] / theta, v[2] / theta
    else:
        r = math.sqrt(ref[0] * ref[0] + ref[1] * ref[1] + ref[2] * ref[2])
        if r < 1e-12:
            out[0], out[1], out[2] = v[0], v[1], v[2]
            return
        ax, ay, az, theta = ref[0] / r, ref[1] / r, ref[2] / r, 0.0
    # Round half to even, as Python's round().
    k = np.rint((ax * ref[0] + ay * ref[1] + az * ref[2] - theta) / (2.0 * math.pi))
    angle = theta + 2.0 * math.pi * k
    out[0], out[1], out[2] = ax * angle, ay * angle, az * angle


@njit(cache=True)
def _product(a: np.ndarray, a_transposed: bool, b: np.ndarray, b_transposed: bool,
             out: np.ndarray) -> None:
    """``out = op(a) @ op(b)`` for 3x3 matrices, op the transpose where asked."""
    for i in range(3):
        for j in range(3):
            total = 0.0
            for m in range(3):
                x = a[m, i] if a_transposed else a[i, m]
                y = b[j, m] if b_transposed else b[m, j]
                total += x * y
            out[i, j] = total


@njit(cache=True)
def rotation_step(before: np.ndarray, after: np.ndarray, out: np.ndarray) -> None:
    """``log(R_after R_before^T)`` (3,) of two axis-angle vectors (3,) into ``out``."""
    ra = np.empty((3, 3))
    rb = np.empty((3, 3))
    prod = np.empty((3, 3))
    rodrigues(after, ra)
    rodrigues(before, rb)
    _product(ra, False, rb, True, prod)
    log_map(prod, out)


@njit(cache=True)
def extrapolate(current: np.ndarray, previous: np.ndarray, gains: np.ndarray,
                starts: np.ndarray, out: np.ndarray) -> None:
    """``current + gains (current - previous)`` (24,) into ``out``, each rotation of
    ``starts`` as ``exp(g * step) R_current`` in the chart nearest the current vector."""
    for i in range(current.shape[0]):
        out[i] = current[i] + gains[i] * (current[i] - previous[i])
    step = np.empty(3)
    r_step = np.empty((3, 3))
    r_cur = np.empty((3, 3))
    prod = np.empty((3, 3))
    moved = np.empty(3)
    for s in starts:
        rotation_step(previous[s:s + 3], current[s:s + 3], step)
        for i in range(3):
            step[i] *= gains[s + i]
        rodrigues(step, r_step)
        rodrigues(current[s:s + 3], r_cur)
        _product(r_step, False, r_cur, False, prod)
        log_map(prod, moved)
        nearest_chart(moved, current[s:s + 3], out[s:s + 3])


@njit(cache=True)
def mean_rotations(poses: np.ndarray, centre: int, starts: np.ndarray,
                   out: np.ndarray) -> None:
    """The mean (24,) of ``poses`` (K, 24) into ``out``: numbers averaged, each rotation of
    ``starts`` as ``R_c exp(mean_i log(R_c^T R_i))`` about pose ``centre``'s, in the chart
    nearest the centre's vector."""
    k = poses.shape[0]
    for i in range(poses.shape[1]):
        total = 0.0
        for j in range(k):
            total += poses[j, i]
        out[i] = total / k
    anchor = np.empty((3, 3))
    r_i = np.empty((3, 3))
    prod = np.empty((3, 3))
    log = np.empty(3)
    delta = np.empty(3)
    mean = np.empty(3)
    for s in starts:
        rodrigues(poses[centre, s:s + 3], anchor)
        delta[:] = 0.0
        for j in range(k):
            rodrigues(poses[j, s:s + 3], r_i)
            _product(anchor, True, r_i, False, prod)
            log_map(prod, log)
            for i in range(3):
                delta[i] += log[i]
        for i in range(3):
            delta[i] /= k
        rodrigues(delta, r_i)
        _product(anchor, False, r_i, False, prod)
        log_map(prod, mean)
        nearest_chart(mean, poses[centre, s:s + 3], out[s:s + 3])
