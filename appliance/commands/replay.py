"""``palletd replay``: run the estimator over a recording, one JSON object per frame on stdout.

stdout carries nothing but the JSON lines (so it can be piped into ``jq`` or
``palletd evaluate --replay``); logs and the summary go to stderr.
A recording is a folder (camera.json + depth/) or a RealSense ``.bag``/``.db3``;
every frame goes through :class:`appliance.pipeline.Pipeline`, as in ``palletd run``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Iterator
from typing import Any, TextIO

from appliance.pallet_types import PalletType
from appliance.settings import Settings

log = logging.getLogger("palletd.replay")


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser("replay", help="run the estimator over a recording, JSON lines on stdout",
                              description="Estimate the pallet pose in every frame of a recording.")
    add_common(p)
    p.add_argument("--output", help="write the JSON lines to this file instead of stdout")
    return p


def add_common(p: argparse.ArgumentParser) -> None:
    """Arguments shared by replay, evaluate and inspect."""
    p.add_argument("recording", help="recording folder, .bag or .db3")
    p.add_argument("--config", help="palletd TOML config (estimator, target, mount, pallet sections)")
    p.add_argument("--pallet-type", help="pallet type name (built-in or a [pallet.custom] entry of the config)")
    p.add_argument("--limit", type=int, default=None, help="stop after this many frames")
    p.add_argument("--no-odometry", action="store_true",
                   help="ignore the vehicle odometry a recording holds (as on a vehicle that reports none)")


def load_settings(args: argparse.Namespace) -> tuple[Settings, bool]:
    """Settings from --config (or the defaults) and whether a config was given."""
    if not getattr(args, "config", None):
        return Settings(), False
    from appliance.config import load_config
    return load_config(args.config), True


def pallet_type(settings: Settings, name: str | None) -> PalletType:
    """The pallet type that --pallet-type (or the config) names."""
    from dataclasses import replace

    from appliance.config import resolve_pallet_type
    pallet = settings.pallet if not name else replace(settings.pallet, type=name)
    return resolve_pallet_type(pallet)


def open_source(path: str) -> Any:
    """A DepthSource for a recording: a folder, a .bag/.db3 file (or any spec drivers.factory accepts)."""
    from drivers.factory import source_from_spec
    return source_from_spec(path)

def error_line(item: Any) -> dict[str, Any]:
    """The JSON line of a frame the source could not deliver: nothing found, nothing tracked, flags invalid."""
    return {"frame": item.frame_number, "timestamp_ms": None, "found": False, "accepted": False, "pallet": None,
            "quality": None, "pallets_seen": 0, "candidates": [], "reason": "frame_error", "latency_ms": 0.0,
            "error": item.message, "tracked": None, "vehicle": None,
            "flags": {"pallet_found": False, "pose_valid": False, "tracked_valid": False, "alpha_valid": False,
                      "beta_valid": False}}


def build_pipeline(args: argparse.Namespace) -> Any:
    """The appliance's own chain (estimate → track → flags), configured from the command line."""
    from dataclasses import replace

    from appliance.pipeline import Pipeline
    settings, _ = load_settings(args)
    if args.pallet_type:
        settings = replace(settings, pallet=replace(settings.pallet, type=args.pallet_type))
    return Pipeline(settings, pallet_type(settings, None))


def replay_lines(args: argparse.Namespace) -> Iterator[tuple[Any, dict[str, Any]]]:
    """(frame or FrameError, its JSON object) for each frame of ``args.recording``, through the pipeline.

    Raises ConfigError/KeyError/ValueError for a bad configuration and
    SourceError for a recording that cannot be read.
    """
    from dataclasses import replace

    from drivers.base import FrameError
    pipeline = build_pipeline(args)
    with open_source(args.recording) as src:
        for n, item in enumerate(src):
            if args.limit is not None and n >= args.limit:
                break
            if isinstance(item, FrameError):
                log.warning("frame %d: %s", item.frame_number, item.message)
                yield item, error_line(item)
            else:
                if getattr(args, "no_odometry", False):
                    item = replace(item, odometry=None)
                yield item, pipeline.process(item).record()


def run(args: argparse.Namespace) -> int:
    from appliance.config import ConfigError
    from drivers.base import SourceError
    out: TextIO = open(args.output, "w") if args.output else sys.stdout  # noqa: SIM115
    n = found = accepted = tracked = 0
    try:
        for _, obj in replay_lines(args):
            out.write(json.dumps(obj) + "\n")
            n += 1
            found += bool(obj["found"])
            accepted += bool(obj["accepted"])
            tracked += obj.get("tracked") is not None
    except (ConfigError, KeyError, ValueError) as exc:
        print(f"palletd replay: {exc}", file=sys.stderr)
        return 2
    except SourceError as exc:
        print(f"palletd replay: {exc}", file=sys.stderr)
        return 1
    finally:
        if out is not sys.stdout:
            out.close()
    print(f"palletd replay: {n} frames, found {found}, accepted {accepted}, tracked {tracked}", file=sys.stderr)
    return 0
