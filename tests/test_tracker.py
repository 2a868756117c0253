"""The tracker: objective and gradient, sampling, initialisation, colour, tracking, smoothing."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hulls import LIMB_INDEX, VOXEL, perfect_hull

from service import skeleton as sk
from service.calibration import Camera
from workers.synth.motions import procedural_motion
from workers.tracker.colour import ColourModel, ColourSettings, bgr_to_yuv, kmeans
from workers.tracker.mesh import PARTS, vertex_normals
from workers.tracker.model import BodyModel
from workers.tracker.nearest import VoxelGrid
from workers.tracker.objective import ColourSelection, Objective, offset_model
from workers.tracker.sampling import (
    DEFAULT_QUOTAS,
    LIMB_PARTS,
    DeterministicSampler,
    SamplingRules,
    StochasticSampler,
)
from workers.tracker.smd import ALL_FREE, SMD, SMDSettings
from workers.tracker.tracker import (
    LIMBS,
    ROTATION_SLICES,
    FrameResult,
    Limb,
    Tracker,
    TrackerSettings,
    TrajectorySmoother,
    end_extent,
    extrapolate_pose,
    farthest_points,
    final_step_scale,
    hull_target,
    limb_alternatives,
    mean_pose,
    nearest_rotation_vector,
    prediction_gains,
    reach_with_extreme,
    rotation_step,
    smooth_trajectory,
    smoothing_weights,
    spin_gains,
    swivel_limb,
    turn_body,
    turn_heading,
    two_link_ik,
    unexplained_voxels,
)


@pytest.fixture(scope="module")
def model() -> BodyModel:
    return BodyModel()


# -- objective ---------------------------------------------------------------------------------

@pytest.mark.parametrize("offset", [0.0, 0.5 * VOXEL])
def test_gradient_matches_finite_differences(model: BodyModel, offset: float) -> None:
    rng = np.random.default_rng(0)
    truth = sk.spread_arms_params((0.1, 0.2, 0.0))
    fitted = offset_model(model, offset)
    objective = Objective(fitted, perfect_hull(model, truth), VOXEL)
    ids = StochasticSampler(model).draw(rng, ("torso", *LIMB_PARTS))
    p = truth + rng.normal(0.0, 0.03, 24)
    ev = objective.evaluate(p, ids)
    assert ev.coverage == 1.0
    targets = objective.voxels[ev.voxel_index]

    def fixed_match_sum(q: np.ndarray) -> float:
        # Eq. (1) with the closest voxels held at those of p (the gradient's definition),
        # the offset surface skinned independently of the kernel's Jacobian.
        return float(np.linalg.norm(fitted.skin(q, ids) - targets, axis=1).sum())

    eps = 1e-6
    fd = np.array([(fixed_match_sum(p + eps * e) - fixed_match_sum(p - eps * e)) / (2 * eps)
                   for e in np.eye(24)])
    np.testing.assert_allclose(ev.gradient, fd, rtol=1e-5, atol=1e-6)
    # The kernel's rows against a plain numpy reference.
    points, jac = fitted.skin_with_jacobian(p, ids)
    unit = (points - targets) / np.linalg.norm(points - targets, axis=1)[:, None]
    np.testing.assert_allclose(ev.rows, np.einsum("nij,ni->nj", jac, unit), atol=1e-12)
    assert ev.cost == pytest.approx(np.linalg.norm(points - targets, axis=1).mean())


@pytest.mark.parametrize("colour", [False, True])
def test_fused_evaluation_equals_skinning_search_and_rows_apart(model: BodyModel,
                                                                 colour: bool) -> None:
    # Objective.evaluate runs skinning, the closest-voxel search and the rows in one
    # kernel; the reference composes the public, separately tested pieces.
    rng = np.random.default_rng(11)
    truth = sk.spread_arms_params((0.1, -0.1, 0.0))
    fitted = offset_model(model, 0.5 * VOXEL)
    voxels = perfect_hull(model, truth)
    selection = None
    if colour:
        classes = rng.integers(0, 3, model.n_vertices)
        selection = ColourSelection(classes, rng.random((len(voxels), 3)) < 0.6)
    objective = Objective(fitted, voxels, VOXEL, max_distance=0.05, colour=selection)
    ids = StochasticSampler(model).draw(rng, ("torso", *LIMB_PARTS))
    p = truth + rng.normal(0.0, 0.05, 24)
    ev = objective.evaluate(p, ids)
    points, jac = fitted.skin_with_jacobian(p, ids)
    grid = VoxelGrid(voxels, cell_size=2.0 * VOXEL)
    if selection is None:
        index, dist = grid.nearest(points, max_distance=0.05)
    else:
        index, dist = grid.nearest(points, classes=selection.vertex_class[ids],
                                   compatible=selection.compatible, max_distance=0.05)
    assert 0 < np.count_nonzero(index < 0) < len(ids)  # unmatched samples on both paths
    np.testing.assert_array_equal(ev.voxel_index, index)
    np.testing.assert_array_equal(ev.distances, dist)
    np.testing.assert_allclose(ev.points, points, rtol=0, atol=1e-15)
    matched = index >= 0
    unit = np.zeros_like(points)
    unit[matched] = (points[matched] - grid.voxels[index[matched]]) / dist[matched, None]
    rows = np.einsum("nij,ni->nj", jac, unit)
    np.testing.assert_allclose(ev.rows, rows, atol=1e-12)
    np.testing.assert_allclose(ev.gradient, rows.sum(axis=0), atol=1e-12)
    assert ev.cost == pytest.approx(np.where(matched, dist, 0.05).mean(), rel=1e-12)
    bad = p.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        objective.evaluate(bad, ids)
    with pytest.raises(ValueError, match="vertex_ids must lie"):
        objective.evaluate(p, np.array([0, model.n_vertices]))
    with pytest.raises(ValueError, match="integers"):
        objective.evaluate(p, ids.astype(float))
    if selection is not None:
        unclassed = ColourSelection(np.full(model.n_vertices, -1), selection.compatible)
        with pytest.raises(ValueError, match="colour class"):
            Objective(fitted, voxels, VOXEL, colour=unclassed).evaluate(p, ids)


class _Delegating:
    """A sampler that is no StochasticSampler (SMD then iterates in Python)."""

    def __init__(self, inner: StochasticSampler) -> None:
        self.inner = inner

    def draw(self, rng: np.random.Generator, parts: Any) -> np.ndarray:
        return self.inner.draw(rng, parts)


@pytest.mark.parametrize("average_last", [1, 5])
def test_whole_stage_kernel_equals_the_iteration_by_iteration_loop(model: BodyModel,
                                                                   average_last: int) -> None:
    # SMD runs a stage in one kernel call when the sampler is stochastic; the same
    # draws from the same generator and the same steps as the Python loop around
    # the per-iteration kernels (itself tested against SMD's equations in test_smd).
    truth = sk.spread_arms_params((0.05, 0.0, 0.3))
    fitted = offset_model(model, 0.5 * VOXEL)
    objective = Objective(fitted, perfect_hull(model, truth), VOXEL)
    start = truth + np.random.default_rng(2).normal(0.0, 0.04, 24)
    sampler = StochasticSampler(model)
    smd = SMD(SMDSettings(average_last=average_last, max_change=(0.02, 0.05)))
    parts = ("torso", *LIMB_PARTS)
    fast = smd.minimise(objective, start, ALL_FREE, parts, sampler, np.random.default_rng(7), 30)
    slow = smd.minimise(objective, start, ALL_FREE, parts, _Delegating(sampler),
                        np.random.default_rng(7), 30)
    assert fast.iterations == slow.iterations and fast.converged == slow.converged
    np.testing.assert_allclose(fast.params, slow.params, rtol=0, atol=1e-13)
    np.testing.assert_allclose(fast.costs, slow.costs, rtol=1e-12)
    assert fast.last is not None and slow.last is not None
    np.testing.assert_array_equal(fast.last.vertex_ids, slow.last.vertex_ids)
    assert fast.cost == pytest.approx(slow.cost, rel=1e-12)
    assert fast.cost < 0.5 * fast.costs[0]                      # it did optimise
    # Converging early stops both at the same iteration.
    loose = SMD(SMDSettings(step_tolerance=(1.0, 1.0), min_iterations=4))
    early = loose.minimise(objective, truth, ALL_FREE, parts, sampler, np.random.default_rng(1), 30)
    assert early.converged and early.iterations == 4


def test_inside_weight_scales_the_gradient_of_samples_inside_the_hull(model: BodyModel) -> None:
    rng = np.random.default_rng(4)
    truth = sk.spread_arms_params((0.0, 0.1, 0.0))
    ids = StochasticSampler(model).draw(rng, ("torso", *LIMB_PARTS))
    # A hull 3 cm outside the model: every matched vertex is inside; 3 cm inside: none.
    fat = Objective(model, perfect_hull(offset_model(model, 0.03), truth), VOXEL)
    thin = Objective(model, perfect_hull(offset_model(model, -0.03), truth), VOXEL)
    assert fat.inside(truth, ids).mean() > 0.95
    assert thin.inside(truth, ids).mean() < 0.05
    # The weighted gradient against finite differences of the weighted fixed-match sum.
    w_in = 0.3
    objective = Objective(model, perfect_hull(model, truth), VOXEL, inside_weight=w_in)
    p = truth + rng.normal(0.0, 0.02, 24)
    ev = objective.evaluate(p, ids)
    inside = objective.inside(p, ids)
    assert 0.2 < inside.mean() < 0.8
    weights = np.where(inside, w_in, 1.0)
    targets = objective.voxels[ev.voxel_index]

    def weighted_sum(q: np.ndarray) -> float:
        return float((weights * np.linalg.norm(model.skin(q, ids) - targets, axis=1)).sum())

    eps = 1e-6
    fd = np.array([(weighted_sum(p + eps * e) - weighted_sum(p - eps * e)) / (2 * eps)
                   for e in np.eye(24)])
    np.testing.assert_allclose(ev.gradient, fd, rtol=1e-5, atol=1e-6)
    # The reported cost stays the plain mean distance.
    assert ev.cost == pytest.approx(np.linalg.norm(ev.points - targets, axis=1).mean())


def test_offset_model_moves_the_surface_along_its_normals(model: BodyModel) -> None:
    d = 0.011
    fitted = offset_model(model, d)
    build = model.build_params
    normals = vertex_normals(model.build_vertices, model.faces)
    # In the build pose every segment is at its build transform: exactly d along the normal.
    np.testing.assert_allclose(fitted.skin(build) - model.skin(build), d * normals, atol=1e-12)
    # Posed: the skeleton is the model's, and the surface sits about d outside it.
    p = sk.spread_arms_params((0.3, -0.2, 0.1))
    p[[20, 22]] = (1.0, 0.8)
    np.testing.assert_array_equal(fitted.joint_array(p), model.joint_array(p))
    shift = fitted.skin(p) - model.skin(p)
    posed_normals = model.normals(p)
    along = np.einsum("ij,ij->i", shift, posed_normals)[model.surface_mask]
    assert np.median(along) == pytest.approx(d, abs=1e-4)
    assert np.percentile(along, 5) > 0.8 * d
    assert offset_model(model, 0.0) is model
    with pytest.raises(ValueError, match="distance"):
        offset_model(model, math.nan)


def test_unmatched_samples_cost_max_distance_and_no_gradient(model: BodyModel) -> None:
    truth = sk.spread_arms_params()
    objective = Objective(model, perfect_hull(model, truth), VOXEL, max_distance=0.1)
    ids = model.vertices_of_part("l_hand")[:20]
    far = truth.copy()
    far[0] += 1.0
    ev = objective.evaluate(far, ids)
    assert ev.coverage == 0.0
    assert ev.cost == pytest.approx(0.1)
    assert np.all(ev.gradient == 0.0)


# -- sampling ----------------------------------------------------------------------------------

def test_sampling_quotas_rules_and_determinism(model: BodyModel) -> None:
    sampler = StochasticSampler(model)
    parts = PARTS
    a = sampler.draw(np.random.default_rng(5), parts)
    b = sampler.draw(np.random.default_rng(5), parts)
    c = sampler.draw(np.random.default_rng(6), parts)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    labels = model.part_of_vertex[a]
    for i, name in enumerate(PARTS):
        assert np.count_nonzero(labels == i) == DEFAULT_QUOTAS[name]
    for name in LIMB_PARTS:
        if name != "head":
            assert 5 <= DEFAULT_QUOTAS[name] <= 15
    assert np.all(model.surface_mask[a])
    assert np.all(model.junction_distance[a] >= SamplingRules().min_junction_distance)
    assert len(np.unique(a)) == len(a)
    # Stratified: each quota run of a part gets exactly one sample, so the hand's tip is hit.
    frac = model.part_fraction[a[labels == PARTS.index("l_forearm")]]
    assert frac.min() < 0.2 and frac.max() > 0.8


def test_soles_are_not_sampled(model: BodyModel) -> None:
    normals_z = vertex_normals(model.build_vertices, model.faces)[:, 2]
    feet = ("l_foot", "r_foot")
    kept = StochasticSampler(model).draw(np.random.default_rng(0), feet)
    for seed in range(1, 6):
        kept = np.concatenate([kept, StochasticSampler(model).draw(
            np.random.default_rng(seed), feet)])
    assert normals_z[kept].min() >= -SamplingRules().sole_normal  # type: ignore[operator]
    with_soles = StochasticSampler(model, SamplingRules(sole_normal=None))
    candidates = np.concatenate([with_soles.candidates(f) for f in feet])
    assert np.count_nonzero(normals_z[candidates] < -0.5) > 20


def test_stochastic_sampler_changes_and_deterministic_sampler_does_not(model: BodyModel) -> None:
    rng = np.random.default_rng(0)
    stochastic = StochasticSampler(model)
    fixed = DeterministicSampler(model)
    s1, s2 = stochastic.draw(rng, LIMB_PARTS), stochastic.draw(rng, LIMB_PARTS)
    d1, d2 = fixed.draw(rng, LIMB_PARTS), fixed.draw(rng, LIMB_PARTS)
    assert not np.array_equal(s1, s2)
    np.testing.assert_array_equal(d1, d2)
    fixed.reset()
    assert not np.array_equal(fixed.draw(rng, LIMB_PARTS), d1)
    with pytest.raises(ValueError, match="unknown body part"):
        SamplingRules({"tail": 3})


# -- tracking ----------------------------------------------------------------------------------

@pytest.mark.parametrize("optimizer", ["smd", "lm"])
def test_tracks_perfect_synthetic_data(model: BodyModel, optimizer: str) -> None:
    n = 20
    truth = procedural_motion("arm_raise", n, 30.0)
    tracker = Tracker(model, truth[0], TrackerSettings(optimizer=optimizer),
                      rng=np.random.default_rng(0))
    errors = []
    for i in range(1, n):
        r = tracker.track(i, perfect_hull(model, truth[i]), VOXEL)
        assert not r.lost
        e = np.linalg.norm(model.joint_array(r.params)[LIMB_INDEX]
                           - model.joint_array(truth[i])[LIMB_INDEX], axis=1)
        errors.append(e)
    errors_mm = np.array(errors) * 1e3
    assert errors_mm.mean() < 30.0
    assert errors_mm.max() < 150.0


def test_all_parts_stage_keeps_a_static_subject(model: BodyModel) -> None:
    # Voxel centres half a voxel outside the surface (as a hull's are), a static spread pose:
    # with the offset surface and the all-parts stage the torso must not drift.
    truth = sk.spread_arms_params((0.1, -0.1, 0.4))
    voxels = perfect_hull(offset_model(model, 0.5 * VOXEL), truth)
    settings = TrackerSettings()
    assert settings.final_iterations > 0 and settings.surface_offset == 0.5
    assert settings.smd.average_last == 5
    tracker = Tracker(model, truth, settings, rng=np.random.default_rng(2))
    errors = []
    for i in range(1, 16):
        r = tracker.track(i, voxels, VOXEL)
        assert not r.lost
        errors.append(np.linalg.norm(model.joint_array(r.params)[LIMB_INDEX]
                                     - model.joint_array(truth)[LIMB_INDEX], axis=1))
    # Measured over seeds 2-9: mean 5.8-7.1 mm, max 13-26 mm, the pelvis within 8 mm
    # (without the iterate averaging single frames had an ankle 69 mm off).
    assert np.mean(errors) < 0.009
    assert np.max(errors) < 0.040
    assert np.linalg.norm(tracker.current[:3] - truth[:3]) < 0.012


@pytest.mark.parametrize("ratio", [None, 1.5])
def test_an_all_parts_stage_that_makes_the_fit_worse_is_dropped(model: BodyModel,
                                                                 ratio: float | None) -> None:
    # A third stage whose torso steps overshoot (5 times the default's) throws the body
    # off a perfect hull; with the revert the frame keeps the limb stage's fit.
    truth = sk.spread_arms_params((0.1, -0.1, 0.4))
    voxels = perfect_hull(offset_model(model, 0.5 * VOXEL), truth)
    settings = TrackerSettings(final_torso_scale=5.0, lead_iterations=0,
                               final_revert_ratio=ratio)
    tracker = Tracker(model, truth, settings, rng=np.random.default_rng(0))
    r = tracker.track(1, voxels, VOXEL)
    if ratio is None:
        assert r.lost and r.cost > 0.08          # measured 93-112 mm over seeds 0-2
    else:
        error = np.linalg.norm(model.joint_array(r.params)[LIMB_INDEX]
                               - model.joint_array(truth)[LIMB_INDEX], axis=1)
        assert not r.lost and error.mean() < 0.01    # measured 3.6-5.6 mm
    with pytest.raises(ValueError, match="final_revert_ratio"):
        TrackerSettings(final_revert_ratio=0.9)


def test_final_stage_scales_the_torso_steps_by_the_quotas() -> None:
    scale = final_step_scale(TrackerSettings(final_torso_scale=None))
    total = sum(DEFAULT_QUOTAS.values())
    np.testing.assert_allclose(scale[:6], DEFAULT_QUOTAS["torso"] / total)
    np.testing.assert_allclose(scale[6:], 1.0)
    np.testing.assert_allclose(final_step_scale(TrackerSettings(final_torso_scale=0.3))[:6], 0.3)


def test_lost_when_the_subject_vanishes(model: BodyModel) -> None:
    truth = sk.spread_arms_params()
    tracker = Tracker(model, truth, rng=np.random.default_rng(0))
    elsewhere = perfect_hull(model, truth) + np.array([3.0, 0.0, 0.0], dtype=np.float32)
    r = tracker.track(1, elsewhere, VOXEL)
    assert r.lost
    np.testing.assert_array_equal(r.params, tracker.current)
    assert tracker.track(2, np.zeros((0, 3), np.float32), VOXEL).lost
    assert not tracker.track(3, perfect_hull(model, truth), VOXEL).lost
    assert tracker.lost_run == 0


def test_turn_body_turns_every_joint_about_the_pelvis(model: BodyModel) -> None:
    p = procedural_motion("kick", 30, 30.0, position=(0.3, -0.2), heading=0.4)[12]
    turned = turn_body(p, 2.5)
    before, after = model.joints(p), model.joints(turned)
    pelvis = before["pelvis"]
    c, s = math.cos(2.5), math.sin(2.5)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    for name, joint in before.items():
        np.testing.assert_allclose(after[name], pelvis + rz @ (joint - pelvis), atol=1e-9)
    np.testing.assert_array_equal(turn_body(p, 0.0), p)
    with pytest.raises(ValueError, match="shape"):
        turn_body(p[:6], 1.0)


@pytest.mark.parametrize("headings", [1, 8])
def test_recovery_after_a_lost_frame_finds_a_body_turned_away(model: BodyModel,
                                                               headings: int) -> None:
    # The cartwheel case (docs/tracker.md, "Session 12"): while the track was lost the
    # subject turned; the last good pose faces 150 degrees away from the body in the hull.
    # An asymmetric pose (a kick, one arm forward), so that no turned body fits as well.
    truth = procedural_motion("kick", 30, 30.0, heading=0.3)[10]
    truth[sk.R_SHOULDER] = (0.0, -1.0, 0.0)
    tracker = Tracker(model, turn_body(truth, math.radians(150.0)),
                      TrackerSettings(recovery_headings=headings), rng=np.random.default_rng(3))
    tracker.lost_run = 1
    r = tracker.track(1, perfect_hull(model, truth), VOXEL)
    got, want = model.joints(r.params), model.joints(truth)
    error = np.mean([np.linalg.norm(got[n] - want[n]) for n in sk.LIMB_JOINTS])
    if headings == 1:
        assert error > 0.2        # the wider search from the last pose alone stays turned
    else:
        assert not r.lost and error < 0.03
    with pytest.raises(ValueError, match="recovery_headings"):
        TrackerSettings(recovery_headings=0)


def _result(frame: int, value: float, lost: bool = False) -> FrameResult:
    return FrameResult(frame, np.full(24, value), 0.0, 1.0, 1, lost, 0.0)


def test_streaming_smoother_equals_the_offline_filter() -> None:
    values = [0.0, 1.0, 5.0, 2.0, 7.0, 3.0, 3.0, 9.0]
    results = [_result(i, v, lost=(i == 4)) for i, v in enumerate(values)]
    smoother = TrajectorySmoother(5)
    streamed = []
    for k, r in enumerate(results):
        out = smoother.push(r)
        # Two frames of delay: frame k - 2 comes out when frame k goes in.
        assert [o.frame for o in out] == ([k - 2] if k >= 2 else [])
        streamed += out
    streamed += smoother.flush()
    offline = smooth_trajectory(results, 5)
    assert [r.frame for r in streamed] == list(range(len(values)))
    for a, b in zip(streamed, offline, strict=True):
        np.testing.assert_array_equal(a.params, b.params)
    # The slow reference for the translation (a plain mean): each tracked frame's window
    # of up to two frames either side, cut at the ends, its lost frames left out.
    for i, r in enumerate(offline):
        window = [values[j] for j in range(max(0, i - 2), min(len(values), i + 3))
                  if j != 4] if i != 4 else [values[4]]
        np.testing.assert_allclose(r.params[:3], np.mean(window))
    # Frame 2 averages 0, 1, 5, 2 (frame 4 is lost and left out); the lost frame passes through.
    assert streamed[2].params[0] == pytest.approx(2.0)
    assert streamed[4].params[0] == 7.0
    assert streamed[0].params[0] == pytest.approx(2.0)
    assert TrajectorySmoother(1).push(results[1])[0].params[0] == 1.0


def test_binomial_smoother_weights_frames_by_their_offset() -> None:
    values = [0.0, 1.0, 5.0, 2.0, 7.0, 3.0, 3.0, 9.0]
    results = [_result(i, v, lost=(i == 4)) for i, v in enumerate(values)]
    weights = smoothing_weights(5, "binomial")
    np.testing.assert_array_equal(weights, [1.0, 4.0, 6.0, 4.0, 1.0])
    np.testing.assert_array_equal(smoothing_weights(3, "mean"), [1.0, 1.0, 1.0])
    smoother = TrajectorySmoother(5, "binomial")
    streamed = [o for r in results for o in smoother.push(r)] + smoother.flush()
    offline = smooth_trajectory(results, 5, "binomial")
    for a, b in zip(streamed, offline, strict=True):
        np.testing.assert_array_equal(a.params, b.params)
    # The slow reference: each tracked frame's neighbours up to two away, cut at the ends,
    # lost frames left out, each with the weight of its offset, normalised.
    for i, r in enumerate(offline):
        if i == 4:
            assert r.params[0] == 7.0         # the lost frame passes through
            continue
        near = [j for j in range(max(0, i - 2), min(len(values), i + 3)) if j != 4]
        w = np.array([weights[j - i + 2] for j in near])
        np.testing.assert_allclose(r.params[:3], w @ np.array([values[j] for j in near])
                                   / w.sum())
    # Frame 0 (cut at the start): (6 * 0 + 4 * 1 + 1 * 5) / 11.
    assert offline[0].params[0] == pytest.approx(9.0 / 11.0)
    # A constant velocity is kept by either kernel; a one-frame spike of 1 keeps 6/16 of
    # itself with binomial weights and 1/5 with the plain mean.
    ramp = [_result(i, 0.1 * i) for i in range(9)]
    spike = [_result(i, float(i == 4)) for i in range(9)]
    for kernel, kept in (("binomial", 6.0 / 16.0), ("mean", 0.2)):
        for r in smooth_trajectory(ramp, 5, kernel)[2:-2]:
            np.testing.assert_allclose(r.params[:3], 0.1 * r.frame, atol=1e-12)
        assert smooth_trajectory(spike, 5, kernel)[4].params[0] == pytest.approx(kept)
    with pytest.raises(ValueError, match="kernel"):
        TrajectorySmoother(5, "gaussian")
    with pytest.raises(ValueError, match="width"):
        smoothing_weights(4, "binomial")
    with pytest.raises(ValueError, match="smoothing_kernel"):
        TrackerSettings(smoothing_kernel="median")


def test_nearest_rotation_vector_keeps_the_rotation_and_takes_the_closest_chart() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        theta = rng.uniform(0.0, math.pi)
        ref = axis * (theta + 2.0 * math.pi * int(rng.integers(-2, 3))) + rng.normal(0, 0.3, 3)
        got = nearest_rotation_vector(axis * theta, ref)
        np.testing.assert_allclose(sk.rotation_matrix(got), sk.rotation_matrix(axis * theta),
                                   atol=1e-12)
        # Brute force over the equivalent vectors u (theta + 2 pi k), |k| <= 3.
        brute = min((axis * (theta + 2.0 * math.pi * k) for k in range(-3, 4)),
                    key=lambda c: float(np.sum((c - ref) ** 2)))
        np.testing.assert_allclose(got, brute, atol=1e-12)
        np.testing.assert_allclose(got, _nearest_chart_reference(axis * theta, ref), atol=1e-12)
    # The identity next to a reference near a full turn stays near it.
    near_turn = np.array([0.0, 0.0, 2.0 * math.pi - 0.01])
    np.testing.assert_allclose(nearest_rotation_vector(np.zeros(3), near_turn),
                               [0.0, 0.0, 2.0 * math.pi], atol=1e-12)
    np.testing.assert_array_equal(nearest_rotation_vector(np.zeros(3), np.zeros(3)), 0.0)
    with pytest.raises(ValueError, match="shape"):
        nearest_rotation_vector(np.zeros(3), np.zeros(4))


def _nearest_chart_reference(v: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Slow and plain: the vectors lie on the axis' line, 2 pi apart; the nearest is the one
    whose position along the line is nearest the reference's projection onto it."""
    theta = float(np.linalg.norm(v))
    if theta > 1e-12:
        axis = v / theta
    else:
        r = float(np.linalg.norm(ref))
        if r < 1e-12:
            return v.copy()
        axis, theta = ref / r, 0.0
    k = round((float(axis @ ref) - theta) / (2.0 * math.pi))
    return np.asarray(axis * (theta + 2.0 * math.pi * k), dtype=np.float64)


