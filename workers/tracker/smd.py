"""Stochastic Meta-Descent with joint-limit projection (paper section 4.3).

One frame's optimisation, following the paper's Fig. 9. At iteration i, with
a fresh sample of tracking vertices, the gradient ``g_i`` of the objective
(:mod:`workers.tracker.objective`, the sum of eq. 1) and per-parameter step
sizes ``a``::

    a_i      = a_{i-1} * max(1/2, 1 + mu * v_i * g_i)         (3)
    p_{i+1}  = p_i - a_i * g_i                                 (2)
    p^c      = constrain(p_{i+1})                              (5)
    g^c_i    = (p_i - p^c_{i+1}) / a_i                         (6)
    v_{i+1}  = lam * v_i + a_i * (g^c_i - lam * H_i v_i)       (4)

(``*`` element-wise). ``v`` is an exponential average of the effect of past
steps on the parameters; ``v * g > 0`` means the step keeps going the same
way, so its size grows, and a sign change (overshoot) halves it at most. The
constrained gradient (6) makes (4) see the parameter change that actually
happened after the projection onto the joint limits.

Units and step sizes
--------------------
Parameters are metres and radians, ``F`` metres (sum over ~100-150 samples), so
``g`` is dimensionless for the translation and metres for rotations (a lever
arm). ``a`` is in m per unit of ``g`` (translation) or rad per metre of ``g``
(rotations), and ``mu`` in 1/m (``v`` carries the parameter's unit, ``v g``
is in metres of F). The meta step sizes are set per parameter *kind*:

* translation (params 0-2),
* axis: the torso rotation, the limbs' swing (axis-angle x and y components
  of shoulders and hips), the neck, elbows and knees;
* twist: the z component of the shoulder and hip axis-angle vectors, the
  rotation of the limb about its own (hanging) axis.

The paper's values (mu = 100, 2500, 10000) are in its own units (the
objective in voxels or millimetres, parameters in degrees or millimetres) and
do not transfer; the defaults of :class:`SMDSettings` keep the paper's
ordering (twists adapt fastest: their gradient is smallest) and were tuned on
synthetic takes (tools/bench_tracker.py, docs/tracker.md).

lambda > 0
----------
``H_i v_i`` uses a Gauss-Newton curvature of the sampled residuals: with the
per-sample rows ``j_n = J_n^T u_n`` and distances ``r_n``, ::

    H v = sum_n j_n (j_n . v) / max(r_n, r_floor)

the Gauss-Newton matrix of the iteratively reweighted least-squares problem
``sum_n r_n^2 / (2 r_n)`` whose gradient equals that of ``sum_n r_n`` at the
current point (the exact Hessian of a distance is zero along its own
direction; the reweighting gives the curvature a scale). ``r_floor`` (one
voxel) bounds the weight of samples already on the surface. lambda = 0 is the
paper's choice and the default: ``v = a * g^c``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from service import skeleton as sk
from workers.tracker import _smd_kernels
from workers.tracker.limits import FEASIBILITY_TOLERANCE, JointLimits, constrain, limits_array
from workers.tracker.objective import Evaluation, Objective
from workers.tracker.sampling import Sampler, StochasticSampler

F64 = NDArray[np.float64]
B = NDArray[np.bool_]

#: Parameter kinds: 0 translation, 1 axis (rotations other than twists), 2 twist.
TRANSLATION, AXIS, TWIST = 0, 1, 2
PARAM_KIND = np.array([0, 0, 0] + [1, 1, 1] + [1, 1, 2] * 4 + [1, 1] + [1] * 4, dtype=np.int64)

#: The torso's six parameters (first stage).
TORSO_FREE: B = np.zeros(sk.N_PARAMS, dtype=bool)
TORSO_FREE[:6] = True
#: Everything but the torso (second stage: limbs and neck).
LIMB_FREE: B = ~TORSO_FREE
ALL_FREE: B = np.ones(sk.N_PARAMS, dtype=bool)


@dataclass(frozen=True)
class OptimiseResult:
    """What one frame's (or one stage's) optimisation did.

    Attributes
    ----------
    params : ndarray, shape (24,)
        The final, feasible parameters.
    cost : float
        Mean distance (metres) at ``params`` for the last sample.
    coverage : float
        Fraction of the last sample matched within ``max_distance``.
    iterations : int
    converged : bool
        Whether the convergence test (not the iteration cap) ended it.
    costs : list of float
        The cost at every iteration (before its step).
    last : Evaluation, optional
        The last evaluation (its samples and matched voxels feed the colour update).
    """

    params: F64
    cost: float
    coverage: float
    iterations: int
    converged: bool
    costs: list[float] = field(default_factory=list)
    last: Evaluation | None = None


class Optimizer(Protocol):
    """One stage of a frame's optimisation (SMD or LM behind the same call)."""

    def minimise(self, objective: Objective, params: F64, free: B, parts: Sequence[str],
                 sampler: Sampler, rng: np.random.Generator,
                 max_iterations: int) -> OptimiseResult:
        """Minimise ``objective`` over the ``free`` parameters from ``params``."""
        ...


