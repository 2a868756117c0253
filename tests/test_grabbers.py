"""Camera back-ends and frame-set synchronisation.

- Pixel formats: mosaics built here from a known image by the PFNC definition of each Bayer
  layout, converted back; Mono8/Mono16/RGB8/BGR8 exactly; padded rows.
- Aravis against Aravis's fake GigE camera (``arv-fake-gv-camera-0.8 -i 127.0.0.1``, started
  and stopped here, opened by its address: no device discovery ever runs, nothing leaves
  127.0.0.1) and against Aravis's built-in Fake interface (GigE Vision and USB3 Vision
  disabled first). The fake camera's test pattern is known (a jet colour map of
  ``(x + y + frame_id) % 255``, scaled by ``1 + gain + log10(exposure / 10 ms)``), so
  converted images are compared with it pixel by pixel.
- Hardware trigger lines cannot be pulsed here: the configuration calls are checked against
  the fake camera's features (TriggerMode On, TriggerSource Line0) and that no frame comes
  without a pulse.
- OpenCV on a video file written here; replay pacing with an injected clock; sync logic.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import cv2
import fake_gige
import numpy as np
import pytest
from fake_gige import FAKE_ADDRESS, SKIP_NO_ARAVIS, has_aravis
from hypothesis import given, settings
from hypothesis import strategies as st

from service.calibration import ring_rig
from service.errors import InputError
from service.take import Take
from workers.grabber import aravis_source, opencv_source
from workers.grabber.aravis_source import PIXEL_FORMATS, FrameIdUnwrapper, to_bgr
from workers.grabber.replay_source import ReplaySource
from workers.grabber.sources import FrameSource, GrabbedFrame, make_source
from workers.grabber.sync import FrameSetMatcher, keep_newest_complete, match_all

SIZE = (64, 48)


HAS_ARAVIS = has_aravis()
needs_aravis = pytest.mark.skipif(not HAS_ARAVIS, reason=SKIP_NO_ARAVIS)


# -- pixel formats (pure) ---------------------------------------------------------------------
def smooth_bgr(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A smooth colour image (bilinear demosaicing is nearly exact on it)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    out = np.empty((h, w, 3), np.uint8)
    for c in range(3):
        a, b = rng.uniform(0.02, 0.06, 2)
        p = rng.uniform(0, 6)
        out[..., c] = np.round(127 + 100 * np.sin(a * x + b * y + p)).astype(np.uint8)
    return out


def mosaic(bgr: np.ndarray, layout: str) -> np.ndarray:
    """The PFNC Bayer mosaic ``layout`` ("RG", "BG", "GR", "GB": the first row's first two
    pixels) of a BGR image."""
    channel = {"B": 0, "G": 1, "R": 2}
    top = layout
    bottom = {"RG": "GB", "BG": "GR", "GR": "BG", "GB": "RG"}[layout]
    out = np.empty(bgr.shape[:2], np.uint8)
    for dy, row in enumerate((top, bottom)):
        for dx, colour in enumerate(row):
            out[dy::2, dx::2] = bgr[dy::2, dx::2, channel[colour]]
    return out


@pytest.mark.parametrize("layout", ["RG", "BG", "GR", "GB"])
def test_bayer_conversion_follows_pfnc(layout: str) -> None:
    rng = np.random.default_rng(3)
    truth = smooth_bgr(40, 56, rng)
    raw = mosaic(truth, layout)
    errors = {}
    for other in ("RG", "BG", "GR", "GB"):
        out = to_bgr(raw.tobytes(), 56, 40, f"Bayer{other}8")
        assert out.shape == (40, 56, 3) and out.dtype == np.uint8
        errors[other] = np.abs(out[2:-2, 2:-2].astype(int) - truth[2:-2, 2:-2]).mean()
    assert errors[layout] < 3.0, errors
    # The test can fail: every other layout decodes the same mosaic far off.
    assert min(e for k, e in errors.items() if k != layout) > 10 * max(errors[layout], 1.0)


def test_mono_rgb_bgr_and_padding() -> None:
    rng = np.random.default_rng(1)
    mono = rng.integers(0, 256, (6, 10), dtype=np.uint8)
    out = to_bgr(mono.tobytes(), 10, 6, "Mono8")
    assert np.array_equal(out, np.repeat(mono[..., None], 3, axis=2))
    mono16 = rng.integers(0, 65536, (6, 10)).astype("<u2")
    assert np.array_equal(to_bgr(mono16.tobytes(), 10, 6, "Mono16")[..., 1], mono16 >> 8)
    rgb = rng.integers(0, 256, (6, 10, 3), dtype=np.uint8)
    assert np.array_equal(to_bgr(rgb.tobytes(), 10, 6, "RGB8"), rgb[..., ::-1])
    assert np.array_equal(to_bgr(rgb.tobytes(), 10, 6, "BGR8"), rgb)
    padded = np.zeros((6, 16), np.uint8)
    padded[:, :10] = mono
    assert np.array_equal(to_bgr(padded.tobytes(), 10, 6, "Mono8")[..., 0], mono)
    with pytest.raises(ValueError, match="too small"):
        to_bgr(mono.tobytes()[:-1], 10, 6, "Mono8")
    with pytest.raises(ValueError, match="unsupported pixel format"):
        to_bgr(mono.tobytes(), 10, 6, "YUV422")
    assert set(PIXEL_FORMATS.values()) >= {"BayerRG8", "BayerBG8", "BayerGB8", "BayerGR8",
                                           "Mono8", "RGB8", "Mono16"}


def test_frame_id_unwrapping() -> None:
    unwrap = FrameIdUnwrapper()
    ids = [65533, 65534, 65535, 1, 2, 4, 5]  # GigE Vision 1.x: 0 is skipped; 3 was lost
    assert [unwrap(i) for i in ids] == [0, 1, 2, 3, 4, 6, 7]
    wide = FrameIdUnwrapper(period=2**64)
    assert [wide(i) for i in (10, 11, 15)] == [0, 1, 5]


# -- sync (pure, injected clock) -------------------------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


CAMS = ("a", "b", "c")


def test_sync_complete_sets_in_order() -> None:
    m: FrameSetMatcher[str] = FrameSetMatcher(CAMS, 0.2, clock=FakeClock())
    assert m.add("a", 0, "a0") == [] and m.add("b", 0, "b0") == []
    (s,) = m.add("c", 0, "c0")
    assert s.seq == 0 and s.complete and not s.dropped and s.items == {
        "a": "a0", "b": "b0", "c": "c0"}
    # Interleaved arrival of two triggers (each camera in its own order).
    assert m.add("a", 1, "a1") == [] and m.add("a", 2, "a2") == []
    assert m.add("b", 1, "b1") == [] and m.add("b", 2, "b2") == []
    out = m.add("c", 1, "c1")
    assert [s.seq for s in out] == [1] and out[0].complete
    (s2,) = m.add("c", 2, "c2")
    assert s2.seq == 2 and list(s2.items) == list(CAMS)
    assert m.stats()["complete"] == 3 and m.stats()["pending"] == 0


@pytest.mark.parametrize("policy", ["complete", "drop"])
def test_sync_timeout_completes_or_drops(policy: str) -> None:
    clock = FakeClock()
    m: FrameSetMatcher[int] = FrameSetMatcher(CAMS, 0.2, policy, min_cameras=2,  # type: ignore[arg-type]
                                              clock=clock)
    m.add("a", 0, 0)
    m.add("b", 0, 0)
    clock.t += 0.19
    assert m.poll() == []  # c may still come
    clock.t += 0.02
    (s,) = m.poll()
    assert s.seq == 0 and s.missing == ("c",) and set(s.items) == {"a", "b"}
    assert s.dropped == (policy == "drop")
    stats = m.stats()
    assert stats["partial" if policy == "complete" else "dropped"] == 1
    assert stats["missing_c"] == 1 and stats["complete"] == 0
    # The frame arriving after its set was handed out is late, not a new set.
    assert m.add("c", 0, 0) == [] and m.stats()["late"] == 1 and m.pending == []


def test_sync_too_few_cameras_is_dropped_even_when_completing() -> None:
    clock = FakeClock()
    m: FrameSetMatcher[int] = FrameSetMatcher(CAMS, 0.1, "complete", min_cameras=2, clock=clock)
    m.add("a", 5, 1)
    clock.t += 0.5
    (s,) = m.poll()
    assert s.dropped and s.missing == ("b", "c")
    assert m.stats()["dropped"] == 1 and m.stats()["partial"] == 0


def test_sync_camera_that_moved_on_finalises_without_waiting() -> None:
    """A camera that delivered trigger 4 will never deliver trigger 3: no need to time out."""
    m: FrameSetMatcher[int] = FrameSetMatcher(CAMS, 10.0, clock=FakeClock())
    for cam in CAMS:
        if cam != "b":
            m.add(cam, 3, 3)
    assert m.pending == [3]
    m.add("a", 4, 4)
    m.add("c", 4, 4)
    out = m.add("b", 4, 4)
    assert [(s.seq, s.missing) for s in out] == [(3, ("b",)), (4, ())]


def test_sync_stalled_camera_does_not_stall_the_pipeline() -> None:
    """Camera c dies: every set still comes out, each after the timeout, in order."""
    clock = FakeClock()
    m: FrameSetMatcher[int] = FrameSetMatcher(CAMS, 0.05, clock=clock)
    got = []
    for seq in range(20):
        m.add("a", seq, seq)
        got += m.add("b", seq, seq)
        clock.t += 1 / 30
        got += m.poll()
    clock.t += 1.0
    got += m.poll()
    assert [s.seq for s in got] == list(range(20))
    assert all(s.missing == ("c",) and not s.dropped for s in got)


def test_sync_bounded_pending_and_duplicates_and_errors() -> None:
    clock = FakeClock()
    m: FrameSetMatcher[int] = FrameSetMatcher(CAMS, 1e6, clock=clock, max_pending=4)
    out = []
    for seq in range(10):
        out += m.add("a", seq, seq)
    assert len(m.pending) <= 4 and [s.seq for s in out] == list(range(len(out)))
    m.add("a", 20, 1)
    m.add("a", 20, 2)
    assert m.stats()["duplicates"] == 1
    with pytest.raises(ValueError, match="unknown camera"):
        m.add("z", 1, 0)
    with pytest.raises(ValueError, match="min_cameras"):
        FrameSetMatcher(CAMS, 0.1, min_cameras=4)
    assert [s.seq for s in m.flush()][-1] == 20 and m.pending == []


def test_sync_out_of_order_frames_wait_for_the_timeout() -> None:
    """Through parallel workers camera b's trigger 1 may overtake its trigger 0: with
    in_order=False that does not make set 0 final, and set 1 waits for set 0."""
    clock = FakeClock()
    m: FrameSetMatcher[int] = FrameSetMatcher(("a", "b"), 0.1, clock=clock, in_order=False)
    assert m.add("a", 0, 0) == [] and m.add("a", 1, 1) == []
    assert m.add("b", 1, 1) == []  # set 1 complete, but set 0 is still filling
    (s0, s1) = m.add("b", 0, 0)
    assert (s0.seq, s0.complete, s1.seq, s1.complete) == (0, True, 1, True)
    m.add("a", 2, 2)
    m.add("a", 3, 3)
    assert m.add("b", 3, 3) == []  # b's 2 may still come
    clock.t += 0.2
    (s2, s3) = m.poll()
    assert (s2.seq, s2.missing, s3.seq, s3.complete) == (2, ("b",), 3, True)
    # The in-order matcher would have given set 0 up as soon as b's 1 arrived.
    eager: FrameSetMatcher[int] = FrameSetMatcher(("a", "b"), 0.1, clock=FakeClock())
    eager.add("a", 0, 0)
    eager.add("a", 1, 1)
    assert [(s.seq, s.missing) for s in eager.add("b", 1, 1)] == [(0, ("b",)), (1, ())]


def test_sync_the_reconstructors_rules() -> None:
    """The mask-set rules of the reconstruction worker: masks of different cameras out of
    order (each camera's in order), completion with at least min_cameras, late masks."""
    clock = FakeClock()
    m: FrameSetMatcher[int] = FrameSetMatcher(CAMS, 1.0, "complete", min_cameras=2, clock=clock)
    out = []
    for seq, cam in [(1, "a"), (0, "b"), (1, "b"), (0, "a")]:
        out += m.add(cam, seq, seq)
    clock.t += 0.5
    assert out == [] and m.poll() == []  # 0 still misses c; 1 waits behind it
    assert [(s.seq, s.missing) for s in m.add("c", 0, 0)] == [(0, ())]
    assert [(s.seq, s.dropped) for s in m.add("c", 1, 1)] == [(1, False)]
    m.add("a", 2, 2)
    m.add("b", 2, 2)
    m.add("a", 3, 3)
    clock.t += 0.9
    assert m.poll() == []
    clock.t += 0.2  # both timed out: 2 has two cameras, 3 only one
    assert [(s.seq, s.missing, s.dropped) for s in m.poll()] == [
        (2, ("c",), False), (3, ("b", "c"), True)]
    assert m.add("c", 2, 2) == []  # too late
    stats = m.stats()
    assert (stats["complete"], stats["partial"], stats["dropped"], stats["late"]) == (2, 1, 1, 1)


def test_sync_under_back_pressure_a_set_times_out_only_after_the_stream_ended() -> None:
    clock = FakeClock()
    m: FrameSetMatcher[int] = FrameSetMatcher(("a", "b"), 1.0, "drop", clock=clock,
                                              timeout_needs_end=True)
    m.add("a", 0, 0)
    clock.t += 5.0
    assert m.poll() == []  # the pipeline is only slow
    # Newer sets begun by a's worker, seconds ahead of b's, do not make 0 time out.
    assert m.add("a", 1, 1) == [] and m.add("a", 2, 2) == []
    clock.t += 5.0
    assert m.poll() == []
    # b's later frame (a restarted worker's) makes the sets it skipped final at once.
    assert [(s.seq, s.dropped) for s in m.add("b", 2, 2)] == [(0, True), (1, True),
                                                              (2, False)]
    m.add("a", 3, 3)
    clock.t += 0.5
    assert m.end_stream() == []  # the end of the stream still leaves b its timeout
    clock.t += 0.5
    assert [(s.seq, s.dropped) for s in m.poll()] == [(3, True)]
    # Without the rule the first set would have timed out alone.
    eager: FrameSetMatcher[int] = FrameSetMatcher(("a", "b"), 1.0, "drop", clock=clock)
    eager.add("a", 0, 0)
    clock.t += 5.0
    assert [s.seq for s in eager.poll()] == [0]


def test_keep_newest_complete_drops_every_older_set_of_the_batch() -> None:
    m: FrameSetMatcher[int] = FrameSetMatcher(("a", "b"), 1.0, "complete", clock=FakeClock())
    batch = []
    for seq, cam in [(0, "a"), (1, "a"), (2, "a"), (1, "b"), (2, "b")]:
        batch += m.add(cam, seq, seq)
    assert [(s.seq, s.missing, s.dropped) for s in batch] == [
        (0, ("b",), False), (1, (), False), (2, (), False)]
    kept, stale = keep_newest_complete(batch)
    # 0 misses b and 1 is complete but older than complete 2: both dropped at once.
    assert [(s.seq, s.missing, s.dropped) for s in kept] == [
        (0, ("b",), True), (1, (), True), (2, (), False)]
    assert stale == 2 and kept[0].items == {"a": 0}
    # A batch without a complete set, and one whose newest set is incomplete, keep theirs.
    partial = [replace(s, missing=("b",)) for s in batch]
    assert keep_newest_complete(partial) == (partial, 0)
    tail = [batch[1], replace(batch[2], missing=("b",))]
    kept, stale = keep_newest_complete(tail)
    assert [s.dropped for s in kept] == [False, False] and stale == 0


@settings(max_examples=100, deadline=None)
@given(st.data())
def test_sync_invariants_on_random_streams(data: st.DataObject) -> None:
    """Random per-camera streams (in order, with losses), randomly interleaved, with the
    clock moving: sets come out once each, in order, holding exactly what arrived."""
    cams = ("a", "b", "c")
    n = data.draw(st.integers(1, 12))
    delivered = {c: [s for s in range(n) if data.draw(st.booleans(), label=f"{c}{s}")]
                 for c in cams}
    queues = {c: list(v) for c, v in delivered.items()}
    clock = FakeClock()
    m: FrameSetMatcher[tuple[str, int]] = FrameSetMatcher(
        cams, 0.05, data.draw(st.sampled_from(["complete", "drop"])), clock=clock)
    out: list = []
    while any(queues.values()):
        cam = data.draw(st.sampled_from([c for c in cams if queues[c]]))
        seq = queues[cam].pop(0)
        clock.t += data.draw(st.sampled_from([0.0, 0.01, 0.1]))
        out += m.add(cam, seq, (cam, seq))
        out += m.poll()
    out += m.flush()
    seqs = [s.seq for s in out]
    assert seqs == sorted(set(seqs))
    arrived = {s for v in delivered.values() for s in v}
    assert set(seqs) <= arrived and m.pending == []
    for s in out:
        assert all(item == (cam, s.seq) for cam, item in s.items.items())
        assert set(s.items) | set(s.missing) == set(cams)
    stats = m.stats()
    # Every frame is in its set or was counted late (its set had been handed out).
    n_frames = sum(len(v) for v in delivered.values())
    assert sum(len(s.items) for s in out) + stats["late"] == n_frames
    assert stats["complete"] + stats["partial"] + stats["dropped"] == len(out)
    assert stats["complete"] == sum(s.complete for s in out)


def test_match_all_arrival_order_only() -> None:
    frames = [("a", 0, 0), ("b", 0, 0), ("a", 1, 1), ("b", 2, 2), ("a", 2, 2)]
    sets = match_all(frames, ("a", "b"), 0.1, "drop")
    assert [(s.seq, s.dropped) for s in sets] == [(0, False), (1, True), (2, False)]


# -- replay -------------------------------------------------------------------------------------
def stripes(index: int, size: tuple[int, int] = SIZE) -> np.ndarray:
    """An image spelling ``index`` in 8 vertical stripes (survives PNG exactly)."""
    img = np.full((size[1], size[0], 3), 30, np.uint8)
    for bit in range(8):
        if index >> bit & 1:
            img[:, bit * 8:(bit + 1) * 8] = 220
    return img


def read_stripes(img: np.ndarray) -> int:
    return sum(1 << bit for bit in range(8) if img[:, bit * 8 + 4].mean() > 128)


@pytest.fixture
def take(tmp_path: Path) -> Iterator[Take]:
    root = tmp_path / "take"
    rig = ring_rig(2, size=SIZE)
    root.mkdir()
    rig.save(root / "rig.toml")
    (root / "take.toml").write_text("fps = 20.0\n")
    for name in rig.names:
        folder = root / "frames" / name
        folder.mkdir(parents=True)
        for i in range(12):
            assert cv2.imwrite(str(folder / f"{i:06d}.png"), stripes(i))
    t = Take.open(root)
    yield t
    t.close()


class SimClock:
    """A clock in ns that only ``sleep`` (and the test) move."""

    def __init__(self) -> None:
        self.ns = 1_000_000_000_000
        self.slept: list[float] = []

    def __call__(self) -> int:
        return self.ns

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.ns += round(seconds * 1e9)


def test_replay_fast_delivers_everything_in_order(take: Take) -> None:
    clock = SimClock()
    cam = take.camera_names[1]
    src = make_source({"backend": "replay", "pace": "fast"}, cam, take=take, clock=clock,
                      sleep=clock.sleep)
    assert isinstance(src, FrameSource)
    src.open()
    seqs = []
    with pytest.raises(EOFError):
        while True:
            f = src.grab(0.0)
            assert f is not None and f.camera == cam and f.image.shape == (48, 64, 3)
            assert read_stripes(f.image) == f.seq
            seqs.append(f.seq)
    src.close()
    assert seqs == list(range(12)) and clock.slept == []
    assert src.stats()["dropped"] == 0 and src.stats()["completed"] == 12


def test_replay_realtime_paces_and_drops_when_late(take: Take) -> None:
    clock = SimClock()
    src = ReplaySource(take, take.camera_names[0], pace="realtime", clock=clock,
                       sleep=clock.sleep)
    src.open()
    start = clock.ns
    f0 = src.grab(1.0)
    assert f0 is not None and f0.seq == 0 and clock.slept == []
    f1 = src.grab(1.0)  # due 50 ms later (20 fps): the source waits for it
    assert f1 is not None and f1.seq == 1 and clock.slept == [pytest.approx(0.05)]
    assert f1.t_ns == start + 50_000_000 and read_stripes(f1.image) == 1
    assert src.grab(0.01) is None  # frame 2 is due in 50 ms: not within 10 ms
    clock.ns = start + 310_000_000  # the consumer was busy: frames 2..5 went by
    f6 = src.grab(1.0)
    assert f6 is not None and f6.seq == 6 and read_stripes(f6.image) == 6
    assert src.stats()["dropped"] == 4
    clock.ns = start + 10_000_000_000  # far past the end: the last frame, then the end
    last = src.grab(1.0)
    assert last is not None and last.seq == 11
    assert src.stats()["dropped"] == 4 + 4
    with pytest.raises(EOFError):
        src.grab(1.0)
    src.close()


def test_replay_shared_start_and_bad_input(take: Take, tmp_path: Path) -> None:
    clock = SimClock()
    a = ReplaySource(take, take.camera_names[0], clock=clock, sleep=clock.sleep,
                     start_ns=clock.ns + 200_000_000)
    a.open()
    f = a.grab(1.0)
    assert f is not None and f.seq == 0 and clock.slept == [pytest.approx(0.2)]
    with pytest.raises(InputError, match="not in the take"):
        ReplaySource(take, "nope")
    with pytest.raises(InputError, match=r"\[cameras.c0\].pace"):
        make_source({"backend": "replay", "pace": "slow"}, "c0", take=take)
    with pytest.raises(InputError, match=r"\[cameras.c0\].take"):
        make_source({"backend": "replay"}, "c0")
    with pytest.raises(InputError, match="no such take"):
        make_source({"backend": "replay", "take": str(tmp_path / "none")}, "c0")


def test_replay_resumes_at_a_start_index(take: Take) -> None:
    clock = SimClock()
    fast = ReplaySource(take, take.camera_names[0], pace="fast", start_index=7)
    fast.open()
    f = fast.grab(0.0)
    assert f is not None and f.seq == 7 and read_stripes(f.image) == 7
    fast.close()
    # Realtime: frame i stays due at start_ns + i / fps (a resumed camera keeps the schedule).
    paced = ReplaySource(take, take.camera_names[1], clock=clock, sleep=clock.sleep,
                         start_ns=clock.ns - 350_000_000 + 100_000_000, start_index=7)
    paced.open()
    f = paced.grab(1.0)
    assert f is not None and f.seq == 7 and clock.slept == [pytest.approx(0.1)]
    assert paced.stats()["dropped"] == 0
    with pytest.raises(InputError, match="cannot start at frame -1"):
        ReplaySource(take, take.camera_names[0], start_index=-1)


def test_sent_frames_survive_the_process_and_resume(tmp_path: Path) -> None:
    from workers.grabber.process import SentFrames

    path = tmp_path / "progress-a,b"
    first = SentFrames(path, ["a", "b"])
    assert not first.resumed and first.previous == {"a": -1, "b": -1}
    first.sending("a", 4)
    first.sending("b", 3)
    first.sending("a", 5)
    # No close, no flush: what a SIGKILL leaves is what the kernel has.
    second = SentFrames(path, ["a", "b"])
    assert second.resumed and second.previous == {"a": 5, "b": 3}
    second.close()
    first.close()
    other = SentFrames(tmp_path / "progress-a,b", ["a", "b", "c"])  # another layout: fresh
    assert not other.resumed
    other.close()


# -- software trigger -----------------------------------------------------------------------
class TriggeredCamera:
    """Counts the software triggers it receives."""

    def __init__(self, camera: str, clock: SimClock) -> None:
        self.camera = camera
        self.clock = clock
        self.fired_at: list[int] = []

    def trigger(self) -> None:
        self.fired_at.append(self.clock.ns)


def test_trigger_log_matches_frames_to_triggers() -> None:
    from workers.grabber.trigger import TriggerLog

    log = TriggerLog("a", timeout_ns=100)
    log.fired(0, 1000)
    assert log.match(1030) == 0
    log.fired(1, 1100)  # never answered
    log.fired(2, 1200)
    assert log.match(1240) == 2  # trigger 1 timed out at 1200: not mistaken for 2's frame
    assert log.match(1250) is None  # no trigger waiting: unmatched
    log.fired(3, 1300)
    assert log.match(1290) is None  # arrived before trigger 3 was sent: not its frame
    log.fired(4, 1400)  # the camera lags: two triggers wait, the oldest gets the frame
    assert log.match(1395) == 3 and log.match(1420) == 4
    assert log.consecutive_timeouts == 0  # reset by each frame
    log.fired(5, 1500)
    log.expire(1599)
    assert log.pending == 1
    log.expire(1600)
    assert log.consecutive_timeouts == 1
    assert log.stats() == {"triggers": 6, "trigger_frames": 4, "trigger_timeouts": 2,
                           "trigger_unmatched": 2, "trigger_pending": 0,
                           "trigger_late_frames": 0}
    with pytest.raises(ValueError, match="timeout_ns"):
        TriggerLog("a", 0)


def test_trigger_log_puts_a_late_frame_on_its_trigger_by_the_camera_counter() -> None:
    """The case that failed CI: a frame more than a period late. By times it goes to the
    next trigger and that trigger's own frame is discarded; by the counter both are right."""
    from workers.grabber.trigger import TriggerLog

    def run(counted: bool) -> tuple[list[int | None], dict[str, int]]:
        log = TriggerLog("a", timeout_ns=100)
        got = []
        for index, fired, arrival in ((0, 0, 30), (1, 100, 230), (2, 200, 240), (3, 300, 320)):
            log.fired(index, fired)
            if index == 1:
                continue  # frame 1 arrives after trigger 2 was fired
            if index == 2:
                got.append(log.match(230, 1 if counted else None))
            got.append(log.match(arrival, index if counted else None))
        return got, log.stats()

    by_times, stats = run(False)
    assert by_times == [0, 2, None, 3]
    assert (stats["trigger_timeouts"], stats["trigger_unmatched"]) == (1, 1)
    by_counter, stats = run(True)
    assert by_counter == [0, 1, 2, 3]
    assert (stats["trigger_timeouts"], stats["trigger_unmatched"],
            stats["trigger_late_frames"]) == (0, 0, 1)


def test_trigger_log_counter_lost_frames_resets_and_limits() -> None:
    from workers.grabber.trigger import LATE_LIMIT_NS, TriggerLog

    log = TriggerLog("a", timeout_ns=100)
    for i in range(4):
        log.fired(i, 100 * i)
    assert log.match(10, 7) == 0  # the first frame: by time (the counter's origin is free)
    # Frames 1 and 2 lost on the way: the counter skips them, their triggers time out.
    assert log.match(350, 10) == 3
    assert log.timeouts == 2 and log.pending == 0
    # The camera's counter went back (it was reset): the time rule decides.
    log.fired(4, 400)
    assert log.match(420, 0) == 4
    log.fired(5, 500)
    assert log.match(520, 1) == 5  # counted on from the reset
    # A counter naming a trigger not fired yet (a frame the clock did not ask for): by time.
    log.fired(6, 600)
    assert log.match(610, 3) == 6
    assert log.match(620, 4) is None and log.unmatched == 1
    # A late frame is claimed by its counter only up to LATE_LIMIT_NS; idle expiry keeps
    # a trigger that long once the camera is known to count.
    log.fired(7, 700)
    log.expire(700 + LATE_LIMIT_NS - 1)
    assert log.pending == 1
    log.expire(700 + LATE_LIMIT_NS)
    assert log.pending == 0 and log.timeouts == 3


def test_trigger_log_counter_recovers_from_a_trigger_the_camera_ignored() -> None:
    """An ignored trigger is the one case the counter gets wrong: the next frames each look
    late by a period. After RESYNC_AFTER of them the time rule puts the count back."""
    from workers.grabber.trigger import RESYNC_AFTER, TriggerLog

    log = TriggerLog("a", timeout_ns=100)
    got = []
    counter = 0
    for i in range(10):
        log.fired(i, 100 * i)
        if i == 2:
            continue  # ignored: no frame, the counter does not move
        got.append((log.match(100 * i + 20, counter), i))
        counter += 1
    wrong = [truth for label, truth in got if label != truth]
    assert wrong == [3, 4]  # put one early, then resynchronised
    assert RESYNC_AFTER == 3 and got[-1] == (9, 9)
    assert log.stats()["trigger_late_frames"] == RESYNC_AFTER - 1


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.integers(0, 99), st.booleans()),
                min_size=1, max_size=40))