def _rotation_step_reference(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """Slow and plain: numpy's matrices through the skeleton's Rodrigues and log map."""
    return sk.axis_angle(sk.rotation_matrix(after) @ sk.rotation_matrix(before).T)


def _extrapolate_reference(cur: np.ndarray, prev: np.ndarray, g: np.ndarray) -> np.ndarray:
    out = cur + g * (cur - prev)
    for part in ROTATION_SLICES:
        step = g[part] * _rotation_step_reference(prev[part], cur[part])
        out[part] = _nearest_chart_reference(
            sk.axis_angle(sk.rotation_matrix(step) @ sk.rotation_matrix(cur[part])), cur[part])
    return out


def _mean_pose_reference(p: np.ndarray, centre: int,
                         weights: np.ndarray | None = None) -> np.ndarray:
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    out = w @ p
    for part in ROTATION_SLICES:
        anchor = sk.rotation_matrix(p[centre, part])
        delta = w @ np.array([sk.axis_angle(anchor.T @ sk.rotation_matrix(q[part]))
                              for q in p])
        out[part] = _nearest_chart_reference(
            sk.axis_angle(anchor @ sk.rotation_matrix(delta)), p[centre, part])
    return out


def _awkward_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Axis-angle vectors (n, 3): random ones, and ones at zero, near zero, at and near a
    half turn and past it (the kernels' branches)."""
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.choice([0.0, 1e-13, 1e-7, 0.5, 2.0, math.pi - 1e-8, math.pi, math.pi + 1e-3,
                         4.0, 2.0 * math.pi - 0.01, 7.5], size=n)
    angles = np.where(rng.random(n) < 0.5, angles, rng.uniform(0.0, 2.0 * math.pi, n))
    return axes * angles[:, None]


def test_rotation_kernels_match_the_plain_numpy_reference() -> None:
    rng = np.random.default_rng(7)
    for _ in range(300):
        a, b = _awkward_rotations(rng, 2)
        if rng.random() < 0.3:
            b = a + rng.normal(0.0, 1e-9, 3)     # no step, or nearly none
        np.testing.assert_allclose(rotation_step(a, b), _rotation_step_reference(a, b),
                                   atol=1e-9)
        poses = rng.normal(0.0, 0.4, (2, sk.N_PARAMS))
        for i, part in enumerate(ROTATION_SLICES):
            poses[:, part] = _awkward_rotations(rng, 2)
            if i % 2:
                poses[1, part] = poses[0, part] + rng.normal(0.0, 0.05, 3)
        gains = rng.uniform(0.0, 1.0, sk.N_PARAMS)
        np.testing.assert_allclose(extrapolate_pose(poses[0], poses[1], gains),
                                   _extrapolate_reference(poses[0], poses[1], gains),
                                   atol=1e-9)
        window = rng.normal(0.0, 0.4, (5, sk.N_PARAMS))
        for part in ROTATION_SLICES:
            base = _awkward_rotations(rng, 1)[0]
            window[:, part] = base + rng.normal(0.0, 0.05, (5, 3))
        centre = int(rng.integers(-5, 5))
        np.testing.assert_allclose(mean_pose(window, centre),
                                   _mean_pose_reference(window, centre), atol=1e-9)
        weights = rng.uniform(0.1, 6.0, 5)
        np.testing.assert_allclose(mean_pose(window, centre, weights),
                                   _mean_pose_reference(window, centre, weights), atol=1e-9)
    # The log map's branches, directly: a half turn (the axis from R + I), next to one,
    # nothing, next to nothing. Next to a half turn the log map is ill-conditioned in any
    # implementation (sin theta ~ 1e-5 from an angle known to 1e-11: both are 2e-6 off the
    # matrix), hence the tolerance there.
    for angle in (math.pi, math.pi - 1e-8, math.pi - 1e-5, 0.0, 1e-10, 1e-6):
        for axis in [*np.eye(3).tolist(), [0.6, -0.8, 0.0], [-0.48, 0.6, 0.64]]:
            v = np.asarray(axis) * angle
            np.testing.assert_allclose(rotation_step(np.zeros(3), v),
                                       _rotation_step_reference(np.zeros(3), v),
                                       atol=1e-5 if angle > 3.0 else 1e-12)
    with pytest.raises(ValueError, match="shape"):
        extrapolate_pose(np.zeros(24), np.zeros(23), np.zeros(24))
    with pytest.raises(ValueError, match="shape"):
        rotation_step(np.zeros(3), np.zeros((3, 1)))
    for bad in ([1.0, 1.0], [1.0, 0.0, 1.0], [1.0, np.nan, 1.0]):
        with pytest.raises(ValueError, match="weights"):
            mean_pose(np.zeros((3, 24)), 1, bad)


def test_mean_pose_averages_rotations_as_rotations() -> None:
    rng = np.random.default_rng(1)
    centre = rng.normal(0.0, 0.4, sk.N_PARAMS)
    centre[sk.R_SHOULDER] = [0.05, -3.12, 0.05]      # an arm raised by about a half turn
    deltas = rng.normal(0.0, 0.05, (5, 5, 3))        # per pose, per rotation: local steps
    poses = np.repeat(centre[None], 5, axis=0)
    poses[:, :3] += rng.normal(0.0, 0.02, (5, 3))
    for i in range(5):
        for j, part in enumerate(ROTATION_SLICES):
            rotation = sk.rotation_matrix(centre[part]) @ sk.rotation_matrix(deltas[i, j])
            poses[i, part] = sk.axis_angle(rotation)      # angle in [0, pi]: charts mixed
    got = mean_pose(poses, 2)
    np.testing.assert_allclose(got[:3], poses[:, :3].mean(axis=0), atol=1e-12)
    for j, part in enumerate(ROTATION_SLICES):
        # The reference from the known steps: R_i = C exp(d_i), so the rotations' mean is
        # C exp(mean d_i) up to second order in the steps (0.05 rad: ~3e-3).
        want = sk.rotation_matrix(centre[part]) @ sk.rotation_matrix(deltas[:, j].mean(axis=0))
        np.testing.assert_allclose(sk.rotation_matrix(got[part]), want, atol=5e-3)
        assert np.linalg.norm(got[part] - poses[2, part]) < 0.5     # the centre's chart
    # The shoulder's vectors lie in two charts (|v| > pi wrapped), the numbers' mean is no
    # nearby rotation; the rotations' mean is.
    angles = [np.linalg.norm(q[sk.R_SHOULDER]) for q in poses]
    assert min(q[sk.R_SHOULDER] @ centre[sk.R_SHOULDER] for q in poses) < 0.0   # mixed
    naive = sk.rotation_matrix(poses[:, sk.R_SHOULDER].mean(axis=0))
    ours = sk.rotation_matrix(got[sk.R_SHOULDER])
    truth = sk.rotation_matrix(centre[sk.R_SHOULDER])
    assert max(angles) <= math.pi + 1e-12
    assert np.linalg.norm(ours - truth) < 0.1 < np.linalg.norm(naive - truth)


def test_smoother_keeps_a_raised_arm_whose_twist_jumps() -> None:
    """An arm over the head fitted with twists 90 degrees apart in neighbouring frames."""
    model = BodyModel()
    base = np.zeros(sk.N_PARAMS)
    base[2] = 0.95
    base[sk.R_SHOULDER] = [0.0, -2.7, 0.0]             # raised sideways past the head
    arm_axis = model.joint_array(base)[sk.ALL_JOINTS.index("r_elbow")] \
        - model.joint_array(base)[sk.ALL_JOINTS.index("r_shoulder")]
    arm_axis /= np.linalg.norm(arm_axis)
    results = []
    for i, turn in enumerate([0.0, 0.0, 1.6, 0.0, 1.6]):
        p = base.copy()
        # The same arm direction, twisted about the arm's own axis (world frame).
        rotation = sk.rotation_matrix(arm_axis * turn) @ sk.rotation_matrix(base[sk.R_SHOULDER])
        p[sk.R_SHOULDER] = sk.axis_angle(rotation)
        results.append(FrameResult(i, p, 0.0, 1.0, 1, False, 0.0))
    wrist = sk.ALL_JOINTS.index("r_wrist")
    want = model.joint_array(base)[wrist]
    for r in results:           # every frame has its wrist where the base pose has it
        np.testing.assert_allclose(model.joint_array(r.params)[wrist], want, atol=1e-9)
    smoothed = smooth_trajectory(results, 5)[2]
    naive = np.mean([r.params for r in results], axis=0)
    assert np.linalg.norm(model.joint_array(smoothed.params)[wrist] - want) < 0.01
    assert np.linalg.norm(model.joint_array(naive)[wrist] - want) > 0.1


# -- colour ------------------------------------------------------------------------------------

def test_kmeans_separates_clusters() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(0, 1, (50, 3))
    b = rng.normal(40, 1, (60, 3))
    centres, labels = kmeans(np.vstack([a, b]), 2, rng)
    assert len(set(labels[:50])) == 1 and len(set(labels[50:])) == 1
    assert labels[0] != labels[-1]
    assert sorted(np.round(centres[:, 0] / 40).astype(int)) == [0, 1]


def test_mahalanobis_distances_match_a_per_voxel_reference() -> None:
    rng = np.random.default_rng(3)
    k = 4
    A = rng.normal(size=(k, 3, 3))
    covs = A @ A.transpose(0, 2, 1) + 10.0 * np.eye(3)
    cm = ColourModel(np.zeros(10, dtype=np.int64), rng.uniform(0, 255, (k, 3)), covs,
                     ColourSettings())
    colours = rng.integers(0, 256, (50, 3)).astype(np.uint8)
    yuv = bgr_to_yuv(colours)
    expected = np.array([[(y - cm.means[c]) @ np.linalg.inv(covs[c]) @ (y - cm.means[c])
                          for c in range(k)] for y in yuv])
    np.testing.assert_allclose(cm.mahalanobis2(colours), expected, rtol=1e-10)
    # The selection kernel against the same per-voxel reference, at thresholds that split
    # the distances (uint8 colours, and float ones as given).
    for threshold in np.quantile(expected, [0.1, 0.5, 0.9]):
        cm.settings = ColourSettings(threshold=float(threshold))
        np.testing.assert_array_equal(cm.selection(colours).compatible, expected < threshold)
        np.testing.assert_array_equal(cm.selection(colours.astype(np.float32)).compatible,
                                      expected < threshold)
    with pytest.raises(ValueError, match="shape"):
        cm.selection(colours[:, :2])


def test_colour_model_selects_voxels_of_the_vertex_colour(model: BodyModel) -> None:
    truth = sk.spread_arms_params()
    voxels = perfect_hull(model, truth)
    # Arms green, everything else red (BGR).
    ids = np.flatnonzero(model.surface_mask)
    points = model.skin(truth, ids)
    arm = np.isin(model.part_of_vertex[ids], [PARTS.index(p) for p in PARTS if "arm" in p
                                               or "hand" in p])
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(points).query(voxels)
    colours = np.where(arm[nearest][:, None], [[0, 200, 0]], [[0, 0, 200]]).astype(np.uint8)
    cm = ColourModel.from_initialisation(model, truth, voxels, colours, np.random.default_rng(0),
                                         ColourSettings(max_drift=math.inf))
    sel = cm.selection(colours)
    hand = model.vertices_of_part("l_hand")[0]
    torso = model.vertices_of_part("torso")[0]
    green = np.all(colours == [0, 200, 0], axis=1)
    np.testing.assert_array_equal(sel.compatible[:, cm.vertex_class[hand]], green)
    np.testing.assert_array_equal(sel.compatible[:, cm.vertex_class[torso]], ~green)
    # Eq. (7): the mean moves by alpha towards a new colour.
    c = cm.vertex_class[hand]
    before = cm.means[c].copy()
    cm.update(np.array([hand]), np.array([[0, 100, 0]], np.uint8))
    expected = (1 - cm.settings.alpha) * before + cm.settings.alpha * bgr_to_yuv([[0, 100, 0]])[0]
    np.testing.assert_allclose(cm.means[c], expected)


def test_yuv_of_grey_has_no_chroma() -> None:
    yuv = bgr_to_yuv([[128, 128, 128], [255, 255, 255]])
    np.testing.assert_allclose(yuv[:, 1:], 0.0, atol=1e-3)
    np.testing.assert_allclose(yuv[:, 0], [128, 255], atol=1e-3)


def test_colour_update_ignores_outliers_and_bounds_the_drift() -> None:
    cov = np.diag([100.0, 25.0, 25.0])
    mean = np.array([120.0, 0.0, 0.0])

    def colour_model(update_threshold: float = math.inf, max_drift: float = 0.25) -> ColourModel:
        return ColourModel(np.zeros(4, dtype=np.int64), mean[None], cov[None],
                           ColourSettings(alpha=0.5, update_threshold=update_threshold,
                                          max_drift=max_drift))

    # Two matches: one at the mean's colour, one far out (squared Mahalanobis 36 in U).
    yuv_wanted = np.array([[120.0, 0.0, 0.0], [120.0, 30.0, 0.0]])
    bgr = np.linalg.solve(np.array([[0.114, 0.587, 0.299],
                                    [0.492 * 0.886, -0.492 * 0.587, -0.492 * 0.299],
                                    [-0.877 * 0.114, -0.877 * 0.587, 0.877 * 0.701]]),
                          yuv_wanted.T).T
    yuv = bgr_to_yuv(bgr)
    np.testing.assert_allclose(yuv, yuv_wanted, atol=1e-9)
    ids = np.array([0, 1])
    plain = colour_model(max_drift=math.inf)
    plain.update(ids, bgr)
    np.testing.assert_allclose(plain.means[0], 0.5 * mean + 0.5 * yuv.mean(axis=0))
    # Inliers only: the outlier (36 > 9) is left out, the inlier is the mean itself.
    robust = colour_model(update_threshold=9.0, max_drift=math.inf)
    robust.update(ids, bgr)
    np.testing.assert_allclose(robust.means[0], mean, atol=1e-9)
    # Only outliers: no update at all.
    robust.update(ids[1:], bgr[1:])
    np.testing.assert_allclose(robust.means[0], mean, atol=1e-9)
    # Bounded drift: repeated pulls towards U = 30 stop at squared Mahalanobis 1 (U = 5).
    bounded = colour_model(max_drift=1.0)
    for _ in range(20):
        bounded.update(ids[1:], bgr[1:])
    np.testing.assert_allclose(bounded.means[0], [120.0, 5.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(bounded.initial_means[0], mean)
    with pytest.raises(ValueError):
        ColourSettings(max_drift=-1.0)


def test_limb_alternatives_twist_about_the_upper_bone(model: BodyModel) -> None:
    params = sk.spread_arms_params()
    params[sk.PARAM_NAMES.index("r_elbow")] = 1.2
    previous = sk.rest_params()
    limb = next(limb for limb in LIMBS if limb.name == "r_arm")
    alts = limb_alternatives(params, previous, limb, twist=0.6)
    assert len(alts) == 5
    free = limb.free
    assert np.count_nonzero(free) == 4
    for a in alts:
        np.testing.assert_array_equal(a[~free], params[~free])
    np.testing.assert_array_equal(alts[0][free], 0.0)
    np.testing.assert_array_equal(alts[1][free], previous[free])
    assert alts[2][limb.hinge] == 0.0
    elbow = sk.ALL_JOINTS.index("r_elbow")
    wrist = sk.ALL_JOINTS.index("r_wrist")
    base = model.joint_array(params)
    for a in alts[3:]:
        joints = model.joint_array(a)
        # The upper arm keeps its direction (the elbow stays), the bent forearm swings.
        np.testing.assert_allclose(joints[elbow], base[elbow], atol=1e-9)
        assert np.linalg.norm(joints[wrist] - base[wrist]) > 0.05


def test_limb_retry_recovers_a_limb_in_the_wrong_minimum(model: BodyModel) -> None:
    truth = sk.spread_arms_params((0.0, 0.0, 0.0))
    voxels = perfect_hull(offset_model(model, 0.5 * VOXEL), truth)
    tracker = Tracker(model, truth, TrackerSettings(limb_retry=True),
                      rng=np.random.default_rng(0))
    assert not tracker.track(1, voxels, VOXEL).lost
    assert set(tracker.limb_level) == {limb.name for limb in LIMBS}
    leg = next(limb for limb in LIMBS if limb.name == "r_leg")
    wrong = truth.copy()
    wrong[leg.hinge] = 1.4                          # the knee bent while the true leg is straight
    objective = tracker.objective(voxels, VOXEL)
    before = tracker.limb_cost(objective, wrong, leg)
    fixed, iterations = tracker.retry_limbs(objective, wrong)
    assert iterations > 0 and tracker.retries >= 1
    assert tracker.limb_cost(objective, fixed, leg) < before
    ankle = sk.ALL_JOINTS.index("r_ankle")
    assert np.linalg.norm(model.joint_array(wrong)[ankle] - model.joint_array(truth)[ankle]) > 0.3
    assert np.linalg.norm(model.joint_array(fixed)[ankle] - model.joint_array(truth)[ankle]) < 0.04
    # A limb that fits keeps its parameters: no trigger, nothing spent.
    same, spent = tracker.retry_limbs(objective, truth)
    np.testing.assert_array_equal(same, truth)
    assert spent == 0


def test_prediction_extrapolates_the_legs_with_their_own_gain(model: BodyModel) -> None:
    settings = TrackerSettings(prediction_damping=0.5, leg_prediction_damping=1.0)
    tracker = Tracker(model, sk.rest_params(), settings, rng=np.random.default_rng(0))
    previous = sk.rest_params()
    current = previous.copy()
    knee = sk.PARAM_NAMES.index("r_knee")
    elbow = sk.PARAM_NAMES.index("r_elbow")
    hip_flexion = sk.R_HIP.start
    current[[knee, elbow, hip_flexion]] = [0.4, 0.4, 0.1]
    current[0] = 0.02
    tracker.previous, tracker.current = previous, current
    predicted = tracker.predict()
    # Legs at full velocity, everything else at half.
    np.testing.assert_allclose(predicted[[knee, hip_flexion]], [0.8, 0.2])
    np.testing.assert_allclose(predicted[[elbow, 0]], [0.6, 0.03])
    gains = prediction_gains(settings)
    assert np.count_nonzero(gains == 1.0) == 8
    np.testing.assert_allclose(prediction_gains(TrackerSettings()), 0.5)


def test_extrapolation_goes_on_along_rotations_not_numbers() -> None:
    model = BodyModel()
    gains = np.full(24, 0.5)
    previous = sk.rest_params()
    previous[2] = 0.95
    previous[sk.R_SHOULDER] = [0.0, -2.7, 0.0]         # the arm raised over the head
    current = previous.copy()
    current[sk.L_SHOULDER] = [0.0, 0.3, 0.1]
    # Small steps: the numbers' extrapolation, to first order.
    following = current.copy()
    following[sk.L_SHOULDER] = [0.0, 0.4, 0.1 + 0.1 / 3.0]
    np.testing.assert_allclose(extrapolate_pose(following, current, gains)[sk.L_SHOULDER],
                               following[sk.L_SHOULDER] + 0.5 * np.array([0.0, 0.1, 0.1 / 3]),
                               atol=1e-3)
    # The same twin rotation in the other chart changes nothing.
    v = previous[sk.R_SHOULDER]
    twin = previous.copy()
    twin[sk.R_SHOULDER] = v * (np.linalg.norm(v) - 2.0 * math.pi) / np.linalg.norm(v)
    np.testing.assert_allclose(extrapolate_pose(current, twin, gains),
                               extrapolate_pose(current, previous, gains), atol=1e-12)
    # A raised arm whose fitted twist jumped by 1.6 rad: the wrist stays where it is.
    joints = model.joint_array(previous)
    axis = joints[sk.ALL_JOINTS.index("r_elbow")] - joints[sk.ALL_JOINTS.index("r_shoulder")]
    axis /= np.linalg.norm(axis)
    twisted = previous.copy()
    twisted[sk.R_SHOULDER] = sk.axis_angle(sk.rotation_matrix(1.6 * axis)
                                           @ sk.rotation_matrix(v))
    wrist = sk.ALL_JOINTS.index("r_wrist")
    ours = model.joint_array(extrapolate_pose(twisted, previous, gains))[wrist]
    naive = model.joint_array(twisted + gains * (twisted - previous))[wrist]
    assert np.linalg.norm(ours - joints[wrist]) < 0.01 < 0.1 < np.linalg.norm(naive - joints[wrist])


def _spin_gains_reference(recent: np.ndarray, settings: TrackerSettings) -> np.ndarray:
    # Component by component, frame by frame: the plain reading of the rule.
    gains = np.full(24, settings.prediction_damping)
    k = settings.spin_frames
    if settings.spin_prediction_damping is None or len(recent) < k + 1:
        return gains
    for i in range(3):
        # The torso's step between frames as a rotation in the world's axes.
        changes = [sk.axis_angle(sk.rotation_matrix(recent[-j][3:6])
                                 @ sk.rotation_matrix(recent[-j - 1][3:6]).T)[i]
                   for j in range(1, k + 1)]
        if all(c > settings.spin_rate for c in changes) or all(
                c < -settings.spin_rate for c in changes):
            gains[3 + i] = settings.spin_prediction_damping
    return gains


def test_spin_gains_follow_a_spin_and_leave_swings_and_slow_turns_alone() -> None:
    settings = TrackerSettings()
    rng = np.random.default_rng(5)
    start = sk.rest_params()
    steps = {
        "spin about z": [(5, 0.2)] * 4,
        "spin the other way about x": [(3, -0.08)] * 4,
        "a slow turn": [(5, 0.03)] * 4,
        "a swing that reverses": [(5, 0.2), (5, 0.2), (5, 0.2), (5, -0.2)],
        "too short a run": [(5, 0.2)] * 2,
    }
    spun = {}
    for name, run in steps.items():
        poses = [start.copy()]
        for index, step in run:
            nxt = poses[-1] + rng.normal(0.0, 0.003, 24)     # the fit's jitter
            nxt[index] = poses[-1][index] + step
            poses.append(nxt)
        recent = np.array(poses)
        gains = spin_gains(recent, settings)
        np.testing.assert_array_equal(gains, _spin_gains_reference(recent, settings))
        spun[name] = np.flatnonzero(gains == settings.spin_prediction_damping).tolist()
        off = spin_gains(recent, TrackerSettings(spin_prediction_damping=None))
        np.testing.assert_array_equal(off, 0.5)
    assert spun == {"spin about z": [5], "spin the other way about x": [3], "a slow turn": [],
                    "a swing that reverses": [], "too short a run": []}
    with pytest.raises(ValueError, match="recent must have shape"):
        spin_gains(np.zeros((4, 6)), settings)
    with pytest.raises(ValueError, match="spin_prediction_damping"):
        TrackerSettings(spin_prediction_damping=1.5)
    with pytest.raises(ValueError, match="spin_rate"):
        TrackerSettings(spin_rate=0.0)


def test_a_spinning_body_is_followed_closer_with_the_spin_rule(model: BodyModel) -> None:
    # A body turning 0.4 rad (23 degrees) per frame on perfect hulls: half the velocity
    # leaves it behind by more each frame; the spin rule's full velocity keeps up (docs/tracker.md,
    # "Session 12": CMU 05_06's spin).
    pose = procedural_motion("kick", 30, 30.0)[10]
    pose[sk.R_SHOULDER] = (0.0, -1.0, 0.0)
    truth = [turn_body(pose, 0.4 * f) for f in range(14)]
    late_error = {}
    for spin in (None, 1.0):
        tracker = Tracker(model, truth[0], TrackerSettings(spin_prediction_damping=spin),
                          rng=np.random.default_rng(0))
        errors = []
        for f in range(1, 14):
            r = tracker.track(f, perfect_hull(model, truth[f]), VOXEL)
            assert not r.lost
            got, want = model.joints(r.params), model.joints(truth[f])
            errors.append(np.mean([np.linalg.norm(got[n] - want[n]) for n in sk.LIMB_JOINTS]))
        assert len(tracker.recent_poses) == tracker.settings.spin_frames + 1
        late_error[spin] = float(np.mean(errors[-5:]))
    assert late_error[1.0] < 0.6 * late_error[None]
    # A lost frame breaks the run: the next tracked frame starts it again.
    tracker.track(14, np.zeros((0, 3), np.float32), VOXEL)
    tracker.track(15, perfect_hull(model, truth[13]), VOXEL)
    assert len(tracker.recent_poses) == 1


def test_two_link_ik_reaches_a_reachable_target_exactly(model: BodyModel) -> None:
    rng = np.random.default_rng(3)
    for limb in LIMBS:
        start = sk.spread_arms_params((0.2, -0.1, 0.0))
        start[sk.TORSO_R] = (0.1, -0.2, 0.7)
        start[limb.hinge] = 0.5
        end = sk.ALL_JOINTS.index(limb.joints[2])
        for _ in range(5):
            # A target made by a known, different pose of the limb is within reach.
            pose = start.copy()
            pose[limb.ball] += rng.uniform(-0.5, 0.5, 3)
            pose[limb.hinge] = rng.uniform(0.2, 1.8)
            target = model.joint_array(pose)[end]
            solved = two_link_ik(model, start, limb, target)
            np.testing.assert_allclose(model.joint_array(solved)[end], target, atol=1e-9)
            np.testing.assert_allclose(solved[limb.hinge], pose[limb.hinge], atol=1e-9)
            np.testing.assert_array_equal(solved[~limb.free], start[~limb.free])
    # Out of reach: the limb straightens and points at the target.
    leg = next(limb for limb in LIMBS if limb.name == "l_leg")
    start = sk.rest_params()
    start[leg.hinge] = 1.0
    joints = model.joint_array(start)
    hip = joints[sk.ALL_JOINTS.index("l_hip")]
    far = hip + np.array([0.0, 3.0, -3.0])
    solved = two_link_ik(model, start, leg, far)
    assert abs(solved[leg.hinge]) < 1e-6
    ankle = model.joint_array(solved)[sk.ALL_JOINTS.index("l_ankle")]
    direction = (ankle - hip) / np.linalg.norm(ankle - hip)
    np.testing.assert_allclose(direction, (far - hip) / np.linalg.norm(far - hip), atol=1e-9)


def test_swivel_keeps_the_end_joint_and_turns_the_middle_one_about_the_line(
        model: BodyModel) -> None:
    start = sk.spread_arms_params((0.1, 0.2, 0.0))
    start[sk.TORSO_R] = (0.2, -0.1, 0.9)          # a body frame that is not the world's
    for limb in LIMBS:
        start[limb.hinge] = 0.8
        root, middle, end = (sk.ALL_JOINTS.index(n) for n in limb.joints[:3])
        before = model.joint_array(start)
        axis = before[end] - before[root]
        axis /= np.linalg.norm(axis)
        for angle in (-1.2, 0.4, math.pi):
            turned = swivel_limb(model, start, limb, angle)
            after = model.joint_array(turned)
            np.testing.assert_allclose(after[end], before[end], atol=1e-9)
            np.testing.assert_array_equal(turned[~limb.free], start[~limb.free])
            assert turned[limb.hinge] == start[limb.hinge]
            # The middle joint's offset from the line, turned by the angle about it.
            a, b = (d - (d @ axis) * axis for d in (before[middle] - before[root],
                                                    after[middle] - before[root]))
            signed = math.atan2(float(np.cross(a, b) @ axis), float(a @ b))
            assert abs(math.remainder(signed - angle, 2 * math.pi)) < 1e-9
    arm = LIMBS[0]
    collapsed = sk.rest_params()
    collapsed[arm.hinge] = 0.0
    with pytest.raises(ValueError, match="not finite"):
        swivel_limb(model, collapsed, arm, float("nan"))


def test_turn_heading_turns_the_body_and_keeps_the_legs(model: BodyModel) -> None:
    start = sk.spread_arms_params((0.1, 0.2, 0.0))
    start[sk.TORSO_R] = (0.15, -0.1, 0.9)          # a torso that is not upright
    start[sk.L_HIP] = (0.5, 0.1, -0.3)
    start[sk.R_HIP] = (0.2, -0.2, 0.4)
    start[22:24] = (0.7, 0.3)
    before = model.joint_array(start)
    names = sk.ALL_JOINTS
    for angle in (-0.5, 0.25, 1.0):
        turned = turn_heading(start, angle)
        after = model.joint_array(turned)
        np.testing.assert_allclose(turned[:3], start[:3])                # the pelvis stays
        # The torso turned about the world's vertical: the shoulder line with it.
        line = [a[names.index("r_shoulder")] - a[names.index("l_shoulder")]
                for a in (before, after)]
        expected = sk.rot_z(angle) @ line[0]
        np.testing.assert_allclose(line[1], expected, atol=1e-9)
        # The thighs and shanks keep their world directions (the hips turned back).
        for side in ("l", "r"):
            for a, b in ((f"{side}_hip", f"{side}_knee"), (f"{side}_knee", f"{side}_ankle")):
                d0 = before[names.index(b)] - before[names.index(a)]
                d1 = after[names.index(b)] - after[names.index(a)]
                np.testing.assert_allclose(d1, d0, atol=1e-9)
        np.testing.assert_array_equal(turned[18:], start[18:])          # neck, hinges
    with pytest.raises(ValueError, match="finite"):
        turn_heading(start, float("inf"))


def test_unexplained_voxels_against_brute_force() -> None:
    rng = np.random.default_rng(4)
    points = rng.uniform(-0.3, 0.3, (400, 3))
    voxels = rng.uniform(-0.4, 0.4, (300, 3))
    got = unexplained_voxels(points, voxels, 0.05)
    distances = np.linalg.norm(voxels[:, None, :] - points[None, :, :], axis=2).min(axis=1)
    np.testing.assert_array_equal(got, distances > 0.05)
    assert 0 < got.sum() < len(voxels)
    with pytest.raises(ValueError):
        unexplained_voxels(points, voxels, 0.0)


def test_hull_proposal_recovers_a_wrongly_bent_leg(model: BodyModel) -> None:
    truth = sk.spread_arms_params((0.0, 0.0, 0.0))
    voxels = perfect_hull(offset_model(model, 0.5 * VOXEL), truth)
    leg = next(limb for limb in LIMBS if limb.name == "r_leg")
    wrong = truth.copy()
    wrong[leg.hinge] = 1.4                          # the knee bent while the true leg is straight
    settings = TrackerSettings(hull_proposals=True)
    tracker = Tracker(model, wrong, settings, rng=np.random.default_rng(0))
    objective = tracker.objective(voxels, VOXEL)
    unexplained = tracker.unexplained(voxels, VOXEL, wrong)
    assert unexplained.sum() > 50 and tracker.unexplained(voxels, VOXEL, truth).sum() == 0
    # The extreme point is the true foot's (its toes), and the limb set to it has the true ankle.
    ankle = sk.ALL_JOINTS.index("r_ankle")
    point, size = hull_target(model.joint_array(wrong), voxels, VOXEL, unexplained, leg,
                              settings.proposal_min_voxels, end_extent(model, leg))
    assert point is not None and size >= settings.proposal_min_voxels
    toe = model.joint_array(truth)[sk.ALL_JOINTS.index("r_toe")]
    assert np.linalg.norm(point - toe) < 0.06
    start = reach_with_extreme(model, wrong, leg, point)
    assert np.linalg.norm(model.joint_array(start)[ankle] - model.joint_array(truth)[ankle]) < 0.03
    fixed, iterations = tracker.propose_limbs(objective, voxels, VOXEL, wrong)
    assert iterations > 0 and tracker.proposals_accepted == 1
    assert np.linalg.norm(model.joint_array(wrong)[ankle] - model.joint_array(truth)[ankle]) > 0.3
    assert np.linalg.norm(model.joint_array(fixed)[ankle] - model.joint_array(truth)[ankle]) < 0.04
    # A pose that explains the hull is left alone: nothing unexplained, nothing spent.
    same, spent = tracker.propose_limbs(objective, voxels, VOXEL, truth)
    np.testing.assert_array_equal(same, truth)
    assert spent == 0


@pytest.mark.parametrize("acceptance", ["hull+silhouette", "silhouette"])
def test_hull_proposal_judged_by_the_silhouettes(model: BodyModel, acceptance: str) -> None:
    # The same bent-knee proposal, judged (also, or only) by the hull's projection into 4
    # cameras: the straightened leg covers the true leg's pixels and is taken.
    truth = sk.spread_arms_params((0.0, 0.0, 0.0))
    voxels = perfect_hull(offset_model(model, 0.5 * VOXEL), truth)
    leg = next(limb for limb in LIMBS if limb.name == "r_leg")
    wrong = truth.copy()
    wrong[leg.hinge] = 1.4
    ankle = sk.ALL_JOINTS.index("r_ankle")
    tracker = Tracker(model, wrong, TrackerSettings(proposal_acceptance=acceptance),
                      rng=np.random.default_rng(0))
    objective = tracker.objective(voxels, VOXEL)
    fixed, iterations = tracker.propose_limbs(objective, voxels, VOXEL, wrong, _ring())
    assert iterations > 0 and tracker.proposals_accepted == 1
    assert np.linalg.norm(model.joint_array(fixed)[ankle] - model.joint_array(truth)[ankle]) < 0.04
    # A margin no refit can beat rejects it (the silhouette test is applied).
    strict = Tracker(model, wrong, TrackerSettings(proposal_acceptance=acceptance,
                                                   silhouette_margin=10 ** 6),
                     rng=np.random.default_rng(0))
    kept, _ = strict.propose_limbs(strict.objective(voxels, VOXEL), voxels, VOXEL, wrong,
                                   _ring())
    assert strict.proposals_tried >= 1 and strict.proposals_accepted == 0
    np.testing.assert_array_equal(kept, wrong)
    with pytest.raises(ValueError, match="proposal_acceptance"):
        TrackerSettings(proposal_acceptance="masks")


def test_lead_stage_fits_every_part_from_the_prediction_before_the_torso(
        model: BodyModel) -> None:
    # The 4-camera walk failure (docs/tracker.md): the torso stage alone, from the
    # prediction, settled in a lagging, forward-leaning torso that only the limbs'
    # samples rule out. The lead stage fits all 24 DOF first (the all-parts optimiser,
    # its scaled torso steps), so the torso stage starts from a whole-body fit.
    truth = procedural_motion("walk_circle", 3, 30.0)
    settings = TrackerSettings(lead_iterations=7)
    tracker = Tracker(model, truth[0], settings, rng=np.random.default_rng(0))
    assert tracker.all_parts_optimizer is not tracker.optimizer
    calls: list[tuple[int, int, np.ndarray]] = []
    scaled: list[bool] = []
    for optimiser in (tracker.optimizer, tracker.all_parts_optimizer):
        original = optimiser.minimise

        def spy(objective: Any, start: Any, free: Any, parts: Any, sampler: Any, rng: Any,
                iterations: int, _original: Any = original,
                _scaled: bool = optimiser is tracker.all_parts_optimizer) -> Any:
            calls.append((int(np.count_nonzero(free)), iterations, np.array(start)))
            scaled.append(_scaled)
            return _original(objective, start, free, parts, sampler, rng, iterations)

        optimiser.minimise = spy  # type: ignore[method-assign, assignment]
    r = tracker.track(1, perfect_hull(model, truth[1]), VOXEL)
    assert not r.lost
    # lead (24 DOF, 7 iterations, from the prediction), torso (6), limbs (18), all (24).
    assert [(n, it) for n, it, _ in calls[:4]] == [(24, 7), (6, 15), (18, 25), (24, 20)]
    assert scaled[:4] == [True, False, False, True]       # the torso's steps scaled
    np.testing.assert_allclose(calls[0][2], truth[0])
    assert not np.allclose(calls[1][2], truth[0])
    # After a lost frame the wider search replaces it, from the last pose and from it
    # turned to the other recovery headings.
    calls.clear()
    tracker.lost_run = 1
    last = tracker.current.copy()
    tracker.track(2, perfect_hull(model, truth[2]), VOXEL)
    headings = tracker.settings.recovery_headings
    assert [(n, it) for n, it, _ in calls[:headings + 1]] == [(24, 50)] * headings + [(6, 30)]
    np.testing.assert_allclose(calls[0][2], last)
    np.testing.assert_allclose(calls[1][2], turn_body(last, 2 * math.pi / headings))
    with pytest.raises(ValueError, match="lead_iterations"):
        TrackerSettings(lead_iterations=-1)
    with pytest.raises(ValueError, match="torso_parts"):
        TrackerSettings(torso_parts=("torso", "tail"))
    from_json: dict[str, Any] = {"torso_parts": ["torso", "head"]}   # as a --set override
    assert TrackerSettings(**from_json).torso_parts == ("torso", "head")


def _ring(n: int = 4, radius: float = 3.5) -> list[Camera]:
    """320x240 cameras on a circle around the origin, 1.6 m up."""
    return [Camera.look_at(f"cam{k}", (radius * math.cos(2 * math.pi * k / n + 0.3),
                                       radius * math.sin(2 * math.pi * k / n + 0.3), 1.6),
                           (0.0, 0.0, 0.9), size=(320, 240), focal=288.0) for k in range(n)]


@pytest.mark.parametrize("acceptance", ["silhouette", "hull"])
def test_twist_starts_recover_a_bent_arm_in_the_wrong_plane(model: BodyModel,
                                                            acceptance: str) -> None:
    arm = next(limb for limb in LIMBS if limb.name == "l_arm")
    truth = sk.spread_arms_params((0.0, 0.0, 0.0))
    truth[arm.hinge] = 1.2                          # the elbow bent
    voxels = perfect_hull(offset_model(model, 0.5 * VOXEL), truth)
    cameras = _ring() if acceptance == "silhouette" else None
    # The fit's twist 1 rad off: the elbow in place, the forearm in the wrong plane.
    wrong = truth.copy()
    wrong[arm.ball] = sk.axis_angle(sk.rotation_matrix(truth[arm.ball]) @ sk.rot_z(1.0))
    settings = TrackerSettings(arm_twists=(0.5, -0.5, 1.0, -1.0), arm_twist_straighten=True,
                               arm_twist_acceptance=acceptance)
    tracker = Tracker(model, wrong, settings, rng=np.random.default_rng(0))
    objective = tracker.objective(voxels, VOXEL)
    wrist, elbow = sk.ALL_JOINTS.index("l_wrist"), sk.ALL_JOINTS.index("l_elbow")
    true_joints = model.joint_array(truth)
    assert np.linalg.norm(model.joint_array(wrong)[elbow] - true_joints[elbow]) < 0.01
    assert np.linalg.norm(model.joint_array(wrong)[wrist] - true_joints[wrist]) > 0.15
    fixed, iterations = tracker.twist_arms(objective, voxels, VOXEL, wrong, wrong, cameras)
    assert iterations > 0 and tracker.twists_accepted == 1
    assert np.linalg.norm(model.joint_array(fixed)[wrist] - true_joints[wrist]) < 0.04
    # A straight arm does not trigger; a fitting bent arm is kept.
    straight = sk.spread_arms_params((0.0, 0.0, 0.0))
    same, spent = tracker.twist_arms(objective, voxels, VOXEL, straight, straight, cameras)
    np.testing.assert_array_equal(same, straight)
    assert spent == 0
    kept, _ = tracker.twist_arms(objective, voxels, VOXEL, truth, truth, cameras)
    assert np.linalg.norm(model.joint_array(kept)[wrist] - true_joints[wrist]) < 0.04
    if acceptance == "silhouette":
        with pytest.raises(ValueError, match="needs the hull's cameras"):
            tracker.twist_arms(objective, voxels, VOXEL, wrong, wrong)


def test_swing_starts_recover_an_upper_arm_pointing_the_wrong_way(model: BodyModel) -> None:
    # The 4-camera clips' failures: the elbow itself off, the upper arm swung, which no
    # twist about the upper arm repairs.
    arm = next(limb for limb in LIMBS if limb.name == "l_arm")
    truth = sk.spread_arms_params((0.0, 0.0, 0.0))
    truth[arm.hinge] = 1.0
    voxels = perfect_hull(offset_model(model, 0.5 * VOXEL), truth)
    wrong = truth.copy()
    wrong[arm.ball] = sk.axis_angle(sk.rotation_matrix(truth[arm.ball]) @ sk.rot_x(0.5))
    elbow = sk.ALL_JOINTS.index("l_elbow")
    true_joints = model.joint_array(truth)
    assert np.linalg.norm(model.joint_array(wrong)[elbow] - true_joints[elbow]) > 0.1
    found = []
    for swings in ((), (-0.5, 0.5)):
        tracker = Tracker(model, wrong, TrackerSettings(arm_swings=swings),
                          rng=np.random.default_rng(0))
        fixed, _ = tracker.twist_arms(tracker.objective(voxels, VOXEL), voxels, VOXEL,
                                      wrong, wrong, _ring())
        found.append(float(np.linalg.norm(model.joint_array(fixed)[elbow]
                                          - true_joints[elbow])))
    assert found[1] < 0.04 < found[0]
    with pytest.raises(ValueError, match="arm_swings"):
        TrackerSettings(arm_swings=(float("inf"),))


def test_farthest_points_spread_like_a_brute_force_greedy_choice() -> None:
    rng = np.random.default_rng(4)
    points = rng.uniform(-1.0, 1.0, (60, 3))
    first = np.array([0.9, 0.9, 0.9])
    chosen = farthest_points(points, 6, first)
    # The slow reference: the point nearest `first`, then each time the point whose
    # distance to its nearest chosen point is largest.
    ref = [int(np.argmin([np.linalg.norm(p - first) for p in points]))]
    while len(ref) < 6:
        ref.append(max(range(len(points)), key=lambda i: min(
            np.linalg.norm(points[i] - points[j]) for j in ref)))
    np.testing.assert_array_equal(chosen, points[ref])
    assert len(farthest_points(points[:3], 10, first)) == 3
    assert len(farthest_points(np.repeat(points[:1], 5, axis=0), 4, first)) == 1
    with pytest.raises(ValueError, match="count"):
        farthest_points(points, 0, first)


def _lowered_left_arm(model: BodyModel, flexion: float) -> tuple[Limb, np.ndarray, np.ndarray]:
    """The left arm, a spread pose with that arm swung 0.6 rad down and its elbow bent, and
    the pose's perfect hull (of the offset surface)."""
    arm = next(limb for limb in LIMBS if limb.name == "l_arm")
    truth = sk.spread_arms_params((0.0, 0.0, 0.0))
    truth[arm.ball] = sk.axis_angle(sk.rotation_matrix(truth[arm.ball]) @ sk.rot_x(-0.6))
    truth[arm.hinge] = flexion
    return arm, truth, perfect_hull(offset_model(model, 0.5 * VOXEL), truth)


def test_arm_search_recovers_an_arm_in_the_wrong_basin(model: BodyModel) -> None:
    # The 4-camera clips' failures: the upper arm pointing elsewhere and the elbow folded
    # the wrong amount; the truth costs less, but no descent from the fit reaches it.
    arm, truth, voxels = _lowered_left_arm(model, 0.9)
    wrong = truth.copy()
    wrong[arm.ball] = sk.axis_angle(sk.rotation_matrix(truth[arm.ball]) @ sk.rot_x(1.1))
    wrong[arm.hinge] = 1.9
    elbow, wrist = sk.ALL_JOINTS.index("l_elbow"), sk.ALL_JOINTS.index("l_wrist")
    true_joints = model.joint_array(truth)
    assert np.linalg.norm(model.joint_array(wrong)[wrist] - true_joints[wrist]) > 0.2
    found = []
    for every in (0, 1):
        tracker = Tracker(model, wrong, TrackerSettings(arm_search_every=every,
                                                        arm_search_ratio=None),
                          rng=np.random.default_rng(0))
        objective = tracker.objective(voxels, VOXEL)
        fixed = wrong
        if every:
            fixed, spent = tracker.search_arms(objective, voxels, VOXEL, wrong, _ring())
            assert spent > 0 and tracker.searches_tried == 2
        found.append([float(np.linalg.norm(model.joint_array(fixed)[j] - true_joints[j]))
                      for j in (elbow, wrist)])
    # From 30 / 58 cm off into the true basin; the last centimetres are the per-frame
    # fit's (4 views pin the elbow's swivel loosely: the refit's mismatch is within 1 %
    # of the truth's with the elbow 8-10 cm off).
    assert found[0][0] > 0.25 and found[0][1] > 0.5
    assert found[1][0] < 0.12 and found[1][1] < 0.07
    # A fitting arm is kept (within the refit's noise).
    tracker = Tracker(model, truth, TrackerSettings(arm_search_ratio=None),
                      rng=np.random.default_rng(0))
    kept, _ = tracker.search_arms(tracker.objective(voxels, VOXEL), voxels, VOXEL, truth,
                                  _ring())
    assert np.linalg.norm(model.joint_array(kept)[wrist] - true_joints[wrist]) < 0.04
    for bad in ({"arm_search_every": -1}, {"arm_search_targets": 0},
                {"arm_search_swivels": ()}, {"arm_search_ratio": 0.0},
                {"arm_search_cost_slack": 0.0}):
        with pytest.raises(ValueError, match="arm_search_every"):
            TrackerSettings(**bad)


def test_arm_search_cluster_trigger_fires_on_an_unexplained_forearm(model: BodyModel) -> None:
    # cc_006_10's 8-camera failure: the elbow opened faster than the fit followed; the
    # folded fit still lies on voxels, so its cost hardly rises, but the opened forearm's
    # voxels are left unexplained beside it.
    arm, truth, voxels = _lowered_left_arm(model, 0.3)
    folded = truth.copy()
    folded[arm.hinge] = 1.9
    wrist = sk.ALL_JOINTS.index("l_wrist")
    true_joints = model.joint_array(truth)
    assert np.linalg.norm(model.joint_array(folded)[wrist] - true_joints[wrist]) > 0.3
    probe = Tracker(model, truth, TrackerSettings(), rng=np.random.default_rng(0))
    own = probe.limb_voxels(arm, VOXEL)
    # The truth leaves no cluster by the arm; the folded fit leaves its forearm.
    other = next(limb for limb in LIMBS if limb.name == "r_arm")
    assert max(probe.arm_clusters(voxels, VOXEL, truth, [arm, other]).values()) < 0.1 * own
    sizes = probe.arm_clusters(voxels, VOXEL, folded, [arm, other])
    assert sizes["l_arm"] > 0.26 * own and sizes["r_arm"] < 0.1 * own
    assert probe.arm_clusters(voxels, VOXEL, folded, [arm]) == {"l_arm": sizes["l_arm"]}
    with pytest.raises(ValueError, match="takes arms"):
        probe.arm_clusters(voxels, VOXEL, truth, [LIMBS[2]])
    # The cost trigger is held off (a ratio no jump reaches); the cluster trigger alone
    # decides, on rigs of arm_search_cluster_min_cameras only.
    for cameras, fraction, searched in ((_ring(8), 0.26, True), (_ring(4), 0.26, False),
                                        (_ring(8), None, False)):
        tracker = Tracker(model, folded,
                          TrackerSettings(arm_search_ratio=50.0,
                                          arm_search_cluster_fraction=fraction),
                          rng=np.random.default_rng(0))
        fixed, _ = tracker.search_arms(tracker.objective(voxels, VOXEL), voxels, VOXEL, folded,
                                       cameras)
        # Only the folded arm: the right one fits and leaves no cluster.
        assert tracker.cluster_searches == tracker.searches_tried == int(searched)
        error = float(np.linalg.norm(model.joint_array(fixed)[wrist] - true_joints[wrist]))
        assert (error < 0.07) if searched else (fixed is folded)
    for bad in ({"arm_search_cluster_fraction": 0.0},
                {"arm_search_cluster_fraction": float("inf")},
                {"arm_search_cluster_min_cameras": -1}):
        with pytest.raises(ValueError, match="arm_search_cluster"):
            TrackerSettings(**bad)


def test_heading_search_turns_a_torso_left_behind(model: BodyModel) -> None:
    # cc_006_10's 4-camera failure: the torso's heading 0.5 rad behind a turn, the hips'
    # axial rotations making up for it so that the legs still lie on their voxels.
    truth = sk.spread_arms_params((0.0, 0.0, 0.0), 0.3)
    truth[20:22] = 0.6
    voxels = perfect_hull(offset_model(model, 0.5 * VOXEL), truth)
    behind = turn_heading(truth, -0.5)
    shoulders = [sk.ALL_JOINTS.index(n) for n in ("l_shoulder", "r_shoulder")]
    true_joints = model.joint_array(truth)

    def shoulder_error(params: np.ndarray) -> float:
        return float(np.linalg.norm(model.joint_array(params)[shoulders]
                                    - true_joints[shoulders], axis=1).max())

    assert shoulder_error(behind) > 0.08
    settings = TrackerSettings(heading_search_turns=(-0.5, -0.25, 0.25, 0.5))
    tracker = Tracker(model, behind, settings, rng=np.random.default_rng(0))
    turned, spent = tracker.search_heading(tracker.objective(voxels, VOXEL), voxels, VOXEL,
                                           behind, _ring())
    assert spent > 0 and tracker.headings_accepted == 1
    assert shoulder_error(turned) < 0.03
    # A body at the right heading is kept.
    tracker = Tracker(model, truth, settings, rng=np.random.default_rng(0))
    kept, _ = tracker.search_heading(tracker.objective(voxels, VOXEL), voxels, VOXEL, truth,
                                     _ring())
    assert tracker.headings_accepted == 0 and kept is truth
    # The hip-twist trigger: straight hips, nothing tried.
    quiet = Tracker(model, behind, replace(settings, heading_search_hip_twist=3.0),
                    rng=np.random.default_rng(0))
    assert quiet.search_heading(quiet.objective(voxels, VOXEL), voxels, VOXEL, behind,
                                _ring())[1] == 0
    for bad in ({"heading_search_turns": (4.0,)}, {"heading_search_refits": 0}):
        with pytest.raises(ValueError, match="heading_search"):
            TrackerSettings(**bad)


def test_silhouette_twists_run_up_to_silhouette_max_cameras(model: BodyModel) -> None:
    # By default the twist starts are judged by the hull's projection; without the
    # cameras track() does not try them (and needs nothing it was not given).
    arm = next(limb for limb in LIMBS if limb.name == "r_arm")
    truth = sk.spread_arms_params((0.0, 0.0, 0.0))
    truth[arm.hinge] = 1.0
    voxels = perfect_hull(offset_model(model, 0.5 * VOXEL), truth)
    # With more cameras than silhouette_max_cameras (8 > 5 here; the default is 16) they
    # are not tried either.
    for cameras, limit, tried in ((None, 16, 0), (_ring(), 16, 1), (_ring(8), 16, 1),
                                  (_ring(8), 5, 0)):
        tracker = Tracker(model, truth, TrackerSettings(silhouette_max_cameras=limit),
                          rng=np.random.default_rng(1))
        r = tracker.track(1, voxels, VOXEL, cameras=cameras)
        assert not r.lost and tracker.twists_tried == tried


def test_arm_search_runs_when_an_arm_cost_jumps_with_silhouettes(model: BodyModel) -> None:
    arm = next(limb for limb in LIMBS if limb.name == "l_arm")
    steady = sk.spread_arms_params((0.0, 0.0, 0.0))
    moved = steady.copy()
    # The arm swung down and forward between two frames, further than one frame's descent.
    moved[arm.ball] = sk.axis_angle(sk.rotation_matrix(steady[arm.ball]) @ sk.rot_x(-1.2))
    hulls = [perfect_hull(offset_model(model, 0.5 * VOXEL), p) for p in (steady, moved)]
    for cameras, limit, searched in ((None, 16, False), (_ring(), 16, True),
                                     (_ring(8), 16, True), (_ring(8), 5, False)):
        tracker = Tracker(model, steady, TrackerSettings(silhouette_max_cameras=limit),
                          rng=np.random.default_rng(2))
        for frame in range(1, 4):
            tracker.track(frame, hulls[0], VOXEL, cameras=cameras)
        assert tracker.searches_tried == 0         # the arms' costs at their level
        tracker.track(4, hulls[1], VOXEL, cameras=cameras)
        assert (tracker.searches_tried > 0) == searched


def test_arm_twist_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="arm_twist"):
        TrackerSettings(arm_twists=(float("nan"),))
    with pytest.raises(ValueError, match="arm_twist"):
        TrackerSettings(arm_twists=(0.5,), arm_twist_every=0)
    with pytest.raises(ValueError, match="arm_twist_acceptance"):
        TrackerSettings(arm_twist_acceptance="masks")
    for bad in ({"arm_twist_cost_slack": 0.9}, {"silhouette_margin": -1},
                {"silhouette_width": 0}, {"silhouette_cameras": 0},
                {"silhouette_max_cameras": -1}):
        with pytest.raises(ValueError, match="silhouette_width"):
            TrackerSettings(**bad)
