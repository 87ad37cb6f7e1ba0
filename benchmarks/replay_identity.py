"""Bit identity of a behaviour-preserving change: every candidate of a fixed set of recordings, compared bit for bit.

    python -m benchmarks.replay_identity write OUT.jsonl [--workdir DIR]    # replay with this tree's code
    python -m benchmarks.replay_identity compare BEFORE.jsonl AFTER.jsonl

The golden replays (tests/golden) compare the published lines within a tolerance; a refactor or a compiled kernel
that claims "same arithmetic" should show it exactly. ``write`` replays 18 simulated recordings (9 scenarios ×
seeds 150, 151, 25 frames, rendered once into ``--workdir``) and, where ``../shared/data`` has it, the real ToF
recording through the Pipeline (frame time budget off: the result must not depend on the machine's load), and
writes one line per frame: the replay line (without its latency) and every candidate's rough, registered and
final pose, quality, pockets and ROI, floats as their exact hex. ``compare`` names the first lines that differ
and which keys. Run ``write`` on the commit before and after the change, on the same machine and CPU affinity
(numpy's threaded reductions round differently with another number of cores).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

from benchmarks import REAL_TOF

REPO = Path(__file__).resolve().parents[1]
TOF = REAL_TOF
SETS = [(s, seed, 25) for s in ("floor", "loaded", "rack", "pair", "long", "approach", "rack-approach", "still",
                                "empty") for seed in (150, 151)]
#: keys of the replay line that are the machine's, not the estimator's
VOLATILE = ("latency_ms",)


def _pose(p: Any) -> list[str] | None:
    return None if p is None else [float(v).hex() for v in (p.x_mm, p.y_mm, p.z_mm, p.yaw_deg)]


def _candidate(c: Any) -> dict[str, Any]:
    pair = None if c.pair is None else [repr(c.pair.left), repr(c.pair.right), repr(c.pair.score)]
    return {"rough": _pose(c.rough), "face_pose": _pose(c.face_pose), "pose": _pose(c.pose), "reason": c.reason,
            "quality": repr(c.quality), "pair": pair, "roi": [int(v) for v in c.roi],
            "face_points": int(c.face_points), "face_sigma": float(c.face_sigma_mm).hex()}


def write(out: Path, workdir: Path) -> int:
    from appliance.config import resolve_pallet_type
    from appliance.pallet_types import custom
    from appliance.pipeline import Pipeline
    from appliance.settings import Settings
    from drivers.base import FrameError
    from drivers.factory import source_from_spec
    from drivers.simulator import write_recording

    jobs: list[tuple[str, Path, bool]] = []
    for scenario, seed, frames in SETS:
        rec = workdir / f"{scenario}-{seed}"
        if not (rec / "camera.json").exists():
            write_recording(scenario, frames, seed, rec)
        jobs.append((rec.name, rec, False))
    if TOF.is_dir():
        jobs.append(("tof", TOF, True))
    with out.open("w") as fh:
        for name, path, tof in jobs:
            settings = Settings()
            estimator = replace(settings.estimator, frame_budget_ms=0.0)
            if tof:   # the config its README describes
                pallet = custom("plastic-1000", 1000.0, 150.0, 1200.0, [(0, 100), (440, 560), (900, 1000)], 125.0)
                settings = replace(settings, mount=replace(settings.mount, estimate_floor=True),
                                   estimator=replace(estimator, max_range_mm=5000.0))
            else:
                settings = replace(settings, estimator=estimator)
                pallet = resolve_pallet_type(settings.pallet)
            pipeline = Pipeline(settings, pallet)
            with source_from_spec(str(path)) as src:
                for item in src:
                    if isinstance(item, FrameError):
                        fh.write(json.dumps({"rec": name, "error": item.message}) + "\n")
                        continue
                    res = pipeline.process(item)
                    line = {k: v for k, v in res.record().items() if k not in VOLATILE}
                    line["rec"] = name
                    line["all_candidates"] = [_candidate(c) for c in res.measurement.candidates]
                    line["target"] = None if res.measurement.target is None else _candidate(res.measurement.target)
                    fh.write(json.dumps(line, sort_keys=True) + "\n")
    print(f"wrote {out} ({len(jobs)} recordings)")
    return 0


def compare(before: Path, after: Path) -> int:
    a, b = before.read_text().splitlines(), after.read_text().splitlines()
    differ = [i for i, (x, y) in enumerate(zip(a, b, strict=False)) if x != y]
    for i in differ[:5]:
        x, y = json.loads(a[i]), json.loads(b[i])
        keys = sorted(k for k in set(x) | set(y) if x.get(k) != y.get(k))
        print(f"line {i} ({x.get('rec')} frame {x.get('frame')}): differs in {keys}")
    if len(a) != len(b):
        print(f"{len(a)} lines before, {len(b)} after")
    same = not differ and len(a) == len(b)
    print("IDENTICAL" if same else f"{len(differ)} of {len(a)} lines differ")
    return 0 if same else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write")
    w.add_argument("out", type=Path)
    w.add_argument("--workdir", type=Path, help="keep the simulated recordings here (default: a temporary folder)")
    c = sub.add_parser("compare")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    args = ap.parse_args(argv)
    if args.cmd == "compare":
        return compare(args.before, args.after)
    if args.workdir is not None:
        args.workdir.mkdir(parents=True, exist_ok=True)
        return write(args.out, args.workdir)
    with tempfile.TemporaryDirectory(prefix="palletd-identity-") as tmp:
        return write(args.out, Path(tmp))


if __name__ == "__main__":
    sys.exit(main())
