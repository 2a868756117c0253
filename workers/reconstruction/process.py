"""The reconstruction worker: ``mask/<cam>`` sets in, ``hull`` out.

Subscribes to: ``mask/<cam>`` and ``control`` on a PULL socket bound at
``[endpoints].masks`` (every segmentation worker connects to it).
Publishes: ``hull`` (surface voxel centres and, with colour on, their colours) on a PUSH
socket connected to the tracker's ``[endpoints].hull``; ``control`` ``eos`` once every set
before it is out; ``stats`` (``completed``, ``incomplete``, ``dropped``, ``late``).

Mask sets are assembled by ``seq`` (:class:`workers.grabber.sync.FrameSetMatcher`, pure,
its rules unit-tested there) and passed on in ``seq`` order, so the incremental hull sees
the frames in order even when several segmentation workers finish them out of order. A set
that still misses a camera ``[sync].timeout_ms`` after its first mask arrived, or at once
when a later frame of each missing camera has arrived (a camera's frames arrive in order:
one owning segmentation worker, FIFO sockets), is completed without it (the hull keeps that
camera's previous mask; ``[sync].missing = "complete"``, at least ``[sync].min_cameras``) or
passed on as dropped; both are counted. Live, every set older than the newest complete set
of a batch is dropped at once (``stale``, drop-oldest:
:func:`workers.grabber.sync.keep_newest_complete`). With back-pressure (``replay --pace
fast``) nothing is missing unless a worker died, and the restarted worker's later frames
make the set final, so a set times out only once the stream ended (``timeout_needs_end``),
and after at least ``FAST_TIMEOUT_S``. The stream ends when the ``eos`` of every camera's
owning segmentation worker came (:func:`service.transport.eos_cameras`): its masks are
then all in, and the sets still missing one are final at once. On a loaded machine one
worker can run seconds behind another; ending at the first worker's ``eos``, or timing a
set out because a newer one began, completed sets without the slow worker's cameras. A mask
from a camera that is not configured is a wire error.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import zmq

from service import wire
from service.config import ServiceConfig, service_rig
from service.lifecycle import WorkerRuntime, log
from service.transport import Sender, eos_cameras
from workers.grabber.sync import FrameSetMatcher, MatchedSet, keep_newest_complete

#: Fewest seconds a set waits for a missing camera under back-pressure (replay fast).
FAST_TIMEOUT_S = 3.0

#: Seconds after the first ``eos`` the other cameras' owners have to forward theirs; past
#: that (a segmentation worker died holding it) the stream ends with the sets' timeouts.
EOS_WAIT_S = 30.0


def main(config: ServiceConfig, args: argparse.Namespace) -> int:
    """Run the reconstructor."""
    from workers.reconstruction import HullReconstructor, SurfaceTexturer, VoxelGrid, hull_min_views

    live = config.live
    hwm = config.transport.hwm_live if live else config.transport.hwm_fast
    rt = WorkerRuntime(config.endpoints.status, "reconstruction", "hull",
                       config.supervisor.heartbeat_s)
    try:
        # Live, room for two sets per queue side: the drop-oldest decision is taken here by
        # whole sets (keep_newest_complete) rather than by a full queue, mask by mask.
        pull = rt.socket(zmq.PULL, config.endpoints.masks, bind=True,
                         hwm=hwm * max(1, len(config.cameras)) * (2 if live else 1))
        # Live: the link into the tracker (the slowest stage) holds one hull and small kernel
        # buffers, so that the tracker's drain finds the newest hull, not one frames old.
        push = rt.socket(zmq.PUSH, config.endpoints.hull, bind=False, hwm=1 if live else hwm)
        if live:
            push.setsockopt(zmq.SNDBUF, 65536)
        sender = Sender(push, live, rt.stop)
        rig = service_rig(config)
        assert rig is not None  # complete_config: replay has a take, live a rig file
        names = config.camera_names
        assert config.volume.min is not None and config.volume.max is not None
        grid = VoxelGrid(config.volume.min, config.volume.max, config.volume.resolution)
        hull = HullReconstructor.for_rig(
            rig, grid, config.volume.footprint, fov=config.volume.fov,
            min_views=hull_min_views(config.volume.min_views, len(rig)))
        texturer = SurfaceTexturer(rig, grid) if config.tracker.colour else None
        # Compile the kernels before the first frame (empty masks leave the hull as it is).
        empty = {n: np.zeros((rig[n].size[1], rig[n].size[0]), np.uint8) for n in names}
        hull.update(empty)
        if texturer is not None:
            surface = hull.surface()
            texturer.texture(surface.indices, {n: np.zeros((*m.shape, 3), np.uint8)
                                               for n, m in empty.items()}, empty,
                             faces=surface.faces)
        # With back-pressure a set is only incomplete when a worker died: wait longer
        # before giving its missing cameras up (a loaded machine can be slow).
        timeout_s = config.sync.timeout_ms / 1e3 if live else max(config.sync.timeout_ms / 1e3,
                                                                  FAST_TIMEOUT_S)
        sets: FrameSetMatcher[wire.Message] = FrameSetMatcher(
            names, timeout_s, "complete" if config.sync.missing == "complete" else "drop",
            min(config.sync.min_cameras, len(names)),
            timeout_needs_end=not live)
        counts = {"completed": 0, "incomplete": 0, "set_dropped": 0, "stale": 0}
        voxel_size = float(grid.voxel_size)
        eos: wire.Message | None = None
        # The cameras whose owning segmentation worker forwarded the end of the stream, and
        # when the first eos came; None once the matcher was told.
        ended: set[str] | None = set()
        first_eos_s = 0.0
        rt.heartbeat.beat("ready")
        source = config.endpoints.masks
        while not rt.stop():
            batch: list[MatchedSet[wire.Message]] = []
            if pull.poll(10):
                while True:
                    try:
                        msg = wire.recv(pull, zmq.NOBLOCK, source)
                    except zmq.Again:
                        break
                    if msg.topic == "control":
                        if msg.header.get("command") == "eos":
                            if eos is None:
                                eos, first_eos_s = msg, time.monotonic()
                            if ended is not None:
                                ended |= eos_cameras(msg.header, names,
                                                     config.segmentation_workers)
                        continue
                    camera = str(msg.header.get("camera"))
                    if camera not in sets.cameras:
                        raise wire.WireError(f"{source} {msg.topic!r}",
                                             f"camera {camera!r} is not configured")
                    batch += sets.add(camera, msg.seq, msg)
            if eos is not None and ended is not None:
                if ended >= set(names):
                    # Every camera's masks are in: what still misses one never gets it.
                    batch += sets.flush()
                    ended = None
                elif time.monotonic() - first_eos_s > EOS_WAIT_S:
                    log("reconstruction", f"no end of stream from the workers of "
                        f"{sorted(set(names) - ended)} {EOS_WAIT_S:.0f} s after the first: "
                        f"ending it", 4)
                    batch += sets.end_stream()
                    ended = None
            batch += sets.poll()
            if live:
                batch, stale = keep_newest_complete(batch)
                counts["stale"] += stale
            for ready in batch:
                counts["set_dropped" if ready.dropped else
                       "completed" if ready.complete else "incomplete"] += 1
                _emit(ready, list(rig), hull, texturer, sender, voxel_size, rt)
            if eos is not None and not sets.pending:
                sender.send("control", eos.header, must_arrive=True)
                rt.heartbeat.beat("done")
                eos = None
            rt.heartbeat.beat(completed=counts["completed"], incomplete=counts["incomplete"],
                              set_dropped=counts["set_dropped"], stale=counts["stale"],
                              late=sets.counts["late"], send_dropped=sender.dropped)
        return rt.stop.exit_status
    finally:
        rt.close()


def _emit(ready: MatchedSet[wire.Message], order: list[str], hull: Any, texturer: Any,
          sender: Sender, voxel_size: float, rt: WorkerRuntime) -> None:
    # In rig order, whatever order they arrived in: the incremental update's order decides
    # the order of the surface voxels, and with it the tracker's samples.
    msgs = {cam: ready.items[cam] for cam in order if cam in ready.items}
    t_ns = min((m.t_ns for m in msgs.values()), default=time.time_ns())
    frame = next((int(m.header.get("frame", m.seq)) for m in msgs.values()), ready.seq)
    segment_ms = max((float(m.header.get("ms", {}).get("segment", 0.0)) for m in msgs.values()),
                     default=0.0)
    stamps = [m.header.get("stamps", {}) for m in msgs.values()]
    header: dict[str, Any] = {"seq": ready.seq, "t_ns": t_ns, "frame": frame,
                              "cameras": sorted(msgs), "missing": list(ready.missing),
                              "voxel_size": voxel_size}
    if ready.dropped:
        header["dropped"] = True
        header["ms"] = {"segment": segment_ms}
        sender.send("hull", header)
        rt.heartbeat.dropped += 1
        return
    assembled_ns = time.time_ns()
    t0 = time.perf_counter()
    masks = {cam: m.arrays[0] for cam, m in msgs.items()}
    hull.update(masks)
    surface = hull.surface()
    t1 = time.perf_counter()
    arrays = [surface.positions]
    if texturer is not None:
        images = {cam: m.arrays[1] for cam, m in msgs.items() if len(m.arrays) > 1}
        arrays.append(texturer.texture(surface.indices, images, masks,
                                       faces=surface.faces).colors)
    t2 = time.perf_counter()
    header["ms"] = {"segment": segment_ms, "reconstruct": (t1 - t0) * 1e3,
                    "texture": (t2 - t1) * 1e3}
    # When the last camera's frame left the grabber and its mask the segmentation: the
    # set waited for the slowest; when the set was released here (queueing and waiting for
    # missing cameras end), then when the hull left.
    header["stamps"] = {"grab": max((int(x.get("grab", 0)) for x in stamps), default=0),
                        "segment": max((int(x.get("segment", 0)) for x in stamps), default=0),
                        "assembled": assembled_ns, "reconstruct": time.time_ns()}
    sender.send("hull", header, arrays)
    rt.heartbeat.processed((t2 - t0) * 1e3)


__all__ = ["main"]
