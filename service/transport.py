"""Socket helpers: every socket of the service is made here, with the same options.

- ``linger = 0``: a stopping process never hangs on unsent messages.
- High-water marks from the config: ``hwm_fast`` (replay ``--pace fast``: a full queue
  blocks the sender, which is the back-pressure that slows the grabbers down, so nothing is
  lost) or ``hwm_live`` (live cameras and ``--pace realtime``: a small queue, a sender that
  never blocks and counts what it could not queue, and receivers that drain their queue
  and keep only the newest message per camera -- drop-oldest).
- ZeroMQ's ``CONFLATE`` would keep only the newest message but does not work with
  multipart messages, hence :func:`drain_newest`.
- Frames go from a grabber's ROUTER to the segmentation worker that owns the camera
  (:func:`camera_worker`; workers are DEALERs with the identity :func:`worker_identity`).
- Endpoints come from the config (TCP on 127.0.0.1 by default, IPC on one host).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from service import wire
from service.errors import InputError

Socket = zmq.Socket[Any]


def _prepare_ipc(endpoint: str) -> None:
    if endpoint.startswith("ipc://"):
        path = Path(endpoint[len("ipc://"):])
        path.parent.mkdir(parents=True, exist_ok=True)


def make_socket(ctx: zmq.Context[Any], kind: int, endpoint: str, *, bind: bool,
                hwm: int = 1000, subscribe: tuple[str, ...] = ("",)) -> Socket:
    """A socket bound or connected to ``endpoint`` with linger 0 and both HWMs set.

    Raises
    ------
    InputError
        When the endpoint cannot be bound (in use, bad address), naming it.
    """
    sock = ctx.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.SNDHWM, hwm)
    sock.setsockopt(zmq.RCVHWM, hwm)
    if kind == zmq.SUB:
        for topic in subscribe:
            sock.setsockopt(zmq.SUBSCRIBE, topic.encode("ascii"))
    try:
        if bind:
            _prepare_ipc(endpoint)
            sock.bind(endpoint)
        else:
            sock.connect(endpoint)
    except zmq.ZMQError as exc:
        sock.close(0)
        raise InputError(endpoint, f"cannot {'bind' if bind else 'connect'}: {exc}") from None
    return sock


class Sender:
    """Sends messages with the mode's policy: block (back-pressure) or drop and count.

    Parameters
    ----------
    socket : zmq.Socket
        A PUSH (or PUB) socket.
    live : bool
        True: never block; a message that finds the queue full is dropped and counted.
        False: block until the peer takes it, waking every ``poll_ms`` to check ``stopping``.
    stopping : callable, optional
        Returns True when the process should stop; a blocked send then gives up.
    """

    def __init__(self, socket: Socket, live: bool, stopping: Callable[[], bool] | None = None,
                 poll_ms: int = 100) -> None:
        self.socket = socket
        self.live = live
        self.stopping = stopping or (lambda: False)
        self.poll_ms = poll_ms
        self.sent = 0
        self.dropped = 0

    def send(self, topic: str, header: dict[str, Any], arrays: list[np.ndarray] | tuple[
            np.ndarray, ...] = (), must_arrive: bool = False) -> bool:
        """Send one message; False when it was dropped (live) or the process is stopping.

        ``must_arrive`` (control messages) blocks even in live mode.
        """
        frames = wire.encode(topic, header, arrays)
        if self.live and not must_arrive:
            try:
                self.socket.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
            except zmq.Again:
                self.dropped += 1
                return False
            self.sent += 1
            return True
        while True:
            if self.socket.poll(self.poll_ms, zmq.POLLOUT):
                self.socket.send_multipart(frames, copy=False)
                self.sent += 1
                return True
            if self.stopping():
                return False


def worker_identity(index: int) -> bytes:
    """The ZeroMQ routing identity of segmentation worker ``index``."""
    return f"seg{index}".encode("ascii")


def camera_worker(cameras: list[str], camera: str, n_workers: int) -> int:
    """The segmentation worker that owns ``camera`` (cameras dealt in config order).

    Each camera always goes to the same worker, so its background model sees every one of
    its frames in order (as in the one-process pipeline) and a live background is built
    from consecutive frames.
    """
    return cameras.index(camera) % n_workers


def eos_cameras(header: Mapping[str, Any], cameras: list[str], n_workers: int) -> set[str]:
    """The cameras an ``eos`` forwarded by a segmentation worker ends.

    The grabber sends its ``eos`` (``cameras``: its own) to every segmentation worker, behind
    the frames; each forwards it (``worker``: its index) behind its masks. A camera's masks
    have all arrived once its owner's copy has: the other workers' copies say nothing of it.
    A header without ``worker`` ends all its cameras. Cameras not in ``cameras`` are ignored.
    """
    ended = [str(c) for c in header.get("cameras", []) if c in cameras]
    worker = header.get("worker")
    if worker is None:
        return set(ended)
    return {c for c in ended if camera_worker(cameras, c, n_workers) == int(worker)}


class RoutedSender:
    """Sends to one named peer of a ROUTER socket, with the mode's policy.

    ``ROUTER_MANDATORY`` makes a full or absent peer an error instead of a silent drop:
    live mode then drops and counts, back-pressure mode retries every millisecond (until the
    peer has room, or is back after a restart) and gives up only when ``stopping``.
    """

    def __init__(self, socket: Socket, live: bool,
                 stopping: Callable[[], bool] | None = None) -> None:
        socket.setsockopt(zmq.ROUTER_MANDATORY, 1)
        # A restarted worker reconnects under the same identity and takes its pipe over.
        socket.setsockopt(zmq.ROUTER_HANDOVER, 1)
        self.socket = socket
        self.live = live
        self.stopping = stopping or (lambda: False)
        self.sent = 0
        self.dropped = 0

    def send(self, peer: bytes, topic: str, header: dict[str, Any],
             arrays: list[np.ndarray] | tuple[np.ndarray, ...] = (),
             must_arrive: bool = False) -> bool:
        """Send one message to ``peer``; False when dropped (live) or stopping."""
        frames = [peer, *wire.encode(topic, header, arrays)]
        while True:
            try:
                self.socket.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
                self.sent += 1
                return True
            except zmq.ZMQError as exc:
                if exc.errno not in (zmq.EAGAIN, zmq.EHOSTUNREACH):
                    raise
            if (self.live and not must_arrive) or self.stopping():
                self.dropped += 1
                return False
            time.sleep(0.001)


def drain_newest(socket: Socket, key: Callable[[wire.Message], str],
                 first: wire.Message, source: str) -> tuple[list[wire.Message], int]:
    """Read everything queued after ``first``; keep the newest message per ``key``.

    Control messages are always kept (in order, after the data). Returns the kept messages,
    oldest first, and how many were dropped.
    """
    newest: dict[str, wire.Message] = {}
    controls: list[wire.Message] = []
    dropped = 0
    msg: wire.Message | None = first
    while msg is not None:
        if msg.topic == "control":
            controls.append(msg)
        else:
            k = key(msg)
            if k in newest:
                dropped += 1
            newest[k] = msg
        try:
            msg = wire.recv(socket, zmq.NOBLOCK, source)
        except zmq.Again:
            msg = None
    kept = sorted(newest.values(), key=lambda m: m.seq)
    return kept + controls, dropped


def drop_stale_sets(messages: list[wire.Message], reached: dict[str, int],
                    cameras: list[str]) -> tuple[list[wire.Message], int]:
    """Drop-oldest by whole frame sets: keep the messages of the newest ``seq`` every camera
    has reached, and newer ones; drop older ones.

    A camera has reached ``seq`` s when a message of it with ``seq >= s`` is in
    ``messages`` or was handled before (``reached[camera]``, updated here). Dropping each
    camera's older frames on its own (newest per camera) would break sets up: a set with
    a camera dropped waits in the reconstructor for that camera's next frame, or goes on
    without it, while dropping whole sets keeps the sets that go on complete.

    Parameters
    ----------
    messages : list of wire.Message
        Data messages with a ``camera`` header, any order.
    reached : dict of str to int
        Newest ``seq`` handled per camera so far; updated with the kept messages.
    cameras : list of str
        The cameras whose sets are kept whole (a worker's own cameras).

    Returns
    -------
    kept : list of wire.Message
        Oldest ``seq`` first, then in the order given.
    dropped : int
    """
    newest = dict(reached)
    for m in messages:
        cam = str(m.header.get("camera", ""))
        newest[cam] = max(newest.get(cam, -1), m.seq)
    floor = min((newest.get(c, -1) for c in cameras), default=-1)
    kept = sorted((m for m in messages if m.seq >= floor), key=lambda m: m.seq)
    for m in kept:
        cam = str(m.header.get("camera", ""))
        reached[cam] = max(reached.get(cam, -1), m.seq)
    return kept, len(messages) - len(kept)


def receive_batch(socket: Socket, heartbeat: Any, live: bool, source: str,
                  timeout_ms: int = 100, sets: tuple[dict[str, int], list[str]] | None = None
                  ) -> list[wire.Message] | None:
    """The next messages of a worker's input, or ``None`` after ``timeout_ms`` of silence.

    Live (drop-oldest) inputs are drained to the newest message per topic, the skipped
    ones counted on ``heartbeat.dropped``; with ``sets = (reached, cameras)`` (a
    segmentation worker's frames) to the newest whole frame sets instead
    (:func:`drop_stale_sets`). Otherwise one message at a time (back-pressure keeps
    everything). A quiet poll still beats the heartbeat, so an idle worker stays alive for
    the supervisor.
    """
    if not socket.poll(timeout_ms):
        heartbeat.beat()
        return None
    first = wire.recv(socket, 0, source)
    if not live:
        return [first]
    if sets is None:
        batch, dropped = drain_newest(socket, lambda m: m.topic, first, source)
    else:
        everything, _ = drain_newest(socket, lambda m: f"{m.topic}#{m.seq}", first, source)
        data = [m for m in everything if m.topic != "control"]
        batch, dropped = drop_stale_sets(data, sets[0], sets[1])
        batch += [m for m in everything if m.topic == "control"]
    heartbeat.dropped += dropped
    return batch


def bind_monitored(ctx: zmq.Context[Any], kind: int, endpoint: str,
                   hwm: int) -> tuple[Socket, Socket]:
    """A bound socket and a monitor of its handshakes (set up before the bind, so that a
    peer already waiting to connect is not missed); see :func:`wait_for_peers`."""
    sock = ctx.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.SNDHWM, hwm)
    sock.setsockopt(zmq.RCVHWM, hwm)
    monitor = sock.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED)
    try:
        _prepare_ipc(endpoint)
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        monitor.close(0)
        sock.close(0)
        raise InputError(endpoint, f"cannot bind: {exc}") from None
    return sock, monitor


def wait_for_peers(socket: Socket, monitor: Socket, n_peers: int, timeout_s: float,
                   tick: Callable[[], bool] | None = None) -> int:
    """Wait until ``n_peers`` peers have completed the handshake with a bound socket.

    Live senders never block, so a message sent before the peers connect would be dropped;
    a grabber waits here first. ``tick`` is called about every 0.1 s (heartbeats) and ends
    the wait when it returns True. Returns the number of peers seen (less on timeout).
    """
    from zmq.utils.monitor import recv_monitor_message

    seen = 0
    deadline = time.monotonic() + timeout_s
    try:
        while seen < n_peers:
            if time.monotonic() > deadline or (tick is not None and tick()):
                break
            if not monitor.poll(100):
                continue
            event = recv_monitor_message(monitor)
            if event["event"] == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                seen += 1
    finally:
        with contextlib.suppress(zmq.ZMQError):
            socket.disable_monitor()
        monitor.close(0)
    return seen


__all__ = ["RoutedSender", "Sender", "Socket", "bind_monitored", "camera_worker",
           "drain_newest", "drop_stale_sets", "eos_cameras", "make_socket", "wait_for_peers",
           "worker_identity"]
