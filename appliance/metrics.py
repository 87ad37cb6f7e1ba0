"""Scoring replay lines against ground truth: the metrics ``palletd evaluate`` prints.

Library code, so that the accuracy benchmark, the live-loop benchmark and the
tests score with exactly the function the command uses, from replay lines and
ground-truth targets, without building an ``argparse.Namespace``.

Every metric is over (replay line, ground-truth target or None) pairs, in the
camera optical frame: found and accepted rates over frames with a target,
position and yaw error percentiles of accepted frames, false accepts (> 50 mm
or > 3°, the issue's definition), accepts on frames without a pallet, latency
percentiles. An accepted pose that is right for another pallet in view (not
the target) counts as ``other_pallet_chosen`` (a selection miss), not as a
false accept, and stays out of the error percentiles;
``false_accepts_incl_wrong_pallet`` is the sum of the two (issue 16's false
accept: > 50 mm or > 3°, or the wrong pallet as target), and the yaw p95 is
also given up to and beyond 2.5 m (``yaw_p95_by_distance_deg``). The tracked
output is scored too: its error percentiles, raw vs tracked per distance band, the
spread of the height error, confirmed tracks on frames without a pallet.

A real recording has no ground truth, so :func:`recording_metrics` and :func:`repeatability` give what can be
measured without it: found/accepted rates over all frames, latency, the reasons histogram, and per still segment
(marked in the recording, or found by :func:`detect_still` from the poses) the spread of the pose, and its error
against a hand-measured reference pose where there is one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

#: an accepted pose this far from the truth (or FALSE_ACCEPT_DEG off in yaw) is a false accept (the issue's words)
FALSE_ACCEPT_MM = 50.0
FALSE_ACCEPT_DEG = 3.0
#: truth z (camera frame, mm) up to which the warehouse scenarios' yaw target is the tighter one (issue 16: p95
#: ≤ 0.5° up to 2.5 m, ≤ 1.0° beyond, where a face is fewer pixels)
YAW_SPLIT_MM = 2500.0
#: distance bands (truth z in the camera frame, mm) for raw vs tracked error
BANDS_MM = ((1000.0, 1700.0), (1700.0, 2400.0), (2400.0, 3300.0))


def target_of(gt: dict[str, Any] | None) -> dict[str, Any] | None:
    """The target pallet of a ground-truth line, with the other pallets in view under ``others``."""
    if not gt:
        return None
    pallets = gt.get("pallets", [])
    target = next((p for p in pallets if p.get("target")), None)
    return None if target is None else {**target, "others": [p for p in pallets if not p.get("target")]}


def pose_error(p: dict[str, float], t: dict[str, float]) -> tuple[float, float]:
    """(position error mm, yaw error °) of a pose against the truth, both camera frame; the yaw difference is
    wrapped to ±180° so a pose either side of ±180° is not counted as a 360° miss."""
    e = math.dist((p["x_mm"], p["y_mm"], p["z_mm"]), (t["x_mm"], t["y_mm"], t["z_mm"]))
    return e, abs((p["yaw_deg"] - t["yaw_deg"] + 180.0) % 360.0 - 180.0)


def score(rows: list[tuple[dict[str, Any], dict[str, Any] | None]]) -> dict[str, Any]:
    """Metrics over (replay line, ground-truth target or None) pairs."""
    with_target = [(r, t) for r, t in rows if t is not None]
    empty = [r for r, t in rows if t is None]
    pos, yaw, false, other = [], [], 0, 0
    yaw_near, yaw_far = [], []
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
            (yaw_near if t["z_mm"] <= YAW_SPLIT_MM else yaw_far).append(dy)
    lat = [r["latency_ms"] for r in (r for r, _ in rows) if r.get("latency_ms")]

    def pct(v: list[float], q: float) -> float | None:
        return round(float(np.percentile(v, q)), 3) if v else None

    n = len(with_target)
    tracked = _tracked_metrics(with_target, empty, pct)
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
        # the issue-16 count: every accepted pose that is not the target's, a wrong pose or the wrong pallet
        "false_accepts_incl_wrong_pallet": false + other,
        "yaw_p95_by_distance_deg": {"split_mm": YAW_SPLIT_MM, "near": pct(yaw_near, 95), "near_frames": len(yaw_near),
                                    "far": pct(yaw_far, 95), "far_frames": len(yaw_far)},
        "accepts_on_empty": sum(bool(r["accepted"]) for r in empty),
        "latency_ms": {"p50": pct(lat, 50), "p95": pct(lat, 95), "p99": pct(lat, 99), "max": pct(lat, 100)},
        "reasons": dict(sorted(reasons.items())),
        **tracked,
        **type_metrics(with_target),
    }


def type_metrics(with_target: list[tuple[dict[str, Any], dict[str, Any]]]) -> dict[str, Any]:
    """Whether the pallet type is reported right (issue 19): ``type_right_rate`` over the accepted frames whose
    pose is a true pallet's (the target's, or another's: a selection miss still names a type), the share naming
    that pallet's type; ``tracked_type_right_rate`` the same for the tracked target's type (frames with a tracked
    pose on the true target); ``type_wrong_not_unclear`` counts the judged frames naming another type without
    saying ``type_unclear``; ``tracked_type_changes`` counts frames whose tracked type differs from the frame
    before's while the target stayed tracked (a flip-flop of a confirmed track). None where the truth or the
    replay names no type (older recordings and replays)."""
    right = judged = t_right = t_judged = changes = wrong_clear = 0
    last: str | None = None
    for r, t in with_target:
        if r["accepted"] and r.get("pallet") is not None and "pallet_type" in r:
            true = _matching_pallet(r["pallet"], [t, *t.get("others", [])])
            if true is not None and true.get("type"):
                judged += 1
                right += r["pallet_type"] == true["type"]
                wrong_clear += r["pallet_type"] != true["type"] and not r.get("type_unclear")
        kept = r.get("tracked_type")
        if kept is not None and r.get("tracked") and t.get("type"):
            e, dy = pose_error(r["tracked"], t)
            if e <= FALSE_ACCEPT_MM and dy <= FALSE_ACCEPT_DEG:
                t_judged += 1
                t_right += kept == t["type"]
        if kept is not None and last is not None and kept != last:
            changes += 1
        last = kept
    return {"type_right_rate": round(right / judged, 4) if judged else None, "type_judged_frames": judged,
            "type_wrong_not_unclear": wrong_clear,
            "tracked_type_right_rate": round(t_right / t_judged, 4) if t_judged else None,
            "tracked_type_changes": changes}


def _matching_pallet(pose: dict[str, float], pallets: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The true pallet a reported pose is (within the false-accept limits; the nearest), or None."""
    near = [(pose_error(pose, p)[0], k) for k, p in enumerate(pallets)
            if (err := pose_error(pose, p))[0] <= FALSE_ACCEPT_MM and err[1] <= FALSE_ACCEPT_DEG]
    return pallets[min(near)[1]] if near else None


