"""Automatic initialisation from a hull in the spread-arms pose (paper section 4.1).

Measurements on the surface voxels (world metres, Z up)
-------------------------------------------------------
* **Floor and head top**: a plane swept down from above stops at the highest
  voxel (the head top), one swept up from below at the lowest (the soles).
  Height = top - bottom + one voxel (voxel centres lie half a voxel inside).
* **Heading**: the principal axes of the upper body's voxels (above half the
  height) in the horizontal plane; spread arms make the widest direction the
  subject's left-right axis, and the arms' two ends along it give the heading:
  the line between the centroids of their outer ``HAND_SPAN`` (15 cm; ghost
  volume about the chest tilts the principal axis itself, and the few voxels of
  the finger tips alone quantise to a voxel). The front/back ambiguity is resolved by the
  feet: the voxels of the lowest 3 cm (the feet) lie in front of those 10-25 cm
  up (the shanks) by about a third of the foot length. When that cue is
  weaker than 1.5 cm both headings are fitted and the lower cost kept.
* **Position**: the horizontal centroid of the upper-body voxels.
* **Hands**: planes swept along the left-right axis from either side stop at
  the finger tips (the mean of the voxels within 4 cm of each extreme).
* **Feet**: the voxels of the lowest 10 cm, split at the centre line into two
  patches.

The pose is accepted as spread-arms when the arm span (finger tip to finger
tip) is at least ``min_span_ratio`` (0.75) of the height, both hands are
between 35 % and 105 % of the height above the floor, and both foot patches
exist and are at least 12 cm apart; otherwise :class:`NoSpreadPose` says which
test failed and with what numbers.

Body dimensions
---------------
Segment lengths are stature times the ratios of :data:`ANTHROPOMETRIC_RATIOS`,
after the Dreyfuss / Drillis-Contini tables of segment length to stature
(H. Dreyfuss, *The Measure of Man*, 1960/1967; R. Drillis and R. Contini,
*Body segment parameters*, NYU report 1166-03, 1966, as tabulated in D. A.
Winter, *Biomechanics and Motor Control of Human Movement*, fig. 4.1:
upper arm 0.186 H, forearm 0.146 H, hand 0.108 H, thigh 0.245 H, shank
0.246 H, ankle height 0.039 H, shoulder width 0.259 H). Where those tables
measure something else than the model's joint-to-joint distances (spine,
neck, head, hip joint spacing, foot) the model's default 1.75 m proportions
are used as ratios; the table below marks which. The arms are then rescaled
so that the shoulder-to-finger-tip distance matches the measured span
(within +-15 %). The abduction of the arms and legs is measured from the
hands' and feet's positions. These are the starting values of the shape fit.

Shape and pose fit
------------------
With ``shape=True`` (the default) the lengths, widths and girths are then fitted
to the hull together with the pose (:func:`fit_body`, :func:`fit_shape`:
Levenberg-Marquardt on a coarse mesh linear in the shape factors, a symmetric
model-to-hull and hull-to-model cost, a finger-tip anchor that keeps the arms
from retracting behind the hull's finger tips, hull voxels far outside the model
between its legs ignored as possible ghosts, a floor anchor that stands the feet on
the world's floor (z = 0) where the hull does, several starts); the full mesh
is built once with the result. With ``shape=False`` the table-scaled model's pose is
refined by SMD (``refine_rounds`` rounds of torso then limbs) for each heading
candidate.

Several-frame refit
-------------------
:func:`fit_shape_frames` refits the shape over several frames (each frame's pose
refined too), :func:`refit_body` from several elbow positions along the arm
(:data:`ARM_SPLITS`): bent elbows show where the elbow lies, the spread pose does
not. ``FrameTracker`` runs it once when ``PipelineSettings.refit_after`` > 0 and the
rig has at least ``refit_min_cameras`` (6) cameras: measured on tracked takes, it
helps the 8-camera clips and hurts ``walk_circle`` with 4 cameras. See
docs/initialisation.md for the measurements.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from service import skeleton as sk
from workers.tracker.mesh import BodyShape, MeshResolution, vertex_normals
from workers.tracker.model import BodyModel, check_params
from workers.tracker.objective import Objective
from workers.tracker.sampling import (
    LIMB_PARTS,
    TORSO_PARTS,
    StochasticSampler,
)
from workers.tracker.smd import ALL_FREE, LIMB_FREE, SMD, TORSO_FREE

F64 = NDArray[np.float64]

#: Segment length / stature, and where each ratio comes from.
ANTHROPOMETRIC_RATIOS: dict[str, tuple[float, str]] = {
    "upper_arm": (0.186, "Drillis-Contini (shoulder to elbow)"),
    "forearm": (0.146, "Drillis-Contini (elbow to wrist)"),
    "hand": (0.108, "Drillis-Contini (wrist to finger tip)"),
    "thigh": (0.245, "Drillis-Contini (hip to knee)"),
    "shank": (0.246, "Drillis-Contini (knee to ankle)"),
    "ankle_height": (0.039, "Drillis-Contini (ankle above the sole)"),
    "shoulder_half_width": (0.259 / 2.0 * 0.84, "Drillis-Contini biacromial 0.259 H, "
                            "x0.84 from the acromion to the joint centre"),
    "hip_half_width": (0.09 / 1.75, "model default (hip joint centres)"),
    "foot_forward": (0.15 / 1.75, "model default (ankle to toe tip)"),
    "spine": (0.56 / 1.75, "model default (pelvis to neck base)"),
    "shoulder_drop": (0.05 / 1.75, "model default"),
    "neck_to_head": (0.14 / 1.75, "model default"),
    "head_radius": (0.11 / 1.75, "model default"),
}


#: Metres of either end of the spread arms whose voxels' centroids give the heading
#: (about a hand's length).
HAND_SPAN = 0.15


class NoSpreadPose(ValueError):
    """The hull is not in the spread-arms initialisation pose (the message says why)."""


@dataclass(frozen=True)
class HullMeasurements:
    """What the sweeps found on the initialisation hull.

    Attributes
    ----------
    position : ndarray, shape (2,)
        Horizontal centroid of the upper body, world metres.
    heading : float
        Radians; body x (subject's right) is (cos, sin) of it, forward (-sin, cos).
    heading_ambiguous : bool
        True when the feet did not tell front from back.
    floor : float
        Height of the soles (metres).
    height : float
        Standing height (metres).
    span : float
        Finger tip to finger tip (metres).
    hands : ndarray, shape (2, 3)
        Left and right finger tips.
    feet : ndarray, shape (2, 3)
        Centres of the left and right foot patches.
    """

    position: F64
    heading: float
    heading_ambiguous: bool
    floor: float
    height: float
    span: float
    hands: F64
    feet: F64


@dataclass(frozen=True)
class Initialisation:
    """The initialised subject: model, first pose and what was measured."""

    model: BodyModel
    params: F64
    cost: float
    measurements: HullMeasurements


def standing_floor(m: HullMeasurements, voxel_size: float) -> float | None:
    """The world's floor (:data:`FLOOR_Z`, DESIGN: z = 0) when the hull stands on it.

    The hull of ``m`` stands on the floor when its lowest voxels lie within a voxel
    (``voxel_size``, metres) of it; a hull whose lowest voxels lie elsewhere (a volume
    that does not reach the floor) gets no floor treatment in the shape fits: None.
    """
    return FLOOR_Z if abs(m.floor - FLOOR_Z) <= voxel_size else None


def dimensions_for_height(height: float) -> sk.BodyDimensions:
    """Segment lengths (metres) from the stature with :data:`ANTHROPOMETRIC_RATIOS`."""
    if not (0.5 < height < 2.6):
        raise ValueError(f"height {height:.2f} m is outside 0.5-2.6 m")
    dims = sk.BodyDimensions(**{name: ratio * height
                                for name, (ratio, _) in ANTHROPOMETRIC_RATIOS.items()})
    # The ratios do not add up exactly; the spine takes up the difference.
    return replace(dims, spine=dims.spine + height - dims.height)


def largest_component(voxels: F64, voxel_size: float) -> F64:
    """The voxels (K, 3) of the largest 26-connected blob of ``voxels`` (M, 3), metres.

    Phantom blobs (volume corners no camera sees, ghosts between cameras)
    would otherwise take part in the sweeps: one at the volume's top corner
    read as a 2.3 m tall subject with a hand above the head.
    """
    from scipy import ndimage

    q = np.floor((voxels - voxels.min(axis=0)) / voxel_size + 0.5).astype(np.int64)
    occupied = np.zeros(tuple(q.max(axis=0) + 1), dtype=bool)
    occupied[q[:, 0], q[:, 1], q[:, 2]] = True
    labels, n = ndimage.label(occupied, structure=np.ones((3, 3, 3), dtype=bool))
    if n <= 1:
        return voxels
    of_voxel = labels[q[:, 0], q[:, 1], q[:, 2]]
    return voxels[of_voxel == np.argmax(np.bincount(of_voxel)[1:]) + 1]


def measure_hull(voxels: Any, voxel_size: float, min_span_ratio: float = 0.75) -> HullMeasurements:
    """Sweep the initialisation hull (see the module docstring).

    Parameters
    ----------
    voxels : ndarray, shape (M, 3)
        Surface (or occupied) voxel centres, world metres.
    voxel_size : float
        Voxel edge, metres.

    Raises
    ------
    NoSpreadPose
        When the hull is not in the spread-arms pose.
    """
    v = np.asarray(voxels, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"voxels must have shape (M, 3), got {v.shape}")
    if len(v) < 50:
        raise NoSpreadPose(f"the hull has only {len(v)} voxels: nobody in the volume?")
    v = largest_component(v, voxel_size)
    bottom, top = float(v[:, 2].min()), float(v[:, 2].max())
    floor = bottom - voxel_size / 2.0
    height = top - bottom + voxel_size
    if height < 1.0:
        raise NoSpreadPose(f"the hull is {height:.2f} m tall: too short for a standing subject")
    upper = v[v[:, 2] > floor + 0.5 * height]
    xy = upper[:, :2]
    centre = xy.mean(axis=0)
    cov = np.cov((xy - centre).T)
    w, vecs = np.linalg.eigh(cov)
    axis = vecs[:, int(np.argmax(w))]
    side = (xy - centre) @ axis
    lo, hi = float(side.min()), float(side.max())
    span = hi - lo + voxel_size
    tip_a = upper[side > hi - 0.04].mean(axis=0)
    tip_b = upper[side < lo + 0.04].mean(axis=0)
    low = v[v[:, 2] < floor + 0.10]
    low_side = (low[:, :2] - centre) @ axis
    foot_a, foot_b = low[low_side > 0.0], low[low_side <= 0.0]
    problems = []
    if span < min_span_ratio * height:
        problems.append(f"arm span {span:.2f} m is {span / height:.0%} of the height "
                        f"{height:.2f} m (need {min_span_ratio:.0%}: arms spread sideways)")
    for name, tip in (("one hand", tip_a), ("the other hand", tip_b)):
        rel = (tip[2] - floor) / height
        if not 0.35 <= rel <= 1.05:
            problems.append(f"{name} is at {rel:.0%} of the height (need 35-105 %)")
    if len(foot_a) == 0 or len(foot_b) == 0:
        problems.append("only one foot patch near the floor (legs must be apart)")
    else:
        gap = float(np.linalg.norm(foot_a[:, :2].mean(0) - foot_b[:, :2].mean(0)))
        if gap < 0.12:
            problems.append(f"the feet are {gap:.2f} m apart (need 0.12 m: legs apart)")
    if problems:
        raise NoSpreadPose("no spread-arms pose: " + "; ".join(problems))
    # Heading: body x along the line between the arms' ends (tip_a on the subject's right)
    # or the reverse. The principal axis only finds the ends: with 4 cameras the ghost
    # volume about the chest tilts it (0.04-0.15 rad off on the CMU clips' first frames,
    # this line 0.01-0.015; docs/initialisation.md). The centroids of the outer HAND_SPAN,
    # not the finger tips alone, whose few voxels quantise the line to a voxel (0.009 rad
    # on a perfect 2 cm hull).
    across = (upper[side > hi - HAND_SPAN].mean(axis=0)
              - upper[side < lo + HAND_SPAN].mean(axis=0))[:2]
    heading = (math.atan2(across[1], across[0]) if float(np.linalg.norm(across)) > voxel_size
               else math.atan2(axis[1], axis[0]))
    forward = np.array([-math.sin(heading), math.cos(heading)])
    feet = v[v[:, 2] < floor + 0.03]
    shanks = v[(v[:, 2] > floor + 0.10) & (v[:, 2] < floor + 0.25)]
    cue = 0.0
    if len(feet) and len(shanks):
        cue = float((feet[:, :2].mean(0) - shanks[:, :2].mean(0)) @ forward)
    ambiguous = abs(cue) < 0.015
    if cue < 0.0:
        heading += math.pi
        tip_a, tip_b = tip_b, tip_a
        foot_a, foot_b = foot_b, foot_a
    heading = math.atan2(math.sin(heading), math.cos(heading))
    # tip_a is on +x (the subject's right).
    hands = np.stack([tip_b, tip_a])
    feet_c = np.stack([foot_b.mean(0), foot_a.mean(0)])
    return HullMeasurements(centre, heading, ambiguous, floor, height, span, hands, feet_c)


def initial_pose(m: HullMeasurements) -> tuple[sk.BodyDimensions, F64]:
    """Dimensions and spread-arms parameters (24,) from the measurements."""
    dims = dimensions_for_height(m.height)
    shoulder_z = m.floor + dims.pelvis_height() + dims.spine - dims.shoulder_drop
    half_span = m.span / 2.0
    hand_drop = shoulder_z - float(np.mean(m.hands[:, 2]))
    reach = math.hypot(half_span - dims.shoulder_half_width, hand_drop)
    model_reach = dims.upper_arm + dims.forearm + dims.hand
    k = min(max(reach / model_reach, 0.85), 1.15)
    dims = replace(dims, upper_arm=dims.upper_arm * k, forearm=dims.forearm * k,
                   hand=dims.hand * k)
    arm_angle = math.atan2(half_span - dims.shoulder_half_width, max(hand_drop, -0.5))
    arm_angle = min(max(arm_angle, math.radians(20.0)), math.radians(160.0))
    feet_half = float(np.linalg.norm(m.feet[1, :2] - m.feet[0, :2])) / 2.0
    leg = dims.thigh + dims.shank
    leg_angle = math.asin(min(max((feet_half - dims.hip_half_width) / leg, 0.0), 0.6))
    p = sk.spread_arms_params((float(m.position[0]), float(m.position[1]), 0.0), m.heading,
                              arm_angle=arm_angle, leg_angle=leg_angle, dims=dims)
    p[2] += m.floor
    return dims, p


def refine(model: BodyModel, params: F64, objective: Objective, rng: np.random.Generator,
           rounds: int = 3) -> tuple[F64, float]:
    """SMD on one frame from ``params``: all DOF, then torso and limbs, ``rounds`` times."""
    smd = SMD()
    sampler = StochasticSampler(model)
    parts = TORSO_PARTS + LIMB_PARTS
    p = smd.minimise(objective, params, ALL_FREE, parts, sampler, rng, 40).params
    for _ in range(rounds):
        p = smd.minimise(objective, p, TORSO_FREE, TORSO_PARTS, sampler, rng, 30).params
        p = smd.minimise(objective, p, LIMB_FREE, LIMB_PARTS, sampler, rng, 40).params
    check = StochasticSampler(model).draw(np.random.default_rng(0), parts)
    return p, objective.cost(p, check)


#: The shape parameters :func:`fit_shape` fits: BodyDimensions fields (lengths,
#: metres; left and right alike) and BodyShape girth factors, each as a factor on
#: the table-scaled starting value, with the prior's relative standard deviation.
#: ``head_radius`` follows ``neck_to_head`` (the hull's head top is not trusted).
FIT_LENGTHS: dict[str, tuple[tuple[str, ...], float]] = {
    "spine": (("spine", "shoulder_drop"), 0.12),
    "neck_head": (("neck_to_head", "head_radius"), 0.12),
    "upper_arm": (("upper_arm",), 0.15),
    "forearm": (("forearm",), 0.15),
    "hand": (("hand",), 0.05),
    "thigh": (("thigh",), 0.12),
    "shank": (("shank",), 0.12),
    "ankle_height": (("ankle_height",), 0.25),
    "shoulder_width": (("shoulder_half_width",), 0.12),
    "hip_width": (("hip_half_width",), 0.25),
}
FIT_GIRTHS: dict[str, float] = {"torso_girth": 0.15, "arm_girth": 0.2, "leg_girth": 0.2}

#: The coarse mesh the shape is fitted on (about 3 500 vertices instead of 18 600).
FIT_RESOLUTION = MeshResolution(torso_rings=40, torso_around=32, arm_rings=30, arm_around=14,
                                leg_rings=36, leg_around=16, foot_rings=10, foot_around=12)


@dataclass(frozen=True)
class ShapeFit:
    """Result of :func:`fit_shape`.

    Attributes
    ----------
    dims : BodyDimensions
        Fitted segment lengths, metres.
    shape : BodyShape
        Fitted girths.
    params : ndarray, shape (24,)
        Fitted pose.
    cost : float
        Final robust mean squared distance (both directions), square metres.
    factors : dict of str to float
        The fitted factors on the starting values (:data:`FIT_LENGTHS`, :data:`FIT_GIRTHS`).
    """

    dims: sk.BodyDimensions
    shape: BodyShape
    params: F64
    cost: float
    factors: dict[str, float]


class _LinearShape:
    """The coarse model with its vertices linear in the shape factors.

    ``local(theta) = local_0 + sum_k (theta_k - 1) dlocal_k``, the ``dlocal_k``
    by finite differences of the generated mesh (one coarse build per factor);
    the skeleton's lengths are exact. So a shape change costs one skinning, not
    a mesh build. ``shaped`` False skips those builds (``dlocal`` zero: only the
    skeleton follows the factors), for what only poses the model as it is
    (``theta`` 1: the same vertices).
    """

    def __init__(self, dims: sk.BodyDimensions, shape: BodyShape, eps: float = 0.05,
                 shaped: bool = True) -> None:
        self.names = (*FIT_LENGTHS, *FIT_GIRTHS)
        self.base_dims, self.base_shape = dims, shape
        self.model = BodyModel(dims, shape, FIT_RESOLUTION)
        self.local0 = self.model.local_coordinates
        self.dlocal = np.zeros((len(self.names), *self.local0.shape))
        for k in range(len(self.names) if shaped else 0):
            theta = np.ones(len(self.names))
            theta[k] += eps
            d, sh = self.shape_of(theta)
            other = BodyModel(d, sh, FIT_RESOLUTION)
            self.dlocal[k] = (other.local_coordinates - self.local0) / eps
        self.sigma = np.array([FIT_LENGTHS[n][1] if n in FIT_LENGTHS else FIT_GIRTHS[n]
                               for n in self.names])
        self.tips = _finger_tips(self.model)
        names = self.model.part_names
        self.hand_mask = np.isin(self.model.part_of_vertex,
                                 [names.index("l_hand"), names.index("r_hand")])
        self._side_foot_masks = tuple(self.model.part_of_vertex == names.index(f"{side}_foot")
                                      for side in ("l", "r"))
        self.foot_mask = self._side_foot_masks[0] | self._side_foot_masks[1]
        surface = self.model.surface_mask
        self.foot_ids = tuple(np.flatnonzero(side & surface) for side in self._side_foot_masks)

    def planted_mask(self, planted: tuple[bool, bool]) -> NDArray[np.bool_]:
        """(V,) the vertices of the feet ``planted`` (left, right) says stand on the floor."""
        mask = np.zeros(self.model.n_vertices, dtype=bool)
        for side_mask, down in zip(self._side_foot_masks, planted, strict=True):
            if down:
                mask |= side_mask
        return mask

    def shape_of(self, theta: F64) -> tuple[sk.BodyDimensions, BodyShape]:
        changes: dict[str, float] = {}
        for k, name in enumerate(self.names[:len(FIT_LENGTHS)]):
            for f in FIT_LENGTHS[name][0]:
                changes[f] = getattr(self.base_dims, f) * float(theta[k])
        girths = {name: getattr(self.base_shape, name) * float(theta[len(FIT_LENGTHS) + k])
                  for k, name in enumerate(FIT_GIRTHS)}
        return replace(self.base_dims, **changes), replace(self.base_shape, **girths)

    def vertices(self, params: F64, theta: F64, jacobian: bool = False
                 ) -> tuple[F64, F64 | None]:
        local = self.local0 + np.tensordot(theta - 1.0, self.dlocal, axes=1)
        return self.model.skin_linearised(params, self.shape_of(theta)[0], local, jacobian)


#: Huber radius and drop distance of the shape fit's pairs, metres; the finite
#: difference step of its shape factors.
_HUBER, _DROP, _EPS = 0.03, 0.12, 1e-4

#: Hull voxels within this distance of the model's finger tip (metres) are the
#: hand the finger-tip anchor of :func:`fit_shape` looks at.
_TIP_RADIUS = 0.15

#: The finger-tip anchor of :func:`fit_shape`: weight of the squared shortfall
#: (metres) of each finger tip behind the hull's farthest voxel along the forearm
#: plus ``TIP_MARGIN`` voxels; 0 turns it off.
TIP_WEIGHT = 0.1
TIP_MARGIN = 1.0
#: Weight :func:`fit_shape`'s model-to-hull pairs by the model vertices' areas.
AREA_WEIGHTED = True
#: Weight of the model's hand vertices in :func:`fit_shape`'s model-to-hull term
#: (with the anchor on).
HAND_MODEL_WEIGHT = 0.25
#: Hull voxels between the model's legs (below its hip joints, laterally between
#: its two leg axes) lying more than ``CROTCH_GHOST_MARGIN`` metres outside the
#: model's offset surface count ``CROTCH_GHOST_WEIGHT`` in :func:`fit_shape` (in
#: both directions): with few cameras the hull fills the space between the legs
#: below the crotch with ghost volume, which pulled the crotch, and with it the
#: hips, 3-7 cm down. None turns the rule off.
CROTCH_GHOST_MARGIN: float | None = 0.02
CROTCH_GHOST_WEIGHT = 0.0
#: World height of the floor (DESIGN section 2: Z up, floor at z = 0), metres.
FLOOR_Z = 0.0
#: Weight of :func:`fit_shape`'s floor anchor: each foot's lowest model vertex at
#: the floor, the squared height (metres) times this; 0 turns it off.
FLOOR_WEIGHT = 0.3
#: In a frame of :func:`fit_shape_frames`, a foot stands on the floor when its lowest
#: model vertex lies at most ``PLANTED_HEIGHT`` above it (metres) and hull voxels of the
#: floor's layer lie within ``PLANTED_RADIUS`` plus a voxel of that vertex horizontally
#: (:func:`planted_feet`).
PLANTED_HEIGHT = 0.05
PLANTED_RADIUS = 0.08


def _finger_tips(model: BodyModel) -> tuple[int, int]:
    """Vertex ids of the left and right finger tips (the lowest hand vertex at rest)."""
    rest = model.skin(sk.rest_params())
    surface = model.surface_mask
    ids = []
    for side in ("l", "r"):
        hand = model.vertices_of_part(f"{side}_hand")
        hand = hand[surface[hand]]
        ids.append(int(hand[np.argmin(rest[hand, 2])]))
    return ids[0], ids[1]


def _vertex_areas(x: F64, faces: Any) -> F64:
    """A third of the area of the triangles around each vertex (V,), square metres."""
    a, b, c = x[faces[:, 0]], x[faces[:, 1]], x[faces[:, 2]]
    third = np.linalg.norm(np.cross(b - a, c - a), axis=1) / 6.0
    return np.asarray(np.bincount(faces.reshape(-1), np.repeat(third, 3), minlength=len(x)),
                      dtype=np.float64)


@dataclass(frozen=True)
class _TipAnchor:
    """The finger-tip anchor of :func:`fit_shape` (see there): weight and target margin."""

    weight: float
    margin: float


def _tip_residuals(lin: _LinearShape, hull: F64, hull_tree: Any, pose: sk.Pose,
                   x_all: F64, anchor: _TipAnchor) -> tuple[list[int], F64, F64]:
    """The finger tips short of the hull: vertex ids, arm directions (K, 3), residuals (K,).

    For each arm, the hull voxels within :data:`_TIP_RADIUS` of the model's finger
    tip and beyond its wrist; the farthest of them along the forearm, plus
    ``anchor.margin``, is where the finger tip should at least reach. The residual
    ``u . (tip - target)`` (metres, negative: short) is kept only where negative.
    ``pose`` is the skeleton of the pose and shape whose vertices are ``x_all``.
    """
    ids, dirs, res = [], [], []
    for side, tip in zip(("l", "r"), lin.tips, strict=True):
        u = -pose.segments[f"{side}_forearm"][0][:, 2]
        near = hull_tree.query_ball_point(x_all[tip], _TIP_RADIUS)
        if not near:
            continue
        along = (hull[near] - x_all[tip]) @ u
        beyond = (hull[near] - pose.joints[f"{side}_wrist"]) @ u > 0.0
        if not np.any(beyond):
            continue
        short = -(float(along[beyond].max()) + anchor.margin)
        if short < 0.0:
            ids.append(tip)
            dirs.append(u)
            res.append(short)
    return ids, np.asarray(dirs, dtype=np.float64).reshape(-1, 3), np.asarray(res)


def _between_legs(points: F64, joints: dict[str, F64]) -> NDArray[np.bool_]:
    """Which ``points`` (N, 3) lie between the legs: below both hips, above both ankles
    and, at their height, laterally between the two leg axes (hip-knee-ankle polylines)."""
    lateral = joints["r_hip"] - joints["l_hip"]
    lateral[2] = 0.0
    lateral /= max(float(np.linalg.norm(lateral)), 1e-9)
    centre = (joints["r_hip"] + joints["l_hip"]) / 2.0
    z = points[:, 2]
    axes = []
    for side in ("l", "r"):
        chain = np.stack([joints[f"{side}_{j}"] for j in ("ankle", "knee", "hip")])
        order = np.argsort(chain[:, 2])
        axes.append(np.interp(z, chain[order, 2], ((chain - centre) @ lateral)[order]))
    side_of = (points - centre) @ lateral
    top = min(float(joints["l_hip"][2]), float(joints["r_hip"][2]))
    bottom = max(float(joints["l_ankle"][2]), float(joints["r_ankle"][2]))
    return ((z < top) & (z > bottom) & (side_of > np.minimum(axes[0], axes[1]))
            & (side_of < np.maximum(axes[0], axes[1])))


def _data_terms(lin: _LinearShape, surface: Any, hull: F64, hull_tree: Any, offset: float,
                p: F64, theta: F64, with_jacobian: bool, anchor: _TipAnchor | None = None,
                area_weighted: bool = False, hand_weight: float = 1.0,
                crotch_margin: float | None = None, floor: tuple[float, float] | None = None,
                vertex_weight: F64 | None = None, shape_jacobian: bool = True,
                planted: tuple[bool, bool] = (True, True)
                ) -> tuple[float, F64 | None, F64 | None]:
    """The symmetric hull cost of one frame (see :func:`fit_shape`), without the prior.

    Returns the cost (square metres) and, with ``with_jacobian``, the Gauss-Newton
    normal matrix ``A`` (24 + K, 24 + K) and gradient ``g`` (24 + K,) over the pose
    and the K shape factors. ``anchor`` adds the finger-tip anchor,
    ``area_weighted`` weights the model-to-hull pairs by the vertices' areas and
    ``hand_weight`` scales the model's hand vertices' model-to-hull pairs (the
    defaults are :func:`fit_shape_frames`' unweighted cost). ``crotch_margin``
    (metres) weights the pairs whose hull voxel lies between the model's legs and
    more than that far outside its offset surface (possible ghost volume) by
    ``CROTCH_GHOST_WEIGHT``; None: no such rule. ``floor`` = (weight, height) adds
    the floor anchor (:func:`fit_shape`) and drops the pairs of the model's soles, for
    the feet ``planted`` says stand on the floor (left, right). ``vertex_weight`` (one
    per vertex of ``lin.model``) scales every pair by its model vertex's weight (0 and
    1: the cost of some parts alone). ``shape_jacobian`` False
    leaves the shape's columns of the Jacobian zero (a pose-only fit: each column costs
    one more skinning of the mesh).
    """
    from scipy.spatial import cKDTree

    model = lin.model
    n_all = sk.N_PARAMS + len(lin.names)
    x_all, jac_pose = lin.vertices(p, theta, with_jacobian)
    normals = vertex_normals(x_all, model.faces)
    y = (x_all + offset * normals)[surface]
    n = normals[surface]
    # Model to hull.
    d_a, i_a = hull_tree.query(y, distance_upper_bound=_DROP)
    ok_a = np.isfinite(d_a)
    r_a = y[ok_a] - hull[i_a[ok_a]]
    up_a = (n[ok_a, 2] > 0.5) & (np.einsum("ij,ij->i", -r_a, n[ok_a]) > 0.0)
    # Hull to model.
    d_b, i_b = cKDTree(y).query(hull, distance_upper_bound=_DROP)
    ok_b = np.isfinite(d_b)
    k_b = i_b[ok_b]
    r_b = y[k_b] - hull[ok_b]
    up_b = (n[k_b, 2] > 0.5) & (np.einsum("ij,ij->i", -r_b, n[k_b]) > 0.0)
    ghost_a = np.zeros(len(r_a), dtype=bool)
    ghost_b = np.zeros(len(r_b), dtype=bool)
    if floor is not None:
        # The hull ends at the floor (the grid's bottom layer), not half a voxel out:
        # the soles' pairs would lift the feet; the floor anchor stands for them.
        sole = lin.planted_mask(planted)[surface] & (n[:, 2] < -0.5)
        up_a |= sole[ok_a]
        up_b |= sole[k_b]
    with_anchor = anchor is not None and anchor.weight > 0.0
    pose = (sk.forward_kinematics(p, lin.shape_of(theta)[0])
            if crotch_margin is not None or with_anchor else None)
    if crotch_margin is not None:
        assert pose is not None
        # Ghosts between the legs: a hull voxel there well outside the model may be
        # volume no camera sees into, so it counts CROTCH_GHOST_WEIGHT (0: nothing;
        # the up-facing rule's reasoning, for a region, not a normal).
        joints = pose.joints
        for r, ghost, voxel_ids, normal in ((r_a, ghost_a, i_a[ok_a], n[ok_a]),
                                            (r_b, ghost_b, np.flatnonzero(ok_b), n[k_b])):
            outside = np.einsum("ij,ij->i", -r, normal) > crotch_margin
            if np.any(outside):
                candidates = np.flatnonzero(outside)
                ghost[candidates[_between_legs(hull[voxel_ids[candidates]], joints)]] = True
    rows = [surface[ok_a], surface[k_b]]
    share_a = np.ones(int(ok_a.sum()))
    if area_weighted:
        # A surface integral, not a vertex count: the coarse mesh's caps (finger
        # tips, head) hold more vertices per area than the arms.
        areas = _vertex_areas(x_all, model.faces)[surface]
        share_a = (areas / areas.mean())[ok_a]
    if hand_weight != 1.0:
        share_a = share_a * np.where(lin.hand_mask[surface[ok_a]], hand_weight, 1.0)
    w = []
    for r, up, ghost, count, share in ((r_a, up_a, ghost_a, len(y), share_a),
                                       (r_b, up_b, ghost_b, len(hull), 1.0)):
        dist = np.linalg.norm(r, axis=1)
        wi = np.where(dist < _HUBER, 1.0, _HUBER / np.maximum(dist, 1e-12)) * share / count
        wi[ghost] *= CROTCH_GHOST_WEIGHT
        wi[up] = 0.0
        w.append(wi)
    if vertex_weight is not None:
        w = [wi * vertex_weight[r] for wi, r in zip(w, rows, strict=True)]
    weights = np.concatenate(w)
    residual = np.concatenate([r_a, r_b])
    cost = float(np.sum(weights * np.einsum("ij,ij->i", residual, residual)))
    tip_ids: list[int] = []
    tip_dirs, tip_res = np.zeros((0, 3)), np.zeros(0)
    if with_anchor:
        assert anchor is not None and pose is not None
        tip_ids, tip_dirs, tip_res = _tip_residuals(lin, hull, hull_tree, pose, x_all, anchor)
        cost += anchor.weight * float(tip_res @ tip_res)
    tip_w = np.full(len(tip_ids), anchor.weight if anchor is not None else 0.0)
    if floor is not None:
        # Each planted foot's lowest vertex (the true surface: no offset) at the floor.
        feet = [ids[np.argmin(x_all[ids, 2])]
                for ids, down in zip(lin.foot_ids, planted, strict=True) if down]
        heights = x_all[feet, 2] - floor[1]
        cost += floor[0] * float(heights @ heights)
        tip_ids = [*tip_ids, *(int(f) for f in feet)]
        tip_dirs = np.concatenate([tip_dirs, np.tile([0.0, 0.0, 1.0], (len(feet), 1))])
        tip_res = np.concatenate([tip_res, heights])
        tip_w = np.concatenate([tip_w, np.full(len(feet), floor[0])])
    if not with_jacobian:
        return cost, None, None
    assert jac_pose is not None
    # Residuals of one vertex share its Jacobian: sum their weights and
    # weighted residuals per vertex, so the normal equations have one row
    # block per vertex, not per pair.
    vid_all = np.concatenate(rows)
    vid, inverse = np.unique(vid_all, return_inverse=True)
    w_sum = np.bincount(inverse, weights, minlength=len(vid))
    wr_sum = np.stack([np.bincount(inverse, weights * residual[:, c], minlength=len(vid))
                       for c in range(3)], axis=1)
    J = np.empty((len(vid), 3, n_all))
    J[:, :, :sk.N_PARAMS] = jac_pose[vid]
    J_tip = np.empty((len(tip_ids), 3, n_all))
    J_tip[:, :, :sk.N_PARAMS] = jac_pose[tip_ids]
    J[:, :, sk.N_PARAMS:] = 0.0
    J_tip[:, :, sk.N_PARAMS:] = 0.0
    for k in range(len(lin.names) if shape_jacobian else 0):
        t = theta.copy()
        t[k] += _EPS
        xk = lin.vertices(p, t)[0]
        J[:, :, sk.N_PARAMS + k] = (xk[vid] - x_all[vid]) / _EPS
        J_tip[:, :, sk.N_PARAMS + k] = (xk[tip_ids] - x_all[tip_ids]) / _EPS
    # einsum, not a BLAS product: multi-threaded BLAS on a busy machine was 30x slower.
    Jw = (J * np.sqrt(w_sum)[:, None, None]).reshape(-1, n_all)
    A = np.einsum("na,nb->ab", Jw, Jw)
    g = np.einsum("nia,ni->a", J, wr_sum)
    if tip_ids:
        # The targets are held fixed: d(residual) = u . d(vertex).
        j_tip = np.einsum("ni,nia->na", tip_dirs, J_tip)
        A += np.einsum("n,na,nb->ab", tip_w, j_tip, j_tip)
        g += np.einsum("n,na,n->a", tip_w, j_tip, tip_res)
    return cost, A, g



_State = TypeVar("_State")


def planted_feet(lin: _LinearShape, params: F64, hull: F64, voxel_size: float,
                 floor: float) -> tuple[bool, bool]:
    """Whether each foot (left, right) of the pose ``params`` (24,) stands on the floor.

    A foot stands when its lowest model vertex lies at most :data:`PLANTED_HEIGHT`
    above ``floor`` (world z, metres) and the hull ``hull`` (M, 3) has voxels in the
    floor's layer (centres below ``floor + voxel_size``) within :data:`PLANTED_RADIUS`
    plus a voxel of it horizontally: the hull's sole is then the floor, not the foot's.
    """
    x = lin.vertices(params, np.ones(len(lin.names)))[0]
    layer = hull[hull[:, 2] < floor + voxel_size, :2]
    radius = PLANTED_RADIUS + voxel_size
    down = []
    for ids in lin.foot_ids:
        low = x[ids[np.argmin(x[ids, 2])]]
        near = bool(len(layer)) and bool(
            np.any(np.einsum("ij,ij->i", layer - low[:2], layer - low[:2]) < radius * radius))
        down.append(near and float(low[2]) - floor <= PLANTED_HEIGHT)
    return down[0], down[1]


def _damped_gauss_newton(state: _State,
                         evaluate: Callable[[_State, bool],
                                            tuple[float, F64 | None, F64 | None]],
                         stepped: Callable[[_State, F64], _State], iterations: int,
                         mu: float = 1e-3) -> tuple[_State, float, float]:
    """Levenberg-Marquardt on ``evaluate`` (cost, normal matrix, gradient) from ``state``.

    ``stepped(state, step)`` applies a solved step (and projects it onto the feasible set);
    a step is kept when it lowers the cost, the damping ``mu`` (Marquardt's, scaled by the
    diagonal) then shrinks by 3, else grows by 4 until 1e3 ends the search. Returns the final
    state, its cost and the starting cost.
    """
    cost, A, g = evaluate(state, True)
    start_cost = cost
    for _ in range(iterations):
        assert A is not None and g is not None
        step = np.asarray(np.linalg.solve(A + mu * np.diag(np.diag(A) + 1e-9), -g),
                          dtype=np.float64)
        candidate = stepped(state, step)
        new_cost, _, _ = evaluate(candidate, False)
        if new_cost < cost:
            state = candidate
            cost, A, g = evaluate(state, True)
            mu = max(mu / 3.0, 1e-6)
        else:
            mu *= 4.0
            if mu > 1e3:
                break
    return state, cost, start_cost


def fit_shape(dims: sk.BodyDimensions, params: F64, voxels: Any, voxel_size: float,
              iterations: int = 25, outside_offset: float | None = None,
              linear: _LinearShape | None = None, prior_scale: float = 0.003,
              factors: dict[str, float] | None = None, tip_weight: float | None = None,
              area_weighted: bool | None = None, floor: float | None = None,
              floor_weight: float | None = None) -> ShapeFit:
    """Fit the pose and the body shape to one hull by Levenberg-Marquardt.

    Fits the 24 pose parameters and the shape factors of :data:`FIT_LENGTHS` and
    :data:`FIT_GIRTHS` together on a coarse mesh (:data:`FIT_RESOLUTION`) whose
    vertices are linear in the factors (:class:`_LinearShape`), so no mesh is
    rebuilt per step. The cost is symmetric -- a model-to-hull distance alone
    does not see a limb that is too short, since all of its vertices still lie
    on the hull:

    * every surface vertex to its closest hull voxel, and
    * every hull voxel to its closest model vertex,

    each a mean of squared distances with Huber weights (3 cm), pairs farther
    than 12 cm dropped (ghost volume, phantom blobs). The model surface is
    compared offset outward by half a voxel along its normals (a surface voxel's
    centre lies about that far outside the surface it stands for). Where the
    model's surface faces up (normal z > 0.5: head top, shoulders, instep) a
    hull voxel *outside* it is not counted: no camera looks down, so the hull
    overestimates there (the head top by ~3 cm at 4 cameras). A Gaussian prior
    keeps each factor near the table's value (relative standard deviations in
    the tables, weighted as ``prior_scale`` metres of residual per standard deviation), which
    decides what the hull does not show (where the elbow lies along a straight arm).

    The arms: a protruding finger tip costs far more than a retracted one (the
    model's tip cap is densely sampled, the hull's tip is a few voxels, and a
    hull's thin finger tips are carved), so the fit used to pull the arms
    3-6 cm shorter than the hull itself reaches. Three terms remove that bias:

    * the model-to-hull pairs are weighted by the vertices' areas
      (``AREA_WEIGHTED``: a surface integral, not a vertex count);
    * the model's hand vertices count ``HAND_MODEL_WEIGHT`` (0.25) in the
      model-to-hull term only (a carved hull hand does not push the model's in);
    * a **finger-tip anchor**: for each arm the hull voxels within 15 cm of the
      model's finger tip and beyond its wrist; the farthest along the forearm
      plus ``TIP_MARGIN`` voxels (half a voxel to the voxel's face, half a
      voxel of carving: the farthest voxel centre lay 0.9 voxel inside the true
      tip, measured) is where the tip must at least reach; the squared shortfall
      (metres) costs ``tip_weight`` (one-sided: too long is the data terms' job).

    The hand's prior is tight (5 %): the hull cannot tell the wrist, so the
    forearm, not the hand, takes up the reach the anchor restores.

    The legs: with few cameras the hull fills the space between the legs below
    the crotch with ghost volume, which pulled the crotch and the hips 3-7 cm
    down. Pairs whose hull voxel lies between the model's legs (:func:`_between_legs`)
    and more than ``CROTCH_GHOST_MARGIN`` (2 cm) outside its offset surface count
    ``CROTCH_GHOST_WEIGHT`` (0), in both directions; within the margin the real
    crotch still holds the legs short when the model's crotch is too high.

    The feet (``floor``): the hull ends at the floor, where its lowest voxel centres
    lie half a voxel above it, so the offset soles' pairs lifted the feet 1.5-2 cm
    and shortened the shanks. With a floor the soles' pairs (foot vertices whose
    normal points down) are dropped and a **floor anchor** holds each foot's lowest
    vertex (the model's own surface, not the offset) at the floor: ``floor_weight``
    times its squared height, both ways (the subject stands in the spread pose).

    Parameters
    ----------
    dims : BodyDimensions
        Starting (table-scaled) lengths, metres.
    params : ndarray, shape (24,)
        Starting pose.
    voxels : ndarray, shape (M, 3)
        Surface voxel centres of the hull, world metres.
    voxel_size : float
        Voxel edge, metres.
    iterations : int
        Levenberg-Marquardt steps.
    outside_offset : float, optional
        Outward offset of the model surface, metres; ``voxel_size / 2`` by default.
    linear : _LinearShape, optional
        The linearised coarse model of ``dims`` (built when omitted; pass it to
        re-use it across starts).
    prior_scale : float
        Metres of residual one prior standard deviation costs.
    factors : dict of str to float, optional
        Starting factors (1 for those not given).
    tip_weight : float, optional
        Weight of the finger-tip anchor: the cost adds ``tip_weight`` times each
        finger tip's squared shortfall (square metres, the same units as the data
        terms); ``TIP_WEIGHT`` when omitted, 0 turns the anchor off.
    area_weighted : bool, optional
        Area-weighted model-to-hull pairs; ``AREA_WEIGHTED`` when omitted.
    floor : float, optional
        Height of the floor the subject stands on (metres): adds the floor anchor
        (``floor_weight`` times the squared height of each foot's lowest vertex
        above it) and drops the soles' pairs. None: no anchor.
    floor_weight : float, optional
        ``FLOOR_WEIGHT`` when omitted.

    Returns
    -------
    ShapeFit
    """
    from scipy.spatial import cKDTree

    from workers.tracker.limits import constrain

    hull = np.asarray(voxels, dtype=np.float64)
    if hull.ndim != 2 or hull.shape[1] != 3 or len(hull) < 10:
        raise ValueError(f"voxels must have shape (M, 3) with M >= 10, got {hull.shape}")
    if not voxel_size > 0.0:
        raise ValueError(f"voxel_size must be positive (metres), got {voxel_size}")
    params = check_params(params)
    lin = linear or _LinearShape(dims, BodyShape.for_dimensions(dims))
    model = lin.model
    offset = voxel_size / 2.0 if outside_offset is None else outside_offset
    surface = np.flatnonzero(model.surface_mask)
    hull_tree = cKDTree(hull)
    n_theta = len(lin.names)
    weight = TIP_WEIGHT if tip_weight is None else tip_weight
    anchor = _TipAnchor(weight, TIP_MARGIN * voxel_size) if weight > 0.0 else None
    area = AREA_WEIGHTED if area_weighted is None else area_weighted
    crotch = CROTCH_GHOST_MARGIN
    w_floor = FLOOR_WEIGHT if floor_weight is None else floor_weight
    floor_anchor = (w_floor, float(floor)) if floor is not None and w_floor > 0.0 else None

    def evaluate(p: F64, theta: F64, with_jacobian: bool
                 ) -> tuple[float, F64 | None, F64 | None]:
        cost, A, g = _data_terms(lin, surface, hull, hull_tree, offset, p, theta, with_jacobian,
                                 anchor, area, HAND_MODEL_WEIGHT if anchor else 1.0, crotch,
                                 floor_anchor)
        prior = prior_scale * (theta - 1.0) / lin.sigma
        cost += float(prior @ prior)
        if A is None or g is None:
            return cost, None, None
        dprior = prior_scale / lin.sigma
        A[sk.N_PARAMS:, sk.N_PARAMS:] += np.diag(dprior * dprior)
        g[sk.N_PARAMS:] += dprior * prior
        return cost, A, g

    p = np.asarray(params, dtype=np.float64).copy()
    theta = np.ones(n_theta)
    for k, name in enumerate(lin.names):
        theta[k] = (factors or {}).get(name, 1.0)

    def stepped(state: tuple[F64, F64], step: F64) -> tuple[F64, F64]:
        return (constrain(state[0] + step[:sk.N_PARAMS]),
                np.clip(state[1] + step[sk.N_PARAMS:], 0.6, 1.6))

    (p, theta), cost, _ = _damped_gauss_newton(
        (p, theta), lambda st, jac: evaluate(st[0], st[1], jac), stepped, iterations)
    fitted_dims, fitted_shape = lin.shape_of(theta)
    factors = dict(zip(lin.names, theta.tolist(), strict=True))
    return ShapeFit(fitted_dims, fitted_shape, p, cost, factors)


#: Starting points of :func:`fit_body` (factors on the table's lengths): the
#: legs traded against the spine at constant stature, and short hands with
#: longer forearms at constant reach. Symmetric ICP-like fits stay in the basin
#: they start in, and these two trades are what a table start gets most wrong.
START_LEGS: tuple[float, ...] = (1.0, 1.08)
START_HANDS: tuple[float, ...] = (1.0,)
#: A later start of :data:`START_LEGS` wins only when its cost is lower by this
#: fraction: where the hull does not show the crotch (4 cameras) the leg starts'
#: costs can tie (measured -0.01 % on one take, a 50 mm error in the hips when the
#: long legs won), and a tie keeps the table's legs, the prior's centre.
START_TIE = 0.003


def _raised(params: F64, legs_gain: float) -> F64:
    """A spread pose (24,) with the pelvis raised for legs ``legs_gain`` metres longer.

    The feet stay on the floor: the legs, abducted by the left hip's angle, lift the
    pelvis by the gain times its cosine.
    """
    raised = params.copy()
    raised[2] += legs_gain * math.cos(float(np.linalg.norm(params[sk.L_HIP])))
    return raised


def fit_body(dims: sk.BodyDimensions, poses: list[F64], voxels: Any, voxel_size: float,
             start_iterations: int = 5, iterations: int = 15,
             floor: float | None = None) -> ShapeFit:
    """:func:`fit_shape` from several starts; the lowest cost wins.

    Every pose of ``poses`` (heading candidates) times every start of
    :data:`START_LEGS` and :data:`START_HANDS` is fitted for
    ``start_iterations`` steps, and the best one for ``iterations`` more (a later
    start of the same pose must be lower by :data:`START_TIE`). ``floor``: see
    :func:`fit_shape`.
    """
    linear = _LinearShape(dims, BodyShape.for_dimensions(dims))
    leg = dims.thigh + dims.shank
    reach = dims.upper_arm + dims.forearm + dims.hand
    best: ShapeFit | None = None
    for p in poses:
        best_here: ShapeFit | None = None
        for legs in START_LEGS:
            for hands in START_HANDS:
                arm = 1.0 + (1.0 - hands) * dims.hand / (reach - dims.hand)
                start = {"thigh": legs, "shank": legs,
                         "spine": 1.0 - (legs - 1.0) * leg / dims.spine,
                         "hand": hands, "forearm": arm, "upper_arm": arm}
                lifted = _raised(p, (legs - 1.0) * leg)
                fit = fit_shape(dims, lifted, voxels, voxel_size, start_iterations,
                                linear=linear, factors=start, floor=floor)
                if best_here is None or fit.cost < best_here.cost * (1.0 - START_TIE):
                    best_here = fit
        if best is None or (best_here is not None and best_here.cost < best.cost):
            best = best_here
    assert best is not None
    return fit_shape(dims, best.params, voxels, voxel_size, iterations, linear=linear,
                     factors=best.factors, floor=floor)


@dataclass(frozen=True)
class FramesFit:
    """Result of :func:`fit_shape_frames`.

    Attributes
    ----------
    dims : BodyDimensions
        Fitted segment lengths, metres.
    shape : BodyShape
        Fitted girths.
    poses : list of ndarray, shape (24,)
        The refined pose of each frame, in the order given.
    cost : float
        Final cost (the frames' mean symmetric cost plus the prior), square metres.
    start_cost : float
        The same at the start.
    data_cost : float
        ``cost`` without the prior.
    factors : dict of str to float
        The fitted factors on the starting model's values.
    """

    dims: sk.BodyDimensions
    shape: BodyShape
    poses: list[F64]
    cost: float
    start_cost: float
    data_cost: float
    factors: dict[str, float]


def fit_shape_frames(dims: sk.BodyDimensions, shape: BodyShape, poses: Sequence[Any],
                     hulls: Sequence[Any], voxel_size: float, iterations: int = 10,
                     outside_offset: float | None = None, prior_scale: float = 0.003,
                     reach_sd: float | None = None, free_shape: bool = True,
                     floor: float | None = None) -> FramesFit:
    """Refit the body shape jointly over several frames, each frame's pose refined too.

    The spread-arms frame cannot show where the elbow (or the knee) lies along a
    straight limb; frames where it bends can. This is :func:`fit_shape`'s cost
    (symmetric, Huber, offset surface, up-facing surfaces one-sided) averaged over
    the frames, minimised by Levenberg-Marquardt over the K x 24 pose parameters
    and the shared shape factors (:data:`FIT_LENGTHS`, :data:`FIT_GIRTHS`, factors
    on ``dims`` and ``shape``, with the same prior around them). The normal
    equations are block-arrow shaped (each pose couples only with the shape) and
    small (24 K + 13), so they are solved densely.

    Parameters
    ----------
    dims : BodyDimensions
        The current lengths (metres): the start, and the prior's centre.
    shape : BodyShape
        The current girths.
    poses : sequence of ndarray, shape (24,)
        Each frame's starting pose (e.g. the tracker's).
    hulls : sequence of ndarray, shape (M_k, 3)
        Each frame's surface voxel centres, world metres.
    voxel_size : float
        Voxel edge, metres.
    iterations : int
        Levenberg-Marquardt steps.
    outside_offset : float, optional
        Outward offset of the model surface, metres; ``voxel_size / 2`` by default.
    prior_scale : float
        Metres of residual one prior standard deviation costs.
    reach_sd : float, optional
        Relative standard deviation of a prior keeping the arm's reach
        (upper arm + forearm + hand) at that of ``dims`` -- the spread-arms frame
        measures the reach well, the bent frames only the split; None: no such prior.
    free_shape : bool
        False: the shape stays that of ``dims`` and ``shape`` and only the poses are
        fitted (:func:`refit_legs` compares whole bodies that way).
    floor : float, optional
        World z of the floor the hulls stand on (metres). In each frame, the feet that
        stand on it at the starting pose (:func:`planted_feet`) get :func:`fit_shape`'s
        floor treatment: their soles' pairs dropped, their lowest vertex anchored at the
        floor. None: every pair counts (a volume that does not reach the floor).

    Returns
    -------
    FramesFit
    """
    from scipy.spatial import cKDTree

    from workers.tracker.limits import constrain

    if len(poses) != len(hulls) or not poses:
        raise ValueError(f"need one pose per hull and at least one, got {len(poses)} poses "
                         f"and {len(hulls)} hulls")
    if not voxel_size > 0.0:
        raise ValueError(f"voxel_size must be positive (metres), got {voxel_size}")
    clouds = [np.asarray(h, dtype=np.float64) for h in hulls]
    for k, cloud in enumerate(clouds):
        if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) < 10:
            raise ValueError(f"hulls[{k}] must have shape (M, 3) with M >= 10, got {cloud.shape}")
    # Feasible starts: a step is projected onto the limits, so an infeasible start
    # would make every step's cost jump.
    ps = [constrain(check_params(p)) for p in poses]
    lin = _LinearShape(dims, shape, shaped=free_shape)
    surface = np.flatnonzero(lin.model.surface_mask)
    trees = [cKDTree(c) for c in clouds]
    offset = voxel_size / 2.0 if outside_offset is None else outside_offset
    n_frames, n_pose, n_theta = len(ps), sk.N_PARAMS, len(lin.names)
    # Decided once, at the starting poses: a foot flickering between the two rules
    # would make the cost jump between the fit's steps.
    floor_anchor = (FLOOR_WEIGHT, float(floor)) if floor is not None else None
    planted = [planted_feet(lin, ps[k], clouds[k], voxel_size, float(floor))
               if floor is not None else (False, False) for k in range(n_frames)]
    n_all = n_frames * n_pose + n_theta
    dprior = prior_scale / lin.sigma
    # The reach prior is linear in the factors: prior_scale * (c @ (theta - 1)) / reach_sd
    # with c the arm segments' shares of the reach.
    reach_row = np.zeros(n_theta)
    if reach_sd is not None:
        reach = dims.upper_arm + dims.forearm + dims.hand
        for name in ("upper_arm", "forearm", "hand"):
            reach_row[lin.names.index(name)] = getattr(dims, name) / reach
        reach_row *= prior_scale / reach_sd

    def priors(theta: F64) -> float:
        prior = prior_scale * (theta - 1.0) / lin.sigma
        r = float(reach_row @ (theta - 1.0))
        return float(prior @ prior) + r * r

    def evaluate(params: list[F64], theta: F64, with_jacobian: bool
                 ) -> tuple[float, F64 | None, F64 | None]:
        prior = prior_scale * (theta - 1.0) / lin.sigma
        cost = priors(theta)
        H = np.zeros((n_all, n_all)) if with_jacobian else None
        G = np.zeros(n_all) if with_jacobian else None
        for k in range(n_frames):
            c, A, g = _data_terms(lin, surface, clouds[k], trees[k], offset, params[k], theta,
                                  with_jacobian, shape_jacobian=free_shape,
                                  floor=floor_anchor if any(planted[k]) else None,
                                  planted=planted[k])
            cost += c / n_frames
            if H is None or G is None or A is None or g is None:
                continue
            pk, sh = slice(k * n_pose, (k + 1) * n_pose), slice(n_frames * n_pose, n_all)
            H[pk, pk] = A[:n_pose, :n_pose] / n_frames
            H[pk, sh] = A[:n_pose, n_pose:] / n_frames
            H[sh, pk] = A[n_pose:, :n_pose] / n_frames
            H[sh, sh] += A[n_pose:, n_pose:] / n_frames
            G[pk] = g[:n_pose] / n_frames
            G[sh] += g[n_pose:] / n_frames
        if H is not None and G is not None:
            sh = slice(n_frames * n_pose, n_all)
            H[sh, sh] += np.diag(dprior * dprior) + np.outer(reach_row, reach_row)
            G[sh] += dprior * prior + reach_row * float(reach_row @ (theta - 1.0))
            if not free_shape:  # the shape's rows decoupled: its step is zero
                H[sh, :] = 0.0
                H[:, sh] = 0.0
                H[sh, sh] = np.eye(n_theta)
                G[sh] = 0.0
        return cost, H, G

    theta = np.ones(n_theta)

    def stepped(state: tuple[list[F64], F64], step: F64) -> tuple[list[F64], F64]:
        return ([constrain(p + step[k * n_pose:(k + 1) * n_pose])
                 for k, p in enumerate(state[0])],
                np.clip(state[1] + step[n_frames * n_pose:], 0.6, 1.6))

    (ps, theta), cost, start_cost = _damped_gauss_newton(
        (ps, theta), lambda st, jac: evaluate(st[0], st[1], jac), stepped, iterations)
    fitted_dims, fitted_shape = lin.shape_of(theta)
    factors = dict(zip(lin.names, theta.tolist(), strict=True))
    return FramesFit(fitted_dims, fitted_shape, ps, cost, start_cost, cost - priors(theta),
                     factors)


#: Elbow positions :func:`refit_body` starts from: factors on the upper arm, the
#: forearm and the hand scaled together to keep the reach. The fit alone moves the
#: elbow along the arm by a few millimetres per step at most (closest-point residuals
#: are normal to the surface; only the bend sees the elbow), so it is searched: the
#: CMU subjects' upper arms are ~20 % longer than the table's. The wrist is not
#: searched: the model's hand is rigid with the forearm, so no pose shows where the
#: wrist lies between the elbow and the finger tips (the CMU "hands", a BVH end
#: site, are 3.8 cm long; measured, starts with short hands were not preferred).
ARM_SPLITS: tuple[float, ...] = (1.0, 1.1, 1.2, 0.9)
#: How much lower (a fraction) a split's arms' data cost must be to replace the one
#: before (:func:`refit_body`). Measured on the 8-camera benchmark takes: the subject's
#: split (CC cc_006_10: x0.9, truth x0.86) gains 3.6 %, a wrong one at most 0.4 %
#: (1 % took x1.2 on ``knee_bend`` when the splits were fitted with the shape free).
#: At 640x480, with the refit's floor rule: cc_006_10's x0.9 gains 3.8 %, and wrong
#: splits up to 2.0 % (CMU 131_03 x0.9, truth x1.02; 01_01 x1.1 1.8 %, truth x1.03;
#: 02_01 x0.9 1.0 %, truth x1.05), so 3 %, not the earlier 2 %.
ARM_SPLIT_MARGIN = 0.03


#: The model parts whose data cost chooses :func:`refit_body`'s arm split.
ARM_PARTS: tuple[str, ...] = tuple(f"{side}_{part}" for side in ("l", "r")
                                   for part in ("upper_arm", "forearm", "hand"))


def parts_data_cost(dims: sk.BodyDimensions, shape: BodyShape, poses: Sequence[Any],
                    hulls: Sequence[Any], voxel_size: float, parts: Sequence[str]) -> float:
    """:func:`fit_shape_frames`' data cost of the pairs of some parts' vertices alone.

    The frames' mean over ``poses`` (24,) and ``hulls`` (M_k, 3), world metres, of the
    symmetric cost (square metres) counting only the pairs whose model vertex lies on
    one of ``parts`` (:attr:`BodyModel.part_names`). A whole body's cost hides a few
    per cent on the arms in the noise of the rest: where splits of the arms are compared,
    their own cost shows the difference undiluted.
    """
    from scipy.spatial import cKDTree

    if len(poses) != len(hulls) or not poses:
        raise ValueError(f"need one pose per hull and at least one, got {len(poses)} poses "
                         f"and {len(hulls)} hulls")
    lin = _LinearShape(dims, shape, shaped=False)
    names = lin.model.part_names
    unknown = [part for part in parts if part not in names]
    if unknown or not parts:
        raise ValueError(f"parts must name model parts {names}, got {list(parts)}")
    weight = np.isin(lin.model.part_of_vertex,
                     [names.index(part) for part in parts]).astype(np.float64)
    surface = np.flatnonzero(lin.model.surface_mask)
    theta = np.ones(len(lin.names))
    total = 0.0
    for pose, hull in zip(poses, hulls, strict=True):
        cloud = np.asarray(hull, dtype=np.float64)
        total += _data_terms(lin, surface, cloud, cKDTree(cloud), voxel_size / 2.0,
                             check_params(pose), theta, False, vertex_weight=weight)[0]
    return total / len(poses)


def _choose_arm_split(dims: sk.BodyDimensions, shape: BodyShape, poses: Sequence[Any],
                      hulls: Sequence[Any], voxel_size: float, iterations: int,
                      splits: Sequence[float], split_margin: float,
                      floor: float | None = None
                      ) -> tuple[float, sk.BodyDimensions, float]:
    """The arm split whose arms fit the hulls best, each split posed with the shape held.

    Returns the chosen upper-arm factor, its dimensions and the data cost of ``dims`` and
    ``poses`` unchanged (see :func:`refit_body`).
    """
    if not 0.0 <= split_margin < 1.0:
        raise ValueError(f"split_margin must be in [0, 1), got {split_margin}")
    reach = dims.upper_arm + dims.forearm + dims.hand
    best: tuple[float, float, sk.BodyDimensions] | None = None
    start_cost: float | None = None
    for upper in splits:
        u = dims.upper_arm * upper
        rest = (reach - u) / (dims.forearm + dims.hand)
        if rest < 0.5:
            continue
        start = replace(dims, upper_arm=u, forearm=dims.forearm * rest, hand=dims.hand * rest)
        posed = fit_shape_frames(start, shape, poses, hulls, voxel_size, iterations,
                                 free_shape=False, floor=floor)
        cost = parts_data_cost(start, shape, posed.poses, hulls, voxel_size, ARM_PARTS)
        if start_cost is None:
            start_cost = posed.start_cost
        # A margin: the poses are not exact, and a tie keeps the earlier split.
        if best is None or cost < best[0] * (1.0 - split_margin):
            best = (cost, float(upper), start)
    if best is None or start_cost is None:
        raise ValueError("no arm split is feasible for these dimensions")
    return best[1], best[2], start_cost


def refit_body(dims: sk.BodyDimensions, shape: BodyShape, poses: Sequence[Any],
               hulls: Sequence[Any], voxel_size: float, start_iterations: int = 4,
               iterations: int = 8, splits: Sequence[float] = ARM_SPLITS,
               reach_sd: float | None = 0.02,
               split_margin: float = ARM_SPLIT_MARGIN, floor: float | None = None) -> FramesFit:
    """:func:`fit_shape_frames` from the elbow position the arms' hulls prefer.

    Every split of :data:`ARM_SPLITS` (upper-arm factors on ``dims``, the forearm and
    hand scaled to keep the shoulder-to-finger-tip reach) is posed on the frames with
    the shape held (``start_iterations`` steps) and scored by the arms' own data cost
    (:func:`parts_data_cost` over :data:`ARM_PARTS`); the best is fitted with every
    length and girth free from the given poses, ``start_iterations`` steps and then
    ``iterations`` more. Meant for frames where the elbows bend: on straight arms the
    splits tie and the first, ``dims`` itself, is kept (ties go to the earlier split).

    The arms' own cost, not the whole body's: the splits change the arms alone, and
    the rest of the body's cost, re-posed with each split, only adds noise (measured
    on tracked 8-camera takes: a split 12 % off the subject's gains 3.6 % on the arms
    and 0.9 % on the whole body; the splits that are wrong gain at most 0.4 % on the
    arms). Held, the shape cannot walk back from the split in the few steps that
    compare them.

    Parameters
    ----------
    dims, shape, poses, hulls, voxel_size
        As in :func:`fit_shape_frames`.
    start_iterations, iterations : int
        Levenberg-Marquardt steps posing each split (and the winner's first free fit),
        and the winner's second.
    splits : sequence of float
        Upper-arm factors to compare; the first should be 1 (the current arms).
    reach_sd : float, optional
        The reach prior of :func:`fit_shape_frames` (relative sd, around ``dims``' reach).
    split_margin : float
        A later split replaces the best so far only when its arms' data cost is lower
        by this fraction.
    floor : float, optional
        The floor under the hulls (:func:`fit_shape_frames`).

    Returns
    -------
    FramesFit
        The winner's fit (``start_cost``: the cost of the first split, ``dims`` itself,
        and ``poses`` unchanged; ``factors`` also holds ``"arm_split"``, the chosen
        upper-arm factor).

    Raises
    ------
    ValueError
        When no split is feasible (the forearm and hand would halve) or ``split_margin``
        is not in [0, 1).
    """
    factor, start, start_cost = _choose_arm_split(dims, shape, poses, hulls, voxel_size,
                                                  start_iterations, splits, split_margin,
                                                  floor)
    # From the tracked poses, not the held-shape ones: where the table's split wins, the
    # lengths come out as the whole body's criterion gave them (a refit that moves them
    # by millimetres changes every later frame; docs/initialisation.md, 3f).
    fit = fit_shape_frames(start, shape, poses, hulls, voxel_size, start_iterations,
                           reach_sd=reach_sd, floor=floor)
    final = fit_shape_frames(fit.dims, fit.shape, fit.poses, hulls, voxel_size, iterations,
                             reach_sd=reach_sd, floor=floor)
    return replace(final, start_cost=start_cost,
                   factors={**final.factors, "arm_split": factor})


#: Leg lengths :func:`refit_legs` compares: factors on the thigh and the shank, the
#: spine shortened by as much (the stature kept). Where the spread-arms hull does not show
#: the crotch (four diagonal cameras see the legs overlap) the initialisation keeps the
#: table's split, and the CMU subjects' legs are 7-8 % longer than that.
LEG_SPLITS: tuple[float, ...] = (1.0, 0.96, 1.04, 1.08, 1.12)
#: How much lower (a fraction) the best split's data cost must be than the current
#: legs' to replace them. Measured on tracked poses, 4 cameras: on frames with a knee bent
#: 1.4-2.1 rad the CMU subjects whose legs the initialisation got 7-8 % short prefer
#: longer legs by 4.3-6.9 %; takes whose legs it got right prefer a change by at most
#: 1.2 % (``walk_circle``: x0.92); 2 % took splits on CMU 02_01 that cost it
#: (docs/initialisation.md, 3e).
LEG_SPLIT_MARGIN = 0.03


def _leg_height(dims: sk.BodyDimensions, params: F64) -> float:
    """Height (metres) of the lower foot's hip over its ankle: how far legs ``f`` times
    longer raise the pelvis, times ``f - 1``."""
    joints = sk.forward_kinematics(params, dims).joints
    side = min(("l", "r"), key=lambda k: float(joints[f"{k}_ankle"][2]))
    return max(float(joints[f"{side}_hip"][2] - joints[f"{side}_ankle"][2]), 0.0)


def refit_legs(dims: sk.BodyDimensions, shape: BodyShape, poses: Sequence[Any],
               hulls: Sequence[Any], voxel_size: float, iterations: int = 8,
               splits: Sequence[float] = LEG_SPLITS,
               split_margin: float = LEG_SPLIT_MARGIN, floor: float | None = None) -> FramesFit:
    """The split of the stature between the legs and the spine, chosen over bent frames.

    Each split of ``splits`` (thigh and shank times the factor, the spine shorter by the
    legs' gain) is posed on every frame (:func:`fit_shape_frames` with the shape held,
    the pelvis first raised by the legs' gain) and scored by the frames' mean data cost.
    Only a split that beats the first, ``dims`` itself, by ``split_margin`` replaces it.
    Meant for frames where the knees bend (a straight leg hardly shows its hip joint; a
    knee bent by a radian does) on rigs too sparse for :func:`refit_body`: only three
    lengths change, in a few discrete steps, so a hull's ghost volume cannot reshape the
    hips or the arms as a free fit can.

    Parameters
    ----------
    dims, shape, poses, hulls, voxel_size
        As in :func:`fit_shape_frames`.
    iterations : int
        Levenberg-Marquardt steps posing each split.
    splits : sequence of float
        Leg factors; the first should be 1 (the current legs).
    split_margin : float
        The fraction of the first split's data cost a later one must gain.
    floor : float, optional
        The floor under the hulls (:func:`fit_shape_frames`).

    Returns
    -------
    FramesFit
        The chosen split's fit (``factors``: ``{"legs": factor}``; ``start_cost``: the
        cost of ``dims`` and ``poses`` unchanged).

    Raises
    ------
    ValueError
        When no split is feasible (the spine would halve) or ``split_margin`` is not in
        [0, 1).
    """
    from workers.tracker.limits import constrain

    if not 0.0 <= split_margin < 1.0:
        raise ValueError(f"split_margin must be in [0, 1), got {split_margin}")
    leg = dims.thigh + dims.shank
    feasible = [constrain(check_params(p)) for p in poses]
    heights = [_leg_height(dims, p) for p in feasible]
    base: FramesFit | None = None
    best: FramesFit | None = None
    for factor in splits:
        spine = dims.spine - (factor - 1.0) * leg
        if spine < 0.5 * dims.spine:
            continue
        start = replace(dims, thigh=dims.thigh * factor, shank=dims.shank * factor,
                        spine=spine)
        lifted = []
        for p, height in zip(feasible, heights, strict=True):
            q = p.copy()
            q[2] += (factor - 1.0) * height  # the feet stay on the floor
            lifted.append(q)
        fit = fit_shape_frames(start, shape, lifted, hulls, voxel_size, iterations,
                               free_shape=False, floor=floor)
        fit = replace(fit, factors={"legs": float(factor)})
        if base is None:
            base = fit
        elif fit.data_cost < base.data_cost * (1.0 - split_margin) and (
                best is None or fit.data_cost < best.data_cost):
            best = fit
    if base is None:
        raise ValueError("no leg split is feasible for these dimensions")
    chosen = best if best is not None else base
    return replace(chosen, start_cost=base.start_cost)


#: The several-frame refits by :class:`~workers.tracker.pipeline.FrameTracker`'s mode
#: (``"full"``: every length and girth, ``"legs"``: the legs' split); each is called as
#: ``REFITS[mode](dims, shape, poses, hulls, voxel_size, floor=floor)``.
REFITS: dict[str, Callable[..., FramesFit]] = {"full": refit_body, "legs": refit_legs}


#: Levenberg-Marquardt steps :func:`initialise` poses a given body with.
BODY_POSE_ITERATIONS = 15


def _pose_body(body: BodyModel, table: sk.BodyDimensions, candidates: list[F64], voxels: Any,
               voxel_size: float) -> F64:
    """The lowest-cost pose (24,) of a known body on a hull, from table-body poses."""
    best: FramesFit | None = None
    rise = ((body.dims.thigh + body.dims.shank + body.dims.ankle_height)
            - (table.thigh + table.shank + table.ankle_height))
    for p in candidates:
        fit = fit_shape_frames(body.dims, body.shape, [_raised(p, rise)], [voxels], voxel_size,
                               BODY_POSE_ITERATIONS, free_shape=False)
        if best is None or fit.cost < best.cost:
            best = fit
    assert best is not None
    return best.poses[0]


def _check_cost(model: BodyModel, params: F64, objective: Objective) -> float:
    """The objective's cost (metres) of a first pose over a fixed sample of every part."""
    check = StochasticSampler(model).draw(np.random.default_rng(0), TORSO_PARTS + LIMB_PARTS)
    return objective.cost(params, check)


def initialise(voxels: Any, voxel_size: float, rng: np.random.Generator,
               refine_rounds: int = 3, max_distance: float = 0.15,
               shape: bool = True, final_smd: bool = False,
               body: BodyModel | None = None) -> Initialisation:
    """Measure the hull, fit the body's shape and first pose, build the model.

    Parameters
    ----------
    voxels : ndarray, shape (M, 3)
        Surface voxel centres of the hull, world metres.
    voxel_size : float
        Voxel edge, metres.
    rng : numpy.random.Generator
        Seeds the SMD stages (``shape=False`` or ``final_smd``).
    refine_rounds : int
        Torso-then-limbs SMD rounds of the table-only path.
    max_distance : float
        The objective's distance cap, metres (for the returned cost).
    shape : bool
        Fit the lengths and girths (:func:`fit_body`); else the table-scaled model.
    final_smd : bool
        After the shape fit, one more SMD round on the full mesh (measured to
        make the 8-camera initialisation worse, 10 -> 16 mm, so off).
    body : BodyModel, optional
        A subject whose shape is known (e.g. learnt by an earlier pass over the same
        take): only its pose is fitted (:func:`fit_shape_frames` with the shape held,
        :data:`BODY_POSE_ITERATIONS` steps from each heading candidate, the pelvis first
        raised by the legs' difference to the table's) and it is returned as the model;
        ``shape`` is then not used.

    Raises
    ------
    NoSpreadPose
        When the hull is not in the spread-arms pose.
    """
    m = measure_hull(voxels, voxel_size)
    dims, p0 = initial_pose(m)
    candidates = [p0]
    if m.heading_ambiguous:
        flipped = replace(m, heading=m.heading + math.pi, hands=m.hands[::-1], feet=m.feet[::-1])
        candidates.append(initial_pose(flipped)[1])
    if body is not None:
        params = _pose_body(body, dims, candidates, voxels, voxel_size)
        objective = Objective(body, voxels, voxel_size, max_distance)
        return Initialisation(body, params, _check_cost(body, params, objective), m)
    if shape:
        floor = standing_floor(m, voxel_size)
        fit = fit_body(dims, candidates, voxels, voxel_size, floor=floor)
        model = BodyModel(fit.dims, fit.shape)
        objective = Objective(model, voxels, voxel_size, max_distance)
        if final_smd:
            params, cost = refine(model, fit.params, objective, rng, 1)
        else:
            params, cost = fit.params, _check_cost(model, fit.params, objective)
        return Initialisation(model, params, cost, m)
    model = BodyModel(dims)
    objective = Objective(model, voxels, voxel_size, max_distance)
    best: tuple[F64, float] | None = None
    for p in candidates:
        fitted = refine(model, p, objective, rng, refine_rounds)
        if best is None or fitted[1] < best[1]:
            best = fitted
    assert best is not None
    params, cost = best
    return Initialisation(model, params, cost, m)


__all__ = [
    "ANTHROPOMETRIC_RATIOS",
    "ARM_PARTS",
    "ARM_SPLITS",
    "BODY_POSE_ITERATIONS",
    "FIT_GIRTHS",
    "FIT_LENGTHS",
    "FIT_RESOLUTION",
    "LEG_SPLITS",
    "LEG_SPLIT_MARGIN",
    "REFITS",
    "START_HANDS",
    "START_LEGS",
    "START_TIE",
    "FramesFit",
    "HullMeasurements",
    "Initialisation",
    "NoSpreadPose",
    "ShapeFit",
    "dimensions_for_height",
    "fit_body",
    "fit_shape",
    "fit_shape_frames",
    "initial_pose",
    "initialise",
    "largest_component",
    "measure_hull",
    "parts_data_cost",
    "planted_feet",
    "refine",
    "refit_body",
    "refit_legs",
    "standing_floor",
]
