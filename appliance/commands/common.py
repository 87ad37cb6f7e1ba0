"""What ``palletd replay``, ``evaluate`` and ``inspect`` share: their recording arguments and how the
settings and the pallet type follow from ``--config`` and ``--pallet-type``.

Only command-line plumbing lives here; the replay itself is :mod:`appliance.replay` and the scoring
:mod:`appliance.metrics`, so code that is not a command line calls those with real arguments.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

from appliance.pallet_types import PalletType
from appliance.settings import Settings


def add_common(p: argparse.ArgumentParser) -> None:
    """Arguments shared by replay, evaluate and inspect."""
    p.add_argument("recording", help="recording folder, .bag or .db3")
    p.add_argument("--config", help="palletd TOML config (estimator, target, mount, pallet sections)")
    p.add_argument("--pallet-type", help="pallet type name (built-in or a [pallet.custom] entry of the config); "
                                         "several, comma-separated: [pallet] types, the first the default")
    p.add_argument("--limit", type=int, default=None, help="stop after this many frames")
    p.add_argument("--no-odometry", action="store_true",
                   help="ignore the vehicle odometry a recording holds (as on a vehicle that reports none)")


def settings_and_pallet(args: argparse.Namespace) -> tuple[Settings, PalletType]:
    """The settings of ``--config`` (or the defaults) with ``--pallet-type`` applied, and that pallet type.

    The type is written into the settings too, not only resolved, so that everything reading
    ``settings.pallet`` sees the same type as the estimator. Raises ConfigError for a refused config and
    KeyError/ValueError for an unknown or invalid pallet type.
    """
    from appliance.config import load_config, resolve_pallet_type
    settings = load_config(args.config) if args.config else Settings()
    if args.pallet_type:
        names = [n.strip() for n in args.pallet_type.split(",")]
        if len(set(names)) != len(names) or not all(names):
            raise ValueError(f"--pallet-type {args.pallet_type!r}: name each type once")
        settings = replace(settings, pallet=replace(settings.pallet, type=names[0],
                                                    types=names if len(names) > 1 else []))
    return settings, resolve_pallet_type(settings.pallet)
