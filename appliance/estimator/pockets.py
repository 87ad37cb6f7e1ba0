"""Step 4: pocket best fit with deprojected corners (thesis §3.3.3, eq. 3.1/3.2).

Each hole's four corners are deprojected onto the face plane beside it (see
:func:`measure`), so its true width and height in mm can be compared with
the pallet type's pockets — the thesis found this far more reliable than pixel
ratios (§5.1). Pairs are scored with eq. 3.2

    score = y_diff + w1_diff + w2_diff + h1_diff + h2_diff + c_diff

and accepted within ±tolerance of pocket width/height and y_diff below its
limit. Added here: c_diff must also lie within the tolerance, so the facing
pockets of two neighbouring pallets (centre distance ≥ 55 mm too long for an
EPAL) do not pair up; y_diff compares the pockets' top edges (the deck's
underside, a real edge) rather than their bottoms, which after floor closing
(:mod:`~appliance.estimator.face`) are drawn lines; and several disjoint pairs may come from one slice, so a
row of pallets at one depth is seen whole.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from appliance.estimator.level import LevelView, level_point
from appliance.estimator.rectangles import Rect
from appliance.estimator.stats import median, percentile
from appliance.pallet_types import PalletType
from appliance.settings import EstimatorSettings

if TYPE_CHECKING:
    from appliance.estimator.model import PalletModel

#: corner depth is the median of solid slice pixels within this many working pixels
CORNER_WINDOW_PX = 2
#: the face beside a hole is sought in a strip this fraction of the hole's width
SIDE_STRIP = 0.4
#: the top edge is averaged over the hole's columns but this fraction of its width at each end ...
TOP_EDGE_MARGIN = 0.2
#: ... within this many rows of the rectangle's top side
TOP_EDGE_SEARCH_PX = 2
#: the face is the near end of the strip's depths (the pocket's inner wall lies behind it)
FACE_PERCENTILE = 10.0


@dataclass(frozen=True)
class Pocket:
    """A hole measured in 3-D: level-frame corners TL, TR, BR, BL and their derived sizes (mm)."""

    rect: Rect
    corners: np.ndarray
    width_mm: float
    height_mm: float
    bottom_y_mm: float
    top_y_mm: float
    centre: np.ndarray
    #: yaw of the face beside the hole (deg, from the two side points), for the expected visible width
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class PocketPair:
    left: Pocket
    right: Pocket
    score: float
    z0: float

    @property
    def weak(self) -> bool:
        """Whether a pocket of the pair is only a hole's core (:func:`~appliance.estimator.rectangles.core_rect`):
        such pairs do not stand in for the front view's search (the estimator runs it where only weak pairs
        were found)."""
        return self.left.rect.core or self.right.rect.core


def pixel_limits(view: LevelView, model: PalletModel, settings: EstimatorSettings,
                 z0: float) -> tuple[float, float, float, float]:
    """Smallest and largest pocket width and height (working px) possible in the slice starting at z0."""
    pallet = model.pallet
    tol = settings.pocket_tolerance_mm
    f = view.intrinsics.fx / view.step
    near = max(z0, settings.min_range_mm * 0.5, 200.0)
    far = z0 + settings.slice_depth_mm
    cos_yaw = math.cos(math.radians(settings.searched_yaw_deg))
    min_w = max((pallet.pocket_width_mm - tol) * cos_yaw * f / far * 0.6, 2.0)
    min_h = max((pallet.pocket_height_mm - tol) * f / far, 2.0)
    return min_w, min_h, (pallet.pocket_width_mm + tol) * f / near, (pallet.pocket_height_mm + tol) * f / near


def corner_depths(rect: Rect, mask: np.ndarray, depth_work: np.ndarray) -> np.ndarray:
    """Camera depth (mm) at each corner from the solid slice pixels around it (NaN where none)."""
    h, w = mask.shape
    r = CORNER_WINDOW_PX
    out = np.full(4, np.nan)
    for i, (x, y) in enumerate(rect.corners):
        xi, yi = round(x), round(y)
        x0, x1, y0, y1 = max(xi - r, 0), min(xi + r + 1, w), max(yi - r, 0), min(yi + r + 1, h)
        if x0 >= x1 or y0 >= y1:
            continue
        win = depth_work[y0:y1, x0:x1][mask[y0:y1, x0:x1] > 0]
        if win.size:
            out[i] = median(win)
    # A corner without solid pixels next to it takes the depth of the other corner on its side.
    for a, b in ((0, 3), (1, 2)):
        if np.isnan(out[a]):
            out[a] = out[b]
        if np.isnan(out[b]):
            out[b] = out[a]
    return out


#: side points already measured in a frame, by their strip (x0, x1, y0, y1 and the strip's mask bytes)
SidePoints = dict[tuple[int, int, int, int, bytes], "tuple[float, float, float] | None"]


def side_point(rect: Rect, mask: np.ndarray, view: LevelView, side: int,
               seen: SidePoints | None = None) -> tuple[float, float, float] | None:
    """Level-frame point (x, y, z) on the face beside a hole (side −1 left, +1 right), or None without solid
    pixels.

    Seen at an angle, the inner wall of a pocket fills part of the opening and
    lies behind the face; the nearest solid pixels in a strip beside the hole
    (a low percentile of their depth) are the block's front face. Plain floats
    here and in :func:`measure`: a slice's holes are measured some 80 times a
    frame, and numpy's per-call overhead on 4×3 arrays was most of their cost.

    The point depends on the strip's place and mask pixels alone (and the frame's depth): ``seen`` (one frame's)
    remembers it by them. A pocket is a hole in 3-4 overlapping slices, and a third of the strips come again
    with the same pixels (30 frames: floor 102 of 300, rack 298 of 876; ~25 µs each).
    """
    (cx0, cy0), (cx1, cy1), (cx2, cy2), (cx3, cy3) = rect.corners.tolist()
    hgt, wid = mask.shape
    strip = max(2, round(rect.width_px * SIDE_STRIP))
    x0 = round((cx0 + cx3) / 2.0) - strip if side < 0 else round((cx1 + cx2) / 2.0) + 1
    x0, x1 = max(x0, 0), min(x0 + strip, wid)
    y0 = max(round(min(cy0, cy1, cy2, cy3) + rect.height_px * 0.2), 0)
    y1 = min(round(max(cy0, cy1, cy2, cy3) - rect.height_px * 0.2) + 1, hgt)
    if x0 >= x1 or y0 >= y1:
        return None
    window = mask[y0:y1, x0:x1]
    if seen is None:
        return _strip_point(window, view, x0, y0)
    key = (x0, x1, y0, y1, window.tobytes())
    if key not in seen:
        seen[key] = _strip_point(window, view, x0, y0)
    return seen[key]


def _strip_point(window: np.ndarray, view: LevelView, x0: int, y0: int) -> tuple[float, float, float] | None:
    """The face point of a strip: ``window`` is the mask's at (x0, y0)."""
    rows, cols = np.nonzero(window)
    n = rows.size
    if n < 2:
        return None
    h, w = window.shape
    d = percentile(view.depth_work[y0:y0 + h, x0:x0 + w][rows, cols], FACE_PERCENTILE)
    step = view.step
    return level_point(view, (float(cols.sum()) / n + x0) * step, (float(rows.sum()) / n + y0) * step, d)


def measure(rect: Rect, mask: np.ndarray, view: LevelView, seen: SidePoints | None = None) -> Pocket | None:
    """Corners of a hole on the face plane beside it, in the level frame, and its sizes; None without depth.

    The face plane is the vertical plane through the face points left and right
    of the hole; each corner is where its pixel's ray meets that plane. ``seen``: see :func:`side_point`.
    """
    left, right = side_point(rect, mask, view, -1, seen), side_point(rect, mask, view, 1, seen)
    if left is None or right is None:
        return None
    ax, az = right[0] - left[0], right[2] - left[2]
    nx, nz = -az, ax                                       # the face plane's normal (horizontal)
    if math.hypot(nx, nz) < 1e-6:
        return None
    intr = view.intrinsics
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = view.rotation_rows
    step = view.step
    plane = left[0] * nx + left[2] * nz
    corners = []
    pts = rect.corners.tolist()
    shift = top_edge_shift(rect, mask)
    pts[0][1] += shift
    pts[1][1] += shift
    for u, v in pts:
        rx, ry = (u * step - intr.cx) / intr.fx, (v * step - intr.cy) / intr.fy
        lx, ly, lz = r00 * rx + r01 * ry + r02, r10 * rx + r11 * ry + r12, r20 * rx + r21 * ry + r22
        denom = lx * nx + lz * nz
        if abs(denom) < 1e-9:
            return None
        t = plane / denom
        if t <= 0:
            return None
        corners.append((lx * t, ly * t, lz * t))
    c = np.array(corners)
    (x0, y0, z0), (x1, y1, z1), (x2, y2, z2), (x3, y3, z3) = corners
    top_w = math.hypot(x1 - x0, z1 - z0)
    bot_w = math.hypot(x2 - x3, z2 - z3)
    height = ((y3 - y0) + (y2 - y1)) / 2.0
    yaw = math.degrees(math.atan2(-az, ax))
    # c.mean(axis=0), summed the same way (row by row), without its ~10 µs
    centre = np.array([(x0 + x1 + x2 + x3) / 4.0, (y0 + y1 + y2 + y3) / 4.0, (z0 + z1 + z2 + z3) / 4.0])
    return Pocket(rect, c, (top_w + bot_w) / 2.0, height, (y2 + y3) / 2.0, (y0 + y1) / 2.0, centre, yaw)


def top_edge_shift(rect: Rect, mask: np.ndarray) -> float:
    """How far (working px, down positive) the hole's top edge lies below the rectangle's top side, averaged
    over the middle columns of the hole.

    The top edge is the deck's underside, a clean depth step, and pairs are judged by the difference of the two
    pockets' top heights (y_diff < 10 mm): at 3 m a working pixel is ~10 mm, and the rectangle's corners, from
    the hole's border, move by half a pixel with one ragged column. The mean edge row over the columns is good
    to a fraction of a pixel.

    A column counts where it is solid in the search window's first row and has a hole row below: there (and
    only there) its first 0 of the 0/255 mask lies below row 0. The few columns are walked in Python, the
    mean summed by numpy (its pairwise sum, as ``np.mean`` did): a dozen numpy calls on ~20 values cost
    ~60 µs a hole here, a third of measuring it.
    """
    (x0, y0), (x1, y1), _, _ = rect.corners.tolist()
    span = x1 - x0
    ua, ub = math.ceil(x0 + TOP_EDGE_MARGIN * span), math.floor(x1 - TOP_EDGE_MARGIN * span) + 1
    ra = max(math.floor(min(y0, y1)) - TOP_EDGE_SEARCH_PX, 0)
    rb = min(math.ceil(max(y0, y1)) + TOP_EDGE_SEARCH_PX + 1, mask.shape[0])
    if ub - ua < 2 or rb - ra < 2 or ua < 0 or ub > mask.shape[1]:
        return 0.0
    first = mask[ra:rb, ua:ub].argmin(axis=0).tolist()    # the first hole row of each column (0: none or no top)
    slope = (y1 - y0) / span if span else 0.0
    # the pixel boundary above the first hole row, less the rectangle's top side at that column
    diffs = [(ra + row - 0.5) - (y0 + (ua + k - x0) * slope) for k, row in enumerate(first) if row]
    if len(diffs) < 2:
        return 0.0
    mean = float(np.array(diffs).sum()) / len(diffs)
    return float(min(max(mean, -TOP_EDGE_SEARCH_PX), TOP_EDGE_SEARCH_PX))


def wall_depth_mm(pallet: PalletType) -> float:
    """How deep the pockets' side walls reach behind the face: the front blocks' (or runners') depth."""
    depths = [b.hi[2] - b.lo[2] for b in pallet.boxes if abs(b.lo[2]) < 1e-6 and b.part == "block"]
    return float(np.median(depths)) if depths else 0.0


def expected_width_mm(p: Pocket, model: PalletModel, slice_depth_mm: float, pixel_mm: float) -> float:
    """The pocket width a hole seen at the face's yaw should measure on the face plane.

    Seen at yaw θ, the side wall of the nearer block hides ``L·tan|θ|`` of the
    opening (L: the wall's depth, as far as it lies in the slice), and the
    edge pixels mixed by the sensor take about one pixel on each side.
    """
    hidden = min(model.wall_depth_mm, slice_depth_mm) * math.tan(math.radians(min(abs(p.yaw_deg), 45.0)))
    return model.pallet.pocket_width_mm - hidden - 2.0 * pixel_mm


def fits(p: Pocket, model: PalletModel, tol: float, expected_w: float | None = None) -> bool:
    pallet = model.pallet
    w = pallet.pocket_width_mm if expected_w is None else expected_w
    return abs(p.width_mm - w) <= tol and abs(p.height_mm - pallet.pocket_height_mm) <= tol


#: the widest gap between two neighbouring pallets for which :func:`straddles` weighs the pair across it (mm): the
#: simulator's `close` scenario's < 50 mm; wider gaps put the pair across further from the pallet's own distance
CLOSE_GAP_MM = 50.0


def straddles(dist_mm: float, pallet: PalletType) -> bool:
    """Whether two pockets ``dist_mm`` apart (centre to centre) are likelier the facing pockets of two pallets side
    by side than one pallet's pair: nearer the across distance (face width − own distance + a gap of 0 to
    ``CLOSE_GAP_MM``) than the pallet's own.

    Two EPALs 0-50 mm apart put the right pocket of one 427.5-477.5 mm from the left pocket of the other, against
    a pair's 372.5: within the pair gate's 50 mm tolerance of it, measured a little short (the hiding walls at a
    yaw), the straddling pair passed, and its pose, between the two pallets, was accepted (`close` 4242 frame 51,
    421 mm off; 502 / 503 frame 11). Accepted right pairs measured −34 … +28 mm from their own distance over 678
    frames, straddles +39 … +50 (docs/tuning.md)."""
    own = pallet.pocket_centre_distance_mm
    across_lo = pallet.face_width_mm - own
    across = max(across_lo - dist_mm, 0.0, dist_mm - (across_lo + CLOSE_GAP_MM))
    return across < abs(dist_mm - own)


def measure_all(holes: list[Rect], mask: np.ndarray, view: LevelView,
                seen: SidePoints | None = None) -> list[Pocket | None]:
    """Every hole measured (:func:`measure`; nothing of the pallet type in it): what :func:`best_pairs` of several
    types shares. A lone hole pairs with nothing and is not measured."""
    return [] if len(holes) < 2 else [measure(r, mask, view, seen) for r in holes]


def best_pairs(holes: list[Rect], mask: np.ndarray, view: LevelView, model: PalletModel,
               settings: EstimatorSettings, z0: float, seen: SidePoints | None = None,
               measured: list[Pocket | None] | None = None) -> list[PocketPair]:
    """All disjoint pocket pairs of one slice that pass the gates, best score first (``seen``: the frame's side
    points so far, see :func:`side_point`; ``measured``: the holes already measured, :func:`measure_all`).

    A lone hole pairs with nothing and is not measured (a fifth of the measured holes in floor and loaded
    scenes, ~90 µs each)."""
    if len(holes) < 2:
        return []
    pallet = model.pallet
    tol = settings.pocket_tolerance_mm
    pockets, expected = [], []
    for p in (measured if measured is not None else (measure(r, mask, view, seen) for r in holes)):
        if p is None:
            continue
        w = expected_width_mm(p, model, settings.slice_depth_mm, max(p.centre[2], 1.0) / view.intrinsics.fx)
        if fits(p, model, tol, w):
            pockets.append(p)
            expected.append(w)
    scored: list[tuple[float, int, int]] = []
    for i, a in enumerate(pockets):
        for j in range(i + 1, len(pockets)):
            b = pockets[j]
            left, right = (a, b) if a.centre[0] < b.centre[0] else (b, a)
            y_diff = abs(left.top_y_mm - right.top_y_mm)
            dist = math.hypot(right.centre[0] - left.centre[0], right.centre[2] - left.centre[2])
            c_diff = abs(dist - pallet.pocket_centre_distance_mm)
            if y_diff >= settings.pocket_y_diff_max_mm or c_diff > tol or straddles(dist, pallet):
                continue
            wl, wr = (expected[i], expected[j]) if left is a else (expected[j], expected[i])
            score = (y_diff + abs(left.width_mm - wl) + abs(right.width_mm - wr)
                     + abs(left.height_mm - pallet.pocket_height_mm)
                     + abs(right.height_mm - pallet.pocket_height_mm) + c_diff)
            scored.append((score, i, j))
    scored.sort()
    used: set[int] = set()
    out = []
    for score, i, j in scored:
        if i in used or j in used:
            continue
        used.update((i, j))
        a, b = pockets[i], pockets[j]
        left, right = (a, b) if a.centre[0] < b.centre[0] else (b, a)
        out.append(PocketPair(left, right, score, z0))
    return out
