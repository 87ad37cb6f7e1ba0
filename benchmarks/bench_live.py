"""The live loop on a continuous drive: the whole per-frame chain (estimate → track → flags) on the approach.

The per-frame tables score independent frames, each a new scene; a vehicle's
camera sees one scene going on, where the tracker knows where the pallets are
and the estimator registers them from their predicted poses without searching
the depth slices (tracking frames, all slices every ``[tracking]
full_search_every``-th frame). This runs the same approach frames through
:class:`appliance.pipeline.Pipeline` twice, always searching everything and
tracking, and reports time per frame and the tracked accuracy of each,
measured in one process on one core.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

from benchmarks.bench_pipeline import stats

SCENARIO = "approach"


def run(frames: int, seed: int, width: int = 848, height: int = 480) -> dict[str, Any]:
    """Both searches over ``frames`` approach frames (rendered first, outside the timing)."""
    import cv2

    from appliance.commands.evaluate import score, target_of
    from appliance.pallet_types import epal
    from appliance.pipeline import Pipeline
    from appliance.settings import Settings
    from drivers.simulator import SimulatedD415

    cv2.setNumThreads(1)
    with SimulatedD415(SCENARIO, seed=seed, n_frames=frames, width=width, height=height) as src:
        shots = list(src)
    out: dict[str, Any] = {"scenario": SCENARIO, "seed": seed, "frames": len(shots),
                           "resolution": f"{width}x{height}"}
    for name, every in (("full", 0), ("tracking", Settings().tracking.full_search_every)):
        st = Settings()
        pipe = Pipeline(dataclasses.replace(st, tracking=dataclasses.replace(st.tracking, full_search_every=every)),
                        epal())
        times, rows = [], []
        for f in shots:
            t0 = time.perf_counter()
            r = pipe.process(f)
            times.append((time.perf_counter() - t0) * 1e3)
            rows.append((r.record(), target_of(f.ground_truth)))
        m = score(rows)
        out[name] = {"full_search_every": every, "time_ms": stats(times), "accepted_rate": m["accepted_rate"],
                     "tracked_rate": m["tracked_rate"],
                     "tracked_position_p95_mm": m["tracked_position_error_mm"]["p95"],
                     "tracked_yaw_p95_deg": m["tracked_yaw_error_deg"]["p95"]}
    f, g = out["full"]["time_ms"]["median"], out["tracking"]["time_ms"]["median"]
    out["median_ratio"] = f / g if f and g else None
    return out


def table(live: dict[str, Any] | None) -> list[str]:
    """The markdown table of :func:`run`'s result (empty when the run had none)."""
    if not live:
        return []

    def f(v: float | None, digits: int = 2) -> str:
        return "—" if v is None else f"{v:.{digits}f}"

    lines = [f"### Live loop on a continuous drive ({live['scenario']}, {live['frames']} frames, seed "
             f"{live['seed']}, {live['resolution']}: estimate → track → flags per frame)", "",
             "| search | ms mean / median / p99 | accepted | tracked | tracked position / yaw p95 |",
             "|---|---:|---:|---:|---:|"]
    for name in ("full", "tracking"):
        r = live[name]
        t = r["time_ms"]
        label = "every slice, every frame" if name == "full" else \
            f"tracking: from the tracks' predictions, all slices every {r['full_search_every']}th frame"
        lines.append(f"| {label} | {f(t['mean'])} / {f(t['median'])} / {f(t['p99'])} | "
                     f"{f(100 * (r['accepted_rate'] or 0), 1)} % | {f(100 * (r['tracked_rate'] or 0), 1)} % | "
                     f"{f(r['tracked_position_p95_mm'])} mm / {f(r['tracked_yaw_p95_deg'], 3)}° |")
    lines += ["", f"Median full / tracking: {f(live.get('median_ratio'))}×, same frames, same process.", ""]
    return lines
