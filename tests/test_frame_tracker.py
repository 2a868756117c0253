"""FrameTracker without a take: the search for the spread-arms pose, dropped frames, the delay."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from workers.tracker.init import FramesFit, NoSpreadPose
from workers.tracker.pipeline import FrameTracker, PipelineSettings
from workers.tracker.tracker import TrackerSettings


def _settings(init_frames: int = 3, width: int = 5) -> PipelineSettings:
    return PipelineSettings(init_frames=init_frames,
                            tracker=TrackerSettings(smoothing_width=width))


def test_no_spread_pose_raises_after_init_frames_naming_frames_and_reason() -> None:
    ft = FrameTracker(_settings(init_frames=3), 0.02)
    few = np.zeros((5, 3), np.float32)
    assert ft.push(10, 1, few, ms={"segment": 1.0}) == []
    ft.push(11, 2, few)
    with pytest.raises(NoSpreadPose, match=r"frames 10-12: .*5 voxels"):
        ft.push(12, 3, few)


def test_no_spread_pose_callback_once_frames_lost_delayed_and_flushed() -> None:
    messages: list[str] = []
    ft = FrameTracker(_settings(init_frames=2, width=5), 0.02, messages.append)
    few = np.zeros((5, 3), np.float32)
    out = []
    for frame in range(6):
        voxels = None if frame == 3 else few  # frame 3 dropped
        got = ft.push(frame, 100 + frame, voxels, ms={"segment": 1.0}, extra={"k": frame})
        # A centred 5-wide average lets a frame out two frames later.
        assert [f.result.frame for f in got] == ([frame - 2] if frame >= 2 else [])
        out += got
    out += ft.flush()
    assert messages == ["frames 0-1: the hull has only 5 voxels: nobody in the volume?"]
    assert [f.result.frame for f in out] == list(range(6))
    assert all(f.result.lost and f.dims is None for f in out)
    assert [f.t_ns for f in out] == [100 + i for i in range(6)]
    assert [f.extra["k"] for f in out] == list(range(6))
    assert all(set(f.ms) == {"segment", "track"} for f in out)
    assert out[3].voxels.shape == (0, 3) and out[2].voxels is few
    record = out[0].record(30.0, published_ns=7)
    assert record["lost"] is True and record["published_ns"] == 7 and record["cost"] is None


def _hull(params: np.ndarray, voxel: float = 0.02, model: Any = None) -> np.ndarray:
    """Surface voxels of ``model``'s own surface (the default model's when None) at
    ``params`` (world metres)."""
    from workers.tracker.model import BodyModel

    model = BodyModel() if model is None else model
    points = model.skin(params, np.flatnonzero(model.surface_mask))
    cells = np.unique(np.floor(points / voxel).astype(np.int64), axis=0)
    return ((cells + 0.5) * voxel).astype(np.float32)



def _bending(start: np.ndarray, frame: int) -> np.ndarray:
    """``start`` (24,) with the elbows bending 0.25 rad a frame from frame 2 (to 1 rad) and
    the knees 0.2 rad a frame from frame 8 (to 1.2): the refits' frames come in turn."""
    p = start.copy()
    p[20] = p[21] = min(0.25 * max(frame - 1, 0), 1.0)
    p[22] = p[23] = min(0.2 * max(frame - 7, 0), 1.2)
    return p

