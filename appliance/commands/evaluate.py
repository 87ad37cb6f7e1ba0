"""``palletd evaluate``: score the estimator on a recording, with or without ``groundtruth.jsonl``.

Runs the estimator (or reads a ``palletd replay`` output with ``--replay``). Every recording gets what needs no
ground truth (``recording``: found/accepted rates over all frames, latency p50/p95/p99/max, the reasons
histogram) and its static repeatability (``segments``: per still segment, marked in the recording or detected from
the poses, the spread of x, y, z and yaw, and with ``--reference FILE`` the error against a hand-measured pose).
A recording with ground truth is also compared frame by frame with the target pallet: found and accepted rates,
pose errors, false accepts, selection misses, the tracked output per distance band (:mod:`appliance.metrics`
says what each metric counts). Without ground truth those are left out rather than printed as empty rows (the
old table counted every accept of a real recording as an "accept on an empty frame"). Frames go through the same
pipeline as ``palletd replay`` (:func:`appliance.replay.replay_lines`); this module only parses and prints: a
table on stdout, or one JSON object with ``--json``.

``--reference FILE``: JSON lines (or one JSON list of such objects, or an object mapping a segment name to a
pose) ``{"segment": NAME, "x_mm", "y_mm", "z_mm", "yaw_deg"}``, camera frame as ``palletd replay`` prints the
pose, with an optional ``"frames": [FIRST, LAST]``; a reference names a marked segment, or with ``frames`` is a
marked segment of its own. ``--segments FILE`` reads the marking from FILE (``segments.jsonl`` format,
docs/frames.md) instead of the recording's own, for a recording that cannot be written to.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from appliance.commands.common import add_common, settings_and_pallet
from appliance.metrics import (
    POSE_KEYS,
    attach_references,
    is_moving,
    recording_metrics,
    repeatability,
    score,
    target_of,
)
from appliance.settings import MODES


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser("evaluate", help="score the estimator on a recording (with or without ground truth)",
                              description="Found/accepted rates, latency, reasons, the spread over still segments; "
                                          "with ground truth also pose errors and false accepts.")
    add_common(p)
    p.add_argument("--replay", help="score this replay JSON-lines file instead of running the estimator")
    p.add_argument("--reference", help="hand-measured reference pose per still segment (JSON or JSON lines)")
    p.add_argument("--segments", help="still-segment marking (segments.jsonl format) instead of the recording's own")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--mode", choices=MODES, default="pick",
                   help="score the pallet (pick, default), the rack beam (rack) or the drop volume (volume) against "
                        "the simulator's put-away truth (issue 20)")
    return p


def run_putaway(args: argparse.Namespace) -> int:
    """``--mode rack|volume``: replay in that mode and score against the recording's put-away truth."""
    from appliance.config import ConfigError
    from appliance.putaway.metrics import score_rack, score_volume
    from appliance.putaway.metrics import table as putaway_table
    from appliance.replay import replay_lines
    from drivers.base import Frame, SourceError
    try:
        settings, pallet = settings_and_pallet(args)
        rows = [(r, item.ground_truth if isinstance(item, Frame) else None)
                for item, r in replay_lines(args.recording, settings, pallet, args.limit, mode=args.mode)]
    except (ConfigError, SourceError, KeyError, ValueError, OSError) as exc:
        print(f"palletd evaluate: {exc}", file=sys.stderr)
        return 1
    m = score_rack(rows, settings) if args.mode == "rack" else score_volume(rows, settings, pallet)
    print(json.dumps(m) if args.json else putaway_table(m))
    return 0


def read_references(path: str) -> list[dict[str, Any]]:
    """The ``--reference`` file (format: the module docstring) as [{"segment", "first", "last", "pose"}];
    ValueError names the file and entry."""
    from drivers.base import SourceError
    from drivers.folder import read_pose
    text = Path(path).read_text()
    try:
        doc = json.loads(text)
        entries = doc if isinstance(doc, list) else (
            [{"segment": k, **v} for k, v in doc.items()] if isinstance(doc, dict) and "segment" not in doc
            else [doc])
        wheres = [f"{path}: entry {i + 1}" for i in range(len(entries))]
    except json.JSONDecodeError:
        lines = [(n, line) for n, line in enumerate(text.splitlines(), start=1) if line.strip()]
        try:
            entries = [json.loads(line) for _, line in lines]
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: neither JSON nor JSON lines ({exc})") from None
        wheres = [f"{path}:{n}" for n, _ in lines]
    out = []
    for obj, where in zip(entries, wheres, strict=True):
        if not isinstance(obj, dict) or not isinstance(obj.get("segment"), str) or not obj["segment"]:
            raise ValueError(f"{where}: expected {{'segment': NAME, 'x_mm', 'y_mm', 'z_mm', 'yaw_deg'}}")
        extra = set(obj) - {"segment", "frames", *POSE_KEYS}
        if extra:
            raise ValueError(f"{where}: unknown key(s) {', '.join(sorted(extra))}")
        frames = obj.get("frames")
        if frames is not None and (not isinstance(frames, list) or len(frames) != 2
                                   or not all(isinstance(f, int) and not isinstance(f, bool) for f in frames)
                                   or frames[0] > frames[1]):
            raise ValueError(f"{where}: 'frames' must be [first, last] (inclusive frame numbers)")
        try:
            pose = read_pose({k: v for k, v in obj.items() if k in POSE_KEYS}, where)
        except SourceError as exc:
            raise ValueError(str(exc)) from None
        out.append({"segment": obj["segment"], "first": None if frames is None else frames[0],
                    "last": None if frames is None else frames[1], "pose": pose})
    return out


