"""Teach a pallet type: measure a still pallet's face in depth frames and describe it as ``custom()`` arguments.

``palletd teach-pallet`` (:mod:`appliance.commands.teach_pallet`) calls :func:`measure_face`. The method, each step
one function below:

1. Level every frame with its mount (the recording's, the config's or the floor fit, as the pipeline levels it).
2. :func:`find_face`: the nearest large vertical plane standing on the floor, a line z = a + b·x fitted to the
   level points of its depth band (trimmed least squares), refitted on the points that stand high enough above the
   floor found at its foot. A face turned by more than ``MAX_YAW_DEG`` is refused: square to the camera, every
   part of the face is seen at the same scale and nothing of the sides shows.
3. :func:`face_samples`: every pixel's ray is cut with that plane; the pixel says "face" where its depth is on the
   plane, "open" where it is behind it or missing, and nothing where something nearer hides the plane (the floor in
   front). The cut points are the face in mm, along the face (s) and above the floor (h), and accumulate over all
   frames into a fraction-of-face grid.
4. :func:`read_face`: column and row profiles of the grid (means over bands of rows or columns) give the coarse
   structure at 50 %: the deck rows (face over the whole width), the opening rows, blocks = runs of columns where
   the face reaches down through the opening rows, pockets = the gaps between them, open to the floor or closed
   by a bottom board. Each edge is then placed to sub-pixel by the area of its step (:func:`edge_position`): over a
   window around the coarse edge the edge is where the integral of the normalised profile puts it. For point
   samples that is the 50 % crossing without the ±½ pixel error of thresholding a sampled profile, as long as the
   sample positions move against the edge along it (camera roll does this for horizontal edges; many frames and
   depth noise add to it). Before that, :func:`top_tilt` levels the face's top edge in the grid (the mount's roll
   error), and the face's two ends are the outer blocks' (the deck's where it overhangs), moved by their mixed
   pixels (:func:`end_mixing_mm`).
5. Known biases: a stereo camera's correlation window grows the near surface into holes
   (:mod:`drivers.simulator.d4xx` ``fatten_foreground``, ~2 px on straight edges). ``edge_growth_px`` moves every
   face/opening edge back by that many pixels at the face's distance; 0 (no correction) suits a time-of-flight
   camera, which has no such window.

The floor height at the face is taken from the floor points right in front of it, not from the mount alone: a
floor fit a few tenths of a degree off moves the floor at 2.7 m by ~15 mm, which is the whole tolerance. Where the
pockets are open, the floor seen through them behind the face joins the floor in front (:func:`floor_through_face`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from appliance.estimator.level import sanitize_depth
from appliance.estimator.stats import robust_sigma
from appliance.geometry import Mount, deproject_pixels
from drivers.base import Frame

#: a taught face must be this square to the camera (deg): beyond it its sides show and the face foreshortens
MAX_YAW_DEG = 3.0
#: the face plane may move this much between frames (mm, deg) before the pallet (or camera) is not still
STILL_OFFSET_MM = 30.0
STILL_YAW_DEG = 1.0
#: object points: this high above the floor at least (the floor's noise and its contact band stay out) and at most
FACE_MIN_HEIGHT_MM = 30.0
FACE_MAX_HEIGHT_MM = 600.0
#: the face is searched among points this high (mm): the blocks' fronts, which stand on the floor on every pallet
#: (a load on the deck may stand nearer than the face; it does not reach down here)
SEARCH_MAX_HEIGHT_MM = 100.0
#: the blocks must show at least this area (mm²) in their depth band: 0.015 m², three 70 × 70 mm block fronts
MIN_FACE_AREA_MM2 = 15000.0
#: depth band of the face's points around the nearest large object (mm)
BAND_NEAR_MM, BAND_FAR_MM = 60.0, 120.0
#: a pixel is on the face plane within ON_PLANE_SIGMAS robust σ of the face points about it, clipped to
#: [ON_PLANE_MIN_MM, ON_PLANE_MAX_MM]: as tight as the noise allows, because a surface running back from an edge (a
#: block's side, the deck top, the floor) counts as face as far as the tolerance reaches and moves the edge by
#: tolerance × (the camera's offset from the edge) / distance (:func:`read_face` takes that off again)
ON_PLANE_SIGMAS = 3.5
ON_PLANE_MIN_MM = 6.0
ON_PLANE_MAX_MM = 40.0
#: grid cell (mm) = this fraction of a pixel's footprint at the face, at least MIN_CELL_MM
CELL_PX = 0.5
MIN_CELL_MM = 1.0
#: a pallet is this much less wide or high at most (mm): the grid's extent around the face's points
GRID_MARGIN_MM = 150.0


class TeachError(Exception):
    """Nothing to teach from these frames: the reason (no face, not square, not still, ...)."""


@dataclass(frozen=True)
class FacePlane:
    """A vertical plane z = a + b·x in the level frame, and the floor's level y at it (mm)."""

    a: float
    b: float
    floor_y: float
    #: robust σ of the face points about the plane (mm): depth noise plus the face's own unevenness
    sigma: float = 0.0

    @property
    def yaw_deg(self) -> float:
        """The face's yaw as :class:`~appliance.geometry.PalletPose` counts it (right side nearer = positive)."""
        return -math.degrees(math.atan(self.b))


@dataclass(frozen=True)
class TaughtFace:
    """A measured face: the :func:`appliance.pallet_types.custom` arguments and how they were measured."""

    face_width_mm: float
    height_mm: float
    length_mm: float | None
    block_x_mm: tuple[tuple[float, float], ...]
    pocket_height_mm: float
    pocket_bottom_mm: float
    frames: int
    distance_mm: float
    yaw_deg: float
    mm_per_px: float
    edge_growth_mm: float
    notes: tuple[str, ...] = field(default=())

    def custom_args(self, length_mm: float | None = None) -> dict[str, object]:
        """Keyword arguments of :func:`appliance.pallet_types.custom` (but ``name``), rounded to 0.5 mm."""
        length = length_mm if length_mm is not None else self.length_mm
        if length is None:
            raise TeachError("the pallet's length (depth) could not be measured (no deck top in view): "
                             "give --length-mm")
        r = _half_mm
        return {"face_width_mm": r(self.face_width_mm), "height_mm": r(self.height_mm), "length_mm": r(length),
                "block_x_mm": [[r(a), r(b)] for a, b in self.block_x_mm],
                "pocket_height_mm": r(self.pocket_height_mm), "pocket_bottom_mm": r(self.pocket_bottom_mm)}


