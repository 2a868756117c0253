"""The per-frame tracker: prediction, torso then limbs, lost-track detection, smoothing.

One frame (paper Fig. 9 and section 4.4)
----------------------------------------
1. **Prediction.** A damped constant-velocity model on the parameter vector:
   ``p_pred = p_t + k (p_t - p_{t-1})`` with ``k = prediction_damping``
   (default 0.5), projected onto the joint limits. Full constant velocity
   (k = 1) overshoots at every reversal of a limb's motion, no prediction
   (k = 0) lags in fast motion; half the last velocity is a compromise the
   optimiser corrects either way. Rotations are extrapolated on the rotation
   group (:func:`extrapolate_pose`), not as numbers: a straight arm raised over
   the head is fitted with twists far apart from frame to frame, and a vector
   past a half turn has a twin 2 pi away. After a lost frame the velocity is
   dropped. A torso rotation component (its step in the world's axes,
   :func:`rotation_step`) that has
   changed by more than ``spin_rate`` (0.05 rad) per frame in one direction over
   the last ``spin_frames`` (3) frames is a spin, not a swing about to reverse,
   and gets the gain ``spin_prediction_damping`` (1: constant velocity) instead
   (:func:`spin_gains`; CMU 05_06's spin after the cartwheel, 16 degrees per
   frame, left the half-velocity prediction 114 degrees behind).
2. **Lead** (``lead_iterations``, default 20; 0: the paper's order). All 24
   DOF with samples on every part, from the prediction (the optimiser of step
   4), so that the torso stage starts from a whole-body fit: with 4 cameras
   the torso's own samples prefer a torso that lags a walker and leans forward
   (the ghost volume around a striding body), which only the limbs' samples
   rule out (docs/tracker.md). Skipped after a lost frame (the wider search).
   Then **torso**: the optimiser runs over the torso's 6 DOF with samples on
   ``torso_parts`` (the torso), at most ``torso_iterations`` iterations.
3. **Limbs and neck.** Then over the other 18 DOF with samples on every other
   part, at most ``limb_iterations`` iterations.
4. **Everything.** Then over all 24 DOF with samples on every part, at most
   ``final_iterations`` iterations (default 20), the torso's step sizes scaled
   by ``final_torso_scale``. The torso stage alone leaves the torso's height
   and heading nearly free (a vertical tube), and the limb stage cannot move
   the torso, so without this stage the whole body drifts upwards (static
   spread pose, 8 cameras, true model: +25 mm in z) and lags in turns. Its
   result is dropped for the limb stage's when it costs ``final_revert_ratio``
   (1.5) times more on the frame's check sample.
   Convergence (SMD): every step below 0.3 mm and 2 mrad for two consecutive
   iterations (:class:`~workers.tracker.smd.SMDSettings`); LM: an accepted step
   below those, or the damping beyond 1e6.
5. **Colour** (optional): the colour clusters' means are updated from the
   voxels matched at the last iteration (eq. 7, :mod:`workers.tracker.colour`).
6. **Hull proposals** (``hull_proposals``): a leg whose check cost exceeds
   1.25 times the other leg's, or (optional, ``proposal_cluster_fraction``)
   below whose hip the hull voxels the model leaves unexplained form a cluster
   of at least that fraction of the leg's own voxel count, is set by two-link
   inverse kinematics to the
   extreme point of that cluster, refitted (a cluster-triggered start only
   when its check cost is near the fit's), and kept when both its cost and
   the unexplained count drop, or its cost grows by less than 25 % and the
   count drops by a tenth of the leg's voxels (:meth:`Tracker.propose_limbs`; it recovers
   a knee that stayed bent while the true leg straightened, a local minimum
   no nearby start leaves). The query and the clustering are numba kernels
   (:func:`unexplained_voxels`, :func:`voxel_clusters`). A third trigger
   (``proposal_contact``, on) catches a limb lying on another body part
   (:func:`limbs_in_contact`: the legs' bones closer than 6 cm, an arm's joints
   at the torso's box), which the one-way objective scores as well as the
   limb on its own voxels: the largest unexplained cluster on the limb's side
   gives the start, and the refit is kept when the limb's cost stays within
   1.6 times the fit's and the unexplained voxels drop by a tenth of the
   limb's own.

Every stage fits the model's surface offset outwards by ``surface_offset``
voxels (half a voxel: what a surface voxel centre stands for,
:func:`workers.tracker.objective.offset_model`); the joints are the model's.

Lost track
----------
A frame is *lost* when, on a final deterministic check sample spanning the
whole body, the mean distance exceeds ``lost_cost`` (default 4 cm, several
voxels: a tracked frame scores about one voxel) or fewer than
``lost_coverage`` of the samples (default 60 %) find a voxel within
``max_distance``. Lost frames are written with ``"lost": true``; the tracker
keeps the last good state, retries from it with a wider search (twice the
iterations, all 24 DOF) on the next frames, from the last pose and from it
turned to ``recovery_headings`` headings about the vertical (default 8), the
fit with the lowest check cost going on, and the pipeline re-initialises
when the spread-arms pose is detected again.

Smoothing
---------
The output trajectory is filtered by a centred weighted moving average of
``smoothing_width`` frames (default 5, the paper's "5-wide averaging filter";
1 disables it) over the tracked (not lost) frames of the window, truncated at
the ends of the take: numbers averaged as numbers, rotations as rotations
(:func:`mean_pose`). ``smoothing_kernel`` "mean" (the default, the paper's plain
average) weights the frames equally, "binomial" by the binomial coefficients
(1 4 6 4 1 at width 5), which lag a fast limb by half as much but let more of a
single bad frame through (docs/tracker.md, "Session 19"). In live
mode a centred window of width w delays every output by (w - 1) / 2 frames:
two frames for the default (67 ms at 30 fps). The tracker's own state (the
prediction) uses the unsmoothed estimates.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service import skeleton as sk
from service.calibration import Camera
from workers.tracker import _proposal_kernels, _rotation_kernels
from workers.tracker.colour import ColourModel
from workers.tracker.init import FIT_RESOLUTION
from workers.tracker.limits import JointLimits, constrain
from workers.tracker.lm import LevenbergMarquardt
from workers.tracker.model import BodyModel
from workers.tracker.objective import Objective, local_normals, offset_model
from workers.tracker.sampling import (
    LIMB_PARTS,
    TORSO_PARTS,
    DeterministicSampler,
    Sampler,
    SamplingRules,
    StochasticSampler,
)
from workers.tracker.silhouette import (
    FaceSplit,
    PartSilhouette,
    SilhouetteView,
    hull_silhouettes,
    spread_cameras,
    vertices_moved_by,
)
from workers.tracker.smd import (
    ALL_FREE,
    LIMB_FREE,
    SMD,
    TORSO_FREE,
    OptimiseResult,
    Optimizer,
    SMDSettings,
)

F64 = NDArray[np.float64]

OPTIMIZERS = ("smd", "lm")
ALL_PARTS: tuple[str, ...] = TORSO_PARTS + LIMB_PARTS


@dataclass(frozen=True)
class TrackerSettings:
    """Everything the per-frame tracker can vary.

    Attributes
    ----------
    optimizer : {"smd", "lm"}
    sampling : {"stochastic", "deterministic"}
        A new sample per iteration, or one fixed sample (LM always uses a fixed one).
    rules : SamplingRules
    smd : SMDSettings
        Default: SMD's defaults with the result averaged over the last 5
        iterates of each stage (``average_last``; removes the single-frame
        jumps of a limb the stochastic samples cause).
    torso_iterations, limb_iterations : int
        Iteration caps of the two stages.
    torso_parts : tuple of str
        Parts sampled in the torso stage (default: the torso; the torso and the
        head were measured and not adopted, docs/tracker.md).
    lead_iterations : int
        Cap of a stage over all 24 DOF and every part before the torso stage,
        from the prediction, with the third stage's step sizes (0: none).
        Without it the torso stage alone settled, on 4-camera hulls of a walk,
        into a torso lagging 15-28 cm and pitched 25-45 degrees forward that the
        whole-body cost rules out (docs/tracker.md). Not after a lost frame.
    final_iterations : int
        Cap of an optional third stage over all 24 DOF and every part (0: none).
    final_revert_ratio : float or None
        The third stage's result is dropped for the limb stage's when it costs more
        than this times as much on the frame's check sample (the same vertices the
        lost check uses, so no extra draw): with both arms raised the stage has leant
        the torso 0.4 rad in one frame and lost it (the built-in ``arm_raise``,
        docs/tracker.md, "Session 13"). None: always kept.
    final_torso_scale : float or None
        Step-size factor of the torso's 6 parameters in the third stage (SMD).
        The gradient is a sum over the samples, and the whole-body sample
        moves the torso through ~5 times more of them than its own stage, so
        the shared step sizes overshoot (limbs thrown off, frames lost; 1
        keeps them). None scales by the torso quota over the whole-body quota
        (0.18: the torso stage's steps); the default 0.5 lies between
        (measured best on ``turn``, docs/tracker.md).
    inside_weight : float
        Gradient weight of samples inside the hull surface (1: symmetric; see
        :class:`workers.tracker.objective.Objective`).
    surface_offset : float
        The fitted model surface is offset this many voxel edges outwards
        along its normals (:func:`workers.tracker.objective.offset_model`), to
        match what a surface voxel centre represents; 0 fits the model's own
        surface.
    prediction_damping : float
        k of the constant-velocity prediction (0: none, 1: full velocity).
    leg_prediction_damping : float or None
        k for the legs' parameters (hips and knees); None: ``prediction_damping``.
        A swinging leg moves fast (0.1 rad of hip and 0.3 rad of knee per frame in
        ``walk_circle``) and a damped prediction leaves it behind, while more
        velocity on the torso and arms overshoots in ``turn`` (docs/tracker.md).
    spin_prediction_damping : float or None
        k for a torso rotation component in a spin (``spin_frames`` frame-to-frame
        changes in a row all beyond ``spin_rate`` the same way); None: no spin rule.
        Half the velocity left a dancer's 16-degree-per-frame spin 114 degrees behind
        within 20 frames; the threshold keeps swings, sways and slow turns at
        ``prediction_damping``, where more velocity overshoots. 1 (a spin at constant
        angular velocity) measured as good as 0.9 or better (docs/tracker.md,
        "Session 12").
    spin_rate : float
        Radians per frame a torso rotation component (of its step in the world's axes,
        :func:`rotation_step`) must change by, every frame of the run, to count as a
        spin.
    spin_frames : int
        Consecutive frame-to-frame changes that make a spin.
    max_distance : float
        Samples farther from every voxel are unmatched, metres.
    lost_cost : float
        Mean distance (metres) above which a frame is lost.
    lost_coverage : float
        Matched fraction below which a frame is lost.
    check_quota : int
        Samples per part of the lost-track check.
    recovery_headings : int
        After a lost frame the wider search runs from the last good pose turned about the
        vertical through its pelvis to this many headings evenly spaced (the whole body
        turned; 1: the last pose alone), and the fit whose check cost is lowest goes on
        (:meth:`Tracker.recover`). A subject that turns fast while the track is lost
        (CMU 05_06's cartwheel: 8 degrees per frame while upside down) came back facing
        the wrong way, half a turn off, and stayed so for 20 frames (docs/tracker.md,
        "Session 12").
    smoothing_width : int
        Odd width of the output's moving average (1: off).
    smoothing_kernel : str
        The average's weights by offset from the frame smoothed
        (:func:`smoothing_weights`): "mean" (equal, the paper's "simple 5-wide
        averaging filter"; the default) or "binomial" (1 4 6 4 1 at width 5). On the
        true trajectories of the benchmark's takes the plain mean moves the joints
        by 2-4 mm (up to 59), the binomial weights by half that; on tracked ones
        the binomial weights gave lower means (8 cameras: 0.3-0.6 mm) and maxima
        higher or lower (docs/tracker.md, "Session 19").
    limb_retry : bool
        Per-limb failure check and re-search (:func:`limb_alternatives`): after
        the stages, every arm and leg whose cost on a fixed check sample exceeds
        ``retry_ratio`` times its recent level (and ``retry_min_cost``) is refitted
        from a few alternative starts, and the one with the lowest check cost kept.
    retry_ratio : float
        Trigger: the limb's check cost over its running level.
    retry_min_cost : float
        Trigger: the limb's check cost must also exceed this (metres).
    retry_iterations : int
        Iterations of each alternative's limb-only refit.
    retry_quota : int
        Check samples per part of a limb (fixed sample).
    hull_proposals : bool
        Proposals from the hull (default on; :meth:`Tracker.propose_limbs`,
        :func:`unexplained_voxels`, :func:`hull_target`, :func:`two_link_ik`):
        after the stages, for a limb of ``proposal_limbs`` that triggers
        (``proposal_ratio``, ``proposal_cluster``), hull voxels farther than
        ``proposal_radius`` from every posed model surface vertex are clustered;
        the largest cluster (at least ``proposal_min_voxels``) within reach of
        the limb gives a target for the limb's extreme point, the limb is set to
        it by inverse kinematics and refitted (``retry_iterations``), and the
        refit is kept only when the limb's fixed check sample AND the count of
        unexplained voxels both drop. Against the leg lost on ``walk_circle``
        (docs/tracker.md).
    proposal_radius : float
        Metres; a voxel farther than this (or ``proposal_radius_voxels`` voxel
        edges, whichever is more) from every model surface vertex is unexplained.
    proposal_radius_voxels : float
        The radius in voxel edges at coarse voxels: a 4 cm voxel's centre lies up
        to 3.5 cm from the surface it holds, so a fixed 3 cm would call a fitting
        limb's own voxels unexplained (default 1: 3 cm up to 3 cm voxels, 4 cm
        at 4 cm).
    proposal_min_voxels : int
        Smallest unexplained cluster (voxels) that triggers a proposal.
    proposal_limbs : tuple of str
        Names (:data:`LIMBS`) of the limbs that get proposals.
    proposal_ratio : float
        Trigger: a limb gets a proposal when its check cost exceeds this times
        that of its partner (the other arm or leg) of the same frame, and
        ``proposal_min_cost``; 0 always tries (when the other tests pass). A
        ratio within the frame does not adapt to a slowly growing failure, as
        a running level does.
    proposal_min_cost : float
        Trigger: metres.
    proposal_cluster_fraction : float or None
        Second trigger (default None: off; 0.3 measured, docs/tracker.md: it
        recovered the last `walk_circle` leg loss before the initialisation's
        arm fix, and is neutral since, at ~3 ms per 4-camera frame), for the limb of a pair whose
        check cost is the higher, in tracked frames (not after a lost one):
        the largest unexplained cluster within the
        limb's reach has at least this fraction of the voxels the limb's own
        surface occupies at the frame's voxel size (:func:`limb_voxel_count`;
        a leg of the default model: 923 voxels of 2.1 cm, 295 of 4 cm), so one
        setting holds at every voxel size and subject size. The unexplained
        voxels are then found in every frame.
    proposal_min_shift : float
        Metres; a proposal whose end joint (wrist, ankle) lies closer than this
        to the fit's is not refitted (it agrees with the fit).
    proposal_start_ratio : float
        A proposal of the cluster trigger alone is refitted only when the limb's
        check cost at the inverse-kinematics start is at most this times the
        fit's (the starts whose refit was accepted scored 0.8-1.4 times the fit;
        most ghost-volume proposals 2-4 times): the refit is the dearest step.
    proposal_cost_slack, proposal_gain : float
        A refit of the ratio or cluster trigger is kept when both its limb's
        check cost and the unexplained count drop, or when the cost stays
        below ``proposal_cost_slack`` (1.25) times the fit's and the count drops
        by ``proposal_gain`` (0.1) of the limb's own voxels (on CMU and CC clips
        the true leg's refit scored 1.05-1.2 times a fit lying on other voxels
        while explaining 130-230 more voxels). A slack of 1 keeps only the first.
    proposal_contact : bool
        Third trigger (default on; :func:`limbs_in_contact`): a limb whose fit lies on
        another body part (the legs' axes closer than ``contact_leg_distance``;
        an arm's elbow, wrist or hand within ``contact_arm_margin`` of the
        torso's box) gets a proposal from the largest unexplained cluster on its
        own side of the body (legs below the hip, arms outside the torso's box),
        if that cluster holds ``contact_cluster_fraction`` of the limb's own
        voxels. The refit is kept when its check cost is at most
        ``contact_cost_slack`` (1.6) times the fit's (a limb on another part's
        voxels fits them as well as its own or better: the true leg's refit
        scored 1.3-1.5 times the fit on CMU 01_01) and the unexplained count
        drops by ``contact_gain`` (0.1) of the limb's own voxels. Not after a
        lost frame; a part of the hull proposals (off with ``hull_proposals``).
    contact_limbs : tuple of str
        The limbs (:data:`LIMBS` names) that get contact proposals.
    contact_leg_distance, contact_arm_margin : float
        Metres.
    contact_cluster_fraction, contact_cost_slack, contact_gain : float
        See ``proposal_contact``.
    contact_cooldown : int
        Frames (default 1) a limb gets no contact proposal after one was refitted
        and rejected: with 4 cameras the cluster is often ghost volume, and the
        same refit would be rejected again on the next frame (3 frames measured:
        a `walk_circle` leg was lost while it waited).
    arm_twists : tuple of float
        Twist starts (radians about the upper arm) for an arm whose elbow bends
        (:meth:`Tracker.twist_arms`; empty: off). A nearly straight arm hardly
        shows its shoulder twist in a 4-camera hull, and the fit carries a wrong
        twist into the bend.
    arm_twist_flexion : float
        Radians; the twist starts are tried when the elbow flexion of the fit
        or the prediction exceeds this.
    arm_twist_every : int
        While the elbow stays bent, the starts are tried on the frame it crosses
        ``arm_twist_flexion`` and then every this many frames.
    arm_twist_straighten : bool
        Also refit the bending arm from its elbow straightened (the fit keeps
        too much flexion while a swinging arm unbends).
    arm_swings : tuple of float
        Further starts for the same search (radians; default none): the upper arm
        swung about each of its two cross axes by each angle (the elbow moves).
    arm_swivels : tuple of float
        Further starts for the same search (radians; default none): the whole arm
        turned about the line from its shoulder to its wrist by each angle, so the
        wrist stays and the elbow moves round that line (:func:`swivel_limb`).
    arm_search_every : int
        Silhouette-screened arm search (:meth:`Tracker.search_arms`; 0: off; like the
        twist starts, only on hulls of at most ``silhouette_max_cameras`` cameras): each
        arm may be searched every this many frames (the two arms on different frames;
        default every frame, as ``arm_search_ratio`` allows).
    arm_search_targets : int
        Wrist targets per search: hull voxels within the arm's reach, spread by
        farthest-point sampling.
    arm_search_swivels : tuple of float
        Radians: each target's two-link solution turned about the shoulder-wrist line
        by each of these (:func:`swivel_limb`); targets times swivels starts are drawn.
    arm_search_refits : int
        This many starts, those with the fewest mismatching pixels, are refitted (SMD,
        ``retry_iterations``); a refit is taken by the twist starts' silhouette test
        (``silhouette_margin``) and the cost test below.
    arm_search_cost_slack : float
        A searched arm's check cost must be at most this times the fit's.
    arm_search_ratio : float, optional
        Search an arm (on its frames) only when its check cost exceeds this times its
        running level (an exponential average over the frames, weight 0.2); None:
        always. Default 1.3: searched on every frame, both arms, the search repaired
        and broke 4-camera arms alike; on the frames where an arm's cost jumps it
        repairs more than it breaks (docs/tracker.md, "Session 8").
    arm_search_cluster_fraction : float, optional
        Second trigger of the arm search (None: off): an arm whose check cost stays
        within ``arm_search_ratio`` of its level is searched anyway when the largest
        cluster of hull voxels the posed model leaves unexplained, on the arm's side
        of the body and within its reach (:func:`hull_target`), holds at least this
        fraction of the voxels the arm's own surface occupies
        (:func:`limb_voxel_count`). A forearm opening faster than the fit follows
        leaves its new position unexplained while the folded fit still lies on
        voxels (clip cc_006_10 with 8 cameras: 27-31 % of the arm's voxels at the
        failing frames, at most 23 % on the frames before). Measured at 0.26 with
        8 cameras over eight seeds: CMU 02_01 21.2 -> 20.3 mm (two lost elbows
        saved), the other upright clips within 0.15 mm, but the cartwheel CMU 05_06
        40.6 -> 81.0 mm (clusters of up to twice an arm's voxels in the arms'
        reach, most likely the legs', and the arms are searched onto them;
        docs/tracker.md, "Session 15"). Off by default; for rigs of
        ``arm_search_cluster_min_cameras`` whose subjects stay upright.
    arm_search_cluster_min_cameras : int
        The cluster trigger runs on hulls of at least this many cameras (default 6):
        a 4-camera hull's ghost volume makes such clusters on most frames, and the
        searches then cost 1.5-3 times the frame's budget (docs/tracker.md,
        "Session 15").
    arm_twist_acceptance : {"silhouette", "hull"}
        How a twisted start's refit is judged. ``"silhouette"`` (default): by the
        pixels where the drawn model and the hull's projection disagree
        (:mod:`workers.tracker.silhouette`), at a check cost of at most
        ``arm_twist_cost_slack`` times the fit's; the twist starts then run only
        when the tracker is given the cameras. ``"hull"``: by the arm's check cost
        and the count of unexplained hull voxels within its reach (both must drop).
    arm_twist_cost_slack : float
        See ``arm_twist_acceptance``.
    silhouette_max_cameras : int
        The silhouettes judge (the twist starts and the arm search run,
        ``proposal_acceptance`` applies) only on hulls of at most this many cameras
        (default 16, every rig the service is meant for; larger hulls: no twist starts
        and no search, the proposals by ``"hull"``). They answer the ghost volume of a
        4-camera hull; with 8 cameras (``silhouette_cameras`` of them drawn) they were
        off until session 11 (in session 7 they threw arms past 150 mm), and now lower
        the clips' means by 0.2-0.9 mm over eight seeds with fewer seeds over the bound
        (docs/tracker.md, "Session 11").
    heading_search_turns : tuple of float
        Radians the whole body is turned about the vertical through the pelvis, the legs
        kept where they are (the hips turned back by as much), for heading starts tried on
        every frame (hulls of at most ``silhouette_max_cameras`` cameras): the
        ``heading_search_refits`` whose whole-body silhouettes mismatch least are refitted
        (all parts) and one is taken on the silhouette margin and the arm search's cost
        test. Empty: off. With 4 cameras a fast turn can leave the torso's heading behind,
        a hip's axial rotation making up for it (docs/tracker.md, "Session 9").
    heading_search_refits : int
        How many of the heading starts are refitted.
    heading_search_hip_twist : float
        Radians: the heading starts are tried only on frames where a hip's axial rotation
        (the twist component of its axis-angle) is larger than this (the signature of a
        heading left behind); 0: on every frame.
    silhouette_margin : int
        Pixels (at the silhouette scale, summed over the cameras) by which a refit's
        mismatch must beat the fit's.
    proposal_acceptance : {"silhouette", "hull", "hull+silhouette"}
        How a hull or contact proposal's refit is judged, given the cameras:
        ``"silhouette"`` (default) by its check cost (``proposal_count_limit``'s cost
        test) and a silhouette mismatch lower by ``silhouette_margin`` than the fit's;
        ``"hull"`` by its check cost and the unexplained count (above);
        ``"hull+silhouette"`` by all three. Without cameras, ``"hull"``.
    silhouette_width : int
        Width in pixels of the largest silhouette image drawn.
    silhouette_cameras : int
        At most this many of the hull's cameras are drawn into, the most different
        directions (:func:`workers.tracker.silhouette.spread_cameras`): the cost goes
        with the cameras, and 4 already see what ghost volume hides.
    limits : JointLimits, optional
    """

    optimizer: str = "smd"
    sampling: str = "stochastic"
    rules: SamplingRules = field(default_factory=SamplingRules)
    smd: SMDSettings = field(default_factory=lambda: SMDSettings(average_last=5))
    torso_iterations: int = 15
    torso_parts: tuple[str, ...] = TORSO_PARTS
    lead_iterations: int = 20
    limb_iterations: int = 25
    final_iterations: int = 20
    final_torso_scale: float | None = 0.5
    final_revert_ratio: float | None = 1.5
    surface_offset: float = 0.5
    inside_weight: float = 1.0
    prediction_damping: float = 0.5
    leg_prediction_damping: float | None = None
    spin_prediction_damping: float | None = 1.0
    spin_rate: float = 0.05
    spin_frames: int = 3
    max_distance: float = 0.15
    lost_cost: float = 0.04
    lost_coverage: float = 0.6
    check_quota: int = 6
    recovery_headings: int = 8
    smoothing_width: int = 5
    smoothing_kernel: str = "mean"
    limb_retry: bool = False
    retry_ratio: float = 1.5
    retry_min_cost: float = 0.015
    retry_iterations: int = 10
    retry_quota: int = 12
    hull_proposals: bool = True
    proposal_radius: float = 0.03
    proposal_radius_voxels: float = 1.0
    proposal_min_voxels: int = 20
    proposal_limbs: tuple[str, ...] = ("l_leg", "r_leg")
    proposal_ratio: float = 1.25
    proposal_min_cost: float = 0.015
    proposal_min_shift: float = 0.06
    proposal_cluster_fraction: float | None = None
    proposal_start_ratio: float = 1.5
    proposal_cost_slack: float = 1.25
    proposal_gain: float = 0.1
    proposal_contact: bool = True
    contact_limbs: tuple[str, ...] = ("l_arm", "r_arm", "l_leg", "r_leg")
    contact_leg_distance: float = 0.06
    contact_arm_margin: float = 0.03
    contact_cluster_fraction: float = 0.3
    contact_cost_slack: float = 1.6
    contact_gain: float = 0.1
    contact_cooldown: int = 1
    arm_twists: tuple[float, ...] = (-1.0, -0.5, 0.5, 1.0)
    arm_twist_flexion: float = 0.3
    arm_twist_every: int = 2
    arm_twist_straighten: bool = True
    arm_swings: tuple[float, ...] = ()
    arm_swivels: tuple[float, ...] = ()
    arm_search_every: int = 1
    arm_search_targets: int = 8
    arm_search_swivels: tuple[float, ...] = (0.0, 0.5 * math.pi, math.pi, -0.5 * math.pi)
    arm_search_refits: int = 2
    arm_search_cost_slack: float = 1.0
    arm_search_ratio: float | None = 1.3
    arm_search_cluster_fraction: float | None = None
    arm_search_cluster_min_cameras: int = 6
    arm_twist_acceptance: str = "silhouette"
    arm_twist_cost_slack: float = 1.15
    silhouette_max_cameras: int = 16
    silhouette_margin: int = 20
    heading_search_turns: tuple[float, ...] = ()
    heading_search_refits: int = 2
    heading_search_hip_twist: float = 0.0
    silhouette_width: int = 320
    silhouette_cameras: int = 4
    proposal_acceptance: str = "silhouette"
    limits: JointLimits | None = None

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {', '.join(OPTIMIZERS)}, "
                             f"got {self.optimizer!r}")
        if self.sampling not in ("stochastic", "deterministic"):
            raise ValueError(f"sampling must be stochastic or deterministic, got {self.sampling!r}")
        if self.torso_iterations < 1 or self.limb_iterations < 1:
            raise ValueError("iteration caps must be at least 1")
        if self.recovery_headings < 1:
            raise ValueError(f"recovery_headings must be >= 1 (1: the last pose alone), "
                             f"got {self.recovery_headings}")
        if self.smoothing_width < 1 or self.smoothing_width % 2 == 0:
            raise ValueError(f"smoothing_width must be a positive odd number, "
                             f"got {self.smoothing_width}")
        if self.smoothing_kernel not in SMOOTHING_KERNELS:
            raise ValueError(f"smoothing_kernel must be one of {', '.join(SMOOTHING_KERNELS)}, "
                             f"got {self.smoothing_kernel!r}")
        if not 0.0 <= self.prediction_damping <= 1.0:
            raise ValueError("prediction_damping must lie in [0, 1]")
        if self.leg_prediction_damping is not None and not (
                0.0 <= self.leg_prediction_damping <= 1.0):
            raise ValueError("leg_prediction_damping must lie in [0, 1]")
        if (self.spin_prediction_damping is not None
                and not 0.0 <= self.spin_prediction_damping <= 1.0) \
                or not self.spin_rate > 0.0 or self.spin_frames < 1:
            raise ValueError(f"spin_prediction_damping must lie in [0, 1] (or be None), "
                             f"spin_rate be > 0 and spin_frames >= 1; got "
                             f"{self.spin_prediction_damping}, {self.spin_rate}, "
                             f"{self.spin_frames}")
        if self.final_iterations < 0:
            raise ValueError("final_iterations must be non-negative")
        if self.lead_iterations < 0:
            raise ValueError(f"lead_iterations must be non-negative, got {self.lead_iterations}")
        # A tuple: the deterministic sampler keys its fixed samples by the parts.
        object.__setattr__(self, "torso_parts", tuple(self.torso_parts))
        unknown_parts = set(self.torso_parts) - set(ALL_PARTS)
        if not self.torso_parts or unknown_parts:
            raise ValueError(f"torso_parts: unknown or no body parts {sorted(unknown_parts)}")
        if self.final_revert_ratio is not None and not self.final_revert_ratio >= 1.0:
            raise ValueError(f"final_revert_ratio must be at least 1 or None, "
                             f"got {self.final_revert_ratio}")
        if self.final_torso_scale is not None and not self.final_torso_scale > 0.0:
            raise ValueError(f"final_torso_scale must be positive, got {self.final_torso_scale}")
        if not (math.isfinite(self.surface_offset) and self.surface_offset >= 0.0):
            raise ValueError(f"surface_offset must be a non-negative number of voxels, "
                             f"got {self.surface_offset}")
        if not 0.0 <= self.inside_weight <= 1.0:
            raise ValueError(f"inside_weight must lie in [0, 1], got {self.inside_weight}")
        if not self.retry_ratio > 0.0 or not self.retry_min_cost >= 0.0:
            raise ValueError("retry_ratio must be positive and retry_min_cost non-negative")
        if self.retry_iterations < 1 or self.retry_quota < 1:
            raise ValueError("retry_iterations and retry_quota must be at least 1")
        if not self.proposal_radius_voxels >= 0.0:
            raise ValueError(f"proposal_radius_voxels must be non-negative, "
                             f"got {self.proposal_radius_voxels}")
        if not self.proposal_radius > 0.0 or self.proposal_min_voxels < 1:
            raise ValueError("proposal_radius must be positive and proposal_min_voxels >= 1")
        if self.proposal_cluster_fraction is not None and not (
                0.0 < self.proposal_cluster_fraction <= 10.0):
            raise ValueError(f"proposal_cluster_fraction must lie in (0, 10] (a fraction of "
                             f"the limb's own voxels), got {self.proposal_cluster_fraction}")
        if not (self.contact_leg_distance >= 0.0 and self.contact_arm_margin >= 0.0
                and self.contact_cluster_fraction > 0.0 and self.contact_cost_slack >= 1.0
                and self.contact_gain >= 0.0 and self.contact_cooldown >= 0):
            raise ValueError("contact_leg_distance, contact_arm_margin, contact_gain and "
                             "contact_cooldown must be non-negative, contact_cluster_fraction "
                             "positive and contact_cost_slack at least 1")
        if not (self.proposal_cost_slack >= 1.0 and self.proposal_gain >= 0.0):
            raise ValueError(f"proposal_cost_slack must be at least 1 and proposal_gain "
                             f"non-negative, got {self.proposal_cost_slack} and "
                             f"{self.proposal_gain}")
        if not self.proposal_start_ratio > 0.0:
            raise ValueError(f"proposal_start_ratio must be positive, "
                             f"got {self.proposal_start_ratio}")
        for name in ("arm_twists", "arm_swings", "arm_swivels", "arm_search_swivels"):
            object.__setattr__(self, name, tuple(float(t) for t in getattr(self, name)))
        if (not all(math.isfinite(t) for t in self.arm_twists + self.arm_swings
                    + self.arm_swivels) or self.arm_twist_every < 1):
            raise ValueError("arm_twists, arm_swings and arm_swivels must be finite radians "
                             "and arm_twist_every >= 1")
        if (self.arm_search_every < 0 or self.arm_search_targets < 1
                or not self.arm_search_cost_slack > 0
                or (self.arm_search_ratio is not None and not self.arm_search_ratio > 0)
                or self.arm_search_refits < 1 or not self.arm_search_swivels
                or not all(math.isfinite(t) for t in self.arm_search_swivels)):
            raise ValueError(f"arm_search_every must be >= 0 (0: off), arm_search_targets "
                             f"and arm_search_refits >= 1, arm_search_cost_slack and "
                             f"arm_search_ratio > 0, arm_search_swivels finite radians (at "
                             f"least one); got every={self.arm_search_every}, "
                             f"targets={self.arm_search_targets}, "
                             f"refits={self.arm_search_refits}, "
                             f"cost_slack={self.arm_search_cost_slack}, "
                             f"ratio={self.arm_search_ratio}, "
                             f"swivels={self.arm_search_swivels}")
        if ((self.arm_search_cluster_fraction is not None
             and not 0.0 < self.arm_search_cluster_fraction < math.inf)
                or self.arm_search_cluster_min_cameras < 0):
            raise ValueError(f"arm_search_cluster_fraction must be positive and finite (or "
                             f"None: off) and arm_search_cluster_min_cameras >= 0; got "
                             f"{self.arm_search_cluster_fraction}, "
                             f"{self.arm_search_cluster_min_cameras}")
        if self.arm_twist_acceptance not in ("silhouette", "hull"):
            raise ValueError(f"arm_twist_acceptance must be 'silhouette' or 'hull', "
                             f"got {self.arm_twist_acceptance!r}")
        if self.proposal_acceptance not in ("hull", "hull+silhouette", "silhouette"):
            raise ValueError(f"proposal_acceptance must be 'hull', 'hull+silhouette' or "
                             f"'silhouette', got {self.proposal_acceptance!r}")
        if self.heading_search_refits < 1 or not all(
                math.isfinite(t) and abs(t) <= math.pi for t in self.heading_search_turns):
            raise ValueError(f"heading_search_refits must be >= 1 and heading_search_turns "
                             f"within +-pi radians; got {self.heading_search_refits}, "
                             f"{self.heading_search_turns}")
        if (not self.arm_twist_cost_slack >= 1.0 or self.silhouette_margin < 0
                or self.silhouette_width < 1 or self.silhouette_cameras < 1
                or self.silhouette_max_cameras < 0):
            raise ValueError(f"arm_twist_cost_slack must be >= 1, silhouette_margin and "
                             f"silhouette_max_cameras >= 0, silhouette_width and "
                             f"silhouette_cameras >= 1, got {self.arm_twist_cost_slack}, "
                             f"{self.silhouette_margin}, {self.silhouette_max_cameras}, "
                             f"{self.silhouette_width}, {self.silhouette_cameras}")
        unknown = {*self.proposal_limbs, *self.contact_limbs} - {"l_arm", "r_arm", "l_leg",
                                                                 "r_leg"}
        if unknown:
            raise ValueError(f"proposal_limbs, contact_limbs: unknown limbs {sorted(unknown)}")


@dataclass(frozen=True)
class FrameResult:
    """The tracker's estimate for one frame (unsmoothed).

    Attributes
    ----------
    frame : int
    params : ndarray, shape (24,)
        The estimate (the last good state when lost).
    cost : float
        Mean distance (metres) of the check sample.
    coverage : float
    iterations : int
        Iterations of all stages.
    lost : bool
    ms : float
        Wall time of the tracking (all iterations), milliseconds.
    """

    frame: int
    params: F64
    cost: float
    coverage: float
    iterations: int
    lost: bool
    ms: float


@dataclass(frozen=True)
class Limb:
    """An arm or a leg for the per-limb failure check.

    Attributes
    ----------
    name : str
    parts : tuple of str
        Its body parts (proximal to distal).
    ball : slice
        Its shoulder or hip axis-angle parameters (3).
    hinge : int
        Its elbow or knee parameter.
    joints : tuple of str
        Root, middle and end joint (shoulder, elbow, wrist or hip, knee, ankle),
        then the extreme point of the distal part (hand tip or toe).
    """

    name: str
    parts: tuple[str, ...]
    ball: slice
    hinge: int
    joints: tuple[str, str, str, str] = ("", "", "", "")

    @property
    def free(self) -> NDArray[np.bool_]:
        """The limb's 4 parameters as a (24,) mask."""
        mask = np.zeros(sk.N_PARAMS, dtype=bool)
        mask[self.ball] = True
        mask[self.hinge] = True
        return mask


