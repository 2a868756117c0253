"""The supervisor with real processes: a killed grabber resumes, a killed supervisor orphans
nothing and its run folder is removed by the next start.

- ``replay --pace fast``, the grabber killed with SIGKILL mid-take: the supervisor restarts
  it, it resumes after the last frame its predecessor sent (not from frame 0), and
  poses.jsonl has every frame exactly once; no mask reaches the reconstructor for a set
  already handed on (nothing was sent twice); the frames the dead process had in flight
  are written as dropped, and every frame after the resume point arrives.
- ``hulltrack replay`` killed with SIGKILL: every worker exits by itself within seconds
  (PR_SET_PDEATHSIG and the parent watch), the output still flushes, and the next start
  removes the run folder the killed supervisor left (and nothing else).
- The run folder's pid file, unit by unit: dead, reused and running pids.
- The status line's text and the journald log format.
- Restarts: bounded (then exit 1), with a doubling back-off; a silent worker is killed and
  counts as crashed.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest
from processes import alive, wait_for

from service.config import SupervisorConfig, dump_config, ipc_endpoints, replay_config
from service.lifecycle import (
    PID_FILE,
    RUN_PREFIX,
    make_run_folder,
    remove_run_folder,
    remove_stale_run_folders,
)
from service.supervisor import Supervisor

PY = sys.executable
FRAMES = 48


def _hulltrack(*args: str) -> list[str]:
    return [PY, "-m", "service.cli", *args]


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sup") / "take"
    subprocess.run(_hulltrack("synth", str(out), "--motion", "da_vinci", "--frames",
                              str(FRAMES), "--cameras", "4", "--size", "160x120", "--seed",
                              "2", "--fps", "30"), check=True, capture_output=True)
    return out



def _lines(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(x) for x in path.read_text().splitlines() if x.endswith("}")]


def test_killed_replay_grabber_resumes_after_its_last_frame(take: Path, tmp_path: Path,
                                                            capfd: pytest.CaptureFixture[str]
                                                            ) -> None:
    out = tmp_path / "out"
    run_dir = make_run_folder()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        config = replay_config(take, out, "fast", endpoints=ipc_endpoints(run_dir),
                               resolution=64,
                               supervisor=SupervisorConfig(backoff_s=0.2))
        path = tmp_path / "service.toml"
        dump_config(config, path)
        supervisor = Supervisor(config, path, status_line=False, run_dir=run_dir)
        killed: list[int] = []

        def kill_the_grabber() -> None:
            grabber = next(c for c in supervisor.children if c.role == "grabber")
            # Once poses come out the pipeline flows: the grabber is mid-take, a few queue
            # depths ahead of the output.
            wait_for(lambda: grabber.pid is not None and len(_lines(out / "poses.jsonl")) >= 1,
                      90, "the first poses")
            assert grabber.pid is not None
            killed.append(grabber.pid)
            os.kill(grabber.pid, signal.SIGKILL)

        killer = threading.Thread(target=kill_the_grabber, daemon=True)
        killer.start()
        status = supervisor.run()
        killer.join(timeout=5)
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
        remove_run_folder(run_dir)
    err = capfd.readouterr().err
    assert status == 0, err
    assert killed, err
    assert "grabber cam0,cam1,cam2,cam3 exited with status -9; restart 1/3" in err
    resumed = re.search(r"restarted: resuming after frame\(s\) (.*)", err)
    assert resumed, err
    last_sent = {cam: int(i) for cam, i in re.findall(r"(cam\d) (-?\d+)", resumed.group(1))}
    assert set(last_sent) == {"cam0", "cam1", "cam2", "cam3"}
    # Not from frame 0: after what had been sent (lockstep: the cameras differ by <= 1).
    assert min(last_sent.values()) >= 2 and max(last_sent.values()) < FRAMES - 1
    assert max(last_sent.values()) - min(last_sent.values()) <= 1

    records = _lines(out / "poses.jsonl")
    assert [r["frame"] for r in records] == list(range(FRAMES))  # each frame once, in order
    summary = supervisor.summary()
    assert summary["hull"]["late"] == 0  # no mask for a set already handed on: none resent
    assert summary["cam0,cam1,cam2,cam3"]["restarts"] == 1
    segmented = sum(int(s.get("count", 0)) for name, s in summary.items()
                    if name.startswith("seg"))
    assert segmented <= 4 * FRAMES
    # Frames in flight when the grabber died (sent, not yet delivered) are lost: dropped
    # lines, at most a queue's depth per camera; everything after the resume point arrives.
    dropped = [r["frame"] for r in records if r.get("dropped")]
    assert len(dropped) <= 2 * config.transport.hwm_fast
    assert all(f <= max(last_sent.values()) for f in dropped)
    assert not any(r.get("dropped") for r in records if r["frame"] > max(last_sent.values()))
    stats = json.loads((out / "stats.json").read_text())
    assert stats["frames"] == FRAMES and stats["dropped"] == len(dropped)


def test_killed_supervisor_leaves_no_orphan_and_its_folder_is_cleaned(take: Path,
                                                                     tmp_path: Path) -> None:
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    unrelated = tmp / f"{RUN_PREFIX}experiments"  # no pid file: never touched
    unrelated.mkdir()
    env = dict(os.environ, TMPDIR=str(tmp))
    out = tmp_path / "out"
    log = tmp_path / "stderr.txt"
    with log.open("w") as err:
        proc = subprocess.Popen(_hulltrack("replay", str(take), "--out", str(out),
                                           "--resolution", "48", "--pace", "realtime",
                                           "--no-color"),
                                stdout=subprocess.DEVNULL, stderr=err, env=env)
    try:
        wait_for(lambda: "started grabber" in log.read_text(), 90, "the grabber")
        folders = [f for f in tmp.iterdir() if (f / PID_FILE).is_file()]
        assert len(folders) == 1
        run_folder = folders[0]
        assert (run_folder / PID_FILE).read_text().split()[0] == str(proc.pid)
        proc.kill()
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = log.read_text()
    # The "started ..." lines only: a worker may already have logged the supervisor's own
    # pid ("supervisor (pid N) gone") by the time the log is read.
    children = [int(p) for p in re.findall(r"started .* \(pid (\d+)\)", text)]
    assert len(children) == 5, text  # output, tracker, reconstruction, seg0, grabber
    # Every worker notices by itself (PR_SET_PDEATHSIG = SIGTERM: the normal clean stop).
    wait_for(lambda: not [p for p in children if alive(p)], 20, "the workers to exit")
    assert "supervisor (pid" in log.read_text()
    # The output stopped cleanly: stats.json written on the way out.
    assert (out / "stats.json").is_file()
    # The killed supervisor's folder stays until the next start, which removes it (here a
    # replay of a take that does not exist: it cleans up, then fails on its input).
    assert run_folder.is_dir()
    again = subprocess.run(_hulltrack("replay", str(tmp_path / "nothing"), "--out",
                                      str(tmp_path / "out2")),
                           capture_output=True, text=True, env=env, timeout=60)
    assert again.returncode == 2, again.stderr
    assert not run_folder.exists()
    assert unrelated.is_dir()
    assert not [f for f in tmp.iterdir() if (f / PID_FILE).is_file()]


def test_stale_run_folders_by_pid_file(tmp_path: Path) -> None:
    dead = subprocess.Popen([PY, "-c", "pass"])
    dead.wait()
    folders = {}
    for name, content in [("dead", f"{dead.pid} 12345\n"),
                          ("reused", f"{os.getpid()} 1\n"),  # our pid, another start time
                          ("running", None), ("no-pid-file", "")]:
        folders[name] = tmp_path / f"{RUN_PREFIX}{name}"
        folders[name].mkdir()
        if content:
            (folders[name] / PID_FILE).write_text(content)
    stat = Path(f"/proc/{os.getpid()}/stat").read_text()
    started = stat[stat.rfind(")") + 2:].split()[19]
    (folders["running"] / PID_FILE).write_text(f"{os.getpid()} {started}\n")
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / PID_FILE).write_text(f"{dead.pid} 1\n")
    removed = remove_stale_run_folders(tmp_path)
    assert sorted(p.name for p in removed) == [f"{RUN_PREFIX}dead", f"{RUN_PREFIX}reused"]
    assert folders["running"].is_dir() and folders["no-pid-file"].is_dir()
    assert (tmp_path / "elsewhere").is_dir()


def test_status_line_and_journald_log_format(take: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    from service.lifecycle import log

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        config = replay_config(take, tmp_path / "out", "fast",
                               endpoints=ipc_endpoints(tmp_path))
        supervisor = Supervisor(config, tmp_path / "service.toml", status_line=False)
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    stats: dict[str, dict[str, Any]] = {
        "output": {"fps": 29.6, "latency_ms": [41.2, 88.9]}, "tracker": {"fps": 30.2},
        "hull": {"fps": 30.4, "dropped": 2}, "seg0": {"fps": 121.0, "send_dropped": 1},
        "cam0,cam1,cam2,cam3": {"fps": 120.5, "dropped": 4}}
    for child in supervisor.children:
        child.stats = stats[child.name]
    assert supervisor.status_text() == (
        "output 30/s | tracker 30/s | hull 30/s | seg0 121/s | cam0,cam1,cam2,cam3 120/s | "
        "drops 7 | latency p50 41 ms p95 89 ms")
    supervisor.ctx.term()
    # Not a terminal (pytest captures stderr): one line per event, syslog priority first.
    log("supervisor", "grabber exited with status -9", 4)
    assert capsys.readouterr().err == "<4>hulltrack[supervisor]: grabber exited with status -9\n"


def test_restarts_are_bounded_with_back_off_and_silence_is_a_crash(
        take: Path, tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    from service.supervisor import Child

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        config = replay_config(take, tmp_path / "out", "fast",
                               endpoints=ipc_endpoints(tmp_path),
                               supervisor=SupervisorConfig(heartbeat_s=0.2,
                                                           heartbeat_timeout_s=1.0,
                                                           max_restarts=2, backoff_s=0.1))
        # Real processes that never report: one crashes at once, one hangs silently.
        crashing = Supervisor(config, tmp_path / "service.toml", status_line=False)
        crashing.children = [Child("tracker", "tracker", [PY, "-c", "raise SystemExit(1)"])]
        assert crashing.run() == 1
        crashed = capfd.readouterr().err
        silent = Supervisor(config, tmp_path / "service.toml", status_line=False)
        silent.children = [Child("tracker", "tracker", [PY, "-c", "import time; time.sleep(60)"])]
        assert silent.run() == 1
        hung = capfd.readouterr().err
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    assert "exited with status 1; restart 1/2 in 0.1 s" in crashed
    assert "exited with status 1; restart 2/2 in 0.2 s" in crashed  # doubled
    assert "tracker tracker failed (status 1) after 2 restart(s): stopping" in crashed
    assert crashed.count("started tracker tracker") == 3
    assert re.search(r"tracker tracker \(pid \d+\) silent for 1\.\d s: killing it", hung)
    assert "exited with status -9; restart 1/2 in 0.1 s" in hung
    assert "failed (status -9) after 2 restart(s): stopping" in hung
    pids = [int(p) for p in re.findall(r"\(pid (\d+)\)", hung)]
    assert pids and not [p for p in pids if alive(p)]
