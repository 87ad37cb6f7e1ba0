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

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

#: a contour must fill at least this fraction of its minimum-area rectangle
MIN_FILL = 0.7
#: a hole's core (:func:`core_rect`) is opened with this fraction of its largest half-thickness: a pocket's
#: bites and leaks are a few px wide, the pocket itself over 10 px high from 3 m on
CORE_RADIUS = 0.35


@dataclass(frozen=True)
class Rect:
    """A rectangle in working-image pixels: corners TL, TR, BR, BL (x, y) and whether it is a hole."""

    corners: np.ndarray
    hole: bool
    #: the hole's core (:func:`core_rect`), not its whole border: a weaker find (see ``PocketPair.weak``)
    core: bool = False

    @functools.cached_property
    def width_px(self) -> float:
        (x0, y0), (x1, y1), (x2, y2), (x3, y3) = self.corners.tolist()
        return (_length(x1 - x0, y1 - y0) + _length(x2 - x3, y2 - y3)) / 2.0

    @functools.cached_property
    def height_px(self) -> float:
        (x0, y0), (x1, y1), (x2, y2), (x3, y3) = self.corners.tolist()
        return (_length(x3 - x0, y3 - y0) + _length(x2 - x1, y2 - y1)) / 2.0

    @property
    def centre(self) -> np.ndarray:
        return self.corners.mean(axis=0)


def _length(dx: float, dy: float) -> float:
    """The length of (dx, dy) as ``np.linalg.norm`` computes it (√(dx² + dy²)), without the array overhead."""
    return math.sqrt(dx * dx + dy * dy)


def order_corners(pts: np.ndarray) -> np.ndarray:
    """Four points → TL, TR, BR, BL (image y down), valid for rotations below 45°."""
    p = np.asarray(pts, dtype=np.float64).reshape(4, 2).tolist()
    s = [x + y for x, y in p]
    d = [y - x for x, y in p]
    # the first index of the extreme, as np.argmin / np.argmax give it (min and max return the first one too)
    k = range(4)
    return np.array([p[min(k, key=s.__getitem__)], p[min(k, key=d.__getitem__)], p[max(k, key=s.__getitem__)],
                     p[max(k, key=d.__getitem__)]])