LIMBS: tuple[Limb, ...] = tuple(
    Limb(f"{side}_{kind}", tuple(f"{side}_{p}" for p in parts), ball,
         sk.PARAM_NAMES.index(f"{side}_{joints[1]}"),
         tuple(f"{side}_{j}" for j in joints))  # type: ignore[arg-type]
    for kind, parts, joints in (("arm", ("upper_arm", "forearm", "hand"),
                                 ("shoulder", "elbow", "wrist", "hand")),
                                ("leg", ("thigh", "shank", "foot"),
                                 ("hip", "knee", "ankle", "toe")))
    for side, ball in (("l", sk.L_SHOULDER if kind == "arm" else sk.L_HIP),
                       ("r", sk.R_SHOULDER if kind == "arm" else sk.R_HIP))
)


def limb_alternatives(params: Any, previous: Any, limb: Limb,
                      twist: float = 0.6) -> list[F64]:
    """Alternative starts (24,) for re-fitting one limb, the rest of ``params`` kept.

    Parameters
    ----------
    params : ndarray, shape (24,)
        The fitted pose.
    previous : ndarray, shape (24,)
        The previous frame's pose (its limb parameters are one alternative).
    limb : Limb
    twist : float
        Radians the limb is turned about its own (upper) bone, both ways.

    Returns
    -------
    list of ndarray, shape (24,)
        The limb at rest (its 4 parameters 0: hanging straight down from the
        torso); the previous frame's limb; the hinge straightened (0 rad); the
        ball joint twisted by ``+-twist`` about the upper bone (the rotation
        composed on the right with a turn about the bone's rest axis, local z,
        so the bone's direction is unchanged). Not yet projected onto the limits.
    """
    p = np.asarray(params, dtype=np.float64)
    rest = p.copy()
    rest[limb.ball] = 0.0
    rest[limb.hinge] = 0.0
    out = [rest]
    prev = p.copy()
    prev[limb.ball] = np.asarray(previous, dtype=np.float64)[limb.ball]
    prev[limb.hinge] = previous[limb.hinge]
    out.append(prev)
    straight = p.copy()
    straight[limb.hinge] = 0.0
    out.append(straight)
    rotation = sk.rotation_matrix(p[limb.ball])
    for sign in (1.0, -1.0):
        q = p.copy()
        q[limb.ball] = sk.axis_angle(rotation @ sk.rot_z(sign * twist))
        out.append(q)
    return out


