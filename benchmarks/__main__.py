"""``make bench``: palletd per stage against the thesis' Table 4.4 and two full-frame ICP baselines.

    python -m benchmarks [--short] [--json FILE] [--frames N] [--realtime-s S] [--cpu N]

Prints the markdown tables on stdout (progress on stderr) and writes every
number plus the machine's description to ``--json FILE``. ``--short`` is the
smoke run CI uses (a few frames per configuration, well under 30 s); its
numbers are indicative only. ``docs/performance.md`` is rendered from the JSON
of a full run: ``python -m benchmarks.render docs/performance.md --from FILE``.

One core: before numpy, OpenCV or Open3D are imported the process pins itself
to one CPU (``sched_setaffinity``, what ``taskset -c N`` does; the workers
inherit it) and limits the OpenMP/BLAS pools to one thread. ``--cpu -1``
leaves the affinity alone (for a run already under ``taskset``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def pin(cpu: int) -> str:
    """Pin this process (and the workers it starts) to one CPU; say what was done."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        os.environ[var] = "1"
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned: this platform has no sched_setaffinity (run under taskset or an equivalent)"
    allowed = sorted(os.sched_getaffinity(0))
    if cpu < 0:
        return f"affinity left as it was: CPUs {allowed}"
    chosen = cpu if cpu in allowed else allowed[0]
    os.sched_setaffinity(0, {chosen})
    return f"pinned to CPU {chosen} (sched_setaffinity, as taskset -c {chosen})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    ap.add_argument("--short", action="store_true", help="a few frames per configuration (CI smoke run, < 30 s)")
    ap.add_argument("--json", type=Path, help="write all numbers and the machine description to this file")
    ap.add_argument("--frames", type=int, help="frames per scenario and resolution (default 100, --short 3)")
    ap.add_argument("--realtime-s", type=float, help="seconds of 30 fps replay for the CPU share (default 10, short 1)")
    ap.add_argument("--cpu", type=int, default=0, help="CPU to pin to (default 0; -1: leave the affinity alone)")
    args = ap.parse_args(argv)
    if args.frames is not None and args.frames < 1:
        ap.error("--frames must be >= 1")
    pinned = pin(args.cpu)

    from benchmarks import bench_pipeline, render  # numpy & co. only now, after pinning

    print(f"palletd benchmark ({'short' if args.short else 'full'}): {pinned}", file=sys.stderr, flush=True)
    result = bench_pipeline.run(short=args.short, frames=args.frames, realtime_s=args.realtime_s)
    result["settings"]["affinity"] = pinned
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.json}", file=sys.stderr)
    print(render.tables(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
