"""Anatomical joint limits of the 24-DOF model and the projection onto them.

The feasible set
----------------
* Elbows, knees and the neck (1- and 2-DOF joints): intervals per parameter.
* Shoulders and hips (3-DOF axis-angle): box limits on the three axis-angle
  components would be a poor model (the components mix direction and twist,
  and an interval on one of them means different motions at different
  poses). Instead each limb rotation is split into *swing* and *twist*::

      Rod(r) = S(sx, sy) Rz(tau)

  S is the shortest rotation taking the hanging direction -z to the limb's
  direction ``d = (sin t ux, sin t uy, -cos t)`` (t the elevation from
  hanging), ``(sx, sy) = t (ux, uy)`` its swing vector, and tau the twist about
  the limb's own axis applied first. The swing vector is expressed
  anatomically as (abduction, flexion): abduction is the outward component
  (-x for the left limbs, +x for the right), flexion the forward one. The
  feasible swings form four quarter ellipses, one per quadrant, whose
  semi-axes are the flexion, extension, abduction and adduction ranges; the
  twist (positive = external rotation on either side) lies in
  [-internal, +external].

The projection ``constrain`` keeps a feasible parameter vector bit for bit
unchanged. Otherwise it moves the swing to the closest point of its quarter
ellipse (Euclidean in swing coordinates) and clamps the twist, then writes the
axis-angle vector of ``S Rz(tau)`` back, choosing among the equivalent vectors
``r (1 + 2 pi m / |r|)`` the one nearest the input so that SMD's constrained
gradient (eq. 6) sees the real, small correction. Intervals are clamped.

Trade-offs: the swing chart is regular everywhere except straight up (t = pi),
which the elevation caps of 170 degrees keep out of the feasible set; the
twist measured after the shortest swing drifts from the clinical humeral
rotation at large elevations (Codman's paradox), so the twist range is the
clinical one at the side; ranges are independent of each other (no coupling of
hip flexion to knee flexion, nor of shoulder rotation to elevation).

Charts that follow the elevation (optional, on in :meth:`JointLimits.athletic`)
-------------------------------------------------------------------------------
* ``shoulder_twist_follows_elevation``: the twist of the hanging chart and the
  twist of the *abducted* chart (the shortest swing from the arm held out
  sideways, AAOS's position for measuring shoulder rotation) differ by
  :func:`codman_offset` c(swing): zero in the frontal plane, -90 degrees with
  the arm straight forward, growing with the elevation out of the frontal
  plane. A twist is accepted when it lies in [-internal, +external] in either
  chart, i.e. in ``[-internal + min(0, c), external + max(0, c)]`` of the
  hanging chart. On the CMU dance 05_06 the left arm raised forward to
  113-129 degrees reads 73-96 degrees of internal rotation in the hanging chart
  and 24-38 in the abducted one: the hanging chart's "excess" there is Codman's
  paradox, not anatomy. The abducted chart is singular only for the arm
  straight across the body, which the adduction limits keep out of reach.
* ``hip_cardan``: the hips are limited by intervals on their Cardan angles
  (:func:`hip_angles`: flexion about the pelvis' x axis, then abduction about
  the floating axis, then rotation about the thigh; the ISB joint coordinate
  system of Grood & Suntay, Wu et al. 2002), a box. In the hanging chart a
  high kick slightly off the sagittal plane has a large "abduction" component
  (05_06 frame 105: swing (80, 135) degrees for a thigh 160 degrees up and 12
  out of the sagittal plane), which no quarter ellipse with anatomical semi-axes
  admits; the Cardan angles read it as it is. Their chart is singular with the
  thigh straight out sideways (abduction 90), so hip abduction and adduction
  must stay below 90; steps that pass within a few degrees of that point can
  jump, as the default shoulders can near straight up.

The projection in both charts keeps feasible input bit for bit, moves the
swing first and clamps the twist to the interval of the projected swing (the
Cardan box: each angle clamped, flexion and rotation on their arcs), and keeps
the axis-angle representation nearest the input.

Presets: ``JointLimits()`` (the clinical ranges below, the hanging charts) and
:meth:`JointLimits.athletic` (ranges of trained bodies: hip flexion 170 as in
a dancer's high kick, neck extension 75, wider rotations, both charts
following the elevation; elbows and knees still stop at straight, because a
hinge that may bend backwards lets a 4-camera fit flip a leg: with -15 degrees
the CMU walk 02_01 lost or missed by > 150 mm 35-61 frames of 146 instead of
20-31). On the CMU clip 05_06 the truth moves a limb joint more than 150 mm
when projected on 38 frames with the defaults, on 4 (frames 97-103, whose right
hip is rotated 131-144 degrees) with the athletic limits
(tools/experiments/limits_truth.py). Its hyperextended elbows and knees (to
-25 degrees) are the retargeting's (workers/synth/retarget.py keeps small
negative flexions to keep the twist continuous): the same limb joints with the
flexion positive and the upper limb turned half a turn are admitted.

Sources (degrees, rounded): American Academy of Orthopaedic Surgeons, *Joint
Motion: Method of Measuring and Recording* (1965) and Greene & Heckman, *The
Clinical Measurement of Joint Motion* (AAOS, 1994); I. A. Kapandji, *The
Physiology of the Joints* vols. 1-3; NASA-STD-3000 *Man-Systems Integration
Standards* vol. I, section 3.3 (joint motion ranges). For the athletic preset
and the charts: Sforza et al., Clin. Biomech. 17(8):611-614, 2002 (head-cervical
flexion-extension 130 degrees in young men); Beighton, Solomon & Soskolne,
Ann. Rheum. Dis. 32:413-418, 1973 (elbow and knee hyperextension beyond 10
degrees, common in dancers); Hamilton et al., Am. J. Sports Med. 20(3):267-273,
1992 and Khan et al., Clin. J. Sport Med. 7(3):174-179, 1997 (hip ranges of
ballet dancers); Clippinger, *Dance Anatomy and Kinesiology* (Human Kinetics)
(extensions and kicks above 90 degrees); Baerlocher & Boulic, "Parametrization
and range of motion of the ball-and-socket joint" (2001; swing-twist charts
and twist limits that depend on the swing); Wu et al., J. Biomech.
35:543-548, 2002 (ISB hip joint coordinate system). See docs/tracker_model.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from workers.tracker import _kernels
from workers.tracker.model import check_params

F64 = NDArray[np.float64]

#: Tolerance (radians, and on the ellipse's normalised radius) within which a
#: point counts as feasible, so that projected points test feasible again.
FEASIBILITY_TOLERANCE = 1e-9


@dataclass(frozen=True)
class JointLimits:
    """Ranges of motion in degrees (positive magnitudes), symmetric left and right.

    The shoulder and hip ranges bound the swing (flexion: forward,
    extension: backward, abduction: outward, adduction: across the body) and
    the twist (internal and external rotation) of the limb; see the module
    docstring. Flexion of the elbows and knees and the neck angles are intervals.
    """

    shoulder_flexion: float = 170.0    #: AAOS 180; capped below the overhead singularity
    shoulder_extension: float = 60.0   #: AAOS 60
    shoulder_abduction: float = 170.0  #: AAOS 180; capped as flexion
    shoulder_adduction: float = 45.0   #: AAOS 0-75 horizontal adduction, 30-50 at the side
    shoulder_internal_rotation: float = 70.0   #: AAOS 70
    shoulder_external_rotation: float = 90.0   #: AAOS 90
    hip_flexion: float = 120.0         #: AAOS 120 (knee flexed); Kapandji 90 with knee extended
    hip_extension: float = 30.0        #: AAOS 30
    hip_abduction: float = 45.0        #: AAOS 45
    hip_adduction: float = 30.0        #: AAOS 30
    hip_internal_rotation: float = 45.0  #: AAOS 45
    hip_external_rotation: float = 45.0  #: AAOS 45
    elbow_min: float = 0.0             #: full extension
    elbow_max: float = 150.0           #: AAOS 150
    knee_min: float = 0.0              #: full extension
    knee_max: float = 150.0            #: AAOS 135, Kapandji 140 active / 160 passive
    neck_flexion: float = 45.0         #: AAOS cervical flexion 45 (+ neck_flex)
    neck_extension: float = 45.0       #: AAOS cervical extension 45 (- neck_flex)
    neck_lateral: float = 45.0         #: AAOS cervical lateral bending 45 each side
    #: Accept a shoulder twist within the rotation range in the hanging chart *or*
    #: in the abducted chart (see :func:`codman_offset`).
    shoulder_twist_follows_elevation: bool = False
    #: Limit the hips by intervals on their Cardan (ISB) angles (:func:`hip_angles`)
    #: instead of the swing ellipse and twist of the hanging chart.
    hip_cardan: bool = False

    @classmethod
    def athletic(cls) -> JointLimits:
        """Ranges of trained bodies (dancers, gymnasts, throwers) in charts that follow the
        elevation (degrees: hip flexion 170, neck extension 75, shoulder rotation -80 to
        +110, ...); hinges still stop at straight. See the module docstring for the
        sources and the measurements."""
        return cls(shoulder_flexion=170.0, shoulder_extension=70.0, shoulder_abduction=170.0,
                   shoulder_adduction=50.0, shoulder_internal_rotation=80.0,
                   shoulder_external_rotation=110.0,
                   hip_flexion=170.0, hip_extension=45.0, hip_abduction=70.0,
                   hip_adduction=40.0, hip_internal_rotation=50.0, hip_external_rotation=70.0,
                   elbow_min=0.0, elbow_max=155.0, knee_min=0.0, knee_max=160.0,
                   neck_flexion=60.0, neck_extension=75.0, neck_lateral=50.0,
                   shoulder_twist_follows_elevation=True, hip_cardan=True)

    def __post_init__(self) -> None:
        for f in _angle_fields():
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise ValueError(f"JointLimits.{f.name} must be a finite number, got {value!r}")
            if f.name not in ("elbow_min", "knee_min") and value <= 0.0:
                raise ValueError(f"JointLimits.{f.name} must be positive, got {value!r}")
        for name in ("shoulder_twist_follows_elevation", "hip_cardan"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"JointLimits.{name} must be True or False, "
                                 f"got {getattr(self, name)!r}")
        if self.hip_cardan and max(self.hip_abduction, self.hip_adduction) >= 90.0:
            raise ValueError("JointLimits: with hip_cardan the hip abduction and adduction "
                             "must be below 90 degrees (the Cardan chart is singular there)")
        for f in _angle_fields():
            if f.name in ("shoulder_flexion", "shoulder_abduction", "hip_flexion",
                          "hip_abduction", "shoulder_extension", "shoulder_adduction",
                          "hip_extension", "hip_adduction") and getattr(self, f.name) >= 180.0:
                raise ValueError(f"JointLimits.{f.name} must be below 180 degrees (the swing "
                                 f"chart is singular straight up), got {getattr(self, f.name)}")
        if self.elbow_min > self.elbow_max or self.knee_min > self.knee_max:
            raise ValueError("JointLimits: elbow and knee minima must not exceed the maxima")

    def widened(self, degrees: float) -> JointLimits:
        """These limits opened by ``degrees`` on every side (swings kept below 179)."""
        values: dict[str, Any] = {"shoulder_twist_follows_elevation":
                                  self.shoulder_twist_follows_elevation,
                                  "hip_cardan": self.hip_cardan}
        for f in _angle_fields():
            v = getattr(self, f.name)
            values[f.name] = v - degrees if f.name in ("elbow_min", "knee_min") else v + degrees
            if f.name in ("shoulder_flexion", "shoulder_abduction", "hip_flexion",
                          "hip_abduction", "shoulder_extension", "shoulder_adduction",
                          "hip_extension", "hip_adduction"):
                values[f.name] = min(values[f.name], 179.0)
        if self.hip_cardan:
            for name in ("hip_abduction", "hip_adduction"):
                values[name] = min(values[name], 89.0)
        return JointLimits(**values)

    def as_array(self) -> F64:
        """The limits packed (22,) in the kernel's layout: 20 angles in radians, then
        the two chart switches as 0.0 / 1.0."""
        d = self
        out = np.array([
            d.shoulder_flexion, d.shoulder_extension, d.shoulder_abduction,
            d.shoulder_adduction, d.shoulder_internal_rotation, d.shoulder_external_rotation,
            d.hip_flexion, d.hip_extension, d.hip_abduction, d.hip_adduction,
            d.hip_internal_rotation, d.hip_external_rotation,
            d.elbow_min, d.elbow_max, d.knee_min, d.knee_max,
            -d.neck_extension, d.neck_flexion, -d.neck_lateral, d.neck_lateral,
        ], dtype=np.float64)
        return np.concatenate([np.radians(out), [float(d.shoulder_twist_follows_elevation),
                                                 float(d.hip_cardan)]])


def _angle_fields() -> list[Any]:
    return [f for f in fields(JointLimits) if f.type in (float, "float")]


#: Names of the presets :func:`limits_preset` knows.
PRESETS: tuple[str, ...] = ("anatomical", "athletic")


def limits_preset(name: str) -> JointLimits:
    """The named set of limits: ``"anatomical"`` (``JointLimits()``, the clinical
    ranges) or ``"athletic"`` (:meth:`JointLimits.athletic`), for a settings file.

    Raises
    ------
    ValueError
        For any other name, listing the known ones.
    """
    if name == "anatomical":
        return JointLimits()
    if name == "athletic":
        return JointLimits.athletic()
    raise ValueError(f"unknown joint limits {name!r}: use one of {', '.join(PRESETS)}")


_DEFAULT_ARRAY = JointLimits().as_array()


def limits_array(limits: JointLimits | None) -> F64:
    """The (22,) radians array of :func:`~workers.tracker._kernels.constrain` (defaults if None)."""
    return _DEFAULT_ARRAY if limits is None else limits.as_array()


def constrain(params: Any, limits: JointLimits | None = None) -> F64:
    """Project a parameter vector onto the joint limits (SMD's eq. 5).

    Parameters
    ----------
    params : array_like, shape (24,)
        The skeleton state (metres, radians); see :mod:`service.skeleton`.
    limits : JointLimits, optional
        The ranges of motion; the defaults when omitted.

    Returns
    -------
    ndarray, shape (24,)
        A new feasible vector: equal to ``params`` where ``params`` is
        feasible; torso translation and rotation are never changed.
    """
    p = check_params(params)
    out = np.empty(24)
    _kernels.constrain(p, limits_array(limits), FEASIBILITY_TOLERANCE, out)
    return out


def is_feasible(params: Any, limits: JointLimits | None = None) -> bool:
    """Whether ``params`` (24,) satisfies every joint limit (within the tolerance)."""
    p = check_params(params)
    out = np.empty(24)
    return int(_kernels.constrain(p, limits_array(limits), FEASIBILITY_TOLERANCE, out)) == 0


def swing_twist(rotation_vector: Any, side: str) -> tuple[float, float, float]:
    """Anatomical swing and twist of a shoulder or hip axis-angle vector.

    Parameters
    ----------
    rotation_vector : array_like, shape (3,)
        The limb's axis-angle (radians, body frame), e.g. ``params[6:9]``.
    side : {"l", "r"}

    Returns
    -------
    abduction, flexion, external_rotation : float
        Radians: the swing vector's outward and forward components (its
        length is the elevation from hanging), and the twist (positive
        external).
    """
    r = np.asarray(rotation_vector, dtype=np.float64)
    if r.shape != (3,) or not np.all(np.isfinite(r)):
        raise ValueError(f"rotation_vector must be 3 finite numbers, got {r!r}")
    if side not in ("l", "r"):
        raise ValueError(f"side must be 'l' or 'r', got {side!r}")
    lateral = -1.0 if side == "l" else 1.0
    out = np.empty(3)
    _kernels.swing_twist(float(r[0]), float(r[1]), float(r[2]), out)
    return float(lateral * out[0]), float(out[1]), float(-lateral * out[2])


def from_swing_twist(abduction: float, flexion: float, external_rotation: float,
                     side: str) -> F64:
    """Axis-angle vector (3,) of a limb from its swing and twist (see :func:`swing_twist`)."""
    if side not in ("l", "r"):
        raise ValueError(f"side must be 'l' or 'r', got {side!r}")
    values = (abduction, flexion, external_rotation)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"swing and twist must be finite, got {values}")
    if math.hypot(abduction, flexion) > math.pi:
        raise ValueError("the swing's elevation must not exceed pi")
    lateral = -1.0 if side == "l" else 1.0
    out = np.empty(3)
    _kernels.from_swing_twist(lateral * abduction, flexion, -lateral * external_rotation, out)
    return out


def codman_offset(abduction: float, flexion: float) -> float:
    """How much more external rotation the hanging chart reads than the abducted chart.

    Parameters
    ----------
    abduction, flexion : float
        The limb's swing in the hanging chart (radians, as returned by
        :func:`swing_twist`, either side); its elevation must stay below pi.

    Returns
    -------
    float
        Radians: the twist after the shortest swing from hanging minus the twist
        after abducting to the horizontal and then swinging by the shortest
        rotation from there. Zero in the frontal plane; -pi/2 with the limb
        straight forward; undefined straight across the body.
    """
    values = (abduction, flexion)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"swing must be finite, got {values}")
    if math.hypot(abduction, flexion) >= math.pi:
        raise ValueError("the swing's elevation must be below pi")
    return float(_kernels.codman_offset(float(abduction), float(flexion)))


def hip_angles(rotation_vector: Any, side: str) -> tuple[float, float, float]:
    """Cardan (ISB joint-coordinate-system) angles of a hip or shoulder axis-angle vector.

    ``Rod(r) = Rx(flexion) Ry(-L abduction) Rz(-L external_rotation)`` with L = +1
    on the right, -1 on the left (body frame, see :mod:`service.skeleton`).

    Parameters
    ----------
    rotation_vector : array_like, shape (3,)
        The limb's axis-angle (radians, body frame), e.g. ``params[12:15]``.
    side : {"l", "r"}

    Returns
    -------
    flexion, abduction, external_rotation : float
        Radians: flexion in (-pi, pi] (forward positive, the angle of the limb's
        projection on the sagittal plane from hanging), abduction in
        [-pi/2, pi/2] (the limb's angle out of the sagittal plane, outward
        positive), and the rotation about the limb's own axis (positive external).
    """
    r = np.asarray(rotation_vector, dtype=np.float64)
    if r.shape != (3,) or not np.all(np.isfinite(r)):
        raise ValueError(f"rotation_vector must be 3 finite numbers, got {r!r}")
    if side not in ("l", "r"):
        raise ValueError(f"side must be 'l' or 'r', got {side!r}")
    out = np.empty(3)
    _kernels.hip_cardan(float(r[0]), float(r[1]), float(r[2]), -1.0 if side == "l" else 1.0,
                        out)
    return float(out[0]), float(out[1]), float(out[2])


def from_hip_angles(flexion: float, abduction: float, external_rotation: float,
                    side: str) -> F64:
    """Axis-angle vector (3,) of a limb from its Cardan angles (see :func:`hip_angles`)."""
    if side not in ("l", "r"):
        raise ValueError(f"side must be 'l' or 'r', got {side!r}")
    values = (flexion, abduction, external_rotation)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"Cardan angles must be finite, got {values}")
    out = np.empty(3)
    _kernels.from_hip_cardan(flexion, abduction, external_rotation,
                             -1.0 if side == "l" else 1.0, out)
    return out


__all__ = ["FEASIBILITY_TOLERANCE", "PRESETS", "JointLimits", "codman_offset", "constrain",
           "from_hip_angles", "from_swing_twist", "hip_angles", "is_feasible", "limits_array",
           "limits_preset", "swing_twist"]
