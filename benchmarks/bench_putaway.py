"""Put-away's cost per frame (issue 20: ≤ 11 ms at 848×480 on one core, in either mode), markdown table on stdout.

    python -m benchmarks.bench_putaway [--short] [--frames N] [--cpu N] [--json FILE] [--against REV]

Frames of the three bay scenes (seeds 4242 and 777, the realistic ``d415-real`` depth model) are rendered first
and not timed; then :meth:`appliance.putaway.stage.PutawayStage.process` runs on each in ``rack`` and in
``volume`` mode, timed as thread CPU time (the loop's own thread, not the wall clock of a shared machine), with
its parts: levelling the frame into points (``cloud``), the beam search (``beam``), the volume check
(``volume``). The process pins itself to one CPU first (:func:`benchmarks.__main__.pin`).

``--against REV``: the beam finder and the volume check of git revision REV (``appliance/putaway/rack.py`` and
``volume.py`` as ``git show`` gives them, imported beside this tree's) run on the same frames, interleaved with
this tree's frame by frame (the order swapped every pass), so that a before/after on a shared machine compares
like with like; the table then has a row per code and mode, and a line saying on how many frames the two codes'
beams and drop-volume results agree in every field (exactly: a cost cut that should not move results is checked
by it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

SCENES = ("bay-empty", "bay-occupied", "bay-debris")
SEEDS = (4242, 777)
TARGET_MS = 11.0


def _stats(ms: list[float]) -> dict[str, float]:
    import numpy as np
    a = np.asarray(ms)
    return {"mean": round(float(a.mean()), 2), "p50": round(float(np.percentile(a, 50)), 2),
            "p95": round(float(np.percentile(a, 95)), 2), "min": round(float(a.min()), 2)}


def run(frames: int) -> dict[str, Any]:
    from appliance.pallet_types import epal
    from appliance.putaway.boxes import drop_box
    from appliance.putaway.stage import PutawayStage
    from appliance.putaway.volume import check_volume
    from appliance.settings import MountSettings, Settings
    from appliance.vehicle import VehicleFrame
    from drivers.simulator import SimulatedD415

    shots = [f for sc in SCENES for seed in SEEDS
             for f in SimulatedD415(sc, seed=seed, n_frames=frames, noise="d415-real")]
    settings = Settings()
    stage = PutawayStage(settings, epal())
    parts: dict[str, list[float]] = {"rack": [], "volume": [], "cloud": [], "beam": [], "volume check": []}
    for f in shots:
        m = f.mount
        vf = VehicleFrame(MountSettings(height_mm=m.height_mm, pitch_deg=m.pitch_deg, roll_deg=m.roll_deg))
        for mode in ("rack", "volume"):
            parts[mode].append(stage.process(f, m, vf, mode).latency_ms)
        t0 = time.thread_time()
        cloud = stage.clouds(f.depth, f.depth_scale_m, f.intrinsics, m, settings.estimator.max_range_mm)
        t1 = time.thread_time()
        beam = stage.finder.find(cloud, vf)
        t2 = time.thread_time()
        parts["cloud"].append((t1 - t0) * 1e3)
        parts["beam"].append((t2 - t1) * 1e3)
        if beam is not None:
            box = drop_box(beam.edge_level, beam.yaw_level_deg, settings.putaway, epal())
            t3 = time.thread_time()
            check_volume(cloud, box, settings.putaway.min_seen_fraction)
            parts["volume check"].append((time.thread_time() - t3) * 1e3)
    w, h = shots[0].intrinsics.width, shots[0].intrinsics.height
    return {"frames": len(shots), "resolution": f"{w}x{h}", "target_ms": TARGET_MS,
            "ms": {k: _stats(v) for k, v in parts.items() if v}}


def _module_at(rev: str, path: str, name: str, tmp: Path) -> Any:
    """The module at ``path`` of git revision ``rev``, imported as ``name`` (its own imports from this tree)."""
    import importlib.util
    import subprocess
    src = subprocess.run(["git", "show", f"{rev}:{path}"], check=True, capture_output=True, text=True).stdout
    file = tmp / f"{name}.py"
    file.write_text(src)
    spec = importlib.util.spec_from_file_location(name, file)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module                      # dataclasses look their module up while it loads
    spec.loader.exec_module(module)
    return module


def run_against(frames: int, rev: str, passes: int = 2) -> dict[str, Any]:
    """Rack and volume mode's thread CPU ms a frame of REV's finder and volume check and of this tree's, on the
    same frames, interleaved (module docstring); one warm-up pass first, not timed."""
    import tempfile

    from appliance.pallet_types import epal
    from appliance.putaway import rack, volume
    from appliance.putaway.boxes import drop_box
    from appliance.putaway.points import CloudMaker
    from appliance.settings import MountSettings, Settings
    from appliance.vehicle import VehicleFrame
    from drivers.simulator import SimulatedD415

    shots = [f for sc in SCENES for seed in SEEDS
             for f in SimulatedD415(sc, seed=seed, n_frames=frames, noise="d415-real")]
    settings = Settings()
    p = settings.putaway
    with tempfile.TemporaryDirectory() as tmp:
        old_rack = _module_at(rev, "appliance/putaway/rack.py", "bench_putaway_rack_at_rev", Path(tmp))
        old_volume = _module_at(rev, "appliance/putaway/volume.py", "bench_putaway_volume_at_rev", Path(tmp))
    codes = {rev: (old_rack.BeamFinder(p, epal()), old_volume.check_volume, CloudMaker()),
             "this tree": (rack.BeamFinder(p, epal()), volume.check_volume, CloudMaker())}
    ms: dict[str, list[float]] = {f"{c} {m}": [] for c in codes for m in ("rack", "volume")}
    outputs: dict[int, dict[str, Any]] = {}
    for k in range(passes + 1):
        for f in shots:
            m = f.mount
            vf = VehicleFrame(MountSettings(height_mm=m.height_mm, pitch_deg=m.pitch_deg, roll_deg=m.roll_deg))
            for code in (list(codes) if k % 2 == 0 else list(codes)[::-1]):
                finder, check, clouds = codes[code]
                t0 = time.thread_time()
                cloud = clouds(f.depth, f.depth_scale_m, f.intrinsics, m, settings.estimator.max_range_mm)
                beam = finder.find(cloud, vf)
                t1 = time.thread_time()
                vol = None
                if beam is not None:
                    vol = check(cloud, drop_box(beam.edge_level, beam.yaw_level_deg, p, epal()), p.min_seen_fraction)
                t2 = time.thread_time()
                if k > 0:
                    ms[f"{code} rack"].append((t1 - t0) * 1e3)
                    ms[f"{code} volume"].append((t2 - t0) * 1e3)
                else:
                    outputs.setdefault(id(f), {})[code] = _fields(beam, vol)
    w, h = shots[0].intrinsics.width, shots[0].intrinsics.height
    same = sum(1 for o in outputs.values() if _equal(*o.values()))
    return {"frames": len(shots), "passes": passes, "resolution": f"{w}x{h}", "target_ms": TARGET_MS,
            "against": rev, "ms": {k: _stats(v) for k, v in ms.items()}, "identical_frames": same}


def _fields(beam: Any, vol: Any) -> dict[str, Any]:
    """Every field of a frame's beam and drop-volume result (None where there is none), for a field-by-field
    comparison of two codes' outputs (the two codes' classes differ, so their dataclass equality cannot be used)."""
    import dataclasses
    return {"beam": None if beam is None else dataclasses.asdict(beam),
            "volume": None if vol is None else dataclasses.asdict(vol)}


def _equal(a: Any, b: Any) -> bool:
    """Exact equality of two _fields() results (arrays element by element and by dtype)."""
    import numpy as np
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype \
            and np.array_equal(a, b)
    return type(a) is type(b) and a == b


def table(result: dict[str, Any]) -> str:
    lines = [f"put-away, {result['frames']} frames of {', '.join(SCENES)} at {result['resolution']} "
             f"(d415-real), thread CPU ms a frame; target ≤ {result['target_ms']:g} ms in either mode", "",
             "| part | mean | p50 | p95 | min | within target |", "|---|---|---|---|---|---|"]
    if "against" in result:
        lines[0] = lines[0].replace(" a frame;", f" a frame, {result['passes']} interleaved passes;")
    for k, s in result["ms"].items():
        ok = ("✓" if s["p95"] <= result["target_ms"] else "✗") if k.split()[-1] in ("rack", "volume") else ""
        lines.append(f"| {k} | {s['mean']:.2f} | {s['p50']:.2f} | {s['p95']:.2f} | {s['min']:.2f} | {ok} |")
    if "identical_frames" in result:
        lines += ["", f"outputs (beam and drop volume, every field) identical to {result['against']}'s on "
                      f"{result['identical_frames']} of {result['frames']} frames"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_putaway", description=__doc__.splitlines()[0])
    ap.add_argument("--short", action="store_true", help="2 frames a scene and seed (smoke run)")
    ap.add_argument("--frames", type=int, help="frames a scene and seed (default 20)")
    ap.add_argument("--cpu", type=int, default=0, help="CPU to pin to (default 0; -1: leave the affinity alone)")
    ap.add_argument("--json", type=Path, help="write the numbers to this file")
    ap.add_argument("--against", metavar="REV", help="also time git revision REV's finder and volume check, "
                                                     "interleaved with this tree's on the same frames")
    args = ap.parse_args(argv)
    from benchmarks.__main__ import pin
    pinned = pin(args.cpu)
    print(f"bench_putaway: {pinned}", file=sys.stderr)
    frames = args.frames or (2 if args.short else 20)
    result = run_against(frames, args.against) if args.against else run(frames)
    result["affinity"] = pinned
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
