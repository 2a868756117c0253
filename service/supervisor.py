"""The supervisor: starts the worker processes, watches them, restarts, stops them cleanly.

Each worker is ``python -m service.cli worker ROLE --config FILE [...]`` -- exactly what a
systemd unit runs. Start-up order: output, tracker, reconstruction, the segmentation
workers; once they all report ``ready`` on the status stream (kernels compiled, tables
loaded), the grabbers, so that no frame waits on a compiler.

Watching: every worker sends ``stats`` on the status stream every ``heartbeat_s``; a worker
that exits with a failure, or is silent for ``heartbeat_timeout_s`` (it is then killed), is
restarted after ``backoff_s * 2**restarts`` seconds, at most ``max_restarts`` times; past
that the service stops with status 1. A worker that exits with status 2 (bad input: its
one-line error is already on stderr) stops the service with status 2, without restarts.

Stopping: on SIGINT or SIGTERM (or the end of a replay, when the output reports ``done``)
every worker gets SIGTERM, flushes and exits; one still alive after ``stop_timeout_s`` gets
SIGKILL. Exit status 0, or 130 after SIGINT.

No orphans: the children know the supervisor's pid (``HULLTRACK_SUPERVISOR_PID``) and stop
when it dies, even by SIGKILL (``PR_SET_PDEATHSIG`` plus a parent watch,
:func:`service.lifecycle.watch_supervisor`). The run folder (``HULLTRACK_RUN_DIR``: IPC
sockets of ``replay``, the grabbers' progress files) holds the supervisor's pid file; a run
folder left by a killed supervisor is removed by the next start
(:func:`service.lifecycle.make_run_folder`).

Resuming: a replay grabber writes the index of every frame to its progress file just before
sending it; restarted, it resumes each camera after that frame, so no frame reaches the
pipeline twice; the few frames the killed process had in flight are lost and written as
dropped (:mod:`workers.grabber.process`).

A status line (per-stage frames per second, drops, latency p50/p95) is redrawn on stderr when
it is a terminal; otherwise only log lines, one per event, journald style
(:func:`service.lifecycle.log`).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zmq

from service import wire
from service.config import ServiceConfig
from service.lifecycle import (
    RUN_DIR_ENV,
    SUPERVISOR_PID_ENV,
    StopSignal,
    log,
    make_run_folder,
    remove_run_folder,
)
from service.transport import make_socket

#: Roles started before the grabbers, in order (downstream first: they bind the sockets).
PIPELINE_ROLES = ("output", "tracker", "reconstruction", "segmentation")


@dataclass
class Child:
    """One worker process and what the supervisor knows about it."""

    role: str
    name: str
    argv: list[str]
    proc: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    restart_at: float | None = None
    last_beat: float = 0.0
    started: float = 0.0
    state: str = "starting"
    stats: dict[str, Any] = field(default_factory=dict)
    finished: bool = False

    @property
    def pid(self) -> int | None:
        """The process id (None when not running)."""
        return self.proc.pid if self.proc is not None else None


def worker_commands(config: ServiceConfig, config_path: str | Path) -> list[Child]:
    """The worker processes of a config, in start-up order (grabbers last)."""
    base = [sys.executable, "-m", "service.cli", "worker"]
    cfg = ["--config", str(config_path)]
    children = [Child("output", "output", [*base, "output", *cfg]),
                Child("tracker", "tracker", [*base, "tracker", *cfg]),
                Child("reconstruction", "hull", [*base, "reconstruction", *cfg])]
    children += [Child("segmentation", f"seg{i}", [*base, "segmentation", *cfg, "--index", str(i)])
                 for i in range(config.segmentation_workers)]
    for _, cams in config.frame_endpoints().items():
        argv = [*base, "grabber", *cfg]
        for c in cams:
            argv += ["--camera", c]
        children.append(Child("grabber", ",".join(cams), argv))
    return children


class Supervisor:
    """Runs the service of one config file.

    Parameters
    ----------
    config : ServiceConfig
    config_path : Path
        The file the workers read (the same config).
    status_line : bool, optional
        Redraw a status line on stderr (default: when stderr is a terminal).
    run_dir : Path, optional
        The run folder (from :func:`service.lifecycle.make_run_folder`, removed by its
        maker); default: :meth:`run` makes one and removes it at the end.
    """

    def __init__(self, config: ServiceConfig, config_path: str | Path,
                 status_line: bool | None = None, run_dir: Path | None = None) -> None:
        self.config = config
        self.run_dir = run_dir
        self.config_path = Path(config_path)
        self.children = worker_commands(config, config_path)
        self.status_line = sys.stderr.isatty() if status_line is None else status_line
        self.stop = StopSignal()
        self.ctx: zmq.Context[Any] = zmq.Context()
        self.status: zmq.Socket[Any] | None = None
        self.failed: int | None = None
        self.done = False
        self.started_ns = 0
        self._line_at = 0.0

    # -- processes ------------------------------------------------------------------------
    def _start(self, child: Child) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env[SUPERVISOR_PID_ENV] = str(os.getpid())
        if self.run_dir is not None:
            env[RUN_DIR_ENV] = str(self.run_dir)
        child.proc = subprocess.Popen(child.argv, env=env)
        child.started = child.last_beat = time.monotonic()
        child.state = "starting"
        child.restart_at = None
        log("supervisor", f"started {child.role} {child.name} (pid {child.proc.pid})")

    def _receive(self) -> None:
        assert self.status is not None
        while True:
            try:
                msg = wire.recv(self.status, zmq.NOBLOCK, self.config.endpoints.status)
            except zmq.Again:
                return
            except wire.WireError as exc:
                log("supervisor", f"ignored a bad status message: {exc}", 4)
                continue
            h = msg.header
            for child in self.children:
                if child.pid == h.get("pid"):
                    child.last_beat = time.monotonic()
                    child.stats = h
                    if h.get("state") != child.state:
                        child.state = str(h.get("state"))
                        if child.state == "done" and child.role == "output":
                            self.done = True

    def _check(self) -> None:
        now = time.monotonic()
        sup = self.config.supervisor
        for child in self.children:
            if self.stop():
                return  # workers exiting on the same signal (Ctrl-C) are not crashes
            if child.proc is None:
                if child.restart_at is not None and now >= child.restart_at:
                    self._start(child)
                continue
            code = child.proc.poll()
            if code is None:
                if now - child.last_beat > sup.heartbeat_timeout_s:
                    log("supervisor", f"{child.role} {child.name} (pid {child.pid}) silent "
                        f"for {now - child.last_beat:.1f} s: killing it", 4)
                    child.proc.kill()
                    child.proc.wait()
                    code = -signal.SIGKILL
                else:
                    continue
            child.proc = None
            if code == 0 and child.state == "done":
                child.finished = True
                continue
            if code == 2:
                log("supervisor", f"{child.role} {child.name} stopped on bad input", 3)
                self.failed = 2
                return
            if child.restarts >= sup.max_restarts:
                log("supervisor", f"{child.role} {child.name} failed (status {code}) after "
                    f"{child.restarts} restart(s): stopping", 3)
                self.failed = 1
                return
            delay = sup.backoff_s * 2 ** child.restarts
            child.restarts += 1
            child.restart_at = now + delay
            log("supervisor", f"{child.role} {child.name} exited with status {code}; "
                f"restart {child.restarts}/{sup.max_restarts} in {delay:.1f} s", 4)

    def _stop_all(self) -> None:
        alive = [c for c in self.children if c.proc is not None and c.proc.poll() is None]
        for c in alive:
            assert c.proc is not None
            c.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.config.supervisor.stop_timeout_s
        for c in alive:
            assert c.proc is not None
            try:
                c.proc.wait(timeout=max(deadline - time.monotonic(), 0.01))
            except subprocess.TimeoutExpired:
                log("supervisor", f"{c.role} {c.name} ignored SIGTERM: killing it", 4)
                c.proc.kill()
                c.proc.wait()
        self._receive()  # the last heartbeats, while the pids still name the children
        for c in self.children:
            c.proc = None

    def _wait_ready(self, children: list[Child], timeout_s: float = 120.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.stop() and self.failed is None:
            self._receive()
            self._check()
            if all(c.state in ("ready", "running", "done") for c in children):
                return True
            if time.monotonic() > deadline:
                log("supervisor", "workers not ready after "
                    f"{timeout_s:.0f} s: stopping", 3)
                self.failed = 1
                return False
            if self.status is not None:
                self.status.poll(50)
        return False

    # -- status line ----------------------------------------------------------------------
    def status_text(self) -> str:
        """One line: fps per stage, drops, latency p50/p95."""
        parts = []
        drops = 0
        latency = None
        for c in self.children:
            s = c.stats
            drops += int(s.get("dropped", 0) or 0) + int(s.get("send_dropped", 0) or 0)
            if c.role == "output" and s.get("latency_ms"):
                latency = s["latency_ms"]
            parts.append(f"{c.name} {float(s.get('fps', 0.0)):.0f}/s")
        text = " | ".join(parts) + f" | drops {drops}"
        if latency is not None:
            text += f" | latency p50 {latency[0]:.0f} ms p95 {latency[1]:.0f} ms"
        return text

    def _draw(self) -> None:
        if not self.status_line:
            return
        now = time.monotonic()
        if now - self._line_at < 0.5:
            return
        self._line_at = now
        sys.stderr.write("\r\033[K" + self.status_text()[:200])
        sys.stderr.flush()

    # -- main -----------------------------------------------------------------------------
    def run(self) -> int:
        """Run until the replay ends, a signal arrives or a worker fails; the exit status."""
        own_folder = self.run_dir is None
        if own_folder:
            self.run_dir = make_run_folder()
        self.status = make_socket(self.ctx, zmq.PULL, self.config.endpoints.status,
                                  bind=True, hwm=10000)
        self.started_ns = time.time_ns()
        try:
            pipeline = [c for c in self.children if c.role != "grabber"]
            for child in pipeline:
                self._start(child)
            if self._wait_ready(pipeline):
                for child in self.children:
                    if child.role == "grabber":
                        self._start(child)
            while not self.stop() and self.failed is None and not self.done:
                self._receive()
                self._check()
                self._draw()
                self.status.poll(100)
        finally:
            self._stop_all()
            if self.status_line:
                sys.stderr.write("\r\033[K")
            self.status.close(0)
            self.ctx.term()
            if own_folder and self.run_dir is not None:
                remove_run_folder(self.run_dir)
                self.run_dir = None
        if self.failed is not None:
            return self.failed
        if self.stop():
            log("supervisor", f"stopped by signal {self.stop.signum}")
            return self.stop.exit_status
        return 0

    def summary(self) -> dict[str, dict[str, Any]]:
        """The last stats of every worker, by name."""
        return {c.name: dict(c.stats, restarts=c.restarts) for c in self.children}


__all__ = ["PIPELINE_ROLES", "Child", "Supervisor", "worker_commands"]
