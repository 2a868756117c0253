"""Hull proposals: the unexplained-voxel query, the clustering and the segment-distance
kernels against slow references; the voxel-size-scaled cluster trigger and the contact
trigger on perfect hulls with a known truth."""

from __future__ import annotations

from collections import deque
from dataclasses import replace

import numpy as np
import pytest
from hulls import VOXEL, voxelise

from service import skeleton as sk
from workers.tracker import tracker as tracker_module
from workers.tracker.model import BodyModel
from workers.tracker.objective import offset_model
from workers.tracker.tracker import (
    LIMBS,
    Tracker,
    TrackerSettings,
    limb_voxel_count,
    limbs_in_contact,
    proposal_count_limit,
    segment_distance,
    unexplained_voxels,
    voxel_clusters,
)


@pytest.fixture(scope="module")
def model() -> BodyModel:
    return BodyModel()


def brute_force_unexplained(points: np.ndarray, voxels: np.ndarray, radius: float) -> np.ndarray:
    """Every voxel against every point."""
    if len(points) == 0:
        return np.ones(len(voxels), dtype=bool)
    d2 = ((voxels[:, None, :].astype(np.float64) - points[None, :, :]) ** 2).sum(axis=2)
    return ~(d2 <= radius * radius).any(axis=1)


def reference_clusters(voxels: np.ndarray, voxel_size: float) -> np.ndarray:
    """26-connected labels by a breadth-first search over a set of integer cells,
    numbered in the order of each cluster's first voxel."""
    cells = [tuple(c) for c in np.rint((voxels - voxels.min(axis=0)) / voxel_size).astype(int)]
    members: dict[tuple[int, ...], list[int]] = {}
    for i, c in enumerate(cells):
        members.setdefault(c, []).append(i)
    labels = np.full(len(cells), -1)
    count = 0
    for i, c in enumerate(cells):
        if labels[i] >= 0:
            continue
        queue = deque([c])
        seen = {c}
        while queue:
            x, y, z = queue.popleft()
            for j in members[(x, y, z)]:
                labels[j] = count
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    for dz in (-1, 0, 1):
                        n = (x + dx, y + dy, z + dz)
                        if n in members and n not in seen:
                            seen.add(n)
                            queue.append(n)
        count += 1
    return labels


# -- the unexplained-voxel query -----------------------------------------------------------------

@pytest.mark.parametrize("radius", [0.01, 0.03, 0.07, 2.0])
def test_unexplained_voxels_match_brute_force(radius: float) -> None:
    rng = np.random.default_rng(11)
    points = rng.uniform(-0.4, 0.4, (600, 3)) * np.array([1.0, 0.5, 2.0])
    # Voxels inside, around and far outside the points' bounding box (float32 like a hull's).
    voxels = np.concatenate([rng.uniform(-0.6, 0.6, (500, 3)) * np.array([1.0, 0.5, 2.0]),
                             rng.uniform(-50.0, 50.0, (20, 3))]).astype(np.float32)
    got = unexplained_voxels(points, voxels, radius)
    want = brute_force_unexplained(points, voxels, radius)
    np.testing.assert_array_equal(got, want)
    if radius < 1.0:
        assert 0 < got.sum() < len(voxels)


def test_unexplained_voxels_boundary_and_coarse_grid(monkeypatch: pytest.MonkeyPatch) -> None:
    points = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    # Exactly at the radius is explained; just beyond is not.
    voxels = np.array([[0.25, 0.0, 0.0], [0.0, -0.2500001, 0.0], [1.0, 1.0, 0.75]])
    np.testing.assert_array_equal(unexplained_voxels(points, voxels, 0.25), [False, True, False])
    # A cap on the grid's cells makes them coarser than the radius: still exact.
    rng = np.random.default_rng(12)
    cloud = rng.uniform(-1.0, 1.0, (2000, 3))
    queries = rng.uniform(-1.2, 1.2, (400, 3))
    monkeypatch.setattr(tracker_module, "MAX_QUERY_CELLS", 27)
    np.testing.assert_array_equal(unexplained_voxels(cloud, queries, 0.02),
                                  brute_force_unexplained(cloud, queries, 0.02))