def test_trigger_log_with_a_counter_labels_late_and_lost_frames_right(
        frames: list[tuple[bool, int, bool]]) -> None:
    """Triggers every 100 ns, every one answered by the camera (its counter moves), some
    frames lost on the way, some held up by one to two periods (never more than
    ``RESYNC_AFTER - 1`` delivered late in a row; the first delivered frame, the counter's
    origin, in time): every delivered frame gets its own trigger's index."""
    from workers.grabber.trigger import RESYNC_AFTER, TriggerLog

    log = TriggerLog("a", timeout_ns=100)
    events = []
    late_run = 0
    first = True
    last_arrival = 0
    for i, (delivered, latency, held) in enumerate(frames):
        events.append((100 * i, 0, "fire", i))
        late = held and not first and late_run < RESYNC_AFTER - 1
        if delivered:
            # Delivery is in order: a frame behind a late one comes with it, less than a
            # period after its own trigger.
            last_arrival = max(100 * i + latency + (100 if late else 0), last_arrival)
            events.append((last_arrival, 1, "frame", i))
            late_run = late_run + 1 if late else 0
            first = False
    matched = [(log.match(t, i) if kind == "frame" else log.fired(i, t), i, kind)
               for t, _, kind, i in sorted(events)]
    assert all(got == truth for got, truth, kind in matched if kind == "frame")
    assert log.unmatched == 0
    assert log.late_frames == sum(1 for t, _, kind, i in events
                                  if kind == "frame" and t - 100 * i >= 100)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.integers(0, 99)), min_size=1, max_size=40))