def test_background_initialisation_passes_frames_on_untracked_then_tracks() -> None:
    from service.skeleton import spread_arms_params

    settings = PipelineSettings(refine_shape=False, tracker=TrackerSettings(smoothing_width=1))
    start = spread_arms_params((0.1, 0.2, 0.0))
    hulls = []
    for i in range(8):  # the subject walks 1 cm a frame along +x
        p = start.copy()
        p[0] += 0.01 * i
        hulls.append(_hull(p))
    foreground = FrameTracker(settings, 0.02)
    first = foreground.push(0, 1, hulls[0])
    assert not first[0].result.lost and not first[0].initialising

    threads: list[str] = []
    background = FrameTracker(settings, 0.02, background_init=True,
                              on_init_thread=lambda: threads.append("called"))
    out = background.push(0, 1, hulls[0])
    out += background.push(1, 2, hulls[1])
    out += background.push(2, 3, None)  # a dropped frame meanwhile stays dropped, not untracked
    # Frames during the initialisation come out at once, lost and untracked.
    assert [(f.result.frame, f.result.lost, f.initialising) for f in out] == [
        (0, True, True), (1, True, True), (2, True, False)]
    assert out[0].dims is None
    for frame in range(3, 6):  # more hulls for the catch-up, until the thread is done
        if background.wait_for_initialisation(0.0):
            break
        out += background.push(frame, frame, hulls[frame])
    assert background.wait_for_initialisation(120.0)
    assert threads == ["called"] and len(background.init_seconds) == 1
    tracked = background.push(6, 7, hulls[6])
    assert len(tracked) == 1 and not tracked[0].initialising and not tracked[0].result.lost
    assert background.untracked_init == len(out) - 1
    # The same initialisation as in the foreground (same hull, same generator state)...
    assert foreground.initialisation is not None and background.initialisation is not None
    np.testing.assert_array_equal(background.initialisation.params,
                                  foreground.initialisation.params)
    # ...and tracked from there to the subject's place on frame 6 (6 cm further along x).
    assert abs(tracked[0].result.params[0] - foreground.initialisation.params[0] - 0.06) < 0.02


def test_background_initialisation_reports_no_spread_pose_after_init_frames() -> None:
    messages: list[str] = []
    ft = FrameTracker(_settings(init_frames=2), 0.02, messages.append, background_init=True)
    few = np.zeros((5, 3), np.float32)
    frame = 0
    while not messages and frame < 200:
        ft.push(frame, frame, few)
        ft.wait_for_initialisation(10.0)
        frame += 1
    assert messages == ["2 attempts from frame 0: the hull has only 5 voxels: nobody in the "
                        "volume?"]
    assert ft.tracker is None and ft.untracked_init == frame


def _long_upper_arm_subject() -> tuple[Any, float, float, Callable[[np.ndarray], np.ndarray]]:
    """Upper arms 20 % longer than the table's at the table's reach (1.6 m): the spread-arms
    initialisation cannot see it, the frames where the elbows bend can.

    Returns the dimensions, the true upper arm, the table's, and the subject's voxelised
    surface (2 cm) at given parameters.
    """
    from dataclasses import replace

    from workers.tracker.init import dimensions_for_height
    from workers.tracker.model import BodyModel

    table = dimensions_for_height(1.6)
    reach = table.upper_arm + table.forearm + table.hand
    upper = table.upper_arm * 1.2
    rest = (reach - upper) / (table.forearm + table.hand)
    dims = replace(table, upper_arm=upper, forearm=table.forearm * rest, hand=table.hand * rest)
    subject = BodyModel(dims)
    surface = np.flatnonzero(subject.surface_mask)

    def hull(params: np.ndarray) -> np.ndarray:
        cells = np.unique(np.floor(subject.skin(params, surface) / 0.02).astype(np.int64), axis=0)
        return ((cells + 0.5) * 0.02).astype(np.float32)

    return dims, upper, table.upper_arm, hull