def test_unexplained_voxels_empty_inputs_and_bad_input() -> None:
    voxels = np.zeros((4, 3))
    np.testing.assert_array_equal(unexplained_voxels(np.zeros((0, 3)), voxels, 0.03), True)
    assert unexplained_voxels(np.zeros((5, 3)), np.zeros((0, 3)), 0.03).shape == (0,)
    for bad_radius in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="radius"):
            unexplained_voxels(voxels, voxels, bad_radius)
    with pytest.raises(ValueError, match=r"surface_points must be an \(N, 3\)"):
        unexplained_voxels(np.zeros((5, 2)), voxels, 0.03)
    with pytest.raises(ValueError, match="voxels must be finite"):
        unexplained_voxels(voxels, np.full((2, 3), np.nan), 0.03)
    with pytest.raises(ValueError, match="numeric"):
        unexplained_voxels(np.array([["a", "b", "c"]]), voxels, 0.03)


# -- clusters ------------------------------------------------------------------------------------

@pytest.mark.parametrize("density", [0.05, 0.2, 0.45])
def test_voxel_clusters_match_a_search_over_cells(density: float) -> None:
    rng = np.random.default_rng(13)
    size = 0.021
    occupied = np.argwhere(rng.random((14, 11, 9)) < density)
    # A grid origin that is no multiple of the edge, shuffled, with a repeated voxel.
    voxels = (occupied * size + np.array([0.0137, -1.3, 0.4]))[rng.permutation(len(occupied))]
    voxels = np.concatenate([voxels, voxels[:1]]).astype(np.float32)
    labels, sizes = voxel_clusters(voxels, size)
    want = reference_clusters(voxels.astype(np.float64), size)
    np.testing.assert_array_equal(labels, want)
    np.testing.assert_array_equal(sizes, np.bincount(want))
    assert labels[-1] == labels[0]


def test_voxel_clusters_edge_cases() -> None:
    labels, sizes = voxel_clusters(np.zeros((0, 3)), 0.02)
    assert labels.shape == (0,) and sizes.shape == (0,)
    # Corner neighbours join (26-connectivity); a gap of one voxel separates.
    voxels = np.array([[0, 0, 0], [1, 1, 1], [3, 1, 1]], dtype=np.float64) * 0.02
    labels, sizes = voxel_clusters(voxels, 0.02)
    np.testing.assert_array_equal(labels, [0, 0, 1])
    np.testing.assert_array_equal(sizes, [2, 1])
    with pytest.raises(ValueError, match="voxel_size"):
        voxel_clusters(voxels, 0.0)
    with pytest.raises(ValueError, match="not one body's hull"):
        voxel_clusters(np.array([[0.0, 0.0, 0.0], [100.0, 100.0, 100.0]]), 0.01)


# -- the cluster trigger -------------------------------------------------------------------------

def test_limb_voxel_count_goes_with_the_voxel_face(model: BodyModel) -> None:
    leg = next(limb for limb in LIMBS if limb.name == "l_leg")
    fine, coarse = limb_voxel_count(model, leg, 0.02), limb_voxel_count(model, leg, 0.04)
    assert 3.0 < fine / coarse < 4.5            # area over the voxel's face, ~(0.04/0.02)^2
    # Longer bones (the girths kept): more voxels, in proportion to the leg's length.
    tall = model.with_shape(sk.BodyDimensions().scaled(1.95))
    assert 1.03 * fine < limb_voxel_count(tall, leg, 0.02) < 1.2 * fine
    with pytest.raises(ValueError, match="voxel_size"):
        limb_voxel_count(model, leg, -0.02)


def _bent_leg_case(model: BodyModel, voxel_size: float) -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray]:
    """A straight-legged truth, its perfect hull, and the fit with the right knee bent."""
    truth = sk.spread_arms_params((0.0, 0.0, 0.0))
    fitted = offset_model(model, 0.5 * voxel_size)
    voxels = voxelise(fitted.skin(truth, np.flatnonzero(model.surface_mask)), voxel_size)
    wrong = truth.copy()
    wrong[sk.PARAM_NAMES.index("r_knee")] = 1.4
    return truth, voxels, wrong