def test_trigger_log_recovers_every_index_when_frames_come_within_a_period(
        answers: list[tuple[bool, int]]) -> None:
    """Triggers every 100 ns, some never answered, the rest answered within a period: every
    frame gets its own trigger's index, every unanswered trigger is a timeout."""
    from workers.grabber.trigger import TriggerLog

    log = TriggerLog("a", timeout_ns=100)
    events = []  # (time, order, kind, index): a trigger goes before a frame of the same time
    for i, (answered, latency) in enumerate(answers):
        events.append((100 * i, 0, "fire", i))
        if answered:
            events.append((100 * i + latency, 1, "frame", i))
    matched = []
    for t, _, kind, i in sorted(events):
        if kind == "fire":
            log.fired(i, t)
        else:
            matched.append((log.match(t), i))
    log.expire(100 * len(answers) + 100)
    assert all(got == truth for got, truth in matched)
    assert log.timeouts == sum(not a for a, _ in answers) and log.unmatched == 0


def test_camera_that_answers_no_trigger_fails_the_grabber_thread() -> None:
    import queue
    import threading

    from workers.grabber.process import _CameraThread
    from workers.grabber.trigger import TriggerLog

    class Silent:
        camera = "a"

        def grab(self, timeout_s: float) -> None:
            return None

    log = TriggerLog("a", timeout_ns=1)
    for i in range(5):
        log.fired(i, 0)  # long ago: all five time out at the first look
    out: queue.Queue[object] = queue.Queue(maxsize=2)
    thread = _CameraThread(Silent(), out, True, threading.Event(), trigger_log=log,
                           trigger_fail_after=5)
    thread.run()  # in this thread: returns once it failed
    assert isinstance(thread.error, RuntimeError)
    assert "[cameras.a]: answered none of its last 5 software triggers" in str(thread.error)
    assert out.qsize() == 1  # the end-of-stream marker for the sender