def two_link_ik(model: BodyModel, params: Any, limb: Limb, target: Any) -> F64:
    """The limb's 4 parameters set so that its end joint (wrist or ankle) reaches ``target``.

    The hinge (elbow or knee) gets the flexion at which the root-to-end
    distance equals the target's (law of cosines; a target out of reach
    straightens the limb, one too close folds it as far as the bones allow);
    then the ball joint turns the whole limb by the smallest rotation about
    the root that carries the end onto the target's direction, so the bend
    plane stays as close as possible to that of ``params``. Nothing else
    changes; the result is not projected onto the joint limits.

    Parameters
    ----------
    model : BodyModel
        Its skeleton gives the bone lengths.
    params : ndarray, shape (24,)
        The pose to start from.
    limb : Limb
    target : array_like, shape (3,)
        World metres.

    Returns
    -------
    ndarray, shape (24,)
        The end joint lies exactly on ``target`` when it is within reach.
    """
    p = np.array(params, dtype=np.float64)
    goal = np.asarray(target, dtype=np.float64)
    if goal.shape != (3,) or not np.all(np.isfinite(goal)):
        raise ValueError(f"target must be a finite (3,) point in metres, got {goal!r}")
    root, middle, end = (sk.ALL_JOINTS.index(n) for n in limb.joints[:3])
    joints = model.joint_array(p)
    upper = float(np.linalg.norm(joints[middle] - joints[root]))
    lower = float(np.linalg.norm(joints[end] - joints[middle]))
    reach = float(np.linalg.norm(goal - joints[root]))
    reach = min(max(reach, abs(upper - lower)), upper + lower)
    cos_inner = (upper ** 2 + lower ** 2 - reach ** 2) / (2.0 * upper * lower)
    p[limb.hinge] = math.pi - math.acos(min(1.0, max(-1.0, cos_inner)))
    joints = model.joint_array(p)
    have = joints[end] - joints[root]
    want = goal - joints[root]
    _turn_limb(p, limb, _smallest_rotation(have, want))
    return p


def swivel_limb(model: BodyModel, params: Any, limb: Limb, angle: float) -> F64:
    """The limb turned rigidly by ``angle`` about the line from its root to its end joint.

    The end joint (wrist or ankle) stays where it is and the middle joint
    (elbow or knee) moves round that line: of the poses that put the hand
    where the hull shows it, the one with the elbow elsewhere. Only the ball
    joint's parameters change (the hinge keeps its flexion); the result is not
    projected onto the joint limits.

    Parameters
    ----------
    model : BodyModel
    params : ndarray, shape (24,)
    limb : Limb
    angle : float
        Radians, right-handed about the root-to-end direction.

    Returns
    -------
    ndarray, shape (24,)
    """
    p = np.array(params, dtype=np.float64)
    root, end = (sk.ALL_JOINTS.index(n) for n in (limb.joints[0], limb.joints[2]))
    joints = model.joint_array(p)
    axis = joints[end] - joints[root]
    length = float(np.linalg.norm(axis))
    if length < 1e-9 or not math.isfinite(angle):
        raise ValueError(f"cannot swivel {limb.name}: root and end coincide or angle "
                         f"{angle!r} is not finite")
    _turn_limb(p, limb, sk.rotation_matrix(axis / length * angle))
    return p


def _turn_limb(params: F64, limb: Limb, turn: F64) -> None:
    """Turn the limb in ``params`` (24,), in place, by a world rotation (3, 3) about its root.

    The ball rotation lives in the body frame (world = torso @ ball), so the world turn
    is carried into it through the torso's rotation.
    """
    torso = sk.rotation_matrix(params[sk.TORSO_R])
    params[limb.ball] = sk.axis_angle(torso.T @ turn @ torso
                                      @ sk.rotation_matrix(params[limb.ball]))


def turn_heading(params: Any, angle: float) -> F64:
    """``params`` (24,) with the body turned by ``angle`` radians about the vertical
    through the pelvis, the thighs keeping their world directions (the hips turned back).

    Returns a new array; the pelvis stays where it is.
    """
    p = turn_body(params, angle)
    torso = sk.rotation_matrix(np.asarray(params, dtype=np.float64)[sk.TORSO_R])
    turned = sk.rotation_matrix(p[sk.TORSO_R])
    for hip in (sk.L_HIP, sk.R_HIP):
        p[hip] = sk.axis_angle(turned.T @ torso @ sk.rotation_matrix(p[hip]))
    return p


