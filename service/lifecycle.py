"""Process lifecycle: signals to a clean stop, and heartbeats on the status stream.

Every worker installs :class:`StopSignal` (SIGINT and SIGTERM set a flag; the main loop
polls its sockets with a short timeout, sees the flag, flushes and exits) and reports
through a :class:`Heartbeat`: a ``stats`` message on the status stream every
``heartbeat_s`` seconds with its counters. The supervisor uses those messages both as the
liveness signal and for the status line.

No orphans: a worker the supervisor started stops when the supervisor dies, even by SIGKILL
(:func:`watch_supervisor`). Run folders (:func:`make_run_folder`) hold the supervisor's pid
file, so that the next start removes the folder of a supervisor that could not
(:func:`remove_stale_run_folders`).
"""

from __future__ import annotations

import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path
from types import FrameType
from typing import Any

import zmq

from service import wire


class StopSignal:
    """SIGINT / SIGTERM set a flag instead of raising (so files are flushed on the way out).

    Attributes
    ----------
    signum : int or None
        The signal received (None: none yet).
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, self._handle)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.signum = signum

    def __call__(self) -> bool:
        """True once a stop was asked for."""
        return self.signum is not None

    @property
    def exit_status(self) -> int:
        """0 for SIGTERM (a requested stop), 130 for SIGINT (an interrupt)."""
        return 130 if self.signum == signal.SIGINT else 0


#: Set by the supervisor for its children: its pid (a worker without it -- started by
#: systemd or by hand -- has no supervisor to outlive) and its run folder.
SUPERVISOR_PID_ENV = "HULLTRACK_SUPERVISOR_PID"
RUN_DIR_ENV = "HULLTRACK_RUN_DIR"
#: Seconds a worker whose supervisor died may take to stop cleanly before it is ended.
ORPHAN_GRACE_S = 10.0
#: The file in a run folder naming the supervisor that owns it: "<pid> <start time>".
PID_FILE = "supervisor.pid"
#: What every run folder's name starts with (``tempfile.mkdtemp(prefix=...)``).
RUN_PREFIX = "hulltrack-"


def die_with_parent() -> None:
    """Ask Linux to send SIGTERM to this process when its parent dies (PR_SET_PDEATHSIG).

    A no-op on other systems. Called by the worker itself (:func:`watch_supervisor`), not as
    a ``preexec_fn``, which is unsafe in a process with threads (ZeroMQ's).
    """
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def watch_supervisor(on_lost: Any, grace_s: float, role: str = "worker") -> bool:
    """Make a worker the supervisor started stop when the supervisor dies, however it died.

    Does nothing unless :data:`SUPERVISOR_PID_ENV` is set (a worker started by systemd or by
    hand has no supervisor). Otherwise: ``PR_SET_PDEATHSIG`` = SIGTERM (the worker's normal
    clean stop, at once), and a thread that notices when the parent is no longer the
    supervisor -- also when it died before the ``prctl`` -- calls ``on_lost()`` and, if the
    worker is still alive ``grace_s`` later (stuck in a long computation), ends it with
    ``os._exit(1)``.

    Returns
    -------
    bool
        Whether the worker is watched.
    """
    expected = os.environ.get(SUPERVISOR_PID_ENV)
    if not expected or not expected.isdigit():
        return False
    die_with_parent()
    parent = int(expected)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.25)
        log(role, f"supervisor (pid {parent}) gone: stopping", 4)
        on_lost()
        time.sleep(grace_s)
        log(role, f"still running {grace_s:.0f} s after the supervisor died: exiting", 3)
        os._exit(1)

    threading.Thread(target=watch, name="supervisor-watch", daemon=True).start()
    return True


def _start_time(pid: int) -> str | None:
    """Process ``pid``'s start time (clock ticks after boot; /proc/PID/stat field 22), or
    None when it does not run (a zombie does not run)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rfind(")") + 2:].split()  # after "pid (comm) "
    if not fields or fields[0] == "Z":
        return None
    return fields[19]


def make_run_folder() -> Path:
    """A private run folder (IPC sockets, grabber progress) with the supervisor's pid file.

    First removes the run folders of supervisors that died without cleaning up (killed with
    SIGKILL): see :func:`remove_stale_run_folders`. Remove the folder with
    :func:`remove_run_folder` at the end.
    """
    remove_stale_run_folders()
    folder = Path(tempfile.mkdtemp(prefix=RUN_PREFIX))
    pid = os.getpid()
    (folder / PID_FILE).write_text(f"{pid} {_start_time(pid) or 0}\n", encoding="ascii")
    return folder


def remove_run_folder(folder: Path) -> None:
    """Remove a run folder (idempotent)."""
    shutil.rmtree(folder, ignore_errors=True)


def remove_stale_run_folders(parent: Path | None = None) -> list[Path]:
    """Remove the run folders whose supervisor is dead; the folders removed.

    Only folders named ``hulltrack-*`` in ``parent`` (default: the temporary folder) that
    hold a :data:`PID_FILE` are considered, and only those whose pid no longer runs, or
    runs with another start time (the pid was reused), are removed: folders of running
    services and anything without a pid file are left alone.
    """
    base = Path(parent) if parent is not None else Path(tempfile.gettempdir())
    removed: list[Path] = []
    try:
        candidates = list(base.glob(f"{RUN_PREFIX}*"))
    except OSError:
        return removed
    for folder in candidates:
        try:
            pid_text, started = (folder / PID_FILE).read_text(encoding="ascii").split()
            pid = int(pid_text)
        except (OSError, ValueError):
            continue
        running = _start_time(pid)
        if running is None or (started != "0" and running != started):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def log(role: str, message: str, priority: int = 6) -> None:
    """One log line on stderr; with a syslog ``<priority>`` prefix when not a terminal.

    journald reads the prefix (``SyslogLevelPrefix=``) and stores one entry per line.
    """
    # On a terminal: clear the supervisor's status line first; elsewhere the syslog prefix.
    prefix = "\r\033[K" if sys.stderr.isatty() else f"<{priority}>"
    print(f"{prefix}hulltrack[{role}]: {message}", file=sys.stderr, flush=True)


