"""``palletd evaluate``: score the estimator on a recording with ``groundtruth.jsonl``.

Runs the estimator (or reads a ``palletd replay`` output with ``--replay``) and
compares each frame with the target pallet of its ground truth, in the camera
optical frame: found and accepted rates over frames with a target, position
and yaw error percentiles of accepted frames, false accepts (> 50 mm or > 3°,
the issue's definition), accepts on frames without a pallet, latency
percentiles. An accepted pose that is right for another pallet in view (not
the target) counts as ``other_pallet_chosen`` (a selection miss), not as a
false accept, and stays out of the error percentiles. A table on stdout, or one JSON object with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np

from appliance.commands.replay import add_common, build_estimator, error_line, measurements

FALSE_ACCEPT_MM = 50.0
FALSE_ACCEPT_DEG = 3.0


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser("evaluate", help="score the estimator against a recording's ground truth",
                              description="Found/accepted rates, pose errors, false accepts and latency.")
    add_common(p)
    p.add_argument("--replay", help="score this replay JSON-lines file instead of running the estimator")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    return p


def target_of(gt: dict[str, Any] | None) -> dict[str, Any] | None:
    """The target pallet of a ground-truth line, with the other pallets in view under ``others``."""
    if not gt:
        return None
    pallets = gt.get("pallets", [])
    target = next((p for p in pallets if p.get("target")), None)
    return None if target is None else {**target, "others": [p for p in pallets if not p.get("target")]}


def pose_error(p: dict[str, float], t: dict[str, float]) -> tuple[float, float]:
    e = math.dist((p["x_mm"], p["y_mm"], p["z_mm"]), (t["x_mm"], t["y_mm"], t["z_mm"]))
    return e, abs((p["yaw_deg"] - t["yaw_deg"] + 180.0) % 360.0 - 180.0)


def score(rows: list[tuple[dict[str, Any], dict[str, Any] | None]]) -> dict[str, Any]:
    """Metrics over (replay line, ground-truth target or None) pairs."""
    with_target = [(r, t) for r, t in rows if t is not None]
    empty = [r for r, t in rows if t is None]
    pos, yaw, false, other = [], [], 0, 0
    for r, t in with_target:
        if r["accepted"] and r["pallet"] is not None:
            e, dy = pose_error(r["pallet"], t)
            if e > FALSE_ACCEPT_MM or dy > FALSE_ACCEPT_DEG:
                # A correct pose of another pallet in view is a target-selection miss, not a wrong pose.
                near = [pose_error(r["pallet"], o) for o in t.get("others", [])]
                if any(oe <= FALSE_ACCEPT_MM and od <= FALSE_ACCEPT_DEG for oe, od in near):
                    other += 1
                    continue
                false += 1
            pos.append(e)
            yaw.append(dy)
    lat = [r["latency_ms"] for r in (r for r, _ in rows) if r.get("latency_ms")]

    def pct(v: list[float], q: float) -> float | None:
        return round(float(np.percentile(v, q)), 3) if v else None

    n = len(with_target)
    reasons: dict[str, int] = {}
    for r, _ in rows:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    return {
        "frames": len(rows), "frames_with_pallet": n, "frames_empty": len(empty),
        "found_rate": round(sum(r["found"] for r, _ in with_target) / n, 4) if n else None,
        "accepted_rate": round(sum(r["accepted"] for r, _ in with_target) / n, 4) if n else None,
        "position_error_mm": {"p50": pct(pos, 50), "p95": pct(pos, 95), "max": pct(pos, 100)},
        "yaw_error_deg": {"p50": pct(yaw, 50), "p95": pct(yaw, 95), "max": pct(yaw, 100)},
        "false_accepts": false, "other_pallet_chosen": other,
        "accepts_on_empty": sum(bool(r["accepted"]) for r in empty),
        "latency_ms": {"p50": pct(lat, 50), "p95": pct(lat, 95), "max": pct(lat, 100)},
        "reasons": dict(sorted(reasons.items())),
    }


def table(m: dict[str, Any]) -> str:
    """The metrics as an aligned text table."""
    def f(v: Any) -> str:
        return "-" if v is None else str(v)

    def rate(v: float | None) -> str:
        return "-" if v is None else f"{v:.1%}"

    lines = [f"{'frames':30s} {m['frames']} ({m['frames_with_pallet']} with a pallet, {m['frames_empty']} empty)",
             f"{'found rate':30s} {rate(m['found_rate'])}",
             f"{'accepted rate':30s} {rate(m['accepted_rate'])}"]
    for key, unit in (("position_error_mm", "mm"), ("yaw_error_deg", "deg"), ("latency_ms", "ms")):
        d = m[key]
        lines.append(f"{key.replace('_', ' '):30s} p50 {f(d['p50'])}  p95 {f(d['p95'])}  max {f(d['max'])} {unit}")
    lines.append(f"{'false accepts (>50 mm / >3 deg)':30s} {m['false_accepts']}")
    lines.append(f"{'other pallet chosen as target':30s} {m['other_pallet_chosen']}")
    lines.append(f"{'accepts on empty frames':30s} {m['accepts_on_empty']}")
    lines.append(f"{'reasons':30s} " + ", ".join(f"{k} {v}" for k, v in m["reasons"].items()))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from appliance.config import ConfigError
    from drivers.base import SourceError
    from drivers.folder import FolderSource
    rows: list[tuple[dict[str, Any], dict[str, Any] | None]] = []
    try:
        if args.replay:
            src = FolderSource(args.recording)
            src.open()
            gts = src.ground_truth
            with open(args.replay) as fh:
                for line in fh:
                    if line.strip():
                        r = json.loads(line)
                        rows.append((r, target_of(gts.get(int(r["frame"])))))
        else:
            est = build_estimator(args)
            total = getattr(args, "limit", None)
            tty = sys.stderr.isatty()
            for i, (item, m) in enumerate(measurements(est, args.recording, args.limit)):
                r = error_line(item) if m is None else m.to_dict()
                rows.append((r, target_of(getattr(item, "ground_truth", None))))
                if tty and i % 10 == 0:
                    print(f"\revaluate: {i + 1} frames{'' if total is None else f'/{total}'}", end="",
                          file=sys.stderr)
            if tty:
                print(file=sys.stderr)
    except (ConfigError, SourceError, KeyError, ValueError, OSError) as exc:
        print(f"palletd evaluate: {exc}", file=sys.stderr)
        return 1
    metrics = score(rows)
    print(json.dumps(metrics) if args.json else table(metrics))
    return 0
