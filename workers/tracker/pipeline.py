"""A take to poses in one process: segment, reconstruct, texture, track (``hulltrack track``).

Per frame: every camera's image is segmented against its background model
(:class:`~workers.segmentation.CollinearitySegmenter`), the hull is updated
incrementally (:class:`~workers.reconstruction.HullReconstructor`), its
surface voxels are coloured (:class:`~workers.reconstruction.SurfaceTexturer`,
only when the colour models are on), and the tracker fits the model.

Until the subject is initialised every frame is tried for the spread-arms
pose (:mod:`workers.tracker.init`); frames before it are reported lost. When
no frame among the first ``init_frames`` shows it, :class:`NoSpreadPose` is
raised naming the frames and the last reason. After ``reinit_after``
consecutive lost frames each frame is tried for the spread-arms pose again
and the tracker restarts from it when found.

The output is smoothed by the tracker's moving average (``smoothing_width``),
so results come out ``(width - 1) / 2`` frames behind the input; the generator
flushes the rest at the end.

All of that per-frame logic is :class:`FrameTracker`, which knows nothing of takes
or sockets: :class:`TakePipeline` feeds it the hulls it reconstructs, the live
service's tracker process (:mod:`workers.tracker.process`) the hulls it receives,
so ``replay`` gives the poses of ``track``.

With ``PipelineSettings.refit_after`` > 0 the body shape is refitted once over the
initialisation frame and the frames where the elbows and knees bent most, on rigs of
``refit_min_cameras`` (6) or more: it helps the 8-camera clips but loses legs on
``walk_circle`` with 4 cameras (docs/initialisation.md, 3b; see :class:`FrameTracker`).
Sparser rigs get a narrower refit instead (``leg_refit_bend``): once a knee bent,
the split of the stature between the legs and the spine is chosen among a few
(:func:`workers.tracker.init.refit_legs`), which is what four diagonal cameras cannot
show in the spread-arms pose.
Live it runs in a child process, so that it does not hold the tracking thread's
interpreter lock for its seconds of Python.

Live, the initialisation (seconds) can run on a background thread
(``FrameTracker(..., background_init=True)``): the frames that arrive meanwhile come
out at once as lost and ``initialising`` (untracked, not dropped), and tracking starts
from the initialised pose on the newest hull once the thread is done.
"""

from __future__ import annotations

import collections
import math
import os
import pickle
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from service.calibration import Camera
from service.poses import pose_record
from service.skeleton import BodyDimensions
from service.take import Take
from workers.reconstruction import HullReconstructor, SurfaceTexturer, hull_min_views
from workers.reconstruction import VoxelGrid as ReconstructionGrid
from workers.segmentation import BackgroundModel, CollinearitySegmenter
from workers.tracker.colour import ColourModel, ColourSettings
from workers.tracker.init import (
    REFITS,
    FramesFit,
    Initialisation,
    NoSpreadPose,
    initial_pose,
    initialise,
    measure_hull,
    refine,
    standing_floor,
)
from workers.tracker.model import BodyModel
from workers.tracker.objective import Objective
from workers.tracker.tracker import FrameResult, Tracker, TrackerSettings, TrajectorySmoother

#: The hinges whose most bent frames the shape refit may use (``PipelineSettings.refit_joints``),
#: by name: their index in ``params``.
REFIT_JOINTS: dict[str, int] = {"l_elbow": 20, "r_elbow": 21, "l_knee": 22, "r_knee": 23}
#: The hinges whose most bent frames the legs' refit uses (``refit_mode`` "legs").
LEG_REFIT_JOINTS: tuple[str, ...] = ("l_knee", "r_knee")
#: After a legs' refit that kept the legs, the next waits for a knee bent this much
#: (radians) more than the deepest bend it saw: at 0.6-0.9 rad the splits' costs differ
#: by about 1 % on the CMU clips, at 1.4-1.6 rad by 5 %.
LEG_REFIT_STEP = 0.3
#: A frame whose check cost exceeds this many times the median of the last 30 tracked
#: frames' is not kept for the legs' refit (a failure can bend a knee the subject did not).
LEG_REFIT_COST_RATIO = 1.5
#: What each ``FrameTracker.refit_mode`` refits, in words (for logs and summaries).
REFIT_NAMES: dict[str, str] = {"full": "shape", "legs": "legs' split"}

#: What a second pass takes from a dense rig's full refit (:attr:`FrameTracker.learnt_body`):
#: the arms' lengths, which the arm split searched on bent elbows and the free fit then
#: moved with the shoulder joints, and the arms' girth factor. The rest of the full
#: refit's free fit is not handed on: fitted to a few bent frames it drifts where the
#: frames show little (CMU 02_01: the shanks 10 mm shorter, against the truth), and the
#: spread-arms frames tracked with it lost more than they gained (docs/tracker.md,
#: "Session 18").
SECOND_PASS_ARM_LENGTHS: tuple[str, ...] = ("upper_arm", "forearm", "hand",
                                            "shoulder_half_width", "shoulder_drop")
SECOND_PASS_ARM_GIRTHS: tuple[str, ...] = ("arm_girth",)
#: What a second pass takes from a taken legs' refit: the lengths it searches.
SECOND_PASS_LEG_LENGTHS: tuple[str, ...] = ("thigh", "shank", "spine")

#: A shape refit that changes no segment length by this fraction is not taken up (a new
#: model restarts the tracker's samplers for nothing).
REFIT_MIN_CHANGE = 0.02

#: The background initialisation's catch-up tracks every this many hulls that arrived while
#: it ran (2: like a 15 fps camera; half the work of tracking them all).
CATCH_UP_STRIDE = 2

