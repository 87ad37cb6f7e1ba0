"""Step 9d: yaw from the pallet's walls along its depth axis — the visible side face and the pockets' side walls.

Every box face of the pallet in a plane x = const of the pallet frame runs
along the pallet's depth axis: the outer side (bottom board, block, cross and
deck board ends) and, inside each fork pocket, the side walls of the runners
(block sides and the bottom board's edge). Wherever yaw or a lateral offset
turns them towards the camera they are seen at a grazing angle, so the
D415's depth noise, which moves a point along its ray, moves it mostly
*along* the wall: a millimetre of wall offset is many millimetres of depth,
and the wall's direction — the pallet's yaw — comes out far better than the
face plane's at the same range (its noise moves points straight off the
plane). At 3 m the face plane alone scatters by ~0.7°.

Two things keep this sensor unbiased, where a fit of the deprojected points
near the wall would not be (the noise moves points along the rays, so a
selection by their noisy position, or a regression on their noisy depth
coordinate, tilts short walls like a 145 mm block side towards the rays):

- which wall a pixel sees is decided by casting its ray against the pallet's
  boxes at the current pose (the first box face hit, kept a margin inside
  it), never by its measured depth: occluded wall parts (behind the front
  blocks, in a pocket's far end) drop out by geometry;
- the residual is the measured depth minus the cast depth, turned into the
  wall's normal direction, and it is regressed on the *cast* hit position
  along the wall (noise-free). A yaw error δ moves the wall by δ·z there.

One common slope with an offset per wall (dimension tolerances of real
pallets) is fitted by weighted least squares (weights from the z²
depth-noise law and the grazing angle), the pose turned by it and the rays
cast again; points far off the fit, in depth, are dropped as the band
shrinks. The slope's σ counts the points' independent noise cells in the
image (the D415's depth noise is correlated over ~6 px), not the points.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from appliance.estimator.face_plane import GRID_MM
from appliance.estimator.level import LevelView
from appliance.estimator.pixels import nonzero, pallet_pixel_box
from appliance.estimator.stats import robust_sigma
from appliance.geometry import PalletPose, rot_y
from appliance.pallet_types import PalletType

if TYPE_CHECKING:
    from appliance.estimator.model import PalletModel

#: the first depth band around the cast depth (mm), and the smallest later band
START_BAND_MM = 150.0
START_X_MM = 30.0
MIN_BAND_MM = 15.0
#: later bands are this many robust σ of the depth residuals
BAND_SIGMAS = 3.0
ITERATIONS = 3
#: the walls' pixels are chosen again at the corrected yaw (a 1° error moves a 1200 mm wall's far end by 21 mm)
#: until it moves by less than CONVERGED_DEG, at most PASSES times
PASSES = 2
CONVERGED_DEG = 0.1
#: a hit keeps this far inside its box face (mm), plus one pixel's footprint on the face (mixed pixels)
EDGE_MARGIN_MM = 2.0
#: ... and this far behind the front face (mm), where the pose's face distance is known to a few mm
FRONT_MARGIN_MM = 10.0
#: a ray meeting a wall with |sin| of its grazing angle below this sees it edge-on: nothing to measure
MIN_GRAZING = 0.02
#: the weights trust the noise to run along the rays only down to this |r_x| (a ray 6° off the wall): more grazing
#: rays are that much more sensitive to the pose's lateral error and to an occluder not in the model
WEIGHT_MIN_RX = 0.1
#: at least this many wall points spanning this much depth along the walls, or the walls say nothing
MIN_POINTS = 15
#: ... in at least this many independent noise cells
MIN_CELLS = 5
MIN_SPAN_MM = 200.0
#: a wall needs this many points to get its own offset
MIN_WALL_POINTS = 8
#: the pallet's image is read with a stride so that about MAX_BOX_PIXELS are looked at (at 3 m a wall is a strip a
#: few pixels wide: a coarse stride misses it), and of those that do not see the front face about MAX_PIXELS
#: are cast
MAX_BOX_PIXELS = 8000
MAX_PIXELS = 2000
#: the side (px at 848 px width) of an independent depth-noise cell: the D415's stereo window correlates 70 % of
#: the noise over ~6 px, and its smooth fall-off makes a mean over an area as noisy as over (10 px)² cells
CELL_PX = 10.0
#: ... but a real D4xx's depth noise is also smooth over a patch (~24-36 px: drivers/simulator/d4xx.py
#: LF_CELL_PX), and the walls' yaw σ counts the independent cells of this size (px at 848 px width): with the
#: 10 px cells it said ~0.07° where the walls were 0.2-0.9° off under ``d415-real`` (docs/tuning.md "Yaw and
#: height under the D4xx model"). The MIN_CELLS test still counts CELL_PX cells.
NOISE_CELL_PX = 20.0


def wall_boxes(pallet: PalletType) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) arrays (N, 3) of the pallet's boxes (pallet frame, mm): what the rays are cast against."""
    arr = pallet.boxes_array()
    return arr[:, 0].copy(), arr[:, 1].copy()