def _tracked_metrics(with_target: list[tuple[dict[str, Any], dict[str, Any]]], empty: list[dict[str, Any]],
                     pct: Callable[[list[float], float], float | None]) -> dict[str, Any]:
    """The tracker's output against the truth: error percentiles, per distance band next to the raw
    measurement's, the spread of the height error, and confirmed tracks on frames without a pallet."""
    def errors(key: str, lo: float = -math.inf, hi: float = math.inf) -> tuple[list[float], list[float]]:
        pos, yaw = [], []
        for r, t in with_target:
            p = r.get(key)
            if p and (key != "pallet" or r["accepted"]) and lo <= t["z_mm"] < hi:
                e, dy = pose_error(p, t)
                if e <= FALSE_ACCEPT_MM and dy <= FALSE_ACCEPT_DEG:   # selection misses are counted above
                    pos.append(e)
                    yaw.append(dy)
        return pos, yaw

    pos, yaw = errors("tracked")
    bands = []
    for lo, hi in BANDS_MM:
        rp, ry = errors("pallet", lo, hi)
        tp, ty = errors("tracked", lo, hi)
        bands.append({"from_mm": lo, "to_mm": hi, "raw_frames": len(rp), "tracked_frames": len(tp),
                      "raw_position_p95_mm": pct(rp, 95), "tracked_position_p95_mm": pct(tp, 95),
                      "raw_yaw_p95_deg": pct(ry, 95), "tracked_yaw_p95_deg": pct(ty, 95)})

    def height_sd(key: str) -> float | None:
        e = [r[key]["y_mm"] - t["y_mm"] for r, t in with_target if r.get(key) and (key != "pallet" or r["accepted"])]
        return round(float(np.std(e)), 3) if len(e) > 1 else None

    n = len(with_target)
    return {
        "tracked_rate": round(sum(r.get("tracked") is not None for r, _ in with_target) / n, 4) if n else None,
        "tracked_position_error_mm": {"p50": pct(pos, 50), "p95": pct(pos, 95), "max": pct(pos, 100)},
        "tracked_yaw_error_deg": {"p50": pct(yaw, 50), "p95": pct(yaw, 95), "max": pct(yaw, 100)},
        "height_error_sd_mm": {"raw": height_sd("pallet"), "tracked": height_sd("tracked")},
        "tracked_on_empty": sum(r.get("tracked") is not None for r in empty),
        "bands": bands,
    }


