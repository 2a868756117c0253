"""SMD (eqs. 2-6) and Levenberg-Marquardt on synthetic problems with known optima."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from service import skeleton as sk
from workers.tracker.limits import constrain, is_feasible
from workers.tracker.lm import LevenbergMarquardt
from workers.tracker.model import BodyModel
from workers.tracker.objective import Objective
from workers.tracker.sampling import TORSO_PARTS, DeterministicSampler, StochasticSampler
from workers.tracker.smd import (
    ALL_FREE,
    PARAM_KIND,
    SMD,
    TORSO_FREE,
    TWIST,
    SMDSettings,
    constrained_gradient,
    gauss_newton_product,
)


@dataclass(frozen=True)
class _Eval:
    cost: float
    gradient: np.ndarray
    rows: np.ndarray
    distances: np.ndarray
    voxel_index: np.ndarray
    vertex_ids: np.ndarray

    @property
    def coverage(self) -> float:
        return 1.0

    @property
    def matched(self) -> np.ndarray:
        return self.voxel_index >= 0


class _Quadratic:
    """F(p) = sum_j w_j (p_j - q_j)^2 / 2 with rows sqrt(w_j) e_j (H = rows^T rows)."""

    max_distance = 1.0

    def __init__(self, target: np.ndarray, weights: np.ndarray) -> None:
        self.target = target
        self.weights = weights

    def evaluate(self, params: np.ndarray, vertex_ids: np.ndarray) -> _Eval:
        d = params - self.target
        rows = np.diag(np.sqrt(self.weights))
        return _Eval(float(0.5 * (self.weights * d * d).sum()), self.weights * d, rows,
                     np.ones(24), np.zeros(24, dtype=np.int64), np.asarray(vertex_ids))


class _NoSampler:
    def draw(self, rng: np.random.Generator, parts: object) -> np.ndarray:
        return np.arange(3, dtype=np.int64)


def _quadratic_problem() -> tuple[_Quadratic, np.ndarray]:
    target = sk.spread_arms_params()
    target[0:3] = (0.1, -0.2, 0.9)
    start = target.copy()
    start[0:3] += (0.03, -0.02, 0.01)
    start[3:6] += (0.05, -0.04, 0.1)
    start[[20, 21]] += 0.1
    # Curvatures of the real problem's order: ~100 per m^2 translation, ~5 per rad^2 rotation.
    weights = np.where(PARAM_KIND == 0, 100.0, 5.0)
    return _Quadratic(target, weights), start


@pytest.mark.parametrize("lam", [0.0, 0.5])
def test_smd_converges_on_a_smooth_problem(lam: float) -> None:
    problem, start = _quadratic_problem()
    smd = SMD(SMDSettings(lam=lam, step_tolerance=(1e-8, 1e-8)))
    res = smd.minimise(problem, start, ALL_FREE, (),  # type: ignore[arg-type]
                       _NoSampler(), np.random.default_rng(0), 400)
    err = np.abs(res.params - problem.target)
    assert err[:3].max() < 1e-3
    assert err[3:].max() < 5e-3
    assert res.costs[-1] < 1e-3 * res.costs[0]


def test_smd_adapts_step_sizes_upwards_on_a_consistent_gradient() -> None:
    problem, start = _quadratic_problem()
    few = SMD(SMDSettings(mu=(0.0, 0.0, 0.0)))
    adapted = SMD()
    rng = np.random.default_rng(0)
    a = few.minimise(problem, start, ALL_FREE, (), _NoSampler(), rng, 30)  # type: ignore[arg-type]
    b = adapted.minimise(problem, start, ALL_FREE, (),  # type: ignore[arg-type]
                         _NoSampler(), rng, 30)
    assert b.cost < a.cost


class _Scaled:
    """``factor`` times another objective (its gradient scaled alike)."""

    max_distance = 1.0

    def __init__(self, inner: _Quadratic, factor: np.ndarray) -> None:
        self.inner = inner
        self.factor = factor

    def evaluate(self, params: np.ndarray, vertex_ids: np.ndarray) -> _Eval:
        ev = self.inner.evaluate(params, vertex_ids)
        return _Eval(ev.cost, ev.gradient * self.factor, ev.rows, ev.distances,
                     ev.voxel_index, ev.vertex_ids)


def _run(smd: SMD, problem: object, start: np.ndarray, iterations: int) -> np.ndarray:
    """The parameters after ``iterations`` of ``smd`` on a stand-in objective."""
    rng = np.random.default_rng(0)
    res = smd.minimise(problem, start, ALL_FREE, (), _NoSampler(), rng,  # type: ignore[arg-type]
                       iterations)
    return res.params


def test_step_scale_equals_scaling_the_gradient() -> None:
    # The all-parts stage's torso steps: SMD with step_scale r on F is SMD on r * grad F.
    problem, start = _quadratic_problem()
    scale = np.where(np.arange(24) < 6, 0.2, 1.0)
    scaled = _run(SMD(step_scale=scale), problem, start, 25)
    reference = _run(SMD(), _Scaled(problem, scale), start, 25)
    np.testing.assert_allclose(scaled, reference, rtol=1e-12, atol=1e-14)
    assert not np.allclose(scaled, _run(SMD(), problem, start, 25))
    with pytest.raises(ValueError, match="step_scale"):
        SMD(step_scale=np.zeros(24))


def test_the_result_averages_the_last_iterates() -> None:
    problem, start = _quadratic_problem()
    n, k = 12, 4
    plain = SMD(SMDSettings(average_last=1))
    iterates = [_run(plain, problem, start, i) for i in range(n - k + 1, n + 1)]
    averaged = _run(SMD(SMDSettings(average_last=k)), problem, start, n)
    np.testing.assert_allclose(averaged, np.mean(iterates, axis=0), rtol=1e-12, atol=1e-15)
    assert not np.allclose(averaged, iterates[-1])
    with pytest.raises(ValueError, match="average_last"):
        SMDSettings(average_last=0)


def test_constrained_gradient_reproduces_the_projected_step() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        p = constrain(sk.spread_arms_params() + rng.normal(0, 0.3, 24))
        g = rng.normal(0, 5.0, 24)
        a = rng.uniform(0.01, 0.2, 24)
        projected = constrain(p - a * g)
        gc = constrained_gradient(p, projected, a)
        np.testing.assert_allclose(p - a * gc, projected, atol=1e-12)
        # Where the projection changed nothing, g^c is the gradient itself.
        unchanged = np.isclose(projected, p - a * g, atol=1e-15, rtol=0)
        np.testing.assert_allclose(gc[unchanged], g[unchanged], rtol=1e-9, atol=1e-9)
    # A zero step size gives a zero constrained gradient, not a division by zero.
    zero = constrained_gradient(np.ones(24), np.ones(24), np.zeros(24))
    assert np.all(zero == 0.0)


def _reference_smd(problem: _Quadratic, start: np.ndarray, free: np.ndarray,
                   settings: SMDSettings, iterations: int) -> tuple[np.ndarray, list[float]]:
    """Eqs. (2)-(6) with lambda = 0 written out in numpy, one step at a time."""
    kind = PARAM_KIND
    mu = np.asarray(settings.mu)[kind]
    a = np.asarray(settings.initial_step)[kind] * free
    a_max = np.asarray(settings.max_step)[kind]
    assert settings.max_change is not None
    cap = np.where(kind == 0, settings.max_change[0], settings.max_change[1])
    p, v, costs = constrain(start), np.zeros(24), []
    for i in range(iterations):
        ev = problem.evaluate(p, np.arange(3))
        costs.append(ev.cost)
        g = ev.gradient * free
        if i > 0:
            a = np.minimum(a * np.maximum(0.5, 1.0 + mu * v * g), a_max)     # (3)
        projected = constrain(p - np.clip(a * g, -cap, cap))                  # (2), (5)
        v = a * constrained_gradient(p, projected, a)                         # (6), (4)
        p = projected
    return p, costs


def test_smd_iteration_kernel_equals_the_equations_written_out() -> None:
    # The lambda = 0 path runs one numba kernel per iteration; with the projection
    # (an elbow driven past its limit), the step clip and frozen parameters all active.
    problem, start = _quadratic_problem()
    problem.target[20] = 3.0
    problem.target[6:9] += (0.4, -0.3, 0.9)
    free = np.ones(24)
    free[[1, 4, 13]] = 0.0
    settings = SMDSettings(max_change=(0.01, 0.1), step_tolerance=(0.0, 0.0))
    res = SMD(settings).minimise(problem, start, free.astype(bool), (),  # type: ignore[arg-type]
                                 _NoSampler(), np.random.default_rng(0), 40)
    expected, costs = _reference_smd(problem, start, free, settings, 40)
    np.testing.assert_allclose(res.params, expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(res.costs, costs, rtol=1e-12)
    assert res.params[20] == pytest.approx(np.radians(150.0), abs=1e-6)
    assert res.params[1] == start[1] and res.params[13] == constrain(start)[13]
    wide = replace(settings, max_change=(1.0, 1.0))
    unclipped = SMD(wide).minimise(problem, start, free.astype(bool), (),  # type: ignore[arg-type]
                                   _NoSampler(), np.random.default_rng(0), 40)
    assert not np.allclose(unclipped.costs[:10], res.costs[:10])  # the clip was active


def test_smd_keeps_parameters_feasible() -> None:
    problem, start = _quadratic_problem()
    problem.target[20] = 3.0  # elbow beyond its 150 degree limit
    res = SMD().minimise(problem, start, ALL_FREE, (),  # type: ignore[arg-type]
                         _NoSampler(), np.random.default_rng(0), 100)
    assert is_feasible(res.params)
    assert res.params[20] == pytest.approx(np.radians(150.0), abs=1e-6)


def test_gauss_newton_product_matches_the_dense_matrix() -> None:
    rng = np.random.default_rng(0)
    rows = rng.normal(size=(30, 24))
    dist = rng.uniform(0.0, 0.05, 30)
    index = np.where(rng.random(30) < 0.8, 1, -1)
    ev = _Eval(0.0, rows.sum(0), rows, np.where(index >= 0, dist, np.inf), index,
               np.arange(30))
    v = rng.normal(size=24)
    w = np.where(index >= 0, 1.0 / np.maximum(dist, 0.01), 0.0)
    dense = (rows * w[:, None]).T @ rows
    product = gauss_newton_product(ev, v, 0.01)  # type: ignore[arg-type]
    np.testing.assert_allclose(product, np.asarray(dense @ v, dtype=np.float64), rtol=1e-12)


def test_twists_are_their_own_kind() -> None:
    assert list(np.flatnonzero(PARAM_KIND == TWIST)) == [8, 11, 14, 17]


@pytest.fixture(scope="module")
def model() -> BodyModel:
    return BodyModel()


def _voxelise(points: np.ndarray, size: float) -> np.ndarray:
    q = np.unique(np.floor(points / size).astype(np.int64), axis=0)
    return ((q + 0.5) * size).astype(np.float32)


@pytest.mark.parametrize("name", ["smd", "lm"])
def test_torso_returns_from_a_displacement(model: BodyModel, name: str) -> None:
    truth = sk.spread_arms_params((0.2, 0.1, 0.0))
    voxels = _voxelise(model.skin(truth, np.flatnonzero(model.surface_mask)), 0.02)
    objective = Objective(model, voxels, 0.02)
    start = truth.copy()
    start[0] += 0.03
    start[4] += np.radians(8.0)  # in the frontal plane, as in the paper's Fig. 6
    rng = np.random.default_rng(1)
    if name == "smd":
        res = SMD().minimise(objective, start, TORSO_FREE, TORSO_PARTS,
                             StochasticSampler(model), rng, 60)
    else:
        res = LevenbergMarquardt().minimise(objective, start, TORSO_FREE, TORSO_PARTS,
                                            DeterministicSampler(model), rng, 30)
    assert abs(res.params[0] - truth[0]) < 0.01
    assert abs(res.params[4] - truth[4]) < np.radians(2.0)
    assert np.all(res.params[6:] == constrain(start)[6:])  # only the torso moved
    assert res.cost < 0.012
