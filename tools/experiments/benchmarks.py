"""Tracking benchmarks: joint error per built-in motion at 4 and 8 cameras, and on CMU clips.

Every take is synthesised (640x480 by default, DESIGN section 6's image size; seed 0;
cached under ``$HULLTRACK_EXPERIMENTS``) and run through the one-process pipeline with the
default settings (SMD, stochastic sampling, colour on, shape refinement on);
per take the limb-joint error (mean, median, p95, max over the 12 limb joints
and the tracked frames; with several seeds the mean over the seeds, but the
max of the worst seed), the frames flagged lost and the median tracking
milliseconds per frame (one core; only meaningful when nothing else runs).
BVH clips come from ``../shared/mocap`` (skipped when absent; by default the CMU walk
02_01, start-hop-stop 131_03, jumps 01_01 and dance 05_06, and the basketball clip
cc_006_10 on a Reallusion CC rig); their takes start with 2 s of the spread-arms pose
blended in by ``hulltrack synth``, then 3 s of the clip.

Usage::

    NUMBA_NUM_THREADS=1 python tools/experiments/benchmarks.py [--frames 120] [--cameras 4,8]
        [--motions turn,kick,...] [--bvh 02_01,05_06] [--seeds 1] [--set '{"hull_proposals": true}']
        [--passes 2] [--size 320x240]

``--passes 2`` scores the second of two passes (``hulltrack track --passes 2``).

The last column counts the seeds whose worst joint error exceeds 150 mm (issue 4's bound).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tools.experiments.common import MOCAP, bench_take, clip_tag, fmt, run_take

MOTIONS = "da_vinci,arm_raise,arms_body,knee_bend,kick,turn,walk_circle"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--bvh-frames", type=int, default=150)
    parser.add_argument("--cameras", default="4,8")
    parser.add_argument("--motions", default=MOTIONS)
    parser.add_argument("--bvh", default="02_01,131_03,cc_006_10,01_01,05_06")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--set", default="{}", help="TrackerSettings overrides, JSON")
    parser.add_argument("--size", default="640x480",
                        help="image size of the synthesised takes (DESIGN section 6: 640x480)")
    parser.add_argument("--passes", type=int, choices=(1, 2), default=1,
                        help="2: the second of two passes (the legs' split learnt)")
    args = parser.parse_args(argv)
    overrides = json.loads(args.set)
    jobs: list[tuple[str, int, tuple[str, ...]]] = []
    for n in (int(c) for c in args.cameras.split(",")):
        for motion in filter(None, args.motions.split(",")):
            jobs.append((motion, n, ("--motion", motion, "--frames", str(args.frames))))
        for clip in filter(None, args.bvh.split(",")):
            path = MOCAP / f"{clip}.bvh"
            if path.exists():
                jobs.append((clip_tag(clip), n, ("--bvh", str(path), "--frames",
                                                 str(args.bvh_frames))))
            else:
                print(f"(skipping {clip}: {path} not found)")
    print(f"{args.size}, {args.frames} frames per motion ({args.bvh_frames} per clip), "
          f"{args.seeds} seed(s), settings: defaults {args.set}, {args.passes} pass(es)\n")
    print("| take | cameras | mean (mm) | median (mm) | p95 (mm) | max (mm) | lost frames "
          "| track ms (median) | seeds > 150 mm |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, n, synth_args in jobs:
        take = bench_take(name.replace(" ", "_"), n, synth_args, args.size)
        rows = [run_take(take, seed=seed, passes=args.passes, **overrides).summary()
                for seed in range(args.seeds)]
        s = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        # The bound is on any frame: the worst seed's maximum, not the mean of them.
        s["max"] = float(np.max([r["max"] for r in rows]))
        over = sum(r["max"] > 150.0 for r in rows)
        print(f"| {name} | {n} | {fmt(s['mean'])} | {fmt(s['median'])} | {fmt(s['p95'])} "
              f"| {fmt(s['max'], 0)} | {s['lost']:.0f} | {fmt(s['track_ms'])} | {over} |",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
