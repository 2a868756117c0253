"""Matching the frames of triggered cameras into sets by trigger index (pure logic).

Every camera delivers its frames in increasing ``seq`` (its trigger index); frames of the same
trigger share ``seq``. :class:`FrameSetMatcher` collects them and hands out one
:class:`MatchedSet` per trigger, in increasing ``seq``:

- a set is complete as soon as every camera delivered its frame;
- a set missing a camera is *final* as soon as that camera delivered a later frame (cameras
  deliver in order, so the missing frame will never come), or when ``timeout_s`` has passed
  since the set's first frame arrived (a camera gone silent does not stall the pipeline);
  with ``in_order=False`` (frames that passed through several parallel workers, which may
  overtake each other) only the timeout makes an incomplete set final, and a complete set
  waits until every older one is final;
- a final set missing cameras is completed without them (``missing = "complete"``, when it
  still has ``min_cameras``) or marked dropped (``missing = "drop"``, or too few cameras);
  both are counted;
- a frame arriving for a set already handed out is discarded and counted as ``late``;
- with ``timeout_needs_end`` (back-pressure: a set is only incomplete when a worker died, and
  a worker restarted after dying delivers later frames, which make the set final) a set
  times out only after :meth:`FrameSetMatcher.end_stream`: on a loaded machine one worker
  may run seconds behind another, and a newer set having begun says nothing.

:func:`keep_newest_complete` is the live drop-oldest rule on a batch of handed-out sets:
every set older than the newest complete one is dropped.

Nothing here reads a clock by itself: the clock is injected (``clock``), so that every case
is unit-tested without waiting. No threads, no I/O.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Generic, Literal, TypeVar

T = TypeVar("T")
Missing = Literal["complete", "drop"]


@dataclass(frozen=True)
class MatchedSet(Generic[T]):
    """The frames of one trigger.

    Attributes
    ----------
    seq : int
        The trigger index.
    items : dict of str to T
        Camera -> its frame, in the matcher's camera order; only the cameras that delivered.
    missing : tuple of str
        Cameras without a frame for this trigger (empty for a complete set).
    dropped : bool
        True when the set is not to be processed (``missing = "drop"``, or fewer than
        ``min_cameras`` frames); ``items`` still holds what arrived.
    """

    seq: int
    items: dict[str, T]
    missing: tuple[str, ...] = ()
    dropped: bool = False

    @property
    def complete(self) -> bool:
        """Whether every camera delivered."""
        return not self.missing


@dataclass
class _Pending(Generic[T]):
    first_seen: float
    items: dict[str, T] = field(default_factory=dict)


class FrameSetMatcher(Generic[T]):
    """Frames of several cameras in, frame sets by trigger index out.

    Parameters
    ----------
    cameras : sequence of str
        The cameras expected in every set.
    timeout_s : float
        How long a set may wait for a silent camera, seconds after its first frame.
    missing : {"complete", "drop"}
        What becomes of a set that is final with cameras missing.
    min_cameras : int
        With ``missing = "complete"``: fewer frames than this and the set is dropped anyway.
    clock : callable
        Monotonic clock in seconds (default ``time.monotonic``).
    max_pending : int
        Most sets kept waiting at once; beyond it the oldest is made final (bounds memory
        when a camera is gone for good and the timeout is long).
    in_order : bool
        Whether each camera's frames arrive in increasing ``seq`` (straight from a grabber,
        or through one worker per camera: True; a camera's frames spread over parallel
        workers: False).
    timeout_needs_end : bool
        A set times out only once the stream ended (:meth:`end_stream`): under
        back-pressure a missing frame may simply be slow, however many newer sets began.
    """

    def __init__(self, cameras: Sequence[str], timeout_s: float, missing: Missing = "complete",
                 min_cameras: int = 1, clock: Callable[[], float] = time.monotonic,
                 max_pending: int = 64, in_order: bool = True,
                 timeout_needs_end: bool = False) -> None:
        if not cameras:
            raise ValueError("need at least one camera")
        if len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras appear twice: {list(cameras)}")
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        if missing not in ("complete", "drop"):
            raise ValueError(f"missing must be 'complete' or 'drop', got {missing!r}")
        if not 1 <= min_cameras <= len(cameras):
            raise ValueError(f"min_cameras must be in 1..{len(cameras)}, got {min_cameras}")
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        self.cameras = tuple(cameras)
        self.timeout_s = float(timeout_s)
        self.missing: Missing = missing
        self.min_cameras = int(min_cameras)
        self.max_pending = int(max_pending)
        self.in_order = bool(in_order)
        self.timeout_needs_end = bool(timeout_needs_end)
        self._ended = False
        self._clock = clock
        self._pending: dict[int, _Pending[T]] = {}
        self._newest: dict[str, int] = {}  # camera -> the newest seq it delivered
        self._emitted_up_to = -1  # every set with seq <= this has been handed out
        self.counts = {"complete": 0, "partial": 0, "dropped": 0, "late": 0, "duplicates": 0}
        self.missing_by_camera = dict.fromkeys(self.cameras, 0)

    # -- input --------------------------------------------------------------
    def add(self, camera: str, seq: int, item: T) -> list[MatchedSet[T]]:
        """Take one frame; return the sets that became final (in increasing ``seq``).

        Raises
        ------
        ValueError
            For a camera not in ``cameras`` or a negative ``seq``.
        """
        if camera not in self.missing_by_camera:
            raise ValueError(f"unknown camera {camera!r} (expected one of {self.cameras})")
        if seq < 0:
            raise ValueError(f"seq must be >= 0, got {seq}")
        now = self._clock()
        if seq <= self._emitted_up_to:
            self.counts["late"] += 1
            return self._expire(now)
        pending = self._pending.get(seq)
        if pending is None:
            pending = self._pending[seq] = _Pending(now)
        if camera in pending.items:
            self.counts["duplicates"] += 1
        else:
            pending.items[camera] = item
        self._newest[camera] = max(seq, self._newest.get(camera, -1))
        out: list[MatchedSet[T]] = []
        if self.in_order and len(pending.items) == len(self.cameras):
            # Everything older is final: every camera has moved on past it.
            out += self._finish_up_to(seq)
        out += self._resolve_final(now)
        return out

    def poll(self) -> list[MatchedSet[T]]:
        """The sets whose wait has timed out (call regularly when no frame arrives)."""
        return self._expire(self._clock())

    def end_stream(self) -> list[MatchedSet[T]]:
        """No set newer than the pending ones will begin: from now on the timeout alone
        decides (frames still in flight get their ``timeout_s``, unlike :meth:`flush`)."""
        self._ended = True
        return self._expire(self._clock())

    def flush(self) -> list[MatchedSet[T]]:
        """Make every waiting set final (end of stream)."""
        if not self._pending:
            return []
        return self._finish_up_to(max(self._pending))

    # -- internals ----------------------------------------------------------
    def _is_final(self, seq: int, pending: _Pending[T], now: float) -> bool:
        if len(pending.items) == len(self.cameras):
            return True
        if now - pending.first_seen >= self.timeout_s and (
                not self.timeout_needs_end or self._ended):
            return True
        if not self.in_order:
            return False
        return all(self._newest.get(c, -1) > seq for c in self.cameras if c not in pending.items)

    def _resolve_final(self, now: float) -> list[MatchedSet[T]]:
        """Hand out, oldest first, the sets that are final; keep output in seq order."""
        final = [s for s, p in self._pending.items() if self._is_final(s, p, now)]
        if len(self._pending) - len(final) > self.max_pending:
            waiting = sorted(s for s in self._pending if s not in final)
            final += waiting[: len(waiting) - self.max_pending]
        if not final:
            return []
        if not self.in_order:
            # An older set may still be filling: only the final sets before it go.
            final_set = set(final)
            head = -1
            for s in sorted(self._pending):
                if s not in final_set:
                    break
                head = s
            return self._finish_up_to(head) if head >= 0 else []
        # Handing out set k makes every older waiting set final too (output stays ordered).
        return self._finish_up_to(max(final))

    def _expire(self, now: float) -> list[MatchedSet[T]]:
        return self._resolve_final(now)

    def _finish_up_to(self, seq: int) -> list[MatchedSet[T]]:
        out = [self._finish(s) for s in sorted(s for s in self._pending if s <= seq)]
        self._emitted_up_to = max(self._emitted_up_to, seq)
        return out

    def _finish(self, seq: int) -> MatchedSet[T]:
        pending = self._pending.pop(seq)
        items = {c: pending.items[c] for c in self.cameras if c in pending.items}
        missing = tuple(c for c in self.cameras if c not in pending.items)
        for c in missing:
            self.missing_by_camera[c] += 1
        if not missing:
            self.counts["complete"] += 1
            return MatchedSet(seq, items)
        dropped = self.missing == "drop" or len(items) < self.min_cameras
        self.counts["dropped" if dropped else "partial"] += 1
        return MatchedSet(seq, items, missing, dropped)

    # -- reporting ----------------------------------------------------------
    @property
    def pending(self) -> list[int]:
        """The trigger indices still waiting, in order."""
        return sorted(self._pending)

    def stats(self) -> dict[str, int]:
        """``complete``, ``partial`` (completed without a camera), ``dropped``, ``late``,
        ``duplicates``, ``pending`` and ``missing_<camera>`` counts."""
        out = dict(self.counts)
        out["pending"] = len(self._pending)
        out.update({f"missing_{c}": n for c, n in self.missing_by_camera.items()})
        return out


def keep_newest_complete(sets: Sequence[MatchedSet[T]]) -> tuple[list[MatchedSet[T]], int]:
    """Live drop-oldest on a batch of handed-out sets (in increasing ``seq``).

    Every set older than the batch's newest complete set is marked dropped: its hull would
    only delay the newer one's (an incremental hull does not need every frame).

    Returns
    -------
    sets : list of MatchedSet
        The batch, the stale sets with ``dropped = True``.
    stale : int
        How many sets this dropped (sets already dropped are not counted again).
    """
    newest = max((i for i, m in enumerate(sets) if m.complete and not m.dropped), default=-1)
    out: list[MatchedSet[T]] = []
    stale = 0
    for i, m in enumerate(sets):
        if i < newest and not m.dropped:
            m = replace(m, dropped=True)
            stale += 1
        out.append(m)
    return out, stale


def match_all(frames: Iterable[tuple[str, int, T]], cameras: Sequence[str], timeout_s: float,
              missing: Missing = "complete", min_cameras: int = 1) -> list[MatchedSet[T]]:
    """Every set of a finite, time-less stream of ``(camera, seq, item)`` (for replays
    and tests): only arrival order decides, and the end of the stream flushes."""
    matcher: FrameSetMatcher[T] = FrameSetMatcher(cameras, timeout_s, missing, min_cameras,
                                                  clock=lambda: 0.0)
    out: list[MatchedSet[T]] = []
    for camera, seq, item in frames:
        out += matcher.add(camera, seq, item)
    return out + matcher.flush()
