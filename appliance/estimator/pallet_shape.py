"""Step 10: which of two types that fit one face alike — the one whose length the camera sees.

Two pallet types can share a face: an EPAL's 1200 mm side and an EUR 3's (the same blocks, pockets and boards),
nearly an EPAL's 800 mm side and an EUR 6's long side. Their front templates then fit alike
(:func:`~appliance.estimator.types.close_fit`: ``type_unclear``), the type reported is a coin's throw between
them, and a type restricted by the PLC may be picked on the wrong pallet. Behind the face they differ in length
(800 against 1000 mm, 1200 against 600), which the camera sees along a side (the pallet turned) or over the
deck (from above, no load on it). The target's own boxes, stretched along its depth to each type's length
(:func:`stretched`: only the length is in question, not the few millimetres two types' boards differ by, which
rays grazing the deck magnify beyond what the camera resolves), predict the depth every ray meets (the boxes,
else the floor); the working pixels where the two predictions differ by more than the depth band, and the
measured depth agrees with one of them only, vote for it. A load, a neighbour or anything else in front of the
rays agrees with neither and does not vote.
"""

from __future__ import annotations

import math

import numpy as np

from appliance.estimator import front_view, walls
from appliance.estimator.level import LevelView
from appliance.geometry import PalletPose
from appliance.pallet_types import Box, PalletType

#: a type is the pallet's when at least MIN_VOTES working pixels vote for it and RATIO times more than for the
#: other (a side seen at 5° over 200 mm of length at 2.5 m is ~25 working pixels wide)
MIN_VOTES = 30
RATIO = 3.0
#: only types whose lengths differ by this much are told apart: EUR 3 and CP1 (the same 1000 × 1200 footprint,
#: 6 mm apart in height) voted 31:4 and 45:8 for the wrong one at 2 m under d415-real (a few mm of height are
#: magnified along rays grazing the deck or the floor), millimetres the camera does not resolve; the length
#: behind the face it does
MIN_LENGTH_DIFF_MM = 100.0
#: working pixels looked at around the projected part where the shapes differ, and how far along the depth
#: before the shorter one's end and beyond the longer one's that part reaches (mm)
MARGIN_PX = 3
LENGTH_MARGIN_MM = 50.0


def _rays(view: LevelView, rows: slice, cols: slice) -> np.ndarray:
    """Level-frame rays (camera depth 1) of the working pixels ``rows`` × ``cols``, (N, 3) row-major."""
    v, u = np.mgrid[rows, cols]
    return front_view.work_rays(view, u.ravel().astype(np.float64), v.ravel().astype(np.float64))


def stretched(pallet: PalletType, length_mm: float) -> tuple[Box, ...]:
    """``pallet``'s boxes with their depth (pallet-frame z, 0 at the face) scaled to ``length_mm``: blocks and
    boards along the sides stand at the same fractions of the length (thirds on the block pallets here)."""
    k = length_mm / pallet.length_mm
    return tuple(Box((b.lo[0], b.lo[1], b.lo[2] * k), (b.hi[0], b.hi[1], b.hi[2] * k), b.part) for b in pallet.boxes)


def predicted_depth(rays: np.ndarray, pose: PalletPose, boxes: tuple[Box, ...], floor_y_mm: float | None,
                    ) -> np.ndarray:
    """The camera depth at which each level-frame ray (camera depth 1, from the camera at the origin) first meets
    one of ``boxes`` (pallet frame) at ``pose``, else the floor (level y ``floor_y_mm``, None: no floor), else inf."""
    rot = pose.rotation()
    origin = -rot.T @ pose.translation()                    # the camera in the pallet frame
    t_in, t_out = walls.slabs(origin, rays @ rot, np.array([b.lo for b in boxes]), np.array([b.hi for b in boxes]))
    best = np.where((t_in <= t_out) & (t_out > 0.0), np.maximum(t_in, 0.0), np.inf).min(axis=0).astype(np.float64)
    if floor_y_mm is not None:
        with np.errstate(divide="ignore"):
            t = floor_y_mm / rays[:, 1]
        floor = (t > 0.0) & (t < best)
        best[floor] = t[floor]
    return best


