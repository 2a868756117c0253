"""Replay of one camera of a take, as if it were a live camera.

Config table (``[cameras.<name>]``)::

    backend = "replay"
    take = "path/to/take"      # the take folder (unless the caller passes an opened Take)
    pace = "realtime"          # or "fast"
    camera = "cam0"            # optional: the take's camera to play (default: this camera's name)

Pacing:

``realtime``
    Frame *i* is due at ``start + i / fps`` (the take's fps). :meth:`ReplaySource.grab`
    waits for the next due frame; a consumer that is late gets the newest due frame and the
    frames it missed are skipped without decoding and counted as ``dropped``, as a live
    camera would lose them.
``fast``
    Every call returns the next frame at once; nothing is dropped, the consumer sets the pace
    (back-pressure).

The clock and the sleep function are injectable, so pacing is tested without waiting.
``seq`` is the take's frame index; ``t_ns`` is when the frame was read (``clock()``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal

from service.errors import InputError
from service.take import CameraReader, Take
from workers.grabber.sources import GrabbedFrame, spec_field

Pace = Literal["realtime", "fast"]
PACES: tuple[Pace, ...] = ("realtime", "fast")


class ReplaySource:
    """One camera of a take, paced like a live camera or as fast as it is pulled.

    Parameters
    ----------
    take : Take
        The opened take (not closed by this source).
    camera : str
        The name frames are published under.
    take_camera : str, optional
        The take's camera to play (default ``camera``).
    pace : {"realtime", "fast"}
    clock : callable, optional
        Wall clock in integer nanoseconds (default ``time.time_ns``).
    sleep : callable, optional
        Sleeps a number of seconds (default ``time.sleep``).
    start_ns : int, optional
        When frame 0 is due (``clock`` time); default: when :meth:`open` is called. Give all
        cameras of a take the same value so that their frames are due together.
    start_index : int, optional
        The first frame to deliver (a restarted grabber resumes after the last frame it
        sent); with realtime pacing frame ``start_index`` is due at ``start_ns +
        start_index / fps``.
    """

    def __init__(self, take: Take, camera: str, take_camera: str | None = None,
                 pace: Pace = "realtime", clock: Callable[[], int] = time.time_ns,
                 sleep: Callable[[float], None] = time.sleep, start_ns: int | None = None,
                 start_index: int = 0) -> None:
        if pace not in PACES:
            raise InputError(f"[cameras.{camera}].pace",
                             f"expected one of {', '.join(PACES)}, got {pace!r}")
        name = take_camera or camera
        if name not in take.sources:
            raise InputError(take.path, f"camera {name!r} is not in the take (it has "
                             f"{', '.join(take.sources)})")
        self.camera = camera
        self.take = take
        self.pace: Pace = pace
        self.fps = float(take.fps)
        self.n_frames = take.n_frames
        self._source = take.sources[name]
        self._clock = clock
        self._sleep = sleep
        self._start_ns = start_ns
        self._reader: CameraReader | None = None
        if not 0 <= start_index:
            raise InputError(f"[cameras.{camera}]", f"cannot start at frame {start_index}")
        self._start_index = int(start_index)
        self._next = self._start_index  # the next frame index to deliver
        self._completed = 0
        self._dropped = 0

    # -- FrameSource --------------------------------------------------------
    def open(self) -> None:
        """Start the replay (realtime: frame 0 is due now, or at ``start_ns``)."""
        # The take's own reader: it skips ahead by grabbing without decoding, which is
        # what a late consumer needs.
        self._reader = CameraReader(self._source)
        if self._start_ns is None:
            self._start_ns = self._clock() - round(self._start_index * 1e9 / self.fps)
        self._next = self._start_index

    def due_ns(self, index: int) -> int:
        """When frame ``index`` is due (``clock`` time, ns); realtime pacing only."""
        if self._start_ns is None:
            raise RuntimeError("the replay is not open")
        return self._start_ns + round(index * 1e9 / self.fps)

    def grab(self, timeout_s: float) -> GrabbedFrame | None:
        """The next frame; None if (realtime) none is due within ``timeout_s``.

        Raises
        ------
        EOFError
            After the take's last frame.
        """
        if self._reader is None:
            raise RuntimeError("the replay is not open")
        if self._next >= self.n_frames:
            raise EOFError(f"{self.camera}: end of take ({self.n_frames} frames)")
        index = self._next
        if self.pace == "realtime":
            now = self._clock()
            # The newest frame already due; frames between are lost, as with a live camera.
            newest_due = min(int((now - self.due_ns(0)) * self.fps // 1e9), self.n_frames - 1)
            if newest_due > index:
                self._dropped += newest_due - index
                index = newest_due
            wait_s = (self.due_ns(index) - now) / 1e9
            if wait_s > 0:
                if wait_s > timeout_s:
                    self._sleep(max(timeout_s, 0.0))
                    return None
                self._sleep(wait_s)
        image = self._reader.read(index)
        self._next = index + 1
        self._completed += 1
        return GrabbedFrame(seq=index, t_ns=self._clock(), image=image, camera=self.camera)

    def trigger(self) -> None:
        """No-op: a replay is paced by its clock (or its consumer)."""

    def close(self) -> None:
        """Release the video (the take stays open)."""
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def stats(self) -> dict[str, int | float | str]:
        """``completed``, ``dropped`` (realtime, consumer late), ``position``, ``frames``."""
        return {"backend": "replay", "pace": self.pace, "completed": self._completed,
                "failed": 0, "underruns": 0, "dropped": self._dropped,
                "position": self._next, "frames": self.n_frames}


def from_spec(spec: Mapping[str, Any], camera_name: str, take: Take | None = None,
              clock: Callable[[], int] = time.time_ns, sleep: Callable[[float], None] = time.sleep,
              start_ns: int | None = None, start_index: int = 0) -> ReplaySource:
    """A :class:`ReplaySource` from a ``backend = "replay"`` config table (see the module)."""
    pace = spec_field(spec, "pace", camera_name, str, "realtime")
    take_camera = spec_field(spec, "camera", camera_name, str)
    if take is None:
        path = spec_field(spec, "take", camera_name, (str, Path), required=True)
        take = Take.open(path)
    return ReplaySource(take, camera_name, take_camera, pace, clock, sleep, start_ns,
                        start_index)
