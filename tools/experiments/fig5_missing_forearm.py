"""Paper Fig. 5: a large chunk of the lower right arm missing from the hull for some frames.

SMD with stochastic sampling vs SMD with deterministic sampling (one random
draw, then kept) vs Levenberg-Marquardt (deterministic sampling), as in the
paper with 5 samples on every part and at most 20 iterations per frame
(8 torso + 12 limbs). The take: ``arm_raise`` (arms raised sideways over the
head), 4 cameras at 320x240, the right forearm not rendered in any camera
for frames 40-69 (the hand stays). Reported per optimiser over ``--seeds``
seeds: frames the tracker flagged lost, frames whose right wrist is more than
10 cm off (the arm is lost even when the body check passes), the right-wrist
error inside and after the gap, and the mean over the 12 limb joints.

Usage::

    NUMBA_NUM_THREADS=1 python tools/experiments/fig5_missing_forearm.py [--seeds 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tools.experiments.common import fmt, run_take, synth

GAP = (40, 70)
FRAMES = 100


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args(argv)
    from service import skeleton as sk
    from workers.tracker.sampling import DEFAULT_QUOTAS, SamplingRules

    cams = ",".join(f"cam{i}" for i in range(4))
    take = synth("fig5_arm_raise", "--motion", "arm_raise", "--frames", str(FRAMES),
                 "--cameras", "4", "--size", "320x240",
                 "--hide", f"r_forearm:{cams}:{GAP[0]}:{GAP[1]}")
    rules = SamplingRules(dict.fromkeys(DEFAULT_QUOTAS, 5))
    wrist = sk.LIMB_JOINTS.index("r_wrist")
    conditions: dict[str, dict[str, Any]] = {
        "SMD stochastic": {"optimizer": "smd", "sampling": "stochastic"},
        "SMD deterministic": {"optimizer": "smd", "sampling": "deterministic"},
        "LM (deterministic)": {"optimizer": "lm"},
    }
    print(f"take {take}: arm_raise, {FRAMES} frames, 4 cameras 320x240, r_forearm hidden in "
          f"frames {GAP[0]}-{GAP[1] - 1}; 5 samples per part, 8 + 12 iterations; "
          f"{args.seeds} seeds\n")
    print("| optimiser | frames flagged lost | frames r_wrist > 10 cm | r_wrist in gap (mm) "
          "| r_wrist after gap (mm) | 12 limb joints mean (mm) | ms per frame |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, kw in conditions.items():
        lost, off, in_gap, after, mean, ms = [], [], [], [], [], []
        for seed in range(args.seeds):
            # The paper's budget of 20 iterations: no lead or third all-DOF stage here.
            r = run_take(take, colour=True, seed=seed, rules=rules, torso_iterations=8,
                         limb_iterations=12, final_iterations=0, lead_iterations=0, **kw)
            frames = np.array(r.frames)
            e = r.errors_mm
            w = e[:, wrist]
            lost.append(len(r.lost))
            off.append(int(np.sum(~(w <= 100.0))))  # NaN (lost) counts as off
            g = (frames >= GAP[0]) & (frames < GAP[1])
            a = frames >= GAP[1]
            in_gap.append(np.nanmean(w[g]))
            after.append(np.nanmean(w[a]))
            mean.append(np.nanmean(e))
            ms.append(float(np.median(r.track_ms)))
        print(f"| {name} | {np.mean(lost):.1f} | {np.mean(off):.1f} | {fmt(np.mean(in_gap))} "
              f"| {fmt(np.mean(after))} | {fmt(np.mean(mean))} | {fmt(np.mean(ms))} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
