"""The per-frame tracker alone: the true body model from the true first pose, on cached takes.

The initialisation is replaced by the subject's true dimensions (``take.toml``
``[subject]``) and the true parameters of the first frame, so that the error
measured is that of the per-frame tracker (objective, stages, optimiser) on
the real hulls of the take; ``--real`` runs the whole pipeline instead. Per
take: mean, median, p95 and max limb-joint error (mm, mean over the seeds, max
of the worst seed), lost frames, and (oracle only) the mean signed z error of
the limb joints, the height bias the docs discuss (docs/tracker.md, "What was
tried").

Usage::

    NUMBA_NUM_THREADS=1 python tools/experiments/oracle.py bench_turn_4cam_120,bench_turn_8cam_120
        [--set '{"final_iterations": 0}'] [--smd '{"average_last": 1}'] [--seeds 0,1] [--real]
        [--no-color] [--colour '{"max_drift": 1.0}']

Take names are folders of ``$HULLTRACK_EXPERIMENTS`` (written by benchmarks.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tools.experiments.common import CACHE, fmt, run_take


def true_dimensions(take: Path) -> Any:
    """The subject's BodyDimensions from the take's ``[subject]`` table."""
    from service import skeleton as sk

    subject = tomllib.loads((take / "take.toml").read_text())["subject"]
    names = [f.name for f in dataclasses.fields(sk.BodyDimensions)]
    return sk.BodyDimensions(**{k: subject[k] for k in names if k in subject})


def oracle_initialiser(dims: Any, params: Any) -> Any:
    """A stand-in for ``workers.tracker.pipeline.initialise``: this model and pose, always."""
    from workers.tracker.init import Initialisation, measure_hull
    from workers.tracker.model import BodyModel

    def initialise(voxels: Any, voxel_size: float, rng: Any, **_: Any) -> Initialisation:
        return Initialisation(BodyModel(dims), np.array(params, dtype=float), 0.01,
                              measure_hull(voxels, voxel_size))

    return initialise


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("takes", help="comma-separated take folders under the cache")
    parser.add_argument("--set", default="{}", help="TrackerSettings overrides, JSON")
    parser.add_argument("--smd", default=None, help="SMDSettings overrides, JSON")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--real", action="store_true", help="the pipeline's own initialisation")
    parser.add_argument("--no-color", action="store_true")
    parser.add_argument("--colour", default="{}", help="ColourSettings overrides, JSON")
    args = parser.parse_args(argv)

    from service import skeleton as sk
    from workers.tracker import pipeline
    from workers.tracker.model import BodyModel
    from workers.tracker.tracker import TrackerSettings

    overrides: dict[str, Any] = json.loads(args.set)
    if args.smd is not None:
        base = TrackerSettings().smd
        overrides["smd"] = dataclasses.replace(base, **json.loads(args.smd))
    seeds = [int(s) for s in args.seeds.split(",")]
    original = pipeline.initialise
    for name in filter(None, args.takes.split(",")):
        take = CACHE / name
        truth = [json.loads(line) for line in open(take / "truth.jsonl")]
        dims = true_dimensions(take)
        pipeline.initialise = (original if args.real
                               else oracle_initialiser(dims, truth[0]["params"]))
        rows: list[dict[str, float]] = []
        dz: list[float] = []
        for seed in seeds:
            run = run_take(take, colour=not args.no_color, seed=seed,
                           colour_settings=json.loads(args.colour), **overrides)
            rows.append(run.summary())
            if not args.real:
                model = BodyModel(dims)
                dz.extend(float(np.mean([model.joints(p)[j][2] - truth[f]["joints"][j][2]
                                         for j in sk.LIMB_JOINTS]))
                          for f, p in run.params.items())
        pipeline.initialise = original
        s = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        worst = max(r["max"] for r in rows)
        z = f", dz {1e3 * np.mean(dz):+.1f} mm" if dz else ""
        print(f"{name} {args.set} {args.smd or ''} {args.colour}: mean {fmt(s['mean'])} "
              f"median {fmt(s['median'])} p95 {fmt(s['p95'])} max {fmt(worst, 0)} "
              f"lost {s['lost']:.1f}{z} "
              f"(per seed mean/max {[(round(r['mean'], 1), round(r['max'])) for r in rows]})",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