def test_shape_refit_over_bent_elbow_frames_moves_the_upper_arm_towards_the_truth() -> None:
    from service.skeleton import spread_arms_params

    dims, upper, _, hull = _long_upper_arm_subject()

    settings = PipelineSettings(refit_after=4, refit_bend=0.6, refit_joints=("l_elbow", "r_elbow"),
                                tracker=TrackerSettings(smoothing_width=1))
    ft = FrameTracker(settings, 0.02)
    start = spread_arms_params((0.1, 0.2, 0.0), 0.5, dims=dims)
    out = []
    history_at_take_up = None
    for frame in range(9):
        p = start.copy()
        p[20] = p[21] = min(0.25 * max(frame - 1, 0), 1.2)  # bending from frame 2 on
        before = ft.tracker
        out += ft.push(frame, frame, hull(p))
        if before is not None and ft.tracker is not before and history_at_take_up is None:
            history_at_take_up = len(ft.tracker.recent_poses)
    assert ft.refit is not None and ft.refit_frame is not None
    # The new tracker goes on with the motion's history (the prediction's spin rule).
    assert history_at_take_up == ft.settings.tracker.spin_frames + 1
    assert ft.model is not None and ft.initialisation is not None
    initial = out[0].dims
    assert initial is not None
    # Moved at least half of the way from the initialisation's guess to the truth.
    assert abs(ft.model.dims.upper_arm - upper) < 0.5 * abs(initial.upper_arm - upper)
    # Frames come out with the lengths they were tracked with; tracking goes on.
    assert out[ft.refit_frame].dims == ft.model.dims
    assert out[ft.refit_frame - 1].dims == initial
    assert ft.initialisation.model is ft.model and ft.tracker is not None
    assert ft.tracker.model is ft.model and not out[-1].result.lost


def test_live_shape_refit_runs_in_a_child_process_and_is_taken_up(
        capsys: pytest.CaptureFixture[str]) -> None:
    import time

    from service.skeleton import spread_arms_params
    from workers.tracker.process import log_refit

    dims, upper, table_upper_arm, hull = _long_upper_arm_subject()

    settings = PipelineSettings(refit_after=4, refit_bend=0.6, refit_joints=("l_elbow", "r_elbow"),
                                tracker=TrackerSettings(smoothing_width=1))
    start = spread_arms_params((0.1, 0.2, 0.0), 0.5, dims=dims)
    bent = start.copy()
    bent[20] = bent[21] = 1.2

    def frames(ft: FrameTracker) -> int:
        ft.push(0, 0, hull(start))
        assert ft.wait_for_initialisation(120.0)
        frame = 1
        for frame in range(1, 9):
            p = start.copy()
            p[20] = p[21] = min(0.25 * max(frame - 1, 0), 1.2)
            ft.push(frame, frame, hull(p))
        return frame

    ft = FrameTracker(settings, 0.02, background_init=True, n_cameras=8)
    frame = frames(ft)
    assert ft.refit_status == "running"
    child = ft._refit_job
    assert child is not None and child.poll() is None and child.pid != os.getpid()
    log_refit(ft)  # what the tracker process logs
    assert "shape refit started" in capsys.readouterr().err
    deadline = time.monotonic() + 180.0
    while ft.refit_status == "running" and time.monotonic() < deadline:
        frame += 1
        assert not ft.push(frame, frame, hull(bent))[0].result.lost  # tracking goes on
        time.sleep(0.05)
    # Taken; then the dense rig waits for a knee bent leg_refit_bend for the legs' split.
    assert ft.refit_outcomes == ["taken"] and ft.refit is not None and ft.refit_seconds > 0.0
    assert ft.refit_mode == "full" and ft.refit_kind == "legs" and ft.refit_status == "waiting"
    assert ft.model is not None and ft.tracker is not None and ft.tracker.model is ft.model
    assert abs(ft.model.dims.upper_arm - upper) < 0.5 * abs(table_upper_arm - upper)
    assert child.wait(5.0) == 0 and ft._refit_job is None
    log_refit(ft)
    logged = capsys.readouterr().err
    assert f"shape refit taken up at frame {ft.refit_frame}" in logged
    assert f"upper arm {ft.model.dims.upper_arm:.3f}" in logged

    # close() (the tracker process's exit; flush() calls it too) while the refit runs
    # ends its process; nothing is taken up, and the stream can still be flushed.
    stopped = FrameTracker(settings, 0.02, background_init=True, n_cameras=8)
    frames(stopped)
    child = stopped._refit_job
    assert stopped.refit_status == "running" and child is not None
    stopped.close()
    assert child.wait(5.0) != 0  # killed
    assert stopped.refit is None and stopped.refit_status == "abandoned"
    stopped.close()
    stopped.flush()
    assert stopped.refit_status == "abandoned"


