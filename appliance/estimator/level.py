"""Step 1: level the frame with the camera mount (thesis §3.3.5 assumption made true).

The method assumes pallet pitch and roll are zero. That holds in the ``level``
frame of :mod:`appliance.geometry` (y along gravity), not in the camera frame of
a camera pitched down. Levelling a depth image costs one multiplication per
pixel: a pixel's level-frame forward distance and height are its camera depth
times two per-pixel factors that depend only on the intrinsics and the mount,
so the factors are computed once and cached.

The working images are decimated (every ``step``-th pixel) so that the 2-D
stages cost the same at any stream resolution; the crop and the point cloud use
the full-resolution depth.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from appliance.geometry import Intrinsics, Mount

#: the 2-D stages run on about this many columns (848 → step 2, 176 → step 1)
WORK_WIDTH_PX = 424
#: object pixels lower than this above the floor are floor (D415 noise at 3 m is ~10 mm)
FLOOR_MARGIN_MM = 20.0
#: non-floor pixels within this height above the floor touch it (block and board bottoms)
CONTACT_BAND_MM = 45.0


@dataclass(frozen=True)
class LevelView:
    """A depth frame expressed in the level frame, at working and full resolution.

    ``z`` is the level forward distance of each working pixel (mm, 0 = no data or
    floor), ``contact`` marks object pixels that touch the floor, ``depth`` is
    the full-resolution camera depth (mm, 0 = no data).
    """

    z: np.ndarray
    contact: np.ndarray | None
    depth: np.ndarray
    depth_work: np.ndarray
    step: int
    intrinsics: Intrinsics
    level_from_camera: np.ndarray
    floor_y_mm: float | None

    def to_full(self, uv_work: np.ndarray) -> np.ndarray:
        """Working-image pixel coordinates → full-resolution pixel coordinates."""
        return np.asarray(uv_work, dtype=np.float64) * self.step


def work_step(width: int) -> int:
    """Decimation step for a stream width: the 2-D stages never see more than ~2×WORK_WIDTH_PX columns."""
    return max(1, round(width / WORK_WIDTH_PX))


@functools.lru_cache(maxsize=8)
def _factors(intr: Intrinsics, pitch_deg: float, roll_deg: float, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel factors f_z, f_y so that level z = f_z·depth and level y = f_y·depth."""
    rot = Mount(0.0, pitch_deg, roll_deg).level_from_camera()
    u = np.arange(0, intr.width, step, dtype=np.float64)
    v = np.arange(0, intr.height, step, dtype=np.float64)
    rx = ((u - intr.cx) / intr.fx)[None, :]
    ry = ((v - intr.cy) / intr.fy)[:, None]
    fz = rot[2, 0] * rx + rot[2, 1] * ry + rot[2, 2]
    fy = rot[1, 0] * rx + rot[1, 1] * ry + rot[1, 2]
    return fz.astype(np.float32), fy.astype(np.float32)


def sanitize_depth(depth: np.ndarray, depth_scale_m: float) -> np.ndarray:
    """Camera depth in mm as float32 with every unusable value (NaN, inf, ≤ 0) set to 0."""
    if depth.dtype == np.uint16:
        return depth.astype(np.float32) * np.float32(depth_scale_m * 1000.0)
    out = np.asarray(depth, dtype=np.float32) * np.float32(depth_scale_m * 1000.0)
    out[~np.isfinite(out) | (out < 0.0)] = 0.0
    return out


def level_frame(depth_mm: np.ndarray, intr: Intrinsics, mount: Mount, floor_known: bool) -> LevelView:
    """Level a sanitized depth image (mm). Floor pixels are blanked only when the mount height is known."""
    step = work_step(intr.width)
    fz, fy = _factors(intr, float(mount.pitch_deg), float(mount.roll_deg), step)
    work = depth_mm[::step, ::step]
    z = work * fz
    contact = None
    floor_y = None
    if floor_known:
        floor_y = float(mount.height_mm)
        y = work * fy
        z[y > floor_y - FLOOR_MARGIN_MM] = 0.0
        contact = ((y > floor_y - CONTACT_BAND_MM) & (z > 0)).astype(np.uint8) * 255
    return LevelView(z=z, contact=contact, depth=depth_mm, depth_work=work, step=step, intrinsics=intr,
                     level_from_camera=mount.level_from_camera(), floor_y_mm=floor_y)


def level_points(view: LevelView, uv_full: np.ndarray, depth_mm: np.ndarray) -> np.ndarray:
    """Full-resolution pixels with camera depth → N×3 level-frame points (mm)."""
    intr = view.intrinsics
    uv = np.asarray(uv_full, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(depth_mm, dtype=np.float64).reshape(-1)
    cam = np.stack([(uv[:, 0] - intr.cx) / intr.fx * d, (uv[:, 1] - intr.cy) / intr.fy * d, d], axis=-1)
    return cam @ view.level_from_camera.T