def _window(view: LevelView, pose: PalletPose, lo: np.ndarray, hi: np.ndarray) -> tuple[slice, slice] | None:
    """The working-image rows and columns the pallet-frame box ``lo``–``hi`` at ``pose`` projects onto
    (MARGIN_PX more), None where a corner is behind the camera or nothing is in the image."""
    rot, t = pose.rotation(), pose.translation()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cam = (corners @ rot.T + t) @ view.level_from_camera            # pallet → level → camera (row vectors)
    if np.any(cam[:, 2] <= 1.0):
        return None
    intr, step = view.intrinsics, view.step
    u = (intr.fx * cam[:, 0] / cam[:, 2] + intr.cx) / step
    v = (intr.fy * cam[:, 1] / cam[:, 2] + intr.cy) / step
    h, w = view.depth_work.shape
    c0, c1 = max(math.floor(u.min()) - MARGIN_PX, 0), min(math.ceil(u.max()) + MARGIN_PX + 1, w)
    r0, r1 = max(math.floor(v.min()) - MARGIN_PX, 0), min(math.ceil(v.max()) + MARGIN_PX + 1, h)
    if c0 >= c1 or r0 >= r1:
        return None
    return slice(r0, r1), slice(c0, c1)


def votes(view: LevelView, pose: PalletPose, pallet: PalletType, lengths_mm: tuple[float, float]) -> tuple[int, int]:
    """Working pixels whose measured depth agrees with ``pallet`` at ``pose`` stretched to the first length and
    not to the second, and the reverse (module docstring); (0, 0) where they do not project into the image.

    Only rays through the part of the pallet between the two lengths (LENGTH_MARGIN_MM more either way, the
    whole width and height) can differ: the window is that part's projection (the whole pallet's cost 20-100 ms
    a frame at 848 px)."""
    a, b = (stretched(pallet, length) for length in lengths_mm)
    lo = np.min([bx.lo for bx in (*a, *b)], axis=0)
    hi = np.max([bx.hi for bx in (*a, *b)], axis=0)
    lo[2], hi[2] = min(lengths_mm) - LENGTH_MARGIN_MM, max(lengths_mm) + LENGTH_MARGIN_MM
    win = _window(view, pose, lo, hi)
    if win is None:
        return 0, 0
    rays = _rays(view, *win)
    za = predicted_depth(rays, pose, a, view.floor_y_mm)
    zb = predicted_depth(rays, pose, b, view.floor_y_mm)
    d = view.depth_work[win].astype(np.float64).ravel()
    near = np.minimum(za, zb)
    band = front_view.band_mm(np.where(np.isfinite(near), near, 0.0))     # the front view's "on the plane" band
    with np.errstate(invalid="ignore"):
        differ = ~(np.abs(za - zb) <= band)                 # inf against finite (or inf - inf: nan) differs ...
        differ &= np.isfinite(near)                         # ... where one of them meets something
        measured = d > 0

        def agrees(z: np.ndarray, other: np.ndarray) -> np.ndarray:
            # on the predicted surface, or the ray passed where this shape predicts nothing nearer than the other
            return np.where(np.isfinite(z), np.abs(d - z) <= band, d > other + band)

        sa, sb = agrees(za, zb), agrees(zb, za)
    vote = differ & measured
    return int(np.count_nonzero(vote & sa & ~sb)), int(np.count_nonzero(vote & sb & ~sa))


def decide(view: LevelView, pose: PalletPose, pallet: PalletType, lengths_mm: tuple[float, float]) -> int | None:
    """0 where the camera sees ``pallet`` at ``pose`` as long as the first length, 1 as the second, None where it
    cannot tell (lengths within MIN_LENGTH_DIFF_MM, too few votes, or both seen alike)."""
    if abs(lengths_mm[0] - lengths_mm[1]) < MIN_LENGTH_DIFF_MM:
        return None
    na, nb = votes(view, pose, pallet, lengths_mm)
    if max(na, nb) < MIN_VOTES:
        return None
    if na >= RATIO * nb:
        return 0
    if nb >= RATIO * na:
        return 1
    return None
