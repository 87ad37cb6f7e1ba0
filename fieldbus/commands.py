"""What the PLC asks for: validated :class:`Commands`, held in a :class:`CommandBox`.

Modbus writes and CAN command frames arrive on their own threads; both go
through :meth:`CommandBox.apply`, which checks every value against the range
in :data:`fieldbus.schema.COMMANDS` and applies a write all or nothing. A
refused write changes nothing, so a PLC bug or a corrupt frame can never put
the estimator into a state nobody asked for. The loop reads
:meth:`CommandBox.latest` once per frame, the same way publishers read the
SnapshotBox.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from appliance.settings import TargetSettings
from fieldbus.schema import COMMANDS_BY_NAME, EDGE_COMMANDS, ODOMETRY_COMMANDS, PALLET_TYPE_ALL, TYPE_RANGES


@dataclass(frozen=True)
class Commands:
    """The current PLC commands, immutable; a new object per accepted write.

    ``reset_count`` counts reset requests (0 → 1 edges of the reset command
    on either bus); the loop resets when it differs from the value it saw
    last, so a reset can never be lost or applied twice. ``record_count``
    counts the ``record`` command's 0 → 1 edges the same way (one incident
    recording each, :mod:`appliance.incidents`). ``odometry_s`` is
    the monotonic time of the last odometry write (0 = never), so the tracker
    can ignore odometry the PLC stopped sending.

    ``target`` is the target rule and its hints as the appliance uses them
    (the config's ``[target]`` section, until the PLC writes its own): one
    :class:`TargetSettings`, handed to the pipeline whole, so the fieldbus and
    the config can never disagree on what a hint means. On the bus its fields
    keep their schema names (``target_rule``, ``target_index``,
    ``expected_distance_mm``, ...; :data:`TARGET_FIELDS`), read with
    :meth:`value`.
    """

    enabled: bool = True
    pallet_type: int = 0
    target: TargetSettings = field(default_factory=TargetSettings)
    speed_mm_s: float = 0.0
    yaw_rate_deg_s: float = 0.0
    reset_count: int = 0
    record_count: int = 0
    odometry_s: float = 0.0
    updated_s: float = 0.0
    #: what the loop computes (appliance.settings.MODES): pick, rack or volume (issue 20)
    mode: str = "pick"
    #: which box volume mode checks (fieldbus.schema.BOX_SOURCES), and the PLC's box (vehicle frame)
    box_source: str = "drop"
    box_x_mm: float = 0.0
    box_y_mm: float = 0.0
    box_z_mm: float = 0.0
    box_length_mm: float = 1.0
    box_width_mm: float = 1.0
    box_height_mm: float = 1.0
    box_yaw_deg: float = 0.0

    @classmethod
    def from_settings(cls, target: TargetSettings, pallet_type: int = 0) -> Commands:
        """Start-up commands from the config, until the PLC writes its own.

        ``target`` is copied once (TargetSettings is a plain, mutable dataclass), so nothing done to the
        settings later can change a Commands object, which stays immutable as the loop relies on.
        """
        return cls(pallet_type=pallet_type, target=replace(target))

    def value(self, name: str) -> Any:
        """The physical value of the schema command ``name``; a target hint is read from :attr:`target`."""
        inner = TARGET_FIELDS.get(name)
        return getattr(self, name) if inner is None else getattr(self.target, inner)

    def raw(self, name: str) -> int:
        """The Modbus raw value of one command (what a holding-register read returns)."""
        cmd = COMMANDS_BY_NAME[name]
        value = self.value(name)
        if cmd.choices:
            return cmd.choices.index(value)
        lo, hi = TYPE_RANGES[cmd.type]
        return min(max(round(float(value) / cmd.scale), lo), hi)


#: schema command name -> field of Commands.target (the bus names predate the embedded TargetSettings)
TARGET_FIELDS: dict[str, str] = {"target_rule": "rule", "target_index": "index",
                                 "expected_distance_mm": "expected_distance_mm",
                                 "expected_lateral_mm": "expected_lateral_mm", "tolerance_mm": "tolerance_mm"}

_BOOLEAN = frozenset({"enabled"})
_INTEGER = frozenset({"pallet_type", "target_index"})


class CommandRefusedError(ValueError):
    """A write that names an unknown command or a value outside its range."""


class CommandBox:
    """Thread-safe holder of the latest :class:`Commands`, fed by both buses.

    ``pallet_types`` narrows the schema's pallet_type range to the types the
    config actually defines, so an index the loop could not resolve is
    refused at the bus instead of failing later.
    """

    def __init__(self, initial: Commands | None = None, *, pallet_types: int | None = None) -> None:
        self._lock = threading.Lock()
        self._cmds = initial or Commands()
        self._limits: dict[str, tuple[int, int]] = {}
        for name, cmd in COMMANDS_BY_NAME.items():
            self._limits[name] = (round(cmd.lo / cmd.scale), round(cmd.hi / cmd.scale))
        if pallet_types is not None:
            lo, hi = self._limits["pallet_type"]
            self._limits["pallet_type"] = (lo, min(hi, max(lo, pallet_types - 1)))
        self._edge_level: dict[tuple[str, str], int] = {}   # (source, edge command) -> its last written level
        self.accepted = 0
        self.refused = 0
        self.last_refusal = ""

    def latest(self) -> Commands:
        with self._lock:
            return self._cmds

    def limits(self, name: str) -> tuple[int, int]:
        """Allowed raw (Modbus unit) range of one command, after narrowing."""
        return self._limits[name]

    def reset_level(self, source: str) -> int:
        """The reset value ``source`` wrote last (0 before any write); read back on Modbus."""
        return self.edge_level(source, "reset")

    def edge_level(self, source: str, name: str) -> int:
        """The value ``source`` wrote last to the edge command ``name`` (0 before any write); read back on Modbus.

        An edge command (:data:`~fieldbus.schema.EDGE_COMMANDS`) is not state of the appliance but a request, so
        what a client reads back is its own last write: the level it must return to 0 before the next edge."""
        with self._lock:
            return self._edge_level.get((source, name), 0)

    def check(self, raw: Mapping[str, int]) -> None:
        """Raise :class:`CommandRefusedError` naming the first value that is unknown or out of range."""
        for name, value in raw.items():
            if name not in self._limits:
                raise CommandRefusedError(f"unknown command {name!r}")
            lo, hi = self._limits[name]
            if name == "pallet_type" and value == PALLET_TYPE_ALL:
                continue                                  # every configured type (issue 19)
            if not (isinstance(value, int) and lo <= value <= hi):
                cmd = COMMANDS_BY_NAME[name]
                raise CommandRefusedError(f"{name}={value * cmd.scale:g}{cmd.unit} outside "
                                     f"{lo * cmd.scale:g}..{hi * cmd.scale:g}{cmd.unit}")

    def apply(self, source: str, raw: Mapping[str, int], now_s: float | None = None) -> Commands:
        """Validate and apply one write from ``source`` ("modbus", "can"); all values or none.

        ``raw`` holds Modbus raw units (signed where the type is signed).
        Returns the new Commands; raises :class:`CommandRefusedError` (counted,
        previous values kept) when any value is out of range.
        """
        now = time.monotonic() if now_s is None else now_s
        with self._lock:
            try:
                self.check(raw)
            except CommandRefusedError as exc:
                self.refused += 1
                self.last_refusal = f"{source}: {exc}"
                raise
            changes: dict[str, object] = {}
            for name, value in raw.items():
                cmd = COMMANDS_BY_NAME[name]
                if name in EDGE_COMMANDS:
                    # Each bus has its own edge: a CAN frame repeating 1 every cycle is one request, not many.
                    counter = EDGE_COMMANDS[name]
                    if value and not self._edge_level.get((source, name), 0):
                        changes[counter] = getattr(self._cmds, counter) + 1
                    self._edge_level[(source, name)] = value
                elif cmd.choices:
                    changes[name] = cmd.choices[value]
                elif name in _BOOLEAN:
                    changes[name] = bool(value)
                elif name in _INTEGER:
                    changes[name] = int(value)
                else:
                    changes[name] = float(value * cmd.scale)
            hints = {TARGET_FIELDS[name]: changes.pop(name) for name in list(changes) if name in TARGET_FIELDS}
            if hints:
                changes["target"] = replace(self._cmds.target, **hints)
            if any(name in raw for name in ODOMETRY_COMMANDS):
                changes["odometry_s"] = now
            self._cmds = replace(self._cmds, updated_s=now, **changes)
            self.accepted += 1
            return self._cmds

