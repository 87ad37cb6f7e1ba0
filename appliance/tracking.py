"""Kalman tracking of pallets in the vehicle frame (filterpy), with gating,
association and a sticky target.

Why the vehicle frame: the pallet is still and the vehicle moves, so odometry
(speed, yaw rate) predicts how the pallet moves relative to the forks; without
odometry a constant-velocity model absorbs the approach. One filter per seen
pallet; measurements are associated by Mahalanobis distance so the target
never jumps to a neighbour; a track is confirmed after N consistent
measurements and dropped after a timeout, so a stale track never reads valid.
The target starts as the frame's own choice (the estimator's target, or the
rule's among the frame's observations), once that pallet's track is
confirmed; a frame that says the target is unclear (issue 16: a pallet nearer
the forward axis only partly found) releases it, so the tracker never carries
a neighbour the estimator would not report. The target is sticky, with
hysteresis: it moves to another confirmed track only when the target rule
prefers that one by ``switch_margin_mm`` for ``switch_after_frames`` frames
(a rack approach may see a neighbour first).
A track standing on another track (the upper pallet of a stack,
:func:`appliance.target_rule.on_another`) is never the target, hysteresis or
not: where one was (its bottom pallet not yet seen), the target moves at once.

Several pallet types configured (issue 19): each observation says which type fit
it best and whether the two best fitted alike (``type_unclear``: an EPAL's
800 mm side and an EUR 6's are nearly one face). A track takes the type of its
observations until it is confirmed; a confirmed track keeps its type until
another type fitted it clearly (not unclear) for ``type_switch_frames``
consecutive updates (:meth:`Track.observe_type`), so a type never flip-flops
frame by frame; the track says ``type_unclear`` while its last observation was
unclear or of another type than the one it keeps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter

from appliance import target_rule
from appliance.pallet_types import PalletType, epal
from appliance.settings import TargetSettings, TrackingSettings
from appliance.vehicle import Odometry, VehiclePose

__all__ = ["BY_RULE", "Observation", "Odometry", "Track", "Tracker", "TrackerState", "measurement_noise",
           "select_target", "stacked_tracks"]

# Measurement noise of an accepted pose (1σ) per axis, as a + b·(distance/1 m)²:
# stereo depth error grows with z² (D415). Calibrated on the simulator and
# rounded up (docs/tuning.md).
_NOISE_DEPTH_MM = (0.3, 0.4)      # along the camera's view (vehicle x)
_NOISE_LATERAL_MM = (0.2, 0.12)   # vehicle y
_NOISE_HEIGHT_MM = (0.5, 0.2)     # vehicle z (racks: no floor to rest on)
_NOISE_YAW_DEG = (0.05, 0.09)
#: a pose that says how sure its yaw is (the side-face fusion's σ, Observation.yaw_sigma_deg) is weighed by that
#: instead, times MEASURED_YAW_SCALE: the fusion's σ are too small by about this much (its median |error| / σ is
#: 0.94 where a normal's is 0.67, docs/tuning.md "Yaw sensors: only gross disagreement drops one") ...
MEASURED_YAW_SCALE = 1.4
#: ... but never as more than 1 / MEASURED_YAW_TRUST times surer than the distance model: where the tracker took
#: the fusion's σ in full, its tails failed the gate (still 777: 23 of 300 frames 0.4–0.7° off the track claimed
#: 0.03–0.09°) and still scenes lost valid frames (docs/tuning.md "The tracker weighs each frame's yaw by its own σ")
MEASURED_YAW_TRUST = 0.5
# Relative motion between vehicle and still pallet: white-noise acceleration.
# x, y: vehicle accelerating and turning (~0.3 m/s²); z: the floor is flat, a
# pallet's height changes only by the vehicle's pitching on an uneven floor.
_ACCEL_MM_S2 = np.array([300.0, 300.0, 10.0])
_YAW_ACCEL_DEG_S2 = 5.0
# Odometry's own error per second (1σ), when the vehicle reports its motion: wheel odometry of an AGV is good to
# ~2 % of the distance and its gyro to a fraction of a degree per second; sideslip of a forklift's tyres is small.
ODOMETRY_SPEED_FRACTION = 0.02
ODOMETRY_SPEED_MM_S = 5.0
ODOMETRY_YAW_RATE_FRACTION = 0.02
ODOMETRY_YAW_RATE_DEG_S = 0.2
ODOMETRY_SIDESLIP_MM_S = 5.0
#: :meth:`Tracker.step`'s ``chosen`` when the frame named no target of its own: the target rule picks among the
#: frame's observations (a tracker driven without an estimator's verdict, as its unit tests drive it)
BY_RULE = -1


@dataclass(frozen=True)
class Observation:
    """One accepted pose of one pallet in the vehicle frame (what the tracker observes)."""

    pose: VehiclePose
    quality: float = 1.0
    #: the pallet type that fit it best (None: not said), and whether the two best types fit it alike
    pallet_type: str | None = None
    type_unclear: bool = False
    #: the estimator's σ of this pose's yaw (°; nan: it did not say, the distance model weighs it)
    yaw_sigma_deg: float = math.nan

    def vector(self) -> np.ndarray:
        return np.array([self.pose.x_mm, self.pose.y_mm, self.pose.z_mm, self.pose.yaw_deg])


def measurement_noise(m: Observation, quality_ref: float = 1.0) -> np.ndarray:
    """R for one measurement: grows with distance² and shrinks with quality Q; the yaw's from the pose's own σ
    where the estimator gave one (MEASURED_YAW_SCALE, MEASURED_YAW_TRUST): a face seen alone at 3 m (σ ~2°) then
    moves the track less than one whose walls and deck edges agree (σ ~0.15°)."""
    d_m = math.hypot(m.pose.x_mm, m.pose.y_mm) / 1000.0
    scale = float(np.clip(quality_ref / max(m.quality, 1e-3), 1.0, 10.0))
    sig = np.array([_NOISE_DEPTH_MM[0] + _NOISE_DEPTH_MM[1] * d_m**2,
                    _NOISE_LATERAL_MM[0] + _NOISE_LATERAL_MM[1] * d_m**2,
                    _NOISE_HEIGHT_MM[0] + _NOISE_HEIGHT_MM[1] * d_m**2,
                    _NOISE_YAW_DEG[0] + _NOISE_YAW_DEG[1] * d_m**2]) * scale
    if math.isfinite(m.yaw_sigma_deg):
        sig[3] = max(MEASURED_YAW_TRUST * sig[3], MEASURED_YAW_SCALE * m.yaw_sigma_deg)
    return np.diag(sig**2)


def interval_odometry(before: Odometry | None, now: Odometry) -> tuple[Odometry, Odometry]:
    """(the motion over the interval between two frames, its uncertainty) from the odometry reported at each.

    The vehicle reports its speed and yaw rate at an instant, not the interval a frame pair spans: the motion
    between them is their mean (the trapezoid), off by up to half their difference where the speed changed
    (a stop in the interval: the frame before said 1 m/s, this one 0, and the vehicle drove anything from 0 to
    33 mm). That half-difference is the motion's 1σ on top of the odometry's own error, so a measurement that
    disagrees with a stale speed is weighed instead of gated out (it was: the tracked pose froze 33 mm off,
    still valid, when a simulated approach stopped)."""
    if before is None:
        return now, Odometry(0.0, 0.0)
    mean = Odometry((before.speed_mm_s + now.speed_mm_s) / 2.0, (before.yaw_rate_deg_s + now.yaw_rate_deg_s) / 2.0)
    spread = Odometry(abs(now.speed_mm_s - before.speed_mm_s) / 2.0,
                      abs(now.yaw_rate_deg_s - before.yaw_rate_deg_s) / 2.0)
    return mean, spread


def _moved_by_odometry(pose: np.ndarray, dt_s: float, odo: Odometry) -> np.ndarray:
    """A still pallet's vehicle-frame [x, y, z, yaw] after the vehicle drove ``dt_s`` with ``odo``."""
    dpsi = math.radians(odo.yaw_rate_deg_s) * dt_s
    c, s = math.cos(-dpsi), math.sin(-dpsi)
    x, y = pose[0] - odo.speed_mm_s * dt_s, pose[1]
    return np.array([c * x - s * y, s * x + c * y, pose[2], pose[3] - math.degrees(dpsi)])


