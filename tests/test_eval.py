"""``hulltrack eval`` on hand-made files, poses.jsonl round trip, ``hulltrack track`` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service import skeleton as sk
from service.cli import main
from service.errors import InputError
from service.poses import PosesWriter, pose_record, read_poses


def _row(frame: int, offsets_mm: dict[str, float] | None = None, lost: bool = False
         ) -> dict[str, object]:
    joints = {name: [0.0, 0.0, 1.0] for name in sk.DESIGN_JOINTS}
    for name, mm in (offsets_mm or {}).items():
        joints[name] = [mm / 1000.0, 0.0, 1.0]
    row: dict[str, object] = {"frame": frame, "params": [0.0] * 24, "joints": joints}
    if lost:
        row["lost"] = True
    return row


def _write(path: Path, rows: list[dict[str, object]]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_eval_numbers_on_hand_made_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                         ) -> None:
    truth = _write(tmp_path / "truth.jsonl", [_row(f) for f in range(4)])
    # Frame 0: l_wrist 120 mm off; frame 1: everything exact; frame 2 lost; frame 3 missing.
    poses = _write(tmp_path / "poses.jsonl", [_row(0, {"l_wrist": 120.0}), _row(1),
                                             _row(2, lost=True)])
    assert main(["eval", str(poses), str(truth), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["frames"] == 4 and s["tracked"] == 2 and s["lost"] == 2
    assert s["lost_frames"] == [2, 3]
    assert s["mean_mm"] == pytest.approx(120.0 / 24)
    assert s["median_mm"] == 0.0
    assert s["max_mm"] == pytest.approx(120.0)
    assert s["per_joint_mm"]["l_wrist"] == pytest.approx(60.0)
    assert s["per_joint_mm"]["r_wrist"] == 0.0
    # p95 of 23 zeros and one 120: numpy's linear interpolation at 0.95 * 23 = 21.85.
    assert s["p95_mm"] == pytest.approx(float(np.percentile([0.0] * 23 + [120.0], 95)))
    assert main(["eval", str(poses), str(tmp_path)]) == 0  # a take folder for TRUTH
    text = capsys.readouterr().out
    assert "lost frames: 2, 3" in text and "l_wrist     60.0 mm" in text


def test_eval_reports_bad_lines(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    truth = _write(tmp_path / "truth.jsonl", [_row(0)])
    bad = tmp_path / "poses.jsonl"
    bad.write_text(json.dumps(_row(0)) + "\n{not json\n")
    assert main(["eval", str(bad), str(truth)]) == 2
    assert f"{bad}:2" in capsys.readouterr().err
    with pytest.raises(InputError, match="24 numbers"):
        read_poses(_write(tmp_path / "p.jsonl", [{"frame": 0, "params": [1.0], "joints": {}}]))


def test_poses_writer_round_trip(tmp_path: Path) -> None:
    p = sk.spread_arms_params()
    with PosesWriter(tmp_path / "poses.jsonl") as w:
        w.write(pose_record(0, 0.0, p, None, t_ns=1, published_ns=2, cost=0.01, iterations=40,
                            ms={"segment": 1.0, "reconstruct": 2.0, "texture": 0.5,
                                "track": 7.0}))
        # Flushed line by line: readable before the writer is closed.
        assert len(read_poses(tmp_path / "poses.jsonl")) == 1
        w.write(pose_record(1, 1 / 30, p, None, t_ns=3, published_ns=4, cost=float("inf"),
                            iterations=0, ms={}, lost=True))
    rows = read_poses(tmp_path / "poses.jsonl")
    assert rows[1]["lost"] is True and rows[1]["cost"] is None
    assert set(sk.DESIGN_JOINTS) <= set(rows[0]["joints"])
    np.testing.assert_allclose(rows[0]["joints"]["l_wrist"],
                               sk.forward_kinematics(p).joints["l_wrist"], atol=1e-5)
    assert set(rows[0]["ms"]) == {"segment", "reconstruct", "texture", "track"}


@pytest.mark.slow
def test_track_cli_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    take = tmp_path / "take"
    assert main(["synth", str(take), "--motion", "da_vinci", "--frames", "6", "--cameras", "4",
                 "--size", "240x180", "--seed", "2"]) == 0
    out = tmp_path / "out"
    # The athletic limits (the defaults run in test_service's `track`): da_vinci is inside both.
    assert main(["track", str(take), "--out", str(out), "--seed", "1", "--resolution", "96",
                 "--limits", "athletic"]) == 0
    rows = read_poses(out / "poses.jsonl")
    assert [r["frame"] for r in rows] == list(range(6))
    assert not any(r.get("lost") for r in rows)
    for r in rows:
        assert set(r["ms"]) == {"segment", "reconstruct", "texture", "track"}
        assert r["published_ns"] >= r["t_ns"] > 0
        assert r["iterations"] >= 0
    # Six frames of 4 cameras: the legs' refit waits for a knee bend that never comes.
    assert "legs' split refit: not run" in capsys.readouterr().out
    assert main(["eval", str(out / "poses.jsonl"), str(take / "truth.jsonl"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["lost"] == 0
    assert summary["mean_mm"] < 60.0
    import bvhio

    root = bvhio.readAsHierarchy(str(out / "poses.bvh"))
    assert len(root.layout()) >= 15


@pytest.mark.slow
def test_track_cli_two_passes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Six frames of 4 cameras: no knee bends, so the first pass learns nothing and the
    # second repeats it to the last digit (the same seed, the same draws).
    take = tmp_path / "take"
    assert main(["synth", str(take), "--motion", "da_vinci", "--frames", "6", "--cameras", "4",
                 "--size", "240x180", "--seed", "2"]) == 0
    capsys.readouterr()
    one, two = tmp_path / "one", tmp_path / "two"
    assert main(["track", str(take), "--out", str(one), "--resolution", "96"]) == 0
    assert "pass 1:" not in capsys.readouterr().out
    assert main(["track", str(take), "--out", str(two), "--resolution", "96",
                 "--passes", "2"]) == 0
    printed = capsys.readouterr().out
    assert "pass 1: legs' split refit: not run; pass 2 repeats it" in printed
    first, second = read_poses(one / "poses.jsonl"), read_poses(two / "poses.jsonl")
    assert [r["params"] for r in first] == [r["params"] for r in second]
    assert (two / "poses.bvh").read_text() == (one / "poses.bvh").read_text()
    with pytest.raises(SystemExit) as exc:
        main(["track", str(take), "--out", str(two), "--passes", "3"])
    assert exc.value.code == 2
    # --smooth-kernel reaches the filter: the binomial output is the offline binomial
    # average of the unfiltered poses (the tracker itself runs on unfiltered states).
    raw, binomial = tmp_path / "raw", tmp_path / "binomial"
    assert main(["track", str(take), "--out", str(raw), "--resolution", "96",
                 "--smooth", "1"]) == 0
    assert main(["track", str(take), "--out", str(binomial), "--resolution", "96",
                 "--smooth-kernel", "binomial"]) == 0
    from workers.tracker.tracker import FrameResult, smooth_trajectory

    unfiltered = [FrameResult(r["frame"], np.array(r["params"]), 0.0, 1.0, 1, False, 0.0)
                  for r in read_poses(raw / "poses.jsonl")]
    want = smooth_trajectory(unfiltered, 5, "binomial")
    got = read_poses(binomial / "poses.jsonl")
    np.testing.assert_allclose([r["params"] for r in got], [w.params for w in want],
                               atol=1e-5)
    assert not np.allclose([r["params"] for r in got], [r["params"] for r in first],
                           atol=1e-5)


def test_refit_summary_says_what_the_refits_came_to() -> None:
    from service.commands.track import refit_summary
    from workers.tracker.model import BodyModel

    assert refit_summary([], None, None, None) == "shape refit: off"
    assert refit_summary(["kept", "kept"], "legs", None, None) == (
        "legs' split refit: 2 attempt(s), kept, kept")
    model = BodyModel()
    line = refit_summary(["kept", "taken"], "legs", 106, model)
    assert line.startswith("legs' split refit: 2 attempt(s), kept, taken; taken up at frame 106")
    assert f"thigh {model.dims.thigh:.3f}" in line and "the BVH uses these lengths" in line


def test_track_cli_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["track", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert "missing" in capsys.readouterr().err