@dataclass(frozen=True)
class SMDSettings:
    """SMD's meta parameters, by parameter kind (translation, axis, twist).

    Attributes
    ----------
    mu : tuple of 3 floats
        Meta step sizes, 1/m (see the module docstring).
    initial_step : tuple of 3 floats
        Step sizes a_0: m per unit gradient (translation), rad per metre of
        gradient (axis, twist).
    max_step : tuple of 3 floats
        Upper bounds on a (same units), against runaway growth.
    lam : float
        lambda of eq. (4), 0 to 1.
    step_tolerance : tuple of 2 floats
        Converged when the largest translation step (m) and rotation step
        (rad) stay below these for ``patience`` iterations.
    patience : int
    min_iterations : int
    residual_floor : float
        r_floor of the Gauss-Newton product (metres).
    max_change : tuple of 2 floats or None
        Largest change of one parameter in one iteration: metres (translation)
        and radians (rotations). The cap on ``a`` bounds the step size, not
        the step: a consistent stochastic gradient over many samples can
        still swing a limb by a tenth of a radian at once. The clipped step is
        treated like the projection (it enters ``g^c``). None: no clipping.
    average_last : int
        The result is the mean of the last ``average_last`` iterates (1: the
        last one). With a new random sample at every iteration the iterates
        jitter around the minimum by about one step; their average does not
        (iterate averaging). The joint limits are a box, so the average is
        feasible. 1 here (the paper's SMD); the tracker's default settings
        average 5 (:class:`workers.tracker.tracker.TrackerSettings`).
    """

    mu: tuple[float, float, float] = (60.0, 60.0, 200.0)
    initial_step: tuple[float, float, float] = (4e-4, 4e-3, 4e-3)
    max_step: tuple[float, float, float] = (5e-3, 2e-2, 2e-2)
    lam: float = 0.0
    step_tolerance: tuple[float, float] = (3e-4, 2e-3)
    patience: int = 2
    min_iterations: int = 3
    residual_floor: float = 0.01
    max_change: tuple[float, float] | None = None
    average_last: int = 1

    def __post_init__(self) -> None:
        if not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"lam must lie in [0, 1], got {self.lam}")
        for name in ("mu", "initial_step", "max_step"):
            values = getattr(self, name)
            if len(values) != 3 or any(not (v >= 0.0) for v in values):
                raise ValueError(f"{name} must be 3 non-negative numbers, got {values}")
        if any(v <= 0.0 for v in self.initial_step):
            raise ValueError("initial_step must be positive")
        if self.average_last < 1:
            raise ValueError(f"average_last must be at least 1, got {self.average_last}")
        if self.max_change is not None and (len(self.max_change) != 2
                                            or any(not (v > 0.0) for v in self.max_change)):
            raise ValueError(f"max_change must be 2 positive numbers, got {self.max_change}")


