"""A depth frame's points in the level frame, once per frame, for the beam search and the volume check.

The estimator's levelling (:mod:`appliance.estimator.level`) gives level z and y as the camera depth times two
per-pixel factors of the mount; put-away also needs level x (a beam runs across the image), which is the third
row of the same rotation. The working image is the estimator's (every ``work_step``-th pixel: 424 columns at
848), which keeps both checks within a few milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.estimator.level import FactorCache, sanitize_depth, work_step
from appliance.geometry import Intrinsics, Mount, project_uv


@dataclass(frozen=True)
class LevelCloud:
    """Level-frame x (right), y (down), z (forward) of every working pixel, mm (float32; ``valid``: depth within
    the range), the working camera depth (every depth the camera gave, 0 = none: a ray cast reads how far it got),
    and what it takes to project level points back into that image."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    valid: np.ndarray
    depth: np.ndarray
    step: int
    intrinsics: Intrinsics
    level_from_camera: np.ndarray
    #: level y of the floor (the mount's height: the camera height above the floor)
    floor_y_mm: float

    def project(self, points_level: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """N×3 level points → (working column, working row, camera depth mm) per point (floats)."""
        cam = np.asarray(points_level, dtype=np.float64) @ self.level_from_camera     # row form of R_lcᵀ · p
        z = cam[:, 2]
        u, v = project_uv(self.intrinsics, np.column_stack([cam[:, :2], np.where(z > 1e-6, z, 1e-6)]))
        return u / self.step, v / self.step, z


class CloudMaker:
    """Builds :class:`LevelCloud` s, keeping the per-pixel factors of the last mounts (:class:`FactorCache`) and the
    level-x factor beside them."""

    def __init__(self) -> None:
        self._factors = FactorCache()
        self._x_key: tuple | None = None
        self._x_factor: np.ndarray | None = None

    def _fx(self, intr: Intrinsics, mount: Mount, step: int) -> np.ndarray:
        key = (intr, float(mount.pitch_deg), float(mount.roll_deg), step)
        if key != self._x_key or self._x_factor is None:
            rot = Mount(0.0, mount.pitch_deg, mount.roll_deg).level_from_camera()
            rx = (np.arange(0, intr.width, step, dtype=np.float64) - intr.cx) / intr.fx
            ry = (np.arange(0, intr.height, step, dtype=np.float64) - intr.cy) / intr.fy
            self._x_factor = ((rot[0, 0] * rx).astype(np.float32)[None, :]
                              + (rot[0, 1] * ry + rot[0, 2]).astype(np.float32)[:, None])
            self._x_key = key
        return self._x_factor

    def __call__(self, depth: np.ndarray, depth_scale_m: float, intr: Intrinsics, mount: Mount,
                 max_range_mm: float) -> LevelCloud:
        step = work_step(intr.width)
        work = np.ascontiguousarray(sanitize_depth(depth[::step, ::step], depth_scale_m))
        fz, fy = self._factors(intr, float(mount.pitch_deg), float(mount.roll_deg), step)
        fx = self._fx(intr, mount, step)
        # points beyond the range are not measured ones, but their depth still says the ray got that far
        valid = (work > 0) & (work <= max_range_mm)
        return LevelCloud(work * fx, work * fy, work * fz, valid, work, step, intr, mount.level_from_camera(),
                          float(mount.height_mm))