def test_software_trigger_clock_fires_all_cameras_together() -> None:
    from workers.grabber.trigger import SoftwareTrigger

    clock = SimClock()
    cams = [TriggeredCamera("a", clock), TriggeredCamera("b", clock)]
    trig = SoftwareTrigger(cams, fps=10.0, clock=clock, sleep=clock.sleep)
    start = clock.ns
    assert [trig.fire_due() for _ in range(3)] == [0, 1, 2]
    assert clock.slept == [pytest.approx(0.1), pytest.approx(0.1)]
    expected = [start, start + 100_000_000, start + 200_000_000]
    assert cams[0].fired_at == cams[1].fired_at == expected
    assert [t for _, t in trig.logs["a"]._waiting] == expected
    clock.ns += 450_000_000  # starved for 4.5 periods: one trigger now, no burst
    assert trig.fire_due() == 3 and trig.late == 1
    assert trig.fire_due() == 4 and clock.slept[-1] == pytest.approx(0.1)
    assert trig.stats()["triggers"] == 10 and trig.stats()["trigger_late"] == 1
    with pytest.raises(ValueError, match="fps"):
        SoftwareTrigger(cams, fps=0.0)


def test_software_trigger_config_needs_one_rate_per_grabber(tmp_path: Path) -> None:
    from service.config import ServiceConfig, parse_config

    def config(*cameras: dict[str, object]) -> ServiceConfig:
        data = {"mode": "live", "cameras": [{"backend": "aravis", "device": "127.0.0.1",
                                             "trigger": "software", **c} for c in cameras],
                "volume": {"min": [0, 0, 0], "max": [1, 1, 1]}}
        return parse_config(data, "x.toml", tmp_path)

    with pytest.raises(InputError, match=r"x.toml: \[cameras.a\].fps: .*needs the trigger rate"):
        config({"name": "a"})
    with pytest.raises(InputError, match=r"\[cameras.b\].fps: 15 differs from a's 30"):
        config({"name": "a", "fps": 30.0}, {"name": "b", "fps": 15.0})
    with pytest.raises(InputError, match=r"\[cameras.0\].trigger_timeout_ms"):
        config({"name": "a", "fps": 30.0, "trigger_timeout_ms": 0.0})
    # Another grabber (endpoint), another clock; a free-run camera needs no rate.
    ok = config({"name": "a", "fps": 30.0, "trigger_timeout_ms": 20.0},
                {"name": "b", "fps": 15.0, "endpoint": "tcp://127.0.0.1:5570"},
                {"name": "c", "trigger": "free-run"})
    assert [c.trigger_timeout_ms for c in ok.cameras] == [20.0, None, None]