# --- recordings without ground truth: rates, latency, reasons, static repeatability ----------------------------------

#: a detected still segment has at least this many accepted poses: fewer give no spread worth quoting (the std of
#: 4 samples is uncertain by ±40 %), and the more frames the band must hold, the slower a moving vehicle must be to
#: pass for still (25 mm over 4 frame steps: 6 mm a frame, 0.19 m/s at 30 fps)
STILL_MIN_FRAMES = 5
#: every accepted pose of a detected still segment lies within a box this wide (max − min) on x, y and z (camera
#: frame): twice the widest still spread measured on real frames (12.3 mm sideways, the ToF recording's group
#: 10-15 at 16 mm a pixel), under one frame step of a 1 m/s approach at 30 fps (33 mm)
STILL_BAND_MM = 25.0
#: ... and within this yaw band (max − min): 4x the real still spread (0.23°), exceeded within 5 frames by a vehicle
#: turning at 7.5°/s at 30 fps
STILL_BAND_DEG = 1.0
#: at most this many frames in a row without an accepted pose inside a segment (a rejection in a still period does
#: not end it; they count as frames of it, not as accepted)
STILL_MAX_GAP = 2
#: a frame whose recorded odometry exceeds either is moving, never still, whatever its pose says (the pose band
#: alone would take a creep under 6 mm a frame for still)
MOVING_SPEED_MM_S = 10.0
MOVING_YAW_RATE_DEG_S = 0.5
#: the pose keys of a replay line's ``pallet`` that the repeatability is over (camera frame)
POSE_KEYS = ("x_mm", "y_mm", "z_mm", "yaw_deg")


def _pct(v: list[float], q: float) -> float | None:
    return round(float(np.percentile(v, q)), 3) if v else None


def recording_metrics(lines: list[dict[str, Any]]) -> dict[str, Any]:
    """What needs no ground truth, over every frame: found/accepted counts and rates (all frames are the
    denominator, as nothing says which frames hold a pallet), latency percentiles, the reasons histogram and, for
    each reason a frame was not accepted for, its frames (what a commissioning engineer opens with ``palletd
    inspect --frame N`` next)."""
    n = len(lines)
    found = sum(bool(r["found"]) for r in lines)
    accepted = sum(bool(r["accepted"]) for r in lines)
    lat = [r["latency_ms"] for r in lines if r.get("latency_ms")]
    reasons: dict[str, int] = {}
    rejected: dict[str, list[int]] = {}
    for r in lines:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
        if not r["accepted"]:
            rejected.setdefault(r["reason"], []).append(r["frame"])
    return {"frames": n, "found": found, "accepted": accepted,
            "found_rate": round(found / n, 4) if n else None, "accepted_rate": round(accepted / n, 4) if n else None,
            "latency_ms": {"p50": _pct(lat, 50), "p95": _pct(lat, 95), "p99": _pct(lat, 99), "max": _pct(lat, 100)},
            "reasons": dict(sorted(reasons.items())), "not_accepted_frames": dict(sorted(rejected.items()))}