class Track:
    """One pallet: state [x, y, z, yaw, ẋ, ẏ, ż, yaẇ] in the vehicle frame."""

    def __init__(self, track_id: int, m: Observation, t_ms: float) -> None:
        self.id = track_id
        kf = KalmanFilter(dim_x=8, dim_z=4)
        kf.x = np.concatenate([m.vector(), np.zeros(4)])
        kf.H = np.hstack([np.eye(4), np.zeros((4, 4))])
        kf.R = measurement_noise(m)
        kf.P = np.diag(np.concatenate([np.diag(kf.R) * 4.0, [1500.0**2, 300.0**2, 100.0**2, 10.0**2]]))
        self.kf = kf
        self.hits = 1
        self.created_ms = t_ms
        self.last_update_ms = t_ms
        self.confirmed = False
        #: the type it keeps (:meth:`observe_type`), whether that is in doubt, and another type that fitted it
        #: clearly in this many consecutive updates
        self.pallet_type = m.pallet_type
        self.type_unclear = m.type_unclear
        self._type_rival: str | None = None
        self._type_rival_updates = 0

    def observe_type(self, m: Observation, switch_after: int) -> None:
        """The type hysteresis: an unconfirmed track takes each observation's type; a confirmed one keeps its
        type until another fitted it clearly best in ``switch_after`` consecutive updates (an unclear
        observation, or one of the kept type, starts the count again)."""
        if m.pallet_type is None:
            return
        if not self.confirmed or self.pallet_type is None or m.pallet_type == self.pallet_type:
            self.pallet_type, self.type_unclear = m.pallet_type, m.type_unclear
            self._type_rival, self._type_rival_updates = None, 0
            return
        self.type_unclear = True
        if m.type_unclear:
            self._type_rival, self._type_rival_updates = None, 0
            return
        same = self._type_rival == m.pallet_type
        self._type_rival, self._type_rival_updates = m.pallet_type, self._type_rival_updates + 1 if same else 1
        if self._type_rival_updates >= switch_after:
            self.pallet_type, self.type_unclear = m.pallet_type, False
            self._type_rival, self._type_rival_updates = None, 0

    def predict(self, dt_s: float, odometry: Odometry | None, spread: Odometry | None = None) -> None:
        """Move the filter ``dt_s`` on: by the odometry's motion (``spread``: its interval uncertainty,
        :func:`interval_odometry`), or by the constant-velocity model without it."""
        if dt_s <= 0:
            return
        if odometry is not None:
            self._predict_with_odometry(dt_s, odometry, spread or Odometry(0.0, 0.0))
            return
        f = np.eye(8)
        f[:4, 4:] = np.eye(4) * dt_s
        q = np.zeros((8, 8))
        acc = np.concatenate([_ACCEL_MM_S2, [_YAW_ACCEL_DEG_S2]]) ** 2
        for i in range(4):  # discrete white-noise acceleration per axis
            q[i, i] = acc[i] * dt_s**4 / 4
            q[i, i + 4] = q[i + 4, i] = acc[i] * dt_s**3 / 2
            q[i + 4, i + 4] = acc[i] * dt_s**2
        self.kf.predict(F=f, Q=q)

    def _predict_with_odometry(self, dt_s: float, odo: Odometry, spread: Odometry) -> None:
        """Move the (still) pallet by the inverse of the vehicle's own motion.

        The relative motion is then known, not estimated: the rates are zero
        and the pose is a constant up to the odometry's own error
        (``ODOMETRY_*``), so the filter averages every measurement instead of
        fitting a line through them (a constant's variance after N frames is
        σ²/N, the end of a fitted line's ~4σ²/N: half the yaw error).
        """
        dpsi = math.radians(odo.yaw_rate_deg_s) * dt_s
        c, s = math.cos(-dpsi), math.sin(-dpsi)
        self.kf.x[:4] = _moved_by_odometry(self.kf.x[:4], dt_s, odo)
        self.kf.x[4:] = 0.0
        rot = np.eye(8)
        rot[:2, :2] = [[c, -s], [s, c]]
        p = rot @ self.kf.P @ rot.T
        p[4:, :] = 0.0
        p[:, 4:] = 0.0
        sig_v = ODOMETRY_SPEED_FRACTION * abs(odo.speed_mm_s) + ODOMETRY_SPEED_MM_S + spread.speed_mm_s
        sig_w = math.radians(ODOMETRY_YAW_RATE_FRACTION * abs(odo.yaw_rate_deg_s) + ODOMETRY_YAW_RATE_DEG_S
                             + spread.yaw_rate_deg_s)
        dist = math.hypot(self.kf.x[0], self.kf.x[1])
        q = np.array([sig_v, ODOMETRY_SIDESLIP_MM_S + dist * sig_w, _ACCEL_MM_S2[2] * dt_s,
                      math.degrees(sig_w)]) * dt_s
        p[:4, :4] += np.diag(q**2)
        p[4:, 4:] = np.eye(4) * 1e-6           # rates known to be zero; kept positive definite
        self.kf.P = p

    def predicted_pose(self, dt_s: float, odometry: Odometry | None) -> VehiclePose:
        """Where the filter expects the pallet ``dt_s`` after its last step, without moving the filter (the same
        motion model as :meth:`predict`): the start of a seeded registration (``Estimator.estimate(seeds=...)``)."""
        x = self.kf.x
        if dt_s <= 0:
            moved = x[:4]
        elif odometry is not None:
            moved = _moved_by_odometry(x[:4], dt_s, odometry)
        else:
            moved = x[:4] + x[4:] * dt_s
        return VehiclePose(float(moved[0]), float(moved[1]), float(moved[2]), float(moved[3]))

    def mahalanobis2(self, m: Observation) -> float:
        r = measurement_noise(m)
        s = self.kf.H @ self.kf.P @ self.kf.H.T + r
        innov = m.vector() - self.kf.H @ self.kf.x
        return float(innov @ np.linalg.solve(s, innov))

    def update(self, m: Observation, t_ms: float, confirm_after: int, type_switch: int = 1) -> None:
        """One associated measurement: the filter, the hits, the type (``type_switch``: :meth:`observe_type`)."""
        self.kf.update(m.vector(), R=measurement_noise(m))
        self.observe_type(m, type_switch)
        self.hits += 1
        self.last_update_ms = t_ms
        if self.hits >= confirm_after:
            self.confirmed = True

    def pose(self) -> VehiclePose:
        x = self.kf.x
        return VehiclePose(float(x[0]), float(x[1]), float(x[2]), float(x[3]))

    def sigma(self) -> np.ndarray:
        """1σ of x, y, z (mm) and yaw (deg) from the filter's covariance."""
        return np.sqrt(np.diag(self.kf.P)[:4])

    def precise(self, position_sigma_mm: float, yaw_sigma_deg: float) -> bool:
        """Confirmed and known well enough to steer by.

        A young track seen from 3 m rests on a few measurements of ~0.8° yaw
        noise; a PLC should rather wait some frames than steer on that.
        """
        sig = self.sigma()
        return self.confirmed and bool(np.all(sig[:3] <= position_sigma_mm)) and sig[3] <= yaw_sigma_deg