def wall_faces(pallet: PalletType) -> np.ndarray:
    """(2N, 7) box faces in planes x = const: x, outward normal sign (±1), z0, z1, y0, y1, box index."""
    lo, hi = wall_boxes(pallet)
    rows = [(h[0] if s > 0 else lo_[0], s, lo_[2], h[2], lo_[1], h[1], k)
            for k, (lo_, h) in enumerate(zip(lo, hi, strict=True)) for s in (-1.0, 1.0)]
    return np.array(rows, dtype=np.float64)


def _pixels(view: LevelView, pose: PalletPose, model: PalletModel) -> tuple[np.ndarray, ...] | None:
    """(u, v full-resolution pixels, camera depth) of the pallet's image where a wall can show, or None."""
    pallet = model.pallet
    half = pallet.face_width_mm / 2.0
    y0, y1 = pallet.y_of_height(pallet.height_mm), pallet.y_of_height(0.0)
    corners = np.array([[x, y, z] for x in (-half, half) for y in (y0, y1) for z in (0.0, pallet.length_mm)])
    box = pallet_pixel_box(view, pose, corners)
    if box is None:
        return None
    u0, v0, u1, v1 = box
    if u1 - u0 < 2 or v1 - v0 < 2:
        return None
    stride = max(1, math.ceil(math.sqrt((u1 - u0) * (v1 - v0) / MAX_BOX_PIXELS)))
    sub = view.depth[v0:v1:stride, u0:u1:stride]
    vv, uu = nonzero(sub > 0)
    if vv.size < MIN_POINTS:
        return None
    return uu * stride + u0, vv * stride + v0, sub[vv, uu].astype(np.float64)


