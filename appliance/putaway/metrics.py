"""``palletd evaluate --mode rack|volume``: put-away replay lines scored against the simulator's truth.

Rack: over frames whose truth holds a bay (``putaway``), the found rate and the errors of the beam's distance
(x to the front face on the forward axis), top-edge height and yaw in the vehicle frame, the truth taken to the
same vehicle frame (the frame's mount and the config's ``[mount]`` x, y, yaw), and the wrong beams (found more than
``WRONG_BEAM_MM`` off in height or distance: another level, a load's edge; percentiles hide a few of them); over
frames without a bay, the beams reported where there is none. Volume: the drop volume the truth's beam gives with
the configured ``[putaway]`` numbers, its true state from the truth's objects
(:func:`appliance.putaway.boxes.volume_state`), against the state reported: ``free_on_occupied`` (the one that
must be 0), ``free_rate_on_empty`` over empty volumes reported at least ``min_seen_fraction`` seen,
``unknown_rate`` over all, and the rest of the table.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from appliance.geometry import Mount
from appliance.pallet_types import PalletType
from appliance.putaway.boxes import drop_box, volume_state
from appliance.putaway.rack import BeamFinder
from appliance.settings import MountSettings, Settings
from appliance.vehicle import VehicleFrame

#: a beam found this far off the true one in top-edge height or distance is another structure (a level below, a
#: load's or a pallet's edge), not a measurement error: the pick side's false-accept distance
WRONG_BEAM_MM = 50.0


def _vehicle_frame(settings: Settings, gt: dict[str, Any]) -> VehicleFrame:
    m = Mount(**gt["mount"])
    s = settings.mount
    return VehicleFrame(MountSettings(height_mm=m.height_mm, pitch_deg=m.pitch_deg, roll_deg=m.roll_deg,
                                      x_mm=s.x_mm, y_mm=s.y_mm, yaw_deg=s.yaw_deg))


def truth_edge(gt: dict[str, Any], vf: VehicleFrame) -> tuple[np.ndarray, float]:
    """(level point where the forward axis crosses the true beam's top front edge, the beam's level yaw)."""
    b = gt["putaway"]["beam"]
    psi = math.radians(b["yaw_deg"])
    rho = b["x_mm"] * math.sin(psi) + b["z_mm"] * math.cos(psi)
    s = BeamFinder._axis_s(vf, psi, rho, b["y_mm"])
    edge = np.array([s * math.cos(psi) + rho * math.sin(psi), b["y_mm"], -s * math.sin(psi) + rho * math.cos(psi)])
    return edge, float(b["yaw_deg"])


def _p(values: list[float], q: float) -> float | None:
    return None if not values else round(float(np.percentile(np.abs(values), q)), 3)


def score_rack(rows: list[tuple[dict[str, Any], dict[str, Any] | None]], settings: Settings) -> dict[str, Any]:
    with_bay = found = none_frames = beams_where_none = wrong = 0
    ex: list[float] = []
    ez: list[float] = []
    eyaw: list[float] = []
    for line, gt in rows:
        if gt is None or "putaway" not in gt:
            none_frames += 1
            beams_where_none += bool(line.get("beam_found"))
            continue
        with_bay += 1
        if not line.get("beam_found"):
            continue
        found += 1
        vf = _vehicle_frame(settings, gt)
        edge, yaw = truth_edge(gt, vf)
        tv = vf.point_from_level(edge)
        b = line["beam"]
        ex.append(b["x_mm"] - float(tv[0]))
        ez.append(b["z_mm"] - float(tv[2]))
        wrong += abs(ex[-1]) > WRONG_BEAM_MM or abs(ez[-1]) > WRONG_BEAM_MM
        eyaw.append(b["yaw_deg"] - (vf.settings.yaw_deg - yaw))
    return {"mode": "rack", "frames": len(rows), "frames_with_bay": with_bay, "found": found,
            "found_rate": round(found / with_bay, 4) if with_bay else None,
            "frames_without_bay": none_frames, "beams_where_none": beams_where_none, "wrong_beams": wrong,
            "distance_error_mm": {"p50": _p(ex, 50), "p95": _p(ex, 95), "max": _p(ex, 100)},
            "height_error_mm": {"p50": _p(ez, 50), "p95": _p(ez, 95), "max": _p(ez, 100)},
            "yaw_error_deg": {"p50": _p(eyaw, 50), "p95": _p(eyaw, 95), "max": _p(eyaw, 100)}}


def score_volume(rows: list[tuple[dict[str, Any], dict[str, Any] | None]], settings: Settings,
                 pallet: PalletType) -> dict[str, Any]:
    counts: dict[str, dict[str, int]] = {}
    free_on_occupied = empty_seen = free_on_empty_seen = unknown = total = 0
    for line, gt in rows:
        if gt is None or "putaway" not in gt:
            continue
        total += 1
        vf = _vehicle_frame(settings, gt)
        edge, yaw = truth_edge(gt, vf)
        box = drop_box(edge, yaw, settings.putaway, pallet)
        truth = volume_state([np.array(o["corners"]) for o in gt["putaway"]["objects"]], box)
        v = line.get("volume") or {"state": "unknown", "seen_fraction": 0.0}
        state = v["state"]
        counts.setdefault(truth, {}).setdefault(state, 0)
        counts[truth][state] += 1
        unknown += state == "unknown"
        if truth == "occupied" and state == "free":
            free_on_occupied += 1
        if truth == "empty" and v["seen_fraction"] >= settings.putaway.min_seen_fraction:
            empty_seen += 1
            free_on_empty_seen += state == "free"
    return {"mode": "volume", "frames": total, "free_on_occupied": free_on_occupied,
            "empty_seen_frames": empty_seen,
            "free_rate_on_empty": round(free_on_empty_seen / empty_seen, 4) if empty_seen else None,
            "unknown_rate": round(unknown / total, 4) if total else None, "truth_vs_reported": counts}


def table(m: dict[str, Any]) -> str:
    """The put-away metrics as text lines."""
    if m["mode"] == "rack":
        lines = [f"{'frames with a bay':30s} {m['frames_with_bay']}",
                 f"{'beam found':30s} {m['found']} ({m['found_rate']})",
                 f"{'wrong beams (> 50 mm off)':30s} {m['wrong_beams']}",
                 f"{'beams where none':30s} {m['beams_where_none']} of {m['frames_without_bay']}"]
        for k in ("distance_error_mm", "height_error_mm", "yaw_error_deg"):
            d = m[k]
            lines.append(f"{k.replace('_', ' '):30s} p50 {d['p50']}  p95 {d['p95']}  max {d['max']}")
        return "\n".join(lines)
    lines = [f"{'frames':30s} {m['frames']}", f"{'free on occupied':30s} {m['free_on_occupied']}",
             f"{'free rate on empty (seen)':30s} {m['free_rate_on_empty']} of {m['empty_seen_frames']}",
             f"{'unknown rate':30s} {m['unknown_rate']}"]
    for truth, by in sorted(m["truth_vs_reported"].items()):
        lines.append(f"{'truth ' + truth:30s} " + ", ".join(f"{k} {v}" for k, v in sorted(by.items())))
    return "\n".join(lines)
