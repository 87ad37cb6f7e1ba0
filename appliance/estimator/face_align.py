"""Step 9c: face alignment — the reference point's height and lateral position from the face's edges.

After the face-plane fit, yaw and face distance are known well, but ICP leaves
the position *along* the face (lateral x, and above all the height y) a few
millimetres off: with a 30 mm template and 20 mm voxels, point-to-point ICP
slides freely along the face's long horizontal edges, and its last voxel stage
stops once an update is below its convergence threshold. Noise-free renders
showed height errors of ±6 mm that persist over whole approaches — the
systematic bias seen in the evaluations.

Here each pixel around the face's image is cast onto the fitted face plane and
labelled by what it saw: *face* (its depth lies on the plane), *not face*
(behind or in front of it: pocket interior, the deck gaps, the floor below the
blocks, background) or unknown (no depth). For a shift (dx, dy) of the pose
along the plane, the pallet type's face pattern predicts each label; the shift
minimising the mismatches is, for a noise-free frame, the middle of the
interval every edge allows — all the face's edges (pocket tops, block sides,
deck gaps, the block bottoms) at once, each with its own sub-pixel phase. Where
other shifts come within a pixel or two of the fewest mismatches the count has not
told them apart, and the pose moves only to the nearest of them (``TIE_MISSES``).

Outside the face's bounding box a pixel at the face's depth may be goods on the
deck or a neighbour standing flush, so there only *not face* counts.

A pallet on the floor has its underside exactly at the floor (level-frame
y = mount height): when the aligned underside is within ``FLOOR_SNAP_MM`` of
it, the height is taken from the floor (:func:`floor_prior`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import cv2
import numpy as np

from appliance.estimator.face_plane import face_rects
from appliance.estimator.level import LevelView
from appliance.estimator.pixels import nonzero, pallet_pixel_box
from appliance.geometry import PalletPose
from appliance.pallet_types import PalletType

if TYPE_CHECKING:
    from appliance.estimator.model import PalletModel

#: the face-pattern grid (mm); shifts are searched in steps of one cell
CELL_MM = 0.5
#: shifts searched either side of the current pose (mm)
SEARCH_MM = 12.0
#: a pixel is on the face when its depth lies within this many σ of the plane (σ: the face fit's residual) ...
BAND_SIGMAS = 3.0
#: ... and never closer than this (mm)
MIN_BAND_MM = 10.0
#: at most about this many pixels are cast: the column stride grows for near pallets (every row is kept, the
#: height's precision comes from the rows)
MAX_PIXELS = 8000
#: an aligned underside this close to the floor puts the pallet on the floor (mm)
FLOOR_SNAP_MM = 30.0
#: observed points this close above the floor count as floor (mm)
FLOOR_GAP_MM = 5.0
#: fewer informative pixels than this leave the pose as it was
MIN_PIXELS = 30
#: how far (mm, in the face plane) a ray's look behind the face is followed at most
LOOK_MM = 25.0
#: the grid's margin around the face's box
PAD_MM = SEARCH_MM + LOOK_MM + 4.0
#: the searches (axis: 1 = height, 0 = along the face; range mm; step in cells): coarse, then fine
FINE_MM = 2.5
PASSES = ((1, SEARCH_MM, 2), (0, SEARCH_MM, 2), (1, SEARCH_MM, 2), (0, FINE_MM, 1), (1, FINE_MM, 1))


class FacePattern(NamedTuple):
    """The face on a CELL_MM grid (see :func:`face_pattern`)."""

    code: np.ndarray        #: (ny, nx) uint8: bit 0 on the face's front rectangles, bit 1 inside its bounding box
    vary_y: np.ndarray      #: (ny, nx) bool: the label changes within ±(SEARCH_MM + LOOK_MM) along y ...
    vary_x: np.ndarray      #: ... and along x
    x0: float               #: the grid's origin (pallet frame, mm)
    y0: float
    box: tuple[float, float, float, float]  #: the face's bounding box (x0, x1, y0, y1)


def face_pattern(pallet: PalletType) -> FacePattern:
    """(code, vary_y, vary_x, x0, y0, box): the face on a CELL_MM grid with a margin of ``PAD_MM`` —
    code bit 0 = on the face's front rectangles, bit 1 = inside the face's bounding box —, the cells whose
    label changes within ±(SEARCH_MM + LOOK_MM) along y and along x, and the bounding box (x0, x1, y0, y1)."""
    rects = face_rects(pallet)
    box = (float(rects[:, 0].min()), float(rects[:, 1].max()), float(rects[:, 2].min()), float(rects[:, 3].max()))
    x0, y0 = box[0] - PAD_MM, box[2] - PAD_MM
    nx = math.ceil((box[1] + PAD_MM - x0) / CELL_MM)
    ny = math.ceil((box[3] + PAD_MM - y0) / CELL_MM)
    inside = np.zeros((ny, nx), np.uint8)
    for a, b, c, d in rects:
        i0, i1 = round((c - y0) / CELL_MM), round((d - y0) / CELL_MM)
        j0, j1 = round((a - x0) / CELL_MM), round((b - x0) / CELL_MM)
        inside[i0:i1, j0:j1] = 1
    code = inside.copy()
    code[round((box[2] - y0) / CELL_MM):round((box[3] - y0) / CELL_MM),
         round((box[0] - x0) / CELL_MM):round((box[1] - x0) / CELL_MM)] |= 2
    k = 2 * round((SEARCH_MM + LOOK_MM) / CELL_MM) + 3
    ky, kx = np.ones((k, 1), np.uint8), np.ones((1, k), np.uint8)
    vary_y = cv2.dilate(inside, ky) != cv2.erode(inside, ky)
    vary_x = cv2.dilate(inside, kx) != cv2.erode(inside, kx)
    return FacePattern(code, vary_y, vary_x, x0, y0, box)


class RowTable(NamedTuple):
    """A table whose rows repeat, kept as its distinct rows: entry [r, c] is ``flat[start[r] + c]``.

    The face pattern is a union of rectangles, so its rows (and its columns) come in a few bands: the packed
    window tables have 3 or 4 distinct rows of their 400 to 2600. Kept whole, a table was 1.5 to 4.5 MB, 8 of them
    per pallet type, which the rest of a frame evicts from the cache: the gathers from them cost ~37 µs a read
    cold against ~6 µs hot, ~0.7 ms of the stage's ~2 ms. The distinct rows are 2 to 30 kB and stay cached; with
    the row look-up (one more gather, from a few kB) the reads took ~0.29 ms a frame (floor and rack)."""

    flat: np.ndarray        #: the distinct rows, concatenated
    start: np.ndarray       #: (rows,) int64: where row r starts in ``flat``
    width: int


def _bands(pattern: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distinct rows, each row's index among them) of the 2-D ``pattern``. Equal rows come in runs (its bands),
    so the rows are compared with their predecessors and the runs' first rows deduplicated (np.unique over the
    rows took ~0.2 s a table)."""
    run_starts = np.flatnonzero(np.concatenate([[True], (pattern[1:] != pattern[:-1]).any(axis=1)]))
    index: dict[bytes, int] = {}
    which = [index.setdefault(pattern[r].tobytes(), len(index)) for r in run_starts]
    distinct = pattern[run_starts[[which.index(k) for k in range(len(index))]]]
    return distinct, np.repeat(np.array(which, np.int64), np.diff(np.append(run_starts, len(pattern))))


