"""What several pallet types cost (issue 19): estimator CPU time per frame with three types configured vs one.

    taskset -c 1 python -m benchmarks.bench_types [--short] [--frames 20] [--seed 4242] [--repeats 3]
        [--types epal,epal-long,cp1] [--scenario floor loaded rack pair empty mixed] [--json FILE]
        [--same-slices]

Each frame is a full search (``Estimator.estimate`` with the frame's mount, no tracking seeds, no frame time
budget: the budget would cut the search by wall time and hide the cost) by two estimators built in one process:
the first type of ``--types`` alone and all of them. The two run interleaved, frame by frame, ``--repeats`` times
each, and a frame's time is the smallest of its repeats (thread CPU time, ``time.thread_time``): what the frame
costs, not what the other processes on a shared machine took from it. One markdown row per scenario: the
summed per-frame minima of each configuration, their ratio, and the frames each accepted; the last row sums
every scenario but ``mixed`` (the one type's own scenes, where the other types only add cost), the issue's
target ``RATIO_TARGET``. ``--short`` is the CI smoke run (two frames of two scenarios). ``--same-slices``: the
one type searches the slices of all the types (their depth sized for the widest face, as ``Estimator`` does
for them), so that the ratio is what the per-type steps cost alone, without the deeper slices' share (a
decomposition of the cost, not the issue's baseline).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

#: the issue's target: a frame with three types configured costs at most this many one-type frames
RATIO_TARGET = 1.3
DEFAULT_TYPES = "epal,epal-long,cp1"
DEFAULT_SCENARIOS = ("floor", "loaded", "rack", "pair", "empty", "mixed")


def frames_of(scenario: str, seed: int, n: int) -> list[Any]:
    """``n`` rendered frames of one scenario (the ``d415`` model: cheap to render, what the goldens use)."""
    from drivers.simulator import SimulatedD415

    with SimulatedD415(scenario, seed=seed, n_frames=n, noise="d415") as src:
        return list(src)


def cpu_ms(est: Any, frame: Any) -> tuple[float, Any]:
    """(thread CPU ms of one full search, its measurement)."""
    t0 = time.thread_time()
    m = est.estimate(frame, frame.mount)
    return (time.thread_time() - t0) * 1000.0, m


def run(scenarios: list[str], types: list[str], frames: int, seed: int, repeats: int,
        same_slices: bool = False) -> dict[str, Any]:
    """Every scenario's per-frame minima for one type and for all of ``types`` (see the module docstring)."""
    from appliance.estimator import Estimator, slicing
    from appliance.pallet_types import builtin
    from appliance.settings import EstimatorSettings

    settings = replace(EstimatorSettings(), frame_budget_ms=0.0)
    pallets = [builtin(t) for t in types]
    one_settings = (replace(settings, slice_depth_mm=slicing.fitted_depth_mm(settings, *pallets)) if same_slices
                    else settings)
    one = Estimator(one_settings, pallets=pallets[:1])
    many = Estimator(settings, pallets=pallets)
    rows = []
    for scenario in scenarios:
        shots = frames_of(scenario, seed, frames)
        one.estimate(shots[0], shots[0].mount)            # warm the caches (factor maps, kiss-icp) of both
        many.estimate(shots[0], shots[0].mount)
        t_one, t_many, acc_one, acc_many = [], [], 0, 0
        for f in shots:
            best_one = best_many = float("inf")
            for _ in range(repeats):
                dt, m1 = cpu_ms(one, f)
                best_one = min(best_one, dt)
                dt, m3 = cpu_ms(many, f)
                best_many = min(best_many, dt)
            t_one.append(best_one)
            t_many.append(best_many)
            acc_one += m1.accepted
            acc_many += m3.accepted
        rows.append({"scenario": scenario, "frames": len(shots), "one_ms": round(sum(t_one), 2),
                     "many_ms": round(sum(t_many), 2), "ratio": round(sum(t_many) / max(sum(t_one), 1e-9), 3),
                     "accepted_one": acc_one, "accepted_many": acc_many,
                     "one_ms_per_frame": round(sum(t_one) / len(shots), 2),
                     "many_ms_per_frame": round(sum(t_many) / len(shots), 2)})
    own = [r for r in rows if r["scenario"] != "mixed"]
    total = {"one_ms": round(sum(r["one_ms"] for r in own), 2), "many_ms": round(sum(r["many_ms"] for r in own), 2)}
    total["ratio"] = round(total["many_ms"] / max(total["one_ms"], 1e-9), 3) if own else None
    return {"types": types, "frames": frames, "seed": seed, "repeats": repeats, "rows": rows,
            "own_scenes": total, "target_ratio": RATIO_TARGET, "same_slices": same_slices,
            "slice_depth_mm": {"one": one.settings.slice_depth_mm, "many": many.settings.slice_depth_mm}}


def table(result: dict[str, Any]) -> str:
    """The markdown table of :func:`run`'s result."""
    types = result["types"]
    out = [f"Estimator CPU time per frame (min of {result['repeats']} interleaved repeats, thread time, no frame "
           f"budget, seed {result['seed']}): `{types[0]}` alone vs `{', '.join(types)}` (slices "
           f"{result['slice_depth_mm']['one']:.0f} / {result['slice_depth_mm']['many']:.0f} mm deep).", "",
           f"| scenario | frames | one type ms/frame | {len(types)} types ms/frame | ratio | accepted (one / "
           f"{len(types)}) |", "|---|---:|---:|---:|---:|---:|"]
    for r in result["rows"]:
        out.append(f"| {r['scenario']} | {r['frames']} | {r['one_ms_per_frame']:.2f} | {r['many_ms_per_frame']:.2f} "
                   f"| {r['ratio']:.2f}× | {r['accepted_one']} / {r['accepted_many']} |")
    t = result["own_scenes"]
    if t["ratio"] is not None:
        verdict = "✓" if t["ratio"] <= result["target_ratio"] else "✗"
        out.append(f"| **all but mixed** | | {t['one_ms']:.1f} (sum) | {t['many_ms']:.1f} (sum) | "
                   f"**{t['ratio']:.2f}×** (target ≤ {result['target_ratio']}× {verdict}) | |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_types", description=__doc__.splitlines()[0])
    ap.add_argument("--short", action="store_true", help="CI smoke run: two frames of floor and mixed, one repeat")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=4242)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--types", default=DEFAULT_TYPES, help="comma-separated built-in types, the first alone is the "
                                                           "baseline (default %(default)s)")
    ap.add_argument("--scenario", nargs="+", default=list(DEFAULT_SCENARIOS))
    ap.add_argument("--json", type=Path, help="write the numbers to this file")
    ap.add_argument("--same-slices", action="store_true", help="the one type on the slices of all the types (the "
                                                               "per-type steps' cost alone)")
    args = ap.parse_args(argv)
    types = [t.strip() for t in args.types.split(",") if t.strip()]
    if len(types) < 2:
        ap.error("--types: name at least two types (the first alone is the baseline)")
    if args.short:
        args.frames, args.repeats, args.scenario = 2, 1, ["floor", "mixed"]
    if args.frames < 1 or args.repeats < 1:
        ap.error("--frames and --repeats must be >= 1")
    result = run(args.scenario, types, args.frames, args.seed, args.repeats, args.same_slices)
    print(table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