def test_a_failed_live_refit_is_reported_and_the_model_kept(
        capsys: pytest.CaptureFixture[str]) -> None:
    import time

    from service.skeleton import spread_arms_params
    from workers.tracker.process import log_refit

    # refit_after far away: the refit is started by hand, on hulls it must reject.
    settings = PipelineSettings(refit_after=1000, tracker=TrackerSettings(smoothing_width=1))
    ft = FrameTracker(settings, 0.02, background_init=True, n_cameras=8)
    start = spread_arms_params((0.1, 0.2, 0.0))
    hull = _hull(start)
    ft.push(0, 0, hull)
    assert ft.wait_for_initialisation(120.0)
    ft.push(1, 1, hull)  # takes the initialisation up
    assert ft.tracker is not None
    model = ft.model
    assert model is not None
    ft._refit_state = "running"
    ft._start_refit_child(model, [ft.tracker.current], [np.zeros((2, 3), np.float32)])
    deadline = time.monotonic() + 120.0
    frame = 2
    while ft.refit_status == "running" and time.monotonic() < deadline:
        assert not ft.push(frame, frame, hull)[0].result.lost  # tracking goes on
        frame += 1
        time.sleep(0.05)
    assert ft.refit_status == "failed" and ft.refit is None and ft.model is model
    assert ft.refit_error is not None and "ValueError" in ft.refit_error
    assert not ft.push(frame, frame, hull)[0].result.lost
    log_refit(ft)
    assert "shape refit failed, the model is kept: the shape refit failed: ValueError" in (
        capsys.readouterr().err)


def test_shape_refit_waits_for_every_hinge_of_refit_joints() -> None:
    from service.skeleton import spread_arms_params
    from workers.tracker.model import BodyModel

    subject = BodyModel()
    # The default refit_joints: both elbows and both knees.
    settings = PipelineSettings(refit_after=4, refit_bend=0.5,
                                tracker=TrackerSettings(smoothing_width=1))
    assert set(settings.refit_joints) == {"l_elbow", "r_elbow", "l_knee", "r_knee"}
    ft = FrameTracker(settings, 0.02, n_cameras=8)
    # A 4-camera rig is below refit_min_cameras (6): the same frames never refit its whole
    # shape; only its legs' split once a knee bent leg_refit_bend (1.1), unless that is 0.
    four = FrameTracker(replace(settings, leg_refit_bend=0.0), 0.02, n_cameras=4)
    legs = FrameTracker(settings, 0.02, n_cameras=4)
    assert settings.refit_min_cameras == 6 and ft.refit_enabled and not four.refit_enabled
    assert ft.refit_mode == "full" and legs.refit_mode == "legs" and four.refit_mode is None
    assert ft.refit_status == "waiting" and four.refit_status == "off"
    start = spread_arms_params((0.0, 0.0, 0.0), 0.5)
    for frame in range(17):
        hull = _hull(_bending(start, frame), model=subject)
        for tracker in (ft, four, legs):
            tracker.push(frame, frame, hull)
        if frame < 10:
            # Frame 9 is the first with the knees at 0.4 rad < refit_bend: still waiting.
            assert ft.refit is None, frame
        if frame < 13:
            assert legs.refit_status == "waiting", frame   # knees under 1.1 rad
    assert ft.refit is not None and ft.refit_frame is not None and ft.refit_frame >= 10
    # The full refit was taken; then, the knees past 1.1 rad, the legs' split was checked
    # on the 8-camera rig too and kept (the subject has the table's legs).
    assert ft.refit_outcomes == ["taken", "kept"] and ft.refit_kind == "legs"
    assert ft.refit_status == "waiting" and four.refit_status == "off"
    assert four.refit is None and four.tracker is not None and four.tracker.model is four.model
    assert four.model is not None and four.model.dims != ft.model.dims
    # The subject has the initialisation's legs (a ghost-free hull shows its crotch): the
    # legs' refit ran over the bent knees and kept them, and waits for a deeper bend.
    assert legs.refit_attempts == 1 and legs.refit is None and legs.model is not None
    assert legs.refit_status == "waiting" and legs._leg_refit_needed > 1.0
    assert legs.model.dims == four.model.dims
    # Nothing for a second pass from the 4-camera rigs (the legs kept, no refit); the dense
    # rig's taken full refit hands on its arms, on the initialisation's legs and torso.
    assert legs.learnt_body is None and four.learnt_body is None
    body, initial = ft.learnt_body, ft._initial_model
    assert body is not None and initial is not None and body is not ft.model
    assert body.dims.upper_arm == ft.model.dims.upper_arm != initial.dims.upper_arm
    assert (body.dims.thigh, body.dims.shank, body.dims.spine) == (
        initial.dims.thigh, initial.dims.shank, initial.dims.spine)
    with pytest.raises(ValueError, match="refit_joints"):
        PipelineSettings(refit_joints=("l_wrist",))
    with pytest.raises(ValueError, match="refit_joints"):
        PipelineSettings(refit_joints=())
    with pytest.raises(ValueError, match="non-negative"):
        PipelineSettings(refit_bend=-0.1)
    with pytest.raises(ValueError, match="refit_min_cameras"):
        PipelineSettings(refit_min_cameras=-1)
    with pytest.raises(ValueError, match="leg_refit_bend"):
        PipelineSettings(leg_refit_bend=-0.1)
    with pytest.raises(ValueError, match="n_cameras"):
        FrameTracker(settings, 0.02, n_cameras=0)


