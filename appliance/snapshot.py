"""The one immutable result per frame that every publisher reads.

The loop builds a :class:`Snapshot` after estimate → track and swaps it in
atomically (:class:`SnapshotBox`); Modbus and CAN serve the latest one on
their own schedule. Because a snapshot is frozen and replaced whole, a
publisher can never mix two frames in one block read or one CAN cycle.
Poses are in the vehicle frame (x forward, y left, z up, mm; docs/frames.md).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace


@dataclass(frozen=True)
class Snapshot:
    # status bits
    pallet_found: bool = False
    pose_valid: bool = False
    tracked_valid: bool = False
    alpha_valid: bool = False
    beta_valid: bool = False
    camera_ok: bool = False
    fault: bool = False
    # counters and time
    sequence: int = 0
    result_age: int = 255
    frame: int = -1
    timestamp_ms: float = 0.0
    # pose of the target pallet's reference point, vehicle frame
    x_mm: float = 0.0
    y_mm: float = 0.0
    z_mm: float = 0.0
    yaw_deg: float = 0.0
    alpha_deg: float = 0.0
    beta_deg: float = 0.0
    distance_mm: float = 0.0
    quality: float = 0.0
    pallets_seen: int = 0
    # pocket centres, vehicle frame (x forward, y left)
    left_pocket_x_mm: float = 0.0
    left_pocket_y_mm: float = 0.0
    right_pocket_x_mm: float = 0.0
    right_pocket_y_mm: float = 0.0
    latency_ms: float = 0.0
    fps: float = 0.0
    # the tracked target's pallet type (issue 19): its PLC index (appliance.config.pallet_type_names), and whether
    # the two best types fit it alike; valid with tracked_valid
    pallet_type: int = 0
    type_unclear: bool = False
    # put-away (issue 20, modes rack and volume): flags, then the beam, the bay and the drop volume, vehicle frame
    mode: int = 0                     # index into appliance.settings.MODES
    beam_valid: bool = False
    width_valid: bool = False
    volume_valid: bool = False
    volume_free: bool = False
    volume_occupied: bool = False
    volume_unknown: bool = False
    putaway_age: int = 255
    beam_x_mm: float = 0.0
    beam_z_mm: float = 0.0
    beam_yaw_deg: float = 0.0
    clear_width_mm: float = 0.0
    drop_x_mm: float = 0.0
    drop_y_mm: float = 0.0
    drop_z_mm: float = 0.0
    volume_points: int = 0
    seen_fraction: float = 0.0
    reason: str = "starting"
    made_s: float = field(default_factory=time.monotonic, compare=False)

    def invalidated(self, reason: str, camera_ok: bool | None = None) -> Snapshot:
        """The same values with every validity flag cleared (stale loop, camera lost, shutdown)."""
        return replace(self, pallet_found=False, pose_valid=False, tracked_valid=False, alpha_valid=False,
                       beta_valid=False, type_unclear=False, beam_valid=False, width_valid=False, volume_valid=False,
                       volume_free=False,
                       volume_occupied=False, volume_unknown=False,
                       camera_ok=self.camera_ok if camera_ok is None else camera_ok,
                       reason=reason, made_s=time.monotonic())


class SnapshotBox:
    """Holds the latest snapshot; readers get a consistent whole object."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._snap = Snapshot()
        self._changed = threading.Condition(self._lock)

    def publish(self, snap: Snapshot) -> None:
        with self._lock:
            self._snap = snap
            self._changed.notify_all()

    def latest(self) -> Snapshot:
        with self._lock:
            return self._snap

    def wait_newer(self, sequence: int, timeout_s: float) -> Snapshot:
        """Block until a snapshot with a higher sequence than ``sequence`` exists (or timeout)."""
        with self._lock:
            self._changed.wait_for(lambda: self._snap.sequence > sequence, timeout_s)
            return self._snap
