"""Boxes turned about gravity in the level frame: the drop volume, and how much of an object lies inside one.

One convention for the simulator's truth and the appliance's volume check, so that both speak of the same box:
a box is ``lo``..``hi`` in a local frame turned by ``yaw_deg`` about the level frame's y (gravity, down) and moved
to ``origin``, local x mapping to (cos, 0, −sin) as for :class:`appliance.geometry.PalletPose` and the simulator's
``SceneBox``. The drop volume's local frame is the beam's: x along the beam, y down, z into the rack, origin on
the front beam's top front edge where the vehicle's forward axis crosses it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from appliance.geometry import rot_y
from appliance.pallet_types import PalletType
from appliance.settings import PutawaySettings

#: an object counts as occupying a volume when its part inside is at least this in every dimension (issue 20)
OCCUPIED_MIN_MM = 50.0


@dataclass(frozen=True)
class YawBox:
    """A box in the level frame (module docstring)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    yaw_deg: float
    origin: tuple[float, float, float]

    def __post_init__(self) -> None:
        if any(not h > lo for lo, h in zip(self.lo, self.hi, strict=True)):
            raise ValueError(f"box: hi {self.hi} must exceed lo {self.lo} on every axis")

    def rotation(self) -> np.ndarray:
        """Level-from-local rotation."""
        return rot_y(math.radians(self.yaw_deg))

    def to_local(self, points_level: np.ndarray) -> np.ndarray:
        """N×3 level-frame points in the box's local frame."""
        return (np.asarray(points_level, dtype=np.float64) - np.asarray(self.origin)) @ self.rotation()

    def contains(self, points_level: np.ndarray) -> np.ndarray:
        """Which of N×3 level-frame points lie inside (boolean N)."""
        q = self.to_local(points_level)
        return np.all((q >= np.asarray(self.lo)) & (q <= np.asarray(self.hi)), axis=1)

    def corners(self) -> np.ndarray:
        """8×3 level-frame corners, index = bx + 2·by + 4·bz (b = 0 lo, 1 hi), as the simulator's boxes."""
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        bits = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], dtype=float)
        return (lo + bits * (hi - lo)) @ self.rotation().T + np.asarray(self.origin, float)

    def grown(self, by_mm: float) -> YawBox:
        return YawBox(tuple(v - by_mm for v in self.lo), tuple(v + by_mm for v in self.hi),  # type: ignore[arg-type]
                      self.yaw_deg, self.origin)

    def to_dict(self) -> dict[str, object]:
        return {"lo": [round(v, 1) for v in self.lo], "hi": [round(v, 1) for v in self.hi],
                "yaw_deg": round(self.yaw_deg, 4), "origin": [round(v, 1) for v in self.origin]}

    @staticmethod
    def from_dict(d: dict) -> YawBox:
        return YawBox(tuple(d["lo"]), tuple(d["hi"]), float(d["yaw_deg"]), tuple(d["origin"]))  # type: ignore


def drop_box(edge_level: np.ndarray, yaw_deg: float, settings: PutawaySettings, pallet: PalletType) -> YawBox:
    """The default drop volume (:class:`~appliance.settings.PutawaySettings`) of a beam whose top front edge passes
    through ``edge_level`` (where the forward axis crosses it) turned by ``yaw_deg`` (level frame)."""
    half = pallet.face_width_mm / 2.0 + settings.margin_mm
    front = -settings.overhang_mm - settings.margin_mm
    back = -settings.overhang_mm + pallet.length_mm + settings.margin_mm
    return YawBox((-half, -settings.clearance_mm, front), (half, -settings.bottom_gap_mm, back), yaw_deg,
                  tuple(float(v) for v in edge_level))  # type: ignore[arg-type]


def drop_point(edge_level: np.ndarray, yaw_deg: float, settings: PutawaySettings, pallet: PalletType) -> np.ndarray:
    """The placed pallet's reference point (level frame): its face ``overhang_mm`` ahead of the beam's front face,
    its underside on the beam's top."""
    local = np.array([0.0, -pallet.reference_height_mm, -settings.overhang_mm])
    return rot_y(math.radians(yaw_deg)) @ local + np.asarray(edge_level, dtype=np.float64)


def _clip(poly: list[tuple[float, float]], axis: int, bound: float, keep_below: bool) -> list[tuple[float, float]]:
    """Sutherland–Hodgman: the part of a polygon on one side of the line coordinate[axis] = bound."""
    out: list[tuple[float, float]] = []
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        a_in = a[axis] <= bound if keep_below else a[axis] >= bound
        b_in = b[axis] <= bound if keep_below else b[axis] >= bound
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (bound - a[axis]) / (b[axis] - a[axis])
            out.append((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])))
    return out


def _min_width(poly: list[tuple[float, float]]) -> float:
    """The width of a convex polygon: the least, over its edges, of the farthest vertex from the edge's line."""
    best = math.inf
    n = len(poly)
    for i in range(n):
        (x0, z0), (x1, z1) = poly[i], poly[(i + 1) % n]
        length = math.hypot(x1 - x0, z1 - z0)
        if length < 1e-9:
            continue
        far = max(abs((x1 - x0) * (z - z0) - (z1 - z0) * (x - x0)) / length for x, z in poly)
        best = min(best, far)
    return 0.0 if best is math.inf else best


def overlap_mm(corners_level: np.ndarray, box: YawBox) -> tuple[float, float]:
    """(horizontal width, height) of the part of an object inside ``box``, (0, 0) when it misses.

    ``corners_level``: the 8 corners of a box turned about gravity only (index = bx + 2·by + 4·bz, as
    :meth:`YawBox.corners`); its footprint is clipped to the box's and the width is the clipped polygon's least
    width, so a sliver along a side counts as thin however long it is.
    """
    q = box.to_local(np.asarray(corners_level, dtype=np.float64).reshape(8, 3))
    y0, y1 = max(float(q[:, 1].min()), box.lo[1]), min(float(q[:, 1].max()), box.hi[1])
    if y1 <= y0:
        return 0.0, 0.0
    poly = [(float(q[i, 0]), float(q[i, 2])) for i in (0, 1, 5, 4)]
    for axis, lo, hi in ((0, box.lo[0], box.hi[0]), (1, box.lo[2], box.hi[2])):
        poly = _clip(poly, axis, hi, True)
        if len(poly) < 3:
            return 0.0, 0.0
        poly = _clip(poly, axis, lo, False)
        if len(poly) < 3:
            return 0.0, 0.0
    width = _min_width(poly)
    return (width, y1 - y0) if width > 0 else (0.0, 0.0)


def volume_state(objects: list[np.ndarray], box: YawBox) -> str:
    """What a volume truly holds: "occupied" (an object's part inside is >= OCCUPIED_MIN_MM in every dimension),
    "marginal" (something reaches in, less than that) or "empty"."""
    state = "empty"
    for corners in objects:
        width, height = overlap_mm(corners, box)
        if width >= OCCUPIED_MIN_MM and height >= OCCUPIED_MIN_MM:
            return "occupied"
        if width > 0 and height > 0:
            state = "marginal"
    return state