def test_a_known_body_is_tracked_without_refits() -> None:
    # The second pass of `hulltrack track --passes 2`: the first pass's body, legs' split
    # and all, is posed at the spread-arms frame and kept; no refit runs on any rig.
    from service.skeleton import spread_arms_params
    from workers.tracker.model import BodyModel

    settings = PipelineSettings(refit_after=4, tracker=TrackerSettings(smoothing_width=1))
    body = BodyModel(replace(BodyModel().dims, thigh=0.47, shank=0.45, spine=0.52))
    for n_cameras in (4, 8):
        ft = FrameTracker(settings, 0.02, n_cameras=n_cameras, body=body)
        assert ft.refit_mode is None and ft.refit_status == "off"
        hull = _hull(spread_arms_params((0.1, 0.2, 0.0)))
        ft.push(0, 0, hull)
        assert ft.model is body and ft.tracker is not None and ft.tracker.model is body
        assert ft.learnt_body is None
    # A first pass whose legs' refit was taken up hands its model on.
    legs = FrameTracker(settings, 0.02, n_cameras=4)
    legs.push(0, 0, _hull(spread_arms_params((0.1, 0.2, 0.0))))
    assert legs.refit_mode == "legs" and legs.learnt_body is None
    legs.legs_refit_frame = 40
    assert legs.learnt_body is legs.model and legs.model is not None


