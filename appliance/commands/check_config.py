"""``palletd check-config FILE [--print]``: check a config file without starting anything.

Prints exactly the lines start-up would refuse the file with, so a config can
be checked on a laptop before it is copied to the vehicle. The verdict goes to
stderr and ``--print``'s effective settings to stdout, so
``palletd check-config f.toml --print > effective.toml`` keeps a clean file.
"""

from __future__ import annotations

import argparse
import sys

from appliance.config import ConfigError, dump_toml, load_config, running_settings

EXIT_OK = 0
EXIT_BAD_CONFIG = 2


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser("check-config", help="check a config file and exit",
                              description="Check a palletd TOML config file; exit 2 listing every problem.")
    p.add_argument("file", metavar="FILE", help="TOML config file")
    p.add_argument("--print", dest="print_settings", action="store_true",
                   help="print the effective settings (file merged over defaults, the slice depth as the estimator "
                        "deepens it for the configured types) as TOML on stdout")
    return p


def run(args: argparse.Namespace) -> int:
    try:
        settings = load_config(args.file)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return EXIT_BAD_CONFIG
    if args.print_settings:
        sys.stdout.write(dump_toml(running_settings(settings)))
        sys.stdout.flush()
    print(f"{args.file}: ok", file=sys.stderr)
    return EXIT_OK