@dataclass(frozen=True, eq=False)
class Borders:
    """One slice's Suzuki–Abe borders (:func:`contours`) and what the searches of them share.

    A slice's borders are searched for holes, then for solids and, after all slices, for faces
    (:mod:`~appliance.estimator.front_view`): their bounding boxes are computed once, when first asked for, and
    kept here (the estimator keeps the slice's borders for its frame)."""

    found: tuple[np.ndarray, ...]
    #: each border's parent (−1: the outer border of a solid, else a hole's)
    parents: np.ndarray

    @functools.cached_property
    def sizes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`bounding_sizes` of the borders (at least one)."""
        return bounding_sizes(self.found)

    @functools.cached_property
    def boxes(self) -> list[tuple[int, bool, int, int]]:
        """(index, is a hole, width, height) of each border of 4 points or more, in order (see :func:`_boxes`)."""
        return _boxes(self)


def contours(mask: np.ndarray, box: tuple[int, int, int, int] | None = None) -> Borders:
    """Suzuki–Abe borders of a 0/255 mask with their parents (−1 = outer border of a solid).

    ``box`` (x0, y0, x1, y1): a box with a zero margin around all of the mask's solid pixels
    (:func:`~appliance.estimator.slicing.grown_box`), where the borders are followed alone (~60 µs instead of
    ~75 on a floor frame's slice): the border follower scans in raster order, which the box keeps, and sees the
    image's edge as zeros, which the margin gives it, so the borders and their order are the whole image's.
    """
    if box is not None:
        x0, y0, x1, y1 = box
        mask = mask[y0:y1, x0:x1]
    found, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE,
                                        offset=(0, 0) if box is None else (box[0], box[1]))
    if hierarchy is None:
        return Borders((), np.zeros(0, dtype=np.int32))
    return Borders(tuple(found), hierarchy[0][:, 3])


#: up to this many borders (specks left out) are boxed one by one, more with all boxes at once
FEW_BORDERS = 24


def bounding_sizes(found: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points, width, height) of each border's bounding box, as ``cv2.boundingRect`` gives them, vectorised
    (:attr:`Borders.sizes` keeps them for a slice's searches)."""
    lens = np.fromiter(map(len, found), dtype=np.int64, count=len(found))
    pts = np.concatenate(found).reshape(-1, 2)
    starts = np.zeros(len(lens), dtype=np.int64)
    np.cumsum(lens[:-1], out=starts[1:])
    size = np.maximum.reduceat(pts, starts, axis=0) - np.minimum.reduceat(pts, starts, axis=0) + 1
    return lens, size[:, 0], size[:, 1]


def find_rectangles(mask: np.ndarray, min_w: float, min_h: float, max_w: float, max_h: float,
                    holes_only: bool = False, solid_fill: float = MIN_FILL,
                    borders: Borders | None = None, solids_only: bool = False) -> list[Rect]:
    """Rectangles (holes and solids; the holes' or the solids' alone for ``holes_only`` / ``solids_only``) of a
    0/255 mask within the given pixel size limits.

    ``borders`` reuses the :func:`contours` of the same mask. A hole's border
    runs over the solid pixels around it, half a pixel outside
    the hole's edge, so hole rectangles are shrunk by half a pixel per side.
    A pallet face with open pockets fills only ~60 % of its rectangle, so
    solids have their own ``solid_fill`` limit.
    """
    borders = borders if borders is not None else contours(mask)
    found, parents = borders.found, borders.parents
    out: list[Rect] = []
    if not found:
        return out
    for k in _candidates(borders, min_w, min_h, max_w * 1.5, max_h * 1.5, holes_only, solids_only):
        contour = found[k]
        hole = parents[k] != -1
        (cx, cy), (rw, rh), angle = cv2.minAreaRect(contour)
        if rw * rh <= 0:
            continue
        cored = False
        if cv2.contourArea(contour) < (MIN_FILL if hole else solid_fill) * rw * rh:
            core = core_rect(contour, mask) if hole else None
            if core is None:
                continue
            (cx, cy), (rw, rh), angle = core
            cored = True
        elif hole:
            rw, rh = rw - 1.0, rh - 1.0
        corners = order_corners(cv2.boxPoints(((cx, cy), (rw, rh), angle)))
        rect = Rect(corners, bool(hole), cored)
        if min_w <= rect.width_px <= max_w and min_h <= rect.height_px <= max_h:
            out.append(rect)
    return out


def core_rect(contour: np.ndarray, mask: np.ndarray) -> tuple[tuple[float, float], tuple[float, float], float] | None:
    """The rectangle at the core of a hole that fills its own minimum-area rectangle poorly, or None.

    A stereo camera's pocket is no clean rectangle (issue 16): the correlation window rounds its corners, the
    invalid bands and dropouts around it bite into the board below and join it to the specks beside, so the
    hole is the pocket plus thin protrusions and blobs, and its minimum-area rectangle theirs too. The core is
    what a morphological opening leaves: the hole's pixels within ``CORE_RADIUS`` of its thickest part's
    half-thickness from pixels at least that far inside it (a distance transform, thresholded and dilated
    back), which cuts the protrusions thinner than that off; its largest part, where it fills ``MIN_FILL`` of
    its own minimum-area rectangle (pixel centres, widened to the pixels' edges), is the hole's rectangle.
    """
    x, y, w, h = cv2.boundingRect(contour)
    roi = np.zeros((h, w), np.uint8)
    cv2.drawContours(roi, [contour], 0, 1, thickness=cv2.FILLED, offset=(-x, -y))
    inside = (roi & (mask[y:y + h, x:x + w] == 0)).astype(np.uint8)   # the hole's pixels (its border is solid)
    dist = cv2.distanceTransform(inside, cv2.DIST_L2, 3)
    radius = CORE_RADIUS * float(dist.max())
    if radius < 1.0:
        return None
    size = 2 * math.ceil(radius) + 1
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
    opened = cv2.dilate((dist >= radius).astype(np.uint8), disc) & inside
    n, labels, stats, _ = cv2.connectedComponentsWithStats(opened, connectivity=4)
    if n < 2:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    pts = cv2.findNonZero((labels == k).astype(np.uint8))
    (cx, cy), (rw, rh), angle = cv2.minAreaRect(pts)
    rw, rh = rw + 1.0, rh + 1.0
    if stats[k, cv2.CC_STAT_AREA] < MIN_FILL * rw * rh:
        return None
    return (cx + x, cy + y), (rw, rh), angle


def _candidates(borders: Borders, min_w: float, min_h: float, max_w: float, max_h: float, holes_only: bool,
                solids_only: bool = False) -> list[int]:
    """Indices of the borders (the holes' or the solids' alone) whose bounding box lies within the limits, in
    order; a simple chain of < 4 points is a speck or a line, never a rectangle."""
    kinds = (True,) if holes_only else (False,) if solids_only else (True, False)
    return [k for k, hole, w, h in borders.boxes
            if hole in kinds and min_w <= w <= max_w and min_h <= h <= max_h]


def _boxes(borders: Borders) -> list[tuple[int, bool, int, int]]:
    """(index, is a hole, width, height) of each border of 4 points or more, in order.

    The specks go first, by their point count alone: they are most of a slice's borders (floor scenes 22 a
    slice, 11 of 4 points or more; rack scenes 64 and 23), and the box of each border left costs ~1 µs with
    ``cv2.boundingRect``. Up to ``FEW_BORDERS`` of them are boxed one by one, more with all boxes at once
    (:func:`bounding_sizes`, ~25 µs). :attr:`Borders.boxes` keeps them for the next search of the same borders.
    """
    found, parents = borders.found, borders.parents
    big = [(k, parent != -1) for k, (contour, parent) in enumerate(zip(found, parents.tolist(), strict=True))
           if len(contour) >= 4]
    if len(big) > FEW_BORDERS:
        _, ws, hs = borders.sizes
        w, h = ws.tolist(), hs.tolist()
        return [(k, hole, w[k], h[k]) for k, hole in big]
    return [(k, hole, *cv2.boundingRect(found[k])[2:]) for k, hole in big]
