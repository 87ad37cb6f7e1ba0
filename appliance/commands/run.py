"""``palletd run``: the appliance — one process, one loop, configured by a file.

source → estimate → track → snapshot. The loop publishes each frame's
snapshot into a :class:`~appliance.snapshot.SnapshotBox`; fieldbus servers
read the latest one on their own threads and never slow the loop.
"""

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
    from appliance.config import ConfigError, default_settings, load_config, resolve_pallet_type
    from appliance.loop import PerceptionLoop
    from appliance.pipeline import Pipeline
    from appliance.snapshot import SnapshotBox
    from drivers.base import Frame, SourceError
    from drivers.factory import source_from_settings

    try:
        settings = load_config(args.config) if args.config else default_settings()
    except ConfigError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    pipeline = Pipeline(settings, resolve_pallet_type(settings.pallet))
    box = SnapshotBox()
    try:
        source = source_from_settings(settings.source)
        source.open()
    except SourceError as exc:
        print(f"palletd: cannot open source: {exc}", file=sys.stderr)
        return 3

    def process(frame: Frame) -> dict[str, Any]:
        pipeline.fps = loop.stats.fps()
        result = pipeline.process(frame)
        box.publish(result.snapshot)
        m, s = result.measurement, result.snapshot
        return {"found": m.found, "accepted": m.accepted, "tracked": s.tracked_valid, "reason": m.reason,
                "latency_ms": round(m.latency_ms, 1)}

    def stalled(idle_s: float) -> None:
        box.publish(box.latest().invalidated(f"no frame for {idle_s * 1000:.0f} ms", camera_ok=False))

    loop = PerceptionLoop(source, process=process, status=lambda line: print(line, flush=True),
                          status_interval_s=settings.service.status_interval_s, on_stall=stalled,
                          stall_after_s=settings.source.frame_timeout_ms / 1000.0)
    signal.signal(signal.SIGTERM, lambda *_: loop.stop())
    signal.signal(signal.SIGINT, lambda *_: loop.stop())
    log.info("running on %s (%s)", source.name, args.config or "built-in defaults")
    try:
        reason = loop.run(max_frames=args.frames)
    finally:
        box.publish(box.latest().invalidated("stopped"))
        source.close()
    print(loop.status_line(), flush=True)
    log.info("stopped: %s", reason or "by request")
    return 0