#: a search's window tables: (face bit, box bit) :class:`RowTable` of :func:`packed`
WindowTables = tuple[RowTable, RowTable]


def packed(pattern: np.ndarray, n: int, step: int) -> WindowTables:
    """The windows of 2n + 1 cells along the pattern's rows, every step-th of them (k ≡ n mod step), packed
    (as :class:`RowTable`): entry [r, c] of the first table (uint16 for up to 16 shifts, else uint32) holds, for
    the window starting at column c, bit 0 of the pattern at its m-th searched cell in bit m, the second its bit 1.

    One read per pixel and look then stands for the whole window (a gather of 2n + 1 cells from a strided
    window view cost ~0.4 ms a pass); the searched shifts are at most 32 (25 coarse, 11 fine)."""
    cells = range((2 * n) % step, 2 * n + 1, step)
    assert len(cells) <= 32
    width = pattern.shape[1] - 2 * n
    kind = np.uint16 if len(cells) <= 16 else np.uint32     # the fine passes' tables half the size
    rows, which = _bands(pattern)                           # a packed row is a function of the pattern's row
    face, box = np.zeros((len(rows), width), kind), np.zeros((len(rows), width), kind)
    for m, w in enumerate(cells):
        col = rows[:, w:w + width].astype(kind)
        face |= (col & kind(1)) << kind(m)
        box |= ((col >> kind(1)) & kind(1)) << kind(m)
    start = which * width
    return RowTable(face.ravel(), start, width), RowTable(box.ravel(), start, width)


