"""The wire format of DESIGN section 5: ZeroMQ multipart ``[topic, header, *buffers]``.

Every message of the service, on every socket, is one multipart message:

=========  ================================================================================
frame 0    ``topic``: ASCII bytes, ``frame/<cam>``, ``mask/<cam>``, ``hull``, ``pose``,
           ``stats`` or ``control``. PUB/SUB filters on it by prefix.
frame 1    ``header``: a msgpack map (string keys). Always ``v`` (protocol version,
           :data:`VERSION`), ``seq`` (trigger index: the synchronisation key), ``t_ns``
           (capture time, ``time.time_ns()``). When buffers follow, ``buffers`` is a list
           with one ``{"dtype": str, "shape": [int, ...]}`` per buffer, in order.
frame 2..  ``buffers``: the raw bytes of C-contiguous arrays, sent zero-copy
           (``copy=False``) and received as ``numpy.frombuffer`` views of the ZeroMQ
           frame, never packed inside msgpack.
=========  ================================================================================

A receiver checks ``v`` and rejects any other version, and rejects a message whose frames
do not match its header (:class:`WireError`, an :class:`~service.errors.InputError` naming
the socket and the topic). A subscriber in any language needs only ZeroMQ and msgpack.

Message layouts
---------------
``frame/<cam>`` (grabber -> segmentation)
    header: ``v, seq, t_ns, camera, frame`` (the take's frame index for a replay, else the
    camera's own frame id), ``grab_ns`` (when the grabber handed it to the socket).
    buffers: ``[image]``, uint8 (H, W, 3) BGR.
``mask/<cam>`` (segmentation -> reconstruction)
    header: ``v, seq, t_ns, camera, frame, ms`` (``{"segment": milliseconds}``), ``stamps``
    (``grab``, ``segment``: ``time.time_ns()`` when the frame left the grabber and the
    mask the segmentation).
    buffers: ``[mask]``, uint8 (H, W) 0/1 silhouette, or ``[mask, image]`` when the
    reconstructor textures the surface (the BGR image travels on so that the
    reconstructor need not subscribe to the frames as well).
``hull`` (reconstruction -> tracker)
    header: ``v, seq, t_ns, frame, cameras`` (names whose masks were used), ``missing``
    (names completed without), ``voxel_size`` (metres), ``ms`` (``segment``,
    ``reconstruct``, ``texture``), ``stamps`` (those of the masks, the latest of the set,
    plus ``assembled``: the set released, and ``reconstruct``: the hull sent), ``dropped``
    (a set passed on without a hull: no buffers).
    buffers: ``[positions]`` float32 (M, 3) surface voxel centres, world metres, Z up, or
    ``[positions, colours]`` with uint8 (M, 3) BGR colours.
``pose`` (tracker -> output, and output's public PUB stream)
    header: ``v, seq`` and the fields of a ``poses.jsonl`` line (DESIGN 3.3): ``frame, time,
    t_ns, published_ns, params, joints, cost, iterations, ms`` and ``lost`` / ``dropped`` /
    ``initialising`` (live: received while the initialisation ran, passed on untracked;
    always with ``lost``). On the internal stream ``published_ns`` is absent; the output
    stage sets it when it publishes. Also ``dims``: the subject's segment lengths (for the
    BVH writer), ``missing``, ``voxel_size`` and ``stamps`` (the hull's plus ``received``:
    the hull arrived at the tracker, and ``track``: the pose sent). No buffers internally
    unless Rerun logs the hull (its positions and colours); none on the public stream.
``stats`` (every worker -> supervisor, the status stream; doubles as the heartbeat)
    header: ``v, seq`` (heartbeat counter), ``t_ns, role, name, pid, state``
    (``starting``, ``running``, ``done``), ``count`` (messages processed), ``dropped``,
    ``fps``, ``ms`` (mean milliseconds per message of this stage) and role-specific
    counters (``completed``, ``incomplete``, ``latency_ms`` = ``[p50, p95]`` from the
    output stage). No buffers.
``control`` (in-band on the data streams, so it stays ordered behind the data)
    header: ``v, seq, t_ns, command``. ``command = "eos"``: the end of a replay, with
    ``last_seq`` (the last seq sent) and ``cameras``; every stage forwards it once it has
    passed on everything before it. A segmentation worker adds ``worker`` (its index): the
    grabber sends one eos to each worker, and the reconstructor ends the stream once every
    camera's owner forwarded one, for then all its masks are in. No buffers.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
import zmq

from service.errors import InputError

#: The protocol version every header carries; a receiver rejects any other.
VERSION = 1

#: dtypes allowed in buffers (what the pipeline sends); anything else is corrupt.
ALLOWED_DTYPES = frozenset({"|u1", "|b1", "<u2", "<i4", "<u4", "<i8", "<f4", "<f8", "|i1"})

#: Topics of the service (``frame/`` and ``mask/`` are followed by a camera name).
TOPICS = ("frame/", "mask/", "hull", "pose", "stats", "control")


class WireError(InputError):
    """A message that does not follow the wire format (names the socket and topic)."""


@dataclass
class Message:
    """One received (or to be sent) message.

    Attributes
    ----------
    topic : str
    header : dict
        The msgpack map, ``v`` and ``buffers`` included.
    arrays : list of ndarray
        The buffers as arrays; when received, read-only views of the ZeroMQ frames.
    """

    topic: str
    header: dict[str, Any]
    arrays: list[np.ndarray] = field(default_factory=list)

    @property
    def seq(self) -> int:
        """The synchronisation key."""
        return int(self.header["seq"])

    @property
    def t_ns(self) -> int:
        """Capture time, ``time.time_ns()`` clock."""
        return int(self.header["t_ns"])


def _dtype_str(dtype: np.dtype[Any]) -> str:
    return str(dtype.newbyteorder("<").str) if dtype.byteorder == ">" else str(dtype.str)


def encode(topic: str, header: Mapping[str, Any],
           arrays: Sequence[np.ndarray] = ()) -> list[Any]:
    """The frames of one message, ready for ``send_multipart(..., copy=False)``.

    Parameters
    ----------
    topic : str
    header : mapping
        Must hold ``seq`` and ``t_ns``; ``v`` and ``buffers`` are filled in here.
    arrays : sequence of ndarray
        Sent as raw bytes; a non-contiguous array is copied once to make it contiguous.

    Returns
    -------
    list
        ``[topic bytes, header bytes, *array buffers]`` (the arrays themselves, not copies).
    """
    if "seq" not in header or "t_ns" not in header:
        raise ValueError(f"{topic}: a header needs seq and t_ns")
    contiguous = [np.ascontiguousarray(a) for a in arrays]
    if any(a.dtype.byteorder == ">" for a in contiguous):
        contiguous = [a.astype(a.dtype.newbyteorder("<")) for a in contiguous]
    h = dict(header)
    h["v"] = VERSION
    if contiguous:
        h["buffers"] = [{"dtype": _dtype_str(a.dtype), "shape": list(a.shape)}
                        for a in contiguous]
    else:
        h.pop("buffers", None)
    return [topic.encode("ascii"), msgpack.packb(h, use_bin_type=True), *contiguous]


def send(socket: zmq.Socket[Any], topic: str, header: Mapping[str, Any],
         arrays: Sequence[np.ndarray] = (), flags: int = 0) -> None:
    """Send one message zero-copy (raises ``zmq.Again`` with ``zmq.NOBLOCK`` when full)."""
    socket.send_multipart(encode(topic, header, arrays), flags=flags, copy=False)


def _buffer(frame: Any) -> memoryview:
    if isinstance(frame, zmq.Frame):
        return frame.buffer
    return memoryview(frame)


def decode(frames: Sequence[Any], source: str = "message") -> Message:
    """Check and unpack a received multipart message.

    Parameters
    ----------
    frames : sequence of zmq.Frame or bytes
        As from ``recv_multipart(copy=False)``.
    source : str
        Where it came from (socket endpoint), for the error message.

    Returns
    -------
    Message
        Buffers are read-only ``numpy.frombuffer`` views of the frames (no copy).

    Raises
    ------
    WireError
        Wrong version, malformed header, or buffers that do not match it.
    """
    if len(frames) < 2:
        raise WireError(source, f"corrupt message: {len(frames)} frame(s), need a topic "
                        "and a header")
    try:
        topic = bytes(_buffer(frames[0])).decode("ascii")
    except UnicodeDecodeError:
        raise WireError(source, "corrupt message: the topic is not ASCII") from None
    where = f"{source} {topic!r}"
    try:
        header = msgpack.unpackb(_buffer(frames[1]), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise WireError(where, f"corrupt message: the header is not msgpack ({exc})") from None
    if not isinstance(header, dict):
        raise WireError(where, "corrupt message: the header is not a msgpack map")
    version = header.get("v")
    if version != VERSION:
        raise WireError(where, f"protocol version {version!r}, this program speaks {VERSION}")
    for key in ("seq", "t_ns"):
        if not isinstance(header.get(key), int) or isinstance(header.get(key), bool):
            raise WireError(where, f"corrupt message: header field {key!r} is missing or "
                            "not an integer")
    specs = header.get("buffers", [])
    if not isinstance(specs, list) or len(specs) != len(frames) - 2:
        n = len(specs) if isinstance(specs, list) else "?"
        raise WireError(where, f"corrupt message: the header describes {n} buffer(s), "
                        f"{len(frames) - 2} arrived")
    arrays = []
    for i, (spec, frame) in enumerate(zip(specs, frames[2:], strict=True)):
        try:
            dtype = np.dtype(spec["dtype"])
            shape = tuple(int(s) for s in spec["shape"])
        except (KeyError, TypeError, ValueError):
            raise WireError(where, f"corrupt message: buffer {i} has no valid dtype and "
                            "shape") from None
        if spec["dtype"] not in ALLOWED_DTYPES or any(s < 0 for s in shape):
            raise WireError(where, f"corrupt message: buffer {i}: dtype {spec['dtype']!r} "
                            f"shape {list(shape)} not allowed")
        buf = _buffer(frame)
        expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if buf.nbytes != expected:
            raise WireError(where, f"corrupt message: buffer {i} has {buf.nbytes} bytes, "
                            f"dtype {dtype.str} shape {list(shape)} needs {expected}")
        array = np.frombuffer(buf, dtype=dtype).reshape(shape)
        # Shared with ZeroMQ's frame (and, in-process, with the sender): never written to.
        array.flags.writeable = False
        arrays.append(array)
    return Message(topic, header, arrays)


def recv(socket: zmq.Socket[Any], flags: int = 0, source: str | None = None) -> Message:
    """Receive and decode one message (zero-copy; raises ``zmq.Again`` with NOBLOCK)."""
    frames = socket.recv_multipart(flags=flags, copy=False)
    if source is None:
        try:
            endpoint = socket.get(zmq.LAST_ENDPOINT)
            source = (endpoint.decode() if isinstance(endpoint, bytes) else "") or "socket"
        except zmq.ZMQError:
            source = "socket"
    return decode(frames, source)


def control(command: str, seq: int, **fields: Any) -> tuple[str, dict[str, Any]]:
    """The topic and header of a ``control`` message."""
    return "control", {"seq": int(seq), "t_ns": time.time_ns(), "command": command, **fields}


__all__ = ["ALLOWED_DTYPES", "TOPICS", "VERSION", "Message", "WireError", "control", "decode",
           "encode", "recv", "send"]
