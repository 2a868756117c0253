"""Software triggering from the grabber process: one trigger clock, frames matched to triggers.

Cameras with ``trigger = "software"`` take a picture when told to. The grabber process owns
one :class:`SoftwareTrigger` clock thread for all of its software-triggered cameras: trigger
*i* is due at ``start + i / fps`` and is fired on every such camera at once (one after the
other, microseconds apart), so frames of one trigger show the same instant and carry the
same ``seq`` = *i*, the key by which the sets are matched downstream as for hardware
triggers (:mod:`workers.grabber.sync`, which the reconstruction worker uses).

Which trigger a frame answers is decided per camera by :class:`TriggerLog`. Without a frame
counter it goes by times only: a frame arriving at ``t`` belongs to the oldest trigger still
waiting that was fired at or before ``t`` and less than ``timeout`` before it. A trigger
older than that without a frame is a *timeout* (counted; its set goes on without the
camera, or is dropped, by the ``[sync]`` rules); a frame with no such trigger is *unmatched*
(counted and discarded). With the timeout at most one trigger period (the default), a
trigger the camera ignored never shifts the following frames onto the wrong index.

Times alone put a frame that comes more than a period late (a busy host: the stream thread
or the camera's delivery held up) on the *next* trigger, and discard that trigger's own
frame as unmatched -- at 30 frames/s a 34 ms hiccup. Cameras that count their frames (the
GigE Vision block id, unwrapped: the frame's ``seq`` from the source) say how many frames
they took since the last matched one, so with a counter a frame goes to the trigger that
many indices after the last matched frame's, if that trigger was fired before the frame
arrived and less than :data:`LATE_LIMIT_NS` ago; the triggers it passes over are timeouts
(their frames were lost on the way). The one thing a counter cannot tell is a trigger the
camera ignored (triggered faster than it can follow): the counter then puts the following
frames one index too early, each of them more than ``timeout`` after its trigger. After
:data:`RESYNC_AFTER` such late frames in a row the time rule decides the frame again, which
puts the count back on the right index. Where the counter gives no answer (it went back, or
names a trigger not fired yet) the time rule decides.

The clock and the sleep are injected, so the matching is unit-tested without waiting.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

#: How late a frame may come and still be put on its trigger by the camera's frame counter.
LATE_LIMIT_NS = 1_000_000_000
#: Frames put on a trigger by the counter more than the timeout late, in a row, after which
#: the counter's offset is taken to be wrong (the camera ignored a trigger) and the time rule
#: decides.
RESYNC_AFTER = 3


class TriggerLog:
    """The software triggers sent to one camera, and which of them its frames answer.

    Thread-safe: the trigger clock calls :meth:`fired`, the camera's grabbing thread
    :meth:`match` and :meth:`expire`.

    Parameters
    ----------
    camera : str
    timeout_ns : int
        How long after its trigger a frame may arrive for the time rule, nanoseconds (a
        frame with a counter: up to :data:`LATE_LIMIT_NS`, see the module docstring).
    """

    def __init__(self, camera: str, timeout_ns: int) -> None:
        if timeout_ns <= 0:
            raise ValueError(f"timeout_ns must be > 0, got {timeout_ns}")
        self.camera = camera
        self.timeout_ns = int(timeout_ns)
        self._waiting: deque[tuple[int, int]] = deque()  # (trigger index, fired at ns)
        self._lock = threading.Lock()
        self.fired_count = self.matched = self.timeouts = self.unmatched = 0
        #: Timeouts since the last frame: a camera that answers nothing any more.
        self.consecutive_timeouts = 0
        #: Frames the counter put on a trigger although they came more than the timeout late.
        self.late_frames = 0
        self._last: tuple[int, int] | None = None  # (camera counter, trigger index) matched
        self._late_run = 0
        self._counted = False

    def fired(self, index: int, t_ns: int) -> None:
        """Trigger ``index`` was (is about to be) sent at ``t_ns`` (``time.time_ns()`` clock)."""
        with self._lock:
            self._waiting.append((int(index), int(t_ns)))
            self.fired_count += 1

    def _expire(self, now_ns: int, older_than_ns: int) -> None:
        while self._waiting and now_ns - self._waiting[0][1] >= older_than_ns:
            self._waiting.popleft()
            self.timeouts += 1
            self.consecutive_timeouts += 1

    def _hold_ns(self) -> int:
        # With a counter a late frame can still claim its trigger: keep it that long.
        return max(self.timeout_ns, LATE_LIMIT_NS) if self._counted else self.timeout_ns

    def expire(self, now_ns: int) -> None:
        """Count the triggers that can no longer get a frame at ``now_ns`` as timeouts."""
        with self._lock:
            self._expire(now_ns, self._hold_ns())

    def _take(self, index: int, counter: int | None) -> int:
        while self._waiting[0][0] != index:
            self._waiting.popleft()
            self.timeouts += 1
        self._waiting.popleft()
        self.matched += 1
        self.consecutive_timeouts = 0
        if counter is not None:
            self._last = (counter, index)
        return index

    def _by_counter(self, arrival_ns: int, counter: int) -> int | None:
        if self._last is None or counter <= self._last[0]:
            return None
        index = self._last[1] + counter - self._last[0]
        fired = next((t for i, t in self._waiting if i == index), None)
        if fired is None or fired > arrival_ns:
            return None
        if arrival_ns - fired < self.timeout_ns:
            self._late_run = 0
        elif self._late_run + 1 >= RESYNC_AFTER:
            self._late_run = 0
            return None
        else:
            self._late_run += 1
            self.late_frames += 1
        return self._take(index, counter)

    def match(self, arrival_ns: int, counter: int | None = None) -> int | None:
        """The trigger index of a frame; None: unmatched.

        Parameters
        ----------
        arrival_ns : int
            When the frame arrived (``time.time_ns()`` clock).
        counter : int, optional
            The camera's frame count (increasing by one per frame the camera took, lost
            ones included), where it has one.
        """
        with self._lock:
            if counter is not None:
                self._counted = True
                self._expire(arrival_ns, self._hold_ns())
                index = self._by_counter(arrival_ns, int(counter))
                if index is not None:
                    return index
            self._expire(arrival_ns, self.timeout_ns)
            if self._waiting and self._waiting[0][1] <= arrival_ns:
                return self._take(self._waiting[0][0], counter)
            self.unmatched += 1
            return None

    @property
    def pending(self) -> int:
        """Triggers fired and still waiting for their frame."""
        with self._lock:
            return len(self._waiting)

    def stats(self) -> dict[str, int]:
        """``triggers`` (fired), ``trigger_frames`` (matched), ``trigger_timeouts``,
        ``trigger_unmatched``, ``trigger_pending``, ``trigger_late_frames`` (matched by the
        counter more than the timeout late)."""
        with self._lock:
            return {"triggers": self.fired_count, "trigger_frames": self.matched,
                    "trigger_timeouts": self.timeouts, "trigger_unmatched": self.unmatched,
                    "trigger_pending": len(self._waiting),
                    "trigger_late_frames": self.late_frames}


class SoftwareTrigger:
    """One trigger clock for the software-triggered cameras of a grabber process.

    Parameters
    ----------
    sources : sequence
        The cameras (each with ``camera`` and ``trigger()``).
    fps : float
        Triggers per second.
    timeout_s : float or None
        How long after its trigger a frame may arrive (default: one period, ``1 / fps``).
    clock : callable
        ``time.time_ns``-like wall clock (the clock of the frames' ``t_ns``).
    sleep : callable, optional
        Sleeps a number of seconds (default: waits on the stop event, so :meth:`stop` is
        immediate).

    Attributes
    ----------
    logs : dict of str to TriggerLog
        Per camera.
    late : int
        Triggers fired more than a period after they were due (the schedule then restarts
        from now: indices stay consecutive, the rate dips).
    """

    def __init__(self, sources: Sequence[Any], fps: float, timeout_s: float | None = None,
                 clock: Callable[[], int] = time.time_ns,
                 sleep: Callable[[float], Any] | None = None) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.sources = list(sources)
        self.fps = float(fps)
        self.period_ns = round(1e9 / self.fps)
        timeout_ns = self.period_ns if timeout_s is None else round(timeout_s * 1e9)
        self.logs = {s.camera: TriggerLog(s.camera, timeout_ns) for s in self.sources}
        self.next_index = 0
        self.late = 0
        self._clock = clock
        self._stop = threading.Event()
        self._sleep = sleep if sleep is not None else self._stop.wait
        self._start_ns: int | None = None
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def fire_due(self) -> int | None:
        """Wait for the next trigger's time and fire it on every camera; its index (None:
        stopped while waiting)."""
        now = self._clock()
        if self._start_ns is None:
            self._start_ns = now
        due = self._start_ns + self.next_index * self.period_ns
        if now < due:
            self._sleep((due - now) / 1e9)
            if self._stop.is_set():
                return None
        elif now - due > self.period_ns:
            # Behind by more than a period (the process was starved): fire now and count
            # from here rather than firing a burst the cameras could not follow.
            self.late += 1
            self._start_ns = now - self.next_index * self.period_ns
        index = self.next_index
        for source in self.sources:
            # Logged before it is sent: its frame can never arrive before its trigger.
            self.logs[source.camera].fired(index, self._clock())
            source.trigger()
        self.next_index += 1
        return index

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self.fire_due()
        except BaseException as exc:  # reported by the grabber's main thread
            self.error = exc

    def start(self) -> None:
        """Start firing on a thread of its own."""
        self._thread = threading.Thread(target=self._run, name="software-trigger", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop firing (the triggers already sent may still get their frames)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def pending(self) -> int:
        """Triggers still waiting for a frame, over all cameras."""
        return sum(log.pending for log in self.logs.values())

    def stats(self) -> dict[str, int]:
        """The cameras' counters summed, plus ``trigger_late``."""
        out: dict[str, int] = {}
        for log in self.logs.values():
            for key, value in log.stats().items():
                out[key] = out.get(key, 0) + value
        out["trigger_late"] = self.late
        return out


__all__ = ["SoftwareTrigger", "TriggerLog"]
