"""Step 5: pallet face detection and floor closing (thesis §3.3.4).

A border follower only finds a pocket whose four sides are in the slice. Two
cases leave the pockets as U shapes open at the bottom:

- on a rack with overhang, the beam is not in the slice (the thesis case);
- on the floor here, because the floor is blanked in the level frame (the
  floor seen *through* a pocket lies just behind the face and would otherwise
  fill the lower part of the pocket in the slices that hold the face).

Two closings, tried in turn: :func:`close_floor_contacts` joins the bottoms of
the legs standing on the floor (blocks) across gaps up to a pocket wide, which
follows a yawed face's slanted bottom; :func:`close_face_bottom` is the
thesis' method — find the solid rectangle closest to the pallet face's size
and draw a 5-px line between its two bottom corners.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from appliance.estimator.level import LevelView, level_points, nonzero
from appliance.estimator.pockets import corner_depths
from appliance.estimator.rectangles import Rect
from appliance.pallet_types import PalletType

#: a leg's bottom on the face lies within this many rows of its lowest edge pixel
FACE_BOTTOM_TOL_PX = 1
#: edge segments narrower than this (columns) are specks, not legs
MIN_LEG_PX = 3
#: a face rectangle must match the face width and height within this fraction
FACE_TOLERANCE = 0.25


def close_floor_contacts(mask: np.ndarray, contact: np.ndarray, max_gap_px: int, drop_px: int,
                         contact_px: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Mask with the bottoms of neighbouring legs standing on the floor joined by a strip.

    The legs' bottom edges are the lowest solid pixels of the slice near the
    floor; each edge segment is joined to the next one to its right when the
    gap is at most ``max_gap_px``, by a strip reaching ``drop_px`` below the
    edges, where the blanked floor margin cut the legs short. ``contact_px``
    (rows, columns of the contact pixels in row order, as ``np.nonzero(contact)``)
    saves the full-image operations.
    """
    # Only the rows where legs touch the floor matter: a slice's floor line is a narrow band of the image.
    if contact_px is None:
        legs = cv2.bitwise_and(mask, contact)
        _, r0, _, rh = cv2.boundingRect(legs)
        if rh == 0:
            return mask
        band = legs[r0:r0 + rh]
    else:
        wid = mask.shape[1]
        flat = contact_px[0] * wid + contact_px[1]
        flat = flat[np.take(mask, flat) > 0]
        if not len(flat):
            return mask
        r0 = int(flat[0]) // wid
        rh = int(flat[-1]) // wid - r0 + 1
        band = np.zeros((rh, wid), np.uint8)
        np.put(band, flat - r0 * wid, 255)
    below = np.zeros_like(band)
    below[:-1] = band[1:]
    edge = cv2.bitwise_and(band, cv2.bitwise_not(below))
    # Labels only (the statistics cost several times the labelling on such a strip); each segment's extent and
    # its lowest row at its two ends from its pixels.
    n, labels = cv2.connectedComponents(edge, connectivity=8)
    if n <= 2:
        return mask
    rr, cc = nonzero(edge)
    ll = labels[rr, cc]
    left = np.full(n, mask.shape[1], np.int64)
    right = np.full(n, -1, np.int64)
    np.minimum.at(left, ll, cc)
    np.maximum.at(right, ll, cc)
    order = 1 + np.argsort(left[1:].astype(np.int32))       # as the int32 statistics were sorted
    # A segment of a column or two is no leg: the mixed pixels at a block's edge leave such specks a few rows
    # above the floor line, and a strip joined to one cut the pocket short by as many rows.
    order = order[right[order] - left[order] + 1 >= MIN_LEG_PX]
    if len(order) < 2:
        return mask
    gap = left[order[1:]] - right[order[:-1]]
    joined = np.flatnonzero((gap > 1) & (gap <= max_gap_px))
    if not len(joined):
        return mask
    # Each leg's bottom on the face: the columns of its segment within ``FACE_BOTTOM_TOL_PX`` of its lowest row.
    # At yaw the segment runs on along the bottom of a block's side wall seen in the pocket, which meets the
    # floor further back and so rises in the image: joined at the segment's end, the strip cut that rise
    # (a third of a pocket's height at 1.5 m) off the pocket.
    low = np.zeros(n, np.int64)
    np.maximum.at(low, ll, rr)
    near = rr >= low[ll] - FACE_BOTTOM_TOL_PX
    lln, ccn, rrn = ll[near], cc[near], rr[near]
    face_r = np.full(n, -1, np.int64)
    face_l = np.full(n, mask.shape[1], np.int64)
    np.maximum.at(face_r, lln, ccn)
    np.minimum.at(face_l, lln, ccn)
    bottom_r = np.zeros(n, np.int64)
    bottom_l = np.zeros(n, np.int64)
    at = ccn == face_r[lln]
    np.maximum.at(bottom_r, lln[at], rrn[at])
    at = ccn == face_l[lln]
    np.maximum.at(bottom_l, lln[at], rrn[at])
    out = mask.copy()
    for k in joined:
        a, b = order[k], order[k + 1]
        ax, bx = int(face_r[a]), int(face_l[b])
        ya, yb = r0 + int(bottom_r[a]), r0 + int(bottom_l[b])
        quad = np.array([[ax, ya], [bx, yb], [bx, yb + drop_px + 1], [ax, ya + drop_px + 1]], dtype=np.int32)
        cv2.fillConvexPoly(out, quad, 255)
    return out


def find_face(solids: list[Rect], mask: np.ndarray, view: LevelView, pallet: PalletType) -> Rect | None:
    """The solid rectangle closest in 3-D to the pallet face (width × height), if any is close enough."""
    best, best_err = None, FACE_TOLERANCE * 2.0
    for rect in solids:
        d = corner_depths(rect, mask, view.depth_work)
        if np.isnan(d).any():
            continue
        c = level_points(view, view.to_full(rect.corners), d)
        width = (math.hypot(*(c[1] - c[0])[[0, 2]]) + math.hypot(*(c[2] - c[3])[[0, 2]])) / 2.0
        height = ((c[3, 1] - c[0, 1]) + (c[2, 1] - c[1, 1])) / 2.0
        ew = abs(width / pallet.face_width_mm - 1.0)
        eh = abs(height / pallet.height_mm - 1.0)
        if ew <= FACE_TOLERANCE and eh <= FACE_TOLERANCE and ew + eh < best_err:
            best, best_err = rect, ew + eh
    return best


def close_face_bottom(mask: np.ndarray, face: Rect, thickness_px: int) -> np.ndarray:
    """Mask with a line of the given thickness just below the face's bottom edge (BL → BR)."""
    out = mask.copy()
    t = max(1, int(thickness_px))
    bl, br = face.corners[3], face.corners[2]
    off = np.array([0.0, (t - 1) / 2.0])
    p0 = tuple(int(v) for v in np.round(bl + off))
    p1 = tuple(int(v) for v in np.round(br + off))
    cv2.line(out, p0, p1, 255, thickness=t)
    return out
