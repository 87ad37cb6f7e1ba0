"""Step 9d: yaw from the pallet's visible side face, combined with the face plane's.

The face-plane fit's yaw is limited by the D415's spatially correlated depth
noise: the ~800 mm face holds only a hundred-odd independent noise cells at
3 m, so its yaw scatters by about half a degree. A pallet seen off-axis or
yawed shows one of its sides, a plane along its depth axis, up to 1200 mm
long. That plane is seen at a grazing angle, nearly along the camera rays, and
the depth noise moves its points *along the rays*, so mostly along the plane
itself: the direction of the side, which is the pallet's depth axis, comes out
far better than its sheer number of points would suggest.

The side's points are those within a band of the side plane x = ±w/2 of the
pallet frame (bottom board, block and board ends, deck board edge), between
the face and the back and within the pallet's height; a robust line x = a + b·z
through them gives the yaw correction atan b. The two yaw estimates are
combined by their variances (residual σ over the square root of the number of
independent noise cells, over the points' spread), and only when they agree.
"""

from __future__ import annotations

import math

import numpy as np

from appliance.estimator import deck_edges
from appliance.estimator.crop import pallet_pixel_box
from appliance.estimator.level import LevelView, identity_cache, level_points, nonzero
from appliance.estimator.pockets import median
from appliance.geometry import PalletPose
from appliance.pallet_types import PalletType

#: points within this of the side plane (mm, in its normal direction) are taken, then ±3 robust σ
BAND_MM = 30.0
MIN_BAND_MM = 6.0
ITERATIONS = 5
#: keep this far from the face and the back, and along the side from the blocks' ends (mm)
END_MARGIN_MM = 40.0
EDGE_MARGIN_MM = 8.0
#: ... and this far inside the side's boards and blocks in height (the height is known to a millimetre by now)
HEIGHT_MARGIN_MM = 3.0
#: at least this many side points spanning this much depth, or the side says nothing
MIN_POINTS = 30
MIN_SPAN_MM = 350.0
#: the side is cast at most about this many pixels
MAX_PIXELS = 6000
#: points per independent depth-noise cell (the D415's correlation length is ~6 px at 848 px width); the side is
#: a narrow strip in the image, so its noise cells are counted coarser
POINTS_PER_CELL = 20.0
SIDE_POINTS_PER_CELL = 20.0
#: the side's and the face's yaw must agree within this many combined σ (and within MAX_DIFF_DEG)
AGREE_SIGMAS = 3.0
MAX_DIFF_DEG = 2.0


@identity_cache(maxsize=16)
def side_rects(pallet: PalletType, side_x: float) -> np.ndarray:
    """(N, 4) rectangles z0, z1, y0, y1 (pallet frame) of the box faces lying in the side plane x = side_x: where
    the side is solid (between the blocks one looks into the pallet, onto the bottom board's top)."""
    out = [(b.lo[2], b.hi[2], b.lo[1], b.hi[1]) for b in pallet.boxes
           if abs((b.hi[0] if side_x > 0 else b.lo[0]) - side_x) < 1e-6]
    return np.array(out, dtype=np.float64).reshape(-1, 4)


