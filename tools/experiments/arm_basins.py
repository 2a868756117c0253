"""Where the arm failures are: is the true arm better in 3-D and in the silhouettes?

Runs the one-process pipeline on cached takes and, at every frame whose fitted
elbow or wrist is more than ``--threshold`` mm off, scores the fitted arm
against the true one: the arm's four parameters set to the truth's (its world
orientation carried onto the fitted torso) with everything else fitted. Printed
per such frame: the elbow and wrist errors of the fit and of that true arm, the
true arm's check cost as a fraction of the fit's (the tracker's fixed per-limb
sample) and both silhouette mismatches (the arm drawn into the hull's projection,
as the twist starts and the arm search judge, :mod:`workers.tracker.silhouette`).
A true arm that wins both is a search failure (the fit sits in a wrong basin); one
that loses either is the objective's or the torso's (the true arm on a wrong torso
need not fit; docs/tracker.md, "Session 8"). The summary counts both kinds.

Usage::

    NUMBA_NUM_THREADS=1 python tools/experiments/arm_basins.py bench_CMU_131_03_4cam_150
        [--seed 0] [--threshold 100] [--set '{"arm_search_every": 0}']

Take names are folders of ``$HULLTRACK_EXPERIMENTS`` (written by benchmarks.py).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tools.experiments.common import CACHE


def true_arm(params: Any, truth: Any, ball: slice, hinge: int) -> np.ndarray:
    """``params`` (24,) with one arm set to the truth's world orientation and flexion."""
    from service import skeleton as sk

    p = np.array(params, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    fitted_torso = sk.rotation_matrix(p[sk.TORSO_R])
    true_torso = sk.rotation_matrix(t[sk.TORSO_R])
    # world = torso @ ball: the same world orientation on the fitted torso.
    p[ball] = sk.axis_angle(fitted_torso.T @ true_torso @ sk.rotation_matrix(t[ball]))
    p[hinge] = t[hinge]
    return p


class ArmProbe:
    """Wraps a pipeline's ``FrameTracker.push``: scores the arms after each tracked frame."""

    def __init__(self, name: str, pipeline: Any, truth: dict[int, Any], cameras: list[Any],
                 threshold: float) -> None:
        self.name, self.pipeline, self.truth = name, pipeline, truth
        self.cameras, self.threshold = cameras, threshold
        self.original_push = pipeline.frames.push
        self.counts = {"frames": 0, "wins both": 0, "costs more": 0, "mismatches more": 0}

    def push(self, frame: int, t_ns: int, voxels: Any, *rest: Any, **kw: Any) -> Any:
        from workers.tracker.tracker import LIMBS

        out = self.original_push(frame, t_ns, voxels, *rest, **kw)
        tracker = self.pipeline.frames.tracker
        if tracker is None or voxels is None or tracker.lost_run:
            return out
        fit = tracker.current.copy()
        row = self.truth[frame]
        voxel_size = self.pipeline.voxel_size
        objective = tracker.objective(voxels, voxel_size)
        for limb in LIMBS[:2]:
            errors = self.errors(tracker.model, fit, row, limb)
            if max(errors) < self.threshold:
                continue
            alt = true_arm(fit, row["params"], limb.ball, limb.hinge)
            alt_errors = self.errors(tracker.model, alt, row, limb)
            drawn = tracker._limb_silhouette(voxels, voxel_size, self.cameras, fit, limb)
            ratio = (tracker.limb_cost(objective, alt, limb)
                     / tracker.limb_cost(objective, fit, limb))
            fit_count, alt_count = drawn.mismatch(fit), drawn.mismatch(alt)
            self.counts["frames"] += 1
            self.counts["wins both"] += int(ratio < 1 and alt_count < fit_count)
            self.counts["costs more"] += int(ratio >= 1)
            self.counts["mismatches more"] += int(alt_count >= fit_count)
            print(f"{self.name} frame {frame} {limb.name}: fit elbow / wrist "
                  f"{errors[0]:.0f} / {errors[1]:.0f} mm, true arm {alt_errors[0]:.0f} / "
                  f"{alt_errors[1]:.0f} mm; true arm's cost x{ratio:.2f}, mismatch "
                  f"{fit_count} -> {alt_count} px", flush=True)
        return out

    @staticmethod
    def errors(model: Any, params: Any, row: dict[str, Any], limb: Any) -> list[float]:
        """Elbow and wrist errors (mm) of ``params`` against the truth row."""
        joints = model.joints(params)
        return [float(np.linalg.norm(joints[j] - np.asarray(row["joints"][j]))) * 1e3
                for j in limb.joints[1:3]]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("takes", help="comma-separated take folders under the cache")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threshold", type=float, default=100.0, help="mm")
    parser.add_argument("--set", default="{}", help="TrackerSettings overrides, JSON")
    args = parser.parse_args(argv)

    from service.take import Take
    from workers.tracker.pipeline import PipelineSettings, TakePipeline
    from workers.tracker.tracker import TrackerSettings

    for name in filter(None, args.takes.split(",")):
        path = CACHE / name
        truth = {row["frame"]: row for row in map(json.loads, open(path / "truth.jsonl"))}
        take = Take.open(path)
        cameras = [take.rig[c] for c in take.camera_names]
        settings = PipelineSettings(seed=args.seed,
                                    tracker=TrackerSettings(**json.loads(args.set)))
        pipeline = TakePipeline(take, settings)
        probe = ArmProbe(name, pipeline, truth, cameras, args.threshold)
        pipeline.frames.push = probe.push  # type: ignore[method-assign]
        for _ in pipeline.run():
            pass
        c = probe.counts
        print(f"{name}: {c['frames']} arm-frames > {args.threshold:.0f} mm; the true arm wins "
              f"both scores at {c['wins both']}, costs more at {c['costs more']}, mismatches "
              f"more at {c['mismatches more']}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