def turn_body(params: Any, angle: float) -> F64:
    """``params`` (24,) with the whole body turned by ``angle`` radians about the
    vertical through the pelvis (the limbs follow the torso).

    Returns a new array; the pelvis stays where it is.
    """
    p = np.array(params, dtype=np.float64)
    if p.shape != (24,) or not math.isfinite(angle):
        raise ValueError(f"params must have shape (24,) and angle be finite, got {p.shape}, "
                         f"{angle}")
    if angle:
        p[sk.TORSO_R] = sk.axis_angle(sk.rot_z(angle) @ sk.rotation_matrix(p[sk.TORSO_R]))
    return p


def farthest_points(points: Any, count: int, first: Any) -> F64:
    """Up to ``count`` of ``points`` (N, 3) spread by greedy farthest-point sampling.

    Starts from the point nearest ``first`` (3,), then each time takes the point
    farthest from those taken. Deterministic; fewer when there are fewer points.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or count < 1:
        raise ValueError(f"points must have shape (N, 3) and count >= 1, got {pts.shape}, "
                         f"{count}")
    if not len(pts):
        return pts.copy()
    chosen = [int(np.argmin(np.linalg.norm(pts - np.asarray(first, dtype=np.float64),
                                           axis=1)))]
    nearest = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    while len(chosen) < min(count, len(pts)):
        k = int(np.argmax(nearest))
        if nearest[k] <= 0.0:
            break
        chosen.append(k)
        nearest = np.minimum(nearest, np.linalg.norm(pts - pts[k], axis=1))
    return pts[chosen]


def _smallest_rotation(a: F64, b: F64) -> F64:
    """The rotation (3, 3) of least angle taking direction ``a`` to direction ``b``."""
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-12 or nb < 1e-12:
        return np.eye(3)
    u, v = a / na, b / nb
    axis = np.cross(u, v)
    s, c = float(np.linalg.norm(axis)), float(np.dot(u, v))
    if s < 1e-12:
        if c > 0.0:
            return np.eye(3)
        # Opposite directions: half a turn about any perpendicular axis.
        axis = np.cross(u, np.eye(3)[int(np.argmin(np.abs(u)))])
        s = float(np.linalg.norm(axis))
    return sk.rotation_matrix(axis / s * math.atan2(s, c))


#: Largest grid (cells) of the unexplained-voxel query; beyond it the cells grow.
MAX_QUERY_CELLS = 1 << 22


def _finite_points(name: str, points: Any) -> F64:
    """``points`` as a C-contiguous float64 (N, 3) array of finite metres, or ValueError."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array of world points in metres, "
                         f"got shape {array.shape}")
    if array.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be numeric (metres), got dtype {array.dtype}")
    array = np.ascontiguousarray(array, dtype=np.float64)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite (metres)")
    return array


