"""How long the simulated D415 takes per frame, per scenario and resolution (markdown table on stdout).

``palletd run`` drives the simulator live at 30 fps on one core, so a frame
(render + noise) must stay well under 33 ms at 848×480. Columns:

- render: the noise-free ray caster alone (:func:`render_depth_mm`, uncached);
- noise: :func:`apply_d415_noise` on that render;
- read: a whole :meth:`SimulatedD415.read` as the run loop calls it (scene
  draw, render — cached while a sequence stands still —, noise, ground truth).

Usage: ``python benchmarks/bench_simulator.py [--short] [--frames N]``.
Pin to one core for the appliance's budget: ``taskset -c 0 python ...``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from appliance.geometry import d415_intrinsics
from appliance.settings import SCENARIOS
from drivers.simulator import SimulatedD415, apply_d415_noise, render_depth_mm
from drivers.simulator.scenarios import ScenarioPlayer

RESOLUTIONS = ((848, 480), (1280, 720))


def _ms(samples: list[float]) -> str:
    a = np.array(samples) * 1e3
    return f"{a.mean():6.1f} / {np.percentile(a, 99):6.1f}"


def bench(scenario: str, width: int, height: int, frames: int) -> tuple[list[float], list[float], list[float]]:
    """Per-frame seconds of render, noise and a full read for ``frames`` frames (after one warm-up frame)."""
    intr = d415_intrinsics(width, height)
    player = ScenarioPlayer(scenario, 0, intr, 30.0)
    render_s, noise_s, read_s = [], [], []
    for i in range(frames + 1):
        shot = player.shot(i)
        t0 = time.perf_counter()
        depth = render_depth_mm(shot.scene, intr, shot.mount)
        t1 = time.perf_counter()
        apply_d415_noise(depth, intr, player.noise_rng(i))
        t2 = time.perf_counter()
        if i:
            render_s.append(t1 - t0)
            noise_s.append(t2 - t1)
    src = SimulatedD415(scenario, seed=0, width=width, height=height, n_frames=frames + 1)
    with src:
        src.read()
        for _ in range(frames):
            t0 = time.perf_counter()
            src.read()
            read_s.append(time.perf_counter() - t0)
    return render_s, noise_s, read_s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", action="store_true", help="a few frames each (seconds, for CI smoke runs)")
    ap.add_argument("--frames", type=int, default=None, help="frames per scenario and resolution (default 60)")
    args = ap.parse_args(argv)
    frames = args.frames or (4 if args.short else 60)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"simulated D415, {frames} frames per row, {cores} core(s) available; ms per frame, mean / p99\n")
    print("| scenario | resolution | render ms | noise ms | read ms |")
    print("|---|---|---|---|---|")
    for scenario in SCENARIOS:
        for w, h in RESOLUTIONS:
            r, n, t = bench(scenario, w, h, frames)
            print(f"| {scenario} | {w}×{h} | {_ms(r)} | {_ms(n)} | {_ms(t)} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
