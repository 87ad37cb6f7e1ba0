"""Step 3: rectangle detection by border following (thesis §3.3.2).

OpenCV's ``findContours`` implements Suzuki–Abe border following. With
``RETR_CCOMP`` it returns a two-level hierarchy: outer borders of solid shapes
and the borders of the holes inside them, so the fork pockets (holes in the
face) and the face itself (a solid) come out separately. Each border is
approximated by its minimum-area rectangle; shapes that fill that rectangle
poorly are not rectangles and are dropped, as are ones too small or too large
in pixels to be a pocket or face anywhere in the working range.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: a contour must fill at least this fraction of its minimum-area rectangle
MIN_FILL = 0.7


@dataclass(frozen=True)
class Rect:
    """A rectangle in working-image pixels: corners TL, TR, BR, BL (x, y) and whether it is a hole."""

    corners: np.ndarray
    hole: bool

    @property
    def width_px(self) -> float:
        c = self.corners
        return float((np.linalg.norm(c[1] - c[0]) + np.linalg.norm(c[2] - c[3])) / 2.0)

    @property
    def height_px(self) -> float:
        c = self.corners
        return float((np.linalg.norm(c[3] - c[0]) + np.linalg.norm(c[2] - c[1])) / 2.0)

    @property
    def centre(self) -> np.ndarray:
        return self.corners.mean(axis=0)


def order_corners(pts: np.ndarray) -> np.ndarray:
    """Four points → TL, TR, BR, BL (image y down), valid for rotations below 45°."""
    pts = np.asarray(pts, dtype=np.float64).reshape(4, 2)
    s = pts[:, 0] + pts[:, 1]
    d = pts[:, 1] - pts[:, 0]
    return np.array([pts[np.argmin(s)], pts[np.argmin(d)], pts[np.argmax(s)], pts[np.argmax(d)]])


Contours = tuple[tuple[np.ndarray, ...], np.ndarray]


def contours(mask: np.ndarray) -> Contours:
    """Suzuki–Abe borders of a 0/255 mask with their parents (−1 = outer border of a solid)."""
    found, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if hierarchy is None:
        return (), np.zeros(0, dtype=np.int32)
    return tuple(found), hierarchy[0][:, 3]


#: the bounding sizes of the last few border sets (a slice's borders are searched for holes, solids and faces)
_SIZES_CACHE: list[tuple[tuple[np.ndarray, ...], tuple[np.ndarray, np.ndarray, np.ndarray]]] = []
_SIZES_CACHE_LEN = 4


def bounding_sizes(found: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points, width, height) of each border's bounding box, as ``cv2.boundingRect`` gives them, vectorised
    (and remembered for the last few border sets: the same borders are searched several times)."""
    for seen, sizes in _SIZES_CACHE:
        if seen is found:
            return sizes
    sizes = _bounding_sizes(found)
    _SIZES_CACHE.insert(0, (found, sizes))
    del _SIZES_CACHE[_SIZES_CACHE_LEN:]
    return sizes


def _bounding_sizes(found: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lens = np.fromiter((len(c) for c in found), dtype=np.int64, count=len(found))
    pts = np.concatenate(found).reshape(-1, 2)
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
    w = np.maximum.reduceat(pts[:, 0], starts) - np.minimum.reduceat(pts[:, 0], starts) + 1
    h = np.maximum.reduceat(pts[:, 1], starts) - np.minimum.reduceat(pts[:, 1], starts) + 1
    return lens, w, h


def find_rectangles(mask: np.ndarray, min_w: float, min_h: float, max_w: float, max_h: float,
                    holes_only: bool = False, solid_fill: float = MIN_FILL,
                    borders: Contours | None = None) -> list[Rect]:
    """Rectangles (holes and solids) of a 0/255 mask within the given pixel size limits.

    ``borders`` reuses the :func:`contours` of the same mask. A hole's border
    runs over the solid pixels around it, half a pixel outside
    the hole's edge, so hole rectangles are shrunk by half a pixel per side.
    A pallet face with open pockets fills only ~60 % of its rectangle, so
    solids have their own ``solid_fill`` limit.
    """
    found, parents = borders if borders is not None else contours(mask)
    out: list[Rect] = []
    if not found:
        return out
    # Bounding boxes of all borders at once; a simple chain of < 4 points is a speck or a line, never a rectangle.
    lens, w, h = bounding_sizes(found)
    cand = (lens >= 4) & (w >= min_w) & (h >= min_h) & (w <= max_w * 1.5) & (h <= max_h * 1.5)
    if holes_only:
        cand &= parents != -1
    for k in np.flatnonzero(cand):
        contour = found[k]
        hole = parents[k] != -1
        (cx, cy), (rw, rh), angle = cv2.minAreaRect(contour)
        if rw * rh <= 0 or cv2.contourArea(contour) < (MIN_FILL if hole else solid_fill) * rw * rh:
            continue
        if hole:
            rw, rh = rw - 1.0, rh - 1.0
        corners = order_corners(cv2.boxPoints(((cx, cy), (rw, rh), angle)))
        rect = Rect(corners, bool(hole))
        if min_w <= rect.width_px <= max_w and min_h <= rect.height_px <= max_h:
            out.append(rect)
    return out

