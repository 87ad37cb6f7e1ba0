"""Step 4b: pallet faces in a rectified front view, when the pocket holes are not rectangles.

At yaw beyond ~10°, with the floor blanked under open pockets or a dropout
blob on a pocket's edge, the holes of a slice come out as triangles and
slivers that no rectangle fit accepts. Here the face is found without holes:

1. every large solid component of the slice is a face candidate; its points'
   yaw and distance come from the sharpest peak of their distance along the
   normal over a fan of yaws, refined by a least-squares line;
2. the image is resampled onto that vertical plane (u along the face, v down,
   ``GRID_MM`` per cell) by the plane-induced homography, each cell classed as
   +1 on the plane, −1 behind it (seen through a pocket: floor, hall), 0 in
   front of it or without data — at any yaw a pocket is then an axis-aligned
   rectangle of its true size, open or floor-closed alike;
3. the face pattern of the pallet type (+1 on the boxes' front faces, −1 in the
   pocket openings, 0 elsewhere: load above, floor or beam below, neighbours
   beside) is correlated over the rectified view; peaks above
   ``MIN_MATCH`` are pallets, and their pockets' corners on the plane feed the
   rough pose exactly like measured holes. A face cut by the image's edge is
   scored over its part in view (``MIN_IN_VIEW``).

A solid box of a pallet's size scores ~0.2 (its "pockets" are on the plane),
a pallet 0.83–1.0 (0.95 typical); clutter and empty rack bays reach ~0.67.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import cv2
import numpy as np

from appliance.estimator.deadline import Deadline
from appliance.estimator.face_plane import face_rects
from appliance.estimator.level import LevelView
from appliance.estimator.pixels import nonzero
from appliance.estimator.pockets import Pocket, PocketPair
from appliance.estimator.rectangles import Borders, Rect, order_corners
from appliance.estimator.stats import percentiles
from appliance.geometry import PalletPose
from appliance.pallet_types import PalletType
from appliance.settings import EstimatorSettings

if TYPE_CHECKING:
    from appliance.estimator.model import PalletModel

#: rectified cell size (mm)
GRID_MM = 10.0
#: template cells keep this far inside the face's and the pockets' borders (mm; mixed pixels, side walls)
FACE_INSET_MM = 8.0
POCKET_INSET_MM = 18.0
#: a correlation peak above this (of a perfect 1.0) is a pallet face
MIN_MATCH = 0.78
#: "on the plane" band (mm): BAND_MM + BAND_PER_M2 · z² (depth noise grows with z²)
BAND_MM = 30.0
BAND_PER_M2 = 4.0
#: yaw fan of the plane search (deg) beyond the configured limit, and its step
YAW_EXTRA_DEG = 3.0
YAW_STEP_DEG = 1.5
#: the plane search bins distances along the normal this finely (mm)
HIST_BIN_MM = 15.0
#: components and points considered per slice
MAX_COMPONENTS = 3
MAX_POINTS = 1500
MAX_PEAKS = 3
#: a rectified view larger than this (cells) is a wall, not a face
MAX_CELLS = 100_000
#: several types searched: a type's match on a plane is skipped where its template scores below this on the view
#: coarsened to 2 × 2 cells (:meth:`FaceViews.promising`). Tuning seeds 101-102 (bench scenes and ``mixed``, 3 and
#: 5 types): of 692 matches scoring 0.6 or more at ``GRID_MM`` none scored more than 0.084 less coarsened, and no
#: face (``MIN_MATCH`` or more, 75) less than 0.707, so 0.6 leaves ~0.1 beyond the largest drop seen; it skips
#: ~88 % of the empty scene's matches
PRESCREEN_MATCH = 0.6
#: the search stops when less than this is left of the frame budget: a face found then still needs its
#: registration and quality gate (rough pose to gate ~7 ms median, ~12 ms p90 at 848×480 on front-view frames),
#: which are never skipped; what the search found before it stopped is kept
RESERVE_MS = 8.0
#: a face cut by the image's edge is scored over its part in view (:func:`in_view_scores`) where at least this share
#: of the template's weight is in view (at most a fifth of the face beyond the edge) and this share of its pockets'
#: weight (at most half of one pocket): the real ToF recording's frame 44, the pallet at the image's side with its
#: right runner beyond the edge, matched 0.748 as a whole, 0.88 over the 85 % in view (pockets 93 %); frame 55,
#: turned −38° at 1.9 m, its face's lower left below the image's bottom edge: 0.751, 0.82 over 92 % (97 %). A sum of
#: float32 weights is 1 within IN_VIEW_EPS
MIN_IN_VIEW = 0.8
MIN_POCKETS_IN_VIEW = 0.75
IN_VIEW_EPS = 1e-4
#: the name of this step in ``Deadline.cut`` (the measurement's ``cut_short``)
STEP = "front view"


def face_template(pallet: PalletType, grid_mm: float = GRID_MM) -> tuple[np.ndarray, float, float]:
    """(template, x_lo, y_lo): +1 face cells, −1 pocket cells, 0 elsewhere, normalised so a perfect match is 1."""
    rects = face_rects(pallet)
    x_lo, x_hi = float(rects[:, 0].min()), float(rects[:, 1].max())
    y_lo, y_hi = float(rects[:, 2].min()), float(rects[:, 3].max())
    nx, ny = math.ceil((x_hi - x_lo) / grid_mm), math.ceil((y_hi - y_lo) / grid_mm)
    xc = x_lo + (np.arange(nx) + 0.5) * grid_mm
    yc = y_lo + (np.arange(ny) + 0.5) * grid_mm
    X, Y = np.meshgrid(xc, yc)
    t = np.zeros((ny, nx), np.float32)
    for a, b, c, d in rects:
        i = FACE_INSET_MM
        t[(a + i < X) & (b - i > X) & (c + i < Y) & (d - i > Y)] = 1.0
    w, h = pallet.pocket_width_mm, pallet.pocket_height_mm
    for cx in pallet.pocket_centres_x_mm:
        i = POCKET_INSET_MM
        t[(cx - w / 2 + i < X) & (cx + w / 2 - i > X) & (-h / 2 + i < Y) & (h / 2 - i > Y)] = -1.0
    t /= np.float32(np.abs(t).sum())
    return t, x_lo, y_lo


def blind(pallet: PalletType, template: np.ndarray) -> bool:
    """Whether the face pattern ``template`` (:func:`face_template` of ``pallet``) cannot tell the pallet from
    what is not one: a flat solid surface (every cell +1: a wall, a carton's front) or the pallet's own face
    shifted along itself by one pocket pitch (cells beyond its sides read −1, the hall behind) scores a match
    (MIN_MATCH). True where the pockets are too small a part of the face (a GMA's notched side: 0.81 on a
    wall) or the face too sparse (a GMA's stringer ends, three 35 mm stringers and two 16 mm boards: 0.94
    shifted); every other built-in scores at most 0.38 on a wall and 0.73 shifted. A face found here then proves
    nothing about where the pockets are, so the estimator checks them (:mod:`~appliance.estimator.pocket_check`)."""
    if float(template.sum()) >= MIN_MATCH:
        return True
    k = round(pallet.pocket_centre_distance_mm / GRID_MM)
    ny, nx = template.shape
    seen = np.full((ny, nx + 2 * k), -1.0, np.float32)
    seen[:, k:k + nx] = np.sign(template)
    shifted = max(float((template * seen[:, k + d:k + d + nx]).sum()) for d in (-k, k))
    return shifted >= MIN_MATCH


def band_mm(z_mm: float | np.ndarray) -> float | np.ndarray:
    """The "on the plane" band (mm) at depth ``z_mm``: BAND_MM + BAND_PER_M2 · z² (z in m)."""
    return BAND_MM + BAND_PER_M2 * (z_mm / 1000.0) ** 2


def work_rays(view: LevelView, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Level-frame ray directions (camera depth 1) of working pixels, N×3."""
    intr = view.intrinsics
    s = view.step
    cam = np.stack([(u * s - intr.cx) / intr.fx, (v * s - intr.cy) / intr.fy, np.ones_like(u, dtype=np.float64)],
                   axis=-1)
    return cam @ view.level_from_camera.T


def plane_hypotheses(x: np.ndarray, z: np.ndarray, max_yaw_deg: float,
                     beyond_deg: float | None = None) -> list[tuple[float, float]]:
    """(yaw deg, distance along the normal mm) of the dominant vertical planes of ground-plane points.

    The normal of a face at yaw θ is (sin θ, 0, cos θ); a face's points pile up
    at one distance along it when θ is right. Up to two peaks 80 mm apart (a
    load's face in front of or behind the pallet's) are returned, best first.
    ``beyond_deg``: only yaws turned further than this are tried (:func:`wide_planes`).
    """
    lim = max_yaw_deg + YAW_EXTRA_DEG
    yaws = np.arange(-lim, lim + 1e-6, YAW_STEP_DEG)
    if beyond_deg is not None:
        yaws = yaws[np.abs(yaws) > beyond_deg]
    yaws = np.radians(yaws)
    n = np.outer(np.sin(yaws), x)                                      # (yaws, points), in place from here
    n += np.outer(np.cos(yaws), z)
    lo = n.min()
    n -= lo
    n /= HIST_BIN_MM
    idx = n.astype(np.int64)
    nb = int(idx.max()) + 3
    # One histogram per yaw, all in one bincount; the yaw whose 3-bin peak is highest (the first of equal ones).
    idx += (np.arange(len(yaws)) * nb)[:, None]
    h = np.bincount(idx.ravel(), minlength=len(yaws) * nb)
    h = h.reshape(len(yaws), nb).astype(np.float64)
    h3s = h[:, :-2] + h[:, 1:-1] + h[:, 2:]
    k = int(np.argmax(h3s.max(axis=1)))
    h3 = h3s[k]
    out = []
    order = np.argsort(h3)[::-1]
    for j in order[:40]:
        if h3[j] < 0.35 * h3[order[0]]:
            break
        off = lo + (j + 1.5) * HIST_BIN_MM
        if all(abs(off - o) > 80.0 for _, o in out):
            out.append((float(yaws[k]), off))
        if len(out) == 2:
            break
    refined = []
    for yaw, off in out:
        refined.append(_refine_line(x, z, yaw, off))
    return [(math.degrees(y), o) for y, o in refined]


def _refine_line(x: np.ndarray, z: np.ndarray, yaw: float, off: float) -> tuple[float, float]:
    """Least-squares refinement of a plane (yaw rad, offset mm) on its points within a shrinking band."""
    band = 3.0 * HIST_BIN_MM
    for _ in range(2):
        c, s = math.cos(yaw), math.sin(yaw)
        a = c * x - s * z                     # along the face
        n = s * x + c * z                     # along the normal
        sel = np.abs(n - off) < band
        a_sel = a[sel]
        if len(a_sel) < 30 or np.ptp(a_sel) < 100.0:
            break
        # The least-squares line n = α + β·a in closed form (centred: it passes through the means).
        n_sel = n[sel]
        am, nm = float(a_sel.mean()), float(n_sel.mean())
        da = a_sel - am
        beta = float(da @ (n_sel - nm)) / float(da @ da)
        # Turn the frame by atan β so that the fitted line has n constant.
        yaw_new = yaw - math.atan(beta)
        # A point on the line (a = mean, n = α + β·mean = mean of n) expressed in the new frame's normal distance.
        px, pz = c * am + s * nm, -s * am + c * nm
        yaw, off = yaw_new, math.sin(yaw_new) * px + math.cos(yaw_new) * pz
        band = max(2.0 * HIST_BIN_MM, band * 0.7)
    return yaw, off


def _homography(view: LevelView, yaw: float, off: float, a0: float, b0: float, g: float) -> np.ndarray:
    """Rectified cell (col, row) → working pixel, for the plane at (yaw rad, off) with origin (a0, b0)."""
    intr = view.intrinsics
    s = view.step
    k = np.array([[intr.fx / s, 0.0, intr.cx / s], [0.0, intr.fy / s, intr.cy / s], [0.0, 0.0, 1.0]])
    eu = np.array([math.cos(yaw), 0.0, -math.sin(yaw)])
    ev = np.array([0.0, 1.0, 0.0])
    o = off * np.array([math.sin(yaw), 0.0, math.cos(yaw)])
    m = np.column_stack([eu * g, ev * g, o + (a0 + 0.5 * g) * eu + (b0 + 0.5 * g) * ev])
    return k @ view.level_from_camera.T @ m


def rectified(view: LevelView, yaw: float, off: float, a0: float, b0: float, nx: int, ny: int,
              g: float = GRID_MM) -> np.ndarray:
    """The class image (+1 on the plane, −1 behind, 0 in front / no data) resampled onto the plane grid
    (:func:`rectified_view`'s first part)."""
    return rectified_view(view, yaw, off, a0, b0, nx, ny, g)[0]


def rectified_view(view: LevelView, yaw: float, off: float, a0: float, b0: float, nx: int, ny: int,
                   g: float = GRID_MM) -> tuple[np.ndarray, np.ndarray | None]:
    """(class image, the cells outside the image or None where there is none): :func:`rectified`'s image, and
    where the grid reaches past the image's edge which of its cells do (they read 0 there, as cells without data
    do; :func:`face_peaks` scores a face cut by the edge over its part in view).

    The depth image is warped onto the grid (nearest pixel); a cell's plane point has camera depth t (the
    homography's third row), and a pixel of depth d on the same ray lies off·(d/t − 1) behind the plane.
    """
    h = _homography(view, yaw, off, a0, b0, g)
    # the border reads −1, a depth no pixel has: the cells beyond the image's edge (no depth either: class 0)
    d = cv2.warpPerspective(view.depth_work, h, (nx, ny), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    jj = np.arange(nx, dtype=np.float32)[None, :]
    ii = np.arange(ny, dtype=np.float32)[:, None]
    t = np.float32(h[2, 0]) * jj + np.float32(h[2, 1]) * ii + np.float32(h[2, 2])
    behind = d * (np.float32(off) / np.maximum(t, np.float32(1.0))) - np.float32(off)
    band = np.float32(band_mm(off))
    cls = (behind > band).astype(np.float32)
    cls *= np.float32(-1.0)
    cls[np.abs(behind) <= band] = 1.0
    cls[(d <= 0) | (t <= 1.0)] = 0.0
    return cls, (d < 0) if float(d.min()) < 0.0 else None


def measure_opening(img: np.ndarray, cx: float, cy: float, model: PalletModel) -> tuple[float, float]:
    """Width and height (mm) of the opening seen behind the plane around a pocket centre (cx, cy: mm from the
    rectified view's origin): the runs of columns / rows, through the centre, where most cells are behind."""
    pallet = model.pallet
    g = GRID_MM
    w, h = pallet.pocket_width_mm, pallet.pocket_height_mm
    j0, j1 = max(int((cx - w) / g), 0), min(math.ceil((cx + w) / g), img.shape[1])
    # An opening to the floor ends at the pallet's underside (below it the floor or a beam is seen, or nothing).
    i0, i1 = max(int((cy - h) / g), 0), min(math.ceil((cy + (h / 2 if pallet.open_bottom else h)) / g), img.shape[0])
    ic, jc = int(cy / g), int(cx / g)
    if not (i0 <= ic < i1 and j0 <= jc < j1):
        return w, h
    core_r = slice(max(int((cy - h / 4) / g), i0), min(math.ceil((cy + h / 4) / g), i1))
    core_c = slice(max(int((cx - w / 4) / g), j0), min(math.ceil((cx + w / 4) / g), j1))
    cols = (img[core_r, j0:j1] < 0).mean(axis=0) > 0.5
    rows = (img[i0:i1, core_c] < 0).mean(axis=1) > 0.5

    def run(mask: np.ndarray, centre: int) -> float:
        if not mask[centre]:
            return 0.0
        a = b = centre
        while a > 0 and mask[a - 1]:
            a -= 1
        while b < len(mask) - 1 and mask[b + 1]:
            b += 1
        return (b - a + 1) * g

    return run(cols, jc - j0), run(rows, ic - i0)


def _pocket(view: LevelView, yaw: float, off: float, cx: float, ref_b: float, model: PalletModel,
            measured: tuple[float, float] | None = None) -> Pocket:
    """A pocket of the template placed on the plane: level corners TL, TR, BR, BL and its working-pixel rect;
    its sizes are the ``measured`` ones (width, height mm) where given."""
    pallet = model.pallet
    eu = np.array([math.cos(yaw), 0.0, -math.sin(yaw)])
    o = off * np.array([math.sin(yaw), 0.0, math.cos(yaw)])
    w, h = pallet.pocket_width_mm, pallet.pocket_height_mm
    ab = [(cx - w / 2, ref_b - h / 2), (cx + w / 2, ref_b - h / 2), (cx + w / 2, ref_b + h / 2),
          (cx - w / 2, ref_b + h / 2)]
    c = np.array([o + a * eu + np.array([0.0, b, 0.0]) for a, b in ab])
    cam = c @ view.level_from_camera
    intr = view.intrinsics
    uv = np.stack([cam[:, 0] / cam[:, 2] * intr.fx + intr.cx, cam[:, 1] / cam[:, 2] * intr.fy + intr.cy], axis=-1)
    rect = Rect(order_corners(uv / view.step), True)
    mw, mh = measured if measured is not None else (w, h)
    return Pocket(rect, c, mw, mh, float(ref_b + h / 2), float(ref_b - h / 2), c.mean(axis=0), math.degrees(yaw))


def face_size_px(view: LevelView, z0: float, model: PalletModel, settings: EstimatorSettings) -> tuple[float, float]:
    """The least bounding width and height (working px) of a solid of the slice at ``z0`` that may hold a face of
    ``model``'s type: 0.6 of the face at the slice's far edge, the face's width turned by the largest yaw."""
    pallet = model.pallet
    f = view.intrinsics.fx / view.step
    far = z0 + settings.slice_depth_mm
    return (pallet.face_width_mm * math.cos(math.radians(settings.searched_yaw_deg)) * 0.6 * f / far,
            pallet.height_mm * 0.6 * f / far)


#: a solid of a slice (:func:`solids`): its area (px²), bounding box (x, y, w, h) and its border's bounding size
Solid = tuple[float, tuple[int, int, int, int], float, float]


def solids(borders: Borders, min_w: float, min_h: float) -> list[Solid]:
    """The slice's solids (outer borders: parent −1) of at least ``min_w`` × ``min_h`` px, largest first (a stable
    sort: of equal areas the first border first), from the slice's Suzuki–Abe borders."""
    found, parents = borders.found, borders.parents
    out: list[Solid] = []
    if not found:
        return out
    lens, ws, hs = borders.sizes
    for k in np.flatnonzero((parents == -1) & (lens >= 4) & (ws >= min_w) & (hs >= min_h)):
        contour = found[k]
        out.append((cv2.contourArea(contour), cv2.boundingRect(contour), ws[k], hs[k]))
    out.sort(key=lambda t: -t[0])
    return out


def largest(found: list[Solid], min_w: float, min_h: float) -> list[tuple[int, int, int, int]]:
    """The boxes of the ``MAX_COMPONENTS`` largest of ``found`` (:func:`solids`, of thresholds no larger) of at
    least ``min_w`` × ``min_h`` px: what :func:`solids` with these thresholds would put first."""
    return [tuple(b) for _, b, w, h in found if w >= min_w and h >= min_h][:MAX_COMPONENTS]


def face_boxes(borders: Borders, view: LevelView, z0: float, model: PalletModel,
               settings: EstimatorSettings) -> list[tuple[int, int, int, int]]:
    """Bounding boxes (x, y, w, h, working px) of the slice's solids large enough to hold a pallet face
    (:func:`face_size_px`), largest first, from the slice's Suzuki–Abe borders."""
    min_w, min_h = face_size_px(view, z0, model, settings)
    return largest(solids(borders, min_w, min_h), min_w, min_h)


def _same_box(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    ix = max(0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter > 0.8 * (a[2] * a[3] + b[2] * b[3] - inter)


#: a solid's face planes (:func:`box_planes`): yaw (deg), offset (mm), the 1st and 99th percentile of the
#: plane's points along it and their lowest and highest y (mm)
Plane = tuple[float, float, float, float, float, float]


def box_planes(pts: np.ndarray | None, settings: EstimatorSettings) -> list[Plane]:
    """The face planes of one solid of a slice, nothing of a pallet type in them: its points (subsampled to
    ``MAX_POINTS``), each plane hypothesis holding at least 30 of them, and their extent in the plane. What
    :func:`find_pallets` of several types shares (``planes``): ~60 % of its cost a solid. ``pts``: the solid's
    points (:func:`solid_points`)."""
    if pts is None:
        return []
    return _extents(pts, plane_hypotheses(pts[:, 0], pts[:, 2], settings.searched_yaw_deg))


#: the foot of a solid (:func:`foot_planes`): its points within this many of the tallest searched face's heights
#: above its lowest ones
FOOT_HEIGHTS = 1.3


def foot_planes(pts: np.ndarray | None, settings: EstimatorSettings, face_height_mm: float,
                known: Sequence[Plane]) -> list[Plane]:
    """The face planes of a solid's foot (its points within ``FOOT_HEIGHTS`` · ``face_height_mm`` of its lowest)
    that none of its ``known`` planes (:func:`box_planes`) is already (:func:`same_plane`); none where the foot is about
    the whole solid.

    A pallet stands under its load, so its face is the solid's foot. A load larger than the pallet (the real
    ToF recording's round tub on a 150 mm plastic pallet) holds most of the solid's points, and its sharpest
    plane, 6° off the face's, matched the face at 0.66-0.71, under ``MIN_MATCH``; the foot's own plane matched
    0.96-0.98 (docs/tuning.md)."""
    foot = _foot(pts, face_height_mm)
    if foot is None:
        return []
    hypotheses = [(yaw, off) for yaw, off in plane_hypotheses(pts[foot, 0], pts[foot, 2], settings.searched_yaw_deg)
                  if not any(same_plane(yaw, off, p) for p in known)]
    return _extents(pts, hypotheses)


def _foot(pts: np.ndarray | None, face_height_mm: float) -> np.ndarray | None:
    """The mask of a solid's points in its foot (:func:`foot_planes`); None where it holds under 50 of them or
    about the whole solid."""
    if pts is None:
        return None
    y = pts[:, 1]                                                       # level y: down
    foot = y >= float(percentiles(y, (99.0,))[0]) - FOOT_HEIGHTS * face_height_mm
    return foot if 50 <= foot.sum() < 0.9 * len(y) else None


def wide_planes(pts: np.ndarray | None, settings: EstimatorSettings, face_height_mm: float,
                known: Sequence[Plane]) -> list[Plane]:
    """The face planes of a solid, and of its foot (:func:`foot_planes`), turned beyond the search's yaw
    (``searched_yaw_deg`` + ``YAW_EXTRA_DEG``) up to ``max_yaw_deg``, that none of its ``known`` planes is already
    (:func:`same_plane`); none where the two are one.

    The search is sized for ``search_yaw_deg`` (25°: the slices' depth, the pocket gates, the planes tried). It
    finds a face a few degrees beyond that too, where the plane's refinement (:func:`_refine_line`) follows it,
    but not every pallet a person set down turned further: on the real ToF recording three of its 59 frames show
    the plastic pallet turned 33-38°, its planes refined to 29-32° and matched under ``MIN_MATCH`` there
    (``no_pockets``). Searched only where nothing of any type was found
    (:meth:`~appliance.estimator.estimator.Estimator._front_view`, last), so a frame with a face in range pays
    nothing, and the yaws already tried are not tried again."""
    if pts is None or settings.max_yaw_deg <= settings.searched_yaw_deg:
        return []
    lo = settings.searched_yaw_deg + YAW_EXTRA_DEG
    hypotheses = plane_hypotheses(pts[:, 0], pts[:, 2], settings.max_yaw_deg, lo)
    foot = _foot(pts, face_height_mm)
    if foot is not None:
        hypotheses += plane_hypotheses(pts[foot, 0], pts[foot, 2], settings.max_yaw_deg, lo)
    kept: list[tuple[float, float]] = []
    for yaw, off in hypotheses:
        if not any(same_plane(yaw, off, p) for p in (*known, *kept)):
            kept.append((yaw, off))
    return _extents(pts, kept)


#: two face planes within this of each other in yaw (°) and offset (mm) are one: a plane searched already
#: (:func:`find_pallets`), a foot's plane its solid's own has (:func:`foot_planes`)
SAME_PLANE_DEG = 2.0
SAME_PLANE_MM = 40.0


def same_plane(yaw_deg: float, off_mm: float, plane: Sequence[float]) -> bool:
    """Whether (yaw, offset) is ``plane``'s (its first two items) within SAME_PLANE_DEG / SAME_PLANE_MM."""
    return abs(yaw_deg - plane[0]) < SAME_PLANE_DEG and abs(off_mm - plane[1]) < SAME_PLANE_MM


def solid_points(view: LevelView, mask: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray | None:
    """Level-frame points (N×3 mm) of a solid's pixels, subsampled to ``MAX_POINTS``; None under 50."""
    x0, y0, w, h = box
    vv, uu = nonzero(mask[y0:y0 + h, x0:x0 + w])
    step = max(1, math.ceil(len(vv) / MAX_POINTS))
    vv, uu = vv[::step] + y0, uu[::step] + x0
    d = view.depth_work[vv, uu].astype(np.float64)
    ok = d > 0
    if ok.sum() < 50:
        return None
    return work_rays(view, uu[ok].astype(np.float64), vv[ok].astype(np.float64)) * d[ok, None]


def _extents(pts: np.ndarray, hypotheses: list[tuple[float, float]]) -> list[Plane]:
    """Each plane hypothesis (yaw deg, offset mm) holding at least 30 of a solid's points, with their extent."""
    out = []
    for yaw_deg, off in hypotheses:
        yaw = math.radians(yaw_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        a = c * pts[:, 0] - s * pts[:, 2]
        nrm = s * pts[:, 0] + c * pts[:, 2]
        on = np.abs(nrm - off) < band_mm(off)
        if on.sum() < 30:
            continue
        a_on, b_on = a[on], pts[on, 1]
        p1, p99 = percentiles(a_on, (1.0, 99.0))
        out.append((yaw_deg, off, float(p1), float(p99), float(b_on.min()), float(b_on.max())))
    return out


def region(plane: Plane, pallet: PalletType) -> tuple[float, float, int, int]:
    """(a0, b0, nx, ny): the origin (mm along the plane and down) and the cells of the front view that a face of
    ``pallet`` on ``plane`` needs. The view reaches a face's width and height beyond the plane's points: the slice
    may hold only part of the face (a yawed face's far end, the deck without the blocks)."""
    _, _, p1, p99, b_lo, b_hi = plane
    a0 = p1 - pallet.face_width_mm * 0.5
    a1 = p99 + pallet.face_width_mm * 0.5
    b0 = b_lo - pallet.height_mm
    b1 = b_hi + pallet.height_mm
    return a0, b0, math.ceil((a1 - a0) / GRID_MM), math.ceil((b1 - b0) / GRID_MM)


def _fits(model: PalletModel, nx: int, ny: int) -> bool:
    """Whether a front view of nx × ny cells is searched for ``model``'s face: it holds the template, and it is
    not a wall (``MAX_CELLS``)."""
    th, tw = model.front_template[0].shape
    return nx >= tw and ny >= th and nx * ny <= MAX_CELLS


#: a solid's key in one frame: (slice z0, its box)
SolidKey = tuple[float, tuple[int, int, int, int]]


class FaceViews:
    """What the front-view search of one frame shares between the pallet types it searches for: each solid's face
    planes (:func:`box_planes`) and each plane's rectified class image (:func:`rectified`), neither of which
    depends on the type.

    A plane's class image is rectified once, over the union of the regions every type of ``models`` needs on it
    (:func:`region`), on the cell lattice of the first of them whose face fits there: its region is then a
    sub-window at its own origin, and another type's a sub-window whose origin is its own rounded to that lattice
    (at most half a cell, ``GRID_MM`` / 2, off: the sub-cell peak and the registration place the face, and a
    type's region has no exact origin anyway, the 1st percentile of the plane's points sets it). With one type
    the image is that type's region exactly, as its own rectification was. Several types: three rectifications
    of a plane become one of about the widest type's region (the empty-aisle frame, where every type searches
    every solid: docs/tuning.md, "Several pallet types at once"), and each type's match there is first screened
    on the view coarsened to 2 × 2 cells (:meth:`promising`), which lets ~88 % of them go without a full match.
    With one type nothing is screened: every match runs as it always did."""

    def __init__(self, models: Sequence[PalletModel],
                 planes: dict[tuple, list[Plane]] | None = None) -> None:
        self.models = tuple(models)
        #: each solid's face planes by (z0, box), its foot's by (z0, box, "foot"); may be the frame's, kept across
        #: searches of one frame
        self.planes: dict[tuple, list[Plane]] = {} if planes is None else planes
        #: (z0, box, plane index) → (class image, its origin a0, b0 mm, each type's window: j, k, nx, ny cells[,
        #: the image coarsened: :meth:`coarse_score`])
        self._images: dict[tuple, tuple] = {}
        #: (z0, box, plane index) → that class image's cells beyond the image's edge (None: none is)
        self._outside: dict[tuple, np.ndarray | None] = {}
        #: each slice's solids that may hold a face of any of ``models``, by z0 (:func:`solids`)
        self._solids: dict[float, list[Solid]] = {}
        #: each solid's pixel count, by (z0, box)
        self._counts: dict[SolidKey, int] = {}
        #: each solid's points (:func:`solid_points`; None: too few), by (z0, box): its own planes, its foot's and
        #: those turned beyond the yaw range are all found from them
        self._points: dict[SolidKey, np.ndarray | None] = {}
        #: several types: each type's template coarsened to 2 × 2 cells, by name (:meth:`promising`)
        self._coarse: dict[str, np.ndarray] = {}
        #: (z0, box, plane index, type name) → the type's template correlated over its window (:meth:`scores`), and
        #: the best of it coarsened (:meth:`coarse_score`)
        self._scores: dict[tuple, np.ndarray] = {}
        self._coarse_scores: dict[tuple, float | None] = {}

    @property
    def screens(self) -> bool:
        """Whether a type's match on a plane is first screened on the coarsened view (:meth:`promising`): where
        several types are searched (one type: every match runs as it always did)."""
        return len(self.models) > 1

    def coarse_score(self, key: SolidKey, index: int, model: PalletModel) -> float | None:
        """The best score of ``model``'s template on its window of the solid's ``index``-th plane (:meth:`window`,
        asked for first), both coarsened to 2 × 2 cells (block means, the template's ×4 so that a perfect match
        is still ~1; ~1/4 of the cells, ~1/5 of a match's cost); None where the coarse window is smaller than
        the template. Several types search every solid of a frame without whole pockets, each with its own
        template: this keeps the matches that cannot find a face from costing a full match (:meth:`promising`).
        Found once a frame (the last passes screen a view again)."""
        scored = (*key, index, model.pallet.name)
        if scored in self._coarse_scores:
            return self._coarse_scores[scored]
        self._coarse_scores[scored] = found = self._coarse_score(key, index, model)
        return found

    def _coarse_score(self, key: SolidKey, index: int, model: PalletModel) -> float | None:
        tmpl = self._coarse.get(model.pallet.name)
        if tmpl is None:
            tmpl = _coarsened(model.front_template[0]) * np.float32(4.0)
            self._coarse[model.pallet.name] = tmpl
        entry = self._images[(*key, index)]
        if len(entry) == 4:
            entry = (*entry, _coarsened(entry[0]))
            self._images[(*key, index)] = entry
        j, k, nx, ny = entry[3][model.pallet.name]
        img = entry[4][k // 2:(k + ny) // 2, j // 2:(j + nx) // 2]
        if img.shape[0] < tmpl.shape[0] or img.shape[1] < tmpl.shape[1]:
            return None
        return float(cv2.matchTemplate(img, tmpl, cv2.TM_CCORR).max())

    def promising(self, key: SolidKey, index: int, model: PalletModel) -> bool:
        """Whether ``model``'s face may be on the plane (:meth:`coarse_score` at least ``PRESCREEN_MATCH``, or
        too small a view to screen)."""
        score = self.coarse_score(key, index, model)
        return score is None or score >= PRESCREEN_MATCH

    def face_boxes(self, borders: Borders, view: LevelView, z0: float, model: PalletModel,
                   settings: EstimatorSettings) -> list[tuple[int, int, int, int]]:
        """:func:`face_boxes` of ``model`` (one of ``models``) in the slice at ``z0``, its solids followed once for
        every type (by the loosest of the types' sizes, then each type's own)."""
        found = self._solids.get(z0)
        if found is None:
            sizes = [face_size_px(view, z0, m, settings) for m in self.models]
            found = solids(borders, min(w for w, _ in sizes), min(h for _, h in sizes))
            self._solids[z0] = found
        return largest(found, *face_size_px(view, z0, model, settings))

    def count(self, mask: np.ndarray, key: SolidKey) -> int:
        """The pixels of the solid ``key``'s box in its slice's ``mask``, counted once."""
        n = self._counts.get(key)
        if n is None:
            x0, y0, w, h = key[1]
            n = cv2.countNonZero(mask[y0:y0 + h, x0:x0 + w])
            self._counts[key] = n
        return n

    def points(self, view: LevelView, mask: np.ndarray, key: SolidKey) -> np.ndarray | None:
        """:func:`solid_points` of the solid ``key`` of the slice ``mask``, taken once a frame."""
        if key not in self._points:
            self._points[key] = solid_points(view, mask, key[1])
        return self._points[key]

    def face_planes(self, view: LevelView, mask: np.ndarray, key: SolidKey,
                    settings: EstimatorSettings) -> list[Plane]:
        """:func:`box_planes` of the solid ``key`` of the slice ``mask``, found once a frame."""
        found = self.planes.get(key)
        if found is None:
            found = box_planes(self.points(view, mask, key), settings)
            self.planes[key] = found
        return found

    def foot_planes(self, view: LevelView, mask: np.ndarray, key: SolidKey,
                    settings: EstimatorSettings) -> list[tuple[int, Plane]]:
        """(index, plane) of the solid ``key``'s foot planes (:func:`foot_planes` for the tallest face of
        ``models``), found once a frame, numbered on after the solid's own (:meth:`face_planes`)."""
        feet = self.planes.get((*key, "foot"))
        planes = self.face_planes(view, mask, key, settings)
        if feet is None:
            feet = foot_planes(self.points(view, mask, key), settings,
                               max(m.pallet.height_mm for m in self.models), planes)
            self.planes[(*key, "foot")] = feet
        return list(enumerate(feet, start=len(planes)))

    def wide_planes(self, view: LevelView, mask: np.ndarray, key: SolidKey,
                    settings: EstimatorSettings) -> list[tuple[int, Plane]]:
        """(index, plane) of the solid ``key``'s planes turned beyond the searched yaw (:func:`wide_planes`),
        found once a frame, numbered on after its own and its foot's."""
        own = self.face_planes(view, mask, key, settings)
        feet = [p for _, p in self.foot_planes(view, mask, key, settings)]
        wide = self.planes.get((*key, "wide"))
        if wide is None:
            wide = wide_planes(self.points(view, mask, key), settings,
                               max(m.pallet.height_mm for m in self.models), [*own, *feet])
            self.planes[(*key, "wide")] = wide
        return list(enumerate(wide, start=len(own) + len(feet)))

    def planes_of(self, kind: str, view: LevelView, mask: np.ndarray, key: SolidKey,
                  settings: EstimatorSettings) -> list[tuple[int, Plane]]:
        """(index, plane) of the solid ``key``'s planes of one kind: ``"own"`` (:meth:`face_planes`), ``"foot"``
        (:meth:`foot_planes`), ``"wide"`` (:meth:`wide_planes`), or ``"cut"``: its own and its foot's again, to be
        matched where their view is cut by the image's edge (:func:`find_pallets`)."""
        if kind == "own":
            return list(enumerate(self.face_planes(view, mask, key, settings)))
        if kind == "foot":
            return self.foot_planes(view, mask, key, settings)
        if kind == "wide":
            return self.wide_planes(view, mask, key, settings)
        if kind == "cut":
            return [*enumerate(self.face_planes(view, mask, key, settings)),
                    *self.foot_planes(view, mask, key, settings)]
        raise ValueError(f"front view: no planes of kind {kind!r} (own, foot, wide, cut)")

    def window(self, view: LevelView, key: SolidKey, index: int, plane: Plane,
               model: PalletModel) -> tuple[np.ndarray, float, float]:
        """(class image, a0, b0 mm) of ``model``'s region (:func:`region`) of the solid's ``index``-th plane, from
        the one image of that plane (see the class docstring); ``model`` must be one of ``models`` whose face fits
        there (:func:`_fits`)."""
        entry = self._images.get((*key, index))
        if entry is None:
            image, origin_a, origin_b, regions, self._outside[(*key, index)] = self._rectify(view, plane)
            entry = self._images[(*key, index)] = (image, origin_a, origin_b, regions)
        img, a0, b0, cells = entry[:4]
        if model.pallet.name not in cells:
            raise ValueError(f"front view: no window of {model.pallet.name!r} on this plane (searched for "
                             f"{', '.join(m.pallet.name for m in self.models)}; its face must fit the view)")
        j, k, _, _ = cells[model.pallet.name]
        return self._window_of(img, key, index, model), a0 + j * GRID_MM, b0 + k * GRID_MM

    def outside(self, key: SolidKey, index: int, model: PalletModel) -> np.ndarray | None:
        """The cells of ``model``'s window (:meth:`window`, asked for first) beyond the image's edge; None where
        none is."""
        full = self._outside[(*key, index)]
        if full is None:
            return None
        cut = self._window_of(full, key, index, model)
        return cut if cut.any() else None

    def scores(self, key: SolidKey, index: int, model: PalletModel) -> np.ndarray:
        """``model``'s face template correlated over its window of the solid's ``index``-th plane (:meth:`window`,
        asked for first), once a frame: a face's match (:func:`face_peaks`) starts from it, and the last passes'
        rescoring of views the image's edge cuts needs only the views whose best raw score may cross
        ``MIN_MATCH`` (:func:`find_pallets`)."""
        entry = (*key, index, model.pallet.name)
        found = self._scores.get(entry)
        if found is None:
            image = self._window_of(self._images[(*key, index)][0], key, index, model)
            found = cv2.matchTemplate(image, model.front_template[0], cv2.TM_CCORR)
            self._scores[entry] = found
        return found

    def _window_of(self, full: np.ndarray, key: SolidKey, index: int, model: PalletModel) -> np.ndarray:
        """``model``'s window (:meth:`window`) of an array the size of the plane's class image: the image itself,
        its cells beyond the image's edge."""
        j, k, nx, ny = self._images[(*key, index)][3][model.pallet.name]
        return full[k:k + ny, j:j + nx]

    def _rectify(self, view: LevelView, plane: Plane) -> tuple[np.ndarray, float, float,
                                                               dict[str, tuple[int, int, int, int]],
                                                               np.ndarray | None]:
        regions = [(m.pallet.name, *region(plane, m.pallet)) for m in self.models]
        regions = [r for r, m in zip(regions, self.models, strict=True) if _fits(m, r[3], r[4])]
        _, ref_a, ref_b, _, _ = regions[0]
        cells = {name: (round((a0 - ref_a) / GRID_MM), round((b0 - ref_b) / GRID_MM), nx, ny)
                 for name, a0, b0, nx, ny in regions}
        j0 = min(j for j, _, _, _ in cells.values())
        k0 = min(k for _, k, _, _ in cells.values())
        j1 = max(j + nx for j, _, nx, _ in cells.values())
        k1 = max(k + ny for _, k, _, ny in cells.values())
        a0, b0 = ref_a + j0 * GRID_MM, ref_b + k0 * GRID_MM
        img, outside = rectified_view(view, math.radians(plane[0]), plane[1], a0, b0, j1 - j0, k1 - k0)
        return img, a0, b0, {name: (j - j0, k - k0, nx, ny) for name, (j, k, nx, ny) in cells.items()}, outside


def find_pallets(view: LevelView, mask: np.ndarray, z0: float, model: PalletModel,
                 settings: EstimatorSettings, boxes: list[tuple[int, int, int, int]],
                 seen: list | None = None, deadline: Deadline | None = None,
                 views: FaceViews | None = None, planes: str = "own",
                 turned_seen: list | None = None) -> list[PocketPair]:
    """Pocket pairs of the pallet faces found by template matching in rectified front views of one slice.

    ``boxes`` are the slice's face-sized solids (:func:`face_boxes`). ``seen`` collects what was searched
    already in this frame (solid boxes and planes), so the overlapping slices do not search one face again.
    ``deadline``: the frame's time budget, consulted before each solid's plane search and each plane's match
    (~0.5-1.5 ms apiece, the units a search can be cut into); when less than ``RESERVE_MS`` is left the search
    stops with what it found, and the deadline records the cut. Until then nothing differs from a search
    without one. ``views``: the frame's front views shared by the types searched (:class:`FaceViews`, of which
    ``model`` is one: several types search one solid); None: this search's own. ``planes``: which of the solids'
    planes are matched (:meth:`FaceViews.planes_of`): their own, their foot's, or those turned beyond the
    searched yaw, or (``"cut"``) their own and foot planes again where the image's edge cuts their view; in those
    two, frames where nothing else was found, a face cut by the edge is scored over its part in view
    (:func:`in_view_scores`).

    ``turned_seen`` (the own planes' search of a frame whose last passes may search turned planes: the ``"wide"``
    pass's ``seen``, given while the frame found no face of ``model``): a solid whose own plane the refinement took
    beyond the yaw fan (:func:`turned_beyond`), in a search that matched no face yet, is turned further than the
    search is sized for, and its turned planes are matched right after its own, as the ``"wide"`` pass would match
    them (which then skips them): that pass comes last, and a frame's budget ends before it where the own planes of
    every slice are searched first (the real ToF recording's frames 40 and 55, the pallet turned 33-38°: their
    solids' own planes refined to 29-35° 3-8 ms into the search, the wide pass after 60-100 ms).
    """
    seen = [] if seen is None else seen
    views = FaceViews((model,)) if views is None else views
    out: list[PocketPair] = []
    for box in boxes:
        key = (z0, box)
        count = views.count(mask, key)
        # The same solid in the next slice (same box, about the same pixels) needs no second search.
        if _seen_solid(seen, box, count):
            continue
        seen.append((box, count))
        if deadline is not None and deadline.expired(RESERVE_MS):
            deadline.cut_short(STEP)
            return out
        if _match_solid(view, mask, key, model, settings, seen, deadline, views, planes, out):
            return out
        if turned_seen is not None and planes == "own" and not out \
                and not _seen_solid(turned_seen, box, count) \
                and turned_beyond(views.face_planes(view, mask, key, settings), settings):
            turned_seen.append((box, count))
            if _match_solid(view, mask, key, model, settings, turned_seen, deadline, views, "wide", out):
                return out
    return out


def turned_beyond(planes: Sequence[Plane], settings: EstimatorSettings) -> bool:
    """Whether a solid's own planes (:func:`box_planes`) hold one the line refinement turned beyond the plane search's
    yaw fan (``searched_yaw_deg`` + ``YAW_EXTRA_DEG``): its face is turned further than the search is sized for."""
    return settings.max_yaw_deg > settings.searched_yaw_deg and \
        any(abs(p[0]) > settings.searched_yaw_deg + YAW_EXTRA_DEG for p in planes)


def _seen_solid(seen: list, box: tuple[int, int, int, int], count: int) -> bool:
    """Whether ``seen`` (:func:`find_pallets`) holds this solid already: the same box, about the same pixels."""
    return any(len(s) == 2 and _same_box(box, s[0]) and abs(count - s[1]) < 0.05 * s[1] for s in seen)


def _match_solid(view: LevelView, mask: np.ndarray, key: SolidKey, model: PalletModel, settings: EstimatorSettings,
                 seen: list, deadline: Deadline | None, views: FaceViews, planes: str, out: list[PocketPair]) -> bool:
    """Match ``model``'s face on the solid ``key``'s planes of one kind (:func:`find_pallets`), the pairs found added
    to ``out``; True where the frame's budget cut the search."""
    for index, plane in views.planes_of(planes, view, mask, key, settings):
        yaw_deg, off = plane[0], plane[1]
        a0, b0, nx, ny = region(plane, model.pallet)
        if not _fits(model, nx, ny):
            continue
        a1 = plane[3] + model.pallet.face_width_mm * 0.5
        b1 = plane[5] + model.pallet.height_mm
        if any(len(p) == 6 and same_plane(yaw_deg, off, p)
               and a0 >= p[2] and a1 <= p[3] and b0 >= p[4] and b1 <= p[5] for p in seen):
            continue
        seen.append((yaw_deg, off, a0, a1, b0, b1))
        if deadline is not None and deadline.expired(RESERVE_MS):
            deadline.cut_short(STEP)
            return True
        img, a0_img, b0_img = views.window(view, key, index, plane, model)
        # The last passes (a frame that found nothing else) score a face cut by the image's edge over its part in
        # view; the "cut" pass matches again only the own and foot planes whose view the edge cuts.
        outside = views.outside(key, index, model) if planes in ("cut", "wide") else None
        # ... several types screen such a view on the coarsened view first, as every pass does (most of them the
        # own pass left unmatched: their full scores are not there to look at), and a view whose best raw score
        # cannot cross MIN_MATCH rescored needs no second match (a cut placement rises at most to its raw score
        # over MIN_IN_VIEW: in_view_scores)
        if planes == "cut" and (
                outside is None
                or (views.screens and not views.promising(key, index, model))
                or float(views.scores(key, index, model).max()) < MIN_IN_VIEW * MIN_MATCH):
            continue
        # The planes turned beyond the yaw range are searched in frames that found nothing, mostly walls'
        # and loads' sides: screened with one type too (the screen's margin: :data:`PRESCREEN_MATCH`).
        if (views.screens or planes == "wide") and not views.promising(key, index, model):
            continue
        out += match_plane(view, math.radians(yaw_deg), off, a0_img, b0_img, nx, ny, model, z0=key[0], img=img,
                           outside=outside, score=views.scores(key, index, model))
    return False


def match_plane(view: LevelView, yaw: float, off: float, a0: float, b0: float, nx: int, ny: int,
                model: PalletModel, z0: float, min_match: float = MIN_MATCH,
                img: np.ndarray | None = None, outside: np.ndarray | None = None,
                score: np.ndarray | None = None) -> list[PocketPair]:
    """Pocket pairs of the faces matched in the front view of one vertical plane (yaw rad, ``off`` mm along its
    normal), over ``nx`` × ``ny`` cells of ``GRID_MM`` from (a0, b0) along the plane and down: up to
    ``MAX_PEAKS`` template peaks of at least ``min_match``, each peak's surroundings then masked. ``img``: that
    view's class image where it is rectified already (:class:`FaceViews`), None: rectified here; ``outside``: that
    image's cells beyond the image's edge (:func:`rectified_view`), where a face cut by the edge is to be scored
    over its part in view (None: every placement scored whole); ``score``: the template's correlation over ``img``
    where it is computed already (:meth:`FaceViews.scores`; not changed)."""
    if img is None:
        img = rectified(view, yaw, off, a0, b0, nx, ny)
    elif img.shape != (ny, nx):
        raise ValueError(f"front view image {img.shape} is not the {ny} x {nx} cells asked for")
    return [peak_pair(view, img, yaw, off, a0, b0, model, z0, peak)
            for peak in face_peaks(img, model, a0, b0, min_match, outside, score)]


def peak_pair(view: LevelView, img: np.ndarray, yaw: float, off: float, a0: float, b0: float, model: PalletModel,
              z0: float, peak: tuple[float, float, float]) -> PocketPair:
    """The pocket pair of one :func:`face_peaks` peak (match, reference point along the plane, its height) of the
    rectified class image ``img`` of the plane (yaw rad, ``off``) whose first cell is at (a0, b0)."""
    best, ref_a, ref_b = peak
    left, right = (_pocket(view, yaw, off, ref_a + cx, ref_b, model,
                           measure_opening(img, ref_a + cx - a0, ref_b - b0, model))
                   for cx in sorted(model.pallet.pocket_centres_x_mm))
    return PocketPair(left, right, 100.0 * (1.0 - best), z0)


def plane_of(pose: PalletPose) -> tuple[float, float, float]:
    """(yaw rad, the reference point along the face, the face plane's offset along its normal; mm) of a
    level-frame pose: the coordinates :func:`match_plane` and :func:`rectified` take."""
    yaw = math.radians(pose.yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    return yaw, c * pose.x_mm - s * pose.z_mm, s * pose.x_mm + c * pose.z_mm


def face_peaks(img: np.ndarray, model: PalletModel, a0: float, b0: float,
               min_match: float = MIN_MATCH, outside: np.ndarray | None = None,
               score: np.ndarray | None = None) -> list[tuple[float, float, float]]:
    """The face template's peaks in a rectified class image whose first cell is at (a0, b0) along the plane and
    down: (match, the reference point along the plane, its height; mm), up to ``MAX_PEAKS`` of at least
    ``min_match``, best first, each peak's surroundings masked before the next. ``outside``: the image's cells
    beyond the camera image's edge (:func:`rectified_view`), where a face cut by it is scored over its part in view
    (:func:`in_view_scores`); ``score``: the template's correlation over ``img`` where it is computed already (the
    peaks are masked in a copy)."""
    pallet = model.pallet
    tmpl, tx_lo, ty_lo = model.front_template
    score = cv2.matchTemplate(img, tmpl, cv2.TM_CCORR) if score is None else score.copy()
    # a cut placement's score rises at most to its raw one over MIN_IN_VIEW: none reaches min_match where no raw
    # score reaches MIN_IN_VIEW of it (most views of a frame without a face, at half the cost of the rescoring)
    if outside is not None and float(score.max()) >= MIN_IN_VIEW * min_match:
        score = in_view_scores(score, outside, tmpl, min_match)
    out: list[tuple[float, float, float]] = []
    for _ in range(MAX_PEAKS):
        _, best, _, (j, k) = cv2.minMaxLoc(score)
        if best < min_match:
            break
        # sub-cell peak by parabola fits along both axes
        dj = _parabola(score, k, j, 0)
        dk = _parabola(score, k, j, 1)
        out.append((best, a0 + (j + dj) * GRID_MM - tx_lo, b0 + (k + dk) * GRID_MM - ty_lo))
        rj = math.ceil(pallet.face_width_mm * 0.6 / GRID_MM)
        rk = math.ceil(pallet.height_mm / GRID_MM)
        score[max(k - rk, 0):k + rk + 1, max(j - rj, 0):j + rj + 1] = -1.0
    return out


def in_view_scores(score: np.ndarray, outside: np.ndarray, tmpl: np.ndarray,
                   min_match: float = MIN_MATCH) -> np.ndarray:
    """The template's scores where the face is cut by the image's edge, over the template's part in view.

    ``score`` is the template's correlation with a class image whose cells ``outside`` lie beyond the image. A
    placement with part of the template there scores that part as 0, as if the sensor had seen no face in it; but
    those cells say nothing of the scene, only of the camera's field of view. So a placement with at least
    ``MIN_IN_VIEW`` of the template's weight in view, and ``MIN_POCKETS_IN_VIEW`` of its pockets' weight, scores
    its score divided by the weight in view; every other placement keeps its score. Nothing is rescored where a
    placement with the template wholly in view reaches ``min_match``: a face seen whole is found as it always was,
    and no placement shifted partly beyond the edge outranks it. (Cells in view without depth are not discounted:
    the measured-cells normalisation found walls and clutter, docs/tuning.md, "the front view counted over
    measured cells".)"""
    in_view = (~outside).astype(np.float32)
    weight = np.abs(tmpl)
    seen = cv2.matchTemplate(in_view, weight, cv2.TM_CCORR)
    whole = seen >= np.float32(1.0 - IN_VIEW_EPS)
    if whole.any() and float(score[whole].max()) >= min_match:
        return score
    pockets = np.where(tmpl < 0, weight, np.float32(0.0))
    pockets /= np.float32(pockets.sum())
    pockets_seen = cv2.matchTemplate(in_view, pockets, cv2.TM_CCORR)
    cut = (seen < np.float32(1.0 - IN_VIEW_EPS)) & (seen >= np.float32(MIN_IN_VIEW)) \
        & (pockets_seen >= np.float32(MIN_POCKETS_IN_VIEW))
    if not cut.any():
        return score
    return np.where(cut, score / np.maximum(seen, np.float32(MIN_IN_VIEW)), score)


def _coarsened(img: np.ndarray) -> np.ndarray:
    """The means of ``img``'s 2 × 2 blocks (an odd last row or column dropped)."""
    ny, nx = img.shape[0] // 2, img.shape[1] // 2
    return cv2.resize(img[:2 * ny, :2 * nx], (nx, ny), interpolation=cv2.INTER_AREA)    # whole 2 × 2: block means


def _parabola(score: np.ndarray, k: int, j: int, axis: int) -> float:
    """Sub-cell offset of a peak along one axis (0 = columns) from its neighbours; 0 at the border."""
    if axis == 0:
        if j <= 0 or j >= score.shape[1] - 1:
            return 0.0
        lo, mid, hi = score[k, j - 1], score[k, j], score[k, j + 1]
    else:
        if k <= 0 or k >= score.shape[0] - 1:
            return 0.0
        lo, mid, hi = score[k - 1, j], score[k, j], score[k + 1, j]
    den = lo - 2 * mid + hi
    return float(np.clip(0.5 * (lo - hi) / den, -0.5, 0.5)) if den < 0 else 0.0