# -- OpenCV ---------------------------------------------------------------------------------
def test_opencv_source_reads_a_video_file(tmp_path: Path) -> None:
    path = tmp_path / "cam.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 25.0, SIZE)
    assert writer.isOpened()
    for i in range(9):
        writer.write(stripes(i))
    writer.release()
    src = make_source({"backend": "opencv", "device": str(path), "api": "ffmpeg",
                       "width": 320, "fps": 25.0}, "cam0")
    src.open()
    got = []
    before = time.time_ns()
    with pytest.raises(EOFError):
        while True:
            f = src.grab(1.0)
            assert f is not None and f.image.shape == (48, 64, 3) and f.image.dtype == np.uint8
            assert f.t_ns >= before
            got.append((f.seq, read_stripes(f.image)))
    stats = src.stats()
    src.close()
    assert got == [(i, i) for i in range(9)]
    assert stats["completed"] == 9 and stats["actual_fps"] == pytest.approx(25.0)
    # A file cannot be resized: the refusal is reported, the source still works.
    assert "width" in str(stats["refused"]) and "fps" not in str(stats["refused"])


def test_opencv_bad_input(tmp_path: Path) -> None:
    src = make_source({"backend": "opencv", "device": str(tmp_path / "none.avi"),
                       "api": "ffmpeg"}, "cam0")
    with pytest.raises(InputError, match=r"\[cameras.cam0\].device"):
        src.open()
    with pytest.raises(InputError, match=r"\[cameras.cam0\].api"):
        make_source({"backend": "opencv", "device": 0, "api": "nonesuch"}, "cam0")
    with pytest.raises(InputError, match=r"\[cameras.cam0\].width"):
        make_source({"backend": "opencv", "device": 0, "width": True}, "cam0")
    with pytest.raises(InputError, match="free-run only"):
        make_source({"backend": "opencv", "device": 0, "trigger": "software"}, "cam0")
    with pytest.raises(InputError, match=r"\[cameras.cam0\].backend"):
        make_source({"backend": "gopro"}, "cam0")
    assert opencv_source.from_spec({"device": "2"}, "c").device == 2