def _half_mm(v: float) -> float:
    return round(float(v) * 2.0) / 2.0


# --- 1-2: the face plane --------------------------------------------------------------------------------------------


@dataclass
class _LevelFrame:
    """One frame's pixels in the level frame: ray directions (camera depth 1), depth, level points."""

    dirs: np.ndarray      # (N, 3) level-frame direction of each pixel's ray at camera depth 1
    depth: np.ndarray     # (N,) camera depth, 0 = no data
    pts: np.ndarray       # (N, 3) level points (zeros where depth is 0)
    floor_y: float        # the mount's floor (level y down)
    fx: float
    width: int            # pixels a row (the arrays are row after row)


def _level(frame: Frame, mount: Mount) -> _LevelFrame:
    intr = frame.intrinsics
    depth = sanitize_depth(frame.depth, frame.depth_scale_m).astype(np.float64).reshape(-1)
    vv, uu = np.mgrid[0:intr.height, 0:intr.width]
    cam = deproject_pixels(intr, uu.reshape(-1), vv.reshape(-1), np.ones(intr.width * intr.height))   # rays, z = 1
    dirs = cam @ mount.level_from_camera().T
    return _LevelFrame(dirs, depth, dirs * depth[:, None], float(mount.height_mm), float(intr.fx), int(intr.width))


def _trimmed_line(x: np.ndarray, z: np.ndarray) -> tuple[float, float, np.ndarray]:
    """z = a + b·x by least squares, refitted three times on the points within 3 robust σ (at least 8 mm)."""
    keep = np.ones(len(x), dtype=bool)
    a = b = 0.0
    for _ in range(4):
        b, a = np.polyfit(x[keep], z[keep], 1)
        r = z - (a + b * x)
        keep = np.abs(r) < max(8.0, robust_sigma(r[keep], 3.0))
        if keep.sum() < 20:
            break
    return float(a), float(b), keep


def find_face(lf: _LevelFrame, max_range_mm: float = 6000.0) -> FacePlane:
    """The nearest vertical face of at least ``MIN_FACE_AREA_MM2`` standing on the floor in this frame.

    Raises TeachError when the frame shows none."""
    p = lf.pts
    h = lf.floor_y - p[:, 1]
    obj = (lf.depth > 0) & (h > FACE_MIN_HEIGHT_MM) & (h < FACE_MAX_HEIGHT_MM) & (p[:, 2] > 300.0) & (
        p[:, 2] < max_range_mm)
    if obj.sum() < 30:
        raise TeachError("no object stands on the floor in view")
    low = obj & (h < SEARCH_MAX_HEIGHT_MM)
    if low.sum() < 30:
        raise TeachError("no object stands on the floor in view")
    z = p[low, 2]
    area = (z / lf.fx) ** 2                                  # mm² a pixel covers at its depth
    order = np.argsort(z)
    zs, cum = z[order], np.cumsum(area[order])
    # the nearest depth whose band [z, z + BAND_NEAR + BAND_FAR] holds a face's area
    ends = np.searchsorted(zs, zs + BAND_NEAR_MM + BAND_FAR_MM)
    band_area = cum[np.minimum(ends, len(zs)) - 1] - np.concatenate([[0.0], cum[:-1]])
    big = np.nonzero(band_area >= MIN_FACE_AREA_MM2)[0]
    if not big.size:
        raise TeachError(f"nothing in view shows {MIN_FACE_AREA_MM2 / 1e6:.3f} m² of a face standing on the floor")
    z0 = float(np.median(zs[big[0]:ends[big[0]]]))
    sel = low & (np.abs(p[:, 2] - z0) < BAND_NEAR_MM + BAND_FAR_MM / 2)    # the blocks' fronts: not a load above
    a, b, keep = _trimmed_line(p[sel, 0], p[sel, 2])
    if keep.sum() < 30:
        raise TeachError("no planar face in front of the camera")
    floor_y = _local_floor_y(lf, a, b, p[sel][keep])
    # once more with the heights above the floor at the face: where the level floor bows up towards the face (a
    # time-of-flight camera's, by 20-40 mm at 2.6 m on the ToF recording), the floor in front of the face stood
    # above FACE_MIN_HEIGHT_MM and its points pulled the line off the blocks' fronts
    h_local = floor_y - p[:, 1]
    sel2 = sel & (h_local > FACE_MIN_HEIGHT_MM) & (h_local < SEARCH_MAX_HEIGHT_MM)
    if sel2.sum() >= 30 and floor_y < lf.floor_y:
        a2, b2, keep2 = _trimmed_line(p[sel2, 0], p[sel2, 2])
        if keep2.sum() >= 30:
            sel, a, b, keep = sel2, a2, b2, keep2
            floor_y = _local_floor_y(lf, a, b, p[sel][keep])
    r = p[sel, 2] - (a + b * p[sel, 0])
    sigma = float(robust_sigma(r[keep]))
    return FacePlane(a, b, floor_y, sigma)