#: Niceness the live shape refit's child process adds to itself (below the pipeline).
REFIT_NICE = 10


@dataclass(frozen=True)
class PipelineSettings:
    """Settings of the one-process pipeline.

    Attributes
    ----------
    resolution : int
        Voxels along the working volume's longest axis.
    footprint : str
        Pixels a voxel covers in the hull tables (see workers.reconstruction.lut).
    fov : {"ignore", "carve"}
        What a camera says of voxels outside its view (workers.reconstruction.hull):
        ``ignore`` (default) lets the cameras that see a voxel decide, when at least
        ``min_views`` do; ``carve`` empties every voxel some camera cannot see.
    min_views : int
        For ``fov="ignore"``: fewest cameras that must see a voxel; 0 = ``min(4, cameras)``.
    colour : bool
        Use the colour models (section 4.4).
    tracker : TrackerSettings
    colour_settings : ColourSettings
    seed : int
        Seeds every random draw (samples, k-means).
    init_frames : int
        Frames searched for the spread-arms pose before giving up.
    reinit_after : int
        Consecutive lost frames after which the spread-arms pose is looked for again.
    refine_shape : bool
        Fit limb lengths and girths on the initialisation frame
        (:func:`workers.tracker.init.fit_body`).
    refit_after : int
        Tracked frames after the initialisation from which the body shape is refitted
        once over several stored frames (:func:`workers.tracker.init.refit_body`): the
        initialisation frame and the frames where each hinge of ``refit_joints`` bent
        most, once every one of them bent at least ``refit_bend`` radians; 0 = never.
        Needs ``refine_shape``. What the spread pose cannot show, where the elbows and
        knees lie along straight limbs (and with them the hip height), a bend does.
    refit_bend : float
        Bend (radians) each hinge's stored frame must show before the refit runs.
    refit_joints : tuple of str
        The hinges whose most bent frames the refit uses: of ``l_elbow``, ``r_elbow``,
        ``l_knee``, ``r_knee``.
    refit_min_cameras : int
        The refit runs only for rigs of at least this many cameras (when the caller
        says how many: ``FrameTracker(n_cameras=...)``; :class:`TakePipeline` and the
        service do). With 4 cameras the hull's ghost volume lets a bent frame's wrong
        pose choose the lengths (docs/initialisation.md, 3b); 0 = any rig.
    leg_refit_bend : float
        On rigs below ``refit_min_cameras`` (``refit_after`` and ``refine_shape`` as
        above), and on denser ones after the full refit: once a knee bent at least this
        much (radians), the legs' share of the stature is chosen over the knees' most
        bent frames past it (and again after each choice that kept them, once a knee
        bent :data:`LEG_REFIT_STEP` more) (:func:`workers.tracker.init.refit_legs`);
        0 = never. A knee bent a radian shows where the hip joint is; the walk's 0.3-0.5
        rad, with four views, hardly.
    """

    resolution: int = 128
    # The paper's cross, not the hull default (3x3 square): the square keeps more of the
    # body inside the hull but makes it fatter, and on `turn` (4 cameras, 320x240) the
    # tracker fits the tighter hull better (32 vs 38 mm mean limb-joint error).
    footprint: str = "cross"
    # A wide volume is not seen whole by every camera: carving what one camera cannot see
    # cut the feet off the 8-camera CMU hulls (17-25 cm above the floor). With 4 views
    # min_views = 4 is the same hull as carving.
    fov: str = "ignore"
    min_views: int = 0
    colour: bool = True
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    colour_settings: ColourSettings = field(default_factory=ColourSettings)
    seed: int = 0
    init_frames: int = 60
    reinit_after: int = 5
    refine_shape: bool = True
    # On for rigs of 8 cameras (seeds 0-3: the clips' means 0.8-1.1 mm lower, every worst
    # frame under 150 mm), not for 4: walk_circle lost a leg on 2 of 4 seeds.
    refit_after: int = 30
    refit_bend: float = 0.3
    refit_joints: tuple[str, ...] = ("l_elbow", "r_elbow", "l_knee", "r_knee")
    refit_min_cameras: int = 6
    leg_refit_bend: float = 1.1

    def __post_init__(self) -> None:
        unknown = set(self.refit_joints) - set(REFIT_JOINTS)
        if unknown or not self.refit_joints:
            raise ValueError(f"refit_joints must name some of {sorted(REFIT_JOINTS)}, got "
                             f"{list(self.refit_joints)}")
        if self.refit_after < 0 or not self.refit_bend >= 0.0 or self.refit_min_cameras < 0:
            raise ValueError(f"refit_after, refit_bend and refit_min_cameras must be "
                             f"non-negative, got {self.refit_after}, {self.refit_bend} and "
                             f"{self.refit_min_cameras}")
        if not 0.0 <= self.leg_refit_bend <= math.pi:
            raise ValueError(f"leg_refit_bend must be in 0 .. pi radians, got "
                             f"{self.leg_refit_bend}")


