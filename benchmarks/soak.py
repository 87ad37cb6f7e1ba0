"""Soak: many simulated frames through the whole appliance with fieldbus clients attached.

What it shows: the loop keeps its deadline, memory does not drift and no file
descriptor leaks while a Modbus client polls at 50 Hz and a CAN node listens.
Short in CI (``--short``), long by hand (the default is the issue's 100 000
frames, about an hour at 30 fps)::

    python -m benchmarks.soak                 # 100 000 frames, paced at 30 fps
    python -m benchmarks.soak --short         # 300 frames, for CI
    python -m benchmarks.soak --frames 5000 --json soak.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import threading
import time
from dataclasses import replace
from typing import Any

import can
from pymodbus.client import ModbusTcpClient

from appliance.appliance import Appliance
from appliance.service import ServiceNotifier
from appliance.settings import CanSettings, ModbusSettings, Settings, SourceSettings
from drivers.simulator import SimulatedD415
from fieldbus.schema import input_register_count

RSS_DRIFT_LIMIT_MB = 5.0
WARMUP_FRAMES = 100
#: the RSS is also sampled every this many frames (``rss_series_mb`` in the JSON): a drift over the limit says
#: nothing of its shape, and a cache filling up (a step, then flat) reads differently from a leak (a slope)
RSS_SAMPLE_FRAMES = 1000


def rss_mb() -> float:
    """Resident set size now (not the peak), from /proc/self/statm."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


class Clients:
    """A Modbus poller at 50 Hz and a CAN listener, each on its own thread."""

    def __init__(self, port: int, channel: str) -> None:
        self.stop = threading.Event()
        self.modbus_reads = self.modbus_errors = self.mixed = self.can_frames = 0
        self.threads = [threading.Thread(target=self._modbus, args=(port,), daemon=True),
                        threading.Thread(target=self._can, args=(channel,), daemon=True)]
        for t in self.threads:
            t.start()

    def _modbus(self, port: int) -> None:
        client = ModbusTcpClient("127.0.0.1", port=port, timeout=1)
        client.connect()
        n = input_register_count()
        while not self.stop.wait(0.02):
            try:
                rr = client.read_input_registers(0, count=n, device_id=1)
                if rr.isError():
                    self.modbus_errors += 1
                    continue
                self.modbus_reads += 1
                self.mixed += rr.registers[0] != rr.registers[n - 1]
            except Exception:
                self.modbus_errors += 1
        client.close()

    def _can(self, channel: str) -> None:
        bus = can.Bus(interface="virtual", channel=channel)
        while not self.stop.is_set():
            if bus.recv(0.1) is not None:
                self.can_frames += 1
        bus.shutdown()

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(5)


def soak(frames: int, fps: float = 30.0, scenario: str = "approach") -> dict[str, Any]:
    settings = replace(Settings(), source=SourceSettings(scenario=scenario, fps=fps),
                       modbus=ModbusSettings(enabled=True, host="127.0.0.1", port=0),
                       can=CanSettings(enabled=True, interface="virtual", channel="palletd-soak"))
    source = SimulatedD415(scenario=scenario, seed=1, fps=fps, realtime=True)
    source.open()
    app = Appliance(settings, source, notifier=ServiceNotifier(environ={}))
    app.start_fieldbus()
    port = next(p.port for p in app.publishers if hasattr(p, "port"))
    clients = Clients(port, "palletd-soak")
    deadline_ms = 1000.0 / fps
    late = 0
    marks: dict[str, float] = {}
    series: list[tuple[int, float]] = []
    process = app._process

    def timed(frame: Any) -> dict[str, Any]:
        nonlocal late
        t = time.perf_counter()
        out = process(frame)
        late += (time.perf_counter() - t) * 1000.0 > deadline_ms
        n = app.loop.stats.frames
        if n == WARMUP_FRAMES:
            marks.update(rss_start_mb=rss_mb(), fds_start=open_fds())
        if n == WARMUP_FRAMES or (n > 0 and n % RSS_SAMPLE_FRAMES == 0):
            series.append((n, round(rss_mb(), 1)))
        return out

    app.loop.process = timed
    t0 = time.monotonic()
    cpu0 = time.process_time()
    app.run(max_frames=frames)
    wall = time.monotonic() - t0
    cpu = time.process_time() - cpu0
    marks.setdefault("rss_start_mb", rss_mb())
    marks.setdefault("fds_start", open_fds())
    rss_end, fds_end = rss_mb(), open_fds()
    clients.close()          # before the servers close, so no client read fails at shutdown
    app.shutdown("soak over")
    source.close()
    s = app.loop.stats
    return {
        "frames_requested": frames, "frames_processed": s.frames, "frames_dropped": s.dropped,
        "frame_errors": s.frame_errors, "missed_deadlines": late, "deadline_ms": round(deadline_ms, 1),
        "wall_s": round(wall, 1), "fps": round(s.frames / wall, 1) if wall else 0.0,
        "cpu_share_of_one_core": round(cpu / wall, 2) if wall else 0.0,
        "rss_start_mb": round(marks["rss_start_mb"], 1), "rss_end_mb": round(rss_end, 1),
        "rss_drift_mb": round(rss_end - marks["rss_start_mb"], 1),
        "rss_series_mb": [[n, mb] for n, mb in series],
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "fds_start": marks["fds_start"], "fds_end": fds_end,
        "modbus_reads": clients.modbus_reads, "modbus_errors": clients.modbus_errors,
        "modbus_mixed_frames": clients.mixed, "can_frames_received": clients.can_frames,
    }


def table(r: dict[str, Any], short: bool) -> str:
    drift_ok = r["rss_drift_mb"] < RSS_DRIFT_LIMIT_MB
    rows = [
        ("frames processed / requested", f"{r['frames_processed']} / {r['frames_requested']}"),
        ("frames dropped (newest wins)", r["frames_dropped"]),
        (f"missed deadlines (> {r['deadline_ms']} ms)", r["missed_deadlines"]),
        ("frame errors", r["frame_errors"]),
        ("wall time / rate", f"{r['wall_s']} s / {r['fps']} fps"),
        ("CPU share of one core", r["cpu_share_of_one_core"]),
        ("RSS after warm-up → end", f"{r['rss_start_mb']} → {r['rss_end_mb']} MB "
                                     f"(drift {r['rss_drift_mb']} MB, limit < {RSS_DRIFT_LIMIT_MB}"
                                     f"{'' if drift_ok else ', EXCEEDED'}{', short run' if short else ''})"),
        ("peak RSS", f"{r['peak_rss_mb']} MB"),
        ("open file descriptors start → end", f"{r['fds_start']} → {r['fds_end']}"),
        ("Modbus reads / errors / mixed frames", f"{r['modbus_reads']} / {r['modbus_errors']} / "
                                                  f"{r['modbus_mixed_frames']}"),
        ("CAN frames received", r["can_frames_received"]),
    ]
    return "| soak | value |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.soak", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=100_000)
    p.add_argument("--short", action="store_true", help=f"{WARMUP_FRAMES + 200} frames, for CI")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--json", help="also write the numbers here")
    args = p.parse_args(argv)
    frames = WARMUP_FRAMES + 200 if args.short else args.frames
    result = soak(frames, args.fps)
    print(table(result, args.short))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
