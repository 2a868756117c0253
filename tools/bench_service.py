"""Benchmark of the whole multi-process service: ``python tools/bench_service.py``.

Synthesises takes (640x480, 300 frames of the ``arm_raise`` motion, one per camera count;
reused from ``--work`` on later runs) and replays them through the service, by default
``--pace fast`` with 4 and with 8 cameras and ``--pace realtime`` (30 fps) with 4. Prints
per run: frames, lost, dropped and untracked-during-initialisation frames, the sustained
throughput after the initialisation (frames/s), latency from capture ``t_ns`` to
``published_ns`` (p50/p95/max; under ``fast`` it includes the queueing that back-pressure
implies, under ``realtime`` it is the live latency), where that latency accumulates
(capture to each stamp: leaving the grabber, leaving the segmentation, the set released in
the reconstructor, the hull leaving it, arriving at the tracker, the pose leaving it), the
mean and median milliseconds per stage and each process's CPU share over the run. Nothing
is asserted: these are figures for docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any


def synthesise(out: Path, cameras: int, size: str, frames: int) -> Path:
    """Write the benchmark take (or reuse an identical one in ``out``)."""
    done = out / "take.toml"
    if done.is_file():
        meta = tomllib.loads(done.read_text(encoding="utf-8"))
        if meta.get("frames") == frames and (out / "video").is_dir() and len(
                list((out / "video").iterdir())) == cameras:
            return out
    out.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, "-m", "service.cli", "synth", str(out), "--motion",
                    "arm_raise", "--frames", str(frames), "--cameras", str(cameras), "--size",
                    size, "--seed", "1", "--force"], check=True, capture_output=True)
    return out


def replay(take: Path, out: Path, pace: str, a: argparse.Namespace) -> tuple[
        dict[str, Any], dict[str, Any], float]:
    """Run the service once; (stats.json figures, the supervisor's worker stats, seconds)."""
    from service.commands.replay import run_replay

    args = argparse.Namespace(take=str(take), out=str(out), pace=pace, rrd=None, rerun=None,
                              workers=a.workers, resolution=128, no_color=False, seed=0,
                              publish=None, tcp=a.tcp, quiet=True, smoothing=a.smoothing)
    t0 = time.perf_counter()
    status, stats, supervisor = run_replay(args)
    seconds = time.perf_counter() - t0
    if status != 0:
        raise SystemExit(f"bench_service: the service stopped with status {status}")
    return stats, supervisor.summary(), seconds


def figures(pace: str, cameras: int, stats: dict[str, Any], workers: dict[str, Any],
            seconds: float) -> dict[str, Any]:
    """One run's figures as a flat record."""
    cpu = {name: float(w.get("cpu_s", 0.0)) for name, w in workers.items()}
    total = sum(cpu.values())
    drops = sum(int(w.get("dropped", 0) or 0) + int(w.get("send_dropped", 0) or 0)
                for w in workers.values())
    tracker = workers.get("tracker", {})
    drops_by = {name: {k: int(w.get(k, 0) or 0) for k in ("dropped", "send_dropped", "stale",
                                                           "incomplete", "set_dropped")
                       if w.get(k)} for name, w in workers.items()}
    return {"pace": pace, "cameras": cameras, "frames": stats["frames"], "lost": stats["lost"],
            "dropped": stats["dropped"], "untracked_init": stats.get("untracked_init", 0),
            "camera_frame_drops": drops, "drops_by_worker": drops_by, "wall_s": seconds,
            "init_s": float(tracker.get("init_s", 0.0) or 0.0),
            "track_cpu_ms": float(tracker.get("track_cpu_ms", 0.0) or 0.0),
            "steady_frames": stats["steady_frames"], "sustained_fps": stats["sustained_fps"],
            "latency_ms": stats["latency_ms"], "steady_latency_ms": stats["steady_latency_ms"],
            "stage_latency_p50_ms": {k: v["p50"] for k, v in
                                     stats.get("steady_stage_latency_ms", {}).items()},
            "stage_ms": stats["stage_ms"], "stage_ms_p50": stats.get("stage_ms_p50", {}),
            "cpu_s": cpu, "cpu_share": {n: c / total for n, c in cpu.items()} if total else {},
            "load": os.getloadavg()[0]}


def report(r: dict[str, Any]) -> None:
    """Print one run's figures."""
    lat, steady = r["latency_ms"], r["steady_latency_ms"]
    print(f"--pace {r['pace']}, {r['cameras']} cameras: {r['frames']} frames, {r['lost']} lost, "
          f"{r['dropped']} dropped, {r['untracked_init']} untracked during the initialisation "
          f"({r['init_s']:.1f} s; {r['camera_frame_drops']} camera-frame drops in all "
          f"stages); wall {r['wall_s']:.1f} s, load {r['load']:.1f}")
    print(f"  after the initialisation ({r['steady_frames']} frames): "
          f"{r['sustained_fps']:.1f} frames/s, latency p50 {steady['p50']:.1f} ms, "
          f"p95 {steady['p95']:.1f} ms, max {steady['max']:.0f} ms")
    print(f"  whole run (tracked frames): latency p50 {lat['p50']:.0f} ms, "
          f"p95 {lat['p95']:.0f} ms")
    stages = r["stage_latency_p50_ms"]
    if stages:
        print("  capture -> stamp, p50 ms: " + ", ".join(
            f"{k} {v:.1f}" for k, v in stages.items()) + f", published {steady['p50']:.1f}")
    print("  stage ms mean (median): " + ", ".join(
        f"{k} {v:.1f} ({r['stage_ms_p50'].get(k, float('nan')):.1f})"
        for k, v in r["stage_ms"].items())
        + f"; tracking CPU per frame (median) {r.get('track_cpu_ms', 0.0):.1f} ms")
    print("  drops: " + "; ".join(f"{n} " + ", ".join(f"{k} {v}" for k, v in d.items())
                                  for n, d in r["drops_by_worker"].items() if d))
    if r["cpu_s"]:
        print("  CPU seconds (share): " + ", ".join(
            f"{n} {c:.1f} ({100 * r['cpu_share'][n]:.0f}%)" for n, c in r["cpu_s"].items()))


def _runs(text: str) -> list[tuple[str, int]]:
    out = []
    for item in text.split(","):
        pace, _, cams = item.strip().partition(":")
        if pace not in ("fast", "realtime") or not cams.isdigit() or not 1 <= int(cams) <= 16:
            raise argparse.ArgumentTypeError(f"{item!r}: expected fast:N or realtime:N, N 1..16")
        out.append((pace, int(cams)))
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark."""
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--runs", type=_runs, default=_runs("fast:4,fast:8,realtime:4"),
                   metavar="PACE:N,...", help="runs (fast:4,fast:8,realtime:4)")
    p.add_argument("--size", default="640x480")
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--workers", type=int, default=1, help="segmentation workers (1)")
    p.add_argument("--smoothing", type=int, default=None,
                   help="output moving-average width (default: the service's, 5 fast, "
                        "1 realtime)")
    p.add_argument("--tcp", type=int, default=None, metavar="PORT",
                   help="TCP on 127.0.0.1 from PORT instead of IPC sockets")
    p.add_argument("--repeat", type=int, default=1, help="runs of each (1)")
    p.add_argument("--take", type=Path, default=None,
                   help="use this take for every run instead of synthetic ones")
    p.add_argument("--work", type=Path, default=None,
                   help="where the synthetic takes are kept (~/.cache/hulltrack/bench-service)")
    p.add_argument("--json", action="store_true", help="one JSON object per run")
    a = p.parse_args(argv)
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    work = a.work or Path.home() / ".cache" / "hulltrack" / "bench-service"
    with tempfile.TemporaryDirectory(prefix="bench-service-") as tmp:
        for i, (pace, cameras) in enumerate(a.runs * a.repeat):
            take = a.take or synthesise(work / f"arm_raise_{cameras}cam_{a.size}_{a.frames}",
                                        cameras, a.size, a.frames)
            if a.take is not None:
                cameras = len(list((take / "video").iterdir()))
            stats, workers, seconds = replay(take, Path(tmp) / f"{i}-{pace}", pace, a)
            r = figures(pace, cameras, stats, workers, seconds)
            r.update(workers_n=a.workers, smoothing=a.smoothing, tcp=a.tcp is not None)
            if a.json:
                print(json.dumps(r), flush=True)
            else:
                report(r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