@pytest.mark.parametrize("voxel_size", [VOXEL, 0.04])
def test_cluster_trigger_scales_with_the_voxel_size(model: BodyModel, voxel_size: float) -> None:
    truth, voxels, wrong = _bent_leg_case(model, voxel_size)
    ankle = sk.ALL_JOINTS.index("r_ankle")
    # The ratio trigger is disabled: only the cluster trigger can fire.
    base = TrackerSettings(proposal_ratio=1e6, proposal_cluster_fraction=None)
    off = Tracker(model, wrong, base, rng=np.random.default_rng(0))
    same, spent = off.propose_limbs(off.objective(voxels, voxel_size), voxels, voxel_size, wrong)
    assert spent == 0 and off.proposals_tried == 0
    np.testing.assert_array_equal(same, wrong)
    # The cluster left by the bent shank and foot is the same fraction of the leg at 2 and 4 cm.
    on = Tracker(model, wrong, replace(base, proposal_cluster_fraction=0.2),
                 rng=np.random.default_rng(0))
    fixed, spent = on.propose_limbs(on.objective(voxels, voxel_size), voxels, voxel_size, wrong)
    leg = next(limb for limb in LIMBS if limb.name == "r_leg")
    fraction = on.last_clusters["r_leg"] / on.limb_voxels(leg, voxel_size)
    assert 0.3 < fraction < 0.75
    assert spent > 0 and on.proposals_accepted == 1
    assert np.linalg.norm(model.joint_array(fixed)[ankle] - model.joint_array(truth)[ankle]) < 0.05
    # A threshold above the cluster's fraction does not fire.
    high = Tracker(model, wrong, replace(base, proposal_cluster_fraction=0.9),
                   rng=np.random.default_rng(0))
    _, spent = high.propose_limbs(high.objective(voxels, voxel_size), voxels, voxel_size, wrong)
    assert spent == 0 and high.proposals_tried == 0


def test_cluster_trigger_start_gate_and_a_fitting_pose(model: BodyModel) -> None:
    truth, voxels, wrong = _bent_leg_case(model, VOXEL)
    # A start must score at most proposal_start_ratio times the fit's check cost: with a
    # ratio far below 1 even the right start is not refitted.
    gated = Tracker(model, wrong, TrackerSettings(proposal_ratio=1e6,
                                                  proposal_cluster_fraction=0.2,
                                                  proposal_start_ratio=0.01),
                    rng=np.random.default_rng(0))
    same, spent = gated.propose_limbs(gated.objective(voxels, VOXEL), voxels, VOXEL, wrong)
    assert spent == 0 and gated.proposals_tried == 0
    np.testing.assert_array_equal(same, wrong)
    # The truth explains its own hull: no cluster, nothing spent, even at the lowest fraction.
    tracker = Tracker(model, truth, TrackerSettings(proposal_cluster_fraction=0.01),
                      rng=np.random.default_rng(0))
    same, spent = tracker.propose_limbs(tracker.objective(voxels, VOXEL), voxels, VOXEL, truth)
    np.testing.assert_array_equal(same, truth)
    assert spent == 0


def test_settings_reject_bad_cluster_trigger_values() -> None:
    with pytest.raises(ValueError, match="proposal_cluster_fraction"):
        TrackerSettings(proposal_cluster_fraction=0.0)
    with pytest.raises(ValueError, match="proposal_start_ratio"):
        TrackerSettings(proposal_start_ratio=0.0)


def test_arm_proposal_recovers_a_wrongly_bent_elbow(model: BodyModel) -> None:
    truth = sk.spread_arms_params((0.0, 0.0, 0.0))
    voxels = voxelise(offset_model(model, 0.5 * VOXEL).skin(
        truth, np.flatnonzero(model.surface_mask)), VOXEL)
    wrong = truth.copy()
    wrong[sk.PARAM_NAMES.index("l_elbow")] = 1.5
    wrist = sk.ALL_JOINTS.index("l_wrist")
    settings = TrackerSettings(proposal_limbs=("l_arm",), proposal_ratio=1e6,
                               proposal_cluster_fraction=0.2)
    tracker = Tracker(model, wrong, settings, rng=np.random.default_rng(0))
    # The arm's candidates: none inside the torso's box, none on the other side.
    candidates = tracker._arm_candidates(voxels, VOXEL, truth, -1.0)
    torso = np.flatnonzero(model.part_of_vertex == model.part_names.index("torso"))
    inner = voxelise(model.skin(truth, torso), VOXEL)
    inner = inner[np.abs(inner[:, 0]) < 0.1]
    assert not tracker._arm_candidates(inner, VOXEL, truth, -1.0).any()
    assert not candidates[voxels[:, 0] > 0.0].any() and candidates.sum() > 100
    fixed, spent = tracker.propose_limbs(tracker.objective(voxels, VOXEL), voxels, VOXEL, wrong)
    assert spent > 0 and tracker.proposals_accepted == 1
    assert np.linalg.norm(model.joint_array(wrong)[wrist] - model.joint_array(truth)[wrist]) > 0.2
    assert np.linalg.norm(model.joint_array(fixed)[wrist] - model.joint_array(truth)[wrist]) < 0.05