@dataclass
class TrackerState:
    """What one step of the tracker says about this frame."""

    target: Track | None
    tracks: list[Track] = field(default_factory=list)
    updated_target: bool = False


class Tracker:
    """All tracks, their association to measurements and the target choice."""

    def __init__(self, settings: TrackingSettings, target: TargetSettings, max_tracks: int = 10,
                 pallet: PalletType | None = None) -> None:
        self.settings = settings
        self.target_settings = target
        #: the pallet type's face width and height say which tracks stand on others (default: an EPAL)
        self.pallet = pallet or epal()
        self.max_tracks = max_tracks
        self.tracks: list[Track] = []
        self.target_id: int | None = None
        self._next_id = 1
        self._last_ms: float | None = None
        self._last_odometry: Odometry | None = None   # what the vehicle reported at the last step
        self._switch_to: int | None = None      # the track the rule has preferred to the target ...
        self._switch_frames = 0                 # ... in this many consecutive steps

    def set_target_rule(self, target: TargetSettings) -> None:
        """New hints (config, CLI, PLC): choose the target again among confirmed tracks."""
        self.target_settings = target
        self.target_id = None
        self._switch_to, self._switch_frames = None, 0

    def reset(self) -> None:
        self.tracks.clear()
        self.target_id = None
        self._last_ms = None
        self._last_odometry = None
        self._switch_to, self._switch_frames = None, 0

    def predicted(self, t_ms: float, odometry: Odometry | None = None) -> list[tuple[Track, VehiclePose]]:
        """Each track with its pose predicted for a frame at ``t_ms`` (the tracker is not moved)."""
        dt_s = 0.0 if self._last_ms is None else (t_ms - self._last_ms) / 1000.0
        motion = None if odometry is None else interval_odometry(self._last_odometry, odometry)[0]
        return [(tr, tr.predicted_pose(dt_s, motion)) for tr in self.tracks]

    def target(self) -> Track | None:
        """The current target's track (as of the last step), or None."""
        return next((tr for tr in self.tracks if tr.id == self.target_id), None)

    def step(self, t_ms: float, measurements: list[Observation], odometry: Odometry | None = None,
             chosen: int | None = BY_RULE, unclear: bool = False) -> TrackerState:
        """Predict, associate, drop stale tracks, choose the target.

        ``chosen``: the index in ``measurements`` of the frame's target (the estimator's), None where the frame
        chose none, ``BY_RULE`` for the target rule's choice among ``measurements``; only its track, once
        confirmed, can become the target when there is none. ``unclear``: the frame says the target is not
        clear (``target_unclear``): the target is released and none is chosen this step.
        """
        dt_s = 0.0 if self._last_ms is None else (t_ms - self._last_ms) / 1000.0
        self._last_ms = t_ms
        motion, spread = (None, None) if odometry is None else interval_odometry(self._last_odometry, odometry)
        self._last_odometry = odometry
        for tr in self.tracks:
            tr.predict(dt_s, motion, spread)
        track_of = self._associate(t_ms, measurements)
        self.tracks = [tr for tr in self.tracks if t_ms - tr.last_update_ms <= self.settings.drop_after_ms]
        if unclear:
            self.target_id, self._switch_to, self._switch_frames = None, None, 0
            return TrackerState(None, list(self.tracks), False)
        if chosen == BY_RULE:
            chosen = self._rule_choice([m.pose for m in measurements])
        target = self._choose_target(None if chosen is None else track_of.get(chosen))
        return TrackerState(target, list(self.tracks), target is not None and target.id in track_of.values())

    def _associate(self, t_ms: float, measurements: list[Observation]) -> dict[int, int]:
        """Each measurement to the nearest track within the gate (one each), or a new track: the track id each
        measurement updated or started, by measurement index."""
        gate2 = self.settings.gate_sigma**2
        pairs = sorted((tr.mahalanobis2(m), ti, mi) for ti, tr in enumerate(self.tracks)
                       for mi, m in enumerate(measurements))
        used_t: set[int] = set()
        track_of: dict[int, int] = {}
        for d2, ti, mi in pairs:
            if d2 > gate2 or ti in used_t or mi in track_of:
                continue
            used_t.add(ti)
            self.tracks[ti].update(measurements[mi], t_ms, self.settings.confirm_after,
                                   self.settings.type_switch_frames)
            track_of[mi] = self.tracks[ti].id
        for mi, m in enumerate(measurements):
            if mi not in track_of and len(self.tracks) < self.max_tracks:
                self.tracks.append(Track(self._next_id, m, t_ms))
                track_of[mi] = self._next_id
                self._next_id += 1
        return track_of

    def _choose_target(self, first: int | None) -> Track | None:
        """The target: sticky, so a neighbour near the rule's boundary never takes its place, but not for good.

        Without a target, the track ``first`` (the frame's own choice) becomes it once confirmed. Where the
        first frames saw only a neighbour (the target farther, occluded, not yet accepted), the
        neighbour was the rule's choice then; once the rule prefers another confirmed track by
        ``switch_margin_mm`` for ``switch_after_frames`` consecutive steps, that one becomes the target.
        """
        by_id = {tr.id: tr for tr in self.tracks}
        # The upper pallets of a stack (standing on any track, confirmed or not) are never the target.
        up = stacked_tracks(self.tracks, self.pallet)
        confirmed = [tr for tr in self.tracks if tr.confirmed and tr.id not in up]
        chosen = select_target([tr.pose() for tr in confirmed], self.target_settings)
        current = by_id.get(self.target_id) if self.target_id is not None and self.target_id not in up else None
        if current is None:
            self._switch_to, self._switch_frames = None, 0
            start = next((tr for tr in confirmed if tr.id == first), None)
            self.target_id = None if start is None else start.id
            return start
        rival = None if chosen is None or confirmed[chosen] is current else confirmed[chosen]
        if rival is None or not self._clearly_preferred(rival, current):
            self._switch_to, self._switch_frames = None, 0
            return current
        self._switch_frames = self._switch_frames + 1 if self._switch_to == rival.id else 1
        self._switch_to = rival.id
        if self._switch_frames < self.settings.switch_after_frames:
            return current
        self.target_id, self._switch_to, self._switch_frames = rival.id, None, 0
        return rival

    def _rule_choice(self, poses: list[VehiclePose]) -> int | None:
        """The target rule's choice among one frame's poses, those standing on another excluded (as the
        estimator chooses)."""
        free = [k for k, up in enumerate(standing_on_another(poses, self.pallet)) if not up]
        k = select_target([poses[i] for i in free], self.target_settings)
        return None if k is None else free[k]

    def _clearly_preferred(self, rival: Track, current: Track) -> bool:
        """Whether the target rule prefers ``rival`` to ``current`` by the switch margin."""
        pts = [(p.x_mm, p.y_mm) for p in (rival.pose(), current.pose())]
        keys = target_rule.preference(pts, self.target_settings)
        return keys is None or keys[1] - keys[0] >= self.settings.switch_margin_mm


def standing_on_another(poses: list[VehiclePose], pallet: PalletType) -> list[bool]:
    """Whether each vehicle-frame pose (x forward, y left, z up) stands on another of ``poses`` (a stack)."""
    return target_rule.on_another([(p.x_mm, p.y_mm, p.z_mm) for p in poses], pallet.face_width_mm, pallet.height_mm)


def stacked_tracks(tracks: list[Track], pallet: PalletType) -> set[int]:
    """The ids of the tracks standing on another track."""
    up = standing_on_another([tr.pose() for tr in tracks], pallet)
    return {tr.id for tr, u in zip(tracks, up, strict=True) if u}


def select_target(poses: list[VehiclePose], rule: TargetSettings) -> int | None:
    """Index of the pallet the rule picks (vehicle frame: x forward, y left), or None."""
    return target_rule.choose([(p.x_mm, p.y_mm) for p in poses], rule)
