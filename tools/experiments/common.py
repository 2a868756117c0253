"""Shared helpers of the paper's experiments: synthesise a take, run the pipeline, score it.

Not a library for the service: these scripts only read takes written by
``hulltrack synth`` and print tables (see docs/experiments.md).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[2]
MOCAP = ROOT.parent / "shared" / "mocap"
CACHE = Path(os.environ.get("HULLTRACK_EXPERIMENTS", "/tmp/hulltrack-experiments"))


def synth(name: str, *args: str) -> Path:
    """A synthetic take in the cache folder (re-used when already there)."""
    out = CACHE / name
    if (out / "truth.jsonl").exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "service.cli", "synth", str(out), "--force", *args]
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return out


def bench_take(tag: str, cameras: int, synth_args: tuple[str, ...],
               size: str = "640x480") -> Path:
    """The benchmark's take of ``tag`` (a motion, or "CMU_01_01" for a clip) in the cache.

    ``synth_args`` end with the frame count (``--frames N``); the name is the one
    ``benchmarks.py`` gives, so every experiment shares the takes it has rendered (those
    of 320x240 carry no size: earlier sessions' names).
    """
    suffix = "" if size == "320x240" else f"_{size}"
    return synth(f"bench_{tag}_{cameras}cam_{synth_args[-1]}{suffix}", *synth_args,
                 "--cameras", str(cameras), "--size", size)


def clip_tag(clip: str) -> str:
    """The benchmark's name of a ``../shared/mocap`` clip: "CMU 01_01" or "CC cc_006_10"
    (cc_* files are Reallusion CC exports of motion-capture clips)."""
    return f"{'CMU' if clip[:1].isdigit() else 'CC'} {clip}"


def limb_errors_mm(joints: Any, true_joints: Any) -> np.ndarray:
    """(12,) distances in mm of the 12 limb joints (``LIMB_JOINTS``), joint-name mappings
    of world metres, from the truth's."""
    from service.skeleton import LIMB_JOINTS

    return np.array([np.linalg.norm(np.subtract(joints[n], true_joints[n]))
                     for n in LIMB_JOINTS]) * 1e3


@dataclass
class RunResult:
    """One pipeline run: per-frame joint errors (mm) of the 12 limb joints, lost frames, times."""

    frames: list[int]
    errors_mm: np.ndarray          # (F, 12), NaN where lost
    lost: list[int]
    track_ms: list[float]
    stage_ms: dict[str, list[float]]
    params: dict[int, np.ndarray]
    wall_s: float

    def summary(self) -> dict[str, float]:
        e = self.errors_mm[np.isfinite(self.errors_mm).all(axis=1)]
        flat = e.reshape(-1)
        if not flat.size:
            return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"),
                    "max": float("nan"), "lost": float(len(self.lost)), "track_ms": float("nan")}
        return {"mean": float(flat.mean()), "median": float(np.median(flat)),
                "p95": float(np.percentile(flat, 95)), "max": float(flat.max()),
                "lost": float(len(self.lost)),
                "track_ms": float(np.median(self.track_ms)) if self.track_ms else float("nan")}


def run_take(take_path: Path, colour: bool = True, seed: int = 0, refine_shape: bool = True,
             colour_settings: dict[str, Any] | None = None,
             pipeline_settings: dict[str, Any] | None = None, passes: int = 1,
             **tracker: Any) -> RunResult:
    """Run the one-process pipeline on a take with tracker overrides; score against its truth.

    ``pipeline_settings``: further :class:`~workers.tracker.pipeline.PipelineSettings` fields.
    ``passes`` 2: score the second of two passes (``hulltrack track --passes 2``).
    """
    import json

    from service import skeleton as sk
    from service.take import Take
    from workers.tracker.colour import ColourSettings
    from workers.tracker.pipeline import PipelineSettings, TakePipeline, learn_body
    from workers.tracker.tracker import TrackerSettings

    take = Take.open(take_path)
    settings = PipelineSettings(colour=colour, seed=seed, refine_shape=refine_shape,
                                tracker=TrackerSettings(**tracker),
                                colour_settings=ColourSettings(**(colour_settings or {})),
                                **(pipeline_settings or {}))
    body = learn_body(take, settings).learnt_body if passes == 2 else None
    pipeline = TakePipeline(take, settings, body=body)
    truth = {}
    with open(take_path / "truth.jsonl") as f:
        for line in f:
            row = json.loads(line)
            truth[row["frame"]] = row
    frames, errors, lost, track_ms = [], [], [], []
    stage_ms: dict[str, list[float]] = {}
    params = {}
    t0 = time.perf_counter()
    for out in pipeline.run():
        r = out.result
        frames.append(r.frame)
        model = pipeline.model
        if r.lost or model is None:
            lost.append(r.frame)
            errors.append(np.full(len(sk.LIMB_JOINTS), np.nan))
            continue
        params[r.frame] = r.params
        joints = model.joints(r.params)
        errors.append(limb_errors_mm(joints, truth[r.frame]["joints"]))
        if r.iterations:
            track_ms.append(out.ms["track"])
            for k, v in out.ms.items():
                stage_ms.setdefault(k, []).append(v)
    return RunResult(frames, np.array(errors), lost, track_ms, stage_ms, params,
                     time.perf_counter() - t0)


def fmt(x: float | np.floating[Any], digits: int = 1) -> str:
    """A number for a markdown table."""
    v = float(x)
    return "-" if not np.isfinite(v) else f"{v:.{digits}f}"
