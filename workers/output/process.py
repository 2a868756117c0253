"""The output worker: ``pose`` in; the pose stream, the recorder and Rerun out.

Subscribes to: ``pose`` and ``control`` on a PULL socket bound at ``[endpoints].poses``.
Publishes: ``pose`` on a PUB socket bound at ``[endpoints].publish`` (header = one
``poses.jsonl`` line plus ``v`` and ``seq``; no buffers) for any subscriber
(``tools/pose_subscriber.py``); ``stats`` with ``latency_ms = [p50, p95]`` (capture
``t_ns`` to ``published_ns``) on the status stream.

Writes, in ``[outputs].dir``: ``poses.jsonl`` (a line per frame, flushed, so a crash loses at
most the line being written), ``poses.bvh`` at the end of a replay and on SIGTERM/SIGINT,
``stats.json`` (frames, lost, dropped, ``untracked_init`` (frames passed on untracked while
the live initialisation ran; not counted as lost), throughput, latency percentiles, mean and
median per-stage milliseconds of the tracked frames) and, with a Rerun sink, the hull, the
skeleton and the cost.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from service import wire
from service.config import ServiceConfig, service_rig
from service.lifecycle import WorkerRuntime, log
from service.transport import Sender

#: Header fields of the internal pose stream that are not part of a poses.jsonl line.
INTERNAL_FIELDS = ("v", "seq", "dims", "buffers", "missing", "voxel_size", "stamps")

#: The times (``stamps``) that travel with a frame, in pipeline order: departures from the
#: grabber and the segmentation, the set's release in the reconstructor (``assembled``: its
#: masks queued and waited for missing cameras until then), the hull's departure, its
#: arrival at the tracker (``received``) and the pose's departure (after the moving average).
STAGES = ("grab", "segment", "assembled", "reconstruct", "received", "track")


class Recorder:
    """poses.jsonl line by line; poses.bvh and stats.json on :meth:`finish` (no ZeroMQ).

    Parameters
    ----------
    out : Path
        The output folder.
    fps : float
        For the BVH frame time.
    """

    def __init__(self, out: Path, fps: float, jsonl: bool = True, bvh: bool = True) -> None:
        from service.poses import PosesWriter

        out.mkdir(parents=True, exist_ok=True)
        self.out = out
        self.fps = fps
        self.bvh = bvh
        self.writer = PosesWriter(out / "poses.jsonl") if jsonl else None
        self.params: list[list[float]] = []
        self.dims: dict[str, float] | None = None
        self.latency_ms: list[float] = []
        self.ms: dict[str, list[float]] = {}
        self.lost = self.dropped = 0
        #: Frames passed on untracked while the (background) initialisation ran.
        self.untracked_init = 0
        self.first_t_ns: int | None = None
        self.first_pose_ns: int | None = None
        self.steady: list[tuple[int, int]] = []
        #: Steady state: milliseconds from capture to each stage's departure.
        self.stage_latency: dict[str, list[float]] = {}
        self.last_published_ns = 0
        self.finished = False
        self.last_record: dict[str, Any] | None = None

    def write(self, record: dict[str, Any], dims: dict[str, float] | None,
              stamps: dict[str, int] | None = None) -> None:
        """Record one pose (``record`` is a poses.jsonl line with ``published_ns`` set)."""
        if self.writer is not None:
            self.writer.write(record)
        self.last_record = record
        self.params.append([float(x) for x in record["params"]])
        if dims is not None:
            self.dims = dims
        initialising = bool(record.get("initialising"))
        self.lost += int(bool(record.get("lost")) and not record.get("dropped")
                         and not initialising)
        self.dropped += int(bool(record.get("dropped")))
        self.untracked_init += int(initialising)
        t_ns, pub = int(record["t_ns"]), int(record["published_ns"])
        if not record.get("dropped") and t_ns > 0:
            if self.first_t_ns is None:
                self.first_t_ns = t_ns
            # An untracked frame is published at once: its latency says nothing of tracking.
            if not initialising:
                self.latency_ms.append((pub - t_ns) / 1e6)
        self.last_published_ns = pub
        if not record.get("dropped") and t_ns > 0:
            if self.first_pose_ns is None and not record.get("lost"):
                self.first_pose_ns = pub
            # Steady state: frames captured after the first pose was out, i.e. not queued
            # (fast) or dropped (realtime) behind the seconds-long initialisation.
            if self.first_pose_ns is not None and t_ns >= self.first_pose_ns:
                self.steady.append((t_ns, pub))
                for stage, ns in (stamps or {}).items():
                    if stage in STAGES and int(ns) > 0:
                        self.stage_latency.setdefault(stage, []).append((int(ns) - t_ns) / 1e6)
        # Stage times of tracked frames only: an untracked frame costs the tracker nothing,
        # and the initialisation frame of ``--pace fast`` costs seconds.
        if not record.get("lost"):
            for k, v in record.get("ms", {}).items():
                self.ms.setdefault(k, []).append(float(v))

    def percentiles(self) -> tuple[float, float]:
        """Latency p50 and p95, milliseconds (NaN before the first pose)."""
        if not self.latency_ms:
            return float("nan"), float("nan")
        p50, p95 = np.percentile(self.latency_ms[-500:], [50, 95])
        return float(p50), float(p95)

    def summary(self) -> dict[str, Any]:
        """The figures of ``stats.json``."""
        frames = len(self.params)
        span = ((self.last_published_ns - self.first_t_ns) / 1e9
                if self.first_t_ns is not None else 0.0)
        st = self.steady
        steady_fps = ((len(st) - 1) / ((st[-1][1] - st[0][1]) / 1e9)
                      if len(st) > 2 and st[-1][1] > st[0][1] else 0.0)

        def pct(values: list[float]) -> dict[str, float]:
            v = np.array(values) if values else np.array([np.nan])
            return {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95)),
                    "max": float(np.max(v))}

        return {"frames": frames, "lost": self.lost, "dropped": self.dropped,
                "untracked_init": self.untracked_init,
                "fps": frames / span if span > 0 else 0.0, "seconds": span,
                # After the initialisation (which alone takes seconds): the sustained rate
                # and the latency of the frames captured once the first pose was out.
                "sustained_fps": steady_fps, "steady_frames": len(st),
                "latency_ms": pct(self.latency_ms),
                "steady_latency_ms": pct([(p - t) / 1e6 for t, p in st]),
                "steady_stage_latency_ms": {k: pct(self.stage_latency[k]) for k in STAGES
                                            if k in self.stage_latency},
                "stage_ms": {k: float(np.mean(v)) for k, v in self.ms.items()},
                "stage_ms_p50": {k: float(np.median(v)) for k, v in self.ms.items()}}

    def finish(self) -> None:
        """Write poses.bvh (when a subject was initialised) and stats.json; close poses.jsonl."""
        if self.finished:
            return
        self.finished = True
        if self.writer is not None:
            self.writer.close()
        if self.bvh and self.dims is not None and self.params:
            from service.bvh import write_poses_bvh
            from service.skeleton import BodyDimensions

            write_poses_bvh(self.out / "poses.bvh", np.array(self.params),
                            BodyDimensions(**self.dims), self.fps)
        (self.out / "stats.json").write_text(json.dumps(self.summary(), indent=1) + "\n",
                                             encoding="utf-8")


def gap_records(previous: dict[str, Any] | None, record: dict[str, Any],
                fps: float) -> list[dict[str, Any]]:
    """``"dropped": true`` lines for the frames between ``previous`` and ``record``.

    They keep the previous pose (as lost frames do), with no capture time (``t_ns`` 0).
    """
    first = int(previous["frame"]) + 1 if previous is not None else 0
    base = previous if previous is not None else record
    out: list[dict[str, Any]] = []
    for frame in range(first, int(record["frame"])):
        out.append({**base, "frame": frame, "time": frame / fps, "t_ns": 0,
                    "published_ns": time.time_ns(), "cost": None, "iterations": 0, "ms": {},
                    "lost": True, "dropped": True})
    return out


def main(config: ServiceConfig, args: argparse.Namespace) -> int:
    """Run the output stage."""
    out = config.outputs.dir or Path("hulltrack-out")
    rt = WorkerRuntime(config.endpoints.status, "output", "output",
                       config.supervisor.heartbeat_s)
    logger: Any = None
    recorder: Recorder | None = None
    try:
        pull = rt.socket(zmq.PULL, config.endpoints.poses, bind=True, hwm=1000)
        publisher = None
        if config.outputs.publish:
            pub = rt.socket(zmq.PUB, config.endpoints.publish, bind=True, hwm=100)
            publisher = Sender(pub, live=True)
        fps = 30.0
        rig = None
        if config.take is not None:
            from service.take import Take

            with Take.open(config.take) as take:
                fps, rig = float(take.fps), service_rig(config, take)
        else:
            rig = service_rig(config)
        recorder = Recorder(out, fps, config.outputs.jsonl, config.outputs.bvh)
        if config.rerun.sink != "off":
            from service.rerun_adapter import RerunLogger

            logger = RerunLogger(config.rerun.sink, recording_name="hulltrack service")
            if rig is not None:
                logger.log_rig(rig)
            if config.volume.min is not None and config.volume.max is not None:
                logger.log_volume(config.volume.min, config.volume.max)
        rt.heartbeat.beat("ready")
        source = config.endpoints.poses
        while not rt.stop():
            if not pull.poll(100):
                rt.heartbeat.beat()
                continue
            msg = wire.recv(pull, 0, source)
            if msg.topic == "control":
                # Frames dropped after the last pose that arrived still get their lines.
                last = int(msg.header.get("last_seq", -1))
                if recorder.last_record is not None and last > int(recorder.last_record["frame"]):
                    end = {**recorder.last_record, "frame": last + 1}
                    for gap in gap_records(recorder.last_record, end, fps):
                        recorder.write(gap, None)
                recorder.finish()
                log("output", f"end of stream: {len(recorder.params)} poses in {out}")
                rt.heartbeat.beat("done", force=True, **_figures(recorder))
                continue
            record = {k: v for k, v in msg.header.items() if k not in INTERNAL_FIELDS}
            # Frames dropped before they had a seq (at the camera or in a live queue) are
            # still written, as dropped, so that poses.jsonl has a line for every frame.
            for gap in gap_records(recorder.last_record, record, fps):
                recorder.write(gap, None)
            record["published_ns"] = time.time_ns()
            if publisher is not None:
                publisher.send("pose", {"seq": msg.seq, **record})
            recorder.write(record, msg.header.get("dims"), msg.header.get("stamps"))
            rt.heartbeat.processed(float(sum(record.get("ms", {}).values())))
            if logger is not None and int(record["frame"]) % config.rerun.every == 0:
                _log_rerun(logger, record, msg, config)
            rt.heartbeat.beat(**_figures(recorder))
        return rt.stop.exit_status
    finally:
        if recorder is not None:
            recorder.finish()
        if logger is not None:
            logger.close()
        rt.close()


def _figures(recorder: Recorder) -> dict[str, Any]:
    p50, p95 = recorder.percentiles()
    return {"latency_ms": [p50, p95], "lost": recorder.lost, "set_dropped": recorder.dropped,
            "untracked_init": recorder.untracked_init,
            "poses": len(recorder.params)}


def _log_rerun(logger: Any, record: dict[str, Any], msg: wire.Message,
               config: ServiceConfig) -> None:
    logger.set_frame(int(record["frame"]), int(record["t_ns"]))
    if msg.arrays:
        colours = msg.arrays[1] if len(msg.arrays) > 1 else None
        voxel_size = float(msg.header.get("voxel_size", 0.02))
        logger.log_voxels("world/hull", msg.arrays[0], colours, voxel_size, as_points=True)
    if not record.get("lost") and record.get("joints"):
        logger.log_skeleton("world/pose", record["joints"])
    scalars = {f"{k}_ms": float(v) for k, v in record.get("ms", {}).items()}
    if record.get("cost") is not None and not record.get("lost"):
        scalars["cost_mm"] = float(record["cost"]) * 1e3
    scalars["latency_ms"] = (int(record["published_ns"]) - int(record["t_ns"])) / 1e6
    logger.log_scalars(scalars)


__all__ = ["Recorder", "main"]
