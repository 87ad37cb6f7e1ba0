"""How well the quality gate tells a right pose from a wrong one: Q at the poses palletd accepts and at the same
poses moved by ±50 mm in x, y, z or ±3° in yaw (the false-accept margins), thesis Q beside the sensor-aware one.

    python -m benchmarks.gate_separation [--frames N]

Simulated tuning recordings (floor, rack, loaded, pair; seeds 150, 151; targets within 10 mm / 0.5° of the truth)
and, where ``../shared/data`` has it, the real ToF recording (targets within ±17° yaw). docs/tuning.md quotes a
run of it.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from appliance.estimator import Estimator, quality
from appliance.estimator.level import level_frame, sanitize_depth
from appliance.geometry import PalletPose
from appliance.metrics import pose_error, target_of
from appliance.pallet_types import builtin, custom
from appliance.settings import EstimatorSettings
from benchmarks import REAL_TOF
from drivers.folder import FolderSource
from drivers.simulator import write_recording

TOF = REAL_TOF
MOVES = ((50, 0, 0, 0), (-50, 0, 0, 0), (0, 50, 0, 0), (0, -50, 0, 0), (0, 0, 50, 0), (0, 0, -50, 0),
         (0, 0, 0, 3), (0, 0, 0, -3))


def qualities(est: Estimator, frames: list, good: object) -> tuple[list, list]:
    """(thesis Q, sensor Q) pairs at the right poses and at the moved ones."""
    right, moved = [], []
    for f, mount in frames:
        m = est.estimate(f, mount)
        if m.target is None or m.mount is None or not good(f, m):
            continue
        view = level_frame(sanitize_depth(f.depth, f.depth_scale_m), f.intrinsics, m.mount, floor_known=True)
        p = m.target.pose
        for k, (dx, dy, dz, dyaw) in enumerate(((0, 0, 0, 0), *MOVES)):
            pose = PalletPose(p.x_mm + dx, p.y_mm + dy, p.z_mm + dz, p.yaw_deg + dyaw)
            pts, normals = quality.visible_surface(est.model.template, pose)
            q = quality.measure_quality(pts, view, est.settings.inlier_distance_mm, normals)
            (moved if k else right).append((q.q, q.sensor_q))
    return right, moved


def row(name: str, vals: list) -> str:
    a = np.array(vals)
    cells = [f"{np.percentile(a[:, i], 5):.2f} / {np.median(a[:, i]):.2f} / {np.percentile(a[:, i], 95):.2f} "
             f"({np.mean(a[:, i] > 0.5):.0%})" for i in (0, 1)]
    return f"| {name} ({len(a)}) | {cells[0]} | {cells[1]} |"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=25, help="frames per simulated recording (default 25)")
    args = ap.parse_args(argv)
    print("| poses | thesis Q p5 / p50 / p95 (> 0.5) | sensor Q p5 / p50 / p95 (> 0.5) |\n|---|---|---|")
    est = Estimator(EstimatorSettings(quality_threshold=0.0), builtin("epal"))
    frames = []
    with tempfile.TemporaryDirectory() as tmp:
        for scenario in ("floor", "rack", "loaded", "pair"):
            for seed in (150, 151):
                out = Path(tmp) / f"{scenario}-{seed}"
                write_recording(scenario, args.frames, seed, out)
                with FolderSource(out) as src:
                    frames += [(f, f.mount) for f in src]

    def near_truth(f: object, m: object) -> bool:
        gt = target_of(f.ground_truth)
        if gt is None or m.pallet is None:
            return False
        e, dyaw = pose_error(m.pallet.to_dict(), gt)
        return e < 10.0 and dyaw < 0.5

    right, moved = qualities(est, frames, near_truth)
    print(row("sim, right pose", right))
    print(row("sim, moved", moved))
    if TOF.is_dir():
        pallet = custom("plastic-1000", 1000.0, 150.0, 1200.0, [(0, 100), (440, 560), (900, 1000)], 125.0)
        est = Estimator(EstimatorSettings(max_range_mm=5000.0, quality_threshold=0.0), pallet)
        with FolderSource(TOF) as src:
            frames = [(f, None) for f in src]
        right, moved = qualities(est, frames, lambda f, m: abs(m.target.pose.yaw_deg) < 17.0)
        print(row("ToF, right pose", right))
        print(row("ToF, moved", moved))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
