"""The segmentation worker: ``frame/<cam>`` in, ``mask/<cam>`` out.

Subscribes to: ``frame/<cam>`` of the cameras it owns, from every grabber endpoint (a DEALER
with the identity ``seg<index>``, connected to the grabbers' ROUTERs; see
:func:`service.transport.camera_worker`), and ``control`` (forwarded).
Publishes: ``mask/<cam>`` on a PUSH socket connected to the reconstructor's
``[endpoints].masks``: the uint8 0/1 silhouette and, when the tracker uses colour, the image
(passed on zero-copy); ``stats`` on the status stream.

Background: a replay uses the take's empty-scene images; live cameras use their first
``BACKGROUND_FRAMES`` frames (the scene must be empty at start-up).

Live mode drains the queue before each frame and keeps the newest frame set of its cameras
(and newer frames): older frames are dropped by whole sets, never one camera's frame alone,
so the sets that go on are complete (:func:`service.transport.drop_stale_sets`; counted);
``--pace fast`` processes everything (back-pressure).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import zmq

from service import wire
from service.config import ServiceConfig
from service.lifecycle import WorkerRuntime, log
from service.transport import Sender, camera_worker, receive_batch, worker_identity

#: Frames per live camera averaged into its background model.
BACKGROUND_FRAMES = 20


def main(config: ServiceConfig, args: argparse.Namespace) -> int:
    """Run one segmentation worker (``args.index`` names it)."""
    from workers.segmentation import BackgroundModel, CollinearitySegmenter

    live = config.live
    hwm = config.transport.hwm_live if live else config.transport.hwm_fast
    name = f"seg{args.index or 0}"
    rt = WorkerRuntime(config.endpoints.status, "segmentation", name,
                       config.supervisor.heartbeat_s)
    try:
        # A DEALER with a fixed identity: grabbers route this worker's cameras to it.
        pull = rt.ctx.socket(zmq.DEALER)
        pull.setsockopt(zmq.IDENTITY, worker_identity(args.index or 0))
        pull.setsockopt(zmq.LINGER, 0)
        # Live, room for 2 * hwm_live frame sets of this worker's cameras: a full queue
        # makes the grabber drop single camera frames (and break sets up); this worker
        # drains its queue before each batch and drops whole sets itself (drop_stale_sets),
        # so the room costs no latency.
        mine = [c for c in config.camera_names
                if camera_worker(config.camera_names, c, config.segmentation_workers)
                == (args.index or 0)]
        set_hwm = 2 * hwm * max(1, len(mine)) if live else hwm
        pull.setsockopt(zmq.RCVHWM, set_hwm)
        pull.setsockopt(zmq.SNDHWM, hwm)
        for endpoint in config.frame_endpoints():
            pull.connect(endpoint)
        rt._sockets.append(pull)
        push = rt.socket(zmq.PUSH, config.endpoints.masks, bind=False, hwm=set_hwm)
        sender = Sender(push, live, rt.stop)
        segmenters: dict[str, Any] = {}
        pending_backgrounds: dict[str, list[np.ndarray]] = {}
        # Live: drop whole frame sets of this worker's cameras, never one camera's frame.
        reached: dict[str, int] = {}
        if config.mode == "replay":
            from service.take import Take

            with Take.open(config.take) as take:  # type: ignore[arg-type]
                for cam in mine:
                    backgrounds = take.backgrounds(cam)
                    segmenters[cam] = CollinearitySegmenter(
                        BackgroundModel.from_images(backgrounds, name=cam))
                    # Compiles the kernels now, not on the first frame; then reset, so the
                    # model's own adaptation starts from the same state as ``track``.
                    CollinearitySegmenter(BackgroundModel.from_images(
                        backgrounds, name=cam)).segment(backgrounds[0])
        rt.heartbeat.beat("ready")
        source = "frames"
        while not rt.stop():
            batch = receive_batch(pull, rt.heartbeat, live, source, sets=(reached, mine))
            if batch is None:
                continue
            for msg in batch:
                if msg.topic == "control":
                    # Which worker passed it on: the reconstructor waits for each camera's.
                    sender.send(msg.topic, {**msg.header, "worker": args.index or 0},
                                msg.arrays, must_arrive=True)
                    continue
                cam = str(msg.header.get("camera", msg.topic.partition("/")[2]))
                image = msg.arrays[0] if msg.arrays else None
                if image is None or image.ndim != 3:
                    raise wire.WireError(f"{source} {msg.topic!r}", "no (H, W, 3) image")
                t0 = time.perf_counter()
                seg = segmenters.get(cam)
                if seg is None:
                    frames = pending_backgrounds.setdefault(cam, [])
                    frames.append(image.copy())
                    if len(frames) >= BACKGROUND_FRAMES:
                        segmenters[cam] = CollinearitySegmenter(
                            BackgroundModel.from_images(frames, name=cam))
                        del pending_backgrounds[cam]
                        log("segmentation", f"{name}: background of {cam} from "
                            f"{len(frames)} frames")
                    continue
                mask = seg.segment(image)
                ms = (time.perf_counter() - t0) * 1e3
                arrays = [mask.view(np.uint8) if mask.dtype == np.bool_ else mask]
                if config.tracker.colour:
                    arrays.append(image)
                stamps = {"grab": int(msg.header.get("grab_ns", msg.t_ns)),
                          "segment": time.time_ns()}
                header = {"seq": msg.seq, "t_ns": msg.t_ns, "camera": cam,
                          "frame": msg.header.get("frame", msg.seq), "ms": {"segment": ms},
                          "stamps": stamps}
                sender.send(f"mask/{cam}", header, arrays)
                rt.heartbeat.processed(ms)
            rt.heartbeat.beat(send_dropped=sender.dropped)
        return rt.stop.exit_status
    finally:
        rt.close()


__all__ = ["main"]
