"""The tracker worker: ``hull`` in, ``pose`` out.

Subscribes to: ``hull`` and ``control`` on a PULL socket bound at ``[endpoints].hull``.
Publishes: ``pose`` (the fields of a ``poses.jsonl`` line, without ``published_ns``, plus
``dims``; with ``[rerun].hull`` also the hull's positions and colours as buffers) on a PUSH
socket connected to the output's ``[endpoints].poses``; ``control`` ``eos`` after the last
pose; ``stats`` on the status stream (with ``untracked_init``, ``init_s``: seconds of the
background initialisation attempts, ``track_cpu_ms``: the median CPU time of this thread per
tracked frame).

The per-frame logic (initialisation from the spread-arms pose, tracking, re-initialisation
after lost frames, the output's moving average, the pose record) is
:class:`workers.tracker.pipeline.FrameTracker`, the same object ``track`` uses, fed one
received hull at a time, so ``replay`` gives the poses of ``track``. Unlike ``track`` a
missing spread-arms pose does not end the service: it is logged once, the frames stay lost
and the search goes on.

Live (cameras, ``replay --pace realtime``) the initialisation, which takes seconds, runs on
a background thread (niceness raised by ``INIT_NICENESS``) while this loop keeps
receiving hulls and passes each on at once as ``"lost": true, "initialising": true``
(counted ``untracked_init``, not dropped); the first hull after it is tracked from the
initialised pose. ``--pace fast`` initialises in the loop, as ``track`` does, so its poses
are ``track``'s.

The rig (``rig`` of the config, else the take's) gives the tracker the cameras named in each
hull's ``cameras``: the arm twist starts judge their refits by the hull's projection into
them (workers/tracker/silhouette.py).

With 6 cameras or more (``refit_min_cameras``) the body shape is refitted once over the
most bent frames, with fewer the legs' split once a knee bends ``[tracker].leg_refit_bend``
(``FrameTracker``'s shape refit; the rig's size comes from the first hull's ``cameras``
and ``missing``; ``[tracker].shape_refit`` false: neither). Live it runs in a child
process (:mod:`workers.tracker.refit_child`, seconds) while this loop goes on tracking with
the old model; fast, in the loop. Its start and outcome are logged.
"""

from __future__ import annotations

import argparse
import os
import threading
import time
from collections import deque

import numpy as np
import zmq

from service.calibration import Rig
from service.config import ServiceConfig, service_rig
from service.lifecycle import WorkerRuntime, log
from service.transport import Sender, receive_batch
from workers.tracker.pipeline import REFIT_NAMES, FrameTracker, PipelineSettings, TrackedFrame
from workers.tracker.tracker import Tracker

#: Niceness added to the background initialisation thread (live). A positive value lets the
#: stages that must keep up with the cameras have the cores first, but on a machine busy with
#: other work it starves the initialisation: with 10, on the 2 shared cores of the benchmark
#: (load 5-6), it had not finished after the 10 s replay. Hence 0.
INIT_NICENESS = 0


def lower_thread_priority(increment: int = INIT_NICENESS) -> None:
    """Raise the calling thread's niceness by ``increment`` (Linux: per thread; else no-op)."""
    native_id = getattr(threading, "get_native_id", None)
    if native_id is None or not hasattr(os, "setpriority"):
        return
    try:
        tid = native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + increment)
    except OSError:  # not permitted or not supported: only the scheduling changes
        pass


def warm_up(settings: PipelineSettings, voxel_size: float, rig: Rig | None = None) -> None:
    """Compile the tracking kernels on a hull voxelised from the model itself.

    Loading numba's cached code otherwise lands on the first tracked frames. (The
    initialisation is not warmed up: it costs seconds every time, compiled or not.) Uses
    its own generator, so the real run's random draws are untouched. With the rig, an
    elbow is bent so that the arm twist starts draw silhouettes (their kernels too).
    """
    from service.skeleton import spread_arms_params
    from workers.tracker.colour import ColourModel, ColourSettings
    from workers.tracker.model import BodyModel
    from workers.tracker.tracker import LIMBS, mean_pose

    model = BodyModel()
    surface = np.flatnonzero(model.surface_mask)
    params = spread_arms_params()
    params[LIMBS[1].hinge] = 1.0
    cells = np.unique(np.floor(model.skin(params, surface) / voxel_size).astype(np.int64),
                      axis=0)
    voxels = ((cells + 0.5) * voxel_size).astype(np.float32)
    tracker = Tracker(model, params, settings.tracker, np.random.default_rng(0))
    # Four cameras: the twist starts run (silhouette_max_cameras) whatever the rig's size.
    cameras = list(rig.values())[:4] if rig is not None else None
    for frame in range(2):
        tracker.track(frame, voxels, voxel_size, cameras=cameras)
    # The output's moving average (rotations averaged as rotations) and the colour
    # selection, which the model-coloured hull above does not reach.
    mean_pose(np.stack([params, params]), 0)
    if settings.colour:
        grey = ColourModel(np.zeros(model.n_vertices, np.int64), np.zeros((1, 3)),
                           np.eye(3)[None], ColourSettings())
        grey.selection(np.zeros((1, 3), np.uint8))
    if settings.tracker.arm_search_cluster_fraction is not None:
        # The arm search's cluster trigger runs on larger rigs only, which the four
        # cameras above are not; its kernels are the hull proposals'.
        tracker.arm_clusters(voxels, voxel_size, params, LIMBS[:2])


