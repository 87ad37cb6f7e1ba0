"""Is a box-shaped volume free? Points inside after outlier rejection, and how much of it was seen.

A volume is **occupied** when enough measured points lie inside it in 50 mm cells that each hold more than a
stray pixel's worth (flying pixels at depth jumps and isolated noise fall alone into a cell), not counting the
rim pixels of a nearer surface at a depth jump (where a stereo camera grows the surface outwards) nor the sliver
along the box's sides that a neighbour's load beside it grows into it the same way; **free** when it
holds none of those, at least ``min_seen_fraction`` of it was seen *and* no surface hides any of its front layer
(``FRONT_LAYER_MM``); **unknown** otherwise. "Seen" is a ray cast: the volume is sampled on a grid and each sample
projected into the depth image; it is seen when the measured depth along its pixel's ray reaches it (the ray passed
through it, or ended on a surface there), occluded when a surface lies in front, and unseen when the pixel has no
depth or lies outside the image. So an empty volume behind a load, or one the camera sees only as holes, is never
reported free; nor one with something standing right in front of it, which may reach into the part it hides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.putaway.boxes import YawBox
from appliance.putaway.points import LevelCloud

CELL_MM = 50.0
#: a cell counts when it holds at least this fraction of the pixels a surface filling one cell face would give
#: at its depth, and at least MIN_CELL_POINTS
CELL_FILL = 0.15
MIN_CELL_POINTS = 3
#: the counted cells together hold at least this fraction of a 50 mm face's pixels, and MIN_OBJECT_POINTS
OBJECT_FILL = 0.25
MIN_OBJECT_POINTS = 8
SAMPLE_MM = 75.0
#: a depth step this large between neighbouring working pixels makes the nearer one a rim pixel (rim_pixels)
RIM_JUMP_MM = 100.0
#: a sample is seen when the measured depth reaches to within this of it
SEEN_TOLERANCE_MM = 30.0
#: the volume's front layer (along its depth, from its near face): two sample layers. A surface hiding any of it
#: stands in front of the volume and may reach into it, so the volume is not free, however much of the rest was
#: seen (bay-debris 2718 frame 56: a person standing in front of the bay, 70 mm of them inside the volume's front,
#: hid 13 % of the layer and left 81 % of the volume seen, "free"; of 95 empty volumes seen 80 % or more in 18
#: bay recordings, none had a front sample occluded)
FRONT_LAYER_MM = 150.0
#: a near face beside the volume reaches this far into it (px at the stream's resolution, at the face's depth):
#: empty volumes beside a neighbour's load held points up to 27 mm inside their sides at 2-3 m under d415-real
#: (the D4xx's ~2 px fattening, more at a face's corners, and its invalid bands' jitter); issue 20's smallest
#: object (50 mm) keeps its inner 20 mm at 3 m
SIDE_GROWTH_PX = 6.0
#: the pixels looked at around the box's projection (check_volume): its rim test's neighbour and rounding
WINDOW_MARGIN_PX = 2

STATES = ("free", "occupied", "unknown")


@dataclass(frozen=True)
class VolumeResult:
    state: str
    points: int                  # measured points inside, in counted cells
    cells: int                   # counted cells
    seen_fraction: float
    occluded_fraction: float
    invalid_fraction: float      # no depth, or outside the image
    #: of the front layer's samples (FRONT_LAYER_MM), those a surface in front of them hides
    front_occluded_fraction: float = 0.0

    def to_dict(self) -> dict[str, object]:
        return {"state": self.state, "points": self.points, "cells": self.cells,
                "seen_fraction": round(self.seen_fraction, 4), "occluded_fraction": round(self.occluded_fraction, 4),
                "invalid_fraction": round(self.invalid_fraction, 4),
                "front_occluded_fraction": round(self.front_occluded_fraction, 4)}


def _sample_axes(box: YawBox) -> list[np.ndarray]:
    """The box's sample coordinates along each of its local axes, SAMPLE_MM apart (cell centres)."""
    axes = []
    for lo, hi in zip(box.lo, box.hi, strict=True):
        n = max(1, round((hi - lo) / SAMPLE_MM))
        axes.append(lo + (np.arange(n) + 0.5) * (hi - lo) / n)
    return axes