def window_tables(pattern: FacePattern) -> dict[tuple[int, int, int], WindowTables]:
    """The packed window tables of every search in ``PASSES``, by (axis, n, step): built with the pallet
    model (~10 ms), so that the first frame that finishes a target does not pay for them. The height search
    (axis 1) reads the pattern's transpose (contiguous along the searched axis)."""
    code_t = np.ascontiguousarray(pattern.code.T)
    tables = {}
    for axis, search_mm, step in PASSES:
        n = round(search_mm / CELL_MM)
        if (axis, n, step) not in tables:
            tables[axis, n, step] = packed(code_t if axis == 1 else pattern.code, n, step)
    return tables


#: the bits of each byte value as float32 (256, 8), least significant first
_BYTE_BITS = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1, bitorder="little").astype(np.float32)
_BYTE_BITS.setflags(write=False)


def _bit_counts(bits: np.ndarray, m: int) -> np.ndarray:
    """How many of the unsigned ``bits`` have each of the bits 0 … m − 1 set (int64, m ≤ 8 · itemsize)."""
    nb = (m + 7) // 8
    planes = np.take(_BYTE_BITS, bits.view(np.uint8).reshape(-1, bits.itemsize)[:, :nb], axis=0)
    # Column sums as a float32 matrix-vector product: exact (integer counts far below 2²⁴), and several times
    # faster than an integer reduction over the first axis.
    return (np.ones(len(bits), np.float32) @ planes.reshape(len(bits), 8 * nb))[:m].astype(np.int64)


def _lattice(stride: int, height: int, width: int) -> np.ndarray:
    """A read-only boolean image of height × width pixels, true where (row + column) % stride == 0 (sliced per
    box: a view is ~15× cheaper than computing the modulo over the box).

    Row r is the 1-D pattern ``j % stride == 0`` from j = r on, so the image is a strided view of one
    height + width long line: microseconds to make, where the modulo over a whole 848 × 480 image took ~4.5 ms
    the first time each stride came up (a frame's worst case)."""
    line = np.arange(height + width) % stride == 0
    return np.lib.stride_tricks.as_strided(line, shape=(height, width), strides=(line.strides[0],) * 2,
                                           writeable=False)