def log_refit(stream: FrameTracker) -> None:
    """Say when a shape refit starts, and what it came to (on the log, once each)."""
    if stream.refit_status == "running":
        if stream.background_init:
            what = REFIT_NAMES.get(stream.refit_kind or "", "shape")
            log("tracker", f"{what} refit started over the most bent frames (in a child "
                           "process)")
        return
    if not stream.refit_outcomes:
        return
    outcome = stream.refit_outcomes[-1]
    if outcome == "failed":
        log("tracker", f"shape refit failed, the model is kept: {stream.refit_error}", 4)
    elif outcome == "kept":
        log("tracker", f"shape refit done in {stream.refit_seconds:.1f} s: "
                       "no length changed enough, the model is kept")
    elif stream.refit is not None:
        dims = stream.refit.dims
        lengths = ", ".join(f"{name.replace('_', ' ')} {getattr(dims, name):.3f}"
                            for name in ("upper_arm", "forearm", "thigh", "shank", "spine"))
        log("tracker", f"shape refit taken up at frame {stream.refit_frame} "
                       f"({stream.refit_seconds:.1f} s): {lengths} m")


def pipeline_settings(config: ServiceConfig) -> PipelineSettings:
    """The one-process pipeline's settings from ``[tracker]`` and ``[volume]``.

    The moving average is ``[tracker].live_smoothing`` wide live (1, off, by default: every
    pose out at once) and ``[tracker].smoothing`` wide with back-pressure (as ``track``).
    """
    from workers.tracker.limits import limits_preset
    from workers.tracker.tracker import TrackerSettings

    t = config.tracker
    return PipelineSettings(
        resolution=config.volume.resolution, footprint=config.volume.footprint,
        fov=config.volume.fov, min_views=config.volume.min_views,
        colour=t.colour, seed=t.seed, init_frames=t.init_frames, reinit_after=t.reinit_after,
        refit_after=PipelineSettings.refit_after if t.shape_refit else 0,
        leg_refit_bend=t.leg_refit_bend,
        tracker=TrackerSettings(optimizer=t.optimizer, sampling=t.sampling,
                                smoothing_width=t.live_smoothing if config.live
                                else t.smoothing, smoothing_kernel=t.smoothing_kernel,
                                limits=limits_preset(t.limits),
                                arm_search_cluster_fraction=t.arm_cluster_trigger or None))


