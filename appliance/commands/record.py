"""``palletd record``: copy frames from any source into a RealSense ``.db3`` recording.

Used to capture a D415 on site for later ``replay``, or to turn a folder or a
simulated scenario into a file realsense-viewer opens. The writer is always
closed, even on Ctrl-C, because a ``.db3`` is only complete once it is.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

log = logging.getLogger("palletd.record")


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("record", help="record frames from a source into a RealSense .db3 file",
                       description="SOURCE is a recording folder, a .bag/.db3 file, d415[:SERIAL] or "
                                   "sim:SCENARIO[:SEED]. Stops at the end of the source, after --frames, "
                                   "or on Ctrl-C.")
    p.add_argument("source", metavar="SOURCE", help="where frames come from")
    p.add_argument("--out", required=True, metavar="FILE.db3", help="the recording to write (overwritten)")
    p.add_argument("--frames", type=int, default=None, metavar="N", help="stop after N frames")
    return p


def run(args: argparse.Namespace) -> int:
    from drivers.base import Frame, FrameError, SourceError
    from drivers.factory import source_from_spec
    from drivers.realsense import Db3Writer

    out = Path(args.out)
    if out.suffix.lower() != ".db3":
        print(f"palletd record: {out}: the output must be a .db3 file (pyrealsense2 writes only ROS2 .db3)",
              file=sys.stderr)
        return 2
    if args.frames is not None and args.frames <= 0:
        print("palletd record: --frames must be > 0", file=sys.stderr)
        return 2
    try:
        source = source_from_spec(args.source)
        source.open()
    except SourceError as exc:
        print(f"palletd record: cannot open source: {exc}", file=sys.stderr)
        return 3
    writer: Db3Writer | None = None
    skipped = 0
    failure = ""
    try:
        for item in source:
            if isinstance(item, FrameError):
                skipped += 1
                log.warning("skipped %s", item.message)
                continue
            assert isinstance(item, Frame)
            if writer is None:
                writer = Db3Writer(out, item.intrinsics, item.depth_scale_m, fps=float(getattr(source, "fps", 30.0)))
            try:
                writer.write(item)
            except ValueError as exc:  # the stream changed size or scale: a recording holds one stream
                skipped += 1
                log.warning("skipped %s", exc)
                continue
            if args.frames is not None and writer.count >= args.frames:
                break
    except (OSError, ValueError) as exc:
        failure = str(exc)
    finally:
        source.close()
        if writer is not None:
            try:
                writer.close()
            except OSError as exc:  # a failed flush outweighs everything else
                failure = str(exc)
    if failure:
        print(f"palletd record: {failure}", file=sys.stderr)
        return 1
    if writer is None:
        print(f"palletd record: {source.name} delivered no frames ({source.stop_reason}); nothing written",
              file=sys.stderr)
        return 1
    why = f"--frames {args.frames} reached" if writer.count == args.frames else str(source.stop_reason)
    log.info("recorded %d frames from %s to %s (%s%s)", writer.count, source.name, out, why,
             f", {skipped} skipped" if skipped else "")
    return 0