def gauss_newton_product(evaluation: Evaluation, vector: F64, residual_floor: float) -> F64:
    """``H v`` (24,) with the reweighted Gauss-Newton curvature of the module docstring."""
    rows = evaluation.rows
    weights = 1.0 / np.maximum(np.where(evaluation.matched, evaluation.distances, np.inf),
                               residual_floor)
    return np.asarray(rows.T @ ((rows @ vector) * weights))


def constrained_gradient(params: F64, projected: F64, steps: F64) -> F64:
    """Eq. (6): ``(p_i - p^c_{i+1}) / a_i``, zero where the step size is zero."""
    out = np.zeros_like(params)
    nz = steps > 0.0
    out[nz] = (params[nz] - projected[nz]) / steps[nz]
    return out


class SMD:
    """Stochastic Meta-Descent (eqs. 2-6) behind the :class:`Optimizer` interface.

    Parameters
    ----------
    settings : SMDSettings, optional
    limits : JointLimits, optional
        The feasible set of the projection (eq. 5).
    step_scale : array_like, shape (24,), optional
        Multiplies the initial and largest step size of each parameter. The
        gradient is a sum over the samples, so a stage whose sample moves a
        parameter through many more samples than the stage the step sizes
        were tuned for (the torso in an all-parts stage) takes steps that
        many times larger; a scale below 1 restores the tuned step there
        (the meta step ``mu`` is scaled alike, so the run is the one SMD would
        make on the gradient multiplied by ``step_scale``).
    """

    def __init__(self, settings: SMDSettings | None = None,
                 limits: JointLimits | None = None, step_scale: ArrayLike | None = None) -> None:
        self.settings = settings or SMDSettings()
        self.limits = limits
        s = self.settings
        scale = np.ones(sk.N_PARAMS)
        if step_scale is not None:
            scale = np.asarray(step_scale, dtype=np.float64)
            if scale.shape != (sk.N_PARAMS,) or not np.all(np.isfinite(scale)) \
                    or np.any(scale <= 0.0):
                raise ValueError(f"step_scale must be 24 positive numbers, got shape "
                                 f"{scale.shape}")
        # mu scales too, so that the run equals one on the gradient times ``scale``.
        self._mu = np.asarray(s.mu, dtype=np.float64)[PARAM_KIND] * scale
        self._a0 = np.asarray(s.initial_step, dtype=np.float64)[PARAM_KIND] * scale
        self._a_max = np.asarray(s.max_step, dtype=np.float64)[PARAM_KIND] * scale
        self._rotation = PARAM_KIND != TRANSLATION
        self._max_change: F64 | None = None
        if s.max_change is not None:
            self._max_change = np.where(self._rotation, s.max_change[1], s.max_change[0])
        self._clip = self._max_change if self._max_change is not None else np.zeros(sk.N_PARAMS)
        self._limits = limits_array(limits)

    def minimise(self, objective: Objective, params: F64, free: B, parts: Sequence[str],
                 sampler: Sampler, rng: np.random.Generator,
                 max_iterations: int) -> OptimiseResult:
        """Run SMD over the ``free`` parameters (24,) bool from ``params`` (24,).

        A new sample of ``parts`` is drawn from ``sampler`` with ``rng`` at every
        iteration; at most ``max_iterations`` iterations.
        """
        if max_iterations < 1:
            raise ValueError(f"max_iterations must be at least 1, got {max_iterations}")
        s = self.settings
        p = constrain(params, self.limits)
        freef = np.asarray(free, dtype=bool).astype(np.float64)
        if (s.lam == 0.0 and isinstance(objective, Objective) and objective.fused
                and isinstance(sampler, StochasticSampler)):
            return self._minimise_stage(objective, p, freef, tuple(parts), sampler, rng,
                                        max_iterations)
        a = self._a0 * freef
        v = np.zeros(sk.N_PARAMS)
        costs: list[float] = []
        quiet = 0
        converged = False
        ev: Evaluation | None = None
        it = 0
        recent: list[F64] = []
        stepped = np.empty(sk.N_PARAMS)
        projected = np.empty(sk.N_PARAMS)
        for it in range(1, max_iterations + 1):
            ids = sampler.draw(rng, parts)
            ev = objective.evaluate(p, ids)
            costs.append(ev.cost)
            if s.lam == 0.0:
                # Eqs. (2)-(6) with lambda = 0 in one kernel call, in place on p, a, v
                # (on a copy: recent holds the earlier iterates).
                p = p.copy()
                largest_t, largest_r = _smd_kernels.smd_step(
                    p, np.ascontiguousarray(ev.gradient, dtype=np.float64), freef, a, v,
                    self._mu, self._a_max, self._clip, self._max_change is not None, it > 1,
                    self._rotation, self._limits, FEASIBILITY_TOLERANCE, stepped, projected)
            else:
                g = ev.gradient * freef
                if it > 1:
                    a = np.minimum(a * np.maximum(0.5, 1.0 + self._mu * v * g), self._a_max)
                step = a * g
                if self._max_change is not None:
                    np.clip(step, -self._max_change, self._max_change, out=step)
                moved = constrain(p - step, self.limits)
                gc = constrained_gradient(p, moved, a)
                hv = gauss_newton_product(ev, v, s.residual_floor) * freef
                v = s.lam * v + a * (gc - s.lam * hv)
                delta = np.abs(moved - p)
                largest_t = float(delta[~self._rotation].max())
                largest_r = float(delta[self._rotation].max())
                p = moved
            if s.average_last > 1:
                recent.append(p)
                del recent[:-s.average_last]
            quiet = (quiet + 1 if largest_t < s.step_tolerance[0]
                     and largest_r < s.step_tolerance[1] else 0)
            if it >= s.min_iterations and quiet >= s.patience:
                converged = True
                break
        assert ev is not None
        if len(recent) > 1:
            p = np.mean(recent, axis=0)
        final = objective.evaluate(p, ev.vertex_ids)
        return OptimiseResult(p, final.cost, final.coverage, it, converged, costs, final)

    def _minimise_stage(self, objective: Objective, p: F64, freef: F64,
                        parts: tuple[str, ...], sampler: StochasticSampler,
                        rng: np.random.Generator, max_iterations: int) -> OptimiseResult:
        """:meth:`minimise` as one kernel call (the same draws, steps and result).

        ``p`` (24,), the feasible start, is overwritten with the result; ``freef``
        (24,) is 1.0 for the free parameters.
        """
        s = self.settings
        plan_ids, plan_lo, plan_width = sampler.plan(parts)
        if plan_lo.size == 0:
            raise ValueError(f"no samples on the parts {parts}")
        costs = np.empty(max_iterations)
        last_ids = np.empty(plan_lo.size, dtype=np.int64)
        args: tuple[Any, ...] = (
                p, freef, plan_ids, plan_lo, plan_width, rng, max_iterations, self._a0,
                self._mu, self._a_max, self._clip, self._max_change is not None,
                self._rotation, self._limits, FEASIBILITY_TOLERANCE, s.step_tolerance[0],
                s.step_tolerance[1], s.patience, s.min_iterations, s.average_last,
                *objective.kernel_arguments(), costs, last_ids)
        status, iterations, converged = _smd_kernels.smd_stage(*args)
        objective.raise_for_status(status, last_ids)
        final = objective.evaluate(p, last_ids)
        return OptimiseResult(p, final.cost, final.coverage, iterations, converged,
                              costs[:iterations].tolist(), final)


__all__ = ["ALL_FREE", "AXIS", "LIMB_FREE", "PARAM_KIND", "SMD", "TORSO_FREE", "TRANSLATION",
           "TWIST", "OptimiseResult", "Optimizer", "SMDSettings", "constrained_gradient",
           "gauss_newton_product"]