def is_moving(odometry: dict[str, float] | None) -> bool:
    """Whether a frame's recorded odometry says the vehicle moves (None: unknown, judged by the poses alone)."""
    return odometry is not None and (abs(odometry["speed_mm_s"]) > MOVING_SPEED_MM_S
                                     or abs(odometry["yaw_rate_deg_s"]) > MOVING_YAW_RATE_DEG_S)


def _pose(r: dict[str, Any], yaw0: float | None = None) -> np.ndarray:
    """x, y, z, yaw of an accepted line; yaw unwrapped next to ``yaw0`` so a segment at ±180° is not 360° wide."""
    p = r["pallet"]
    yaw = p["yaw_deg"] if yaw0 is None else yaw0 + (p["yaw_deg"] - yaw0 + 180.0) % 360.0 - 180.0
    return np.array([p["x_mm"], p["y_mm"], p["z_mm"], yaw], float)


def detect_still(lines: list[dict[str, Any]], moving: list[bool] | None = None, exclude: set[int] | None = None,
                 min_frames: int = STILL_MIN_FRAMES, band_mm: float = STILL_BAND_MM, band_deg: float = STILL_BAND_DEG,
                 max_gap: int = STILL_MAX_GAP) -> list[tuple[int, int]]:
    """Still segments found from the poses: (first, last) indices into ``lines``, inclusive, each ending on an
    accepted line.

    From the earliest accepted line, a segment grows over the following lines while every accepted pose stays in
    a box ``band_mm`` wide on x, y, z and ``band_deg`` in yaw, with at most ``max_gap`` unaccepted lines in a row;
    a moving line (``moving``, from odometry) or an excluded index (a marked segment's) ends it. It is kept with
    at least ``min_frames`` accepted poses, and the search goes on after it; otherwise it starts again one line
    later. A box, not a ball around a running mean: the reported spread is max − min, so a detected segment never
    holds a pose that would stretch it past the band, and a slow drift cannot walk a mean along.
    """
    n = len(lines)
    moving = moving or [False] * n
    exclude = exclude or set()

    def usable(k: int) -> bool:
        return bool(lines[k]["accepted"]) and lines[k].get("pallet") is not None

    out: list[tuple[int, int]] = []
    i = 0
    while i < n:
        if not usable(i) or moving[i] or i in exclude:
            i += 1
            continue
        yaw0 = lines[i]["pallet"]["yaw_deg"]
        lo = hi = _pose(lines[i], yaw0)
        last, count, gap, j = i, 1, 0, i + 1
        while j < n and not moving[j] and j not in exclude:
            if not usable(j):
                gap += 1
                if gap > max_gap:
                    break
            else:
                p = _pose(lines[j], yaw0)
                nlo, nhi = np.minimum(lo, p), np.maximum(hi, p)
                if (nhi - nlo)[:3].max() > band_mm or nhi[3] - nlo[3] > band_deg:
                    break
                lo, hi, last, count, gap = nlo, nhi, j, count + 1, 0
            j += 1
        if count >= min_frames:
            out.append((i, last))
            i = last + 1
        else:
            i += 1
    return out


