"""Benchmark the tracker: milliseconds per frame (all iterations) and joint error vs truth.

Usage::

    NUMBA_NUM_THREADS=1 python tools/bench_tracker.py [TAKE] [--optimizer smd|lm] [--no-color]
    NUMBA_NUM_THREADS=1 python tools/bench_tracker.py --perfect [--motion NAME] [--frames N]
    NUMBA_NUM_THREADS=1 python tools/bench_tracker.py TAKE --compare-lattice ROUNDS

With a TAKE (e.g. from ``hulltrack synth``) the whole one-process pipeline runs
(segmentation, hull, texture, tracking) and the per-stage medians and the
limb-joint error against ``truth.jsonl`` are printed. Without one, a 4-camera
take of the ``turn`` motion is synthesised into a temporary folder first
(320x240, 60 frames). ``--perfect`` instead tracks "perfect" hulls made of the
model's own surface vertices (2 cm voxels) of a built-in motion: the optimiser
alone, without reconstruction errors. ``--compare-lattice`` runs the take's pipeline
ROUNDS times with the closest-voxel search's lattice table off and on in turn, in
one process (the same poses, bit for bit: only the search differs), and prints the
median tracking CPU milliseconds per frame of each run: a comparison that the
machine's drift from one process to the next does not blur.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def bench_perfect(motion: str, frames: int, optimizer: str, seed: int) -> None:
    """Track hulls voxelised from the model itself."""
    from service import skeleton as sk
    from workers.synth.motions import procedural_motion
    from workers.tracker.model import BodyModel
    from workers.tracker.tracker import Tracker, TrackerSettings

    model = BodyModel()
    truth = procedural_motion(motion, frames, 30.0)
    surface = np.flatnonzero(model.surface_mask)
    size = 0.02
    hulls = []
    for p in truth:
        q = np.unique(np.floor(model.skin(p, surface) / size).astype(np.int64), axis=0)
        hulls.append(((q + 0.5) * size).astype(np.float32))
    tracker = Tracker(model, truth[0], TrackerSettings(optimizer=optimizer),
                      rng=np.random.default_rng(seed))
    limb = [sk.ALL_JOINTS.index(j) for j in sk.LIMB_JOINTS]
    ms, errors, iterations = [], [], []
    for i in range(1, frames):
        r = tracker.track(i, hulls[i], size)
        ms.append(r.ms)
        iterations.append(r.iterations)
        errors.append(np.linalg.norm(model.joint_array(r.params)[limb]
                                     - model.joint_array(truth[i])[limb], axis=1))
    e = np.array(errors) * 1e3
    print(f"perfect hulls, motion {motion}, {frames} frames, {optimizer}, "
          f"{np.mean([len(h) for h in hulls]):.0f} voxels on average")
    print(f"  tracking: median {np.median(ms):.2f} ms per frame, mean iterations "
          f"{np.mean(iterations):.1f}")
    print(f"  limb joints: mean {e.mean():.1f} mm, median {np.median(e):.1f} mm, "
          f"p95 {np.percentile(e, 95):.1f} mm, max {e.max():.1f} mm")


def bench_take(take_path: Path, optimizer: str, colour: bool, seed: int) -> None:
    """Run the one-process pipeline on a take and compare with its truth."""
    from service.commands.eval import evaluate
    from service.poses import pose_record
    from service.take import Take
    from workers.tracker.pipeline import PipelineSettings, TakePipeline
    from workers.tracker.tracker import TrackerSettings

    take = Take.open(take_path)
    pipeline = TakePipeline(take, PipelineSettings(
        colour=colour, seed=seed, tracker=TrackerSettings(optimizer=optimizer)))
    stages: dict[str, list[float]] = {}
    rows = []
    iterations = []
    t0 = time.perf_counter()
    for frame in pipeline.run():
        r = frame.result
        model = pipeline.model
        rows.append(pose_record(r.frame, 0.0, r.params, model.dims if model else None,
                                t_ns=0, published_ns=0, cost=r.cost, iterations=r.iterations,
                                ms=frame.ms, lost=r.lost))
        if r.iterations:  # the initialisation frame is not a tracking frame
            iterations.append(r.iterations)
            for k, v in frame.ms.items():
                stages.setdefault(k, []).append(v)
    wall = time.perf_counter() - t0
    summary = evaluate(rows, take.truth())
    print(f"take {take_path}: {take.n_frames} frames, {len(take.camera_names)} cameras "
          f"{take.rig[take.camera_names[0]].size[0]}x{take.rig[take.camera_names[0]].size[1]}, "
          f"{optimizer}, colour {'on' if colour else 'off'}, voxel "
          f"{pipeline.voxel_size * 100:.2f} cm; {wall:.1f} s wall")
    print("  median ms per frame: " + ", ".join(f"{k} {np.median(v):.2f}"
                                               for k, v in stages.items()))
    print(f"  mean iterations {np.mean(iterations):.1f}")
    print(f"  limb joints: mean {summary['mean_mm']} mm, median {summary['median_mm']} mm, "
          f"p95 {summary['p95_mm']} mm, max {summary['max_mm']} mm, lost {summary['lost']}")


def compare_lattice(take_path: Path, rounds: int, seed: int) -> None:
    """Tracking CPU ms per frame with the lattice table off and on, alternating."""
    from service.take import Take
    from workers.tracker import nearest
    from workers.tracker import tracker as tracker_module
    from workers.tracker.pipeline import PipelineSettings, TakePipeline

    take = Take.open(take_path)
    cpu_ms: list[float] = []
    track = tracker_module.Tracker.track

    def timed(self: Any, *args: Any, **kwargs: Any) -> Any:
        c0 = time.thread_time()
        try:
            return track(self, *args, **kwargs)
        finally:
            cpu_ms.append((time.thread_time() - c0) * 1e3)

    tracker_module.Tracker.track = timed  # type: ignore[method-assign]
    nodes = nearest.MAX_LATTICE_NODES
    medians: dict[str, list[float]] = {"shells": [], "lattice table": []}
    try:
        for _ in range(rounds):
            for name, limit in (("shells", 0), ("lattice table", nodes)):
                nearest.MAX_LATTICE_NODES = limit  # 0: no table is ever built
                cpu_ms.clear()
                for _frame in TakePipeline(take, PipelineSettings(seed=seed)).run():
                    pass
                medians[name].append(float(np.median(cpu_ms[5:])))
    finally:
        nearest.MAX_LATTICE_NODES = nodes
        tracker_module.Tracker.track = track  # type: ignore[method-assign]
    print(f"take {take_path}: tracking CPU ms per frame (median over the frames after the "
          f"fifth), {rounds} rounds")
    for name, values in medians.items():
        print(f"  {name}: " + ", ".join(f"{v:.2f}" for v in values))
    shells, table = np.median(medians["shells"]), np.median(medians["lattice table"])
    print(f"  ratio shells / lattice table: {shells / table:.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("take", nargs="?", type=Path)
    parser.add_argument("--perfect", action="store_true")
    parser.add_argument("--motion", default="turn")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--optimizer", choices=("smd", "lm"), default="smd")
    parser.add_argument("--no-color", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--compare-lattice", type=int, metavar="ROUNDS", default=0)
    args = parser.parse_args(argv)
    if args.compare_lattice:
        if args.take is None:
            parser.error("--compare-lattice needs a TAKE")
        compare_lattice(args.take, args.compare_lattice, args.seed)
        return 0
    if args.perfect:
        bench_perfect(args.motion, args.frames, args.optimizer, args.seed)
        return 0
    if args.take is not None:
        bench_take(args.take, args.optimizer, not args.no_color, args.seed)
        return 0
    from service.cli import main as cli

    with tempfile.TemporaryDirectory() as tmp:
        take = Path(tmp) / "take"
        status = cli(["synth", str(take), "--motion", args.motion, "--frames",
                      str(args.frames), "--cameras", "4", "--size", "320x240"])
        if status:
            return status
        bench_take(take, args.optimizer, not args.no_color, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