class Heartbeat:
    """Counters of one worker, sent as ``stats`` on the status stream by a thread of its own.

    The main loop only updates counters (:meth:`processed`, :meth:`beat`); the thread, the
    only user of the status socket, sends them every ``interval_s``, so a worker busy for
    seconds (the tracker's initialisation, a sender blocked by back-pressure) still shows
    it is alive, and only a dead or wedged process falls silent.

    Parameters
    ----------
    socket : zmq.Socket
        A PUSH socket connected to the supervisor's status endpoint (used by the thread).
    role, name : str
    interval_s : float
        Seconds between messages.
    """

    def __init__(self, socket: zmq.Socket[Any], role: str, name: str,
                 interval_s: float) -> None:
        self.socket = socket
        self.role = role
        self.name = name
        self.interval_s = interval_s
        self.seq = 0
        self.state = "starting"
        self.count = 0
        self.dropped = 0
        self.extra: dict[str, Any] = {}
        self._ms: deque[float] = deque(maxlen=200)
        self._times: deque[float] = deque(maxlen=200)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, name="heartbeat", daemon=True)
        self._thread.start()

    def processed(self, ms: float, n: int = 1) -> None:
        """Count ``n`` messages handled in ``ms`` milliseconds."""
        with self._lock:
            self.count += n
            self._ms.append(ms)
            self._times.append(time.monotonic())

    def fps(self) -> float:
        """Messages per second over the recent window."""
        with self._lock:
            if len(self._times) < 2:
                return 0.0
            span = self._times[-1] - self._times[0]
            return (len(self._times) - 1) / span if span > 0 else 0.0

    def beat(self, state: str | None = None, force: bool = False, **extra: Any) -> None:
        """Update the state and counters; a new state (or ``force``) is sent at once."""
        with self._lock:
            if state is not None and state != self.state:
                self.state = state
                force = True
            self.extra.update(extra)
        if force:
            self._wake.set()

    def _header(self) -> dict[str, Any]:
        fps = self.fps()
        with self._lock:
            self.seq += 1
            ms = sum(self._ms) / len(self._ms) if self._ms else 0.0
            return {"seq": self.seq, "t_ns": time.time_ns(), "role": self.role,
                    "name": self.name, "pid": os.getpid(), "state": self.state,
                    "count": self.count, "dropped": self.dropped, "fps": fps, "ms": ms,
                    "cpu_s": time.process_time(), **self.extra}

    def _send(self) -> None:
        try:
            self.socket.send_multipart(wire.encode("stats", self._header()), flags=zmq.NOBLOCK)
        except zmq.Again:
            pass

    def _run(self) -> None:
        while not self._closing.is_set():
            self._send()
            self._wake.wait(self.interval_s)
            self._wake.clear()

    def close(self) -> None:
        """Stop the thread and send the final counters."""
        self._closing.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        self._send()


__all__ = ["PID_FILE", "RUN_DIR_ENV", "SUPERVISOR_PID_ENV", "Heartbeat", "StopSignal",
           "die_with_parent", "log", "make_run_folder", "remove_run_folder",
           "remove_stale_run_folders", "watch_supervisor"]


class WorkerRuntime:
    """What every worker process starts with: a context, the stop flag, its heartbeat.

    Parameters
    ----------
    status_endpoint : str
        The supervisor's status stream.
    role, name : str
    heartbeat_s : float
    """

    def __init__(self, status_endpoint: str, role: str, name: str,
                 heartbeat_s: float) -> None:
        from service.transport import make_socket

        self.role = role
        self.name = name
        self.stop = StopSignal()
        # Started by a supervisor: stop with it (no orphans), even if it is SIGKILLed.
        self.supervised = watch_supervisor(lambda: self.stop._handle(signal.SIGTERM, None),
                                           ORPHAN_GRACE_S, role)
        self.ctx: zmq.Context[Any] = zmq.Context()
        self._sockets: list[zmq.Socket[Any]] = []
        status = make_socket(self.ctx, zmq.PUSH, status_endpoint, bind=False, hwm=100)
        self._sockets.append(status)
        self.heartbeat = Heartbeat(status, role, name, heartbeat_s)
        self.heartbeat.beat(force=True)

    def socket(self, kind: int, endpoint: str, *, bind: bool, hwm: int) -> zmq.Socket[Any]:
        """A socket closed with the runtime (see :func:`service.transport.make_socket`)."""
        from service.transport import make_socket

        sock = make_socket(self.ctx, kind, endpoint, bind=bind, hwm=hwm)
        self._sockets.append(sock)
        return sock

    def close(self) -> None:
        """A last heartbeat (``stopped``, with the final counters); close every socket."""
        self.heartbeat.beat("stopped")
        self.heartbeat.close()
        for s in self._sockets[1:]:
            s.close(0)
        # The status socket alone waits a little, so that the last heartbeat gets out.
        self._sockets[0].close(linger=500)
        self.ctx.term()


__all__ += ["WorkerRuntime"]
