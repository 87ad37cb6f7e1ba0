"""The vehicle frame and the misalignment angles the PLC steers by.

Vehicle frame (ISO 8855 / ROS REP-103): x forward, y left, z up, mm, origin
at the fork centre on the floor. The camera sits in it at ``[mount]`` x/y and
``height_mm``, tilted by pitch/roll and turned by ``yaw_deg`` (positive = left).

α, β and distance follow Vieira's dissertation (seed 003, chapter 5):
α is the angle at the fork centre between the vehicle's forward axis and the
line to the pallet's reference point (0° when centred, negative when the
pallet is to the right); β is the angle at the reference point between the
line back to the fork centre and the line to the pallet's right end (as seen
from the vehicle) — 90° when the vehicle is centred and square, obtuse when
the pallet sits to the right of the forks (figs. 28, 32–35); distance is
fork centre to reference point in the floor plane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from appliance.geometry import Mount, PalletPose, rot_z
from appliance.settings import MountSettings

# level (x right, y down, z forward) → vehicle axes (x forward, y left, z up)
_VEHICLE_FROM_LEVEL_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class Odometry:
    """Vehicle motion, as the vehicle reports it: forward speed (mm/s) and yaw rate (deg/s, left positive)."""

    speed_mm_s: float = 0.0
    yaw_rate_deg_s: float = 0.0

    def to_dict(self) -> dict[str, float]:
        return {"speed_mm_s": self.speed_mm_s, "yaw_rate_deg_s": self.yaw_rate_deg_s}


@dataclass(frozen=True)
class VehiclePose:
    """A pallet reference point in the vehicle frame; ``yaw_deg`` is the heading
    of the pallet's depth axis (pointing away from the vehicle), counter-
    clockwise seen from above, 0 when the face is square to the vehicle."""

    x_mm: float
    y_mm: float
    z_mm: float
    yaw_deg: float

    def to_dict(self) -> dict[str, float]:
        return {"x_mm": self.x_mm, "y_mm": self.y_mm, "z_mm": self.z_mm, "yaw_deg": self.yaw_deg}


@dataclass(frozen=True)
class Misalignment:
    alpha_deg: float
    beta_deg: float
    distance_mm: float


class VehicleFrame:
    """Transforms between the level camera frame and the vehicle frame."""

    def __init__(self, mount: MountSettings) -> None:
        self.settings = mount
        self.mount = Mount(mount.height_mm, mount.pitch_deg, mount.roll_deg)
        self._rot = rot_z(math.radians(mount.yaw_deg)) @ _VEHICLE_FROM_LEVEL_AXES
        self._origin = np.array([mount.x_mm, mount.y_mm, mount.height_mm])

    def point_from_level(self, p_level_mm: np.ndarray) -> np.ndarray:
        return self._rot @ np.asarray(p_level_mm, dtype=np.float64) + self._origin

    def point_to_level(self, p_vehicle_mm: np.ndarray) -> np.ndarray:
        return self._rot.T @ (np.asarray(p_vehicle_mm, dtype=np.float64) - self._origin)

    def pose_from_level(self, pose: PalletPose) -> VehiclePose:
        """Level-frame yaw is about gravity pointing down, so it changes sign in z-up."""
        p = self.point_from_level(pose.translation())
        return VehiclePose(float(p[0]), float(p[1]), float(p[2]), self.settings.yaw_deg - pose.yaw_deg)

    def pose_to_level(self, pose: VehiclePose) -> PalletPose:
        p = self.point_to_level(np.array([pose.x_mm, pose.y_mm, pose.z_mm]))
        return PalletPose(float(p[0]), float(p[1]), float(p[2]), self.settings.yaw_deg - pose.yaw_deg)


def misalignment(pose: VehiclePose) -> Misalignment:
    """α, β, distance of seed 003 ch. 5 from a pallet pose in the vehicle frame."""
    x, y = pose.x_mm, pose.y_mm
    distance = math.hypot(x, y)
    alpha = math.degrees(math.atan2(y, x))
    psi = math.radians(pose.yaw_deg)
    right = np.array([math.sin(psi), -math.cos(psi)])          # pallet's right end direction, seen from the vehicle
    back = np.array([-x, -y]) / distance if distance > 0 else np.array([-1.0, 0.0])
    beta = math.degrees(math.acos(float(np.clip(back @ right, -1.0, 1.0))))
    return Misalignment(alpha, beta, distance)
