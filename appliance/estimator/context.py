"""What one frame's estimation holds while it runs: :class:`FrameContext`.

Everything the steps of :meth:`~appliance.estimator.estimator.Estimator.estimate` share within one frame — the
levelled view, the mount it was levelled with, the searched slices, the side points the pocket search measured,
the stage timings — lives here and dies with the frame, so the :class:`Estimator` itself keeps no per-frame state.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from appliance.estimator.deadline import Deadline
from appliance.estimator.level import LevelView
from appliance.estimator.measurement import Candidate, Measurement
from appliance.estimator.model import PalletModel
from appliance.estimator.pockets import SidePoints
from appliance.estimator.rectangles import Borders, Rect
from appliance.estimator.types import TypeFit
from appliance.geometry import Mount

#: (slice near edge z0, all hole rectangles found in it), per searched slice: what ``palletd inspect`` draws
SliceRecord = tuple[float, list[Rect]]


@dataclass
class Slice:
    """One searched depth slice: its near edge, pocket size limits (px), (floor-closed) mask, pixel box and, once
    followed, its borders (shared by the pocket search and the front-view match)."""

    z0: float
    limits: tuple[float, float, float, float]
    mask: np.ndarray
    box: tuple[int, int, int, int]
    borders: Borders | None = None


@dataclass
class FrameContext:
    """One frame's state while it is estimated (see the module docstring)."""

    frame: Any
    #: the estimator's cumulative stage timings, which every stage of this frame adds to as well
    totals: dict[str, float]
    #: where to collect the searched slices' rectangles (``palletd inspect``); None in normal operation
    record: list[SliceRecord] | None = None
    t0: float = field(default_factory=time.perf_counter)
    timings: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    #: the mount the frame is levelled with (the one given, or the floor found in the image) once known
    mount: Mount | None = None
    view: LevelView | None = None
    #: the frame as the camera measured it, where ``view`` (what the search looks in) has its small holes filled
    #: (:mod:`~appliance.estimator.hole_filling`): registration, face alignment, the quality gate and the face
    #: probe beside a choice measure here, on no made-up depth; ``view`` itself where nothing was filled
    measured: LevelView | None = None
    slices: list[Slice] = field(default_factory=list)
    #: the side points the pocket search measured so far in this frame (:func:`~appliance.estimator.pockets.side_point`)
    side_points: SidePoints = field(default_factory=dict)
    #: the frame's time budget (``[estimator] frame_budget_ms``), which the optional steps consult; none by default
    deadline: Deadline = field(default_factory=lambda: Deadline(0.0))
    #: the front view's face planes of each solid searched, by (slice z0, box) (several types search one solid:
    #: :func:`~appliance.estimator.front_view.box_planes`)
    front_planes: dict = field(default_factory=dict)
    #: the types the front view was searching when the frame budget cut it (each type's search ends only once a
    #: pass over the slices is complete): an accepted target is matched against them on its own plane
    #: (``Estimator._challenged``)
    unsearched: list[PalletModel] = field(default_factory=list)

    def stage(self, name: str) -> Stage:
        return Stage(self.timings, self.totals, name)

    def measurement(self, reason: str, target: Candidate | None = None, cands: list[Candidate] | None = None,
                    found: bool = False, accepted: bool = False, type_fits: tuple[TypeFit, ...] = (),
                    type_by_shape: bool = False) -> Measurement:
        """The frame's result: accepted candidates first, the frame's numbers read defensively (a bad frame may
        not be a :class:`~drivers.base.Frame` at all)."""
        ordered = tuple(sorted(cands or [], key=lambda c: not c.accepted))
        number = getattr(self.frame, "frame_number", -1)
        return Measurement(
            frame_number=int(number) if _is_int(number) else -1,
            timestamp_ms=_float_or(getattr(self.frame, "timestamp_ms", 0.0), 0.0), found=found, accepted=accepted,
            reason=reason, latency_ms=(time.perf_counter() - self.t0) * 1000.0, mount=self.mount, target=target,
            candidates=ordered, timings_ms=dict(self.timings), cut_short=tuple(self.deadline.cut),
            type_fits=type_fits, type_by_shape=type_by_shape)


class Stage:
    """Times a stage into the frame's and the estimator's timings (a plain class: a generator-based context
    manager costs several microseconds, and a frame enters some seventy)."""

    __slots__ = ("frame", "name", "t", "totals")

    def __init__(self, frame: dict[str, float], totals: dict[str, float], name: str) -> None:
        self.frame, self.totals, self.name = frame, totals, name

    def __enter__(self) -> None:
        self.t = time.perf_counter()

    def __exit__(self, *exc: object) -> None:
        dt = (time.perf_counter() - self.t) * 1000.0
        self.frame[self.name] += dt
        self.totals[self.name] += dt


def _is_int(v: Any) -> bool:
    try:
        int(v)
    except (TypeError, ValueError, OverflowError):
        return False
    return True


def _float_or(v: Any, default: float) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return default
    return f if math.isfinite(f) else default