def slabs(origin: np.ndarray, rays: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The slab test of the rays o + t·r (N × 3) against the boxes ``lo``–``hi`` (B × 3) at once, in float32:
    (t where each ray enters each box, t where it leaves), both (B, N); it meets the box where it leaves after
    it enters and after t = 0."""
    r = rays.astype(np.float32)
    inv = np.float32(1.0) / np.where(np.abs(r) < 1e-9, np.float32(1e-9), r)
    o = origin.astype(np.float32)
    lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
    # (boxes, axes, rays) arrays: the reductions over the 3 axes and over the boxes run along whole rows
    inv = np.ascontiguousarray(inv.T)
    t1 = (lo32 - o)[:, :, None] * inv
    t2 = (hi32 - o)[:, :, None] * inv
    return np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)


def occluded(origin: np.ndarray, rays: np.ndarray, t_hit: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether each ray o + t·r meets one of the boxes before ``t_hit`` (by more than half a millimetre)
    (:func:`slabs`: a few hundred rays × the pallet's boxes)."""
    t_in, t_out = slabs(origin, rays, lo, hi)
    before = (t_in < (t_hit - 0.5).astype(np.float32)) & (t_out >= t_in) & (t_out > 0)
    return before.any(axis=0)


def image_rays(view: LevelView, pose: PalletPose, model: PalletModel) -> tuple[np.ndarray, ...] | None:
    """(u, v full-resolution pixels, camera depth, level-frame rays with unit camera depth) of the pallet's image
    at ``pose``, or None."""
    px = _pixels(view, pose, model)
    if px is None:
        return None
    u, v, depth = px
    intr = view.intrinsics
    cam_rays = np.empty((len(u), 3))                      # (filled in place: np.column_stack's copies cost ~20 µs)
    cam_rays[:, 0] = (u - intr.cx) / intr.fx
    cam_rays[:, 1] = (v - intr.cy) / intr.fy
    cam_rays[:, 2] = 1.0
    return u, v, depth, cam_rays @ view.level_from_camera.T


class TurnedFaces(NamedTuple):
    """The wall faces turned to a camera, with what the ray tests and the fit read of them (see
    :func:`turned_faces`)."""

    rows: np.ndarray        #: (F, 7) rows of :func:`wall_faces`
    z_lo32: np.ndarray      #: (F,) z0 + EDGE_MARGIN_MM, z1 − EDGE_MARGIN_MM, y0 + …, y1 − … (float32, mm)
    z_hi32: np.ndarray
    y_lo32: np.ndarray
    y_hi32: np.ndarray
    planes32: np.ndarray    #: (P,) the distinct planes' x (float32, mm, sorted)
    span32: np.ndarray      #: (4, P) per plane the faces' hull: min z0, min y0, max z1, max y1 (float32, mm)
    plane: np.ndarray       #: (F,) each face's plane in ``planes32``
    wall: np.ndarray        #: (F,) each face's wall (x plane and side) in sorted order of its key
    n_walls: int


#: turned-face sets a pallet model keeps (a camera sees one of some dozen, by where it is across the pallet's x
#: planes; more are forgotten all at once, which costs a rebuild of each, never a different result)
TURNED_SETS_KEPT = 64


def turned_faces(model: PalletModel, origin_x_mm: float) -> TurnedFaces | None:
    """The faces of :func:`wall_faces` turned to a camera at pallet-frame x ``origin_x_mm``, or None.

    What follows from the set alone is computed once per set and kept by the model, by the bytes of the turned
    faces' mask: the float32 copies, margins and per-plane hulls took ~50 µs of a ~0.6 ms pass, the walls'
    numbering (a sort and a search of every point's face) ~25 µs of the fit's ~0.4 ms."""
    faces, memo = model.wall_faces, model.turned_faces
    turned = faces[:, 1] * (origin_x_mm - faces[:, 0]) > 1.0
    key = turned.tobytes()
    if key not in memo:
        if len(memo) >= TURNED_SETS_KEPT:
            memo.clear()
        memo[key] = _turned(faces[turned]) if turned.any() else None
    return memo[key]


def _turned(rows: np.ndarray) -> TurnedFaces:
    """:class:`TurnedFaces` of the face rows ``rows`` (at least one)."""
    f32 = rows.astype(np.float32)
    m = np.float32(EDGE_MARGIN_MM)
    planes, plane = np.unique(f32[:, 0], return_inverse=True)
    span = np.full((4, len(planes)), np.inf, np.float32)
    span[2:] = -np.inf
    for row, col, ufunc in ((0, 2, np.minimum), (1, 4, np.minimum), (2, 3, np.maximum), (3, 5, np.maximum)):
        ufunc.at(span[row], plane, f32[:, col])
    # One offset per wall plane (x and side): real pallets' boards and blocks are true to a few mm only. Walls
    # no point sees get no point, no weight and no offset in the fit: numbering them too changes nothing.
    walls, wall = np.unique(np.round(rows[:, 0], 1) + 1e4 * rows[:, 1], return_inverse=True)
    return TurnedFaces(rows, f32[:, 2] + m, f32[:, 3] - m, f32[:, 4] + m, f32[:, 5] - m,
                       planes, span, plane, wall, len(walls))


def off_face_grid(grid: tuple[np.ndarray, float, float]) -> np.ndarray:
    """The flattened cells of a :func:`~appliance.estimator.face_plane.face_grid` that are off the face."""
    return ~(grid[0].ravel() > 0)


#: the rows 0 … MAX_PIXELS − 1 as floats, what np.linspace multiplies by its step
_PICK = np.arange(MAX_PIXELS, dtype=np.float64)
_PICK.setflags(write=False)


def evenly(n: int) -> np.ndarray:
    """``np.linspace(0, n − 1, MAX_PIXELS).astype(np.int64)``, the same values: the rows times the step, the
    last one n − 1 (the call's own overhead was ~30 µs of a ~0.6 ms pass)."""
    pick = (_PICK * ((n - 1) / (MAX_PIXELS - 1))).astype(np.int64)
    pick[-1] = n - 1
    return pick


class WallPixels(NamedTuple):
    """The pixels that see a wall (see :func:`wall_pixels`)."""

    level_rays: np.ndarray  #: (n, 3) level-frame rays with unit camera depth
    depth_mm: np.ndarray    #: (n,) measured camera depth
    face_x_mm: np.ndarray   #: (n,) the x plane of the wall face the ray meets
    wall: np.ndarray        #: (n,) that face's wall, of n_walls
    n_walls: int
    cell: np.ndarray        #: (n,) the image cell index of the pixel
    noise_cell: np.ndarray | None = None  #: (n,) its NOISE_CELL_PX cell (for the σ; None: ``cell``)


def wall_pixels(view: LevelView, pose: PalletPose, model: PalletModel,
                pixels: tuple[np.ndarray, ...] | None = None,
                noise_cell_px: float = NOISE_CELL_PX) -> WallPixels | None:
    """The pixels that see a wall at ``pose``, or None. A pixel counts when its ray's first hit among the
    pallet's boxes and the floor is a wall face turned to the camera, at least the margin inside it. ``pixels``
    are :func:`image_rays` (read from the image when None); ``noise_cell_px`` the cells the σ counts."""
    pixels = image_rays(view, pose, model) if pixels is None else pixels
    if pixels is None:
        return None
    u, v, depth, level_rays = pixels
    intr = view.intrinsics
    rot = pose.rotation()
    origin = rot.T @ (-pose.translation())
    faces = turned_faces(model, float(origin[0]))
    if faces is None:
        return None
    rays = level_rays @ rot                               # Rᵀ r per row: the rays in the pallet frame
    # A ray through the solid front face hits it first (the face is the pallet's front-most plane): no wall.
    dist, gx0, gy0 = model.face_grid
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = -origin[2] / rays[:, 2]
    # The cells clamped onto the grid while still floats: its border is off the face (distance 0), as is all
    # beyond it (fmax/fmin also send NaN there); a plain look-up instead of a masked one. (The cells are whole
    # numbers of a few hundred: their row-major index is exact as a float, converted once.)
    ny, nx = dist.shape
    gj = np.floor((origin[0] + t0 * rays[:, 0] - gx0) / GRID_MM)
    gi = np.floor((origin[1] + t0 * rays[:, 1] - gy0) / GRID_MM)
    gj = np.fmin(np.fmax(gj, 0.0, out=gj), nx - 1, out=gj)
    gi = np.fmin(np.fmax(gi, 0.0, out=gi), ny - 1, out=gi)
    gi *= nx
    gi += gj
    off = np.flatnonzero(model.off_face_grid.take(gi.astype(np.int64)))
    if off.size < MIN_POINTS:
        return None
    if off.size > MAX_PIXELS:
        off = off[evenly(off.size)]
    rays = np.take(rays, off, axis=0)                     # (the other per-pixel arrays only for the wall pixels)
    hit = _first_wall_hits(rays, origin, faces, intr.fx)
    if hit is None:
        return None
    cand, k, t_face = hit                                 # rows of ``rays``, their face and cast depth
    # Occlusion by the pallet's other parts and by the floor (inside a floor pallet's pockets the floor hides the
    # walls' far parts from a camera above): the face must be the ray's first hit.
    lo, hi = model.wall_boxes
    hidden = occluded(origin, np.take(rays, cand, axis=0), t_face, lo, hi)
    if view.floor_y_mm is not None:
        floor_y = view.floor_y_mm - pose.y_mm                  # the floor in the pallet frame (level y is down)
        ry = rays[cand, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_floor = np.where(ry > 1e-9, (floor_y - origin[1]) / ry, np.inf)
        hidden |= (t_floor > 0) & (t_floor < t_face - 0.5)
    shown = np.flatnonzero(~hidden)
    if shown.size < MIN_POINTS:
        return None
    px = off[cand[shown]]                                 # rows of the image's pixels
    size = CELL_PX * intr.width / 848.0
    # The cell's row-major index in the image (what the fit needs is which pixels share a cell; np.unique to number
    # the cells 0, 1, … cost ~40 µs)
    cell = (np.floor(np.take(v, px) / size).astype(np.int64) * (math.floor((intr.width - 1) / size) + 1)
            + np.floor(np.take(u, px) / size).astype(np.int64))
    k = k[shown]
    big = noise_cell_px * intr.width / 848.0
    noise_cell = (np.floor(np.take(v, px) / big).astype(np.int64) * (math.floor((intr.width - 1) / big) + 1)
                  + np.floor(np.take(u, px) / big).astype(np.int64))
    return WallPixels(np.take(level_rays, px, axis=0), depth[px], np.take(faces.rows[:, 0], k),
                      np.take(faces.wall, k), faces.n_walls, cell, noise_cell)


def _first_wall_hits(rays: np.ndarray, origin: np.ndarray, faces: TurnedFaces,
                     fx: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(rows of ``rays``, their face of ``faces``, the ray parameter there) of the pallet-frame rays whose first
    hit among the turned faces is inside one by the margins (occlusion not checked), or None when too few."""
    # float32 for the (pixels × faces) tests: they only classify (sub-µm at 5 m); the fit is float64. The rays'
    # components as contiguous rows, and all tables (planes or faces, rays): each step runs along whole rows and
    # the reductions over planes or faces are element-wise across rows (faster than (rays, faces): docs/tuning.md).
    rx, ry, rz = np.ascontiguousarray(rays.T, dtype=np.float32)
    ox, oy, oz = origin.astype(np.float32)
    rx_safe = np.where(np.abs(rx) < 1e-9, np.float32(1e-9), rx)
    # Only some 15 % of the rays hit a face: the rays that can are found first against the few planes the faces
    # lie in (each face's t, hz, hy are those of its plane), each plane's faces taken together — a test the full
    # one below implies, on rays × planes instead of rays × faces —, and the full test runs on those rays alone.
    span = faces.span32
    # t, hz, hy per plane in one (3, planes, rays) array: the full test's per-face values are gathered from it
    # (the same float32 operations: bit-identical)
    hits = np.empty((3, len(span[0]), len(rx)), np.float32)
    tp, hz, hy = hits
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(faces.planes32[:, None] - ox, rx_safe, out=tp)
    np.add(oz, tp * rz, out=hz)
    np.add(oy, tp * ry, out=hy)
    can = tp > 0
    can &= hz > span[0, :, None]
    can &= hz < span[2, :, None]
    can &= hy > span[1, :, None]
    can &= hy < span[3, :, None]
    maybe = np.flatnonzero(can.any(axis=0))
    if maybe.size < MIN_POINTS:
        return None
    rx, rz = np.take(rx, maybe), np.take(rz, maybe)
    t, hz, hy = np.take(np.take(hits, maybe, axis=2), faces.plane, axis=1)
    grazing = np.abs(rx) / np.hypot(rx, rz)
    pix = t * np.float32(1.0 / fx)
    foot_z = pix / np.maximum(grazing, np.float32(1e-3))
    inside = (t > 0) & (grazing > MIN_GRAZING)
    inside &= hz > faces.z_lo32[:, None] + foot_z
    inside &= hz < faces.z_hi32[:, None] - foot_z
    inside &= hz > FRONT_MARGIN_MM
    inside &= hy > faces.y_lo32[:, None] + pix
    inside &= hy < faces.y_hi32[:, None] - pix
    t = np.where(inside, t, np.float32(np.inf))
    t_first = t.min(axis=0)
    hit = np.flatnonzero(np.isfinite(t_first))
    if hit.size < MIN_POINTS:
        return None
    # the first face of the hitting rays: argmin's first minimum, for those alone
    k = np.argmin(np.take(t, hit, axis=1), axis=0)
    return maybe[hit], k, t_first[hit].astype(np.float64)


def wall_yaw(view: LevelView, pose: PalletPose, model: PalletModel,
             smooth: float = 1.0) -> tuple[float, float, int] | None:
    """(yaw correction in degrees, its σ in degrees, points) from the walls along the depth axis, or None when
    too few of them are seen (the same sign as the correction of :mod:`~appliance.estimator.side_face`).
    ``smooth`` (0 … 1, :func:`~appliance.estimator.side_face.smoothness`): the σ's noise cells from CELL_PX to
    NOISE_CELL_PX."""
    pixels = image_rays(view, pose, model)
    if pixels is None:
        return None
    current, result = pose, None
    for _ in range(PASSES):
        found = wall_pixels(view, current, model, pixels, CELL_PX + smooth * (NOISE_CELL_PX - CELL_PX))
        fit = None if found is None else fit_walls(current, found)
        if fit is None:
            return result
        result = (current.yaw_deg + fit[0] - pose.yaw_deg, fit[1], fit[2])
        current = PalletPose(pose.x_mm, pose.y_mm, pose.z_mm, pose.yaw_deg + result[0])
        if abs(fit[0]) < CONVERGED_DEG:
            break
    return result


def fit_walls(pose: PalletPose, px: WallPixels) -> tuple[float, float, int] | None:
    """(yaw correction, σ, points) in degrees of the wall pixels of :func:`wall_pixels`: a common slope and
    one offset per wall, iterated with the rays re-intersected with each pixel's wall at the turned pose."""
    level_rays, depth, face_x, wall, n_walls, cell_id, noise_id = px
    noise_id = cell_id if noise_id is None else noise_id
    back = -pose.translation()
    yaw_deg = pose.yaw_deg
    result = None
    offset = np.zeros(n_walls)            # the current fit's offset of each wall along its normal (mm)
    band = START_BAND_MM
    for it in range(ITERATIONS):
        rot = rot_y(math.radians(yaw_deg))                    # PalletPose(pose … yaw_deg).rotation()
        origin = rot.T @ back
        rays = level_rays @ rot
        t = (face_x - origin[0]) / rays[:, 0]                 # the cast depth on the pixel's wall
        z = origin[2] + t * rays[:, 2]                        # where along the wall (noise-free)
        res_d = depth - t                                     # measured minus cast depth along the ray
        if it == 0:
            # Around the cast walls: within START_X_MM of them (a 1.5° error at a 1200 mm wall's end), and not
            # far in depth (an occluder not in the model — a rack beam, a load — is mostly nearer).
            keep = (np.abs(res_d * rays[:, 0]) < START_X_MM) & (np.abs(res_d) < band)
        else:
            keep = np.abs(res_d - offset[wall] / rays[:, 0]) < band
        counts = np.bincount(wall[keep], minlength=n_walls)
        thin = (counts > 0) & (counts < MIN_WALL_POINTS)
        sel = np.flatnonzero(keep & (counts[wall] >= MIN_WALL_POINTS) if thin.any() else keep)
        n = len(sel)
        if n < MIN_POINTS:
            return result
        zs = z[sel]
        # The fitted points must span the depth: a 145 mm block side alone is no lever.
        if zs.max() - zs.min() < MIN_SPAN_MM:
            return result
        # The wall's offset along its normal that the depth residual means (Δd·r_x), weighted by the z² depth
        # noise reaching the normal through r_x.
        rx = rays[sel, 0]
        e, lab = res_d[sel] * rx, wall[sel]
        w = 1.0 / (((t[sel] / 1000.0) ** 2 * np.maximum(np.abs(rx), WEIGHT_MIN_RX)) ** 2)
        sw = np.bincount(lab, w, minlength=n_walls)
        swz = np.bincount(lab, w * zs, minlength=n_walls)
        swe = np.bincount(lab, w * e, minlength=n_walls)
        zm = swz[lab] / sw[lab]
        em = swe[lab] / sw[lab]
        dz, de = zs - zm, e - em
        szz = float((w * dz * dz).sum())
        if szz <= 0:
            return result
        slope = float((w * dz * de).sum()) / szz
        res = de - slope * dz
        if it + 1 < ITERATIONS:
            # The next band, and the fit's walls for it (also for the dropped points, which may come back): the
            # slope goes into the yaw, the offsets stay. (The last fit needs neither: two of its medians saved.)
            res_depth = res / rx
            band = max(MIN_BAND_MM, robust_sigma(res_depth, BAND_SIGMAS))
            offset = np.divide(swe - slope * swz, sw, out=np.zeros(n_walls), where=sw > 0)
        n_cells = int(np.count_nonzero(np.bincount(cell_id[sel])))
        if n_cells < MIN_CELLS:
            return result
        # x = a + b·z in the pallet frame: the pallet is turned by +atan b (the side face's convention).
        yaw_deg += math.degrees(math.atan(slope))
        if it > 0:                        # the first fit had the wide start band, occluded points and all
            r_unit = res * np.sqrt(w)
            s_unit = robust_sigma(r_unit)
            sigma = s_unit / math.sqrt(szz) * math.sqrt(n / max(1, int(np.count_nonzero(np.bincount(noise_id[sel])))))
            result = (yaw_deg - pose.yaw_deg, math.degrees(sigma), n)
    return result