def _check_metres(name: str, value: Any) -> float:
    """``value`` as a positive finite number of metres, or ValueError naming it."""
    if not (isinstance(value, (int, float, np.floating, np.integer))
            and math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be a positive number of metres, got {value!r}")
    return float(value)


def unexplained_voxels(surface_points: Any, voxels: Any, radius: float) -> NDArray[np.bool_]:
    """Which voxels lie farther than ``radius`` from every posed model surface point.

    A numba grid query (:mod:`workers.tracker._proposal_kernels`): the points
    are hashed into cells of edge ``radius``, each voxel scans the 27 cells
    around its own and stops at the first point within ``radius``.

    Parameters
    ----------
    surface_points : array_like, shape (N, 3)
        A dense set of posed model surface vertices, world metres (a spacing
        well below ``radius``).
    voxels : array_like, shape (M, 3)
        Surface voxel centres, world metres.
    radius : float
        Metres (a voxel exactly ``radius`` away is explained).

    Returns
    -------
    ndarray of bool, shape (M,)
        True where no point lies within ``radius`` (every voxel when there are no points).

    Raises
    ------
    ValueError
        On arrays that are not (N, 3) / (M, 3) finite numbers, or a radius that is
        not a positive finite number of metres.
    """
    radius = _check_metres("radius", radius)
    points = _finite_points("surface_points", surface_points)
    queries = _finite_points("voxels", voxels)
    out = np.ones(len(queries), dtype=bool)
    if len(points) and len(queries):
        _proposal_kernels.unexplained_mask(points, queries, radius, MAX_QUERY_CELLS, out)
    return out


def voxel_clusters(voxels: Any, voxel_size: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """26-connected clusters of voxels on a grid of edge ``voxel_size``.

    Parameters
    ----------
    voxels : array_like, shape (M, 3)
        Voxel centres, world metres, all on one grid (their differences are
        whole multiples of ``voxel_size``, whatever the grid's origin).
    voxel_size : float
        Metres.

    Returns
    -------
    labels : ndarray of int64, shape (M,)
        Each voxel's cluster, 0 .. C - 1 (numbered by each cluster's first voxel);
        duplicated centres share their cluster.
    sizes : ndarray of int64, shape (C,)
        Voxels per cluster.

    Raises
    ------
    ValueError
        On a non-(M, 3) or non-finite array or a voxel size that is not a positive
        number of metres.
    """
    voxel_size = _check_metres("voxel_size", voxel_size)
    v = _finite_points("voxels", voxels)
    if not len(v):
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    cells = np.rint((v - v.min(axis=0)) / voxel_size).astype(np.int64)
    extent = cells.max(axis=0) + 1
    if float(np.prod(extent.astype(np.float64))) > 1 << 27:
        raise ValueError(f"voxels span {extent.tolist()} cells of {voxel_size} m: "
                         "not one body's hull (or the voxel size is wrong)")
    labels = np.empty(len(v), dtype=np.int64)
    n = _proposal_kernels.label_cells(cells, labels)
    return labels, np.bincount(labels, minlength=n).astype(np.int64)


#: The mesh drawn into the silhouettes (the initialisation's coarse fitting mesh: 3.5k
#: vertices, 7k faces; its facets deviate from the full mesh's tubes by ~1 mm).
SILHOUETTE_RESOLUTION = FIT_RESOLUTION

#: Metres added to a limb's reach for the sphere its surface stays in (the silhouette
#: window): the girth about the root joint (a shoulder's deltoid, a buttock) and the
#: half voxel of the fitted surface's offset.
LIMB_SPHERE_MARGIN = 0.2


def limb_reach(joints: F64, limb: Limb, end_extent: float, voxel_size: float
               ) -> tuple[F64, float]:
    """A limb's root joint (3,) and how far from it (metres) its extreme point can lie.

    ``joints`` (20, 3) world metres (:data:`service.skeleton.ALL_JOINTS`); the reach is
    the two segments, ``end_extent`` beyond the end joint (:func:`end_extent`) and a voxel.
    """
    root, middle, end = (joints[sk.ALL_JOINTS.index(n)] for n in limb.joints[:3])
    reach = float(np.linalg.norm(middle - root) + np.linalg.norm(end - middle) + end_extent
                  + voxel_size)
    return root, reach


def segment_distance(segments_a: Any, segments_b: Any) -> float:
    """Smallest distance (metres) between any segment of one set and any of the other.

    Parameters
    ----------
    segments_a, segments_b : array_like, shape (K, 2, 3) and (L, 2, 3)
        Segments by their two end points, world metres; K, L >= 1.

    Returns
    -------
    float
        ``min |p - q|`` over the points ``p`` of the first set's segments and
        ``q`` of the second's (a segment whose ends coincide is a point).
    """
    a = np.ascontiguousarray(segments_a, dtype=np.float64)
    b = np.ascontiguousarray(segments_b, dtype=np.float64)
    for name, x in (("segments_a", a), ("segments_b", b)):
        if x.ndim != 3 or x.shape[1:] != (2, 3) or len(x) == 0:
            raise ValueError(f"{name} must have shape (K, 2, 3) with K >= 1, got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name} must be finite")
    return float(_proposal_kernels.min_segment_distance(a, b))


def limbs_in_contact(joints: Any, params: Any, torso_box: tuple[Any, Any],
                     leg_distance: float, arm_margin: float) -> tuple[str, ...]:
    """Limbs (:data:`LIMBS` names) whose fit lies on another body part.

    A one-way objective (model to hull) is as content with a limb on another
    part's voxels as on its own; the true limb's voxels are then left
    unexplained. Legs: the two legs' bone axes (hip-knee, knee-ankle) come
    closer than ``leg_distance`` (the true axes kept 7.2 cm apart or more in
    every take measured, the thighs' and calves' surfaces touching at 10-18 cm).
    Arms: the elbow, wrist or hand tip lies within ``arm_margin`` of the torso's
    box (body frame from the pelvis, the box of the model's torso at rest).

    Parameters
    ----------
    joints : array_like, shape (20, 3)
        Posed joints (:data:`service.skeleton.ALL_JOINTS`), world metres.
    params : array_like, shape (24,)
        The pose (its torso rotation gives the body frame).
    torso_box : (ndarray, ndarray), each shape (3,)
        Lower and upper corner of the torso's box, body frame (x right, y
        forward, z up; metres from the pelvis).
    leg_distance, arm_margin : float
        Metres.

    Returns
    -------
    tuple of str
        In :data:`LIMBS` order.
    """
    j = np.asarray(joints, dtype=np.float64)
    p = np.asarray(params, dtype=np.float64)
    if j.shape != (len(sk.ALL_JOINTS), 3) or p.shape != (sk.N_PARAMS,):
        raise ValueError(f"joints must be ({len(sk.ALL_JOINTS)}, 3) and params "
                         f"({sk.N_PARAMS},), got {j.shape} and {p.shape}")

    def at(name: str) -> F64:
        return j[sk.ALL_JOINTS.index(name)]

    legs = [j[[[sk.ALL_JOINTS.index(f"{side}_{a}"), sk.ALL_JOINTS.index(f"{side}_{b}")]
               for a, b in (("hip", "knee"), ("knee", "ankle"))]] for side in "lr"]
    legs_close = segment_distance(legs[0], legs[1]) < leg_distance
    rotation = sk.rotation_matrix(p[sk.TORSO_R])
    lo, hi = (np.asarray(c, dtype=np.float64) for c in torso_box)
    out = []
    for limb in LIMBS:
        if limb.name.endswith("leg"):
            if legs_close:
                out.append(limb.name)
            continue
        local = (j[[sk.ALL_JOINTS.index(n) for n in limb.joints[1:]]] - at("pelvis")) @ rotation
        if np.any(np.all((local >= lo - arm_margin) & (local <= hi + arm_margin), axis=1)):
            out.append(limb.name)
    return tuple(out)


def proposal_count_limit(cost_before: float, cost_after: float, count_before: int,
                         own_voxels: int, slack: float, gain: float,
                         strict: bool = True) -> float | None:
    """The unexplained-voxel count a proposal's refit must stay below to replace the fit.

    A one-way cost (model to hull) cannot tell a limb on its own voxels from one on
    another part's, so the count of hull voxels left unexplained decides with it:
    the refit is kept when its cost and the count both drop (``strict``: the ratio
    and cluster triggers), or when its cost stays below ``slack`` times the fit's
    and the count drops by ``gain`` of the limb's own voxels.

    Parameters
    ----------
    cost_before, cost_after : float
        The limb's check cost (mean distance, metres) at the fit and at the refit.
    count_before : int
        Unexplained voxels at the fit.
    own_voxels : int
        The limb's own voxel count (:func:`limb_voxel_count`).
    slack, gain : float
        See ``TrackerSettings.proposal_cost_slack`` / ``contact_cost_slack`` and
        ``proposal_gain`` / ``contact_gain``.
    strict : bool
        Whether a refit that lowers the cost needs only a lower count.

    Returns
    -------
    float or None
        The count to stay below; None when the refit's cost rules it out (the
        count need not be computed).
    """
    if not cost_after < slack * cost_before:
        return None
    if strict and cost_after < cost_before:
        return float(count_before)
    return count_before - gain * own_voxels


def hull_target(joints: Any, voxels: Any, voxel_size: float, unexplained: Any, limb: Limb,
                min_voxels: int, end_extent: float,
                down: Any = None) -> tuple[F64 | None, int]:
    """The limb's extreme point (hand tip or foot) as the unexplained hull voxels near it show it.

    The unexplained voxels within the limb's reach of its root (the straight
    limb's length plus ``end_extent`` and a voxel) are clustered by grid
    connectivity (26 neighbours); the largest cluster's voxel farthest from the
    root is returned (:func:`reach_with_extreme` sets the limb to it). With
    ``down``, only voxels below the root along it count (a leg: its reach
    otherwise takes in the torso and arms, and their ghost volumes).

    Parameters
    ----------
    joints : array_like, shape (20, 3)
        The fitted joints (:data:`service.skeleton.ALL_JOINTS`), world metres.
    voxels : array_like, shape (M, 3)
        Surface voxel centres, world metres (on a grid of edge ``voxel_size``).
    voxel_size : float
        Metres.
    unexplained : array_like of bool, shape (M,)
        From :func:`unexplained_voxels`.
    limb : Limb
    min_voxels : int
        Smallest cluster that counts.
    end_extent : float
        Metres from the end joint to the limb's extreme point, the limb straight
        (:func:`end_extent`).
    down : array_like, shape (3,), optional
        Unit vector (world) of the body's down direction.

    Returns
    -------
    point : ndarray, shape (3,), or None
        World metres; None when no cluster of ``min_voxels`` lies within reach.
    size : int
        Voxels of the cluster used (0 when none).
    """
    j = np.asarray(joints, dtype=np.float64)
    v = np.asarray(voxels, dtype=np.float64)
    root, reach = limb_reach(j, limb, end_extent, voxel_size)
    mask = np.asarray(unexplained, dtype=bool)
    near = np.flatnonzero(mask)
    near = near[np.linalg.norm(v[near] - root, axis=1) <= reach]
    if down is not None:
        near = near[(v[near] - root) @ np.asarray(down, dtype=np.float64) > 0.0]
    if len(near) < min_voxels:
        return None, 0
    labels, sizes = voxel_clusters(v[near], voxel_size)
    best = int(np.argmax(sizes))
    if sizes[best] < min_voxels:
        return None, 0
    members = v[near[labels == best]]
    offsets = members - root
    return members[int(np.argmax(np.einsum("ij,ij->i", offsets, offsets)))], int(sizes[best])


def reach_with_extreme(model: BodyModel, params: Any, limb: Limb, point: Any,
                       rounds: int = 3, extent: float | None = None) -> F64:
    """The limb set by :func:`two_link_ik` so that its extreme surface point lies on ``point``.

    The extreme point (the distal part's surface vertex farthest from the
    limb's root: finger tips, toes or heel) is not the end joint, so the end
    joint's target is ``point`` minus the extreme vertex's offset from the end
    joint, re-measured at each round's solution (the offset turns with the limb).

    Parameters
    ----------
    model : BodyModel
    params : ndarray, shape (24,)
    limb : Limb
    point : array_like, shape (3,)
        World metres.
    rounds : int
        Fixed-point rounds (the first starts from the offset straight along
        the root-to-point line).
    extent : float, optional
        :func:`end_extent` of the limb, metres (computed when omitted).

    Returns
    -------
    ndarray, shape (24,)
    """
    goal = np.asarray(point, dtype=np.float64)
    root_i, end_i = sk.ALL_JOINTS.index(limb.joints[0]), sk.ALL_JOINTS.index(limb.joints[2])
    ids = model.vertices_of_part(limb.parts[-1])
    root = model.joint_array(params)[root_i]
    line = goal - root
    distance = float(np.linalg.norm(line))
    if extent is None:
        extent = end_extent(model, limb)
    p = two_link_ik(model, params, limb,
                    root + line * max(distance - extent, 0.0) / max(distance, 1e-12))
    for _ in range(rounds):
        joints = model.joint_array(p)
        points = model.skin(p, ids)
        offsets = points - joints[root_i]
        far = points[int(np.argmax(np.einsum("ij,ij->i", offsets, offsets)))]
        p = two_link_ik(model, p, limb, goal - (far - joints[end_i]))
    return p


def _partner(name: str) -> str:
    """The other arm or leg of a :data:`LIMBS` name."""
    return ("r" if name[0] == "l" else "l") + name[1:]


def end_extent(model: BodyModel, limb: Limb) -> float:
    """Metres by which the straight limb's surface reaches beyond its end joint (wrist, ankle).

    Measured at the rest pose (every limb straight) as the largest distance of
    the distal part's surface from the limb's root, minus the end joint's.
    """
    rest = sk.rest_params()
    joints = model.joint_array(rest)
    root = joints[sk.ALL_JOINTS.index(limb.joints[0])]
    end = joints[sk.ALL_JOINTS.index(limb.joints[2])]
    ids = model.vertices_of_part(limb.parts[-1])
    points = model.skin(rest, ids)
    return float(np.max(np.linalg.norm(points - root, axis=1)) - np.linalg.norm(end - root))


def limb_voxel_count(model: BodyModel, limb: Limb, voxel_size: float) -> int:
    """Voxels of edge ``voxel_size`` that the limb's own surface occupies, at rest.

    The scale of the cluster trigger (``TrackerSettings.proposal_cluster``):
    a surface's voxel count goes with its area over the voxel's face (four
    times as many voxels at half the edge), and with the subject's size.

    Parameters
    ----------
    model : BodyModel
    limb : Limb
    voxel_size : float
        Metres.

    Returns
    -------
    int
        Distinct voxels (on a grid from the origin) holding a surface vertex of
        the limb's parts at the rest pose (vertices ~1 cm apart: exact for voxels
        of ~2 cm and more).
    """
    voxel_size = _check_metres("voxel_size", voxel_size)
    ids = np.concatenate([model.vertices_of_part(part) for part in limb.parts])
    ids = ids[model.surface_mask[ids]]
    cells = np.floor(model.skin(sk.rest_params(), ids) / voxel_size).astype(np.int64)
    return len(np.unique(cells, axis=0))


#: The legs' parameters (hips and knees) as a (24,) mask.
LEG_PARAMS = np.zeros(sk.N_PARAMS, dtype=bool)
LEG_PARAMS[sk.L_HIP] = LEG_PARAMS[sk.R_HIP] = True
LEG_PARAMS[[sk.PARAM_NAMES.index("l_knee"), sk.PARAM_NAMES.index("r_knee")]] = True


#: The parameter slices that are axis-angle rotations (the torso's and the ball joints').
ROTATION_SLICES: tuple[slice, ...] = (sk.TORSO_R, sk.L_SHOULDER, sk.R_SHOULDER, sk.L_HIP,
                                      sk.R_HIP)
#: The first parameter of each of :data:`ROTATION_SLICES` (the kernels' ``starts``).
ROTATION_STARTS = np.array([part.start for part in ROTATION_SLICES], dtype=np.int64)


def _vector_pair(kernel: Callable[[F64, F64, F64], None], first: Any, second: Any,
                 names: str) -> F64:
    """``kernel(first, second, out)`` on two (3,) vectors (ValueError naming ``names``
    otherwise); returns ``out`` (3,)."""
    a = np.ascontiguousarray(first, dtype=np.float64)
    b = np.ascontiguousarray(second, dtype=np.float64)
    if a.shape != (3,) or b.shape != (3,):
        raise ValueError(f"{names} must have shape (3,), got {a.shape} and {b.shape}")
    out = np.empty(3)
    kernel(a, b, out)
    return out


def nearest_rotation_vector(rvec: Any, reference: Any) -> F64:
    """The axis-angle vector (3,) of ``rvec``'s rotation that lies closest to ``reference``.

    A rotation by ``theta`` about the unit axis ``u`` is also ``u (theta + 2 pi k)`` for
    every integer k; the tracker's parameters leave the [0, pi] ball when a limb turns
    past a half turn, so a rotation computed afresh (a log map, angle in [0, pi]) is put
    back into the chart its neighbours use.
    """
    return _vector_pair(_rotation_kernels.nearest_chart, rvec, reference, "rvec and reference")


def mean_pose(poses: Any, centre: int, weights: Any = None) -> F64:
    """The (weighted) mean (24,) of K parameter vectors, with rotations averaged as rotations.

    Translations, hinges and the neck's two angles are averaged as numbers. Each
    axis-angle rotation (:data:`ROTATION_SLICES`) is averaged about the centre pose's
    rotation ``R_c``: ``R_c exp(sum_i w_i log(R_c^T R_i))`` with the weights normalised
    (one step of the weighted Karcher mean), then expressed in the chart nearest the
    centre's vector. Why: near a half turn (an arm
    raised over the head) the fit's vectors of neighbouring frames can lie far apart
    while their rotations (and the joints) do not -- the straight arm's twist is not seen,
    and a vector leaves the [0, pi] ball -- and the numbers' mean is then a rotation none
    of the frames had (the built-in ``arm_raise`` at 640x480: a wrist 0.43-0.54 m off in
    the smoothed output, where four of the five frames averaged had been fitted 12-19 mm
    off).

    Parameters
    ----------
    poses : array_like, shape (K, 24)
        Radians and metres (DESIGN section 3.3 order).
    centre : int
        Index of the pose whose rotations anchor the average (the frame being smoothed).
    weights : array_like, shape (K,), optional
        Positive weights of the poses (normalised here); equal when omitted.

    Returns
    -------
    ndarray, shape (24,)
    """
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != sk.N_PARAMS or len(p) == 0:
        raise ValueError(f"poses must have shape (K, {sk.N_PARAMS}) with K >= 1, "
                         f"got {p.shape}")
    if not -len(p) <= centre < len(p):
        raise ValueError(f"centre {centre} is not an index of {len(p)} poses")
    if weights is None:
        w = np.ones(len(p))
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (len(p),) or not np.all(np.isfinite(w)) or not np.all(w > 0.0):
            raise ValueError(f"weights must be {len(p)} positive finite numbers (one per "
                             f"pose), got {np.asarray(weights).tolist()!r}")
    out = np.empty(sk.N_PARAMS)
    _rotation_kernels.mean_rotations(np.ascontiguousarray(p), centre % len(p), ROTATION_STARTS,
                                     np.ascontiguousarray(w), out)
    return out


def rotation_step(before: Any, after: Any) -> F64:
    """The rotation (3,) from one axis-angle vector's rotation to the next's, in the parent's
    frame: ``log(R_after R_before^T)``, radians (for the torso the world's axes, so a turn
    about the vertical is the z component whatever the chart of either vector)."""
    return _vector_pair(_rotation_kernels.rotation_step, before, after, "before and after")


def extrapolate_pose(current: Any, previous: Any, gains: Any) -> F64:
    """The pose (24,) one frame on: ``current + gains (current - previous)``, rotations on
    the rotation group.

    Each axis-angle rotation (:data:`ROTATION_SLICES`) goes on by its last step
    (:func:`rotation_step`) scaled component by component: ``exp(g * step) R_current``,
    in the chart nearest the current vector. Why: two vectors of one rotation (past a half
    turn), or of a straight arm twisted about itself, lie far apart as numbers, and their
    difference extrapolated is a rotation the limb never had.

    Parameters
    ----------
    current, previous : array_like, shape (24,)
        The last two tracked poses, radians and metres.
    gains : array_like, shape (24,)
        Velocity gains (:func:`prediction_gains`, :func:`spin_gains`).
    """
    cur, prev, g = (np.ascontiguousarray(x, dtype=np.float64)
                    for x in (current, previous, gains))
    if any(a.shape != (sk.N_PARAMS,) for a in (cur, prev, g)):
        raise ValueError(f"current, previous and gains must have shape ({sk.N_PARAMS},), "
                         f"got {cur.shape}, {prev.shape} and {g.shape}")
    out = np.empty(sk.N_PARAMS)
    _rotation_kernels.extrapolate(cur, prev, g, ROTATION_STARTS, out)
    return out


def prediction_gains(settings: TrackerSettings) -> F64:
    """Velocity gains (24,) of the prediction: ``prediction_damping``, the legs' their own."""
    gains = np.full(sk.N_PARAMS, settings.prediction_damping)
    if settings.leg_prediction_damping is not None:
        gains[LEG_PARAMS] = settings.leg_prediction_damping
    return gains


def spin_gains(recent: Any, settings: TrackerSettings) -> F64:
    """Velocity gains (24,) of the prediction from the last tracked poses.

    Parameters
    ----------
    recent : array_like, shape (K, 24)
        The last K tracked parameter vectors, oldest first (consecutive frames).
    settings : TrackerSettings

    Returns
    -------
    ndarray, shape (24,)
        :func:`prediction_gains`, with ``spin_prediction_damping`` for each torso
        rotation component whose last ``spin_frames`` steps (:func:`rotation_step`,
        world axes; needing K > ``spin_frames``) all exceed ``spin_rate`` radians in
        the same direction.
    """
    gains = prediction_gains(settings)
    poses = np.asarray(recent, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != sk.N_PARAMS:
        raise ValueError(f"recent must have shape (K, {sk.N_PARAMS}), got {poses.shape}")
    k = settings.spin_frames
    if settings.spin_prediction_damping is None or len(poses) <= k:
        return gains
    steps = np.array([rotation_step(a[sk.TORSO_R], b[sk.TORSO_R])
                      for a, b in zip(poses[-(k + 1):-1], poses[-k:], strict=True)])
    spinning = (np.all(steps > settings.spin_rate, axis=0)
                | np.all(steps < -settings.spin_rate, axis=0))
    gains[sk.TORSO_R] = np.where(spinning, settings.spin_prediction_damping,
                                 gains[sk.TORSO_R])
    return gains


def final_step_scale(settings: TrackerSettings) -> F64:
    """Step-size factors (24,) of the all-parts stage (``final_torso_scale``, see there)."""
    scale = np.ones(sk.N_PARAMS)
    factor = settings.final_torso_scale
    if factor is None:
        quotas = settings.rules.quotas
        total = sum(int(quotas.get(p, 0)) for p in ALL_PARTS)
        torso = sum(int(quotas.get(p, 0)) for p in TORSO_PARTS)
        factor = torso / total if total and torso else 1.0
    scale[TORSO_FREE] = factor
    return scale


def make_optimizer(settings: TrackerSettings) -> Optimizer:
    """The optimiser named by ``settings.optimizer``."""
    if settings.optimizer == "lm":
        return LevenbergMarquardt(limits=settings.limits)
    return SMD(settings.smd, settings.limits)


class Tracker:
    """Tracks the body model through a sequence of surface-voxel sets.

    Parameters
    ----------
    model : BodyModel
        The (initialised) subject model.
    initial_params : ndarray, shape (24,)
        The pose of the first frame (from :mod:`workers.tracker.init`).
    settings : TrackerSettings, optional
    rng : numpy.random.Generator
        Seeds every sample.
    colour : ColourModel, optional
        Colour clusters (section 4.4); None tracks on geometry only.
    """

    def __init__(self, model: BodyModel, initial_params: Any,
                 settings: TrackerSettings | None = None,
                 rng: np.random.Generator | None = None,
                 colour: ColourModel | None = None) -> None:
        if rng is None:
            raise ValueError("rng: pass a seeded numpy.random.Generator")
        self.model = model
        self.settings = s = settings or TrackerSettings()
        self.rng = rng
        self.colour = colour
        self.optimizer = make_optimizer(s)
        # Stages over every part (the third stage, the wider search after a lost frame).
        self.all_parts_optimizer: Optimizer = self.optimizer
        if s.optimizer == "smd":
            self.all_parts_optimizer = SMD(s.smd, s.limits, final_step_scale(s))
        self._fit_models: dict[float, BodyModel] = {}
        self._splits: dict[tuple[int, str], FaceSplit] = {}
        self._silhouette_models: dict[float, BodyModel] = {}
        self._frame_views: tuple[Any, float, tuple[SilhouetteView, ...]] | None = None
        # The searches' silhouettes of the frame's hull by limb and pose: the twist starts
        # often score the limb at the pose a hull proposal just scored it at.
        self._frame_silhouettes: dict[tuple[str, bytes], PartSilhouette] = {}
        self._normals: dict[int, F64] = {}
        deterministic = s.optimizer == "lm" or s.sampling == "deterministic"
        self.sampler: Sampler = (DeterministicSampler(model, s.rules) if deterministic
                                 else StochasticSampler(model, s.rules))
        check_rules = SamplingRules({p: s.check_quota for p in ALL_PARTS},
                                    s.rules.min_junction_distance)
        self._check_sampler = DeterministicSampler(model, check_rules)
        self._check_rng = np.random.default_rng(12345)
        retry_rules = SamplingRules({p: s.retry_quota for l in LIMBS for p in l.parts},
                                    s.rules.min_junction_distance)
        self._retry_sampler = DeterministicSampler(model, retry_rules)
        self._retry_rng = np.random.default_rng(54321)
        # Each limb's fixed check sample is drawn once, here, in a fixed order (the
        # draws share one generator, so a later first use would change them).
        for limb in LIMBS:
            self._retry_sampler.draw(self._retry_rng, limb.parts)
        # Running level (metres) of each limb's check cost over the good frames.
        self.limb_level: dict[str, float] = {}
        self.retries = 0
        self.proposals_tried = 0
        self.proposals_accepted = 0
        self.twists_tried = 0
        self.twists_accepted = 0
        # Consecutive frames each arm's elbow has been bent (``arm_twist_flexion``).
        self._bent_frames: dict[str, int] = {}
        self.searches_tried = 0
        #: Arm searches started by the cluster trigger (``arm_search_cluster_fraction``).
        self.cluster_searches = 0
        # Running level (metres) of each arm's check cost, the arm search's trigger.
        self._arm_level: dict[str, float] = {}
        self.searches_accepted = 0
        #: Frames a heading start was taken on (``heading_search_turns``).
        self.headings_accepted = 0
        # Frames tracked (not lost), the arm search's schedule.
        self._tracked_frames = 0
        # Size (voxels) of each proposed limb's largest unexplained cluster, last frame.
        self.last_clusters: dict[str, int] = {}
        self._surface_ids = np.flatnonzero(model.surface_mask)
        self._end_extent = {limb.name: end_extent(model, limb) for limb in LIMBS}
        self._limb_voxels: dict[tuple[str, float], int] = {}
        # Frames left before a limb may get a contact proposal again.
        self._contact_wait: dict[str, int] = {}
        #: The limbs any proposal may move (the ratio and cluster triggers' and contact's).
        self._proposed_limbs = frozenset(s.proposal_limbs) | (
            frozenset(s.contact_limbs) if s.proposal_contact else frozenset())
        rest = sk.rest_params()
        rest_pelvis = model.joint_array(rest)[sk.ALL_JOINTS.index("pelvis")]
        torso_local = model.skin(rest, model.vertices_of_part("torso")) - rest_pelvis
        # The torso's box and the hanging hands' lowest point, body frame from the pelvis.
        self._torso_box = (torso_local.min(axis=0), torso_local.max(axis=0))
        self._hand_floor = float(min(
            (model.skin(rest, model.vertices_of_part(f"{side}_hand")) - rest_pelvis)[:, 2].min()
            for side in "lr"))
        p0 = constrain(initial_params, s.limits)
        self.current: F64 = p0
        self.previous: F64 | None = None
        #: The last ``spin_frames`` + 1 tracked poses (24,), oldest first (:func:`spin_gains`).
        self.recent_poses: list[F64] = []
        self.lost_run = 0

    def predict(self) -> F64:
        """The predicted parameters (24,) of the next frame."""
        if self.previous is None or self.lost_run:
            return self.current.copy()
        gains = spin_gains(self.recent_poses, self.settings) if self.recent_poses \
            else prediction_gains(self.settings)
        return constrain(extrapolate_pose(self.current, self.previous, gains),
                         self.settings.limits)

    def reset(self, params: Any) -> None:
        """Restart from ``params`` (24,) (re-initialisation), forgetting the velocity."""
        self.current = constrain(params, self.settings.limits)
        self.previous = None
        self.recent_poses = []
        self.lost_run = 0

    def objective(self, voxels: Any, voxel_size: float,
                  voxel_colours: Any = None) -> Objective:
        """The frame's objective (with colour selection when a colour model is set)."""
        selection = None
        if self.colour is not None and voxel_colours is not None:
            selection = self.colour.selection(voxel_colours)
        model = self.fit_model(voxel_size)
        normals = None
        if self.settings.inside_weight < 1.0:
            normals = self._normals.get(id(model))
            if normals is None:
                normals = self._normals[id(model)] = local_normals(model)
        return Objective(model, voxels, voxel_size, self.settings.max_distance,
                         colour=selection, inside_weight=self.settings.inside_weight,
                         normals=normals)

    def fit_model(self, voxel_size: float) -> BodyModel:
        """The model whose surface is fitted: offset by ``surface_offset`` voxels of this size."""
        offset = self.settings.surface_offset * float(voxel_size)
        if offset == 0.0:
            return self.model
        fitted = self._fit_models.get(offset)
        if fitted is None:
            fitted = self._fit_models[offset] = offset_model(self.model, offset)
        return fitted

    def track(self, frame: int, voxels: Any, voxel_size: float,
              voxel_colours: Any = None, cameras: Sequence[Camera] | None = None
              ) -> FrameResult:
        """Fit the model to one frame's surface voxels.

        Parameters
        ----------
        frame : int
        voxels : ndarray, shape (M, 3)
            Surface voxel centres, world metres.
        voxel_size : float
            Voxel edge, metres.
        voxel_colours : ndarray of uint8, shape (M, 3), optional
            BGR colours of the voxels (used when a colour model is set).
        cameras : sequence of Camera, optional
            The cameras whose silhouettes made the hull: the arm twist starts and the
            limb proposals judge their refits by the hull's projection into them
            (``arm_twist_acceptance``, ``proposal_acceptance``), when there are at most
            ``silhouette_max_cameras``; otherwise, and without cameras, the twist starts
            are not tried and the proposals are judged by ``"hull"``.
        """
        t0 = time.perf_counter()
        s = self.settings
        voxels = np.asarray(voxels)
        if len(voxels) == 0:
            return self._lost(frame, t0, 0)
        objective = self.objective(voxels, voxel_size, voxel_colours)
        if cameras is not None and len(cameras) > s.silhouette_max_cameras:
            cameras = None      # a hull of many cameras: judged in 3-D (little ghost volume)
        start = prediction = self.predict()
        scale = 2 if self.lost_run else 1
        iterations = 0
        if self.lost_run:
            start, iterations = self.recover(objective, start)
        if s.lead_iterations and not self.lost_run:
            lead = self.all_parts_optimizer.minimise(objective, start, ALL_FREE, ALL_PARTS,
                                                     self.sampler, self.rng, s.lead_iterations)
            start = lead.params
            iterations += lead.iterations
        torso = self.optimizer.minimise(objective, start, TORSO_FREE, s.torso_parts,
                                        self.sampler, self.rng, scale * s.torso_iterations)
        limbs = self.optimizer.minimise(objective, torso.params, LIMB_FREE, LIMB_PARTS,
                                        self.sampler, self.rng, scale * s.limb_iterations)
        iterations += torso.iterations + limbs.iterations
        params = limbs.params
        check_ids = self._check_sampler.draw(self._check_rng, ALL_PARTS)
        if s.final_iterations:
            final = self.all_parts_optimizer.minimise(objective, params, ALL_FREE, ALL_PARTS,
                                                      self.sampler, self.rng,
                                                      s.final_iterations)
            iterations += final.iterations
            if s.final_revert_ratio is None or (
                    objective.evaluate(final.params, check_ids).cost
                    <= s.final_revert_ratio * objective.evaluate(params, check_ids).cost):
                params, limbs = final.params, final
        if s.limb_retry:
            params, extra = self.retry_limbs(objective, params)
            iterations += extra
        if s.hull_proposals:
            params, extra = self.propose_limbs(objective, voxels, voxel_size, params, cameras)
            iterations += extra
        if (s.arm_twists and not self.lost_run
                and (cameras is not None or s.arm_twist_acceptance == "hull")):
            params, extra = self.twist_arms(objective, voxels, voxel_size, params, prediction,
                                            cameras)
            iterations += extra
        if s.arm_search_every and not self.lost_run and cameras is not None:
            params, extra = self.search_arms(objective, voxels, voxel_size, params, cameras)
            iterations += extra
        if s.heading_search_turns and not self.lost_run and cameras is not None:
            params, extra = self.search_heading(objective, voxels, voxel_size, params, cameras)
            iterations += extra
        check = objective.evaluate(params, check_ids)
        if check.cost > s.lost_cost or check.coverage < s.lost_coverage:
            self.lost_run += 1
            ms = (time.perf_counter() - t0) * 1e3
            return FrameResult(frame, self.current.copy(), check.cost, check.coverage,
                               iterations, True, ms)
        if self.colour is not None and objective.colour is not None:
            self._update_colour(limbs, torso, voxel_colours)
        self.previous = None if self.lost_run else self.current
        # The poses of consecutive tracked frames only (a lost run breaks the sequence).
        kept = self.recent_poses[-self.settings.spin_frames:] if not self.lost_run else []
        self.recent_poses = [*kept, params]
        self.current = params
        self.lost_run = 0
        self._tracked_frames += 1
        ms = (time.perf_counter() - t0) * 1e3
        return FrameResult(frame, params.copy(), check.cost, check.coverage, iterations,
                           False, ms)

    def recover(self, objective: Objective, last: F64) -> tuple[F64, int]:
        """The wider search after a lost frame, from ``last`` (24,), the last good pose.

        Everything free at once, twice ``limb_iterations``, from the last pose and from
        it turned to ``recovery_headings`` headings in all (:func:`turn_body`); the fit
        with the lowest cost on one whole-body check sample is returned, with the
        iterations spent.
        """
        s = self.settings
        fits, iterations = [], 0
        for k in range(s.recovery_headings):
            start = constrain(turn_body(last, 2.0 * math.pi * k / s.recovery_headings),
                              s.limits)
            res = self.all_parts_optimizer.minimise(objective, start, ALL_FREE, ALL_PARTS,
                                                    self.sampler, self.rng,
                                                    2 * s.limb_iterations)
            fits.append(res.params)
            iterations += res.iterations
        if len(fits) == 1:
            # No choice to make: the check stream is left as the plain wider search leaves it.
            return fits[0], iterations
        ids = self._check_sampler.draw(self._check_rng, ALL_PARTS)
        costs = [objective.evaluate(p, ids).cost for p in fits]
        return fits[int(np.argmin(costs))], iterations

    def limb_cost(self, objective: Objective, params: Any, limb: Limb) -> float:
        """Mean distance (metres) of the limb's fixed check sample at ``params``."""
        ids = self._retry_sampler.draw(self._retry_rng, limb.parts)
        return objective.evaluate(params, ids).cost

    def retry_limbs(self, objective: Objective, params: F64) -> tuple[F64, int]:
        """The per-limb failure check and re-search (``TrackerSettings.limb_retry``).

        Parameters
        ----------
        objective : Objective
            The frame's objective.
        params : ndarray, shape (24,)
            The pose after the stages.

        Returns
        -------
        params : ndarray, shape (24,)
            The pose with every triggered limb replaced by its best alternative
            (by the limb's fixed check sample; the fitted limb is kept unless an
            alternative is strictly better).
        iterations : int
            Iterations spent on the alternatives.
        """
        s = self.settings
        iterations = 0
        for limb in LIMBS:
            cost = self.limb_cost(objective, params, limb)
            level = self.limb_level.get(limb.name)
            if level is not None and cost > max(s.retry_min_cost, s.retry_ratio * level):
                self.retries += 1
                best, best_cost = params, cost
                for start in limb_alternatives(params, self.current, limb):
                    res = self.optimizer.minimise(objective, constrain(start, s.limits),
                                                  limb.free, limb.parts, self.sampler,
                                                  self.rng, s.retry_iterations)
                    iterations += res.iterations
                    c = self.limb_cost(objective, res.params, limb)
                    if c < best_cost:
                        best, best_cost = res.params, c
                params, cost = best, best_cost
            # The level follows the limb slowly, so a failure does not become the norm.
            self.limb_level[limb.name] = cost if level is None else 0.8 * level + 0.2 * cost
        return params, iterations

    def unexplained(self, voxels: Any, voxel_size: float, params: Any) -> NDArray[np.bool_]:
        """Voxels (M,) farther than the proposal radius from the fitted surface at ``params``.

        The radius is ``proposal_radius`` or ``proposal_radius_voxels`` voxel
        edges, whichever is more. Every other surface vertex (~2 cm apart)
        stands for the surface.
        """
        s = self.settings
        radius = max(s.proposal_radius, s.proposal_radius_voxels * float(voxel_size))
        points = self.fit_model(voxel_size).skin(params, self._surface_ids[::2])
        return unexplained_voxels(points, voxels, radius)

    def _proposal_region(self, voxels: Any, voxel_size: float, params: F64,
                         limbs: frozenset[str] | set[str]) -> NDArray[np.bool_]:
        """Voxels (M,) within reach of the root of a limb of ``limbs`` (legs: below the hip too)."""
        v = np.asarray(voxels, dtype=np.float64)
        joints = self.model.joint_array(params)
        down = -sk.rotation_matrix(params[sk.TORSO_R])[:, 2]
        region = np.zeros(len(v), dtype=bool)
        for limb in LIMBS:
            if limb.name not in limbs:
                continue
            root, reach = limb_reach(joints, limb, self._end_extent[limb.name], voxel_size)
            offsets = v - root
            inside = np.einsum("ij,ij->i", offsets, offsets) <= reach * reach
            if limb.name.endswith("leg"):
                inside &= offsets @ down > 0.0
            else:
                inside &= self._arm_candidates(v, voxel_size, params)
            region |= inside
        return region

    @property
    def torso_box(self) -> tuple[F64, F64]:
        """Lower and upper corner (3,) of the model's torso at rest, body frame from the pelvis."""
        return self._torso_box

    def _contacts(self, params: F64) -> set[str]:
        """The ``contact_limbs`` whose fit lies on another part (:func:`limbs_in_contact`)."""
        s = self.settings
        return set(limbs_in_contact(self.model.joint_array(params), params, self._torso_box,
                                    s.contact_leg_distance, s.contact_arm_margin)
                   ) & set(s.contact_limbs)

    def _body_frame(self, voxels: Any, params: F64) -> F64:
        """Voxels (M, 3) in the body frame at ``params``: from the pelvis, x right, y
        forward, z up (metres)."""
        v = np.asarray(voxels, dtype=np.float64)
        rotation = sk.rotation_matrix(params[sk.TORSO_R])
        pelvis = self.model.joint_array(params)[sk.ALL_JOINTS.index("pelvis")]
        return (v - pelvis) @ rotation

    def _side_of_body(self, voxels: Any, params: F64, side: float) -> NDArray[np.bool_]:
        """Voxels (M,) on one side (+1 right, -1 left) of the body's median plane."""
        return np.asarray(self._body_frame(voxels, params)[:, 0] * side > 0.0)

    def _arm_candidates(self, voxels: Any, voxel_size: float, params: F64,
                        side: float = 0.0) -> NDArray[np.bool_]:
        """Voxels (M,) an arm proposal may use: outside the torso's box, above the legs.

        The box is the model's torso at rest in the body frame (pelvis origin)
        grown by a voxel; "above the legs" is above the lowest point a hanging
        hand reaches; with ``side`` (+1 right, -1 left) only the arm's own side
        of the body's median plane. The reach of a shoulder otherwise takes in
        the torso's, the other arm's and the thighs' ghost volumes, whose extreme
        points are no hand.
        """
        local = self._body_frame(voxels, params)
        lo, hi = self._torso_box
        grow = float(voxel_size)
        in_torso = np.all((local >= lo - grow) & (local <= hi + grow), axis=1)
        keep = ~in_torso & (local[:, 2] >= self._hand_floor - grow)
        if side:
            keep &= local[:, 0] * side > 0.0
        return keep

    def limb_voxels(self, limb: Limb, voxel_size: float) -> int:
        """:func:`limb_voxel_count` of the tracker's model, cached per voxel size."""
        key = (limb.name, float(voxel_size))
        count = self._limb_voxels.get(key)
        if count is None:
            count = self._limb_voxels[key] = limb_voxel_count(self.model, limb, voxel_size)
        return count

    def propose_limbs(self, objective: Objective, voxels: Any, voxel_size: float,
                      params: F64, cameras: Sequence[Camera] | None = None
                      ) -> tuple[F64, int]:
        """Hull-driven limb proposals (``TrackerSettings.hull_proposals``).

        Parameters
        ----------
        objective : Objective
            The frame's objective.
        voxels : ndarray, shape (M, 3)
            The frame's surface voxel centres, world metres.
        voxel_size : float
            Metres.
        params : ndarray, shape (24,)
            The pose after the stages.
        cameras : sequence of Camera, optional
            The hull's cameras, for ``proposal_acceptance`` with a silhouette test.

        Returns
        -------
        params : ndarray, shape (24,)
            The pose with every limb whose proposal was accepted replaced (its
            check cost and the count of unexplained voxels both lower, or as
            ``proposal_acceptance`` says).
        iterations : int
            Iterations spent on the refits.
        """
        s = self.settings
        judge = s.proposal_acceptance if cameras is not None else "hull"
        full_hull = voxels
        wanted = {*s.proposal_limbs, *(_partner(n) for n in s.proposal_limbs)}
        # A contact limb's cost is computed only when its proposal gets as far as a refit.
        costs = {limb.name: self.limb_cost(objective, params, limb)
                 for limb in LIMBS if limb.name in wanted}
        triggered = {name for name in s.proposal_limbs
                     if costs[name] > max(s.proposal_min_cost,
                                          s.proposal_ratio * costs[_partner(name)])}
        # After a lost frame the fit is no near miss: the big clusters are then the body's
        # own, and proposals into them passed the lost check on poses a metre off (CMU).
        cluster_fraction = None if self.lost_run else s.proposal_cluster_fraction
        waiting = {name for name, frames in self._contact_wait.items() if frames > 0}
        for name in waiting:
            self._contact_wait[name] -= 1
        contact = (self._contacts(params) - waiting
                   if s.proposal_contact and not self.lost_run else set())
        if not triggered and cluster_fraction is None and not contact:
            return params, 0
        # Only the voxels a proposed limb could reach are queried (the count compared
        # below is over the same voxels): a quarter of the hull's.
        considered = triggered | contact | (set(s.proposal_limbs) if cluster_fraction is not None
                                            else set())
        voxels = np.asarray(voxels)[self._proposal_region(voxels, voxel_size, params, considered)]
        unexplained = self.unexplained(voxels, voxel_size, params)
        count = int(np.count_nonzero(unexplained))
        iterations = 0
        if count < s.proposal_min_voxels:
            return params, 0
        joints = self.model.joint_array(params)
        for limb in LIMBS:
            if limb.name not in self._proposed_limbs:
                continue
            # A contact proposal: the limb lies on another part.
            by_contact = limb.name not in triggered and limb.name in contact
            # The cluster trigger is for the worse-fitting limb of the pair only: a lost
            # leg fits worse than its partner even when not by the ratio (1.06-1.27 at the
            # recovered `walk_circle` frames), and it halves the IK starts in ghost frames.
            if limb.name not in triggered and not by_contact and (
                    cluster_fraction is None or limb.name not in s.proposal_limbs
                    or costs[limb.name] < costs[_partner(limb.name)]):
                continue
            # On contact both legs qualify: the own side keeps the right one from taking the
            # left one's voxels (the legs swapped).
            point, size = self._limb_cluster(voxels, voxel_size, params, joints, unexplained,
                                             limb, own_side=by_contact)
            self.last_clusters[limb.name] = size
            if point is None:
                continue
            own_voxels = self.limb_voxels(limb, voxel_size)
            if by_contact:
                if size < s.contact_cluster_fraction * own_voxels:
                    continue
            elif limb.name not in triggered and (
                    cluster_fraction is None or size < cluster_fraction * own_voxels):
                continue
            end = sk.ALL_JOINTS.index(limb.joints[2])
            extent = self._end_extent[limb.name]
            # The cluster trigger fires in most 4-camera frames (ghost volume) and few of
            # its starts pass the gate: those are judged on one IK round (half the cost).
            gated = limb.name not in triggered and not by_contact
            start = constrain(reach_with_extreme(self.model, params, limb, point,
                                                 rounds=1 if gated else 3, extent=extent),
                              s.limits)
            shift = float(np.linalg.norm(self.model.joint_array(start)[end] - joints[end]))
            # A proposal that agrees with the fit is no alternative; skip its refit.
            if shift < s.proposal_min_shift:
                continue
            if gated:
                if (self.limb_cost(objective, start, limb)
                        > s.proposal_start_ratio * costs[limb.name]):
                    continue
                start = constrain(reach_with_extreme(self.model, params, limb, point,
                                                     extent=extent), s.limits)
            self.proposals_tried += 1
            res = self.optimizer.minimise(objective, start, limb.free, limb.parts,
                                          self.sampler, self.rng, s.retry_iterations)
            iterations += res.iterations
            # The limb's check cost depends on its own and the torso's parameters only,
            # so the fit's cost from the trigger still holds after another limb's change.
            if limb.name not in costs:
                costs[limb.name] = self.limb_cost(objective, params, limb)
            slack, gain = (s.contact_cost_slack, s.contact_gain) if by_contact else (
                s.proposal_cost_slack, s.proposal_gain)
            limit = proposal_count_limit(costs[limb.name],
                                         self.limb_cost(objective, res.params, limb), count,
                                         own_voxels, slack, gain, strict=not by_contact)
            accepted = False
            if limit is not None:
                after = self.unexplained(voxels, voxel_size, res.params)
                after_count = int(np.count_nonzero(after))
                # "silhouette": the cost test of the limit only, then the drawn model.
                passes = after_count < limit or judge == "silhouette"
                if passes and judge != "hull":
                    assert cameras is not None
                    drawn = self._limb_silhouette(full_hull, voxel_size, cameras, params,
                                                  limb)
                    passes = (drawn.mismatch(res.params)
                              < drawn.mismatch(params) - s.silhouette_margin)
                if passes:
                    accepted = True
                    self.proposals_accepted += 1
                    params, unexplained, count = res.params, after, after_count
                    joints = self.model.joint_array(params)
                    # The contact may have ended with this limb's move (the other leg's).
                    contact &= self._contacts(params)
            if by_contact and not accepted and s.contact_cooldown:
                self._contact_wait[limb.name] = s.contact_cooldown
        return params, iterations

    def twist_arms(self, objective: Objective, voxels: Any, voxel_size: float,
                   params: F64, prediction: F64,
                   cameras: Sequence[Camera] | None = None) -> tuple[F64, int]:
        """Refit a bending arm from its shoulder twisted (``TrackerSettings.arm_twists``).

        An arm whose elbow flexion (fit or prediction) exceeds ``arm_twist_flexion``
        is refitted from each twist about its upper arm (and, with
        ``arm_twist_straighten``, from its elbow straightened) on the frame it
        bends and every ``arm_twist_every``-th frame after.

        Parameters
        ----------
        objective : Objective
            The frame's objective.
        voxels : ndarray, shape (M, 3)
            The frame's surface voxel centres, world metres.
        voxel_size : float
            Metres.
        params : ndarray, shape (24,)
            The pose after the stages.
        prediction : ndarray, shape (24,)
            The frame's start (its elbow flexion also triggers).
        cameras : sequence of Camera, optional
            Needed by the ``"silhouette"`` acceptance (the hull's projection is drawn
            once per frame, when an arm first triggers).

        Returns
        -------
        params : ndarray, shape (24,)
            The pose with an arm replaced by the best refit that ``arm_twist_acceptance``
            accepts: "silhouette", the fewest pixels where the drawn model and the hull's
            projection disagree, at least ``silhouette_margin`` fewer than the fit's, at
            a check cost within ``arm_twist_cost_slack`` of the fit's; "hull", a lower
            check cost and a lower count of unexplained hull voxels within the arm's reach
            (both directions: a one-way cost is met by a forearm lying in the torso's
            voxels while the true forearm's stay unexplained).
        iterations : int
            Iterations spent on the refits.
        """
        s = self.settings
        iterations = 0
        by_silhouette = s.arm_twist_acceptance == "silhouette"
        if by_silhouette and cameras is None:
            raise ValueError("arm_twist_acceptance 'silhouette' needs the hull's cameras")

        for limb in LIMBS[:2]:
            flexion = max(params[limb.hinge], prediction[limb.hinge])
            if flexion < s.arm_twist_flexion:
                self._bent_frames[limb.name] = 0
                continue
            bent = self._bent_frames.get(limb.name, 0)
            self._bent_frames[limb.name] = bent + 1
            if bent % s.arm_twist_every:
                continue
            fit_cost = best_cost = self.limb_cost(objective, params, limb)
            if by_silhouette:
                assert cameras is not None
                drawn = self._limb_silhouette(voxels, voxel_size, cameras, params, limb)
                best_count = drawn.mismatch(params) - s.silhouette_margin
            else:
                v = np.asarray(voxels, dtype=np.float64)
                region = v[self._proposal_region(v, voxel_size, params, {limb.name})
                           & self._side_of_body(v, params,
                                                1.0 if limb.name[0] == "r" else -1.0)]
                best_count = int(np.count_nonzero(self.unexplained(region, voxel_size,
                                                                   params)))
            rotation = sk.rotation_matrix(params[limb.ball])
            best = params
            self.twists_tried += 1
            starts = []
            for twist in s.arm_twists:
                start = params.copy()
                # A turn about the upper arm's own axis (local z): the elbow stays put.
                start[limb.ball] = sk.axis_angle(rotation @ sk.rot_z(twist))
                starts.append(start)
            if s.arm_twist_straighten:
                start = params.copy()
                start[limb.hinge] = 0.0
                starts.append(start)
            for swing in s.arm_swings:
                for turn in (sk.rot_x, sk.rot_y):
                    # The upper arm swung about an axis across it: the elbow moves.
                    start = params.copy()
                    start[limb.ball] = sk.axis_angle(rotation @ turn(swing))
                    starts.append(start)
            for swivel in s.arm_swivels:
                starts.append(swivel_limb(self.model, params, limb, swivel))
            for start in starts:
                res = self.optimizer.minimise(objective, constrain(start, s.limits),
                                              limb.free, limb.parts, self.sampler,
                                              self.rng, s.retry_iterations)
                iterations += res.iterations
                cost = self.limb_cost(objective, res.params, limb)
                if by_silhouette:
                    if cost > s.arm_twist_cost_slack * fit_cost:
                        continue
                    count = drawn.mismatch(res.params)
                else:
                    if cost >= best_cost:
                        continue
                    count = int(np.count_nonzero(self.unexplained(region, voxel_size,
                                                                  res.params)))
                if count < best_count:
                    best, best_cost, best_count = res.params, cost, count
            if best is not params:
                self.twists_accepted += 1
                params = best
        return params, iterations

    def search_arms(self, objective: Objective, voxels: Any, voxel_size: float,
                    params: F64, cameras: Sequence[Camera]) -> tuple[F64, int]:
        """Search an arm's pose afresh, screened by the silhouettes (``arm_search_every``).

        On its frames (every ``arm_search_every``-th tracked frame, the right arm half a
        period after the left), an arm gets starts that put its wrist on each of
        ``arm_search_targets`` hull voxels within its reach (spread by farthest-point
        sampling; :func:`two_link_ik`), each turned about the shoulder-wrist line by
        each of ``arm_search_swivels`` (:func:`swivel_limb`). Every start is drawn into
        the hull's projection (about 0.1 ms each); the ``arm_search_refits`` with the
        fewest mismatching pixels are refitted and judged: a mismatch lower by
        ``silhouette_margin`` than the fit's, a check cost at most
        ``arm_search_cost_slack`` times the fit's. The per-frame fit only descends from
        the prediction: an arm that went into the wrong basin (the upper arm pointing
        the wrong way, an elbow folded while the true one opens) stays there, though
        the true pose often costs less in 3-D and in the silhouettes (docs/tracker.md,
        "Session 8").

        Parameters
        ----------
        objective, voxels, voxel_size, params
            As in :meth:`propose_limbs` (``params``: the pose after the other stages).
        cameras : sequence of Camera
            The hull's cameras.

        Returns
        -------
        params : ndarray, shape (24,)
            The pose with a searched arm replaced when a refit was accepted.
        iterations : int
            Iterations spent on the refits.
        """
        s = self.settings
        period = s.arm_search_every
        iterations = 0
        v: F64 | None = None
        cluster_fraction = (s.arm_search_cluster_fraction
                            if len(cameras) >= s.arm_search_cluster_min_cameras else None)
        searched: dict[str, float] = {}    # the arms to search, by name: the fit's cost
        quiet: list[tuple[Limb, float]] = []    # due arms whose cost stays near its level
        for k, limb in enumerate(LIMBS[:2]):
            if (self._tracked_frames + k * (period // 2)) % period:
                continue
            fit_cost = self.limb_cost(objective, params, limb)
            if s.arm_search_ratio is not None:
                level = self._arm_level.get(limb.name, fit_cost)
                # The level follows slowly, so a failure does not become the norm.
                self._arm_level[limb.name] = 0.8 * level + 0.2 * fit_cost
                if fit_cost <= s.arm_search_ratio * level:
                    quiet.append((limb, fit_cost))
                    continue
            searched[limb.name] = fit_cost
        if quiet and cluster_fraction is not None:
            # One surface query for both arms; the search of one arm changes neither the
            # other's cost nor the voxels on the other's side.
            sizes = self.arm_clusters(voxels, voxel_size, params, [limb for limb, _ in quiet])
            for limb, fit_cost in quiet:
                if sizes[limb.name] >= cluster_fraction * self.limb_voxels(limb, voxel_size):
                    self.cluster_searches += 1
                    searched[limb.name] = fit_cost
        for limb in LIMBS[:2]:
            if limb.name not in searched:
                continue
            fit_cost = searched[limb.name]
            side = 1.0 if limb.name[0] == "r" else -1.0
            if v is None:
                # Only on the frames an arm is searched: most frames stop at the trigger.
                v = np.asarray(voxels, dtype=np.float64)
            joints = self.model.joint_array(params)
            root, middle, end = (sk.ALL_JOINTS.index(n) for n in limb.joints[:3])
            reach = float(np.linalg.norm(joints[middle] - joints[root])
                          + np.linalg.norm(joints[end] - joints[middle]))
            offsets = np.linalg.norm(v - joints[root], axis=1)
            pool = v[(offsets <= reach) & (offsets >= 0.25 * reach)
                     & self._arm_candidates(v, voxel_size, params, side)]
            if not len(pool):
                continue
            targets = farthest_points(pool, s.arm_search_targets, joints[end])
            starts = []
            for target in targets:
                reached = two_link_ik(self.model, params, limb, target)
                for swivel in s.arm_search_swivels:
                    start = swivel_limb(self.model, reached, limb, swivel) if swivel else reached
                    starts.append(constrain(start, s.limits))
            self.searches_tried += 1
            # The frame's own array: the hull's projection is cached by its identity, and
            # the twist starts or proposals may have drawn it already.
            drawn = self._limb_silhouette(voxels, voxel_size, cameras, params, limb)

            def refit(start: F64, limb: Limb = limb) -> OptimiseResult:
                return self.optimizer.minimise(objective, start, limb.free, limb.parts,
                                               self.sampler, self.rng, s.retry_iterations)

            def cost_of(pose: F64, limb: Limb = limb) -> float:
                return self.limb_cost(objective, pose, limb)

            best, spent = self._refit_screened(drawn, params, starts, s.arm_search_refits,
                                               refit, cost_of,
                                               s.arm_search_cost_slack * fit_cost)
            iterations += spent
            if best is not params:
                self.searches_accepted += 1
                params = best
        return params, iterations

    def arm_clusters(self, voxels: Any, voxel_size: float, params: F64,
                     arms: Sequence[Limb]) -> dict[str, int]:
        """Voxels of the largest unexplained cluster within each arm's reach, on its side.

        Parameters
        ----------
        voxels : array_like, shape (M, 3)
            The frame's surface voxel centres, world metres.
        voxel_size : float
            Metres.
        params : ndarray, shape (24,)
            The fitted pose.
        arms : sequence of Limb
            Arms of :data:`LIMBS`.

        Returns
        -------
        dict of str to int
            By arm name: the voxels of the largest cluster (26-connected) of hull voxels
            farther than the proposal radius from the whole posed surface
            (:meth:`unexplained`), outside the torso's box on the arm's side of the body
            and within the arm's reach; 0 when none holds ``proposal_min_voxels``
            (``arm_search_cluster_fraction``).
        """
        for limb in arms:
            if not limb.name.endswith("arm"):
                raise ValueError(f"arm_clusters takes arms, got the limb {limb.name!r}")
        v = np.asarray(voxels, dtype=np.float64)
        # Only the arms' regions are queried against the surface (a third of the hull in
        # the spread pose).
        v = v[self._proposal_region(v, voxel_size, params, {limb.name for limb in arms})]
        unexplained = self.unexplained(v, voxel_size, params)
        joints = self.model.joint_array(params)
        return {limb.name: self._limb_cluster(v, voxel_size, params, joints, unexplained,
                                              limb)[1] for limb in arms}

    def _limb_cluster(self, voxels: Any, voxel_size: float, params: F64, joints: F64,
                      unexplained: NDArray[np.bool_], limb: Limb,
                      own_side: bool = False) -> tuple[F64 | None, int]:
        """:func:`hull_target` of the unexplained voxels ``limb`` could take: an arm's on
        its side, outside the torso's box (:meth:`_arm_candidates`); a leg's all of them,
        or with ``own_side`` those on its side of the body, searched down the torso."""
        side = 1.0 if limb.name[0] == "r" else -1.0
        down = None
        if limb.name.endswith("leg"):
            candidates = (unexplained & self._side_of_body(voxels, params, side) if own_side
                          else unexplained)
            down = -sk.rotation_matrix(params[sk.TORSO_R])[:, 2]
        else:
            candidates = unexplained & self._arm_candidates(voxels, voxel_size, params, side)
        return hull_target(joints, voxels, voxel_size, candidates, limb,
                           self.settings.proposal_min_voxels, self._end_extent[limb.name], down)

    def search_heading(self, objective: Objective, voxels: Any, voxel_size: float,
                       params: F64, cameras: Sequence[Camera]) -> tuple[F64, int]:
        """Try the body turned about the vertical, the legs kept (``heading_search_turns``).

        Returns the pose (a refitted start when one was taken) and the iterations spent.
        """
        s = self.settings
        if s.heading_search_hip_twist > 0.0 and max(
                abs(float(params[sk.L_HIP][2])),
                abs(float(params[sk.R_HIP][2]))) <= s.heading_search_hip_twist:
            return params, 0
        ids = self._retry_sampler.draw(self._retry_rng, ALL_PARTS)
        fit_cost = objective.evaluate(params, ids).cost
        drawn = PartSilhouette(self._views(voxels, voxel_size, cameras),
                               self.silhouette_model(voxel_size), params,
                               self._face_split(None, voxel_size))
        starts = [constrain(turn_heading(params, turn), s.limits)
                  for turn in s.heading_search_turns]
        best, iterations = self._refit_screened(
            drawn, params, starts, s.heading_search_refits,
            lambda start: self.all_parts_optimizer.minimise(
                objective, start, ALL_FREE, ALL_PARTS, self.sampler, self.rng,
                s.retry_iterations),
            lambda pose: objective.evaluate(pose, ids).cost, s.arm_search_cost_slack * fit_cost)
        if best is not params:
            self.headings_accepted += 1
        return best, iterations

    def _refit_screened(self, drawn: PartSilhouette, params: F64, starts: Sequence[F64],
                        refits: int, refit: Callable[[F64], OptimiseResult],
                        cost_of: Callable[[F64], float], cost_limit: float
                        ) -> tuple[F64, int]:
        """The ``refits`` starts whose silhouettes mismatch least, refitted; the one that
        mismatches least, by ``silhouette_margin`` under ``params``' mismatch, at a cost no
        higher than ``cost_limit``. Returns it (``params`` itself when none) and the
        iterations spent."""
        fit_count = drawn.mismatch(params)
        counts = np.array([drawn.mismatch(start) for start in starts])
        best, best_count = params, fit_count - self.settings.silhouette_margin
        iterations = 0
        for i in np.argsort(counts, kind="stable")[:refits]:
            res = refit(starts[int(i)])
            iterations += res.iterations
            if cost_of(res.params) > cost_limit:
                continue
            count = drawn.mismatch(res.params)
            if count < best_count:
                best, best_count = res.params, count
        return best, iterations

    def _views(self, voxels: Any, voxel_size: float,
               cameras: Sequence[Camera]) -> tuple[SilhouetteView, ...]:
        """The hull drawn into its cameras (once per hull, when first needed)."""
        cached = self._frame_views
        # The cache holds the hull itself, so its id cannot be another array's meanwhile.
        if cached is None or cached[0] is not voxels or cached[1] != voxel_size:
            chosen = spread_cameras(cameras, self.settings.silhouette_cameras)
            cached = self._frame_views = (voxels, voxel_size, hull_silhouettes(
                chosen, voxels, voxel_size, self.settings.silhouette_width))
            self._frame_silhouettes.clear()
        return cached[2]

    def _limb_silhouette(self, voxels: Any, voxel_size: float, cameras: Sequence[Camera],
                         params: F64, limb: Limb) -> PartSilhouette:
        """Scores of poses of ``limb`` (its own parameters changed from ``params``) against
        the hull's projection into ``cameras`` (one per limb and pose while the hull
        stays the same)."""
        views = self._views(voxels, voxel_size, cameras)
        key = (limb.name, np.asarray(params, dtype=np.float64).tobytes())
        drawn = self._frame_silhouettes.get(key)
        if drawn is None:
            drawn = self._frame_silhouettes[key] = PartSilhouette(
                views, self.silhouette_model(voxel_size), params,
                self._face_split(limb, voxel_size), self._limb_sphere(params, limb, voxel_size))
        return drawn

    def _limb_sphere(self, params: F64, limb: Limb, voxel_size: float) -> tuple[F64, float]:
        """A sphere about the limb's root holding its surface in any pose of its own
        parameters (the limb's reach and a margin for the surface's girth)."""
        root, reach = limb_reach(self.model.joint_array(params), limb,
                                 self._end_extent[limb.name], voxel_size)
        return root, reach + LIMB_SPHERE_MARGIN

    def silhouette_model(self, voxel_size: float) -> BodyModel:
        """The fitted surface as drawn into the silhouettes: the same body meshed at
        :data:`SILHOUETTE_RESOLUTION` (7k faces instead of 37k: drawing costs per face, and
        its facets are well under a silhouette pixel), offset as :meth:`fit_model`."""
        offset = self.settings.surface_offset * float(voxel_size)
        drawn = self._silhouette_models.get(offset)
        if drawn is None:
            drawn = self._silhouette_models[offset] = offset_model(
                self.model.at_resolution(SILHOUETTE_RESOLUTION), offset)
        return drawn

    def _face_split(self, limb: Limb | None, voxel_size: float) -> FaceSplit:
        """The drawn surface's faces split by the limb's moving vertices, or with every
        vertex moving for ``limb`` None (the whole body; cached per model)."""
        model = self.silhouette_model(voxel_size)
        key = (id(model), limb.name if limb is not None else "")
        split = self._splits.get(key)
        if split is None:
            moving = (np.ones(len(model.rest_vertices), dtype=bool) if limb is None
                      else vertices_moved_by(model, model.build_params, limb.free))
            split = self._splits[key] = FaceSplit.of(model, moving)
        return split

    def _update_colour(self, limbs: OptimiseResult, torso: OptimiseResult,
                       voxel_colours: Any) -> None:
        assert self.colour is not None
        for res in (torso, limbs):
            ev = res.last
            if ev is None:
                continue
            m = ev.matched
            self.colour.update(ev.vertex_ids[m], np.asarray(voxel_colours)[ev.voxel_index[m]])

    def _lost(self, frame: int, t0: float, iterations: int) -> FrameResult:
        self.lost_run += 1
        ms = (time.perf_counter() - t0) * 1e3
        return FrameResult(frame, self.current.copy(), float("inf"), 0.0, iterations, True, ms)


#: The output filter's weightings (:func:`smoothing_weights`).
SMOOTHING_KERNELS: tuple[str, ...] = ("mean", "binomial")


def smoothing_weights(width: int, kernel: str = "mean") -> F64:
    """The output filter's weights (width,) by offset from the frame smoothed.

    Parameters
    ----------
    width : int
        Odd number of frames.
    kernel : str
        "mean": all 1; "binomial": the binomial coefficients ``C(width - 1, k)``
        (1 4 6 4 1 at width 5: nearly a Gaussian of one frame's standard deviation,
        against the plain mean's 1.4 frames).

    Returns
    -------
    ndarray, shape (width,)
        Positive and not normalised (:func:`mean_pose` normalises the weights of the
        frames a window holds: at the take's ends and beside lost frames, fewer).
    """
    if width < 1 or width % 2 == 0:
        raise ValueError(f"width must be a positive odd number, got {width}")
    if kernel not in SMOOTHING_KERNELS:
        raise ValueError(f"kernel must be one of {', '.join(SMOOTHING_KERNELS)}, "
                         f"got {kernel!r}")
    if kernel == "mean":
        return np.ones(width)
    return np.array([math.comb(width - 1, k) for k in range(width)], dtype=np.float64)


class TrajectorySmoother:
    """Centred weighted moving average of the tracked parameters over ``width`` frames,
    streaming.

    :meth:`push` takes frames in order and returns those whose window is
    complete ((width - 1) / 2 frames later); :meth:`flush` returns the rest
    at the end. Lost frames are passed through unchanged and left out of
    their neighbours' averages. ``kernel``: :func:`smoothing_weights`.
    """

    def __init__(self, width: int = 5, kernel: str = "mean") -> None:
        self.weights = smoothing_weights(width, kernel)
        self.width = width
        self.half = width // 2
        self._buffer: deque[FrameResult] = deque()
        self._base = 0        # sequence position of _buffer[0]
        self._received = 0
        self._next = 0        # sequence position of the next frame to emit

    @property
    def delay(self) -> int:
        """Frames by which the output lags the input: (width - 1) / 2."""
        return self.half

    def _emit(self, position: int) -> FrameResult:
        items = list(self._buffer)
        centre = position - self._base
        r = items[centre]
        if r.lost or self.width == 1:
            return r
        first = max(0, centre - self.half)
        window = items[first:centre + self.half + 1]
        # Weights by offset from the centre: a window cut at the take's start keeps them.
        return _smoothed(window, r, self.weights[self.half - (centre - first):])

    def push(self, result: FrameResult) -> list[FrameResult]:
        """Add the next frame; returns the frames now ready (smoothed), oldest first."""
        self._buffer.append(result)
        self._received += 1
        out = []
        while self._next + self.half < self._received:
            out.append(self._emit(self._next))
            self._next += 1
        while self._base < self._next - self.half:
            self._buffer.popleft()
            self._base += 1
        return out

    def flush(self) -> list[FrameResult]:
        """The frames still held back, smoothed with their truncated windows."""
        out = []
        while self._next < self._received:
            out.append(self._emit(self._next))
            self._next += 1
        return out


def smooth_trajectory(results: list[FrameResult], width: int = 5,
                      kernel: str = "mean") -> list[FrameResult]:
    """Centred ``width``-frame weighted moving average of a whole sequence (offline).

    The same frames as :class:`TrajectorySmoother` gives streaming, all at once.
    """
    smoother = TrajectorySmoother(width, kernel)
    out = [ready for result in results for ready in smoother.push(result)]
    return out + smoother.flush()


def _smoothed(window: Sequence[FrameResult], centre: FrameResult, weights: F64
              ) -> FrameResult:
    """``centre`` with the :func:`mean_pose` of the window's tracked frames, each with
    its weight of ``weights`` (aligned with ``window``)."""
    good = [k for k, x in enumerate(window) if not x.lost]
    return replace(centre, params=mean_pose([window[k].params for k in good],
                                            next(i for i, k in enumerate(good)
                                                 if window[k] is centre),
                                            weights[good]))


def joint_array(model: BodyModel, params: Any) -> F64:
    """The 15 DESIGN joints (15, 3) of ``params`` for ``model``'s dimensions, metres."""
    allj = model.joint_array(params)
    return allj[[sk.ALL_JOINTS.index(n) for n in sk.DESIGN_JOINTS]]


__all__ = ["LIMBS", "OPTIMIZERS", "ROTATION_SLICES", "SMOOTHING_KERNELS", "FrameResult", "Limb",
           "Tracker", "TrackerSettings", "TrajectorySmoother", "end_extent", "extrapolate_pose",
           "hull_target", "joint_array", "limb_alternatives", "limb_reach", "limb_voxel_count",
           "limbs_in_contact", "make_optimizer", "mean_pose", "nearest_rotation_vector",
           "proposal_count_limit", "reach_with_extreme", "rotation_step", "segment_distance",
           "smooth_trajectory", "smoothing_weights", "two_link_ik", "unexplained_voxels",
           "voxel_clusters"]