def _cast(view: LevelView, pose: PalletPose, model: PalletModel,
          sigma_mm: float) -> tuple[np.ndarray, ...] | None:
    """Pixels with depth around the face, cast onto its plane: (qx, qy, on, ax, ay) — the pallet-frame
    crossing point, whether the depth lies on the plane, and where the ray is (x, y) once ``band`` behind it."""
    bx0, bx1, by0, by1 = model.face_pattern.box
    pad = SEARCH_MM + 4.0
    corners = np.array([[x, y, 0.0] for x in (bx0 - pad, bx1 + pad) for y in (by0 - pad, by1 + pad)])
    box = pallet_pixel_box(view, pose, corners)
    if box is None:
        return None
    u0, v0, u1, v1 = box
    if u1 <= u0 or v1 <= v0:
        return None
    stride = max(1, math.ceil((u1 - u0) * (v1 - v0) / MAX_PIXELS))
    sub = view.depth[v0:v1, u0:u1]
    # Every row, every stride-th column, staggered from row to row: vertical edges are still seen at every
    # sub-pixel phase. (The lattice is ANDed into the mask before the pixels are listed: a modulo and two
    # gathers over every measured pixel of the box cost ~0.15 ms.)
    vv, uu = nonzero(sub > 0 if stride == 1 else (sub > 0) & _lattice(stride, *view.depth.shape)[:v1 - v0, :u1 - u0])
    if vv.size == 0:
        return None
    d = sub[vv, uu].astype(np.float64)
    intr = view.intrinsics
    rx = ((np.arange(u0, u1) - intr.cx) / intr.fx)[uu]       # per column and per row, then read per pixel
    ry = ((np.arange(v0, v1) - intr.cy) / intr.fy)[vv]
    r = view.level_from_camera
    lx = r[0, 0] * rx + r[0, 1] * ry + r[0, 2]         # level-frame ray per pixel (camera z = 1)
    ly = r[1, 0] * rx + r[1, 1] * ry + r[1, 2]
    lz = r[2, 0] * rx + r[2, 1] * ry + r[2, 2]
    yaw = math.radians(pose.yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    t = pose.translation()
    nr = np.maximum(s * lx + c * lz, 1e-6)              # the ray's pallet-frame z component (into the face)
    dx_ray = c * lx - s * lz                             # ... and its x component (y is ly)
    lam = (s * t[0] + c * t[2]) / nr                     # camera depth where the ray crosses the face plane
    px, py, pz = lam * lx - t[0], lam * ly - t[1], lam * lz - t[2]
    qx, qy = c * px - s * pz, py
    band = max(MIN_BAND_MM, BAND_SIGMAS * sigma_mm) if math.isfinite(sigma_mm) else 4.0 * MIN_BAND_MM
    on = np.abs((d - lam) * nr) < band
    look = np.minimum(np.maximum(band / nr, 0.0), LOOK_MM / max(np.abs(ly).max(), np.abs(dx_ray).max(), 1e-6))
    ax, ay = dx_ray * look, ly * look
    if view.floor_y_mm is not None:
        # The floor is blanked by height in the observation; a ray crossing the face that low could have seen
        # either, so such pixels say nothing (excluding them by where they cross, not by what they saw, keeps
        # the bottom edge unbiased).
        on &= d * ly < view.floor_y_mm - FLOOR_GAP_MM
        keep = lam * ly < view.floor_y_mm - 2.0 * FLOOR_GAP_MM
        qx, qy, on, ax, ay = qx[keep], qy[keep], on[keep], ax[keep], ay[keep]
    return qx, qy, on, ax, ay


#: The height search counts only the pixels off the face that the pattern puts on it. A stereo camera's face
#: grows into the pockets by ~2 px (foreground fattening: the correlation window locks onto the near surface,
#: drivers/simulator/d4xx.py, [BKM]); a pocket's top edge then shows face pixels below it, which the full count
#: pulls the pattern down to cover, while nothing pulls it back up where the pocket's bottom is a beam or a
#: floor further behind the face than the band (its fattened pixels are off the face). Under ``d415-real``
#: that put rack pallets 9 mm and pallets on a beam 14 mm too low (p95, from the truth pose), the search's limit
#: on a beam; counting only the face predicted on off pixels, the fattened face still holds the pattern at every
#: shift within ±the fattening, and the middle of those is the truth: 4.4 and 2.4 mm. On the ``d415`` model
#: (no fattening) rack heights went from 1.1 to 3.8 mm p95 (docs/tuning.md "Yaw and height under the D4xx
#: model"). The lateral search keeps both counts: the fattening is the same on a pocket's two sides.
ONE_SIDED_HEIGHT = True
#: the estimator counts only the off-face pixels for the height where the face's noise is at least this smooth
#: (side_face.smoothness: the same correlation window fattens the face; the d415 model, 6 px ripples and exact
#: edges, keeps both counts and its 1.1 mm)
FATTENED_FROM = 0.5


def _min_run(costs: np.ndarray) -> tuple[int, int]:
    """(first, last) index of the first run of minimal cost."""
    vals = costs.tolist()
    low = min(vals)
    first = vals.index(low)
    last = first
    while last + 1 < len(vals) and vals[last + 1] == low:
        last += 1
    return first, last


#: shifts whose miss count is within this many of the fewest fit as well as the fewest: the search moves the pose
#: only as far as the nearest of them. At a coarse resolution the count is a sum of few pixels' steps and a
#: pixel or two flipping with noise decide the minimum: the real ToF's still frames (16 mm a pixel at 2.6 m)
#: scattered 12 mm sideways and 8 mm in height by the plain minimum, 2.5 / 1.8 mm with this; on the D415
#: model (hundreds of misses at the minimum) a pose's error changed by 0.2 mm (median, p95 1.1 mm) either way
#: (docs/tuning.md, "Face alignment: ties go to the pose it had").
TIE_MISSES = 2


def _best_shift(costs: np.ndarray, current: float, tie: int = TIE_MISSES) -> int:
    """Of the shifts whose cost is within ``tie`` of the fewest, the one nearest ``current`` (indices in
    cells from the first shift; the lower one where two are as near)."""
    near = np.flatnonzero(costs <= costs.min() + tie)
    return int(near[np.argmin(np.abs(near - current))])


def align(view: LevelView, pose: PalletPose, model: PalletModel, sigma_mm: float,
          one_sided_height: bool = ONE_SIDED_HEIGHT) -> tuple[PalletPose, int]:
    """The pose moved along its face plane to where the face pattern matches the labelled pixels best;
    (pose, pixels used in the last search). Yaw and distance are kept.

    A pixel's predicted label at a shift is *on* when its crossing point lies on
    the face or when its ray meets a front box within the band behind the face
    (the top of a board seen through a deck gap, a block's side in a pocket at
    yaw, the deck's underside from below): the pattern is looked up at the
    crossing point, half-way along the band and at its end. The searches
    alternate between height and lateral position, coarse (whole range, 1 mm)
    then fine (±FINE_MM, CELL_MM); each moves the pose to the nearest shift
    within TIE_MISSES of the fewest misses. ``one_sided_height``: the height from the off-face pixels alone (see
    ONE_SIDED_HEIGHT).
    """
    cast = _cast(view, pose, model, sigma_mm)
    if cast is None:
        return pose, 0
    qx, qy, on, ax, ay = cast
    code, vary_y, vary_x, gx0, gy0, _ = model.face_pattern
    ny, nx = code.shape
    i = np.floor((qy - gy0) / CELL_MM).astype(np.int64)
    j = np.floor((qx - gx0) / CELL_MM).astype(np.int64)
    lim = round((SEARCH_MM + LOOK_MM) / CELL_MM) + 2
    ok = (i >= lim) & (i < ny - lim) & (j >= lim) & (j < nx - lim)
    i, j, on = i[ok], j[ok], on[ok]
    # The look offsets in cells, from the continuous positions (half-way and at the band's end).
    qyo, qxo, ayo, axo = qy[ok], qx[ok], ay[ok], ax[ok]
    hi = np.floor((qyo + ayo / 2.0 - gy0) / CELL_MM).astype(np.int64) - i
    hj = np.floor((qxo + axo / 2.0 - gx0) / CELL_MM).astype(np.int64) - j
    ai = np.floor((qyo + ayo - gy0) / CELL_MM).astype(np.int64) - i
    aj = np.floor((qxo + axo - gx0) / CELL_MM).astype(np.int64) - j
    cell = i * nx + j                                    # flat indices: a 2-D gather costs several times more
    varies = {1: vary_y.ravel()[cell], 0: vary_x.ravel()[cell]}   # the pixels each search looks at
    ci = cj = 0                                          # the shift found so far, in cells
    used = 0
    readers: dict[int, _Reader] = {}                     # per search axis: its pixels don't change
    for axis, search_mm, step in PASSES:
        n = round(search_mm / CELL_MM)
        if axis not in readers:
            # The pixels on the face first: only theirs read the face's box below.
            sel = np.concatenate([np.flatnonzero(varies[axis] & on), np.flatnonzero(varies[axis] & ~on)])
            if len(sel) < MIN_PIXELS:
                break
            n_on = int(np.count_nonzero(on[sel]))
            # Along the search axis the pattern is contiguous (its transpose for the height search): rows r,
            # window starts c.
            readers[axis] = (_Reader(j[sel], i[sel], ((hj[sel], hi[sel]), (aj[sel], ai[sel])), n_on) if axis == 1
                             else _Reader(i[sel], j[sel], ((hi[sel], hj[sel]), (ai[sel], aj[sel])), n_on))
        reader = readers[axis]
        used = len(reader.r0)
        # The pattern moved by (ci + k) cells: pixel i reads it at i − ci − k, k = −n … n, i.e. the window of
        # 2n + 1 cells starting at i − ci − n, read backwards; of it only every step-th shift is searched
        # (k ≡ n mod step: window positions w = 2n − (k + n) ≡ 2n mod step).
        face, box = model.face_windows[axis, n, step]
        dr, dc = (cj, ci + n) if axis == 1 else (ci, cj + n)
        miss = reader.read(face, dr, dc)
        for look in range(len(reader.looks)):
            miss |= reader.read(face, dr, dc, look)
        # Predicted on the face (bit 0 of the pattern): a miss where the pixel is not. A face-depth pixel outside
        # the face's box (bit 1) may be goods on the deck or a neighbour: it counts only inside. (In place over
        # the on-face pixels, ~0.1 ms a frame less than choosing per pixel among two arrays.)
        on_face = miss[:reader.n_on]
        np.bitwise_and(np.invert(on_face, out=on_face), reader.read(box, dr, dc, count=reader.n_on), out=on_face)
        m = len(range((2 * n) % step, 2 * n + 1, step))
        costs = _bit_counts(miss, m)[::-1]               # index m ↔ shift k = m·step − n
        best = _best_shift(costs, n / step) * step - n
        if axis == 1 and one_sided_height:
            # The height from the face predicted where a pixel is off it alone (see ONE_SIDED_HEIGHT), where the
            # shifts that keep those misses lowest are bounded on both sides within the search.
            first, last = _min_run(_bit_counts(miss[reader.n_on:], m)[::-1])
            if first > 0 and last < m - 1:
                best = round((first + last) / 2.0 * step) - n
        if axis == 1:
            ci += best
        else:
            cj += best
    return _shifted(pose, cj * CELL_MM, ci * CELL_MM), used


class _Reader:
    """Where one search's pixels read a packed pattern table: at (r0 − dr + lr, c0 − dc + lc), clamped to the
    table, for the crossing point (lr = lc = 0) and each look. The first ``n_on`` pixels are on the face.

    The pixels and their looks are the same in every pass along an axis; only the shift (dr, dc) and the table
    change. So the rows and columns are kept relative to the lowest row and column read, and a pass reads the
    table's row starts and rows from where the shift puts that corner (one addition per pixel) — unless the
    pixels' extent says some index would leave the table, where the clamped indices are computed as they are
    defined.
    """

    def __init__(self, r0: np.ndarray, c0: np.ndarray, looks: tuple[tuple[np.ndarray, np.ndarray], ...],
                 n_on: int) -> None:
        self.r0, self.c0, self.looks, self.n_on = r0, c0, looks, n_on
        zero = np.zeros(1, np.int64)
        #: per offset (None: the crossing point; k: look k) the offsets and (min, max) of rows and columns read
        self._extent = {k: (lr, lc, int((r0 + lr).min()), int((r0 + lr).max()), int((c0 + lc).min()),
                            int((c0 + lc).max()))
                        for k, (lr, lc) in [(None, (zero, zero)), *enumerate(looks)]}
        self._rel = {k: (self.r0 + lr - r_lo, self.c0 + lc - c_lo)
                     for k, (lr, lc, r_lo, _, c_lo, _) in self._extent.items()}

    def read(self, table: RowTable, dr: int, dc: int, look: int | None = None,
             count: int | None = None) -> np.ndarray:
        """The table's entries read at shift (dr, dc) by the crossing points or by a look (the first ``count``
        pixels, or all)."""
        height, width = len(table.start), table.width
        lr, lc, r_lo, r_hi, c_lo, c_hi = self._extent[look]
        if r_lo - dr >= 0 and r_hi - dr < height and c_lo - dc >= 0 and c_hi - dc < width:
            rel_r, rel_c = self._rel[look]
            return np.take(table.flat[c_lo - dc:], np.take(table.start[r_lo - dr:], rel_r[:count]) + rel_c[:count])
        r, c = self.r0[:count] - dr + lr[:count], self.c0[:count] - dc + lc[:count]
        return np.take(table.flat, np.take(table.start, np.minimum(np.maximum(r, 0), height - 1))
                       + np.minimum(np.maximum(c, 0), width - 1))


def _shifted(pose: PalletPose, dx: float, dy: float) -> PalletPose:
    """The pose moved by dx along the face and dy down."""
    c, s = math.cos(math.radians(pose.yaw_deg)), math.sin(math.radians(pose.yaw_deg))
    return PalletPose(pose.x_mm + c * dx, pose.y_mm + dy, pose.z_mm - s * dx, pose.yaw_deg)


def floor_prior(view: LevelView, pose: PalletPose, model: PalletModel, snap_mm: float = FLOOR_SNAP_MM) -> PalletPose:
    """A pallet whose underside is within ``snap_mm`` of the floor stands on it: its height from the
    floor (known mount height), which is exact where the image edges are only good to a fraction of a pixel."""
    if view.floor_y_mm is None or snap_mm <= 0:
        return pose
    on_floor_y = view.floor_y_mm - model.pallet.reference_height_mm
    if abs(pose.y_mm - on_floor_y) > snap_mm:
        return pose
    return PalletPose(pose.x_mm, on_floor_y, pose.z_mm, pose.yaw_deg)
