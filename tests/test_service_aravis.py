"""``hulltrack serve`` end to end through Aravis's fake GigE camera, with real processes.

The fake camera (``arv-fake-gv-camera-0.8 -i 127.0.0.1``) is started by the test and opened
by its address: no discovery ever runs, nothing leaves 127.0.0.1. Only one fake camera can
run on a host: each one also binds the GVCP port 3956 on the broadcast address, so a second
one (``-i 127.0.0.2``) fails with "Failed to start camera"; the rig therefore has one camera
(and ``[sync].min_cameras = 1``).

The camera is software-triggered by the grabber process's trigger clock at the camera's
``fps`` (8 per second), so every frame's ``seq`` is the index of the trigger it answers. The
camera shows a moving test pattern, not a person, so the tracker cannot find the
spread-arms pose: the test asserts what must hold whatever the images show. The service runs
live; its grabber is killed with SIGKILL once frames flow, restarted by the supervisor,
opens the camera again (which the dead process left acquiring) and goes on from the next
trigger index; then SIGINT: exit status 130, every worker gone, as many frames as
triggers (none timed out, none unmatched: a frame that comes late under load keeps its
trigger by the camera's frame counter, docs/grabbers.md), poses.jsonl with one line per
trigger index from 0 in order (frames before and after the restart through segmentation and
reconstruction: none discarded as late), capture times from the camera, and, with
``--record-take``, the restarted grabber's frames as a take, consecutive camera frame ids.
(A free-run case would add nothing: the same path without the trigger clock, and
free-running past the frame-id wrap is tested at the source in tests/test_grabbers.py.)
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import fake_gige
import numpy as np
import pytest
from fake_gige import FAKE_ADDRESS, FAKE_GV
from processes import alive

from service.calibration import ring_rig
from service.take import Take
from workers.segmentation.process import BACKGROUND_FRAMES

#: The region of interest asked of the fake camera (its full frame is 512x512).
ROI = (160, 120)
#: Software triggers per second (the fake camera answers a trigger within 15-40 ms: it polls
#: for it at 25 Hz; a frame must arrive within one trigger period).
FPS = 8.0


@pytest.fixture
def fake_camera() -> Iterator[subprocess.Popen[bytes]]:
    with fake_gige.fake_gv_camera() as proc:
        yield proc


def _camera_spec() -> dict[str, object]:
    return {"backend": "aravis", "device": FAKE_ADDRESS, "pixel_format": "Mono8",
            "width": ROI[0], "height": ROI[1], "fps": FPS, "trigger": "software",
            "exposure_us": 10000.0, "gain_db": 0.0}


def _image_size() -> tuple[int, int]:
    """The size of the frames the grabber will deliver, (w, h), read through the source."""
    from workers.grabber.sources import make_source

    src = make_source(_camera_spec(), "cam0")
    src.open()
    try:
        for _ in range(50):
            src.trigger()
            frame = src.grab(0.5)
            if frame is not None:
                h, w = frame.image.shape[:2]
                assert frame.image.shape == (h, w, 3)
                return w, h
    finally:
        src.close()
    raise AssertionError("the fake camera delivered no frame")


def _config(tmp_path: Path, size: tuple[int, int]) -> Path:
    rig = ring_rig(1, size=size)
    assert list(rig) == ["cam0"]
    rig.save(tmp_path / "rig.toml")
    camera = "\n".join(f"{k} = {json.dumps(v)}" for k, v in _camera_spec().items())
    ports = 5750 + os.getpid() % 200 * 8
    endpoints = "\n".join(f'{name} = "tcp://127.0.0.1:{ports + i}"' for i, name in
                          enumerate(("frames", "masks", "hull", "poses", "publish", "status")))
    path = tmp_path / "service.toml"
    # Live backgrounds are learnt from the first frames of each camera (no background field).
    path.write_text(f"""mode = "live"
rig = "rig.toml"

[[cameras]]
name = "cam0"
{camera}

[volume]
min = [-1.2, -1.2, 0.0]
max = [1.2, 1.2, 2.1]
resolution = 32

[endpoints]
{endpoints}

[sync]
timeout_ms = 300.0
min_cameras = 1

[tracker]
colour = false
smoothing = 1

[outputs]
dir = "out"
publish = false

