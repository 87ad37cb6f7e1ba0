"""The front beam of a rack bay and the uprights beside it, from one levelled frame.

A beam's front face is a vertical strip 100–160 mm tall running across the image; the camera of a vehicle that
sets a pallet down looks at it from above. The search, in the level frame:

1. *Vertical pixels*: where the surface runs straight down along the image column (between the nearest valid
   pixels 1–3 rows above and below, level x and z change by less than half of y): faces, not floors or decks.
2. *Hough over (yaw, plane offset, height)*: every other column's vertical pixels vote, for each yaw within ±6°
   of the faces' dominant yaw (all yaws within ±``beam_max_yaw_deg`` when that finds nothing; 2° apart), for
   their plane offset ρ = x·sin ψ + z·cos ψ and height, weighted by the length of face they stand for. Runs of
   height bins holding at least ``BEAM_MIN_LENGTH_MM`` of face are candidates; what stands on a beam joins its
   run, so the run's lowest ``MERGED_BAND_MM`` are measured.
3. *Which beam*: measured from its points (:func:`_band`), a band whose rows run on along it (a pallet's face is
   broken by its pockets), 70–250 mm tall, covering at least a metre along the beam, with open space under it
   (what stands on a beam has the beam under it), clear of the floor, within ``beam_max_distance_mm``, at least
   half as long as the longest such band and not behind a run twice its length whose band was refused (the front
   beam, hidden or broken: behind it lies the rear beam); of those the nearest face plane (the rear beam and
   walls lie behind it), on that plane the highest level (the one above is above the carriage), and there the
   longest band (debris standing on the beam is shorter). A level's bands reach a pallet's height above its beam
   (a pallet's face on the beam may read as a band of its own), no further: the loads of the level below show
   their top edges under the drop beam, and a row of them can be longer in view than a beam half hidden.
4. *Refinement*: a total-least-squares line through the band's face points (trimmed twice) gives yaw and offset.
   The top edge is the height of the beam's *top surface*, which the camera (above the beam when it puts a
   pallet away) sees as a narrow peak in the heights of the points 28-80 mm behind the face plane
   (:func:`_top_surface`). Not the face's top: a D4xx fills the narrow gap between the beam's top and what shows
   behind it (the rear beam, a pallet) with the beam's depth, up to its correlation window (~8 px,
   drivers/simulator/d4xx.py), so the face seems to go on 20-50 mm higher at 2-3 m; and a pallet on the beam
   joins the face. A point's height on a horizontal surface comes from its depth, which fattening leaves alone
   there (the surface is the near side). Where no top surface is seen, the face's point density per 250 mm along
   the beam gives its top (the lower quartile over the segments), moved down by a D4xx's edge growth
   (``edge_growth_px``). The face plane is then fitted again to the face under that edge (a pallet's face on the
   beam stands 20-60 mm ahead of it). The extent is the run of face points along the beam around the forward
   axis.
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

from appliance.estimator.stats import percentiles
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
BEAM_PROFILE_MM = (70.0, 250.0)
BEAM_MIN_LENGTH_MM = 500.0
#: nothing stands under a beam: 40-140 mm below its band, from 30 mm ahead to 150 mm behind its face, less face
#: than this fraction of its length (the uprights and a pallet's own face under it are narrow or far)
BEAM_OPEN_BELOW = 0.35
#: bands whose face planes lie within this of the nearest one's are on one rack face
SAME_PLANE_MM = 150.0
#: the accumulator's coarse open-below test only drops what is plainly not open (a face going on below); the
#: uprights under a beam (flush with it) add up over several bays, so the fine test is _band's, along the beam
HOUGH_OPEN_BELOW = 1.0
#: a pallet standing on a beam overhangs it by 20-60 mm: in the Hough's 60 mm offset cells its face and the
#: beam's make one band up to ~150 mm taller than the beam; such bands are measured (_band), not refused
MERGED_BAND_MM = 420.0
BANDS_MEASURED = 8
#: a band's bottom edge is hidden where the image just under it shows a surface this much nearer (_bottom_hidden)
HIDDEN_NEARER_MM = 300.0
HIDDEN_ROWS = 6
VOTE_STRIDE = 2
#: the Hough searches this far either side of the faces' dominant yaw first (dominant_yaw_deg)
YAW_WINDOW_DEG = 6.0
YAW_PAIR_COLUMNS = 16
#: a level's bands (step 3) reach the put-away pallet type's height and this much more above its beam's: a pallet
#: on the beam reads as a band up to 30 mm above its top (the D4xx's fattening, 20 mm height bins); the level below
#: shows its loads' top edges from ~290 mm under the drop beam's top down (bay scenes, seeds 4242 777 500 501 31337
#: 2718: with 1000 mm, six frames chose such a load's edge, longer in view than the beam, 290-530 mm too low)
LEVEL_SLACK_MM = 100.0
#: a beam's bottom edge is at least this far above the floor
BEAM_ABOVE_FLOOR_MM = 80.0
#: a beam's face covers at least this much along it in the image (a pallet's face is 800 mm, the view of a beam
#: 1 m away 1.28 m)
BEAM_MIN_EXTENT_MM = 1000.0
#: the vertical pixels are taken from every this-th working column
FACE_COLUMN_STRIDE = 2
#: a row of a beam's band: at least this fraction of the ROW_BIN_MM bins along the band holds face points (the
#: bins hold a few of the face's sampled columns at 3 m: FACE_COLUMN_STRIDE working columns apart, ~19 mm)
ROW_COVERAGE = 0.6
ROW_BIN_MM = 50.0 * FACE_COLUMN_STRIDE
#: a vertical pixel: level x and z change by less than this fraction of the height change over ±2 rows
VERTICAL_SLOPE = 0.5
FACE_BAND_MM = 40.0
#: the band's lowest part (a beam's face) fits a line this much behind the whole band's: pallets on the beam joined
#: the band (bay-occupied 31337 frame 47: 13 mm, its top edge then read on the pallets' deck, 144 mm high; in 24 bay
#: recordings the lowest part of a band of an empty bay or one with debris lies within 6.5 mm of the whole, p99 3.7)
BEHIND_PALLETS_MM = 8.0
#: the beam's top surface (seen from above) lies this far behind its front face: a box or step beam's section
#: is 40-65 mm deep; nearer than 20 mm the face's own noise at 2-3 m (σ 10-15 mm along the ray) crowds it
TOP_SURFACE_BEHIND_MM = (28.0, 80.0)
#: a D4xx's fattening fills a gap between two nearer surfaces up to about its correlation window (~8 px in
#: drivers/simulator/d4xx.py): the face's apparent top can be this far (px, full resolution) above its edge
FATTEN_REACH_PX = 10.0
LEDGE_ABOVE_MM = 20.0
#: the face plane's second fit takes the face this far under the top edge and lower
FIT_UNDER_TOP_MM = 10.0
LEDGE_BELOW_MM = 80.0
LEDGE_OVER_BOTTOM_MM = 10.0
LEDGE_BIN_MM = 4.0
LEDGE_MIN_POINTS = 30
LEDGE_PEAK_FRACTION = 0.5
LEDGE_OVER_FLOOR = 2.2
LEDGE_FLOOR_BINS = 4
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
                "face_points": self.face_points}


def _nearest_valid_rows(ok: np.ndarray, direction: int) -> np.ndarray:
    """Per pixel, how many rows up (direction −1) or down (+1) its column the nearest valid pixel 2, 3 or 1 rows
    away lies (preferred in that order), 0 where none is: a metal beam's face loses a third of its pixels to holes
    on a D4xx, and a test that needed both pixels two rows away would lose most of it."""
    h = ok.shape[0]
    off = np.zeros(ok.shape, dtype=np.int8)
    for k in (1, 3, 2):                                   # the preferred distance last: it overwrites
        src = slice(0, h - k) if direction < 0 else slice(k, h)
        dst = slice(k, h) if direction < 0 else slice(0, h - k)
        np.copyto(off[dst], np.int8(k), where=ok[src])
    return off


def vertical_pixels(cloud: LevelCloud, column_stride: int = 1, within: np.ndarray | None = None) -> np.ndarray:
    """Working pixels on a surface that runs straight down (step 1 of the module docstring): between the
    nearest valid pixels above and below (1-3 rows), level x and z change by less than VERTICAL_SLOPE of y.
    Of every ``column_stride``-th working column (the mask has that many times fewer columns), and only where
    ``within`` (that mask's shape) is set, when given. (The row offsets are found on the mask, the coordinates
    gathered only for the pixels that have both neighbours.)"""
    c = slice(None, None, column_stride)
    ok = cloud.valid[:, c]
    w = ok.shape[1]
    up, down = _nearest_valid_rows(ok, -1), _nearest_valid_rows(ok, +1)
    cand = ok & (up > 0) & (down > 0)
    if within is not None:
        cand &= within
    idx = np.flatnonzero(cand)
    i_up = idx - up.ravel()[idx].astype(np.intp) * w
    i_down = idx + down.ravel()[idx].astype(np.intp) * w
    xyz = np.stack([cloud.x[:, c], cloud.y[:, c], cloud.z[:, c]]).reshape(3, -1)
    d = np.take(xyz, i_down, axis=1) - np.take(xyz, i_up, axis=1)
    good = (d[1] > 0) & (np.abs(d[0]) + np.abs(d[2]) < VERTICAL_SLOPE * d[1])
    out = np.zeros(ok.shape, dtype=bool)
    out.ravel()[idx[good]] = True
    return out


def dominant_yaw_deg(cloud: LevelCloud, vert: np.ndarray, limit_deg: float, column_stride: int = 1) -> float | None:
    """The yaw most vertical faces run at (level frame, PalletPose convention), from pairs of vertical pixels
    YAW_PAIR_COLUMNS apart in a row, each weighted by its length: the rack's beams, its pallets and their loads
    all face the aisle, so one direction dominates. The pairs are far apart because a D4xx's depth comes in
    disparity steps: neighbouring pixels of a slanted face often share one depth, and would vote for 0°.
    None when fewer than 50 pairs are there."""
    k = YAW_PAIR_COLUMNS // column_stride                      # ``vert`` holds every column_stride-th column
    c = slice(None, None, column_stride)
    v, cx, cz = vert[::2], cloud.x[::2, c], cloud.z[::2, c]      # every other row is plenty
    both = v[:, :-k] & v[:, k:]
    dx = cx[:, k:][both] - cx[:, :-k][both]
    dz = cz[:, k:][both] - cz[:, :-k][both]
    if dx.size < 50:
        return None
    ok = dx > 0
    ang = np.degrees(np.arctan2(-dz[ok], dx[ok]))               # along the face (cos ψ, −sin ψ) in (x, z)
    keep = np.abs(ang) <= limit_deg + YAW_WINDOW_DEG
    if int(keep.sum()) < 50:
        return None
    edges = np.arange(-limit_deg - YAW_WINDOW_DEG, limit_deg + YAW_WINDOW_DEG + 1.0, 1.0)
    hist, _ = np.histogram(ang[keep], bins=edges, weights=dx[ok][keep])
    smooth = np.convolve(hist, np.ones(5), mode="same")
    return float(np.clip(edges[int(np.argmax(smooth))] + 0.5, -limit_deg, limit_deg))


class BeamFinder:
    """Finds the drop level's front beam in a :class:`LevelCloud` (the module docstring's steps)."""

    def __init__(self, settings: PutawaySettings, pallet: PalletType) -> None:
        self.settings = settings
        self.pallet = pallet
        lim = settings.beam_max_yaw_deg
        self.yaws_deg = np.arange(-lim, lim + 1e-9, YAW_STEP_DEG)

    def find(self, cloud: LevelCloud, vf: VehicleFrame) -> Beam | None:
        # the faces on every FACE_COLUMN_STRIDE-th working column: the columns the Hough's votes come from (a
        # beam runs across the image; half its columns hold thousands of face points, at half the cost of all)
        k = FACE_COLUMN_STRIDE
        cy = cloud.y[:, ::k]
        vert = vertical_pixels(cloud, k, (cy > SEARCH_BELOW_CAMERA_MM[0]) & (cy < SEARCH_BELOW_CAMERA_MM[1]))
        flat = np.flatnonzero(vert)
        if flat.size < 50:
            return None
        rows, cols = np.divmod(flat, vert.shape[1])
        cols *= k
        at = rows * cloud.x.shape[1] + cols                   # flat indices into the working image
        x, y, z = cloud.x.ravel().take(at), cloud.y.ravel().take(at), cloud.z.ravel().take(at)
        # every VOTE_STRIDE-th working column votes (a beam is long: a third of its columns find it as well, at a
        # third of the cost), each for the footprint width of that many working columns at its depth
        votes = cols % VOTE_STRIDE == 0
        w = cloud.depth.ravel().take(at[votes]) * (VOTE_STRIDE * cloud.step / cloud.intrinsics.fx)
        self._by_height = ByHeight(x, y, z)
        # the Hough's yaws: around the faces' dominant direction (a rack's beams, pallets and loads share it),
        # every yaw when that finds no beam
        best = None
        yaw0 = dominant_yaw_deg(cloud, vert, self.settings.beam_max_yaw_deg, k)
        if yaw0 is not None:
            near = self.yaws_deg[np.abs(self.yaws_deg - yaw0) <= YAW_WINDOW_DEG + 1e-9]
            best = self._hough(cloud, x, y, z, votes, w, near)
        if best is None:
            best = self._hough(cloud, x, y, z, votes, w, self.yaws_deg)
        if best is None:
            return None
        yaw, rho, top, bottom = best
        return self._refine(cloud, vf, self._by_height, yaw, rho, top, bottom)

    def _hough(self, cloud: LevelCloud, x_all: np.ndarray, y_all: np.ndarray, z_all: np.ndarray, votes: np.ndarray,
               w: np.ndarray, yaws_deg: np.ndarray) -> tuple[float, float, float, float] | None:
        """(yaw °, ρ, band top y, band bottom y) of the chosen beam band, or None (steps 2 and 3): the vertical
        pixels ``votes`` marks fill the accumulator, all of them measure its bands."""
        x, y, z = x_all[votes], y_all[votes], z_all[votes]
        floor_y_mm = cloud.floor_y_mm
        y0 = SEARCH_BELOW_CAMERA_MM[0]
        ny = math.ceil((SEARCH_BELOW_CAMERA_MM[1] - y0) / HEIGHT_BIN_MM)
        yb = ((y - y0) * (1.0 / HEIGHT_BIN_MM)).astype(np.int32)
        rad = np.radians(yaws_deg)
        rho = np.sin(rad).astype(np.float32)[:, None] * x[None, :]
        rho += np.cos(rad).astype(np.float32)[:, None] * z[None, :]
        r0 = max(float(rho.min()), 0.0)
        nr = int((float(rho.max()) - r0) / RHO_BIN_MM) + 2
        nk = len(yaws_deg)
        idx = ((np.maximum(rho, np.float32(r0)) - np.float32(r0)) * np.float32(1.0 / RHO_BIN_MM)).astype(np.int32)
        idx += (np.arange(nk, dtype=np.int32) * nr)[:, None]
        idx *= ny
        idx += yb[None, :]
        single = np.bincount(idx.ravel(), weights=np.tile(w, nk), minlength=nk * nr * ny).reshape(nk, nr, ny)
        acc = single[:, :-1] + single[:, 1:]                 # a face straddling two offset bins
        # runs of height bins holding at least BEAM_MIN_LENGTH_MM of face, per (yaw, ρ)
        long_ = acc >= BEAM_MIN_LENGTH_MM
        live_k, live_r = np.nonzero(long_.any(axis=2))        # only the (yaw, ρ) cells holding a run
        if live_k.size == 0:
            return None
        runs = np.zeros((live_k.size, ny + 2), dtype=np.int8)      # zero-padded at both ends (np.pad's, cheaper)
        runs[:, 1:-1] = long_[live_k, live_r]
        edges = np.diff(runs, axis=1)
        flat = np.flatnonzero(edges)
        sign = edges.ravel()[flat]
        cell, js = np.divmod(flat[sign == 1], ny + 1)
        j1s = np.divmod(flat[sign == -1], ny + 1)[1] - 1       # same cell order: run ends pair with starts
        ks, rs = live_k[cell], live_r[cell]
        # what stands on a beam joins its band (pallets 20-60 mm ahead, uprights flush): the beam is at the run's
        # bottom, so the run's lowest MERGED_BAND_MM are measured
        jbs = np.maximum(js, j1s + 1 - int(MERGED_BAND_MM / HEIGHT_BIN_MM))
        # the face per height bin summed over the band's rows: cumulative sums along the height (one pass over
        # the live cells, not a gather per row)
        cum = np.zeros((ks.size, ny + 1))
        np.cumsum(acc[ks, rs], axis=1, out=cum[:, 1:])
        sel = np.arange(ks.size)
        length = (cum[sel, j1s + 1] - cum[sel, jbs]) / (j1s + 1 - jbs)
        # open below: 40-140 mm under the band, from 30 mm ahead to 150 mm behind its face, hardly any face (what
        # stands on a beam has the beam under it; a pallet's face has it 20-60 mm behind): the offset bins
        # r-1 .. r+5 summed (a sliding sum over the zero-padded offsets), the fullest of the height bins 2-6 under
        # (the sums along the offsets only for the (yaw, height bin) pairs the bands look under)
        jts = j1s[None, :] + np.arange(2, 7)[:, None]                 # (5, bands): the height bins 2-6 under
        pair = ks[None, :] * ny + np.minimum(jts, ny - 1)
        pairs, which = np.unique(pair, return_inverse=True)
        pad = np.zeros((pairs.size, nr + 8))
        np.cumsum(single[pairs // ny, :, pairs % ny], axis=1, out=pad[:, 2:nr + 2])
        pad[:, nr + 2:] = pad[:, nr + 1:nr + 2]
        which = which.reshape(pair.shape)
        below = np.zeros(ks.size)
        for t in range(5):
            # window = Σ single[k, r-1 .. r+5, j]
            window = pad[which[t], rs + 7] - pad[which[t], rs]
            below = np.maximum(below, np.where(jts[t] < ny, window, 0.0))
        keep = below < HOUGH_OPEN_BELOW * length
        if not keep.any():
            return None
        ks, rs, jbs, j1s, length = ks[keep], rs[keep], jbs[keep], j1s[keep], length[keep]
        # one per face plane and height (the best yaw of it): far beams are longer in view and their yaws would
        # otherwise crowd the near beam out of the measured few
        order = np.argsort(-length, kind="stable")
        seen: set[tuple[int, int]] = set()
        bands = []
        refused: list[tuple[float, float]] = []        # (length, ρ) of the runs measured and refused
        for i in order.tolist():
            if bands and length[i] < 0.5 * bands[0][0]:
                break                                      # shorter than half the longest beam band: never chosen
            key = (int(rs[i]) // 3, int(jbs[i]) // 3)
            if key in seen:
                continue
            seen.add(key)
            k, r = int(ks[i]), int(rs[i])
            if r0 + r * RHO_BIN_MM > self.settings.beam_max_distance_mm:
                continue                                   # farther than a pallet is put away from
            band = _band(self._by_height, float(yaws_deg[k]), r0 + r * RHO_BIN_MM,
                         r0 + (r + 2) * RHO_BIN_MM, y0 + int(jbs[i]) * HEIGHT_BIN_MM,
                         y0 + (int(j1s[i]) + 1) * HEIGHT_BIN_MM)
            # a beam stands clear of the floor (a face on the floor is a pallet's, a box's, a wall's), and a band
            # at the search window's top may go on above it (a load's face)
            # and its bottom edge is an edge: a band whose bottom a much nearer surface hides in the image (the
            # carried pallet over a lower load's face) is open below only because what is under it is not seen
            if band is not None and band[1] < floor_y_mm - BEAM_ABOVE_FLOOR_MM and band[0] > y0 + HEIGHT_BIN_MM \
                    and not _bottom_hidden(cloud, float(yaws_deg[k]), r0 + (r + 1.0) * RHO_BIN_MM, *band[1:]):
                bands.append((float(length[i]), float(yaws_deg[k]), r0 + (r + 1.0) * RHO_BIN_MM, *band[:2]))
            else:
                refused.append((float(length[i]), r0 + (r + 1.0) * RHO_BIN_MM))
            if len(seen) >= BANDS_MEASURED:
                break
        if not bands:
            return None
        longest = max(c[0] for c in bands)
        # at least half as long as the longest band, and not behind a refused run twice its length on a nearer face:
        # that is the front beam, its bands refused here (hidden, broken), and what lies behind it the rear beam
        # (bay-debris 4242 frame 40: reported 1049 mm too far; the search over every yaw then finds the front one)
        good = [c for c in bands if c[0] >= 0.5 * longest
                and not any(rl >= 2.0 * c[0] and rr < c[2] - SAME_PLANE_MM for rl, rr in refused)]
        if not good:
            return None
        # the nearest face plane holding a beam (the rear beam and walls lie behind it); on that plane the bands of
        # the highest level (its beam and what stands on it reading as a band: a pallet's face, LEVEL_SLACK_MM),
        # and of those the longest: the drop level's beam
        nearest = min(c[2] for c in good)
        plane = [c for c in good if c[2] <= nearest + SAME_PLANE_MM]
        highest = min(c[3] for c in plane)
        level = [c for c in plane if c[3] <= highest + self.pallet.height_mm + LEVEL_SLACK_MM]
        _, yaw, rho_c, top, bottom = max(level, key=lambda c: c[0])
        return yaw, rho_c, top, bottom

    def _refine(self, cloud: LevelCloud, vf: VehicleFrame, points: ByHeight, yaw_deg: float, rho: float,
                top: float, bottom: float) -> Beam | None:
        """Step 4 and 5: the line fit, the top edge, the extent, the uprights, the vehicle frame."""
        bx, by, bz = points.between(top - HEIGHT_BIN_MM, bottom + HEIGHT_BIN_MM)
        px, pz = bx.astype(np.float64), bz.astype(np.float64)
        line = _face_line(px, pz, np.ones(px.shape, dtype=bool), math.radians(yaw_deg), rho, FACE_BAND_MM, 3)
        if line is None:
            return None
        # pallets standing on the beam overhang its face by 20-60 mm: where they cover much of the band, its line is
        # a mix of both faces, ahead of the beam's, and the face's top below is theirs. The band's lowest
        # BEAM_PROFILE_MM[0] (the least a beam is tall, under what stands on it) is the beam's face alone: where its
        # line lies more than BEHIND_PALLETS_MM behind, that is the beam's
        low = by > bottom - BEAM_PROFILE_MM[0]
        if int(low.sum()) >= 30:
            beam_line = _face_line(px, pz, low, math.radians(yaw_deg), rho, FACE_BAND_MM, 3)
            if beam_line is not None and beam_line[1] - line[1] > BEHIND_PALLETS_MM:
                line = beam_line
        psi, rho, sel, tol = line
        if abs(math.degrees(psi)) > self.settings.beam_max_yaw_deg:
            return None
        s_face = px[sel] * math.cos(psi) - pz[sel] * math.sin(psi)
        # the top edge per 250 mm segment along the beam, from the face's point density (holes thin it evenly, so
        # its cumulative count still grows linearly from the edge); where a pallet stands on the beam its face
        # (20-60 mm ahead) may join the beam's and move the segment's edge up, so the edge is a lower quartile
        # every valid point on the face plane, not only the vertical ones: the vertical test needs a face pixel
        # 1-3 rows above, so it drops the face's top rows (~10 mm)
        # (the points from the band's bottom up to the uprights' window above it: one gather for both)
        ok = np.flatnonzero(cloud.valid & (cloud.y > top - UPRIGHT_ABOVE_MM[1] - 50.0) & (cloud.y < bottom + 50.0))
        ax, ay, az = cloud.x.ravel().take(ok), cloud.y.ravel().take(ok), cloud.z.ravel().take(ok)
        dist = ax * math.sin(psi) + az * math.cos(psi) - rho
        tight = (np.abs(dist) < max(12.0, 0.6 * tol)) & (ay > top - 100.0) & (ay < bottom + 50.0)
        s_all = ax * math.cos(psi) - az * math.sin(psi)
        face_top, face_bottom = _density_edges(s_all[tight], ay[tight])
        if face_top is None:
            return None
        # the top edge: the beam's top surface where it is seen (step 4), else the face's top less a D4xx's ~2 px
        # growth into the background above it; the surface is searched down to where fattening can have raised
        # the face's top from
        reach_mm = FATTEN_REACH_PX * rho / cloud.intrinsics.fy
        # the window: from a little above the face's apparent top down to the fattened rows under its bottom edge
        # (they lie behind the face plane too)
        hi_y = min(face_top + reach_mm + LEDGE_BELOW_MM, face_bottom - reach_mm - LEDGE_OVER_BOTTOM_MM)
        ledge = _top_surface(dist, ay, face_top - LEDGE_ABOVE_MM, hi_y, face_top + reach_mm + LEDGE_ABOVE_MM)
        top_y = ledge if ledge is not None else face_top + self.settings.edge_growth_px * rho / cloud.intrinsics.fy
        # the face plane again from the face under the top edge alone: a pallet standing on the beam overhangs it
        # by 20-60 mm, and its face joins the band the line was fitted to (what fattening added above the edge too)
        line = _face_line(px, pz, by > top_y + FIT_UNDER_TOP_MM, psi, rho, tol, 2)
        if line is not None and abs(math.degrees(line[0])) <= self.settings.beam_max_yaw_deg:
            psi, rho = line[0], line[1]
            dist = ax * math.sin(psi) + az * math.cos(psi) - rho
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
        return Beam(math.degrees(psi), rho, top_y, left, right, edge, int(sel.sum()),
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


class ByHeight:
    """A frame's vertical points sorted by height (level y) in HEIGHT_BIN_MM bins, so that each band measured
    takes its rows as one slice instead of testing every point (a counting sort: a stable sort of small ints)."""

    def __init__(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> None:
        self.y0 = SEARCH_BELOW_CAMERA_MM[0]
        n = math.ceil((SEARCH_BELOW_CAMERA_MM[1] - self.y0) / HEIGHT_BIN_MM) + 1
        b = np.clip((y - self.y0) * (1.0 / HEIGHT_BIN_MM), 0, n - 1).astype(np.int16)
        order = np.argsort(b, kind="stable")
        self.x, self.y, self.z = x[order], y[order], z[order]
        self.starts = np.searchsorted(b[order], np.arange(n + 1))
        self.n = n

    def between(self, lo_y: float, hi_y: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, z) of the points with lo_y <= y < hi_y."""
        j0 = min(max(int((lo_y - self.y0) // HEIGHT_BIN_MM), 0), self.n)
        j1 = min(max(int((hi_y - self.y0) // HEIGHT_BIN_MM + 1), 0), self.n)
        a, b = int(self.starts[j0]), int(self.starts[j1])
        x, y, z = self.x[a:b], self.y[a:b], self.z[a:b]
        keep = (y >= lo_y) & (y < hi_y)
        return x[keep], y[keep], z[keep]


def _band(points: ByHeight, yaw_deg: float, rho_lo: float, rho_hi: float,
          top: float, bottom: float) -> tuple[float, float, float, float] | None:
    """(top, bottom) level y of the beam rows of a Hough cell, and (first, last) s of its face: from the lowest
    row whose face runs along at least ROW_COVERAGE of the band's length upwards while the rows do (a pallet's face
    above a beam is broken by its pockets, a load's by the gaps between pallets); None when that run is not a
    beam's profile."""
    psi = math.radians(yaw_deg)
    lo_y, hi_y = top - 2 * HEIGHT_BIN_MM, bottom + HEIGHT_BIN_MM
    x, y, z = points.between(lo_y, hi_y + 160.0)
    rho = x * math.sin(psi) + z * math.cos(psi)
    # what follows looks only from 30 mm ahead of the cell to 150 mm behind it (the open-below test's reach)
    near = np.flatnonzero((rho >= rho_lo - 30.0) & (rho < rho_hi + 150.0))
    y, rho = y.take(near), rho.take(near)
    s_all = x.take(near) * math.cos(psi) - z.take(near) * math.sin(psi)
    sel = (rho >= rho_lo) & (rho < rho_hi) & (y >= lo_y) & (y < hi_y)
    if int(sel.sum()) < 30:
        return None
    s = s_all[sel]
    a, b = percentiles(s, (2.0, 98.0))
    ns = max(1, int((b - a) / ROW_BIN_MM))
    inside = (s >= a) & (s < b)
    sb = ((s[inside] - a) / ROW_BIN_MM).astype(np.int64).clip(0, ns - 1)
    yb = ((y[sel][inside] - lo_y) / HEIGHT_BIN_MM).astype(np.int64)
    nyb = math.ceil((hi_y - lo_y) / HEIGHT_BIN_MM)
    occ = np.zeros((nyb, ns), dtype=bool)
    occ[yb.clip(0, nyb - 1), sb] = True
    rows = occ.mean(axis=1) >= ROW_COVERAGE
    if not rows.any():
        return None
    j1 = int(np.flatnonzero(rows)[-1])
    j = j1
    while j > 0 and rows[j - 1]:
        j -= 1
    t, btm = lo_y + j * HEIGHT_BIN_MM, lo_y + (j1 + 1) * HEIGHT_BIN_MM
    if not BEAM_PROFILE_MM[0] <= btm - t <= BEAM_PROFILE_MM[1]:
        return None
    # a beam runs on: its rows' face covers BEAM_MIN_EXTENT_MM along it (a pallet's face is 800 mm)
    span = occ[j:j1 + 1].any(axis=0)
    if float(span.sum()) * ROW_BIN_MM < BEAM_MIN_EXTENT_MM:
        return None
    # and nothing stands under it: 40-140 mm below its bottom, from 30 mm ahead of its face to 150 mm behind,
    # faces cover less than BEAM_OPEN_BELOW of its length (a load's face has the pallet's under it)
    su = s_all[(y >= btm + 40.0) & (y < btm + 140.0)]
    su = su[(su >= a) & (su < b)]
    covered = np.count_nonzero(np.bincount(((su - a) / ROW_BIN_MM).astype(np.int64).clip(0, ns - 1), minlength=ns))
    if covered > BEAM_OPEN_BELOW * span.sum():
        return None
    return t, btm, float(a), float(b)


def _bottom_hidden(cloud: LevelCloud, yaw_deg: float, rho: float, bottom: float, s_lo: float, s_hi: float) -> bool:
    """Whether a much nearer surface (HIDDEN_NEARER_MM) lies in the image just under most of a band's bottom edge
    (two of the HIDDEN_ROWS working rows under it, sampled every 50 mm along the band from ``s_lo`` to ``s_hi``;
    the band's bottom is measured in 20 mm bins, so the hiding edge may lie a few rows lower)."""
    psi = math.radians(yaw_deg)
    s = np.arange(s_lo, s_hi, 50.0)
    if s.size == 0:
        return False
    pts = np.column_stack([s * math.cos(psi) + rho * math.sin(psi), np.full(s.size, bottom),
                           -s * math.sin(psi) + rho * math.cos(psi)])
    u, v, zc = cloud.project(pts)
    h, w = cloud.depth.shape
    ui, vi = np.round(u).astype(np.int64), np.round(v).astype(np.int64)
    inside = (zc > 1.0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi + HIDDEN_ROWS < h)
    if not inside.any():
        return False
    ui, vi, zc = ui[inside], vi[inside], zc[inside]
    under = cloud.depth[vi[None, :] + np.arange(1, HIDDEN_ROWS + 1)[:, None], ui[None, :]]
    nearer = ((under > 0) & (under < zc - HIDDEN_NEARER_MM)).sum(axis=0) >= 2
    return bool(nearer.mean() > 0.5)


def _face_line(px: np.ndarray, pz: np.ndarray, use: np.ndarray, psi: float, rho: float, tol: float,
               iterations: int) -> tuple[float, float, np.ndarray, float] | None:
    """(ψ, ρ, the points on it, the band) of the total-least-squares line through the points ``use`` marks within
    ``tol`` of the line (ψ, ρ), refitted ``iterations`` times with the band narrowed to 2.5 σ (at least 12 mm);
    None when fewer than 30 points are on it."""
    sel = np.zeros(px.shape, dtype=bool)
    for _ in range(iterations):
        d = px * math.sin(psi) + pz * math.cos(psi) - rho
        sel = use & (np.abs(d) < tol)
        k = int(sel.sum())
        if k < 30:
            return None
        qx, qz = px[sel], pz[sel]
        cx, cz = float(qx.mean()), float(qz.mean())
        qx, qz = qx - cx, qz - cz
        sxx, szz, sxz = float(qx @ qx), float(qz @ qz), float(qx @ qz)
        # the normal (nx, nz) = (sin ψ, cos ψ) is the covariance's minor axis: its major axis lies at
        # ½·atan2(2 sxz, sxx − szz) from x, the normal a quarter turn on
        major = 0.5 * math.atan2(2.0 * sxz, sxx - szz)
        nx, nz = -math.sin(major), math.cos(major)
        if nz < 0:
            nx, nz = -nx, -nz
        psi = math.atan2(nx, nz)
        rho = cx * math.sin(psi) + cz * math.cos(psi)
        minor = 0.5 * (sxx + szz - math.hypot(sxx - szz, 2.0 * sxz)) / (k - 1)     # the smaller eigenvalue
        tol = max(12.0, 2.5 * math.sqrt(max(minor, 1e-6)))
    return psi, rho, sel, tol


def _sorted_by_segment(seg: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(y, seg) ordered by segment, then height: ``y[o], seg[o]`` for ``o = np.lexsort((y, seg))``. For float32
    heights one sort of 64-bit keys (segment above, the height's bits mapped to an order-keeping unsigned integer
    below), which takes half the time of lexsort's two stable sorts and gives the same values (points that tie
    have equal heights; -0.0 is taken as 0.0)."""
    if y.dtype != np.float32 or seg.size == 0 or seg.min() < 0:
        o = np.lexsort((y, seg))
        return y[o], seg[o]
    u = (y + np.float32(0.0)).view(np.uint32)
    top_bit = np.uint32(0x80000000)
    key = np.where(u >= top_bit, ~u, u | top_bit).astype(np.uint64)      # negative heights: bits inverted
    key |= seg.astype(np.uint64) << np.uint64(32)
    key.sort()
    low = key.astype(np.uint32)
    back = np.where(low >= top_bit, low & ~top_bit, ~low).view(np.float32)
    return back, (key >> np.uint64(32)).astype(seg.dtype)


def _density_edges(s: np.ndarray, y: np.ndarray, segment_mm: float = 250.0) -> tuple[float | None, float | None]:
    """The face's top and bottom edges (level y): per segment along the beam, the intercept of the points' height
    against their rank (from the top; for the bottom, from the bottom) fitted over the 20-70 % ranks; the 75th
    percentile over segments of >= 30 points (the lower quartile of tops, the upper of bottoms in height). None
    where no segment has 30 points. (All segments at once: one sort by segment and height, the fits as sums over
    each segment's slice.)"""
    if s.size < 30:
        return None, None
    seg = ((s - s.min()) / segment_mm).astype(np.int64)
    ys, sg = _sorted_by_segment(seg, y)
    ys = ys.astype(np.float64)
    starts = np.flatnonzero(np.r_[True, sg[1:] != sg[:-1]])
    counts = np.diff(np.r_[starts, sg.size])
    full = counts >= 30
    if not full.any():
        return None, None
    a, n = starts[full], counts[full]
    lo, hi = (0.2 * n).astype(np.int64), (0.7 * n).astype(np.int64)
    # the fitted ranks i = lo..hi-1 of each segment, flattened
    m = hi - lo
    seg_of = np.repeat(np.arange(m.size), m)
    ii = np.arange(int(m.sum())) - np.repeat(np.cumsum(m) - m, m) + np.repeat(lo, m)
    i = ii.astype(np.float64)
    mi = np.bincount(seg_of, weights=i) / m
    di = i - mi[seg_of]
    dd = np.bincount(seg_of, weights=di * di)

    def intercept(v: np.ndarray) -> float:
        mv = np.bincount(seg_of, weights=v) / m
        slope = np.bincount(seg_of, weights=di * (v - mv[seg_of])) / dd
        return float(percentiles(mv - slope * mi, (75.0,))[0])

    top = intercept(ys[np.repeat(a, m) + ii])
    bottom = -intercept(-ys[np.repeat(a + n - 1, m) - ii])      # the ranks from the bottom, heights negated
    return top, bottom


def _top_surface(dist: np.ndarray, y: np.ndarray, lo_y: float, hi_y: float, fattened_to_y: float) -> float | None:
    """The level y of the beam's top surface between ``lo_y`` and ``hi_y`` (module docstring, step 4), or None.

    The points TOP_SURFACE_BEHIND_MM behind the face plane (``dist``) binned by height: the top surface is a
    narrow peak (its points share one height) on the floor of the face's noise. Above it lie the fattened rows: a
    D4xx fills a gap above the beam with the face's depth, which puts those rows behind the face plane too, in
    peaks as sharp as the top surface's. So the top surface is the *lowest* peak: a pair of LEDGE_BIN_MM bins
    holding at least LEDGE_MIN_POINTS and LEDGE_OVER_FLOOR times the mean pair LEDGE_FLOOR_BINS below it (the
    face's floor), and as much over the pairs above it; down to ``fattened_to_y`` (as far under the face's
    apparent top as the fattening reaches) the fattened rows may fill those, and LEDGE_PEAK_FRACTION of the
    fullest pair will do instead (a noise bump on the face stands out from one side at most, and is small). Its
    height is the median of the points within a bin and a half of it."""
    sel = (dist > TOP_SURFACE_BEHIND_MM[0]) & (dist < TOP_SURFACE_BEHIND_MM[1]) & (y >= lo_y) & (y < hi_y)
    ys = y[sel]
    n = int((hi_y - lo_y) / LEDGE_BIN_MM) + 1
    if ys.size < LEDGE_MIN_POINTS or n < 3:
        return None
    counts = np.bincount(((ys - lo_y) * (1.0 / LEDGE_BIN_MM)).astype(np.int64), minlength=n)[:n].astype(np.float64)
    pairs = counts[:-1] + counts[1:]
    m = pairs.size
    csum = np.concatenate([[0.0], np.cumsum(pairs)])
    j = np.arange(m)

    def floor(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Mean pair over [a, b) clipped to the window; infinite where fewer than two pairs are there."""
        a, b = np.clip(a, 0, m), np.clip(b, 0, m)
        have = b - a
        return np.where(have >= 2, (csum[b] - csum[a]) / np.maximum(have, 1), np.inf)

    k = LEDGE_FLOOR_BINS
    below, above = floor(j + 2, j + 2 + k), floor(j - 1 - k, j - 1)     # pairs sharing no bin with pair j
    ok = (pairs >= LEDGE_MIN_POINTS) & (pairs >= LEDGE_OVER_FLOOR * below) & \
        ((pairs >= LEDGE_OVER_FLOOR * above) |
         ((pairs >= LEDGE_PEAK_FRACTION * float(pairs.max())) & (lo_y + (j + 1) * LEDGE_BIN_MM <= fattened_to_y)))
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return None
    centre = lo_y + (int(idx[-1]) + 1) * LEDGE_BIN_MM
    near = ys[np.abs(ys - centre) < 1.5 * LEDGE_BIN_MM]
    return float(np.median(near))


def _run_around(s: np.ndarray, s0: float, gap_mm: float) -> tuple[float, float]:
    """The extent of the points along s that reach s0 with no gap over ``gap_mm`` (s0 itself when none do)."""
    if s.size == 0:
        return s0, s0
    ss = np.sort(s)
    breaks = np.flatnonzero(np.diff(ss) >= gap_mm)           # a run ends at ss[b], the next starts at ss[b + 1]
    i = min(int(np.searchsorted(ss, s0)), ss.size - 1)
    k = int(np.searchsorted(breaks, i))                       # runs before the one holding i
    lo = 0 if k == 0 else int(breaks[k - 1]) + 1
    hi = ss.size - 1 if k == breaks.size else int(breaks[k])
    if i == lo and i > 0 and k > 0 and s0 - ss[i - 1] < ss[i] - s0:
        hi, lo = lo - 1, 0 if k == 1 else int(breaks[k - 2]) + 1   # s0 in a gap, nearer the run before it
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
    # the runs of bins holding a column's worth (their first and one-past-last bins)
    edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    runs = []
    for j, j_end in zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist(), strict=True):
        a, b = lo + j * UPRIGHT_BIN_MM, lo + j_end * UPRIGHT_BIN_MM
        if UPRIGHT_WIDTH_MM[0] <= b - a <= UPRIGHT_WIDTH_MM[1]:
            runs.append((a, b))
    left = [b for a, b in runs if b <= s0 - half_pallet_mm]
    right = [a for a, b in runs if a >= s0 + half_pallet_mm]
    return (max(left) if left else None), (min(right) if right else None)
