"""``hulltrack bench NAME ...``: benchmarks that print figures (``--json``: JSON lines).

Each benchmark is a sub-subcommand registered by a ``_register_<name>`` function in
BENCHMARKS; to add one, write such a function (argparse only, so
``hulltrack --help`` stays fast) whose ``run`` imports the measuring code lazily.

``hulltrack bench reconstruction``: the paper's Table 1 on synthetic takes -- per
number of views, the median milliseconds of the incremental hull update (with the
surface), of the depth-buffered texturing and of both, the surface-voxel count,
the from-scratch update, a naive baseline that projects every voxel into every
view with numpy, the look-up-table build time and memory -- and the hull's
quality against the synthetic ground truth. Takes are written with ``hulltrack
synth`` into a work folder and reused on later runs.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of "
                                         "integers") from None
    if not values:
        raise argparse.ArgumentTypeError("empty list")
    return values


def _register_reconstruction(sub: Any) -> None:
    p = sub.add_parser("reconstruction", help="the paper's Table 1 and the hull's quality",
                       description="Time the incremental hull, texturing, the from-scratch "
                       "and naive baselines and the look-up-table build per number of views "
                       "on synthetic takes (one thread), and measure the hull against the "
                       "true body.")
    p.add_argument("--views", type=_int_list, default=[4, 6, 8], metavar="N,N",
                   help="camera counts timed (4,6,8)")
    p.add_argument("--grid", type=int, default=128, help="voxels per axis (128)")
    p.add_argument("--frames", type=int, default=30, help="frames timed per view count (30)")
    p.add_argument("--skip", type=int, default=30,
                   help="frames skipped first: the synthetic motions hold still for 1 s (30)")
    p.add_argument("--footprint", default="square", help="hull footprint (square)")
    p.add_argument("--texture-footprint", default="scaled", help="texturing footprint (scaled)")
    p.add_argument("--strategy", choices=("auto", "dilate", "counts"), default="auto",
                   help="hull update strategy (auto: dilate for fixed footprints)")
    p.add_argument("--no-cube", action="store_true",
                   help="grid over the take's volume instead of an N^3 cube around it")
    p.add_argument("--naive-frames", type=int, default=2,
                   help="frames of the naive baseline (slow; 0 skips it)")
    p.add_argument("--scratch-frames", type=int, default=5,
                   help="frames of the from-scratch baseline")
    p.add_argument("--quality-views", type=_int_list, default=[4, 8, 16], metavar="N,N",
                   help="camera counts of the hull-quality measurement (4,8,16)")
    p.add_argument("--no-quality", action="store_true", help="skip the hull-quality figures")
    p.add_argument("--quality-k", type=_int_list, default=[0], metavar="K,K",
                   help="hull quality with all but K cameras agreeing (0)")
    p.add_argument("--no-segmentation", action="store_true",
                   help="hull quality with the true masks only (not also segmented ones)")
    p.add_argument("--motion", default="turn", help="synthetic motion (turn)")
    p.add_argument("--seed", type=int, default=0, help="synthetic take seed (0)")
    p.add_argument("--work", metavar="DIR", default=None,
                   help="where synthetic takes are written and reused "
                        "(default ~/.cache/hulltrack/bench)")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.set_defaults(func=run_reconstruction)


#: Benchmark name -> the function that registers its sub-subcommand.
def _register_service(sub: Any) -> None:
    # No options of its own ("+" prefix, no -h): every argument, --help included, goes to
    # the script (REMAINDER alone does not take a first argument that looks like an option).
    p = sub.add_parser("service", help="the multi-process service: replay fast (4 and 8 "
                       "cameras) and realtime (runs tools/bench_service.py; see its --help)",
                       prefix_chars="+", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER, help="arguments of tools/bench_service.py")
    p.set_defaults(func=run_service)


def run_service(args: argparse.Namespace) -> int:
    """Run ``tools/bench_service.py`` of the source checkout with the remaining arguments."""
    import runpy
    import sys
    from pathlib import Path

    from service.errors import InputError

    script = Path(__file__).resolve().parents[2] / "tools" / "bench_service.py"
    if not script.is_file():
        raise InputError(script, "missing: `bench service` needs a source checkout of hulltrack")
    sys.argv = [str(script), *args.rest]
    runpy.run_path(str(script), run_name="__main__")
    return 0


BENCHMARKS: dict[str, Callable[[Any], None]] = {
    "reconstruction": _register_reconstruction,
    "service": _register_service,
}


def register(subparsers: Any) -> None:
    """Add the ``bench`` command and its benchmarks."""
    p = subparsers.add_parser("bench", help="benchmarks that print figures",
                              description=(__doc__ or "").replace("``", ""),
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="benchmark", metavar="NAME")
    sub.required = True
    for add in BENCHMARKS.values():
        add(sub)


def _one_thread() -> None:
    """One core: numba and OpenCV single-threaded (numba reads its variable on import)."""
    import os

    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)


def synthetic_take(work: Any, views: int, frames: int, motion: str, seed: int) -> Any:
    """A synthetic take with true masks and bodies in ``work`` (written by ``hulltrack
    synth`` unless an identical one is there already)."""
    import contextlib
    import sys
    import tomllib
    from pathlib import Path

    from service import cli
    from service.errors import InputError

    path = Path(work) / f"{motion}_{views}v_{frames}f_s{seed}"
    done = path / "take.toml"
    if done.is_file() and (path / "truth" / "body" / f"{frames - 1:06d}.npz").is_file():
        meta = tomllib.loads(done.read_text(encoding="utf-8"))
        if meta.get("frames") == frames and meta.get("motion") == motion:
            return path
    path.mkdir(parents=True, exist_ok=True)
    with contextlib.redirect_stdout(sys.stderr):  # keep stdout for the figures (--json)
        status = cli.main(["synth", str(path), "--cameras", str(views), "--frames",
                           str(frames), "--motion", motion, "--seed", str(seed),
                           "--truth-masks", "--truth-surface", "--force"])
    if status != 0:
        raise InputError(path, f"hulltrack synth failed (status {status})")
    return path


def run_reconstruction(args: argparse.Namespace) -> int:
    """Run the reconstruction benchmark; returns the exit status."""
    _one_thread()
    import json
    import sys
    from pathlib import Path

    from service.errors import InputError
    from workers.reconstruction.benchmark import (
        TimingSettings,
        hull_quality,
        table_lines,
        time_reconstruction,
    )
    from workers.reconstruction.lut import Footprint

    for name, values in (("--views", args.views), ("--quality-views", args.quality_views)):
        bad = [v for v in values if not 1 <= v <= 16]
        if bad:
            raise InputError(name, f"{bad}: camera counts must be 1..16 (the synthetic ring)")
    if not 2 <= args.grid <= 512:
        raise InputError("--grid", f"{args.grid}: need 2..512 voxels per axis")
    if args.frames < 2:
        raise InputError("--frames", f"{args.frames}: need at least 2 (the first is not timed)")
    for name, spec in (("--footprint", args.footprint),
                       ("--texture-footprint", args.texture_footprint)):
        try:
            Footprint.parse(spec)
        except ValueError as exc:
            raise InputError(name, str(exc)) from None
    work = Path(args.work) if args.work else Path.home() / ".cache" / "hulltrack" / "bench"
    try:
        work.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(work, f"cannot create the work folder: {exc.strerror}") from None

    if args.skip < 0:
        raise InputError("--skip", f"{args.skip}: must be >= 0")
    settings = TimingSettings(grid=args.grid, cubic=not args.no_cube, frames=args.frames,
                              skip=args.skip,
                              footprint=args.footprint,
                              texture_footprint=args.texture_footprint,
                              strategy=args.strategy, scratch_frames=args.scratch_frames,
                              naive_frames=max(0, args.naive_frames))
    records = []

    def emit(record: dict[str, Any]) -> None:
        records.append(record)
        if args.json:
            print(json.dumps(record), flush=True)
        else:
            print(f"  done: {record['bench']} {record['views']} views", file=sys.stderr,
                  flush=True)

    n_frames = args.skip + args.frames
    for views in args.views:
        take = synthetic_take(work, views, n_frames, args.motion, args.seed)
        emit(time_reconstruction(take, settings))
    if not args.no_quality:
        kinds = ["truth"] if args.no_segmentation else ["truth", "segment"]
        for views in args.quality_views:
            take = synthetic_take(work, views, n_frames, args.motion, args.seed)
            for kind in kinds:
                for k in args.quality_k:
                    if 0 <= k < views:
                        emit(hull_quality(take, args.grid, args.footprint, masks=kind,
                                          seed=args.seed, k=k))
    if not args.json:
        for line in table_lines(records):
            print(line)
    return 0
