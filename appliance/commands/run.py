"""``palletd run``: the appliance — one process, one loop, configured by a file."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from typing import Any

log = logging.getLogger("palletd.run")


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("run", help="run the appliance (source → estimate → track → publish)")
    p.add_argument("--config", help="TOML settings file (default: built-in, simulated D415)")
    p.add_argument("--frames", type=int, default=None, help="stop after N frames (commissioning, tests)")
    return p


def run(args: argparse.Namespace) -> int:
    from appliance.config import ConfigError, default_settings, load_config
    from appliance.loop import PerceptionLoop
    from drivers.base import SourceError
    from drivers.factory import source_from_settings

    try:
        settings = load_config(args.config) if args.config else default_settings()
    except ConfigError as exc:
        print(f"palletd: configuration refused:\n{exc}", file=sys.stderr)
        return 2
    try:
        source = source_from_settings(settings.source)
        source.open()
    except SourceError as exc:
        print(f"palletd: cannot open source: {exc}", file=sys.stderr)
        return 3
    loop = PerceptionLoop(source, status=lambda line: print(line, flush=True),
                          status_interval_s=settings.service.status_interval_s)
    signal.signal(signal.SIGTERM, lambda *_: loop.stop())
    signal.signal(signal.SIGINT, lambda *_: loop.stop())
    log.info("running on %s (%s)", source.name, args.config or "built-in defaults")
    try:
        reason = loop.run(max_frames=args.frames)
    finally:
        source.close()
    print(loop.status_line(), flush=True)
    log.info("stopped: %s", reason or "by signal")
    return 0
