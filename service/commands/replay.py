"""``hulltrack replay TAKE --out DIR [--pace fast|realtime]``: the whole service on a take.

The multi-process service (grabbers read the take's files; see docs/service.md) writes
``DIR/poses.jsonl`` (a flushed line per frame), ``DIR/poses.bvh``, ``DIR/stats.json``
(throughput, latency p50/p95, drops), with ``--rrd FILE`` a Rerun recording and, with
``--record-take DIR``, the frames as a new take (MJPG videos).
``fast`` loses no frame (back-pressure slows the grabbers down); ``realtime`` paces the
grabbers at the take's fps, like live cameras, and drops (and counts) what the pipeline
cannot keep up with. The workers talk over IPC sockets in a private folder unless
``--tcp PORT`` asks for TCP on 127.0.0.1 from that port up.
"""

from __future__ import annotations

import argparse
from typing import Any


def register(subparsers: Any) -> None:
    """Add the ``replay`` command."""
    p = subparsers.add_parser("replay", help="run the whole multi-process service on a take",
                              description=(__doc__ or "").replace("``", ""),
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("take", metavar="TAKE", help="the take folder")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--pace", choices=("fast", "realtime"), default="fast",
                   help="fast: back-pressure, nothing lost (default); realtime: the take's fps")
    p.add_argument("--rrd", metavar="FILE", default=None, help="also write a Rerun recording")
    p.add_argument("--rerun", metavar="SINK", default=None,
                   help="a Rerun sink spec instead (connect[=ADDR], serve[=PORT], spawn)")
    p.add_argument("--workers", type=int, default=1, help="segmentation workers (1)")
    p.add_argument("--resolution", type=int, default=128,
                   help="voxels along the volume's longest axis (128)")
    p.add_argument("--no-color", action="store_true", help="track on geometry only")
    p.add_argument("--smoothing", type=int, metavar="W", default=None,
                   help="width of the output moving average, odd (default: 5 with --pace "
                        "fast, as track; 1, off, with --pace realtime, as live: a width W "
                        "holds every pose (W-1)/2 frames)")
    p.add_argument("--seed", type=int, default=0, help="seeds every random draw (0)")
    p.add_argument("--publish", metavar="ENDPOINT", default=None,
                   help="also publish the pose stream on this endpoint (tcp://127.0.0.1:PORT)")
    p.add_argument("--tcp", type=int, metavar="PORT", default=None,
                   help="TCP on 127.0.0.1 ports PORT..PORT+5 instead of IPC")
    p.add_argument("--record-take", metavar="DIR", default=None,
                   help="also write the frames the grabbers read as a take in DIR")
    p.add_argument("--quiet", action="store_true", help="no summary")
    p.set_defaults(func=run)


def run_replay(args: argparse.Namespace) -> tuple[int, dict[str, Any], Any]:
    """Run the service on the take; (exit status, stats.json figures, supervisor)."""
    import json
    from dataclasses import replace
    from pathlib import Path

    from service.config import (
        Endpoints,
        TrackerConfig,
        dump_config,
        ipc_endpoints,
        replay_config,
    )
    from service.errors import InputError
    from service.lifecycle import make_run_folder, remove_run_folder
    from service.supervisor import Supervisor

    if args.workers < 1:
        raise InputError("--workers", f"{args.workers}: need at least one")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(out, f"cannot create the output folder: {exc.strerror}") from None
    # The private run folder: IPC sockets and the grabbers' progress, with this process's
    # pid file (a folder left by a supervisor killed with SIGKILL is removed here).
    sockets = make_run_folder()
    try:
        if args.tcp is not None:
            p = int(args.tcp)
            endpoints = Endpoints(*(f"tcp://127.0.0.1:{p + i}" for i in range(6)))
        else:
            endpoints = ipc_endpoints(sockets)
        if args.publish:
            endpoints = replace(endpoints, publish=args.publish)
        sink = f"rrd:{Path(args.rrd).resolve()}" if args.rrd else (args.rerun or "off")
        config = replay_config(args.take, out, args.pace, endpoints=endpoints,
                               rerun_sink=sink, segmentation_workers=args.workers,
                               tracker=_tracker_config(args, TrackerConfig),
                               resolution=args.resolution, publish=bool(args.publish),
                               record_take=getattr(args, "record_take", None))
        path = out / "service.toml"
        dump_config(config, path)
        (out / "stats.json").unlink(missing_ok=True)
        supervisor = Supervisor(config, path, run_dir=sockets)
        status = supervisor.run()
        stats_file = out / "stats.json"
        stats = json.loads(stats_file.read_text()) if stats_file.is_file() else {}
        return status, stats, supervisor
    finally:
        remove_run_folder(sockets)


def _tracker_config(args: argparse.Namespace, kind: Any) -> Any:
    """``[tracker]`` from the options (``--smoothing`` sets the width of either mode)."""
    from service.errors import InputError

    width = getattr(args, "smoothing", None)
    if width is None:
        return kind(colour=not args.no_color, seed=args.seed)
    if width < 1 or width % 2 == 0:
        raise InputError("--smoothing", f"{width}: must be a positive odd number")
    return kind(colour=not args.no_color, seed=args.seed, smoothing=width,
                live_smoothing=width)


def drops_of(supervisor: Any) -> int:
    """Frames dropped anywhere (grabbers, queues, incomplete sets), from the last stats."""
    total = 0
    for s in supervisor.summary().values():
        total += int(s.get("dropped", 0) or 0) + int(s.get("send_dropped", 0) or 0)
    return total


def run(args: argparse.Namespace) -> int:
    """Replay the take; prints the figures; returns the exit status."""
    from pathlib import Path

    status, stats, supervisor = run_replay(args)
    if not args.quiet and stats:
        out = Path(args.out)
        if stats.get("steady_frames", 0) >= 3:
            lat, fps = stats["steady_latency_ms"], stats["sustained_fps"]
            when = "after the initialisation"
        else:  # a take too short to be past the initialisation
            lat, fps, when = stats["latency_ms"], stats["fps"], "whole run"
        print(f"replay ({args.pace}): {stats.get('frames', 0)} frames, "
              f"{stats.get('lost', 0)} lost, {stats.get('dropped', 0)} dropped "
              f"({drops_of(supervisor)} camera-frames); {when}: {fps:.1f} frames/s, "
              f"latency p50 {lat['p50']:.0f} ms p95 {lat['p95']:.0f} ms; wrote "
              f"{out / 'poses.jsonl'}"
              + (f" and {out / 'poses.bvh'}" if (out / "poses.bvh").is_file() else ""))
    return status