def test_cluster_trigger_waits_for_a_tracked_frame(model: BodyModel) -> None:
    truth, voxels, wrong = _bent_leg_case(model, VOXEL)
    ankle = sk.ALL_JOINTS.index("r_ankle")
    settings = TrackerSettings(proposal_ratio=1e6, proposal_cluster_fraction=0.2)
    tracker = Tracker(model, wrong, settings, rng=np.random.default_rng(0))
    objective = tracker.objective(voxels, VOXEL)
    # After a lost frame the fit is no near miss: the cluster trigger stays silent.
    tracker.lost_run = 1
    same, spent = tracker.propose_limbs(objective, voxels, VOXEL, wrong)
    assert spent == 0
    np.testing.assert_array_equal(same, wrong)
    tracker.lost_run = 0
    fixed, spent = tracker.propose_limbs(objective, voxels, VOXEL, wrong)
    assert spent > 0 and tracker.proposals_accepted == 1
    assert np.linalg.norm(model.joint_array(fixed)[ankle] - model.joint_array(truth)[ankle]) < 0.05


def test_unexplained_radius_grows_with_coarse_voxels(model: BodyModel) -> None:
    params = sk.spread_arms_params((0.0, 0.0, 0.0))
    tracker = Tracker(model, params, TrackerSettings(), rng=np.random.default_rng(0))
    rng = np.random.default_rng(14)
    for voxel_size, radius in ((0.021, 0.03), (0.04, 0.04)):
        points = tracker.fit_model(voxel_size).skin(params, tracker._surface_ids[::2])
        # Queries 0-6 cm off the surface: the radius decides.
        queries = points[rng.choice(len(points), 300)] + rng.normal(0.0, 0.03, (300, 3))
        np.testing.assert_array_equal(tracker.unexplained(queries, voxel_size, params),
                                      brute_force_unexplained(points, queries, radius))
    with pytest.raises(ValueError, match="proposal_radius_voxels"):
        TrackerSettings(proposal_radius_voxels=-1.0)


# -- contact trigger ---------------------------------------------------------------------------

def dense_segment_distance(a: np.ndarray, b: np.ndarray, steps: int = 801) -> float:
    """Slow reference: the smallest distance over a dense grid of points on both segments."""
    u = np.linspace(0.0, 1.0, steps)[:, None]
    p = a[0] + u * (a[1] - a[0])
    q = b[0] + u * (b[1] - b[0])
    return float(np.sqrt(((p[:, None, :] - q[None, :, :]) ** 2).sum(axis=2)).min())


def test_segment_distance_matches_a_dense_search() -> None:
    rng = np.random.default_rng(11)
    for _ in range(60):
        a, b = rng.uniform(-0.5, 0.5, (2, 2, 3))
        got = segment_distance(a[None], b[None])
        ref = dense_segment_distance(a, b)
        # The grid's minimum is never below the true one and within a grid step of it.
        assert got <= ref + 1e-12
        assert ref - got < 2.5e-3
    # Exact cases: parallel overlapping, crossing, point to segment, point to point.
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    assert segment_distance(x[None], (x + np.array([0.5, 0.2, 0.0]))[None]) == pytest.approx(0.2)
    cross = np.array([[0.5, -1.0, 0.3], [0.5, 1.0, 0.3]])
    assert segment_distance(x[None], cross[None]) == pytest.approx(0.3)
    point = np.array([[2.0, 1.0, 0.0], [2.0, 1.0, 0.0]])
    assert segment_distance(x[None], point[None]) == pytest.approx(np.sqrt(2.0))
    assert segment_distance(point[None], point[None]) == 0.0
    # Sets: the smallest over every pair.
    far = x + np.array([0.0, 5.0, 0.0])
    high = far + np.array([0.0, 0.0, 9.0])
    assert segment_distance(np.stack([far, x]), np.stack([high, cross])) == pytest.approx(0.3)
    with pytest.raises(ValueError, match="segments_a"):
        segment_distance(x, x[None])
    with pytest.raises(ValueError, match="segments_b"):
        segment_distance(x[None], np.full((1, 2, 3), np.nan))


