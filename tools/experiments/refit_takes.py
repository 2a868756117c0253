"""Tracked takes with and without the several-frame shape refit (``refit_after``).

Runs the one-process pipeline (``run_take``) on each take with
``PipelineSettings.refit_after`` set (0 = no refit) and prints the limb-joint error
over the whole take and over the frames after the refit, the lost frames, and the
refit's lengths and seconds.

Usage::

    NUMBA_NUM_THREADS=1 python tools/experiments/refit_takes.py TAKE [TAKE ...] \\
        [--refit-after 30] [--seed 0] [--resolution 128]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tools.experiments.common import CACHE, run_take
from tools.experiments.init_shapes import truth_of


def main() -> int:
    import workers.tracker.pipeline as pipeline

    ap = argparse.ArgumentParser()
    ap.add_argument("takes", nargs="+")
    ap.add_argument("--refit-after", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start-iterations", type=int, default=4,
                    help="refit_body's LM steps per elbow start")
    ap.add_argument("--resolution", type=int, default=128,
                    help="voxels along the working volume's longest side")
    args = ap.parse_args()
    original_settings = pipeline.PipelineSettings
    original_refit = pipeline.REFITS["full"]
    events: list[str] = []

    def settings(**kw: Any) -> Any:
        return original_settings(**{**kw, "refit_after": args.refit_after,
                                    "resolution": args.resolution})

    def refit(dims: Any, shape: Any, poses: Any, hulls: Any, voxel_size: float) -> Any:
        t0 = time.perf_counter()
        fit = original_refit(dims, shape, poses, hulls, voxel_size,
                             start_iterations=args.start_iterations)
        events.append(f"refit over {len(poses)} frames {time.perf_counter() - t0:.1f} s: "
                      f"upper arm {dims.upper_arm:.3f}->{fit.dims.upper_arm:.3f} forearm "
                      f"{dims.forearm:.3f}->{fit.dims.forearm:.3f} hand {dims.hand:.3f}->"
                      f"{fit.dims.hand:.3f} thigh {dims.thigh:.3f}->{fit.dims.thigh:.3f} shank "
                      f"{dims.shank:.3f}->{fit.dims.shank:.3f} cost {fit.start_cost:.3e}->"
                      f"{fit.cost:.3e}")
        return fit

    pipeline.PipelineSettings = settings  # type: ignore[assignment,misc]
    pipeline.REFITS["full"] = refit  # the dict FrameTracker looks the refit up in
    for name in args.takes:
        take = Path(name) if Path(name).exists() else CACHE / name
        events.clear()
        r = run_take(take, seed=args.seed)
        s = r.summary()
        true = truth_of(take)[0]
        late = r.errors_mm[len(r.errors_mm) // 2:]
        late = late[np.isfinite(late).all(axis=1)]
        worst = r.errors_mm[np.isfinite(r.errors_mm).all(axis=1)].max(axis=0)
        print(f"{take.name} refit_after={args.refit_after} resolution {args.resolution} "
              f"seed {args.seed} ({r.wall_s:.0f} s): mean "
              f"{s['mean']:.1f} p95 {s['p95']:.1f} max {s['max']:.0f} lost {int(s['lost'])}; "
              f"second half mean {late.mean() if late.size else float('nan'):.1f}; "
              f"true upper arm {true.upper_arm:.3f} forearm {true.forearm:.3f} hand "
              f"{true.hand:.3f}", flush=True)
        print("   worst per joint", np.round(worst).astype(int).tolist())
        if r.lost:
            print("   lost", r.lost)
        for e in events:
            print("  ", e)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
