"""What the page shows, built on the page's thread from one sample of the loop's references.

:func:`build_status` turns the published snapshot, the latest frame's result and
the window of recent frames into the ``/status`` object; the page, ``/metrics``
and the picture all come from the same sample, so their numbers agree with each
other. :class:`ConfigOrigins` says for each effective setting whether it is a
default, which line of the config file set it (the line index
:func:`appliance.config.key_lines` keeps for the config's error messages), or
whether a PLC command changed it.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any

from appliance.config import _toml_value, settings_to_dict
from appliance.settings import Settings

DEFAULT = "default"
PLC = "PLC command"


def percentile(sorted_values: list[float], q: float) -> float | None:
    """Linear-interpolated percentile (numpy's default) of an already sorted list; None when empty."""
    if not sorted_values:
        return None
    pos = (len(sorted_values) - 1) * q / 100.0
    lo, hi = math.floor(pos), math.ceil(pos)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


def flat_settings(settings: Settings) -> dict[tuple[str, ...], Any]:
    """Every effective value by its dotted key, custom pallet tables included (``pallet.custom.cp1.height_mm``)."""
    out: dict[tuple[str, ...], Any] = {}
    for section, values in settings_to_dict(settings).items():
        for name, value in values.items():
            if isinstance(value, dict) and value:           # a table of tables: [pallet.custom.NAME]
                for table, keys in value.items():
                    out.update({(section, name, table, k): v for k, v in keys.items()})
            else:
                out[section, name] = value
    return out


@dataclass(frozen=True)
class ConfigOrigins:
    """Where the settings came from: the file (None: built-in defaults) and the line of each key it sets."""

    path: str | None = None
    lines: dict[tuple[str, ...], int] = field(default_factory=dict)

    def origin(self, key: tuple[str, ...]) -> str:
        """``path:line`` of the key, of the nearest table that sets it (an inline table), or ``default``."""
        for i in range(len(key), 1, -1):
            if key[:i] in self.lines:
                return f"{self.path}:{self.lines[key[:i]]}"
        return DEFAULT


def effective_settings(settings: Settings, commands: Any, types: list[str]) -> Settings:
    """The settings with what the PLC commands change applied: the pallet type and the target rule/hints."""
    if commands is None:
        return settings
    pallet = replace(settings.pallet, type=types[commands.pallet_type])
    return replace(settings, pallet=pallet, target=commands.target)


def config_rows(settings: Settings, commands: Any, types: list[str], origins: ConfigOrigins) -> list[dict[str, str]]:
    """One row per effective value: key, value (as TOML), and its origin (default / path:line / PLC command).

    A value is the PLC's when the commands in force differ from what the file (or the default) says; a PLC
    that wrote the value the file already had leaves the file's line as its origin.
    """
    configured = flat_settings(settings)
    effective = flat_settings(effective_settings(settings, commands, types))
    rows = []
    for key, value in effective.items():
        origin = PLC if configured.get(key) != value else origins.origin(key)
        rows.append({"key": ".".join(key), "value": _toml_value(value), "origin": origin})
    return rows


def _r(value: float | None, digits: int) -> float | None:
    return None if value is None or not math.isfinite(value) else round(float(value), digits)


def _pose(d: dict[str, float] | None) -> dict[str, float | None]:
    keys = ("x_mm", "y_mm", "z_mm", "yaw_deg")
    if d is None:
        return dict.fromkeys(keys)
    return {k: _r(d[k], 3 if k == "yaw_deg" else 1) for k in keys}


def build_status(snap: Any, latest: Any, window: list[tuple[int, float, str]], stats: Any,
                 config: list[dict[str, str]], config_path: str | None, picture_frame: int) -> dict[str, Any]:
    """The ``/status`` object: one consistent sample of the appliance (numbers rounded as the page shows them).

    ``snap`` is the snapshot the buses serve now (it may be newer than ``latest``, e.g. invalidated after a
    camera stall); ``latest`` the last processed frame (camera-frame poses come from its result).
    """
    result = latest.result if latest is not None else None
    m = result.measurement if result is not None else None
    measured = m.pallet.to_dict() if m is not None and m.pallet is not None else None
    tracked = snap.tracked_valid
    latencies = sorted(lat for _, lat, _ in window)
    reasons = Counter(reason for _, _, reason in window)
    return {
        "frame": snap.frame,
        "sequence": snap.sequence,
        "timestamp_ms": _r(snap.timestamp_ms, 1),
        "reason": snap.reason,
        "flags": {"pallet_found": snap.pallet_found, "pose_valid": snap.pose_valid,
                  "tracked_valid": snap.tracked_valid, "alpha_valid": snap.alpha_valid,
                  "beta_valid": snap.beta_valid, "camera_ok": snap.camera_ok, "fault": snap.fault},
        "result_age": snap.result_age,
        "quality": _r(snap.quality, 3),
        "pallets_seen": snap.pallets_seen,
        # the tracked target's pallet type (several types configured: issue 19) and whether two types fit it alike
        "pallet_type": result.tracked_type if tracked and result is not None else None,
        "type_unclear": snap.type_unclear if tracked else None,
        "vehicle": {**_pose({"x_mm": snap.x_mm, "y_mm": snap.y_mm, "z_mm": snap.z_mm, "yaw_deg": snap.yaw_deg}
                            if tracked else None),
                    "distance_mm": _r(snap.distance_mm, 1) if tracked else None,
                    "left_pocket_x_mm": _r(snap.left_pocket_x_mm, 1) if tracked else None,
                    "left_pocket_y_mm": _r(snap.left_pocket_y_mm, 1) if tracked else None,
                    "right_pocket_x_mm": _r(snap.right_pocket_x_mm, 1) if tracked else None,
                    "right_pocket_y_mm": _r(snap.right_pocket_y_mm, 1) if tracked else None},
        "misalignment": {"alpha_deg": _r(snap.alpha_deg, 3) if tracked else None,
                         "beta_deg": _r(snap.beta_deg, 3) if tracked else None},
        "camera": {"frame": m.frame_number if m is not None else None,
                   "measured": _pose(measured), "tracked": _pose(result.tracked_camera if result else None)},
        "fps": _r(snap.fps, 1),
        "latency_ms": {"last": _r(snap.latency_ms, 2), "p50": _r(percentile(latencies, 50), 2),
                       "p90": _r(percentile(latencies, 90), 2), "p99": _r(percentile(latencies, 99), 2),
                       "max": _r(latencies[-1], 2) if latencies else None, "frames": len(latencies)},
        "reasons": dict(reasons.most_common()),
        "loop": {"frames": stats.frames, "dropped": stats.dropped, "frame_errors": stats.frame_errors,
                 "reconnects": stats.reconnects, "last_error": stats.last_error},
        "picture_frame": picture_frame,
        "config_file": config_path,
        "config": config,
    }
