"""One frame through put-away: the beam (``rack`` mode), and the drop volume behind it (``volume`` mode).

The pipeline's loop calls :meth:`PutawayStage.process` instead of the pick estimator when the PLC (or
``palletd replay --mode``) selects ``rack`` or ``volume``. In ``volume`` mode the box is the PLC's when it gave
one, else the drop point's default box (:func:`appliance.putaway.boxes.drop_box`) of this frame's beam; without a
beam and without a PLC box there is no volume to check, and the result says so (state "unknown", no box).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from appliance.flags import ResultAge
from appliance.geometry import Mount
from appliance.pallet_types import PalletType
from appliance.putaway.boxes import YawBox, drop_box
from appliance.putaway.points import CloudMaker
from appliance.putaway.rack import Beam, BeamFinder
from appliance.putaway.volume import VolumeResult, check_volume
from appliance.settings import MODES, Settings
from appliance.snapshot import Snapshot
from appliance.vehicle import VehicleFrame
from drivers.base import Frame


@dataclass(frozen=True)
class PutawayResult:
    mode: str
    frame_number: int
    timestamp_ms: float
    beam: Beam | None
    volume: VolumeResult | None
    box: YawBox | None
    latency_ms: float
    #: frames since the beam was last found (0 = in this frame, saturating at 255)
    age: int = 255

    def snapshot(self, sequence: int, fps: float) -> Snapshot:
        """What the buses serve for this result: the put-away registers, the pick flags cleared."""
        b, v = self.beam, self.volume
        kw: dict[str, Any] = {}
        if b is not None:
            kw = dict(beam_valid=True, width_valid=b.clear_width_mm is not None, beam_x_mm=b.x_mm, beam_z_mm=b.z_mm,
                      beam_yaw_deg=b.yaw_deg, clear_width_mm=b.clear_width_mm or 0.0, drop_x_mm=b.drop_x_mm,
                      drop_y_mm=b.drop_y_mm, drop_z_mm=b.drop_z_mm)
        if v is not None and self.box is not None:
            kw.update(volume_valid=True, volume_free=v.state == "free", volume_occupied=v.state == "occupied",
                      volume_unknown=v.state == "unknown", volume_points=v.points, seen_fraction=v.seen_fraction)
        reason = ("beam" if b is not None else "no_beam") if v is None else f"volume_{v.state}"
        return Snapshot(camera_ok=True, sequence=sequence, frame=self.frame_number, timestamp_ms=self.timestamp_ms,
                        latency_ms=self.latency_ms, fps=fps, mode=MODES.index(self.mode), putaway_age=self.age,
                        reason=reason, **kw)

    def record(self) -> dict[str, Any]:
        """The ``palletd replay --mode rack|volume`` JSON line."""
        return {"frame": self.frame_number, "timestamp_ms": self.timestamp_ms, "mode": self.mode,
                "beam_found": self.beam is not None, "beam": None if self.beam is None else self.beam.to_dict(),
                "volume": None if self.volume is None else self.volume.to_dict(),
                "box": None if self.box is None else self.box.to_dict(), "latency_ms": round(self.latency_ms, 3),
                "age": self.age}


@dataclass(frozen=True)
class VehicleBox:
    """A box the PLC gives in the vehicle frame: its centre's x, y and its bottom's z; its length along its own x
    (forward at yaw 0), width and height; its yaw, counter-clockwise seen from above."""

    x_mm: float
    y_mm: float
    z_mm: float
    length_mm: float
    width_mm: float
    height_mm: float
    yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        if min(self.length_mm, self.width_mm, self.height_mm) <= 0:
            raise ValueError(f"volume box: length, width and height must be > 0, got {self.length_mm}, "
                             f"{self.width_mm}, {self.height_mm}")

    def to_level(self, vf: VehicleFrame) -> YawBox:
        return vehicle_box_to_level(vf, (self.x_mm, self.y_mm, self.z_mm),
                                    (self.length_mm, self.width_mm, self.height_mm), self.yaw_deg)


def vehicle_box_to_level(vf: VehicleFrame, centre_mm: tuple[float, float, float],
                         size_mm: tuple[float, float, float], yaw_deg: float) -> YawBox:
    """A PLC box given in the vehicle frame (centre x, y and bottom z; length along its x, width, height; yaw
    counter-clockwise) as a level-frame :class:`YawBox`."""
    length, width, height = size_mm
    origin = vf.point_to_level(np.array(centre_mm, dtype=np.float64))
    # vehicle yaw ψ_v about z-up is level yaw ψ_l = mount yaw − ψ_v about y-down; the box's local z is its length
    level_yaw = vf.settings.yaw_deg - yaw_deg
    return YawBox((-width / 2.0, -height, -length / 2.0), (width / 2.0, 0.0, length / 2.0), level_yaw,
                  tuple(float(v) for v in origin))  # type: ignore[arg-type]


class PutawayStage:
    """Per-appliance state of put-away: the level-frame factors and the beam finder."""

    def __init__(self, settings: Settings, pallet: PalletType) -> None:
        self.settings = settings
        self.pallet = pallet
        self.clouds = CloudMaker()
        self.finder = BeamFinder(settings.putaway, pallet)
        #: the PLC's box (volume mode, box_source plc), vehicle frame; None: the drop point's default box
        self.plc_box: VehicleBox | None = None
        self.age = ResultAge()

    def process(self, frame: Frame, mount: Mount, vf: VehicleFrame, mode: str) -> PutawayResult:
        if mode not in ("rack", "volume"):
            raise ValueError(f"put-away mode {mode!r}: choose rack or volume")
        t0 = time.thread_time()
        cloud = self.clouds(frame.depth, frame.depth_scale_m, frame.intrinsics, mount,
                            self.settings.estimator.max_range_mm)
        beam = self.finder.find(cloud, vf)
        volume = box = None
        if mode == "volume":
            box = None if self.plc_box is None else self.plc_box.to_level(vf)
            if box is None and beam is not None:
                box = drop_box(beam.edge_level, beam.yaw_level_deg, self.settings.putaway, self.pallet)
            if box is not None:
                volume = check_volume(cloud, box, self.settings.putaway.min_seen_fraction)
            else:
                volume = VolumeResult("unknown", 0, 0, 0.0, 0.0, 1.0)
        latency = (time.thread_time() - t0) * 1000.0
        ts = frame.timestamp_ms if math.isfinite(frame.timestamp_ms) else 0.0
        return PutawayResult(mode, frame.frame_number, ts, beam, volume, box, latency, self.age.step(beam is not None))