class DeadCapture:
    """A capture whose device is gone: every read fails."""

    def read(self) -> tuple[bool, None]:
        return False, None

    def release(self) -> None:
        pass


def test_opencv_device_that_stops_delivering_fails_after_a_bound() -> None:
    src = opencv_source.OpenCVSource("cam0", 0)
    src._cap = DeadCapture()  # type: ignore[assignment]
    src.max_failures = 5
    for _ in range(4):
        assert src.grab(0.1) is None
    with pytest.raises(RuntimeError, match="no frame in 5 reads"):
        src.grab(0.1)
    assert src.stats()["failed"] == 5


def test_firewire_is_reported_missing_or_opens() -> None:
    if opencv_source.firewire_available():
        pytest.skip("this OpenCV has a FireWire back-end (no IEEE 1394 camera to test)")
    with pytest.raises(InputError, match="FireWire") as info:
        make_source({"backend": "firewire", "device": 0}, "fw0")
    assert "libdc1394" in info.value.problem and cv2.__version__ in info.value.problem


def test_aravis_missing_pygobject_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "gi", None)  # import gi -> ImportError
    with pytest.raises(InputError, match="pip install 'hulltrack\\[aravis\\]'"):
        make_source({"backend": "aravis", "device": FAKE_ADDRESS}, "cam0")


