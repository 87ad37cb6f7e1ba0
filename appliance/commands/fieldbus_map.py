"""``palletd fieldbus-map --dbc FILE | --markdown [FILE]``: write the CAN DBC or the register map.

Both come from :mod:`fieldbus.schema`, the one description of the interface;
the committed ``fieldbus/palletd.dbc`` and ``docs/fieldbus.md`` are this
command's output for the default settings. ``--config`` uses a config's
``[can] base_id``/``period_ms`` instead, for a vehicle whose bus needs other
identifiers, so its DBC still matches what the appliance sends.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_OK = 0
EXIT_BAD_CONFIG = 2


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser("fieldbus-map", help="write the CAN DBC file or the Modbus/CAN map (markdown)",
                              description="Write the fieldbus interface, generated from fieldbus/schema.py.")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--dbc", metavar="FILE", help="write the CAN database (DBC) to FILE ('-' = stdout)")
    what.add_argument("--markdown", metavar="FILE", nargs="?", const="-",
                      help="write the register map and CAN signals as markdown to FILE (default stdout)")
    p.add_argument("--config", metavar="FILE", help="take [can] base_id and period_ms from this config")
    return p


def _write(path: str, text: str, encoding: str) -> None:
    if path == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    Path(path).write_text(text, encoding=encoding, newline="\n")
    print(f"wrote {path}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    from fieldbus.generate import dbc_text, markdown_text
    from fieldbus.schema import DEFAULT_CAN_BASE_ID, DEFAULT_CAN_PERIOD_MS

    base_id, period_ms = DEFAULT_CAN_BASE_ID, float(DEFAULT_CAN_PERIOD_MS)
    if args.config:
        from appliance.config import ConfigError, load_config

        try:
            settings = load_config(args.config)
        except ConfigError as exc:
            print(exc, file=sys.stderr)
            return EXIT_BAD_CONFIG
        base_id, period_ms = settings.can.base_id, settings.can.period_ms
    try:
        if args.dbc:
            _write(args.dbc, dbc_text(base_id, period_ms), "ascii")
        else:
            _write(args.markdown, markdown_text(base_id, period_ms), "utf-8")
    except ValueError as exc:  # base_id too high for 11-bit identifiers
        print(f"palletd fieldbus-map: {exc}", file=sys.stderr)
        return EXIT_BAD_CONFIG
    return EXIT_OK