def side_points(view: LevelView, pose: PalletPose, pallet: PalletType) -> tuple[np.ndarray, float] | None:
    """Pallet-frame points (N×3) near the visible side plane and its x (±w/2), or None when no side faces the
    camera or it is outside the image."""
    rot, t = pose.rotation(), pose.translation()
    cam_in_pallet = rot.T @ (-t)
    half = pallet.face_width_mm / 2.0
    if abs(cam_in_pallet[0]) <= half + 1.0:
        return None
    side_x = math.copysign(half, cam_in_pallet[0])
    y0, y1 = pallet.y_of_height(pallet.height_mm), pallet.y_of_height(0.0)
    corners = np.array([[side_x, y, z] for y in (y0, y1) for z in (0.0, pallet.length_mm)])
    box = pallet_pixel_box(view, pose, corners)
    if box is None:
        return None
    u0, v0, u1, v1 = box
    if u1 - u0 < 2 or v1 <= v0:
        return None
    stride = max(1, math.ceil(math.sqrt((u1 - u0) * (v1 - v0) / MAX_PIXELS)))
    sub = view.depth[v0:v1:stride, u0:u1:stride]
    vv, uu = nonzero(sub > 0)
    if vv.size < MIN_POINTS:
        return None
    pts = level_points(view, np.stack([uu * stride + u0, vv * stride + v0], axis=-1), sub[vv, uu])
    q = (pts - t) @ rot                                   # Rᵀ(p − t) per row
    keep = ((np.abs(q[:, 0] - side_x) < BAND_MM) & (q[:, 2] > END_MARGIN_MM)
            & (q[:, 2] < pallet.length_mm - END_MARGIN_MM))
    rects = side_rects(pallet, side_x)
    mz, my = EDGE_MARGIN_MM, HEIGHT_MARGIN_MM
    inside = ((q[keep, 2, None] > rects[None, :, 0] + mz) & (q[keep, 2, None] < rects[None, :, 1] - mz)
              & (q[keep, 1, None] > rects[None, :, 2] + my) & (q[keep, 1, None] < rects[None, :, 3] - my)).any(axis=1)
    keep[keep] = inside
    if view.floor_y_mm is not None:
        keep &= pts[:, 1] < view.floor_y_mm - 20.0
    return q[keep], side_x


def side_yaw(view: LevelView, pose: PalletPose, pallet: PalletType) -> tuple[float, float, int] | None:
    """(yaw correction in degrees, its σ in degrees, points) from the visible side, or None."""
    found = side_points(view, pose, pallet)
    if found is None:
        return None
    q, side_x = found
    band = BAND_MM
    b_total = 0.0
    for _ in range(ITERATIONS):
        sel = q[np.abs(q[:, 0] - side_x) < band]
        n = len(sel)
        if n < MIN_POINTS or np.ptp(sel[:, 2]) < MIN_SPAN_MM:
            return None
        z, x = sel[:, 2], sel[:, 0]
        zm = z.mean()
        szz = float(((z - zm) ** 2).sum())
        b = float(((z - zm) * (x - x.mean())).sum()) / szz
        a = float(x.mean()) - b * zm
        res = x - a - b * z
        sigma = 1.4826 * median(np.abs(res - median(res)))
        band = max(MIN_BAND_MM, 3.0 * sigma)
        # Follow the fitted line: the band is around it from now on.
        b_total += b
        q = q.copy()
        q[:, 0] -= (a - side_x) + b * q[:, 2]
    n_eff = max(n / SIDE_POINTS_PER_CELL, 1.0)
    sigma_b = sigma / math.sqrt(n_eff * szz / n)
    return math.degrees(math.atan(b_total)), math.degrees(sigma_b), n


def face_yaw_sigma_deg(n: int, sigma_mm: float, pallet: PalletType) -> float:
    """σ of the face plane's yaw from its residual σ and points (spread: uniform over the face width)."""
    if n <= 0 or not math.isfinite(sigma_mm):
        return math.inf
    spread = pallet.face_width_mm / math.sqrt(12.0)
    return math.degrees(sigma_mm / (math.sqrt(max(n / POINTS_PER_CELL, 1.0)) * spread))


def combine(view: LevelView, pose: PalletPose, pallet: PalletType, face_n: int, face_sigma_mm: float) -> PalletPose:
    """The pose with its yaw the variance-weighted mean of the face's and of the other yaw sensors that see the
    pallet (the visible side face, the top deck's long edges), each only when it agrees with the face; turned
    about the reference point."""
    s_face = face_yaw_sigma_deg(face_n, face_sigma_mm, pallet)
    if not math.isfinite(s_face):
        return pose
    side = side_yaw(view, pose, pallet)
    others = [e for e in (None if side is None else side[:2], deck_edges.deck_yaw(view, pose, pallet))
              if e is not None]
    weight_sum, shift = 1.0 / s_face**2, 0.0
    for d, s in others:
        if s <= 0 or abs(d) > min(MAX_DIFF_DEG, AGREE_SIGMAS * math.hypot(s_face, s)):
            continue
        weight_sum += 1.0 / s**2
        shift += d / s**2
    return PalletPose(pose.x_mm, pose.y_mm, pose.z_mm, pose.yaw_deg + shift / weight_sum)