#: the frames of each reason for not accepting that the recording table lists (the JSON lists them all)
NOT_ACCEPTED_SHOWN = 20


def recording_table(m: dict[str, Any]) -> str:
    """What needs no ground truth: rates over all frames, latency, reasons, and one row per still segment."""
    def f(v: Any) -> str:
        return "-" if v is None else str(v)

    r = m["recording"]
    lines = [f"{'frames':30s} {r['frames']}",
             f"{'found':30s} {r['found']} ({r['found_rate']:.1%})" if r["frames"] else f"{'found':30s} 0",
             f"{'accepted':30s} {r['accepted']} ({r['accepted_rate']:.1%})" if r["frames"] else f"{'accepted':30s} 0"]
    d = r["latency_ms"]
    lines.append(f"{'latency ms':30s} p50 {f(d['p50'])}  p95 {f(d['p95'])}  p99 {f(d['p99'])}  max {f(d['max'])} ms")
    lines.append(f"{'reasons':30s} " + ", ".join(f"{k} {v}" for k, v in r["reasons"].items()))
    for reason, frames in r["not_accepted_frames"].items():
        shown = ", ".join(str(k) for k in frames[:NOT_ACCEPTED_SHOWN])
        more = f" and {len(frames) - NOT_ACCEPTED_SHOWN} more" if len(frames) > NOT_ACCEPTED_SHOWN else ""
        lines.append(f"{'  ' + reason + ' in frames':30s} {shown}{more}")
    sd = m["still_detection"]
    lines.append(f"{'still segments':30s} {len(m['segments'])} (detected: >= {sd['min_frames']} accepted poses "
                 f"within {sd['band_mm']:g} mm / {sd['band_deg']:g} deg, gaps <= {sd['max_gap']})")
    if m["segments"]:
        lines.append("")
        lines.append("| segment | source | frames | accepted | x range / std (mm) | y range / std (mm) "
                     "| z range / std (mm) | yaw range / std (°) | error mean / max (mm, °) |")
        lines.append("|---|---|---|---|---|---|---|---|---|")
        for s in m["segments"]:
            sp = s["spread"] or {}
            cells = [f"{f(sp[k]['range'])} / {f(sp[k]['std'])}" if k in sp else "-" for k in POSE_KEYS]
            e = s["error"]
            err = "-" if e is None else (f"{e['position_mm']['mean']} / {e['position_mm']['max']} mm, "
                                         f"{e['yaw_deg']['mean']} / {e['yaw_deg']['max']}°")
            lines.append(f"| {s['segment']} | {s['source']} | {s['first']}–{s['last']} ({s['frames']}) | "
                         f"{s['accepted']} | " + " | ".join(cells) + f" | {err} |")
    return "\n".join(lines)


