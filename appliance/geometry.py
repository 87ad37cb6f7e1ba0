"""Intrinsics, deprojection and the named frames of docs/frames.md.

Every length is in millimetres, every angle stored in radians inside arrays and
exposed in degrees (``_deg``) at interfaces. The frames:

- ``camera``: RealSense optical frame, x right, y down, z forward.
- ``level``: origin at the camera, y along gravity (down), z forward and
  horizontal, x right. The mount pitch/roll take ``camera`` to ``level``; the
  estimator works here because pallet pitch and roll are zero in it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth image (pixels), RealSense conventions."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = "none"
    coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"intrinsics: image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"intrinsics: focal lengths must be positive, got fx={self.fx} fy={self.fy}")

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same lens at another resolution (the D415 scales its modes this way)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(width, height, self.fx * sx, self.fy * sy,
                          (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                          self.distortion_model, self.coeffs)

    def to_dict(self) -> dict[str, object]:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "distortion_model": self.distortion_model,
                "coeffs": list(self.coeffs)}


def d415_intrinsics(width: int = 848, height: int = 480) -> Intrinsics:
    """Nominal D415 depth intrinsics (HFOV ≈ 65°) for a stream mode.

    From a D415's factory calibration at 1280×720: fx = fy ≈ 940, principal
    point near the centre. Other modes are scaled from it.
    """
    base = Intrinsics(1280, 720, 940.0, 940.0, 639.5, 359.5)
    return base if (width, height) == (1280, 720) else base.scaled(width, height)


def deproject_pixels(intr: Intrinsics, u: np.ndarray, v: np.ndarray, z_mm: np.ndarray) -> np.ndarray:
    """Pixels (u, v) with depth z (mm, along the optical axis) → N×3 camera points (mm).

    Eq. 2.2 of the thesis: X = d·K⁻¹·[u v 1]ᵀ. Depth images from the D415 are
    rectified, so the distortion model is "none"/Brown-Conrady with zero
    coefficients and is not applied.
    """
    z = np.asarray(z_mm, dtype=np.float64)
    x = (np.asarray(u, dtype=np.float64) - intr.cx) / intr.fx * z
    y = (np.asarray(v, dtype=np.float64) - intr.cy) / intr.fy * z
    return np.stack([x, y, z], axis=-1)


def project_points(intr: Intrinsics, points_mm: np.ndarray) -> np.ndarray:
    """N×3 camera points (mm) → N×2 pixel coordinates (u, v); z must be > 0."""
    return np.stack(project_uv(intr, points_mm), axis=-1)


def project_uv(intr: Intrinsics, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`project_points` as separate u and v arrays (callers that read them apart skip the stacking)."""
    p = np.asarray(points_mm, dtype=np.float64)
    return p[:, 0] / p[:, 2] * intr.fx + intr.cx, p[:, 1] / p[:, 2] * intr.fy + intr.cy


def rot_x(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Mount:
    """Camera mount: height of the optical centre above the floor and its tilt.

    ``pitch_deg`` negative = looking down; ``roll_deg`` positive = the image's
    x axis turned towards its y axis (clockwise seen from behind the camera).
    """

    height_mm: float = 600.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0

    def level_from_camera(self) -> np.ndarray:
        """Rotation taking camera-frame vectors into the level frame."""
        return rot_x(math.radians(self.pitch_deg)) @ rot_z(math.radians(self.roll_deg))

    def to_dict(self) -> dict[str, float]:
        return {"height_mm": self.height_mm, "pitch_deg": self.pitch_deg, "roll_deg": self.roll_deg}


@dataclass(frozen=True)
class PalletPose:
    """Pose of a pallet's reference point, 4 DoF in the level frame.

    ``yaw_deg`` is a rotation about the level y (gravity, pointing down) axis,
    positive when the pallet's right side, as seen from the camera, is nearer.
    The pallet's own axes match the level frame at yaw 0: x right, y down,
    z away from the camera (into the pallet).
    """

    x_mm: float
    y_mm: float
    z_mm: float
    yaw_deg: float

    def rotation(self) -> np.ndarray:
        return rot_y(math.radians(self.yaw_deg))

    def translation(self) -> np.ndarray:
        return np.array([self.x_mm, self.y_mm, self.z_mm])

    def matrix(self) -> np.ndarray:
        """4×4 level-from-pallet transform."""
        t = np.eye(4)
        t[:3, :3] = self.rotation()
        t[:3, 3] = self.translation()
        return t

    @staticmethod
    def from_matrix(t: np.ndarray) -> PalletPose:
        """Project a rigid 4×4 transform to 4 DoF (yaw from the rotated x axis)."""
        x_axis = t[:3, 0]
        yaw = math.degrees(math.atan2(-x_axis[2], x_axis[0]))
        return PalletPose(float(t[0, 3]), float(t[1, 3]), float(t[2, 3]), yaw)

    def to_dict(self) -> dict[str, float]:
        return {"x_mm": self.x_mm, "y_mm": self.y_mm, "z_mm": self.z_mm, "yaw_deg": self.yaw_deg}


@dataclass(frozen=True)
class CameraPose:
    """Reference point and yaw of a pallet expressed in the camera optical frame.

    Ground truth and ``palletd replay`` report this: the reference point in
    camera coordinates and the yaw about gravity (level-frame definition).
    """

    x_mm: float
    y_mm: float
    z_mm: float
    yaw_deg: float
    extra: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, float]:
        return {"x_mm": self.x_mm, "y_mm": self.y_mm, "z_mm": self.z_mm, "yaw_deg": self.yaw_deg}


def level_to_camera_pose(pose: PalletPose, mount: Mount) -> CameraPose:
    """Express a level-frame pallet pose in the camera optical frame."""
    p = mount.level_from_camera().T @ pose.translation()
    return CameraPose(float(p[0]), float(p[1]), float(p[2]), pose.yaw_deg)


def camera_to_level_pose(pose: CameraPose, mount: Mount) -> PalletPose:
    """Inverse of :func:`level_to_camera_pose`."""
    p = mount.level_from_camera() @ np.array([pose.x_mm, pose.y_mm, pose.z_mm])
    return PalletPose(float(p[0]), float(p[1]), float(p[2]), pose.yaw_deg)