def _legs_together(model: BodyModel) -> tuple[np.ndarray, np.ndarray]:
    """Arms spread, legs hanging straight (ankles 18 cm apart), and its offset perfect hull."""
    truth = sk.spread_arms_params((0.0, 0.0, 0.0))
    rest = sk.rest_params()
    truth[sk.L_HIP] = rest[sk.L_HIP]
    truth[sk.R_HIP] = rest[sk.R_HIP]
    voxels = voxelise(offset_model(model, 0.5 * VOXEL).skin(
        truth, np.flatnonzero(model.surface_mask)), VOXEL)
    return truth, voxels


def test_limbs_in_contact_legs_and_arms(model: BodyModel) -> None:
    truth, _ = _legs_together(model)
    box = Tracker(model, truth, TrackerSettings(), rng=np.random.default_rng(0)).torso_box
    assert limbs_in_contact(model.joint_array(truth), truth, box, 0.06, 0.03) == ()
    # The right leg swung across onto the left one: both legs are reported.
    crossed = truth.copy()
    crossed[sk.PARAM_NAMES.index("r_hip_y")] += 0.3
    assert limbs_in_contact(model.joint_array(crossed), crossed, box, 0.06, 0.03) == (
        "l_leg", "r_leg")
    # An arm hanging beside the torso touches its box; the other, spread, does not. The test
    # is in the body frame: the same pose turned and moved reports the same.
    hanging = truth.copy()
    hanging[sk.R_SHOULDER] = sk.rest_params()[sk.R_SHOULDER]
    assert limbs_in_contact(model.joint_array(hanging), hanging, box, 0.06, 0.03) == ("r_arm",)
    moved = hanging.copy()
    moved[sk.TORSO_T] += np.array([1.0, -2.0, 0.1])
    moved[sk.TORSO_R] = [0.0, 0.0, 2.0]
    assert limbs_in_contact(model.joint_array(moved), moved, box, 0.06, 0.03) == ("r_arm",)
    # A margin of zero: the hanging arm's joints lie just outside the box.
    assert limbs_in_contact(model.joint_array(hanging), hanging, box, 0.06, 0.0) == ()
    with pytest.raises(ValueError, match="joints"):
        limbs_in_contact(model.joint_array(truth)[:5], truth, box, 0.06, 0.03)


@pytest.mark.parametrize("swing", [0.2, 0.3])
def test_contact_proposal_moves_a_leg_off_the_other_leg(model: BodyModel, swing: float) -> None:
    truth, voxels = _legs_together(model)
    wrong = truth.copy()
    wrong[sk.PARAM_NAMES.index("r_hip_y")] += swing       # right leg on (or across) the left
    ankles = [sk.ALL_JOINTS.index(n) for n in ("l_ankle", "r_ankle")]
    # The ratio trigger disabled: without contact nothing fires and the leg stays wrong.
    base = TrackerSettings(proposal_ratio=1e6, proposal_contact=False)
    off = Tracker(model, wrong, base, rng=np.random.default_rng(0))
    same, spent = off.propose_limbs(off.objective(voxels, VOXEL), voxels, VOXEL, wrong)
    assert spent == 0
    np.testing.assert_array_equal(same, wrong)
    on = Tracker(model, wrong, replace(base, proposal_contact=True), rng=np.random.default_rng(0))
    fixed, spent = on.propose_limbs(on.objective(voxels, VOXEL), voxels, VOXEL, wrong)
    assert spent > 0 and on.proposals_accepted == 1
    error = np.linalg.norm(model.joint_array(fixed)[ankles] - model.joint_array(truth)[ankles],
                           axis=1)
    before = np.linalg.norm(model.joint_array(wrong)[ankles] - model.joint_array(truth)[ankles],
                            axis=1)
    assert before[1] > 0.15
    # The right leg is back on its own voxels, the left one was not moved onto them.
    assert error[1] < 0.02 and error[0] < 1e-9