def main(config: ServiceConfig, args: argparse.Namespace) -> int:
    """Run the tracker."""
    from dataclasses import asdict

    live = config.live
    hwm = config.transport.hwm_live if live else config.transport.hwm_fast
    rt = WorkerRuntime(config.endpoints.status, "tracker", "tracker",
                       config.supervisor.heartbeat_s)
    stream: FrameTracker | None = None
    try:
        pull = rt.socket(zmq.PULL, config.endpoints.hull, bind=True, hwm=1 if live else hwm)
        if live:
            pull.setsockopt(zmq.RCVBUF, 65536)
        push = rt.socket(zmq.PUSH, config.endpoints.poses, bind=False, hwm=max(hwm, 16))
        sender = Sender(push, live, rt.stop)
        fps = 30.0
        if config.take is not None:
            from service.take import Take

            with Take.open(config.take) as take:
                fps, rig = float(take.fps), service_rig(config, take)
        else:
            rig = service_rig(config)
            if config.cameras and config.cameras[0].fps:
                fps = float(config.cameras[0].fps)
        settings = pipeline_settings(config)
        forward_hull = config.rerun.sink != "off" and config.rerun.hull
        source = config.endpoints.hull
        if config.volume.min is not None and config.volume.max is not None:
            from workers.reconstruction import VoxelGrid

            grid = VoxelGrid(config.volume.min, config.volume.max, config.volume.resolution)
            try:
                warm_up(settings, float(grid.voxel_size), rig)
            except Exception as exc:  # a failed warm-up only costs time on the first frame
                log("tracker", f"warm-up failed: {exc}", 4)
        rt.heartbeat.beat("ready")

        def publish(items: list[TrackedFrame]) -> None:
            assert stream is not None
            for item in items:
                extra = item.extra
                record = item.record(fps)
                record.pop("published_ns", None)
                if extra.get("dropped"):
                    record["dropped"] = True
                elif item.initialising:
                    record["initialising"] = True
                header = {"seq": int(extra.get("seq", item.result.frame)), **record,
                          "missing": extra.get("missing", []), "voxel_size": stream.voxel_size}
                if item.dims is not None:
                    header["dims"] = asdict(item.dims)
                header["stamps"] = {**extra.get("stamps", {}), "track": time.time_ns()}
                arrays = extra.get("arrays", []) if forward_hull else []
                sender.send("pose", header, arrays)

        track_cpu_ms: deque[float] = deque(maxlen=500)

        def no_spread(message: str) -> None:
            log("tracker", f"no spread-arms pose in {message} (still searching)", 4)

        while not rt.stop():
            # Live, drop-oldest: a tracker behind (the initialisation takes seconds) goes on
            # with the newest hull; the output writes the skipped frames as dropped.
            batch = receive_batch(pull, rt.heartbeat, live, source)
            if batch is None:
                continue
            for msg in batch:
                if msg.topic == "control":
                    if stream is not None:
                        running = stream.refit_status == "running"
                        publish(stream.flush())
                        if running and stream.refit_status == "abandoned":
                            log("tracker", "shape refit abandoned: the stream ended before "
                                           "it did")
                    sender.send("control", msg.header, must_arrive=True)
                    rt.heartbeat.beat("done")
                    continue
                if stream is None:
                    # The rig's size: the cameras this hull used and those it missed.
                    rig_size = (len(msg.header.get("cameras", []))
                                + len(msg.header.get("missing", [])))
                    stream = FrameTracker(settings, float(msg.header["voxel_size"]), no_spread,
                                          background_init=live,
                                          on_init_thread=lower_thread_priority,
                                          n_cameras=rig_size or None, cameras=rig)
                received_ns = time.time_ns()
                t0 = time.perf_counter()
                c0 = time.thread_time()
                dropped = bool(msg.header.get("dropped"))
                voxels = None if dropped else msg.arrays[0]
                colours = msg.arrays[1] if len(msg.arrays) > 1 and settings.colour else None
                extra = {"seq": msg.seq, "dropped": dropped,
                         "missing": msg.header.get("missing", []),
                         "stamps": {**msg.header.get("stamps", {}), "received": received_ns},
                         "arrays": [a.copy() for a in msg.arrays] if forward_hull else []}
                frame = int(msg.header.get("frame", msg.seq))
                tracked_before = stream.tracker is not None
                refit_before = (stream.refit_status, len(stream.refit_outcomes))
                publish(stream.push(frame, msg.t_ns, voxels, colours,
                                    dict(msg.header.get("ms", {})), extra,
                                    msg.header.get("cameras") if rig is not None else None))
                if (stream.refit_status, len(stream.refit_outcomes)) != refit_before:
                    log_refit(stream)
                if tracked_before and voxels is not None:
                    # This thread's CPU time: what tracking costs, whatever else shares the
                    # core (the wall-clock ``track`` ms include waiting for it).
                    track_cpu_ms.append((time.thread_time() - c0) * 1e3)
                rt.heartbeat.processed((time.perf_counter() - t0) * 1e3)
            rt.heartbeat.beat(send_dropped=sender.dropped,
                              untracked_init=stream.untracked_init if stream else 0,
                              init_s=sum(stream.init_seconds) if stream else 0.0,
                              track_cpu_ms=(float(np.median(track_cpu_ms))
                                            if track_cpu_ms else 0.0))
        return rt.stop.exit_status
    finally:
        if stream is not None:
            stream.close()  # a live shape refit's process ends with the tracker
        rt.close()


__all__ = ["INIT_NICENESS", "lower_thread_priority", "main", "pipeline_settings", "warm_up"]