def _local_floor_y(lf: _LevelFrame, a: float, b: float, face_pts: np.ndarray) -> float:
    """The floor's level y at the face's foot: a line y(z) through the floor points in front of and beside it,
    at the plane's depth (the mount's floor where too few floor points are in view)."""
    p = lf.pts
    x0, x1 = np.percentile(face_pts[:, 0], [2, 98])
    zf = a + b * p[:, 0]
    near = (lf.depth > 0) & (np.abs(p[:, 1] - lf.floor_y) < 60.0) & (p[:, 2] > zf - 800.0) & (p[:, 2] < zf - 20.0) & (
        p[:, 0] > x0 - 300.0) & (p[:, 0] < x1 + 300.0)
    if near.sum() < 50:
        return lf.floor_y
    za, ya = p[near, 2], p[near, 1]
    y0, slope, keep = _trimmed_line(za, ya)
    if keep.sum() < 30:
        return lf.floor_y
    return y0 + slope * float(np.median(zf[near]))


# --- 3: the face grid -----------------------------------------------------------------------------------------------


@dataclass
class FaceGrid:
    """Face samples accumulated over frames: per cell (h row, s column) how many rays cut the plane there and how
    many of them saw the face; ``s0``/``h0`` the lower-left cell's corner, ``cell`` its size (mm)."""

    s0: float
    h0: float
    cell: float
    face: np.ndarray
    total: np.ndarray

    def fraction(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.total > 0, self.face / np.maximum(self.total, 1), np.nan)

    def s_at(self, j: np.ndarray | float) -> np.ndarray | float:
        return self.s0 + (np.asarray(j) + 0.5) * self.cell

    def h_at(self, i: np.ndarray | float) -> np.ndarray | float:
        return self.h0 + (np.asarray(i) + 0.5) * self.cell


def on_plane_mm(plane: FacePlane) -> float:
    """How far off the plane (mm, along the ray) a pixel is still on the face."""
    return float(np.clip(ON_PLANE_SIGMAS * plane.sigma, ON_PLANE_MIN_MM, ON_PLANE_MAX_MM))


def face_samples(lf: _LevelFrame, plane: FacePlane) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(s, h, on_face, usable) of every pixel's ray cut with the plane: s along the face (mm, towards +x), h above
    the floor; on_face where the pixel's depth is on the plane, usable unless something nearer hides it."""
    d = lf.dirs
    denom = d[:, 2] - plane.b * d[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(denom > 1e-6, plane.a / denom, np.nan)            # camera depth at which the ray meets the plane
    cut = d * t[:, None]
    norm = math.hypot(1.0, plane.b)
    s = (cut[:, 0] + plane.b * (cut[:, 2] - plane.a)) / norm
    h = plane.floor_y - cut[:, 1]
    tol = on_plane_mm(plane) / np.linalg.norm(d, axis=1)              # along the ray, in camera depth
    dd = lf.depth
    on = (dd > 0) & (np.abs(dd - t) < tol)
    hidden = (dd > 0) & (dd < t - tol)
    usable = np.isfinite(t) & ~hidden
    return s, h, on, usable


def accumulate(samples: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], s_range: tuple[float, float],
               h_range: tuple[float, float], cell: float) -> FaceGrid:
    """The :class:`FaceGrid` of the samples of all frames over s_range × h_range."""
    ns = math.ceil((s_range[1] - s_range[0]) / cell)
    nh = math.ceil((h_range[1] - h_range[0]) / cell)
    face = np.zeros((nh, ns))
    total = np.zeros((nh, ns))
    for s, h, on, usable in samples:
        j = np.floor((s - s_range[0]) / cell)
        i = np.floor((h - h_range[0]) / cell)
        ok = usable & (j >= 0) & (j < ns) & (i >= 0) & (i < nh)
        idx = i[ok].astype(np.int64) * ns + j[ok].astype(np.int64)
        total += np.bincount(idx, minlength=nh * ns).reshape(nh, ns)
        face += np.bincount(idx, weights=on[ok].astype(np.float64), minlength=nh * ns).reshape(nh, ns)
    return FaceGrid(s_range[0], h_range[0], cell, face, total)


# --- 4: profiles and edges ------------------------------------------------------------------------------------------


def profile(grid: FaceGrid, rows: slice | None = None, cols: slice | None = None, axis: int = 0) -> np.ndarray:
    """Fraction of face over a band: per column (axis=0, over ``rows``) or per row (axis=1, over ``cols``); cells no
    ray reached are filled in linearly from their neighbours."""
    rows = rows or slice(None)
    cols = cols or slice(None)
    f = grid.face[rows, cols].sum(axis=axis)
    n = grid.total[rows, cols].sum(axis=axis)
    out = np.full(f.shape, np.nan)
    ok = n > 0
    out[ok] = f[ok] / n[ok]
    if ok.sum() >= 2 and not ok.all():
        idx = np.arange(len(out))
        out[~ok] = np.interp(idx[~ok], idx[ok], out[ok])
    return np.nan_to_num(out)


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[first, last + 1) of each run of True."""
    m = np.concatenate([[False], mask.astype(bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist(), strict=True))


def edge_position(prof: np.ndarray, lo: int, hi: int, before: float, after: float) -> float:
    """The edge between cells lo and hi (exclusive) of a profile that steps from level ``before`` to ``after``, in
    cells from cell 0's lower boundary: lo + the integral of the profile's normalised "before" part. For a step
    sampled at points it is the 50 % crossing; for a blurred or fattened step its centre of area."""
    lo, hi = max(0, lo), min(len(prof), hi)
    if hi <= lo or abs(after - before) < 0.2:
        return float((lo + hi) / 2)
    frac = np.clip((prof[lo:hi] - after) / (before - after), 0.0, 1.0)
    return float(lo + frac.sum())


def _levels(prof: np.ndarray) -> tuple[float, float]:
    """The profile's face level (median above 0.5) and its open level (median below 0.5)."""
    hi = prof[prof >= 0.5]
    lo = prof[prof < 0.5]
    return (float(np.median(hi)) if hi.size else 1.0), (float(np.median(lo)) if lo.size else 0.0)


