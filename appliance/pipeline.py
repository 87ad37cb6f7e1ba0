"""One frame through the whole chain: estimate → track → flags → snapshot.

Both ``palletd run`` (live, publishing to the fieldbus) and ``palletd replay``
(offline, JSON lines) go through :class:`Pipeline`, so what a PLC reads and
what a replay test compares are the same numbers.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from appliance.config import configured_type_names, pallet_type_names, resolve_pallet_types
from appliance.estimator import Estimator, Measurement
from appliance.flags import OutlierCheck, ResultAge
from appliance.floor_mount import FloorMount
from appliance.geometry import Mount, PalletPose, level_to_camera_pose
from appliance.pallet_types import PalletType
from appliance.putaway.stage import PutawayResult, PutawayStage
from appliance.settings import MountSettings, Settings, TargetSettings
from appliance.snapshot import Snapshot
from appliance.tracking import Observation, Odometry, Tracker
from appliance.vehicle import VehicleFrame, misalignment
from drivers.base import Frame, FrameError


@dataclass(frozen=True)
class FrameResult:
    """Everything one frame produced: the estimator's measurement, the tracked
    target (vehicle frame) and the snapshot publishers serve.

    ``error`` is set for a frame the source could not deliver (:meth:`Pipeline.frame_error`): its measurement
    is then the empty one (nothing found) and the source gave no timestamp.
    """

    measurement: Measurement
    snapshot: Snapshot
    tracked_camera: dict[str, float] | None
    vehicle: dict[str, float] | None
    error: FrameError | None = None
    #: what :func:`appliance.overlay.render` needs besides the frame and the estimator: the slices' holes the
    #: estimator collected (only while :attr:`Pipeline.keep_slices`, for the diagnostics page's picture) and
    #: whether the mount was given rather than found in the image
    slices: tuple = ()
    floor_known: bool = True
    #: the tracked target's pallet type (what the PLC is served with ``tracked_valid``), None without one
    tracked_type: str | None = None

    def record(self) -> dict[str, Any]:
        """The ``palletd replay`` JSON object: issue 3's fields plus tracked/vehicle/flags.

        The one builder of a replay line, for processed frames and frame errors alike, so that both kinds of
        line carry exactly the same keys and a reader (``palletd evaluate``, jq) never has to test for one.
        """
        obj = self.measurement.to_dict()
        if self.error is not None:
            obj["timestamp_ms"] = None          # the source never said when the frame was taken
        # Why the source could not deliver the frame (None for a frame it delivered): a replay names its gaps.
        obj["error"] = None if self.error is None else self.error.message
        s = self.snapshot
        obj["tracked"] = self.tracked_camera
        obj["tracked_type"] = self.tracked_type
        obj["vehicle"] = self.vehicle
        obj["flags"] = {"pallet_found": s.pallet_found, "pose_valid": s.pose_valid,
                        "tracked_valid": s.tracked_valid, "alpha_valid": s.alpha_valid,
                        "beta_valid": s.beta_valid, "result_age": s.result_age, "sequence": s.sequence}
        return obj


class Pipeline:
    """Per-appliance state: the estimator's caches, the tracker, the flag history."""

    def __init__(self, settings: Settings, pallet: PalletType, mount_from_frames: bool | None = None,
                 pallets: Sequence[PalletType] | None = None) -> None:
        """``pallet``: the default type; ``pallets``: every type the estimator searches for (issue 19), by default
        the config's ``[pallet] types`` when ``pallet`` is their first, else ``pallet`` alone."""
        self.settings = settings
        if pallets is None:
            pallets = (resolve_pallet_types(settings.pallet)
                       if configured_type_names(settings.pallet)[0] == pallet.name else [pallet])
        #: the PLC's index of each type name (the ``pallet_type`` register)
        self.type_index = {name: k for k, name in enumerate(pallet_type_names(settings.pallet))}
        m = settings.mount
        self.configured_mount = Mount(m.height_mm, m.pitch_deg, m.roll_deg)
        self.mount_from_frames = m.from_recording if mount_from_frames is None else mount_from_frames
        self.estimate_floor = m.estimate_floor
        self.floor = FloorMount(m.floor_frames)
        self.estimator = Estimator(settings.estimator, pallet, settings.target, settings.tracking.switch_margin_mm,
                                   pallets=pallets)
        self.tracker = Tracker(settings.tracking, settings.target, pallet=pallet)
        self.alpha_check = OutlierCheck(settings.tracking.alpha_outlier_deg)   # seed 003 ch. 7
        self.beta_check = OutlierCheck(settings.tracking.beta_outlier_deg)
        self.age = ResultAge()
        self.sequence = 0
        self.frames = 0          # frames processed: every full_search_every-th searches all depth slices
        self.continuous = False  # the last frame updated the target's track (a tracking frame may follow)
        self.odometry: Odometry | None = None
        self.fps = 0.0
        #: collect the searched slices' holes into each FrameResult (the diagnostics page draws them): a list
        #: append per slice, so it is off unless a page is there to show them
        self.keep_slices = False
        #: put-away's own state, made on the first rack/volume frame (:meth:`process_putaway`)
        self.putaway: PutawayStage | None = None

    @property
    def pallet(self) -> PalletType:
        """The default pallet type: the first configured, or the one the search is restricted to."""
        return self.estimator.pallet

    # commands from the PLC / CLI -------------------------------------------------
    def set_target(self, target: TargetSettings) -> None:
        self.estimator.target = target
        self.tracker.set_target_rule(target)

    def set_odometry(self, odometry: Odometry | None) -> None:
        self.odometry = odometry

    def restrict_type(self, name: str | None) -> None:
        """Search for the configured type ``name`` only (the PLC's ``pallet_type``: "this type only"; None: every
        configured type), tracks dropped as a type change always did; ValueError for a type not configured."""
        self.estimator.restrict(name)
        self.reset()

    def reset(self) -> None:
        self.tracker.reset()
        self.continuous = False
        self.alpha_check.reset()
        self.beta_check.reset()
        self.age = ResultAge()

    # the chain ------------------------------------------------------------------
    def mount_for(self, frame: Frame) -> Mount | None:
        """The frame's own mount, the configured one, or (``estimate_floor``) the floor seen in the last frames,
        this one included (:class:`~appliance.floor_mount.FloorMount`; None until a frame has shown the floor:
        the estimator then looks for it in the frame alone)."""
        if self.mount_from_frames and frame.mount is not None:
            return frame.mount
        return self.floor.update(frame) if self.estimate_floor else self.configured_mount

    def vehicle_frame(self, mount: Mount) -> VehicleFrame:
        m = self.settings.mount
        return VehicleFrame(MountSettings(height_mm=mount.height_mm, pitch_deg=mount.pitch_deg,
                                          roll_deg=mount.roll_deg, x_mm=m.x_mm, y_mm=m.y_mm, yaw_deg=m.yaw_deg))

    def process(self, frame: Frame) -> FrameResult:
        t0 = time.perf_counter()
        mount = self.mount_for(frame)
        # The vehicle's odometry: what the frame was recorded with, else what the PLC last wrote (fresh only).
        odometry = frame.odometry or self.odometry
        focus, seeds, seed_types = self._predicted(mount, frame.timestamp_ms, odometry)
        floor_known = mount is not None
        slices: list | None = [] if self.keep_slices else None
        meas = self.estimator.estimate(frame, mount, focus=focus, seeds=seeds, record=slices, seed_types=seed_types)
        if seeds is not None and not meas.accepted:
            slices = [] if self.keep_slices else None
            meas = self.estimator.estimate(frame, mount, focus=focus, record=slices)   # lost where tracked: search all
        self.frames += 1
        mount = meas.mount or mount or self.configured_mount      # the estimator's floor estimate, if it made one
        vf = self.vehicle_frame(mount)
        accepted = [c for c in meas.candidates if c.accepted]
        obs = [Observation(vf.pose_from_level(c.pose), c.quality.q, c.pallet_type,
                           c is meas.target and meas.type_unclear, c.yaw_sigma_deg) for c in accepted]
        # The tracker starts a target only where the estimator chose one, and lets it go where the estimator says
        # the target is unclear: every accepted pallet is tracked, but a neighbour never becomes the target behind
        # the estimator's back (a rack approach that sees the neighbour before the pallet in front).
        chosen = next((i for i, c in enumerate(accepted) if c is meas.target), None) if meas.accepted else None
        state = self.tracker.step(meas.timestamp_ms, obs, odometry, chosen=chosen,
                                  unclear=meas.reason == "target_unclear")
        # The scene goes on where it was: the target's track took this frame's measurement.
        self.continuous = state.updated_target
        age = self.age.step(meas.accepted)
        self.sequence += 1
        trk = self.settings.tracking
        target = state.target if state.target is not None and state.target.precise(
            trk.valid_position_sigma_mm, trk.valid_yaw_sigma_deg) and (
            meas.timestamp_ms - state.target.last_update_ms <= trk.valid_max_age_ms) else None
        snap_kw: dict[str, Any] = {}
        tracked_camera = vehicle = None
        if target is not None:
            vpose = target.pose()
            mis = misalignment(vpose)
            alpha_ok = self.alpha_check.check(mis.alpha_deg)
            beta_ok = self.beta_check.check(mis.beta_deg)
            level = vf.pose_to_level(vpose)
            tracked_camera = _rounded(level_to_camera_pose(level, mount).to_dict())
            vehicle = _rounded({**vpose.to_dict(), "alpha_deg": mis.alpha_deg, "beta_deg": mis.beta_deg,
                                "distance_mm": mis.distance_mm})
            left, right = self._pockets(level, vf, self.estimator.types.named(target.pallet_type).pallet)
            snap_kw = dict(tracked_valid=True, pallet_type=self.type_index.get(target.pallet_type or "", 0),
                           type_unclear=target.type_unclear, alpha_valid=alpha_ok, beta_valid=beta_ok, x_mm=vpose.x_mm,
                           y_mm=vpose.y_mm, z_mm=vpose.z_mm, yaw_deg=vpose.yaw_deg, alpha_deg=mis.alpha_deg,
                           beta_deg=mis.beta_deg, distance_mm=mis.distance_mm,
                           left_pocket_x_mm=left[0], left_pocket_y_mm=left[1],
                           right_pocket_x_mm=right[0], right_pocket_y_mm=right[1])
        else:
            self.alpha_check.reset()
            self.beta_check.reset()
        q = meas.quality.q if meas.quality is not None and meas.accepted else 0.0
        snap = Snapshot(pallet_found=meas.found, pose_valid=meas.accepted, camera_ok=True, fault=False,
                        sequence=self.sequence, result_age=age, frame=meas.frame_number,
                        timestamp_ms=meas.timestamp_ms, quality=q, pallets_seen=meas.pallets_seen,
                        latency_ms=(time.perf_counter() - t0) * 1000.0, fps=self.fps, reason=meas.reason,
                        **snap_kw)
        return FrameResult(meas, snap, tracked_camera, vehicle, slices=tuple(slices or ()), floor_known=floor_known,
                           tracked_type=None if target is None else target.pallet_type)

    def process_putaway(self, frame: Frame, mode: str) -> PutawayResult:
        """Put-away (``mode`` rack or volume, issue 20) instead of the pick chain: the frame's mount and vehicle
        frame as :meth:`process` takes them, then :class:`appliance.putaway.stage.PutawayStage`. The pick tracker
        and its flags are left as they are (a mode switch back to pick starts from them)."""
        if self.putaway is None:
            self.putaway = PutawayStage(self.settings, self.pallet)
        mount = self.mount_for(frame) or self.configured_mount
        self.sequence += 1
        return self.putaway.process(frame, mount, self.vehicle_frame(mount), mode)

    def putaway_frame_error(self, error: FrameError, mode: str) -> PutawayResult:
        """:meth:`frame_error` for put-away: nothing found, the beam's age where it was (the source gave no time:
        the replay line says ``timestamp_ms`` None)."""
        age = 255 if self.putaway is None else self.putaway.age.value
        return PutawayResult(mode, error.frame_number, 0.0, None, None, None, 0.0, age)

    def frame_error(self, error: FrameError) -> FrameResult:
        """The result of a frame the source could not deliver, as the live loop treats one.

        :class:`~appliance.loop.PerceptionLoop` counts and logs a FrameError and never hands it to the
        pipeline, so nothing is published for it: a PLC goes on reading the last snapshot's ``sequence`` and
        ``result_age`` (and sees it go stale if errors persist). This result says the same: nothing found,
        every flag cleared, the tracker, the flag history, the result age and the sequence untouched, so the
        replay line of a dropped frame carries the counters the PLC reads at that moment and the next frame
        continues exactly as it would live.
        """
        meas = Measurement(frame_number=error.frame_number, timestamp_ms=0.0, found=False, accepted=False,
                           reason="frame_error", latency_ms=0.0)
        snap = Snapshot(camera_ok=True, sequence=self.sequence, result_age=self.age.value,
                        frame=error.frame_number, fps=self.fps, reason="frame_error")
        return FrameResult(meas, snap, None, None, error)

    def _predicted(self, mount: Mount | None, t_ms: float, odometry: Odometry | None,
                   ) -> tuple[PalletPose | None, list[PalletPose] | None, list[str | None] | None]:
        """(focus, seeds, the seeds' pallet types) for this frame, level frame: where the tracker predicts its
        target (the estimator finishes the candidate there, so the target keeps the full refinement even where the
        rule alone would pick a neighbour) and, in a tracking frame, every tracked pallet (registered from there,
        as its track's type, no pocket search).

        A frame is a tracking frame when the last frame updated the target's track (the scene goes on), except
        every ``full_search_every``-th (new pallets) and without a mount to place the tracks; one that accepts
        nothing is searched again in full (``process``), so a jump in the scene costs one frame's time, never a
        measurement."""
        target = self.tracker.target()
        if mount is None or target is None:
            return None, None, None
        vf = self.vehicle_frame(mount)
        if not math.isfinite(t_ms):
            return vf.pose_to_level(target.pose()), None, None
        predicted = self.tracker.predicted(t_ms, odometry)
        focus = next(vf.pose_to_level(p) for tr, p in predicted if tr is target)
        every = self.settings.tracking.full_search_every
        if every <= 0 or not self.continuous or self.frames % every == 0:
            return focus, None, None
        return focus, [vf.pose_to_level(p) for _, p in predicted], [tr.pallet_type for tr, _ in predicted]

    def _pockets(self, level: PalletPose, vf: VehicleFrame, pallet: PalletType) -> tuple[np.ndarray, np.ndarray]:
        """Left and right pocket centres (as seen from the vehicle) of a pallet of this type in the vehicle frame,
        x and y."""
        t = level.matrix()
        pts = [vf.point_from_level((t @ np.array([cx, 0.0, 0.0, 1.0]))[:3]) for cx in pallet.pocket_centres_x_mm]
        left, right = sorted(pts, key=lambda p: -p[1])
        return left[:2], right[:2]


def _rounded(d: dict[str, float]) -> dict[str, float]:
    return {k: round(float(v), 3) for k, v in d.items()}


