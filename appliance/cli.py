"""``palletd`` command line: a table of subcommands, one module each.

Every module in :mod:`appliance.commands` that defines ``add_parser(subparsers)``
and ``run(args) -> int`` is a subcommand. Logs go to stderr so that commands
which print results (``replay``) keep stdout clean.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys

from appliance import __version__, commands


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="palletd", description="Pallet pose estimation appliance for automated forklifts.")
    parser.add_argument("--version", action="version", version=f"palletd {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        if hasattr(module, "add_parser") and hasattr(module, "run"):
            p = module.add_parser(sub)
            p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if not getattr(args, "_run", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