def _refine(prof: np.ndarray, coarse: int, rising: bool, window: int) -> float:
    """Sub-cell position (cells) of the coarse edge at cell boundary ``coarse``, from the window around it.

    The step's two levels are the profile's own on either side of the window (its median over the next
    ``window`` cells), the whole profile's where a side has none or no plateau of its kind: a band of rows that
    the face fills only partly near this edge (a thin deck seen by 1-2 pixel rows, a face whose top edge the
    mount's roll tilts across the band) steps to its own level there, and normalising by the whole profile's
    would move the edge by the missing fraction of the window."""
    face, open_ = _levels(prof)
    n = len(prof)
    face_side = prof[max(0, coarse + window):min(n, coarse + 2 * window)] if rising else \
        prof[max(0, coarse - 2 * window):max(0, coarse - window)]
    open_side = prof[max(0, coarse - 2 * window):max(0, coarse - window)] if rising else \
        prof[max(0, coarse + window):min(n, coarse + 2 * window)]
    # a side whose cells beyond the window are no plateau of its kind (a feature thinner than the window: the
    # deck's 1.5 pixel face above a pocket) keeps the whole profile's level
    if face_side.size and np.median(face_side) >= 0.5:
        face = float(np.median(face_side))
    if open_side.size and np.median(open_side) < 0.5:
        open_ = float(np.median(open_side))
    before, after = (open_, face) if rising else (face, open_)
    return edge_position(prof, coarse - window, coarse + window, before, after)


@dataclass(frozen=True)
class _Face:
    width: float
    height: float
    blocks: tuple[tuple[float, float], ...]
    pocket_top: float
    pocket_bottom: float
    s_left: float


@dataclass(frozen=True)
class _Viewpoint:
    """Where the camera is relative to the face (s along it, h above the floor, distance, mm) and the on-plane
    tolerance: what the capture of surfaces running back from an edge (:data:`ON_PLANE_SIGMAS`) depends on."""

    s: float
    h: float
    distance: float
    tol: float

    def capture(self, offset_mm: float) -> float:
        """How far an edge seen at ``offset_mm`` from the camera (> 0: the surface behind it faces the camera)
        appears moved towards the opening by the surface's first ``tol`` mm counting as face."""
        return self.tol * max(0.0, offset_mm) / self.distance


