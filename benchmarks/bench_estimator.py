"""Benchmark of the estimator: per-stage and whole-frame times on simulated 848×480 D415 frames.

Whole pipeline including the PNG decode a recording needs, on one core (run it
under ``taskset -c 0`` to pin it). Stage names follow thesis Table 4.4; the
thesis' Python/Open3D implementation needed 301.7 ms per frame, the issue's
target is a median of 11 ms.

    .venv/bin/python benchmarks/bench_estimator.py [--short] [--scenario floor] [--frames 60]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from appliance.estimator import Estimator
from appliance.pallet_types import builtin
from drivers.base import Frame
from drivers.simulator import SimulatedD415

STAGES = ("Decode", "Level", "Rectangle detection", "Pocket / face best fit", "Rough pose estimation", "Cropping",
          "PCD conversion", "ICP", "Quality")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", action="store_true", help="10 frames, for a quick check")
    ap.add_argument("--scenario", default="floor")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--frames", type=int, default=60)
    args = ap.parse_args(argv)
    n = 10 if args.short else args.frames
    with SimulatedD415(args.scenario, seed=args.seed, n_frames=n) as src:
        frames = list(src)
    pngs = [cv2.imencode(".png", f.depth)[1].tobytes() for f in frames]
    est = Estimator(pallet=builtin("epal-long" if args.scenario == "long" else "epal"))
    est.estimate(frames[0])  # warm caches (template, factor maps, kiss-icp)
    per_stage: dict[str, list[float]] = defaultdict(list)
    totals = []
    accepted = 0
    for f, png in zip(frames, pngs, strict=True):
        t0 = time.perf_counter()
        depth = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
        t1 = time.perf_counter()
        m = est.estimate(Frame(depth, f.depth_scale_m, f.intrinsics, f.timestamp_ms, f.frame_number, f.mount))
        totals.append((time.perf_counter() - t0) * 1000.0)
        per_stage["Decode"].append((t1 - t0) * 1000.0)
        for k in STAGES[1:]:
            per_stage[k].append(m.timings_ms.get(k, 0.0))
        accepted += m.accepted
    print(f"estimator benchmark: {n} frames of {args.scenario!r} seed {args.seed}, 848x480, "
          f"{os.cpu_count()} CPUs visible, accepted {accepted}/{n}")
    print(f"{'stage':26s} {'mean ms':>8s} {'median ms':>10s}")
    for k in STAGES:
        v = per_stage[k]
        print(f"{k:26s} {np.mean(v):8.2f} {np.median(v):10.2f}")
    p95 = np.percentile(totals, 95)
    print(f"{'Total (frame)':26s} {np.mean(totals):8.2f} {np.median(totals):10.2f}   p95 {p95:.2f}")
    print("thesis Table 4.4 total: 301.70 ms; target: median <= 11 ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
