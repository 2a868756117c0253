"""The several-frame shape refit (``fit_shape_frames``) on one take's hulls.

The take's hulls are reconstructed once by the take pipeline (segmentation + visual
hull with the pipeline's defaults) and cached (``hulls.npz`` in the take folder); the
spread-arms initialisation runs on frame 0, then the shape is refitted over frame 0
and the frames given, each started from its true pose (``--start truth``) or from the
initialised pose (``--start init``: a worst case), and the limb-joint error of every
used frame is printed with the initialised and the refitted body.

Usage::

    NUMBA_NUM_THREADS=1 python tools/experiments/refit_frames.py TAKE [--frames 60,80,100]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tools.experiments.common import CACHE
from tools.experiments.init_shapes import truth_of


def hulls_of(take_path: Path) -> tuple[list[np.ndarray], float]:
    """Every frame's surface voxels (the pipeline's hull), cached as hulls.npz."""
    cached = take_path / "hulls.npz"
    if cached.exists():
        data = np.load(cached)
        n = int(data["n"])
        return [data[f"f{i}"] for i in range(n)], float(data["voxel_size"])
    from service.take import Take
    from workers.tracker.pipeline import PipelineSettings, TakePipeline

    pipe = TakePipeline(Take.open(take_path), PipelineSettings(colour=False))
    out = []
    for fs in pipe.take.frames(0, None):
        masks = {cam: seg.segment(fs.images[cam]) for cam, seg in pipe.segmenters.items()}
        pipe.hull.update(masks)
        out.append(np.asarray(pipe.hull.surface().positions, dtype=np.float32))
    arrays: dict[str, np.ndarray] = {f"f{i}": h for i, h in enumerate(out)}
    arrays["n"] = np.array(len(out))
    arrays["voxel_size"] = np.array(pipe.voxel_size)
    np.savez(cached, **arrays)  # type: ignore[arg-type]
    return out, pipe.voxel_size


def main() -> int:
    from service import skeleton as sk
    from workers.tracker.init import fit_shape_frames, initialise
    from workers.tracker.model import BodyModel

    ap = argparse.ArgumentParser()
    ap.add_argument("take")
    ap.add_argument("--frames", default="70,100,120,130")
    ap.add_argument("--start", default="truth", choices=("truth", "init"))
    ap.add_argument("--iterations", type=int, default=10)
    args = ap.parse_args()
    take = Path(args.take)
    if not take.exists():
        take = CACHE / args.take
    hulls, voxel_size = hulls_of(take)
    true_dims, _ = truth_of(take)
    with open(take / "truth.jsonl") as f:
        truth = {r["frame"]: r for r in map(json.loads, f)}
    limb = [sk.ALL_JOINTS.index(j) for j in sk.LIMB_JOINTS]
    ini = initialise(hulls[0], voxel_size, np.random.default_rng(0))
    frames = [0, *[int(x) for x in args.frames.split(",") if x]]
    starts = [ini.params if (args.start == "init" or i == 0) else
              np.asarray(truth[i]["params"], dtype=np.float64) for i in frames]
    t0 = time.perf_counter()
    fit = fit_shape_frames(ini.model.dims, ini.model.shape, starts, [hulls[i] for i in frames],
                           voxel_size, args.iterations)
    seconds = time.perf_counter() - t0
    refit = BodyModel(fit.dims, fit.shape)

    def err(model: BodyModel, params: np.ndarray, frame: int) -> np.ndarray:
        t = sk.forward_kinematics(np.asarray(truth[frame]["params"]), true_dims)
        e = model.joint_array(params)[limb] - t.joint_array(sk.ALL_JOINTS)[limb]
        return np.linalg.norm(e, axis=1) * 1e3

    print(f"{take.name}: refit over frames {frames} in {seconds:.1f} s, cost "
          f"{fit.start_cost:.3e} -> {fit.cost:.3e}")
    for name in ("upper_arm", "forearm", "hand", "thigh", "shank", "spine"):
        a, b, c = (getattr(d, name) for d in (ini.model.dims, fit.dims, true_dims))
        print(f"  {name:10s} init {a:.3f} refit {b:.3f} true {c:.3f}")
    for k, i in enumerate(frames):
        e1 = err(refit, fit.poses[k], i)
        print(f"  frame {i:3d}: refit mean {e1.mean():5.1f} max {e1.max():5.1f}  "
              f"{dict(zip(sk.LIMB_JOINTS, np.round(e1).astype(int).tolist(), strict=True))}")
    e_init = err(ini.model, ini.params, 0)
    print(f"  frame   0 with the initialisation: mean {e_init.mean():5.1f} max {e_init.max():5.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
