"""A recording through the appliance's pipeline, one replay line per frame: the library behind ``palletd replay``.

``palletd replay`` and ``palletd evaluate``, the accuracy benchmark and the golden replay tests all call
:func:`replay_lines` with real arguments (a recording, the settings, the pallet type), so none of them has to
fake a command line, and every frame goes through :class:`appliance.pipeline.Pipeline` as in ``palletd run``:
what a replay shows is what a PLC would have been served.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

from appliance.pallet_types import PalletType
from appliance.pipeline import Pipeline
from appliance.settings import MODES, Settings
from drivers.base import DepthSource, Frame, FrameError

log = logging.getLogger("palletd.replay")


def open_source(recording: str) -> DepthSource:
    """A DepthSource for a recording: a folder, a .bag/.db3 file (or any spec drivers.factory accepts)."""
    from drivers.factory import source_from_spec
    return source_from_spec(recording)


def replay_lines(recording: str, settings: Settings, pallet: PalletType, limit: int | None = None,
                 odometry: bool = True, independent_frames: bool = False, mode: str = "pick",
                 ) -> Iterator[tuple[Frame | FrameError, dict[str, Any]]]:
    """(frame or FrameError, its replay line) for each frame of ``recording``, through one fresh Pipeline.

    ``limit`` stops after that many items of the source (frame errors count: they are frames of the
    recording). ``odometry=False`` drops the vehicle odometry a recording holds, as on a vehicle that reports
    none, so its effect on the tracked output can be measured on the same frames. A frame the source could not
    deliver is a line too (:meth:`Pipeline.frame_error`), with the same keys as every other line.
    ``independent_frames``: every frame is a scene of its own (the simulator's single-shot scenarios draw a new
    scene, mount and pallets each frame), so the pipeline is reset before each one: a track of one scene must
    not steer the target choice in the next, which no vehicle would ever see 33 ms later.

    ``mode`` "rack" or "volume" runs put-away (:meth:`Pipeline.process_putaway`) instead of the pick chain: its
    lines are :meth:`appliance.putaway.stage.PutawayResult.record` (a frame error: ``error`` set, nothing found).

    Raises ConfigError/KeyError/ValueError for a configuration the estimator refuses and SourceError for a
    recording that cannot be read.
    """
    if mode not in MODES:
        raise ValueError(f"mode {mode!r}: choose {', '.join(MODES)}")
    pipeline = Pipeline(settings, pallet)
    with open_source(recording) as src:
        for n, item in enumerate(src):
            if limit is not None and n >= limit:
                break
            if isinstance(item, FrameError):
                log.warning("frame %d: %s", item.frame_number, item.message)
                if mode != "pick":    # the same keys as every put-away line (age included)
                    yield item, {**pipeline.putaway_frame_error(item, mode).record(), "timestamp_ms": None,
                                 "error": item.message}
                    continue
                yield item, pipeline.frame_error(item).record()
            elif mode != "pick":
                yield item, {**pipeline.process_putaway(item, mode).record(), "error": None}
            else:
                if not odometry:
                    item = replace(item, odometry=None)
                if independent_frames:
                    pipeline.reset()
                yield item, pipeline.process(item).record()
