"""The reconstruction worker: ``mask/<cam>`` sets in, ``hull`` out.

Subscribes to: ``mask/<cam>`` and ``control`` on a PULL socket bound at
``[endpoints].masks`` (every segmentation worker connects to it).
Publishes: ``hull`` (surface voxel centres and, with colour on, their colours) on a PUSH
socket connected to the tracker's ``[endpoints].hull``; ``control`` ``eos`` once every set
before it is out; ``stats`` (``completed``, ``incomplete``, ``dropped``, ``late``).

Mask sets are assembled by ``seq`` (:class:`MaskSets`, no ZeroMQ in it) and passed on in
``seq`` order, so the incremental hull sees the frames in order even when several
segmentation workers finish them out of order. A set that still misses a camera
``[sync].timeout_ms`` after its first mask arrived, or at once when a later frame of each
missing camera has arrived (a camera's frames arrive in order, so the missing ones will not
come), is completed without it (the hull keeps
that camera's previous mask; ``[sync].missing = "complete"``, at least
``[sync].min_cameras``) or passed on as dropped; both are counted. Live, an incomplete set
(complete or not) is dropped at once when a newer set is already complete (``stale``,
drop-oldest). With
back-pressure
(``replay --pace fast``) nothing is missing unless a worker died, so a set only times out
once a newer set has arrived as well, and after at least ``FAST_TIMEOUT_S``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zmq

from service import wire
from service.config import ServiceConfig
from service.lifecycle import WorkerRuntime
from service.transport import Sender

#: Fewest seconds a set waits for a missing camera under back-pressure (replay fast).
FAST_TIMEOUT_S = 3.0


@dataclass
class MaskSet:
    """The masks of one ``seq`` received so far."""

    seq: int
    first_seen: float
    messages: dict[str, wire.Message] = field(default_factory=dict)


@dataclass
class Ready:
    """A set to pass on: complete, completed without some cameras, or dropped."""

    seq: int
    messages: dict[str, wire.Message]
    missing: list[str]
    dropped: bool


class MaskSets:
    """Assembles per-camera messages into sets by ``seq`` and releases them in order.

    Parameters
    ----------
    cameras : list of str
    timeout_s : float
        How long a set may wait for its missing cameras.
    complete_missing : bool
        Pass a timed-out set on without its missing cameras (else as dropped).
    min_cameras : int
        Fewest cameras a completed set needs (fewer: dropped).
    need_newer : bool
        Only time a set out once a newer set has started (back-pressure mode).
    skip_stale : bool
        Live drop-oldest: a set is dropped at once (counted ``stale``) when a newer set is
        already complete: its hull would only delay the newer one's (the incremental hull
        does not need every frame).
    """

    def __init__(self, cameras: list[str], timeout_s: float, complete_missing: bool,
                 min_cameras: int, need_newer: bool, skip_stale: bool = False) -> None:
        self.cameras = list(cameras)
        self.timeout_s = timeout_s
        self.complete_missing = complete_missing
        self.min_cameras = min(min_cameras, len(cameras))
        self.need_newer = need_newer
        self.skip_stale = skip_stale
        self.stale = 0
        self.sets: dict[int, MaskSet] = {}
        self.newest: dict[str, int] = {}
        self.last_released = -1
        self.completed = 0
        self.incomplete = 0
        self.dropped = 0
        self.late = 0

    def add(self, msg: wire.Message, now: float) -> None:
        """File one ``mask/<cam>`` message (a message for a released seq counts as late)."""
        if msg.seq <= self.last_released:
            self.late += 1
            return
        cam = str(msg.header["camera"])
        s = self.sets.setdefault(msg.seq, MaskSet(msg.seq, now))
        s.messages[cam] = msg
        self.newest[cam] = max(self.newest.get(cam, -1), msg.seq)

    def release(self, now: float, final: bool = False) -> list[Ready]:
        """The sets that can go, oldest first. ``final``: the stream ended, nothing newer."""
        out = []
        while self.sets:
            seq = min(self.sets)
            s = self.sets[seq]
            missing = [c for c in self.cameras if c not in s.messages]
            if self.skip_stale and any(
                    len(t.messages) == len(self.cameras) for q, t in self.sets.items()
                    if q > seq):
                self.stale += 1
                self.dropped += 1
                del self.sets[seq]
                self.last_released = seq
                out.append(Ready(seq, s.messages, missing, True))
                continue
            if missing:
                # A camera's frames arrive in order (one grabber thread, one owning
                # segmentation worker, FIFO sockets): once a later frame of every missing
                # camera is here, the missing ones are gone and waiting is pointless.
                gone = all(self.newest.get(c, -1) > seq for c in missing)
                waited = now - s.first_seen >= self.timeout_s
                newer = len(self.sets) > 1 or final
                if not gone and (not waited or (self.need_newer and not newer)):
                    break
                dropped = not self.complete_missing or len(s.messages) < self.min_cameras
                if dropped:
                    self.dropped += 1
                else:
                    self.incomplete += 1
            else:
                dropped = False
                self.completed += 1
            del self.sets[seq]
            self.last_released = seq
            out.append(Ready(seq, s.messages, missing, dropped))
        return out


def main(config: ServiceConfig, args: argparse.Namespace) -> int:
    """Run the reconstructor."""
    from service.calibration import Rig
    from workers.reconstruction import HullReconstructor, SurfaceTexturer, VoxelGrid, hull_min_views

    live = config.live
    hwm = config.transport.hwm_live if live else config.transport.hwm_fast
    rt = WorkerRuntime(config.endpoints.status, "reconstruction", "hull",
                       config.supervisor.heartbeat_s)
    try:
        # Live, room for two sets per queue side: the drop-oldest decision is taken here by
        # whole sets (MaskSets.skip_stale) rather than by a full queue, mask by mask.
        pull = rt.socket(zmq.PULL, config.endpoints.masks, bind=True,
                         hwm=hwm * max(1, len(config.cameras)) * (2 if live else 1))
        # Live: the link into the tracker (the slowest stage) holds one hull and small kernel
        # buffers, so that the tracker's drain finds the newest hull, not one frames old.
        push = rt.socket(zmq.PUSH, config.endpoints.hull, bind=False, hwm=1 if live else hwm)
        if live:
            push.setsockopt(zmq.SNDBUF, 65536)
        sender = Sender(push, live, rt.stop)
        if config.rig is not None:
            rig = Rig.load(config.rig)
        else:
            from service.take import Take

            with Take.open(config.take) as take:  # type: ignore[arg-type]
                rig = take.rig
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
        sets = MaskSets(names, timeout_s,
                        config.sync.missing == "complete", config.sync.min_cameras,
                        need_newer=not live, skip_stale=live)
        voxel_size = float(grid.voxel_size)
        eos: wire.Message | None = None
        rt.heartbeat.beat("ready")
        source = config.endpoints.masks
        while not rt.stop():
            if pull.poll(10):
                while True:
                    try:
                        msg = wire.recv(pull, zmq.NOBLOCK, source)
                    except zmq.Again:
                        break
                    if msg.topic == "control":
                        if msg.header.get("command") == "eos" and eos is None:
                            eos = msg
                        continue
                    sets.add(msg, time.monotonic())
            final = eos is not None
            for ready in sets.release(time.monotonic(), final=final):
                _emit(ready, list(rig), hull, texturer, sender, voxel_size, rt)
            if eos is not None and not sets.sets:
                last = int(eos.header.get("last_seq", -1))
                if sets.last_released >= last or final:
                    sender.send("control", eos.header, must_arrive=True)
                    rt.heartbeat.beat("done")
                    eos = None
            rt.heartbeat.beat(completed=sets.completed, incomplete=sets.incomplete,
                              set_dropped=sets.dropped, stale=sets.stale, late=sets.late,
                              send_dropped=sender.dropped)
        return rt.stop.exit_status
    finally:
        rt.close()


def _emit(ready: Ready, order: list[str], hull: Any, texturer: Any, sender: Sender,
          voxel_size: float, rt: WorkerRuntime) -> None:
    # In rig order, whatever order they arrived in: the incremental update's order decides
    # the order of the surface voxels, and with it the tracker's samples.
    msgs = {cam: ready.messages[cam] for cam in order if cam in ready.messages}
    t_ns = min((m.t_ns for m in msgs.values()), default=time.time_ns())
    frame = next((int(m.header.get("frame", m.seq)) for m in msgs.values()), ready.seq)
    segment_ms = max((float(m.header.get("ms", {}).get("segment", 0.0)) for m in msgs.values()),
                     default=0.0)
    stamps = [m.header.get("stamps", {}) for m in msgs.values()]
    header: dict[str, Any] = {"seq": ready.seq, "t_ns": t_ns, "frame": frame,
                              "cameras": sorted(msgs), "missing": ready.missing,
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


__all__ = ["MaskSet", "MaskSets", "Ready", "main"]