def test_contact_proposal_lifts_an_arm_off_the_body_and_cools_down(model: BodyModel) -> None:
    truth, voxels = _legs_together(model)
    wrong = truth.copy()
    wrong[sk.R_SHOULDER] = sk.rest_params()[sk.R_SHOULDER]   # hanging; the true arm is spread
    wrist = sk.ALL_JOINTS.index("r_wrist")
    settings = TrackerSettings(proposal_contact=True, contact_cooldown=2)
    tracker = Tracker(model, wrong, settings, rng=np.random.default_rng(0))
    fixed, spent = tracker.propose_limbs(tracker.objective(voxels, VOXEL), voxels, VOXEL, wrong)
    assert spent > 0 and tracker.proposals_accepted == 1
    assert np.linalg.norm(model.joint_array(fixed)[wrist] - model.joint_array(truth)[wrist]) < 0.02
    # contact_arm_margin = 0: the hanging arm is no contact, and it is left hanging.
    strict = Tracker(model, wrong, replace(settings, contact_arm_margin=0.0),
                     rng=np.random.default_rng(0))
    _, spent = strict.propose_limbs(strict.objective(voxels, VOXEL), voxels, VOXEL, wrong)
    assert spent == 0
    # A gain no refit can reach rejects the proposal; the arm then waits contact_cooldown
    # frames (calls) before the next contact refit.
    greedy = Tracker(model, wrong, replace(settings, contact_gain=50.0),
                     rng=np.random.default_rng(0))
    objective = greedy.objective(voxels, VOXEL)
    spent_by_call = [greedy.propose_limbs(objective, voxels, VOXEL, wrong)[1] for _ in range(4)]
    assert greedy.proposals_accepted == 0
    assert [s > 0 for s in spent_by_call] == [True, False, False, True]


def test_settings_reject_bad_contact_values() -> None:
    for bad in ({"contact_cost_slack": 0.9}, {"contact_cluster_fraction": 0.0},
                {"contact_leg_distance": -0.01}, {"contact_cooldown": -1}):
        with pytest.raises(ValueError, match="contact"):
            TrackerSettings(**bad)
    with pytest.raises(ValueError, match="unknown limbs"):
        TrackerSettings(contact_limbs=("tail",))
    with pytest.raises(ValueError, match="proposal_cost_slack"):
        TrackerSettings(proposal_cost_slack=0.9)
    with pytest.raises(ValueError, match="proposal_gain"):
        TrackerSettings(proposal_gain=-0.1)


def test_proposal_count_limit_trades_cost_for_explained_voxels() -> None:
    # Strict (ratio and cluster triggers): a cheaper refit needs only a lower count.
    assert proposal_count_limit(0.02, 0.015, 500, 800, 1.25, 0.1) == 500.0
    # A dearer refit within the slack must explain a tenth of the limb's voxels more.
    assert proposal_count_limit(0.02, 0.022, 500, 800, 1.25, 0.1) == pytest.approx(420.0)
    # Beyond the slack nothing is kept, whatever the count.
    assert proposal_count_limit(0.02, 0.026, 500, 800, 1.25, 0.1) is None
    # A slack of 1 is the strict rule alone.
    assert proposal_count_limit(0.02, 0.021, 500, 800, 1.0, 0.1) is None
    # Contact (not strict): even a cheaper refit must explain the gain.
    assert proposal_count_limit(0.02, 0.015, 500, 800, 1.6, 0.1, strict=False) == (
        pytest.approx(420.0))
    assert proposal_count_limit(0.02, 0.031, 500, 800, 1.6, 0.1, strict=False) == (
        pytest.approx(420.0))
    assert proposal_count_limit(0.02, 0.033, 500, 800, 1.6, 0.1, strict=False) is None