[supervisor]
stop_timeout_s = 10.0
""", encoding="utf-8")
    return path


def test_serve_through_the_fake_gige_camera(fake_camera: subprocess.Popen[bytes],
                                            tmp_path: Path) -> None:
    size = _image_size()
    assert size == ROI
    config = _config(tmp_path, size)
    out = tmp_path / "out"
    log_file = tmp_path / "stderr.txt"
    started_ns = time.time_ns()
    with log_file.open("w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", str(config),
                                 "--record-take", str(tmp_path / "recorded")],
                                stdout=subprocess.DEVNULL, stderr=err)
    try:
        def segmented(after: int = -1) -> int:
            f = out / "poses.jsonl"
            lines = f.read_text().splitlines() if f.is_file() else []
            return sum("segment" in r.get("ms", {}) and r["frame"] > after
                       for r in map(json.loads, (x for x in lines if x.endswith("}"))))

        def wait(predicate: Callable[[], object], what: str) -> None:
            deadline = time.monotonic() + 40.0
            while not predicate():
                assert proc.poll() is None, log_file.read_text()
                assert time.monotonic() < deadline, f"no {what}: {log_file.read_text()}"
                time.sleep(0.1)

        # The background takes 20 frames (2.5 s at 8 fps); then a few sets reach the output.
        wait(lambda: segmented() >= 3, "segmented frames")
        # A crash of the grabber: restarted, it opens the camera again (left acquiring by the
        # dead process) and goes on from the next trigger index, so that the reconstructor,
        # which releases sets in seq order, takes the new frames (they are not "late").
        grabber_pid = int(re.findall(r"started grabber \S+ \(pid (\d+)\)", log_file.read_text())[0])
        os.kill(grabber_pid, signal.SIGKILL)
        wait(lambda: "resuming after frame(s)" in log_file.read_text(), "restart")
        resumed = re.search(r"resuming after frame\(s\) cam0 (\d+)", log_file.read_text())
        assert resumed, log_file.read_text()
        last_before = int(resumed.group(1))
        # Enough new frames for the recorder, which starts the take again (its backgrounds
        # are the restarted grabber's first 20 frames).
        wait(lambda: segmented(after=last_before) >= BACKGROUND_FRAMES + 2, "frames after it")
        # Ctrl-C: a clean stop with the interrupt's exit status (SIGTERM gives 0:
        # tests/test_service.py).
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 130, log_file.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = log_file.read_text()
    pids = [int(p) for p in re.findall(r"\(pid (\d+)\)", text)]
    roles = set(re.findall(r"started (\w+) \S+ \(pid \d+\)", text))
    assert roles == {"grabber", "segmentation", "reconstruction", "tracker", "output"}, text
    assert not [p for p in pids if alive(p)]
    # No process of ours still holds the camera: the fake camera is the only one left.
    ours = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != fake_camera.pid:
            with contextlib.suppress(OSError):
                cmdline = (entry / "cmdline").read_bytes().decode(errors="replace")
                if str(config) in cmdline or FAKE_GV in cmdline:
                    ours.append(cmdline)
    assert not ours
    assert fake_camera.poll() is None
    assert "grabber cam0 exited with status -9; restart 1/3" in text
    # The restarted grabber's trigger clock: every trigger answered by one frame.
    counts = re.search(r"software trigger: (\d+) triggers, (\d+) frames, (\d+) timeouts, "
                       r"(\d+) unmatched, (\d+) pending", text)
    assert counts, text
    triggers, grabbed, timeouts, unmatched, pending = map(int, counts.groups())
    assert triggers == grabbed > 20 and (timeouts, unmatched, pending) == (0, 0, 0), text

    records = [json.loads(x) for x in (out / "poses.jsonl").read_text().splitlines()]
    frames = [r["frame"] for r in records]
    # Frames count from the first one grabbed (the fake camera's own ids start at 65000): a
    # line per frame from 0, not tens of thousands of "dropped" lines before the first.
    assert frames == list(range(len(frames)))
    assert last_before + grabbed >= len(frames) - 1
    captured = [r for r in records if not r.get("dropped")]
    assert len(captured) >= 3
    # t_ns is the camera buffer's system timestamp: within the run, increasing with frame.
    times = [r["t_ns"] for r in captured]
    assert all(started_ns < t < time.time_ns() for t in times)
    assert times == sorted(times) and len(set(times)) == len(times)
    # Every stage saw these frames: segmentation and reconstruction times travel with the
    # set; the tracker wrote its line (lost: a test pattern has no person to initialise on).
    through = [r for r in captured if {"segment", "reconstruct"} <= set(r.get("ms", {}))]
    assert len([r for r in through if r["frame"] > last_before]) >= BACKGROUND_FRAMES + 2
    assert [r for r in through if r["frame"] <= last_before]
    assert all(len(r["params"]) == 24 and isinstance(r["lost"], bool) for r in captured)
    stats = json.loads((out / "stats.json").read_text())
    assert stats["frames"] == len(records)
    # (stats.json's stage_ms averages tracked frames only: none here.)
    assert isinstance(stats["stage_ms"], dict)

    # --record-take: the live frames (here: of the restarted grabber) as a take that
    # replays; backgrounds: its first frames.
    with Take.open(tmp_path / "recorded") as take:
        assert take.camera_names == ["cam0"] and take.fps == FPS
        assert take.n_frames >= 2
        assert len(take.backgrounds("cam0")) == BACKGROUND_FRAMES
        first = take.read(0).images["cam0"]
        assert first.shape == (ROI[1], ROI[0], 3)
        # The fake camera's pattern moves by one level per frame: consecutive frames differ.
        assert np.mean(np.abs(first.astype(float) - take.read(1).images["cam0"])) > 0.5
        # One frame per trigger, every trigger answered: the Mono8 pattern (x + y + id) % 255
        # steps by one camera frame id from each recorded frame to the next (MJPEG is lossy:
        # the step is read from the best-fitting shift, not from exact pixels).
        y, x = np.mgrid[0:ROI[1], 0:ROI[0]]
        ids = []
        for i in range(min(take.n_frames, 8)):
            grey = take.read(i).images["cam0"][..., 1].astype(float)
            errors = [np.mean(np.abs(grey - (x + y + k) % 255)) for k in range(255)]
            ids.append(int(np.argmin(errors)))
        assert [(b - a) % 255 for a, b in itertools.pairwise(ids)] == [1] * (len(ids) - 1)
