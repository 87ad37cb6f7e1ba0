"""``palletd replay``: run the estimator over a recording, one JSON object per frame on stdout.

stdout carries nothing but the JSON lines (so it can be piped into ``jq`` or
``palletd evaluate --replay``); logs and the summary go to stderr.
A recording is a folder (camera.json + depth/) or a RealSense ``.bag``/``.db3``;
every frame goes through :class:`appliance.pipeline.Pipeline`, as in ``palletd run``
(:func:`appliance.replay.replay_lines`); this module only parses and prints.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TextIO

from appliance.commands.common import add_common, settings_and_pallet
from appliance.settings import MODES


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser("replay", help="run the estimator over a recording, JSON lines on stdout",
                              description="Estimate the pallet pose in every frame of a recording.")
    add_common(p)
    p.add_argument("--output", help="write the JSON lines to this file instead of stdout")
    p.add_argument("--mode", choices=MODES, default="pick",
                   help="pick (the pallet, default), rack (the rack beam) or volume (the drop volume); issue 20")
    return p


def run(args: argparse.Namespace) -> int:
    from appliance.config import ConfigError
    from appliance.replay import replay_lines
    from drivers.base import SourceError
    out: TextIO = open(args.output, "w") if args.output else sys.stdout  # noqa: SIM115
    n = found = accepted = tracked = 0
    try:
        settings, pallet = settings_and_pallet(args)
        for _, obj in replay_lines(args.recording, settings, pallet, args.limit, odometry=not args.no_odometry,
                                   mode=args.mode):
            out.write(json.dumps(obj) + "\n")
            n += 1
            if args.mode == "pick":
                found += bool(obj["found"])
                accepted += bool(obj["accepted"])
                tracked += obj["tracked"] is not None
            else:
                found += bool(obj["beam_found"])
                accepted += bool(obj["volume"] and obj["volume"]["state"] == "free")
    except (ConfigError, KeyError, ValueError) as exc:
        print(f"palletd replay: {exc}", file=sys.stderr)
        return 2
    except SourceError as exc:
        print(f"palletd replay: {exc}", file=sys.stderr)
        return 1
    finally:
        if out is not sys.stdout:
            out.close()
    if args.mode == "pick":
        print(f"palletd replay: {n} frames, found {found}, accepted {accepted}, tracked {tracked}", file=sys.stderr)
    else:
        print(f"palletd replay --mode {args.mode}: {n} frames, beam found {found}"
              + (f", volume free {accepted}" if args.mode == "volume" else ""), file=sys.stderr)
    return 0
