"""Numba kernels of the tracker's rotation-group arithmetic on parameter vectors (private:
call them through :func:`workers.tracker.tracker.extrapolate_pose`,
:func:`workers.tracker.tracker.mean_pose`, :func:`workers.tracker.tracker.rotation_step` and
:func:`workers.tracker.tracker.nearest_rotation_vector`, which validate shapes and dtypes).

Built on the model's own :func:`workers.tracker._kernels.rodrigues` and ``_matmul3``
(``R^T`` is ``rodrigues(-r)``: the same numbers, transposed), with :func:`log_map`, the log
map of :func:`service.skeleton.axis_angle` (angle in [0, pi] by acos, the half-turn axis
signed by its largest component), and :func:`nearest_chart`, the 2 pi chart nearest a
reference (the tests hold the plain numpy version as its reference). Not the
joint limits' ``_kernels._log_rotation``: at a half turn it signs the axis by the
antisymmetric part, so it returns the other of the two vectors there, and the prediction
and the average must give what the numpy code they replaced gave. Why kernels: the
prediction and the output's moving average take 5 rotations of every pose through them
every frame; as numpy calls on (3,) arrays they cost 4 ms per frame, most of it call
overhead.

``starts`` holds the index of each axis-angle rotation's first parameter (three in a row).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from workers.tracker._kernels import _matmul3, rodrigues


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
def rotation_step(before: np.ndarray, after: np.ndarray, out: np.ndarray) -> None:
    """``log(R_after R_before^T)`` (3,) of two axis-angle vectors (3,) into ``out``."""
    ra = np.empty((3, 3))
    rb_t = np.empty((3, 3))
    prod = np.empty((3, 3))
    rodrigues(after[0], after[1], after[2], ra)
    rodrigues(-before[0], -before[1], -before[2], rb_t)
    _matmul3(ra, rb_t, prod)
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
        rodrigues(gains[s] * step[0], gains[s + 1] * step[1], gains[s + 2] * step[2], r_step)
        rodrigues(current[s], current[s + 1], current[s + 2], r_cur)
        _matmul3(r_step, r_cur, prod)
        log_map(prod, moved)
        nearest_chart(moved, current[s:s + 3], out[s:s + 3])


@njit(cache=True)
def mean_rotations(poses: np.ndarray, centre: int, starts: np.ndarray, weights: np.ndarray,
                   out: np.ndarray) -> None:
    """The weighted mean (24,) of ``poses`` (K, 24) into ``out``, ``weights`` (K,) positive
    (not normalised: weights of 1 divide by K, as the plain mean does): numbers averaged,
    each rotation of ``starts`` as ``R_c exp(sum_i w_i log(R_c^T R_i) / sum_i w_i)`` about
    pose ``centre``'s, in the chart nearest the centre's vector."""
    k = poses.shape[0]
    weight_sum = 0.0
    for j in range(k):
        weight_sum += weights[j]
    for i in range(poses.shape[1]):
        total = 0.0
        for j in range(k):
            total += weights[j] * poses[j, i]
        out[i] = total / weight_sum
    anchor = np.empty((3, 3))
    anchor_t = np.empty((3, 3))
    r_i = np.empty((3, 3))
    prod = np.empty((3, 3))
    log = np.empty(3)
    delta = np.empty(3)
    mean = np.empty(3)
    for s in starts:
        c = poses[centre, s:s + 3]
        rodrigues(c[0], c[1], c[2], anchor)
        rodrigues(-c[0], -c[1], -c[2], anchor_t)
        delta[:] = 0.0
        for j in range(k):
            rodrigues(poses[j, s], poses[j, s + 1], poses[j, s + 2], r_i)
            _matmul3(anchor_t, r_i, prod)
            log_map(prod, log)
            for i in range(3):
                delta[i] += weights[j] * log[i]
        rodrigues(delta[0] / weight_sum, delta[1] / weight_sum, delta[2] / weight_sum, r_i)
        _matmul3(anchor, r_i, prod)
        log_map(prod, mean)
        nearest_chart(mean, c, out[s:s + 3])