def table(m: dict[str, Any]) -> str:
    """The ground-truth metrics as an aligned text table."""
    def f(v: Any) -> str:
        return "-" if v is None else str(v)

    def rate(v: float | None) -> str:
        return "-" if v is None else f"{v:.1%}"

    lines = [f"{'frames':30s} {m['frames']} ({m['frames_with_pallet']} with a pallet, {m['frames_empty']} empty)",
             f"{'found rate':30s} {rate(m['found_rate'])}",
             f"{'accepted rate':30s} {rate(m['accepted_rate'])}"]
    for key, unit in (("position_error_mm", "mm"), ("yaw_error_deg", "deg"), ("latency_ms", "ms")):
        d = m[key]
        p99 = f"  p99 {f(d['p99'])}" if "p99" in d else ""
        lines.append(f"{key.replace('_', ' '):30s} p50 {f(d['p50'])}  p95 {f(d['p95'])}{p99}  max {f(d['max'])} "
                     f"{unit}")
    lines.append(f"{'false accepts (>50 mm / >3 deg)':30s} {m['false_accepts']}")
    lines.append(f"{'other pallet chosen as target':30s} {m['other_pallet_chosen']}")
    lines.append(f"{'false accepts incl. wrong pallet':30s} {m['false_accepts_incl_wrong_pallet']}")
    yb = m["yaw_p95_by_distance_deg"]
    lines.append(f"{'yaw error p95 by distance':30s} <= {yb['split_mm']:.0f} mm {f(yb['near'])} ({yb['near_frames']}), "
                 f"beyond {f(yb['far'])} ({yb['far_frames']}) deg")
    lines.append(f"{'accepts on empty frames':30s} {m['accepts_on_empty']}")
    lines.append(f"{'type right (accepted / tracked)':30s} {rate(m['type_right_rate'])} ({m['type_judged_frames']}) / "
                 f"{rate(m['tracked_type_right_rate'])}, tracked type changes {m['tracked_type_changes']}")
    lines.append(f"{'reasons':30s} " + ", ".join(f"{k} {v}" for k, v in m["reasons"].items()))
    lines.append(f"{'tracked rate':30s} {rate(m['tracked_rate'])}")
    for key, unit in (("tracked_position_error_mm", "mm"), ("tracked_yaw_error_deg", "deg")):
        d = m[key]
        lines.append(f"{key.replace('_', ' '):30s} p50 {f(d['p50'])}  p95 {f(d['p95'])}  max {f(d['max'])} {unit}")
    sd = m["height_error_sd_mm"]
    lines.append(f"{'height error sd':30s} raw {f(sd['raw'])}  tracked {f(sd['tracked'])} mm")
    lines.append(f"{'confirmed tracks on empty':30s} {m['tracked_on_empty']}")
    lines.append("")
    lines.append("| distance band (mm) | frames raw/tracked | position p95 raw → tracked (mm) "
                 "| yaw p95 raw → tracked (°) |")
    lines.append("|---|---|---|---|")
    for b in m["bands"]:
        lines.append(f"| {b['from_mm']:.0f}–{b['to_mm']:.0f} | {b['raw_frames']}/{b['tracked_frames']} | "
                     f"{f(b['raw_position_p95_mm'])} → {f(b['tracked_position_p95_mm'])} | "
                     f"{f(b['raw_yaw_p95_deg'])} → {f(b['tracked_yaw_p95_deg'])} |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if args.mode != "pick":
        return run_putaway(args)
    from appliance.config import ConfigError
    from drivers.base import Frame, SourceError
    from drivers.folder import FolderSource, read_segments
    rows: list[tuple[dict[str, Any], dict[str, Any] | None]] = []
    moving: list[bool] = []
    has_gt = odometry = False
    try:
        marked: list[dict[str, Any]] = []
        if args.replay or Path(args.recording).is_dir():
            src = FolderSource(args.recording)
            src.open()
            gts, marked = src.ground_truth, src.segments
            src.close()
        if args.segments:
            marked = read_segments(Path(args.segments))
        if args.reference:
            marked = attach_references(marked, read_references(args.reference))
        if args.replay:
            has_gt = bool(gts)
            with open(args.replay) as fh:
                for line in fh:
                    if line.strip():
                        r = json.loads(line)
                        rows.append((r, target_of(gts.get(int(r["frame"])))))
                        moving.append(False)    # a replay line holds no odometry: the poses alone decide
        else:
            from appliance.replay import replay_lines
            settings, pallet = settings_and_pallet(args)
            total = args.limit
            tty = sys.stderr.isatty()
            lines = replay_lines(args.recording, settings, pallet, args.limit, odometry=not args.no_odometry)
            for i, (item, r) in enumerate(lines):
                frame = item if isinstance(item, Frame) else None
                has_gt = has_gt or (frame is not None and frame.ground_truth is not None)
                rows.append((r, target_of(frame.ground_truth if frame is not None else None)))
                odo = frame.odometry if frame is not None else None
                odometry = odometry or odo is not None
                moving.append(is_moving(odo.to_dict() if odo is not None else None))
                if tty and i % 10 == 0:
                    print(f"\revaluate: {i + 1} frames{'' if total is None else f'/{total}'}", end="",
                          file=sys.stderr)
            if tty:
                print(file=sys.stderr)
    except (ConfigError, SourceError, KeyError, ValueError, OSError) as exc:
        print(f"palletd evaluate: {exc}", file=sys.stderr)
        return 1
    lines_only = [r for r, _ in rows]
    still = repeatability(lines_only, marked, moving)
    still["still_detection"]["odometry"] = odometry
    metrics = {**(score(rows) if has_gt else {}), "ground_truth": has_gt, "recording": recording_metrics(lines_only),
               **still}
    if args.json:
        print(json.dumps(metrics))
    else:
        print((table(metrics) + "\n\n" if has_gt else "") + recording_table(metrics))
    return 0
