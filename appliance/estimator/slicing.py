"""Step 2: depth slices of depth d every step s over the working range (thesis §3.3.1).

Each slice keeps the pixels whose level forward distance lies in [z0, z0 + d),
turning the depth map into a binary image in which a pallet face is a solid
shape with the fork pockets as holes. The overlap d − s must exceed the depth
spread of the pallet face at the largest yaw (:func:`min_overlap_mm`), or some
pallets are never whole in any slice; :func:`fitted_depth_mm` deepens the
slices where it would not. Unlike the thesis
(which stopped at the first slice with a hit, §5.1) every slice is evaluated;
slices with too few pixels to hold a pallet face are skipped, which is where
most of the time is saved.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from appliance.pallet_types import PalletType
from appliance.settings import EstimatorSettings

#: histogram bin of the level forward distance used to count pixels per slice (mm)
BIN_MM = 50.0
#: bin numbers are counted as uint16 below this (3.3 km: any depth a sensor gives; beyond, the general path)
MAX_BIN = 65535
#: side of the square blocks whose bin ranges bound each slice's pixels (:func:`slice_boxes`): cheap to find, and
#: the boxes little larger than exact ones (docs/tuning.md)
BOX_BLOCK_PX = 8

#: an image box: x0, y0, x1, y1 (pixels; the ends exclusive)
Box = tuple[int, int, int, int]


def min_overlap_mm(face_width_mm: float, yaw_deg: float) -> float:
    """The depth a pallet face of this width spans at this yaw: w·sin θ (mm).

    Consecutive slices must overlap (depth - step) by at least this much, or a face at that yaw is whole in no
    slice. The one statement of the rule: :func:`fitted_depth_mm` deepens the slices to it, and
    :mod:`appliance.config` refuses a slice depth written in a config file that falls short of it.
    """
    return face_width_mm * math.sin(math.radians(yaw_deg))


def fitted_depth_mm(settings: EstimatorSettings, *pallets: PalletType) -> float:
    """The slice depth to use for these pallet types: the configured one, raised (to whole 10 mm) where its
    overlap would not hold the widest of their faces at the yaw the search is sized for (``searched_yaw_deg``:
    a face turned further, up to ``max_yaw_deg``, is left to the front view's turned planes; several types
    configured: one set of slices serves them all, so it is sized for the largest face).

    Table A.1's 400 mm with 100 mm steps fits an EPAL's 800 mm face (207 mm spread at 15°), not the 1200 mm
    face of ``epal-long`` (311 mm): a vehicle that switches pallet type at run time, or a config that names
    ``epal-long`` and leaves the slices at their defaults, gets 420 mm. A slice depth written in a config file
    is checked there instead (:mod:`appliance.config` refuses one that is too small).
    """
    spread = min_overlap_mm(widest_face_mm(pallets), settings.searched_yaw_deg)
    needed = math.floor((spread + settings.slice_step_mm) / 10.0 + 1.0) * 10.0
    return max(float(settings.slice_depth_mm), needed)


def widest_face_mm(pallets: Sequence[PalletType]) -> float:
    """The widest face of the pallet types one set of slices must hold (mm; ValueError for none)."""
    if not pallets:
        raise ValueError("no pallet type")
    return max(p.face_width_mm for p in pallets)


def slice_starts(settings: EstimatorSettings) -> list[float]:
    """Near edges z0 of all slices covering [min_range, max_range]."""
    starts = []
    z0 = settings.min_range_mm - settings.slice_depth_mm / 2.0
    while z0 < settings.max_range_mm:
        starts.append(max(z0, 1.0))
        z0 += settings.slice_step_mm
    return starts


def occupied_slices(z: np.ndarray, starts: list[float], depth_mm: float, min_pixels_at_1m: float) -> list[float]:
    """The slices holding at least as many pixels as a pallet face at that range would.

    The pixel count of a face falls with the square of its distance, so the
    threshold is scaled from its value at 1 m.
    """
    n_valid = cv2.countNonZero(z)
    lowest, highest, _, _ = cv2.minMaxLoc(z)
    if n_valid and lowest >= 0.0 and highest < MAX_BIN * BIN_MM:
        # All pixels in one pass (no gather of the valid ones); the zeros (no data, floor) fell into bin 0.
        bins = _bin_counts((z / BIN_MM).astype(np.uint16))
        bins[0] -= z.size - n_valid
    else:
        valid = z[z > 0]
        if valid.size == 0:
            return []
        bins = np.bincount((valid / BIN_MM).astype(np.int64))
    # (Python ints: the ~40 starts' tests on numpy scalars cost ~0.1 ms)
    cum = [0, *np.cumsum(bins).tolist()]
    n_bins = len(bins)
    out = []
    for z0 in starts:
        lo = min(int(z0 / BIN_MM), n_bins)
        hi = min(int((z0 + depth_mm) / BIN_MM), n_bins)
        far_m = max((z0 + depth_mm) / 1000.0, 0.3)
        if cum[hi] - cum[lo] >= min_pixels_at_1m / (far_m * far_m):
            out.append(z0)
    return out


def _bin_counts(bins: np.ndarray) -> np.ndarray:
    """``np.bincount`` of a uint16 image of bin numbers, by OpenCV's histogram (integer bins of width 1 from 0, so
    each value counts in its own bin): ~0.15 ms a frame instead of ~0.35 (with the int64 conversion it needs)."""
    size = int(cv2.minMaxLoc(bins)[1]) + 1
    return cv2.calcHist([bins], [0], None, [size], [0, size]).ravel().astype(np.int64)


def slice_mask(z: np.ndarray, z0: float, depth_mm: float) -> np.ndarray:
    """Binary (0/255) image of the working pixels with level distance in [z0, z0 + d]."""
    return cv2.inRange(z, float(z0), float(z0 + depth_mm))


def slice_boxes(z: np.ndarray, starts: list[float], depth_mm: float) -> list[Box]:
    """A box (x0, y0, x1, y1; ends exclusive) around each slice's pixels: they may hold more, never less.

    A slice's pixels cover a fifth of a floor frame (half of a rack's), yet its mask, despeckling and borders
    were made over the whole image: made within the boxes, a floor frame's slice stage takes 2.16 ms instead of
    2.61, a rack frame's 4.05 instead of 4.19 (20 frames each, in-process A/B). The boxes come from the
    ``BOX_BLOCK_PX`` square blocks' lowest and highest 50 mm bins of the level distance (rounded, so up to one
    bin above the truncated ``z0 / BIN_MM``): a block may hold slice pixels where its bin range meets the
    slice's, ~0.2 ms a frame for all slices (boxes 0.19 of the image on floor frames, exact ones 0.15; an exact
    row × column × bin histogram costs 1 ms). Slices whose bins do not fit in the uint8 range get the whole
    image.
    """
    height, width = z.shape
    bins = cv2.multiply(z, 1.0 / BIN_MM, dtype=cv2.CV_8U)   # rounded, 255 from 12.75 m on
    low = bins - np.uint8(1)                                # no data (bin 0) wraps to 255: no block's lowest bin
    n_rows = -(-height // BOX_BLOCK_PX)
    if height % BOX_BLOCK_PX:
        pad = n_rows * BOX_BLOCK_PX - height
        low = np.concatenate([low, np.full((pad, width), 255, np.uint8)])
        bins = np.concatenate([bins, np.zeros((pad, width), np.uint8)])
    # Rows by numpy (a reduction over the middle axis is fast), columns by a 1×block erosion / dilation
    # anchored at the block's first column, sampled once a block (numpy's reduction over the last axis: 0.7 ms).
    row_kernel = np.ones((1, BOX_BLOCK_PX), np.uint8)
    lowest = cv2.erode(low.reshape(n_rows, BOX_BLOCK_PX, width).min(axis=1), row_kernel,
                       anchor=(0, 0))[:, ::BOX_BLOCK_PX]
    highest = cv2.dilate(bins.reshape(n_rows, BOX_BLOCK_PX, width).max(axis=1), row_kernel,
                         anchor=(0, 0))[:, ::BOX_BLOCK_PX]
    z0s = np.asarray(starts, dtype=np.float64)
    first = (z0s / BIN_MM).astype(np.int64)
    last = ((z0s + depth_mm) / BIN_MM).astype(np.int64) + 1
    whole = ((first < 1) | (last >= 255)).tolist()
    hit = ((lowest[None] <= np.clip(last - 1, 0, 255).astype(np.uint8)[:, None, None])
           & (highest[None] >= np.clip(first, 0, 255).astype(np.uint8)[:, None, None]))
    rows, cols = hit.any(axis=2), hit.any(axis=1)
    has = rows.any(axis=1).tolist()
    r0, r1 = rows.argmax(axis=1).tolist(), (rows.shape[1] - rows[:, ::-1].argmax(axis=1)).tolist()
    c0, c1 = cols.argmax(axis=1).tolist(), (cols.shape[1] - cols[:, ::-1].argmax(axis=1)).tolist()
    out = []
    for k in range(len(starts)):
        if whole[k]:
            out.append((0, 0, width, height))
        elif not has[k]:
            out.append((0, 0, 0, 0))
        else:
            out.append((c0[k] * BOX_BLOCK_PX, r0[k] * BOX_BLOCK_PX, min(c1[k] * BOX_BLOCK_PX, width),
                        min(r1[k] * BOX_BLOCK_PX, height)))
    return out


def slice_masks(z: np.ndarray, starts: list[float], depth_mm: float, boxes: list[Box]) -> np.ndarray:
    """The :func:`slice_mask` of each slice start, as one K×H×W stack (the floor closing reads all at once),
    each made only within its :func:`slice_boxes` box (zero outside, as it would be)."""
    out = np.zeros((len(starts), *z.shape), np.uint8)
    for k, (z0, (x0, y0, x1, y1)) in enumerate(zip(starts, boxes, strict=True)):
        if x1 > x0 and y1 > y0:
            cv2.inRange(z[y0:y1, x0:x1], float(z0), float(z0 + depth_mm), dst=out[k, y0:y1, x0:x1])
    return out


def grown_box(box: Box, shape: tuple[int, ...]) -> Box:
    """``box`` with a 1 px margin, within the image: the margin that makes :func:`despeckle_in_box` and
    :func:`~appliance.estimator.rectangles.contours` in the box what they are over the whole image.

    ``cv2.medianBlur`` replicates the image border; the margin's pixels are zero, and a pixel outside the box
    sees at most 3 box pixels of its 3×3 neighbourhood (its median stays 0), so within the grown box the
    crop's border handling meets only the zeros the whole image has there.
    """
    x0, y0, x1, y1 = box
    return max(x0 - 1, 0), max(y0 - 1, 0), min(x1 + 1, shape[1]), min(y1 + 1, shape[0])


def despeckle_in_box(mask: np.ndarray, box: Box) -> None:
    """:func:`despeckle` of a mask that is zero outside ``box`` (a :func:`grown_box`), in place and within it."""
    x0, y0, x1, y1 = box
    if x1 > x0 and y1 > y0:
        crop = mask[y0:y1, x0:x1]
        despeckle(crop, out=crop)


def despeckle(mask: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The slice mask with its pinholes filled: a pixel outside the slice becomes solid where most of its 3×3
    neighbourhood is solid (the majority filter, applied to holes only).

    Where a slice's near or far edge cuts through a surface facing the camera
    (a wall, a rack's back), the depth noise scatters that surface over both
    sides of the edge: a mask pocked with thousands of one- and two-pixel
    specks, each one a border for the border follower (a tenth of a floor
    scene's slices, three quarters of all borders, up to 4 ms each; filled,
    2422 borders become 768). Solid pixels are never removed: at 2-3 m the
    board between a pocket and the gap above it is a few pixels high, and a
    full majority filter could open it and merge the two. ``out``: where to write it (may be ``mask``).
    """
    return cv2.max(mask, cv2.medianBlur(mask, 3), dst=out)
