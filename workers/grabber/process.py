"""The grabber process: cameras in, ``frame/<cam>`` messages out.

Subscribes to: nothing (its cameras, through :func:`workers.grabber.sources.make_source`).
Publishes: ``frame/<cam>`` on a ROUTER socket bound at the camera's endpoint (``endpoint``
of the camera, default ``[endpoints].frames``), each camera to the segmentation worker that
owns it (:func:`service.transport.camera_worker`: the same worker always, so its background
model sees every frame of that camera in order); ``control`` ``eos`` to every worker at
the end of a replay; ``stats`` on the status stream.

One process serves all cameras of an endpoint, one thread per camera. On a 2-core machine a
process per camera would add a Python interpreter, a ZeroMQ context and a socket per camera
for work that is mostly waiting on the device or decoding in OpenCV (which releases the GIL),
so threads overlap it as well as processes would. The threads hand frames to the sending
thread through a small queue (no copy; ZeroMQ sockets are not thread-safe, so only one
thread sends).

Recording (``[outputs].record_take``, ``--record-take DIR``): :class:`TakeRecorder` writes
the raw frames as a take from here, where they already are -- a dedicated recorder process
would need every image sent to it once more over a socket. The camera threads hand each
grabbed frame to the recorder's thread as well (the same array, no copy), before the
drop-oldest queue, so the take has what the cameras delivered even when the pipeline drops.

Pacing: ``replay --pace fast`` blocks on a full queue (back-pressure from the pipeline
reaches the reading threads); live cameras and ``--pace realtime`` never block: when the
queue is full the oldest frame is dropped and counted.

Software trigger: the cameras with ``trigger = "software"`` are fired by one trigger clock
(:class:`workers.grabber.trigger.SoftwareTrigger`) at their ``fps``, all together; a frame's
``seq`` is the index of the trigger it answers, so the sets match by ``seq`` downstream as
with a hardware trigger (matched by the camera's frame counter where it has one, else by
times). Triggers without a frame (``trigger_timeouts``), frames without a trigger
(``trigger_unmatched``) and frames the counter put on their trigger although they came late
(``trigger_late_frames``) are counted in the stats.

Resuming after a crash (under a supervisor, which sets ``HULLTRACK_RUN_DIR``): the index of
every frame is written to ``RUN_DIR/progress-<cameras>`` (:class:`SentFrames`) *before* the
frame is sent, and a restarted grabber starts each replayed camera after its last written
index. A frame is therefore never sent twice; the frames the killed process had sent but
ZeroMQ had not delivered yet (at most a queue's depth per camera) are lost, and written to
poses.jsonl as dropped. Live cameras count ``seq`` from their first frame again: a
restarted grabber adds the old last index + 1, so that downstream, which releases sets in
``seq`` order, does not take the new frames for late ones.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import queue
import shutil
import struct
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from service.config import CameraConfig, ServiceConfig
from service.errors import InputError
from service.lifecycle import RUN_DIR_ENV, WorkerRuntime, log
from service.transport import (
    RoutedSender,
    bind_monitored,
    camera_worker,
    wait_for_peers,
    worker_identity,
)

_EOF = object()

#: A software-triggered camera that answered none of its triggers for this long fails the
#: grabber (exit 1: the supervisor restarts it), as a camera that stopped delivering.
TRIGGER_FAIL_S = 5.0


def _spec(config: ServiceConfig, camera: CameraConfig) -> dict[str, Any]:
    spec = camera.spec()
    if camera.backend == "replay":
        spec["pace"] = config.pace if config.mode == "replay" else "realtime"
        if config.take is not None:
            spec["take"] = str(config.take)
    return spec


class TakeRecorder:
    """Writes grabbed frames as a take (docs/formats.md): a live session replayed later.

    ``DIR/rig.toml`` (the service's rig), ``DIR/take.toml`` (fps, frames, volume),
    ``DIR/video/<cam>.avi`` (MJPG, ``cv2.VideoWriter``) and the backgrounds the segmentation
    used: a replay's own background images, or a live camera's first
    ``BACKGROUND_FRAMES`` frames (``DIR/background/<cam>/NNN.png``), which the segmentation
    averages into its model.

    Frames are matched into sets by ``seq`` on the recorder's own thread (MJPEG encoding
    releases the GIL). A set is written once complete; a set still missing a camera when a
    later set completes (or more than ``max_pending`` sets wait) is written with that
    camera's previous frame repeated (``filled``), or skipped when the camera has no frame
    yet (``skipped``): every video then has the same number of frames, as a take needs.

    Parameters
    ----------
    folder : Path
        The take folder to write (created; existing videos are replaced).
    cameras : list of str
        The cameras of this grabber, in rig order.
    rig : Path or Rig
        The rig file to copy, or a rig to save.
    fps : float or None
        Frames per second of the take; None: measured from the capture times.
    volume : tuple or None
        ((min x, y, z), (max x, y, z)) world metres, for ``take.toml``.
    backgrounds : dict or None
        Background images (H, W, 3) uint8 BGR per camera (a replay's); None: live, the
        first frames of each camera.
    live : bool
        A full queue drops the frame (counted) instead of blocking the camera thread.
    """

    def __init__(self, folder: Path, cameras: list[str], rig: Any, fps: float | None,
                 volume: tuple[Any, Any] | None, backgrounds: dict[str, list[Any]] | None,
                 live: bool, background_frames: int = 20, max_pending: int = 8) -> None:
        from service.calibration import write_toml

        self.folder = Path(folder)
        self.cameras = list(cameras)
        self.fps = fps
        self.volume = volume
        self.live = live
        self.background_frames = background_frames
        self.max_pending = max_pending
        self.frames = self.filled = self.skipped = self.dropped = 0
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=4 * len(self.cameras))
        self._pending: dict[int, dict[str, Any]] = {}
        self._last: dict[str, Any] = {}
        self._writers: dict[str, Any] = {}
        self._first_t_ns: int | None = None
        self._last_t_ns: int | None = None
        self._background_count = dict.fromkeys(self.cameras, 0)
        self._closed = False
        self._written_seq = -1
        self._write_toml = write_toml
        (self.folder / "video").mkdir(parents=True, exist_ok=True)
        (self.folder / "background").mkdir(exist_ok=True)
        if isinstance(rig, str | Path):
            shutil.copyfile(rig, self.folder / "rig.toml")
        else:
            rig.save(self.folder / "rig.toml")
        if backgrounds is not None:
            for cam in self.cameras:
                self._write_backgrounds(cam, backgrounds[cam])
            self._background_count = dict.fromkeys(self.cameras, background_frames)
        self._write_take_toml()
        self._thread = threading.Thread(target=self._run, name="record-take", daemon=True)
        self._thread.start()

    def _write_backgrounds(self, cam: str, images: list[Any]) -> None:
        import cv2

        if len(images) == 1:
            cv2.imwrite(str(self.folder / "background" / f"{cam}.png"), images[0])
            return
        folder = self.folder / "background" / cam
        folder.mkdir(exist_ok=True)
        for i, img in enumerate(images):
            cv2.imwrite(str(folder / f"{i:03d}.png"), img)

    def _write_take_toml(self) -> None:
        fps = self.fps
        if fps is None:
            span = (self._last_t_ns or 0) - (self._first_t_ns or 0)
            fps = (self.frames - 1) / (span / 1e9) if self.frames > 1 and span > 0 else 30.0
        tables = {}
        if self.volume is not None:
            tables["volume"] = {"min": [float(v) for v in self.volume[0]],
                                "max": [float(v) for v in self.volume[1]]}
        self._write_toml(self.folder / "take.toml", tables,
                         {"fps": float(fps), "frames": self.frames,
                          "source": "hulltrack --record-take", "filled": self.filled,
                          "skipped": self.skipped, "record_dropped": self.dropped})

    def put(self, frame: Any, stopping: threading.Event) -> None:
        """Hand over one grabbed frame (blocks in replay --pace fast: nothing is lost)."""
        if self.live:
            try:
                self._queue.put_nowait(frame)
            except queue.Full:
                self.dropped += 1
            return
        while not stopping.is_set():
            try:
                self._queue.put(frame, timeout=0.1)
                return
            except queue.Full:
                continue

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            self._add(item)

    def _add(self, frame: Any) -> None:
        import cv2

        cam = frame.camera
        if self._background_count[cam] < self.background_frames:
            folder = self.folder / "background" / cam
            folder.mkdir(exist_ok=True)
            cv2.imwrite(str(folder / f"{self._background_count[cam]:03d}.png"), frame.image)
            self._background_count[cam] += 1
        seq = int(frame.seq)
        if seq <= self._written_seq:
            return  # its set is already written (or skipped)
        self._pending.setdefault(seq, {})[cam] = frame
        if len(self._pending[seq]) == len(self.cameras):
            for older in sorted(s for s in self._pending if s <= seq):
                self._write_set(self._pending.pop(older))
        while len(self._pending) > self.max_pending:
            self._write_set(self._pending.pop(min(self._pending)))

    def _write_set(self, frames: dict[str, Any]) -> None:
        import cv2

        self._written_seq = max(self._written_seq, int(next(iter(frames.values())).seq))
        missing = [c for c in self.cameras if c not in frames]
        if any(c not in self._last for c in missing):
            self.skipped += 1
            return
        self.filled += int(bool(missing))
        t_ns = int(next(iter(frames.values())).t_ns)
        self._first_t_ns = t_ns if self._first_t_ns is None else self._first_t_ns
        self._last_t_ns = t_ns
        for cam in self.cameras:
            image = frames[cam].image if cam in frames else self._last[cam]
            self._last[cam] = image
            writer = self._writers.get(cam)
            if writer is None:
                h, w = image.shape[:2]
                writer = cv2.VideoWriter(str(self.folder / "video" / f"{cam}.avi"),
                                         cv2.VideoWriter.fourcc(*"MJPG"), self.fps or 30.0,
                                         (w, h))
                if not writer.isOpened():
                    raise InputError(self.folder / "video", "cannot write an MJPG video here")
                writer.set(cv2.VIDEOWRITER_PROP_QUALITY, 95)
                self._writers[cam] = writer
            writer.write(np.ascontiguousarray(image))
        self.frames += 1

    def stats(self) -> dict[str, Any]:
        """Counters for the heartbeat."""
        return {"record_frames": self.frames, "record_filled": self.filled,
                "record_skipped": self.skipped, "record_dropped": self.dropped}

    def close(self) -> None:
        """Write what is pending, close the videos and write ``take.toml`` (idempotent)."""
        if self._closed:
            return
        self._closed = True
        # The thread takes everything queued before this marker.
        self._queue.put(None)
        self._thread.join()
        for seq in sorted(self._pending):
            self._write_set(self._pending.pop(seq))
        for writer in self._writers.values():
            writer.release()
        self._write_take_toml()


def _make_recorder(config: ServiceConfig, names: list[str], take: Any) -> TakeRecorder | None:
    folder = config.outputs.record_take
    if folder is None:
        return None
    from workers.segmentation.process import BACKGROUND_FRAMES

    if take is not None:
        rig: Any = config.rig if config.rig is not None else take.path / "rig.toml"
        backgrounds: dict[str, list[Any]] | None = {n: take.backgrounds(n) for n in names}
        fps: float | None = float(take.fps)
    else:
        rig, backgrounds = config.rig, None
        rates = {config.camera(n).fps for n in names}
        fps = rates.pop() if len(rates) == 1 else None
    volume = ((config.volume.min, config.volume.max)
              if config.volume.min is not None and config.volume.max is not None else None)
    try:
        return TakeRecorder(folder, names, rig, fps, volume, backgrounds, config.live,
                            BACKGROUND_FRAMES)
    except OSError as exc:
        raise InputError(folder, f"cannot record the take: {exc.strerror or exc}") from None


class SentFrames:
    """The index of the last frame sent per camera, in a file that outlives the process.

    One little-endian int64 per camera (-1: none yet), overwritten in place with one
    ``pwrite`` per frame: what reached the file before a SIGKILL is kept (the page cache
    belongs to the kernel), so a restarted grabber knows where its predecessor stopped.

    Parameters
    ----------
    path : Path
        The file (created; an existing one of the same cameras is the predecessor's).
    cameras : list of str
    """

    _FORMAT = "<q"

    def __init__(self, path: Path, cameras: list[str]) -> None:
        self.path = Path(path)
        self.cameras = list(cameras)
        size = struct.calcsize(self._FORMAT)
        self._size = size
        previous = [-1] * len(self.cameras)
        with contextlib.suppress(OSError):
            data = self.path.read_bytes()
            if len(data) == size * len(self.cameras):
                previous = [struct.unpack_from(self._FORMAT, data, i * size)[0]
                            for i in range(len(self.cameras))]
        #: Camera -> the last index its predecessor sent (-1: none, or no predecessor).
        self.previous = dict(zip(self.cameras, previous, strict=True))
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        for i, last in enumerate(previous):
            os.pwrite(self._fd, struct.pack(self._FORMAT, last), i * size)
        self._index = {c: i for i, c in enumerate(self.cameras)}

    @property
    def resumed(self) -> bool:
        """Whether a predecessor sent frames."""
        return any(v >= 0 for v in self.previous.values())

    def sending(self, camera: str, seq: int) -> None:
        """Record that frame ``seq`` of ``camera`` is being sent (call before sending)."""
        os.pwrite(self._fd, struct.pack(self._FORMAT, int(seq)),
                  self._index[camera] * self._size)

    def close(self) -> None:
        """Close the file (it stays, for a successor)."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class _CameraThread(threading.Thread):
    """Pulls frames from one source into the shared queue.

    ``trigger_log``: the camera is software-triggered; a frame's ``seq`` becomes the index
    of the trigger it answers (frames that answer none are discarded, counted there).
    ``seq_offset`` is added to every ``seq`` (a restarted live grabber).
    ``trigger_fail_after`` consecutive unanswered triggers raise RuntimeError (the camera
    stopped delivering: the grabber fails and is restarted).
    """

    def __init__(self, source: Any, out: queue.Queue[Any], live: bool,
                 stopping: threading.Event, recorder: TakeRecorder | None = None,
                 trigger_log: Any = None, seq_offset: int = 0,
                 trigger_fail_after: int = 1 << 62) -> None:
        super().__init__(name=f"grab-{source.camera}", daemon=True)
        self.source = source
        self.recorder = recorder
        self.trigger_log = trigger_log
        self.trigger_fail_after = trigger_fail_after
        self.seq_offset = seq_offset
        self.out = out
        self.live = live
        self.stopping = stopping
        self.dropped = 0
        self.error: BaseException | None = None

    def _put(self, item: Any) -> None:
        if not self.live or item is _EOF:
            while not self.stopping.is_set():
                try:
                    self.out.put(item, timeout=0.1)
                    return
                except queue.Full:
                    continue
            return
        try:
            self.out.put_nowait(item)
        except queue.Full:
            # Drop-oldest: the sender is behind; the newest frame is the one worth sending.
            with contextlib.suppress(queue.Empty):
                self.out.get_nowait()
                self.dropped += 1
            with contextlib.suppress(queue.Full):
                self.out.put_nowait(item)

    def run(self) -> None:
        try:
            while not self.stopping.is_set():
                try:
                    frame = self.source.grab(0.2)
                except EOFError:
                    break
                if self.trigger_log is not None:
                    if frame is None:
                        self.trigger_log.expire(time.time_ns())
                        missed = self.trigger_log.consecutive_timeouts
                        if missed >= self.trigger_fail_after:
                            raise RuntimeError(f"[cameras.{self.source.camera}]: answered "
                                               f"none of its last {missed} software triggers")
                        continue
                    # The source's seq counts the camera's frames where it has a counter.
                    index = self.trigger_log.match(
                        frame.t_ns, frame.seq if frame.frame_id is not None else None)
                    if index is None:
                        continue
                    frame = dataclasses.replace(frame, seq=index)
                if frame is not None and self.seq_offset:
                    frame = dataclasses.replace(frame, seq=frame.seq + self.seq_offset)
                if frame is not None:
                    if self.recorder is not None:
                        self.recorder.put(frame, self.stopping)
                    self._put(frame)
        except BaseException as exc:  # reported by the main thread
            self.error = exc
        finally:
            self._put(_EOF)


def main(config: ServiceConfig, args: argparse.Namespace) -> int:
    """Run the grabber for ``args.camera`` (default: the cameras of ``[endpoints].frames``)."""
    from workers.grabber.sources import make_source

    groups = config.frame_endpoints()
    names = list(args.camera or groups.get(config.endpoints.frames, []))
    if not names:
        raise InputError(config.path or "config", "no camera for this grabber")
    endpoints = {(config.camera(n).endpoint or config.endpoints.frames) for n in names}
    if len(endpoints) != 1:
        raise InputError("--camera", "cameras of one grabber must share an endpoint")
    endpoint = endpoints.pop()
    live = config.live
    hwm = config.transport.hwm_live if live else config.transport.hwm_fast
    rt = WorkerRuntime(config.endpoints.status, "grabber", ",".join(names),
                       config.supervisor.heartbeat_s)
    stopping = threading.Event()
    threads: list[_CameraThread] = []
    recorder: TakeRecorder | None = None
    trigger: Any = None
    sent: SentFrames | None = None
    try:
        # Live: room for whole frame sets per segmentation worker (a ROUTER's SNDHWM is per
        # peer): hwm_live messages are half a 4-camera set, so a worker a few ms late made
        # this socket drop single camera frames and break sets up (docs/service.md, Measured).
        push, monitor = bind_monitored(rt.ctx, zmq.ROUTER, endpoint,
                                       hwm * len(names) if live else hwm)
        rt._sockets.append(push)
        sender = RoutedSender(push, live, rt.stop)
        n_workers = config.segmentation_workers
        owner = {n: worker_identity(camera_worker(config.camera_names, n, n_workers))
                 for n in names}

        def tick() -> bool:
            rt.heartbeat.beat()
            return rt.stop()

        # Frames must not be sent before the segmentation workers listen: a live sender
        # would drop them, and the replay start would be late for the first few.
        wait_for_peers(push, monitor, config.segmentation_workers, 30.0, tick)
        take = None
        if any(config.camera(n).backend == "replay" for n in names):
            from service.take import Take

            # One validated take shared by the replayed cameras (each reads its own files).
            take = Take.open(config.take)  # type: ignore[arg-type]
        run_dir = os.environ.get(RUN_DIR_ENV)
        if run_dir:
            try:
                sent = SentFrames(Path(run_dir) / f"progress-{','.join(names)}", names)
            except OSError as exc:  # the run folder is gone: the service is stopping
                log("grabber", f"no progress file in {run_dir}: {exc}", 4)
        previous = sent.previous if sent is not None else dict.fromkeys(names, -1)
        start_index = {n: previous[n] + 1 for n in names}
        # A restarted live grabber: seq goes on from where the old one stopped.
        live_offset = max(start_index.values()) if sent is not None and sent.resumed else 0
        if sent is not None and sent.resumed:
            log("grabber", "restarted: resuming after frame(s) " + ", ".join(
                f"{n} {previous[n]}" for n in names))
        # Replayed cameras: all frames due together (one shared start), soon; a resumed
        # one from its first frame not yet sent.
        start_ns = time.time_ns() + 100_000_000
        if take is not None:
            start_ns -= round(min(start_index.values()) * 1e9 / float(take.fps))
        sources = []
        for n in names:
            spec = _spec(config, config.camera(n))
            options: dict[str, Any] = ({"start_ns": start_ns, "take": take,
                                        "start_index": start_index[n]}
                                       if spec["backend"] == "replay" else {})
            sources.append(make_source(spec, n, **options))
        for src in sources:
            src.open()
        software = [src for src in sources if config.camera(src.camera).trigger == "software"]
        if software:
            from workers.grabber.trigger import SoftwareTrigger

            cam = config.camera(software[0].camera)
            assert cam.fps is not None  # checked with the config
            timeout = cam.trigger_timeout_ms
            trigger = SoftwareTrigger(software, cam.fps,
                                      timeout / 1e3 if timeout is not None else None)
        recorder = _make_recorder(config, names, take)
        if live:
            # Whatever camera delivers first goes first.
            shared: queue.Queue[Any] = queue.Queue(maxsize=2 * len(sources))
            queues = [shared] * len(sources)
        else:
            # Back-pressure: one queue per camera, sent in camera order, frame by frame, so
            # the cameras stay in lockstep and every mask set completes at once.
            queues = [queue.Queue(maxsize=2) for _ in sources]
        threads = [_CameraThread(src, q, live, stopping, recorder,
                                 trigger.logs.get(src.camera) if trigger is not None else None,
                                 0 if config.camera(src.camera).backend == "replay"
                                 else live_offset,
                                 max(5, math.ceil(TRIGGER_FAIL_S * trigger.fps))
                                 if trigger is not None else 1 << 62)
                   for src, q in zip(sources, queues, strict=True)]
        for t in threads:
            t.start()
        if trigger is not None:
            trigger.start()
            log("grabber", f"software trigger at {trigger.fps:g} fps: "
                + ", ".join(trigger.logs))
        rt.heartbeat.beat("running")
        open_queues = list(dict.fromkeys(map(id, queues)))
        by_id = {id(q): q for q in queues}
        remaining = {id(q): queues.count(q) for q in queues}
        last_seq = max(start_index.values()) - 1 if take is not None else live_offset - 1

        def extra() -> dict[str, Any]:
            out = recorder.stats() if recorder is not None else {}
            if trigger is not None:
                out.update(trigger.stats())
            return out

        def dropped() -> int:
            at_source = sum(int(src.stats().get("dropped", 0) or 0) for src in sources)
            return at_source + sum(t.dropped for t in threads) + sender.dropped

        turn = 0
        while open_queues and not rt.stop():
            qid = open_queues[turn % len(open_queues)]
            try:
                item = by_id[qid].get(timeout=0.1)
            except queue.Empty:
                if trigger is not None and trigger.error is not None:
                    raise trigger.error from None
                rt.heartbeat.dropped = dropped()
                rt.heartbeat.beat(**extra())
                continue
            if item is _EOF:
                failed = [t.error for t in threads if t.error is not None]
                if failed:
                    raise failed[0]  # at once: the other cameras cannot make up for it
                remaining[qid] -= 1
                if remaining[qid] == 0:
                    open_queues.remove(qid)
                continue
            turn += 1
            t0 = time.perf_counter()
            # ``frame`` is the set's index (``seq``, counted from the first frame), never the
            # camera's raw frame id: that starts anywhere (65000 on Aravis's fake camera) and
            # wraps, and the output writes a line for every frame number it skips.
            header = {"seq": int(item.seq), "t_ns": int(item.t_ns), "camera": item.camera,
                      "frame": int(item.seq), "grab_ns": time.time_ns()}
            if item.frame_id is not None:
                header["camera_frame"] = int(item.frame_id)
            if sent is not None:
                # Before the send: a frame recorded here and lost with the process is
                # dropped downstream; one sent but not recorded would be sent twice.
                sent.sending(item.camera, int(item.seq))
            sender.send(owner[item.camera], f"frame/{item.camera}", header, [item.image])
            last_seq = max(last_seq, int(item.seq))
            rt.heartbeat.processed((time.perf_counter() - t0) * 1e3)
            if rt.heartbeat.count % 16 == 0:
                rt.heartbeat.dropped = dropped()
            rt.heartbeat.beat(**extra())
        rt.heartbeat.dropped = dropped()
        if trigger is not None:
            _finish_triggers(trigger)
            rt.heartbeat.beat(force=True, **extra())
        for t in threads:
            if t.error is not None:
                raise t.error
        if recorder is not None:
            # Complete as soon as the frames end, not only when the service stops.
            stopping.set()
            for t in threads:
                t.join(timeout=1.0)
            recorder.close()
            log("grabber", f"recorded {recorder.frames} frame sets in {recorder.folder} "
                f"({recorder.filled} filled, {recorder.skipped} skipped, "
                f"{recorder.dropped} dropped)")
            rt.heartbeat.beat(force=True, **recorder.stats())
        if config.mode == "replay" and not rt.stop():
            from service import wire

            topic, header = wire.control("eos", last_seq + 1, last_seq=last_seq, cameras=names)
            # To every segmentation worker, behind the frames it was sent.
            for i in range(n_workers):
                sender.send(worker_identity(i), topic, header, must_arrive=True)
            stats = {s.camera: s.stats() for s in sources}
            rt.heartbeat.beat("done", sources=stats)
            log("grabber", f"end of replay after seq {last_seq}; "
                f"dropped {rt.heartbeat.dropped}")
            # Stay until stopped, so that the socket delivers what it has queued.
            while not rt.stop():
                time.sleep(0.1)
                rt.heartbeat.beat()
        return rt.stop.exit_status
    finally:
        if trigger is not None:
            trigger.stop()
        stopping.set()
        for t in threads:
            t.join(timeout=1.0)
        if recorder is not None:
            recorder.close()
        if sent is not None:
            sent.close()
        rt.close()


def _finish_triggers(trigger: Any) -> None:
    """Stop firing, give the triggers already sent their time to be answered, log counts."""
    trigger.stop()
    deadline = time.monotonic() + max(log.timeout_ns for log in trigger.logs.values()) / 1e9
    while trigger.pending() and time.monotonic() < deadline + 0.5:
        time.sleep(0.02)
    if trigger.error is not None:
        raise trigger.error
    s = trigger.stats()
    log("grabber", f"software trigger: {s['triggers']} triggers, {s['trigger_frames']} "
        f"frames, {s['trigger_timeouts']} timeouts, {s['trigger_unmatched']} unmatched, "
        f"{s['trigger_pending']} pending, {s['trigger_late']} late, "
        f"{s['trigger_late_frames']} late frames")


__all__ = ["TakeRecorder", "main"]
