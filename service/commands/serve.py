"""``hulltrack serve CONFIG``: the live service, cameras as the config says.

Starts every worker process of the config under the supervisor (docs/service.md) and runs
until SIGINT (exit 130) or SIGTERM (exit 0). A replay config (``mode = "replay"``) runs
like ``hulltrack replay`` and ends with the take. ``--record-take DIR`` (or
``[outputs].record_take``) also writes the grabbed frames as a take, for ``hulltrack replay``.
"""

from __future__ import annotations

import argparse
from typing import Any


def register(subparsers: Any) -> None:
    """Add the ``serve`` command."""
    p = subparsers.add_parser("serve", help="run the live service of a config",
                              description=(__doc__ or "").replace("``", ""),
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", metavar="CONFIG", help="the service config (TOML)")
    p.add_argument("--record-take", metavar="DIR", default=None,
                   help="also write the raw frames as a take in DIR (for hulltrack replay)")
    p.add_argument("--check", action="store_true",
                   help="validate the config, print the worker commands, start nothing")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Validate the config and run the supervisor."""
    import shlex
    import tempfile
    from dataclasses import replace
    from pathlib import Path

    from service.config import complete_config, dump_config, load_config
    from service.lifecycle import make_run_folder, remove_run_folder
    from service.supervisor import Supervisor, worker_commands

    config = load_config(args.config)
    path = Path(args.config)
    if args.record_take is not None:
        config = complete_config(replace(config, outputs=replace(
            config.outputs, record_take=Path(args.record_take).resolve())))
    if args.check:
        if args.record_take is not None:
            # The commands printed read this file, so it stays.
            path = Path(tempfile.mkdtemp(prefix="hulltrack-check-")) / "service.toml"
            dump_config(config, path)
        for child in worker_commands(config, path):
            print(shlex.join(child.argv))
        return 0
    # The run folder: the grabbers' progress, the config with the option; with this
    # process's pid file (a folder left by a supervisor killed with SIGKILL is removed here).
    folder = make_run_folder()
    try:
        if args.record_take is not None:
            # The workers read the config from a file: the config with the option, written
            # where nobody else writes (every path in it is absolute).
            path = folder / "service.toml"
            dump_config(config, path)
        return Supervisor(config, path, run_dir=folder).run()
    finally:
        remove_run_folder(folder)
