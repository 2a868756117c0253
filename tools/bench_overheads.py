"""Benchmark of the tracker's per-frame work outside the optimiser: the kernels against the
plain numpy code they replaced, in one run.

Per call, the best of ``--rounds`` rounds of ``--calls`` calls each, the numpy version and
the kernel interleaved (so the two see the same machine):

- ``extrapolate_pose``: the prediction, once per tracked frame;
- ``mean_pose`` of 5 poses: the output's moving average, once per frame;
- the colour selection of 7000 voxels against 6 clusters, once per frame with colour on.

The numpy versions are the slow references the tests compare the kernels with
(``tests/test_tracker.py``), and :meth:`ColourModel.mahalanobis2` below the threshold.

Usage: ``python tools/bench_overheads.py [--rounds 5] [--calls 100]``
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_tracker import _extrapolate_reference, _mean_pose_reference  # noqa: E402

from workers.tracker.colour import ColourModel, ColourSettings  # noqa: E402
from workers.tracker.tracker import extrapolate_pose, mean_pose  # noqa: E402


def best_ms(function: Callable[[], Any], calls: int) -> float:
    """Milliseconds per call over ``calls`` calls."""
    t0 = time.perf_counter()
    for _ in range(calls):
        function()
    return (time.perf_counter() - t0) / calls * 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--calls", type=int, default=100)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    current, previous = rng.normal(0.0, 0.5, (2, 24))
    gains = np.full(24, 0.5)
    window = rng.normal(0.0, 0.5, (5, 24))
    a = rng.normal(size=(6, 3, 3))
    colours = ColourModel(np.zeros(10, np.int64), rng.uniform(0, 255, (6, 3)),
                          a @ a.transpose(0, 2, 1) + 10.0 * np.eye(3), ColourSettings())
    voxel_colours = rng.integers(0, 256, (7000, 3)).astype(np.uint8)

    def numpy_selection() -> Any:
        return np.ascontiguousarray(colours.mahalanobis2(voxel_colours)
                                    < colours.settings.threshold)

    pairs: dict[str, tuple[Callable[[], Any], Callable[[], Any]]] = {
        "extrapolate_pose": (lambda: _extrapolate_reference(current, previous, gains),
                             lambda: extrapolate_pose(current, previous, gains)),
        "mean_pose, 5 poses": (lambda: _mean_pose_reference(window, 2),
                               lambda: mean_pose(window, 2)),
        "colour selection, 7000 voxels x 6 clusters": (
            numpy_selection, lambda: colours.selection(voxel_colours)),
    }
    print(f"best of {args.rounds} rounds of {args.calls} calls, one thread")
    for name, (slow, fast) in pairs.items():
        slow()
        fast()  # compiled (or loaded from numba's cache) before timing
        slow_ms = min(best_ms(slow, args.calls) for _ in range(args.rounds))
        fast_ms = min(best_ms(fast, args.calls) for _ in range(args.rounds))
        print(f"  {name}: numpy {slow_ms:.3f} ms, kernel {fast_ms:.3f} ms per call "
              f"({slow_ms / fast_ms:.0f} times faster)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
