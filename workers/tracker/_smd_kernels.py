"""Numba kernels of SMD (private: :class:`workers.tracker.smd.SMD` calls them).

The update of eqs. (2)-(6) with lambda = 0 over 24 parameters is a few dozen
flops, and an evaluation of the objective about 60 microseconds of kernel
work; as Python and numpy calls the glue around them cost as much again, so
the tracker's ~70 iterations per frame run a whole stage in one call.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from workers.tracker._kernels import constrain
from workers.tracker._objective_kernels import evaluate_sample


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


@njit(cache=True)
def smd_stage(p: np.ndarray, free: np.ndarray, plan_ids: np.ndarray, plan_lo: np.ndarray,
              plan_width: np.ndarray, rng: np.random.Generator, max_iterations: int,
              a0: np.ndarray, mu: np.ndarray, a_max: np.ndarray, max_change: np.ndarray,
              clip: bool, rotation: np.ndarray, limits: np.ndarray, tol: float,
              step_tolerance_t: float, step_tolerance_r: float, patience: int,
              min_iterations: int, average_last: int, skeleton: np.ndarray,
              segment_params: np.ndarray, segment_param_count: np.ndarray,
              skin_segments: np.ndarray, skin_weights: np.ndarray, skin_local: np.ndarray,
              origin: np.ndarray, cell: float, dims: np.ndarray, cell_start: np.ndarray,
              order: np.ndarray, sorted_points: np.ndarray, voxels: np.ndarray,
              geometry: np.ndarray, lattice_dims: np.ndarray, lattice_index: np.ndarray,
              deltas: np.ndarray, offset_norms: np.ndarray, mode: int,
              vertex_class: np.ndarray, compatible: np.ndarray, max_distance: float,
              tiny: float, costs: np.ndarray, last_ids: np.ndarray
              ) -> tuple[int, int, bool]:
    """One SMD stage (lambda = 0) in one call: sample, evaluate, step, until done.

    Every iteration draws one vertex per run of the stratified plan
    (``plan_ids[plan_lo[j] + floor(u * plan_width[j])]``, ``u`` from ``rng``:
    the draws of :meth:`workers.tracker.sampling.StochasticSampler.draw`),
    evaluates the objective (:func:`evaluate_sample` on the arrays that
    follow ``average_last``) and takes :func:`smd_step`; it stops after
    ``max_iterations`` or when the largest step stayed below the tolerances
    for ``patience`` iterations (not before ``min_iterations``). ``p`` (24,)
    holds the start (feasible) and receives the result: the mean of the last
    ``average_last`` iterates. ``costs`` (max_iterations,) receives the cost
    before each step, ``last_ids`` (N,) the last sample.

    Returns ``(status, iterations, converged)``; status as :func:`evaluate_sample`'s.
    """
    n_params = p.shape[0]
    n = plan_lo.shape[0]
    points = np.empty((n, 3))
    jac = np.empty((n, 3, n_params))
    index = np.empty(n, dtype=np.int64)
    distance = np.empty(n)
    rows = np.empty((n, n_params))
    gradient = np.empty(n_params)
    weights = np.ones(n)
    a = a0 * free
    v = np.zeros(n_params)
    stepped = np.empty(n_params)
    projected = np.empty(n_params)
    recent = np.empty((max(average_last, 1), n_params))
    n_recent = 0
    quiet = 0
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        for j in range(n):
            offset = int(rng.random() * plan_width[j])
            last_ids[j] = plan_ids[plan_lo[j] + min(offset, plan_width[j] - 1)]
        status, cost = evaluate_sample(
            p, last_ids, skeleton, segment_params, segment_param_count, skin_segments,
            skin_weights, skin_local, origin, cell, dims, cell_start, order, sorted_points,
            voxels, geometry, lattice_dims, lattice_index, deltas, offset_norms, mode,
            vertex_class, compatible, max_distance, tiny, weights, points, jac,
            index, distance, rows, gradient)
        if status != 0:
            return status, it, False
        costs[it - 1] = cost
        largest_t, largest_r = smd_step(p, gradient, free, a, v, mu, a_max, max_change, clip,
                                        it > 1, rotation, limits, tol, stepped, projected)
        if average_last > 1:
            # A ring of the last iterates, averaged oldest first at the end.
            recent[(it - 1) % average_last, :] = p
            n_recent = min(n_recent + 1, average_last)
        quiet = quiet + 1 if (largest_t < step_tolerance_t
                              and largest_r < step_tolerance_r) else 0
        if it >= min_iterations and quiet >= patience:
            converged = True
            break
    if n_recent > 1:
        first = it - n_recent
        for i in range(n_params):
            total = 0.0
            for k in range(n_recent):
                total += recent[(first + k) % average_last, i]
            p[i] = total / n_recent
    return 0, it, converged