def _members(seg: dict[str, Any], lines: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The lines of a segment: exactly its ``frames`` where listed, else every frame from first to last."""
    if seg.get("frames") is not None:
        want = set(seg["frames"])
        return [r for r in lines if int(r["frame"]) in want]
    return [r for r in lines if seg["first"] <= int(r["frame"]) <= seg["last"]]


def segment_metrics(seg: dict[str, Any], lines: list[dict[str, Any]]) -> dict[str, Any]:
    """One still segment: its frames, found and accepted counts, the mean accepted pose, the spread (max − min
    and sample std) of x, y, z (mm, camera frame) and yaw (°), and against a ``reference`` pose where it has
    one the position and yaw error of its accepted poses (mean and max) and their mean offset per axis."""
    rows = _members(seg, lines)
    acc = [r for r in rows if r["accepted"] and r.get("pallet") is not None]
    out: dict[str, Any] = {"segment": seg["segment"], "source": seg["source"], "first": seg["first"],
                           "last": seg["last"], "frames": len(rows), "found": sum(bool(r["found"]) for r in rows),
                           "accepted": len(acc), "mean": None, "spread": None,
                           "reference": seg.get("reference"), "error": None}
    if not acc:
        return out
    yaw0 = acc[0]["pallet"]["yaw_deg"]
    poses = np.array([_pose(r, yaw0) for r in acc])
    mean = poses.mean(axis=0)
    out["mean"] = {k: round(float(v), 3) for k, v in zip(POSE_KEYS, mean, strict=True)}
    out["spread"] = {k: {"range": round(float(poses[:, i].max() - poses[:, i].min()), 3),
                         "std": round(float(poses[:, i].std(ddof=1)), 3) if len(acc) > 1 else None}
                     for i, k in enumerate(POSE_KEYS)}
    ref = seg.get("reference")
    if ref is not None:
        errs = [pose_error(r["pallet"], ref) for r in acc]
        pos, yaw = [e for e, _ in errs], [d for _, d in errs]
        bias = mean[:3] - np.array([ref[k] for k in POSE_KEYS[:3]])
        dyaw = (mean[3] - ref["yaw_deg"] + 180.0) % 360.0 - 180.0
        out["error"] = {"position_mm": {"mean": round(float(np.mean(pos)), 3), "max": round(float(max(pos)), 3)},
                        "yaw_deg": {"mean": round(float(np.mean(yaw)), 3), "max": round(float(max(yaw)), 3)},
                        "offset": {**{k: round(float(v), 3) for k, v in zip(POSE_KEYS[:3], bias, strict=True)},
                                   "yaw_deg": round(float(dyaw), 3)}}
    return out


def attach_references(marked: list[dict[str, Any]], references: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The marked segments with ``--reference`` poses attached: a reference naming a marked segment gives it its
    reference; one with ``first``/``last`` that names none is a marked segment of its own (so a hand measurement of
    "frames 20-27" needs no other marking). ValueError for a reference that names no segment and gives no frames,
    since it would silently score nothing."""
    out = [dict(s) for s in marked]
    for ref in references:
        seg = next((s for s in out if s["segment"] == ref["segment"]), None)
        if seg is not None:
            seg["reference"] = ref["pose"]
        elif ref.get("first") is not None:
            out.append({"segment": ref["segment"], "first": ref["first"], "last": ref["last"], "frames": None,
                        "reference": ref["pose"]})
        else:
            raise ValueError(f"reference {ref['segment']!r} names no marked segment and gives no 'frames'")
    return out


def repeatability(lines: list[dict[str, Any]], marked: list[dict[str, Any]] | None = None,
                  moving: list[bool] | None = None) -> dict[str, Any]:
    """The still segments of a recording and each one's metrics (:func:`segment_metrics`): the marked ones as
    given (source ``marked``), and those :func:`detect_still` finds among the other frames (source
    ``detected``, named ``still FIRST-LAST``), in frame order, with the detection's parameters."""
    segs = [{**s, "source": "marked"} for s in marked or []]
    taken = {id(r) for s in segs for r in _members(s, lines)}
    exclude = {k for k, r in enumerate(lines) if id(r) in taken}
    for a, b in detect_still(lines, moving, exclude):
        first, last = int(lines[a]["frame"]), int(lines[b]["frame"])
        segs.append({"segment": f"still {first}-{last}", "source": "detected", "first": first, "last": last,
                     "frames": [int(r["frame"]) for r in lines[a:b + 1]], "reference": None})
    segs.sort(key=lambda s: (s["first"], s["last"]))
    return {"segments": [segment_metrics(s, lines) for s in segs],
            "still_detection": {"min_frames": STILL_MIN_FRAMES, "band_mm": STILL_BAND_MM, "band_deg": STILL_BAND_DEG,
                                "max_gap": STILL_MAX_GAP, "moving_speed_mm_s": MOVING_SPEED_MM_S,
                                "moving_yaw_rate_deg_s": MOVING_YAW_RATE_DEG_S}}
