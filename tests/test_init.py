"""Automatic initialisation (workers/tracker/init.py): sweeps, shape fit, re-initialisation."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
from hulls import LIMB_INDEX, VOXEL, perfect_hull

import workers.tracker.init as init_module
from service import skeleton as sk
from workers.tracker.init import (
    ARM_PARTS,
    FIT_RESOLUTION,
    NoSpreadPose,
    _between_legs,
    _data_terms,
    _finger_tips,
    _LinearShape,
    _tip_residuals,
    _TipAnchor,
    _vertex_areas,
    dimensions_for_height,
    fit_shape,
    fit_shape_frames,
    initial_pose,
    initialise,
    largest_component,
    measure_hull,
    parts_data_cost,
    planted_feet,
    refit_body,
    refit_legs,
)
from workers.tracker.limits import constrain
from workers.tracker.mesh import BodyShape
from workers.tracker.model import BodyModel
from workers.tracker.pipeline import FrameTracker, PipelineSettings
from workers.tracker.tracker import TrackerSettings


@pytest.fixture(scope="module")
def model() -> BodyModel:
    return BodyModel()


def limb_error(model: BodyModel, params: np.ndarray, truth_model: BodyModel,
               truth: np.ndarray) -> np.ndarray:
    """Per-limb-joint distance (12,), metres."""
    return np.linalg.norm(model.joint_array(params)[LIMB_INDEX]
                          - truth_model.joint_array(truth)[LIMB_INDEX], axis=1)


# -- sweeps and the table ------------------------------------------------------------------------

@pytest.mark.parametrize(("height", "heading", "shape"),
                         [(1.50, 0.3, True), (1.75, 2.2, True), (1.95, -2.6, True),
                          (1.62, -0.9, True), (1.50, 0.3, False), (1.95, -2.6, False)])
def test_initialisation_recovers_position_heading_height(height: float, heading: float,
                                                         shape: bool) -> None:
    dims = sk.BodyDimensions().scaled(height)
    subject = BodyModel(dims)
    truth = sk.spread_arms_params((0.4, -0.3, 0.0), heading, dims=dims)
    # shape=False: the sweeps, the table and the SMD pose fit only.
    ini = initialise(perfect_hull(subject, truth), VOXEL, np.random.default_rng(0), shape=shape)
    m = ini.measurements
    assert abs(m.height - height) < 0.04
    dh = (m.heading - heading + math.pi) % (2 * math.pi) - math.pi
    assert abs(dh) < math.radians(5.0)
    np.testing.assert_allclose(ini.params[:3], truth[:3], atol=0.03)
    err = limb_error(ini.model, ini.params, subject, truth)
    # Perfect hulls: voxels around the surface, not outside it as real hull voxels are,
    # so the half-voxel offset of the shape fit makes the model ~1 cm thin (measured
    # 9-15 mm mean, 19-26 max).
    assert err.mean() < (0.02 if shape else 0.03)
    if shape:
        assert ini.model.dims.height == pytest.approx(height, abs=0.03)
        assert err.max() < 0.04


def test_a_known_body_is_posed_and_kept() -> None:
    # A second pass's initialisation (`hulltrack track --passes 2`): the body a first pass
    # learnt, here legs 8 % longer than the table's, is posed on the spread-arms hull (the
    # pelvis raised by the legs' difference first) and returned unchanged.
    table = dimensions_for_height(1.70)
    leg = table.thigh + table.shank
    dims = replace(table, thigh=table.thigh * 1.08, shank=table.shank * 1.08,
                   spine=table.spine - 0.08 * leg)
    body = BodyModel(dims)
    truth = sk.spread_arms_params((0.3, -0.2, 0.0), 1.1, dims=dims)
    hull = perfect_hull(body, truth)
    ini = initialise(hull, VOXEL, np.random.default_rng(0), body=body)
    assert ini.model is body and ini.cost > 0.0
    err = limb_error(body, ini.params, body, truth)
    # Measured 7 mm mean, 8 max; the shape fit from the table on the same hull: 13 and 27.
    assert err.mean() < 0.01 and err.max() < 0.015
    assert abs(ini.measurements.height - dims.height) < 0.04


def test_no_spread_pose_is_reported(model: BodyModel) -> None:
    rest = sk.rest_params()
    with pytest.raises(NoSpreadPose, match="arm span"):
        measure_hull(perfect_hull(model, rest), VOXEL)
    with pytest.raises(NoSpreadPose, match="voxels"):
        measure_hull(np.zeros((10, 3)), VOXEL)


def test_a_phantom_blob_does_not_change_the_measurements(model: BodyModel) -> None:
    hull = perfect_hull(model, sk.spread_arms_params())
    clean = measure_hull(hull, VOXEL)
    # A 10 cm cube of voxels in a corner of the volume, above head height.
    g = np.arange(5) * VOXEL
    blob = np.stack(np.meshgrid(g, g, g), axis=-1).reshape(-1, 3) + np.array([1.3, -0.4, 2.2])
    noisy = measure_hull(np.concatenate([hull, blob.astype(np.float32)]), VOXEL)
    assert noisy.height == pytest.approx(clean.height)
    np.testing.assert_allclose(noisy.hands, clean.hands)
    assert len(largest_component(blob, VOXEL)) == len(blob)


def test_heading_follows_the_hands_not_ghost_volume_about_the_chest(model: BodyModel) -> None:
    heading = 0.4
    truth = sk.spread_arms_params((0.1, 0.2, 0.0), heading)
    hull = perfect_hull(model, truth)
    # A 4-camera ghost: a slab joined to the chest, diagonal to the body (as the ghost
    # cones of diagonal cameras are), 60 x 16 x 40 cm.
    joints = model.joints(truth)
    chest = 0.5 * (joints["l_shoulder"] + joints["r_shoulder"]) - np.array([0.0, 0.0, 0.25])
    u, w = np.meshgrid(np.arange(-0.3, 0.3, VOXEL), np.arange(-0.2, 0.2, VOXEL), indexing="ij")
    diagonal = np.array([math.cos(heading + 0.8), math.sin(heading + 0.8), 0.0])
    slab = [chest + a * diagonal + np.array([0.0, 0.0, c]) + t * np.cross(diagonal, (0, 0, 1))
            for a, c in zip(u.ravel(), w.ravel(), strict=True) for t in np.arange(0.0, 0.17, 0.04)]
    ghosted = np.concatenate([hull, np.asarray(slab)])
    m = measure_hull(ghosted, VOXEL)
    dh = (m.heading - heading + math.pi) % (2 * math.pi) - math.pi
    assert abs(dh) < math.radians(2.0)
    # The slab does tilt the upper body's principal axis (what the heading once was).
    upper = ghosted[ghosted[:, 2] > 0.9][:, :2]
    w_, vecs = np.linalg.eigh(np.cov((upper - upper.mean(0)).T))
    axis = vecs[:, int(np.argmax(w_))]
    tilt = (math.atan2(axis[1], axis[0]) - heading + math.pi / 2) % math.pi - math.pi / 2
    assert abs(tilt) > math.radians(4.0)


def test_anthropometric_dimensions_have_the_height() -> None:
    for h in (1.5, 1.75, 1.95):
        d = dimensions_for_height(h)
        assert d.height == pytest.approx(h)
        assert d.upper_arm == pytest.approx(0.186 * h)


# -- the linearised shape and the shape fit --------------------------------------------------------

def test_linearised_shape_matches_a_rebuilt_mesh() -> None:
    dims = dimensions_for_height(1.7)
    lin = _LinearShape(dims, BodyShape.for_dimensions(dims))
    theta = np.ones(len(lin.names))
    theta[lin.names.index("thigh")] = 1.06
    theta[lin.names.index("spine")] = 0.95
    theta[lin.names.index("leg_girth")] = 1.1
    params = sk.spread_arms_params((0.2, 0.1, 0.0), 0.4, dims=dims)
    linear, _ = lin.vertices(params, theta)
    d, shape = lin.shape_of(theta)
    rebuilt = BodyModel(d, shape, FIT_RESOLUTION).skin(params)
    # The mesh is nearly linear in the factors: millimetres for 5-10 % changes.
    assert np.abs(linear - rebuilt).max() < 0.004
    # ... and the unchanged shape is exact.
    base, _ = lin.vertices(params, np.ones(len(lin.names)))
    np.testing.assert_allclose(base, lin.model.skin(params), atol=1e-12)


def test_shape_fit_recovers_a_subject_far_from_the_table() -> None:
    # Short spine, long legs, long upper arms, short hands and narrow hips (a 1.55 m
    # subject like the CMU clips'), at the same stature the hull measures.
    table = dimensions_for_height(1.55)
    dims = replace(table, spine=table.spine * 0.88, thigh=table.thigh * 1.06,
                   shank=table.shank * 1.06, upper_arm=table.upper_arm * 1.1,
                   hand=table.hand * 0.7, hip_half_width=table.hip_half_width * 0.85)
    dims = replace(dims, neck_to_head=dims.neck_to_head + 1.55 - dims.height)
    subject = BodyModel(dims)
    truth = sk.spread_arms_params((0.3, -0.2, 0.0), 1.1, dims=dims)
    hull = perfect_hull(subject, truth)
    before = initialise(hull, VOXEL, np.random.default_rng(0), shape=False)
    after = initialise(hull, VOXEL, np.random.default_rng(0), shape=True)
    err_before = limb_error(before.model, before.params, subject, truth)
    err_after = limb_error(after.model, after.params, subject, truth)
    assert err_after.mean() < 0.7 * err_before.mean()
    assert err_after.mean() < 0.025
    # Hips and knees follow the spine and legs (the elbow along a straight arm
    # stays a guess: the spread pose does not show it).
    legs = [sk.LIMB_JOINTS.index(j) for j in ("l_hip", "r_hip", "l_knee", "r_knee")]
    assert err_after[legs].max() < 0.5 * err_before[legs].min()
    assert abs(after.model.dims.spine - dims.spine) < 0.5 * abs(table.spine - dims.spine)
    leg = after.model.dims.thigh + after.model.dims.shank
    assert abs(leg - dims.thigh - dims.shank) < 0.5 * abs(table.thigh + table.shank
                                                          - dims.thigh - dims.shank)
    # The head top is not fitted from above (see fit_shape): up to 3 cm short.
    assert after.model.dims.height == pytest.approx(1.55, abs=0.03)
    # Vertex indices and faces do not change with the shape.
    assert after.model.n_vertices == before.model.n_vertices



# -- the finger-tip anchor (fit_shape on hulls whose finger tips are carved) -----------------------

def voxelised_synthetic_body(dims: sk.BodyDimensions, params: np.ndarray,
                             voxel: float = VOXEL,
                             ghost: Callable[[np.ndarray], np.ndarray] | None = None
                             ) -> np.ndarray:
    """Surface voxel centres (M, 3) of the *synthetic* subject (workers.synth's primitives).

    A voxel is occupied when its centre lies inside the body, as a hull's voxel is when
    its centre projects inside every silhouette: the hand ellipsoid's last centimetres,
    thinner than a voxel, are carved, as a real hull carves finger tips. ``ghost``
    (voxel centres (N, 3) -> bool (N,)) adds ghost volume; none by default.
    """
    from scipy.spatial import cKDTree

    from workers.synth.body import inside, posed_primitives

    near_surface = BodyModel(dims).skin(params)
    lo = np.floor((near_surface.min(axis=0) - 0.1) / voxel) * voxel
    n = np.ceil((near_surface.max(axis=0) - lo + 0.1) / voxel).astype(int)
    index = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
    centres = lo + (index + 0.5) * voxel
    # Only centres near the model's surface are tested (the solid's inside is filled in).
    close = cKDTree(near_surface).query(centres, distance_upper_bound=0.06)[0] < np.inf
    occupied = np.zeros(len(centres), dtype=bool)
    occupied[close] = inside(centres[close], posed_primitives(params, dims))
    if ghost is not None:
        occupied |= ghost(centres)
    grid = occupied.reshape(tuple(n))
    grid = grid | np.asarray(ndimage_fill(grid))
    padded = np.pad(grid, 1)
    interior = grid.copy()
    for axis in range(3):
        for shift in (-1, 1):
            interior &= np.roll(padded, shift, axis=axis)[1:-1, 1:-1, 1:-1]
    return centres.reshape(*n, 3)[grid & ~interior]


def ndimage_fill(grid: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    return np.asarray(ndimage.binary_fill_holes(grid))


def test_fitted_arms_reach_the_carved_finger_tips_of_a_synthetic_body() -> None:
    # The default 1.75 m subject: its synthetic hand ends at 0.89 of the hand length and
    # its thin end is carved, so the hull reaches ~0.70 m from the shoulder, the true
    # dimensions 0.73 m. Without the anchor the fit retracted the arm to 0.686 m
    # (forearm x0.88, hand x0.90) and put the wrists 29-30 mm inwards (measured).
    dims = sk.BodyDimensions()
    truth = sk.spread_arms_params((0.2, -0.1, 0.0), 0.3, dims=dims)
    hull = voxelised_synthetic_body(dims, truth)
    ini = initialise(hull, VOXEL, np.random.default_rng(0))
    fitted = ini.model.dims
    reach = fitted.upper_arm + fitted.forearm + fitted.hand
    true_reach = dims.upper_arm + dims.forearm + dims.hand
    # Measured with the anchor: 0.713 m, wrists 12 mm.
    assert abs(reach - true_reach) < 0.03
    err = limb_error(ini.model, ini.params, BodyModel(dims), truth)
    wrists = [sk.LIMB_JOINTS.index(j) for j in ("l_wrist", "r_wrist")]
    assert err[wrists].max() < 0.02
    assert err.mean() < 0.02


# -- ghost volume between the legs -----------------------------------------------------------------

def test_between_legs_is_the_region_under_the_hips_between_the_leg_axes() -> None:
    dims = sk.BodyDimensions()
    params = sk.spread_arms_params((0.3, -0.2, 0.0), 0.7, dims=dims)
    joints = sk.forward_kinematics(params, dims).joints
    centre = (joints["l_hip"] + joints["r_hip"]) / 2.0
    knees = (joints["l_knee"] + joints["r_knee"]) / 2.0
    lateral = joints["r_knee"] - joints["l_knee"]
    up = np.array([0.0, 0.0, 1.0])
    points = np.stack([
        centre - 0.05 * up,                 # just under the crotch: between
        knees,                              # between the knees: between
        knees + 0.1 * np.cross(lateral, up),  # in front of the knees' middle: between
        joints["l_knee"] - 0.2 * lateral,   # outside the left knee
        joints["r_knee"] + 0.2 * lateral,   # outside the right knee
        centre + 0.05 * up,                 # above the hips
        (joints["l_ankle"] + joints["r_ankle"]) / 2.0 - 0.05 * up,  # under the ankles
    ])
    np.testing.assert_array_equal(_between_legs(points, joints),
                                  [True, True, True, False, False, False, False])


def crotch_ghost(dims: sk.BodyDimensions, params: np.ndarray) -> Callable[[np.ndarray],
                                                                         np.ndarray]:
    """Ghost volume between the thighs, from the hips down to the knees, as deep as the
    thighs (what a 4-camera hull adds there: no camera sees into the crotch)."""
    joints = sk.forward_kinematics(params, dims).joints
    lateral = joints["r_hip"] - joints["l_hip"]
    lateral /= np.linalg.norm(lateral)
    centre = (joints["l_hip"] + joints["r_hip"]) / 2.0
    forward = np.cross([0.0, 0.0, 1.0], lateral)
    hip_z, knee_z = float(centre[2]), float(joints["l_knee"][2])

    def ghost(centres: np.ndarray) -> np.ndarray:
        # Where each thigh's axis is at the voxel's height (hip to knee, linearly).
        t = np.clip((hip_z - centres[:, 2]) / (hip_z - knee_z), 0.0, 1.0)[:, None]
        left = joints["l_hip"] + t * (joints["l_knee"] - joints["l_hip"])
        right = joints["r_hip"] + t * (joints["r_knee"] - joints["r_hip"])
        side = (centres - centre) @ lateral
        return ((centres[:, 2] < hip_z) & (centres[:, 2] > knee_z)
                & (side > (left - centre) @ lateral) & (side < (right - centre) @ lateral)
                & (np.abs((centres - centre) @ forward) < 0.07))

    return ghost


def test_a_ghost_between_the_legs_does_not_shorten_the_legs(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # CMU-like legs (x1.08 on the table's, the spine shorter) at 1.55 m: the crotch ghost made
    # the table's short legs the cheapest basin (the hips 60-70 mm low on the 4-camera CMU
    # takes). Measured without the rule: hips 71 mm low, knees 40; with it 21 and 12 mm.
    table = dimensions_for_height(1.55)
    dims = replace(table, spine=table.spine - 0.08 * (table.thigh + table.shank),
                   thigh=table.thigh * 1.08, shank=table.shank * 1.08)
    truth = sk.spread_arms_params((0.2, -0.1, 0.0), 0.4, dims=dims)
    subject = BodyModel(dims)
    legs = [sk.LIMB_JOINTS.index(j) for j in ("l_hip", "r_hip", "l_knee", "r_knee")]
    with_ghost = voxelised_synthetic_body(dims, truth, ghost=crotch_ghost(dims, truth))
    default = init_module.CROTCH_GHOST_MARGIN
    assert default is not None          # the rule is on by default
    errors = {}
    for margin in (None, default):
        monkeypatch.setattr(init_module, "CROTCH_GHOST_MARGIN", margin)
        ini = initialise(with_ghost, VOXEL, np.random.default_rng(0))
        errors[margin] = limb_error(ini.model, ini.params, subject, truth)
    off, on = errors[None], errors[default]
    assert off[legs].max() > 0.05      # the bias is there without the rule
    assert on[legs].max() < 0.035
    assert on.mean() < off.mean()


def test_the_crotch_rule_keeps_the_legs_of_a_ghost_free_hull() -> None:
    # Without ghosts the rule must not make the legs longer: the real crotch, a few
    # centimetres below a model crotch set too high, still counts (the margin). Measured
    # with the table subject: hips 2-3 mm, knees 5 (a margin of 1 cm: hips 26-27 mm high).
    dims = dimensions_for_height(1.55)
    truth = sk.spread_arms_params((0.2, -0.1, 0.0), 0.4, dims=dims)
    ini = initialise(voxelised_synthetic_body(dims, truth), VOXEL, np.random.default_rng(0))
    err = limb_error(ini.model, ini.params, BodyModel(dims), truth)
    legs = [sk.LIMB_JOINTS.index(j) for j in ("l_hip", "r_hip", "l_knee", "r_knee")]
    assert err[legs].max() < 0.015


def test_vertex_areas_share_the_surface_area() -> None:
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]])
    faces = np.array([[0, 1, 2], [0, 3, 1]])
    np.testing.assert_allclose(_vertex_areas(x, faces), [(1.0 + 1.5) / 3, (1.0 + 1.5) / 3,
                                                         1.0 / 3, 1.5 / 3])
    model = BodyModel(resolution=FIT_RESOLUTION)
    v = model.skin(sk.spread_arms_params())
    f = model.faces
    total = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]),
                                 axis=1).sum()
    assert _vertex_areas(v, f).sum() == pytest.approx(total)


def test_finger_tips_are_the_hand_vertices_farthest_from_the_shoulders() -> None:
    model = BodyModel(resolution=FIT_RESOLUTION)
    params = sk.spread_arms_params()
    x = model.skin(params)
    joints = model.joints(params)
    for side, tip in zip(("l", "r"), _finger_tips(model), strict=True):
        hand = model.vertices_of_part(f"{side}_hand")
        reach = np.linalg.norm(x[hand] - joints[f"{side}_shoulder"], axis=1)
        assert np.linalg.norm(x[tip] - joints[f"{side}_shoulder"]) > reach.max() - 0.005


def test_tip_anchor_measures_the_shortfall_and_its_gradient() -> None:
    dims = dimensions_for_height(1.7)
    lin = _LinearShape(dims, BodyShape.for_dimensions(dims))
    params = sk.spread_arms_params((0.1, 0.2, 0.0), 0.0, arm_angle=math.pi / 2, dims=dims)
    theta = np.ones(len(lin.names))
    x, _ = lin.vertices(params, theta)
    surface = np.flatnonzero(lin.model.surface_mask)
    # The model's own surface, and the left hand's hull going on 6 cm beyond its tip
    # along the (horizontal) forearm, towards -x.
    left_tip = x[lin.tips[0]]
    extra = left_tip + np.outer(np.linspace(0.01, 0.06, 6), [-1.0, 0.0, 0.0])
    hull = np.concatenate([x[surface], extra])
    from scipy.spatial import cKDTree

    tree = cKDTree(hull)
    anchor = _TipAnchor(weight=0.1, margin=0.01)
    pose = sk.forward_kinematics(params, lin.shape_of(theta)[0])
    ids, dirs, res = _tip_residuals(lin, hull, tree, pose, x, anchor)
    # Left: 6 cm + the margin short; right: only the margin (its hull ends at the tip).
    assert ids == list(lin.tips)
    np.testing.assert_allclose(res, [-0.07, -0.01], atol=1e-6)
    np.testing.assert_allclose(dirs[0], [-1.0, 0.0, 0.0], atol=1e-6)
    # The anchor's share of the cost and of the Gauss-Newton gradient: moving the body
    # along -x shortens the left shortfall one for one (a translation keeps the target).
    off = _data_terms(lin, surface, hull, tree, 0.0, params, theta, True)
    on = _data_terms(lin, surface, hull, tree, 0.0, params, theta, True, anchor)
    assert on[0] - off[0] == pytest.approx(0.1 * (0.07 ** 2 + 0.01 ** 2), rel=1e-9)
    assert on[2] is not None and off[2] is not None
    gradient = on[2] - off[2]

    def anchor_cost(p: np.ndarray) -> float:
        xp, _ = lin.vertices(p, theta)
        pose_p = sk.forward_kinematics(p, lin.shape_of(theta)[0])
        r = _tip_residuals(lin, hull, tree, pose_p, xp, anchor)[2]
        return 0.1 * float(r @ r)

    for axis in range(3):
        step = np.zeros(sk.N_PARAMS)
        step[axis] = 1e-4
        numeric = (anchor_cost(params + step) - anchor_cost(params - step)) / 2e-4
        assert gradient[axis] == pytest.approx(numeric / 2.0, abs=1e-7)
    assert gradient[0] == pytest.approx(0.1 * (0.07 - 0.01), abs=1e-6)


# -- the floor anchor ------------------------------------------------------------------------------

def _lowest(ini: object) -> float:
    model, params = ini.model, ini.params  # type: ignore[attr-defined]
    return float(model.skin(params)[:, 2].min())


def test_the_floor_anchor_puts_the_feet_on_the_floor(monkeypatch: pytest.MonkeyPatch) -> None:
    # A 1.55 m subject with shanks 8 % longer than the table's, standing on z = 0: the
    # hull's lowest voxel centres lie half a voxel above the floor, and without the anchor
    # the soles' pairs lifted the feet 18 mm, shortened the shanks and put the ankles
    # 22 mm off (measured: with it -0.2 mm, shank 0.413 m for the true 0.412, ankles 7 mm).
    table = dimensions_for_height(1.55)
    dims = replace(table, shank=table.shank * 1.08)
    truth = sk.spread_arms_params((0.2, -0.1, 0.0), 0.3, dims=dims)
    hull = voxelised_synthetic_body(dims, truth)
    assert hull[:, 2].min() == pytest.approx(VOXEL / 2)
    on = initialise(hull, VOXEL, np.random.default_rng(0))
    # A hull that does not stand on the world's floor gets no anchor.
    lifted = initialise(hull + np.array([0.0, 0.0, 0.3]), VOXEL, np.random.default_rng(0))
    monkeypatch.setattr(init_module, "FLOOR_WEIGHT", 0.0)
    off = initialise(hull, VOXEL, np.random.default_rng(0))
    assert abs(_lowest(on)) < 0.003 < 0.01 < _lowest(off)
    assert _lowest(lifted) == pytest.approx(_lowest(off) + 0.3, abs=0.005)
    ankles = [sk.LIMB_JOINTS.index(j) for j in ("l_ankle", "r_ankle")]
    err_on = limb_error(on.model, on.params, BodyModel(dims), truth)
    err_off = limb_error(off.model, off.params, BodyModel(dims), truth)
    assert err_on[ankles].max() < min(0.012, 0.5 * err_off[ankles].min())
    assert abs(on.model.dims.shank - dims.shank) < 0.5 * abs(off.model.dims.shank - dims.shank)
    assert err_on.mean() < err_off.mean()


def test_floor_anchor_measures_the_feet_and_its_gradient() -> None:
    dims = dimensions_for_height(1.7)
    lin = _LinearShape(dims, BodyShape.for_dimensions(dims))
    params = sk.spread_arms_params((0.1, 0.2, 0.0), 0.0, dims=dims)
    params[2] += 0.02  # the feet 2 cm above the floor
    theta = np.ones(len(lin.names))
    x, _ = lin.vertices(params, theta)
    surface = np.flatnonzero(lin.model.surface_mask)
    from scipy.spatial import cKDTree

    hull = x[surface]
    tree = cKDTree(hull)
    heights = [x[ids, 2].min() for ids in lin.foot_ids]
    # Weight 0 keeps the anchor's sole rule, so the difference is the anchor alone.
    zero = _data_terms(lin, surface, hull, tree, 0.0, params, theta, True, floor=(0.0, 0.0))
    on = _data_terms(lin, surface, hull, tree, 0.0, params, theta, True, floor=(0.3, 0.0))
    assert on[0] - zero[0] == pytest.approx(0.3 * sum(h * h for h in heights), rel=1e-9)
    assert on[2] is not None and zero[2] is not None
    gradient = on[2] - zero[2]
    # A vertical translation lifts both feet one for one (the Gauss-Newton half-gradient).
    assert gradient[2] == pytest.approx(0.3 * sum(heights), rel=1e-6)
    np.testing.assert_allclose(gradient[:2], 0.0, atol=1e-9)
    # The soles' pairs are dropped: on the model's own surface they cost nothing anyway,
    # so the data terms agree; shifted down 3 cm the sole voxels only cost without the rule.
    plain = _data_terms(lin, surface, hull, tree, 0.0, params, theta, False)
    assert zero[0] == pytest.approx(plain[0], abs=1e-9)
    normals = init_module.vertex_normals(x, lin.model.faces)[surface]
    soles = lin.foot_mask[surface] & (normals[:, 2] < -0.5)
    moved = hull.copy()
    moved[soles, 2] -= 0.03
    tree_m = cKDTree(moved)
    with_rule = _data_terms(lin, surface, moved, tree_m, 0.0, params, theta, False,
                            floor=(0.0, 0.0))[0]
    without = _data_terms(lin, surface, moved, tree_m, 0.0, params, theta, False)[0]
    assert with_rule < 0.5 * without


def _bent_elbows(dims: sk.BodyDimensions, bend: float) -> np.ndarray:
    """The spread pose with both elbows bent ``bend`` radians and the knees a little."""
    p = sk.spread_arms_params((0.1, 0.2, 0.0), 0.5, dims=dims)
    p[20] = p[21] = bend
    p[22] = p[23] = 0.4
    return p


def _split_arms(height: float, upper: float) -> tuple[sk.BodyDimensions, sk.BodyDimensions]:
    """The table's lengths for ``height`` (m) and a subject's with the upper arm ``upper``
    times the table's at the same reach (the forearm and hand scaled to make it up)."""
    table = dimensions_for_height(height)
    reach = table.upper_arm + table.forearm + table.hand
    rest = (reach - upper * table.upper_arm) / (table.forearm + table.hand)
    return table, replace(table, upper_arm=upper * table.upper_arm,
                          forearm=table.forearm * rest, hand=table.hand * rest)


def test_several_frame_refit_moves_the_elbow_towards_the_truth() -> None:
    # A subject whose upper arms are 20 % longer than the table's at the same reach
    # (forearm and hand shorter): the spread pose cannot show it, bent elbows can.
    table, dims = _split_arms(1.6, 1.2)
    reach = table.upper_arm + table.forearm + table.hand
    subject = BodyModel(dims, resolution=FIT_RESOLUTION)
    shape = BodyShape.for_dimensions(table)
    poses = [sk.spread_arms_params((0.1, 0.2, 0.0), 0.5, dims=dims),
             _bent_elbows(dims, 1.2), _bent_elbows(dims, 0.7)]
    hulls = [perfect_hull(subject, p) for p in poses]
    fit = refit_body(table, shape, poses, hulls, VOXEL, start_iterations=3, iterations=4,
                     splits=(1.0, 1.2))
    assert fit.factors["arm_split"] == 1.2
    assert fit.cost < fit.start_cost
    assert abs(fit.dims.upper_arm - dims.upper_arm) < 0.4 * abs(table.upper_arm - dims.upper_arm)
    # The elbows of the bent frames come closer to the truth than with the table body.
    elbows = [sk.ALL_JOINTS.index(j) for j in ("l_elbow", "r_elbow")]
    refitted = BodyModel(fit.dims, fit.shape, FIT_RESOLUTION)
    start = BodyModel(table, shape, FIT_RESOLUTION)
    for k in (1, 2):
        truth = subject.joint_array(poses[k])[elbows]
        before = np.linalg.norm(start.joint_array(poses[k])[elbows] - truth, axis=1)
        after = np.linalg.norm(refitted.joint_array(fit.poses[k])[elbows] - truth, axis=1)
        assert after.max() < 0.5 * before.min()
    # The reach the spread pose measured is kept.
    got = fit.dims.upper_arm + fit.dims.forearm + fit.dims.hand
    assert got == pytest.approx(reach, rel=0.03)
    # A split must win by split_margin: with an unreachable margin the first one stays.
    kept = refit_body(table, shape, poses, hulls, VOXEL, start_iterations=3, iterations=4,
                      splits=(1.0, 1.2), split_margin=0.99)
    assert kept.factors["arm_split"] == 1.0
    assert abs(kept.dims.upper_arm - table.upper_arm) < abs(kept.dims.upper_arm - dims.upper_arm)
    with pytest.raises(ValueError, match="split_margin"):
        refit_body(table, shape, poses, hulls, VOXEL, split_margin=1.0)
    with pytest.raises(ValueError, match="no arm split is feasible"):
        refit_body(table, shape, poses, hulls, VOXEL, splits=(3.0,))


def test_several_frame_refit_shortens_long_upper_arms() -> None:
    # Upper arms 12 % shorter than the table's (CC cc_006_10's subject: x0.86), elbows
    # bent as in a dribble: the arms' own cost chooses x0.9 over the table's split.
    table, dims = _split_arms(1.8, 0.88)
    subject = BodyModel(dims, resolution=FIT_RESOLUTION)
    shape = BodyShape.for_dimensions(table)
    poses = [_bent_elbows(dims, 1.6), _bent_elbows(dims, 2.1)]
    hulls = [perfect_hull(subject, p) for p in poses]
    fit = refit_body(table, shape, poses, hulls, VOXEL, start_iterations=3, iterations=3,
                     splits=(1.0, 1.1, 0.9))
    assert fit.factors["arm_split"] == 0.9
    assert abs(fit.dims.upper_arm - dims.upper_arm) < 0.4 * abs(table.upper_arm - dims.upper_arm)


def test_parts_data_cost_splits_the_data_cost_by_the_model_vertices() -> None:
    table = dimensions_for_height(1.7)
    shape = BodyShape.for_dimensions(table)
    subject = BodyModel(replace(table, upper_arm=table.upper_arm * 1.1), resolution=FIT_RESOLUTION)
    poses = [_bent_elbows(table, 1.2), _bent_elbows(table, 0.6)]
    hulls = [perfect_hull(subject, p) for p in poses]
    names = BodyModel(table, resolution=FIT_RESOLUTION).part_names
    whole = fit_shape_frames(table, shape, poses, hulls, VOXEL, 0, free_shape=False).data_cost
    assert parts_data_cost(table, shape, poses, hulls, VOXEL, names) == pytest.approx(whole)
    # Every pair belongs to one model vertex: the parts' costs add up to the whole.
    arms = parts_data_cost(table, shape, poses, hulls, VOXEL, ARM_PARTS)
    rest = parts_data_cost(table, shape, poses, hulls, VOXEL,
                           [n for n in names if n not in ARM_PARTS])
    assert arms > 0.0 and rest > 0.0
    assert arms + rest == pytest.approx(whole)
    # The arms' cost alone is where the wrong elbow shows: the larger share of the error.
    assert arms / whole > 0.5 * len(ARM_PARTS) / len(names)
    with pytest.raises(ValueError, match="parts must name model parts"):
        parts_data_cost(table, shape, poses, hulls, VOXEL, ["tail"])
    with pytest.raises(ValueError, match="one pose per hull"):
        parts_data_cost(table, shape, poses, hulls[:1], VOXEL, ARM_PARTS)


def test_several_frame_refit_keeps_a_table_subject() -> None:
    table = dimensions_for_height(1.7)
    subject = BodyModel(table, resolution=FIT_RESOLUTION)
    poses = [_bent_elbows(table, 1.1)]
    hulls = [perfect_hull(subject, poses[0])]
    fit = fit_shape_frames(table, BodyShape.for_dimensions(table), poses, hulls, VOXEL, 4)
    assert fit.dims.upper_arm == pytest.approx(table.upper_arm, rel=0.03)
    assert fit.dims.thigh == pytest.approx(table.thigh, rel=0.03)
    np.testing.assert_allclose(fit.poses[0][:3], poses[0][:3], atol=0.01)
    with pytest.raises(ValueError, match="one pose per hull"):
        fit_shape_frames(table, BodyShape.for_dimensions(table), poses, [], VOXEL)
    with pytest.raises(ValueError, match=r"hulls\[0\] must have shape"):
        fit_shape_frames(table, BodyShape.for_dimensions(table), poses, [np.zeros((3, 3))],
                         VOXEL)

def _crouch(dims: sk.BodyDimensions, knee: float) -> np.ndarray:
    """The spread pose crouched: both hips flexed by half the knee bend, the pelvis
    lowered until the ankles are back at their standing height."""
    p = sk.spread_arms_params((0.1, 0.2, 0.0), 0.5, dims=dims)
    ankle_z = sk.forward_kinematics(p, dims).joints["l_ankle"][2]
    for sign in (1.0, -1.0):  # the flexion's sign is the one the hip limits keep
        q = p.copy()
        q[12] = q[15] = sign * 0.5 * knee
        q[22] = q[23] = knee
        if np.allclose(constrain(q), q):
            break
    else:
        raise AssertionError("no feasible crouch")
    q[2] -= sk.forward_kinematics(q, dims).joints["l_ankle"][2] - ankle_z
    return q


def _standing_crouch(dims: sk.BodyDimensions, knee: float) -> np.ndarray:
    """:func:`_crouch` with the synthetic subject's lowest point on the floor (z = 0):
    the model has no ankle, so a crouch tips the feet and the crouch's toes go lower."""
    q = _crouch(dims, knee)
    q[2] -= voxelised_synthetic_body(dims, q)[:, 2].min() - VOXEL / 2
    return q


def test_planted_feet_needs_the_floor_layer_under_a_low_foot() -> None:
    table = dimensions_for_height(1.7)
    lin = _LinearShape(table, BodyShape.for_dimensions(table))
    stand = _standing_crouch(table, 0.6)
    hull = voxelised_synthetic_body(table, stand)
    assert planted_feet(lin, stand, hull, VOXEL, 0.0) == (True, True)
    # The left foot lifted 15 cm: its lowest vertex is too high, though the right
    # foot's floor layer lies near it.
    lifted = stand.copy()
    lifted[sk.L_HIP] = stand[sk.L_HIP] * 2.2
    lifted[sk.L_KNEE] = 1.6
    hull_lifted = voxelised_synthetic_body(table, lifted)
    low_left = BodyModel(table).skin(lifted)[lin.foot_ids[0], 2].min()
    assert low_left > 0.1
    assert planted_feet(lin, lifted, hull_lifted, VOXEL, 0.0) == (False, True)
    # A hull whose floor layer is elsewhere: nothing stands on z = 0.
    assert planted_feet(lin, stand, hull + np.float32(0.3), VOXEL, 0.0) == (False, False)
    # A low foot without the floor layer under it (the hull cut above the feet).
    cut = hull[hull[:, 2] > 0.03]
    assert planted_feet(lin, stand, cut, VOXEL, 0.0) == (False, False)


def test_the_refit_stands_planted_feet_on_the_floor() -> None:
    # The tracker's poses stand 2 cm high (its feet float when the shanks are short):
    # without the floor rule the soles' pairs, matched to the hull's floor layer half a
    # voxel up, leave the feet 3-4 mm high and the ankles 30-33 mm off (measured); with
    # it the lowest vertex is at the floor within 2 mm, the ankles 25-27 mm off and the
    # short shank lengthens (0.384 -> 0.390 m, the subject's 0.412).
    table = dimensions_for_height(1.55)
    dims = replace(table, shank=table.shank * 1.08)
    truths = [_standing_crouch(dims, 0.8), _standing_crouch(dims, 1.2)]
    hulls = [voxelised_synthetic_body(dims, p) for p in truths]
    starts = [p + np.eye(sk.N_PARAMS)[2] * 0.02 for p in truths]
    shape = BodyShape.for_dimensions(table)
    fits = {floor: fit_shape_frames(table, shape, starts, hulls, VOXEL, 8, floor=floor)
            for floor in (None, 0.0)}
    lowest, ankles = {}, {}
    ankle_ids = [sk.LIMB_JOINTS.index(j) for j in ("l_ankle", "r_ankle")]
    for floor, fit in fits.items():
        model = BodyModel(fit.dims, fit.shape)
        lowest[floor] = np.array([model.skin(p)[:, 2].min() for p in fit.poses])
        ankles[floor] = np.array([limb_error(model, p, BodyModel(dims), t)[ankle_ids]
                                  for p, t in zip(fit.poses, truths, strict=True)])
    assert np.abs(lowest[0.0]).max() < 0.002 < 0.0025 < lowest[None].min()
    assert ankles[0.0].max() < ankles[None].min()
    assert abs(fits[0.0].dims.shank - dims.shank) < abs(fits[None].dims.shank - dims.shank)


def test_leg_refit_finds_legs_the_spread_pose_could_not_show() -> None:
    # Legs 8 % longer than the table's at the same stature (the spine shorter), as the
    # CMU subjects: tracked with the table's legs, two crouches show the hips.
    table = dimensions_for_height(1.6)
    leg = table.thigh + table.shank
    dims = replace(table, thigh=table.thigh * 1.08, shank=table.shank * 1.08,
                   spine=table.spine - 0.08 * leg)
    subject = BodyModel(dims, resolution=FIT_RESOLUTION)
    truths = [_crouch(dims, 1.2), _crouch(dims, 1.5)]
    hulls = [perfect_hull(subject, p) for p in truths]
    poses = [_crouch(table, 1.2), _crouch(table, 1.5)]  # as tracked with the table's legs
    shape = BodyShape.for_dimensions(table)
    fit = refit_legs(table, shape, poses, hulls, VOXEL, iterations=5, splits=(1.0, 1.04, 1.08))
    assert fit.factors == {"legs": 1.08}
    assert fit.dims.thigh == pytest.approx(dims.thigh) and fit.dims.spine == pytest.approx(
        dims.spine)
    assert fit.dims.upper_arm == table.upper_arm and fit.shape == shape  # nothing else moves
    assert fit.cost < fit.start_cost
    hips = [sk.ALL_JOINTS.index(j) for j in ("l_hip", "r_hip")]
    refitted = BodyModel(fit.dims, fit.shape, FIT_RESOLUTION)
    start = BodyModel(table, shape, FIT_RESOLUTION)
    for k, p in enumerate(truths):
        truth = subject.joint_array(p)[hips]
        before = np.linalg.norm(start.joint_array(poses[k])[hips] - truth, axis=1)
        after = np.linalg.norm(refitted.joint_array(fit.poses[k])[hips] - truth, axis=1)
        assert before.min() > 0.04 and after.max() < 0.3 * before.min(), (before, after)
    # A split must win by split_margin; an unreachable one keeps the legs.
    kept = refit_legs(table, shape, poses, hulls, VOXEL, iterations=5, splits=(1.0, 1.08),
                      split_margin=0.9)
    assert kept.factors == {"legs": 1.0} and kept.dims == table
    with pytest.raises(ValueError, match="split_margin"):
        refit_legs(table, shape, poses, hulls, VOXEL, split_margin=1.0)
    with pytest.raises(ValueError, match="no leg split is feasible"):
        refit_legs(table, shape, poses, hulls, VOXEL, splits=(5.0,))


def test_leg_refit_keeps_the_legs_of_a_table_subject() -> None:
    table = dimensions_for_height(1.75)
    subject = BodyModel(table, resolution=FIT_RESOLUTION)
    poses = [_crouch(table, 1.0), _crouch(table, 1.4)]
    hulls = [perfect_hull(subject, p) for p in poses]
    fit = refit_legs(table, BodyShape.for_dimensions(table), poses, hulls, VOXEL, iterations=5,
                     splits=(1.0, 0.96, 1.04, 1.08))
    assert fit.factors == {"legs": 1.0} and fit.dims == table
    np.testing.assert_allclose(fit.poses[1][:3], poses[1][:3], atol=0.01)


def test_the_live_refit_child_runs_the_legs_refit() -> None:
    """The live path: the legs' refit in ``workers.tracker.refit_child``, one pickle each way."""
    import pickle
    import subprocess
    import sys

    table = dimensions_for_height(1.7)
    model = BodyModel(table, resolution=FIT_RESOLUTION)
    poses = [_crouch(table, 1.3)]
    job = (model, poses, [perfect_hull(model, poses[0])], VOXEL, 0, "legs", 0.0)
    proc = subprocess.run([sys.executable, "-m", "workers.tracker.refit_child"],
                          input=pickle.dumps(job), capture_output=True, timeout=300, check=True)
    status, (fit, refitted) = pickle.loads(proc.stdout)
    assert status == "ok" and fit.factors == {"legs": 1.0} and refitted.dims == table


# -- re-initialisation after a lost track ------------------------------------------------------

def test_reinitialises_after_the_subject_vanishes_and_comes_back_elsewhere(
        model: BodyModel) -> None:
    dims = model.dims
    first = sk.spread_arms_params((0.0, 0.0, 0.0), 0.2, dims=dims)
    second = sk.spread_arms_params((0.9, -0.6, 0.0), 2.4, dims=dims)
    settings = PipelineSettings(colour=False, reinit_after=3, refine_shape=False,
                                tracker=TrackerSettings(smoothing_width=1))
    frames = FrameTracker(settings, VOXEL)
    empty = np.zeros((0, 3), np.float32)
    hulls = [perfect_hull(model, first)] * 3 + [empty] * 5 + [perfect_hull(model, second)] * 6
    out = []
    for i, hull in enumerate(hulls):
        out += frames.push(i, i, hull)
    out += frames.flush()
    results = {f.result.frame: f.result for f in out}
    assert not any(results[i].lost for i in range(3))
    assert all(results[i].lost for i in range(3, 8))
    # Back in the spread pose at another place and heading: found again within
    # reinit_after frames, then tracked near the truth.
    recovered = [i for i in range(8, 14) if not results[i].lost]
    assert recovered and recovered[0] <= 8 + settings.reinit_after
    last = results[13]
    assert not last.lost
    assert frames.model is not None
    assert limb_error(frames.model, last.params, model, second).mean() < 0.03
    dh = (last.params[5] - second[5] + math.pi) % (2 * math.pi) - math.pi
    assert abs(dh) < math.radians(10.0)


def test_initial_pose_is_a_spread_pose_on_the_floor(model: BodyModel) -> None:
    truth = sk.spread_arms_params((0.2, 0.3, 0.0), -1.0)
    m = measure_hull(perfect_hull(model, truth), VOXEL)
    dims, p = initial_pose(m)
    feet = BodyModel(dims, resolution=None).joint_array(p)[[sk.ALL_JOINTS.index("l_ankle"),
                                                            sk.ALL_JOINTS.index("r_ankle")]]
    np.testing.assert_allclose(feet[:, 2], dims.ankle_height, atol=0.03)


def test_fit_shape_rejects_malformed_input() -> None:
    dims = dimensions_for_height(1.7)
    params = sk.spread_arms_params(dims=dims)
    with pytest.raises(ValueError, match="voxels"):
        fit_shape(dims, params, np.zeros((50, 2)), VOXEL)
    with pytest.raises(ValueError, match="voxel_size"):
        fit_shape(dims, params, np.zeros((50, 3)), 0.0)
    with pytest.raises(ValueError, match="params"):
        fit_shape(dims, np.zeros(5), np.zeros((50, 3)), VOXEL)
