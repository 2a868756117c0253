"""Numba kernel of one SMD iteration (private: :class:`workers.tracker.smd.SMD` calls it).

The update of eqs. (2)-(6) with lambda = 0 over 24 parameters is a few dozen
flops; as numpy calls it cost about as much as the objective's evaluation,
so the tracker's tens of iterations per frame run it here in one call.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from workers.tracker._kernels import constrain


@njit(cache=True)
def smd_step(p: np.ndarray, gradient: np.ndarray, free: np.ndarray, a: np.ndarray,
             v: np.ndarray, mu: np.ndarray, a_max: np.ndarray, max_change: np.ndarray,
             clip: bool, adapt: bool, rotation: np.ndarray, limits: np.ndarray, tol: float,
             stepped: np.ndarray, projected: np.ndarray) -> tuple[float, float]:
    """One SMD iteration with lambda = 0, in place on ``p``, ``a`` and ``v`` (24,).

    ``g = gradient * free``; with ``adapt`` (every iteration but the first)
    ``a = min(a * max(1/2, 1 + mu v g), a_max)`` (eq. 3); the step ``a g``,
    clipped to ``max_change`` when ``clip`` (eq. 2); the projection onto
    ``limits`` (eq. 5, :func:`~workers.tracker._kernels.constrain`); ``v = a
    g^c`` with the constrained gradient ``g^c = (p - p^c) / a`` (eqs. 6, 4).
    ``stepped`` and ``projected`` are (24,) scratch. Returns the largest
    absolute change of a translation and of a rotation parameter.
    """
    n = p.shape[0]
    for i in range(n):
        g = gradient[i] * free[i]
        if adapt:
            a[i] = min(a[i] * max(0.5, 1.0 + mu[i] * v[i] * g), a_max[i])
        step = a[i] * g
        if clip:
            step = min(max(step, -max_change[i]), max_change[i])
        stepped[i] = p[i] - step
    constrain(stepped, limits, tol, projected)
    largest_t = 0.0
    largest_r = 0.0
    for i in range(n):
        # v = a g^c, written as the formula is (the reference compares bit for bit).
        v[i] = a[i] * ((p[i] - projected[i]) / a[i]) if a[i] > 0.0 else 0.0
        delta = math.fabs(projected[i] - p[i])
        if rotation[i]:
            largest_r = max(largest_r, delta)
        else:
            largest_t = max(largest_t, delta)
        p[i] = projected[i]
    return largest_t, largest_r