@needs_aravis
def test_aravis_refuses_discovery_unless_allowed() -> None:
    src = make_source({"backend": "aravis", "device": "Basler-1234"}, "cam0")
    with pytest.raises(InputError, match="broadcasts"):
        src.open()
    with pytest.raises(InputError, match=r"\[cameras.cam0\].trigger"):
        make_source({"backend": "aravis", "device": FAKE_ADDRESS, "trigger": "line"}, "cam0")
    with pytest.raises(InputError, match=r"\[cameras.cam0\].pixel_format"):
        make_source({"backend": "aravis", "device": FAKE_ADDRESS, "pixel_format": "YUV"},
                    "cam0")


# -- Aravis: the fake GigE camera --------------------------------------------------------------
@pytest.fixture(scope="module")
def fake_gv_camera() -> Iterator[str]:
    with fake_gige.fake_gv_camera():
        yield FAKE_ADDRESS


#: The fake camera keeps settings between connections; pattern tests start from these.
NEUTRAL = {"exposure_us": 10000.0, "gain_db": 0.0}


@contextlib.contextmanager
def opened(spec: dict[str, object], name: str = "cam0") -> Iterator[aravis_source.AravisSource]:
    src = make_source({"backend": "aravis", **spec}, name)
    assert isinstance(src, aravis_source.AravisSource)
    src.open()
    try:
        yield src
    finally:
        src.close()


def grab_n(src: FrameSource, n: int, software: bool) -> list[GrabbedFrame]:
    frames: list[GrabbedFrame] = []
    for _ in range(n):
        if software:
            src.trigger()
        f = src.grab(2.0)
        assert f is not None, f"no frame after {len(frames)}: {src.stats()}"
        frames.append(f)
    return frames


def jet_table(src: aravis_source.AravisSource) -> np.ndarray:
    """The fake camera's colour map, (255, 3) RGB, read from one RGB8 frame: pixel (x, 0) of
    frame ``f`` is ``jet[(x + f) % 255]``."""
    (f,) = grab_n(src, 1, software=True)
    assert f.frame_id is not None
    rgb = f.image[0, :255, ::-1]
    table = np.empty((255, 3), np.uint8)
    table[(np.arange(255) + f.frame_id) % 255] = rgb
    return table


def expected_image(table: np.ndarray, frame_id: int, w: int, h: int) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    return table[(x + y + frame_id) % 255]  # RGB


def test_fake_gige_software_trigger_frame_ids_and_stats(fake_gv_camera: str) -> None:
    with opened({"device": fake_gv_camera, "pixel_format": "Mono8", "width": 64, "height": 48,
                 "trigger": "software", "buffers": 4, **NEUTRAL}) as src:
        assert src.feature("TriggerMode") == "On" and src.feature("TriggerSource") == "Software"
        frames = grab_n(src, 8, software=True)
        stats = src.stats()
    seqs = [f.seq for f in frames]
    assert seqs == list(range(8))
    ids = [f.frame_id for f in frames if f.frame_id is not None]
    assert len(ids) == len(frames)
    steps = [(b - a) % 65535 for a, b in itertools.pairwise(ids)]
    assert steps == [1] * 7
    now = time.time_ns()
    assert all(abs(now - f.t_ns) < 30e9 for f in frames)  # the time.time_ns() clock
    assert [f.t_ns for f in frames] == sorted(f.t_ns for f in frames)
    for f in frames:  # Mono8 pattern: (x + y + frame_id) % 255, grey in all three channels
        y, x = np.mgrid[0:48, 0:64]
        assert np.array_equal(f.image[..., 0], ((x + y + f.frame_id) % 255).astype(np.uint8))
        assert np.array_equal(f.image[..., 0], f.image[..., 2])
    assert stats["completed"] == 8 and stats["triggers"] == 8
    assert stats["stream_completed"] == 8
    assert stats["failed"] == 0 and stats["underruns"] == 0 and stats["dropped"] == 0


def test_fake_gige_bayer_and_rgb_against_the_test_pattern(fake_gv_camera: str) -> None:
    """Aravis's fake camera mosaics GR8 and GB8 by the PFNC definition but swaps red and
    blue in RG8 and BG8 (its BayerRG8 puts blue at (0, 0): arvfakecamera.c, 0.8.26). The
    conversion follows PFNC (checked above on mosaics built here), so the fake's RG8 and BG8
    frames come out with red and blue exchanged, and that is what is asserted."""
    w, h = 256, 32
    with opened({"device": fake_gv_camera, "pixel_format": "RGB8", "width": w, "height": h,
                 "trigger": "software", **NEUTRAL}) as src:
        table = jet_table(src)
        (rgb_frame,) = grab_n(src, 1, software=True)
    assert rgb_frame.frame_id is not None
    rgb = expected_image(table, rgb_frame.frame_id, w, h)
    assert np.array_equal(rgb_frame.image, rgb[..., ::-1])
    for fmt, fake_swaps_rb in (("BayerGR8", False), ("BayerGB8", False),
                               ("BayerRG8", True), ("BayerBG8", True)):
        with opened({"device": fake_gv_camera, "pixel_format": fmt, "width": w, "height": h,
                     "trigger": "software", **NEUTRAL}) as src:
            (f,) = grab_n(src, 1, software=True)
        assert f.frame_id is not None
        truth_rgb = expected_image(table, f.frame_id, w, h)
        truth_bgr = truth_rgb if fake_swaps_rb else truth_rgb[..., ::-1]
        inner = (slice(2, -2), slice(2, -2))
        err = np.abs(f.image[inner].astype(int) - truth_bgr[inner]).mean()
        err_other = np.abs(f.image[inner].astype(int) - truth_bgr[inner][..., ::-1]).mean()
        assert err < 6.0, (fmt, err)
        assert err_other > 4 * err, (fmt, err, err_other)