def read_face(grid: FaceGrid, s_span: tuple[float, float], mm_per_px: float, growth_mm: float,
              view: _Viewpoint) -> _Face:
    """Structure and sub-cell edges of the face in ``grid`` (steps of the module docstring's point 4).

    Each edge is moved back by the stereo edge growth ``growth_mm`` and by the capture of the surface running
    back from it where the camera sees that surface (:meth:`_Viewpoint.capture`): a block's side through the
    opening beside it, the deck top from above, a bottom board's top from above."""
    c = grid.cell
    win = max(2, round(max(1.5 * mm_per_px, 20.0) / c))         # half window of an edge refinement (cells)
    j0 = max(0, int((s_span[0] - grid.s0) / c))
    j1 = min(grid.face.shape[1], math.ceil((s_span[1] - grid.s0) / c))
    if j1 - j0 < 10:
        raise TeachError("the face is too narrow to measure")
    # rows: fraction of face over the face's columns
    row = profile(grid, cols=slice(j0, j1), axis=1)
    k = max(1, round(mm_per_px / c))                                  # smoothed over a pixel: rows without samples
    row = np.convolve(row, np.ones(k) / k, mode="same")
    i_floor = max(0, round((0.0 - grid.h0) / c))
    face_rows = runs(row >= 0.5)
    face_rows = [r for r in face_rows if r[1] > i_floor + 2]
    if not face_rows:
        raise TeachError("no face rows above the floor")
    # the deck: the highest run of rows where the face covers most of the width
    wide = [r for r in runs(row >= 0.75) if r[1] > i_floor + 2 and (r[1] - r[0]) * c >= 10.0]
    if not wide:
        raise TeachError("no deck: the face is nowhere closed over most of its width")
    deck = max(wide, key=lambda r: r[1])
    top_coarse = next(r for r in face_rows if r[0] <= deck[0] < r[1])[1]
    # openings: rows below the deck where the face covers little of the width
    below = row[i_floor:deck[0]]
    gaps = [(i_floor + a, i_floor + b) for a, b in runs(below < 0.75)]
    if not gaps:
        raise TeachError("no pocket openings below the deck")
    o_lo, o_hi = max(gaps, key=lambda r: r[1] - r[0])
    if (o_hi - o_lo) * c < 30.0:
        raise TeachError(f"the openings under the deck are only {(o_hi - o_lo) * c:.0f} mm high: no fork pockets")
    # blocks: columns where the face runs through the middle of the opening rows
    m0 = o_lo + (o_hi - o_lo) // 4
    m1 = max(m0 + 1, o_hi - (o_hi - o_lo) // 4)
    col = profile(grid, rows=slice(m0, m1), axis=0)
    block_runs = [r for r in runs(col >= 0.5) if r[1] > j0 - 2 and r[0] < j1 + 2 and (r[1] - r[0]) * c >= 20.0]
    if len(block_runs) < 3:
        raise TeachError(f"found {len(block_runs)} blocks under the deck; a pallet face has at least 3")
    # face ends: the deck rows' column profile
    d0 = deck[0] + (deck[1] - deck[0]) // 4
    d1 = max(d0 + 1, deck[1] - (deck[1] - deck[0]) // 4)
    deck_col = profile(grid, rows=slice(d0, d1), axis=0)
    deck_runs = [r for r in runs(deck_col >= 0.5) if r[1] > block_runs[0][0] and r[0] < block_runs[-1][1]]
    left_c, right_c = deck_runs[0][0], deck_runs[-1][1]
    s_left = float(grid.s_at(_refine(deck_col, left_c, True, win) - 0.5)) + growth_mm
    s_left += view.capture(s_left - view.s)
    s_right = float(grid.s_at(_refine(deck_col, right_c, False, win) - 0.5)) - growth_mm
    s_right -= view.capture(view.s - s_right)
    blocks = []
    edges = []
    for a, b in block_runs:
        ww = min(win, max(1, (b - a) // 2))
        left = float(grid.s_at(_refine(col, a, True, ww) - 0.5)) + growth_mm
        left += view.capture(left - view.s)
        right = float(grid.s_at(_refine(col, b, False, ww) - 0.5)) - growth_mm
        right -= view.capture(view.s - right)
        edges.append((left, right))
    # the face ends where its outer blocks end (seen by all the opening rows, several pixels, where the deck's
    # band may be a pixel or two thin), or where the deck ends if it reaches a pixel further (a deck overhang)
    s_left = s_left if s_left < edges[0][0] - mm_per_px else edges[0][0]
    s_right = s_right if s_right > edges[-1][1] + mm_per_px else edges[-1][1]
    for left, right in edges:
        blocks.append((left - s_left, right - s_left))
    # pockets: the row profile over the gaps' middles
    pocket_cols = np.zeros(grid.face.shape[1], dtype=bool)
    for (_, b), (a2, _) in itertools.pairwise(block_runs):
        inset = max(1, round(max(15.0, 0.15 * (a2 - b) * c) / c))
        if a2 - b > 2 * inset:
            pocket_cols[b + inset:a2 - inset] = True
    if not pocket_cols.any():
        raise TeachError("the gaps between the blocks are too narrow for fork pockets")
    f = grid.face[:, pocket_cols].sum(axis=1)
    n = grid.total[:, pocket_cols].sum(axis=1)
    prow = np.where(n > 0, f / np.maximum(n, 1), np.nan)
    okr = np.isfinite(prow)
    prow = np.interp(np.arange(len(prow)), np.nonzero(okr)[0], prow[okr]) if okr.sum() >= 2 else np.nan_to_num(prow)
    open_rows = [r for r in runs(prow < 0.5) if r[0] < deck[0] and r[1] > i_floor]
    if not open_rows:
        raise TeachError("the pockets are closed: no opening between the blocks")
    p_lo, p_hi = max(open_rows, key=lambda r: r[1] - r[0])
    pocket_top = float(grid.h_at(_refine(prow, p_hi, True, win) - 0.5)) + growth_mm
    pocket_top += view.capture(pocket_top - view.h)                 # the deck's underside, from below it
    # the face's top: per column, over the columns whose deck reaches highest (an EPAL's deck boards leave gaps)
    tops = []
    band = slice(max(0, top_coarse - 2 * win), min(grid.face.shape[0], top_coarse + 2 * win))
    group = max(1, round(1.5 * mm_per_px / c))                 # columns of at least 1.5 px: each has samples
    for j in range(max(0, left_c), min(grid.face.shape[1], right_c) - group + 1, group):
        if (grid.total[band, j:j + group].sum(axis=1) > 0).mean() < 0.3:
            continue
        pc = profile(grid, rows=band, cols=slice(j, j + group), axis=1)
        tops.append(grid.h_at(band.start + edge_position(pc, 0, len(pc), 1.0, 0.0) - 0.5))
    if not tops:
        raise TeachError("the deck's top edge is not in view")
    tops_a = np.array(tops)
    # the deck boards, not their gaps; no growth correction: the deck top runs on behind the edge, no depth jump
    height = float(np.median(tops_a[tops_a >= np.median(tops_a)]))
    height -= view.capture(view.h - height)                          # the deck top, from above it
    floor_gap = (p_lo - i_floor) * c
    if floor_gap <= max(12.0, mm_per_px) + view.capture(view.h):     # the floor behind counts up to there
        pocket_bottom = 0.0
    else:
        pocket_bottom = float(grid.h_at(_refine(prow, p_lo, False, win) - 0.5))   # board top runs on: no jump
        pocket_bottom -= view.capture(view.h - pocket_bottom)        # the bottom board's top, from above it
    return _Face(s_right - s_left, height, tuple(blocks), pocket_top, max(0.0, pocket_bottom), s_left)


def top_tilt(grid: FaceGrid, s_span: tuple[float, float], mm_per_px: float) -> float | None:
    """The slope dh/ds of the face's top edge in ``grid`` (None where too few columns show it).

    The face's top edge is straight and level on the pallet; in the grid it slopes by the roll error of the mount
    the frames were levelled with (a floor fit on a time-of-flight camera whose floor bows by a few cm is a few
    tenths of a degree off: 10-20 mm over a 1 m face, a pixel at 2.7 m). Edges read over bands of rows (the
    deck's 1-2 pixel rows, the openings') then leave their band at one end of the face. Per column group of 1.5
    pixels, the highest run of face cells gives the top, to sub-cell by its step's area; a line through the
    tops, refitted without the ones far below it (gaps between deck boards), gives the slope."""
    c = grid.cell
    j0 = max(0, int((s_span[0] - grid.s0) / c))
    j1 = min(grid.face.shape[1], math.ceil((s_span[1] - grid.s0) / c))
    group = max(1, round(1.5 * mm_per_px / c))
    win = max(2, round(mm_per_px / c))
    ss, hs = [], []
    for j in range(j0, j1 - group + 1, group):
        pc = profile(grid, cols=slice(j, j + group), axis=1)
        if (grid.total[:, j:j + group].sum(axis=1) > 0).sum() < 6:
            continue
        face_runs = [r for r in runs(pc >= 0.5) if (r[1] - r[0]) * c >= min(20.0, mm_per_px)]
        if not face_runs:
            continue
        top = face_runs[-1][1]
        hs.append(float(grid.h_at(edge_position(pc, top - win, top + win, 1.0, 0.0) - 0.5)))
        ss.append(float(grid.s_at(j + group / 2.0 - 0.5)))
    if len(ss) < 8:
        return None
    s_a, h_a = np.array(ss), np.array(hs)
    keep = np.ones(len(s_a), dtype=bool)
    slope = 0.0
    for _ in range(4):
        slope, icpt = np.polyfit(s_a[keep], h_a[keep], 1)
        r = h_a - (icpt + slope * s_a)
        keep = np.abs(r) < max(0.5 * mm_per_px, float(robust_sigma(r[keep], 2.5)))
        if keep.sum() < 8:
            return None
    return float(slope)


#: an end's background must lie this much behind the face (mm) for its mixed pixels to be read
END_STEP_MIN_MM = 150.0
#: a background point this near the floor (mm) is floor: lit and seen at the grazing angle of the ray
END_FLOOR_BAND_MM = 60.0


def mixed_face_fraction(depth_mm: np.ndarray, face_mm: np.ndarray, background_mm: float,
                        background_gain: float) -> np.ndarray:
    """The fraction of each pixel that the face covers, from its depth between the face's and the background's.

    A time-of-flight pixel that sees two surfaces returns the phase of the sum of their returns, for phase
    differences this small (a few hundred mm of a 7.5 m modulation) the amplitude-weighted mean of their depths:
    d = (f·t + (1 − f)·ρ·b) / (f + (1 − f)·ρ), with f the face's share of the pixel and ρ
    (``background_gain``) the background's return per unit of pixel area against the face's. Solved for f,
    with w = (b − d) / (b − t) the share in depth: f = w·ρ / (1 − w + w·ρ)."""
    w = np.clip((background_mm - depth_mm) / np.maximum(background_mm - face_mm, 1e-6), 0.0, 1.0)
    return w * background_gain / np.maximum(1.0 - w + w * background_gain, 1e-9)


def end_mixing_mm(levels: Sequence[_LevelFrame], plane: FacePlane, s_edge: float, right: bool,
                  h_range: tuple[float, float]) -> float | None:
    """How far (mm, outwards) one of the face's two ends lies from the boundary after its last on-plane pixel,
    from that pixel's and the next two pixels' depths: the mean over the image rows that cut the face within
    ``h_range`` (None where no row shows a clean step face → background).

    A time-of-flight pixel that sees part face and part background returns a depth between the two (a mixed
    pixel): the on-plane test (:func:`on_plane_mm`, a few cm) calls it face or open as its depth falls, and so
    puts each end up to a pixel off (16.5 mm at 2.7 m on the ToF recording). At the face's two ends nothing of
    the pallet's sides is in view (the camera stands within the face's width), so the step is face → background
    alone and :func:`mixed_face_fraction` reads each pixel's share of face: the background's depth from the two
    pixels after them, its return against the face's from a Lambertian surface of the same albedo,
    ρ = (cos θ_b / cos θ_f) · (t / b)² (θ the angle between the ray and the surface's normal: the floor's, seen at
    a grazing angle, where the background point lies on the floor; facing the camera otherwise; the face square
    to it). Pixels that are point samples (a stereo camera, the simulator) are face or background, not mixed,
    and get ~0."""
    tol = on_plane_mm(plane)
    norm = math.hypot(1.0, plane.b)
    out = []
    for lf in levels:
        d = lf.dirs
        denom = d[:, 2] - plane.b * d[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(denom > 1e-6, plane.a / denom, np.nan)
        cut = d * t[:, None]
        s = (cut[:, 0] + plane.b * (cut[:, 2] - plane.a)) / norm
        h = plane.floor_y - cut[:, 1]
        # the ray's angle with the floor's normal (level y) and with the face's (z − b·x), as cosines
        ray_len = np.linalg.norm(d, axis=1)
        cos_floor = np.abs(d[:, 1]) / ray_len
        cos_face = np.abs(d[:, 2] - plane.b * d[:, 0]) / (ray_len * norm)
        w = lf.width
        step = 1 if right else -1
        for r in range(len(lf.depth) // w):
            sl = slice(r * w, (r + 1) * w)
            sr, hr, dr, tr = s[sl], h[sl], lf.depth[sl], t[sl]
            on = (dr > 0) & (np.abs(dr - tr) < tol)
            pitch = float(np.nanmedian(np.abs(np.diff(sr))))
            near = on & (np.abs(sr - s_edge) < 1.5 * pitch) & (hr > h_range[0]) & (hr < h_range[1])
            if not near.any():
                continue
            idx = np.nonzero(near)[0]
            j = int(idx.max() if right else idx.min())
            ks = [j + step * n for n in range(0, 5)]          # the last face pixel, two mixed, two background
            if min(ks) < 0 or max(ks) >= w or on[ks[1]] or on[ks[2]]:
                continue
            dk, tk = dr[ks], tr[ks]
            if np.any(dk[3:] <= 0) or np.any(dk[1:3] < tk[1:3] - tol):
                continue                      # no background behind, or something nearer beside the face
            bg = float(np.median(dk[3:]))
            if bg - float(tk[0]) < END_STEP_MIN_MM:
                continue
            k_bg = sl.start + ks[3]
            bg_h = lf.floor_y - lf.dirs[k_bg, 1] * lf.depth[k_bg]
            cos_bg = float(cos_floor[k_bg]) if abs(bg_h) < END_FLOOR_BAND_MM else 1.0
            gain = cos_bg / float(cos_face[sl.start + j]) * (float(tk[0]) / bg) ** 2
            frac = mixed_face_fraction(np.where(dk[:3] > 0, dk[:3], bg), tk[:3], bg, gain)
            frac[1] = min(frac[1], frac[0])
            frac[2] = min(frac[2], frac[1])  # the face's share falls outwards, it cannot rise again
            out.append(float(frac.sum() - 1.0) * pitch)
    return float(np.mean(out)) if out else None


# --- 5: the whole measurement ---------------------------------------------------------------------------------------


def measure_face(frames: Sequence[Frame], mounts: Sequence[Mount], edge_growth_px: float = 0.0,
                 max_range_mm: float = 6000.0) -> TaughtFace:
    """Measure the face of the still, square pallet in ``frames`` (each levelled with its mount).

    Raises TeachError with the reason when there is nothing to teach."""
    if not frames:
        raise TeachError("no frames to teach from")
    levels = [_level(f, m) for f, m in zip(frames, mounts, strict=True)]
    planes = []
    for k, lf in enumerate(levels):
        try:
            planes.append(find_face(lf, max_range_mm))
        except TeachError as exc:
            raise TeachError(f"frame {frames[k].frame_number}: {exc}") from None
    yaws = np.array([p.yaw_deg for p in planes])
    centre_z = np.array([p.a for p in planes])
    if np.ptp(yaws) > STILL_YAW_DEG or np.ptp(centre_z) > STILL_OFFSET_MM:
        raise TeachError(f"the pallet is not still: its face moves {np.ptp(centre_z):.0f} mm and turns "
                         f"{np.ptp(yaws):.1f}° over the frames")
    plane = FacePlane(float(np.median([p.a for p in planes])), float(np.median([p.b for p in planes])),
                      float(np.median([p.floor_y for p in planes])), float(np.median([p.sigma for p in planes])))
    if abs(plane.yaw_deg) > MAX_YAW_DEG:
        raise TeachError(f"the pallet is not square to the camera: its face is turned by {plane.yaw_deg:.1f}° "
                         f"(at most {MAX_YAW_DEG:g}°)")
    samples = [face_samples(lf, plane) for lf in levels]
    # the face's own points: where its grid lies
    s_on = np.concatenate([s[on & (h > FACE_MIN_HEIGHT_MM)] for s, h, on, _ in samples])
    h_on = np.concatenate([h[on & (h > FACE_MIN_HEIGHT_MM)] for s, h, on, _ in samples])
    if s_on.size < 30:
        raise TeachError("too few pixels on the face plane")
    distance = float(plane.a)
    mm_per_px = distance / levels[0].fx
    cell = max(MIN_CELL_MM, CELL_PX * mm_per_px)
    # the face's columns: the largest cluster of face points along s (clutter beside the pallet left out)
    s_lo, s_hi = np.percentile(s_on, [0.5, 99.5])
    h_hi = float(np.percentile(h_on, 99.5))
    grid = accumulate(samples, (s_lo - GRID_MARGIN_MM, s_hi + GRID_MARGIN_MM),
                      (-3.0 * cell, h_hi + GRID_MARGIN_MM), cell)
    tilt = top_tilt(grid, (s_lo, s_hi), mm_per_px)
    if tilt is not None:
        # level the face's top edge: h about the face's middle, so the floor's height there stays
        s_mid = 0.5 * (s_lo + s_hi)
        samples = [(s, h - tilt * (s - s_mid), on, usable) for s, h, on, usable in samples]
        grid = accumulate(samples, (s_lo - GRID_MARGIN_MM, s_hi + GRID_MARGIN_MM),
                          (-3.0 * cell, h_hi + GRID_MARGIN_MM), cell)
    growth = edge_growth_px * mm_per_px
    face = _read(levels, plane, grid, (s_lo, s_hi), mm_per_px, growth)
    floor_h = floor_through_face(levels, plane, face, mm_per_px)
    if floor_h is not None:
        # the face's heights from the floor under it, not the one extrapolated from in front
        plane = replace(plane, floor_y=plane.floor_y - floor_h)
        samples = [(s, h - floor_h, on, usable) for s, h, on, usable in samples]
        grid = accumulate(samples, (s_lo - GRID_MARGIN_MM, s_hi + GRID_MARGIN_MM),
                          (-3.0 * cell, h_hi + GRID_MARGIN_MM), cell)
        face = _read(levels, plane, grid, (s_lo, s_hi), mm_per_px, growth)
    notes = []
    if not 1000.0 <= distance <= 2000.0:
        notes.append(f"the face is {distance / 1000:.2f} m away; 1–2 m measures best")
    length = _length(levels, plane, face, grid)
    if length is None:
        notes.append("the deck top is not in view far enough to measure the length")
    elif _load_at(levels, plane, face, length):
        notes.append(f"the deck top's points end {length:.0f} mm behind the face, where a load on it hides the rest: "
                     f"that is no length (give --length-mm)")
    return TaughtFace(face_width_mm=face.width, height_mm=face.height, length_mm=length, block_x_mm=face.blocks,
                      pocket_height_mm=face.pocket_top - face.pocket_bottom, pocket_bottom_mm=face.pocket_bottom,
                      frames=len(frames), distance_mm=distance, yaw_deg=plane.yaw_deg, mm_per_px=mm_per_px,
                      edge_growth_mm=growth, notes=tuple(notes))


def _read(levels: Sequence[_LevelFrame], plane: FacePlane, grid: FaceGrid, s_span: tuple[float, float],
          mm_per_px: float, growth: float) -> _Face:
    """:func:`read_face` on the grid, seen from where the camera stands, its ends from their mixed pixels."""
    norm = math.hypot(1.0, plane.b)
    view = _Viewpoint(-plane.a * plane.b / norm, plane.floor_y, plane.a, on_plane_mm(plane))
    face = read_face(grid, s_span, mm_per_px, growth, view)
    return _ends_from_mixed_pixels(levels, plane, face)


#: floor points this far in front of and behind the face (mm) give the floor's height at the face
FLOOR_NEAR_MM, FLOOR_FAR_MM = 60.0, 500.0
#: and this near the floor the face was levelled with (mm)
FLOOR_BAND_MM = 60.0


def floor_through_face(levels: Sequence[_LevelFrame], plane: FacePlane, face: _Face,
                       mm_per_px: float) -> float | None:
    """The floor's height at the face (mm, in the face's h) from a line through the floor points in front of the
    face and behind it, seen through its open pockets; None where the pockets are closed by a bottom board (its
    top is no floor) or too few points show on either side.

    The floor height the face is levelled with (:func:`_local_floor_y`) is extrapolated from the floor in front
    alone: a floor fit whose slope is a degree off (a time-of-flight camera's floor bows by some cm over a few
    metres: on the ToF recording it rises 45 mm over the 1.2 m around the face in the level frame) puts the
    floor under the face 5-15 mm off, which every height takes over. Between points on both sides the line
    interpolates instead. The points right at the face (``FLOOR_NEAR_MM``) are left out: the face's own mixed
    pixels and the floor-face contact are no floor."""
    if face.pocket_bottom > 0.0:
        return None
    norm = math.hypot(1.0, plane.b)
    s_right = face.s_left + face.width
    dists, hs = [], []
    for lf in levels:
        p = lf.pts
        s = (p[:, 0] + plane.b * (p[:, 2] - plane.a)) / norm
        dist = (p[:, 2] - (plane.a + plane.b * p[:, 0])) / norm
        h = plane.floor_y - p[:, 1]
        ok = (lf.depth > 0) & (np.abs(h) < FLOOR_BAND_MM) & (np.abs(dist) > FLOOR_NEAR_MM) & (
            np.abs(dist) < FLOOR_FAR_MM)
        front = ok & (dist < 0) & (s > face.s_left - 300.0) & (s < s_right + 300.0)
        inset = 1.5 * mm_per_px                          # off the blocks' sides, seen through the openings
        behind = np.zeros(len(s), dtype=bool)
        for (_, b0), (a1, _) in itertools.pairwise(face.blocks):
            behind |= (s > face.s_left + b0 + inset) & (s < face.s_left + a1 - inset)
        behind &= ok & (dist > 0)
        if front.sum() < 20 or behind.sum() < 20:
            return None
        sel = front | behind
        dists.append(dist[sel])
        hs.append(h[sel])
    d, h = np.concatenate(dists), np.concatenate(hs)
    a, _, keep = _trimmed_line(d, h)
    if keep.sum() < 40 or not (keep & (d > 0)).sum() >= 20:
        return None
    # the two sides count alike (the floor in front shows 3-5 times the pixels of the floor seen through the
    # openings, and would otherwise set the line's slope alone, extrapolating again)
    wts = np.where(d > 0, 1.0 / max(1, int((keep & (d > 0)).sum())), 1.0 / max(1, int((keep & (d < 0)).sum())))
    _, a = np.polyfit(d[keep], h[keep], 1, w=np.sqrt(wts[keep]))
    return float(a)


def _ends_from_mixed_pixels(levels: Sequence[_LevelFrame], plane: FacePlane, face: _Face) -> _Face:
    """``face`` with its two ends moved out by :func:`end_mixing_mm` (over the rows of its middle 20-85 %, where
    the outer blocks' fronts stand and neither the floor nor the deck top is in the step); the outer blocks'
    outer edges move with the ends where they are the ends."""
    h_range = (0.2 * face.height, 0.85 * face.height)
    s_right0 = face.s_left + face.width
    left = end_mixing_mm(levels, plane, face.s_left, False, h_range) or 0.0
    right = end_mixing_mm(levels, plane, s_right0, True, h_range) or 0.0
    if not left and not right:
        return face
    width = face.width + left + right
    blocks = [(a + left, b + left) for a, b in face.blocks]
    if blocks[0][0] - left <= 0.5:
        blocks[0] = (0.0, blocks[0][1])
    if blocks[-1][1] - left >= face.width - 0.5:
        blocks[-1] = (blocks[-1][0], width)
    return _Face(width, face.height, tuple(blocks), face.pocket_top, face.pocket_bottom, face.s_left - left)


#: the deck top is measured back to where its points end, if at least this many are seen
LENGTH_MIN_POINTS = 40
#: a gap this long (mm) between deck-top points ends the deck
LENGTH_GAP_MM = 30.0


def _length(levels: Sequence[_LevelFrame], plane: FacePlane, face: _Face, grid: FaceGrid) -> float | None:
    """The pallet's depth: how far behind the face the deck top's points reach (None where it is hidden)."""
    norm = math.hypot(1.0, plane.b)
    behind = []
    for lf in levels:
        p = lf.pts
        h = plane.floor_y - p[:, 1]
        s = (p[:, 0] + plane.b * (p[:, 2] - plane.a)) / norm
        dist = (p[:, 2] - (plane.a + plane.b * p[:, 0])) / norm
        sel = (lf.depth > 0) & (np.abs(h - face.height) < 15.0) & (s > face.s_left + 30.0) & (
            s < face.s_left + face.width - 30.0) & (dist > 0) & (dist < 3000.0)
        behind.append(dist[sel])
    d = np.sort(np.concatenate(behind))
    if d.size < LENGTH_MIN_POINTS or d[0] > 50.0:
        return None
    # the deck runs back from the face without a gap; what lies beyond the first gap (a wall, a load) is not deck
    gap = np.nonzero(np.diff(d) > LENGTH_GAP_MM)[0]
    far = float(d[gap[0]] if gap.size else d[-1])
    return far if far > 200.0 else None


#: something this high above the deck top (mm) where the deck's points end is a load standing on it
LOAD_ABOVE_DECK_MM = 30.0


def _load_at(levels: Sequence[_LevelFrame], plane: FacePlane, face: _Face, dist_mm: float) -> bool:
    """Whether something stands on the deck before its points end, ``dist_mm`` behind the face (a load whose rim
    overhangs its foot hides the deck short of the load's front wall): then the deck runs on under it, and
    :func:`_length` measured where the load hides it, not the deck's end."""
    norm = math.hypot(1.0, plane.b)
    n = 0
    for lf in levels:
        p = lf.pts
        h = plane.floor_y - p[:, 1]
        s = (p[:, 0] + plane.b * (p[:, 2] - plane.a)) / norm
        dist = (p[:, 2] - (plane.a + plane.b * p[:, 0])) / norm
        n += int(((lf.depth > 0) & (h > face.height + LOAD_ABOVE_DECK_MM) & (dist > 0.0) & (dist < dist_mm + 100.0)
                  & (s > face.s_left) & (s < face.s_left + face.width)).sum())
    return n >= LENGTH_MIN_POINTS * len(levels)
