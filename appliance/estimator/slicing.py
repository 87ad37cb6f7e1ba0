"""Step 2: depth slices of depth d every step s over the working range (thesis §3.3.1).

Each slice keeps the pixels whose level forward distance lies in [z0, z0 + d),
turning the depth map into a binary image in which a pallet face is a solid
shape with the fork pockets as holes. The overlap d − s must exceed the depth
spread of the pallet face at the largest yaw, or some pallets are never whole
in any slice; :func:`fitted_depth_mm` deepens the slices where it would not. Unlike the thesis
(which stopped at the first slice with a hit, §5.1) every slice is evaluated;
slices with too few pixels to hold a pallet face are skipped, which is where
most of the time is saved.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from appliance.pallet_types import PalletType
from appliance.settings import EstimatorSettings

#: histogram bin of the level forward distance used to count pixels per slice (mm)
BIN_MM = 50.0
#: bin numbers are counted as uint16 below this (3.3 km: any depth a sensor gives; beyond, the general path)
MAX_BIN = 65535


def fitted_depth_mm(settings: EstimatorSettings, pallet: PalletType) -> float:
    """The slice depth to use for this pallet type: the configured one, raised (to whole 10 mm) where its overlap
    would not hold the face at the maximum yaw.

    Table A.1's 400 mm with 100 mm steps fits an EPAL's 800 mm face (207 mm spread at 15°), not the 1200 mm
    face of ``epal-long`` (311 mm): a vehicle that switches pallet type at run time, or a config that names
    ``epal-long`` and leaves the slices at their defaults, gets 420 mm. A slice depth written in a config file
    is checked there instead (:mod:`appliance.config` refuses one that is too small).
    """
    spread = pallet.face_width_mm * math.sin(math.radians(settings.max_yaw_deg))
    needed = math.floor((spread + settings.slice_step_mm) / 10.0 + 1.0) * 10.0
    return max(float(settings.slice_depth_mm), needed)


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


def slice_masks(z: np.ndarray, starts: list[float], depth_mm: float) -> np.ndarray:
    """The :func:`slice_mask` of each slice start, as one K×H×W stack (the floor closing reads all at once)."""
    out = np.empty((len(starts), *z.shape), np.uint8)
    for k, z0 in enumerate(starts):
        cv2.inRange(z, float(z0), float(z0 + depth_mm), dst=out[k])
    return out


def despeckle(mask: np.ndarray) -> np.ndarray:
    """The slice mask with its pinholes filled: a pixel outside the slice becomes solid where most of its 3×3
    neighbourhood is solid (the majority filter, applied to holes only).

    Where a slice's near or far edge cuts through a surface facing the camera
    (a wall, a rack's back), the depth noise scatters that surface over both
    sides of the edge: a mask pocked with thousands of one- and two-pixel
    specks, each one a border for the border follower (a tenth of a floor
    scene's slices, three quarters of all borders, up to 4 ms each; filled,
    2422 borders become 768). Solid pixels are never removed: at 2-3 m the
    board between a pocket and the gap above it is a few pixels high, and a
    full majority filter could open it and merge the two.
    """
    return cv2.max(mask, cv2.medianBlur(mask, 3))
