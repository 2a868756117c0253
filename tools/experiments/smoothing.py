"""The output filter's kernels: what the 5-wide average costs on true and on tracked poses.

For each take (synthesised as ``benchmarks.py`` does, cached under ``$HULLTRACK_EXPERIMENTS``):

* **truth**: the take's true parameter trajectory smoothed by each kernel and posed with
  the subject's own body, against the true joints: the error the filter alone adds
  (its lag on fast limbs), no tracking involved;
* **tracked** (per seed): the take tracked once with the filter off (the tracker runs on
  unfiltered states, so the filter changes nothing upstream), then each kernel applied to
  that one trajectory (:func:`workers.tracker.tracker.smooth_trajectory`) and posed with the
  body the tracker had at each frame.

Mean / max joint error over the 12 limb joints, millimetres. Kernels: ``raw`` (no filter),
``mean W`` (the paper's plain average), ``binomial W``.

Usage::

    NUMBA_NUM_THREADS=1 python tools/experiments/smoothing.py [--cameras 8]
        [--motions turn,walk_circle] [--bvh 01_01,cc_006_10,02_01] [--seeds 2] [--truth-only]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tools.experiments.common import MOCAP, bench_take, clip_tag, limb_errors_mm
from tools.experiments.oracle import true_dimensions

KERNELS: tuple[tuple[str, int, str], ...] = (("raw", 1, "mean"), ("mean 3", 3, "mean"),
                                             ("mean 5", 5, "mean"),
                                             ("binomial 5", 5, "binomial"))


def _errors(poses: list[tuple[int, Any, Any]], truth: dict[int, Any]) -> tuple[float, float]:
    """Mean and max (mm) over the 12 limb joints of (frame, params, model) triples."""
    e = np.array([limb_errors_mm(model.joints(p), truth[f]["joints"]) for f, p, model in poses])
    return float(e.mean()), float(e.max())


def _filtered(frames: list[int], params: list[Any], width: int, kernel: str) -> list[Any]:
    from workers.tracker.tracker import FrameResult, smooth_trajectory

    results = [FrameResult(f, np.asarray(p), 0.0, 1.0, 1, False, 0.0)
               for f, p in zip(frames, params, strict=True)]
    return [r.params for r in smooth_trajectory(results, width, kernel)]


def _row(poses: list[tuple[int, Any, Any]], truth: dict[int, Any]) -> str:
    frames = [f for f, _, _ in poses]
    params = [p for _, p, _ in poses]
    cells = []
    for _, width, kernel in KERNELS:
        smoothed = _filtered(frames, params, width, kernel)
        mean, worst = _errors([(f, q, m) for (f, _, m), q in zip(poses, smoothed, strict=True)],
                              truth)
        cells.append(f"{mean:.2f} / {worst:.0f}")
    return " | ".join(cells)


def _tracked(take: Path, seed: int) -> list[tuple[int, Any, Any]]:
    """(frame, unfiltered params, the tracker's body then) of the tracked frames."""
    from service.take import Take
    from workers.tracker.pipeline import PipelineSettings, TakePipeline
    from workers.tracker.tracker import TrackerSettings

    pipeline = TakePipeline(Take.open(take), PipelineSettings(
        seed=seed, tracker=TrackerSettings(smoothing_width=1)))
    out = []
    for tracked in pipeline.run():
        r = tracked.result
        if not r.lost and pipeline.model is not None:
            out.append((r.frame, r.params.copy(), pipeline.model))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cameras", type=int, default=8)
    parser.add_argument("--motions", default="turn,walk_circle")
    parser.add_argument("--bvh", default="01_01,cc_006_10,02_01")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--truth-only", action="store_true",
                        help="only the filter on the true trajectories (no tracking)")
    args = parser.parse_args(argv)
    from workers.tracker.model import BodyModel

    takes = [bench_take(motion, args.cameras, ("--motion", motion, "--frames", "120"))
             for motion in filter(None, args.motions.split(","))]
    for clip in filter(None, args.bvh.split(",")):
        path = MOCAP / f"{clip}.bvh"
        if not path.exists():
            print(f"(skipping {clip}: {path} not found)")
            continue
        takes.append(bench_take(clip_tag(clip).replace(" ", "_"), args.cameras,
                                ("--bvh", str(path), "--frames", "150")))
    print("| take | poses | " + " | ".join(k for k, _, _ in KERNELS) + " |")
    print("| --- | --- |" + " --- |" * len(KERNELS))
    for take in takes:
        rows = [json.loads(line) for line in (take / "truth.jsonl").read_text().splitlines()]
        truth = {r["frame"]: r for r in rows}
        body = BodyModel(true_dimensions(take))
        poses = [(r["frame"], np.array(r["params"]), body) for r in rows]
        print(f"| {take.name} | truth | {_row(poses, truth)} |", flush=True)
        for seed in range(0 if args.truth_only else args.seeds):
            print(f"| {take.name} | tracked, seed {seed} | {_row(_tracked(take, seed), truth)} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
