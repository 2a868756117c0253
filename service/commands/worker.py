"""``hulltrack worker ROLE --config CONFIG [--camera NAME] [--index I]``: one process.

What the supervisor (and a systemd-run unit) starts. Roles: grabber, segmentation,
reconstruction, tracker, output; each module's docstring (``workers/<role>/process.py``)
lists what it subscribes to and what it publishes. Stops cleanly on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
from typing import Any

ROLES = ("grabber", "segmentation", "reconstruction", "tracker", "output")


def register(subparsers: Any) -> None:
    """Add the ``worker`` command."""
    p = subparsers.add_parser("worker", help="run one process of the service",
                              description=(__doc__ or "").replace("``", ""),
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("role", choices=ROLES, help="which process")
    p.add_argument("--config", required=True, metavar="CONFIG", help="the service config")
    p.add_argument("--camera", action="append", metavar="NAME",
                   help="grabber: a camera to grab (repeat; default: all of the default "
                        "frames endpoint)")
    p.add_argument("--index", type=int, default=0, help="segmentation: the worker's number")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Load the config and run the role's main loop; returns the exit status."""
    import importlib
    import os
    import sys

    # One thread of linear algebra per process: the processes are the parallelism, and
    # six processes each with a BLAS thread pool oversubscribe a 2-core machine (a small
    # matrix product took 89 ms instead of 3 ms under load). Set before numpy loads;
    # an explicit setting in the environment wins.
    if "numpy" not in sys.modules:
        for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(name, "1")

    from service.config import load_config

    config = load_config(args.config)
    module = importlib.import_module(f"workers.{args.role}.process")
    return int(module.main(config, args))