def test_fake_gige_exposure_gain_and_mono16(fake_gv_camera: str) -> None:
    w, h = 64, 16
    # The fake scales its pattern by 1 + gain + log10(exposure / 10 ms): the settings arrive.
    with opened({"device": fake_gv_camera, "pixel_format": "Mono8", "width": w, "height": h,
                 "exposure_us": 20000.0, "gain_db": 1.0, "trigger": "software"}) as src:
        (f,) = grab_n(src, 1, software=True)
    scale = 1.0 + 1.0 + np.log10(2.0)
    y, x = np.mgrid[0:h, 0:w]
    assert f.frame_id is not None
    want = np.clip(((x + y + f.frame_id) % 255) * scale, 0, 255)
    assert np.abs(f.image[..., 1].astype(float) - want).max() <= 1.0
    with opened({"device": fake_gv_camera, "pixel_format": "Mono16", "width": w, "height": h,
                 "trigger": "software", **NEUTRAL}) as src:
        (f,) = grab_n(src, 1, software=True)
    assert f.frame_id is not None
    want16 = (256 * (x + y + f.frame_id)) % 65535 >> 8
    assert np.array_equal(f.image[..., 0], want16.astype(np.uint8))
    with pytest.raises(InputError, match=r"\[cameras.cam0\].exposure_us"):
        with opened({"device": fake_gv_camera, "exposure_us": 1e9}):
            pass
    # The refused camera was released: it opens again at once (GigE control is exclusive).
    with opened({"device": fake_gv_camera, "trigger": "software", **NEUTRAL}) as src:
        assert len(grab_n(src, 1, software=True)) == 1


def test_fake_gige_hardware_trigger_configuration(fake_gv_camera: str) -> None:
    """No trigger line can be pulsed here: the configuration reaches the camera's features,
    and without a pulse no frame arrives (nor is one made up)."""
    with opened({"device": fake_gv_camera, "pixel_format": "Mono8", "width": 32, "height": 16,
                 "trigger": "hardware", "trigger_line": "Line0",
                 "trigger_activation": "RisingEdge"}) as src:
        assert src.feature("TriggerMode") == "On"
        assert src.feature("TriggerSource") == "Line0"
        assert src.feature("TriggerSelector") == "FrameStart"
        assert src.feature("TriggerActivation") == "RisingEdge"
        src.trigger()  # a no-op for a hardware-triggered camera
        assert src.grab(0.3) is None
        assert src.stats()["completed"] == 0
    with pytest.raises(InputError, match="Line0, Software"):
        with opened({"device": fake_gv_camera, "trigger": "hardware", "trigger_line": "Line7"}):
            pass


def test_fake_gige_free_run_across_the_frame_id_wrap(fake_gv_camera: str) -> None:
    """The fake camera's ids start at 65000 and wrap after 65535 (to 1): seq runs on."""
    with opened({"device": fake_gv_camera, "pixel_format": "Mono8", "width": 16, "height": 8,
                 "fps": 800.0, "buffers": 16}) as src:
        frames: list[GrabbedFrame] = []
        wrapped = False
        while not wrapped and len(frames) < 3000:
            f = src.grab(2.0)
            assert f is not None, src.stats()
            wrapped = bool(frames) and f.frame_id is not None and frames[-1].frame_id is not None \
                and f.frame_id < frames[-1].frame_id
            frames.append(f)
        for _ in range(5):
            f = src.grab(2.0)
            assert f is not None
            frames.append(f)
        stats = src.stats()
    assert wrapped, f"no wrap in {len(frames)} frames (last id {frames[-1].frame_id})"
    seqs = [f.seq for f in frames]
    assert all(b > a for a, b in itertools.pairwise(seqs))
    # Any id the camera skipped is a gap in seq, and counted.
    assert seqs[-1] - seqs[0] + 1 == len(frames) + int(stats["gaps"])


#: Holds the fake camera's GigE control privilege until killed (Aravis's heartbeat keeps it).
HOLDER = """
import sys, time
import gi
gi.require_version("Aravis", "0.8")
from gi.repository import Aravis
Aravis.enable_interface("GigEVision")
camera = Aravis.Camera.new(sys.argv[1])
print("controller" if camera.get_device().is_controller() else "refused", flush=True)
time.sleep(120)
"""


@contextlib.contextmanager
def controlled_elsewhere(address: str) -> Iterator[subprocess.Popen[str]]:
    """Another process in control of the camera at ``address`` until the block ends."""
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, address], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "controller"
        yield proc
    finally:
        proc.kill()
        proc.wait()


def test_fake_gige_waits_for_the_control_a_dead_controller_held(
        fake_gv_camera: str, caplog: pytest.LogCaptureFixture) -> None:
    """GigE control is exclusive, and a controller that dies (SIGKILL) keeps it until the
    camera's heartbeat timeout (3 s here): opening waits for it, within control_timeout_s."""
    spec = {"device": fake_gv_camera, "trigger": "software", **NEUTRAL}
    with controlled_elsewhere(fake_gv_camera):
        t0 = time.monotonic()
        with pytest.raises(RuntimeError, match=r"\[cameras.cam0\].device: camera "
                                               r"'127.0.0.1' is controlled by another"):
            with opened({**spec, "control_timeout_s": 1.0}):
                pass
        assert time.monotonic() - t0 >= 1.0
    # The holder was killed just now, its last heartbeat under a second old: the camera
    # still refuses a new controller for about two seconds.
    caplog.set_level(logging.INFO, logger=aravis_source.__name__)
    t0 = time.monotonic()
    with opened(spec) as src:
        waited = time.monotonic() - t0
        assert len(grab_n(src, 2, software=True)) == 2
    messages = [r.getMessage() for r in caplog.records]
    assert any("waiting up to 10 s" in m for m in messages), messages
    assert any("took control" in m for m in messages), messages
    assert 0.5 < waited < 10.0, waited
    with pytest.raises(InputError, match=r"\[cameras.cam0\].control_timeout_s"):
        make_source({"backend": "aravis", "device": fake_gv_camera, "control_timeout_s": -1},
                    "cam0")


# -- Aravis: the built-in Fake interface -----------------------------------------------------------
@needs_aravis
def test_aravis_fake_interface() -> None:
    with opened({"device": "Fake_1", "pixel_format": "Mono8", "fps": 100.0}, "fake") as src:
        frames = grab_n(src, 5, software=False)
        stats = src.stats()
    assert [f.seq for f in frames] == list(range(5))
    assert all(f.image.shape[2] == 3 and f.camera == "fake" for f in frames)
    assert stats["completed"] == 5 and stats["failed"] == 0
