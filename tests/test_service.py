"""The multi-process service with real processes and real sockets.

- ``replay --pace fast`` of a small synthetic take (two segmentation workers) loses no frame
  and gives the poses of the one-process ``track`` (the same algorithms, the same seeds, the
  same order of operations: equal to rounding), on the example subscriber's stream too;
- a segmentation worker killed with SIGKILL is restarted by the supervisor, and SIGTERM then
  stops everything: exit 0, no process left, poses.jsonl whole and poses.bvh written;
- a corrupt message makes a worker stop with a one-line error naming the socket (exit 2).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq
from processes import alive, wait_for

from service import wire
from service.config import ipc_endpoints, replay_config
from service.rerun_adapter import read_rrd
from service.transport import drop_stale_sets
from workers.output.process import Recorder, gap_records
from workers.tracker.process import pipeline_settings

PY = sys.executable


def _hulltrack(*args: str) -> list[str]:
    return [PY, "-m", "service.cli", *args]


def _synth(out: Path, frames: int, fps: float, motion: str = "arm_raise") -> Path:
    subprocess.run(_hulltrack("synth", str(out), "--motion", motion, "--frames",
                              str(frames), "--cameras", "4", "--size", "160x120", "--seed", "1",
                              "--fps", str(fps)), check=True, capture_output=True)
    return out


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _synth(tmp_path_factory.mktemp("svc") / "take", 20, 30.0)


def test_replay_fast_loses_nothing_and_matches_track(take: Path, tmp_path: Path) -> None:
    service_out, track_out = tmp_path / "service", tmp_path / "track"
    publish = f"ipc://{tmp_path}/poses.pub"
    tool = Path(__file__).resolve().parents[1] / "tools" / "pose_subscriber.py"
    subscriber = subprocess.Popen([PY, str(tool), publish], stdout=subprocess.PIPE, text=True)
    try:
        done = subprocess.run(_hulltrack("replay", str(take), "--out", str(service_out),
                                         "--resolution", "64", "--pace", "fast",
                                         "--workers", "2", "--publish", publish, "--rrd",
                                         str(tmp_path / "service.rrd")),
                              capture_output=True, text=True, timeout=120)
    finally:
        subscriber.terminate()
        received = subscriber.communicate(timeout=10)[0]
    assert done.returncode == 0, done.stderr
    # The example subscriber saw the pose stream (PUB may lose the first poses while it
    # connects, never the order).
    frames = [int(m) for m in re.findall(r"^frame (\d+): pelvis \[", received, re.M)]
    assert frames and frames == sorted(frames) and frames[-1] == 19
    assert "replay (fast): 20 frames, 0 lost, 0 dropped (0 camera-frames)" in done.stdout
    subprocess.run(_hulltrack("track", str(take), "--out", str(track_out), "--resolution", "64"),
                   check=True, capture_output=True, timeout=120)

    service = [json.loads(x) for x in (service_out / "poses.jsonl").read_text().splitlines()]
    track = [json.loads(x) for x in (track_out / "poses.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in service] == list(range(20))
    assert not any(r.get("dropped") for r in service)
    assert [bool(r.get("lost")) for r in service] == [bool(r.get("lost")) for r in track]
    np.testing.assert_allclose([r["params"] for r in service], [r["params"] for r in track],
                               atol=1e-4)
    for r in service:
        assert r["published_ns"] >= r["t_ns"] > 0
        assert set(r["joints"]) >= {"pelvis", "l_wrist", "r_ankle"}
        assert {"segment", "reconstruct", "texture", "track"} <= set(r["ms"])
    assert (service_out / "poses.bvh").read_text().startswith("HIERARCHY")
    stats = json.loads((service_out / "stats.json").read_text())
    assert stats["frames"] == 20 and stats["dropped"] == 0
    assert stats["latency_ms"]["p50"] > 0

    # The output's Rerun recording, read back: rig, hull and skeleton on the frame timeline.
    rows = read_rrd(tmp_path / "service.rrd")
    assert {f"world/cameras/cam{i}" for i in range(4)} <= {r.entity for r in rows}
    pose_rows = sorted((r for r in rows if r.entity == "world/pose"), key=lambda r: r.frame or 0)
    assert [r.frame for r in pose_rows] == [r["frame"] for r in service if not r.get("lost")]
    hull_frames = [r.frame for r in rows if r.entity == "world/hull"]
    assert sorted({f for f in hull_frames if f is not None}) == list(range(20))
    assert None not in hull_frames


def _mask(seq: int, cam: str) -> wire.Message:
    return wire.Message(f"mask/{cam}", {"seq": seq, "t_ns": seq, "camera": cam})


def _frame(seq: int, cam: str) -> wire.Message:
    return wire.Message(f"frame/{cam}", {"seq": seq, "t_ns": seq, "camera": cam})


def test_drop_stale_sets_drops_whole_sets_never_one_camera_alone() -> None:
    reached: dict[str, int] = {}
    batch = [_frame(s, c) for s, c in [(0, "a"), (0, "b"), (1, "a"), (1, "b"), (2, "a")]]
    kept, dropped = drop_stale_sets(batch, reached, ["a", "b"])
    # 1 is the newest set both cameras reached: 0 goes whole, 2 (only a so far) stays.
    assert [(m.seq, m.header["camera"]) for m in kept] == [(1, "a"), (1, "b"), (2, "a")]
    assert dropped == 2 and reached == {"a": 2, "b": 1}
    # b's 2 arrives with a's 3: b has reached 2, so nothing is dropped.
    kept, dropped = drop_stale_sets([_frame(2, "b"), _frame(3, "a")], reached, ["a", "b"])
    assert [(m.seq, m.header["camera"]) for m in kept] == [(2, "b"), (3, "a")] and dropped == 0
    # b skips ahead to 5 (its 3 and 4 lost upstream): a's older frames go.
    kept, dropped = drop_stale_sets([_frame(4, "a"), _frame(5, "a"), _frame(5, "b")], reached,
                                    ["a", "b"])
    assert [m.seq for m in kept] == [5, 5] and dropped == 1


def test_eos_cameras_are_the_forwarding_workers_own() -> None:
    from service.transport import eos_cameras

    names = ["a", "b", "c", "d", "e"]  # dealt to 2 workers: a c e -> 0, b d -> 1
    header = {"command": "eos", "cameras": ["a", "b", "c", "d", "e", "x"]}
    assert eos_cameras({**header, "worker": 0}, names, 2) == {"a", "c", "e"}
    assert eos_cameras({**header, "worker": 1}, names, 2) == {"b", "d"}
    # A grabber of some cameras only; an eos not forwarded by a worker ends them all.
    assert eos_cameras({"cameras": ["b", "c"], "worker": 1}, names, 2) == {"b"}
    assert eos_cameras(header, names, 2) == set(names)


def test_live_mode_smooths_with_live_smoothing_fast_with_smoothing(take: Path,
                                                                  tmp_path: Path) -> None:
    fast = replay_config(take, tmp_path, "fast")
    live = replay_config(take, tmp_path, "realtime")
    assert (fast.tracker.smoothing, fast.tracker.live_smoothing) == (5, 1)
    assert pipeline_settings(fast).tracker.smoothing_width == 5
    assert pipeline_settings(live).tracker.smoothing_width == 1


def test_recorder_counts_untracked_frames_apart_from_lost_and_dropped(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, 30.0, bvh=False)
    base = {"time": 0.0, "params": [0.0] * 24, "joints": {}, "cost": None, "iterations": 0}
    rec.write({**base, "frame": 0, "t_ns": 10, "published_ns": 11_000_010, "ms": {"track": 0.1},
               "lost": True, "initialising": True}, None)
    rec.write({**base, "frame": 1, "t_ns": 0, "published_ns": 11_000_020, "ms": {},
               "lost": True, "dropped": True}, None)
    rec.write({**base, "frame": 2, "t_ns": 30, "published_ns": 50_000_030, "ms": {"track": 20.0},
               "cost": 0.01}, None)
    rec.write({**base, "frame": 3, "t_ns": 40, "published_ns": 40_000_040, "ms": {"track": 9.0},
               "lost": True}, None)
    summary = rec.summary()
    assert (summary["untracked_init"], summary["dropped"], summary["lost"]) == (1, 1, 1)
    # Latency of the frames the tracker had (not the untracked one published at once);
    # stage times of the tracked frame only.
    assert summary["latency_ms"]["max"] == 50.0 and summary["latency_ms"]["p50"] == 45.0
    assert summary["stage_ms"] == {"track": 20.0}


def test_gap_records_mark_frames_dropped_before_the_pipeline() -> None:
    previous = {"frame": 3, "time": 0.1, "t_ns": 5, "published_ns": 6, "params": [0.0] * 24,
                "joints": {"pelvis": [0, 0, 1]}, "cost": 0.01, "iterations": 9, "ms": {}}
    gaps = gap_records(previous, {**previous, "frame": 6}, fps=30.0)
    assert [g["frame"] for g in gaps] == [4, 5]
    assert all(g["dropped"] and g["lost"] and g["t_ns"] == 0 for g in gaps)
    assert gap_records(None, {**previous, "frame": 0}, 30.0) == []



def test_killed_worker_restarts_and_sigterm_stops_everything(tmp_path: Path) -> None:
    # 8 s at its own pace: time to act. The spread-arms pose held throughout, so the tracker
    # initialises on whichever frames reach it even when a loaded machine drops the first ones.
    take = _synth(tmp_path / "slow", 24, 3.0, motion="da_vinci")
    out = tmp_path / "out"
    log = tmp_path / "stderr.txt"
    with log.open("w") as err:
        proc = subprocess.Popen(_hulltrack("replay", str(take), "--out", str(out),
                                           "--resolution", "64", "--pace", "realtime",
                                           "--no-color"),
                                stdout=subprocess.DEVNULL, stderr=err)
    try:
        def pids(role: str) -> list[int]:
            return [int(p) for p in re.findall(rf"started {role} \S+ \(pid (\d+)\)",
                                               log.read_text())]

        def poses() -> int:
            f = out / "poses.jsonl"
            return len(f.read_text().splitlines()) if f.is_file() else 0

        def tracked() -> int:
            f = out / "poses.jsonl"
            lines = f.read_text().splitlines() if f.is_file() else []
            return sum(not json.loads(x).get("lost") for x in lines if x.endswith("}"))

        first = wait_for(lambda: pids("segmentation"), 60, "the segmentation worker")[0]
        wait_for(lambda: pids("grabber"), 60, "the grabber")
        wait_for(lambda: tracked() >= 1, 60, "the first tracked pose")
        os.kill(first, signal.SIGKILL)
        restarted = wait_for(lambda: pids("segmentation")[1:], 30, "a restart")[0]
        assert restarted != first
        assert "exited with status -9; restart 1/3" in log.read_text()
        before = poses()
        wait_for(lambda: poses() > before, 30, "poses after the restart")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    everyone = re.findall(r"\(pid (\d+)\)", log.read_text())
    assert everyone and not [p for p in everyone if alive(int(p))]
    lines = (out / "poses.jsonl").read_text().splitlines()
    records = [json.loads(x) for x in lines]
    # A line per frame up to the stop, frames lost to the kill written as dropped.
    assert [r["frame"] for r in records] == list(range(len(lines)))
    assert (out / "poses.bvh").read_text().startswith("HIERARCHY")
    stats = json.loads((out / "stats.json").read_text())
    assert stats["frames"] == len(lines)
    # Live, the initialisation ran beside the loop: the frames it received meanwhile were
    # written at once, lost and "initialising" (counted apart), all before the first pose.
    untracked = [r["frame"] for r in records if r.get("initialising")]
    first_pose = min(r["frame"] for r in records if not r.get("lost"))
    assert untracked and max(untracked) < first_pose
    assert all(r["lost"] and not r.get("dropped") for r in records if r.get("initialising"))
    assert stats["untracked_init"] == len(untracked)


def test_corrupt_message_stops_a_worker_with_a_clear_error(take: Path, tmp_path: Path) -> None:
    from service.config import dump_config

    sockets = tmp_path / "s"
    config = replay_config(take, tmp_path / "out", endpoints=ipc_endpoints(sockets))
    path = tmp_path / "service.toml"
    dump_config(config, path)
    worker = subprocess.Popen(_hulltrack("worker", "output", "--config", str(path)),
                              stderr=subprocess.PIPE, text=True)
    ctx = zmq.Context()
    try:
        push = ctx.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 0)
        push.connect(config.endpoints.poses)
        header = msgpack.packb({"v": 1, "seq": 0, "t_ns": 1,
                                "buffers": [{"dtype": "<f4", "shape": [10, 3]}]})
        push.send_multipart([b"pose", header, b"\x00" * 7])  # 7 bytes, not 120
        _, err = worker.communicate(timeout=30)
        push.close(0)
    finally:
        if worker.poll() is None:
            worker.kill()
            worker.wait()
        ctx.term()
    assert worker.returncode == 2
    assert re.search(r"hulltrack: ipc://\S+poses 'pose': corrupt message: buffer 0 has 7 "
                     r"bytes", err), err


def test_reconstructor_waits_for_every_workers_end_of_stream(take: Path,
                                                              tmp_path: Path) -> None:
    """Under back-pressure a segmentation worker seconds behind the other (a loaded machine)
    loses none of its cameras: the first worker's eos, and the newer sets it began, do not
    end the older sets before the slow worker's masks are in (the CI failure of session 15:
    the service's poses left ``track``'s from frame 16)."""
    from service.config import TrackerConfig, dump_config, service_rig
    from service.transport import camera_worker
    from workers.reconstruction.process import FAST_TIMEOUT_S

    (tmp_path / "s").mkdir()
    config = replay_config(take, tmp_path / "out", endpoints=ipc_endpoints(tmp_path / "s"),
                           segmentation_workers=2, resolution=32,
                           tracker=TrackerConfig(colour=False))
    path = tmp_path / "service.toml"
    dump_config(config, path)
    names = config.camera_names
    owned = [[c for c in names if camera_worker(names, c, 2) == w] for w in (0, 1)]
    width, height = service_rig(config)[names[0]].size
    mask = np.zeros((height, width), np.uint8)
    mask[height // 4:3 * height // 4, width // 3:2 * width // 3] = 1
    ctx = zmq.Context()
    hulls = ctx.socket(zmq.PULL)
    hulls.setsockopt(zmq.LINGER, 0)
    hulls.bind(config.endpoints.hull)
    status = ctx.socket(zmq.PULL)
    status.setsockopt(zmq.LINGER, 0)
    status.bind(config.endpoints.status)
    worker = subprocess.Popen(_hulltrack("worker", "reconstruction", "--config", str(path)),
                              stderr=subprocess.PIPE, text=True)
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    push.connect(config.endpoints.masks)
    received: list[wire.Message] = []
    try:
        # Its tables built and kernels compiled: from now on the masks' times are its own.
        while True:
            assert status.poll(120_000), "the reconstructor never reported ready"
            if wire.recv(status, 0, "status").header.get("state") == "ready":
                break
        for index in (0, 1):
            for seq in range(3):
                for cam in owned[index]:
                    wire.send(push, f"mask/{cam}", {"seq": seq, "t_ns": seq + 1, "camera": cam,
                                                    "frame": seq}, [mask])
            topic, header = wire.control("eos", 3, last_seq=2, cameras=names)
            wire.send(push, topic, {**header, "worker": index})
            if index == 0:
                # Past the set timeout: the old rules completed all three sets without the
                # second worker's cameras here.
                time.sleep(FAST_TIMEOUT_S + 1.5)
        while not (received and received[-1].topic == "control"):
            assert hulls.poll(60_000), "no hull from the reconstructor within 60 s"
            received.append(wire.recv(hulls, 0, "hull"))
    finally:
        worker.send_signal(signal.SIGTERM)
        try:
            _, err = worker.communicate(timeout=30)
        finally:
            for sock in (push, hulls, status):
                sock.close(0)
            ctx.term()
    assert worker.returncode == 0, err
    sets = [m for m in received if m.topic == "hull"]
    assert [m.seq for m in sets] == [0, 1, 2]
    assert all(m.header["cameras"] == sorted(names) and not m.header["missing"] for m in sets)
    assert len(sets[0].arrays[0]) > 0  # a real hull of the box every camera sees