@dataclass(frozen=True)
class TrackedFrame:
    """One frame's output.

    Attributes
    ----------
    result : FrameResult
        Smoothed parameters, cost, iterations, lost flag.
    ms : dict of str to float
        Milliseconds per stage: those given with the frame (segment, reconstruct,
        texture) and ``track``.
    t_ns : int
        When the frame's images were read (``time.time_ns()``).
    voxels : ndarray of float32, shape (M, 3)
        The hull's surface voxels, world metres (none for a dropped frame).
    colours : ndarray of uint8, shape (M, 3), optional
        Their BGR colours (when the colour models are on).
    dims : BodyDimensions, optional
        The subject's lengths when the frame came out (None before the initialisation).
    extra : dict
        Whatever the caller passed along with the frame, untouched.
    initialising : bool
        Not tracked because the background initialisation was still running (the
        result is lost; see ``FrameTracker(background_init=True)``).
    """

    result: FrameResult
    ms: dict[str, float]
    t_ns: int
    voxels: np.ndarray
    colours: np.ndarray | None = None
    dims: BodyDimensions | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    initialising: bool = False

    def record(self, fps: float, published_ns: int = 0) -> dict[str, Any]:
        """The frame's ``poses.jsonl`` line (:func:`service.poses.pose_record`).

        Parameters
        ----------
        fps : float
            Frames per second of the take (``time`` is ``frame / fps`` seconds).
        published_ns : int
            Publication time, ``time.time_ns()`` clock.
        """
        r = self.result
        return pose_record(r.frame, r.frame / fps, r.params, self.dims, t_ns=self.t_ns,
                           published_ns=published_ns, cost=r.cost, iterations=r.iterations,
                           ms=self.ms, lost=r.lost)


