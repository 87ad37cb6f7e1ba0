"""The front beam of a rack bay and the uprights beside it, from one levelled frame.

A beam's front face is a vertical strip 100–160 mm tall running across the image; the camera of a vehicle that
sets a pallet down looks at it from above. The search, in the level frame:

1. *Vertical pixels*: where the surface runs straight down along the image column (level x and z change by less
   than half the height over ±2 working rows): faces, not floors, tops or decks.
2. *Hough over (yaw, plane offset, height)*: every vertical pixel votes, for each yaw within ±``beam_max_yaw_deg``
   (2° apart), for its plane offset ρ = x·sin ψ + z·cos ψ and its height, weighted by the length of face it
   stands for (its footprint width at its depth). A beam is a cell whose height profile is a band 60–250 mm tall
   at least ``BEAM_MIN_LENGTH_MM`` long; loads and uprights are taller, pallet faces are broken by their pockets.
3. *Which beam*: a band with open space under it (what stands on a beam has the beam under it), at least half
   as long as the longest such band; of those the nearest face plane (the rear beam and walls lie behind it),
   and on that plane the highest band below the camera (the drop level: the one above is above the carriage,
   the one below lower).
4. *Refinement*: a total-least-squares line through the band's face points (trimmed twice) gives yaw and offset;
   the top edge is the median height of the beam's top surface where it is seen (a horizontal surface: its
   height does not depend on the depth noise), else the band's upper edge; the extent is the run of face
   points along the beam around the forward axis.
5. *Uprights*: points on the face plane (−15…+40 mm) 150–800 mm above the top edge, binned along the beam;
   the nearest narrow column (50–250 mm wide) either side of the drop point is an upright, the clear width
   between their inner edges.

Everything is reported in the vehicle frame (:class:`appliance.vehicle.VehicleFrame`): x where the vehicle's
forward axis meets the front face, z of the top edge, yaw of the beam's normal (as a pallet's yaw), the bay's
clear width and the drop point of :func:`appliance.putaway.boxes.drop_point`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from appliance.pallet_types import PalletType
from appliance.putaway.boxes import drop_point
from appliance.putaway.points import LevelCloud
from appliance.settings import PutawaySettings
from appliance.vehicle import VehicleFrame

YAW_STEP_DEG = 2.0
RHO_BIN_MM = 30.0
HEIGHT_BIN_MM = 20.0
#: the beams searched lie this far below the camera (level y): the drop level's beam is under the carriage
SEARCH_BELOW_CAMERA_MM = (30.0, 2500.0)
BEAM_PROFILE_MM = (60.0, 250.0)
BEAM_MIN_LENGTH_MM = 500.0
#: a beam's face covers at least this fraction of its length (a row of pallet faces has pockets and gaps)
BEAM_COVERAGE = 0.8
#: nothing stands under a beam: 40-140 mm below its band, from 30 mm ahead to 150 mm behind its face, less face
#: than this fraction of its length (the uprights and a pallet's own face under it are narrow or far)
BEAM_OPEN_BELOW = 0.35
#: bands whose face planes lie within this of the nearest one's are on one rack face
SAME_PLANE_MM = 150.0
#: a vertical pixel: level x and z change by less than this fraction of the height change over ±2 rows
VERTICAL_SLOPE = 0.5
FACE_BAND_MM = 40.0
TOP_SURFACE_DEPTH_MM = 80.0
UPRIGHT_PLANE_MM = (-15.0, 40.0)
UPRIGHT_ABOVE_MM = (150.0, 800.0)
UPRIGHT_WIDTH_MM = (50.0, 250.0)
UPRIGHT_BIN_MM = 20.0


@dataclass(frozen=True)
class Beam:
    """A found front beam, level frame and vehicle frame."""

    yaw_level_deg: float          # PalletPose convention: the rack's depth axis turned by this
    rho_mm: float                 # face plane: x·sin ψ + z·cos ψ = ρ
    top_y_mm: float               # level y (down) of the top edge
    left_mm: float                # extent along the beam (lateral coordinate s = x·cos ψ − z·sin ψ)
    right_mm: float
    edge_level: np.ndarray        # the top front edge where the forward axis crosses it
    face_points: int
    top_from_surface: bool
    x_mm: float                   # vehicle frame: forward axis to the front face
    z_mm: float                   # vehicle frame: top edge above the floor
    yaw_deg: float                # vehicle frame
    upright_left_mm: float | None  # s of the left upright's inner edge
    upright_right_mm: float | None
    clear_width_mm: float | None
    drop_x_mm: float
    drop_y_mm: float
    drop_z_mm: float

    def to_dict(self) -> dict[str, float | int | bool | None]:
        def r(v: float | None) -> float | None:
            return None if v is None else round(float(v), 2)
        return {"x_mm": r(self.x_mm), "z_mm": r(self.z_mm), "yaw_deg": round(self.yaw_deg, 4),
                "left_mm": r(self.left_mm), "right_mm": r(self.right_mm), "clear_width_mm": r(self.clear_width_mm),
                "upright_left_mm": r(self.upright_left_mm), "upright_right_mm": r(self.upright_right_mm),
                "drop_x_mm": r(self.drop_x_mm), "drop_y_mm": r(self.drop_y_mm), "drop_z_mm": r(self.drop_z_mm),
                "face_points": self.face_points, "top_from_surface": self.top_from_surface}


def vertical_pixels(cloud: LevelCloud) -> np.ndarray:
    """Working pixels on a surface that runs straight down (step 1 of the module docstring)."""
    x, y, z, ok = cloud.x, cloud.y, cloud.z, cloud.valid
    out = np.zeros(ok.shape, dtype=bool)
    dy = y[4:] - y[:-4]
    dxz = np.abs(x[4:] - x[:-4]) + np.abs(z[4:] - z[:-4])
    both = ok[4:] & ok[:-4] & ok[2:-2]
    out[2:-2] = both & (dy > 0) & (dxz < VERTICAL_SLOPE * dy)
    return out


class BeamFinder:
    """Finds the drop level's front beam in a :class:`LevelCloud` (the module docstring's steps)."""

    def __init__(self, settings: PutawaySettings, pallet: PalletType) -> None:
        self.settings = settings
        self.pallet = pallet
        lim = settings.beam_max_yaw_deg
        self.yaws_deg = np.arange(-lim, lim + 1e-9, YAW_STEP_DEG)

    def find(self, cloud: LevelCloud, vf: VehicleFrame) -> Beam | None:
        vert = vertical_pixels(cloud)
        vert &= (cloud.y > SEARCH_BELOW_CAMERA_MM[0]) & (cloud.y < SEARCH_BELOW_CAMERA_MM[1])
        rows, cols = np.nonzero(vert)
        if rows.size < 50:
            return None
        x, y, z = cloud.x[rows, cols], cloud.y[rows, cols], cloud.z[rows, cols]
        # the length of face a working pixel stands for: its footprint width at its depth
        w = cloud.depth[rows, cols] * (cloud.step / cloud.intrinsics.fx)
        best = self._hough(x, y, z, w)
        if best is None:
            return None
        yaw, rho, top, bottom = best
        return self._refine(cloud, vf, x, y, z, yaw, rho, top, bottom)

    def _hough(self, x: np.ndarray, y: np.ndarray, z: np.ndarray,
               w: np.ndarray) -> tuple[float, float, float, float] | None:
        """(yaw °, ρ, band top y, band bottom y) of the chosen beam band, or None (steps 2 and 3)."""
        y0 = SEARCH_BELOW_CAMERA_MM[0]
        ny = math.ceil((SEARCH_BELOW_CAMERA_MM[1] - y0) / HEIGHT_BIN_MM)
        yb = ((y - y0) / HEIGHT_BIN_MM).astype(np.int64)
        rad = np.radians(self.yaws_deg)
        rho = x[None, :] * np.sin(rad)[:, None] + z[None, :] * np.cos(rad)[:, None]
        r0 = float(rho.min())
        nr = int((float(rho.max()) - r0) / RHO_BIN_MM) + 2
        rb = ((rho - r0) / RHO_BIN_MM).astype(np.int64)
        ny_all = len(self.yaws_deg)
        idx = (np.arange(ny_all)[:, None] * nr + rb) * ny + yb[None, :]
        acc = np.bincount(idx.ravel(), weights=np.broadcast_to(w, idx.shape).ravel(),
                          minlength=ny_all * nr * ny).reshape(ny_all, nr, ny)
        single = acc
        acc = acc[:, :-1] + acc[:, 1:]                       # a face straddling two offset bins
        # a beam band: per (yaw, ρ) the height bins holding at least BEAM_MIN_LENGTH_MM of face
        long_ = acc >= BEAM_MIN_LENGTH_MM
        cand: list[tuple[float, int, int, int, int]] = []
        ks, rs = np.nonzero(long_.any(axis=2))
        for k, r in zip(ks.tolist(), rs.tolist(), strict=True):
            prof = long_[k, r]
            j = 0
            while j < ny:
                if not prof[j]:
                    j += 1
                    continue
                j1 = j
                while j1 + 1 < ny and prof[j1 + 1]:
                    j1 += 1
                height = (j1 - j + 1) * HEIGHT_BIN_MM
                length = float(acc[k, r, j:j1 + 1].mean())
                # open below: what stands on a beam has the beam under it (a pallet's face has it 20-60 mm behind)
                below = single[k, max(0, r - 1):r + 6, j1 + 2:j1 + 7].sum(axis=0)
                if BEAM_PROFILE_MM[0] <= height <= BEAM_PROFILE_MM[1] and \
                        (below.size == 0 or float(below.max()) < BEAM_OPEN_BELOW * length):
                    cand.append((length, k, r, j, j1))
                j = j1 + 1
        if not cand:
            return None
        longest = max(c[0] for c in cand)
        good = [c for c in cand if c[0] >= 0.5 * longest]
        # the nearest face plane holding a beam (the rear beam and walls lie behind it), then on that plane the
        # highest band below the camera (the drop level; the level below is lower), the longest yaw there
        nearest_r = min(c[2] for c in good)
        plane = [c for c in good if c[2] <= nearest_r + SAME_PLANE_MM / RHO_BIN_MM]
        top_bin = min(c[3] for c in plane)
        level = [c for c in plane if c[3] <= top_bin + 100.0 / HEIGHT_BIN_MM]
        _, k, r, j, j1 = max(level, key=lambda c: c[0])
        rho_c = r0 + (r + 1.0) * RHO_BIN_MM
        return float(self.yaws_deg[k]), rho_c, y0 + j * HEIGHT_BIN_MM, y0 + (j1 + 1) * HEIGHT_BIN_MM

    def _continuous(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, c: tuple[float, int, int, int, int],
                    r0: float, y0: float) -> bool:
        """Whether a candidate band's face runs on without the gaps of pallet pockets: at least
        BEAM_COVERAGE of the 50 mm bins along it between its 5th and 95th percentile hold points."""
        _, k, r, j, j1 = c
        psi = math.radians(float(self.yaws_deg[k]))
        rho = x * math.sin(psi) + z * math.cos(psi)
        sel = (rho >= r0 + r * RHO_BIN_MM) & (rho < r0 + (r + 2) * RHO_BIN_MM) & \
            (y >= y0 + j * HEIGHT_BIN_MM) & (y < y0 + (j1 + 1) * HEIGHT_BIN_MM)
        s = x[sel] * math.cos(psi) - z[sel] * math.sin(psi)
        if s.size < 20:
            return False
        a, b = np.percentile(s, [5.0, 95.0])
        bins = np.unique(((s[(s >= a) & (s <= b)] - a) / 50.0).astype(np.int64))
        return bins.size >= BEAM_COVERAGE * max(1.0, (b - a) / 50.0)

    def _refine(self, cloud: LevelCloud, vf: VehicleFrame, x: np.ndarray, y: np.ndarray, z: np.ndarray,
                yaw_deg: float, rho: float, top: float, bottom: float) -> Beam | None:
        """Step 4 and 5: the line fit, the top edge, the extent, the uprights, the vehicle frame."""
        band = (y >= top - HEIGHT_BIN_MM) & (y <= bottom + HEIGHT_BIN_MM)
        px, pz, py = x[band].astype(np.float64), z[band].astype(np.float64), y[band].astype(np.float64)
        psi = math.radians(yaw_deg)
        tol = FACE_BAND_MM
        sel = np.zeros(px.shape, dtype=bool)
        for _ in range(3):
            d = px * math.sin(psi) + pz * math.cos(psi) - rho
            sel = np.abs(d) < tol
            if sel.sum() < 30:
                return None
            cx, cz = px[sel].mean(), pz[sel].mean()
            cov = np.cov(np.stack([px[sel] - cx, pz[sel] - cz]))
            evals, evecs = np.linalg.eigh(cov)
            nx, nz = evecs[:, 0]                      # normal: the smallest spread
            if nz < 0:
                nx, nz = -nx, -nz
            psi = math.atan2(nx, nz)
            rho = cx * math.sin(psi) + cz * math.cos(psi)
            tol = max(12.0, 2.5 * math.sqrt(max(evals[0], 1e-6)))
        if abs(math.degrees(psi)) > self.settings.beam_max_yaw_deg:
            return None
        s_face = px[sel] * math.cos(psi) - pz[sel] * math.sin(psi)
        y_face = py[sel]
        # the face's top per 40 mm along the beam; where a pallet stands on the beam its face (20-60 mm ahead)
        # may join the beam's and end 144 mm higher, so the top is the lower quartile of the bins' tops
        tight = np.abs(px[sel] * math.sin(psi) + pz[sel] * math.cos(psi) - rho) < max(10.0, 0.6 * tol)
        face_top = _binned_top(s_face[tight], y_face[tight])
        if face_top is None:
            return None
        # the top edge: the beam's top surface just behind the face, where seen (its height is noise-free)
        ok = cloud.valid
        ax, ay, az = cloud.x[ok], cloud.y[ok], cloud.z[ok]
        dist = ax * math.sin(psi) + az * math.cos(psi) - rho
        surf = (dist > 5.0) & (dist < TOP_SURFACE_DEPTH_MM) & (np.abs(ay - face_top) < 25.0)
        surf &= ~vertical_pixels(cloud)[ok]
        top_from_surface = int(surf.sum()) >= 20
        top_y = float(np.median(ay[surf])) if top_from_surface else face_top
        # the extent: the run of face points along the beam around the forward axis
        axis_s = self._axis_s(vf, psi, rho, top_y)
        left, right = _run_around(s_face, axis_s, gap_mm=250.0)
        # uprights: on the face plane, above the top edge
        above = (dist > UPRIGHT_PLANE_MM[0]) & (dist < UPRIGHT_PLANE_MM[1]) & \
            (ay < top_y - UPRIGHT_ABOVE_MM[0]) & (ay > top_y - UPRIGHT_ABOVE_MM[1])
        s_up = ax[above] * math.cos(psi) - az[above] * math.sin(psi)
        up_left, up_right = _uprights(s_up, axis_s, self.pallet.face_width_mm / 2.0)
        width = None if up_left is None or up_right is None else up_right - up_left
        edge = np.array([axis_s * math.cos(psi) + rho * math.sin(psi), top_y,
                         -axis_s * math.sin(psi) + rho * math.cos(psi)])
        ev = vf.point_from_level(edge)
        drop = vf.point_from_level(drop_point(edge, math.degrees(psi), self.settings, self.pallet))
        return Beam(math.degrees(psi), rho, top_y, left, right, edge, int(sel.sum()), top_from_surface,
                    float(ev[0]), float(ev[2]), vf.settings.yaw_deg - math.degrees(psi), up_left, up_right, width,
                    float(drop[0]), float(drop[1]), float(drop[2]))

    @staticmethod
    def _axis_s(vf: VehicleFrame, psi: float, rho: float, top_y: float) -> float:
        """The lateral coordinate s where the vehicle's forward axis (vehicle y = 0) crosses the beam's edge."""
        def at(s: float) -> np.ndarray:
            p = np.array([s * math.cos(psi) + rho * math.sin(psi), top_y, -s * math.sin(psi) + rho * math.cos(psi)])
            return vf.point_from_level(p)
        a, b = at(-1000.0), at(1000.0)
        if abs(b[1] - a[1]) < 1e-9:
            return 0.0
        return -1000.0 + 2000.0 * (0.0 - a[1]) / (b[1] - a[1])


def _binned_top(s: np.ndarray, y: np.ndarray, bin_mm: float = 40.0) -> float | None:
    """The 75th percentile (lower: level y points down) of the per-bin highest face point, over the bins along
    the beam holding at least 3 points."""
    if s.size < 10:
        return None
    b = ((s - s.min()) / bin_mm).astype(np.int64)
    n = int(b.max()) + 1
    counts = np.bincount(b, minlength=n)
    tops = np.full(n, np.inf)
    np.minimum.at(tops, b, y)
    keep = counts >= 3
    if not keep.any():
        return None
    return float(np.percentile(tops[keep], 75.0))


def _run_around(s: np.ndarray, s0: float, gap_mm: float) -> tuple[float, float]:
    """The extent of the points along s that reach s0 with no gap over ``gap_mm`` (s0 itself when none do)."""
    ss = np.sort(s)
    if ss.size == 0:
        return s0, s0
    i = int(np.searchsorted(ss, s0))
    i = min(max(i, 0), ss.size - 1)
    lo = hi = i
    while lo > 0 and ss[lo] - ss[lo - 1] < gap_mm:
        lo -= 1
    while hi < ss.size - 1 and ss[hi + 1] - ss[hi] < gap_mm:
        hi += 1
    return float(ss[lo]), float(ss[hi])


def _uprights(s: np.ndarray, s0: float, half_pallet_mm: float) -> tuple[float | None, float | None]:
    """Inner edges (s) of the nearest narrow column of face points on each side of s0, at least half a pallet
    away, or None on a side without one."""
    if s.size < 10:
        return None, None
    lo = float(s.min())
    n = int((float(s.max()) - lo) / UPRIGHT_BIN_MM) + 1
    counts = np.bincount(((s - lo) / UPRIGHT_BIN_MM).astype(np.int64), minlength=n)
    thr = max(3.0, 0.25 * float(counts.max()))
    on = counts >= thr
    runs = []
    j = 0
    while j < n:
        if not on[j]:
            j += 1
            continue
        j1 = j
        while j1 + 1 < n and on[j1 + 1]:
            j1 += 1
        a, b = lo + j * UPRIGHT_BIN_MM, lo + (j1 + 1) * UPRIGHT_BIN_MM
        if UPRIGHT_WIDTH_MM[0] <= b - a <= UPRIGHT_WIDTH_MM[1]:
            runs.append((a, b))
        j = j1 + 1
    left = [b for a, b in runs if b <= s0 - half_pallet_mm]
    right = [a for a, b in runs if a >= s0 + half_pallet_mm]
    return (max(left) if left else None), (min(right) if right else None)
