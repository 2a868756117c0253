"""Benchmark the searches' silhouette scoring (``PartSilhouette``): drawing and scoring.

Usage::

    NUMBA_NUM_THREADS=1 python tools/bench_silhouette.py [--cameras 4] [--width 320]

The tracker's drawn surface (the fit resolution, ~3.5k vertices, 7k faces) in the
spread-arms pose, split by the left arm's parameters, against random silhouettes of
``--cameras`` ring cameras at ``--width`` pixels (the tracker's ``silhouette_width``).
Prints the best of five repeats, milliseconds per call: building a ``PartSilhouette``
(skinning, projecting and drawing the fixed faces into every view, the base mismatch)
with the whole image and with the arm's window, its parts, and one arm pose scored.
Compare two trees by running this script under each, one after the other.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def best_ms(fn: Callable[[], object], calls: int = 40, repeats: int = 5) -> float:
    """The best of ``repeats`` means over ``calls`` calls, milliseconds (after one warm call)."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls * 1e3)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cameras", type=int, default=4)
    parser.add_argument("--width", type=int, default=320)
    args = parser.parse_args(argv)

    from service import skeleton as sk
    from service.calibration import ring_rig
    from workers.tracker import _silhouette_kernels
    from workers.tracker.model import BodyModel
    from workers.tracker.silhouette import (
        FaceSplit,
        PartSilhouette,
        SilhouetteView,
        vertices_moved_by,
        whole_image,
    )
    from workers.tracker.tracker import LIMBS, SILHOUETTE_RESOLUTION

    model = BodyModel().at_resolution(SILHOUETTE_RESOLUTION)
    height = args.width * 3 // 4
    cameras = list(ring_rig(args.cameras, size=(2 * args.width, 2 * height)).values())
    rng = np.random.default_rng(0)
    views = [SilhouetteView(c, 0.5, rng.random((height, args.width)) < 0.3) for c in cameras]
    params = sk.spread_arms_params((0.0, 0.0, 0.0))
    arm = next(limb for limb in LIMBS if limb.name == "l_arm")
    split = FaceSplit.of(model, vertices_moved_by(model, params, arm.free))
    shoulder = model.joint_array(params)[sk.ALL_JOINTS.index("l_shoulder")]
    reach = (shoulder, 0.9)
    poses = []
    for _ in range(64):
        pose = params.copy()
        pose[arm.free] += rng.uniform(-0.6, 0.6, size=int(arm.free.sum()))
        poses.append(pose)
    print(f"{len(model.rest_vertices)} vertices, {len(model.faces)} faces "
          f"({len(split.fixed_faces)} fixed for l_arm), {args.cameras} views of "
          f"{args.width}x{height}; best of 5, ms per call")
    posed = model.skin(params)
    pixels = [view.pixels(posed) for view in views]
    images = [np.zeros_like(view.mask) for view in views]
    windows = [whole_image(view.mask.shape) for view in views]

    def fill() -> None:
        for p, image, window in zip(pixels, images, windows, strict=True):
            _silhouette_kernels.fill_triangles(p, split.fixed_faces, image, True, window)

    print(f"  build, whole image    "
          f"{best_ms(lambda: PartSilhouette(views, model, params, split)):.3f}")
    print(f"  build, arm's window   "
          f"{best_ms(lambda: PartSilhouette(views, model, params, split, reach)):.3f}")
    print(f"    skin every vertex   {best_ms(lambda: model.skin(params)):.3f}")
    print(f"    project, all views  {best_ms(lambda: [v.pixels(posed) for v in views]):.3f}")
    print(f"    draw fixed faces    {best_ms(fill):.3f}")
    drawn = PartSilhouette(views, model, params, split, reach)
    score = getattr(drawn, "_mismatch", drawn.mismatch)  # unmemoised where there is one
    k = iter(range(1 << 30))
    print(f"  score one arm pose    {best_ms(lambda: score(poses[next(k) % 64])):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