def _grid(box: YawBox) -> np.ndarray:
    """Level-frame sample points filling the box (:func:`_sample_axes`, x slowest, local z fastest)."""
    g = np.stack(np.meshgrid(*_sample_axes(box), indexing="ij"), axis=-1).reshape(-1, 3)
    return g @ box.rotation().T + np.asarray(box.origin)


def seen(cloud: LevelCloud, box: YawBox) -> tuple[float, float, float, float]:
    """(seen, occluded, invalid) fractions of the box's samples (module docstring), and the occluded fraction of
    its front layer's (``FRONT_LAYER_MM``)."""
    pts = _grid(box)
    u, v, zc = cloud.project(pts)
    h, w = cloud.depth.shape
    ui, vi = np.round(u).astype(np.int64), np.round(v).astype(np.int64)
    inside = (zc > 1.0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    d = np.zeros(len(pts), dtype=np.float64)
    d[inside] = cloud.depth[vi[inside], ui[inside]]
    valid = inside & (d > 0)
    is_seen = valid & (d >= zc - SEEN_TOLERANCE_MM)
    occluded = valid & ~is_seen
    n = float(len(pts))
    front = _front_layer(box)
    return (float(is_seen.sum()) / n, float(occluded.sum()) / n, float((~valid).sum()) / n,
            float(occluded[front].sum()) / float(front.sum()))


def _front_layer(box: YawBox) -> np.ndarray:
    """Which of the box's samples (:func:`_grid`, in its order) lie in its front layer: their local depth within
    ``FRONT_LAYER_MM`` of its near face, local z ``lo`` (the drop box's front, ahead of the beam; a PLC box's end
    towards the vehicle), at least the first layer of samples however thin the box."""
    x, y, z = _sample_axes(box)
    layer = (z - box.lo[2] < FRONT_LAYER_MM) | (np.arange(z.size) == 0)
    return np.broadcast_to(layer, (x.size, y.size, z.size)).reshape(-1)


def rim_pixels(depth: np.ndarray) -> np.ndarray:
    """Working pixels with a valid neighbour (4-connected) more than RIM_JUMP_MM farther: the rim of a nearer
    surface, where a stereo camera's matching window grows the surface into what lies behind it (a D4xx ~2 px;
    drivers/simulator/d4xx.py) and flying pixels sit. Their points are not counted into a volume: an object of
    issue 20's smallest size (50 mm) keeps pixels inside its rim at 3 m."""
    d = depth
    far = np.zeros(d.shape, dtype=bool)
    jump = np.float32(RIM_JUMP_MM)
    for a, b in ((np.s_[:, :-1], np.s_[:, 1:]), (np.s_[:, 1:], np.s_[:, :-1]),
                 (np.s_[:-1, :], np.s_[1:, :]), (np.s_[1:, :], np.s_[:-1, :])):
        far[a] |= (d[b] > 0) & (d[b] - d[a] > jump)
    return far & (d > 0)


def _window(cloud: LevelCloud, corners_level: np.ndarray) -> tuple[slice, slice]:
    """The working-image rows and columns the box with these level-frame corners can project onto, with
    WINDOW_MARGIN_PX more on every side (the rim test looks one pixel beyond; rounding); the whole image where a
    corner is not in front of the camera."""
    h, w = cloud.depth.shape
    u, v, zc = cloud.project(corners_level)
    if not np.all(zc > 1.0):
        return slice(0, h), slice(0, w)
    m = WINDOW_MARGIN_PX
    c0, c1 = int(np.clip(np.floor(u.min()) - m, 0, w)), int(np.clip(np.ceil(u.max()) + m + 1, 0, w))
    r0, r1 = int(np.clip(np.floor(v.min()) - m, 0, h)), int(np.clip(np.ceil(v.max()) + m + 1, 0, h))
    return slice(r0, r1), slice(c0, c1)


def _cell_counts(flat: np.ndarray, depth: np.ndarray, n_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Per occupied cell (ascending cell index ``flat``, of ``n_cells``): its number of points and its nearest
    point's depth. A count per cell of the box's grid where the grid is no larger than a few times the points (the
    drop box's is ~10 000 cells), a sort of the points otherwise (a PLC box may be large)."""
    if n_cells <= max(4 * flat.size, 65536):
        counts = np.bincount(flat, minlength=n_cells)
        nearest = np.full(n_cells, np.inf)
        np.minimum.at(nearest, flat, depth)
        have = np.flatnonzero(counts)
        return counts[have], nearest[have]
    uniq, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    nearest = np.full(uniq.size, np.inf)
    np.minimum.at(nearest, inv, depth)
    return counts, nearest


def check_volume(cloud: LevelCloud, box: YawBox, min_seen_fraction: float) -> VolumeResult:
    """The state of ``box`` in this frame (module docstring)."""
    # only the pixels the box projects onto can hold its points: the bounding rectangle of its projected
    # corners (all in front of the camera; else the whole image), a pixel wider for the rim test's neighbours
    c = box.corners()
    win = _window(cloud, c)
    d = cloud.depth[win]
    ok = cloud.valid[win] & ~rim_pixels(d)
    px, py, pz = cloud.x[win][ok], cloud.y[win][ok], cloud.z[win][ok]
    # a cheap bounding test first: the box's level-frame corners' extent
    lo, hi = c.min(axis=0), c.max(axis=0)
    near = (px >= lo[0]) & (px <= hi[0]) & (py >= lo[1]) & (py <= hi[1]) & (pz >= lo[2]) & (pz <= hi[2])
    pts = np.stack([px[near], py[near], pz[near]], axis=1).astype(np.float64)
    depth = d[ok][near].astype(np.float64)
    cells = points = 0
    if len(pts):
        q = box.to_local(pts)
        # per axis on the (N, 3) points' columns (reductions along a row of three are slow in numpy)
        q0, q1, q2 = q[:, 0], q[:, 1], q[:, 2]
        (lo0, lo1, lo2), (hi0, hi1, hi2) = box.lo, box.hi
        inb = (q0 >= lo0) & (q0 <= hi0) & (q1 >= lo1) & (q1 <= hi1) & (q2 >= lo2) & (q2 <= hi2)
        # not the sliver along the box's sides (local x) that a neighbour's load beside the volume grows into it:
        # a stereo camera's fattening widens a near face sideways in the image (drivers/simulator/d4xx.py)
        grown = SIDE_GROWTH_PX * depth / cloud.intrinsics.fx
        inb &= np.minimum(q0 - lo0, hi0 - q0) > grown
        if inb.any():
            depth = depth[inb]
            i0, i1, i2 = (np.floor((qa[inb] - la) / CELL_MM).astype(np.int64)
                          for qa, la in ((q0, lo0), (q1, lo1), (q2, lo2)))
            n1, n2 = int(i1.max()) + 1, int(i2.max()) + 1
            flat = (i0 * n1 + i1) * n2 + i2
            counts, near_depth = _cell_counts(flat, depth, (int(i0.max()) + 1) * n1 * n2)
            # pixels a filled 50 mm cell face gives at the cell's depth (its nearest point's)
            pixel_mm = near_depth * cloud.step / cloud.intrinsics.fx
            need = np.maximum(MIN_CELL_POINTS, CELL_FILL * (CELL_MM / pixel_mm) ** 2)
            keep = counts >= need
            cells, points = int(keep.sum()), int(counts[keep].sum())
            if cells:
                # and together at least a quarter of what a 50 mm object's face gives at their depth: a few
                # stray pixels in one cell are noise, an object of issue 20's smallest size is more
                patch = (CELL_MM / float(pixel_mm[keep].min())) ** 2
                if points < max(MIN_OBJECT_POINTS, OBJECT_FILL * patch):
                    cells = points = 0
    seen_f, occ_f, inv_f, front_occ_f = seen(cloud, box)
    if cells > 0:
        state = "occupied"
    elif seen_f >= min_seen_fraction and front_occ_f == 0.0:
        state = "free"
    else:
        state = "unknown"
    return VolumeResult(state, points, cells, seen_f, occ_f, inv_f, front_occ_f)