class FrameTracker:
    """Initialise, track, re-initialise and smooth, one hull at a time.

    Until the subject is initialised every hull is tried for the spread-arms pose; after
    ``settings.reinit_after`` consecutive lost frames each hull is tried for it again and
    the tracker restarts from it when found. Frames come out of the moving average
    ``(smoothing_width - 1) / 2`` frames late, in order; :meth:`flush` gives the rest.

    Parameters
    ----------
    settings : PipelineSettings
        Only the tracking part is used (``tracker``, ``colour_settings``, ``seed``,
        ``init_frames``, ``reinit_after``, ``refine_shape``, the ``refit_*`` fields).
    voxel_size : float
        Edge of a hull voxel, metres.
    on_no_spread : callable, optional
        Called once, with a message naming the frames and the last reason, when none of
        the first ``init_frames`` frames shows the spread-arms pose; the search goes on.
        When None, :class:`NoSpreadPose` is raised with that message instead.
    background_init : bool
        Run each initialisation attempt on a background thread (live service): a hull
        that arrives while one runs is not tracked but comes out at once, lost and
        ``initialising``; the first hull after a successful attempt is tracked from the
        initialised pose. ``init_frames`` then counts frames whose attempt failed. The
        attempts are the same computation as in the foreground (same generator, nothing
        else draws from it meanwhile), but which hulls they see depends on timing.
    on_init_thread : callable, optional
        Called first on each background initialisation thread (e.g. to lower its
        scheduling priority).
    n_cameras : int, optional
        Cameras of the rig the hulls come from; the shape refit needs at least
        ``settings.refit_min_cameras`` (None: not checked; with ``cameras``, their number).
    cameras : mapping of str to Camera, optional
        The rig's calibrated cameras, by name: on hulls of at most
        ``silhouette_max_cameras`` the tracker's arm twist starts and limb proposals
        judge their refits by the hull's projection into the cameras that made the hull
        (:mod:`workers.tracker.silhouette`); without them the twist starts are not tried
        and the proposals are judged in 3-D.
    body : BodyModel, optional
        A subject whose shape is known (e.g. learnt by a first pass over the same take,
        :func:`learn_body`): the initialisation only poses it
        (:func:`workers.tracker.init.initialise` with ``body``) and no shape refit runs.

    Notes
    -----
    The shape refit (``settings.refit_after``): while tracking, the hull and pose of the
    frame where each hinge of ``settings.refit_joints`` bent most are kept (with the
    initialisation frame's); once ``refit_after`` frames were tracked and every one of
    them bent ``refit_bend``, the lengths
    and girths are refitted over those frames (:func:`workers.tracker.init.refit_body`,
    each frame's pose refined too), the full model is rebuilt and the tracker goes on with
    it from its current pose (colour clusters kept). It runs once, on the caller's thread
    (seconds: ``TakePipeline``), or with ``background_init`` in a child process
    (:mod:`workers.tracker.refit_child`, niced by :data:`REFIT_NICE`, killed by
    :meth:`flush`) while tracking goes on with the old model, taken up by the first
    :meth:`push` after it sent its result;
    :attr:`refit`, :attr:`refit_seconds` and :attr:`refit_status` tell the outcome.
    """

    def __init__(self, settings: PipelineSettings, voxel_size: float,
                 on_no_spread: Callable[[str], None] | None = None,
                 background_init: bool = False,
                 on_init_thread: Callable[[], None] | None = None,
                 n_cameras: int | None = None,
                 cameras: Mapping[str, Camera] | None = None,
                 body: BodyModel | None = None) -> None:
        self.settings = settings
        self.body = body
        self.cameras = dict(cameras) if cameras is not None else None
        if n_cameras is None and self.cameras is not None:
            n_cameras = len(self.cameras)
        if n_cameras is not None and n_cameras < 1:
            raise ValueError(f"n_cameras must be a positive number of cameras, got {n_cameras}")
        #: Which shape refit may run: ``"full"`` (:func:`refit_body`; ``refit_after`` > 0,
        #: ``refine_shape`` and a rig of at least ``refit_min_cameras``, not checked when
        #: ``n_cameras`` is None; then, with ``leg_refit_bend`` > 0, the legs' split as
        #: on a sparser rig), ``"legs"`` (:func:`refit_legs`, on a sparser rig, with
        #: ``leg_refit_bend`` > 0) or None.
        self.refit_mode: str | None = None
        if settings.refit_after > 0 and settings.refine_shape and body is None:
            if n_cameras is None or n_cameras >= settings.refit_min_cameras:
                self.refit_mode = "full"
            elif settings.leg_refit_bend > 0.0:
                self.refit_mode = "legs"
        #: The refit the next attempt runs (a key of :data:`REFITS`): ``refit_mode``, and
        #: ``"legs"`` once the full refit is done.
        self.refit_kind: str | None = self.refit_mode
        self.voxel_size = float(voxel_size)
        self.on_no_spread = on_no_spread
        self.background_init = background_init
        self.on_init_thread = on_init_thread
        self.rng = np.random.default_rng(settings.seed)
        self.tracker: Tracker | None = None
        self.initialisation: Initialisation | None = None
        self.last_reason = ""
        #: Frames passed on untracked while a background initialisation ran.
        self.untracked_init = 0
        #: Seconds the background initialisation attempts took, in order.
        self.init_seconds: list[float] = []
        self._smoother = TrajectorySmoother(settings.tracker.smoothing_width,
                                            settings.tracker.smoothing_kernel)
        self._pending: dict[int, tuple[dict[str, float], int, np.ndarray,
                                       np.ndarray | None, dict[str, Any], bool,
                                       BodyDimensions | None]] = {}
        self._first: int | None = None
        self._reported = False
        self._attempts = 0
        self._job: threading.Thread | None = None
        self._job_result: tuple[Initialisation, Tracker] | None = None
        self._job_error: BaseException | None = None
        # Hulls received while a background attempt runs, (frame, voxels, colours, the
        # cameras that made them): once initialised, the thread tracks through them (every
        # CATCH_UP_STRIDE-th) to bring the pose up to date before handing the tracker over.
        # Guarded by _lock.
        self._backlog: list[tuple[int, np.ndarray, np.ndarray | None,
                                  list[Camera] | None]] = []
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        #: The shape refit's outcome (None until it ran), its seconds and the frame it
        #: was taken up at.
        self.refit: FramesFit | None = None
        self.refit_seconds = 0.0
        self.refit_frame: int | None = None
        #: The frames a full and a legs' refit were taken up at (None until one was;
        #: :attr:`refit_frame` is the later).
        self.full_refit_frame: int | None = None
        self.legs_refit_frame: int | None = None
        # The initialisation's model, before any refit was taken up (for learnt_body).
        self._initial_model: BodyModel | None = None
        # Stored frames, name -> (elbow bend, voxels, params); "init" has bend 0.
        self._refit_store: dict[str, tuple[float, np.ndarray, np.ndarray]] = {}
        self._tracked_since_init = 0
        #: The knee bend (radians) the next legs' refit waits for: ``leg_refit_bend``,
        #: then, after each refit that kept the legs, a deeper bend than it saw.
        self._leg_refit_needed = settings.leg_refit_bend
        #: The check costs of the latest tracked frames (the legs' refit's frame guard).
        self._recent_costs: collections.deque[float] = collections.deque(maxlen=30)
        #: How many shape refits ran (either mode).
        self.refit_attempts = 0
        #: What each finished refit came to, in order: "taken", "kept" or "failed".
        self.refit_outcomes: list[str] = []
        self._refit_state = "waiting"  # "running", "done", "failed", "abandoned"
        self._refit_job: subprocess.Popen[bytes] | None = None  # the live refit's process
        self._refit_waiter: threading.Thread | None = None  # and the thread waiting for it
        self._refit_started = 0.0
        #: Why the live shape refit failed (``refit_status`` "failed"), else None.
        self.refit_error: str | None = None
        self._refit_output: tuple[FramesFit, BodyModel] | BaseException | None = None

    @property
    def model(self) -> BodyModel | None:
        """The initialised subject model (None before initialisation)."""
        return self.initialisation.model if self.initialisation is not None else None

    @property
    def refit_enabled(self) -> bool:
        """Whether a shape refit may run (either mode)."""
        return self.refit_mode is not None

    @property
    def refit_status(self) -> str:
        """Where the shape refit stands.

        ``"off"`` (not enabled: ``refit_after`` 0, no ``refine_shape``, or a rig below
        ``refit_min_cameras`` with ``leg_refit_bend`` 0), ``"waiting"`` (for the frames;
        also after a legs' refit that kept the legs, for a deeper bend, and after a dense
        rig's full refit, for the legs' split: :attr:`refit_kind`;
        :attr:`refit_outcomes` lists what each came to), ``"running"``, ``"taken"`` (the
        tracker goes on with the refitted model since :attr:`refit_frame`), ``"kept"``
        (it ran and changed no length enough: the model is kept), ``"failed"`` (live only:
        :attr:`refit_error` says why; the model is kept) or ``"abandoned"``
        (:meth:`close` or :meth:`flush` ended it while it ran).
        """
        if not self.refit_enabled:
            return "off"
        if self._refit_state == "done":
            return self.refit_outcomes[-1]
        return self._refit_state

    def push(self, frame: int, t_ns: int, voxels: np.ndarray | None,
             colours: np.ndarray | None = None, ms: dict[str, float] | None = None,
             extra: dict[str, Any] | None = None,
             camera_names: Sequence[str] | None = None) -> list[TrackedFrame]:
        """Track one frame; returns the frames the moving average lets out (maybe none).

        Parameters
        ----------
        frame : int
            Frame index (increasing).
        t_ns : int
            When its images were read, ``time.time_ns()`` clock.
        voxels : ndarray of float32, shape (M, 3), optional
            Surface voxel centres, world metres; None for a dropped frame (reported
            lost, with the last state).
        colours : ndarray of uint8, shape (M, 3), optional
            Their BGR colours; None to track on geometry only.
        ms : dict of str to float, optional
            Milliseconds of the stages before tracking; ``track`` is added.
        extra : dict, optional
            Passed through to the frame's :class:`TrackedFrame`.
        camera_names : sequence of str, optional
            The cameras whose silhouettes made this hull (None: all of ``cameras``).

        Raises
        ------
        NoSpreadPose
            Without ``on_no_spread``, when none of the first ``init_frames`` frames
            shows the spread-arms pose.
        ValueError
            On a camera name the rig does not have.
        """
        t0 = time.perf_counter()
        active = self._active_cameras(camera_names)
        if self._first is None:
            self._first = frame
        result: FrameResult | None = None
        initialising = False
        if voxels is not None:
            if self.tracker is None and self.background_init:
                initialising = not self._collect_background(frame, voxels, colours, active)
                if initialising:
                    self._start_background(voxels, colours)
            if self.tracker is None and not self.background_init:
                result = self._try_initialise(frame, voxels, colours)
                if result is None:
                    self._check_search(frame)
            elif self.tracker is not None:
                self._collect_refit(frame)
                result = self.tracker.track(frame, voxels, self.voxel_size, colours, active)
                if result.lost and self.tracker.lost_run >= self.settings.reinit_after:
                    self._try_reinitialise(voxels)
                elif not result.lost:
                    self._observe(frame, voxels, result.params, result.cost)
        if result is None:
            # A dropped (or not yet initialised) frame keeps the last state, as lost ones do.
            params = self.tracker.current.copy() if self.tracker is not None else np.zeros(24)
            result = FrameResult(frame, params, float("inf"), 0.0, 0, True, 0.0)
        self.untracked_init += int(initialising)
        stage_ms = {**(ms or {}), "track": (time.perf_counter() - t0) * 1e3}
        kept = voxels if voxels is not None else np.empty((0, 3), np.float32)
        dims = self.model.dims if self.model is not None else None
        self._pending[frame] = (stage_ms, int(t_ns), kept, colours, dict(extra or {}),
                                initialising, dims)
        return [self._emit(r) for r in self._smoother.push(result)]

    def _active_cameras(self, names: Sequence[str] | None) -> list[Camera] | None:
        if self.cameras is None:
            return None
        if names is None:
            return list(self.cameras.values())
        unknown = [n for n in names if n not in self.cameras]
        if unknown:
            raise ValueError(f"hull made by cameras {unknown} that the rig does not have "
                             f"(it has {', '.join(self.cameras)})")
        return [self.cameras[n] for n in names]

    def flush(self) -> list[TrackedFrame]:
        """The frames the moving average still holds (end of the take or stream).

        A background initialisation still running is abandoned (its thread is a daemon and
        skips the catch-up).
        """
        self.close()
        return [self._emit(r) for r in self._smoother.flush()]

    def close(self) -> None:
        """Stop the background work: a background initialisation is abandoned, a live
        shape refit's process killed (``refit_status`` "abandoned"). Idempotent."""
        self._stopped.set()
        if self._refit_state == "running" and self._refit_job is not None:
            self._refit_job.kill()
            if self._refit_waiter is not None:
                self._refit_waiter.join(timeout=5.0)
            self._refit_job = self._refit_waiter = None
            self._refit_state = "abandoned"

    @property
    def initialising(self) -> bool:
        """A background initialisation attempt is running (or done, not yet taken up)."""
        return self._job is not None

    def wait_for_initialisation(self, timeout_s: float | None = None) -> bool:
        """Wait for a running background attempt; True when none is running any more.

        Its outcome is taken up by the next :meth:`push`.
        """
        if self._job is not None:
            self._job.join(timeout_s)
            return not self._job.is_alive()
        return True

    def _emit(self, result: FrameResult) -> TrackedFrame:
        # The dims the frame was tracked with (a shape refit may have come since).
        stage_ms, t_ns, voxels, colours, extra, initialising, dims = self._pending.pop(
            result.frame)
        return TrackedFrame(result, stage_ms, t_ns, voxels, colours, dims, extra, initialising)

    def _observe(self, frame: int, voxels: np.ndarray, params: np.ndarray,
                 cost: float) -> None:
        """Keep the frames the shape refit needs; start it when they are there."""
        s = self.settings
        if self._refit_state != "waiting" or not self.refit_enabled:
            return
        self._tracked_since_init += 1
        self._recent_costs.append(float(cost))
        joints, needed = ((s.refit_joints, s.refit_bend) if self.refit_kind == "full"
                          else (LEG_REFIT_JOINTS, self._leg_refit_needed))
        if (self.refit_kind == "legs" and len(self._recent_costs) >= 5
                and cost > LEG_REFIT_COST_RATIO * float(np.median(self._recent_costs))):
            # A badly fitted frame's knee bend may be the failure's, not the subject's.
            return
        kept: np.ndarray | None = None  # one copy when a frame is kept for several hinges
        for name in joints:
            bend = float(params[REFIT_JOINTS[name]])
            if name not in self._refit_store or bend > self._refit_store[name][0]:
                kept = np.array(voxels, copy=True) if kept is None else kept
                self._refit_store[name] = (bend, kept, params.copy())
        bends = [self._refit_store[name][0] for name in joints]
        # Every hinge must have shown its split for the full refit; one bent knee shows
        # where the hips are for both legs.
        reached = min(bends) if self.refit_kind == "full" else max(bends)
        if (self._tracked_since_init >= s.refit_after and reached >= needed
                and ("init" in self._refit_store or self.refit_kind == "legs")):
            self._start_refit()

    def _start_refit(self) -> None:
        assert self.initialisation is not None
        model = self.initialisation.model
        stored: list[tuple[np.ndarray, np.ndarray]] = []
        for name, (bend, voxels, params) in self._refit_store.items():
            # The spread-arms frame shows no hip joint (where four diagonal views see the
            # legs overlap, its ghost volume prefers the table's legs), nor does a knee
            # bent less than leg_refit_bend (at 0.4-0.7 rad the ghost prefers short legs).
            if self.refit_kind == "legs" and (name == "init"
                                              or bend < self.settings.leg_refit_bend):
                continue
            if not any(v is voxels for v, _ in stored):
                stored.append((voxels, params))
        if self.refit_kind == "legs":
            # Kept for a later attempt, should this one keep the legs.
            bend = max(self._refit_store[name][0] for name in LEG_REFIT_JOINTS)
            self._leg_refit_needed = bend + LEG_REFIT_STEP
        else:
            self._refit_store.clear()
        self._refit_state = "running"
        self.refit_attempts += 1
        poses = [p for _, p in stored]
        hulls = [v for v, _ in stored]
        self._refit_started = time.perf_counter()
        if self.background_init:
            self._start_refit_child(model, poses, hulls)
            return
        output: tuple[FramesFit, BodyModel] | BaseException
        try:
            assert self.refit_kind is not None
            fit = REFITS[self.refit_kind](model.dims, model.shape, poses, hulls,
                                          self.voxel_size, floor=self._refit_floor())
            output = (fit, model.with_shape(fit.dims, fit.shape))
        except Exception as exc:  # raised by _collect_refit, as the live path's
            output = exc
        self.refit_seconds = time.perf_counter() - self._refit_started
        self._refit_output = output

    def _refit_floor(self) -> float | None:
        """The floor the refit's hulls stand on: the initialisation hull's, if it stood."""
        assert self.initialisation is not None
        return standing_floor(self.initialisation.measurements, self.voxel_size)

    def _start_refit_child(self, model: BodyModel, poses: list[np.ndarray],
                           hulls: list[np.ndarray]) -> None:
        """The live refit in :mod:`workers.tracker.refit_child`; a thread waits for it."""
        job = pickle.dumps((model, poses, hulls, self.voxel_size, REFIT_NICE, self.refit_kind,
                            self._refit_floor()), protocol=pickle.HIGHEST_PROTOCOL)
        # The child imports this package from where the parent did, installed or not.
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join(filter(None, (root, env.get("PYTHONPATH"))))
        proc = subprocess.Popen([sys.executable, "-m", "workers.tracker.refit_child"],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        self._refit_job = proc

        def wait() -> None:
            # Blocking pipe I/O releases the interpreter lock: the tracking thread runs on.
            output: tuple[FramesFit, BodyModel] | BaseException
            try:
                reply, _ = proc.communicate(job)
                status, value = pickle.loads(reply)
                output = value if status == "ok" else RuntimeError(
                    f"the shape refit failed: {value}")
            except Exception as exc:
                output = RuntimeError(f"the shape refit's process ended (exit code "
                                      f"{proc.returncode}) without a result: {exc}")
            with self._lock:
                self.refit_seconds = time.perf_counter() - self._refit_started
                self._refit_output = output

        self._refit_waiter = threading.Thread(target=wait, name="hulltrack-refit", daemon=True)
        self._refit_waiter.start()

    def _collect_refit(self, frame: int) -> None:
        """Take up a finished shape refit: the tracker goes on with the new model."""
        if self._refit_state != "running":
            return
        with self._lock:
            output, self._refit_output = self._refit_output, None
        if output is None:
            return
        self._refit_state = "done"
        self._refit_job = self._refit_waiter = None
        if isinstance(output, BaseException):
            if not self.background_init:
                raise output
            # Live, a failed refit costs its gain, not the tracking: the model is kept.
            self._refit_state = "failed"
            self.refit_error = str(output)
            self.refit_outcomes.append("failed")
            return
        fit, model = output
        old_dims = self.initialisation.model.dims if self.initialisation is not None else None
        changes = [abs(getattr(fit.dims, name) / getattr(old_dims, name) - 1.0)
                   for name in ("spine", "upper_arm", "forearm", "hand", "thigh", "shank")
                   ] if old_dims is not None else []
        taken = fit.cost < fit.start_cost and max(changes, default=0.0) >= REFIT_MIN_CHANGE
        self.refit_outcomes.append("taken" if taken else "kept")
        if taken:
            self._take_up(fit, model, frame)
        if self.refit_kind == "legs" and not taken and self._leg_refit_needed <= math.pi:
            # A deeper bend shows the hips better: tried again when one comes.
            self._refit_state = "waiting"
        elif self.refit_kind == "full" and self.settings.leg_refit_bend > 0.0:
            # The full refit's frames are the first whose hinges all bent a little; a knee
            # bent a radian later still shows the hips better (docs/tracker.md, "Session 11").
            self.refit_kind = "legs"
            self._leg_refit_needed = self.settings.leg_refit_bend
            self._refit_store.clear()
            self._refit_state = "waiting"

    @property
    def learnt_body(self) -> BodyModel | None:
        """The body the taken refits learnt, for a second pass from the take's start.

        None when no refit was taken up (a second pass would repeat this one) and when a
        known ``body`` was given. After a legs' refit alone (sparse rigs; or a dense rig
        whose full refit was kept) the tracker's model: the legs' split it corrects holds
        the pelvis centimetres low in every frame before it. After a dense rig's full
        refit, the initialisation's model with the refit's arms
        (:data:`SECOND_PASS_ARM_LENGTHS`, :data:`SECOND_PASS_ARM_GIRTHS`) and, when a
        legs' refit was taken too, its legs (:data:`SECOND_PASS_LEG_LENGTHS`); the
        rest of the full refit is not handed on (docs/tracker.md, "Two passes" and
        "Session 18").
        """
        model = self.model
        if model is None or (self.legs_refit_frame is None and self.full_refit_frame is None):
            return None
        if self.full_refit_frame is None:
            return model
        initial = self._initial_model
        assert initial is not None   # kept by the first take-up
        lengths = SECOND_PASS_ARM_LENGTHS + (
            SECOND_PASS_LEG_LENGTHS if self.legs_refit_frame is not None else ())
        dims = replace(initial.dims, **{f: getattr(model.dims, f) for f in lengths})
        shape = replace(initial.shape,
                        **{f: getattr(model.shape, f) for f in SECOND_PASS_ARM_GIRTHS})
        return initial.with_shape(dims, shape)

    def _take_up(self, fit: FramesFit, model: BodyModel, frame: int) -> None:
        old = self.tracker
        assert old is not None and self.initialisation is not None
        colour = old.colour if (old.colour is None or len(old.colour.vertex_class)
                                == model.n_vertices) else None
        tracker = Tracker(model, old.current, self.settings.tracker, self.rng, colour)
        tracker.previous = old.previous
        tracker.recent_poses = old.recent_poses
        tracker.lost_run = old.lost_run
        self.tracker = tracker
        self.initialisation = replace(self.initialisation, model=model)
        self.refit = fit
        self.refit_frame = frame
        if self._initial_model is None:
            self._initial_model = old.model
        if self.refit_kind == "legs":
            self.legs_refit_frame = frame
        else:
            self.full_refit_frame = frame

    def _start_background(self, voxels: np.ndarray, colours: np.ndarray | None) -> None:
        if self._job is not None:
            return
        # Copies: the caller's arrays may be views of receive buffers that are reused.
        voxels = np.array(voxels, copy=True)
        colours = None if colours is None else np.array(colours, copy=True)

        def attempt() -> None:
            t0 = time.perf_counter()
            try:
                if self.on_init_thread is not None:
                    self.on_init_thread()
                ini, tracker = self._initialise(voxels, colours)
                self._catch_up(tracker)
            except BaseException as exc:  # handed to the receiving thread by _collect
                with self._lock:
                    self._job_error = exc
                    self.init_seconds.append(time.perf_counter() - t0)
                return
            with self._lock:
                self.init_seconds.append(time.perf_counter() - t0)
                if self._backlog:  # arrived since the last catch-up round: not needed
                    self._backlog.clear()
                self._job_result = (ini, tracker)

        with self._lock:
            self._job_result = self._job_error = None
            self._backlog.clear()
        self._job = threading.Thread(target=attempt, name="hulltrack-init", daemon=True)
        self._job.start()

    def _catch_up(self, tracker: Tracker) -> None:
        """Track through the hulls that arrived during the initialisation (background).

        The subject moved on while the initialisation ran (seconds): starting the tracker
        from the initialised pose on the newest hull would ask it to bridge all that
        motion in one frame. Every ``CATCH_UP_STRIDE``-th hull is tracked instead, round
        after round, until a round finds fewer than that many new hulls; each round is
        shorter than the last (tracking a hull takes less than a frame period).
        """
        while not self._stopped.is_set():
            with self._lock:
                if len(self._backlog) < CATCH_UP_STRIDE:
                    return
                items, self._backlog = self._backlog, []
            for frame, voxels, colours, cams in items[CATCH_UP_STRIDE - 1::CATCH_UP_STRIDE]:
                tracker.track(frame, voxels, self.voxel_size, colours, cams)

    def _collect_background(self, frame: int, voxels: np.ndarray,
                            colours: np.ndarray | None,
                            cameras: list[Camera] | None = None) -> bool:
        """Take up a finished background attempt's outcome; True when now initialised.

        While an attempt runs, the hull joins its catch-up backlog.
        """
        job = self._job
        if job is None:
            return False
        with self._lock:
            finished = self._job_result is not None or self._job_error is not None
            if not finished:
                self._backlog.append((frame, np.array(voxels, copy=True),
                                      None if colours is None else np.array(colours, copy=True),
                                      cameras))
                return False
            result, self._job_result = self._job_result, None
            error, self._job_error = self._job_error, None
        job.join()
        self._job = None
        self._attempts += 1
        if result is not None:
            self.initialisation, self.tracker = result
            return True
        if isinstance(error, NoSpreadPose):
            self.last_reason = str(error)
            assert self._first is not None
            # ``init_frames`` counts failed attempts here: the frames seen meanwhile were
            # never tried.
            if self._attempts >= self.settings.init_frames and not self._reported:
                message = f"{self._attempts} attempts from frame {self._first}: {error}"
                if self.on_no_spread is None:
                    raise NoSpreadPose(message)
                self._reported = True
                self.on_no_spread(message)
        elif error is not None:
            raise error
        return False

    def _check_search(self, frame: int) -> None:
        assert self._first is not None
        if frame - self._first + 1 < self.settings.init_frames or self._reported:
            return
        message = f"frames {self._first}-{frame}: {self.last_reason}"
        if self.on_no_spread is None:
            raise NoSpreadPose(message)
        self._reported = True
        self.on_no_spread(message)

    def _initialise(self, voxels: np.ndarray,
                    colours: np.ndarray | None) -> tuple[Initialisation, Tracker]:
        """The spread-arms initialisation and a tracker started from it (NoSpreadPose)."""
        ini = initialise(voxels, self.voxel_size, self.rng,
                         max_distance=self.settings.tracker.max_distance,
                         shape=self.settings.refine_shape, body=self.body)
        colour_model = None
        if colours is not None:
            colour_model = ColourModel.from_initialisation(
                ini.model, ini.params, voxels, colours, self.rng, self.settings.colour_settings)
        tracker = Tracker(ini.model, ini.params, self.settings.tracker, self.rng, colour_model)
        # The shape refit's first frame (read by the tracking thread only once this
        # attempt's outcome is taken up).
        self._refit_store["init"] = (0.0, np.array(voxels, copy=True), ini.params.copy())
        return ini, tracker

    def _try_initialise(self, frame: int, voxels: np.ndarray,
                        colours: np.ndarray | None) -> FrameResult | None:
        t0 = time.perf_counter()
        try:
            self.initialisation, self.tracker = self._initialise(voxels, colours)
        except NoSpreadPose as exc:
            self.last_reason = str(exc)
            return None
        ini = self.initialisation
        ms = (time.perf_counter() - t0) * 1e3
        return FrameResult(frame, ini.params.copy(), ini.cost, 1.0, 0, False, ms)

    def _try_reinitialise(self, voxels: np.ndarray) -> None:
        assert self.tracker is not None and self.initialisation is not None
        try:
            m = measure_hull(voxels, self.voxel_size)
        except NoSpreadPose:
            return
        _, p0 = initial_pose(m)
        model = self.initialisation.model
        objective = Objective(model, voxels, self.voxel_size,
                              self.settings.tracker.max_distance)
        params, _ = refine(model, p0, objective, self.rng)
        self.tracker.reset(params)


class TakePipeline:
    """Segmentation, hull, texture and tracker for one take.

    Parameters
    ----------
    take : Take
    settings : PipelineSettings, optional
    body : BodyModel, optional
        A known subject (see :class:`FrameTracker`).
    """

    def __init__(self, take: Take, settings: PipelineSettings | None = None,
                 body: BodyModel | None = None) -> None:
        self.take = take
        self.settings = s = settings or PipelineSettings()
        self.grid = ReconstructionGrid(take.volume.min, take.volume.max, s.resolution)
        self.voxel_size = float(self.grid.voxel_size)
        self.segmenters = {
            cam: CollinearitySegmenter(BackgroundModel.from_images(take.backgrounds(cam),
                                                                   name=cam))
            for cam in take.camera_names
        }
        self.hull = HullReconstructor.for_rig(take.rig, self.grid, s.footprint, fov=s.fov,
                                              min_views=hull_min_views(s.min_views,
                                                                       len(take.rig)))
        self.texturer = SurfaceTexturer(take.rig, self.grid) if s.colour else None
        self.frames = FrameTracker(s, self.voxel_size, cameras=take.rig, body=body)

    @property
    def model(self) -> BodyModel | None:
        """The initialised subject model (None before initialisation)."""
        return self.frames.model

    @property
    def initialisation(self) -> Initialisation | None:
        """The spread-arms initialisation (None before it)."""
        return self.frames.initialisation

    @property
    def learnt_body(self) -> BodyModel | None:
        """:attr:`FrameTracker.learnt_body`."""
        return self.frames.learnt_body

    def run(self, start: int = 0, stop: int | None = None) -> Iterator[TrackedFrame]:
        """Track frames ``start`` to ``stop - 1``; yields smoothed frames in order.

        Raises
        ------
        NoSpreadPose
            When none of the first ``init_frames`` frames shows the spread-arms pose.
        """
        for fs in self.take.frames(start, stop):
            t_ns = time.time_ns()
            t0 = time.perf_counter()
            masks = {cam: seg.segment(fs.images[cam]) for cam, seg in self.segmenters.items()}
            t1 = time.perf_counter()
            self.hull.update(masks)
            surface = self.hull.surface()
            t2 = time.perf_counter()
            colours = None
            if self.texturer is not None:
                colours = self.texturer.texture(surface.indices, fs.images, masks,
                                               faces=surface.faces).colors
            t3 = time.perf_counter()
            ms = {"segment": (t1 - t0) * 1e3, "reconstruct": (t2 - t1) * 1e3,
                  "texture": (t3 - t2) * 1e3}
            yield from self.frames.push(fs.index, t_ns, surface.positions, colours, ms)
        yield from self.frames.flush()


def learn_body(take: Take, settings: PipelineSettings | None = None, start: int = 0,
               stop: int | None = None,
               on_frame: Callable[[TrackedFrame], None] | None = None) -> TakePipeline:
    """The first of two passes over a recorded take: track it to learn the subject's shape.

    A live tracker takes up a shape refit from the frame it ran at (on sparse rigs the
    legs' split, once a knee bent a radian); every frame before it was tracked with the
    spread-arms frame's shape. Offline the take can be tracked again from its start with
    the learnt body,
    ``TakePipeline(take, settings, body=learn_body(take, settings).learnt_body)``
    (docs/tracker.md, "Two passes").

    Parameters
    ----------
    take : Take
    settings : PipelineSettings, optional
    start, stop : int
        The frames tracked, as in :meth:`TakePipeline.run`.
    on_frame : callable, optional
        Called with each tracked frame (e.g. a progress bar).

    Returns
    -------
    TakePipeline
        The pipeline after the pass: its :attr:`TakePipeline.learnt_body` is the body the
        legs' refit learnt (None when none was taken up: a second pass would repeat the
        first), its ``frames`` tell the refits' outcomes.

    Raises
    ------
    NoSpreadPose
        As :meth:`TakePipeline.run`.
    """
    pipeline = TakePipeline(take, settings)
    for frame in pipeline.run(start, stop):
        if on_frame is not None:
            on_frame(frame)
    return pipeline


__all__ = ["FrameTracker", "PipelineSettings", "TakePipeline", "TrackedFrame", "learn_body"]
