"""``hulltrack track TAKE --out DIR``: the whole pipeline in one process, no ZeroMQ.

Reads the take, segments every camera against its background, updates the
visual hull, colours its surface, initialises the subject from the
spread-arms pose and tracks it (paper sections 2-4). Writes
``DIR/poses.jsonl`` (one flushed line per frame, DESIGN section 3.3, with
per-stage milliseconds; frames before the initialisation and lost frames
carry ``"lost": true``) and, at the end, ``DIR/poses.bvh``.

With ``--passes 2`` the take is tracked twice. The first pass writes nothing;
where its shape refits were taken the second tracks every frame from the start
with what they learnt, else it repeats the first: the legs' split (once a knee
bent a radian; before that the pelvis sits centimetres low) and, on rigs of 6
or more cameras, the full refit's arms (the elbow along a straight arm and the
shoulder joint, which no spread-arms frame shows). Twice the time; what it
gains, and costs, is measured in docs/tracker.md ("Two passes", "Session 18").
"""

from __future__ import annotations

import argparse
from typing import Any

from service.commands.common import parse_frames
from service.config import JOINT_LIMITS, SMOOTHING_KERNELS


def register(subparsers: Any) -> None:
    """Add the ``track`` command."""
    parser = subparsers.add_parser("track", help="track a take in one process (no ZeroMQ)",
                                   description=(__doc__ or "").replace("``", ""),
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("take", metavar="TAKE", help="the take folder")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--optimizer", choices=("smd", "lm"), default="smd",
                        help="SMD with stochastic sampling (default) or Levenberg-Marquardt")
    parser.add_argument("--sampling", choices=("stochastic", "deterministic"),
                        default="stochastic", help="SMD's tracking-vertex sampling")
    parser.add_argument("--no-color", action="store_true", help="track on geometry only")
    parser.add_argument("--seed", type=int, default=0, help="seeds every random draw (0)")
    parser.add_argument("--frames", metavar="A:B", default=None,
                        help="track frames A..B-1 only")
    parser.add_argument("--resolution", type=int, default=128,
                        help="voxels along the volume's longest axis (128)")
    parser.add_argument("--smooth", type=int, default=5, metavar="W",
                        help="width of the output's moving average (odd; 1: off; default 5)")
    parser.add_argument("--smooth-kernel", choices=SMOOTHING_KERNELS, default="mean",
                        help="the average's weights: mean (equal, the paper's; default) or "
                             "binomial (1 4 6 4 1 at width 5: half the lag, more of a bad "
                             "frame let through)")
    parser.add_argument("--limits", choices=JOINT_LIMITS, default="anatomical",
                        help="joint limits: clinical ranges (default) or athletic (dance, sport)")
    parser.add_argument("--passes", type=int, choices=(1, 2), default=1,
                        help="2: track once to learn the body (the legs' split, the arms), "
                             "then again with it (1)")
    parser.add_argument("--rrd", metavar="FILE", default=None,
                        help="also record the hull, skeleton and cost to a Rerun .rrd file")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Track the take; returns the exit status."""
    import time
    from pathlib import Path

    import numpy as np

    from service.bvh import write_poses_bvh
    from service.errors import InputError
    from service.poses import PosesWriter
    from service.progress import Progress
    from service.take import Take
    from workers.tracker.init import NoSpreadPose
    from workers.tracker.limits import limits_preset
    from workers.tracker.pipeline import PipelineSettings, TakePipeline, learn_body
    from workers.tracker.tracker import TrackerSettings

    if args.smooth < 1 or args.smooth % 2 == 0:
        raise InputError("--smooth", f"{args.smooth} must be a positive odd number")
    take = Take.open(args.take)
    start, stop = parse_frames(args.frames, take.n_frames)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(out, f"cannot create the output folder: {exc.strerror}") from None
    settings = PipelineSettings(
        resolution=args.resolution, colour=not args.no_color, seed=args.seed,
        tracker=TrackerSettings(optimizer=args.optimizer, sampling=args.sampling,
                                smoothing_width=args.smooth, smoothing_kernel=args.smooth_kernel,
                                limits=limits_preset(args.limits)))
    body = None
    if args.passes == 2:
        try:
            with Progress(stop - start, "pass 1 (shape)") as first_progress:
                first = learn_body(take, settings, start, stop,
                                   on_frame=lambda _: first_progress.update())
        except NoSpreadPose as exc:
            raise InputError(take.path, str(exc)) from None
        body = first.learnt_body
        print("pass 1: " + refit_summary(first.frames.refit_outcomes, first.frames.refit_mode,
                                         first.frames.refit_frame, first.model)
              + ("" if body is not None else "; pass 2 repeats it"))
        del first  # its hull tables, before the second pass loads its own
    pipeline = TakePipeline(take, settings, body=body)
    logger = None
    if args.rrd:
        from service.rerun_adapter import RerunLogger

        logger = RerunLogger(f"rrd:{args.rrd}", recording_name=f"track {take.path.name}")
        logger.log_rig(take.rig)
        logger.log_volume(take.volume.min, take.volume.max)
    params_seq: list[np.ndarray] = []
    tracked = lost = 0
    track_ms: list[float] = []
    with PosesWriter(out / "poses.jsonl") as writer, Progress(stop - start, "track") as progress:
        try:
            for frame in pipeline.run(start, stop):
                r = frame.result
                record = frame.record(take.fps, published_ns=time.time_ns())
                writer.write(record)
                params_seq.append(r.params)
                lost += int(r.lost)
                tracked += int(not r.lost)
                if not r.lost and r.iterations:
                    track_ms.append(frame.ms["track"])
                progress.update()
                if logger is not None:
                    logger.set_frame(r.frame, frame.t_ns)
                    logger.log_voxels("world/hull", frame.voxels, frame.colours,
                                      pipeline.voxel_size, as_points=True)
                    if not r.lost:
                        logger.log_skeleton("world/pose", record["joints"])
                        logger.log_scalars({"cost_mm": r.cost * 1e3,
                                            "track_ms": frame.ms["track"]})
        except NoSpreadPose as exc:
            raise InputError(take.path, str(exc)) from None
        finally:
            if logger is not None:
                logger.close()
    model = pipeline.model
    if model is not None and params_seq:
        write_poses_bvh(out / "poses.bvh", np.array(params_seq), model.dims, take.fps)
    median = float(np.median(track_ms)) if track_ms else float("nan")
    print(f"tracked {tracked} frames, {lost} lost; tracking {median:.1f} ms per frame "
          f"(median); wrote {out / 'poses.jsonl'}"
          + (f" and {out / 'poses.bvh'}" if model is not None else ""))
    if body is None:
        print(refit_summary(pipeline.frames.refit_outcomes, pipeline.frames.refit_mode,
                            pipeline.frames.refit_frame, model))
    else:
        print(f"pass 2: tracked with the first pass's body ({_lengths(body.dims)}) from the "
              "start; the BVH uses these lengths")
    return 0


def refit_summary(outcomes: list[str], mode: str | None, frame: int | None,
                  model: Any) -> str:
    """One line on the shape refits of a ``track`` run (docs/initialisation.md, 3b and 3e)."""
    from workers.tracker.pipeline import REFIT_NAMES

    what = REFIT_NAMES.get(mode or "", "shape")
    if not outcomes:
        return f"{what} refit: not run" if mode is not None else "shape refit: off"
    line = f"{what} refit: {len(outcomes)} attempt(s), " + ", ".join(outcomes)
    if frame is not None and model is not None:
        line += (f"; taken up at frame {frame} ({_lengths(model.dims)}); the BVH uses "
                 "these lengths")
    return line


def _lengths(dims: Any) -> str:
    """The lengths a refit changes, for a summary line (metres)."""
    return (f"thigh {dims.thigh:.3f}, shank {dims.shank:.3f}, spine {dims.spine:.3f}, "
            f"upper arm {dims.upper_arm:.3f} m")
