"""The frame time budget's worst case: estimator CPU time per frame, every scenario, both D415 noise models.

    taskset -c 1 python -m benchmarks.frame_budget [--frames 25] [--seed 500] [--noise d415 d415-real]
        [--scenario floor ...] [--cache DIR] [--budget-ms 33] [--before-after] [--json FILE]

Each frame is a full search (``Estimator.estimate`` with the frame's mount, no tracking seeds: the worst case a
tracking appliance meets every ``full_search_every``-th frame), timed with process CPU time (``time.process_time``),
which other processes on a shared machine do not inflate the way they inflate wall time. The real ToF recording
(``../shared/data/real-tof-plastic-pallet`` beside the repository, its custom plastic pallet, the floor
estimated) is run as well where it is present. Prints one markdown row per (scenario, noise): frames, median,
p99 and max CPU ms, frames over the budget, the stage that costs most in the slowest frame, and the frames whose
front-view search was cut.
``--before-after`` runs every frame twice, interleaved in one process, without a budget and with it (the rows
then also count the frames whose answer the cut changed).

The frames are rendered once into ``--cache`` (the ``d415-real`` model costs ~100 ms a frame to render), so
before / after runs of the estimator see the same depth.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import REAL_TOF

TOF = REAL_TOF


def frames_of(scenario: str, noise: str, seed: int, n: int, cache: Path) -> list[Any]:
    """The rendered frames of one scenario (from ``cache`` when rendered before)."""
    path = cache / f"{scenario}_{noise}_{seed}_{n}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    from drivers.simulator import SimulatedD415

    with SimulatedD415(scenario, seed=seed, n_frames=n, noise=noise) as src:
        frames = list(src)
    cache.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(frames))
    return frames


def tof_frames() -> list[Any]:
    from drivers.base import FrameError
    from drivers.factory import source_from_spec

    with source_from_spec(str(TOF)) as src:
        return [f for f in src if not isinstance(f, FrameError)]


def run_frames(ests: list[Any], frames: list[Any], estimate_floor: bool = False) -> list[list[dict[str, Any]]]:
    """CPU ms, stage split and result of each frame for each estimator (after one untimed warm-up frame each),
    the estimators interleaved frame by frame so that a change in the machine's load hits them alike."""
    first = frames[0]
    for est in ests:
        est.estimate(first, None if estimate_floor else first.mount)
    rows: list[list[dict[str, Any]]] = [[] for _ in ests]
    for f in frames:
        for est, out in zip(ests, rows, strict=True):
            c0 = time.process_time()
            m = est.estimate(f, None if estimate_floor else f.mount)
            cpu = (time.process_time() - c0) * 1e3
            out.append({"frame": f.frame_number, "cpu_ms": cpu, "reason": m.reason, "accepted": m.accepted,
                        "pallet": None if m.pallet is None else m.pallet.to_dict(), "stages": dict(m.timings_ms),
                        "budget_exhausted": m.budget_exhausted})
    return rows


def summary(name: str, noise: str, rows: list[dict[str, Any]], budget_ms: float) -> dict[str, Any]:
    cpu = np.array([r["cpu_ms"] for r in rows])
    worst = rows[int(np.argmax(cpu))]
    stage, ms = max(worst["stages"].items(), key=lambda kv: kv[1]) if worst["stages"] else ("-", 0.0)
    fv = [r["stages"].get("Front view match", 0.0) for r in rows]
    return {"scenario": name, "noise": noise, "n": len(rows), "median": float(np.median(cpu)),
            "p99": float(np.percentile(cpu, 99)), "max": float(cpu.max()), "over": int((cpu > budget_ms).sum()),
            "worst_stage": stage, "worst_stage_ms": ms, "front_view_max": float(max(fv)),
            "front_view_frames": sum(1 for v in fv if v > 0), "cut": sum(r["budget_exhausted"] for r in rows),
            "accepted": sum(r["accepted"] for r in rows)}


def main(argv: list[str] | None = None) -> int:
    import cv2

    from appliance.estimator import Estimator
    from appliance.pallet_types import builtin, custom
    from appliance.settings import SCENARIOS, EstimatorSettings

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=25)
    ap.add_argument("--seed", type=int, default=500)
    ap.add_argument("--noise", nargs="+", default=["d415", "d415-real"])
    ap.add_argument("--scenario", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/palletd-frame-budget"))
    ap.add_argument("--budget-ms", type=float, default=None, help="frame_budget_ms (default: the setting's)")
    ap.add_argument("--no-tof", action="store_true")
    ap.add_argument("--before-after", action="store_true", help="also run every frame without a budget")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    base = EstimatorSettings()
    if args.budget_ms is not None:
        base = replace(base, frame_budget_ms=args.budget_ms)
    limit = base.frame_budget_ms or 33.0
    # --before-after: the same frames without a budget ("before") and with it, interleaved in this process
    variants = [("no budget", replace(base, frame_budget_ms=0.0)), (f"{base.frame_budget_ms:g} ms", base)]
    variants = variants if args.before_after else variants[1:]
    out, every = [], {}
    print("| scenario | noise | budget | frames | accepted | median ms | p99 ms | max ms | > budget "
          "| slowest frame's top stage | front view: frames, max ms | cut | other pose |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|")

    def show(s: dict[str, Any]) -> None:
        print(f"| {s['scenario']} | {s['noise']} | {s['budget']} | {s['n']} | {s['accepted']} | {s['median']:.1f} | "
              f"{s['p99']:.1f} | {s['max']:.1f} | {s['over']} | {s['worst_stage']} {s['worst_stage_ms']:.1f} | "
              f"{s['front_view_frames']}, {s['front_view_max']:.1f} | {s['cut']} | {s['changed']} |", flush=True)

    def report(name: str, noise: str, key: str, rows: list[list[dict[str, Any]]]) -> None:
        for (label, _), r in zip(variants, rows, strict=True):
            every[f"{key}/{label}"] = r
            s = summary(name, noise, r, limit)
            # frames whose answer differs from the first variant's (reason or pose): what the cut cost
            s["changed"] = sum(a["reason"] != b["reason"] or a["pallet"] != b["pallet"]
                               for a, b in zip(rows[0], r, strict=True))
            out.append({**s, "budget": label})
            show(out[-1])

    for noise in args.noise:
        for sc in args.scenario:
            frames = frames_of(sc, noise, args.seed, args.frames, args.cache)
            pallet = builtin("epal-long" if sc == "long" else "epal")
            report(sc, noise, f"{sc}/{noise}", run_frames([Estimator(v, pallet) for _, v in variants], frames))
    if not args.no_tof and TOF.exists():
        pallet = custom("plastic-1000", 1000.0, 150.0, 1200.0, [(0, 100), (440, 560), (900, 1000)], 125.0)
        ests = [Estimator(replace(v, max_range_mm=5000.0), pallet) for _, v in variants]
        report("real ToF 176×132", "-", "tof", run_frames(ests, tof_frames(), estimate_floor=True))
    if args.json:
        args.json.write_text(json.dumps({"summary": out, "frames": every}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