def test_a_dense_rig_hands_on_the_body_of_a_taken_legs_refit(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # An 8-camera rig whose initialisation kept the table's legs on a subject with legs 8 %
    # longer (what a hull with ghost volume at the crotch does to CMU subjects; a perfect
    # hull shows the crotch, so the initialisation is replaced by one that returns the table's
    # model). The full refit is replaced by one that finds nothing, so that the real legs'
    # refit after it has the split to find. Its body goes to a second pass; the full
    # refit's alone does not.
    from service.skeleton import spread_arms_params
    from workers.tracker import pipeline
    from workers.tracker.init import Initialisation, measure_hull
    from workers.tracker.model import BodyModel

    table = BodyModel().dims
    leg = table.thigh + table.shank
    dims = replace(table, thigh=table.thigh * 1.08, shank=table.shank * 1.08,
                   spine=table.spine - 0.08 * leg)
    subject = BodyModel(dims)

    def table_legs(voxels: np.ndarray, voxel_size: float, rng: Any, **_: Any) -> Initialisation:
        params = spread_arms_params((0.0, 0.0, 0.0), 0.5, dims=table)
        return Initialisation(BodyModel(table), params, 0.01, measure_hull(voxels, voxel_size))

    def finds_nothing(dims: Any, shape: Any, poses: Any, *_: Any, **__: Any) -> FramesFit:
        return FramesFit(dims, shape, list(poses), 1.0, 1.0, 1.0, {})

    monkeypatch.setattr(pipeline, "initialise", table_legs)
    monkeypatch.setitem(pipeline.REFITS, "full", finds_nothing)
    settings = PipelineSettings(refit_after=4, refit_bend=0.5,
                                tracker=TrackerSettings(smoothing_width=1))
    ft = FrameTracker(settings, 0.02, n_cameras=8)
    start = spread_arms_params((0.0, 0.0, 0.0), 0.5, dims=dims)
    for frame in range(17):
        ft.push(frame, frame, _hull(_bending(start, frame), model=subject))
        if frame < 14:
            assert ft.learnt_body is None, frame   # none, or only the full refit, taken
    assert ft.refit_outcomes == ["kept", "taken"] and ft.legs_refit_frame == ft.refit_frame
    body = ft.learnt_body
    assert body is ft.model and body is not None
    assert body.dims.thigh > table.thigh + 0.01 and body.dims.spine < table.spine - 0.02
    monkeypatch.undo()   # the real initialisation poses the given body
    second = FrameTracker(settings, 0.02, n_cameras=8, body=body)
    second.push(0, 0, _hull(start, model=subject))
    assert second.model is body and second.refit_mode is None and second.learnt_body is None


def test_a_second_pass_takes_the_full_refit_s_arms_and_the_legs_refit_s_legs(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Both refits are replaced by fits that move known lengths and girths (the real ones
    # are tested above and in test_init.py): a second pass gets the initialisation's body
    # with the full refit's arms and the legs' refit's legs, and not the full refit's drift
    # elsewhere (a shorter shank, a wider torso).
    from service.skeleton import spread_arms_params
    from workers.tracker import pipeline
    from workers.tracker.model import BodyModel

    def full(dims: Any, shape: Any, poses: Any, *_: Any, **__: Any) -> FramesFit:
        moved = replace(dims, upper_arm=dims.upper_arm * 0.9, forearm=dims.forearm * 1.1,
                        shoulder_half_width=dims.shoulder_half_width * 1.1,
                        shank=dims.shank * 0.95, head_radius=dims.head_radius * 0.9)
        girths = replace(shape, arm_girth=1.1, torso_girth=1.1)
        return FramesFit(moved, girths, list(poses), 0.5, 1.0, 0.5, {})

    def legs(dims: Any, shape: Any, poses: Any, *_: Any, **__: Any) -> FramesFit:
        moved = replace(dims, thigh=dims.thigh * 1.05, shank=dims.shank * 1.1,
                        spine=dims.spine * 0.95)
        return FramesFit(moved, shape, list(poses), 0.5, 1.0, 0.5, {})

    monkeypatch.setitem(pipeline.REFITS, "full", full)
    monkeypatch.setitem(pipeline.REFITS, "legs", legs)
    settings = PipelineSettings(refit_after=4, refit_bend=0.5,
                                tracker=TrackerSettings(smoothing_width=1))
    ft = FrameTracker(settings, 0.02, n_cameras=8)
    start = spread_arms_params((0.0, 0.0, 0.0), 0.5)
    subject = BodyModel()
    initial = None
    for frame in range(17):
        ft.push(frame, frame, _hull(_bending(start, frame), model=subject))
        if initial is None:
            initial = ft.model
        if ft.full_refit_frame is not None and ft.legs_refit_frame is None:
            body = ft.learnt_body   # the full refit alone: its arms, the initial rest
            assert body is not None and ft.model is not None and initial is not None
            assert body.dims == replace(
                initial.dims, **{f: getattr(ft.model.dims, f) for f in
                                 pipeline.SECOND_PASS_ARM_LENGTHS})
            assert body.dims.shank == initial.dims.shank != ft.model.dims.shank
            assert body.shape == replace(initial.shape, arm_girth=1.1)
    assert ft.refit_outcomes == ["taken", "taken"] and initial is not None
    assert ft.full_refit_frame is not None and ft.legs_refit_frame is not None
    assert ft.full_refit_frame < ft.legs_refit_frame == ft.refit_frame
    body, model = ft.learnt_body, ft.model
    assert body is not None and model is not None and body is not model
    d, i, m = body.dims, initial.dims, model.dims
    assert (d.upper_arm, d.forearm, d.shoulder_half_width) == (m.upper_arm, m.forearm,
                                                              m.shoulder_half_width)
    assert d.upper_arm == pytest.approx(0.9 * i.upper_arm)
    assert (d.thigh, d.shank, d.spine) == (m.thigh, m.shank, m.spine)
    assert d.shank == pytest.approx(0.95 * 1.1 * i.shank)   # the legs' refit's, on the full's
    assert d.head_radius == i.head_radius != m.head_radius
    assert body.shape.arm_girth == model.shape.arm_girth == 1.1
    assert body.shape.torso_girth == initial.shape.torso_girth != model.shape.torso_girth


def test_the_legs_refit_keeps_no_frame_of_a_failed_fit() -> None:
    # A frame whose check cost is far above the recent ones (a failure can bend a knee the
    # subject did not) is not kept for the legs' refit; a fitting one is.
    from workers.tracker.pipeline import LEG_REFIT_COST_RATIO

    ft = FrameTracker(PipelineSettings(refit_after=1000), 0.02, n_cameras=4)
    assert ft.refit_mode == "legs"
    hull = np.zeros((20, 3), np.float32)
    straight = np.zeros(24)
    bent = straight.copy()
    bent[22] = 1.5
    for frame in range(10):
        ft._observe(frame, hull, straight, 0.01)
    ft._observe(10, hull, bent, 0.01 * LEG_REFIT_COST_RATIO * 1.2)
    assert ft._refit_store["l_knee"][0] == 0.0
    ft._observe(11, hull, bent, 0.01 * LEG_REFIT_COST_RATIO * 0.8)
    assert ft._refit_store["l_knee"][0] == 1.5


def test_the_hull_s_cameras_reach_the_tracker_by_name() -> None:
    # The arm twist starts draw the hull into the cameras that made it: push() names them
    # (the service: the hull header's ``cameras``), the rest of the rig is left out.
    import math

    from service.calibration import Camera
    from service.skeleton import spread_arms_params

    rig = {f"cam{k}": Camera.look_at(f"cam{k}", (3 * math.cos(k), 3 * math.sin(k), 1.5),
                                     (0.0, 0.0, 0.9)) for k in range(3)}
    settings = PipelineSettings(refine_shape=False, tracker=TrackerSettings(smoothing_width=1))
    ft = FrameTracker(settings, 0.02, cameras=rig)
    assert not ft.refit_enabled             # 3 cameras: below refit_min_cameras
    hull = _hull(spread_arms_params((0.1, 0.2, 0.0)))
    ft.push(0, 1, hull)
    assert ft.tracker is not None
    seen: list[Any] = []
    original = ft.tracker.track

    def spy(*args: Any, **kwargs: Any) -> Any:
        seen.append(args[4] if len(args) > 4 else kwargs.get("cameras"))
        return original(*args, **kwargs)

    ft.tracker.track = spy  # type: ignore[method-assign]
    ft.push(1, 2, hull)
    ft.push(2, 3, hull, camera_names=["cam2", "cam0"])
    assert [[c.name for c in cams] for cams in seen] == [["cam0", "cam1", "cam2"],
                                                         ["cam2", "cam0"]]
    with pytest.raises(ValueError, match=r"cameras \['cam9'\] that the rig does not have"):
        ft.push(3, 4, hull, camera_names=["cam9"])
    # Without a rig the tracker gets none (and tries no silhouette twist starts).
    bare = FrameTracker(settings, 0.02)
    bare.push(0, 1, hull)
    assert bare.tracker is not None and bare.tracker.twists_tried == 0
